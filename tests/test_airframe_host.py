"""Several vehicles in one airframe process (``quadswarm airframe --instances``,
``sitl.vehicle.host``), ``quadswarm run`` / ``quadswarm compose --airframes-per-process``.

The central claim: a hosted vehicle is bit for bit the vehicle of a process of its own.
Checked three ways: the batched physics kernel against one ``advance`` per body (in process,
crashes, touchdowns, lift-offs and non-finite states included); the lockstep telemetry of a
hosted vehicle against the same vehicle alone (packets); and a whole ``quadswarm run`` of
the paper swarm with one process per aircraft against one host for all six (log.csv byte
for byte).
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ground.ops.launcher import (
    AUTO,
    airframe_groups,
    airframes_per_process,
    group_name,
    per_process_arg,
)
from protocol.mavlink import M
from sitl.pytest_plugin import (
    READY_TIMEOUT_S,
    MavClient,
    free_base_port,
    payload,
    start_airframe,
    step_messages,
)
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.host import format_instances, parse_instances
from sitl.vehicle.physics import (
    FLYING,
    GROUND_CONTACT,
    LIFTOFF,
    NONFINITE,
    TOUCHDOWN,
    Body,
    BodyRows,
    advance_rows,
)

REPO = Path(__file__).resolve().parents[1]
MASS, FMAX, G = 0.5, 4.0, 9.81
HOVER = [0.25 * MASS * G / FMAX] * 4


# -- instance lists, the per-process rule ---------------------------------------------------

def test_instance_lists_parse_and_format():
    assert parse_instances("0-11") == list(range(12))
    assert parse_instances("0,3,5-7") == [0, 3, 5, 6, 7]
    assert parse_instances("4") == [4]
    for bad in ("", "x", "3-1", "0,0", "1-3,2", "-1", "0-1000"):
        with pytest.raises(ValueError, match="--instances"):
            parse_instances(bad)
    assert format_instances([0, 1, 2, 3]) == "0-3"
    assert format_instances([0, 3, 5, 6, 7]) == "0,3,5-7"


def test_airframes_per_process_rule_and_groups():
    # one core for the ground, the airframe processes on the others
    assert airframes_per_process(AUTO, 6, cpu_count=2) == 6
    assert airframes_per_process(AUTO, 100, cpu_count=2) == 100
    assert airframes_per_process(AUTO, 100, cpu_count=1) == 100
    assert airframes_per_process(AUTO, 1, cpu_count=8) == 1
    assert airframes_per_process(AUTO, 6, cpu_count=8) == 1
    assert airframes_per_process(AUTO, 7, cpu_count=3) == 4
    assert airframes_per_process(AUTO, 24, cpu_count=5) == 6
    assert airframes_per_process(6, 6) == 6
    for bad in (0, -1, 7, "x"):
        with pytest.raises(ValueError, match="--airframes-per-process"):
            airframes_per_process(bad, 6)
    assert airframe_groups(7, 3) == [[0, 1, 2], [3, 4, 5], [6]]
    assert [group_name(g) for g in airframe_groups(7, 3)] == [
        "airframes-0-2", "airframes-3-5", "airframe-6"]
    assert group_name([4]) == "airframe-4"
    assert per_process_arg("auto") == AUTO and per_process_arg("3") == 3


@pytest.mark.parametrize("value", ["0", "-1", "x"])
def test_run_refuses_bad_airframes_per_process(value, capsys):
    from ground.cli import main

    with pytest.raises(SystemExit) as e:
        main(["run", "--scenario", "paper", "--out", "/nonexistent/x",
              "--airframes-per-process", value])
    assert e.value.code == 2
    assert "--airframes-per-process" in capsys.readouterr().err


def test_run_and_compose_refuse_more_per_process_than_aircraft(tmp_path, capsys):
    from ground.cli import main

    assert main(["run", "--scenario", "paper", "--out", str(tmp_path / "o"),
                 "--airframes-per-process", "7"]) == 2
    assert "--airframes-per-process 7: more than the scenario's 6" in capsys.readouterr().err
    assert main(["compose", "--scenario", "paper", "--auth", "off",
                 "--airframes-per-process", "7"]) == 2
    assert "--airframes-per-process 7" in capsys.readouterr().err


def test_airframe_host_refuses_backends_and_one_vehicle_options(tmp_path):
    from ground.cli import build_parser
    from ground.ops.vehicle import airframe_base_config
    from sitl.vehicle.cli import host_configs_from_args

    def configs(*extra: str):
        a = build_parser().parse_args(["airframe", "--instances", "0-2", "--scenario", "paper",
                                       *extra])
        return host_configs_from_args(a, airframe_base_config)

    for extra, why in ((["--backend", "px4"], "--backend mavlink"),
                       (["--backend", "ardupilot"], "--backend mavlink"),
                       (["--sysid", "9"], "--sysid"),
                       (["--local-port", "15000"], "--local-port"),
                       (["--signing-state", "/tmp/one.json"], "{sysid}"),
                       (["--aircraft", "2"], "--aircraft")):
        with pytest.raises(ValueError, match=why.replace("{", r"\{").replace("}", r"\}")):
            configs(*extra)
    key = tmp_path / "key"
    key.write_bytes(bytes(range(32)))
    cfgs = configs("--base-port", "30000", "--signing-state", "/tmp/s-{sysid}.json",
                   "--signing-key-file", str(key))
    assert [(c.instance, c.sysid, c.local_port, c.remote_port) for c in cfgs] == [
        (i, i + 1, 35000 + i, 30000 + i) for i in range(3)]
    assert [c.signing_state_path for c in cfgs] == [f"/tmp/s-{i + 1}.json" for i in range(3)]
    assert cfgs[1].label == "paper[2]" and cfgs[1].initial_state[0] != cfgs[0].initial_state[0]


@pytest.mark.system
def test_a_host_that_cannot_bind_one_vehicle_exits_2_naming_it(tmp_path):
    base = free_base_port(3)
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", base + 5000 + 2))
    try:
        p = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--instances",
                            "0-2", "--scenario", "hover", "--bind-host", "127.0.0.1",
                            "--base-port", str(base), "--quiet"], cwd=REPO,
                           capture_output=True, text=True, timeout=120,
                           env=dict(os.environ, XDG_STATE_HOME=str(tmp_path)))
    finally:
        taken.close()
    assert p.returncode == 2 and f"instance 2 (local port 127.0.0.1:{base + 5002})" in p.stderr
    assert "ready" not in p.stdout


@pytest.mark.system
def test_airframe_host_refusal_exits_2_with_the_reason():
    p = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--instances", "0-1",
                        "--backend", "px4"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 2 and "--instances hosts MAVLink vehicles only" in p.stderr
    assert "ready" not in p.stdout


# -- the batched physics kernel ---------------------------------------------------------------

def _bodies(n: int, seed: int) -> list[Body]:
    r = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x0 = np.zeros(13)
        x0[:3] = r.normal(size=3)
        x0[2] = abs(x0[2]) * r.choice([0.0, 1.0, 0.001])  # landed, flying, about to touch
        q = r.normal(size=4)
        x0[6:10] = q / np.linalg.norm(q) if r.random() < 0.6 else [1, 0, 0, 0]
        x0[3:6] = r.normal(size=3) * r.choice([0.0, 1.0])
        x0[10:13] = r.normal(size=3) * r.choice([0.0, 1.0])
        cfg = AirframeConfig(initial_state=x0, mass_kg=0.3 + r.random(),
                             motor_time_constant_s=float(r.choice([0.0, 0.02])),
                             reversible=bool(r.integers(2)))
        b = Body(cfg, 0.001)
        b.cmd[0, :] = r.uniform(0.0, 4.0, 4)
        b.motor[0, :] = r.uniform(0.0, 4.0, 4)
        if r.random() < 0.05:
            b.cmd[0, 0] = 1e300  # diverges: NONFINITE
        out.append(b)
    return out


def test_advance_rows_is_bit_for_bit_one_advance_per_body():
    n = 12
    rng = np.random.default_rng(3)
    seen = set()
    for trial in range(40):
        alone, hosted = _bodies(n, trial), _bodies(n, trial)
        rows = BodyRows(n)
        for i, b in enumerate(hosted):
            b.bind_rows(rows, i)
            rows.P[i] = b.P
        events = np.zeros(n, dtype=np.int64)
        for _ in range(40):
            sel = np.sort(rng.choice(n, size=int(rng.integers(1, n + 1)), replace=False))
            live = np.array([i for i in sel if not hosted[i].frozen[0]], dtype=np.int64)
            want = {int(i): alone[i].advance(4) for i in sel if not alone[i].frozen[0]}
            if len(live):
                advance_rows(rows.X, rows.motor, rows.cmd, rows.P, rows.frozen, rows.landed,
                             live, 4, events[:len(live)])
            got = dict(zip(live.tolist(), events[:len(live)].tolist(), strict=True))
            assert got == want
            seen.update(want.values())
            for a, b in zip(alone, hosted, strict=True):
                assert a.X.tobytes() == b.X.tobytes() and a.motor.tobytes() == b.motor.tobytes()
                assert (a.frozen[0], a.landed[0]) == (b.frozen[0], b.landed[0])
    assert seen == {FLYING, GROUND_CONTACT, NONFINITE, TOUCHDOWN, LIFTOFF}


def test_bound_body_keeps_its_values_in_its_row():
    b = _bodies(1, 0)[0]
    before = (b.X.copy(), b.motor.copy(), b.cmd.copy(), b.landed.copy())
    rows = BodyRows(3)
    b.bind_rows(rows, 2)
    assert np.array_equal(rows.X[2], before[0][0]) and np.array_equal(b.X, before[0])
    assert np.array_equal(b.cmd, before[2]) and rows.landed[2] == before[3][0]
    b.cmd[0, :] = 1.5  # a view: the host's row is the body's memory
    assert np.all(rows.cmd[2] == 1.5)


# -- compose ------------------------------------------------------------------------------------

def test_compose_groups_airframes_per_process():
    from ground.ops.compose import compose_services, compose_yaml

    assert compose_yaml(compose_services("paper", airframes_per_process=1)) == \
        compose_yaml(compose_services("paper"))
    s = {x.name: x for x in compose_services("paper", airframes_per_process=4, base_port=30000)}
    assert list(s) == ["zenoh-router", "airframes-0-3", "airframes-4-5", "ground"]
    a = s["airframes-4-5"]
    assert a.command[:3] == ("airframe", "--instances", "4-5") and a.hostname == a.name
    assert a.healthcheck[:3] == ("health", "--port", "35004")
    assert a.instances == (4, 5)
    assert s["ground"].depends_on[1:] == (("airframes-0-3", "service_healthy"),
                                          ("airframes-4-5", "service_healthy"))
    assert s["ground"].ports == tuple(f"{p}:{p}/udp" for p in range(30000, 30006))
    with pytest.raises(ValueError, match="--airframes-per-process"):
        compose_services("paper", airframes_per_process=2, autopilot="ardupilot")


# -- processes ----------------------------------------------------------------------------------

class Host:
    """A ``quadswarm airframe --instances`` process and one client per vehicle (each on the
    ground port its vehicle sends to, ``B + I``)."""

    def __init__(self, instances: str, tmp: Path, *extra: str, scenario: str = "hover",
                 key: bytes | None = None, clients: bool = True) -> None:
        self.instances = parse_instances(instances)
        self.base = free_base_port(max(self.instances) + 1)
        self.clients: dict[int, MavClient] = {}
        if clients:
            for i in self.instances:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("127.0.0.1", self.base + i))
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
                self.clients[i] = MavClient(s, ("127.0.0.1", self.base + 5000 + i), key=key,
                                            target_sysid=i + 1)
        env = dict(os.environ, XDG_STATE_HOME=str(tmp))
        if key is not None:
            env["QUADSWARM_SIGNING_KEY"] = key.hex()
        self.log = tmp / f"host-{self.base}.log"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ground.cli", "airframe", "--instances", instances,
             "--scenario", scenario, "--bind-host", "127.0.0.1", "--base-port", str(self.base),
             "--quiet", *extra], stdout=subprocess.PIPE, stderr=open(self.log, "w"),  # noqa: SIM115
            env=env, cwd=REPO)
        self.ready: dict[int, dict] = {}
        self.host_line: dict = {}
        end = time.monotonic() + READY_TIMEOUT_S
        buf = b""
        fd = self.proc.stdout.fileno()
        while not self.host_line and time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"host exited {self.proc.returncode}: {self.log.read_text()}")
            r, _, _ = select.select([fd], [], [], 0.2)
            if not r:
                continue
            buf += os.read(fd, 1 << 16)  # unbuffered: several lines may come in one read
            *lines, buf = buf.split(b"\n")
            for raw in lines:
                line = raw.decode()
                kv = dict(x.split("=", 1) for x in line.split()[2:] if "=" in x)
                if line.startswith("quadswarm-airframe ready"):
                    self.ready[int(kv["instance"])] = kv
                elif line.startswith("quadswarm-airframe-host ready"):
                    self.host_line = kv
        if not self.host_line:
            self.stop()
            raise RuntimeError(f"host not ready: {self.log.read_text()}")

    def stop(self) -> str:
        """SIGTERM; the rest of stdout (the stopped line)."""
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        for c in self.clients.values():
            c.close()
        return out.decode()


@pytest.fixture
def hosts(tmp_path):
    started: list[Host] = []

    def start(instances: str, *extra: str, **kw) -> Host:
        h = Host(instances, tmp_path, *extra, **kw)
        started.append(h)
        return h

    yield start
    for h in started:
        h.stop()


@pytest.mark.system
def test_each_hosted_vehicle_is_its_own_mavlink_vehicle(hosts):
    """Own ports (those of --instance I), ready line, sysid, parameters."""
    h = hosts("0,2-3")
    assert sorted(h.ready) == [0, 2, 3]
    assert h.host_line["instances"] == "0,2-3" and int(h.host_line["vehicles"]) == 3
    assert int(h.host_line["rss_kb"]) > 0
    for i, kv in h.ready.items():
        assert kv["sysid"] == str(i + 1)
        assert kv["local"] == f"127.0.0.1:{h.base + 5000 + i}"
        assert kv["remote"] == f"127.0.0.1:{h.base + i}"
    for i, c in h.clients.items():
        assert c.wait("HEARTBEAT", 3.0).get_srcSystem() == i + 1
    assert h.clients[2].param_set("QS_MASS", 0.75) == pytest.approx(0.75)
    assert h.clients[0].param_get("QS_MASS") == pytest.approx(MASS)
    assert h.clients[3].param_get("QS_MASS") == pytest.approx(MASS)
    assert h.clients[2].param_get("QS_MASS") == pytest.approx(0.75)


@pytest.mark.system
def test_hosted_lockstep_telemetry_is_bit_for_bit_that_of_a_vehicle_alone(hosts, tmp_path):
    """Three hosted vehicles stepped together (their physics in one call) against instance 1
    alone in its own process, given the same commands: the same step telemetry bytes."""
    rng = np.random.default_rng(11)
    n_steps = 150
    controls = [np.clip(np.array(HOVER) + 0.03 * rng.standard_normal(4), 0, 1).tolist()
                for _ in range(n_steps)]
    h = hosts("0-2")
    alone = start_airframe("--instance", "1", scenario="hover", log_dir=tmp_path)
    try:
        clients = list(h.clients.values())
        for c in [*clients, alone.client]:
            assert c.arm().result == M.MAV_RESULT_ACCEPTED
            c.log.clear()
        odo = {id(c): c.odometry() for c in clients}
        for k in range(n_steps):  # every hosted vehicle's command, then their telemetry
            for j, c in enumerate(clients):
                c.actuators(odo[id(c)].time_usec, controls[k] if j == 1 else HOVER)
            for c in clients:
                t = odo[id(c)].time_usec
                odo[id(c)] = c.wait("ODOMETRY", 3.0, lambda m, t=t: m.time_usec > t)
        it = iter(controls)
        alone.client.lockstep_run(n_steps, lambda m: next(it))
        hosted = [payload(m) for m in step_messages(h.clients[1].log)]
        single = [payload(m) for m in step_messages(alone.client.log)]
        assert len(single) > 2 * n_steps and hosted == single
        assert [payload(m) for m in step_messages(h.clients[0].log)] != single  # it matters
    finally:
        alone.stop()
    out = h.stop()
    stats = dict(x.split("=", 1) for x in out.strip().splitlines()[-1].split()[2:])
    assert float(stats["rows_per_call"]) > 2.0, out  # the three were stepped together


@pytest.mark.system
def test_hosted_vehicles_sign_and_keep_their_own_replay_state(hosts, tmp_path):
    key = bytes(range(32))
    h = hosts("0-1", key=key)
    for i, c in h.clients.items():
        assert h.ready[i]["signing"] == "1"
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
    h.stop()
    files = sorted(p.name for p in (tmp_path / "quadswarm").glob("*.streams.json"))
    assert len(files) == 2 and files[0].endswith("sysid1.streams.json") \
        and files[1].endswith("sysid2.streams.json")


@pytest.mark.system
def test_hosted_vehicles_fly_in_real_time_each_with_its_failsafe(hosts):
    # A 2 s command loss, not the default 0.5 s: a loaded CI machine stalled this test (or
    # the host) for over 0.5 s between arming vehicle 0 and its first command.
    h = hosts("0-1", "--realtime", "--fs-timeout", "2")
    for c in h.clients.values():
        assert c.param_get("QS_FS_TIMEOUT") == pytest.approx(2.0)
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
    t_end = time.monotonic() + 1.0
    last: dict[int, int] = {}
    while time.monotonic() < t_end:
        for i, c in h.clients.items():
            c.actuators(0, HOVER, lockstep=False)
            for m in c.recv(0.01):
                if m.get_type() == "ODOMETRY":
                    last[i] = m.time_usec
    # each clock ran on the wall clock's pace (~1 s, in 4 ms steps)
    assert set(last) == {0, 1} and all(0.5e6 < t < 1.5e6 for t in last.values()), last
    t_end = time.monotonic() + 2.6  # vehicle 1's commands stop: its failsafe, not 0's
    while time.monotonic() < t_end:
        h.clients[0].actuators(0, HOVER, lockstep=False)
        for c in h.clients.values():
            c.recv(0.01)
    assert h.clients[1].param_get("QS_FS_COUNT") == 1
    assert h.clients[0].param_get("QS_FS_COUNT") == 0


def _rss_kb(instances: str, tmp: Path, scenario: str) -> int:
    h = Host(instances, tmp, scenario=scenario, clients=False)
    try:
        return int(h.host_line["rss_kb"])
    finally:
        h.stop()


@pytest.mark.system
@pytest.mark.slow
def test_memory_of_one_host_with_1_6_12_24_vehicles(tmp_path, capsys):
    """Resident memory after start-up (the host's ready line); printed for the record."""
    rss = {n: _rss_kb(f"0-{n - 1}", tmp_path, "sphere-24") for n in (1, 6, 12, 24)}
    with capsys.disabled():
        print("\nairframe host RSS after start-up: " +
              ", ".join(f"{n} vehicles {kb / 1024:.1f} MB" for n, kb in rss.items()))
    assert rss[24] - rss[1] < 23 * 10 * 1024  # < 10 MB per added vehicle (a process: ~170)


@pytest.mark.system
@pytest.mark.slow
def test_run_with_one_host_equals_one_process_per_aircraft(tmp_path):
    """The paper swarm, lockstep, 4 s: six airframe processes against one host of six;
    log.csv byte for byte, and the host stepped the six together."""
    outs = {}
    for per in ("1", "6"):
        out = tmp_path / f"per{per}"
        p = subprocess.run([sys.executable, "-m", "ground.cli", "run", "--scenario", "paper",
                            "--out", str(out), "--duration", "4", "--quiet",
                            "--airframes-per-process", per, "--timeout", "300",
                            "--base-port", str(free_base_port(6))],  # not another run's
                           cwd=REPO, capture_output=True, text=True, timeout=400)
        assert p.returncode == 0, p.stderr
        outs[per] = out
    assert (outs["1"] / "log.csv").read_bytes() == (outs["6"] / "log.csv").read_bytes()
    run = json.loads((outs["6"] / "run.json").read_text())
    assert run["airframes_per_process"] == 6 and run["airframe_processes"] == 1
    assert set(run["exit_codes"]) == {"airframes-0-5", "ground"}
    assert set(run["exit_codes"].values()) == {0}
    one = json.loads((outs["1"] / "run.json").read_text())
    assert one["airframes_per_process"] == 1 and "airframe-5" in one["exit_codes"]
    last = (outs["6"] / "logs" / "airframes-0-5.log").read_text().strip().splitlines()[-1]
    assert last.startswith("quadswarm-airframe-host stopped"), last
    stats = dict(x.split("=", 1) for x in last.split()[2:])
    assert float(stats["rows_per_call"]) > 3.0, last
