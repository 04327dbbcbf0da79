"""The PX4 identity (``docs/px4.md``): HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE,
HOME_POSITION, GLOBAL_POSITION_INT, AUTOPILOT_VERSION, COMMAND_ACKs and the MAVLink FTP NAK,
at the packet level against real airframe processes (and the builders in process). The
GENERIC identity stays available with ``--personality generic``."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest
from pymavlink import mavutil

from protocol import mavlink as pm
from protocol import px4
from protocol.mavlink import M
from sitl.vehicle import ftp, streams

GROUND = ("--position", "0,0,0")  # landed at the origin
UNS = M.MAV_RESULT_UNSUPPORTED
ACC = M.MAV_RESULT_ACCEPTED
PX4_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | M.MAV_SYS_STATUS_SENSOR_GPS)


def _ftp_request(seq: int, opcode: int, data: bytes = b"", session: int = 0,
                 offset: int = 0) -> list[int]:
    head = (seq.to_bytes(2, "little") + bytes([session, opcode, len(data), 0, 0, 0])
            + offset.to_bytes(4, "little"))
    return list((head + data).ljust(251, b"\0"))


def _hb(c, cond=None, timeout=3.0):
    return c.wait("HEARTBEAT", timeout, cond)


# ------------------------------------------------------------------ builders, in process

@pytest.mark.parametrize("mode, name, flags", [
    (px4.MANUAL, "MANUAL", M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
     | M.MAV_MODE_FLAG_STABILIZE_ENABLED),
    (px4.TAKEOFF, "TAKEOFF", M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
     | M.MAV_MODE_FLAG_STABILIZE_ENABLED),
    (px4.HOLD, "LOITER", M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
     | M.MAV_MODE_FLAG_STABILIZE_ENABLED),
    (px4.LAND, "LAND", M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
     | M.MAV_MODE_FLAG_STABILIZE_ENABLED),
    (px4.OFFBOARD, "OFFBOARD", M.MAV_MODE_FLAG_STABILIZE_ENABLED),
])
def test_px4_heartbeat_modes_read_back_by_pymavlink(mode, name, flags):
    """custom_mode = main << 16 | sub << 24; base_mode as PX4's HEARTBEAT.hpp derives it from
    control_mode.cpp (no GUIDED in OFFBOARD); pymavlink's mode_string_v10 (MAVProxy's
    mode names) reads the PX4 name back."""
    for armed in (False, True):
        base = px4.base_mode(mode, armed)
        hb = pm.heartbeat(armed, M.MAV_STATE_ACTIVE, M.MAV_AUTOPILOT_PX4, base,
                          mode.custom_mode)
        hb.pack(M.MAVLink(None, 1, 1))
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == (mode.main << 16) | (mode.sub << 24)
        want = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | flags
        want |= M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
        assert hb.base_mode == want
        assert mavutil.mode_string_v10(hb) == name
    # body rates or actuators in OFFBOARD: no attitude control, no STABILIZE
    assert px4.base_mode(px4.OFFBOARD, True, attitude_controlled=False) == (
        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED)


def test_generic_builders_unchanged():
    hb = pm.heartbeat(False, M.MAV_STATE_STANDBY)
    assert (hb.autopilot, hb.custom_mode, hb.base_mode) == (
        M.MAV_AUTOPILOT_GENERIC, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    ss = pm.sys_status(5, 0, 0, 0)
    g = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    assert (ss.onboard_control_sensors_present, ss.onboard_control_sensors_enabled,
            ss.onboard_control_sensors_health) == (g, g, g)
    av = pm.autopilot_version(3)
    assert av.capabilities == (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                               | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
    assert av.flight_sw_version == (0 << 24 | 1 << 16 | 0 << 8 | M.FIRMWARE_VERSION_TYPE_DEV)


def test_px4_sys_status_prearm_and_fence_bits():
    ok = pm.sys_status(1, 0, 0, 0, pm.SENSORS_PX4, True, pm.HEALTHY_ABSENT_PX4)
    no = pm.sys_status(1, 0, 0, 0, pm.SENSORS_PX4, False, pm.HEALTHY_ABSENT_PX4)
    for m in (ok, no):
        assert m.onboard_control_sensors_present & PX4_SENSORS == PX4_SENSORS
        assert m.onboard_control_sensors_enabled & PX4_SENSORS == PX4_SENSORS
        assert m.onboard_control_sensors_health & PX4_SENSORS == PX4_SENSORS
        assert m.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK
        # a geofence is not present, but healthy: no spurious "fence breach" in MAVProxy
        assert not m.onboard_control_sensors_present & M.MAV_SYS_STATUS_GEOFENCE
        assert m.onboard_control_sensors_health & M.MAV_SYS_STATUS_GEOFENCE
        assert (m.voltage_battery, m.current_battery, m.battery_remaining) == (65535, -1, -1)
    assert ok.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert not no.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK


def _stub(**kw) -> SimpleNamespace:
    """What the stream builders read of an ``Airframe``."""
    v = SimpleNamespace(personality="px4", armed=False, crashed=False,
                        system_status=M.MAV_STATE_STANDBY, mode=px4.HOLD,
                        landed_state=M.MAV_LANDED_STATE_ON_GROUND, armable=lambda: None,
                        commander=SimpleNamespace(direct=False, kind=1), sysid=3,
                        counters={"QS_RX_OK": 10, "QS_RX_BAD": 0, "QS_TX_RESEND": 0})
    for k, val in kw.items():
        setattr(v, k, val)
    return v


def test_stream_builders_follow_the_vehicle():
    hb = streams.heartbeat(_stub())
    assert (hb.autopilot, hb.custom_mode, hb.base_mode) == (
        M.MAV_AUTOPILOT_PX4, px4.HOLD.custom_mode, px4.base_mode(px4.HOLD, False))
    # OFFBOARD under direct actuator control (the ground's rotor link): no STABILIZE
    hb = streams.heartbeat(_stub(mode=px4.OFFBOARD, armed=True,
                                 commander=SimpleNamespace(direct=True, kind=1)))
    assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
    assert mavutil.mode_string_v10(hb) == "OFFBOARD"
    # PREARM_CHECK: healthy when armable or armed, not when arming would be refused
    refused = _stub(armable=lambda: "vehicle crashed")
    assert not streams.sys_status(refused).onboard_control_sensors_health & pm.PREARM_CHECK
    assert streams.sys_status(_stub()).onboard_control_sensors_health & pm.PREARM_CHECK
    assert streams.sys_status(_stub(armed=True, armable=lambda: "landing")) \
        .onboard_control_sensors_health & pm.PREARM_CHECK
    # a status change is a new key (HEARTBEAT and EXTENDED_SYS_STATE at once)
    k0 = streams.status_key(_stub())
    assert streams.status_key(_stub(mode=px4.TAKEOFF)) != k0
    assert streams.status_key(_stub(landed_state=M.MAV_LANDED_STATE_IN_AIR)) != k0
    assert streams.status_key(_stub(armed=True)) != k0
    assert streams.status_key(_stub()) == k0
    # the generic identity
    g = _stub(personality="generic")
    hb = streams.heartbeat(g)
    assert (hb.autopilot, hb.custom_mode) == (M.MAV_AUTOPILOT_GENERIC, 0)
    assert streams.sys_status(g).onboard_control_sensors_present == pm.SENSORS_GENERIC


@pytest.mark.parametrize("opcode, kind, error", [
    (ftp.CMD_OPEN_FILE_RO, ftp.RSP_NAK, ftp.ERR_FILE_NOT_FOUND),
    (ftp.CMD_LIST_DIRECTORY, ftp.RSP_NAK, ftp.ERR_FILE_NOT_FOUND),
    (16, ftp.RSP_NAK, ftp.ERR_UNKNOWN_COMMAND),  # ListDirectoryWithTime
    (ftp.CMD_BURST_READ_FILE, ftp.RSP_NAK, ftp.ERR_INVALID_SESSION),
    (ftp.CMD_READ_FILE, ftp.RSP_NAK, ftp.ERR_INVALID_SESSION),
    (ftp.CMD_TERMINATE_SESSION, ftp.RSP_NAK, ftp.ERR_INVALID_SESSION),
    (ftp.CMD_CREATE_FILE, ftp.RSP_NAK, ftp.ERR_FILE_PROTECTED),
    (ftp.CMD_CALC_FILE_CRC32, ftp.RSP_NAK, ftp.ERR_FILE_NOT_FOUND),
    (99, ftp.RSP_NAK, ftp.ERR_UNKNOWN_COMMAND),
    (ftp.CMD_RESET_SESSIONS, ftp.RSP_ACK, None),
    (ftp.CMD_NONE, ftp.RSP_ACK, None),
])
def test_ftp_reply_payload(opcode, kind, error):
    req = _ftp_request(0xFFFF if opcode == 99 else 41, opcode, b"@PARAM/param.pck", session=3,
                       offset=1234)
    out = bytes(ftp.reply_payload(req))
    assert len(out) == 251
    seq = int.from_bytes(out[0:2], "little")
    assert seq == (0 if opcode == 99 else 42)  # seq + 1 (wrapping)
    assert out[2] == 3 and out[3] == kind and out[5] == opcode
    assert int.from_bytes(out[8:12], "little") == 1234
    if error is None:
        assert out[4] == 0 and out[12:] == bytes(239)
    else:
        assert out[4] == 1 and out[12] == error and out[13:] == bytes(238)


def test_ftp_replies_are_not_answered():
    for op in (ftp.RSP_ACK, ftp.RSP_NAK, 200):
        assert ftp.reply_payload(_ftp_request(1, op)) is None
    # MAVLink 2 trims trailing zeros: a short payload is padded, not refused
    assert bytes(ftp.reply_payload([5, 0, 0, 4]))[3] == ftp.RSP_NAK


# ------------------------------------------------------------------ packet level

def test_px4_heartbeat_status_and_arm(airframe_factory):
    a = airframe_factory(*GROUND, realtime=True)
    c = a.client
    hb = _hb(c)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (M.MAV_TYPE_QUADROTOR,
                                                           M.MAV_AUTOPILOT_PX4, 3)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (a.sysid, 1)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    main, sub = px4.decode_custom_mode(hb.custom_mode)
    mode = px4.mode_of(main, sub)
    assert mode is not None and hb.base_mode == px4.base_mode(mode, False)
    assert mavutil.mode_string_v10(hb) in {"LOITER", "MANUAL"}
    # arming: a HEARTBEAT showing it goes out at once, not at the next second
    c.drain()
    t0 = time.monotonic()
    assert c.arm().result == ACC
    hb = _hb(c, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=2.0)
    assert time.monotonic() - t0 < 0.7
    assert hb.system_status == M.MAV_STATE_ACTIVE and hb.autopilot == M.MAV_AUTOPILOT_PX4
    ss = c.wait("SYS_STATUS", 2.0)
    assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK  # armed
    assert c.arm(False).result == ACC
    hb = _hb(c, lambda m: not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=2.0)
    assert hb.system_status == M.MAV_STATE_STANDBY


def test_px4_telemetry_health_home_and_landed_state(airframe_factory):
    """What MAVSDK's health_all_ok needs (gyro, accel and magnetometer healthy, GPS present
    and healthy, a HOME_POSITION), PREARM_CHECK when armable, the landed state, and the
    position in GLOBAL_POSITION_INT."""
    a = airframe_factory(*GROUND, realtime=True)
    c = a.client
    ss = c.wait("SYS_STATUS", 3.0)
    for f in ("present", "enabled", "health"):
        assert getattr(ss, f"onboard_control_sensors_{f}") & PX4_SENSORS == PX4_SENSORS
    assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK  # armable
    es = c.wait("EXTENDED_SYS_STATE", 3.0)
    assert es.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert es.vtol_state == M.MAV_VTOL_STATE_UNDEFINED
    gp = c.wait("GLOBAL_POSITION_INT", 3.0)
    assert (gp.lat, gp.lon, gp.alt, gp.relative_alt) == (473977420, 85455940, 488000, 0)
    # HOME_POSITION on REQUEST_MESSAGE (MAVSDK asks every 2 s until it has one)
    c.drain()
    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
    assert ack.result == ACC and (ack.target_system, ack.target_component) == (255, 190)
    hp = c.wait("HOME_POSITION", 2.0)
    assert (hp.latitude, hp.longitude, hp.altitude) == (473977420, 85455940, 488000)
    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
    assert ack.result == ACC
    assert c.wait("EXTENDED_SYS_STATE", 2.0).landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_px4_autopilot_version_capabilities(airframe_factory):
    a = airframe_factory(*GROUND)
    c = a.client
    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACC
    av = c.wait("AUTOPILOT_VERSION", 2.0)
    assert av.capabilities == pm.CAPS_PX4
    for bit in ("MAVLINK2", "PARAM_ENCODE_BYTEWISE", "PARAM_FLOAT", "COMMAND_INT",
                "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"):
        assert av.capabilities & getattr(M, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    for bit in ("FTP", "MISSION_INT", "MISSION_FLOAT", "MISSION_FENCE", "MISSION_RALLY",
                "RESERVED2", "TERRAIN", "FLIGHT_TERMINATION", "PARAM_ENCODE_C_CAST",
                "SET_POSITION_TARGET_GLOBAL_INT"):  # what we do not do is not claimed
        assert not av.capabilities & getattr(M, f"MAV_PROTOCOL_CAPABILITY_{bit}"), bit
    assert av.flight_sw_version >> 8 == 0x000100 and av.uid & 0xFFFF == a.sysid


def test_commands_long_and_int_acknowledged_to_the_sender(airframe_factory):
    """Every COMMAND_LONG and COMMAND_INT for us gets one COMMAND_ACK addressed to its
    sender, UNSUPPORTED for what the vehicle does not do, before the lockstep clock moves
    (within the step)."""
    a = airframe_factory(*GROUND)
    c = a.client
    assert c.arm().result == ACC
    o = c.odometry()
    for cmd in (M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, 31000):
        c.send(c.mav.command_long_encode(a.sysid, 1, cmd, 0, 0, 0, 0, 0, 0, 0, 0))
        ack = c.wait("COMMAND_ACK", 1.0, lambda m, cmd=cmd: m.command == cmd)
        assert ack.result == UNS
        assert (ack.target_system, ack.target_component) == (255, 190)
        c.send(c.mav.command_int_encode(a.sysid, 1, M.MAV_FRAME_GLOBAL_INT, cmd, 0, 0,
                                        0, 0, 0, 0, 473977420, 85455940, 500.0))
        ack = c.wait("COMMAND_ACK", 1.0, lambda m, cmd=cmd: m.command == cmd)
        assert ack.result == UNS
        assert (ack.target_system, ack.target_component) == (255, 190)
    # a command from another sender (system 42, component 7) is answered to it
    other = c.mav.srcSystem, c.mav.srcComponent
    c.mav.srcSystem, c.mav.srcComponent = 42, 7
    c.send(c.mav.command_long_encode(a.sysid, 1, 31000, 0, 0, 0, 0, 0, 0, 0, 0))
    ack = c.wait("COMMAND_ACK", 1.0, lambda m: m.command == 31000)
    assert (ack.target_system, ack.target_component) == (42, 7)
    c.mav.srcSystem, c.mav.srcComponent = other
    # no step was answered meanwhile: the clock still stands at the same step
    assert all(m.time_usec <= o.time_usec for m in c.log if m.get_type() == "ODOMETRY")


def test_ftp_answered_with_a_nak_at_once(airframe_factory):
    a = airframe_factory(*GROUND)
    c = a.client
    c.drain()
    t0 = time.monotonic()
    c.send(c.mav.file_transfer_protocol_encode(
        0, a.sysid, 1, _ftp_request(7, ftp.CMD_OPEN_FILE_RO, b"@PARAM/param.pck?withdefaults=1")))
    r = c.wait("FILE_TRANSFER_PROTOCOL", 1.0)
    assert time.monotonic() - t0 < 0.5
    p = bytes(r.payload)
    assert (r.target_network, r.target_system, r.target_component) == (0, 255, 190)
    assert int.from_bytes(p[0:2], "little") == 8 and p[3] == ftp.RSP_NAK
    assert p[5] == ftp.CMD_OPEN_FILE_RO and p[4] == 1 and p[12] == ftp.ERR_FILE_NOT_FOUND
    # a listing with times: unknown command (clients fall back to a plain listing)
    c.send(c.mav.file_transfer_protocol_encode(0, 0, 0, _ftp_request(8, 16, b"/")))
    p = bytes(c.wait("FILE_TRANSFER_PROTOCOL", 1.0).payload)
    assert p[3] == ftp.RSP_NAK and p[5] == 16 and p[12] == ftp.ERR_UNKNOWN_COMMAND
    # a reply, or a request for another system, is not answered
    c.send(c.mav.file_transfer_protocol_encode(0, a.sysid, 1, _ftp_request(9, ftp.RSP_NAK)))
    c.send(c.mav.file_transfer_protocol_encode(0, 77, 1, _ftp_request(10, ftp.CMD_OPEN_FILE_RO)))
    with pytest.raises(TimeoutError):
        c.wait("FILE_TRANSFER_PROTOCOL", 0.5)
    assert c.param_get("QS_RX_TARGET") >= 1.0


def test_generic_personality_keeps_todays_identity(airframe_factory):
    a = airframe_factory("--personality", "generic")
    c = a.client
    hb = _hb(c)
    assert (hb.autopilot, hb.custom_mode) == (M.MAV_AUTOPILOT_GENERIC, 0)
    assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    g = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    ss = c.wait("SYS_STATUS", 3.0)
    assert (ss.onboard_control_sensors_present, ss.onboard_control_sensors_health) == (g, g)
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE,
                     M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == ACC
    assert c.wait("AUTOPILOT_VERSION", 2.0).capabilities == pm.CAPS_GENERIC
    assert c.arm().result == ACC
    hb = _hb(c, lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, timeout=2.0)
    assert hb.base_mode == M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
