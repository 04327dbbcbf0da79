"""Tests for sitl.model.dynamics ((1)-(3), RK4, motor lag) and the rotor allocation (67)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ground.control.exact import allocate_rotors
from sitl.model.airframe import AirframeParams
from sitl.model.dynamics import (
    STATE_SIZE,
    AirframeArrays,
    clamp_rotors,
    hover_thrust_n,
    initial_state,
    rigid_body_rhs,
    rk4_step,
    swarm_rhs,
    thrust_and_torque,
)
from sitl.model.quaternion import R1, quat_from_euler

G = 9.81
RNG = np.random.default_rng(7)
# A full (non-diagonal) symmetric positive-definite inertia.
J_FULL = np.array([[0.021, 0.002, -0.0015], [0.002, 0.025, 0.001], [-0.0015, 0.001, 0.040]])


def airframe(mass: float = 1.2, J: np.ndarray = J_FULL, L: float = 0.25, E: float = 0.02,
             model: str = "ideal", tau_m: float = 0.0) -> AirframeParams:
    return AirframeParams(mass_kg=mass, inertia_kg_m2=np.asarray(J, float), arm_length_m=L,
                    yaw_coefficient_m=E, rotor_thrust_max_n=8.0, rotor_thrust_min_n=0.1,
                    model=model, motor_time_constant_s=tau_m)


def step_n(X: np.ndarray, motor: np.ndarray, cmd: np.ndarray, dt: float, n: int,
           arr: AirframeArrays, g: float = G, frozen: np.ndarray | None = None):
    """n RK4 steps with held commands."""
    if frozen is None:
        frozen = np.zeros(X.shape[0], dtype=bool)
    for _ in range(n):
        X, motor = rk4_step(X, motor, cmd, dt, arr.mass_kg, arr.inertia_kg_m2, arr.inertia_inv,
                            arr.arm_length_m, arr.yaw_coefficient_m, arr.motor_time_constant_s,
                            g, frozen)
    return X, motor


def rhs1(x: np.ndarray, rotors: np.ndarray, af: AirframeParams, g: float = G) -> np.ndarray:
    J = np.asarray(af.inertia_kg_m2, float)
    return rigid_body_rhs(x, np.asarray(rotors, float), af.mass_kg, J, np.linalg.inv(J),
                          af.arm_length_m, af.yaw_coefficient_m, g)


# --------------------------------------------------------------------------- (3) and (67)


def test_thrust_and_torque_matches_3() -> None:
    """(3): f = sum f_l, tau = [(f4-f2)L, (f3-f1)L, (f2-f1+f4-f3)E]."""
    for _ in range(20):
        r = RNG.uniform(-5.0, 10.0, size=4)
        L, E = RNG.uniform(0.1, 0.5), RNG.uniform(0.005, 0.05)
        f, tau = thrust_and_torque(r, L, E)
        f1, f2, f3, f4 = r
        assert f == pytest.approx(f1 + f2 + f3 + f4, rel=1e-15, abs=1e-15)
        want = [(f4 - f2) * L, (f3 - f1) * L, (f2 - f1 + f4 - f3) * E]
        assert np.allclose(tau, want, rtol=1e-15, atol=1e-15)


def test_allocate_rotors_inverts_3() -> None:
    """(67): allocate_rotors is the exact inverse of (3), both ways, and equals M^{-1}[f; tau]."""
    for _ in range(50):
        L, E = RNG.uniform(0.05, 1.0), RNG.uniform(0.001, 0.1)
        f = RNG.uniform(-20.0, 50.0)
        tau = RNG.normal(size=3) * RNG.choice([1e-3, 1.0, 1e3])
        rot = allocate_rotors(f, tau, L, E)
        f_back, tau_back = thrust_and_torque(rot, L, E)
        scale = abs(f) + np.linalg.norm(tau) / min(L, E)
        assert abs(f_back - f) <= 1e-12 * scale
        # relative to the problem's scale: a small tau next to a large f loses digits to f
        tau_scale = np.linalg.norm(tau) + abs(f) * max(L, E)
        assert np.allclose(tau_back, tau, rtol=0, atol=1e-12 * tau_scale)
        M = np.array([[1, 1, 1, 1], [0, -L, 0, L], [-L, 0, L, 0], [-E, E, -E, E]])
        assert np.allclose(rot, np.linalg.solve(M, np.concatenate([[f], tau])),
                           rtol=1e-10, atol=1e-12 * scale)
        r = RNG.uniform(-3.0, 9.0, size=4)
        r_back = allocate_rotors(*thrust_and_torque(r, L, E), L, E)
        assert np.allclose(r_back, r, rtol=1e-12, atol=1e-12 * np.abs(r).max())


# --------------------------------------------------------------------------- packing helpers


def test_airframe_arrays_from_airframes() -> None:
    """Ideal airframes get signed unbounded rotors and no lag; realistic keep theirs."""
    J2 = np.diag([0.01, 0.012, 0.02])
    afs = [airframe(), airframe(mass=2.0, J=J2, L=0.3, E=0.03, model="realistic", tau_m=0.02)]
    arr = AirframeArrays.from_airframes(afs)
    assert arr.n == 2
    assert np.array_equal(arr.mass_kg, [1.2, 2.0])
    assert np.array_equal(arr.arm_length_m, [0.25, 0.3])
    assert np.array_equal(arr.yaw_coefficient_m, [0.02, 0.03])
    assert np.allclose(arr.inertia_kg_m2[0] @ arr.inertia_inv[0], np.eye(3), atol=1e-12)
    assert np.allclose(arr.inertia_kg_m2[1] @ arr.inertia_inv[1], np.eye(3), atol=1e-12)
    assert arr.rotor_min_n[0] == -np.inf and arr.rotor_max_n[0] == np.inf
    assert arr.rotor_min_n[1] == 0.1 and arr.rotor_max_n[1] == 8.0
    assert np.array_equal(arr.motor_time_constant_s, [0.0, 0.02])
    forced = AirframeArrays.from_airframes(afs, ideal=True)
    assert np.all(np.isinf(forced.rotor_max_n)) and np.all(forced.motor_time_constant_s == 0)
    cmd = np.array([[-5.0, 0.0, 3.0, 100.0], [-5.0, 0.0, 3.0, 100.0]])
    assert np.array_equal(clamp_rotors(cmd, arr), [[-5.0, 0.0, 3.0, 100.0], [0.1, 0.1, 3.0, 8.0]])


def test_initial_state_and_hover_thrust() -> None:
    """initial_state packs [pos, vel, unit quat, rates]; hover thrust is m g / 4."""
    x = initial_state([1, 2, 3], [4, 5, 6], [2.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3])
    assert x.shape == (STATE_SIZE,)
    assert np.array_equal(x, [1, 2, 3, 4, 5, 6, 1, 0, 0, 0, 0.1, 0.2, 0.3])
    assert hover_thrust_n(1.2, G) == pytest.approx(1.2 * G / 4, rel=1e-15)


# --------------------------------------------------------------------------- (1)-(2) RHS


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_hover_is_equilibrium(yaw: float) -> None:
    """(1): level attitude, zero rates, rotors m g/4 each -> zero derivative."""
    af = airframe()
    x = initial_state([3.0, -1.0, 10.0], [0, 0, 0], quat_from_euler(0.0, 0.0, yaw), [0, 0, 0])
    dx = rhs1(x, np.full(4, hover_thrust_n(af.mass_kg, G)), af)
    assert np.allclose(dx, 0.0, atol=1e-14)


def test_rhs_matches_1_explicitly() -> None:
    """(1) written out with R1 of (2), R2 of (2) and S(w) J w, at a random state."""
    af = airframe()
    q = quat_from_euler(0.4, -0.3, 1.7)
    w = np.array([1.5, -0.7, 2.2])
    x = initial_state([0, 0, 0], [1.0, 2.0, -3.0], q, w)
    r = np.array([2.0, 3.5, 1.0, 4.2])
    f, tau = thrust_and_torque(r, af.arm_length_m, af.yaw_coefficient_m)
    dx = rhs1(x, r, af)
    assert np.allclose(dx[0:3], [1.0, 2.0, -3.0], atol=0)
    assert np.allclose(dx[3:6], -G * np.array([0, 0, 1.0]) + f / af.mass_kg * R1(q)[:, 2],
                       atol=1e-14)
    qb = q[1:]
    R2 = 0.5 * np.vstack([-qb, q[0] * np.eye(3) + np.array(
        [[0, -qb[2], qb[1]], [qb[2], 0, -qb[0]], [-qb[1], qb[0], 0]])])
    assert np.allclose(dx[6:10], R2 @ w, atol=1e-15)
    wdot = np.linalg.solve(J_FULL, -np.cross(w, J_FULL @ w) + tau)
    assert np.allclose(dx[10:13], wdot, rtol=1e-12, atol=1e-12)


def test_swarm_rhs_heterogeneous() -> None:
    """A heterogeneous swarm_rhs call equals per-aircraft rigid_body_rhs calls."""
    afs = [airframe(), airframe(mass=3.1, J=np.diag([0.05, 0.06, 0.09]) + 0.004, L=0.4,
                                E=0.05)]
    arr = AirframeArrays.from_airframes(afs)
    X = np.array([initial_state(RNG.normal(size=3), RNG.normal(size=3),
                                RNG.normal(size=4), RNG.normal(size=3)) for _ in afs])
    rot = RNG.uniform(0.0, 8.0, size=(2, 4))
    out = swarm_rhs(X, rot, arr.mass_kg, arr.inertia_kg_m2, arr.inertia_inv, arr.arm_length_m,
                    arr.yaw_coefficient_m, G)
    for i, af in enumerate(afs):
        assert np.array_equal(out[i], rigid_body_rhs(
            X[i], rot[i], af.mass_kg, arr.inertia_kg_m2[i], arr.inertia_inv[i],
            af.arm_length_m, af.yaw_coefficient_m, G))
    assert not np.allclose(out[0, 3:], out[1, 3:])


# --------------------------------------------------------------------------- RK4 integration


def test_free_rotation_conserves_momentum_and_energy() -> None:
    """Torque-free (1) with full J: |J w|, 0.5 w^T J w and R1(q) J w are conserved."""
    arr = AirframeArrays.from_airframes([airframe()])
    w0 = np.array([2.0, -1.0, 3.0])  # not along a principal axis: the body tumbles
    X = initial_state([0, 0, 0], [0, 0, 0], quat_from_euler(0.3, 0.2, -0.4), w0)[None, :]
    zero = np.zeros((1, 4))
    h0 = R1(X[0, 6:10]) @ J_FULL @ w0
    e0 = 0.5 * w0 @ J_FULL @ w0
    X1, _ = step_n(X, zero, zero, 1e-3, 3000, arr, g=0.0)
    w = X1[0, 10:13]
    assert np.linalg.norm(w - w0) > 0.1  # it really tumbled
    assert np.linalg.norm(J_FULL @ w) == pytest.approx(np.linalg.norm(J_FULL @ w0), rel=1e-9)
    assert 0.5 * w @ J_FULL @ w == pytest.approx(e0, rel=1e-9)
    assert np.allclose(R1(X1[0, 6:10]) @ J_FULL @ w, h0, rtol=0, atol=1e-9 * np.linalg.norm(h0))
    assert np.array_equal(X1[0, 0:6], np.zeros(6))


def test_free_fall_exact() -> None:
    """Zero thrust: eta1(t) = eta1(0) + v0 t - g t^2/2 e3 (RK4 is exact on quadratics)."""
    arr = AirframeArrays.from_airframes([airframe()])
    p0, v0 = np.array([1.0, -2.0, 100.0]), np.array([0.5, 0.25, 3.0])
    X = initial_state(p0, v0, quat_from_euler(0.7, -0.4, 2.0), [0.5, -1.0, 0.3])[None, :]
    zero = np.zeros((1, 4))
    dt, n = 0.01, 250
    X1, _ = step_n(X, zero, zero, dt, n, arr)
    t = dt * n
    assert np.allclose(X1[0, 0:3], p0 + v0 * t - 0.5 * G * t * t * np.array([0, 0, 1.0]),
                       rtol=0, atol=1e-11)
    assert np.allclose(X1[0, 3:6], v0 - G * t * np.array([0, 0, 1.0]), rtol=0, atol=1e-11)


def test_rk4_fourth_order() -> None:
    """Halving dt divides the RK4 error vs a tight reference by ~16 (tumbling, thrusting)."""
    af = airframe()
    arr = AirframeArrays.from_airframes([af])
    rot = np.array([[3.0, 2.5, 4.0, 3.2]])
    x0 = initial_state([0, 0, 0], [1.0, 0.0, -0.5], quat_from_euler(0.5, -0.3, 0.8),
                       [1.5, -2.0, 1.0])
    T = 1.0
    ref = solve_ivp(lambda _t, x: rhs1(x, rot[0], af), (0.0, T), x0, method="DOP853",
                    rtol=1e-12, atol=1e-12).y[:, -1]
    errs = []
    for dt in (0.02, 0.01, 0.005):
        X1, _ = step_n(x0[None, :].copy(), rot, rot, dt, round(T / dt), arr)
        errs.append(np.max(np.abs(X1[0] - ref)))
    assert errs[-1] > 1e-10  # well above the reference's own error
    for e1, e2 in zip(errs, errs[1:], strict=False):
        assert 12.0 < e1 / e2 < 20.0, errs


def test_quaternion_stays_unit() -> None:
    """rk4_step renormalises q even with large rates and a large step."""
    arr = AirframeArrays.from_airframes([airframe()])
    X = initial_state([0, 0, 0], [0, 0, 0], [1.0, 0.2, -0.3, 0.1], [30.0, -20.0, 45.0])[None, :]
    rot = np.array([[1.0, 7.0, 0.5, 3.0]])
    for _ in range(50):
        X, _ = step_n(X, rot, rot, 0.01, 1, arr)
        assert np.linalg.norm(X[0, 6:10]) == pytest.approx(1.0, abs=1e-15)


def test_frozen_aircraft_do_not_move() -> None:
    """frozen aircraft keep their state exactly; the others still integrate."""
    arr = AirframeArrays.from_airframes([airframe(), airframe()])
    X = np.array([initial_state([0, 0, 5.0], [1.0, 0, 0], [1, 0, 0, 0], [0.2, 0.1, 0.0])] * 2)
    cmd = np.full((2, 4), 2.0)
    X1, motor = step_n(X.copy(), cmd.copy(), cmd, 0.001, 100, arr,
                       frozen=np.array([True, False]))
    assert np.array_equal(X1[0], X[0])
    assert not np.allclose(X1[1], X[1])
    assert np.array_equal(motor[1], cmd[1])  # no lag: produced thrust is the command


def test_motor_lag_first_order() -> None:
    """Motor time constant 0.02 s: a step command is followed as 1 - exp(-t/0.02).

    The body sees the lagged thrust: vz(t) = (4c/m)(t - tau(1 - exp(-t/tau))) with g = 0.
    """
    tau_m, c, m = 0.02, 5.0, 1.2
    arr = AirframeArrays.from_airframes([airframe(mass=m, model="realistic", tau_m=tau_m)])
    X = initial_state([0, 0, 0], [0, 0, 0], [1, 0, 0, 0], [0, 0, 0])[None, :]
    motor = np.zeros((1, 4))
    cmd = np.full((1, 4), c)
    dt = 1e-3
    t = 0.0
    for n in (5, 15, 30, 50, 100):
        X, motor = step_n(X, motor, cmd, dt, n, arr, g=0.0)
        t += n * dt
        want = c * (1.0 - math.exp(-t / tau_m))
        assert np.allclose(motor[0], want, rtol=0, atol=1e-6 * c)
        vz = 4 * c / m * (t - tau_m * (1.0 - math.exp(-t / tau_m)))
        assert X[0, 5] == pytest.approx(vz, rel=1e-6)
