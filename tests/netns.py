"""Network-namespace topologies for tests: the compose deployment's shape without a Docker engine.

:class:`Topology` (a context manager) builds, under one unique prefix ``qsn<6 hex>``:

- a *switch* namespace ``<prefix>-switch`` holding one Linux bridge ``<prefix>br`` — nothing
  is created in, or routed to, the host's own network namespace;
- one namespace ``<prefix>-<service>`` per service, with ``lo`` up and one veth pair: the end
  ``eth0`` inside the service namespace carries the service's address on a private
  ``10.213.X.0/24`` (X unique among live topologies), the other end ``<prefix>p<i>`` is a port
  of the bridge;
- ``/etc/netns/<ns>/hosts`` (which ``ip netns exec`` bind-mounts over ``/etc/hosts``) mapping
  every service name to its address, and an empty ``resolv.conf`` (no DNS leaves the
  namespace);
- an owner file ``/run/quadswarm-netns/<prefix>.json`` (creator pid and what was made), so a
  later run removes what a killed run left behind (:func:`reap_stale`).

:meth:`Topology.spawn` runs a command in a service namespace (``ip netns exec NS ...``) as a
real OS process in its own process group, stdout/stderr to files, tagged with the environment
variable ``QSNETNS_TAG=<prefix>`` and killed with the test process
(PR_SET_PDEATHSIG). On exit — also on failure or KeyboardInterrupt — every process is stopped
(SIGTERM to its group, SIGKILL after a grace period, then SIGKILL to anything still inside
the namespaces or carrying the tag), the veths, the bridge, the namespaces and the
``/etc/netns`` directories are deleted; :func:`leftovers` lists whatever survived.

:func:`netns_unavailable` probes once whether namespaces, bridges and veths can be made here
(root or CAP_SYS_ADMIN + CAP_NET_ADMIN, iproute2); tests skip with its reason otherwise.

Run as a script, ``python tests/netns.py observe --connect EP --out FILE`` is a Zenoh
observer (a client of the router) recording every state sample, status and liveliness change
of a swarm; :func:`read_observed` loads what it wrote.
"""

from __future__ import annotations

import ctypes
import functools
import json
import os
import secrets
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

TAG_ENV = "QSNETNS_TAG"
BASE = "qsn"
STATE_DIR = Path("/run/quadswarm-netns")
NETNS_ETC = Path("/etc/netns")
SUBNET = "10.213"
FIRST_HOST = 10
IFNAMSIZ = 15
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:  # in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # pragma: no cover
        pass


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {p.stderr.strip() or p.returncode}")
    return p


class NetnsError(RuntimeError):
    pass


def namespaces() -> list[str]:
    """Names of the named network namespaces (``ip netns list``)."""
    p = _ip("netns", "list", check=False)
    return [line.split()[0] for line in p.stdout.splitlines() if line.strip()]


def _ns_pids(ns: str) -> list[int]:
    p = _ip("netns", "pids", ns, check=False)
    return [int(x) for x in p.stdout.split() if x.isdigit()]


def tagged_processes(tag: str) -> dict[int, str]:
    """Live (non-zombie) processes whose environment carries ``QSNETNS_TAG=<tag>...``
    (a prefix match: ``tag`` = :data:`BASE` finds every topology's), pid -> full tag."""
    want = f"{TAG_ENV}={tag}".encode()
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes()
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state == "Z":
            continue
        for v in env.split(b"\0"):
            if v.startswith(want):
                out[int(d.name)] = v.split(b"=", 1)[1].decode(errors="replace")
                break
    return out


def tagged_pids(tag: str) -> list[int]:
    return sorted(tagged_processes(tag))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # pragma: no cover
        return True
    try:
        return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
    except OSError:
        return False


@functools.cache
def netns_unavailable() -> str | None:
    """None if network namespaces with a bridge and veth pairs can be made here, else why not.

    Probes once per process: root, iproute2, ``ip netns add``, a bridge and a veth pair
    into a second namespace; removes the probe namespaces again."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    who = "" if os.geteuid() == 0 else f" (euid {os.geteuid()}: they need root or " \
        "CAP_SYS_ADMIN and CAP_NET_ADMIN)"
    a, b = f"{BASE}probe{os.getpid() % 100000}a", f"{BASE}probe{os.getpid() % 100000}b"
    try:
        for ns in (a, b):
            p = _ip("netns", "add", ns, check=False)
            if p.returncode != 0:
                return f"'ip netns add' is not permitted here{who}: {p.stderr.strip()}"
        steps = [("-n", a, "link", "add", "qsbr", "type", "bridge"),
                 ("-n", a, "link", "add", "qsv", "type", "veth", "peer", "name", "eth0",
                  "netns", b),
                 ("-n", a, "link", "set", "qsv", "master", "qsbr"),
                 ("-n", b, "addr", "add", f"{SUBNET}.255.1/24", "dev", "eth0"),
                 ("-n", b, "link", "set", "eth0", "up")]
        for s in steps:
            p = _ip(*s, check=False)
            if p.returncode != 0:
                return f"'ip {' '.join(s)}' failed here{who}: {p.stderr.strip()}"
        return None
    except (OSError, subprocess.SubprocessError) as exc:  # pragma: no cover
        return f"iproute2 failed: {exc}"
    finally:
        for ns in (a, b):
            _ip("netns", "del", ns, check=False)


def require_netns() -> None:
    """``pytest.skip`` with the reason when namespaces cannot be made (never a silent pass)."""
    reason = netns_unavailable()
    if reason is not None:
        import pytest

        pytest.skip(f"network-namespace topology not possible: {reason}")


# --------------------------------------------------------------------------------------
# processes
# --------------------------------------------------------------------------------------

@dataclass
class Proc:
    """A process started in a service namespace."""

    name: str
    service: str
    argv: list[str]
    popen: subprocess.Popen
    stdout: Path
    stderr: Path
    _files: list = field(default_factory=list, repr=False)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    @property
    def returncode(self) -> int | None:
        return self.popen.returncode

    def out(self) -> str:
        return self.stdout.read_text(errors="replace") if self.stdout.exists() else ""

    def err(self) -> str:
        return self.stderr.read_text(errors="replace") if self.stderr.exists() else ""

    def text(self) -> str:
        """stdout and stderr, for assertion messages."""
        return (f"--- {self.name}: {' '.join(self.argv)}\n--- stdout\n{self.out()[-4000:]}"
                f"\n--- stderr\n{self.err()[-8000:]}")

    def wait_for(self, text: str, timeout: float, stream: str = "stdout") -> str:
        """Block until a line containing ``text`` appears on stdout (or stderr); return it."""
        path = self.stdout if stream == "stdout" else self.stderr
        deadline = time.monotonic() + timeout
        while True:
            try:
                for line in path.read_text(errors="replace").splitlines():
                    if text in line:
                        return line
            except OSError:
                pass
            if self.poll() is not None:
                raise NetnsError(f"{self.name} exited ({self.returncode}) before printing "
                                 f"{text!r}\n{self.text()}")
            if time.monotonic() > deadline:
                raise NetnsError(f"{self.name} did not print {text!r} in {timeout} s\n"
                                 f"{self.text()}")
            time.sleep(0.05)

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise NetnsError(f"{self.name} still running after {timeout} s\n"
                             f"{self.text()}") from None

    def signal_group(self, sig: int) -> None:
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    def close_files(self) -> None:
        for f in self._files:
            f.close()
        self._files.clear()


# --------------------------------------------------------------------------------------
# topology
# --------------------------------------------------------------------------------------

def _live_owner_files() -> list[dict]:
    out = []
    if not STATE_DIR.is_dir():
        return out
    for f in STATE_DIR.glob(f"{BASE}*.json"):
        try:
            out.append(json.loads(f.read_text()))
        except (OSError, ValueError):
            continue
    return out


def reap_stale() -> list[str]:
    """Remove the topologies of dead owners (a run killed before its clean-up); return what
    was removed."""
    removed = []
    for info in _live_owner_files():
        if _pid_alive(int(info.get("pid", 0))):
            continue
        prefix = info["prefix"]
        for pid in tagged_pids(prefix):
            _kill(pid, signal.SIGKILL)
        for ns in info.get("namespaces", []):
            if ns in namespaces():
                for pid in _ns_pids(ns):
                    _kill(pid, signal.SIGKILL)
                _ip("netns", "del", ns, check=False)
                removed.append(ns)
            shutil.rmtree(NETNS_ETC / ns, ignore_errors=True)
        (STATE_DIR / f"{prefix}.json").unlink(missing_ok=True)
    _remove_empty_dirs()
    return removed


def _remove_empty_dirs() -> None:
    """/etc/netns and our state directory once nothing is in them (an empty /etc/netns has
    no function; ``ip netns`` makes it again when needed)."""
    for d in (NETNS_ETC, STATE_DIR):
        try:
            d.rmdir()
        except OSError:  # not empty (another topology) or not there
            pass


def _kill(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


class Topology:
    """One bridge, one namespace and address per service, processes inside (module doc).

    ``services``: names (also their host names), e.g. ``["zenoh-router", "airframe-0",
    ..., "ground-a", "ground-b"]``. ``logs``: directory for the processes' stdout/stderr.
    """

    def __init__(self, services: list[str], logs: Path, *, grace_s: float = 5.0) -> None:
        if len(set(services)) != len(services) or not services:
            raise ValueError(f"service names must be unique and non-empty: {services}")
        if len(services) > 240:
            raise ValueError("at most 240 services on one /24")
        self.services = list(services)
        self.logs = Path(logs)
        self.grace_s = grace_s
        taken = {o.get("prefix") for o in _live_owner_files()}
        while True:
            self.prefix = f"{BASE}{secrets.token_hex(3)}"
            if self.prefix not in taken:
                break
        used = {o.get("octet") for o in _live_owner_files()}
        free = [x for x in range(256) if x not in used] or list(range(256))
        self.octet = free[secrets.randbelow(len(free))]
        self.switch = f"{self.prefix}-switch"
        self.bridge = f"{self.prefix}br"
        self.ns = {s: f"{self.prefix}-{s}" for s in services}
        self.port = {s: f"{self.prefix}p{i}" for i, s in enumerate(services)}
        self.ip = {s: f"{SUBNET}.{self.octet}.{FIRST_HOST + i}" for i, s in enumerate(services)}
        for name in [self.bridge, *self.port.values()]:
            assert len(name) <= IFNAMSIZ, name
        self.procs: list[Proc] = []
        self.made_ns: list[str] = []
        self.made_etc: list[Path] = []
        self.cleanup_errors: list[str] = []
        self._closed = False
        self._owner = STATE_DIR / f"{self.prefix}.json"

    # -- building -----------------------------------------------------------------------
    def __enter__(self) -> Topology:
        reason = netns_unavailable()
        if reason is not None:
            raise NetnsError(reason)
        reap_stale()
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _write_owner(self) -> None:
        STATE_DIR.mkdir(parents=True, exist_ok=True)
        self._owner.write_text(json.dumps({
            "prefix": self.prefix, "pid": os.getpid(), "octet": self.octet,
            "namespaces": [self.switch, *self.ns.values()]}))

    def _add_ns(self, ns: str) -> None:
        self.made_ns.append(ns)  # registered first: a half-made namespace is still removed
        _ip("netns", "add", ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def _build(self) -> None:
        self._write_owner()
        self._add_ns(self.switch)
        _ip("-n", self.switch, "link", "add", self.bridge, "type", "bridge")
        _ip("-n", self.switch, "link", "set", self.bridge, "up")
        NETNS_ETC.mkdir(exist_ok=True)
        hosts = "127.0.0.1 localhost\n::1 localhost ip6-localhost ip6-loopback\n" + "".join(
            f"{self.ip[s]} {s}\n" for s in self.services)
        for s in self.services:
            ns = self.ns[s]
            etc = NETNS_ETC / ns
            self.made_etc.append(etc)
            etc.mkdir()
            (etc / "hosts").write_text(hosts)
            (etc / "resolv.conf").write_text("# quadswarm test namespace: no DNS\n")
            self._add_ns(ns)
            port = self.port[s]
            _ip("-n", self.switch, "link", "add", port, "type", "veth", "peer", "name", "eth0",
                "netns", ns)
            _ip("-n", self.switch, "link", "set", port, "master", self.bridge)
            _ip("-n", self.switch, "link", "set", port, "up")
            _ip("-n", ns, "addr", "add", f"{self.ip[s]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    # -- running ------------------------------------------------------------------------
    def spawn(self, service: str, argv: list[str], *, name: str | None = None,
              env: dict[str, str] | None = None, cwd: Path | None = None) -> Proc:
        """Start ``argv`` inside ``service``'s namespace; its own process group; stdout and
        stderr to ``<logs>/<name>.out`` / ``.err``. The environment: this one without its
        ``QUADSWARM_*`` variables (the service's own come from ``env``), plus ``env``."""
        if self._closed:
            raise NetnsError("topology already closed")
        name = name or service
        self.logs.mkdir(parents=True, exist_ok=True)
        out = open(self.logs / f"{name}.out", "w")  # noqa: SIM115
        err = open(self.logs / f"{name}.err", "w")  # noqa: SIM115
        full_env = self._env(env)
        cmd = ["ip", "netns", "exec", self.ns[service], *argv]
        try:
            popen = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                     env=full_env, cwd=cwd, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        except BaseException:
            out.close()
            err.close()
            raise
        p = Proc(name, service, [str(a) for a in argv], popen, self.logs / f"{name}.out",
                 self.logs / f"{name}.err", [out, err])
        self.procs.append(p)
        return p

    def run(self, service: str, argv: list[str], *, env: dict[str, str] | None = None,
            timeout: float = 30.0) -> str:
        """Run a short command in ``service``'s namespace (environment as :meth:`spawn`);
        its stdout; :class:`NetnsError` if it fails."""
        p = subprocess.run(["ip", "netns", "exec", self.ns[service], *argv],
                           capture_output=True, text=True, timeout=timeout,
                           env=self._env(env), stdin=subprocess.DEVNULL)
        if p.returncode != 0:
            raise NetnsError(f"{argv} in {service} failed ({p.returncode}): "
                             f"{p.stderr.strip()}")
        return p.stdout

    def _env(self, env: dict[str, str] | None) -> dict[str, str]:
        # this environment without the operator's QUADSWARM_* settings, plus ``env``
        full = {k: v for k, v in os.environ.items() if not k.startswith("QUADSWARM_")}
        full.update(env or {})
        full[TAG_ENV] = self.prefix
        return full

    def stop(self, proc: Proc, grace_s: float | None = None) -> int:
        """SIGTERM to the process group, SIGKILL after the grace period; the exit code."""
        grace = self.grace_s if grace_s is None else grace_s
        if proc.poll() is None:
            proc.signal_group(signal.SIGTERM)
            try:
                proc.popen.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                proc.signal_group(signal.SIGKILL)
                proc.popen.wait(timeout=10)
        proc.close_files()
        return proc.returncode

    # -- links --------------------------------------------------------------------------
    def link_down(self, service: str, side: str = "bridge") -> None:
        """Cut ``service`` off the bridge: ``side`` "bridge" (the switch port: the cable is
        pulled, the host keeps its address and route), "inside" (its own eth0) or "both"."""
        self._link(service, side, "down")

    def link_up(self, service: str, side: str = "both") -> None:
        self._link(service, side, "up")

    def _link(self, service: str, side: str, state: str) -> None:
        if side not in ("bridge", "inside", "both"):
            raise ValueError(side)
        if side in ("bridge", "both"):
            _ip("-n", self.switch, "link", "set", self.port[service], state)
        if side in ("inside", "both"):
            _ip("-n", self.ns[service], "link", "set", "eth0", state)

    def link_state(self, service: str) -> tuple[str, str]:
        """(operstate of the bridge port, of the service's eth0)."""
        def state(ns, dev):
            p = _ip("-n", ns, "-j", "link", "show", dev)
            return json.loads(p.stdout)[0].get("operstate", "?")
        return state(self.switch, self.port[service]), state(self.ns[service], "eth0")

    # -- tearing down -------------------------------------------------------------------
    def close(self) -> None:
        """Stop every process, delete veths, bridge, namespaces, /etc/netns dirs. Idempotent;
        errors are collected in ``cleanup_errors`` (and left for :func:`leftovers`)."""
        if self._closed:
            return
        self._closed = True
        live = [p for p in self.procs if p.poll() is None]
        for p in live:
            p.signal_group(signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        for p in live:
            try:
                p.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.signal_group(signal.SIGKILL)
        for p in self.procs:
            try:
                p.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:  # pragma: no cover
                self.cleanup_errors.append(f"{p.name} (pid {p.pid}) survived SIGKILL")
            p.close_files()
        # anything else still inside our namespaces or carrying our tag (a daemonised child)
        for _ in range(3):
            strays = set(tagged_pids(self.prefix))
            for ns in self.made_ns:
                strays.update(_ns_pids(ns))
            strays.discard(os.getpid())
            if not strays:
                break
            for pid in strays:
                _kill(pid, signal.SIGKILL)
            time.sleep(0.2)
        existing = set(namespaces())
        if self.switch in existing:
            for port in self.port.values():
                _ip("-n", self.switch, "link", "del", port, check=False)
            _ip("-n", self.switch, "link", "del", self.bridge, check=False)
        for ns in reversed(self.made_ns):
            if ns in existing:
                p = _ip("netns", "del", ns, check=False)
                if p.returncode != 0:
                    self.cleanup_errors.append(f"ip netns del {ns}: {p.stderr.strip()}")
        for etc in self.made_etc:
            shutil.rmtree(etc, ignore_errors=True)
        self._owner.unlink(missing_ok=True)
        _remove_empty_dirs()

    def leftovers(self) -> list[str]:
        return leftovers(self.prefix, [p.pid for p in self.procs])


def others_live_prefixes() -> set[str]:
    """Prefixes of topologies other live processes own (a concurrent test run)."""
    return {o["prefix"] for o in _live_owner_files()
            if int(o.get("pid", 0)) != os.getpid() and _pid_alive(int(o.get("pid", 0)))}


def leftovers(prefix: str = BASE, pids: list[int] = (), ignore: set[str] = frozenset()
              ) -> list[str]:
    """Everything of topologies ``prefix*`` still there: namespaces, /etc/netns dirs,
    owner files, tagged processes, and any of ``pids`` still alive; topologies whose prefix
    is in ``ignore`` are left out."""
    def ours(name: str) -> bool:
        return name.startswith(prefix) and not any(name.startswith(i) for i in ignore)

    out = [f"namespace {ns}" for ns in namespaces() if ours(ns)]
    if NETNS_ETC.is_dir():
        out += [f"dir {d}" for d in NETNS_ETC.iterdir() if ours(d.name)]
    if STATE_DIR.is_dir():
        out += [f"owner file {f}" for f in STATE_DIR.glob(f"{prefix}*.json") if ours(f.name)]
    tagged = {pid: tag for pid, tag in tagged_processes(prefix).items() if ours(tag)}
    out += [f"process {pid} tagged {tag}" for pid, tag in tagged.items()]
    out += [f"process {pid} still alive" for pid in pids if _pid_alive(pid)
            and pid not in tagged]
    return out


# --------------------------------------------------------------------------------------
# Zenoh observer (a separate process inside a namespace)
# --------------------------------------------------------------------------------------

#: one state sample as the observer stores it: receive wall time (monotonic, s), aircraft
#: id, order, flags, step, simulation time (s), position (3, m)
RECORD = struct.Struct("<dIBBQd3d")


@dataclass
class Observed:
    states: dict  # aircraft id -> (recv (n,), step (n,), time (n,), order (n,), pos (n, 3))
    status: list  # dicts: {"recv": s, "status": {...}} / {"recv": s, "alive": id, "kind": ...}


def read_observed(path: Path) -> Observed:
    import numpy as np

    raw = Path(path).read_bytes()
    n = len(raw) // RECORD.size
    dt = np.dtype([("recv", "<f8"), ("id", "<u4"), ("order", "u1"), ("flags", "u1"),
                   ("step", "<u8"), ("t", "<f8"), ("pos", "<f8", (3,))])
    a = np.frombuffer(raw[:n * RECORD.size], dtype=dt)
    states = {}
    for aid in np.unique(a["id"]):
        r = a[a["id"] == aid]
        states[int(aid)] = (r["recv"], r["step"].astype(np.int64), r["t"], r["order"],
                            r["pos"])
    status = []
    sp = Path(str(path) + ".status.jsonl")
    if sp.exists():
        for line in sp.read_text().splitlines():
            try:
                status.append(json.loads(line))
            except ValueError:
                continue
    return Observed(states, status)


def _observe(argv: list[str]) -> int:
    import argparse
    import threading

    import zenoh

    ap = argparse.ArgumentParser(prog="netns.py observe")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--swarm", default="default")
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=None,
                    help="Zenoh JSON5 config (the deployment's observer credentials)")
    a = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    lock = threading.Lock()
    out = open(a.out, "wb")  # noqa: SIM115
    st = open(a.out + ".status.jsonl", "w")  # noqa: SIM115
    head = struct.Struct("<4sHBBIQd3d")

    def on_state(sample) -> None:
        data = sample.payload.to_bytes()
        if len(data) < head.size:
            return
        magic, _v, order, flags, aid, step, t, x, y, z = head.unpack_from(data)
        if magic != b"QSWS":
            return
        rec = RECORD.pack(time.monotonic(), aid, order, flags, step, t, x, y, z)
        with lock:
            out.write(rec)

    def write_status(obj) -> None:
        with lock:
            st.write(json.dumps(obj) + "\n")
            st.flush()

    def on_status(sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        write_status({"recv": time.monotonic(), "status": obj})

    def on_alive(sample) -> None:
        aid = str(sample.key_expr).split("/")[-2]
        write_status({"recv": time.monotonic(), "alive": int(aid),
                      "kind": "put" if sample.kind == zenoh.SampleKind.PUT else "delete"})

    conf = zenoh.Config.from_file(a.config) if a.config else zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    deadline = time.monotonic() + 60
    while True:
        try:
            session = zenoh.open(conf)
            break
        except Exception:  # the router is not up yet
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    root = f"quadswarm/{a.swarm}"
    subs = [session.declare_subscriber(f"{root}/aircraft/*/state", on_state),
            session.declare_subscriber(f"{root}/status", on_status),
            session.liveliness().declare_subscriber(f"{root}/aircraft/*/alive", on_alive,
                                                    history=True)]
    while not list(session.info.routers_zid()):
        if time.monotonic() > deadline:
            raise SystemExit("observer: not connected to a router")
        time.sleep(0.05)
    print(f"quadswarm-observer ready connect={a.connect}", flush=True)
    while not stop.wait(0.2):
        with lock:
            out.flush()
    for s in subs:
        s.undeclare()
    session.close()
    with lock:
        out.close()
        st.close()
    print("quadswarm-observer stopped", flush=True)
    return 0


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "observe":
        sys.exit(_observe(sys.argv[2:]))
    sys.exit("usage: netns.py observe --connect ENDPOINT --out FILE [--swarm NAME] "
             "[--config FILE]")
