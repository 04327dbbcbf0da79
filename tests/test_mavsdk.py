"""MAVSDK itself (``pip install mavsdk``: the native binding with its own C++ core) flies a
real-time airframe the way it flies PX4: discovery, ``health_all_ok``, arm, take-off to 5 m,
HOLD, an offboard position + yaw setpoint, an attitude setpoint, offboard stop -> HOLD,
setpoint loss -> HOLD, land, disarmed on the ground (``docs/px4.md``).

What MAVSDK sends (its ``action_impl.cpp``, ``offboard_impl.cpp``, ``system_impl.cpp``):
PARAM_SET MIS_TAKEOFF_ALT (float) for ``set_takeoff_altitude``; COMMAND_LONG
COMPONENT_ARM_DISARM (param1 1), NAV_TAKEOFF (all params NaN: PX4 takes MIS_TAKEOFF_ALT),
NAV_LAND (param4 NaN), DO_SET_MODE (param1 CUSTOM_MODE_ENABLED [| SAFETY_ARMED], param2 PX4
main mode, param3 sub mode: HOLD 4/3, OFFBOARD 6/0); SET_POSITION_TARGET_LOCAL_NED (type
mask 0x9F8: position + yaw) and SET_ATTITUDE_TARGET (type mask 0x07: attitude, no rates,
thrust 0..1) at 20 Hz from the first setpoint on. It stops streaming when a HEARTBEAT 3 s
after ``offboard.start`` does not show OFFBOARD."""

from __future__ import annotations

import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard, PositionNedYaw  # noqa: E402
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

from sitl.pytest_plugin import free_udp_port  # noqa: E402

ALT_M = 5.0
POS_TOL_M = 0.3
ATT_TOL_DEG = 2.5
YAW_TOL_DEG = 2.5
HOLD_DRIFT_M = 0.5


def _wait(cond, timeout: float, what: str, state=None, dt: float = 0.05):
    """Poll ``cond()`` until true; on time-out fail naming ``what`` and ``state()``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = cond()
        if v:
            return v
        time.sleep(dt)
    extra = f" (now: {state()})" if state is not None else ""
    raise AssertionError(f"{what}: not within {timeout} s{extra}")


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@pytest.fixture()
def mavsdk_drone(airframe_factory):
    """A real-time airframe on the ground whose telemetry goes to a port MAVSDK listens on
    (``udpin://``), and the MAVSDK system that discovered it."""
    port = free_udp_port()
    a = airframe_factory("--position", "0,0,0", "--remote-port", str(port), realtime=True)
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    m.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = m.first_autopilot(15.0)
    try:
        assert system is not None, "MAVSDK discovered no autopilot"
        yield a, m, system
    finally:
        m.destroy()


def test_mavsdk_flies_the_airframe_like_px4(mavsdk_drone):
    a, m, system = mavsdk_drone
    tel, action, param = Telemetry(system), Action(system), Param(system)
    off = Offboard(system)

    def pos():
        p = tel.position_velocity_ned().position
        return p.north_m, p.east_m, p.down_m

    def state():
        e = tel.attitude_euler()
        return (f"mode {tel.flight_mode().name}, armed {tel.armed()}, landed "
                f"{tel.landed_state().name}, ned {tuple(round(x, 3) for x in pos())}, rpy "
                f"{e.roll_deg:.2f} {e.pitch_deg:.2f} {e.yaw_deg:.2f}")

    def mode_is(fm):
        return lambda: tel.flight_mode() == fm

    def dist(p, q):
        return math.dist(p, q)

    t_start = time.monotonic()
    # discovery and health: gyro, accel, magnetometer, local and global position, home
    _wait(tel.health_all_ok, 10.0, "health_all_ok", lambda: tel.health())
    assert tel.health().is_armable
    _wait(lambda: tel.landed_state() == LandedState.ON_GROUND, 5.0, "on the ground", state)
    assert not tel.armed()

    # take-off to 5 m (MIS_TAKEOFF_ALT over the parameter protocol), then HOLD
    action.set_takeoff_altitude(ALT_M)
    assert abs(action.get_takeoff_altitude() - ALT_M) < 1e-6
    action.arm()
    _wait(tel.armed, 3.0, "armed", state)
    action.takeoff()
    _wait(lambda: tel.landed_state() in (LandedState.TAKING_OFF, LandedState.IN_AIR), 3.0,
          "taking off", state)
    _wait(lambda: abs(pos()[2] + ALT_M) < 0.2 and tel.flight_mode() == FlightMode.HOLD, 20.0,
          "at 5 m in HOLD", state)
    assert tel.in_air() and tel.landed_state() == LandedState.IN_AIR
    rel = tel.position().relative_altitude_m
    assert abs(rel - ALT_M) < 0.3, rel
    action.hold()  # already holding: accepted, still HOLD
    _wait(mode_is(FlightMode.HOLD), 2.0, "HOLD after action.hold()", state)

    # offboard: a position and yaw setpoint (PX4: setpoints first, then the mode)
    n0, e0, _ = pos()
    target = (n0 + 2.0, e0 - 1.0, -ALT_M)
    yaw_sp = 45.0
    off.set_position_ned(PositionNedYaw(*target, yaw_sp))
    time.sleep(0.3)
    off.start()
    _wait(mode_is(FlightMode.OFFBOARD), 3.0, "OFFBOARD", state)
    _wait(lambda: dist(pos(), target) < POS_TOL_M
          and abs(_wrap_deg(tel.attitude_euler().yaw_deg - yaw_sp)) < YAW_TOL_DEG,
          15.0, "position and yaw setpoint reached", state)
    time.sleep(1.0)
    pos_err = dist(pos(), target)
    yaw_err = abs(_wrap_deg(tel.attitude_euler().yaw_deg - yaw_sp))
    assert pos_err < POS_TOL_M and yaw_err < YAW_TOL_DEG, state()

    # an attitude setpoint (SET_ATTITUDE_TARGET, thrust normalised by 4 QS_FMAX) followed
    hover = (param.get_param_float("QS_MASS") * param.get_param_float("QS_GRAVITY")
             / (4.0 * param.get_param_float("QS_FMAX")))
    roll_sp, pitch_sp = 4.0, -3.0
    thrust = hover / (math.cos(math.radians(roll_sp)) * math.cos(math.radians(pitch_sp)))
    off.set_attitude(Attitude(roll_sp, pitch_sp, yaw_sp, thrust))
    time.sleep(1.0)
    worst = 0.0
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        e = tel.attitude_euler()
        worst = max(worst, abs(e.roll_deg - roll_sp), abs(e.pitch_deg - pitch_sp),
                    abs(_wrap_deg(e.yaw_deg - yaw_sp)))
        time.sleep(0.05)
    assert tel.flight_mode() == FlightMode.OFFBOARD
    assert worst < ATT_TOL_DEG, f"attitude error {worst:.2f} deg; {state()}"
    report = {"position_err_m": round(pos_err, 3), "yaw_err_deg": round(yaw_err, 3),
              "attitude_err_deg": round(worst, 3)}

    # back to the position setpoint, then offboard stop -> HOLD where it is
    off.set_position_ned(PositionNedYaw(*target, yaw_sp))
    _wait(lambda: dist(pos(), target) < POS_TOL_M, 15.0, "back at the setpoint", state)
    time.sleep(1.0)
    off.stop()
    _wait(mode_is(FlightMode.HOLD), 2.0, "HOLD after offboard.stop()", state)
    p_hold = pos()
    drift = 0.0
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        drift = max(drift, dist(pos(), p_hold))
        time.sleep(0.05)
    assert drift < HOLD_DRIFT_M, f"drift {drift:.3f} m in HOLD; {state()}"
    report["hold_drift_m"] = round(drift, 3)

    # setpoint loss: offboard again, then the setpoint stream stops (the plugin goes away,
    # the mode is not changed): after COM_OF_LOSS_T the vehicle holds by itself
    off.set_position_ned(PositionNedYaw(*pos(), yaw_sp))
    time.sleep(0.3)
    off.start()
    _wait(mode_is(FlightMode.OFFBOARD), 3.0, "OFFBOARD again", state)
    time.sleep(0.5)
    loss_t = param.get_param_float("COM_OF_LOSS_T")
    off.destroy()
    t_lost = time.monotonic()
    _wait(mode_is(FlightMode.HOLD), loss_t + 2.5, "HOLD after setpoint loss", state)
    report["loss_to_hold_s"] = round(time.monotonic() - t_lost, 2)
    assert report["loss_to_hold_s"] > 0.8 * loss_t  # not before COM_OF_LOSS_T
    p_hold = pos()
    time.sleep(1.0)
    assert dist(pos(), p_hold) < HOLD_DRIFT_M, state()

    # land: touch down, disarm on the ground
    action.land()
    _wait(mode_is(FlightMode.LAND), 3.0, "LAND", state)
    _wait(lambda: tel.landed_state() == LandedState.ON_GROUND and not tel.armed(), 25.0,
          "landed and disarmed", state)
    assert abs(pos()[2]) < 0.05, state()
    assert a.proc.poll() is None
    report["flight_s"] = round(time.monotonic() - t_start, 1)
    print("mavsdk flight:", report)
    assert report["flight_s"] < 90.0
