"""The shipped compose file, for real: Docker installed and started when missing, the image
built (offline from Debian's packages and host-built wheels when no registry answers), the
paper swarm flown as eight containers with the deployment's generated secrets (MAVLink
signing, Zenoh users and access rules) mounted as compose secrets, and the ground's
``summary.json`` compared with ``quadswarm run`` of the same scenario.

Needs root (apt-get, dockerd, debootstrap) or a usable Docker already there. Outside CI the
module is skipped with the reason when Docker cannot be had; with ``CI`` set that fails.
Removes every container, network, volume and the ``quadswarm:latest`` tag it made; keeps
the base image ``quadswarm-base:bookworm`` and the build cache ``quadswarm-cache:builder``
(the dependencies' layers) and ``quadswarm-cache:final`` (the image) in the engine for the
next run (docker/make-offline-image.sh replaces them on every build).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

from ground.bench.compose import (
    SECRETS_DIR,
    DockerUnavailable,
    build_image,
    engine,
    ensure_secrets,
    ensure_tools,
    fly,
    image_exists,
    pullable,
    router_image,
)
from ground.ops.compose import DEFAULT_IMAGE
from ground.ops.launcher import Launcher
from ground.ops.secrets import DEPLOYMENT_SECRETS
from sitl.pytest_plugin import free_base_port

#: run by .ci/run on every clean clone: ~10 minutes cold on this 2-core machine (debootstrap
#: base image and offline build ~5.5 min, the two flights ~4 min), ~5 with the engine's cache
pytestmark = [pytest.mark.system, pytest.mark.slow]

#: simulated seconds of the lockstep comparison: the paper's closest approach is at 50.6 s
LOCKSTEP_S = 60.0
#: simulated (= wall) seconds of the real-time flight
REALTIME_S = 15.0
#: compose up's time-out: container start, health checks (10 s apart), the flight
UP_TIMEOUT_S = 900.0
#: centre distance at which two of the paper's aircraft touch (2 rotor spans, L = 0.25 m)
COLLISION_M = 1.0
#: host ports the shipped file publishes (ground 14540..14545/udp, router 7447/tcp)
PUBLISHED = [("udp", 14540 + i) for i in range(6)] + [("tcp", 7447)]


def _unavailable(reason: str):
    if os.environ.get("CI"):
        pytest.fail(f"Docker is needed here, CI is set: {reason}")
    pytest.skip(f"no Docker: {reason}")


def _busy_ports() -> list[str]:
    busy = []
    for proto, port in PUBLISHED:
        kind = socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM
        with socket.socket(socket.AF_INET, kind) as s:
            try:
                s.bind(("0.0.0.0", port))
            except OSError:
                busy.append(f"{port}/{proto}")
    return busy


def _wait_for_ports(timeout: float = 600.0) -> None:
    """The shipped file publishes fixed host ports: wait until nothing else holds them."""
    deadline = time.monotonic() + timeout
    while busy := _busy_ports():
        if time.monotonic() > deadline:
            pytest.fail(f"host ports the compose file publishes are in use: {', '.join(busy)}")
        time.sleep(2)


@pytest.fixture(scope="module")
def docker_swarm():
    t0 = time.monotonic()
    try:
        installed = ensure_tools()
    except DockerUnavailable as exc:
        _unavailable(str(exc))
    ctx = engine()
    try:
        started = ctx.__enter__()
    except DockerUnavailable as exc:
        _unavailable(str(exc))
    had_image = image_exists(DEFAULT_IMAGE)
    made: list[Path] = []
    try:
        build = build_image()
        override = not pullable(router_image())
        made = ensure_secrets()
        info = {"installed": installed, "dockerd_started": started is not None,
                "build": build, "router_override": override,
                "setup_s": time.monotonic() - t0}
        print(f"\n[compose] setup: {json.dumps({k: v for k, v in info.items() if k != 'build'})}"
              f" build: {json.dumps({k: v for k, v in build.items() if k != 'log'})}")
        yield info
    finally:
        for f in made:
            f.unlink(missing_ok=True)
        if made and SECRETS_DIR.is_dir() and not any(SECRETS_DIR.iterdir()):
            SECRETS_DIR.rmdir()
        if not had_image:
            subprocess.run(["docker", "image", "rm", DEFAULT_IMAGE], capture_output=True,
                           timeout=120)
        ctx.__exit__(None, None, None)


def _fly(docker_swarm, name: str, env: dict[str, str]) -> dict:
    _wait_for_ports()
    t0 = time.monotonic()
    try:
        r = fly(f"qstest{os.getpid()}{name}", env=env,
                router_override=docker_swarm["router_override"], timeout=UP_TIMEOUT_S)
    except RuntimeError as exc:  # carries compose's output and every container's log tail
        pytest.fail(f"compose swarm ({name}) failed:\n{exc}")
    print(f"[compose] {name}: up {r['up_wall_s']:.1f} s, ground started after "
          f"{r['startup_s']:.1f} s, flight {r['ground_wall_s']:.1f} s, "
          f"total {time.monotonic() - t0:.1f} s")
    return r


def _check_deployment(r: dict) -> None:
    cs = r["containers"]
    assert sorted(cs) == sorted(["zenoh-router", "ground", *(f"airframe-{i}" for i in range(6))])
    assert cs["ground"]["exit_code"] == 0
    # the generated secrets, mounted as compose secrets where each service needs them
    for name, c in cs.items():
        want = {"zenoh-router": ["quadswarm-zenoh-router.json5", "quadswarm-zenoh-users"],
                "ground": ["quadswarm-signing-key", "quadswarm-zenoh-ground.json5"]}.get(
            name, ["quadswarm-signing-key"])
        assert set(want) <= set(DEPLOYMENT_SECRETS)
        assert [m for m in c["mounts"] if m.startswith("/run/secrets/")] == sorted(
            f"/run/secrets/{w}" for w in want), (name, c["mounts"])
        assert c["restarts"] == 0, name
    s = r["summary"]
    assert s["completed"] is True, s
    if "collision" in s:  # the whole swarm's log: run_summary's keys
        assert s["collision"] is False
    else:  # real time keeps no whole-swarm log: the ground's own closest approach if it
        # folded any (the string "inf" when not), and no airframe in failsafe
        seen = s.get("min_separation_seen_m")
        if isinstance(seen, (int, float)):
            assert seen > COLLISION_M, s
        for st in s["link_statistics"].values():
            assert st.get("airframe_counters", {}).get("QS_FS_COUNT", 0) == 0, st
    assert s["departures"] == []
    for st in s["link_statistics"].values():  # signed links: nothing dropped as bad
        assert st["mavlink_bad_dropped"] == 0, st


def test_compose_swarm_lockstep_equals_quadswarm_run(docker_swarm, tmp_path: Path) -> None:
    r = _fly(docker_swarm, "lockstep", {"QUADSWARM_DURATION": f"{LOCKSTEP_S:g}"})
    _check_deployment(r)
    s = r["summary"]
    assert s["mode"] == "distributed-lockstep"
    assert s["duration_s"] == pytest.approx(LOCKSTEP_S)
    # the same scenario and duration with quadswarm run on the host (signed, authenticated)
    # (free ports: other runs on the machine may hold the default ones; a long start-up:
    # a fresh checkout compiles the numba kernels in six airframes at once)
    la = Launcher("paper", 6, tmp_path, duration=LOCKSTEP_S, quiet=True, timeout_s=900,
                  base_port=free_base_port(6), extra_ground=["--startup-timeout", "300"])
    t0 = time.monotonic()
    la.start()
    rc = la.wait()
    rep = la.report()
    assert rc == 0, (rep, *(f.read_text()[-3000:] for f in (tmp_path / "logs").glob("*")))
    h = json.loads((tmp_path / "summary.json").read_text())
    print(f"[compose] quadswarm run: {time.monotonic() - t0:.1f} s; min separation compose "
          f"{s['min_separation_m']:.6f} m, run {h['min_separation_m']:.6f} m; sim s per wall s "
          f"compose {s['duration_s'] / s['loop_wall_s']:.2f}, run "
          f"{h['duration_s'] / h['loop_wall_s']:.2f}")
    assert h["completed"] is True and h["collision"] is False
    assert abs(s["min_separation_m"] - h["min_separation_m"]) <= 0.01
    assert s["min_separation_pair"] == h["min_separation_pair"]


def test_compose_swarm_realtime(docker_swarm) -> None:
    r = _fly(docker_swarm, "realtime", {"QUADSWARM_REALTIME": "1",
                                        "QUADSWARM_DURATION": f"{REALTIME_S:g}"})
    _check_deployment(r)
    s = r["summary"]
    assert s["mode"] == "distributed-realtime"
    assert s["stop_reason"] is None and s["wall_time_s"] >= REALTIME_S  # paced by the clock
