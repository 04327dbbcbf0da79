"""Issue 15, finding 5: vehicles that cannot be broken by a packet.

Packet-level attacks on live airframe processes (real UDP on 127.0.0.1): the PARAM_SETs
and command-line overrides that broke a vehicle are refused and counted, the lockstep
telemetry afterwards equals a clean vehicle's bit for bit; a non-finite state is a counted
crash with finite telemetry; an unsigned sender gets no telemetry stream; a signed command
replayed to a restarted airframe is refused. Plus the pieces in process.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS, motor_lag_stable, param_id_bytes
from protocol.signing import StreamVerifier
from sitl.pytest_plugin import MavClient, free_base_port, payload, step_messages
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.signing_state import UNCLEAN_MARGIN, SigningState
from sitl.vehicle.vehicle import Airframe

REPO = Path(__file__).resolve().parents[1]
MASS, FMAX, G, DT_US = 0.5, 4.0, 9.81, 4000
HOVER_C = 0.25 * MASS * G / FMAX
#: finding 5's PARAM_SETs (and more of their kind), each refused by the table or the
#: stability rule; before issue 15 the first three broke the vehicle
ATTACKS = [("QS_MOTOR_TAU", 1e-5), ("QS_ARM_L", 1e30), ("QS_YAW_E", -1e30),
           ("QS_FS_TIMEOUT", 1e30), ("QS_RESEND_MS", 1e9), ("QS_PHYS_RATE", 1e9),
           ("QS_CTRL_RATE", 1e9), ("QS_MASS", -1.0), ("QS_FMAX", 1e30),
           ("QS_IMU_ACC_STD", 1e30), ("QS_IXX", 1e-30)]


def _controls(n: int, seed: int = 7) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    return [np.clip(HOVER_C + 0.02 * rng.standard_normal(4), 0, 1).tolist() for _ in range(n)]


def _socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def _count_datagrams(sock: socket.socket, duration_s: float) -> int:
    n, end = 0, time.monotonic() + duration_s
    while (left := end - time.monotonic()) > 0:
        if select.select([sock], [], [], left)[0]:
            sock.recv(65535)
            n += 1
    return n


def _param_set(mav, name: str, value: float):
    return mav.param_set_encode(1, 1, param_id_bytes(name), value,
                                PARAMS[PARAM_INDEX[name]].mav_type)


# ------------------------------------------------------------------ the table

def test_motor_lag_limit_is_the_rk4_stability_limit_with_a_margin():
    """RK4 on tau m' = c - m multiplies the error by R(-dt/tau) per step; |R| <= 1 up to
    dt/tau = 2.785: the rule (tau = 0 or tau >= dt) keeps a margin of 2.8."""
    def r(z: float) -> float:
        return 1 + z + z * z / 2 + z ** 3 / 6 + z ** 4 / 24
    assert abs(r(-2.78)) < 1.0 < abs(r(-2.80)) and r(-1.0) == pytest.approx(0.375)
    assert motor_lag_stable(0.0, 1000.0) and motor_lag_stable(1e-3, 1000.0)
    assert not motor_lag_stable(1e-5, 1000.0) and not motor_lag_stable(0.02, 10.0)
    # every writable parameter has a finite range now
    assert all(math.isfinite(p.minimum) and math.isfinite(p.maximum)
               for p in PARAMS if p.writable)


@pytest.mark.parametrize("option", [
    ["--mass", "-1"], ["--motor-tau", "1e-6"], ["--arm-length", "1e30"],
    ["--yaw-coefficient=-1e30"], ["--fs-timeout", "1e30"], ["--resend-ms", "1e9"],
    ["--physics-rate", "1e9"], ["--control-rate", "5000", "--physics-rate", "5000"],
    ["--gravity", "1e9"], ["--inertia", "1e-30,0.005,0.009"], ["--imu-noise", "1e30,0"],
    ["--fmax", "1e30"], ["--motor-tau", "0.003", "--physics-rate", "250"]])
def test_command_line_overrides_are_checked_against_the_same_table(option):
    from ground.cli import build_parser
    from ground.ops.vehicle import airframe_config_from_args

    args = build_parser().parse_args(["airframe", "--local-port", "0", *option])
    with pytest.raises(ValueError, match="QS_|inertia"):
        airframe_config_from_args(args)


@pytest.mark.system
def test_command_line_attack_exits_2_with_the_reason():
    for option, why in ((["--mass", "-1"], "QS_MASS must be in (0, 1000]"),
                        (["--motor-tau", "1e-6"], "QS_MOTOR_TAU must be 0 or >= one physics")):
        r = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--local-port",
                            "0", "--remote-port", "0", *option],
                           capture_output=True, text=True, timeout=120, cwd=REPO)
        assert r.returncode == 2 and why in r.stderr, r.stderr


@pytest.mark.parametrize("scenario", ["hover", "paper", "paper-smooth", "gentle", "sphere-8"])
def test_shipped_scenarios_stay_accepted(scenario):
    from ground.cli import build_parser
    from ground.ops.vehicle import airframe_config_from_args

    for extra in ([], ["--motor-tau", "0.02"]):  # the --motor-lag 0.02 of the docs
        args = build_parser().parse_args(["airframe", "--scenario", scenario, "--aircraft",
                                          "1", *extra])
        airframe_config_from_args(args)


# ------------------------------------------------------------------ PARAM_SET attacks

@pytest.mark.system
def test_param_attacks_refused_counted_and_telemetry_bit_for_bit(airframe_factory):
    clean, hit = airframe_factory(), airframe_factory()
    attacker = MavClient(_socket(), hit.addr)
    controls = _controls(150)
    try:
        for a in (clean, hit):
            assert a.client.arm().result == M.MAV_RESULT_ACCEPTED
            a.client.log.clear()
        for name, value in ATTACKS:  # before the run: each answered with the old value
            attacker.send(_param_set(attacker.mav, name, value))
            got = attacker.wait("PARAM_VALUE", 3.0, lambda m, n=name: m.param_id == n)
            p = PARAMS[PARAM_INDEX[name]]
            assert p.decode(got.param_value) == pytest.approx(p.default), name
        for k in range(150):
            t = k * DT_US
            if k % 10 == 3:  # and again mid-run, between a step's telemetry and its command
                name, value = ATTACKS[(k // 10) % len(ATTACKS)]
                attacker.send(_param_set(attacker.mav, name, value))
            for a in (clean, hit):
                a.client.actuators(t, controls[k])
            for a in (clean, hit):
                a.client.odometry(t + DT_US)
        sc = [payload(m) for m in step_messages(clean.client.log)]
        sh = [payload(m) for m in step_messages(hit.client.log)]
        assert len(sc) > 300 and sh == sc  # bit for bit
        p = hit.client.params()
        assert p["QS_RX_RANGE"] == len(ATTACKS) + 15 and p["QS_STEP"] == 150
        assert p["QS_CRASHED"] == 0 and p["QS_NONFINITE"] == 0 and p["QS_TX_ERROR"] == 0
        assert clean.client.params()["QS_RX_RANGE"] == 0
        assert hit.proc.poll() is None
    finally:
        attacker.close()


# ------------------------------------------------------------------ non-finite state

@pytest.mark.system
def test_a_diverging_state_is_a_counted_crash_with_finite_telemetry(airframe_factory):
    """In-range parameters (a needle-like inertia, long arms, strong rotors) and wild
    commands make RK4 diverge: the vehicle crashes, says so, keeps the last finite state."""
    a = airframe_factory()
    c = a.client
    for name, value in (("QS_IXX", 1e-7), ("QS_IYY", 50.0), ("QS_IZZ", 100.0),
                        ("QS_ARM_L", 10.0), ("QS_FMAX", 1000.0)):
        assert c.param_set(name, value) == pytest.approx(value, rel=1e-6), name
    assert c.arm().result == M.MAV_RESULT_ACCEPTED
    o = c.odometry(0)
    for k in range(20):
        c.actuators(k * DT_US, [1.0, -1.0, 0.5, -1.0])
        o = c.odometry((k + 1) * DT_US)
    text = c.wait("STATUSTEXT", 2.0, lambda m: "non-finite" in m.text, past=True)
    assert text.severity == M.MAV_SEVERITY_CRITICAL
    hb = c.wait("HEARTBEAT", 2.0)
    assert hb.system_status == M.MAV_STATE_CRITICAL
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    steps = [m for m in step_messages(c.log) if m.get_type() == "ODOMETRY"]
    for m in steps:
        assert all(math.isfinite(v) for v in (m.x, m.y, m.z, m.vx, m.vy, m.vz, *m.q))
    last = steps[-1]
    assert (last.vx, last.vy, last.vz, last.rollspeed) == (0.0, 0.0, 0.0, 0.0)  # held still
    assert (o.x, o.y, o.z) == (last.x, last.y, last.z)
    p = c.params()
    assert p["QS_NONFINITE"] == 1 and p["QS_CRASHED"] == 1 and p["QS_STEP"] == 20
    assert a.proc.poll() is None
    assert c.arm().result == M.MAV_RESULT_DENIED  # crashed: no re-arm


def test_in_process_nan_parameters_crash_and_unpackable_telemetry_is_counted():
    rx = _socket()
    af = Airframe(AirframeConfig(bind_host="127.0.0.1", local_port=0, remote_host="127.0.0.1",
                                 remote_port=rx.getsockname()[1]))
    af.open()
    try:
        c = MavClient(_socket(), af.links[0].sock.getsockname())
        addr = c.sock.getsockname()
        af.body.L[0] = 1e30  # what QS_ARM_L = 1e30 did before the table refused it
        af.body.pack()
        af.on_datagram(af.links[0], c.pack(c.mav.command_long_encode(
            1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)), addr)
        for k in range(5):
            af.on_datagram(af.links[0], c.pack(c.actuators_msg(k * DT_US,
                                                               [0.9, 0.1, 0.5, 0.3])), addr)
        assert af.crashed and af.counters["QS_NONFINITE"] == 1 and af.k == 5
        assert np.all(np.isfinite(af.body.X)) and np.all(np.isfinite(af.body.motor))
        # a state that cannot be put into float32 / int32 fields: counted, never raised
        af.body.X[0, 0] = 1e300
        af.streams.update(af)
        af.streams.resend_step(af)  # the lockstep re-send that killed the process
        assert af.counters["QS_TX_ERROR"] == 1
        af.step_lockstep()
        assert af.counters["QS_TX_ERROR"] >= 2 and af.k == 6
    finally:
        af.close()
        rx.close()
        c.close()


# ------------------------------------------------------------------ amplification

@pytest.mark.system
def test_unsigned_sender_gets_only_its_answers_no_stream(airframe_factory):
    a = airframe_factory()
    c = a.client
    attacker = MavClient(_socket(), a.addr)
    try:
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
        hb = attacker.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        for _ in range(5):  # valid-CRC frames that ask for nothing
            attacker.send(hb)
            attacker.actuators(10 ** 9, [0.0] * 4)  # a stale step: dropped
        c.lockstep_run(50, [HOVER_C] * 4)  # the genuine ground flies meanwhile
        c.collect(1.0)  # ... and idles: the re-sends and wall streams run on
        assert _count_datagrams(attacker.sock, 0.2) == 0  # before the fix: 1,402 in a run
        # a request is answered to the asker, once
        attacker.send(attacker.mav.param_request_read_encode(1, 1, b"QS_MASS", -1))
        attacker.send(attacker.mav.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                                       M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0,
                                                       0, 0, 0))
        msgs = []
        end = time.monotonic() + 1.0
        while (left := end - time.monotonic()) > 0:
            msgs += attacker.recv(left)
        assert sorted(m.get_type() for m in msgs) == ["COMMAND_ACK", "HEARTBEAT", "PARAM_VALUE"]
        assert c.param_get("QS_RX_STALE") == 5
    finally:
        attacker.close()


# ------------------------------------------------------------------ replay after restart

def _signed_airframe(airframe_factory, kf: Path, key: bytes, *args: str):
    return airframe_factory("--signing-key-file", str(kf), *args, client_key=key)


@pytest.mark.system
@pytest.mark.parametrize("end", ["clean", "killed"])
def test_signed_command_replayed_after_a_restart_is_refused(airframe_factory, tmp_path, end):
    key = os.urandom(32)
    kf = tmp_path / "key"
    kf.write_text(key.hex())
    a = _signed_airframe(airframe_factory, kf, key)
    captured = a.client.pack(_param_set(a.client.mav, "QS_MASS", 0.7))
    a.client.send_raw(captured)
    assert a.client.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "QS_MASS").param_value \
        == pytest.approx(0.7)
    last_genuine = time.monotonic()
    if end == "clean":
        assert a.stop() == 0
    else:
        a.proc.send_signal(signal.SIGKILL)
        a.proc.wait(5)
    state = Path(f"{kf}.sysid1.streams.json")
    assert stat.S_IMODE(state.stat().st_mode) == 0o600
    assert json.loads(state.read_text())["clean"] is (end == "clean")

    b = _signed_airframe(airframe_factory, kf, key)  # the restarted airframe
    replayer = MavClient(_socket(), b.addr)
    try:
        replayer.send_raw(captured)
        time.sleep(max(0.3, last_genuine + UNCLEAN_MARGIN / 1e5 + 0.2 - time.monotonic()))
        assert b.client.param_get("QS_MASS") == pytest.approx(MASS)  # the genuine client
        assert b.client.param_get("QS_RX_REPLAY") == 1
    finally:
        replayer.close()
    b.stop()
    # without the state the same replay is accepted: the attack the state file stops
    c = _signed_airframe(airframe_factory, kf, key, "--signing-state", "off")
    c.client.send_raw(captured)
    assert c.client.wait("PARAM_VALUE", 3.0, lambda m: m.param_id == "QS_MASS").param_value \
        == pytest.approx(0.7)


def test_signing_state_file_round_trip_and_bad_files(tmp_path):
    key = os.urandom(32)
    v = StreamVerifier(key)
    v.streams[(0, 255, 190)] = 123456
    st = SigningState(tmp_path / "s" / "state.json", v)
    assert not st.save(clean=True)  # the directory is made at start-up only
    st.open()
    assert st.save(clean=True) and stat.S_IMODE(st.path.stat().st_mode) == 0o600
    w = StreamVerifier(key)
    assert SigningState(st.path, w).load() == 1 and w.streams == {(0, 255, 190): 123456}
    st.save(clean=False)
    w = StreamVerifier(key)
    SigningState(st.path, w).load()
    assert w.streams == {(0, 255, 190): 123456 + UNCLEAN_MARGIN}
    for junk in (b"", b"{", b"[]", b'{"version": 1, "streams": [[1, 2], "x", [0, 0, 0, -5]]}'):
        st.path.write_bytes(junk)
        w = StreamVerifier(key)
        assert SigningState(st.path, w).load() == 0 and w.streams == {}
    # periodic saves: at most once per interval, only when frames were accepted
    st = SigningState(tmp_path / "p.json", v)
    st.maybe_save(100.0)  # never saved: saves
    first = st.path.stat().st_mtime_ns
    st.maybe_save(101.5)  # nothing accepted since: no write
    assert st.path.stat().st_mtime_ns == first
    v.accepted += 1
    st.maybe_save(101.6)
    assert st.saved_accepted == v.accepted
    v.accepted += 1
    st.maybe_save(101.7)  # within the interval: not yet
    assert st.saved_accepted == v.accepted - 1
    st.maybe_save(102.7)
    assert st.saved_accepted == v.accepted


# ------------------------------------------------------------------ a live swarm

def _run(out: Path, base: int, attack: bool) -> tuple[int, int]:
    """A 2 s lockstep paper run without signing (the table defends alone); with ``attack``
    finding 5's PARAM_SETs go to airframe 1 all along. (datagrams the attacker received,
    PARAM_VALUE answers among them)."""
    cmd = [sys.executable, "-m", "ground.cli", "run", "--scenario", "paper", "--duration", "2",
           "--out", str(out), "--quiet", "--signing", "off", "--base-port", str(base),
           "--spin-us", "0", "--timeout", "120"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    attacker = MavClient(_socket(), ("127.0.0.1", base + 5000))
    got, answers, i = 0, 0, 0
    try:
        while proc.poll() is None:
            if attack:
                name, value = ATTACKS[i % len(ATTACKS)]
                i += 1
                attacker.send(_param_set(attacker.mav, name, value))
            end = time.monotonic() + 0.05
            while (left := end - time.monotonic()) > 0:
                if not select.select([attacker.sock], [], [], left)[0]:
                    continue
                data = attacker.sock.recv(65535)
                got += 1
                answers += sum(m.get_type() == "PARAM_VALUE" for m in attacker.decode(data))
        assert proc.wait() == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        attacker.close()
    return got, answers


@pytest.mark.system
def test_param_attack_on_a_live_swarm_changes_nothing_and_is_counted(tmp_path):
    base = free_base_port(6)
    _run(tmp_path / "clean", base, attack=False)
    got, answers = _run(tmp_path / "hit", base, attack=True)
    assert (tmp_path / "hit" / "log.csv").read_bytes() == \
        (tmp_path / "clean" / "log.csv").read_bytes()  # bit for bit
    s = json.loads((tmp_path / "hit" / "summary.json").read_text())
    counters = s["link_statistics"]["1"]["airframe_counters"]
    assert s["completed"] and answers > 5
    # every attack refused and counted (the counters are read before the run ends; the
    # attack goes on until the processes are gone)
    assert 5 < counters["QS_RX_RANGE"] <= answers
    assert got == answers  # answers only: no telemetry stream to the attacker
    assert counters["QS_NONFINITE"] == 0 and counters["QS_TX_ERROR"] == 0
    clean = json.loads((tmp_path / "clean" / "summary.json").read_text())
    assert clean["link_statistics"]["1"]["airframe_counters"]["QS_RX_RANGE"] == 0
