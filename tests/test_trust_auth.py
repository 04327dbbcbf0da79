"""Authentication by default (issue 15): generated secrets, Zenoh users and access rules,
and live ``quadswarm run`` swarms attacked over Zenoh (findings 2 and 4) by sessions
without the run's credentials; the launcher's edges (finding 6's launcher part, 7's
1-aircraft exit).

Real Zenoh sessions on 127.0.0.1 free ports; real ``quadswarm run`` processes.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from ground.ops import secrets as S
from ground.ops.launcher import QUADSWARM, free_tcp_port
from ground.service.bus import SwarmBus, ZenohOptions
from protocol.zenoh_schema import encode_state, state_key
from sitl.pytest_plugin import free_base_port

REPO = Path(__file__).resolve().parents[1]
#: simulated seconds of the attacked runs (short: each run is a handful of processes)
ATTACK_DURATION_S = 3.0
#: how long a session gets to join (or fail to) before a test looks
JOIN_S = 1.5


def _session(endpoint: str, conf: dict | None = None, *, mode: str = "peer") -> zenoh.Session:
    c = zenoh.Config.from_json5(json.dumps(conf)) if conf else zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(c)


def _x(position_m) -> list[float]:
    return [*position_m, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def _drain_until(bus: SwarmBus, n: int, timeout_s: float = 3.0) -> list[tuple]:
    got: list[tuple] = []
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and len(got) < n:
        got += bus.drain_fields()
        time.sleep(0.02)
    return got + bus.drain_fields()


# -- generated secrets --------------------------------------------------------------------


def test_run_secrets_are_private_and_removed(tmp_path: Path) -> None:
    rs = S.write_run_secrets(ground_aircraft=(0, 1), parent=tmp_path)
    assert stat.S_IMODE(rs.directory.stat().st_mode) == 0o700
    files = sorted(rs.directory.iterdir())
    assert {f.name for f in files} == {S.SIGNING_KEY_NAME, S.ZENOH_USERS_NAME,
                                       "quadswarm-zenoh-ground.json5",
                                       "quadswarm-zenoh-observer.json5"}
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert len(rs.signing_key_file.read_bytes()) == 32
    other = S.write_run_secrets(parent=tmp_path)
    assert other.signing_key_file.read_bytes() != rs.signing_key_file.read_bytes()
    rs.remove()
    other.remove()
    assert list(tmp_path.iterdir()) == []


def test_deployment_secrets_are_kept_unless_incomplete(tmp_path: Path) -> None:
    d = tmp_path / "secrets"
    assert len(S.write_deployment_secrets(d, 3)) == len(S.DEPLOYMENT_SECRETS)
    key = (d / S.SIGNING_KEY_NAME).read_bytes()
    assert S.write_deployment_secrets(d, 3) == []  # a second generation keeps them
    assert (d / S.SIGNING_KEY_NAME).read_bytes() == key
    router = json.loads((d / "quadswarm-zenoh-router.json5").read_text())
    assert router["transport"]["auth"]["usrpwd"]["dictionary_file"] == \
        f"/run/secrets/{S.ZENOH_USERS_NAME}"
    assert router["access_control"]["default_permission"] == "deny"
    (d / S.ZENOH_USERS_NAME).unlink()
    with pytest.raises(FileExistsError):
        S.write_deployment_secrets(d, 3)


# -- Zenoh authentication and access control ------------------------------------------------


@pytest.mark.system
def test_a_session_without_or_with_wrong_credentials_cannot_join(tmp_path: Path) -> None:
    rs = S.write_run_secrets(ground_aircraft=(1, 2), parent=tmp_path)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = SwarmBus(ZenohOptions(listen=[ep], config_file=str(rs.ground_zenoh_config)),
                   "t", [1, 2])
    observer_conf = json.loads((rs.directory / "quadswarm-zenoh-observer.json5").read_text())
    wrong = {"transport": {"auth": {"usrpwd": {"user": "ground", "password": "guess"}}}}
    sessions = {"none": _session(ep), "wrong": _session(ep, wrong),
                "observer": _session(ep, observer_conf)}
    seen: dict[str, list[str]] = {k: [] for k in sessions}
    subs = [s.declare_subscriber("quadswarm/**",
                                 lambda smp, k=k: seen[k].append(str(smp.key_expr)))
            for k, s in sessions.items()]
    try:
        time.sleep(JOIN_S)
        forged = encode_state(2, 5, 0.05, 1, 0, _x([0.0, 0.0, 2.0]))
        for k in ("none", "wrong", "observer"):
            sessions[k].put(state_key("t", 2), forged)
        bus.publish(encode_state(1, 1, 0.01, 1, 0, _x([0.0, 0.0, 0.0])), 1)
        got = _drain_until(bus, 2)
        time.sleep(0.5)
        # only the bus's own sample: the outsiders' puts never arrive, the observer (valid
        # credentials, read-only) is refused by the access rules
        assert [(f[0], f[1]) for f in got] == [(1, 1)]
        # (a session sees its own puts: Zenoh delivers them locally)
        assert seen["none"] == seen["wrong"] == [state_key("t", 2)]
        assert not list(sessions["none"].info.peers_zid())
        assert not list(sessions["wrong"].info.peers_zid())
        # the control: a valid user joins (and sees the swarm's sample)
        assert sorted(seen["observer"]) == [state_key("t", 1), state_key("t", 2)]
    finally:
        for s in subs:
            s.undeclare()
        for s in sessions.values():
            s.close()
        bus.close()
        rs.remove()


@pytest.mark.system
def test_a_ground_process_cannot_publish_another_process_aircraft(tmp_path: Path) -> None:
    """Two ground processes, each its own user: B's put on A's aircraft is not delivered."""
    a = S.ZenohUser("ground-a", S.new_password(), (1,))
    b = S.ZenohUser("ground-b", S.new_password(), (2,))
    users = S.write_secret(tmp_path / "users", S.users_dictionary([a, b]))
    conf_a = S.write_json(tmp_path / "a.json5", S.session_config(
        a, users_file=str(users), acl_users=[a, b]))
    conf_b = S.write_json(tmp_path / "b.json5", S.session_config(b))
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus_a = SwarmBus(ZenohOptions(listen=[ep], config_file=str(conf_a)), "t", [1])
    bus_b = SwarmBus(ZenohOptions(connect=[ep], config_file=str(conf_b)), "t", [2])
    try:
        bus_a.declare_alive()  # as each ground process does once it is ready to fly
        bus_b.declare_alive()
        t_end = time.monotonic() + 5.0
        while bus_a.members() != {1, 2} and time.monotonic() < t_end:
            time.sleep(0.05)
        assert bus_a.members() == {1, 2}  # B's own liveliness token is allowed
        bus_b.session.put(state_key("t", 1), encode_state(1, 7, 0.07, 1, 0, _x([9.0] * 3)))
        bus_b.session.liveliness().declare_token("quadswarm/t/aircraft/3/alive")
        bus_b.publish(encode_state(2, 7, 0.07, 1, 0, _x([1.0] * 3)), 2)
        got = _drain_until(bus_a, 1)
        time.sleep(0.5)
        got += bus_a.drain_fields()
        assert [(f[0], f[1]) for f in got] == [(2, 7)]
        assert bus_a.members() == {1, 2}  # no token for aircraft 3
    finally:
        bus_b.close()
        bus_a.close()


@pytest.mark.system
def test_the_deployment_router_enforces_the_ground_users_aircraft(tmp_path: Path) -> None:
    d = tmp_path / "secrets"
    port = free_tcp_port()
    S.write_deployment_secrets(d, 2, secrets_path=str(d), listen=f"tcp/127.0.0.1:{port}")
    router = zenoh.open(zenoh.Config.from_file(str(d / "quadswarm-zenoh-router.json5")))
    ep = f"tcp/127.0.0.1:{port}"
    conf = {n: json.loads((d / f"quadswarm-zenoh-{n}.json5").read_text())
            for n in ("ground", "observer")}
    ground = _session(ep, conf["ground"], mode="client")
    observer = _session(ep, conf["observer"], mode="client")
    seen: list[str] = []
    sub = observer.declare_subscriber("quadswarm/**", lambda s: seen.append(str(s.key_expr)))
    try:
        time.sleep(JOIN_S)
        for aid in (1, 2, 3):  # the deployment has aircraft 1 and 2
            ground.put(state_key("x", aid), encode_state(aid, 0, 0.0, 1, 0, _x([0.0] * 3)))
        ground.put("quadswarm/x/status", b"{}")
        time.sleep(1.0)
        assert sorted(seen) == [state_key("x", 1), state_key("x", 2), "quadswarm/x/status"]
    finally:
        sub.undeclare()
        for s in (ground, observer, router):
            s.close()


# -- live runs attacked over Zenoh ------------------------------------------------------------


def _run(out: Path, *extra: str, scenario: str = "paper",
         duration: float = ATTACK_DURATION_S, env: dict | None = None,
         timeout_s: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([*QUADSWARM, "run", "--scenario", scenario, "--duration",
                           f"{duration:g}", "--out", str(out), "--quiet",
                           "--base-port", str(free_base_port(6)), *extra],
                          cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
                          env=env)


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "out"
    r = _run(out)
    assert r.returncode == 0, r.stderr
    return out


class Attacker(threading.Thread):
    """Outside sessions (no credentials, guessed ones) on the run's endpoint, publishing
    until stopped: forged states of aircraft 2 two metres from aircraft 1 (finding 2) or a
    flood of future-step samples (finding 4)."""

    def __init__(self, endpoint: str, kind: str) -> None:
        super().__init__(daemon=True)
        self.endpoint, self.kind = endpoint, kind
        self.stop = threading.Event()
        self.puts = 0
        self.received = 0
        self.peers_seen = 0

    def run(self) -> None:
        from ground.scenario.loader import load_scenario

        p1 = np.asarray(load_scenario("paper").initial[0].position_m, dtype=float)
        wrong = {"transport": {"auth": {"usrpwd": {"user": "ground", "password": "x"}}}}
        sessions = [_session(self.endpoint), _session(self.endpoint, wrong)]
        subs = [s.declare_subscriber("quadswarm/**", self._count) for s in sessions]
        key = state_key("default", 2)
        step = 0
        try:
            while not self.stop.is_set():
                for s in sessions:
                    self.peers_seen = max(self.peers_seen, len(list(s.info.peers_zid())))
                    if self.kind == "forge":  # aircraft 2 at 2 m from aircraft 1, every step
                        for k in range(step, step + 50):
                            s.put(key, encode_state(2, k, k / 100, 3, 0,
                                                    _x(p1 + [2.0, 0.0, 0.0]),
                                                    (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
                    else:  # future steps, every derivative order
                        for k in range(step + 10, step + 2010):
                            s.put(key, encode_state(2, k, k / 100, 1 + k % 3, 0, _x(p1),
                                                    (0.0,) * 3, (0.0,) * 3))
                    self.puts += 50 if self.kind == "forge" else 2000
                step += 50
                time.sleep(0.01)
        finally:
            for sub in subs:
                sub.undeclare()
            for s in sessions:
                s.close()

    def _count(self, sample) -> None:
        if str(sample.key_expr) != state_key("default", 2):  # not its own (local) puts
            self.received += 1


def _attacked_run(tmp_path: Path, kind: str) -> tuple[Path, Attacker]:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    att = Attacker(ep, kind)
    att.start()
    out = tmp_path / "out"
    try:
        r = _run(out, "--zenoh-listen", ep)
    finally:
        att.stop.set()
        att.join(30)
    assert r.returncode == 0, r.stderr
    return out, att


def _assert_same_as_clean(out: Path, clean: Path) -> dict:
    assert (out / "log.csv").read_bytes() == (clean / "log.csv").read_bytes()
    s, c = (json.loads((d / "summary.json").read_text()) for d in (out, clean))
    assert s["completed"] is True
    # every sample the ground received was one of its own agents': none of the attacker's
    assert s["zenoh_samples_received"] == c["zenoh_samples_received"] == s["zenoh_samples_sent"]
    assert s["zenoh_samples_bad"] == 0
    rep = json.loads((out / "run.json").read_text())
    assert rep["signing"] is True and rep["zenoh_auth"] == "generated"
    return s


@pytest.mark.system
def test_forged_states_from_an_outside_session_change_nothing(tmp_path, clean_run) -> None:
    out, att = _attacked_run(tmp_path, "forge")
    assert att.puts > 0 and att.received == 0 and att.peers_seen == 0
    _assert_same_as_clean(out, clean_run)


@pytest.mark.system
def test_a_flood_of_future_steps_from_an_outside_session_changes_nothing(
        tmp_path, clean_run) -> None:
    out, att = _attacked_run(tmp_path, "flood")
    assert att.puts > 10_000 and att.received == 0 and att.peers_seen == 0
    _assert_same_as_clean(out, clean_run)


# -- the launcher's edges ---------------------------------------------------------------------


@pytest.mark.system
def test_one_aircraft_run_exits_0(tmp_path: Path) -> None:
    r = _run(tmp_path / "out", scenario="hover", duration=1.0)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "completed" in r.stdout


def test_unwritable_out_is_refused_before_anything_starts(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = _run(blocker / "out", timeout_s=60)
    assert r.returncode == 2
    assert "not a writable directory" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.system
def test_sigterm_to_the_launcher_leaves_no_finished_summary_and_no_secrets(
        tmp_path: Path) -> None:
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    out = tmp_path / "out"
    env = {**os.environ, "TMPDIR": str(tmpdir)}
    p = subprocess.Popen([*QUADSWARM, "run", "--scenario", "paper", "--duration", "600",
                          "--out", str(out), "--quiet", "--base-port", str(free_base_port(6))],
                         cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        t_end = time.monotonic() + 60
        while not any(tmpdir.iterdir()) and time.monotonic() < t_end:
            time.sleep(0.1)
        secret_dirs = list(tmpdir.iterdir())
        assert len(secret_dirs) == 1  # the run's private directory, outside --out
        assert not any((out / n).exists() for n in (S.SIGNING_KEY_NAME, S.ZENOH_USERS_NAME))
        time.sleep(3.0)  # the children are up
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 1, err
    assert not (out / "summary.json").exists()
    assert json.loads((out / "run.json").read_text())["reason"] == "terminated (SIGTERM)"
    assert not secret_dirs[0].exists()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-v"]))
