"""Compile (or load from numba's cache) the ground's kernels before they are needed.

The types, not the values, decide what numba compiles: a stand-in controller of the
scenario's airframe, a zero state and a two-aircraft table compile exactly what the real
agents will call.
"""

from __future__ import annotations

import sys

import numpy as np
from numba.core.dispatcher import Dispatcher

from ground.control.agent import AircraftControl
from ground.control.batch import BatchControl, normalised_controls
from ground.control.exact import DIAG_SIZE, S1_GUARD, S1_SIZE
from ground.service.references import LocalReferences
from ground.sim.log_kernel import log_row_into, row_size
from ground.sim.metrics import RunStats
from ground.sim.model import Diagnostics, SwarmModel
from ground.sim.reference_kernel import compile_reference, reference_at_times
from protocol.frames import states_from_odometry_rows
from protocol.zenoh_schema import PAYLOAD_FLOATS
from sitl.model.state import POS, QUAT, RATE, VEL

_HOVER = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def _stand_in(scenario, controller: str, instance: int) -> AircraftControl:
    af = scenario.airframes[min(instance, len(scenario.airframes) - 1)]
    return AircraftControl(af.mass_kg, np.array(af.inertia_kg_m2, dtype=float),
                           af.arm_length_m, af.yaw_coefficient_m, 0.0, af.rotor_thrust_max_n,
                           scenario.g, scenario.gains, controller=controller)


def warm_kernels(scenario, controller: str, references: LocalReferences, instance: int) -> None:
    """The real-time agents' kernels (:mod:`ground.service.realtime`), before the process
    shows itself on Zenoh: compiled at the first real-time step, they stall this process's
    agents for as long, and the other processes' agents, which armed their airframes at the
    same moment, then see them out of step."""
    c = _stand_in(scenario, controller, instance)
    x = _HOVER
    none = np.zeros((0, 3))
    p, v, q, w = x[POS], x[VEL], x[QUAT], x[RATE]
    eta_d, psi_d = references.of(instance, 0.0)
    acc = c.pass_acceleration(p, v, q, w, none, none, eta_d, psi_d)
    jerk = c.pass_jerk(p, v, q, w, acc, none, none, none, eta_d, psi_d)
    rotors, _sat = c.command(p, v, q, w, acc, jerk, none, none, none, none, eta_d, psi_d)
    normalised_controls(rotors[None, :], np.ones(1), np.zeros(1, dtype=bool))
    c.setpoint(p, v, q, w, acc, jerk, none, none, none, none, eta_d, psi_d, np.ones(3))


def warm_records_kernels(model: SwarmModel) -> None:
    """The records' kernels (:mod:`ground.service.records`: the statistics folded every few
    hundred steps, the log rows made about once a second): loaded at the first status,
    they held a real-time ground up for tens of milliseconds (more on a loaded machine)."""
    n = model.n
    X = np.repeat(_HOVER[None, :], n, axis=0)
    X[:, 0] = np.arange(n)  # apart: a real minimum distance
    one = np.zeros(1)
    stats = RunStats(n)
    stats.push((0,), [1], 0.0, X[:1], np.zeros((1, 4)), np.zeros(1, dtype=np.int64), one,
               one, X[1:2, POS], np.ones((1, 1), dtype=bool), np.array([2], dtype=np.int64),
               active=one, chi_min=np.full(1, np.inf))
    stats.flush()
    stats.separation(0.0, X)
    S1, DIAG = np.zeros((n, S1_SIZE)), np.zeros((n, DIAG_SIZE))
    sat = np.zeros(n, dtype=np.int64)
    model.log_row(0.0, X, Diagnostics(S1, np.zeros((n, 4)), DIAG),
                  extra=np.stack([sat, S1[:, S1_GUARD]], axis=1))
    log_row_into(0.0, X, S1, np.zeros((n, 4)), DIAG, np.zeros(3),
                 np.ascontiguousarray(model.reference.offsets_m, dtype=float), 0.0,
                 sat.astype(float), True, np.empty(row_size(n, True)))  # Records.stream's
    cr = compile_reference(model.reference)
    if cr is not None:
        reference_at_times(cr, np.zeros(1))


def warm_lockstep_kernels(scenario, controller: str, references: LocalReferences,
                          instance: int) -> None:
    """The lockstep's batched passes (:class:`ground.control.batch.BatchControl`) for
    both links, with one neighbour in the table."""
    bc = BatchControl([_stand_in(scenario, controller, instance)], 2)
    X = _HOVER[None, :].copy()
    T = np.zeros((2, PAYLOAD_FLOATS))
    use = np.array([[False, True]])
    eta, psi = references.at(0.0)
    eta = np.ascontiguousarray(eta[:1])
    bc.pass_acceleration(X, T, use, eta, psi)
    bc.pass_jerk(X, T, use, eta, psi)
    rotors, _sat = bc.command(X, T, use, eta, psi)
    normalised_controls(rotors, np.ones(1), np.zeros(1, dtype=bool))
    bc.attitude(X, T, use, eta, psi, np.zeros((1, 3)))
    from ground.service.lockstep import pair_active, pair_rows  # the round-1 pair test

    pair_active(T, *pair_rows(np.array([0]), 2), use, bc.params.K, eta[0, 1], bc.b)
    F = np.zeros((1, 13))
    F[0, 3] = 1.0
    states_from_odometry_rows(F, np.empty((1, 13)))  # the held telemetry's conversion


def kernel_signatures() -> dict[str, int]:
    """The compiled kinds of every numba kernel of this project loaded so far, by name. One
    more after the warm-up is a kernel compiled (or loaded from numba's cache) in flight:
    tens of milliseconds to seconds in the loop, which a real-time loop cannot afford."""
    out = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or not name.startswith(("ground.", "sitl.", "protocol.")):
            continue
        for obj in list(vars(mod).values()):
            if isinstance(obj, Dispatcher):
                out[f"{obj.py_func.__module__}.{obj.py_func.__name__}"] = len(obj.signatures)
    return out


def compiled_since(before: dict[str, int]) -> list[str]:
    """The kernels with more compiled kinds now than in ``before``."""
    return sorted(k for k, n in kernel_signatures().items() if n > before.get(k, 0))


__all__ = ["compiled_since", "kernel_signatures", "warm_kernels", "warm_lockstep_kernels",
           "warm_records_kernels"]
