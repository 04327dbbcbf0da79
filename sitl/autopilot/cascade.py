"""One control step of the onboard autopilot: PX4's multicopter cascade.

``autopilot_step`` runs, depending on ``kind``:

- ``AP_POSITION``: position P -> velocity PID -> acceleration -> thrust vector (tilt and
  thrust limits, anti-windup; ``sitl.autopilot.position``) -> attitude from the thrust
  direction and yaw -> attitude stage -> rate stage -> allocation;
- ``AP_ATTITUDE``: attitude setpoint + normalised thrust (+ yaw-rate feed-forward) ->
  attitude stage -> rate stage -> allocation;
- ``AP_RATES``: body rates + normalised thrust -> rate stage -> allocation;
- ``AP_IDLE``: rotors 0 (disarmed), every integrator and memory reset.

The setpoint vector ``sp`` (float64[SP_SIZE]) is in the paper's frames, NaN = "not set"
(as PX4's trajectory_setpoint). Layout (offset: entries, unit):

- ``SP_POS`` (3) position [m], earth ENU
- ``SP_VEL`` (3) velocity [m/s] (a feed-forward when a position is set)
- ``SP_ACC`` (3) acceleration [m/s^2] (a feed-forward)
- ``SP_YAW`` yaw psi [rad] (from East, counter-clockwise); NaN: hold the yaw (advanced by
  the yaw rate setpoint)
- ``SP_YAWRATE`` yaw rate about earth z [rad/s], a feed-forward with SP_YAW (NaN: 0)
- ``SP_Q`` (4) attitude quaternion body -> earth (Hamilton, scalar first)
- ``SP_THRUST`` collective thrust normalised by 4 f_max, in [0, 1]
- ``SP_RATES`` (3) body FLU rates [rad/s]

The integrator / memory of one vehicle ``integ`` (float64[INTEG_SIZE], in/out), layout:
``I_RATE_INT`` (3) rate integral [rad/s^2], ``I_RATE_PREV`` (3) previous body rates,
``I_VEL_INT`` (3) velocity integral [m/s^2], ``I_VEL_PREV`` (3) previous velocity,
``I_RATE_HAVE`` / ``I_VEL_HAVE`` (1: the previous values are valid), ``I_SAT_PREV`` the
previous step's flags, ``I_YAW_HOLD`` / ``I_YAW_VALID`` the held yaw, ``I_KIND`` the
previous kind (-1 after a reset).

``phys`` (float64[PHYS_SIZE]): ``PH_MASS`` [kg], ``PH_G`` [m/s^2], ``PH_L`` [m],
``PH_E`` [m], ``PH_FMIN``, ``PH_FMAX`` [N per rotor]. ``J`` (3, 3) [kg m^2].

Returned flags: the allocation's SAT_* (1, 2, 4, 8) and AP_SAT_TILT (16), AP_SAT_THRUST
(32), AP_SAT_RATE (64: a rate setpoint was limited), AP_SAT_VEL (128), AP_SP_INVALID (256).

Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.autopilot.allocation import allocate_thrust_priority
from sitl.autopilot.attitude import attitude_rate_setpoint
from sitl.autopilot.gains import (
    G_ATT_P,
    G_RATE_D,
    G_RATE_I,
    G_RATE_INT_LIM,
    G_RATE_MAX,
    G_RATE_P,
    G_YAW_WEIGHT,
)
from sitl.autopilot.position import AP_SP_INVALID, bodyz_to_attitude, position_stage
from sitl.autopilot.rate import rate_pid_torque
from sitl.model.quaternion import R1

_JIT = {"cache": True}

SP_POS = 0
SP_VEL = 3
SP_ACC = 6
SP_YAW = 9
SP_YAWRATE = 10
SP_Q = 11
SP_THRUST = 15
SP_RATES = 16
SP_SIZE = 19

AP_IDLE, AP_POSITION, AP_ATTITUDE, AP_RATES = 0, 1, 2, 3

AP_SAT_RATE = 64  # a body-rate setpoint was limited to MC_*RATE_MAX

I_RATE_INT = 0
I_RATE_PREV = 3
I_VEL_INT = 6
I_VEL_PREV = 9
I_RATE_HAVE = 12
I_VEL_HAVE = 13
I_SAT_PREV = 14
I_YAW_HOLD = 15
I_YAW_VALID = 16
I_KIND = 17
INTEG_SIZE = 18

PH_MASS, PH_G, PH_L, PH_E, PH_FMIN, PH_FMAX = 0, 1, 2, 3, 4, 5
PHYS_SIZE = 6


@njit(**_JIT)
def _reset(integ: np.ndarray) -> None:
    for k in range(INTEG_SIZE):
        integ[k] = 0.0
    integ[I_KIND] = -1.0


def reset_state(integ: np.ndarray) -> None:
    """Reset the integrators and memories of one vehicle (``integ``, INTEG_SIZE) in place:
    no integral, no previous rates or velocity, no held yaw."""
    _reset(integ)


def new_state() -> np.ndarray:
    """A fresh ``integ`` vector (reset)."""
    integ = np.zeros(INTEG_SIZE)
    _reset(integ)
    return integ


@njit(**_JIT)
def yaw_of(q: np.ndarray) -> float:
    """Yaw psi [rad] of a body -> earth quaternion (heading of body x, from East CCW)."""
    return math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))


@njit(**_JIT)
def _rates_and_allocate(
    x: np.ndarray, rate_sp: np.ndarray, F: float, G: np.ndarray, integ: np.ndarray,
    dt: float, phys: np.ndarray, J: np.ndarray, rotors_out: np.ndarray, flags: int,
) -> int:
    """Rate limit, rate PID, allocation; memories updated. Returns the flags."""
    for k in range(3):
        r = min(G[G_RATE_MAX + k], max(-G[G_RATE_MAX + k], rate_sp[k]))
        if r != rate_sp[k]:
            flags |= AP_SAT_RATE
        rate_sp[k] = r
    w = x[10:13]
    tau = rate_pid_torque(
        w, rate_sp, J, G[G_RATE_P:G_RATE_P + 3], G[G_RATE_I:G_RATE_I + 3],
        G[G_RATE_D:G_RATE_D + 3], G[G_RATE_INT_LIM:G_RATE_INT_LIM + 3], np.zeros(3),
        integ[I_RATE_INT:I_RATE_INT + 3], integ[I_RATE_PREV:I_RATE_PREV + 3],
        integ[I_RATE_HAVE] > 0.5, int(integ[I_SAT_PREV]), dt)
    for k in range(3):
        integ[I_RATE_PREV + k] = w[k]
    integ[I_RATE_HAVE] = 1.0
    rot, sat = allocate_thrust_priority(F, tau, phys[PH_L], phys[PH_E], phys[PH_FMIN],
                                        phys[PH_FMAX])
    for k in range(4):
        rotors_out[k] = rot[k]
    flags |= sat
    integ[I_SAT_PREV] = float(sat)
    return flags


@njit(**_JIT)
def autopilot_step(
    x: np.ndarray, kind: int, sp: np.ndarray, G: np.ndarray, integ: np.ndarray, dt: float,
    phys: np.ndarray, J: np.ndarray, rotors_out: np.ndarray,
) -> int:
    """One control step (module docstring): rotor thrusts [N] into ``rotors_out`` (4,),
    ``integ`` advanced; returns the flags. ``x``: the 13-state (sitl.model.state)."""
    if kind != AP_POSITION and kind != AP_ATTITUDE and kind != AP_RATES:
        for k in range(4):
            rotors_out[k] = 0.0
        _reset(integ)
        return 0
    if integ[I_KIND] != kind:  # a new mode: no velocity integral, yaw held afresh
        for k in range(3):
            integ[I_VEL_INT + k] = 0.0
        integ[I_VEL_HAVE] = 0.0
        integ[I_YAW_VALID] = 0.0
        integ[I_KIND] = kind
    q = x[6:10]
    mass, g, f_max = phys[PH_MASS], phys[PH_G], phys[PH_FMAX]
    flags = 0
    yawrate = sp[SP_YAWRATE] if np.isfinite(sp[SP_YAWRATE]) else 0.0
    if kind == AP_RATES:
        rate_sp = np.empty(3)
        for k in range(3):
            rate_sp[k] = sp[SP_RATES + k]
            if not np.isfinite(rate_sp[k]):
                rate_sp[k] = 0.0
                flags |= AP_SP_INVALID
        thrust = sp[SP_THRUST]
        if not np.isfinite(thrust):
            thrust = 0.0
            flags |= AP_SP_INVALID
        F = min(1.0, max(0.0, thrust)) * 4.0 * f_max
        return _rates_and_allocate(x, rate_sp, F, G, integ, dt, phys, J, rotors_out, flags)
    if kind == AP_ATTITUDE:
        qd = sp[SP_Q:SP_Q + 4].copy()
        n = math.sqrt(qd[0] ** 2 + qd[1] ** 2 + qd[2] ** 2 + qd[3] ** 2)
        if not (n > 1e-6 and np.isfinite(n)):  # no attitude: level, current yaw
            psi = yaw_of(q)
            qd = np.array([math.cos(0.5 * psi), 0.0, 0.0, math.sin(0.5 * psi)])
            flags |= AP_SP_INVALID
        else:
            qd = qd / n
        thrust = sp[SP_THRUST]
        if not np.isfinite(thrust):
            thrust = 0.0
            flags |= AP_SP_INVALID
        F = min(1.0, max(0.0, thrust)) * 4.0 * f_max
    else:
        thr, f = position_stage(
            x, sp[SP_POS:SP_POS + 3], sp[SP_VEL:SP_VEL + 3], sp[SP_ACC:SP_ACC + 3], G,
            integ[I_VEL_INT:I_VEL_INT + 3], integ[I_VEL_PREV:I_VEL_PREV + 3],
            integ[I_VEL_HAVE] > 0.5, dt, mass, g, f_max)
        flags |= f
        for k in range(3):
            integ[I_VEL_PREV + k] = x[3 + k]
        integ[I_VEL_HAVE] = 1.0
        if np.isfinite(sp[SP_YAW]):
            psi = sp[SP_YAW]
        else:
            if integ[I_YAW_VALID] < 0.5:
                integ[I_YAW_HOLD] = yaw_of(q)
            else:
                integ[I_YAW_HOLD] += yawrate * dt
            psi = integ[I_YAW_HOLD]
        integ[I_YAW_HOLD] = psi
        integ[I_YAW_VALID] = 1.0
        tn = math.sqrt(thr[0] ** 2 + thr[1] ** 2 + thr[2] ** 2)
        bz = thr / tn if tn > 1e-12 else np.array([0.0, 0.0, 1.0])
        qd = bodyz_to_attitude(bz, psi)
        F = tn * 4.0 * f_max
    # attitude stage with the yaw-rate feed-forward about earth z, in the body frame
    Rq = R1(q)
    ff = np.array([Rq[2, 0], Rq[2, 1], Rq[2, 2]]) * yawrate
    rate_sp = attitude_rate_setpoint(q, qd, G[G_ATT_P:G_ATT_P + 3], G[G_YAW_WEIGHT]) + ff
    return _rates_and_allocate(x, rate_sp, F, G, integ, dt, phys, J, rotors_out, flags)


__all__ = ["SP_POS", "SP_VEL", "SP_ACC", "SP_YAW", "SP_YAWRATE", "SP_Q", "SP_THRUST",
           "SP_RATES", "SP_SIZE", "AP_IDLE", "AP_POSITION", "AP_ATTITUDE", "AP_RATES",
           "AP_SAT_RATE", "I_RATE_INT", "I_RATE_PREV", "I_VEL_INT", "I_VEL_PREV",
           "I_RATE_HAVE", "I_VEL_HAVE", "I_SAT_PREV", "I_YAW_HOLD", "I_YAW_VALID", "I_KIND",
           "INTEG_SIZE", "PH_MASS", "PH_G", "PH_L", "PH_E", "PH_FMIN", "PH_FMAX", "PHYS_SIZE",
           "reset_state", "new_state", "yaw_of", "autopilot_step"]
