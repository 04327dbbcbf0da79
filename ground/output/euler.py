"""Euler angles of logged quaternions for the figures: the principal ZYX triple and the
continuous branch the paper's Fig. 3 shows.

Vectorised numpy (no numba). Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np

_TWO_PI = 2.0 * math.pi


def principal_euler(quats: np.ndarray) -> np.ndarray:
    """Principal ZYX (roll, pitch, yaw) of Hamilton scalar-first quaternions ``(..., 4)``.

    Same convention as :func:`sitl.model.quaternion.euler_from_quat` (``R1 = Rz Ry Rx``), but
    vectorised numpy so plotting does not need numba.
    """
    q = np.asarray(quats, dtype=float)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    phi = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    theta = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    psi = np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return np.stack([phi, theta, psi], axis=-1)


def _nearest_2pi(a: float, ref: float) -> float:
    """``a + 2*pi*n`` closest to ``ref``."""
    return a + _TWO_PI * round((ref - a) / _TWO_PI)


def continuous_euler(quats: np.ndarray, initial_euler_rad: np.ndarray | None) -> np.ndarray:
    """Euler angles ``(rows, 3)`` (roll, pitch, yaw; rad) for the plots.

    Convention: ZYX angles with ``R1 = Rz(psi) Ry(theta) Rx(phi)`` as in the paper's (5).
    Every attitude has two ZYX triples modulo 2*pi, the principal one ``(phi, theta, psi)``
    with ``|theta| <= pi/2`` and ``(phi + pi, pi - theta, psi + pi)``. The plots use the
    principal triple, except that a run whose ``initial_euler_rad`` is not principal
    (|theta0| > pi/2) starts on that branch and follows it continuously (at each sample the
    candidate nearest the previous one) until the pitch has passed closest to +-pi/2
    (within ~11 deg, ``|cos theta| < 0.2``), where both branches meet; from there on the
    principal triple is used. So aircraft 1 of the paper, started at (120, -120, 30) deg,
    shows its pitch going from -120 deg through -90 deg to 0, as the paper describes. Roll
    and yaw are wrapped into (-pi, pi]: an aircraft that tumbles shows jumps of 2 pi.
    """
    q = np.asarray(quats, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quats must have shape (rows, 4), got {q.shape}")
    rows = q.shape[0]
    if rows == 0:
        return np.empty((0, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    out = principal_euler(q)
    if initial_euler_rad is None:
        return out
    prev = np.asarray(initial_euler_rad, dtype=float).reshape(3).copy()
    pi = math.pi
    if abs(math.cos(prev[1])) > 0.0 and math.cos(prev[1]) >= 0.0:
        return out  # a principal initial triple: principal throughout
    last_cos = math.inf
    for i in range(rows):
        phi, theta, psi = out[i]
        if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
            continue
        c = abs(math.cos(theta))
        if c < 0.2 and c > last_cos:
            break  # closest to the lock was the previous sample: principal from here on
        last_cos = c
        best, best_d = None, math.inf
        for a, b, c in ((phi, theta, psi), (phi + pi, pi - theta, psi + pi)):
            a, b, c = (_nearest_2pi(a, prev[0]), _nearest_2pi(b, prev[1]),
                       _nearest_2pi(c, prev[2]))
            d = (a - prev[0]) ** 2 + (b - prev[1]) ** 2 + (c - prev[2]) ** 2
            if d < best_d:
                best, best_d = (a, b, c), d
        prev = np.asarray(best)
        out[i] = prev
    out[:, 0] = (out[:, 0] + pi) % _TWO_PI - pi
    out[:, 2] = (out[:, 2] + pi) % _TWO_PI - pi
    return out


__all__ = ["principal_euler", "continuous_euler"]
