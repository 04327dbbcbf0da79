"""The controller's parameters, built once and passed to every kernel as one argument.

:class:`ControlParams` holds the gains of (31)-(32), (38), (58), the flyable controller's
attitude/rate gains (:class:`ground.control.flyable.FlyableGains`) and the per-aircraft
airframe arrays the controller reads. It is a ``NamedTuple`` of floats and arrays, so a
numba kernel takes it as one argument. :func:`control_params` is the one place where a
scenario's gains are unpacked; :func:`chi_floor` and :func:`flyable_rotor_range` are the one
place each for the finite guard of beta and the flyable allocation's rotor range.

Every form of the N-aircraft controller takes one: the centralised exact and flyable loops
(:mod:`ground.control.swarm`), one aircraft's agent (:mod:`ground.control.agent`), the
agents of one process (:mod:`ground.control.batch`) and the fixed-step kernel
(:mod:`ground.sim.fixed_step`). Per-aircraft arrays are indexed by the kernel's aircraft
row (the swarm's aircraft, or the agents of the call).

Pure data: no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ground.control.flyable import FlyableGains

CONTROLLERS = ("exact", "flyable")


class ControlParams(NamedTuple):
    """Gains and per-aircraft parameters of one controller (module docstring)."""

    flyable: bool  # flyable design (bounded attitude stage, thrust priority) or exact
    # gains of (31)-(32), (38), (58)
    K: np.ndarray  # (3,)
    C1: np.ndarray  # (3,)
    c2: float
    Gamma: np.ndarray  # (3,)
    d: float
    a: float
    b: float
    chi_floor: float  # finite guard of beta (flyable); -inf: none (exact design)
    # flyable attitude and rate loop (unused by the exact design)
    P: np.ndarray  # (3,) 1/s
    yaw_weight: float
    rate_k: np.ndarray  # (3,) rad/s
    rate_max: np.ndarray  # (3,) rad/s
    accel_ff_max: float  # rad/s^2
    # per aircraft, (N,)
    g: np.ndarray  # m/s^2
    mass: np.ndarray  # kg
    J: np.ndarray  # (N, 3, 3) kg m^2
    L: np.ndarray  # m, arm length of (3)
    E: np.ndarray  # m, yaw coefficient E_a of (3)
    f_min: np.ndarray  # N, rotor range of the flyable allocation
    f_max: np.ndarray  # N
    f_cap: np.ndarray  # N, limit of the applied stage-1 thrust: 4 f_max (flyable), inf (exact)


def chi_floor(a: float, b: float, flyable: FlyableGains | None) -> float:
    """chi of the finite guard of beta, ``a + guard_fraction (b - a)``; -inf without one."""
    if flyable is None:
        return -math.inf
    return a + flyable.guard_fraction * (b - a)


def flyable_rotor_range(rotor_min_n: np.ndarray, rotor_max_n: np.ndarray,
                        nominal_max_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flyable allocation's rotor range: the airframe's, or [0, nominal f_max] where the
    airframe's rotors are ideal (unbounded, -inf / inf)."""
    f_min = np.where(np.isinf(rotor_min_n), 0.0, rotor_min_n)
    f_max = np.where(np.isinf(rotor_max_n), nominal_max_n, rotor_max_n)
    return f_min, f_max


def control_params(
    gains, controller: str, *, mass_kg, inertia_kg_m2, arm_length_m, yaw_coefficient_m,
    rotor_min_n, rotor_max_n, g, nominal_max_n=None, flyable: FlyableGains | None = None,
) -> ControlParams:
    """The controller's parameters for N aircraft (one per entry of the airframe arrays).

    ``gains``: a :class:`ground.scenario.model.Gains`. ``controller``: "exact" or
    "flyable"; for "flyable" ``flyable`` defaults to :class:`FlyableGains` and ideal rotor
    limits (inf) become the ``nominal_max_n`` range (:func:`flyable_rotor_range`). ``g`` is
    a number or one per aircraft.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    mass = np.atleast_1d(np.asarray(mass_kg, dtype=float))
    n = len(mass)
    rot_min = np.broadcast_to(np.asarray(rotor_min_n, dtype=float), (n,)).copy()
    rot_max = np.broadcast_to(np.asarray(rotor_max_n, dtype=float), (n,)).copy()
    a, b = float(gains.a), float(gains.b)
    if controller == "flyable":
        fl = flyable or FlyableGains()
        nominal = rot_max if nominal_max_n is None else np.asarray(nominal_max_n, float)
        f_min, f_max = flyable_rotor_range(rot_min, rot_max, nominal)
        P, yaw_weight, rate_k, rate_max, accel_ff_max = fl.arrays()
        floor = chi_floor(a, b, fl)
        f_cap = 4.0 * f_max
    else:
        f_min, f_max = rot_min, rot_max
        P, yaw_weight = np.zeros(3), 1.0
        rate_k, rate_max, accel_ff_max = np.zeros(3), np.zeros(3), 0.0
        floor = chi_floor(a, b, None)
        f_cap = np.full(n, math.inf)
    J = np.ascontiguousarray(np.asarray(inertia_kg_m2, dtype=float).reshape(n, 3, 3))
    return ControlParams(
        flyable=controller == "flyable",
        K=np.asarray(gains.K, dtype=float), C1=np.asarray(gains.C1, dtype=float),
        c2=float(gains.c2), Gamma=np.asarray(gains.Gamma, dtype=float),
        d=float(gains.d), a=a, b=b, chi_floor=floor,
        P=P, yaw_weight=yaw_weight, rate_k=rate_k, rate_max=rate_max, accel_ff_max=accel_ff_max,
        g=np.broadcast_to(np.asarray(g, dtype=float), (n,)).copy(), mass=mass, J=J,
        L=np.atleast_1d(np.asarray(arm_length_m, dtype=float)),
        E=np.atleast_1d(np.asarray(yaw_coefficient_m, dtype=float)),
        f_min=np.ascontiguousarray(f_min, dtype=float),
        f_max=np.ascontiguousarray(f_max, dtype=float),
        f_cap=np.ascontiguousarray(f_cap, dtype=float),
    )


def stack_params(params: list[ControlParams]) -> ControlParams:
    """One parameter set for several aircraft of the same controller and gains (the agents
    of one process), their per-aircraft arrays concatenated in order."""
    p0 = params[0]
    per_aircraft = ("g", "mass", "J", "L", "E", "f_min", "f_max", "f_cap")
    return p0._replace(**{k: np.ascontiguousarray(np.concatenate([getattr(p, k) for p in params]))
                          for k in per_aircraft})

