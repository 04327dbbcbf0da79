"""Offboard setpoints on the wire: SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED
in MAVLink's frames <-> the onboard autopilot's setpoint vector in the paper's frames.

MAVLink: earth NED, body FRD, quaternion body FRD -> earth NED, yaw from North clockwise
(z down). Paper (inside): earth ENU, body FLU, yaw psi from East counter-clockwise
(``protocol.frames``). The setpoint vector layout is ``sitl.autopilot``'s (SP_*), NaN for
"not set" (as PX4's trajectory_setpoint); its indices are repeated here so that the wire
layer stays free of the vehicle (a test keeps the two equal).

Type masks are read as PX4's ``mavlink_receiver.cpp`` reads them:

- SET_ATTITUDE_TARGET: attitude unless ATTITUDE_IGNORE, with the yaw-rate feed-forward
  ``body_yaw_rate`` unless BODY_YAW_RATE_IGNORE; with ATTITUDE_IGNORE, body rates when
  none of the three is ignored; ``thrust`` is the collective thrust normalised to [0, 1]
  (THRUST_BODY_SET and THROTTLE_IGNORE are not flown: refused).
- SET_POSITION_TARGET_LOCAL_NED, frames LOCAL_NED (and BODY_NED for velocity and
  acceleration, rotated by the current yaw): every component whose IGNORE bit is set is
  NaN; position, velocity and acceleration combine as PX4's trajectory setpoint does;
  FORCE_SET is refused; yaw unless YAW_IGNORE, yaw rate unless YAW_RATE_IGNORE.

Validation (finite values, quaternion norm, ranges) gives a reason string for a refusal;
the vehicle counts it and never applies the setpoint. Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.frames import quat_ned_to_paper, quat_paper_to_ned

# the autopilot's setpoint vector (sitl.autopilot.SP_*; tests/test_setpoints.py checks)
SP_POS, SP_VEL, SP_ACC, SP_YAW, SP_YAWRATE, SP_Q, SP_THRUST, SP_RATES = 0, 3, 6, 9, 10, 11, 15, 16
SP_SIZE = 19
AP_IDLE, AP_POSITION, AP_ATTITUDE, AP_RATES = 0, 1, 2, 3

# ATTITUDE_TARGET_TYPEMASK (common.xml)
ATT_ROLL_RATE_IGNORE = 1
ATT_PITCH_RATE_IGNORE = 2
ATT_YAW_RATE_IGNORE = 4
ATT_THRUST_BODY_SET = 32
ATT_THROTTLE_IGNORE = 64
ATT_ATTITUDE_IGNORE = 128
ATT_BODY_RATES_IGNORE = ATT_ROLL_RATE_IGNORE | ATT_PITCH_RATE_IGNORE | ATT_YAW_RATE_IGNORE
#: what the ground sends: attitude with the yaw-rate feed-forward
ATTITUDE_WITH_YAW_RATE = ATT_ROLL_RATE_IGNORE | ATT_PITCH_RATE_IGNORE

# POSITION_TARGET_TYPEMASK (common.xml)
POS_X_IGNORE, POS_Y_IGNORE, POS_Z_IGNORE = 1, 2, 4
POS_VX_IGNORE, POS_VY_IGNORE, POS_VZ_IGNORE = 8, 16, 32
POS_AX_IGNORE, POS_AY_IGNORE, POS_AZ_IGNORE = 64, 128, 256
POS_FORCE_SET = 512
POS_YAW_IGNORE = 1024
POS_YAW_RATE_IGNORE = 2048
POS_IGNORE_POSITION = POS_X_IGNORE | POS_Y_IGNORE | POS_Z_IGNORE
POS_IGNORE_VELOCITY = POS_VX_IGNORE | POS_VY_IGNORE | POS_VZ_IGNORE
POS_IGNORE_ACCELERATION = POS_AX_IGNORE | POS_AY_IGNORE | POS_AZ_IGNORE

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9

#: a setpoint quaternion whose norm is below this is no attitude (PX4's and ArduPilot's
#: receivers refuse it); otherwise it is normalised
QUAT_NORM_MIN = 1e-3
#: bounds of accepted setpoints: far outside any flight, inside float32
POSITION_MAX_M = 1e6
VELOCITY_MAX_M_S = 1e3
ACCEL_MAX_M_S2 = 1e3
RATE_MAX_RAD_S = 1e3


class SetpointError(ValueError):
    """A setpoint that must not be applied; ``str()`` is the reason, ``counter`` the
    vehicle's drop counter for it."""

    def __init__(self, reason: str, counter: str = "QS_RX_RANGE") -> None:
        super().__init__(reason)
        self.counter = counter


def _finite(name: str, values, bound: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise SetpointError(f"{name} not finite")
        if abs(v) > bound:
            raise SetpointError(f"{name} {v:g} outside +-{bound:g}")


def yaw_ned_to_paper(yaw: float) -> float:
    """Heading (NED, from North clockwise) -> paper yaw psi (from East counter-clockwise)."""
    return math.remainder(math.pi / 2 - yaw, 2 * math.pi)


def yaw_paper_to_ned(psi: float) -> float:
    return math.remainder(math.pi / 2 - psi, 2 * math.pi)


# -- SET_ATTITUDE_TARGET --------------------------------------------------------------------
def attitude_target_to_paper(type_mask: int, q_ned: tuple, body_rates_frd: tuple,
                             thrust: float) -> tuple[int, np.ndarray]:
    """SET_ATTITUDE_TARGET fields -> (AP_ATTITUDE or AP_RATES, setpoint vector); raises
    :class:`SetpointError` for what must not be flown."""
    m = int(type_mask)
    if m & ATT_THRUST_BODY_SET:
        raise SetpointError("THRUST_BODY_SET not flown (collective thrust only)",
                            "QS_RX_UNHANDLED")
    if m & ATT_THROTTLE_IGNORE:
        raise SetpointError("THROTTLE_IGNORE: no thrust given", "QS_RX_UNHANDLED")
    if not math.isfinite(thrust) or not 0.0 <= thrust <= 1.0:
        raise SetpointError(f"thrust {thrust:g} outside [0, 1]")
    sp = np.full(SP_SIZE, np.nan)
    sp[SP_THRUST] = thrust
    if not m & ATT_ATTITUDE_IGNORE:
        _finite("q", q_ned, 2.0)
        n = math.sqrt(sum(c * c for c in q_ned))
        if n < QUAT_NORM_MIN:
            raise SetpointError(f"quaternion norm {n:.3g} < {QUAT_NORM_MIN:g}")
        sp[SP_Q:SP_Q + 4] = quat_ned_to_paper(np.asarray(q_ned, float) / n)
        if not m & ATT_YAW_RATE_IGNORE:
            r = float(body_rates_frd[2])
            _finite("body_yaw_rate", [r], RATE_MAX_RAD_S)
            sp[SP_YAWRATE] = -r  # about earth z: down (NED) -> up (paper)
        return AP_ATTITUDE, sp
    if m & ATT_BODY_RATES_IGNORE:
        raise SetpointError("neither attitude nor all three body rates given",
                            "QS_RX_UNHANDLED")
    _finite("body rates", body_rates_frd, RATE_MAX_RAD_S)
    p, q, r = (float(c) for c in body_rates_frd)
    sp[SP_RATES:SP_RATES + 3] = (p, -q, -r)  # FRD -> FLU
    return AP_RATES, sp


def attitude_target_from_paper(q_paper, thrust: float, yaw_rate_paper: float | None,
                               ) -> tuple[int, list[float], tuple[float, float, float], float]:
    """The ground's attitude setpoint in the paper's frames -> SET_ATTITUDE_TARGET's
    (type_mask, q NED/FRD, body rates FRD, thrust). ``yaw_rate_paper``: the yaw-rate
    feed-forward about earth z (up), None for none."""
    q = quat_paper_to_ned(np.asarray(q_paper, float))
    if yaw_rate_paper is None:
        return ATT_BODY_RATES_IGNORE, q.tolist(), (0.0, 0.0, 0.0), float(thrust)
    return ATTITUDE_WITH_YAW_RATE, q.tolist(), (0.0, 0.0, -float(yaw_rate_paper)), float(thrust)


# -- SET_POSITION_TARGET_LOCAL_NED ----------------------------------------------------------
def _ned3_to_paper(v) -> tuple[float, float, float]:
    n, e, d = v
    return e, n, -d


def position_target_to_paper(frame: int, type_mask: int, pos_ned: tuple, vel_ned: tuple,
                             acc_ned: tuple, yaw: float, yaw_rate: float,
                             current_yaw_paper: float, current_pos_paper=None,
                             ) -> np.ndarray:
    """SET_POSITION_TARGET_LOCAL_NED fields -> the AP_POSITION setpoint vector (NaN: not
    set); raises :class:`SetpointError`. BODY_NED velocity/acceleration are rotated by the
    current heading, LOCAL_OFFSET_NED positions are added to ``current_pos_paper``."""
    m = int(type_mask)
    if m & POS_FORCE_SET:
        raise SetpointError("FORCE_SET not flown", "QS_RX_UNHANDLED")
    if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED):
        raise SetpointError(f"coordinate_frame {frame} not flown", "QS_RX_UNHANDLED")
    sp = np.full(SP_SIZE, np.nan)
    bits = ((POS_X_IGNORE, POS_Y_IGNORE, POS_Z_IGNORE),
            (POS_VX_IGNORE, POS_VY_IGNORE, POS_VZ_IGNORE),
            (POS_AX_IGNORE, POS_AY_IGNORE, POS_AZ_IGNORE))
    bounds = (POSITION_MAX_M, VELOCITY_MAX_M_S, ACCEL_MAX_M_S2)
    names = ("position", "velocity", "acceleration")
    used = False
    for block, (vals, ign, bound, name) in enumerate(zip((pos_ned, vel_ned, acc_ned), bits,
                                                         bounds, names, strict=True)):
        ned = [float("nan")] * 3
        for c in range(3):
            if not m & ign[c]:
                v = float(vals[c])
                _finite(name, [v], bound)
                ned[c] = v
                used = True
        if frame == MAV_FRAME_BODY_NED and block > 0:
            # body NED: x forward, y right of the current heading, z down
            h = yaw_paper_to_ned(current_yaw_paper)
            f, r = ned[0], ned[1]
            ned[0] = f * math.cos(h) - r * math.sin(h)
            ned[1] = f * math.sin(h) + r * math.cos(h)
        if frame == MAV_FRAME_BODY_NED and block == 0 and any(
                math.isfinite(v) for v in ned):
            raise SetpointError("BODY_NED positions not flown (use LOCAL_NED)",
                                "QS_RX_UNHANDLED")
        e_n_u = _ned3_to_paper(ned)
        if frame == MAV_FRAME_LOCAL_OFFSET_NED and block == 0:
            if current_pos_paper is None:
                raise SetpointError("LOCAL_OFFSET_NED without a current position",
                                    "QS_RX_UNHANDLED")
            e_n_u = tuple(a + float(b) for a, b in zip(e_n_u, current_pos_paper, strict=True))
        sp[3 * block:3 * block + 3] = e_n_u
    if not m & POS_YAW_IGNORE:
        _finite("yaw", [yaw], 2 * math.pi + 1e-3)
        sp[SP_YAW] = yaw_ned_to_paper(float(yaw))
        used = True
    if not m & POS_YAW_RATE_IGNORE:
        _finite("yaw_rate", [yaw_rate], RATE_MAX_RAD_S)
        sp[SP_YAWRATE] = -float(yaw_rate)
        used = True
    if not used:
        raise SetpointError("every component ignored", "QS_RX_UNHANDLED")
    p, v, a = sp[SP_POS:SP_POS + 3], sp[SP_VEL:SP_VEL + 3], sp[SP_ACC:SP_ACC + 3]
    # PX4 flies a component with a position, a velocity or an acceleration; a position on
    # one horizontal axis needs the other (it is a 2-D position controller)
    if np.isfinite(p[0]) != np.isfinite(p[1]):
        raise SetpointError("x and y positions must be given together", "QS_RX_UNHANDLED")
    for c in range(3):
        if not (np.isfinite(p[c]) or np.isfinite(v[c]) or np.isfinite(a[c])):
            raise SetpointError("an axis with neither position, velocity nor acceleration",
                                "QS_RX_UNHANDLED")
    return sp


__all__ = [name for name in dir() if name.isupper()] + [
    "SetpointError", "attitude_target_to_paper", "attitude_target_from_paper",
    "position_target_to_paper", "yaw_ned_to_paper", "yaw_paper_to_ned"]
