"""Unit-quaternion and rotation helpers in the paper's conventions.

Quaternions are Hamilton, scalar first: ``q = [q0, q1, q2, q3]``. ``R1(q)`` of (2) maps
body-frame vectors to the earth frame (z up). Euler angles are the paper's roll ``phi``,
pitch ``theta``, yaw ``psi`` with ``R1 = Rz(psi) Ry(theta) Rx(phi)`` as in (5).

All functions are numba-compiled so the controller and the integrators can call them
without leaving machine code; they are ordinary callables from Python too.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "inline": "always"}


@njit(**_JIT)
def skew(x: np.ndarray) -> np.ndarray:
    """S(x) of (1): S(x) y = x cross y."""
    return np.array(
        [[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]]
    )


@njit(**_JIT)
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


@njit(**_JIT)
def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q."""
    return np.array(
        [
            p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
            p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
            p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
            p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
        ]
    )


@njit(**_JIT)
def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


@njit(**_JIT)
def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q / n


@njit(**_JIT)
def R1(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of (2), body -> earth: (q0^2 - |qbar|^2) I + 2 qbar qbar^T + 2 q0 S(qbar)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    s = q0 * q0 - q1 * q1 - q2 * q2 - q3 * q3
    return np.array(
        [
            [s + 2 * q1 * q1, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2)],
            [2 * (q1 * q2 + q0 * q3), s + 2 * q2 * q2, 2 * (q2 * q3 - q0 * q1)],
            [2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), s + 2 * q3 * q3],
        ]
    )


@njit(**_JIT)
def R2(q: np.ndarray) -> np.ndarray:
    """Kinematic matrix of (2): qdot = R2(q) omega = 0.5 q (x) [0, omega]."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    return 0.5 * np.array(
        [
            [-q1, -q2, -q3],
            [q0, -q3, q2],
            [q3, q0, -q1],
            [-q2, q1, q0],
        ]
    )


@njit(**_JIT)
def quat_from_euler(phi: float, theta: float, psi: float) -> np.ndarray:
    """Unit quaternion of roll/pitch/yaw by (4)."""
    cf, sf = math.cos(0.5 * phi), math.sin(0.5 * phi)
    ct, st = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cp, sp = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return np.array(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ]
    )


@njit(**_JIT)
def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """Principal roll in (-pi, pi], pitch in [-pi/2, pi/2], yaw in (-pi, pi] of R1(q) = (5)."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    phi = math.atan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    s = 2.0 * (q0 * q2 - q3 * q1)
    s = min(1.0, max(-1.0, s))
    theta = math.asin(s)
    psi = math.atan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return np.array([phi, theta, psi])


@njit(**_JIT)
def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """Matrix of (49) mapping Euler-angle rates to body rates: omega = W(phi, theta) eta2dot."""
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(theta), math.cos(theta)
    return np.array([[1.0, 0.0, -st], [0.0, cf, ct * sf], [0.0, -sf, ct * cf]])


def attitude_error_angle(q: np.ndarray, q_ref: np.ndarray) -> float:
    """Rotation angle (rad, in [0, pi]) between two attitudes, sign-of-quaternion invariant."""
    d = abs(float(np.dot(q, q_ref)))
    return 2.0 * math.acos(min(1.0, d))


@njit(**_JIT)
def matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A @ x for small dense A, without a BLAS call (numba's @ calls BLAS: slow at 3x3)."""
    out = np.zeros(A.shape[0])
    for r in range(A.shape[0]):
        s = 0.0
        for c in range(A.shape[1]):
            s += A[r, c] * x[c]
        out[r] = s
    return out


@njit(**_JIT)
def matTvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A.T @ x for small dense A, without a BLAS call."""
    out = np.zeros(A.shape[1])
    for c in range(A.shape[1]):
        s = 0.0
        for r in range(A.shape[0]):
            s += A[r, c] * x[r]
        out[c] = s
    return out
