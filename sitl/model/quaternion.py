"""Unit-quaternion and rotation helpers in the paper's conventions.

Quaternions are Hamilton, scalar first: ``q = [q0, q1, q2, q3]``. ``R1(q)`` of (2) maps
body-frame vectors to the earth frame (z up). Euler angles are the paper's roll ``phi``,
pitch ``theta``, yaw ``psi`` with ``R1 = Rz(psi) Ry(theta) Rx(phi)`` as in (5).

All functions are numba-compiled so the controller and the integrators can call them
without leaving machine code; they are ordinary callables from Python too.

The ``*_t`` forms take and return tuples (or anything indexable) with the same arithmetic
in the same order: a tuple lives on the stack, while every small numpy array a kernel makes
is a heap allocation (~0.1-0.2 us each on the 2-core VM, more than the arithmetic of a
3-vector). The controller's per-step stages use them; the array forms wrap them.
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


V3 = tuple[float, float, float]
Q4 = tuple[float, float, float, float]
#: a 3x3 matrix as a row-major 9-tuple
M9 = tuple[float, float, float, float, float, float, float, float, float]


@njit(**_JIT)
def cross_t(a, b) -> V3:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit(**_JIT)
def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array(cross_t(a, b))


@njit(**_JIT)
def quat_multiply_t(p, q) -> Q4:
    """Hamilton product p (x) q."""
    return (
        p[0] * q[0] - p[1] * q[1] - p[2] * q[2] - p[3] * q[3],
        p[0] * q[1] + p[1] * q[0] + p[2] * q[3] - p[3] * q[2],
        p[0] * q[2] - p[1] * q[3] + p[2] * q[0] + p[3] * q[1],
        p[0] * q[3] + p[1] * q[2] - p[2] * q[1] + p[3] * q[0],
    )


@njit(**_JIT)
def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q."""
    return np.array(quat_multiply_t(p, q))


@njit(**_JIT)
def quat_conjugate_t(q) -> Q4:
    return (q[0], -q[1], -q[2], -q[3])


@njit(**_JIT)
def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return np.array(quat_conjugate_t(q))


@njit(**_JIT)
def quat_normalize_t(q) -> Q4:
    """:func:`quat_normalize` of a tuple."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


@njit(**_JIT)
def quat_normalize(q: np.ndarray) -> np.ndarray:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q / n


@njit(**_JIT)
def R1(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of (2), body -> earth: (q0^2 - |qbar|^2) I + 2 qbar qbar^T + 2 q0 S(qbar)."""
    r = R1_t(q)
    return np.array([[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]])


@njit(**_JIT)
def R1_t(q) -> M9:
    """:func:`R1` as a row-major 9-tuple."""
    q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
    s = q0 * q0 - q1 * q1 - q2 * q2 - q3 * q3
    return (s + 2 * q1 * q1, 2 * (q1 * q2 - q0 * q3), 2 * (q1 * q3 + q0 * q2),
            2 * (q1 * q2 + q0 * q3), s + 2 * q2 * q2, 2 * (q2 * q3 - q0 * q1),
            2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1), s + 2 * q3 * q3)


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
    return np.array(quat_from_euler_t(phi, theta, psi))


@njit(**_JIT)
def quat_from_euler_t(phi: float, theta: float, psi: float) -> Q4:
    """:func:`quat_from_euler` as a tuple."""
    cf, sf = math.cos(0.5 * phi), math.sin(0.5 * phi)
    ct, st = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cp, sp = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (cf * ct * cp + sf * st * sp, sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp, cf * ct * sp - sf * st * cp)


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


@njit(**_JIT)
def matvec_t(A, x) -> V3:
    """:func:`matvec` of a row-major 9-tuple (or a flat (9,) array) and a 3-vector: the
    same sums in the same order (from 0.0, as the loop)."""
    return (0.0 + A[0] * x[0] + A[1] * x[1] + A[2] * x[2],
            0.0 + A[3] * x[0] + A[4] * x[1] + A[5] * x[2],
            0.0 + A[6] * x[0] + A[7] * x[1] + A[8] * x[2])


@njit(**_JIT)
def matTvec_t(A, x) -> V3:
    """:func:`matTvec` of a row-major 9-tuple and a 3-vector, the loop's order."""
    return (0.0 + A[0] * x[0] + A[3] * x[1] + A[6] * x[2],
            0.0 + A[1] * x[0] + A[4] * x[1] + A[7] * x[2],
            0.0 + A[2] * x[0] + A[5] * x[1] + A[8] * x[2])


@njit(**_JIT)
def m9(A: np.ndarray) -> M9:
    """A (3, 3) array as a row-major 9-tuple."""
    return (A[0, 0], A[0, 1], A[0, 2], A[1, 0], A[1, 1], A[1, 2], A[2, 0], A[2, 1], A[2, 2])
