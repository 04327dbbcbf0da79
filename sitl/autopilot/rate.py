"""The rate stage: body-rate setpoint -> body torque (PX4's rate_control idea, in
angular-acceleration units on the inverse rigid-body dynamics).

``tau = omega x J omega + J (K_P (omega_sp - omega) + K_I int(omega_sp - omega) dt
- K_D d omega/dt + a_ff)``: the gains act on angular accelerations [rad/s^2] and ``J``
turns them into torque, so the gains do not depend on the airframe's inertia (PX4's act on
a normalised torque instead). The derivative is on the measurement (no kick on setpoint
steps); the integral is clamped per axis (MC_RR_INT_LIM style, here in rad/s^2) and not
grown in the direction of a saturated allocation.

:func:`rate_torque` is the P + feed-forward core the ground's flyable controller calls
(``K_I = K_D = 0``: bit for bit what it computed before the move);
:func:`rate_pid_torque` adds the integral and derivative terms and calls the same core.

Rates body FLU [rad/s], J [kg m^2], torque [N m]. Pure math: no I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from sitl.autopilot.allocation import SAT_CLAMP, SAT_COLLECTIVE, SAT_ROLL_PITCH, SAT_YAW
from sitl.model.quaternion import cross_t, m9, matvec_t

_JIT = {"cache": True}

#: PX4 reduces the integration for large rate errors: factor 1 - (e / 400 deg/s)^2, >= 0
I_FACTOR_RATE = 400.0 * np.pi / 180.0


@njit(**_JIT)
def rate_torque(
    w: np.ndarray, rate_sp: np.ndarray, J: np.ndarray, kp: np.ndarray, acc: np.ndarray
) -> np.ndarray:
    """``tau = w x J w + J (kp (rate_sp - w) + acc)`` [N m]: ``acc`` is every other angular
    acceleration term [rad/s^2] (feed-forward, integral, derivative)."""
    return np.array(rate_torque_t(w, rate_sp, m9(J), kp, acc))


@njit(**_JIT)
def rate_torque_t(w, rate_sp, J, kp: np.ndarray, acc):
    """:func:`rate_torque` as a tuple, ``J`` a row-major 9-tuple
    (``sitl.model.quaternion.m9``): the same arithmetic, no allocation."""
    Jw = matvec_t(J, w)
    c = cross_t(w, Jw)
    r = matvec_t(J, (kp[0] * (rate_sp[0] - w[0]) + acc[0], kp[1] * (rate_sp[1] - w[1]) + acc[1],
                     kp[2] * (rate_sp[2] - w[2]) + acc[2]))
    return (c[0] + r[0], c[1] + r[1], c[2] + r[2])


@njit(**_JIT)
def rate_pid_torque(
    w: np.ndarray, rate_sp: np.ndarray, J: np.ndarray, kp: np.ndarray, ki: np.ndarray,
    kd: np.ndarray, int_lim: np.ndarray, a_ff: np.ndarray, rate_int: np.ndarray,
    w_prev: np.ndarray, have_prev: bool, sat_prev: int, dt: float,
) -> np.ndarray:
    """The rate PID: torque [N m] by :func:`rate_torque` with
    ``acc = rate_int - kd (w - w_prev)/dt + a_ff``, then the integral ``rate_int``
    [rad/s^2] (in/out) advanced by ``ki e dt`` (scaled down for large errors, clamped to
    ``int_lim``, and frozen in the direction that grows it on axes the previous allocation
    saturated: roll/pitch on SAT_ROLL_PITCH, yaw on SAT_YAW, all on SAT_COLLECTIVE or
    SAT_CLAMP). ``have_prev`` False: no derivative term (first step after a reset)."""
    acc = np.empty(3)
    for k in range(3):
        d = (w[k] - w_prev[k]) / dt if have_prev else 0.0
        acc[k] = rate_int[k] - kd[k] * d + a_ff[k]
    tau = rate_torque(w, rate_sp, J, kp, acc)
    for k in range(3):
        e = rate_sp[k] - w[k]
        f = e / I_FACTOR_RATE
        f = max(0.0, 1.0 - f * f)
        new = rate_int[k] + f * ki[k] * e * dt
        sat = (sat_prev & (SAT_COLLECTIVE | SAT_CLAMP)) != 0
        if k < 2:
            sat = sat or (sat_prev & SAT_ROLL_PITCH) != 0
        else:
            sat = sat or (sat_prev & SAT_YAW) != 0
        if sat and abs(new) > abs(rate_int[k]):
            new = rate_int[k]
        if np.isfinite(new):
            rate_int[k] = min(int_lim[k], max(-int_lim[k], new))
    return tau


__all__ = ["rate_torque", "rate_torque_t", "rate_pid_torque"]
