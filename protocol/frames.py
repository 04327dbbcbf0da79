"""Frame conversions between the paper's frames and MAVLink's.

Paper (simulation) frames: earth ``x, y, z`` with z up, read as ENU (x East, y North,
z Up); body FLU (x forward, y left, z up); quaternions Hamilton, scalar first, body ->
earth (``R1`` of (2)). MAVLink frames: earth NED (x North, y East, z Down), body FRD
(x forward, y right, z down), quaternion ``[w, x, y, z]`` body FRD -> earth NED.

    position / earth velocity / earth acceleration   ENU (e, n, u)  <->  NED (n, e, -u)
    body vectors (velocity, rates, specific force)    FLU (f, l, u)  <->  FRD (f, -l, -u)
    attitude     R_ned_frd = T_e R_enu_flu T_b   with T_e = [[0,1,0],[1,0,0],[0,0,-1]],
                 T_b = diag(1, -1, -1); as quaternions
                 q_ned_frd = (w + z, x + y, x - y, w - z) / sqrt(2)   (and back, the same map)
    Euler angles roll_ned = phi, pitch_ned = -theta, yaw_ned = pi/2 - psi (wrapped)

A level paper attitude with yaw 0 (nose East) is level in NED with heading 90 deg.

The array functions accept ``(..., 3)`` / ``(..., 4)`` arrays; :func:`state_to_mavlink`
is the scalar fast path of the airframe's per-step telemetry.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

S = 1.0 / math.sqrt(2.0)
T_EARTH = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # ENU <-> NED
T_BODY = np.diag([1.0, -1.0, -1.0])  # FLU <-> FRD

__all__ = [
    "enu_to_ned", "ned_to_enu", "flu_to_frd", "frd_to_flu", "quat_paper_to_ned",
    "quat_ned_to_paper", "euler_paper_to_ned", "euler_ned_to_paper", "quat_to_matrix",
    "euler_from_quat_ned", "state_to_mavlink", "state_from_odometry",
    "state_from_local_position", "states_from_odometry_rows", "odometry_fields_rows",
    "odometry_fields", "paper_state", "wrap_pi",
]


def enu_to_ned(v) -> np.ndarray:
    """Earth vectors (positions, velocities, accelerations) paper ENU -> NED."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the map is its own inverse


def flu_to_frd(v) -> np.ndarray:
    """Body vectors (velocity, body rates, specific force) FLU -> FRD."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


frd_to_flu = flu_to_frd


def quat_paper_to_ned(q) -> np.ndarray:
    """Attitude quaternion body FLU -> ENU  to  body FRD -> NED (both Hamilton, w first)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return S * np.stack([w + z, x + y, x - y, w - z], axis=-1)


quat_ned_to_paper = quat_paper_to_ned  # an involution as well


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (Hamilton, w first), body -> earth."""
    w, x, y, z = (float(c) for c in q)
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
    ])


def wrap_pi(a: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def euler_from_quat_ned(q) -> tuple[float, float, float]:
    """Roll, pitch, yaw (ZYX, aerospace) of a body FRD -> NED quaternion."""
    w, x, y, z = (float(c) for c in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def euler_paper_to_ned(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """Paper roll/pitch/yaw (ENU/FLU, (5)) -> MAVLink roll/pitch/yaw (NED/FRD)."""
    return phi, -theta, wrap_pi(0.5 * math.pi - psi)


def euler_ned_to_paper(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    return roll, -pitch, wrap_pi(0.5 * math.pi - yaw)


@njit(cache=True)
def odometry_fields(px: float, py: float, pz: float, vx: float, vy: float, vz: float,
                    w: float, qx: float, qy: float, qz: float, p: float, q: float,
                    r: float) -> tuple:
    """ODOMETRY's 13 fields in wire order (position NED; attitude FRD -> NED, normalised;
    body velocity FRD = R^T v; body rates FRD) of one paper 13-state. One source for the
    scalar path (:func:`state_to_mavlink` runs it as Python) and the compiled one
    (:func:`odometry_fields_rows`): the same operations, the same bits."""
    n = 1.0 / math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    w, qx, qy, qz = w * n, qx * n, qy * n, qz * n
    # body FLU velocity = R1(q)^T v_enu
    r00 = w * w + qx * qx - qy * qy - qz * qz
    r01 = 2.0 * (qx * qy - w * qz)
    r02 = 2.0 * (qx * qz + w * qy)
    r10 = 2.0 * (qx * qy + w * qz)
    r11 = w * w - qx * qx + qy * qy - qz * qz
    r12 = 2.0 * (qy * qz - w * qx)
    r20 = 2.0 * (qx * qz - w * qy)
    r21 = 2.0 * (qy * qz + w * qx)
    r22 = w * w - qx * qx - qy * qy + qz * qz
    bu = r00 * vx + r10 * vy + r20 * vz
    bv = r01 * vx + r11 * vy + r21 * vz
    bw = r02 * vx + r12 * vy + r22 * vz
    return (py, px, -pz, S * (w + qz), S * (qx + qy), S * (qx - qy), S * (w - qz),
            bu, -bv, -bw, p, -q, -r)


_odometry_fields = odometry_fields.py_func  # the scalar path: Python, no dispatch


def state_to_mavlink(x) -> tuple:
    """One paper 13-state (a sequence of floats) -> the MAVLink quantities, scalar code.

    Returns ``(pos_ned, q_ned_frd, vel_ned, vel_frd, rates_frd)``, each a tuple of floats.
    The quaternion is normalised; the body velocity is ``R^T v`` (:func:`odometry_fields`).
    """
    f = _odometry_fields(*x)
    return (f[0:3], f[3:7], (x[4], x[3], -x[5]), f[7:10], f[10:13])


@njit(cache=True)
def odometry_fields_rows(X: np.ndarray, out: np.ndarray) -> None:
    """:func:`odometry_fields` of many paper states in one compiled pass: ``X`` (n, 13),
    ``out`` (n, 13) gets each one's fields in wire order (x, y, z, q[4], vx, vy, vz,
    rollspeed, pitchspeed, yawspeed)."""
    for i in range(X.shape[0]):
        x = X[i]
        f = odometry_fields(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9],
                            x[10], x[11], x[12])
        o = out[i]
        for j in range(13):
            o[j] = f[j]


@njit(cache=True)
def paper_state(x: float, y: float, z: float, a: float, b: float, c: float, d: float,
                u: float, v: float, wz: float, p: float, q: float, r: float) -> tuple:
    """The paper 13-state of ODOMETRY's fields in wire order (frame LOCAL_NED, child frame
    BODY_FRD): the inverse of :func:`odometry_fields` up to the quaternion's
    normalisation. One source for the scalar path (:func:`state_from_odometry`) and the
    compiled one (:func:`states_from_odometry_rows`)."""
    w, qx, qy, qz = S * (a + d), S * (b + c), S * (b - c), S * (a - d)  # quat_ned_to_paper
    n = 1.0 / math.sqrt(w * w + qx * qx + qy * qy + qz * qz)
    w, qx, qy, qz = w * n, qx * n, qy * n, qz * n
    v_, wz = -v, -wz  # FRD -> FLU
    # earth velocity = R1(q) v_body
    return (y, x, -z,
            (w * w + qx * qx - qy * qy - qz * qz) * u + 2.0 * (qx * qy - w * qz) * v_
            + 2.0 * (qx * qz + w * qy) * wz,
            2.0 * (qx * qy + w * qz) * u + (w * w - qx * qx + qy * qy - qz * qz) * v_
            + 2.0 * (qy * qz - w * qx) * wz,
            2.0 * (qx * qz - w * qy) * u + 2.0 * (qy * qz + w * qx) * v_
            + (w * w - qx * qx - qy * qy + qz * qz) * wz,
            w, qx, qy, qz, p, -q, -r)


_paper_state = paper_state.py_func  # the scalar path: Python, no dispatch


def state_from_odometry(pos_ned, q_ned_frd, vel_frd, rates_frd) -> np.ndarray:
    """Paper 13-state from ODOMETRY's fields (frame LOCAL_NED, child frame BODY_FRD).

    Scalar code (it runs for every aircraft at every control step on the ground side):
    :func:`paper_state`.
    """
    return np.array(_paper_state(*pos_ned, *q_ned_frd, *vel_frd, *rates_frd), dtype=float)


@njit(cache=True)
def states_from_odometry_rows(F: np.ndarray, out: np.ndarray) -> None:
    """:func:`paper_state` of many ODOMETRY messages in one compiled pass: ``F`` (n, 13)
    holds each message's fields in wire order (x, y, z, q[4], vx, vy, vz, rollspeed,
    pitchspeed, yawspeed), ``out`` (n, 13) gets the paper states."""
    for i in range(F.shape[0]):
        f = F[i]
        x = paper_state(f[0], f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], f[9], f[10],
                        f[11], f[12])
        o = out[i]
        for j in range(13):
            o[j] = x[j]


def state_from_local_position(pos_ned, vel_ned, q_ned_frd, rates_frd) -> np.ndarray:
    """Paper 13-state from LOCAL_POSITION_NED (position and earth velocity, NED) and
    ATTITUDE_QUATERNION (attitude NED -> FRD, body rates FRD): the telemetry every stock
    autopilot streams (PX4 and ArduPilot alike), where ours sends ODOMETRY."""
    x = state_from_odometry(pos_ned, q_ned_frd, (0.0, 0.0, 0.0), rates_frd)
    x[3], x[4], x[5] = vel_ned[1], vel_ned[0], -vel_ned[2]
    return x
