"""The ground under attack and faults (issue 15): findings 1, 3, 4 and the ground side of 2
and 6.

The pieces on their own (the one-sample rule, the step window, the watchdog, pair
activity, bounded extrapolation, the ``--out`` check): ``tests/test_service_agent.py``.
Here system tests attack a live lockstep swarm (airframe processes, the ground service,
real UDP and Zenoh on 127.0.0.1) and show the run completing with the clean run's log
bit for bit and the rejection counted in ``summary.json``; faults (a stalled airframe, an
interrupted ground, a real-time airframe stopped for seconds) end without a summary that
looks finished.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ground.service.bus import FIFO_CAPACITY, SwarmBus, ZenohOptions
from ground.service.lockstep import STEP_WINDOW
from protocol import mavlink as pm
from protocol.link import MavlinkLink, udp_socket
from protocol.signing import signing_timestamp
from protocol.zenoh_schema import decode_fields, encode_state, state_key
from sitl.pytest_plugin import free_base_port

PY = sys.executable
KEY_HEX = bytes(range(32)).hex()
DURATION_S = "3"


# -- a live swarm -------------------------------------------------------------------------
def _free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Swarm:
    """Six airframes and one ground on loopback (the paper scenario), stopped on exit."""

    def __init__(self, tmp: Path, *, key_file: Path | None = None, realtime: bool = False,
                 ground_args: tuple = (), duration: str = DURATION_S) -> None:
        self.tmp = tmp
        self.n = 6
        self.base = free_base_port(self.n)
        self.endpoint = f"tcp/127.0.0.1:{_free_tcp()}"
        self.out = tmp / "out"
        key = ["--signing-key-file", str(key_file)] if key_file else []
        rt = ["--realtime"] if realtime else []
        self.procs: list[subprocess.Popen] = []
        for i in range(self.n):
            self._start(f"airframe-{i}", ["airframe", "--instance", str(i), "--scenario",
                                          "paper", "--base-port", str(self.base), "--quiet",
                                          *key, *rt])
        self.ground = self._start("ground", [
            "ground", "--scenario", "paper", "--base-port", str(self.base), "--bind",
            "127.0.0.1", "--zenoh-listen", self.endpoint, "--duration", duration,
            "--out", str(self.out), "--quiet", *key, *rt, *ground_args])

    def _start(self, name: str, args: list[str]) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115
        p = subprocess.Popen([PY, "-m", "ground.cli", *args], stdout=log,
                             stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def session(self) -> zenoh.Session:
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        deadline = time.monotonic() + 120
        while True:
            try:
                with socket.create_connection((host, int(port)), timeout=0.5):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("connect/endpoints", f'["{self.endpoint}"]')
        return zenoh.open(conf)

    def wait_flying(self, session: zenoh.Session, t_s: float = 1.0) -> int:
        """Block until aircraft 1 publishes a state of time >= t_s; its step."""
        sub = session.declare_subscriber("quadswarm/default/aircraft/1/state",
                                         zenoh.handlers.FifoChannel(1 << 16))
        deadline = time.monotonic() + 180
        try:
            while time.monotonic() < deadline:
                s = sub.try_recv()
                if s is None:
                    time.sleep(0.002)
                    continue
                f = decode_fields(s.payload.to_bytes())
                if f[4] >= t_s:
                    return f[1]
            raise TimeoutError("the swarm never flew")
        finally:
            sub.undeclare()

    def wait_ground(self, timeout_s: float = 240.0) -> int:
        return self.ground.wait(timeout=timeout_s)

    def summary(self) -> dict:
        return json.loads((self.out / "summary.json").read_text())

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def swarms(tmp_path):
    made: list[Swarm] = []

    def make(name: str, **kw) -> Swarm:
        d = tmp_path / name
        d.mkdir()
        made.append(Swarm(d, **kw))
        return made[-1]

    yield make
    for s in made:
        s.stop()


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory) -> tuple[bytes, dict]:
    """The log and summary of an unattacked lockstep run of the same length."""
    tmp = tmp_path_factory.mktemp("clean")
    s = Swarm(tmp)
    try:
        assert s.wait_ground() == 0, (tmp / "ground.log").read_text()
        return (s.out / "log.csv").read_bytes(), s.summary()
    finally:
        s.stop()


@pytest.fixture(scope="module")
def clean_log(clean_run) -> bytes:
    return clean_run[0]


def _send_as(src_port: int, dst_port: int, payload: bytes) -> bool:
    """Send a UDP datagram to 127.0.0.1:dst_port that appears to come from
    127.0.0.1:src_port (a raw socket: needs CAP_NET_RAW); False when not allowed."""
    try:
        raw = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_UDP)
    except PermissionError:
        return False
    with raw:
        header = struct.pack("!HHHH", src_port, dst_port, 8 + len(payload), 0)  # no checksum
        raw.sendto(header + payload, ("127.0.0.1", 0))
    return True


@pytest.mark.system
def test_a_full_zenoh_queue_never_blocks_the_ground_that_drains_it(tmp_path):
    """The ground's Zenoh FIFO is bounded; a flood fills it and waits (back-pressure).
    Publishing our own sample then must not block: Zenoh would deliver it into the full
    FIFO inside put(), in the very thread that drains it (a freeze). Every sample is then
    taken, ours first."""
    ep = f"tcp/127.0.0.1:{_free_tcp()}"
    bus = SwarmBus(ZenohOptions(listen=[ep]), "t", [1])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    z = zenoh.open(conf)
    n_flood = 4 * FIFO_CAPACITY  # more than the FIFO and every buffer on the way
    state = np.zeros(13)
    state[6] = 1.0
    try:
        deadline = time.monotonic() + 10
        while not list(z.info.peers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        pub = z.declare_publisher(state_key("t", 2),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        # the ground's subscriber known to the flooding session (a fixed 0.5 s was not
        # always enough on a loaded machine: the flood then went to nobody)
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pub.matching_status.matching, "the ground's subscriber never matched"
        flood = threading.Thread(target=lambda: [
            pub.put(encode_state(2, k, 0.0, 1, 0, state)) for k in range(n_flood)],
            daemon=True)
        flood.start()
        time.sleep(1.5)  # the FIFO is full by now; the flood waits on it
        assert flood.is_alive(), "the flood was not held back: the FIFO is not bounded"
        done = threading.Event()
        threading.Thread(target=lambda: (bus.publish(encode_state(1, 7, 0.0, 1, 0, state),
                                                     1), done.set()), daemon=True).start()
        assert done.wait(2.0), "publishing our own sample blocked on the full FIFO"
        got = bus.drain_fields(256)
        assert (got[0][0], got[0][1]) == (1, 7)  # ours, first
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            more = bus.drain_fields(256)
            got += more
            if not more and not flood.is_alive():
                break
            if not more:
                time.sleep(0.01)
        flood.join(5)
        seqs = [f[1] for f in got if f[0] == 2]
        assert seqs == list(range(n_flood))  # every one, in order: none lost
    finally:
        z.close()
        bus.close()


@pytest.mark.system
def test_forged_signature_far_in_the_future_cannot_lock_the_ground_out(swarms, clean_log,
                                                                        tmp_path):
    """Finding 1: one datagram to the ground port "from airframe 0" with a garbage
    signature, a valid link id and a timestamp one year ahead."""
    key_file = tmp_path / "key"
    key_file.write_text(KEY_HEX)
    key_file.chmod(0o600)
    s = swarms("signed", key_file=key_file)
    with s.session() as z:
        s.wait_flying(z)
    forger = MavlinkLink(udp_socket("127.0.0.1", 0), 1, 1, key=bytes(32), link_id=1)
    forger.mav.signing.timestamp = signing_timestamp() + 365 * 86400 * 100_000
    frame = forger.pack(pm.heartbeat(False, 3))  # garbage signature, a year ahead
    forger.close()
    # from the airframe's own address (spoofed) when the test may, else from another
    spoofed = _send_as(s.base + 5000, s.base, frame)
    if not spoofed:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            u.sendto(frame, ("127.0.0.1", s.base))
    assert s.wait_ground() == 0, (s.tmp / "ground.log").read_text()
    assert (s.out / "log.csv").read_bytes() == clean_log
    summ = s.summary()
    assert summ["completed"] is True
    if spoofed:  # it reached the verifier: refused on its hash, before its timestamp
        assert summ["link_statistics"]["1"]["mavlink_refused"].get("badsig", 0) == 1
        assert summ["rejected"]["mavlink_refused"].get("badsig", 0) == 1
    else:
        assert summ["rejected"]["mavlink_wrong_address"] == 1


@pytest.mark.system
def test_forged_odometry_from_another_socket_does_not_falsify_the_run(swarms, clean_log):
    """Finding 3, without signing: a valid-CRC ODOMETRY "from sysid 1" with
    time_usec = 1e15 from another socket during the lockstep run."""
    s = swarms("unsigned")
    with s.session() as z:
        s.wait_flying(z)
    tel = pm.Telemetry()
    x = np.zeros(13)
    x[6] = 1.0
    forger = MavlinkLink(udp_socket("127.0.0.1", 0), 1, 1)
    forger.set_default_peer(("127.0.0.1", s.base))
    forger.send(tel.odometry(10**15, tel.convert(x)))
    forger.close()
    assert s.wait_ground() == 0, (s.tmp / "ground.log").read_text()
    assert (s.out / "log.csv").read_bytes() == clean_log
    summ = s.summary()
    assert summ["completed"] is True and summ["duration_s"] == pytest.approx(3.0)
    assert summ["link_statistics"]["1"]["wrong_address_dropped"] == 1
    assert summ["rejected"]["mavlink_wrong_address"] == 1


FLOOD = 30_000  # future-step samples (the 150k: the report's measurement)


@pytest.mark.system
def test_a_zenoh_flood_of_future_steps_is_bounded_and_changes_nothing(swarms, clean_run):
    """Finding 4 (and 2's freeze): many valid samples of far-future steps from an outside
    session; the ground's memory stays bounded, the run is the clean one bit for bit.

    Memory is the ground's own peak while flying (``peak_rss_flight_kb``) against the
    clean run's: the end of a run (figures) adds ~50 MB, and sampling the process from
    outside raced with it on a slow machine."""
    clean_log, clean_summary = clean_run
    s = swarms("flood")
    state = np.zeros(13)
    state[6] = 1.0
    with s.session() as z:
        step = s.wait_flying(z)
        # BLOCK: the flood waits on the ground's back-pressure instead of being dropped in
        # the sender's own queue, so all of it reaches the ground.
        pubs = {a: z.declare_publisher(state_key("default", a),
                                       congestion_control=zenoh.CongestionControl.BLOCK)
                for a in range(1, 7)}
        for k in range(FLOOD):
            a = 1 + k % 6
            pubs[a].put(encode_state(a, step + STEP_WINDOW + 10 + k, 99.0, 1, 1, state))
        time.sleep(0.5)
    assert s.wait_ground() == 0, (s.tmp / "ground.log").read_text()
    assert (s.out / "log.csv").read_bytes() == clean_log
    summ = s.summary()
    rej = summ["rejected"]
    print(f"{rej['zenoh_out_of_window']} of {FLOOD} flood samples dropped as out of window")
    assert rej["zenoh_out_of_window"] >= FLOOD // 2  # Zenoh may drop some; none is kept
    rss0, rss1 = clean_summary["peak_rss_flight_kb"], summ["peak_rss_flight_kb"]
    print(f"ground peak RSS in flight {rss0} kB clean, {rss1} kB with {FLOOD} samples")
    assert rss0 > 0
    # the bounded FIFO holds ~10 MB at most; the whole flood queued would be ~35 MB more
    assert rss1 - rss0 < 25_000


@pytest.mark.system
def test_a_conflicting_sample_is_dropped_and_reported(swarms, clean_log):
    """Finding 2's forged states: samples of aircraft 2 for the coming steps, published
    by an outside session while the lockstep runs; one sample per (aircraft, step, round)
    (the agent's own replaces a forged one taken first), the conflicts reported with the
    aircraft named, the rounds never freeze and the run is the clean one bit for bit."""
    s = swarms("conflict")
    state = np.zeros(13)
    state[6] = 1.0
    with s.session() as z:
        step = s.wait_flying(z)
        pub = z.declare_publisher(state_key("default", 2))
        sub = z.declare_subscriber("quadswarm/default/aircraft/1/state",
                                   zenoh.handlers.FifoChannel(1 << 16))
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:  # the next few steps, as the swarm goes
            while (got := sub.try_recv()) is not None:
                step = max(step, decode_fields(got.payload.to_bytes())[1])
            for k in range(step + 1, step + 4):
                pub.put(encode_state(2, k, k / 250, 1, 1, state))
            time.sleep(0.002)
        sub.undeclare()
    assert s.wait_ground() == 0, (s.tmp / "ground.log").read_text()
    assert (s.out / "log.csv").read_bytes() == clean_log
    summ = s.summary()
    assert summ["completed"] is True
    assert summ["rejected"]["zenoh_conflicting_samples"].get("2", 0) >= 1
    assert all(c["aircraft"] == 2 for c in summ["rejected"]["zenoh_conflicts"])


@pytest.mark.system
def test_a_stalled_step_stops_the_run_naming_the_missing_airframe(swarms):
    """The watchdog: an airframe stopped mid-run; the ground ends non-zero within the step
    timeout, names it, and leaves no summary that looks finished (the rows flown stay)."""
    s = swarms("stall", ground_args=("--step-timeout", "2"))
    with s.session() as z:
        s.wait_flying(z, 1.5)
    victim = s.procs[3]  # airframe instance 3: aircraft 4
    victim.send_signal(signal.SIGSTOP)
    try:
        code = s.wait_ground(60)
    finally:
        victim.send_signal(signal.SIGCONT)
    text = (s.tmp / "ground.log").read_text()
    assert code != 0
    assert "lockstep stalled" in text and "[4]" in text, text
    assert not (s.out / "summary.json").exists() and not (s.out / "log.csv").exists()
    inc = json.loads((s.out / "summary.incomplete.json").read_text())
    assert inc["completed"] is False and "[4]" in inc["stalled"]
    rows = (s.out / "log.csv.partial").read_text().splitlines()
    assert len(rows) > 1 + 25  # the header and about a second's rows (50 Hz)


@pytest.mark.system
def test_an_interrupted_ground_keeps_its_rows_and_no_summary(swarms):
    s = swarms("interrupt")
    with s.session() as z:
        s.wait_flying(z, 2.0)
    s.ground.send_signal(signal.SIGTERM)
    assert s.wait_ground(60) != 0
    assert not (s.out / "summary.json").exists()
    assert json.loads((s.out / "summary.incomplete.json").read_text())["completed"] is False
    lines = (s.out / "log.csv.partial").read_text().splitlines()
    assert len(lines) > 1 + 25
    assert all(len(r.split(",")) == len(lines[0].split(",")) for r in lines)


@pytest.mark.system
def test_a_realtime_airframe_stopped_for_seconds_is_not_a_phantom(swarms):
    """Finding 6: a real-time airframe stopped for 3 s (SIGSTOP/SIGCONT) rejoins behind;
    no agent extrapolates it (or is extrapolated by it) by more than the bound (0.5 s;
    without it: the 3 s and phantom separations), and the run ends."""
    s = swarms("realtime", realtime=True, duration="7")
    with s.session() as z:
        s.wait_flying(z, 1.5)
    victim = s.procs[2]  # aircraft 3
    victim.send_signal(signal.SIGSTOP)
    time.sleep(3.0)
    victim.send_signal(signal.SIGCONT)
    code = s.wait_ground(120)
    summ = s.summary()
    assert code == 0 and summ["completed"] is True, (s.tmp / "ground.log").read_text()
    assert summ["rejected"]["neighbour_extrapolation_max_s"] <= 0.5
    assert summ["min_separation_seen_m"] > 15.0, summ["departures"]
    lagging = [d for d in summ["departures"] if d["via"] == "out of step"]
    stale = summ["rejected"]["neighbour_samples_out_of_step"]
    print(f"departures {summ['departures']}, out-of-step samples {stale}")
    assert bool(lagging) == (stale > 0)


def _children_of_run(base: int) -> list[int]:
    """PIDs of live processes started for the run on ``--base-port base``."""
    out = []
    for d in Path("/proc").iterdir():
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            state = (d / "stat").read_text().split()[2]
        except (OSError, IndexError):
            continue
        if b"--base-port" in cmd and str(base).encode() in cmd and state != "Z":
            out.append(int(d.name))
    return out


@pytest.mark.system
def test_killing_the_launcher_leaves_the_rows_flown_and_no_summary(tmp_path):
    """Finding 6: `quadswarm run` killed (SIGKILL) mid-run; its ground (PDEATHSIG) ends
    without a summary that looks finished, and the rows streamed so far stay on disk."""
    out = tmp_path / "run"
    base = free_base_port(6)
    run = subprocess.Popen([PY, "-m", "ground.cli", "run", "--scenario", "paper", "--out",
                            str(out), "--duration", "60", "--base-port", str(base), "--quiet"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        partial = out / "log.csv.partial"
        while not (partial.exists() and len(partial.read_bytes().splitlines()) > 60):
            assert time.monotonic() < deadline and run.poll() is None
            time.sleep(0.2)
        run.kill()
        run.wait()
        deadline = time.monotonic() + 60
        while _children_of_run(base) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _children_of_run(base)
    finally:
        if run.poll() is None:
            run.kill()
        for pid in _children_of_run(base):
            os.kill(pid, signal.SIGKILL)
    assert not (out / "summary.json").exists() and not (out / "log.csv").exists()
    assert json.loads((out / "summary.incomplete.json").read_text())["completed"] is False
    assert len(partial.read_bytes().splitlines()) > 60
