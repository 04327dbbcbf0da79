"""The compose topology (docker/compose.yaml) reproduced with Linux network namespaces.

Every service of :func:`ground.ops.compose.compose_services` runs its own ``quadswarm`` command
(``Service.local_command``, with the compose environment) in its own namespace with its own
address on a private bridge (:mod:`tests.netns`); host names resolve through each
namespace's ``/etc/hosts``. The ground service is split over two namespaces and processes
(``ground-a``: instances 0-2, ``ground-b``: 3-5), so every agent runs on another "host" than
its airframe, and half the agents on another host than the rest; they meet only through the
Zenoh router (``quadswarm router`` on the router's compose config). A Zenoh observer
(another namespace, a client of the router) records the states the agents publish.

Skipped, with the reason, where namespaces cannot be made (not root, no iproute2...).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import netns  # noqa: E402  (tests/ is not a package)

from ground.ops.compose import ROUTER_CONFIG_FILE, compose_services  # noqa: E402
from ground.ops.secrets import write_deployment_secrets  # noqa: E402
from ground.output.log import Log  # noqa: E402
from ground.scenario.loader import load_scenario  # noqa: E402
from ground.sim.fixed_step import run_fixed_step  # noqa: E402

pytestmark = pytest.mark.system

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "scenarios" / "paper.toml"
QUADSWARM = [sys.executable, "-m", "ground.cli"]  # the image's entrypoint, `quadswarm`
OBSERVER = [sys.executable, str(Path(netns.__file__).resolve()), "observe"]
SPLIT = {"ground-a": (0, 1, 2), "ground-b": (3, 4, 5)}
N = 6
SERVICES = ["zenoh-router", *(f"airframe-{i}" for i in range(N)), *SPLIT, "observer"]
CTRL_HZ = 250


@pytest.fixture
def netns_ok():
    netns.require_netns()


def _ground_of(instance: int) -> str:
    return next(g for g, ids in SPLIT.items() if instance in ids)


def _replace_value(argv: list[str], flag: str, value: str) -> list[str]:
    """``argv`` with the value after ``flag`` replaced (the flag must be there)."""
    assert flag in argv, (flag, argv)
    i = argv.index(flag)
    return [*argv[:i + 1], value, *argv[i + 2:]]


class Swarm:
    """The compose services started in a :class:`netns.Topology`."""

    def __init__(self, net: netns.Topology, tmp: Path, *, realtime: bool) -> None:
        self.net = net
        self.tmp = tmp
        self.realtime = realtime
        # the deployment's secrets (compose: docker/secrets/, mounted at /run/secrets), at
        # a host path every namespace sees
        self.secrets = tmp / "secrets"
        write_deployment_secrets(self.secrets, N, secrets_path=str(self.secrets))
        self.services = self.compose(tmp / "out")
        assert sorted(self.services) == sorted(
            ["zenoh-router", *(f"airframe-{i}" for i in range(N)), "ground"])
        self.procs: dict[str, netns.Proc] = {}
        self.obs_file = tmp / "observed.bin"

    def compose(self, out: Path) -> dict:
        """The compose services with the scenarios, the router config and the output
        directory at host paths instead of the containers' mounts."""
        svc = compose_services(SCENARIO, scenario_path=str(SCENARIO.parent),
                               router_config=str(ROUTER_CONFIG_FILE), out_path=str(out),
                               realtime=self.realtime, secrets_path=str(self.secrets))
        return {s.name: s for s in svc}

    def env(self, name: str) -> dict[str, str]:
        return dict(self.services[name].environment)

    def start_router_and_observer(self) -> None:
        r = self.services["zenoh-router"]
        self.procs["zenoh-router"] = self.net.spawn(
            "zenoh-router", [*QUADSWARM, *r.local_command], env=self.env("zenoh-router"))
        g = self.services["ground"]
        connect = g.environment["QUADSWARM_ZENOH_CONNECT"]
        obs = self.net.spawn("observer", [*OBSERVER, "--connect", connect, "--swarm",
                                          g.environment["QUADSWARM_SWARM"],
                                          "--out", str(self.obs_file), "--config",
                                          str(self.secrets / "quadswarm-zenoh-observer.json5")])
        self.procs["observer"] = obs
        try:
            obs.wait_for("quadswarm-observer ready", 90)
        except netns.NetnsError as exc:
            raise AssertionError(f"{exc}\n{self.procs['zenoh-router'].text()}") from None

    def start_airframes(self, extra: tuple[str, ...] = ()) -> None:
        for i in range(N):
            name = f"airframe-{i}"
            cmd = list(self.services[name].local_command)
            # the instance's agent runs in ground-a or ground-b (compose: one `ground`)
            cmd = _replace_value(cmd, "--ground-host", _ground_of(i))
            self.procs[name] = self.net.spawn(name, [*QUADSWARM, *cmd, *extra],
                                              env=self.env(name))
        for i in range(N):
            name = f"airframe-{i}"
            line = self.procs[name].wait_for("quadswarm-airframe ready", 120)
            assert f"lockstep={int(not self.realtime)}" in line, line
            # telemetry goes to its agent's host, found by name in this namespace's hosts
            g = _ground_of(i)
            self.procs[name].wait_for(
                f"offboard link: {g} resolved to {self.net.ip[g]}:{14540 + i}", 30, "stderr")
            # compose starts the ground once every airframe passes its healthcheck
            hc = self.services[name].healthcheck
            assert hc
            self.net.run(name, [*QUADSWARM, *hc], env=self.env(name))

    def start_grounds(self, duration: float, extra: tuple[str, ...] = ()) -> None:
        for g, ids in SPLIT.items():
            # compose's one ground service, twice: each its own agents and output directory
            svc = self.compose(self.tmp / f"out-{g}")["ground"]
            cmd = [*svc.local_command, "--aircraft", *map(str, ids),
                   "--duration", f"{duration:g}", *extra]
            self.procs[g] = self.net.spawn(g, [*QUADSWARM, *cmd], env=dict(svc.environment))

    def summary(self, g: str) -> dict:
        path = self.tmp / f"out-{g}" / "summary.json"
        assert path.exists(), self.procs[g].text()
        return json.loads(path.read_text())

    def status_times(self) -> list[float]:
        """Simulation times in the swarm status the ground processes published."""
        p = Path(str(self.obs_file) + ".status.jsonl")
        out = []
        if p.exists():
            for line in p.read_text().splitlines():
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if "status" in obj:
                    out.append(float(obj["status"]["time_s"]))
        return out

    def check_running(self, *names: str) -> None:
        for n in names or self.procs:
            p = self.procs[n]
            assert p.poll() is None, f"{n} exited early ({p.returncode})\n{p.text()}"


def _check_topology(net: netns.Topology) -> None:
    """Distinct namespaces and addresses; names resolve to the right address everywhere."""
    assert len(set(net.ns.values())) == len(SERVICES)
    assert len(set(net.ip.values())) == len(SERVICES)
    code = ("import socket, sys; print(' '.join(socket.gethostbyname(h) for h in sys.argv[1:]))")
    got = net.run("airframe-4", [sys.executable, "-c", code, *SERVICES]).split()
    assert got == [net.ip[s] for s in SERVICES]
    addr = net.run("ground-b", ["ip", "-4", "-o", "addr", "show", "dev", "eth0"])
    assert f"{net.ip['ground-b']}/24" in addr
    # separate network stacks ("hosts"), none of them the test's own
    inodes = {net.run(s, ["readlink", "/proc/self/ns/net"]).strip() for s in SERVICES}
    assert len(inodes) == len(SERVICES) and os.readlink("/proc/self/ns/net") not in inodes
    # the only way out of a service namespace is the private subnet: no default route
    routes = net.run("airframe-0", ["ip", "-4", "route", "show"]).strip().splitlines()
    assert len(routes) == 1 and routes[0].startswith(f"{netns.SUBNET}.{net.octet}.0/24"), routes
    # nothing of the topology in the host's namespace
    host_links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True,
                                text=True).stdout
    assert net.prefix not in host_links


def test_lockstep_paper_across_namespaces_matches_the_single_host_run(netns_ok, tmp_path):
    """20 simulated seconds of the paper scenario in lockstep, every service in its own
    namespace, the agents in two ground processes on two more hosts: the positions equal
    the in-process fixed-step run's (max difference <= 1 cm)."""
    duration = 20.0
    wall0 = time.monotonic()
    with netns.Topology(SERVICES, tmp_path / "logs") as net:
        _check_topology(net)
        sw = Swarm(net, tmp_path, realtime=False)
        sw.start_router_and_observer()
        sw.start_airframes()
        sw.start_grounds(duration)
        deadline = time.monotonic() + 420
        while any(sw.procs[g].poll() is None for g in SPLIT):
            assert time.monotonic() < deadline, "\n".join(sw.procs[g].text() for g in SPLIT)
            sw.check_running("zenoh-router", "observer", *(f"airframe-{i}" for i in range(N)))
            time.sleep(0.2)
        for g in SPLIT:
            assert sw.procs[g].returncode == 0, sw.procs[g].text()
        # the airframes wait in lockstep for a next command; they stop cleanly on SIGTERM
        for i in range(N):
            p = sw.procs[f"airframe-{i}"]
            assert p.poll() is None, p.text()
            assert net.stop(p) == 0, p.text()
            assert "Traceback" not in p.err(), p.text()
        for name in ("observer", "zenoh-router"):
            assert net.stop(sw.procs[name]) == 0, sw.procs[name].text()
        prefix = net.prefix
    assert netns.leftovers(prefix) == []
    wall = time.monotonic() - wall0

    for g, ids in SPLIT.items():
        s = sw.summary(g)
        assert s["mode"] == "distributed-lockstep" and s["completed"] is True, s
        assert sorted(s["link_statistics"]) == [str(i + 1) for i in ids]
        for st in s["link_statistics"].values():
            assert st["odometry_received"] >= duration * CTRL_HZ
            assert st["commands_sent"] >= duration * CTRL_HZ
            assert st["mavlink_bad_dropped"] == 0
            assert st["airframe_counters"]["QS_FS_COUNT"] == 0
        # this process's agents heard every member of the swarm, the other host's too
        assert s["zenoh_samples_received"] >= N * duration * CTRL_HZ
        assert s["departures"] == []

    obs = netns.read_observed(sw.obs_file)
    r = run_fixed_step(load_scenario("paper"), duration_s=duration, progress=False)
    ref = Log(r.columns, r.rows, N)
    assert ref.t[-1] == pytest.approx(duration)
    steps = np.rint(ref.t * CTRL_HZ).astype(np.int64)
    diff = np.zeros((len(steps), N))
    for k in range(1, N + 1):
        _recv, step, _t, _order, pos = obs.states[k]
        at = {}
        for s_, p_ in zip(step.tolist(), pos, strict=True):
            at.setdefault(s_, p_)
        missing = [s_ for s_ in steps.tolist() if s_ not in at]
        assert not missing, f"aircraft {k}: no state for steps {missing[:10]}..."
        got = np.array([at[s_] for s_ in steps.tolist()])
        diff[:, k - 1] = np.linalg.norm(got - ref.positions()[:, k - 1], axis=1)
    max_diff = float(diff.max())
    print(f"\nnetns lockstep: max position difference over {duration:g} s = {max_diff:.3e} m; "
          f"wall {wall:.1f} s")
    assert max_diff <= 0.01


def _min_separation(obs: netns.Observed, ids: list[int], t0: float, t1: float,
                    dt: float = 0.02) -> tuple[float, tuple[int, int], float]:
    """Closest approach among ``ids`` on the observer's wall clock over [t0, t1] (positions
    interpolated between the samples received)."""
    grid = np.arange(t0, t1, dt)
    P = []
    for k in ids:
        recv, _step, _t, _order, pos = obs.states[k]
        o = np.argsort(recv, kind="stable")
        P.append(np.stack([np.interp(grid, recv[o], pos[o, c]) for c in range(3)], axis=1))
    best = (math.inf, (0, 0), 0.0)
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            d = np.linalg.norm(P[a] - P[b], axis=1)
            j = int(d.argmin())
            if d[j] < best[0]:
                best = (float(d[j]), (ids[a], ids[b]), float(grid[j] - t0))
    return best


def _failsafe_times(stderr: str) -> list[float]:
    """Simulation times of the failsafes an airframe logged."""
    return [float(m) for m in re.findall(r"failsafe: no command .* at t=([0-9.]+) s", stderr)]


class _UnrelatedFailsafe(Exception):
    """An airframe failed safe, or an aircraft went out of step or silent, for a reason
    other than the cut link: a process of the swarm held up (the real-time swarm keeps both
    cores of a 2-core machine busy; a held-up airframe's clock lags the others' after)."""


@pytest.fixture
def memory_dir(tmp_path):
    """A directory in memory (tmpfs /dev/shm) for a real-time flight's logs and outputs,
    moved into ``tmp_path`` afterwards (to be read when it failed). On the CI VM's disk a
    write or a page fault waited 0.2-0.9 s now and then after the suite's earlier tests
    had written to it, which held single processes of the swarm up (the test failed in
    sequence 2 of 2, passed with its files in memory); what is tested is the swarm,
    not that disk. Falls back to ``tmp_path`` where there is no tmpfs."""
    shm = Path("/dev/shm")
    if not (shm.is_dir() and os.access(shm, os.W_OK)):
        yield tmp_path
        return
    d = Path(tempfile.mkdtemp(prefix="quadswarm-rt-", dir=shm))
    try:
        yield d
    finally:
        for child in d.iterdir():
            shutil.move(str(child), str(tmp_path / child.name))
        shutil.rmtree(d, ignore_errors=True)


def test_realtime_link_loss_fails_safe_and_the_rest_keep_separation(netns_ok, memory_dir):
    """Real time across the namespaces; once the swarm flies, airframe-5 (aircraft 6, agent
    in ground-b) loses its link (the bridge port goes down): it fails safe (hover thrust),
    both ground processes report aircraft 6's departure (neighbour timeout), the other five
    keep flying apart. The link comes back ~2.5 s later: the failsafe clears, aircraft 6
    rejoins, both ground processes finish, and the failsafe is in aircraft 6's counters.

    The swarm keeps a 2-core machine ~90 % busy; a failsafe or a departure unrelated to the
    cut (another airframe's, or aircraft 6's outside the outage: one process held up, seen
    in CI) makes the run say nothing about the cut. Such a run is flown once more, and the
    test fails if that one has one too; every other check fails at once."""
    for attempt in (1, 2):
        try:
            _fly_the_link_loss(memory_dir / f"attempt-{attempt}")
            return
        except _UnrelatedFailsafe as exc:
            if attempt == 2:
                pytest.fail(f"a failsafe unrelated to the cut in both runs: {exc}")
            print(f"\nnetns link loss, run {attempt}: a failsafe unrelated to the cut ({exc}); "
                  f"flying it once more")


def _fly_the_link_loss(tmp_path) -> None:
    tmp_path.mkdir(parents=True)
    duration = 12.0
    outage = 2.5  # s; an open-loop 'hover' at a tilted attitude falls: keep it short
    lost = 5
    dropped_msg = f"aircraft {lost + 1} silent for"
    wall0 = time.monotonic()
    with netns.Topology(SERVICES, tmp_path / "logs") as net:
        sw = Swarm(net, tmp_path, realtime=True)
        sw.start_router_and_observer()
        sw.start_airframes()  # real time from the compose environment, failsafe defaults
        sw.start_grounds(duration)
        deadline = time.monotonic() + 120
        while not (sw.status_times() and max(sw.status_times()) > 4.0):
            assert time.monotonic() < deadline, "the swarm never took off\n" + "\n".join(
                sw.procs[g].text() for g in SPLIT)
            sw.check_running()
            time.sleep(0.1)
        early = {i: _failsafe_times(sw.procs[f"airframe-{i}"].err()) for i in range(N)}
        if any(early.values()):
            raise _UnrelatedFailsafe(f"before the cut: {early}")
        t_cut = time.monotonic()
        net.link_down(f"airframe-{lost}")
        assert net.link_state(f"airframe-{lost}") == ("DOWN", "DOWN")  # no carrier inside
        af = sw.procs[f"airframe-{lost}"]
        fs_line = af.wait_for("failsafe: no command", 10, stream="stderr")
        t_failsafe = time.monotonic() - t_cut
        drop_lines = {g: sw.procs[g].wait_for(dropped_msg, 10, stream="stderr") for g in SPLIT}
        sw.check_running()
        time.sleep(max(0.0, t_cut + outage - time.monotonic()))
        t_restore = time.monotonic()
        net.link_up(f"airframe-{lost}")
        af.wait_for("failsafe cleared", 10, stream="stderr")
        for g in SPLIT:
            p = sw.procs[g]
            p.wait(90)
            assert p.returncode == 0, p.text()
        sw.check_running(*(f"airframe-{i}" for i in range(N)))
        for i in range(N):
            p = sw.procs[f"airframe-{i}"]
            assert net.stop(p) == 0, p.text()
            # none hit the ground while flown (the ground disarms them in the air at the end,
            # then they fall: the run is over)
            crash = [float(t) for t in re.findall(r"crash: ground contact at t=([0-9.]+)",
                                                  p.err())]
            assert all(t > duration for t in crash), p.text()
        for name in ("observer", "zenoh-router"):
            assert net.stop(sw.procs[name]) == 0, sw.procs[name].text()
        prefix = net.prefix
    assert netns.leftovers(prefix) == []
    wall = time.monotonic() - wall0

    fs_lines = [ln.split(" airframe ", 1)[1] for ln in af.err().splitlines() if "failsafe" in ln]
    assert "hover thrust" in fs_line, fs_lines
    if len(_failsafe_times(af.err())) != 1:
        raise _UnrelatedFailsafe(f"airframe-{lost} after the outage: {fs_lines}")
    for i in range(N):  # no other airframe failed safe while its agent flew it
        if i != lost:
            other = [t for t in _failsafe_times(sw.procs[f"airframe-{i}"].err())
                     if t < duration - 1e-6]
            if other:
                raise _UnrelatedFailsafe(f"airframe-{i} at t = {other} s; grounds' warnings: "
                                         + "; ".join(ln for g in SPLIT
                                                     for ln in sw.procs[g].err().splitlines()
                                                     if "WARNING" in ln)[:3000])
    sa, sb = sw.summary("ground-a"), sw.summary("ground-b")
    for s in (sa, sb):
        assert s["mode"] == "distributed-realtime" and s["completed"] is True, s
        # both hosts dropped aircraft 6 on its silence, within a second (one monotonic
        # clock for every namespace); nobody else while flying (after its run ground-b may
        # see ground-a's agents leave: liveliness)
        # another aircraft out of step or silent: a process of the swarm held up (its
        # real-time clock then lags the others'), not the cut
        other = [d for d in s["departures"] if d["via"] != "liveliness"
                 and not (d["aircraft"] == lost + 1 and d["via"] == "timeout")]
        if other:
            raise _UnrelatedFailsafe(f"departures unrelated to the cut: {other}")
        d = s["departures"][0]
        assert (d["aircraft"], d["via"]) == (lost + 1, "timeout"), s["departures"]
        assert 0.3 < d["wall_s"] - t_cut < 1.5, (d, t_cut)
        for d in s["departures"][1:]:
            assert d["via"] == "liveliness" and d["wall_s"] > t_restore, s["departures"]
    counters = {k: v["airframe_counters"] for g in (sa, sb)
                for k, v in g["link_statistics"].items()}
    assert sorted(counters) == [str(k) for k in range(1, N + 1)]
    for k, c in counters.items():  # read back over MAVLink = what each airframe logged
        assert c.get("QS_FS_COUNT") == len(_failsafe_times(
            sw.procs[f"airframe-{int(k) - 1}"].err())), (k, counters)
    assert counters[str(lost + 1)]["QS_FS_COUNT"] == 1

    obs = netns.read_observed(sw.obs_file)
    rest = [k for k in range(1, N + 1) if k != lost + 1]
    t_start = max(float(obs.states[k][0][0]) for k in rest)
    t_end = min(float(obs.states[k][0][-1]) for k in rest)
    sep, pair, when = _min_separation(obs, rest, t_start, t_end)
    sep_all, pair_all, _ = _min_separation(obs, list(range(1, N + 1)), t_start, t_end)
    seen = min(sa["min_separation_seen_m"], sb["min_separation_seen_m"])
    recv6 = obs.states[lost + 1][0]
    gap6 = float(np.diff(recv6).max())  # aircraft 6's silence on Zenoh
    print(f"\nnetns link loss: failsafe {t_failsafe:.2f} s after the cut; airframe-{lost}: "
          f"{fs_lines}; dropped: {[v.split(' WARNING ', 1)[1] for v in drop_lines.values()]}; "
          f"departures a={sa['departures']} b={sb['departures']}; QS_FS_COUNT "
          f"{ {k: c['QS_FS_COUNT'] for k, c in counters.items()} }; aircraft {lost + 1} silent "
          f"on Zenoh {gap6:.2f} s; min separation of the rest {sep:.2f} m {pair} at "
          f"{when:.1f} s (all six {sep_all:.2f} m {pair_all}); agents' closest neighbour "
          f"{seen:.2f} m; wall {wall:.1f} s")
    assert sep > 10.0 and seen > 10.0  # no collision (the paper's closest approach: 18 m)
    assert outage - 0.6 < gap6 < outage + 1.5
    for k in rest:  # the rest kept flying through the outage to the end
        recv, _step, t, _order, _pos = obs.states[k]
        assert float(np.diff(recv[(recv > t_cut - 1) & (recv < t_restore + 1)]).max()) < 0.3
        assert t[-1] >= duration - 0.1
    assert recv6[-1] > t_restore + 1.0  # aircraft 6 rejoined


def test_cleanup_on_failure_leaves_nothing(netns_ok, tmp_path):
    """A failing body, a process that ignores SIGTERM, a daemonised grandchild and a
    KeyboardInterrupt: the topology still removes every process, namespace and /etc/netns
    directory it made."""
    for exc_type in (RuntimeError, KeyboardInterrupt):
        with pytest.raises(exc_type), netns.Topology(["a", "b"], tmp_path / "logs",
                                                     grace_s=0.5) as net:
            prefix = net.prefix
            stubborn = net.spawn("a", ["sh", "-c", "trap '' TERM; while :; do sleep 0.1; done"])
            daemon = net.spawn("b", ["sh", "-c", "setsid sleep 300 & echo started; wait"])
            daemon.wait_for("started", 10)
            assert netns.tagged_pids(prefix)
            assert any(d.name.startswith(prefix) for d in netns.NETNS_ETC.iterdir())
            assert stubborn.poll() is None
            raise exc_type("boom")
        assert netns.leftovers(prefix) == [], prefix
        assert net.cleanup_errors == []


def test_a_killed_run_is_cleaned_up_by_the_next(netns_ok, tmp_path):
    """SIGKILL leaves no chance to clean up: the children die with their parent
    (PR_SET_PDEATHSIG) and the next topology removes the dead owner's namespaces."""
    code = ("import sys, time; sys.path.insert(0, sys.argv[1]); import netns; "
            "t = netns.Topology(['a', 'b'], sys.argv[2]).__enter__(); "
            "t.spawn('a', ['sleep', '300']); print(t.prefix, flush=True); time.sleep(300)")
    owner = subprocess.Popen([sys.executable, "-c", code, str(Path(netns.__file__).parent),
                              str(tmp_path / "logs")], stdout=subprocess.PIPE, text=True)
    try:
        prefix = owner.stdout.readline().strip()
        assert prefix.startswith(netns.BASE), prefix
        assert f"{prefix}-a" in netns.namespaces()
    finally:
        owner.kill()
        owner.wait()
    deadline = time.monotonic() + 10
    while netns.tagged_pids(prefix) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert netns.tagged_pids(prefix) == []  # the sleep died with its parent
    assert f"{prefix}-a" in netns.namespaces()  # but the namespaces are still there
    removed = netns.reap_stale()
    assert {f"{prefix}-switch", f"{prefix}-a", f"{prefix}-b"} <= set(removed)
    assert netns.leftovers(prefix) == []


def test_nothing_left_behind(netns_ok):
    """After the tests above: no namespace, /etc/netns directory, owner file or process of
    any quadswarm test topology (those of a concurrent run are its own business)."""
    others = netns.others_live_prefixes()
    assert netns.leftovers(netns.BASE, ignore=others) == []
    if not others:  # and not even the empty directories
        assert not netns.NETNS_ETC.exists() or any(netns.NETNS_ETC.iterdir())
        assert not netns.STATE_DIR.exists()
