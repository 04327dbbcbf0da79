"""Checks of a scenario before a run: the paper's conditions and basic sanity.

Every violation is a :class:`ground.scenario.model.ScenarioError` naming the file, the key
and the condition (equation numbers of the paper). Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from ground.control.params import CONTROLLERS
from ground.scenario.model import (
    EXACT_METHODS,
    IMPLICIT_METHODS,
    MAX_AIRCRAFT,
    QUAT_TOL,
    Scenario,
    ScenarioError,
    aircraft_cap_reason,
)
from ground.scenario.references import SwarmReference
from ground.scenario.trajectories import sup_vertical_acceleration
from protocol.params import PARAM_BY_NAME, motor_lag_stable
from sitl.model.airframe import ROTOR_MODELS


def chi_star(reference: SwarmReference, K: np.ndarray) -> tuple[float, tuple[int, int] | None]:
    """chi* of (29)-(30): min over pairs of l_ij^T K l_ij (constant offsets), and the pair.

    The centre is common, so eta_ijd(t) = l_i - l_j for all t. Returns (inf, None) for one
    aircraft. The pair is 1-based.
    """
    off = reference.offsets_m
    k = np.asarray(K, dtype=float)
    best, pair = math.inf, None
    for i in range(len(off)):
        for j in range(i + 1, len(off)):
            dl = off[i] - off[j]
            v = float(dl @ (k * dl))
            if v < best:
                best, pair = v, (i + 1, j + 1)
    return best, pair


def exact_method_problem(method: str) -> str | None:
    """Why ``exact_method`` cannot run (None: it can). Only explicit Runge-Kutta methods
    step the exact closed loop."""
    if method in EXACT_METHODS:
        return None
    allowed = ", ".join(map(repr, EXACT_METHODS))
    if method in IMPLICIT_METHODS:
        return (f"{method!r} is an implicit method: it needs the Jacobian of the stiff "
                f"N x 13-dimensional closed loop, which the exact run does not provide; "
                f"use one of {allowed}")
    return f"must be one of {allowed}, got {method!r}"


def _fmt(x: float) -> str:
    return f"{x:.6g}"


def run_duration_s(s: Scenario, duration_s: float | None) -> float:
    """The simulated seconds of a run: ``duration_s`` (a caller's override) or the
    scenario's; finite, > 0 and at least one control period, else ``ScenarioError``."""
    T = s.duration_s if duration_s is None else duration_s
    try:
        T = float(T)
    except (TypeError, ValueError):
        raise ScenarioError(s.source, "duration_s", f"must be a number, got {T!r}") from None
    if not (math.isfinite(T) and T > 0):
        raise ScenarioError(s.source, "duration_s", f"must be finite and > 0, got {_fmt(T)}")
    if T * s.control_rate_hz < 1.0 - 1e-9:
        raise ScenarioError(s.source, "duration_s", f"{_fmt(T)} s is shorter than one "
                            f"control period (1/{_fmt(s.control_rate_hz)} Hz)")
    return T


#: scenario airframe keys and the vehicle parameter whose range (protocol.params) they obey
_VEHICLE_PARAMS = (("mass_kg", "QS_MASS"), ("arm_length_m", "QS_ARM_L"),
                   ("yaw_coefficient_m", "QS_YAW_E"), ("rotor_thrust_max_n", "QS_FMAX"),
                   ("rotor_thrust_min_n", "QS_FMIN"), ("motor_time_constant_s", "QS_MOTOR_TAU"))
_INERTIA_PARAMS = (((0, 0), "QS_IXX"), ((1, 1), "QS_IYY"), ((2, 2), "QS_IZZ"),
                   ((0, 1), "QS_IXY"), ((0, 2), "QS_IXZ"), ((1, 2), "QS_IYZ"))


def _check_vehicle_limits(f, k: str, af, physics_rate_hz: float) -> None:
    """The vehicle's own table of physical ranges and stability limits (the one the
    airframe process enforces at start-up), so a scenario the airframes would refuse is
    refused here, before anything starts."""
    for key, name in _VEHICLE_PARAMS:
        p = PARAM_BY_NAME[name]
        v = float(getattr(af, key))
        if not p.in_range(v):
            raise ScenarioError(f, f"{k}.{key}",
                                f"must be in {p.range_text()} ({name}), got {_fmt(v)}")
    J = np.asarray(af.inertia_kg_m2, dtype=float)
    for (r, c), name in _INERTIA_PARAMS:
        p = PARAM_BY_NAME[name]
        if not p.in_range(float(J[r, c])):
            raise ScenarioError(f, f"{k}.inertia_kg_m2", f"J[{r},{c}] must be in {p.range_text()} "
                    f"({name}), got {_fmt(float(J[r, c]))}")
    tau = float(af.motor_time_constant_s)
    if af.model != "ideal" and not motor_lag_stable(tau, physics_rate_hz):
        raise ScenarioError(f, f"{k}.motor_time_constant_s",
                f"{_fmt(tau)} s is shorter than one physics step at {_fmt(physics_rate_hz)} Hz "
                "(RK4's motor lag needs tau = 0 or tau >= dt: QS_MOTOR_TAU)")


def check_scenario(s: Scenario) -> None:
    """Check a scenario before running; raise ``ScenarioError`` naming what is violated.

    Checks (32) ``0 < a < b <= chi*``; (9) ``sup |zddot_d| <= g - rho`` with ``rho > 0``;
    (40) ``m_i (rho - k_3 - 2 c_13) > 0`` per aircraft (the paper prints ``k_1``, but the
    bound is on the z channel Phi_3 of (38)-(39), so the z-channel gain k_3 is used);
    (6) ``||eta_ij(0)|| > 0`` and ``chi_ij(0) > a`` for every pair (else the barrier (31) is
    infinite at start); (8) distinct reference offsets; and basic sanity of airframes,
    rates, gains and initial quaternions.
    """
    f = s.source
    E = ScenarioError
    n = s.n_aircraft
    ref = s.reference

    # --- basic sanity --------------------------------------------------------------------
    if not (math.isfinite(s.duration_s) and s.duration_s > 0):
        raise E(f, "scenario.duration_s", f"must be > 0, got {_fmt(s.duration_s)}")
    if not (math.isfinite(s.g) and s.g > 0):
        raise E(f, "scenario.g_m_s2", f"must be > 0, got {_fmt(s.g)}")
    if s.controller not in CONTROLLERS:
        raise E(f, "scenario.controller", f"must be one of {CONTROLLERS}, got {s.controller!r}")
    method_problem = exact_method_problem(s.exact_method)
    if method_problem:
        raise E(f, "simulation.exact_method", method_problem)
    for key in ("physics_rate_hz", "control_rate_hz", "output_rate_hz", "exact_rtol",
                "exact_atol"):
        v = getattr(s, key)
        if not (math.isfinite(v) and v > 0):
            raise E(f, f"simulation.{key}", f"must be > 0, got {_fmt(v)}")
    ratio = s.physics_rate_hz / s.control_rate_hz
    if ratio < 1 - 1e-12 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
        raise E(
            f,
            "simulation.control_rate_hz",
            f"physics_rate_hz / control_rate_hz must be an integer >= 1, got "
            f"{_fmt(s.physics_rate_hz)} / {_fmt(s.control_rate_hz)} = {ratio:.6g}",
        )
    if n < 1:
        raise E(f, "aircraft", "need at least one aircraft")
    if n > MAX_AIRCRAFT:
        raise E(f, "aircraft", aircraft_cap_reason(n))
    if len(s.airframes) != n or ref.n_aircraft != n:
        raise E(
            f,
            "aircraft",
            f"{n} initial states but {len(s.airframes)} airframes and "
            f"{ref.n_aircraft} reference offsets",
        )
    for i, af in enumerate(s.airframes, 1):
        k = f"aircraft[{i}].airframe"
        for name in ("mass_kg", "arm_length_m", "yaw_coefficient_m"):
            v = getattr(af, name)
            if not (math.isfinite(v) and v > 0):
                raise E(f, f"{k}.{name}", f"must be > 0, got {_fmt(v)}")
        J = np.asarray(af.inertia_kg_m2, dtype=float)
        if J.shape != (3, 3) or not np.all(np.isfinite(J)):
            raise E(f, f"{k}.inertia_kg_m2", f"must be a finite 3x3 matrix, got {J.tolist()}")
        if not np.allclose(J, J.T, rtol=1e-12, atol=1e-15):
            raise E(f, f"{k}.inertia_kg_m2", f"must be symmetric, got {J.tolist()}")
        lam = float(np.linalg.eigvalsh(J).min())
        if lam <= 0:
            raise E(f, f"{k}.inertia_kg_m2", f"must be positive definite, min eigenvalue {lam:g}")
        if af.model not in ROTOR_MODELS:
            raise E(f, f"{k}.model", f"must be one of {ROTOR_MODELS}, got {af.model!r}")
        if not (math.isfinite(af.rotor_thrust_max_n) and math.isfinite(af.rotor_thrust_min_n)):
            raise E(f, f"{k}.rotor_thrust_max_n", "rotor thrust limits must be finite")
        if not af.rotor_thrust_max_n > af.rotor_thrust_min_n:
            raise E(
                f,
                f"{k}.rotor_thrust_max_n",
                f"requires rotor_thrust_max_n > rotor_thrust_min_n, got "
                f"{_fmt(af.rotor_thrust_max_n)} <= {_fmt(af.rotor_thrust_min_n)}",
            )
        if not (math.isfinite(af.motor_time_constant_s) and af.motor_time_constant_s >= 0):
            raise ScenarioError(f, f"{k}.motor_time_constant_s",
                    f"must be >= 0, got {_fmt(af.motor_time_constant_s)}")
        _check_vehicle_limits(f, k, af, s.physics_rate_hz)
    for i, x in enumerate(s.initial, 1):
        k = f"aircraft[{i}]"
        for name, shape in (("position_m", (3,)), ("velocity_m_s", (3,)),
                            ("body_rate_rad_s", (3,)), ("quaternion", (4,)),
                            ("euler_rad", (3,))):
            v = np.asarray(getattr(x, name), dtype=float)
            if v.shape != shape or not np.all(np.isfinite(v)):
                raise E(f, f"{k}.{name}", f"must be {shape[0]} finite numbers, got {v.tolist()}")
        nq = float(np.linalg.norm(x.quaternion))
        if abs(nq - 1.0) > QUAT_TOL:
            raise E(f, f"{k}.quaternion", f"must be a unit quaternion, got norm {nq!r}")
    if not np.all(np.isfinite(ref.offsets_m)):
        raise E(f, "aircraft.offset_m", "reference offsets must be finite")

    # --- gains ---------------------------------------------------------------------------
    gn = s.gains
    for name in ("K", "C1", "Gamma"):
        v = np.asarray(getattr(gn, name), dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise E(f, f"gains.{name}", f"must be 3 finite positive numbers, got {v.tolist()}")
    for name in ("c2", "d"):
        v = getattr(gn, name)
        if not (math.isfinite(v) and v > 0):
            raise E(f, f"gains.{name}", f"must be > 0, got {_fmt(v)}")
    a, b = gn.a, gn.b
    if not (math.isfinite(a) and math.isfinite(b)):
        raise E(f, "gains.a", f"a and b must be finite, got a={_fmt(a)}, b={_fmt(b)}")

    # --- (8): distinct offsets -----------------------------------------------------------
    off = ref.offsets_m
    for i in range(n):
        for j in range(i + 1, n):
            dist = float(np.linalg.norm(off[i] - off[j]))
            if not dist > 0:
                raise E(
                    f,
                    f"aircraft[{j + 1}].offset_m",
                    f"(8) requires ||eta_id - eta_jd|| > 0 for pair ({i + 1}, {j + 1}), "
                    f"got {_fmt(dist)} (identical offsets {off[i].tolist()})",
                )

    # --- (32) ----------------------------------------------------------------------------
    cs, pair = chi_star(ref, gn.K)
    cs_txt = _fmt(cs) + (f" (pair ({pair[0]}, {pair[1]}))" if pair else "")
    if not (0 < a < b <= cs):
        key = "gains.a" if not (0 < a < b) else "gains.b"
        raise E(
            f,
            key,
            f"(32) requires 0 < a < b <= chi* = {cs_txt}, got a={_fmt(a)}, b={_fmt(b)}",
        )

    # --- (9) -----------------------------------------------------------------------------
    rho = gn.rho
    if not (math.isfinite(rho) and rho > 0):
        raise E(f, "gains.rho", f"(9) requires rho > 0, got rho={_fmt(rho)}")
    zdd, t_at = sup_vertical_acceleration(ref.centre, 0.0, s.duration_s)
    if zdd > s.g - rho + 1e-12:
        raise E(
            f,
            "gains.rho",
            f"(9) requires sup |zddot_d| <= g - rho = {_fmt(s.g - rho)}, got "
            f"|zddot_d| = {_fmt(zdd)} at t = {_fmt(t_at)} s",
        )

    # --- (40) ----------------------------------------------------------------------------
    k3, c13 = float(gn.K[2]), float(gn.C1[2])
    for i, af in enumerate(s.airframes, 1):
        val = af.mass_kg * (rho - k3 - 2.0 * c13)
        if not val > 0:
            raise E(
                f,
                "gains.C1",
                f"(40) requires m_i (rho - k_3 - 2 c_13) > 0 for aircraft {i}, got "
                f"{_fmt(af.mass_kg)} * ({_fmt(rho)} - {_fmt(k3)} - 2*{_fmt(c13)}) = {_fmt(val)}",
            )

    # --- (6): initial separation and chi_ij(0) > a ---------------------------------------
    etadot_d0 = ref.eta_d(0.0)[:, 1, :]
    pos = np.array([x.position_m for x in s.initial])
    ve = np.array([x.velocity_m_s for x in s.initial]) - etadot_d0
    Kv = np.asarray(gn.K, dtype=float)
    for i in range(n):
        for j in range(i + 1, n):
            eij = pos[i] - pos[j]
            dist = float(np.linalg.norm(eij))
            if not dist > 0:
                raise E(
                    f,
                    f"aircraft[{j + 1}].position_m",
                    f"(6) requires ||eta_ij(0)|| > 0 for pair ({i + 1}, {j + 1}), got "
                    f"{_fmt(dist)} (both at {pos[i].tolist()})",
                )
            di = (1.0 + 0.5 * ve[i] ** 2) * ve[i]
            dj = (1.0 + 0.5 * ve[j] ** 2) * ve[j]
            chi = float(eij @ (Kv * eij + di - dj))
            if not chi > a:
                raise E(
                    f,
                    f"aircraft[{j + 1}].position_m",
                    f"(6)/(31) requires chi_ij(0) > a = {_fmt(a)} for pair ({i + 1}, {j + 1}), "
                    f"got chi_{i + 1}{j + 1}(0) = {_fmt(chi)}",
                )
