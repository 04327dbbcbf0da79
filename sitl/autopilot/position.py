"""The position stage: position P -> velocity PID -> acceleration -> thrust vector ->
attitude setpoint (the structure of PX4's PositionControl and ControlMath, in the paper's
frames and physical units).

Earth ENU (z up), body FLU, quaternions Hamilton scalar-first body -> earth; thrust
normalised by 4 f_max (PX4's normalised thrust, with the hover thrust m g / (4 f_max) taken
from the model, not estimated). NaN in a setpoint component means "not set".

1. Velocity setpoint: ``v_sp = K_pos (p_sp - p) + v_ff`` where both are set, whichever is
   set otherwise; horizontally limited to MPC_XY_VEL_MAX (the position correction has
   priority over the feed-forward), vertically to [-MPC_Z_VEL_MAX_DN, MPC_Z_VEL_MAX_UP].
2. Velocity PID: ``a_sp = K_P (v_sp - v) + I - K_D dv/dt + a_ff`` (derivative on the
   measured velocity), whichever of the two is set, per axis.
3. Thrust direction from ``(a_x, a_y, g)`` (PX4: horizontal and vertical decoupled, so a
   vertical acceleration does not change the horizontal one), tilt limited to
   MPC_TILTMAX_AIR; collective ``m (a_z + g) / cos(tilt)`` normalised, at least
   MPC_THR_MIN; vertical thrust has priority up to MPC_THR_MAX keeping a horizontal margin
   MPC_THR_XY_MARG, the horizontal thrust gets what is left.
4. Anti-windup: the vertical integral stops while the thrust is at a limit in the error's
   direction; the horizontal one uses tracking anti-windup (the unproduced acceleration
   fed back with gain 2 / K_P); |I_z| <= g.
5. Attitude from the thrust direction and the yaw (:func:`bodyz_to_attitude`).

Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.autopilot.gains import (
    G_POS_P,
    G_THR_MAX,
    G_THR_MIN,
    G_THR_XY_MARG,
    G_TILT_MAX,
    G_VEL_D,
    G_VEL_I,
    G_VEL_MAX_DN,
    G_VEL_MAX_UP,
    G_VEL_MAX_XY,
    G_VEL_P,
)
from sitl.model.quaternion import cross

_JIT = {"cache": True}

# flags of the position stage (bits above the allocation's SAT_*)
AP_SAT_TILT = 16  # thrust axis tilt-limited
AP_SAT_THRUST = 32  # collective thrust limited (MPC_THR_MIN / MPC_THR_MAX)
AP_SAT_VEL = 128  # velocity setpoint limited (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN)
AP_SP_INVALID = 256  # an axis had no setpoint (held at zero velocity) or a bad setpoint


@njit(**_JIT)
def dcm_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (scalar first, q0 >= 0) of a rotation matrix (body -> earth)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s,
                      (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s,
                      (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s,
                      (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    if q[0] < 0.0:
        q = -q
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@njit(**_JIT)
def bodyz_to_attitude(bz: np.ndarray, yaw: float) -> np.ndarray:
    """The attitude whose body z axis is the unit vector ``bz`` (earth ENU) and whose
    heading is ``yaw`` (psi, from East counter-clockwise): body x is the intersection of
    the plane normal to ``bz`` with the vertical plane of the heading (PX4's
    bodyzToAttitude in ENU/FLU). Upside down (bz_z < 0) x is flipped, as PX4 does."""
    yc = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    bx = cross(yc, bz)
    if bz[2] < 0.0:
        bx = -bx
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    if n < 1e-9:
        # bz horizontal along the heading's y axis: any x orthogonal to bz (yaw undefined)
        bx = cross(np.array([0.0, 0.0, 1.0]), bz) if abs(bz[2]) < 0.9 else \
            cross(np.array([1.0, 0.0, 0.0]), bz)
        n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = bx / n
    by = cross(bz, bx)
    R = np.empty((3, 3))
    for i in range(3):
        R[i, 0] = bx[i]
        R[i, 1] = by[i]
        R[i, 2] = bz[i]
    return dcm_to_quat(R)


@njit(**_JIT)
def limit_tilt(bz: np.ndarray, tilt_max: float) -> tuple[np.ndarray, bool]:
    """``bz`` (unit) rotated towards e3 so that its angle from e3 is at most ``tilt_max``
    [rad]; True if it was limited."""
    c = min(1.0, max(-1.0, bz[2]))
    tilt = math.acos(c)
    if tilt <= tilt_max:
        return bz.copy(), False
    h = math.sqrt(bz[0] ** 2 + bz[1] ** 2)
    if h < 1e-12:  # straight down: any horizontal direction; keep x
        return np.array([math.sin(tilt_max), 0.0, math.cos(tilt_max)]), True
    s = math.sin(tilt_max) / h
    return np.array([bz[0] * s, bz[1] * s, math.cos(tilt_max)]), True


@njit(**_JIT)
def _limit_xy(v_pos: np.ndarray, v_ff: np.ndarray, vmax: float) -> tuple[np.ndarray, bool]:
    """``v_pos + s v_ff`` (horizontal 2-vectors) with the largest s in [0, 1] keeping its
    norm <= vmax; the position part alone scaled to vmax if it exceeds it already."""
    sx, sy = v_pos[0] + v_ff[0], v_pos[1] + v_ff[1]
    if sx * sx + sy * sy <= vmax * vmax:
        return np.array([sx, sy]), False
    np2 = v_pos[0] ** 2 + v_pos[1] ** 2
    if np2 >= vmax * vmax:
        k = vmax / math.sqrt(np2)
        return np.array([v_pos[0] * k, v_pos[1] * k]), True
    # |v_pos + s v_ff|^2 = vmax^2: a s^2 + b s + c = 0 with c < 0 < a: one root in (0, 1)
    a = v_ff[0] ** 2 + v_ff[1] ** 2
    b = 2.0 * (v_pos[0] * v_ff[0] + v_pos[1] * v_ff[1])
    c = np2 - vmax * vmax
    s = (-b + math.sqrt(b * b - 4.0 * a * c)) / (2.0 * a)
    return np.array([v_pos[0] + s * v_ff[0], v_pos[1] + s * v_ff[1]]), True


@njit(**_JIT)
def velocity_setpoint(
    pos: np.ndarray, pos_sp: np.ndarray, vel_ff: np.ndarray, G: np.ndarray
) -> tuple[np.ndarray, int]:
    """Step 1 of the module docstring: the velocity setpoint [m/s] (NaN where neither a
    position nor a velocity is set) and AP_SAT_VEL if it was limited."""
    v_pos = np.zeros(3)
    v_ff = np.zeros(3)
    v = np.empty(3)
    for k in range(3):
        have_p = np.isfinite(pos_sp[k])
        have_v = np.isfinite(vel_ff[k])
        if have_p:
            v_pos[k] = G[G_POS_P + k] * (pos_sp[k] - pos[k])
        if have_v:
            v_ff[k] = vel_ff[k]
        v[k] = v_pos[k] + v_ff[k] if (have_p or have_v) else np.nan
    flags = 0
    if np.isfinite(v[0]) and np.isfinite(v[1]):
        vxy, lim = _limit_xy(v_pos, v_ff, G[G_VEL_MAX_XY])
        v[0], v[1] = vxy[0], vxy[1]
        if lim:
            flags |= AP_SAT_VEL
    if np.isfinite(v[2]):
        vz = min(G[G_VEL_MAX_UP], max(-G[G_VEL_MAX_DN], v[2]))
        if vz != v[2]:
            flags |= AP_SAT_VEL
        v[2] = vz
    return v, flags


@njit(**_JIT)
def position_stage(
    x: np.ndarray, sp_pos: np.ndarray, sp_vel: np.ndarray, sp_acc: np.ndarray,
    G: np.ndarray, vel_int: np.ndarray, vel_prev: np.ndarray, have_prev: bool, dt: float,
    mass: float, g: float, f_max: float,
) -> tuple[np.ndarray, int]:
    """Steps 1-4 of the module docstring for one control step: the thrust vector (earth,
    normalised by 4 f_max) and flags. ``vel_int`` [m/s^2] is advanced in place. An axis
    with no position, velocity or acceleration set gets a zero velocity setpoint
    (AP_SP_INVALID)."""
    pos = x[0:3]
    vel = x[3:6]
    flags = 0
    v_sp, f = velocity_setpoint(pos, sp_pos, sp_vel, G)
    flags |= f
    acc = np.empty(3)
    e = np.empty(3)
    for k in range(3):
        if not np.isfinite(v_sp[k]) and not np.isfinite(sp_acc[k]):
            v_sp[k] = 0.0
            flags |= AP_SP_INVALID
        e[k] = v_sp[k] - vel[k]  # NaN where no velocity setpoint
        dv = (vel[k] - vel_prev[k]) / dt if have_prev else 0.0
        a_v = G[G_VEL_P + k] * e[k] + vel_int[k] - G[G_VEL_D + k] * dv
        if np.isfinite(sp_acc[k]):
            acc[k] = sp_acc[k] + a_v if np.isfinite(a_v) else sp_acc[k]
        else:
            acc[k] = a_v
    # thrust direction (decoupled: horizontal acceleration against g), tilt limit
    d = np.array([acc[0], acc[1], g])
    d = d / math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    bz, tilted = limit_tilt(d, G[G_TILT_MAX])
    if tilted:
        flags |= AP_SAT_TILT
    thr_min, thr_max = G[G_THR_MIN], G[G_THR_MAX]
    scale = mass / (4.0 * f_max)  # normalised thrust per m/s^2 of specific force
    t = scale * (acc[2] + g) / bz[2]
    if t < thr_min:
        t = thr_min
        flags |= AP_SAT_THRUST
    thr = t * bz
    # vertical priority with a horizontal margin, then what is left horizontally
    if (thr[2] <= thr_min and e[2] <= 0.0) or (thr[2] >= thr_max and e[2] >= 0.0):
        e[2] = 0.0
    hxy = math.sqrt(thr[0] ** 2 + thr[1] ** 2)
    marg = min(hxy, G[G_THR_XY_MARG])
    tz_max = math.sqrt(max(0.0, thr_max * thr_max - marg * marg))
    if thr[2] > tz_max:
        thr[2] = tz_max
        flags |= AP_SAT_THRUST
    rest = thr_max * thr_max - thr[2] * thr[2]
    txy_max = math.sqrt(rest) if rest > 0.0 else 0.0
    if hxy > txy_max:
        k = txy_max / hxy
        thr[0] *= k
        thr[1] *= k
        flags |= AP_SAT_THRUST
    # horizontal tracking anti-windup
    ax_p, ay_p = thr[0] / scale, thr[1] / scale
    if acc[0] ** 2 + acc[1] ** 2 > ax_p ** 2 + ay_p ** 2:
        arw = 2.0 / G[G_VEL_P]
        e[0] -= arw * (acc[0] - ax_p)
        e[1] -= arw * (acc[1] - ay_p)
    for k in range(3):
        if not np.isfinite(e[k]):
            e[k] = 0.0
        vel_int[k] += G[G_VEL_I + k] * e[k] * dt
    vel_int[2] = min(g, max(-g, vel_int[2]))
    return thr, flags


__all__ = ["AP_SAT_TILT", "AP_SAT_THRUST", "AP_SAT_VEL", "AP_SP_INVALID", "dcm_to_quat",
           "bodyz_to_attitude", "limit_tilt", "velocity_setpoint", "position_stage"]
