"""The vehicle's PX4 modes, commands and offboard setpoints at packet level: real airframe
processes, real UDP on 127.0.0.1 (sitl.vehicle.commander, sitl.vehicle.commands)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from protocol import px4
from protocol.mavlink import M
from protocol.setpoints import (
    ATT_BODY_RATES_IGNORE,
    MAV_FRAME_LOCAL_NED,
    POS_IGNORE_ACCELERATION,
    POS_IGNORE_VELOCITY,
    POS_YAW_RATE_IGNORE,
)

G = 9.81
MASS = 0.5
FMAX = 4.0
HOVER_THRUST = MASS * G / (4 * FMAX)  # normalised collective that carries the weight
DT_US = 4000
LEVEL_NED = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # level, nose East (paper yaw 0)
POS_ONLY = POS_IGNORE_VELOCITY | POS_IGNORE_ACCELERATION | POS_YAW_RATE_IGNORE


def attitude_msg(c, t_ms: int, thrust: float = HOVER_THRUST, q=LEVEL_NED,
                 mask: int = ATT_BODY_RATES_IGNORE, target: int | None = None,
                 rates=(0.0, 0.0, 0.0)):
    ts = c.target_sysid if target is None else target
    return c.mav.set_attitude_target_encode(t_ms, ts, 1, mask, list(q), *rates, thrust)


def position_msg(c, t_ms: int, ned=(0.0, 0.0, -10.0), yaw: float = math.pi / 2,
                 mask: int = POS_ONLY, target: int | None = None):
    ts = c.target_sysid if target is None else target
    return c.mav.set_position_target_local_ned_encode(
        t_ms, ts, 1, MAV_FRAME_LOCAL_NED, mask, *ned, 0, 0, 0, 0, 0, 0, yaw, 0)


def heartbeat(c, cond=None, timeout: float = 3.0):
    return c.wait("HEARTBEAT", timeout, cond)


def mode_is(mode: px4.Mode):
    return lambda m: m.custom_mode == mode.custom_mode


def set_mode(c, mode: px4.Mode):
    return c.command(M.MAV_CMD_DO_SET_MODE, float(px4.FLAG_CUSTOM_MODE_ENABLED),
                     float(mode.main), float(mode.sub))


def counter(c, name: str) -> float:
    return c.param_get(name)


def step_with(c, make, n: int) -> list:
    """Lockstep: answer ``n`` steps with the setpoint ``make(c, t_ms)``; the ODOMETRY of
    every step after the first."""
    o = c.odometry()
    out = []
    for _ in range(n):
        t = o.time_usec
        c.send(make(c, t // 1000))
        o = c.wait("ODOMETRY", 3.0, lambda m, t=t: m.time_usec > t)
        out.append(o)
    return out


# -- identity and modes ----------------------------------------------------------------------

def test_boots_in_hold_on_the_ground_and_refuses_offboard_without_setpoints(airframe_factory):
    a = airframe_factory("--position", "0,0,0")
    c = a.client
    hb = heartbeat(c)
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.custom_mode == px4.HOLD.custom_mode
    assert hb.base_mode & px4.FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & px4.FLAG_SAFETY_ARMED
    ack = set_mode(c, px4.OFFBOARD)
    assert ack.result == M.MAV_RESULT_DENIED
    st = c.wait("STATUSTEXT", 2.0, lambda m: "offboard" in m.text, past=True)
    assert "setpoint" in st.text
    assert set_mode(c, px4.MANUAL).result == M.MAV_RESULT_DENIED  # no RC
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1.0, 4.0, 4.0).result == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 0.0, 6.0, 0.0).result == M.MAV_RESULT_DENIED
    # takeoff refused while disarmed; an unknown command is UNSUPPORTED, acknowledged
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7).result == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_DO_REPOSITION).result == M.MAV_RESULT_UNSUPPORTED


def test_command_int_is_acknowledged_like_command_long(airframe_factory):
    a = airframe_factory("--position", "0,0,0")
    c = a.client
    c.send(c.mav.command_int_encode(c.target_sysid, 1, 0, M.MAV_CMD_DO_SET_MODE, 0, 0,
                                    float(px4.FLAG_CUSTOM_MODE_ENABLED),
                                    float(px4.LAND.main), float(px4.LAND.sub), 0, 0, 0, 0))
    ack = c.wait("COMMAND_ACK", 3.0, lambda m: m.command == M.MAV_CMD_DO_SET_MODE)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert heartbeat(c, mode_is(px4.LAND), 3.0)
    c.send(c.mav.command_int_encode(c.target_sysid, 1, 0, M.MAV_CMD_DO_REPOSITION, 0, 0,
                                    0, 0, 0, 0, 0, 0, 0))
    ack = c.wait("COMMAND_ACK", 3.0, lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
    assert ack.result == M.MAV_RESULT_UNSUPPORTED


# -- lockstep: setpoints answer steps --------------------------------------------------------

def test_lockstep_attitude_setpoints_answer_steps_and_hold_a_hover(airframe_factory):
    a = airframe_factory()  # the hover scenario: held at 10 m until the clock starts
    c = a.client
    c.odometry()
    c.send(attitude_msg(c, 0))  # stream first (stored, the clock has not started)
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    assert set_mode(c, px4.OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    assert heartbeat(c, mode_is(px4.OFFBOARD), 3.0)
    odos = step_with(c, attitude_msg, 250)
    assert [o.time_usec for o in odos] == [DT_US * (k + 1) for k in range(250)]
    # the onboard autopilot holds level with the hover thrust: small drift in 1 s
    assert abs(odos[-1].z + 10.0) < 0.05
    assert math.hypot(odos[-1].x, odos[-1].y) < 0.01


def test_lockstep_bad_setpoints_are_dropped_and_counted_never_applied(airframe_factory):
    a = airframe_factory()
    c = a.client
    c.odometry()
    c.send(attitude_msg(c, 0))
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    assert set_mode(c, px4.OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    step_with(c, attitude_msg, 5)
    t_ms = 5 * DT_US // 1000
    rng0, tgt0, stale0 = (counter(c, n) for n in ("QS_RX_RANGE", "QS_RX_TARGET", "QS_RX_STALE"))
    unh0 = counter(c, "QS_RX_UNHANDLED")
    bad = [
        attitude_msg(c, t_ms, thrust=math.nan),
        attitude_msg(c, t_ms, thrust=1.5),
        attitude_msg(c, t_ms, q=(1e-4, 0.0, 0.0, 0.0)),
        attitude_msg(c, t_ms, q=(math.nan, 0.0, 0.0, 1.0)),
        attitude_msg(c, t_ms, mask=ATT_BODY_RATES_IGNORE | 128),  # nothing to fly
        attitude_msg(c, t_ms, target=c.target_sysid + 1),
        attitude_msg(c, t_ms - 4),  # a past step
        position_msg(c, t_ms, ned=(math.inf, 0.0, -10.0)),
        position_msg(c, t_ms, mask=POS_ONLY | 1),  # x without y
    ]
    for m in bad:
        c.send(m)
    time.sleep(0.3)
    stepped = [o for o in c.collect(0.3) if o.get_type() == "ODOMETRY"
               and o.time_usec > 5 * DT_US]
    assert stepped == []  # none of them answered the step
    assert counter(c, "QS_RX_RANGE") - rng0 == 5
    assert counter(c, "QS_RX_TARGET") - tgt0 == 1
    assert counter(c, "QS_RX_STALE") - stale0 == 1
    assert counter(c, "QS_RX_UNHANDLED") - unh0 == 2
    # a good one still answers, and the vehicle flew on level (nothing bad was applied)
    odos = step_with(c, attitude_msg, 20)
    assert odos[0].time_usec == 6 * DT_US
    q = np.array([odos[-1].q[k] for k in range(4)])
    assert abs(abs(float(q @ np.array(LEVEL_NED))) - 1.0) < 1e-4


def test_lockstep_takeoff_hold_land_and_disarm(airframe_factory):
    """TAKEOFF -> HOLD -> LAND -> touchdown -> disarmed, ticked by setpoints in lockstep."""
    a = airframe_factory("--position", "0,0,0")
    c = a.client
    assert c.param_set("MIS_TAKEOFF_ALT", 2.0) == pytest.approx(2.0)
    assert c.param_set("COM_DISARM_LAND", 0.5) == pytest.approx(0.5)
    ext = c.wait("EXTENDED_SYS_STATE", 3.0)
    assert ext.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    # disarming on the ground is fine, so is arming again
    assert c.arm(False).result == M.MAV_RESULT_ACCEPTED
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    ack = c.command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    tick = position_msg  # any valid setpoint ticks the lockstep clock; TAKEOFF flies its own
    odos = step_with(c, tick, 250 * 4)
    z = [-o.z for o in odos]
    assert max(z) < 2.0 + 0.2  # no large overshoot
    assert abs(z[-1] - 2.0) < 0.1
    assert heartbeat(c, mode_is(px4.HOLD), 3.0)
    # in the air under the autopilot: disarm refused unless forced
    assert c.arm(False).result == M.MAV_RESULT_DENIED
    odos = step_with(c, tick, 250)
    assert abs(-odos[-1].z - 2.0) < 0.05 and math.hypot(odos[-1].x, odos[-1].y) < 0.05
    assert c.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
    odos = step_with(c, tick, 250 * 5)
    assert -odos[-1].z == pytest.approx(0.0, abs=1e-9)
    hb = heartbeat(c)
    assert not hb.base_mode & px4.FLAG_SAFETY_ARMED  # disarmed COM_DISARM_LAND after touchdown
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert counter(c, "QS_CRASHED") == 0
    st = [m.text for m in c.log if m.get_type() == "STATUSTEXT"]
    assert any("landing detected" in s for s in st)


@pytest.mark.parametrize("euler", ["0,0,0", "5,-5,30"])
def test_a_soft_level_touchdown_is_a_landing(airframe_factory, euler):
    a = airframe_factory("--position", "0,0,0.05", "--euler-deg", euler)
    c = a.client
    c.odometry()
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    odos = c.lockstep_run(100, [0.0, 0.0, 0.0, 0.0])  # falls 5 cm: ~1 m/s at contact
    assert counter(c, "QS_CRASHED") == 0
    assert odos[-1].z == 0.0 and (odos[-1].vx, odos[-1].vy, odos[-1].vz) == (0.0, 0.0, 0.0)
    q = odos[-1].q  # levelled on the ground, heading kept
    assert abs(q[1]) < 1e-12 and abs(q[2]) < 1e-12
    assert c.wait("EXTENDED_SYS_STATE", 3.0).landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert c.wait("HEARTBEAT", 2.0).system_status != M.MAV_STATE_CRITICAL


def test_a_tilted_touchdown_is_a_crash(airframe_factory):
    a = airframe_factory("--position", "0,0,0.05", "--euler-deg", "45,0,0")
    c = a.client
    c.odometry()
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    c.lockstep_run(100, [0.0, 0.0, 0.0, 0.0])
    assert counter(c, "QS_CRASHED") == 1


def test_hitting_the_ground_fast_is_still_a_crash(airframe_factory):
    a = airframe_factory("--position", "0,0,3")
    c = a.client
    c.odometry()
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    c.lockstep_run(250, [0.0, 0.0, 0.0, 0.0])  # motors off: falls 3 m, ~7.7 m/s at contact
    assert counter(c, "QS_CRASHED") == 1
    hb = heartbeat(c)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    ack = c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0)  # not even forced
    assert ack.result == M.MAV_RESULT_DENIED


# -- real time: offboard loss --------------------------------------------------------------

def test_realtime_offboard_loss_falls_back_to_hold(airframe_factory):
    a = airframe_factory(realtime=True)  # hover scenario at 10 m
    c = a.client
    assert c.param_set("COM_OF_LOSS_T", 0.5) == pytest.approx(0.5)
    c.send(position_msg(c, 0))
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    assert set_mode(c, px4.OFFBOARD).result == M.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:  # 20 Hz setpoints
        c.send(position_msg(c, int((time.monotonic() - t0) * 1000)))
        c.collect(0.05)
    assert c.wait("HEARTBEAT", 2.0, mode_is(px4.OFFBOARD), past=True)
    t_stop = time.monotonic()
    st = c.wait("STATUSTEXT", 2.0, lambda m: "offboard lost" in m.text)
    assert st is not None
    hb = heartbeat(c, mode_is(px4.HOLD), 2.0)
    assert hb.base_mode & px4.FLAG_SAFETY_ARMED
    assert time.monotonic() - t_stop < 2.5
    o = c.odometry()
    assert abs(o.z + 10.0) < 0.3  # holding where it was
