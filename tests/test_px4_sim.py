"""``quadswarm airframe --backend px4`` against a peer that plays PX4's side of its simulator
link as ``src/modules/simulation/simulator_mavlink/SimulatorMavlink.cpp`` does: it connects
over TCP, sends HEARTBEAT and MAV_CMD_SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION, reads
HIL_SENSOR with the ``fields_updated`` masks of SimulatorMavlink.hpp, HIL_GPS and
HIL_STATE_QUATERNION in PX4's units, and answers each HIL_SENSOR with one
HIL_ACTUATOR_CONTROLS (``mode`` 1 | 128 when armed, ``flags`` 1: lockstep). No PX4 binary is
run. Plus the airframe file ``docker/px4/4100_quadswarm_plus`` against our physics (3)."""

from __future__ import annotations

import math
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from protocol import px4_sim as ps
from protocol.frames import quat_to_matrix
from sitl.model.dynamics import thrust_and_torque

REPO = Path(__file__).resolve().parents[1]
AIRFRAME_FILE = REPO / "docker" / "px4" / "4100_quadswarm_plus"
HOME = ps.DEFAULT_HOME
G = 9.81
MASS, FMAX, ARM, YAW_E = 0.5, 4.0, 0.25, 0.05  # the landed scenario's airframe
ZERO16 = [0.0] * 16


# -- pure -------------------------------------------------------------------------------
def test_constants_follow_simulator_mavlink():
    assert (ps.FIELDS_ACCEL, ps.FIELDS_GYRO, ps.FIELDS_MAG) == (0x7, 0x38, 0x1C0)
    assert ps.FIELDS_BARO == 0x1A00 == (1 << 9) | (1 << 11) | (1 << 12)
    assert ps.FIELDS_ALL == 0x1BFF and not ps.FIELDS_ALL & ps.FIELDS_DIFF_PRESS
    assert (ps.sim_port(0), ps.sim_port(3)) == (4560, 4563)
    with pytest.raises(ValueError):
        ps.sim_port(-1)
    assert ps.MODE_FLAG_ARMED == mav2.MAV_MODE_FLAG_SAFETY_ARMED == 128


def test_sensor_fields_at_rest_and_tilted():
    x = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0.1, 0.2, 0.3]
    f = ps.hil_sensor_fields(4000, x, (0.0, 0.0, G))
    assert (f["xacc"], f["yacc"], f["zacc"]) == (0.0, -0.0, -G)  # FRD: up is -z
    assert (f["xgyro"], f["ygyro"], f["zgyro"]) == (0.1, -0.2, -0.3)
    assert f["pressure_alt"] == HOME[2] and f["diff_pressure"] == 0.0
    assert f["abs_pressure"] == pytest.approx(955.98, abs=0.05)  # ISA at 488 m, hPa
    assert f["temperature"] == pytest.approx(15 - 0.0065 * 488)
    up = ps.hil_sensor_fields(0, [0, 0, 10.0] + x[3:], (0, 0, G))
    assert HOME[2] + 10 == up["pressure_alt"]
    assert f["abs_pressure"] - up["abs_pressure"] == pytest.approx(1.13, abs=0.02)  # ~12 Pa/m
    rng = np.random.default_rng(1)
    acc = np.array([[v[k] for k in ("xacc", "yacc", "zacc")] for v in
                    (ps.hil_sensor_fields(0, x, (0, 0, G), rng=rng, noise=(0.1, 0.0))
                     for _ in range(400))])
    assert acc.std(axis=0) == pytest.approx([0.1] * 3, rel=0.2)


def test_magnetic_field_models():
    b = ps.earth_field_ned_gauss(HOME[0], HOME[1])
    decl = math.degrees(math.atan2(b[1], b[0]))
    incl = math.degrees(math.atan2(b[2], math.hypot(b[0], b[1])))
    assert 0.45 < np.linalg.norm(b) < 0.5 and 2 < decl < 4.5 and 62 < incl < 65
    d = ps.dipole_field_ned_gauss(HOME[0], HOME[1])  # the model away from the table
    assert 0.4 < np.linalg.norm(d) < 0.55 and d[0] > 0 and d[2] > 0
    eq = ps.dipole_field_ned_gauss(-9.84, -72.7)  # geomagnetic equator: horizontal, north
    assert abs(eq[2]) < 0.03 and eq[0] > 0.25
    south = ps.earth_field_ned_gauss(-33.9, 151.2)  # Sydney: points up
    assert south[2] < 0 and 0.2 < np.linalg.norm(south) < 0.7
    # level, nose East (paper yaw 0): body FRD x = East, y = South
    f = ps.hil_sensor_fields(0, [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], (0, 0, G))
    assert (f["xmag"], f["ymag"], f["zmag"]) == pytest.approx((b[1], -b[0], b[2]))


def test_gps_and_state_fields():
    geo = ps.LocalGeo(HOME)
    x = [50.0, 100.0, 3.0, 1.0, 2.0, -0.5, 1, 0, 0, 0, 0, 0, 0]  # 100 m N, 50 m E, 3 m up
    g = ps.hil_gps_fields(123, x, geo)
    # WGS-84 at 47.4 deg: 111.18 km per degree of latitude, 75.4 km per degree of longitude
    assert (g["lat"] - round(HOME[0] * 1e7)) == pytest.approx(100 / 111180 * 1e7, abs=20)
    assert (g["lon"] - round(HOME[1] * 1e7)) == pytest.approx(50 / 75400 * 1e7, abs=30)
    assert g["alt"] == 491000 and (g["vn"], g["ve"], g["vd"]) == (200, 100, 50)
    assert g["vel"] == 224 and g["cog"] == pytest.approx(2657, abs=1)  # atan2(1, 2)
    assert (g["fix_type"], g["satellites_visible"], g["eph"], g["epv"]) == (3, 10, 30, 40)
    assert ps.hil_gps_fields(0, [0.0] * 6 + [1, 0, 0, 0] + [0] * 3)["cog"] == 65535
    s = ps.hil_state_quaternion_fields(0, x, (0.0, 0.0, G), G, geo)
    assert (s["lat"], s["lon"], s["alt"]) == (g["lat"], g["lon"], g["alt"])
    assert (s["vx"], s["vy"], s["vz"]) == (200, 100, 50) and s["zacc"] == 0
    assert s["attitude_quaternion"] == pytest.approx([math.sqrt(0.5), 0, 0, math.sqrt(0.5)])


def test_actuator_controls_to_thrusts():
    c = [0.5, 0.25, 1.0, 0.0] + [0.0] * 12
    assert ps.actuator_controls_to_thrusts(c, 1 | 128, 4.0) == [2.0, 1.0, 4.0, 0.0]
    assert ps.actuator_controls_to_thrusts(c, 1, 4.0) == [0.0] * 4  # disarmed
    assert ps.actuator_controls_to_thrusts([0.9] * 16, 0, 4.0) == [0.0] * 4
    assert ps.actuator_controls_to_thrusts(c, 129, 4.0, (3, 2, 1, 0)) == [0.0, 4.0, 1.0, 2.0]
    for bad in (math.nan, math.inf, -0.1, 1.5):
        assert ps.actuator_controls_to_thrusts([bad] + c[1:], 129, 4.0) is None
    assert ps.actuator_controls_to_thrusts([math.nan] * 16, 1, 4.0) == [0.0] * 4


def parse_airframe(path: Path) -> dict[str, float]:
    """The ``param set-default NAME VALUE`` lines of a PX4 posix airframe file."""
    out = {}
    for line in path.read_text().splitlines():
        m = re.match(r"\s*param set-default\s+(\w+)\s+(\S+)\s*$", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def test_airframe_file_matches_our_physics():
    """For each PX4 motor n (rotor n of (3), ``controls[n-1]``), PX4's effectiveness per
    newton (ActuatorEffectivenessRotors.cpp: position x axis - KM axis, axis (0, 0, -1) FRD)
    equals the torque our physics (3) gives that rotor, in FRD."""
    text = AIRFRAME_FILE.read_text()
    assert text.startswith("#!/bin/sh") and ". ${R}etc/init.d/rc.mc_defaults" in text
    p = parse_airframe(AIRFRAME_FILE)
    assert (p["CA_AIRFRAME"], p["CA_ROTOR_COUNT"], p["COM_RC_IN_MODE"]) == (0, 4, 4)
    assert p["MPC_THR_HOVER"] == pytest.approx(MASS * G / (4 * FMAX), abs=0.005)
    axis = np.array([0.0, 0.0, -1.0])
    for n in range(4):
        assert p[f"PWM_MAIN_FUNC{n + 1}"] == 101 + n
        assert p[f"CA_ROTOR{n}_CT"] == FMAX
        pos = np.array([p[f"CA_ROTOR{n}_PX"], p[f"CA_ROTOR{n}_PY"], 0.0])
        px4 = np.cross(pos, axis) - p[f"CA_ROTOR{n}_KM"] * axis
        f = np.zeros(4)
        f[n] = 1.0
        total, tau_flu = thrust_and_torque(f, ARM, YAW_E)
        ours = np.array([tau_flu[0], -tau_flu[1], -tau_flu[2]])  # FLU -> FRD
        assert total == 1.0
        assert px4 == pytest.approx(ours, abs=1e-12), f"motor {n + 1}"
        assert np.sign(px4) == pytest.approx(np.sign(ours))
    assert p["CA_ROTOR0_KM"] > 0  # front rotor: counter-clockwise from above in (3)


# -- the process and PX4's side of the link ----------------------------------------------
def start_airframe(*extra: str) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ground.cli", "airframe", "--backend", "px4", "--sim-port", "0",
         "--bind-host", "127.0.0.1", "--quiet", *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        r, _, _ = select.select([proc.stdout], [], [], 60)
        line = proc.stdout.readline() if r else ""
        m = re.match(r"quadswarm-airframe ready backend=px4 instance=0 port=(\d+)$", line.strip())
        assert m, (line, proc.poll())
        return proc, int(m.group(1))
    except BaseException:
        proc.kill()
        proc.wait()
        raise


def stop_airframe(proc: subprocess.Popen) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, out


@pytest.fixture(scope="module")
def airframe():
    proc, port = start_airframe()
    try:
        yield port
    finally:
        stop_airframe(proc)


class Px4Peer:
    """PX4's end of the TCP link (SimulatorMavlink::run / send)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.rx = mav2.MAVLink(None, 255, 0)
        self.rx.robust_parsing = True
        self.tx = mav2.MAVLink(None, 1, 1)
        self.pending: list = []
        self.seen: list = []

    def send(self, msg) -> None:
        self.sock.sendall(msg.pack(self.tx))

    def hello(self, state_interval_us: float = 5000) -> None:
        """PX4's first messages: HEARTBEAT and SET_MESSAGE_INTERVAL for HIL_STATE_QUATERNION."""
        self.send(self.tx.heartbeat_encode(mav2.MAV_TYPE_QUADROTOR, mav2.MAV_AUTOPILOT_PX4, 0,
                                           0, 0))
        self.send(self.tx.command_long_encode(1, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                              mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
                                              state_interval_us, 0, 0, 0, 0, 0))

    def controls(self, controls, armed: bool, t_us: int = 0) -> None:
        c = list(controls) + [0.0] * (16 - len(controls))
        self.send(self.tx.hil_actuator_controls_encode(t_us, c, 1 | (128 if armed else 0), 1))

    def next(self, kind: str = "HIL_SENSOR", timeout: float = 5.0):
        """The next message of type ``kind``; the others are kept in ``seen``."""
        end = time.monotonic() + timeout
        while True:
            while self.pending:
                m = self.pending.pop(0)
                self.seen.append(m)
                if m.get_type() == kind:
                    return m
            left = end - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                return None
            assert data, "the airframe closed the link"
            self.pending += self.rx.parse_buffer(data) or []

    def take(self, kind: str) -> list:
        out = [m for m in self.seen if m.get_type() == kind]
        self.seen = [m for m in self.seen if m.get_type() != kind]
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.mark.system
def test_sensors_free_run_then_lockstep(airframe):
    peer = Px4Peer(airframe)
    try:
        peer.hello()
        sensors = [peer.next() for _ in range(50)]  # free running, 4 ms of wall clock each
        assert all(s is not None for s in sensors)
        assert peer.take("HEARTBEAT"), "a HEARTBEAT at connection"
        t = [s.time_usec for s in sensors]
        assert t[0] == 4000 and all(b - a == 4000 for a, b in zip(t, t[1:], strict=False))
        state = peer.take("HIL_STATE_QUATERNION")[-1]
        r = quat_to_matrix(state.attitude_quaternion)
        for s in sensors:
            assert s.fields_updated == 0x1BFF and s.id == 0
            assert (s.xacc, s.yacc, s.zacc) == pytest.approx((0, 0, -G), abs=1e-5)
            assert (s.xgyro, s.ygyro, s.zgyro) == (0, 0, 0)
            assert s.pressure_alt == pytest.approx(HOME[2], abs=0.5)
            assert s.abs_pressure == pytest.approx(955.98, abs=0.05) and s.diff_pressure == 0
            b_ned = r @ np.array([s.xmag, s.ymag, s.zmag])
            assert 0.2 < np.linalg.norm(b_ned) < 0.7 and b_ned[0] > 0.15 and b_ned[2] > 0.3
            assert abs(math.degrees(math.atan2(b_ned[1], b_ned[0]))) < 15  # north-ish
        # lockstep: one step per HIL_ACTUATOR_CONTROLS; disarmed: no thrust however set
        peer.seen.clear()
        last = t[-1]
        answered = []
        for _ in range(500):  # 2 s of simulation time
            peer.controls([0.9] * 4, armed=False, t_us=last)
            s = peer.next()
            assert s is not None and s.time_usec > last
            answered.append(s.time_usec)
            last = s.time_usec
        # the free run may have been a few steps ahead of the first answer: then exactly 4 ms
        assert all(b - a == 4000 for a, b in zip(answered, answered[1:], strict=False))
        assert answered[-1] - answered[0] == 499 * 4000
        gps = peer.take("HIL_GPS")
        assert abs(len(gps) - 20) <= 2  # 10 Hz +- 1 per second of simulation time
        for g in gps:
            assert (g.fix_type, g.satellites_visible) == (3, 10)
            assert (g.lat, g.lon, g.alt) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7), 488000)
            assert g.eph == 30 and g.epv == 40
        states = peer.take("HIL_STATE_QUATERNION")
        assert len(states) >= 490  # SET_MESSAGE_INTERVAL 5000 us: every 4 ms step
        assert all(st.alt == 488000 and st.vz == 0 for st in states)
    finally:
        peer.close()


@pytest.mark.system
def test_altitude_hold_in_lockstep(airframe):
    """The peer's own P-D on HIL_STATE_QUATERNION altitude climbs to 2 m; the airframe holds
    it within 0.1 m for 10 s of simulation time. A new connection starts from the ground."""
    peer = Px4Peer(airframe)
    try:
        peer.hello(4000)
        first = peer.next()
        assert first.time_usec == 4000 and first.pressure_alt == pytest.approx(HOME[2])
        target, kp, kd = 2.0, 4.0, 3.0
        h, v = 0.0, 0.0
        worst = 0.0
        n_hold = 0
        steps = int(15.0 / 0.004)
        for k in range(steps):
            a = kp * (target - h) - kd * v
            u = min(1.0, max(0.0, MASS * (G + a) / (4 * FMAX)))
            peer.controls([u] * 4, armed=True)
            s = peer.next()
            assert s is not None
            st = peer.take("HIL_STATE_QUATERNION")
            assert st, "HIL_STATE_QUATERNION every step after SET_MESSAGE_INTERVAL 4000 us"
            h = st[-1].alt / 1000.0 - HOME[2]
            v = -st[-1].vz / 100.0
            if k * 0.004 >= 5.0:  # climbed: hold for the last 10 s
                worst = max(worst, abs(h - target))
                n_hold += 1
            peer.seen.clear()
        assert n_hold >= 2500 and worst < 0.1, worst
        assert abs(s.pressure_alt - (HOME[2] + target)) < 0.1
        assert s.zacc == pytest.approx(-G, abs=0.2)  # hovering: thrust carries g
    finally:
        peer.close()


@pytest.mark.system
def test_bad_input_counted_and_survived():
    proc, port = start_airframe()
    try:
        peer = Px4Peer(port)
        peer.controls(ZERO16, armed=False)  # straight into lockstep
        assert peer.next() is not None
        # garbage (without and with MAVLink start bytes), a bad CRC, a truncated frame
        rng = np.random.default_rng(7)
        garbage = bytes(b for b in rng.integers(0, 256, 600).tolist() if b not in (0xFD, 0xFE))
        peer.sock.sendall(garbage)
        peer.sock.sendall(rng.integers(0, 256, 300).astype(np.uint8).tobytes())  # any bytes
        frame = bytearray(peer.tx.hil_actuator_controls_encode(0, ZERO16, 1, 1).pack(peer.tx))
        frame[-1] ^= 0xFF
        peer.sock.sendall(bytes(frame))
        peer.sock.sendall(peer.tx.hil_actuator_controls_encode(0, ZERO16, 1, 1)
                          .pack(peer.tx)[:20])
        answered = None
        for _ in range(20):  # the parser resynchronises on a later frame
            peer.controls(ZERO16, armed=False)
            answered = peer.next(timeout=0.3)
            if answered is not None:
                break
        assert answered is not None
        before = answered.time_usec
        peer.controls([math.nan, 0.5, 0.5, 0.5], armed=True)  # refused, the step still taken
        s = peer.next()
        assert s is not None and s.time_usec > before
        peer.controls([2.0, 0.5, 0.5, 0.5], armed=True)
        assert peer.next() is not None
        # a second PX4 while one is served is closed
        other = socket.create_connection(("127.0.0.1", port), timeout=5)
        peer.controls(ZERO16, armed=False)
        assert peer.next() is not None
        other.settimeout(5)
        assert other.recv(100) == b""
        other.close()
        # disconnect mid-frame, reconnect: from the initial state at time 0
        peer.sock.sendall(peer.tx.hil_actuator_controls_encode(0, ZERO16, 129, 1)
                          .pack(peer.tx)[:30])
        peer.close()
        peer = Px4Peer(port)
        peer.controls(ZERO16, armed=False)
        s = None
        while s is None or s.time_usec < 4000:
            s = peer.next()
        assert s.time_usec <= 8000 and s.pressure_alt == pytest.approx(HOME[2])
        peer.close()
    finally:
        rc, out = stop_airframe(proc)
    assert rc == 0, out
    m = re.search(r"quadswarm-airframe stopped backend=px4 t=\S+ counters=(\{.*\})", out)
    assert m, out
    import json

    counters = json.loads(m.group(1))
    assert counters["rx_bad"] >= 2, counters  # the garbage and the bad CRC at least
    assert counters["rx_controls_refused"] == 2, counters
    assert counters["peers_refused"] == 1 and counters["resets"] == 1, counters
    assert counters["disconnects"] >= 1 and counters["connections"] == 2, counters


def test_airframe_core_without_sockets():
    """``Px4Airframe``: sub-steps per 4 ms, lockstep on the first controls, refused controls
    hold the last thrusts and still step, a new connection resets."""
    import dataclasses

    from sitl.vehicle.config import AirframeConfig
    from sitl.vehicle.px4_backend import Px4Airframe

    af = Px4Airframe(dataclasses.replace(AirframeConfig(), physics_rate_hz=250.0))
    assert af.nsub == 1 and af.body.dt == pytest.approx(0.004)
    assert Px4Airframe(dataclasses.replace(AirframeConfig(), physics_rate_hz=1000.0)).nsub == 4
    af.on_connect()
    tx = mav2.MAVLink(None, 1, 1)
    rx = mav2.MAVLink(None, 2, 1)

    def controls(c, mode):
        return tx.hil_actuator_controls_encode(0, list(c) + [0.0] * 12, mode, 1).pack(tx)

    out = rx.parse_buffer(af.on_bytes(controls([0.5] * 4, 129))) or []
    assert af.lockstep and af.steps == 1 and af.thrusts == [2.0] * 4
    assert [m.get_type() for m in out][:1] == ["HIL_SENSOR"] and out[0].time_usec == 4000
    af.on_bytes(controls([math.nan, 0, 0, 0], 129))
    assert af.thrusts == [2.0] * 4 and af.steps == 2 and af.counters["rx_controls_refused"] == 1
    af.on_bytes(controls([0.9] * 4, 1))  # disarmed
    assert af.thrusts == [0.0] * 4 and af.steps == 3
    assert af.on_bytes(b"\x00garbage\x01") == b"" and af.steps == 3
    af.on_disconnect()
    af.on_connect()
    assert (af.steps, af.lockstep, af.counters["resets"]) == (0, False, 1)
