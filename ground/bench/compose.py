"""``quadswarm bench compose``: the containerised swarm (``docker/compose.yaml``) next to
``quadswarm run`` of the same scenario, and the Docker plumbing it shares with
``tests/test_compose_docker.py``.

What runs (docs/deployment.md, "Running it for real"):

1. the tools: Debian's ``docker.io``, ``docker-compose`` (v1) and ``debootstrap``, installed
   with apt when missing (root only);
2. an engine: the running one, or ``dockerd`` started here and stopped again at the end;
3. the image ``quadswarm:latest``: ``docker build -f docker/Dockerfile`` from the official
   ``python:3.11-slim`` when a registry answers, otherwise ``docker/make-offline-image.sh``
   (base image from Debian's packages, cached in the engine as ``quadswarm-base:bookworm``;
   the wheels built on the host);
4. the shipped ``docker/compose.yaml`` under its own project name, with
   ``docker/compose.router.yaml`` (the router as ``quadswarm router``) when the router image
   cannot be pulled, the deployment's secrets of ``docker/secrets/`` mounted as compose
   secrets; ``up --abort-on-container-exit --exit-code-from ground``, then the ground's
   ``summary.json`` copied out of the volume, and ``down -v`` (containers, network, volume).

The benchmark reports, for both: the loop's simulated seconds per wall second (from
``summary.json``'s ``loop_wall_s``), the command latency (telemetry in -> command out at
the ground, the lockstep critical path: the bridge network and veth pairs are on it), CPU
seconds (the containers' cgroups; the host run's children), and for compose the start-up
(``up`` -> ground started: container start, numba compilation, health checks) and the CPU
the user-land proxies (``docker-proxy``) used, which carry only traffic to published host
ports, not the swarm's own container-to-container traffic.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from ground.ops.compose import DEFAULT_IMAGE, DOCKER_DIR, IMAGE_UID, REPO_ROOT, zenoh_version

COMPOSE_FILE = DOCKER_DIR / "compose.yaml"
ROUTER_OVERRIDE = DOCKER_DIR / "compose.router.yaml"
OFFLINE_SCRIPT = DOCKER_DIR / "make-offline-image.sh"
SECRETS_DIR = DOCKER_DIR / "secrets"
OFFICIAL_BASE = "python:3.11-slim"
BASE_IMAGE = os.environ.get("QUADSWARM_BASE_IMAGE") or "quadswarm-base:bookworm"
#: the apt packages that provide each tool
TOOLS = {"docker": "docker.io", "dockerd": "docker.io", "docker-compose": "docker-compose",
         "debootstrap": "debootstrap"}


class DockerUnavailable(RuntimeError):
    """No Docker here and none could be installed or started (the reason is the message)."""


def _log(msg: str) -> None:
    print(f"[compose] {msg}", file=sys.stderr, flush=True)


def _run(argv: list[str], timeout: float, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, **kw)


def ensure_tools() -> list[str]:
    """Install the missing tools with apt (root only); the packages installed."""
    missing = sorted({pkg for exe, pkg in TOOLS.items() if shutil.which(exe) is None})
    if not missing:
        return []
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise DockerUnavailable(f"missing {', '.join(missing)} and cannot install them "
                                "(needs root and apt-get)")
    _log(f"apt-get install {' '.join(missing)}")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for argv in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", *missing]):
        try:
            r = _run(argv, 900, env=env)
        except subprocess.TimeoutExpired as exc:
            raise DockerUnavailable(f"{' '.join(argv)}: timed out") from exc
        if r.returncode:
            raise DockerUnavailable(f"{' '.join(argv)} failed ({r.returncode}): "
                                    f"{r.stderr.strip()[-800:]}")
    still = [exe for exe in TOOLS if shutil.which(exe) is None]
    if still:
        raise DockerUnavailable(f"still missing after apt-get: {', '.join(still)}")
    return missing


def engine_ready(timeout: float = 20.0) -> bool:
    try:
        return _run(["docker", "info", "--format", "{{.ServerVersion}}"], timeout).returncode == 0
    except (subprocess.TimeoutExpired, FileNotFoundError):
        return False


@contextmanager
def engine(start_timeout: float = 90.0):
    """The running Docker engine, or ``dockerd`` started for the block and stopped after it
    (SIGTERM; its containerd goes with it). Yields the started process or None."""
    if engine_ready():
        yield None
        return
    if os.geteuid() != 0:
        raise DockerUnavailable("no Docker engine running and not root to start dockerd")
    log = tempfile.NamedTemporaryFile(prefix="quadswarm-dockerd-", suffix=".log", delete=False)  # noqa: SIM115
    _log(f"starting dockerd (log {log.name})")
    proc = subprocess.Popen(["dockerd"], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + start_timeout
        while not engine_ready(5.0):
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = Path(log.name).read_text(errors="replace")[-2000:]
                raise DockerUnavailable(f"dockerd did not start (rc={proc.poll()}):\n{tail}")
            time.sleep(0.5)
        yield proc
    finally:
        if proc.poll() is None:
            _log("stopping the dockerd started here")
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
        os.unlink(log.name)


def pullable(image: str, timeout: float = 60.0) -> bool:
    """Whether ``image`` is here or a registry gives it to us."""
    if _run(["docker", "image", "inspect", image], 30).returncode == 0:
        return True
    try:
        return _run(["docker", "pull", "-q", image], timeout).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def image_exists(image: str) -> bool:
    return _run(["docker", "image", "inspect", image], 30).returncode == 0


def build_image(tag: str = DEFAULT_IMAGE, *, offline: bool | None = None,
                timeout: float = 1800.0) -> dict:
    """Build ``tag`` from docker/Dockerfile; offline (docker/make-offline-image.sh) when the
    official base cannot be pulled. Returns how, and the seconds it took."""
    t0 = time.monotonic()
    if offline is None:
        offline = not pullable(OFFICIAL_BASE)
    base_cached = offline and image_exists(BASE_IMAGE)
    if offline:
        argv = ["bash", str(OFFLINE_SCRIPT), "--tag", tag]
        env = {**os.environ, "PYTHON": sys.executable, "QUADSWARM_BASE_IMAGE": BASE_IMAGE}
    else:
        argv = ["docker", "build", "-f", "docker/Dockerfile", "-t", tag, "."]
        env = {**os.environ, "DOCKER_BUILDKIT": "0"}
    _log(f"building {tag}: {' '.join(argv)}")
    try:
        r = _run(argv, timeout, cwd=REPO_ROOT, env=env)
    except subprocess.TimeoutExpired as exc:
        raise RuntimeError(f"building {tag} timed out after {timeout:.0f} s") from exc
    if r.returncode:
        raise RuntimeError(f"building {tag} failed ({r.returncode}):\n"
                           f"{(r.stdout + r.stderr)[-4000:]}")
    return {"offline": offline, "base_image": BASE_IMAGE if offline else OFFICIAL_BASE,
            "base_cached": base_cached, "build_s": time.monotonic() - t0,
            "log": r.stderr.strip().splitlines()}


def router_image() -> str:
    return f"eclipse/zenoh:{zenoh_version()}"


def ensure_secrets(n_aircraft: int = 6) -> list[Path]:
    """The deployment's secrets in docker/secrets/ (what ``quadswarm compose`` makes), readable
    by the image's user; the files written here (none if they were there)."""
    from ground.ops.secrets import write_deployment_secrets

    written = write_deployment_secrets(SECRETS_DIR, n_aircraft)
    if written and os.geteuid() == 0:
        for f in (SECRETS_DIR, *written):
            os.chown(f, IMAGE_UID, IMAGE_UID)
    return written


def _cgroup_cpu_s(cid: str) -> float | None:
    """CPU seconds of a container from its cgroup (v1 cpuacct or v2 cpu.stat)."""
    for p in (f"/sys/fs/cgroup/cpuacct/docker/{cid}/cpuacct.usage",
              f"/sys/fs/cgroup/cpu,cpuacct/docker/{cid}/cpuacct.usage"):
        if os.path.exists(p):
            return int(Path(p).read_text()) / 1e9
    for p in (f"/sys/fs/cgroup/system.slice/docker-{cid}.scope/cpu.stat",
              f"/sys/fs/cgroup/docker/{cid}/cpu.stat"):
        if os.path.exists(p):
            for line in Path(p).read_text().splitlines():
                if line.startswith("usage_usec"):
                    return int(line.split()[1]) / 1e6
    return None


def _all_cgroup_cpu_s() -> dict[str, float]:
    """CPU seconds of every running container (cgroup v1 cpuacct or v2), by full id; a
    container's cgroup goes when it stops, so this is sampled while they run."""
    out: dict[str, float] = {}
    for root in (Path("/sys/fs/cgroup/cpuacct/docker"), Path("/sys/fs/cgroup/docker"),
                 Path("/sys/fs/cgroup/system.slice")):
        if not root.is_dir():
            continue
        for d in root.iterdir():
            cid = d.name.removeprefix("docker-").removesuffix(".scope")
            if len(cid) == 64:
                v = _cgroup_cpu_s(cid)
                if v is not None:
                    out[cid] = v
    return out


def _proxy_cpu_s() -> tuple[int, float]:
    """docker-proxy processes and their CPU seconds so far."""
    n, cpu = 0, 0.0
    tick = os.sysconf("SC_CLK_TCK")
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if (d / "comm").read_text().strip() != "docker-proxy":
                continue
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        n += 1
        cpu += (int(f[11]) + int(f[12])) / tick
    return n, cpu


def _ts(s: str) -> float:
    """Docker's RFC 3339 time (nanoseconds) as epoch seconds."""
    from datetime import datetime

    base, _, frac = s.rstrip("Z").partition(".")
    t = datetime.fromisoformat(base + "+00:00").timestamp()
    return t + (float("0." + frac) if frac else 0.0)


class ComposeSwarm:
    """One ``up`` of the shipped compose file under a project name of its own."""

    def __init__(self, project: str, *, env: dict[str, str] | None = None,
                 router_override: bool = True) -> None:
        self.project = project
        self.files = [COMPOSE_FILE] + ([ROUTER_OVERRIDE] if router_override else [])
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("QUADSWARM_")}
        self.env.update(env or {})
        self.env.pop("COMPOSE_FILE", None)
        self.env.pop("COMPOSE_PROJECT_NAME", None)
        self.output = ""
        self.wall_s = 0.0
        self.rc: int | None = None
        self.proxy: tuple[int, float] = (0, 0.0)
        self.cpu: dict[str, float] = {}  # container id -> CPU seconds, last sample

    def cmd(self, *args: str) -> list[str]:
        out = ["docker-compose", "-p", self.project]
        for f in self.files:
            out += ["-f", str(f)]
        return out + list(args)

    def up(self, timeout: float) -> int:
        """``up`` until the ground exits; its exit code (raises TimeoutError after ``timeout``
        seconds, the containers still there for :meth:`logs`)."""
        t0 = time.monotonic()
        p0 = _proxy_cpu_s()
        with tempfile.TemporaryFile("w+") as out:
            proc = subprocess.Popen(
                self.cmd("up", "--no-build", "--no-color", "--abort-on-container-exit",
                         "--exit-code-from", "ground"),
                stdout=out, stderr=subprocess.STDOUT, text=True, env=self.env,
                cwd=REPO_ROOT, start_new_session=True)
            try:
                while proc.poll() is None:
                    if time.monotonic() - t0 > timeout:
                        proc.send_signal(signal.SIGINT)
                        try:
                            proc.wait(30)
                        except subprocess.TimeoutExpired:
                            proc.kill()
                            proc.wait()
                        out.seek(0)
                        self.output = out.read()
                        raise TimeoutError(f"compose up: no ground exit in {timeout:.0f} s")
                    n, cpu = _proxy_cpu_s()  # ours live while the containers run
                    self.proxy = (max(0, n - p0[0]), max(0.0, cpu - p0[1]))
                    self.cpu.update(_all_cgroup_cpu_s())
                    time.sleep(1.0)
            finally:
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
            out.seek(0)
            self.output = out.read()
        self.wall_s = time.monotonic() - t0
        self.rc = proc.returncode
        return proc.returncode

    def containers(self) -> dict[str, str]:
        """service -> container id (stopped ones too)."""
        r = _run(["docker", "ps", "-a", "-q", "--no-trunc", "--filter",
                  f"label=com.docker.compose.project={self.project}"], 30)
        ids = r.stdout.split()
        if not ids:
            return {}
        r = _run(["docker", "inspect", "--format",
                  '{{.Id}} {{index .Config.Labels "com.docker.compose.service"}}', *ids], 30)
        return {svc: cid for cid, svc in (line.split() for line in r.stdout.splitlines())}

    def inspect(self) -> dict[str, dict]:
        """Per service: state, exit code, start/finish times, CPU seconds, mounts."""
        cs = self.containers()
        if not cs:
            return {}
        r = _run(["docker", "inspect", *cs.values()], 30)
        info = {}
        for c in json.loads(r.stdout):
            svc = c["Config"]["Labels"]["com.docker.compose.service"]
            st = c["State"]
            info[svc] = {"id": c["Id"], "status": st["Status"], "exit_code": st["ExitCode"],
                         "created": _ts(c["Created"]), "started": _ts(st["StartedAt"]),
                         "finished": _ts(st["FinishedAt"]) if not st["FinishedAt"].startswith(
                             "0001") else None,
                         "cpu_s": _cgroup_cpu_s(c["Id"]) or self.cpu.get(c["Id"]),
                         "mounts": sorted(m["Destination"] for m in c["Mounts"]),
                         "image": c["Config"]["Image"], "restarts": c["RestartCount"]}
        return info

    def logs(self) -> str:
        try:
            r = _run(self.cmd("logs", "--no-color", "--tail", "60"), 60, env=self.env,
                     cwd=REPO_ROOT)
            return r.stdout + r.stderr
        except subprocess.TimeoutExpired:
            return "(docker-compose logs timed out)"

    def summary(self) -> dict:
        """The ground's summary.json, copied out of the output volume."""
        cid = self.containers().get("ground")
        if cid is None:
            raise RuntimeError("no ground container")
        with tempfile.TemporaryDirectory() as d:
            r = _run(["docker", "cp", f"{cid}:/out/summary.json", f"{d}/summary.json"], 60)
            if r.returncode:
                raise RuntimeError(f"docker cp summary.json: {r.stderr.strip()}")
            return json.loads(Path(d, "summary.json").read_text())

    def down(self) -> None:
        """Remove the project's containers, network and volume."""
        try:
            _run(self.cmd("down", "-v", "--remove-orphans", "--timeout", "10"), 180,
                 env=self.env, cwd=REPO_ROOT)
        except subprocess.TimeoutExpired:
            pass
        for cid in self.containers().values():  # whatever down left
            _run(["docker", "rm", "-f", "-v", cid], 60)
        vol = f"{self.project}_quadswarm-out"
        _run(["docker", "volume", "rm", "-f", vol], 60)
        _run(["docker", "network", "rm", f"{self.project}_default"], 60)

    def leftovers(self) -> list[str]:
        out = [f"container {c}" for c in self.containers().values()]
        r = _run(["docker", "volume", "ls", "-q", "--filter", f"name={self.project}_"], 30)
        out += [f"volume {v}" for v in r.stdout.split()]
        r = _run(["docker", "network", "ls", "-q", "--filter", f"name={self.project}_"], 30)
        out += [f"network {v}" for v in r.stdout.split()]
        return out


def fly(project: str, *, env: dict[str, str], router_override: bool,
        timeout: float) -> dict:
    """One compose up of the shipped file: the summary, the containers, timings. Removes
    everything the project made, also on failure (then the error carries the logs)."""
    sw = ComposeSwarm(project, env=env, router_override=router_override)
    t0 = time.time()
    try:
        _log(f"{project}: docker-compose up ({', '.join(f'{k}={v}' for k, v in env.items())})")
        try:
            rc = sw.up(timeout)
        except TimeoutError as exc:
            raise RuntimeError(f"{exc}\n{sw.output[-6000:]}\n--- logs ---\n{sw.logs()}") from exc
        info = sw.inspect()
        if rc != 0:
            raise RuntimeError(f"compose up exited {rc}\n{sw.output[-6000:]}\n"
                               f"--- logs ---\n{sw.logs()}")
        summary = sw.summary()
        g = info["ground"]
        af = [v for k, v in info.items() if k.startswith("airframe-")]
        return {
            "summary": summary, "containers": info, "up_wall_s": sw.wall_s,
            "startup_s": g["started"] - t0,
            "airframes_started_s": max(v["started"] for v in af) - t0,
            "ground_wall_s": (g["finished"] or time.time()) - g["started"],
            "cpu_s": {k: v["cpu_s"] for k, v in info.items()},
            "docker_proxies": sw.proxy[0], "docker_proxy_cpu_s": sw.proxy[1],
            "output": sw.output,
        }
    finally:
        sw.down()


def _free_base_port(n: int) -> int:
    """A ``--base-port`` whose 2 n UDP ports are free on 127.0.0.1 (other runs may hold the
    default ones)."""
    import random
    import socket

    from protocol.ports import BASE_LOCAL_OFFSET

    for _ in range(200):
        base = random.randint(30000, 33500)
        socks = []
        try:
            for p in [base + i for i in range(n)] + [base + BASE_LOCAL_OFFSET + i
                                                     for i in range(n)]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free base port")


def _pick_router_override() -> bool:
    ok = pullable(router_image())
    _log(f"router image {router_image()}: {'pulled' if ok else 'not pullable'}: "
         f"{'shipped router' if ok else 'docker/compose.router.yaml (quadswarm router)'}")
    return not ok


def bench_compose(quick: bool = False, scenario: str = "paper") -> dict:
    """Run the compose swarm and ``quadswarm run`` of the same scenario (lockstep, signed
    and authenticated) and print both real-time factors and where the difference goes."""
    from ground.bench.run import _children_cpu
    from ground.ops.launcher import Launcher
    from ground.scenario.loader import load_scenario

    if scenario != "paper":
        raise ValueError("the shipped compose file flies the paper scenario")
    duration = 30.0 if quick else None
    sim_s = duration or load_scenario(scenario).duration_s
    installed = ensure_tools()
    with engine() as started:
        build = build_image()
        override = _pick_router_override()
        made = ensure_secrets()
        try:
            env = {"QUADSWARM_DURATION": "" if duration is None else f"{duration:g}"}
            c = fly(f"qsbench{os.getpid()}", env=env, router_override=override,
                    timeout=600 + 4 * sim_s)
        finally:
            for f in made:
                f.unlink(missing_ok=True)
            if made and not any(SECRETS_DIR.iterdir()):
                SECRETS_DIR.rmdir()
        with tempfile.TemporaryDirectory() as d:  # quadswarm run, on free ports
            n = load_scenario(scenario).n_aircraft
            cpu0 = _children_cpu()
            t0 = time.monotonic()
            la = Launcher(scenario, n, Path(d), duration=duration, quiet=True,
                          base_port=_free_base_port(n), timeout_s=600 + 4 * sim_s,
                          extra_ground=["--startup-timeout", "300"])
            la.start()
            if la.wait():
                raise RuntimeError(f"quadswarm run: {la.report()['reason']}")
            h_total = time.monotonic() - t0
            hs = json.loads((Path(d) / "summary.json").read_text())
            h = {"sim_s": hs["duration_s"], "loop_wall_s": hs["loop_wall_s"],
                 "sim_s_per_wall_s": hs["duration_s"] / hs["loop_wall_s"],
                 "latency_median_us": hs["command_latency_us"]["median"],
                 "latency_p99_us": hs["command_latency_us"]["p99"],
                 "ground_cpu_s": hs["ground_cpu_s"],
                 "airframes_cpu_s": _children_cpu() - cpu0 - hs["ground_cpu_s"]}
            h_summary = hs
    s = c["summary"]
    cpu = c["cpu_s"]
    comp = {
        "case": "compose", "sim_s": s["duration_s"], "loop_wall_s": s["loop_wall_s"],
        "sim_s_per_wall_s": s["duration_s"] / s["loop_wall_s"],
        "total_wall_s": c["up_wall_s"], "startup_s": c["up_wall_s"] - s["loop_wall_s"],
        "up_to_ground_s": c["startup_s"],
        "latency_median_us": s["command_latency_us"]["median"],
        "latency_p99_us": s["command_latency_us"]["p99"],
        "ground_cpu_s": cpu.get("ground"),
        "airframes_cpu_s": sum(v or 0.0 for k, v in cpu.items() if k.startswith("airframe-")),
        "router_cpu_s": cpu.get("zenoh-router"),
        "docker_proxies": c["docker_proxies"], "docker_proxy_cpu_s": c["docker_proxy_cpu_s"],
        "min_separation_m": s["min_separation_m"],
    }
    host = {"case": "quadswarm run", **{k: h[k] for k in (
        "sim_s", "loop_wall_s", "sim_s_per_wall_s", "latency_median_us", "latency_p99_us",
        "ground_cpu_s", "airframes_cpu_s")}, "total_wall_s": h_total,
        "startup_s": h_total - h["loop_wall_s"], "min_separation_m": h_summary["min_separation_m"]}
    rep = {"bench": "compose", "quick": quick, "scenario": scenario, "build": {
        k: v for k, v in build.items() if k != "log"}, "installed": installed,
        "dockerd_started_here": started is not None, "router_override": override,
        "compose": comp, "run": host,
        "rtf_ratio": comp["sim_s_per_wall_s"] / host["sim_s_per_wall_s"]}
    print(format_report(rep))
    return rep


def format_report(rep: dict) -> str:
    c, h = rep["compose"], rep["run"]

    def f(x, fmt=".1f"):
        return "-" if x is None else format(x, fmt)

    rows = [("loop: sim s / wall s", "sim_s_per_wall_s", ".2f"),
            ("loop wall s", "loop_wall_s", ".1f"),
            ("start-up + shut-down s", "startup_s", ".1f"),
            ("total wall s", "total_wall_s", ".1f"),
            ("command latency median us", "latency_median_us", ".0f"),
            ("command latency p99 us", "latency_p99_us", ".0f"),
            ("ground CPU s", "ground_cpu_s", ".1f"),
            ("airframes CPU s", "airframes_cpu_s", ".1f"),
            ("min separation m", "min_separation_m", ".4f")]
    b = rep["build"]
    how = f"offline ({b['base_image']})" if b["offline"] else f"from {b['base_image']}"
    out = [f"bench compose: {rep['scenario']}, {c['sim_s']:g} s simulated, lockstep, signed, "
           f"Zenoh authenticated; image {how}"
           f" built in {b['build_s']:.0f} s{' (base cached)' if b.get('base_cached') else ''}; "
           f"router {'quadswarm router (override)' if rep['router_override'] else 'eclipse/zenoh'}",
           f"{'':28s} {'compose':>12s} {'quadswarm run':>14s}"]
    out += [f"{name:28s} {f(c.get(k), fmt):>12s} {f(h.get(k), fmt):>14s}" for name, k, fmt in rows]
    out.append(f"compose / run real-time factor: {rep['rtf_ratio']:.2f}; router CPU "
               f"{f(c['router_cpu_s'])} s; {c['docker_proxies']} docker-proxy processes, "
               f"{f(c['docker_proxy_cpu_s'], '.2f')} CPU s (published ports only: the swarm's "
               "own traffic goes container to container over the bridge, no proxy on it); "
               f"up -> ground started {c['up_to_ground_s']:.1f} s (containers, numba "
               "compilation, health checks)")
    return "\n".join(out)


__all__ = ["ComposeSwarm", "DockerUnavailable", "bench_compose", "build_image",
           "engine", "ensure_secrets", "ensure_tools", "fly", "image_exists", "pullable"]
