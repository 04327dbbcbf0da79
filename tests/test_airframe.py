"""Packet-level tests of the airframe process: real processes, real UDP on 127.0.0.1."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol import frames as fr
from protocol import mavlink as pm
from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS
from sitl.model.quaternion import R1, quat_from_euler
from sitl.pytest_plugin import payload, step_messages

G = 9.81
MASS = 0.5
FMAX = 4.0
HOVER_N = 0.25 * MASS * G
HOVER = [HOVER_N / FMAX] * 4
DT_US = 4000
REPO = Path(__file__).resolve().parents[1]


def counts(msgs) -> dict:
    c: dict = {}
    for m in msgs:
        c[m.get_type()] = c.get(m.get_type(), 0) + 1
    return c


def request(c, msgid: int, mtype: str, timeout: float = 3.0):
    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, float(msgid))
    assert ack.result == M.MAV_RESULT_ACCEPTED
    return c.wait(mtype, timeout)


# ------------------------------------------------------------------ heartbeat, telemetry

def test_heartbeat_idle_telemetry_and_lockstep_rates(airframe):
    c = airframe.client
    t0 = time.monotonic()
    hb_times, msgs = [], []
    while time.monotonic() - t0 < 2.3:
        for m in c.recv(0.5):
            msgs.append(m)
            if m.get_type() == "HEARTBEAT":
                hb_times.append(time.monotonic())
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert len(hb) in (2, 3)
    assert all(0.8 < b - a < 1.2 for a, b in zip(hb_times, hb_times[1:], strict=False))
    h = hb[0]
    assert (h.type, h.autopilot, h.mavlink_version) == (M.MAV_TYPE_QUADROTOR,
                                                        M.MAV_AUTOPILOT_PX4, 3)
    assert not h.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert h.system_status == M.MAV_STATE_STANDBY
    assert (h.get_srcSystem(), h.get_srcComponent()) == (1, 1)
    n = counts(msgs)
    assert {"SYS_STATUS", "SYSTEM_TIME", "HOME_POSITION", "ATTITUDE"} <= set(n)
    # before the first arm or command the clock stands still: the initial state, on the wall
    # clock at the idle rate (50 Hz)
    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
    assert 70 <= len(odo) <= 140 and all(o.time_usec == 0 for o in odo)
    o = odo[-1]
    assert (o.x, o.y, o.z) == (0.0, 0.0, -10.0)
    assert np.allclose(o.q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)], atol=1e-7)
    st = [m for m in msgs if m.get_type() == "SYSTEM_TIME"][0]
    assert abs(st.time_unix_usec / 1e6 - time.time()) < 10 and st.time_boot_ms == 0

    # lockstep: exactly one ODOMETRY per step, the other streams at their default rates
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    c.log.clear()
    odos = c.lockstep_run(250, HOVER)
    assert odos[-1].time_usec == 250 * DT_US
    n = counts(step_messages(c.log))
    assert n == {"ODOMETRY": 250, "ATTITUDE": 50, "ATTITUDE_QUATERNION": 50,
                 "LOCAL_POSITION_NED": 50, "GLOBAL_POSITION_INT": 10, "HIGHRES_IMU": 50,
                 "ACTUATOR_OUTPUT_STATUS": 50, "HOME_POSITION": 1}
    assert [m.time_usec for m in step_messages(c.log) if m.get_type() == "ODOMETRY"] == \
        [k * DT_US for k in range(1, 251)]
    act = [m for m in c.log if m.get_type() == "ACTUATOR_OUTPUT_STATUS"][-1]
    assert act.active == 0b1111 and np.allclose(act.actuator[:4], HOVER_N, rtol=1e-6)
    imu = [m for m in c.log if m.get_type() == "HIGHRES_IMU"][-1]
    assert math.isclose(imu.zacc, -G, rel_tol=1e-5) and abs(imu.xacc) < 1e-9
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_ACTIVE


# ------------------------------------------------------------------ frames

def _quat_from_matrix(R):
    w = math.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def test_resting_at_a_known_attitude_reads_correctly_in_ned_frd(airframe_factory):
    a = airframe_factory("--euler-deg", "10,-20,30", "--position", "1,2,3")
    c = a.client
    att = c.wait("ATTITUDE")
    # paper roll 10 (left up = right wing down), pitch -20 (nose up), yaw 30 (from East, CCW)
    assert math.degrees(att.roll) == pytest.approx(10.0, abs=1e-4)
    assert math.degrees(att.pitch) == pytest.approx(20.0, abs=1e-4)
    assert math.degrees(att.yaw) == pytest.approx(60.0, abs=1e-4)
    assert (att.rollspeed, att.pitchspeed, att.yawspeed) == (0.0, 0.0, 0.0)
    lp = c.wait("LOCAL_POSITION_NED")
    assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, -3.0))
    o = c.wait("ODOMETRY")
    q = np.asarray(quat_from_euler(*np.radians([10.0, -20.0, 30.0])))
    expect = _quat_from_matrix(fr.T_EARTH @ np.asarray(R1(q)) @ fr.T_BODY)
    assert abs(abs(float(np.dot(o.q, expect))) - 1.0) < 1e-6
    aq = c.wait("ATTITUDE_QUATERNION")
    assert np.allclose([aq.q1, aq.q2, aq.q3, aq.q4], o.q, atol=1e-7)
    # at rest the accelerometer reads the support: (g sin(pitch), -g sin(roll) cos(pitch),
    # -g cos(roll) cos(pitch)) in FRD with MAVLink's roll and pitch
    imu = c.wait("HIGHRES_IMU")
    r, p = math.radians(10.0), math.radians(20.0)
    assert (imu.xacc, imu.yacc, imu.zacc) == pytest.approx(
        (G * math.sin(p), -G * math.sin(r) * math.cos(p), -G * math.cos(r) * math.cos(p)),
        abs=1e-4)
    gp = c.wait("GLOBAL_POSITION_INT")
    assert gp.relative_alt == 3000 and gp.hdg == 6000
    lat, lon = pm.Telemetry().latlon(2.0, 1.0)
    assert (gp.lat, gp.lon) == (round(lat * 1e7), round(lon * 1e7))


# ------------------------------------------------------------------ hover, arm

def test_exact_hover_thrusts_in_lockstep_hold_within_1mm_for_10s(airframe):
    c = airframe.client
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    odos = c.lockstep_run(2500, HOVER)
    assert odos[-1].time_usec == 10_000_000
    dev = max(math.dist((o.x, o.y, o.z), (0.0, 0.0, -10.0)) for o in odos)
    assert dev <= 1e-3
    ang = max(abs(abs(float(np.dot(o.q, [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]))) - 1)
              for o in odos)
    assert ang < 1e-6


def test_arm_disarm_and_the_armed_flag(airframe):
    c = airframe.client
    # disarmed: commands advance the clock but produce no thrust -> free fall
    odos = c.lockstep_run(50, HOVER)
    o = odos[-1]
    assert o.z == pytest.approx(-10.0 + 0.5 * G * 0.2 ** 2, abs=1e-5)
    assert o.vz == pytest.approx(G * 0.2, abs=1e-5)
    act = request(c, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, "ACTUATOR_OUTPUT_STATUS")
    assert act.actuator[:4] == [0.0] * 4
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED

    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == M.MAV_STATE_ACTIVE
    v0 = c.odometry().vz
    o = c.lockstep_run(50, HOVER)[-1]
    assert o.vz == pytest.approx(v0, abs=1e-5)  # armed, hover thrust: no acceleration
    act = request(c, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, "ACTUATOR_OUTPUT_STATUS")
    assert act.actuator[:4] == pytest.approx([HOVER_N] * 4, rel=1e-6)

    # armed, but the command does not carry the armed flag: no thrust
    o2 = c.lockstep_run(25, HOVER, armed=False)[-1]
    assert o2.vz - o.vz == pytest.approx(G * 0.1, abs=1e-5)
    ack = c.arm(False)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    o3 = c.lockstep_run(25, HOVER)[-1]
    assert o3.vz - o2.vz == pytest.approx(G * 0.1, abs=1e-5)
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_STANDBY
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 7.0).result == M.MAV_RESULT_DENIED


# ------------------------------------------------------------------ parameters

def test_params_list_read_set_with_effect(airframe):
    c = airframe.client
    p = c.params()
    assert len(p) == len(PARAMS)
    assert p["QS_MASS"] == pytest.approx(MASS) and p["QS_FMAX"] == FMAX
    assert p["QS_IXX"] == pytest.approx(0.005) and p["QS_IZZ"] == pytest.approx(0.009)
    assert p["QS_ARM_L"] == pytest.approx(0.25) and p["QS_YAW_E"] == pytest.approx(0.05)
    assert (p["QS_REVERSIBLE"], p["QS_CTRL_RATE"], p["QS_PHYS_RATE"]) == (1, 250, 1000)
    assert p["QS_FS_TIMEOUT"] == pytest.approx(0.5) and p["QS_LOCKSTEP"] == 1
    c.send(c.mav.param_request_read_encode(1, 1, b"", PARAM_INDEX["QS_REVERSIBLE"]))
    v = c.wait("PARAM_VALUE")
    assert v.param_id == "QS_REVERSIBLE" and v.param_type == M.MAV_PARAM_TYPE_INT32
    assert v.param_count == len(PARAMS)

    assert c.param_set("QS_MASS", 1.0) == 1.0
    assert c.param_get("QS_MASS") == 1.0
    assert c.param_set("QS_MASS", -1.0) == 1.0  # rejected: unchanged
    assert c.param_set("QS_STEP", 123.0) == 0.0  # read-only
    assert c.param_get("QS_RX_RANGE") == 2.0
    # the 0.5 kg hover thrusts now hold half the weight of 1 kg: a = g / 2 downwards
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    o = c.lockstep_run(50, HOVER)[-1]
    assert o.vz == pytest.approx(0.5 * G * 0.2, abs=1e-5)
    assert c.param_set("QS_CTRL_RATE", 100.0) == 250.0  # rates only before the start
    assert c.param_set("QS_FMAX", 8.0) == 8.0  # same controls, twice the thrust: holds 1 kg
    o2 = c.lockstep_run(50, HOVER)[-1]
    assert o2.vz == pytest.approx(o.vz, abs=1e-5)
    act = request(c, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, "ACTUATOR_OUTPUT_STATUS")
    assert act.actuator[:4] == pytest.approx([2 * HOVER_N] * 4, rel=1e-6)


# ------------------------------------------------------------------ message interval, request

def test_message_interval_and_request_message(airframe):
    c = airframe.client
    ACC, DEN, UNS = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED
    SMI, GMI = M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL
    assert c.command(SMI, M.MAVLINK_MSG_ID_ATTITUDE, 100_000).result == ACC
    assert c.command(SMI, M.MAVLINK_MSG_ID_HIGHRES_IMU, -1).result == ACC
    assert c.command(SMI, 12345, 1000).result == UNS
    assert c.command(SMI, M.MAVLINK_MSG_ID_ATTITUDE, -5).result == DEN
    assert c.command(SMI, M.MAVLINK_MSG_ID_ATTITUDE, math.nan).result == DEN
    assert c.command(SMI, M.MAVLINK_MSG_ID_HEARTBEAT, 100_000).result == DEN
    assert c.command(GMI, M.MAVLINK_MSG_ID_ATTITUDE).result == ACC
    assert c.wait("MESSAGE_INTERVAL").interval_us == 100_000
    assert c.arm().result == ACC
    c.log.clear()
    c.lockstep_run(250, HOVER)
    n = counts(step_messages(c.log))
    assert n["ATTITUDE"] == 10 and "HIGHRES_IMU" not in n and n["ODOMETRY"] == 250
    assert c.command(SMI, M.MAVLINK_MSG_ID_ATTITUDE, 0).result == ACC  # back to default
    c.log.clear()
    c.lockstep_run(250, HOVER)
    assert counts(step_messages(c.log))["ATTITUDE"] == 50

    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == ACC and (ack.target_system, ack.target_component) == (255, 190)
    av = c.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert c.command(M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1).result == ACC
    assert c.wait("AUTOPILOT_VERSION").uid == av.uid
    hp = request(c, M.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION")
    assert (hp.latitude, hp.longitude, hp.altitude) == (473977420, 85455940, 488000)
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 9999).result == UNS
    assert c.command(31000).result == UNS  # a command the airframe does not know
    # a command for another system is not answered, and counted
    c.send(c.mav.command_long_encode(42, 1, SMI, 0, 30, -1, 0, 0, 0, 0, 0))
    with pytest.raises(TimeoutError):
        c.wait("COMMAND_ACK", 0.3)
    assert c.param_get("QS_RX_TARGET") == 1.0


# ------------------------------------------------------------------ lockstep details

def test_lockstep_resend_and_commands_for_other_steps(airframe):
    c = airframe.client
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    odos = c.lockstep_run(10, HOVER)
    tk = odos[-1].time_usec
    assert tk == 10 * DT_US
    got = [m for m in c.collect(0.3) if m.get_type() == "ODOMETRY"]
    assert len(got) >= 5 and all(m.time_usec == tk for m in got)  # re-sent, bounded interval
    assert c.param_get("QS_TX_RESEND") >= 5
    c.actuators(tk - DT_US, HOVER)  # a past step
    c.actuators(tk + DT_US, HOVER)  # a future step
    time.sleep(0.1)
    assert c.param_get("QS_RX_STALE") == 2.0
    assert c.param_get("QS_STEP") == 10.0
    c.actuators(tk, HOVER)
    assert c.odometry(tk + DT_US).time_usec == tk + DT_US


def test_a_slow_ground_is_not_asked_twice_a_step_but_a_lost_command_still_is(airframe):
    """The re-send waits max(QS_RESEND_MS, 4 x the ground's usual answer time): a ground
    that takes 40 ms a step (twice the default 20 ms) gets each step's telemetry once; a
    command lost after that is still asked for again, ~4 x 40 ms later."""
    c = airframe.client
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    m = c.odometry()
    c.lockstep_run(5, HOVER)  # a quick ground first
    base = c.param_get("QS_TX_RESEND")
    m = c.odometry()
    for _ in range(25):
        time.sleep(0.04)
        t = m.time_usec
        c.actuators(t, HOVER)
        m = c.wait("ODOMETRY", 3.0, lambda o, t=t: o.time_usec > t)
    # the first steps still see the 20 ms interval while the average adapts
    assert c.param_get("QS_TX_RESEND") - base <= 8
    tk = m.time_usec
    t0 = time.monotonic()
    again = c.wait("ODOMETRY", 3.0, lambda o: o.time_usec == tk)  # no command: re-sent
    waited = time.monotonic() - t0
    assert 0.08 < waited < 0.4, waited
    assert again.time_usec == tk


def test_ground_contact_stays_down_and_keeps_reporting(airframe_factory):
    a = airframe_factory("--position", "0,0,0.5")
    c = a.client
    c.lockstep_run(100, HOVER)  # disarmed: falls 0.5 m in ~0.32 s, 3.1 m/s: too fast to land
    txt = c.wait("STATUSTEXT", 3.0, lambda m: "crash" in m.text, past=True)
    assert txt.severity == M.MAV_SEVERITY_CRITICAL
    odos = c.lockstep_run(30, HOVER)
    assert all(o.z == 0.0 and (o.vx, o.vy, o.vz) == (0.0, 0.0, 0.0) for o in odos)
    assert odos[-1].time_usec > odos[0].time_usec
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")
    assert hb.system_status == M.MAV_STATE_CRITICAL
    assert c.arm().result == M.MAV_RESULT_DENIED
    assert c.param_get("QS_CRASHED") == 1.0
    assert c.wait("HEARTBEAT", 2.0).system_status == M.MAV_STATE_CRITICAL


# ------------------------------------------------------------------ real time, failsafe

def _realtime_failsafe(airframe_factory, action: str):
    a = airframe_factory("--fs-timeout", "0.3", "--fs-action", action, realtime=True)
    c = a.client
    idle = [m for m in c.collect(0.3) if m.get_type() == "ODOMETRY"]
    assert idle and all(m.time_usec == 0 for m in idle)  # waits for its autopilot
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    i = 0
    while time.monotonic() - t0 < 0.4:  # ~250 Hz of hover commands, then silence
        c.actuators(i * DT_US, HOVER, lockstep=False)
        i += 1
        time.sleep(0.004)
        c.drain()
    o = c.odometry()
    assert 0.25e6 < o.time_usec < 1.0e6  # the clock runs with the wall clock
    assert abs(o.vz) < 0.01
    txt = c.wait("STATUSTEXT", 2.0, lambda m: "failsafe" in m.text, past=True)
    assert txt.severity == M.MAV_SEVERITY_CRITICAL
    assert 0.25 < time.monotonic() - t0 - 0.4 < 1.0
    hb = c.wait("HEARTBEAT", 1.5)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    c.collect(0.2)
    act = request(c, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS, "ACTUATOR_OUTPUT_STATUS")
    o2 = c.odometry()
    assert c.param_get("QS_FS_COUNT") == 1.0
    # commands resume: failsafe ends
    c.actuators(10**9, HOVER, lockstep=False)
    assert "cleared" in c.wait("STATUSTEXT", 2.0, lambda m: "failsafe" in m.text).text
    assert request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT").system_status == \
        M.MAV_STATE_ACTIVE
    a.stop()
    assert "failsafe: no command" in a.log_text()
    return act, o2


def test_realtime_failsafe_holds_hover_thrust(airframe_factory):
    act, o = _realtime_failsafe(airframe_factory, "hover")
    assert act.actuator[:4] == pytest.approx([HOVER_N] * 4, rel=1e-6)
    assert abs(o.vz) < 0.01


def test_realtime_failsafe_cuts_motors(airframe_factory):
    act, o = _realtime_failsafe(airframe_factory, "cut")
    assert act.actuator[:4] == [0.0] * 4
    assert o.vz > 1.0  # falling


# ------------------------------------------------------------------ determinism

def test_lockstep_is_deterministic_across_processes(airframe_factory):
    a, b = airframe_factory(), airframe_factory()
    rng = np.random.default_rng(7)
    controls = [np.clip(HOVER_N / FMAX + 0.03 * rng.standard_normal(4), 0, 1).tolist()
                for _ in range(300)]
    for p in (a, b):
        assert p.client.arm().result == M.MAV_RESULT_ACCEPTED
        p.client.log.clear()
        it = iter(controls)
        p.client.lockstep_run(300, lambda m, it=it: next(it))

    def stream(p):
        return [payload(m) for m in step_messages(p.client.log)]

    sa, sb = stream(a), stream(b)
    assert len(sa) > 600 and sa == sb
    last = [m for m in a.client.log if m.get_type() == "ODOMETRY"][-1]
    assert abs(last.rollspeed) + abs(last.pitchspeed) + abs(last.yawspeed) > 1e-3  # it moved
    # a different command gives different bytes
    t = last.time_usec
    a.client.actuators(t, controls[0])
    b.client.actuators(t, controls[1])
    oa, ob = a.client.odometry(t + DT_US), b.client.odometry(t + DT_US)
    assert payload(oa) != payload(ob)


# ------------------------------------------------------------------ third-party client

def _port_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


@pytest.mark.system
def test_pymavlink_mavutil_gcs_style_client_on_px4_ports(tmp_path):
    from pymavlink import mavutil

    inst = 7
    if not (_port_free(14540 + inst) and _port_free(14580 + inst)):
        pytest.skip("PX4 SITL ports of instance 7 are in use")
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14540 + inst}")
    log = open(tmp_path / "af.log", "w")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "ground.cli", "airframe", "--instance",
                             str(inst), "--euler-deg", "10,-20,30", "--position", "1,2,3"],
                            stdout=subprocess.PIPE, stderr=log, text=True, cwd=REPO)
    try:
        line = proc.stdout.readline()
        assert f"local=0.0.0.0:{14580 + inst}" in line
        assert f"remote=127.0.0.1:{14540 + inst}" in line
        hb = conn.wait_heartbeat(timeout=10)
        assert hb is not None and hb.get_srcSystem() == inst + 1
        assert conn.target_system == inst + 1 and hb.type == M.MAV_TYPE_QUADROTOR
        att = conn.recv_match(type="ATTITUDE", blocking=True, timeout=5)
        lp = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
        gp = conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
        assert [math.degrees(v) for v in (att.roll, att.pitch, att.yaw)] == pytest.approx(
            [10.0, 20.0, 60.0], abs=1e-4)
        assert (lp.x, lp.y, lp.z) == pytest.approx((2.0, 1.0, -3.0))
        assert gp.relative_alt == 3000
        # the GCS-style client can talk back (udpin answers the sender's address)
        conn.mav.command_long_send(inst + 1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                   M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        assert conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5) is not None
        proc.send_signal(signal.SIGINT)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()
        conn.close()
    assert "stopped" in (tmp_path / "af.log").read_text()


def test_ground_host_name_resolved_or_looked_up_in_the_background(airframe_factory):
    """Compose starts the ground container after its airframes: a ground host name that
    does not resolve yet must not stop the airframe, which answers requests meanwhile (an
    unsigned sender is answered, never made a telemetry peer)."""
    named = airframe_factory("--ground-host", "localhost")
    assert named.ready["remote"] == f"127.0.0.1:{named.client.port}"
    a = airframe_factory("--ground-host", "no-such-host.invalid", "--realtime")
    assert a.ready["remote"] == "-"
    c = a.client
    assert c.recv(0.5) == []  # no default peer: nothing is sent yet
    c.send(c.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
    assert c.recv(1.2) == []  # a frame does not make its sender a peer
    hb = request(c, M.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT")  # the health probe's way
    assert hb.get_srcSystem() == 1
    assert "does not resolve yet" in a.log_text()


def test_cli_port_scheme_and_arguments():
    from ground.cli import build_parser
    from ground.ops.vehicle import airframe_config_from_args as config_from_args

    for inst, local, remote in ((3, 14583, 14543), (12, 25012, 20012)):
        args = build_parser().parse_args(["airframe", "--instance", str(inst), "--aircraft", "1"])
        cfg = config_from_args(args)
        assert (cfg.local_port, cfg.remote_port, cfg.sysid) == (local, remote, inst + 1)
        assert cfg.gcs_local_port == 18570 + inst and cfg.gcs_remote_port == 14550
    args = build_parser().parse_args(["airframe", "--scenario", "paper", "--instance", "5",
                                      "--base-port", "40000", "--realtime"])
    cfg = config_from_args(args)
    assert (cfg.local_port, cfg.remote_port, cfg.lockstep) == (45005, 40005, False)
    assert cfg.initial_state[2] > 0 and not cfg.reversible  # paper: realistic rotors


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="no sched_getscheduler")
def test_scheduling_policy_batch_in_lockstep_normal_in_real_time(airframe_factory):
    """A lockstep airframe must not preempt the ground between its command sends."""
    from sitl.vehicle.sched import set_scheduling

    lock = airframe_factory()
    rt = airframe_factory("--realtime")
    forced = airframe_factory("--sched", "normal")
    assert lock.ready["sched"] == "batch"
    assert os.sched_getscheduler(lock.proc.pid) == os.SCHED_BATCH
    assert rt.ready["sched"] == "normal"
    assert os.sched_getscheduler(rt.proc.pid) == os.SCHED_OTHER
    assert forced.ready["sched"] == "normal"
    assert os.sched_getscheduler(forced.proc.pid) == os.SCHED_OTHER
    # and answers as ever under it (the lockstep tests all fly batch airframes)
    assert lock.client.arm().result == M.MAV_RESULT_ACCEPTED
    with pytest.raises(ValueError, match="'fifo'"):
        set_scheduling("fifo", True)
