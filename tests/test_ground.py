"""The swarm end to end: airframe processes, the ground service over Zenoh, ``quadswarm run``.

Real processes, real UDP (127.0.0.1, free ports), real Zenoh sessions; every test stops the
processes it started.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ground.ops.launcher import DEFAULT_SPIN_US
from ground.output.log import Log, read_log
from ground.scenario.loader import load_scenario
from ground.service.profile import INNER, PHASES
from ground.sim.fixed_step import run_fixed_step
from ground.sim.metrics import SUMMARY_KEYS
from protocol import ports
from sitl.pytest_plugin import free_base_port

pytestmark = pytest.mark.system

PY = sys.executable


def _free_tcp() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(endpoint: str, timeout: float = 120.0) -> None:
    """Block until something accepts TCP connections on a ``tcp/HOST:PORT`` endpoint."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"nothing listening on {endpoint}")


def _client_config(endpoint: str) -> zenoh.Config:
    _wait_listening(endpoint)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    return conf


def _ours_running(tag: str) -> list[int]:
    """PIDs of live processes whose command line contains ``tag``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().split()[2]
        except OSError:
            continue
        if tag in cmd and state != "Z":
            out.append(int(d.name))
    return out


class Swarm:
    """Airframe and ground processes started by a test, stopped on exit."""

    def __init__(self, tmp: Path, scenario: str = "paper", n: int = 6) -> None:
        self.tmp = tmp
        self.scenario = scenario
        self.n = n
        self.base = free_base_port(n)
        self.zenoh = f"tcp/127.0.0.1:{_free_tcp()}"
        self.procs: list[subprocess.Popen] = []

    def airframes(self, realtime: bool = False, extra: tuple = ()) -> list[subprocess.Popen]:
        out = []
        for i in range(self.n):
            cmd = [PY, "-m", "ground.cli", "airframe", "--instance", str(i),
                   "--scenario", self.scenario,
                   "--base-port", str(self.base), "--quiet", *extra]
            if realtime:
                cmd.append("--realtime")
            log = open(self.tmp / f"airframe-{i}.log", "w")  # noqa: SIM115
            p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
            self.procs.append(p)
            out.append(p)
        return out

    def ground(self, *args: str, listen: bool = True, name: str = "ground") -> subprocess.Popen:
        z = ["--zenoh-listen", self.zenoh] if listen else ["--zenoh-connect", self.zenoh]
        cmd = [PY, "-m", "ground.cli", "ground", "--scenario", self.scenario, "--base-port",
               str(self.base), "--bind", "127.0.0.1", "--quiet", *z, *args]
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(p)
        return p

    def stop(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture
def swarm(tmp_path):
    s = Swarm(tmp_path)
    yield s
    s.stop()


def _compare_with_in_process(out: Path) -> float:
    d = read_log(out / "log.csv")
    r = run_fixed_step(load_scenario("paper"), duration_s=float(d.t[-1]), progress=False)
    ref = Log(r.columns, r.rows, d.n_aircraft)
    assert len(ref.t) == len(d.t) and np.allclose(ref.t, d.t)
    return float(np.max(np.linalg.norm(ref.positions() - d.positions(), axis=-1)))


@pytest.mark.parametrize("spin", [None, "0"], ids=["spinning", "blocking"])
def test_quadswarm_run_lockstep_matches_the_in_process_run(tmp_path, spin):
    """Acceptance 1 on a CI horizon (the full 180 s is `quadswarm bench run`): the
    distributed lockstep run equals the in-process fixed-step run up to the float32 wire,
    whether the processes busy-poll for their datagrams (the default) or block."""
    out = tmp_path / "run"
    base = free_base_port(6)
    proc = subprocess.run([PY, "-m", "ground.cli", "run", "--scenario", "paper", "--out",
                           str(out), "--duration", "6", "--base-port", str(base), "--quiet",
                           "--timeout", "400", *([] if spin is None else ["--spin-us", spin])],
                          capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "distributed-lockstep" and s["completed"] is True
    assert s["kernels_compiled_in_flight"] == []  # none loaded inside the timed loop
    assert s["telemetry_batches"] == 0  # six agents take each telemetry as it comes
    want_spin = DEFAULT_SPIN_US if spin is None else 0.0
    assert s["spin_us"] == want_spin
    assert json.loads((out / "run.json").read_text())["spin_us"] == want_spin
    for i in range(6):  # the airframes were given the same setting (their ready lines)
        ready = (out / "logs" / f"airframe-{i}.log").read_text()
        assert f"lockstep=1 signing=1 sched=batch spin_us={want_spin:g}" in ready  # signed
    assert s["duration_s"] == pytest.approx(6.0)
    assert _compare_with_in_process(out) <= 0.01
    # the summary every mode carries (tests/test_sim_summary.py: exact and fixed step)
    assert SUMMARY_KEYS <= set(s), sorted(SUMMARY_KEYS - set(s))
    link = s["link_statistics"]
    assert sorted(link) == [str(i) for i in range(1, 7)]
    for st in link.values():
        assert st["odometry_received"] >= 1500 and st["commands_sent"] >= 1500
        assert st["mavlink_bad_dropped"] == 0
        assert st["airframe_counters"]["QS_RX_OK"] > 1500
    assert s["zenoh_samples_received"] >= 6 * 1500  # round 1 of every step, at least
    # where the ground's steps went: every phase measured, together the loop's wall time
    prof = s["step_profile_us"]
    assert set(prof) == {*PHASES, "waiting", "steps", "inner"} and prof["steps"] == 1501
    assert all(prof[k] >= 0.0 for k in (*PHASES, "waiting"))
    assert prof["telemetry"] > 0 and prof["control"] > 0 and prof["command"] > 0
    # the parts inside the phases: the compiled passes within control, the derivative
    # rounds' puts within publish (the paper's pairs come near: rounds 2 and 3 publish)
    inner = prof["inner"]
    assert set(inner) == set(INNER)
    assert 0.0 < inner["kernels"] <= prof["control"]
    assert 0.0 < inner["derivative_puts"] <= prof["publish"]
    per_step = sum(prof[k] for k in (*PHASES, "waiting"))
    assert per_step == pytest.approx(1e6 * s["loop_wall_s"] / 1501, rel=1e-3)
    assert (out / "figures" / "fig1_trajectories.png").exists()
    run = json.loads((out / "run.json").read_text())
    assert run["completed"] and set(run["exit_codes"].values()) == {0}
    assert not _ours_running(str(base))


def test_a_ground_of_twelve_takes_each_steps_telemetry_in_one_pass(tmp_path):
    """Sphere-12 in one ground and one airframe host: the agents hold each step's telemetry
    and take it together (Lockstep.take_held, 8 agents or more), the airframe host makes
    its vehicles' ODOMETRY payloads together; the run still equals the in-process
    fixed-step run up to the float32 wire, nothing is dropped on the way."""
    out = tmp_path / "run"
    base = free_base_port(12)
    proc = subprocess.run([PY, "-m", "ground.cli", "run", "--scenario", "sphere-12", "--out",
                           str(out), "--duration", "3", "--base-port", str(base), "--quiet",
                           "--timeout", "400", "--airframes-per-process", "12"],
                          capture_output=True, text=True, timeout=500)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] is True and s["kernels_compiled_in_flight"] == []
    # a pass every step at least (a loaded machine splits some: a hold ends after 2 ms)
    assert s["telemetry_batches"] >= 751
    d = read_log(out / "log.csv")
    r = run_fixed_step(load_scenario("sphere-12"), duration_s=float(d.t[-1]), progress=False)
    ref = Log(r.columns, r.rows, d.n_aircraft)
    assert len(ref.t) == len(d.t) == 151 and np.allclose(ref.t, d.t)  # logged at 50 Hz
    assert float(np.max(np.linalg.norm(ref.positions() - d.positions(), axis=-1))) <= 0.01
    for st in s["link_statistics"].values():
        assert st["odometry_received"] >= 750 and st["commands_sent"] >= 750
        assert st["odometry_out_of_step"] == 0 and st["odometry_nonfinite"] == 0
        assert st["wrong_address_dropped"] == 0 and st["mavlink_bad_dropped"] == 0
    assert s["zenoh_samples_received"] >= 12 * 750


@pytest.mark.parametrize("value", ["-1", "nan", "inf"])
def test_quadswarm_run_refuses_a_bad_spin(tmp_path, value):
    proc = subprocess.run([PY, "-m", "ground.cli", "run", "--scenario", "paper", "--out",
                           str(tmp_path / "run"), "--spin-us", value, "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "spin_us must be a finite number >= 0" in proc.stderr
    assert not (tmp_path / "run" / "logs").exists()  # nothing was started
    for prog in ("airframe", "ground"):
        p = subprocess.run([PY, "-m", "ground.cli", prog, "--scenario", "paper", "--spin-us",
                            value],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2 and f"quadswarm {prog}: --spin-us" in p.stderr, p.stderr


def test_outside_zenoh_subscriber_decodes_live_states(swarm, tmp_path):
    """Acceptance 4: a few lines of zenoh-python on quadswarm/** decode the documented
    layout of a live run."""
    swarm.airframes()
    g = swarm.ground("--duration", "4", "--swarm", "demo")
    conf = _client_config(swarm.zenoh)
    got: list[tuple[str, tuple]] = []
    status: list[dict] = []

    def on_sample(sample):
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if key.endswith("/state"):
            got.append((key, struct.unpack("<4sHBBIQd19d", data)))
        elif key.endswith("/status"):
            status.append(json.loads(data))

    with zenoh.open(conf) as session:
        session.declare_subscriber("quadswarm/**", on_sample)
        deadline = time.monotonic() + 120
        while g.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
    assert g.returncode == 0, (tmp_path / "ground.log").read_text()
    assert len(got) > 100
    key, v = got[-1]
    assert v[0] == b"QSWS" and v[1] == 1
    assert key == f"quadswarm/demo/aircraft/{v[4]}/state"
    pos = np.array(v[7:10])
    q = np.array(v[19:23])
    assert 10.0 < pos[2] < 90.0 and abs(np.linalg.norm(q) - 1.0) < 1e-6
    assert {k.split("/")[3] for k, _ in got} == {str(i) for i in range(1, 7)}


def test_malformed_zenoh_samples_are_counted_not_fatal(swarm, tmp_path):
    swarm.airframes()
    out = tmp_path / "out"
    g = swarm.ground("--duration", "3", "--out", str(out))
    conf = _client_config(swarm.zenoh)
    with zenoh.open(conf) as session:
        pub = session.declare_publisher("quadswarm/default/aircraft/3/state")
        deadline = time.monotonic() + 120
        while g.poll() is None and time.monotonic() < deadline:
            pub.put(b"\x00" * 37)
            pub.put(os.urandom(180))
            time.sleep(0.01)
    assert g.returncode == 0, (tmp_path / "ground.log").read_text()
    s = json.loads((out / "summary.json").read_text())
    assert s["zenoh_samples_bad"] > 10 and s["completed"] is True


def test_realtime_run_and_an_agent_killed_mid_run(swarm, tmp_path):
    """Acceptance 2 and 3 (short horizon): real-time mode; the agent of aircraft 6 runs in
    its own process and is killed: its airframe fails safe, the others see the departure
    through liveliness and keep flying without collision."""
    swarm.airframes(realtime=True, extra=("--fs-action", "hover"))
    out = tmp_path / "out"
    main = swarm.ground("--realtime", "--duration", "12", "--aircraft", "0", "1", "2", "3",
                        "4", "--out", str(out), name="ground-main")
    _wait_listening(swarm.zenoh)
    lone = swarm.ground("--realtime", "--duration", "60", "--aircraft", "5", listen=False,
                        name="ground-6")
    flying: list[float] = []
    with zenoh.open(_client_config(swarm.zenoh)) as session:
        session.declare_subscriber(
            "quadswarm/default/status",
            lambda smp: flying.append(json.loads(smp.payload.to_bytes())["time_s"]))
        deadline = time.monotonic() + 120
        while not (flying and flying[-1] > 4.0) and time.monotonic() < deadline:
            assert lone.poll() is None, (tmp_path / "ground-6.log").read_text()
            time.sleep(0.1)
    assert flying and flying[-1] > 4.0, "the swarm never took off"
    lone.kill()  # SIGKILL: no goodbye; liveliness must notice
    lone.wait()
    deadline = time.monotonic() + 120
    while main.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert main.returncode == 0, (tmp_path / "ground-main.log").read_text()
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "distributed-realtime" and s["completed"] is True
    assert s["kernels_compiled_in_flight"] == []  # every kernel loaded before the loop
    assert [d["aircraft"] for d in s["departures"]] == [6]
    assert s["min_separation_seen_m"] > 10.0  # no collision among the flying aircraft
    assert s["command_latency_us"]["count"] > 1000
    log6 = (tmp_path / "airframe-5.log").read_text().lower()
    assert "failsafe" in log6


def test_a_ground_whose_port_is_taken_says_so_and_exits():
    """A port in use: a clear message naming aircraft and port, exit 2, at once (it used
    to raise after opening its Zenoh session, whose thread then kept the process alive)."""
    base = free_base_port(2)
    port = ports.PortPlan(base_port=base).offboard_remote(1)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", port))
        r = subprocess.run([PY, "-m", "ground.cli", "ground", "--scenario", "paper",
                            "--base-port", str(base), "--bind", "127.0.0.1", "--quiet"],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert f"aircraft 2: cannot bind UDP 127.0.0.1:{port}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("name", ["paper", "gentle", "sphere-12", "paper-smooth"])  # 40 s
def test_local_references_in_compiled_blocks_are_the_python_objects_bits(name):
    """The ground's references of a block of control steps (one compiled call) against the
    Python objects at every time the lockstep asks for (time_usec * 1e-6, the next step's
    (t_us + period) * 1e-6), through the pieces' breakpoints, and at odd times."""
    from ground.service.references import BLOCK_BACK, BLOCK_STEPS, LocalReferences
    from ground.sim.model import SwarmModel

    sc = load_scenario(name)
    model = SwarmModel(sc)
    inst = list(range(sc.n_aircraft))
    fast = LocalReferences(model, sc.reference.offsets_m, inst, period_us=4000)
    slow = LocalReferences(model, sc.reference.offsets_m, inst)
    assert fast._compiled is not None
    times = [k * 4000 * 1e-6 for k in range(0, 3 * BLOCK_STEPS + 7)]
    times += [(k * 4000 + 4000) * 1e-6 for k in range(5000, 5003)]  # a jump ahead
    for b in model.reference.breakpoints:  # either side of every piece's start
        times += [k * 4000 * 1e-6 for k in range(round(b * 250) - 3, round(b * 250) + 4)]
    times += [0.0123456, 17.5, 1e-6 * 1234567]  # off the grid, inside and beyond a block
    for t in times:
        (e1, y1), (e2, y2) = fast.at(t), slow.at(t)
        assert e1.tobytes() == e2.tobytes() and y1.tobytes() == y2.tobytes(), t
    assert len(fast._block) == BLOCK_STEPS
    # real time: agents of one process a step or two apart share a block
    rt = LocalReferences(model, sc.reference.offsets_m, inst, period_us=4000)
    for k in range(1000, 1300):
        for lag in (0, 2, 1):
            t = (k - lag) * 4000 * 1e-6
            assert rt.at(t)[0].tobytes() == slow.at(t)[0].tobytes(), t
        if k == 1000:
            first = rt._block_us
    assert first == ((1000 - BLOCK_BACK) * 4000, (1000 - BLOCK_BACK + BLOCK_STEPS - 1) * 4000)
    assert rt.blocks_made == 2  # 300 steps: the first block and the one after it


def test_records_rows_in_machine_code_are_the_model_log_rows():
    """Records.stream's compiled rows (ground.sim.log_kernel, references of the stream's
    rows in one call) against SwarmModel.log_row, bit for bit, for the steps a lockstep
    ground records (agents in two batches, as two processes' halves would come)."""
    from types import SimpleNamespace

    from ground.control.exact import DIAG_SIZE, S1_GUARD, S1_SIZE
    from ground.service.records import Records
    from ground.sim.model import Diagnostics, SwarmModel

    sc = load_scenario("paper")
    model = SwarmModel(sc)
    n = model.n
    agents = [SimpleNamespace(instance=i, aircraft_id=i + 1) for i in range(n)]
    rec = Records(sc, model, list(range(1, n + 1)), logging=True)
    assert rec._cr is not None
    rng = np.random.default_rng(5)
    want = []
    for step in range(0, 40):
        t = (step * 4000 + 40_000_000) * 1e-6  # either side of the 40 s breakpoint
        X = model.initial_states() + rng.normal(size=(n, 13))
        S1, DIAG = rng.normal(size=(n, S1_SIZE)), rng.normal(size=(n, DIAG_SIZE))
        rot, sat = rng.normal(size=(n, 4)), rng.integers(0, 5, n)
        use = np.ones((n, n), dtype=bool)
        for lo, hi in ((0, 2), (2, n)):
            rec.record(agents[lo:hi], t, step, X[lo:hi], rot[lo:hi], sat[lo:hi], S1[lo:hi],
                       DIAG[lo:hi], X[:, :3], use[lo:hi], np.arange(1, n + 1))
        if step % rec.out_every == 0:
            want.append(model.log_row(t, X, Diagnostics(S1, rot, DIAG),
                                      extra=np.stack([sat, S1[:, S1_GUARD]], axis=1)))
    rec.stream()
    assert len(rec.rows) == len(want) == 8
    for got, w in zip(rec.rows, want, strict=True):
        assert got.tobytes() == w.tobytes()
