"""``quadswarm ground --autopilot px4|ardupilot``: the ground flies stock autopilots
(ground.service.autopilot), tested against the autopilot side as each one behaves:

* PX4: our own airframe process in real time with its PX4 personality (PX4's modes,
  MIS_TAKEOFF_ALT / NAV_TAKEOFF, OFFBOARD, MC_* gains, LOCAL_POSITION_NED and
  ATTITUDE_QUATERNION on request), started landed below the scenario positions: the ground
  has it take off, starts the paper's clock and flies it with attitude setpoints;
* ArduCopter: a conformance peer playing ArduCopter's side of GUIDED as its sources do
  (``GCS_MAVLINK_Copter`` SET_ATTITUDE_TARGET handling: body-rate bits all set or all clear;
  GUID_OPTIONS bit 3 thrust as thrust; mode numbers of ``ArduCopter/mode.h``; parameters as
  floats), whose vehicle is a point that climbs when told to take off.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as apm

from protocol import ports
from sitl.pytest_plugin import free_base_port

PY = sys.executable
pytestmark = [pytest.mark.system]

SCENARIO = """
[scenario]
name = "pair"
description = "two aircraft holding their start positions, 20 m apart"
duration_s = {duration}
g_m_s2 = 9.81
controller = "flyable"

[simulation]
physics_rate_hz = 1000.0
control_rate_hz = 250.0
output_rate_hz = 50.0

[airframe]
mass_kg = 0.5
inertia_kg_m2 = [0.005, 0.005, 0.009]
arm_length_m = 0.25
yaw_coefficient_m = 0.05
rotor_thrust_max_n = 4.0
rotor_thrust_min_n = 0.0
model = "ideal"

[gains]
K = [0.25, 0.25, 0.25]
C1 = [0.5, 0.5, 0.5]
c2 = 2.0
Gamma = [5.0, 5.0, 5.0]
d = 1.0
a = 30.0
b = 60.0

[reference]
yaw = {{ type = "constant", value_rad = 0.0 }}

[reference.centre]
type = "hold"
position_m = [0.0, 0.0, {z}]

[[aircraft]]
position_m = [0.0, 0.0, {z0}]
velocity_m_s = [0.0, 0.0, 0.0]
euler_deg = [0.0, 0.0, 0.0]
body_rate_rad_s = [0.0, 0.0, 0.0]
offset_m = [0.0, 0.0, 0.0]

[[aircraft]]
position_m = [20.0, 0.0, {z0}]
velocity_m_s = [0.0, 0.0, 0.0]
euler_deg = [0.0, 0.0, 0.0]
body_rate_rad_s = [0.0, 0.0, 0.0]
offset_m = [20.0, 0.0, 0.0]
"""
START_Z = 4.0


def _free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenarios(tmp: Path, duration: float) -> tuple[Path, Path]:
    """The ground's scenario (start 4 m up) and the airframes' (the same, landed)."""
    flown = tmp / "pair.toml"
    flown.write_text(SCENARIO.format(duration=duration, z=START_Z, z0=START_Z))
    landed = tmp / "pair-landed.toml"
    landed.write_text(SCENARIO.format(duration=duration, z=START_Z, z0=0.0))
    return flown, landed


def _ground(tmp: Path, scenario: Path, base: int, *args: str) -> subprocess.Popen:
    cmd = [PY, "-m", "ground.cli", "ground", "--scenario", str(scenario), "--base-port",
           str(base), "--bind", "127.0.0.1", "--zenoh-listen",
           f"tcp/127.0.0.1:{_free_tcp()}", "--out", str(tmp / "out"), *args]
    log = open(tmp / "ground.log", "w")  # noqa: SIM115
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.slow
def test_ground_flies_px4_style_autopilots_take_off_then_attitude_setpoints(tmp_path):
    flown, landed = _scenarios(tmp_path, duration=8.0)
    base = free_base_port(2)
    procs = []
    try:
        for i in range(2):
            log = open(tmp_path / f"airframe-{i}.log", "w")  # noqa: SIM115
            procs.append(subprocess.Popen(
                [PY, "-m", "ground.cli", "airframe", "--instance", str(i), "--scenario",
                 str(landed), "--base-port", str(base), "--bind-host", "127.0.0.1",
                 "--realtime", "--personality", "px4"],
                stdout=log, stderr=subprocess.STDOUT))
        g = _ground(tmp_path, flown, base, "--autopilot", "px4")
        procs.append(g)
        rc = g.wait(timeout=240)
        text = (tmp_path / "ground.log").read_text()
        assert rc == 0, text[-4000:]
    finally:
        _stop(procs)
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["completed"] is True and s["mode"] == "distributed-realtime"
    ap = s["autopilot"]
    assert ap["autopilot"] == "px4" and ap["setpoints_rejected"] == 0
    # our vehicle reports absolute positions: the landed start needs no offset
    for off in ap["start_offset_m"].values():
        assert np.allclose(off, 0.0, atol=1e-3), ap
    # the lead from the vehicle's MC_* gains (1 / 6.5 s for PX4's default MC_ROLL_P)
    for lead in ap["attitude_lead_s"].values():
        assert all(0.0 < x < 1.0 for x in lead), ap
    for st in s["link_statistics"].values():
        # 8 s of 100 Hz telemetry pairs, each answered with SET_ATTITUDE_TARGET
        assert st["commands_sent"] > 500, st
        assert st["mavlink_bad_dropped"] == 0
    # it took off and held: the two aircraft hold their references (0,0,4) and (20,0,4)
    err = s["final_position_error_m"]
    assert max(err.values() if isinstance(err, dict) else err) < 0.25, s
    assert s["departures"] == []
    assert s["kernels_compiled_in_flight"] == []  # one would stall the real-time loop


# -- ArduCopter's side -----------------------------------------------------------------
class ArduCopterPeer:
    """ArduCopter as the ground sees it on serial0 (module docstring): sysid 1 + I,
    parameters as floats, GUIDED/LOITER, arm, NAV_TAKEOFF (relative altitude) climbing at
    2.5 m/s (WPNAV_SPEED_UP), LOCAL_POSITION_NED (origin at the start) and
    ATTITUDE_QUATERNION at the interval asked; SET_ATTITUDE_TARGET checked as
    ``GCS_MAVLINK_Copter`` does and kept."""

    def __init__(self, instance: int, ground_port: int) -> None:
        self.sysid = ports.system_id(instance)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.005)
        self.ground = ("127.0.0.1", ground_port)
        self.mav = apm.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.mav.robust_parsing = True
        self.params = {"ATC_ANG_RLL_P": 4.5, "ATC_ANG_PIT_P": 4.5, "ATC_ANG_YAW_P": 4.5,
                       "GUID_OPTIONS": 64.0}  # 64: some other option the user had set
        self.mode = 0  # STABILIZE
        self.armed = False
        self.z = 0.0  # altitude above the start, m
        self.climb_to: float | None = None
        self.interval = {}
        self.setpoints: list = []
        self.refused_setpoints = 0
        self.param_sets: list[tuple[str, float, int]] = []
        self.modes_asked: list[int] = []
        self.boot = time.monotonic()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.ground)

    def ms(self) -> int:
        return int((time.monotonic() - self.boot) * 1000)

    def ack(self, command: int, result: int) -> None:
        self.send(apm.MAVLink_command_ack_message(command, result))

    def on(self, m) -> None:
        t = m.get_type()
        if t == "PARAM_REQUEST_READ":
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            if name in self.params:
                self.send(apm.MAVLink_param_value_message(
                    name.encode(), self.params[name], apm.MAV_PARAM_TYPE_REAL32,
                    len(self.params), list(self.params).index(name)))
        elif t == "PARAM_SET":
            name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else \
                m.param_id.decode().rstrip("\x00")
            self.param_sets.append((name, m.param_value, m.param_type))
            self.params[name] = float(int(m.param_value)) if name == "GUID_OPTIONS" \
                else m.param_value
            self.send(apm.MAVLink_param_value_message(
                name.encode(), self.params[name], m.param_type, len(self.params), 0))
        elif t == "COMMAND_LONG":
            c = m.command
            if c == apm.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.interval[int(m.param1)] = m.param2
                self.ack(c, apm.MAV_RESULT_ACCEPTED)
            elif c == apm.MAV_CMD_DO_SET_MODE:
                self.modes_asked.append(int(m.param2))
                if int(m.param1) & apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                    self.mode = int(m.param2)
                    self.ack(c, apm.MAV_RESULT_ACCEPTED)
                else:
                    self.ack(c, apm.MAV_RESULT_DENIED)
            elif c == apm.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1.0
                self.ack(c, apm.MAV_RESULT_ACCEPTED)
            elif c == apm.MAV_CMD_NAV_TAKEOFF:
                ok = self.armed and self.mode == 4 and math.isfinite(m.param7)
                if ok:
                    self.climb_to = m.param7
                self.ack(c, apm.MAV_RESULT_ACCEPTED if ok else apm.MAV_RESULT_FAILED)
            else:
                self.ack(c, apm.MAV_RESULT_UNSUPPORTED)
        elif t == "SET_ATTITUDE_TARGET":
            mask = m.type_mask
            rates = [bool(mask & b) for b in (1, 2, 4)]
            if any(rates) and not all(rates):  # ill-defined: ArduCopter re-inits GUIDED
                self.refused_setpoints += 1
                return
            self.setpoints.append(m)

    def run(self) -> None:
        last_hb = last_tel = 0.0
        while not self.stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
                for m in self.mav.parse_buffer(data) or []:
                    if m.get_srcSystem() == ports.GROUND_SYSTEM_ID:
                        self.on(m)
            except (TimeoutError, OSError):
                pass
            now = time.monotonic()
            if self.climb_to is not None:
                self.z = min(self.climb_to, self.z + 2.5 * (now - (last_tel or now)))
            if now - last_hb > 1.0:
                last_hb = now
                base = apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    apm.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                self.send(apm.MAVLink_heartbeat_message(
                    apm.MAV_TYPE_QUADROTOR, apm.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                    apm.MAV_STATE_ACTIVE, 3))
            us = self.interval.get(apm.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
            if us and now - last_tel >= us * 1e-6:
                last_tel = now
                t = self.ms()
                self.send(apm.MAVLink_local_position_ned_message(t, 0.0, 0.0, -self.z,
                                                                 0.0, 0.0, 0.0))
                # heading 90 deg (nose East): the paper's level attitude with yaw 0
                c = math.cos(math.pi / 4)
                self.send(apm.MAVLink_attitude_quaternion_message(t, c, 0.0, 0.0, c,
                                                                  0.0, 0.0, 0.0))


def test_ground_flies_arducopter_guided_takeoff_and_attitude_targets(tmp_path):
    flown, _ = _scenarios(tmp_path, duration=2.0)
    base = free_base_port(2)
    plan = ports.PortPlan(base_port=base)
    peers = [ArduCopterPeer(i, plan.offboard_remote(i)) for i in range(2)]
    for p in peers:
        p.thread.start()
    g = _ground(tmp_path, flown, base, "--autopilot", "ardupilot", "--telemetry-rate", "50")
    try:
        rc = g.wait(timeout=120)
    finally:
        _stop([g])
        for p in peers:
            p.stop.set()
            p.thread.join(timeout=2)
            p.sock.close()
    text = (tmp_path / "ground.log").read_text()
    assert rc == 0, text[-4000:]
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["completed"] is True
    for p in peers:
        # GUID_OPTIONS: bit 3 set, the user's other bit kept, as an integer parameter
        assert ("GUID_OPTIONS", 72.0, apm.MAV_PARAM_TYPE_INT32) in p.param_sets
        assert p.modes_asked[0] == 4 and p.modes_asked[-1] == 5  # GUIDED ... LOITER
        assert p.climb_to == pytest.approx(START_Z)
        assert p.interval[apm.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(20000)
        assert p.refused_setpoints == 0 and len(p.setpoints) > 50
        for m in p.setpoints:
            assert m.type_mask & 7 == 7  # attitude and thrust only
            assert m.target_system == p.sysid
            assert abs(math.sqrt(sum(x * x for x in m.q)) - 1.0) < 1e-3
            assert 0.0 <= m.thrust <= 1.0
        # holding level at the start: thrust near hover, m g / (4 f_max)
        hover = 0.5 * 9.81 / 16.0
        assert np.median([m.thrust for m in p.setpoints[-20:]]) == pytest.approx(hover,
                                                                                rel=0.1)
    assert os.path.exists(tmp_path / "out" / "summary.json")
