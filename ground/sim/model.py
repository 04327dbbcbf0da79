"""A scenario packed for the in-process kernels, and what a simulation returns.

:class:`SwarmModel` holds a scenario's airframe arrays (:class:`Physics` for the compiled
integrators), the exact design's :class:`ground.control.params.ControlParams`, the
references and the log row layout; :func:`exact_rhs` is the right-hand side of the exact
closed loop (controller + (1)-(3) with ideal rotors). :class:`SimResult` is the output of
every run mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numba import njit

from ground.control.exact import D_ATT_ERR, DIAG_SIZE, S1_REP, S1_SIZE, lyapunov_V1, lyapunov_V2
from ground.control.flyable import FlyableGains
from ground.control.params import ControlParams, control_params
from ground.control.swarm import swarm_control
from ground.sim.metrics import pairwise_min_distance
from sitl.model.dynamics import AirframeArrays, initial_state, swarm_rhs
from sitl.model.quaternion import euler_from_quat
from sitl.model.state import POS, QUAT, RATE, STATE_SIZE, VEL

_JIT = {"cache": True}


class Physics(NamedTuple):
    """The airframe arrays the compiled integrators read (one argument for numba)."""

    mass: np.ndarray  # (N,) kg
    J: np.ndarray  # (N, 3, 3) kg m^2
    Jinv: np.ndarray  # (N, 3, 3)
    L: np.ndarray  # (N,) m
    E: np.ndarray  # (N,) m
    tau_m: np.ndarray  # (N,) s, motor time constant (0: no lag)
    rotor_lo: np.ndarray  # (N,) N, physical rotor range (-inf / inf: ideal)
    rotor_hi: np.ndarray  # (N,) N
    g: float  # m/s^2


@dataclass
class Diagnostics:
    """Controller quantities at one time: what the log and summary need besides the state."""

    S1: np.ndarray
    rotor_n: np.ndarray
    DIAG: np.ndarray
    SAT: np.ndarray | None = None  # flyable allocation's SAT_* flags per aircraft


@dataclass
class SimResult:
    scenario: str
    mode: str
    columns: list[str]
    rows: np.ndarray
    summary: dict
    step_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_V2: np.ndarray = field(default_factory=lambda: np.zeros(0))


@njit(**_JIT)
def swarm_references(centre: np.ndarray, offsets: np.ndarray, yaw: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """eta_id (N,5,3) and psi_id (N,3) of the virtual structure: centre + offset (Remark 2.1.2)."""
    n = offsets.shape[0]
    eta_d = np.empty((n, 5, 3))
    psi_d = np.empty((n, 3))
    for i in range(n):
        eta_d[i] = centre
        for k in range(3):
            eta_d[i, 0, k] += offsets[i, k]
        psi_d[i] = yaw
    return eta_d, psi_d


@njit(**_JIT)
def exact_rhs(X: np.ndarray, centre: np.ndarray, offsets: np.ndarray, yaw: np.ndarray,
              cp: ControlParams, ph: Physics) -> np.ndarray:
    """Right-hand side of the exact closed loop: controller + (1)-(3) with ideal rotors.

    centre: (5,3) centre trajectory derivatives, offsets: (N,3), yaw: (3,) psi_d jet.
    """
    n = X.shape[0]
    eta_d, psi_d = swarm_references(centre, offsets, yaw)
    S1 = np.empty((n, S1_SIZE))
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, DIAG_SIZE))
    SAT = np.empty(n, dtype=np.int64)
    swarm_control(X, eta_d, psi_d, cp, S1, ROT, DIAG, SAT)
    return swarm_rhs(X, ROT, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, ph.g).ravel()


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class SwarmModel:
    """A scenario packed for the kernels: airframe arrays, controller parameters, references.

    ``ideal=True`` forces ideal rotors (signed, unbounded, no lag) on every airframe.
    ``control`` is the exact design's parameter set on these airframes; other controllers'
    come from :meth:`control_params`.
    """

    def __init__(self, scenario, *, ideal: bool | None = None) -> None:
        self.scenario = scenario
        self.n = scenario.n_aircraft
        self.g = float(scenario.g)
        a = self.air = AirframeArrays.from_airframes(scenario.airframes, ideal=ideal)
        self.physics = Physics(a.mass_kg, a.inertia_kg_m2, a.inertia_inv, a.arm_length_m,
                               a.yaw_coefficient_m, a.motor_time_constant_s, a.rotor_min_n,
                               a.rotor_max_n, self.g)
        self.reference = scenario.reference
        self.control = self.control_params("exact")

    def control_params(self, controller: str, flyable: FlyableGains | None = None
                       ) -> ControlParams:
        """The parameters of ``controller`` ("exact" | "flyable") on these airframes (the
        flyable allocation's range on ideal rotors: [0, the airframe's rotor_thrust_max_n])."""
        a = self.air
        return control_params(
            self.scenario.gains, controller, mass_kg=a.mass_kg, inertia_kg_m2=a.inertia_kg_m2,
            arm_length_m=a.arm_length_m, yaw_coefficient_m=a.yaw_coefficient_m,
            rotor_min_n=a.rotor_min_n, rotor_max_n=a.rotor_max_n,
            nominal_max_n=np.array([af.rotor_thrust_max_n for af in self.scenario.airframes],
                                   dtype=float),
            g=self.g, flyable=flyable)

    def initial_states(self) -> np.ndarray:
        return np.array([
            initial_state(s.position_m, s.velocity_m_s, s.quaternion, s.body_rate_rad_s)
            for s in self.scenario.initial
        ])

    def references(self, t: float, piece=None) -> tuple[np.ndarray, np.ndarray]:
        return self.reference.eta_d(t, piece), self.reference.psi_d(t)

    def exact_diagnostics(self, t: float, X: np.ndarray, piece=None) -> Diagnostics:
        """The exact design evaluated on swarm state X at time t (``piece``: the reference
        piece to use, default the one valid at t)."""
        eta_d, psi_d = self.references(t, piece)
        S1 = np.empty((self.n, S1_SIZE))
        ROT = np.empty((self.n, 4))
        DIAG = np.empty((self.n, DIAG_SIZE))
        SAT = np.empty(self.n, dtype=np.int64)
        swarm_control(X, eta_d, psi_d, self.control, S1, ROT, DIAG, SAT)
        return Diagnostics(S1, ROT, DIAG)

    def exact_rhs(self, piece) -> Callable[[float, np.ndarray], np.ndarray]:
        """f(t, y) of the exact closed loop on the flat state y (N * 13,), from ``piece``
        (None: the whole centre reference)."""
        n = self.n
        cp, ph = self.control, self.physics
        centre = piece if piece is not None else self.reference.centre
        offsets = np.ascontiguousarray(self.reference.offsets_m, dtype=float)
        yaw = self.reference.yaw

        def fun(t: float, y: np.ndarray) -> np.ndarray:
            return exact_rhs(y.reshape(n, STATE_SIZE), centre.derivatives(t), offsets,
                             yaw.derivatives(t), cp, ph)

        return fun

    def log_row(self, t: float, X: np.ndarray, diag: Diagnostics, extra=None) -> np.ndarray:
        """One log row in :func:`ground.output.log.log_columns` order; ``extra`` values go last."""
        eta_d, psi_d = self.references(t, None)
        parts = [np.array([t])]
        for i in range(self.n):
            q = X[i, QUAT] / np.linalg.norm(X[i, QUAT])  # numpy's norm: the log's bits
            eul = euler_from_quat(q)
            err = X[i, POS] - eta_d[i, 0]
            yaw_err = _wrap(np.array([eul[2] - psi_d[i, 0]]))
            parts += [X[i, POS], X[i, VEL], q, eul, X[i, RATE], diag.rotor_n[i], err, yaw_err,
                      diag.DIAG[i, D_ATT_ERR:D_ATT_ERR + 1], diag.S1[i, S1_REP:S1_REP + 3]]
        V1 = lyapunov_V1(diag.S1)
        V2 = lyapunov_V2(diag.S1, diag.DIAG)
        dmin, _, _ = pairwise_min_distance(X[:, POS])
        parts.append(np.array([V1, V2, dmin]))
        if extra is not None:
            parts.append(np.ravel(extra))
        return np.concatenate(parts)
