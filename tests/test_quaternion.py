"""Tests for sitl.model.quaternion: R1, R2 of (2), (4), (5), the kinematics of (1), Euler rates."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from sitl.model.quaternion import (
    R1,
    R2,
    attitude_error_angle,
    cross,
    euler_from_quat,
    euler_rate_matrix,
    matTvec,
    matvec,
    quat_conjugate,
    quat_from_euler,
    quat_multiply,
    quat_normalize,
    skew,
)

RNG = np.random.default_rng(20240611)
comp = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
vec = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)


def random_unit_quats(n: int) -> np.ndarray:
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quat_exp(v: np.ndarray) -> np.ndarray:
    """exp([0, v]) = [cos|v|, sin|v| v/|v|]."""
    a = float(np.linalg.norm(v))
    if a == 0.0:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[math.cos(a)], math.sin(a) * v / a])


def R_paper_5(phi: float, theta: float, psi: float) -> np.ndarray:
    """(5) written out term by term."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, s_t = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cp * ct, -sp * cf + sf * s_t * cp, sp * sf + s_t * cp * cf],
            [sp * ct, cp * cf + sf * s_t * sp, -cp * sf + s_t * sp * cf],
            [-s_t, sf * ct, cf * ct],
        ]
    )


# --------------------------------------------------------------------------- basic algebra


@settings(max_examples=100, deadline=None)
@given(st.lists(vec, min_size=3, max_size=3), st.lists(vec, min_size=3, max_size=3))
def test_skew_cross_numpy(x: list[float], y: list[float]) -> None:
    """S(x) y = x cross y (notation of (1))."""
    x, y = np.array(x), np.array(y)
    ref = np.cross(x, y)
    tol = 1e-12 * (1.0 + np.linalg.norm(x) * np.linalg.norm(y))
    assert np.allclose(skew(x) @ y, ref, rtol=0, atol=tol)
    assert np.allclose(cross(x, y), ref, rtol=0, atol=tol)
    assert np.array_equal(skew(x), -skew(x).T)


def test_matvec_matTvec() -> None:
    """matvec = A @ x and matTvec = A.T @ x, also for non-square A."""
    for shape in [(3, 3), (4, 3), (3, 4)]:
        A = RNG.normal(size=shape)
        x = RNG.normal(size=shape[1])
        y = RNG.normal(size=shape[0])
        assert np.allclose(matvec(A, x), A @ x, rtol=1e-14, atol=1e-14)
        assert np.allclose(matTvec(A, y), A.T @ y, rtol=1e-14, atol=1e-14)


def test_quat_multiply_hamilton() -> None:
    """Hamilton product: i j = k, j k = i, k i = j, i^2 = -1, associative, conj reverses."""
    one, i, j, k = np.eye(4)
    assert np.array_equal(quat_multiply(i, j), k)
    assert np.array_equal(quat_multiply(j, k), i)
    assert np.array_equal(quat_multiply(k, i), j)
    assert np.array_equal(quat_multiply(j, i), -k)
    assert np.array_equal(quat_multiply(i, i), -one)
    p, q, r = random_unit_quats(3)
    assert np.allclose(quat_multiply(quat_multiply(p, q), r),
                       quat_multiply(p, quat_multiply(q, r)), atol=1e-15)
    assert np.allclose(quat_conjugate(quat_multiply(p, q)),
                       quat_multiply(quat_conjugate(q), quat_conjugate(p)), atol=1e-15)
    assert np.allclose(quat_multiply(q, quat_conjugate(q)), one, atol=1e-15)
    v = RNG.normal(size=4) * 3.0
    assert np.linalg.norm(quat_normalize(v)) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(quat_normalize(v) * np.linalg.norm(v), v, atol=1e-14)


# --------------------------------------------------------------------------- R1 of (2)


@settings(max_examples=200, deadline=None)
@given(comp, comp, comp, comp)
def test_R1_orthonormal(a: float, b: float, c: float, d: float) -> None:
    """(2): R1(q) is a rotation (R^T R = I, det 1) for unit q; R1(q) = R1(-q)."""
    q = np.array([a, b, c, d])
    assume(np.linalg.norm(q) > 1e-3)
    q = q / np.linalg.norm(q)
    R = R1(q)
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    assert np.allclose(R1(-q), R, atol=0.0)


def test_R1_formula_and_convention() -> None:
    """(2) written as (q0^2 - |qbar|^2) I + 2 qbar qbar^T + 2 q0 S(qbar); body -> earth."""
    for q in random_unit_quats(20):
        qb = q[1:]
        ref = (q[0] ** 2 - qb @ qb) * np.eye(3) + 2 * np.outer(qb, qb) + 2 * q[0] * skew(qb)
        assert np.allclose(R1(q), ref, atol=1e-15)
        # R1(q) v equals the vector part of q (x) [0, v] (x) q*
        v = RNG.normal(size=3)
        rot = quat_multiply(quat_multiply(q, np.concatenate([[0.0], v])), quat_conjugate(q))
        assert np.allclose(R1(q) @ v, rot[1:], atol=1e-14)
    # +90 deg yaw maps body x to earth y
    qz = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    assert np.allclose(R1(qz) @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def test_R1_homomorphism() -> None:
    """R1(p (x) q) = R1(p) R1(q)."""
    qs = random_unit_quats(40)
    for p, q in zip(qs[::2], qs[1::2], strict=True):
        assert np.allclose(R1(quat_multiply(p, q)), R1(p) @ R1(q), atol=1e-14)


# --------------------------------------------------------------------------- (4), (5)


def test_quat_from_euler_matches_R_paper_5() -> None:
    """R1(q(eta2)) with q of (4) equals (5), including outside the principal range."""
    eta = RNG.uniform(-2 * math.pi, 2 * math.pi, size=(100, 3))
    for phi, theta, psi in eta:
        q = quat_from_euler(phi, theta, psi)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        assert np.allclose(R1(q), R_paper_5(phi, theta, psi), atol=1e-14)


def test_quat_from_euler_4_explicit() -> None:
    """(4) componentwise at one point, and q(eta2) = -q(eta2 - 2 pi) (remark after (19))."""
    phi, theta, psi = 0.3, -0.7, 2.1
    c = [math.cos(0.5 * v) for v in (phi, theta, psi)]
    s = [math.sin(0.5 * v) for v in (phi, theta, psi)]
    ref = np.array(
        [
            c[0] * c[1] * c[2] + s[0] * s[1] * s[2],
            s[0] * c[1] * c[2] - c[0] * s[1] * s[2],
            c[0] * s[1] * c[2] + s[0] * c[1] * s[2],
            c[0] * c[1] * s[2] - s[0] * s[1] * c[2],
        ]
    )
    assert np.allclose(quat_from_euler(phi, theta, psi), ref, atol=1e-16)
    shifted = quat_from_euler(phi - 2 * math.pi, theta, psi)
    assert np.allclose(shifted, -ref, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-math.pi + 1e-9, max_value=math.pi),
       st.floats(min_value=-math.pi / 2 + 1e-3, max_value=math.pi / 2 - 1e-3),
       st.floats(min_value=-math.pi + 1e-9, max_value=math.pi))
def test_euler_round_trip(phi: float, theta: float, psi: float) -> None:
    """euler_from_quat inverts quat_from_euler on the principal range, for q and -q."""
    q = quat_from_euler(phi, theta, psi)
    for qq in (q, -q):
        eta = euler_from_quat(qq)
        # compare angles modulo 2 pi (pi and -pi are the same roll/yaw)
        for got, want in zip(eta, (phi, theta, psi), strict=True):
            assert abs(math.remainder(got - want, 2 * math.pi)) < 1e-9
        assert -math.pi <= eta[0] <= math.pi and -math.pi <= eta[2] <= math.pi
        assert abs(eta[1]) <= math.pi / 2


def test_euler_from_quat_principal_triple() -> None:
    """Aircraft 1's triple (120, -120, 30) deg maps to the principal (-60, -60, -150) deg."""
    q = quat_from_euler(*np.radians([120.0, -120.0, 30.0]))
    eta = np.degrees(euler_from_quat(q))
    assert np.allclose(eta, [-60.0, -60.0, -150.0], atol=1e-9)
    assert np.allclose(R1(quat_from_euler(*np.radians(eta))), R1(q), atol=1e-14)


# --------------------------------------------------------------------------- R2 of (2), kinematics


def test_R2_properties() -> None:
    """(2): R2(q) w = 0.5 q (x) [0, w]; R2^T R2 = I/4; R2(q)^T q = 0."""
    for q in random_unit_quats(30):
        w = RNG.normal(size=3) * 2.0
        ref = 0.5 * quat_multiply(q, np.concatenate([[0.0], w]))
        assert np.allclose(R2(q) @ w, ref, atol=1e-15)
        assert np.allclose(R2(q).T @ R2(q), 0.25 * np.eye(3), atol=1e-15)
        assert np.allclose(R2(q).T @ q, 0.0, atol=1e-15)


@pytest.mark.parametrize("w", [[0.3, -1.2, 2.0], [0.0, 0.0, 5.0], [-4.0, 0.5, 0.1]])
def test_quaternion_kinematics_constant_rate(w: list[float]) -> None:
    """(1): qdot = R2(q) w with constant body rate gives q(T) = q(0) (x) exp(w T / 2)."""
    w = np.array(w)
    q0 = random_unit_quats(1)[0]
    T = 3.0
    sol = solve_ivp(lambda _t, q: R2(q) @ w, (0.0, T), q0, method="DOP853",
                    rtol=1e-12, atol=1e-13)
    assert sol.success
    want = quat_multiply(q0, quat_exp(0.5 * T * w))
    assert np.allclose(sol.y[:, -1], want, atol=1e-9)
    # the body rate is body-frame: R1(q(T)) = R1(q0) exp(S(w) T), not exp(S(w) T) R1(q0)
    assert not np.allclose(want, quat_multiply(quat_exp(0.5 * T * w), q0), atol=1e-3)


def test_euler_rate_matrix_body_rates() -> None:
    """omega = W(phi, theta) eta2dot satisfies S(omega) = R1^T dR1/dt for a smooth eta2(t)."""

    def eta2(t: float) -> np.ndarray:
        return np.array([0.4 + 1.1 * math.sin(1.3 * t), -0.3 + 0.9 * math.sin(0.7 * t + 1.0),
                         2.0 * t - 0.5 * math.cos(t)])

    def eta2dot(t: float) -> np.ndarray:
        return np.array([1.1 * 1.3 * math.cos(1.3 * t), 0.9 * 0.7 * math.cos(0.7 * t + 1.0),
                         2.0 + 0.5 * math.sin(t)])

    h = 1e-5
    for t in np.linspace(0.0, 6.0, 13):
        R = R1(quat_from_euler(*eta2(t)))
        dR = (R1(quat_from_euler(*eta2(t + h))) - R1(quat_from_euler(*eta2(t - h)))) / (2 * h)
        Sw = R.T @ dR
        phi, theta, _ = eta2(t)
        w = euler_rate_matrix(phi, theta) @ eta2dot(t)
        assert np.allclose(Sw, skew(w), atol=1e-8)


# --------------------------------------------------------------------------- attitude error


def test_attitude_error_angle_known_cases() -> None:
    """Rotation angle between attitudes, in [0, pi], invariant to the quaternion's sign."""
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    qz90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    assert attitude_error_angle(qz90, ident) == pytest.approx(math.pi / 2, abs=1e-12)
    assert attitude_error_angle(-qz90, ident) == pytest.approx(math.pi / 2, abs=1e-12)
    assert attitude_error_angle(qz90, -ident) == pytest.approx(math.pi / 2, abs=1e-12)
    assert attitude_error_angle(ident, -ident) == 0.0
    assert attitude_error_angle(np.array([0.0, 1.0, 0.0, 0.0]), ident) == pytest.approx(
        math.pi, abs=1e-12)
    # the 2 pi branch: phi and phi - 2 pi give the same attitude
    q = quat_from_euler(0.3, 0.2, 0.1)
    assert attitude_error_angle(quat_from_euler(0.3 - 2 * math.pi, 0.2, 0.1), q) < 1e-7


def test_attitude_error_angle_matches_rotation() -> None:
    """The angle equals that of R1(q_ref)^T R1(q), from its trace."""
    qs = random_unit_quats(40)
    for q, r in zip(qs[::2], qs[1::2], strict=True):
        M = R1(r).T @ R1(q)
        ang = math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(M) - 1.0))))
        assert attitude_error_angle(q, r) == pytest.approx(ang, abs=1e-7)
