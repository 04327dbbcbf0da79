"""pytest fixtures for packet-level tests of airframe processes (entry point ``quadswarm``).

``airframe_factory``
    ``start(*args, scenario="hover", realtime=False, key=None, client_key=<key>, env=None)``
    starts ``quadswarm airframe`` (``python -m ground.cli airframe``, as users run it) on a
    free port of 127.0.0.1 with its telemetry going to a fresh :class:`MavClient` socket
    (also on a free port), waits for its ready line and returns an :class:`AirframeProcess`
    (``.client``, ``.addr``, ``.sysid``, ``.stop()``).
    Every process it started is stopped (SIGTERM, then SIGKILL) at the end of the test.
``airframe``
    one default airframe (the ``hover`` scenario, lockstep).
``mav_client``
    the :class:`MavClient` of ``airframe``.

:class:`MavClient` is a small synchronous MAVLink 2 client on a
:class:`protocol.link.MavlinkLink` (its sequence numbers, signing and receive checks; one
datagram at a time): ``send``, ``recv``, ``wait``, ``command``, ``arm``, ``param_get``,
``param_set``, ``actuators``, ``lockstep_run``.

The subprocess starts the ground's command line, not an import of it: this module stays in
the vehicle's layer.
"""

from __future__ import annotations

import math
import os
import random
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

try:  # the client and launcher below are also used outside pytest (``quadswarm bench``)
    import pytest
except ImportError:  # pragma: no cover
    pytest = None

from protocol import mavlink as pm
from protocol import ports
from protocol.link import MavlinkLink
from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS, param_id_bytes
from protocol.signing import SIGNING_KEY_ENV

READY_TIMEOUT_S = 120.0  # a cold numba cache compiles the physics first


#: telemetry paced by simulation time (the lockstep-deterministic part of the stream)
STEP_TYPES = frozenset({"ODOMETRY", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                        "GLOBAL_POSITION_INT", "HIGHRES_IMU", "ACTUATOR_OUTPUT_STATUS",
                        "HOME_POSITION"})


def sim_time_us(m) -> int:
    """Simulation time of a telemetry message (``time_usec`` or ``time_boot_ms``)."""
    return m.time_usec if hasattr(m, "time_usec") else m.time_boot_ms * 1000


def step_messages(log) -> list:
    """The step telemetry of a run (t > 0), each (type, time) once (re-sends dropped), in
    arrival order: two lockstep runs with the same commands give equal payloads."""
    seen, out = set(), []
    for m in log:
        if m.get_type() not in STEP_TYPES:
            continue
        key = (m.get_type(), sim_time_us(m))
        if key[1] > 0 and key not in seen:
            seen.add(key)
            out.append(m)
    return out


def payload(m) -> tuple[int, bytes]:
    """``(msgid, payload bytes)`` of a received MAVLink 2 message (no seq, CRC, signature)."""
    buf = bytes(m.get_msgbuf())
    sig = 13 if buf[2] & 1 else 0
    return m.get_msgId(), buf[10:len(buf) - 2 - sig]


def _wire_value(p, value: float) -> float:
    """What a client puts in PARAM_SET: the encoded value (``ParamDef.encode``); a value an
    integer cannot hold (NaN, 0.5, ...) goes raw, for the tests of refusals."""
    if p.kind == "int" and not (math.isfinite(value) and float(value).is_integer()
                                and -2**31 <= value < 2**31):
        return float(value)
    return p.encode(value)


class MavClient:
    """A ground-side MAVLink 2 endpoint on one UDP socket, talking to one airframe."""

    def __init__(self, sock: socket.socket, target: tuple[str, int] | None = None,
                 sysid: int = ports.GROUND_SYSTEM_ID, compid: int = ports.GROUND_COMPONENT_ID,
                 key: bytes | None = None, link_id: int = 0, target_sysid: int = 1) -> None:
        self.link = MavlinkLink(sock, sysid, compid, key=key, link_id=link_id, name="client")
        self.sock = sock
        self.target = target
        self.target_sysid = target_sysid
        self.mav = self.link.mav  # the encoder: ``mav.<message>_encode(...)``
        self.key = key
        self.log: list = []  # every message received, in order

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    @property
    def rejected(self) -> int:
        """Frames refused here (junk, bad or missing signature, replay, undecodable)."""
        return sum(self.link.rx_refused.values())

    # -- sending ------------------------------------------------------------------------

    def pack(self, msg) -> bytes:
        """The frame of ``msg`` (takes a sequence number, signed with the client's key)."""
        return self.link.pack(msg)

    def send(self, msg) -> bytes:
        buf = self.pack(msg)
        self.sock.sendto(buf, self.target)
        return buf

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    # -- receiving ----------------------------------------------------------------------

    def decode(self, data: bytes) -> list:
        """The messages of a datagram that pass the link's checks."""
        out = []
        for frame in self.link.frames(data):
            m = self.link.decode(frame)
            if m is not None:
                out.append(m)
        return out

    def recv(self, timeout: float = 1.0) -> list:
        """The messages of the next datagram ([] on timeout)."""
        r, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not r:
            return []
        data, addr = self.sock.recvfrom(65535)
        if self.target is None:
            self.target = addr
        msgs = self.decode(data)
        self.log.extend(msgs)
        return msgs

    def collect(self, duration: float) -> list:
        end = time.monotonic() + duration
        out = []
        while (left := end - time.monotonic()) > 0:
            out.extend(self.recv(left))
        return out

    def wait(self, mtype: str | Sequence[str], timeout: float = 3.0,
             cond: Callable | None = None, past: bool = False):
        """The first message of type(s) ``mtype`` (satisfying ``cond``) within ``timeout``;
        ``past=True`` first looks through what was already received (``log``)."""
        types = {mtype} if isinstance(mtype, str) else set(mtype)
        if past:
            for m in self.log:
                if m.get_type() in types and (cond is None or cond(m)):
                    return m
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            for m in self.recv(left):
                if m.get_type() in types and (cond is None or cond(m)):
                    return m
        raise TimeoutError(f"no {mtype} within {timeout} s")

    def drain(self) -> None:
        while self.recv(0.0):
            pass

    # -- protocol helpers ---------------------------------------------------------------

    def command(self, command: int, *params: float, timeout: float = 3.0, target=None):
        p = list(params) + [0.0] * (7 - len(params))
        ts = self.target_sysid if target is None else target
        self.send(self.mav.command_long_encode(ts, 1, command, 0, *p))
        return self.wait("COMMAND_ACK", timeout, lambda m: m.command == command)

    def arm(self, arm: bool = True):
        return self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if arm else 0.0)

    def param_get(self, name: str, timeout: float = 3.0) -> float:
        self.send(self.mav.param_request_read_encode(self.target_sysid, 1,
                                                     param_id_bytes(name), -1))
        m = self.wait("PARAM_VALUE", timeout, lambda m: m.param_id == name)
        return PARAMS[PARAM_INDEX[name]].decode(m.param_value)

    def param_set(self, name: str, value: float, timeout: float = 3.0) -> float:
        i = PARAM_INDEX[name]
        self.send(self.mav.param_set_encode(self.target_sysid, 1, param_id_bytes(name),
                                            _wire_value(PARAMS[i], value), PARAMS[i].mav_type))
        m = self.wait("PARAM_VALUE", timeout, lambda m: m.param_id == name)
        return PARAMS[i].decode(m.param_value)

    def params(self, timeout: float = 5.0) -> dict[str, float]:
        self.send(self.mav.param_request_list_encode(self.target_sysid, 1))
        got: dict[str, float] = {}
        end = time.monotonic() + timeout
        while len(got) < len(PARAMS) and time.monotonic() < end:
            for m in self.recv(end - time.monotonic()):
                if m.get_type() == "PARAM_VALUE":
                    got[m.param_id] = (PARAMS[PARAM_INDEX[m.param_id]].decode(m.param_value)
                                       if m.param_id in PARAM_INDEX else m.param_value)
        return got

    def actuators_msg(self, time_usec: int, controls: Sequence[float], armed: bool = True,
                      lockstep: bool = True):
        c = list(controls) + [0.0] * (16 - len(controls))
        return self.mav.hil_actuator_controls_encode(
            time_usec, c, pm.MODE_ARMED if armed else 0, pm.FLAG_LOCKSTEP if lockstep else 0)

    def actuators(self, time_usec: int, controls: Sequence[float], armed: bool = True,
                  lockstep: bool = True) -> bytes:
        return self.send(self.actuators_msg(time_usec, controls, armed, lockstep))

    def odometry(self, time_usec: int | None = None, timeout: float = 3.0):
        return self.wait("ODOMETRY", timeout,
                         None if time_usec is None else (lambda m: m.time_usec == time_usec))

    def lockstep_run(self, n_steps: int, controls: Callable | Sequence[float],
                     armed: bool = True, timeout: float = 3.0) -> list:
        """Answer ``n_steps`` ODOMETRY steps with ``controls`` (a list, or a function of
        the ODOMETRY message); returns the ODOMETRY messages, the last one after the final
        step."""
        m = self.odometry(timeout=timeout)
        out = [m]
        for _ in range(n_steps):
            c = controls(m) if callable(controls) else controls
            t = m.time_usec
            self.actuators(t, c, armed)
            m = self.wait("ODOMETRY", timeout, lambda o, t=t: o.time_usec > t)
            out.append(m)
        return out

    def close(self) -> None:
        self.sock.close()


@dataclass
class AirframeProcess:
    proc: subprocess.Popen
    client: MavClient
    ready: dict
    log_path: Path
    args: list = field(default_factory=list)

    @property
    def addr(self) -> tuple[str, int]:
        h, p = self.ready["local"].rsplit(":", 1)
        return h, int(p)

    @property
    def sysid(self) -> int:
        return int(self.ready["sysid"])

    def log_text(self) -> str:
        try:
            return self.log_path.read_text()
        except OSError:
            return ""

    def stop(self, timeout: float = 5.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self.client.close()
        return self.proc.returncode


def free_base_port(n: int, host: str = "127.0.0.1") -> int:
    """A ``--base-port`` B whose ground ports B + I and airframe ports
    B + BASE_LOCAL_OFFSET + I (``protocol.ports``) are all free on ``host`` for I < n:
    other runs on the machine may hold the default ports."""
    r = random.Random()
    for _ in range(200):
        base = r.randint(30000, 33500)
        socks: list[socket.socket] = []
        try:
            for p in [base + i for i in range(n)] + \
                     [base + ports.BASE_LOCAL_OFFSET + i for i in range(n)]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no free range of {n} base ports on {host}")


def free_udp_port(host: str = "127.0.0.1") -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start_airframe(*args: str, scenario: str = "hover", realtime: bool = False,
                   key: bytes | None = None, client_key: bytes | None | str = "same",
                   env: dict | None = None, log_dir: Path | None = None,
                   quiet: bool = False) -> AirframeProcess:
    """Start one airframe process bound to 127.0.0.1 and a client receiving its telemetry."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
    cmd = [sys.executable, "-m", "ground.cli", "airframe", "--scenario", scenario,
           "--bind-host", "127.0.0.1", "--local-port", "0",
           "--remote-port", str(sock.getsockname()[1]), *args]
    if realtime:
        cmd.append("--realtime")
    if quiet:
        cmd.append("--quiet")
    penv = dict(os.environ if env is None else env)
    if key is not None:
        penv[SIGNING_KEY_ENV] = key.hex()
    log_dir = Path(log_dir) if log_dir is not None else Path(os.environ.get("TMPDIR", "/tmp"))
    if env is None or "XDG_STATE_HOME" not in env:  # signing replay state: not in $HOME
        penv["XDG_STATE_HOME"] = str(log_dir)
    log_path = log_dir / f"airframe-{sock.getsockname()[1]}.log"
    err = open(log_path, "w")  # noqa: SIM115 - handed to the child
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, env=penv, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    err.close()
    ready = _read_ready(proc, log_path)
    ck = key if client_key == "same" else client_key
    client = MavClient(sock, None, key=ck, target_sysid=int(ready["sysid"]))
    h, p = ready["local"].rsplit(":", 1)
    client.target = (h, int(p))
    return AirframeProcess(proc, client, ready, log_path, cmd)


def _read_ready(proc: subprocess.Popen, log_path: Path) -> dict:
    end = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"airframe exited ({proc.returncode}): {log_path.read_text()}")
        r, _, _ = select.select([proc.stdout], [], [], 0.2)
        if r:
            line = proc.stdout.readline()
            if line.startswith("quadswarm-airframe ready"):
                return dict(kv.split("=", 1) for kv in line.split()[2:])
    proc.kill()
    raise RuntimeError(f"airframe not ready in {READY_TIMEOUT_S} s: {log_path.read_text()}")


def _airframe_factory(tmp_path):
    started: list[AirframeProcess] = []

    def start(*args: str, **kw) -> AirframeProcess:
        kw.setdefault("log_dir", tmp_path)
        a = start_airframe(*args, **kw)
        started.append(a)
        return a

    yield start
    for a in started:
        a.stop()


def _airframe(airframe_factory) -> AirframeProcess:
    return airframe_factory()


def _mav_client(airframe) -> MavClient:
    return airframe.client


if pytest is not None:
    airframe_factory = pytest.fixture(_airframe_factory, name="airframe_factory")
    airframe = pytest.fixture(_airframe, name="airframe")
    mav_client = pytest.fixture(_mav_client, name="mav_client")
