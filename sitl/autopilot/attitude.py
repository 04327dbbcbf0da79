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

from sitl.model.quaternion import (
    R1_t,
    cross_t,
    quat_conjugate_t,
    quat_multiply_t,
    quat_normalize_t,
)

_JIT = {"cache": True}


@njit(**_JIT)
def _shortest_arc_t(u, v):
    """Unit quaternion (a tuple) of the smallest rotation taking unit vector u to unit
    vector v."""
    c = u[0] * v[0] + u[1] * v[1] + u[2] * v[2]
    if c < -1.0 + 1e-9:
        # Opposite: any axis orthogonal to u; pick the one from the smallest component.
        ax = (0.0, -u[2], u[1]) if abs(u[0]) < 0.9 else (-u[2], 0.0, u[0])
        n = math.sqrt(ax[0] ** 2 + ax[1] ** 2 + ax[2] ** 2)
        return (0.0, ax[0] / n, ax[1] / n, ax[2] / n)
    w = cross_t(u, v)
    return quat_normalize_t((1.0 + c, w[0], w[1], w[2]))


@njit(**_JIT)
def _shortest_arc(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit quaternion of the smallest rotation taking unit vector u to unit vector v."""
    return np.array(_shortest_arc_t(u, v))


@njit(**_JIT)
def attitude_rate_setpoint_t(q, qd, P: np.ndarray, yaw_weight: float):
    """:func:`attitude_rate_setpoint` as a tuple (the same arithmetic, no allocation)."""
    Rq = R1_t(q)
    Rd = R1_t(qd)
    ez = (Rq[2], Rq[5], Rq[8])
    ezd = (Rd[2], Rd[5], Rd[8])
    q_red = quat_multiply_t(_shortest_arc_t(ez, ezd), q)  # thrust axis aligned, yaw kept
    q_mix = quat_multiply_t(quat_conjugate_t(q_red), qd)  # remaining rotation: about body z
    if q_mix[0] < 0.0:
        q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
    w = min(1.0, max(-1.0, q_mix[0]))
    z = min(1.0, max(-1.0, q_mix[3]))
    yaw_rot = (math.cos(yaw_weight * math.acos(w)), 0.0, 0.0,
               math.sin(yaw_weight * math.asin(z)))
    q_cmd = quat_multiply_t(q_red, yaw_rot)
    qe = quat_multiply_t(quat_conjugate_t(q), q_cmd)
    s = 2.0 if qe[0] >= 0.0 else -2.0
    return (P[0] * s * qe[1], P[1] * s * qe[2], P[2] * s * qe[3])


@njit(**_JIT)
def attitude_rate_setpoint(
    q: np.ndarray, qd: np.ndarray, P: np.ndarray, yaw_weight: float
) -> np.ndarray:
    """Body-rate setpoint [rad/s] of the attitude loop (module docstring), no feed-forward,
    not limited. ``P``: (roll, pitch, yaw) gains [1/s]; ``yaw_weight`` in (0, 1]."""
    return np.array(attitude_rate_setpoint_t(q, qd, P, yaw_weight))


@njit(**_JIT)
def attitude_stage_t(q, qd, P: np.ndarray, yaw_weight: float, ff_body,
                     rate_max: np.ndarray):
    """:func:`attitude_stage` as a tuple."""
    r = attitude_rate_setpoint_t(q, qd, P, yaw_weight)
    return (min(rate_max[0], max(-rate_max[0], r[0] + ff_body[0])),
            min(rate_max[1], max(-rate_max[1], r[1] + ff_body[1])),
            min(rate_max[2], max(-rate_max[2], r[2] + ff_body[2])))


@njit(**_JIT)
def attitude_stage(
    q: np.ndarray, qd: np.ndarray, P: np.ndarray, yaw_weight: float, ff_body: np.ndarray,
    rate_max: np.ndarray,
) -> np.ndarray:
    """The attitude stage: ``attitude_rate_setpoint(q, qd, P, yaw_weight) + ff_body``, each
    axis then limited to ``[-rate_max, rate_max]`` [rad/s]. ``ff_body``: a body-frame rate
    feed-forward [rad/s] (the ground: R1(z)^T vartheta; the autopilot: the yaw-rate
    feed-forward R1(q)^T e3 yawrate). Returns a new array."""
    return np.array(attitude_stage_t(q, qd, P, yaw_weight, ff_body, rate_max))


__all__ = ["attitude_rate_setpoint", "attitude_rate_setpoint_t", "attitude_stage",
           "attitude_stage_t"]
