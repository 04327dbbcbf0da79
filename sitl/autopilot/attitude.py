"""The attitude stage: attitude error -> body-rate setpoint (PX4's AttitudeControl idea).

Moved here from ``ground/control/flyable.py``; the ground's flyable controller and the
onboard autopilot call the same code. The desired attitude ``qd`` is split into a reduced
attitude (the shortest rotation aligning the thrust axis R1(q) e3 with R1(qd) e3) and a yaw
rotation about the new thrust axis weighted by ``yaw_weight`` <= 1, so tilt is corrected
first. The rate setpoint is ``P * 2 sign(qe0) qe_bar`` with ``qe = conj(q) (x) q_cmd``; for
yaw_weight = 1 this is ``-P 2 sign(z0) zbar`` with ``z = conj(qd) (x) q`` (51). A body-frame
feed-forward is added and every axis limited to ``rate_max`` (:func:`attitude_stage`).

Quaternions Hamilton, scalar first, body -> earth (ENU / FLU); rates body FLU, rad/s.
Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.model.quaternion import R1, cross, quat_conjugate, quat_multiply, quat_normalize

_JIT = {"cache": True}


@njit(**_JIT)
def _shortest_arc(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit quaternion of the smallest rotation taking unit vector u to unit vector v."""
    c = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    if c < -1.0 + 1e-9:
        # Opposite: any axis orthogonal to u; pick the one from the smallest component.
        ax = np.array([0.0, -u[2], u[1]]) if abs(u[0]) < 0.9 else np.array([-u[2], 0.0, u[0]])
        ax = ax / math.sqrt(ax[0] ** 2 + ax[1] ** 2 + ax[2] ** 2)
        return np.array([0.0, ax[0], ax[1], ax[2]])
    w = cross(u, v)
    return quat_normalize(np.array([1.0 + c, w[0], w[1], w[2]]))


@njit(**_JIT)
def attitude_rate_setpoint(
    q: np.ndarray, qd: np.ndarray, P: np.ndarray, yaw_weight: float
) -> np.ndarray:
    """Body-rate setpoint [rad/s] of the attitude loop (module docstring), no feed-forward,
    not limited. ``P``: (roll, pitch, yaw) gains [1/s]; ``yaw_weight`` in (0, 1]."""
    Rq = R1(q)
    Rd = R1(qd)
    ez = np.array([Rq[0, 2], Rq[1, 2], Rq[2, 2]])
    ezd = np.array([Rd[0, 2], Rd[1, 2], Rd[2, 2]])
    q_red = quat_multiply(_shortest_arc(ez, ezd), q)  # thrust axis aligned, yaw kept
    q_mix = quat_multiply(quat_conjugate(q_red), qd)  # remaining rotation: about body z
    if q_mix[0] < 0.0:
        q_mix = -q_mix
    w = min(1.0, max(-1.0, q_mix[0]))
    z = min(1.0, max(-1.0, q_mix[3]))
    yaw_rot = np.array([math.cos(yaw_weight * math.acos(w)), 0.0, 0.0,
                        math.sin(yaw_weight * math.asin(z))])
    q_cmd = quat_multiply(q_red, yaw_rot)
    qe = quat_multiply(quat_conjugate(q), q_cmd)
    s = 2.0 if qe[0] >= 0.0 else -2.0
    return np.array([P[0] * s * qe[1], P[1] * s * qe[2], P[2] * s * qe[3]])


@njit(**_JIT)
def attitude_stage(
    q: np.ndarray, qd: np.ndarray, P: np.ndarray, yaw_weight: float, ff_body: np.ndarray,
    rate_max: np.ndarray,
) -> np.ndarray:
    """The attitude stage: ``attitude_rate_setpoint(q, qd, P, yaw_weight) + ff_body``, each
    axis then limited to ``[-rate_max, rate_max]`` [rad/s]. ``ff_body``: a body-frame rate
    feed-forward [rad/s] (the ground: R1(z)^T vartheta; the autopilot: the yaw-rate
    feed-forward R1(q)^T e3 yawrate). Returns a new array."""
    rate_sp = attitude_rate_setpoint(q, qd, P, yaw_weight) + ff_body
    for k in range(3):
        rate_sp[k] = min(rate_max[k], max(-rate_max[k], rate_sp[k]))
    return rate_sp


__all__ = ["attitude_rate_setpoint", "attitude_stage"]
