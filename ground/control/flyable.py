"""The flyable coordination controller: the paper's stage 1 with a bounded attitude stage.

The exact design's stage 2 cannot be flown at 250 Hz with rotors in [0, f_max]
(docs/errata.md, last section). This controller keeps stage 1 exactly — f_i (42), Omega_i
(35) with beta (31), alpha_q (44)-(45), (24) and its exact body rate vartheta (49) — and
replaces stage 2 with the cascade real autopilots use (PX4's multicopter attitude and rate
controllers are the model), each stage with a documented limit:

1. Attitude loop (:func:`attitude_rate_setpoint`). The desired attitude alpha_q is split
   into a reduced attitude (the shortest rotation that aligns the thrust axis R1(q) e3 with
   R1(alpha_q) e3) and a yaw rotation about the new thrust axis that is weighted by
   ``yaw_weight`` < 1, so tilt is corrected first. The body-rate setpoint is
   ``P * 2 sign(qe0) qe_bar`` with ``qe = conj(q) (x) q_mixed``; for yaw_weight = 1 this is
   ``-P 2 sign(z0) zbar`` with ``z = conj(alpha_q) (x) q`` (51). The feed-forward
   R1(z)^T vartheta (vartheta of (49) in the body frame) is added, then every axis is
   limited to ``rate_max``.
2. Rate loop: ``tau = omega x J omega + J (K_rate (omega_sp - omega) + a_ff)`` with the
   exact feed-forward angular acceleration a_ff = d/dt (R1(z)^T vartheta) limited to
   ``accel_ff_max`` per axis.
3. Allocation (67) with rotor limits [f_min, f_max] and thrust priority
   (:func:`allocate_thrust_priority`).

The barrier beta (31) is infinite for chi_ij <= a. A discrete controller with a real
attitude lag can land there (a reference jump such as (69)'s at t = 40 s moves every
velocity error at once and can drop chi_ij below a). Below ``chi_floor = a +
guard_fraction (b - a)`` beta is continued by its cubic Taylor polynomial at the floor (so
beta' is C^2, finite, and still grows as chi falls) and every such step is counted: the
collision guarantee of the paper is then no longer a theorem, only a strong repulsion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ground.control.exact import (
    D_ATT_ERR,
    D_V2,
    D_VT_B,
    D_VT_B_DOT,
    D_WBAR,
    D_WBAR_DOT,
    desired_attitude,
    error_quaternion,
)
from sitl.model.quaternion import (
    R1,
    cross,
    matTvec,
    matvec,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
)

if TYPE_CHECKING:  # params imports FlyableGains from here
    from ground.control.params import ControlParams

_JIT = {"cache": True}

# Saturation flags of one aircraft's allocation, a bit field.
SAT_COLLECTIVE = 1  # collective thrust outside [4 f_min, 4 f_max], clipped
SAT_ROLL_PITCH = 2  # roll/pitch torque scaled down
SAT_YAW = 4  # yaw torque scaled down
SAT_CLAMP = 8  # a rotor still had to be clamped


@dataclass(frozen=True)
class FlyableGains:
    """Attitude/rate gains for the paper's airframe (J = 1e-3 diag(5,5,9) kg m^2, m = 0.5 kg,
    L = 0.25 m, E_a = 0.05 m, f_max = 4 N per rotor).

    attitude_p: body-rate setpoint per rad of attitude error, (roll, pitch, yaw) [1/s]
    yaw_weight: weight of yaw relative to tilt in the attitude error, in (0, 1]
    rate_k: rate-loop bandwidth per axis [rad/s]: tau = J k (omega_sp - omega) + ...
    rate_max: body-rate setpoint limit per axis [rad/s]
    accel_ff_max: limit of the feed-forward angular acceleration per axis [rad/s^2]
    guard_fraction: finite guard of beta at chi = a + guard_fraction (b - a)
    """

    attitude_p: tuple[float, float, float] = (8.0, 8.0, 4.0)
    yaw_weight: float = 0.4
    rate_k: tuple[float, float, float] = (25.0, 25.0, 10.0)
    rate_max: tuple[float, float, float] = (10.0, 10.0, 5.0)
    accel_ff_max: float = 40.0
    guard_fraction: float = 0.05

    def arrays(self) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float]:
        return (np.asarray(self.attitude_p, float), float(self.yaw_weight),
                np.asarray(self.rate_k, float), np.asarray(self.rate_max, float),
                float(self.accel_ff_max))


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
    """Body-rate setpoint of the attitude loop (module docstring, step 1), no feed-forward."""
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
def allocate_thrust_priority(
    f: float, tau: np.ndarray, L: float, E: float, f_min: float, f_max: float
) -> tuple[np.ndarray, int]:
    """Rotor thrusts by (67) within [f_min, f_max], thrust first.

    The collective thrust is kept (clipped to [4 f_min, 4 f_max] only if outside); the
    roll/pitch torque is scaled by the largest factor in [0, 1] that keeps every rotor in
    range, then the yaw torque likewise; a final clamp absorbs rounding. Returns the rotor
    thrusts and the SAT_* flags that were needed.
    """
    flags = 0
    if f > 4.0 * f_max:
        f = 4.0 * f_max
        flags |= SAT_COLLECTIVE
    elif f < 4.0 * f_min:
        f = 4.0 * f_min
        flags |= SAT_COLLECTIVE
    base = 0.25 * f
    rp = np.array([-0.5 * tau[1] / L, -0.5 * tau[0] / L, 0.5 * tau[1] / L, 0.5 * tau[0] / L])
    yw = 0.25 * tau[2] / E * np.array([-1.0, 1.0, -1.0, 1.0])
    s_rp = 1.0
    for k in range(4):
        if rp[k] > 0.0 and base + rp[k] > f_max:
            s_rp = min(s_rp, (f_max - base) / rp[k])
        elif rp[k] < 0.0 and base + rp[k] < f_min:
            s_rp = min(s_rp, (f_min - base) / rp[k])
    s_rp = max(0.0, s_rp)
    if s_rp < 1.0:
        flags |= SAT_ROLL_PITCH
    out = base + s_rp * rp
    s_y = 1.0
    for k in range(4):
        if yw[k] > 0.0 and out[k] + yw[k] > f_max:
            s_y = min(s_y, (f_max - out[k]) / yw[k])
        elif yw[k] < 0.0 and out[k] + yw[k] < f_min:
            s_y = min(s_y, (f_min - out[k]) / yw[k])
    s_y = max(0.0, s_y)
    if s_y < 1.0:
        flags |= SAT_YAW
    out = out + s_y * yw
    for k in range(4):
        if out[k] > f_max + 1e-12 or out[k] < f_min - 1e-12:
            flags |= SAT_CLAMP
        out[k] = min(f_max, max(f_min, out[k]))
    return out, flags


@njit(**_JIT)
def flyable_stage2(
    s1: np.ndarray, q: np.ndarray, w: np.ndarray, cp: ControlParams, i: int,
    out_diag: np.ndarray,
) -> np.ndarray:
    """Bounded attitude stage (module docstring, steps 1-2): body torque of one aircraft.

    out_diag (exact.DIAG_SIZE): attitude error terms (z0-1)^2 + |zbar|^2, the attitude
    error angle, the rate setpoint (in the omegabar slot), R1(z)^T vartheta and its
    derivative. cp: the controller's parameters (:class:`ground.control.params.ControlParams`),
    the aircraft is its row ``i``.
    """
    J, P, yaw_weight, rate_k = cp.J[i], cp.P, cp.yaw_weight, cp.rate_k
    rate_max, accel_ff_max = cp.rate_max, cp.accel_ff_max
    alpha_q, vt, vt_dot = desired_attitude(s1)
    z = error_quaternion(alpha_q, q)
    Rz = R1(z)
    vt_b = matTvec(Rz, vt)
    vt_b_dot = matTvec(Rz, vt_dot) - cross(w, vt_b)
    rate_sp = attitude_rate_setpoint(q, alpha_q, P, yaw_weight) + vt_b
    a_ff = np.empty(3)
    for k in range(3):
        rate_sp[k] = min(rate_max[k], max(-rate_max[k], rate_sp[k]))
        a_ff[k] = min(accel_ff_max, max(-accel_ff_max, vt_b_dot[k]))
    Jw = matvec(J, w)
    tau = cross(w, Jw) + matvec(J, rate_k * (rate_sp - w) + a_ff)
    out_diag[D_V2] = (z[0] - 1.0) ** 2 + z[1] ** 2 + z[2] ** 2 + z[3] ** 2
    out_diag[D_ATT_ERR] = 2.0 * math.atan2(math.sqrt(z[1] ** 2 + z[2] ** 2 + z[3] ** 2),
                                         abs(z[0]))
    out_diag[D_WBAR:D_WBAR + 3] = rate_sp
    out_diag[D_WBAR_DOT:D_WBAR_DOT + 3] = 0.0
    out_diag[D_VT_B:D_VT_B + 3] = vt_b
    out_diag[D_VT_B_DOT:D_VT_B_DOT + 3] = vt_b_dot
    return tau
