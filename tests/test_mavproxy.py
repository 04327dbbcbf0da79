"""MAVProxy's own code paths against a real-time airframe (``docs/px4.md``):

- MAVProxy itself (``python -m MAVProxy.mavproxy``, its default ``param`` and ``ftp``
  modules) downloads every parameter: its MAVLink-FTP request for ``@PARAM/param.pck`` is
  answered with a NAK at once and it falls back to PARAM_REQUEST_LIST, with no FTP time-out,
  announces the PX4 mode name (``Mode LOITER``) and no spurious fence breach;
- ``pymavlink.mavutil`` (MAVProxy's mode names and its ``mode`` command: ``flightmode``,
  ``set_mode`` -> DO_SET_MODE with PX4's main and sub mode) shows LOITER (HOLD), TAKEOFF,
  OFFBOARD and LAND as the vehicle flies through them, and offboard setpoint loss -> LOITER.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from protocol.mavlink import M
from protocol.params import PARAMS
from sitl.pytest_plugin import free_udp_port

pytest.importorskip("MAVProxy")

REPO = Path(__file__).resolve().parents[1]
POS_ONLY = 0x9F8  # SET_POSITION_TARGET_LOCAL_NED: position + yaw (MAVSDK's mask)


class _Reader(threading.Thread):
    """Collects a subprocess's stdout lines with their arrival times."""

    def __init__(self, stream) -> None:
        super().__init__(daemon=True)
        self.stream = stream
        self.lines: list[tuple[float, str]] = []

    def run(self) -> None:
        for line in self.stream:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def first(self, text: str) -> float | None:
        return next((t for t, line in list(self.lines) if text in line), None)

    def text(self) -> str:
        return "\n".join(line for _, line in list(self.lines))


def test_mavproxy_downloads_parameters_without_ftp_timeout(airframe_factory, tmp_path):
    port = free_udp_port()
    airframe_factory("--position", "0,0,0", "--remote-port", str(port), realtime=True)
    cmd = [sys.executable, "-u", "-m", "MAVProxy.mavproxy", f"--master=udpin:127.0.0.1:{port}",
           "--non-interactive", "--state-basedir", str(tmp_path), "--no-state",
           "--default-modules=ftp,param,mode,fence,arm,cmdlong"]
    env = dict(os.environ, HOME=str(tmp_path), MPLBACKEND="Agg")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path, env=env, stdin=subprocess.DEVNULL)
    out = _Reader(proc.stdout)
    out.start()
    want = f"Received {len(PARAMS)} parameters"
    try:
        end = time.monotonic() + 40.0
        while time.monotonic() < end and not (out.first(want) and out.first("Mode ")):
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        text = out.text()
        t_hb = out.first("Detected vehicle") or out.first("online system") or t0
        t_params = out.first(want)
        assert t_params is not None, f"no complete parameter download:\n{text}"
        # MAVProxy's FTP client would retry for seconds before giving up; the NAK ends
        # it at once and the parameter protocol takes over within its 1 s fetch period
        assert t_params - t_hb < 6.0, f"parameters after {t_params - t_hb:.1f} s:\n{text}"
        assert "(ftp)" not in text  # not from FTP: through PARAM_VALUE
        assert "Mode LOITER" in text, text  # PX4's HOLD, as MAVProxy names it
        assert "STABILIZE" not in text  # no ArduCopter table lookup
        assert "fence breach" not in text, text
        low = text.lower()
        assert "timeout" not in low and "timed out" not in low, text
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _stream_setpoints(conn, sysid: int, stop: threading.Event, pos_ned, yaw: float) -> None:
    t0 = time.monotonic()
    while not stop.is_set():
        conn.mav.set_position_target_local_ned_send(
            int((time.monotonic() - t0) * 1000) & 0xFFFFFFFF, sysid, 1, M.MAV_FRAME_LOCAL_NED,
            POS_ONLY, *pos_ned, 0, 0, 0, 0, 0, 0, yaw, 0)
        stop.wait(0.05)


def test_mavutil_shows_px4_mode_names(airframe_factory):
    port = free_udp_port()
    a = airframe_factory("--position", "0,0,0", "--remote-port", str(port), realtime=True)
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255,
                                      source_component=190)
    lock = threading.Lock()

    def pump(timeout: float = 0.1):
        with lock:
            return conn.recv_match(blocking=True, timeout=timeout)

    def wait_mode(name: str, timeout: float) -> float:
        t0 = time.monotonic()
        end = t0 + timeout
        while time.monotonic() < end:
            m = pump()
            if m is not None and m.get_type() == "HEARTBEAT" and conn.flightmode == name:
                return time.monotonic() - t0
        raise AssertionError(f"mode {name} not within {timeout} s (now {conn.flightmode})")

    def ack(command: int, timeout: float = 3.0) -> int:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = pump()
            if m is not None and m.get_type() == "COMMAND_ACK" and m.command == command:
                return m.result
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def local_position(timeout: float = 2.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = pump()
            if m is not None and m.get_type() == "LOCAL_POSITION_NED":
                return m
        raise AssertionError("no LOCAL_POSITION_NED")

    try:
        hb = conn.wait_heartbeat(timeout=10)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and conn.target_system == a.sysid
        assert conn.flightmode == "LOITER"  # HOLD on the ground, as PX4 boots
        assert set(conn.mode_mapping()) >= {"LOITER", "OFFBOARD", "TAKEOFF", "LAND"}
        conn.param_set_send("MIS_TAKEOFF_ALT", 2.0, M.MAV_PARAM_TYPE_REAL32)
        conn.arducopter_arm()
        assert ack(M.MAV_CMD_COMPONENT_ARM_DISARM) == M.MAV_RESULT_ACCEPTED
        conn.mav.command_long_send(a.sysid, 1, M.MAV_CMD_NAV_TAKEOFF, 0, math.nan, 0, 0,
                                   math.nan, math.nan, math.nan, math.nan)
        assert ack(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_ACCEPTED
        wait_mode("TAKEOFF", 2.0)
        wait_mode("LOITER", 15.0)  # reached: HOLD
        p = local_position()
        assert abs(p.z + 2.0) < 0.2, p
        # OFFBOARD, entered like a companion computer: setpoints first, then the mode
        stop = threading.Event()
        sender = threading.Thread(target=_stream_setpoints,
                                  args=(conn, a.sysid, stop, (p.x + 1.0, p.y, -2.0), 0.0),
                                  daemon=True)
        sender.start()
        time.sleep(0.5)
        conn.set_mode("OFFBOARD")  # MAVProxy's "mode OFFBOARD": DO_SET_MODE 6/0
        assert ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
        wait_mode("OFFBOARD", 2.0)
        time.sleep(1.0)
        stop.set()  # setpoint loss: HOLD (LOITER) after COM_OF_LOSS_T
        sender.join()
        lost = wait_mode("LOITER", 4.0)
        assert lost > 0.5, lost
        conn.set_mode("LAND")
        assert ack(M.MAV_CMD_DO_SET_MODE) == M.MAV_RESULT_ACCEPTED
        wait_mode("LAND", 2.0)
        end = time.monotonic() + 20.0
        while time.monotonic() < end:
            m = pump()
            if (m is not None and m.get_type() == "HEARTBEAT"
                    and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED):
                break
        else:
            raise AssertionError(f"not disarmed after landing (mode {conn.flightmode})")
        es = None
        while es is None:
            m = pump(2.0)
            if m is not None and m.get_type() == "EXTENDED_SYS_STATE":
                es = m
        assert es.landed_state == M.MAV_LANDED_STATE_ON_GROUND
    finally:
        conn.close()
