"""The airframe process: one simulated quadrotor behind a real MAVLink 2 endpoint on UDP.

Run it
    ``quadswarm airframe --instance I --scenario FILE [--ground-host H] [--gcs] [--realtime]
    [--signing-key-file F] [--base-port B] [--quiet]`` (also ``python -m sitl.vehicle.airframe``).
    The scenario gives the airframe and initial state of aircraft ``I + 1`` (``--aircraft K``
    picks another; ``--mass``, ``--inertia``, ``--fmax``, ``--position``, ``--euler-deg``...
    override single parameters). On start it prints one line to stdout,
    ``quadswarm-airframe ready instance=.. sysid=.. local=HOST:PORT remote=HOST:PORT ...``.

Ports and ids (``protocol/ports.py``)
    PX4 SITL's numbers for instances 0-9: binds local UDP ``14580 + I``, sends to
    ``14540 + I`` on the ground host (default 127.0.0.1); ``--gcs`` adds a link local
    ``18570 + I`` -> ``14550`` (QGroundControl). Instances >= 10: remote ``20000 + I``,
    local ``25000 + I`` (collision-free up to instance 999); ``--base-port B`` uses
    remote ``B + I`` / local ``B + 5000 + I`` for every instance; ``--local-port`` /
    ``--remote-port`` set ports explicitly (0 = any free local port). System id
    ``I + 1``, component 1. Telemetry goes to the configured remote and to every peer that
    sent the airframe a valid (and, with signing, correctly signed) frame.

Frames and units on the wire
    Earth NED, body FRD, SI units as each message defines them; the simulation runs in the
    paper's frames (earth x East, y North, z Up; body FLU). ``protocol/frames.py`` converts:
    NED = (y, x, -z); FRD = (x, -y, -z); ``q_ned_frd = (w+z, x+y, x-y, w-z)/sqrt 2``;
    roll = phi, pitch = -theta, yaw = 90 deg - psi (a paper yaw of 0 points East). ODOMETRY:
    ``frame_id`` LOCAL_NED, ``child_frame_id`` BODY_FRD (velocity and rates in body FRD),
    ``time_usec`` = simulation time. HIGHRES_IMU: specific force (level at rest: z = -g) and
    gyro, body FRD. GLOBAL_POSITION_INT / HOME_POSITION: flat earth around a home
    (``--home LAT,LON,ALT``, default PX4's 47.397742, 8.545594, 488 m) at the paper origin.
    ACTUATOR_OUTPUT_STATUS: ``actuator[0..3]`` = thrusts applied to rotors 1..4, newtons.

Rotor map
    Rotors numbered as in (3) of the paper: 1 front (+x), 2 right, 3 back, 4 left, with
    tau_x = (f4 - f2) L, tau_y = (f3 - f1) L, tau_z = (f2 - f1 + f4 - f3) E (FLU). By default
    ``HIL_ACTUATOR_CONTROLS.controls[i - 1]`` drives rotor ``i``; ``--motor-map a,b,c,d``
    names the control channel of rotors 1..4 for another layout.

Commands in
    HIL_ACTUATOR_CONTROLS: ``controls`` = thrust / QS_FMAX in [0, 1] ([-1, 1] when
    QS_REVERSIBLE, the ideal paper airframe); ``mode`` bit MAV_MODE_FLAG_SAFETY_ARMED; ``flags``
    bit 0 = lockstep; ``time_usec`` = the step it answers. Thrust is applied only while the
    airframe is armed (MAV_CMD_COMPONENT_ARM_DISARM) *and* the command carries the armed
    flag; otherwise the rotors produce nothing. COMMAND_LONG: ARM_DISARM,
    SET_MESSAGE_INTERVAL (per link; -1 off, 0 default), GET_MESSAGE_INTERVAL,
    REQUEST_MESSAGE (any telemetry message, AUTOPILOT_VERSION, HEARTBEAT...),
    REQUEST_AUTOPILOT_CAPABILITIES, all acknowledged with COMMAND_ACK. Parameters
    (PARAM_REQUEST_LIST / READ / SET): physical parameters, rates, failsafe settings and the
    read-only counters, see ``protocol.mavlink.PARAMS``.

Lockstep (default)
    The airframe sends the telemetry of step k (ODOMETRY every step, the other streams when
    due in simulation time) and advances by one control period (1/QS_CTRL_RATE, physics at
    QS_PHYS_RATE with the thrusts held) only when the HIL_ACTUATOR_CONTROLS with
    ``time_usec`` = step k's ``time_usec`` arrives. Commands for other steps are dropped and
    counted (QS_RX_STALE). If none comes, step k's ODOMETRY is re-sent every QS_RESEND_MS
    (counted in QS_TX_RESEND). The same scenario and commands give identical telemetry
    payloads; only sequence numbers, signatures and the wall-clock messages (HEARTBEAT,
    SYS_STATUS, SYSTEM_TIME, STATUSTEXT, interleaved at 1 Hz) differ between runs.

Real time (``--realtime``)
    Physics paced by the wall clock at QS_PHYS_RATE, commands applied as they arrive and
    held. Armed and no valid command for QS_FS_TIMEOUT (0.5 s) -> failsafe: QS_FS_ACTION
    (0 cut motors, 1 hold hover thrust), STATUSTEXT, system status CRITICAL, logged; the next
    valid command ends it.

In both modes the simulation clock does not start before the first arm or actuator command
(the initial state is reported on the wall clock meanwhile); heartbeats are wall-clock paced
at 1 Hz; after ground contact (z <= 0) the airframe stays down, disarmed, CRITICAL, and keeps
reporting. Bad input (garbage, truncated frames, bad CRCs, unknown ids, wrong target,
NaN/inf/out-of-range values, stale steps) is dropped and counted (QS_RX_* parameters,
SYS_STATUS.errors_comm, a STATUSTEXT every 5 s while it grows, and the log).

Signing
    Give a 32-byte key as a file (``--signing-key-file F`` or ``QUADSWARM_SIGNING_KEY_FILE``;
    32 raw bytes, 64 hex digits or base64) or as ``QUADSWARM_SIGNING_KEY`` (hex or base64),
    e.g. ``python -c "import secrets; print(secrets.token_hex(32))" > key && chmod 600 key``.
    The airframe then signs everything it sends and acts only on frames with a correct
    signature and a timestamp newer than the last one of the same (link, system, component)
    stream; unsigned, wrongly signed, forged and replayed frames are dropped and counted
    (QS_RX_UNSIGNED / QS_RX_BADSIG / QS_RX_REPLAY) without touching the genuine stream's
    state. A pymavlink client signs with ``mav.signing.secret_key = key``,
    ``mav.signing.sign_outgoing = True``, ``mav.signing.timestamp`` = now in 10 us units since
    2015-01-01 (``protocol.mavlink.signing_timestamp()``).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from protocol import mavlink as pm
from protocol import ports
from protocol.framing import (
    Frame,
    fast_hil_actuator_controls,
    frame_v2,
    odometry_payload,
    scan_frames,
)
from protocol.mavlink import M
from protocol.params import (
    COUNTER_NAMES,
    PARAM_INDEX,
    PARAMS,
    RX_DROP_COUNTERS,
    ParamDef,
    param_id_bytes,
)
from protocol.signing import (
    SIGNING_KEY_ENV,
    SIGNING_KEY_FILE_ENV,
    SigningKeyError,
    load_signing_key,
    signature_fields,
    signing_timestamp,
    verify_signature,
)
from sitl.model.dynamics import rk4_step

log = logging.getLogger("quadswarm.airframe")

# Streams paced by simulation time (sent with the step telemetry), default intervals in us
# (None = every control step).
STEP_STREAMS = {
    M.MAVLINK_MSG_ID_ODOMETRY: None,
    M.MAVLINK_MSG_ID_ATTITUDE: 20_000,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20_000,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20_000,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 100_000,
    M.MAVLINK_MSG_ID_HIGHRES_IMU: 20_000,
    M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 20_000,
    M.MAVLINK_MSG_ID_HOME_POSITION: 1_000_000,
}
GCS_STEP_STREAMS = {**STEP_STREAMS,
                    M.MAVLINK_MSG_ID_ODOMETRY: 20_000,
                    M.MAVLINK_MSG_ID_HIGHRES_IMU: 100_000,
                    M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 100_000}
# Streams paced by the wall clock, default intervals in us.
WALL_STREAMS = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1_000_000,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1_000_000,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
}
REQUESTABLE = set(STEP_STREAMS) | set(WALL_STREAMS) | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
_HIL_ID = M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_ODO_ID = M.MAVLINK_MSG_ID_ODOMETRY
_ODO_EXTRA = M.MAVLink_odometry_message.crc_extra
_HIL = M.MAVLink_hil_actuator_controls_message
assert _HIL.ordered_fieldnames == ["time_usec", "flags", "controls", "mode"]
_HIL_UNPACK = _HIL.unpacker
_HIL_SIZE = _HIL_UNPACK.size
_JUNK = {"garbage": "QS_RX_GARBAGE", "truncated": "QS_RX_TRUNC", "crc": "QS_RX_CRC",
         "unknown": "QS_RX_UNKNOWN", "flags": "QS_RX_GARBAGE"}
_TARGETED = {M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_PARAM_SET,
             M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST}
STATUS_REPORT_S = 5.0
PEER_EXPIRY_S = 30.0
RESOLVE_RETRY_S = 1.0  # default peer host name lookups while it does not resolve
RESOLVE_FIRST_WAIT_S = 0.5
MAX_PEERS = 16
MAX_STREAMS = 4096


@njit(cache=True)
def advance(X, motor, cmd, P, frozen, nsub):
    """``nsub`` RK4 steps of ``sitl.model.dynamics.rk4_step`` in place; True on ground contact.

    ``P`` packs the parameters (few arguments: numba's call overhead grows with them):
    ``[dt, g, mass, L, E, tau, J (9), Jinv (9)]``.
    """
    dt, g = P[0], P[1]
    mass, L, E, tau = P[2:3], P[3:4], P[4:5], P[5:6]
    J = P[6:15].reshape((1, 3, 3))
    Jinv = P[15:24].reshape((1, 3, 3))
    for _ in range(nsub):
        Xn, Mn = rk4_step(X, motor, cmd, dt, mass, J, Jinv, L, E, tau, g, frozen)
        X[:, :] = Xn
        motor[:, :] = Mn
        if not frozen[0] and X[0, 2] <= 0.0:
            frozen[0] = True
            return True
    return False


_yield = getattr(os, "sched_yield", lambda: time.sleep(0))


class _Shutdown(Exception):
    pass


@dataclass
class AirframeConfig:
    """Everything one airframe process needs; :func:`config_from_args` builds it."""

    instance: int = 0
    sysid: int = 1
    compid: int = ports.AUTOPILOT_COMPONENT_ID
    bind_host: str = ports.DEFAULT_BIND_HOST
    local_port: int = ports.PX4_OFFBOARD_LOCAL_BASE
    remote_host: str = ports.DEFAULT_GROUND_HOST
    remote_port: int | None = ports.PX4_OFFBOARD_REMOTE_BASE
    gcs: bool = False
    gcs_local_port: int = ports.GCS_LOCAL_BASE
    gcs_remote_host: str = ports.DEFAULT_GROUND_HOST
    gcs_remote_port: int = ports.GCS_REMOTE_PORT
    lockstep: bool = True
    mass: float = 0.5
    inertia: np.ndarray = field(default_factory=lambda: np.diag([0.005, 0.005, 0.009]))
    arm_length: float = 0.25
    yaw_coefficient: float = 0.05
    fmax: float = 4.0
    fmin: float = 0.0
    reversible: bool = True
    motor_tau: float = 0.0
    g: float = 9.81
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 250.0
    initial_state: np.ndarray = field(default_factory=lambda: np.array(
        [0, 0, 10, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=float))
    home: tuple[float, float, float] = pm.DEFAULT_HOME
    fs_timeout_s: float = 0.5
    fs_action: int = 1
    resend_ms: float = 20.0
    imu_acc_std: float = 0.0
    imu_gyro_std: float = 0.0
    seed: int = 0
    motor_map: tuple[int, int, int, int] = pm.DEFAULT_MOTOR_MAP
    signing_key: bytes | None = None
    report_s: float = STATUS_REPORT_S
    spin_us: float = 0.0
    sched: str = "auto"
    label: str = ""


class Link:
    """One UDP socket with its own MAVLink encoder (sequence numbers, signing link id),
    peers and stream intervals."""

    def __init__(self, name: str, sock: socket.socket, sysid: int, compid: int,
                 default_peer: tuple[str, int] | None, step_streams: dict, period_us: int,
                 link_id: int, key: bytes | None) -> None:
        self.name = name
        self.sock = sock
        self.mav = M.MAVLink(None, sysid, compid)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing_timestamp()
        self.signing = key is not None
        self.default_peer = default_peer
        self.peers: dict[tuple, float] = {}
        if default_peer is not None:
            self.peers[default_peer] = math.inf
        self.period_us = period_us
        self.defaults = {k: (period_us if v is None else v) for k, v in step_streams.items()}
        self.defaults.update(WALL_STREAMS)
        self.interval = dict(self.defaults)
        self.due = dict.fromkeys(self.interval, 0)  # sim us (step streams) / wall us
        self.peer_list = list(self.peers)
        self.tx_errors = 0
        self.unresolved: tuple[str, int] | None = None  # default peer name, no address yet
        self._found: list[tuple[str, int]] = []

    def resolve_in_background(self, host: str, port: int, first_wait_s: float) -> None:
        """Look the default peer's host name up in a thread until it resolves: compose starts
        the ground container only after its airframes are healthy, and a lookup that fails
        can take seconds here, which the event loop must not wait for."""
        self.unresolved = (host, port)
        found: list[tuple[str, int]] = []

        def lookup() -> None:
            while True:
                try:
                    found.append((socket.gethostbyname(host), port))
                    return
                except OSError:
                    time.sleep(RESOLVE_RETRY_S)

        self._found = found
        t = threading.Thread(target=lookup, name=f"resolve-{host}", daemon=True)
        t.start()
        t.join(first_wait_s)
        self.install_resolved()

    def install_resolved(self) -> None:
        """Use the background lookup's address once it is there."""
        if self.unresolved is None or not self._found:
            return
        addr = self._found[0]
        log.info("%s link: %s resolved to %s:%d", self.name, self.unresolved[0], *addr)
        self.unresolved = None
        self.default_peer = addr
        self.peers[addr] = math.inf
        self.peer_list = list(self.peers)

    def add_peer(self, addr: tuple, now: float) -> None:
        if addr in self.peers:
            if self.peers[addr] != math.inf:
                self.peers[addr] = now
            return
        if len(self.peers) >= MAX_PEERS:
            old = min((a for a in self.peers if self.peers[a] != math.inf),
                      key=lambda a: self.peers[a], default=None)
            if old is None:
                return
            del self.peers[old]
        self.peers[addr] = now
        self.peer_list = list(self.peers)

    def expire_peers(self, now: float) -> None:
        gone = [a for a, t in self.peers.items() if t != math.inf and now - t > PEER_EXPIRY_S]
        for a in gone:
            del self.peers[a]
        if gone:
            self.peer_list = list(self.peers)

    def send_frame(self, msgid: int, crc_extra: int, payload: bytes) -> None:
        """Send a payload framed by :func:`protocol.mavlink.frame_v2` (the hot path)."""
        mav = self.mav
        if self.signing:
            ts = signing_timestamp()
            if ts > mav.signing.timestamp:
                mav.signing.timestamp = ts
        buf = frame_v2(mav, msgid, crc_extra, payload)
        mav.seq = (mav.seq + 1) & 0xFF
        sock = self.sock
        for addr in self.peer_list:
            try:
                sock.sendto(buf, addr)
            except OSError:
                self.tx_errors += 1

    def send(self, msg) -> None:
        mav = self.mav
        if self.signing:
            ts = signing_timestamp()
            if ts > mav.signing.timestamp:
                mav.signing.timestamp = ts
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) & 0xFF
        sock = self.sock
        for addr in self.peer_list:
            try:
                sock.sendto(buf, addr)
            except OSError:
                self.tx_errors += 1


class Airframe:
    """The airframe's state machine and event loop (single thread)."""

    def __init__(self, cfg: AirframeConfig) -> None:
        self.cfg = cfg
        self.sysid, self.compid = cfg.sysid, cfg.compid
        self.lockstep = cfg.lockstep
        self.sched = "normal"  # the CPU scheduling policy in force (set_scheduling)
        self.key = cfg.signing_key
        self.links: list[Link] = []
        self._set_rates(cfg.control_rate_hz, cfg.physics_rate_hz)
        self.mass = np.array([cfg.mass])
        self.J = np.array([np.asarray(cfg.inertia, dtype=float)])
        self.Jinv = np.linalg.inv(self.J)
        self.L = np.array([cfg.arm_length])
        self.E = np.array([cfg.yaw_coefficient])
        self.tau = np.array([cfg.motor_tau])
        self.fmax, self.fmin = float(cfg.fmax), float(cfg.fmin)
        self.reversible = bool(cfg.reversible)
        self.g = float(cfg.g)
        self.X = np.array([np.asarray(cfg.initial_state, dtype=float)])
        self.motor = np.zeros((1, 4))
        self.cmd = np.zeros((1, 4))
        self.frozen = np.zeros(1, dtype=np.bool_)
        self._packed()
        self.motor_map = tuple(cfg.motor_map)
        self.fs_timeout = float(cfg.fs_timeout_s)
        self.fs_action = int(cfg.fs_action)
        self.resend_s = cfg.resend_ms / 1000.0
        self.spin_s = cfg.spin_us / 1e6
        self.imu_std = [float(cfg.imu_acc_std), float(cfg.imu_gyro_std)]
        self.rng = np.random.default_rng(cfg.seed)
        self.tel = pm.Telemetry(cfg.home)
        self.k = 0
        self.t_us = 0
        self.started = False
        self.armed = False
        self.crashed = False
        self.failsafe = False
        self.last_cmd_time_usec = -1
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.streams: dict[tuple, int] = {}  # signing: (link, sys, comp) -> last timestamp
        self._reported_bad = 0
        self.running = True
        self.conv = self.tel.convert(self.X[0].tolist())
        self._rxd = M.MAVLink(None, self.sysid, self.compid)  # decoder; signatures: ours
        self._sub = 0
        self._next_report = 0.0
        self._next_resolve = 0.0
        self.rt_next = math.inf
        self.last_cmd_wall = self.last_emit_wall = time.monotonic()

    # ----------------------------------------------------------------------------------
    # set-up
    # ----------------------------------------------------------------------------------

    def _set_rates(self, ctrl: float, phys: float) -> None:
        ctrl, phys = float(ctrl), float(phys)
        if not (math.isfinite(ctrl) and math.isfinite(phys) and 0 < ctrl <= phys):
            raise ValueError(f"need 0 < control rate <= physics rate, got {ctrl}, {phys}")
        ratio = phys / ctrl
        period = 1e6 / ctrl
        if abs(ratio - round(ratio)) > 1e-9 or abs(period - round(period)) > 1e-6:
            raise ValueError("physics rate must be a multiple of the control rate and the "
                             f"control period a whole number of microseconds ({ctrl}, {phys})")
        self.ctrl_rate, self.phys_rate = ctrl, phys
        self.nsub = int(round(ratio))
        self.period_us = int(round(period))
        self.dt = 1.0 / phys
        for link in self.links:
            link.period_us = self.period_us
            for sid, iv in (STEP_STREAMS if link.name == "offboard" else GCS_STEP_STREAMS).items():
                if iv is None:
                    if link.interval.get(sid) == link.defaults.get(sid):
                        link.interval[sid] = self.period_us
                    link.defaults[sid] = self.period_us

    def open(self) -> None:
        cfg = self.cfg
        self.links.append(self._make_link("offboard", cfg.bind_host, cfg.local_port,
                                          (cfg.remote_host, cfg.remote_port)
                                          if cfg.remote_port else None, STEP_STREAMS, 0))
        if cfg.gcs:
            self.links.append(self._make_link("gcs", cfg.bind_host, cfg.gcs_local_port,
                                              (cfg.gcs_remote_host, cfg.gcs_remote_port),
                                              GCS_STEP_STREAMS, 1))
        # compile (or load from numba's cache) the physics before reporting ready
        advance(self.X.copy(), self.motor.copy(), self.cmd.copy(), self._packed(),
                self.frozen.copy(), 0)
        self.poller = select.poll()
        self.by_fd = {}
        for link in self.links:
            self.poller.register(link.sock.fileno(), select.POLLIN)
            self.by_fd[link.sock.fileno()] = link

    def _make_link(self, name, host, port, peer, streams, link_id) -> Link:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((host, port))
        s.setblocking(False)
        link = Link(name, s, self.sysid, self.compid, None, streams, self.period_us,
                    link_id, self.key)
        if peer is not None:
            link.resolve_in_background(peer[0], int(peer[1]), RESOLVE_FIRST_WAIT_S)
            if link.unresolved:
                log.warning("%s link: %s does not resolve yet; looking it up every %g s, "
                            "answering any peer that writes meanwhile", name, peer[0],
                            RESOLVE_RETRY_S)
        return link

    def close(self) -> None:
        for link in self.links:
            try:
                link.sock.close()
            except OSError:  # pragma: no cover
                pass

    def ready_line(self) -> str:
        parts = [f"quadswarm-airframe ready instance={self.cfg.instance}",
                 f"sysid={self.sysid}", f"compid={self.compid}"]
        for link in self.links:
            h, p = link.sock.getsockname()
            peer = f"{link.default_peer[0]}:{link.default_peer[1]}" if link.default_peer else "-"
            key = "local" if link.name == "offboard" else "gcs_local"
            rkey = "remote" if link.name == "offboard" else "gcs_remote"
            parts += [f"{key}={h}:{p}", f"{rkey}={peer}"]
        parts += [f"lockstep={int(self.lockstep)}", f"signing={int(self.key is not None)}",
                  f"sched={self.sched}", f"spin_us={self.spin_s * 1e6:g}"]
        return " ".join(parts)

    # ----------------------------------------------------------------------------------
    # status
    # ----------------------------------------------------------------------------------

    @property
    def system_status(self) -> int:
        if self.crashed or self.failsafe:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n
        if name in RX_DROP_COUNTERS:
            self.counters["QS_RX_BAD"] += n

    def statustext(self, severity: int, text: str) -> None:
        msg = pm.statustext(severity, text)
        for link in self.links:
            link.send(msg)

    def hover_thrust(self) -> float:
        f = 0.25 * float(self.mass[0]) * self.g
        return f if self.reversible else min(self.fmax, max(self.fmin, f))

    # ----------------------------------------------------------------------------------
    # telemetry
    # ----------------------------------------------------------------------------------

    def _specific_force(self) -> tuple[float, float, float]:
        if self.started and not self.crashed:
            m = self.motor[0]
            return 0.0, 0.0, float(m[0] + m[1] + m[2] + m[3]) / float(self.mass[0])
        # held still (before start) or resting on the ground: the support carries g
        w, x, y, z = self.X[0, 6:10].tolist()
        g = self.g
        return 2 * (x * z - w * y) * g, 2 * (y * z + w * x) * g, (w * w - x * x - y * y + z * z) * g

    def build(self, msgid: int):
        """The message ``msgid`` of the current state (None if not buildable)."""
        t, conv, tel = self.t_us, self.conv, self.tel
        if msgid == M.MAVLINK_MSG_ID_ODOMETRY:
            return tel.odometry(t, conv)
        if msgid == M.MAVLINK_MSG_ID_ATTITUDE:
            return tel.attitude(t, conv)
        if msgid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return tel.attitude_quaternion(t, conv)
        if msgid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return tel.local_position_ned(t, conv)
        if msgid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return tel.global_position_int(t, conv)
        if msgid == M.MAVLINK_MSG_ID_HIGHRES_IMU:
            sa, sg = self.imu_std
            if sa > 0.0 or sg > 0.0:
                nz = self.rng.standard_normal(6).tolist()
                return tel.highres_imu(t, conv, self._specific_force(),
                                       [sa * v for v in nz[:3]], [sg * v for v in nz[3:]])
            return tel.highres_imu(t, conv, self._specific_force())
        if msgid == M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            return tel.actuator_output_status(t, self.motor[0].tolist())
        if msgid == M.MAVLINK_MSG_ID_HOME_POSITION:
            return tel.home_position(t)
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return pm.heartbeat(self.armed, self.system_status)
        if msgid == M.MAVLINK_MSG_ID_SYS_STATUS:
            return pm.sys_status(self.counters["QS_RX_OK"], self.counters["QS_RX_BAD"],
                                 self.counters["QS_TX_RESEND"], 0)
        if msgid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return pm.system_time(t)
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return pm.autopilot_version(self.sysid)
        return None

    def emit_step(self) -> None:
        """Telemetry of the current step: every step stream due at ``t_us``."""
        self.conv = self.tel.convert(self.X[0].tolist())
        t = self.t_us
        built = {}
        odo = None
        for link in self.links:
            interval, due = link.interval, link.due
            for sid in STEP_STREAMS:
                iv = interval[sid]
                if iv < 0 or t < due[sid]:
                    continue
                nxt = due[sid] + max(iv, 1)
                due[sid] = nxt if nxt > t else t + max(iv, 1)
                if sid == _ODO_ID:
                    if odo is None:
                        odo = odometry_payload(t, self.conv)
                    link.send_frame(_ODO_ID, _ODO_EXTRA, odo)
                    continue
                msg = built.get(sid)
                if msg is None:
                    msg = built[sid] = self.build(sid)
                link.send(msg)

    def _start_clock(self) -> None:
        if self.started:
            return
        self.started = True
        now = time.monotonic()
        self.rt_next = now + self.dt
        self.last_cmd_wall = now
        self.last_emit_wall = now
        for link in self.links:
            for sid in STEP_STREAMS:
                link.due[sid] = self.t_us
        log.info("clock started at t=%.3f s (%s)", self.t_us / 1e6,
                 "lockstep" if self.lockstep else "real time")

    def _idle_tick(self, now: float) -> None:
        """Before the clock starts: the initial state's streams on the wall clock."""
        self.conv = self.tel.convert(self.X[0].tolist())
        now_us = int(now * 1e6)
        built = {}
        for link in self.links:
            for sid in STEP_STREAMS:
                iv = link.interval[sid]
                if iv < 0:
                    continue
                iv = max(iv, int(self.resend_s * 1e6))
                wkey = ("idle", sid)
                if now_us < link.due.get(wkey, 0):
                    continue
                link.due[wkey] = now_us + iv
                msg = built.get(sid)
                if msg is None:
                    msg = built[sid] = self.build(sid)
                link.send(msg)

    def _wall_tick(self, now: float) -> None:
        now_us = int(now * 1e6)
        for link in self.links:
            for sid in WALL_STREAMS:
                iv = link.interval[sid]
                if iv < 0 or now_us < link.due[sid]:
                    continue
                link.due[sid] = now_us + iv
                link.send(self.build(sid))

    # ----------------------------------------------------------------------------------
    # physics
    # ----------------------------------------------------------------------------------

    def _packed(self) -> np.ndarray:
        """The parameter vector of :func:`advance` (rebuilt when a parameter changes)."""
        self.P = np.concatenate([[self.dt, self.g, self.mass[0], self.L[0], self.E[0],
                                  self.tau[0]], self.J[0].ravel(), self.Jinv[0].ravel()])
        return self.P

    def physics(self, nsub: int) -> None:
        if self.crashed:
            self.cmd[0, :] = 0.0
        hit = advance(self.X, self.motor, self.cmd, self.P, self.frozen, nsub)
        if hit:
            self._crash()

    def _crash(self) -> None:
        self.crashed = True
        self.armed = False
        self.failsafe = False
        x = self.X[0]
        x[2] = 0.0
        x[3:6] = 0.0
        x[10:13] = 0.0
        self.motor[:] = 0.0
        self.cmd[:] = 0.0
        text = f"crash: ground contact at t={self.t_us / 1e6:.3f} s"
        log.error(text)
        self.statustext(M.MAV_SEVERITY_CRITICAL, text)

    def step_lockstep(self) -> None:
        self.physics(self.nsub)
        self.k += 1
        self.t_us = self.k * self.period_us
        self.emit_step()
        self.last_emit_wall = time.monotonic()

    # ----------------------------------------------------------------------------------
    # input
    # ----------------------------------------------------------------------------------

    def on_datagram(self, link: Link, data: bytes, addr) -> None:
        if self.key is None:
            t = fast_hil_actuator_controls(data)  # the per-step command, quickly
            if t is not None:
                link.add_peer(addr, time.monotonic())
                if self.on_actuators(t):
                    self.count("QS_RX_OK")
                return
        for item in scan_frames(data):
            if not isinstance(item, Frame):
                self.count(_JUNK[item.kind])
                continue
            frame, msgid, signed = item.data, item.msgid, item.signed
            v2 = frame[0] == 0xFD
            src_sys, src_comp = item.sysid, item.compid
            if self.key is not None and not self._signature_ok(frame, signed, src_sys, src_comp):
                continue
            link.add_peer(addr, time.monotonic())
            if msgid == _HIL_ID:
                hdr = 10 if v2 else 6
                payload = frame[hdr:hdr + frame[1]]
                if len(payload) < _HIL_SIZE:
                    payload = payload + bytes(_HIL_SIZE - len(payload))
                ok = self.on_actuators(_HIL_UNPACK.unpack(payload[:_HIL_SIZE]))
            else:
                try:
                    msg = self._rxd.decode(bytearray(frame))
                except Exception:  # pymavlink refuses what the scan accepted: a bad frame
                    self.count("QS_RX_CRC")
                    continue
                ok = self.on_message(link, msg, src_sys, src_comp)
            if ok:
                self.count("QS_RX_OK")

    def _signature_ok(self, frame: bytes, signed: bool, sysid: int, compid: int) -> bool:
        if not signed:
            self.count("QS_RX_UNSIGNED")
            return False
        if not verify_signature(self.key, frame):
            self.count("QS_RX_BADSIG")
            return False
        link_id, ts = signature_fields(frame)
        sk = (link_id, sysid, compid)
        last = self.streams.get(sk)
        if last is None:
            if ts + 6_000_000 < signing_timestamp():  # a new stream more than 60 s old
                self.count("QS_RX_REPLAY")
                return False
            if len(self.streams) >= MAX_STREAMS:
                self.streams.pop(next(iter(self.streams)))
        elif ts <= last:
            self.count("QS_RX_REPLAY")
            return False
        self.streams[sk] = ts
        return True

    def on_actuators(self, t: tuple) -> bool:
        time_usec, mode = t[0], t[18]  # t[1] = flags: bit 0 lockstep (informative)
        thrusts = pm.decode_controls(t[2:18], self.fmax, self.reversible, self.motor_map)
        if thrusts is None:
            self.count("QS_RX_RANGE")
            return False
        if self.lockstep:
            if time_usec != self.t_us:
                self.count("QS_RX_STALE")
                return False
        elif time_usec < self.last_cmd_time_usec:
            self.count("QS_RX_STALE")
            return False
        self.last_cmd_time_usec = time_usec
        c = self.cmd[0]
        if self.armed and (mode & pm.MODE_ARMED) and not self.crashed:
            if self.reversible:
                c[0], c[1], c[2], c[3] = thrusts
            else:
                lo, hi = self.fmin, self.fmax
                f0, f1, f2, f3 = thrusts
                c[0] = min(hi, max(lo, f0))
                c[1] = min(hi, max(lo, f1))
                c[2] = min(hi, max(lo, f2))
                c[3] = min(hi, max(lo, f3))
        else:
            c[:] = 0.0
        self._start_clock()
        if self.lockstep:
            self.step_lockstep()
        else:
            self.last_cmd_wall = time.monotonic()
            if self.failsafe:
                self.failsafe = False
                log.warning("failsafe cleared at t=%.3f s: commands resumed", self.t_us / 1e6)
                self.statustext(M.MAV_SEVERITY_NOTICE, "failsafe cleared: commands resumed")
        return True

    def _target_ok(self, msg) -> bool:
        ts, tc = msg.target_system, msg.target_component
        return ts in (0, self.sysid) and tc in (0, self.compid)

    def on_message(self, link: Link, msg, src_sys: int, src_comp: int) -> bool:
        mid = msg.get_msgId()
        if mid in _TARGETED and not self._target_ok(msg):
            self.count("QS_RX_TARGET")
            return False
        if mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
            self.on_command(link, msg, src_sys, src_comp)
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for i in range(len(PARAMS)):
                link.send(self.param_value(i))
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            i = msg.param_index if msg.param_index >= 0 else PARAM_INDEX.get(msg.param_id, -1)
            if 0 <= i < len(PARAMS):
                link.send(self.param_value(i))
        elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
            i = PARAM_INDEX.get(msg.param_id, -1)
            if i < 0:
                self.count("QS_RX_UNHANDLED")
                return True
            ok = self.param_set(PARAMS[i], float(msg.param_value))
            link.send(self.param_value(i))
            return ok
        else:
            self.count("QS_RX_UNHANDLED")
        return True

    def ack(self, link: Link, command: int, result: int, src_sys: int, src_comp: int) -> None:
        link.send(M.MAVLink_command_ack_message(command, result, 0, 0, src_sys, src_comp))

    def on_command(self, link: Link, msg, src_sys: int, src_comp: int) -> None:
        c = msg.command
        p1, p2 = msg.param1, msg.param2
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p1 == 1.0:
                if self.crashed:
                    result = M.MAV_RESULT_DENIED
                else:
                    self.armed = True
                    self._start_clock()
                    self.last_cmd_wall = time.monotonic()
                    log.info("armed at t=%.3f s", self.t_us / 1e6)
                    result = M.MAV_RESULT_ACCEPTED
            elif p1 == 0.0:
                self.armed = False
                self.cmd[:] = 0.0
                log.info("disarmed at t=%.3f s", self.t_us / 1e6)
                result = M.MAV_RESULT_ACCEPTED
            else:
                self.count("QS_RX_RANGE")
                result = M.MAV_RESULT_DENIED
            self.ack(link, c, result, src_sys, src_comp)
        elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p1) if math.isfinite(p1) else -1
            if mid not in link.interval:
                result = M.MAV_RESULT_UNSUPPORTED
            elif (not math.isfinite(p2) or p2 < -1 or p2 > 2**31 - 1
                  or mid == M.MAVLINK_MSG_ID_HEARTBEAT):
                self.count("QS_RX_RANGE")
                result = M.MAV_RESULT_DENIED
            else:
                iv = int(p2)
                link.interval[mid] = link.defaults[mid] if iv == 0 else iv
                if mid in STEP_STREAMS:
                    link.due[mid] = min(link.due[mid], self.t_us)
                result = M.MAV_RESULT_ACCEPTED
            self.ack(link, c, result, src_sys, src_comp)
        elif c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p1) if math.isfinite(p1) else -1
            if mid in link.interval:
                self.ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp)
                link.send(M.MAVLink_message_interval_message(mid, link.interval[mid]))
            else:
                self.ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)
        elif c in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION if c != M.MAV_CMD_REQUEST_MESSAGE else (
                int(p1) if math.isfinite(p1) else -1)
            if mid in REQUESTABLE:
                self.ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp)
                self.conv = self.tel.convert(self.X[0].tolist())
                link.send(self.build(mid))
            else:
                self.ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)
        else:
            self.count("QS_RX_UNHANDLED")
            self.ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp)

    # ----------------------------------------------------------------------------------
    # parameters
    # ----------------------------------------------------------------------------------

    def param_get(self, name: str) -> float:
        J = self.J[0]
        v = {
            "QS_MASS": self.mass[0], "QS_IXX": J[0, 0], "QS_IYY": J[1, 1], "QS_IZZ": J[2, 2],
            "QS_IXY": J[0, 1], "QS_IXZ": J[0, 2], "QS_IYZ": J[1, 2], "QS_ARM_L": self.L[0],
            "QS_YAW_E": self.E[0], "QS_FMAX": self.fmax, "QS_FMIN": self.fmin,
            "QS_REVERSIBLE": int(self.reversible), "QS_MOTOR_TAU": self.tau[0],
            "QS_CTRL_RATE": self.ctrl_rate, "QS_PHYS_RATE": self.phys_rate, "QS_GRAVITY": self.g,
            "QS_LOCKSTEP": int(self.lockstep), "QS_FS_TIMEOUT": self.fs_timeout,
            "QS_FS_ACTION": self.fs_action, "QS_RESEND_MS": self.resend_s * 1000.0,
            "QS_IMU_ACC_STD": self.imu_std[0], "QS_IMU_GYR_STD": self.imu_std[1],
            "QS_SIGNING": int(self.key is not None), "QS_STEP": self.k,
            "QS_CRASHED": int(self.crashed),
        }.get(name)
        if v is None:
            v = self.counters[name]
        return float(v)

    def param_value(self, i: int):
        p = PARAMS[i]
        return M.MAVLink_param_value_message(param_id_bytes(p.name), self.param_get(p.name),
                                             p.mav_type, len(PARAMS), i)

    def param_set(self, p: ParamDef, v: float) -> bool:
        ok = p.writable and math.isfinite(v) and self._apply_param(p.name, v)
        self._packed()
        if not ok:
            self.count("QS_RX_RANGE")
            why = "read-only" if not p.writable else "rejected"
            self.statustext(M.MAV_SEVERITY_WARNING, f"{p.name} {why}: {v:g}")
            log.warning("param %s %s: %r", p.name, why, v)
        else:
            log.info("param %s = %r", p.name, v)
        return ok

    def _apply_param(self, name: str, v: float) -> bool:
        if name == "QS_MASS":
            if v <= 0:
                return False
            self.mass[0] = v
        elif name in ("QS_IXX", "QS_IYY", "QS_IZZ", "QS_IXY", "QS_IXZ", "QS_IYZ"):
            J = self.J[0].copy()
            i, j = {"QS_IXX": (0, 0), "QS_IYY": (1, 1), "QS_IZZ": (2, 2), "QS_IXY": (0, 1),
                    "QS_IXZ": (0, 2), "QS_IYZ": (1, 2)}[name]
            J[i, j] = J[j, i] = v
            if np.min(np.linalg.eigvalsh(J)) <= 0:
                return False
            self.J[0] = J
            self.Jinv[0] = np.linalg.inv(J)
        elif name == "QS_ARM_L":
            if v <= 0:
                return False
            self.L[0] = v
        elif name == "QS_YAW_E":
            self.E[0] = v
        elif name == "QS_FMAX":
            if v <= 0 or v <= self.fmin:
                return False
            self.fmax = v
        elif name == "QS_FMIN":
            if v >= self.fmax:
                return False
            self.fmin = v
        elif name == "QS_REVERSIBLE":
            if v not in (0.0, 1.0):
                return False
            self.reversible = v == 1.0
        elif name == "QS_MOTOR_TAU":
            if v < 0:
                return False
            self.tau[0] = v
        elif name in ("QS_CTRL_RATE", "QS_PHYS_RATE"):
            if self.started:
                return False
            ctrl = v if name == "QS_CTRL_RATE" else self.ctrl_rate
            phys = v if name == "QS_PHYS_RATE" else self.phys_rate
            try:
                self._set_rates(ctrl, phys)
            except ValueError:
                return False
        elif name == "QS_FS_TIMEOUT":
            if v <= 0:
                return False
            self.fs_timeout = v
        elif name == "QS_FS_ACTION":
            if v not in (0.0, 1.0):
                return False
            self.fs_action = int(v)
        elif name == "QS_RESEND_MS":
            if v < 1:
                return False
            self.resend_s = v / 1000.0
        elif name == "QS_IMU_ACC_STD":
            if v < 0:
                return False
            self.imu_std[0] = v
        elif name == "QS_IMU_GYR_STD":
            if v < 0:
                return False
            self.imu_std[1] = v
        else:
            return False
        return True

    # ----------------------------------------------------------------------------------
    # event loop
    # ----------------------------------------------------------------------------------

    def _timers(self, now: float) -> float:
        """Run the wall-clock duties; return the next monotonic deadline."""
        self._wall_tick(now)
        nxt = now + 0.25
        if not self.started:
            self._idle_tick(now)
            nxt = min(nxt, now + self.resend_s)
        elif self.lockstep:
            due = self.last_emit_wall + self.resend_s
            if now >= due:
                self.count("QS_TX_RESEND")
                self.last_emit_wall = now
                for link in self.links:
                    if link.interval[M.MAVLINK_MSG_ID_ODOMETRY] >= 0:
                        link.send(self.tel.odometry(self.t_us, self.conv))
                due = now + self.resend_s
            nxt = min(nxt, due)
        else:
            if (self.armed and not self.failsafe and not self.crashed
                    and now - self.last_cmd_wall > self.fs_timeout):
                self._enter_failsafe(now)
            if self.armed and not self.failsafe:
                nxt = min(nxt, self.last_cmd_wall + self.fs_timeout + 1e-4)
        if now >= self._next_report:
            self._next_report = now + self.cfg.report_s
            bad = self.counters["QS_RX_BAD"]
            if bad != self._reported_bad:
                text = f"rx dropped {bad} (+{bad - self._reported_bad}), see QS_RX_*"
                self.statustext(M.MAV_SEVERITY_WARNING, text)
                log.warning("%s: %s", text, {k: v for k, v in self.counters.items() if v})
                self._reported_bad = bad
            for link in self.links:
                link.expire_peers(now)
        if now >= self._next_resolve:
            self._next_resolve = now + RESOLVE_RETRY_S
            for link in self.links:
                link.install_resolved()
        nxt = min(nxt, self._next_report)
        if any(link.unresolved for link in self.links):
            nxt = min(nxt, self._next_resolve)
        # next wall stream
        now_us = int(now * 1e6)
        for link in self.links:
            for sid in WALL_STREAMS:
                if link.interval[sid] >= 0:
                    nxt = min(nxt, now + max(0, link.due[sid] - now_us) / 1e6)
        return nxt

    def _enter_failsafe(self, now: float) -> None:
        self.failsafe = True
        self.count("QS_FS_COUNT")
        f = self.hover_thrust() if self.fs_action == 1 else 0.0
        self.cmd[0, :] = f
        action = "hover thrust" if self.fs_action == 1 else "motors cut"
        text = f"failsafe: no command {now - self.last_cmd_wall:.2f}s, {action}"
        log.error("%s at t=%.3f s", text, self.t_us / 1e6)
        self.statustext(M.MAV_SEVERITY_CRITICAL, text)
        for link in self.links:  # status change at once, not at the next heartbeat
            link.send(self.build(M.MAVLINK_MSG_ID_HEARTBEAT))

    def _read(self, link: Link) -> bool:
        """Handle one datagram of ``link`` if there is one."""
        try:
            data, addr = link.sock.recvfrom(8192)
        except OSError:  # BlockingIOError: nothing there
            return False
        try:
            self.on_datagram(link, data, addr)
        except _Shutdown:
            raise
        except Exception:  # a bug must not take the vehicle down: log, count, go on
            log.exception("error handling a datagram from %s", addr)
            self.counters["QS_RX_BAD"] += 1
        return True

    def _drain(self, timeout_s: float) -> None:
        ms = max(0, int(math.ceil(timeout_s * 1000.0)))
        got = False
        for fd, _ in self.poller.poll(ms):
            link = self.by_fd[fd]
            for _ in range(64):
                if not self._read(link):
                    break
                got = True
        if got and self.spin_s > 0.0 and self.lockstep:
            # lockstep: polling for the next command skips the wake-up of a blocking wait,
            # for us and for the ground's send (tens of us each on a VM); yielding between
            # polls hands the CPU to any process that has work (costs CPU while spinning)
            link = self.links[0]
            end = time.perf_counter() + self.spin_s
            while time.perf_counter() < end:
                if self._read(link):
                    end = time.perf_counter() + self.spin_s
                else:
                    _yield()

    def run(self) -> None:
        self._next_report = time.monotonic() + self.cfg.report_s
        deadline = 0.0
        while self.running:
            now = time.monotonic()
            if self.started and not self.lockstep:
                n = 0
                while now >= self.rt_next and n < 10 * self.nsub:
                    self.physics(1)
                    self.rt_next += self.dt
                    self._sub += 1
                    n += 1
                    if self._sub >= self.nsub:
                        self._sub = 0
                        self.k += 1
                        self.t_us = self.k * self.period_us
                        self.emit_step()
                if now - self.rt_next > 0.1:  # fell far behind (machine stalled): resync
                    self.rt_next = now + self.dt
            if self.lockstep and self.started:
                deadline = min(deadline, self.last_emit_wall + self.resend_s)
            if now >= deadline or not self.lockstep:
                deadline = self._timers(now)
            nxt = deadline
            if self.started and not self.lockstep:
                nxt = min(nxt, self.rt_next)
            wait = nxt - time.monotonic()
            if self.lockstep:
                # nothing to pace: wake on the next command at once (a blind sleep before a
                # wall-clock duty would hold the whole swarm's step up)
                self._drain(max(0.0, wait))
            elif wait > 0.002:
                self._drain(wait - 0.0015)
            elif wait > 0:
                time.sleep(wait)  # real-time pacing: poll()'s milliseconds are too coarse
                self._drain(0)
            else:
                self._drain(0)

    def summary(self) -> str:
        c = {k: v for k, v in self.counters.items() if v}
        return (f"airframe sysid={self.sysid} stopped at t={self.t_us / 1e6:.3f} s, step {self.k}, "
                f"crashed={self.crashed}, counters {c}")


# --------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------

def _floats(n: int):
    def parse(text: str) -> list[float]:
        vals = [float(v) for v in text.split(",")]
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            raise argparse.ArgumentTypeError(f"expected {n} comma-separated finite numbers")
        return vals
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--instance", type=int, default=0, help="instance I: sysid I+1, PX4 ports")
    p.add_argument("--scenario", default="hover", help="scenario name or TOML path")
    p.add_argument("--aircraft", type=int, default=None,
                   help="aircraft of the scenario, 1-based (default I+1)")
    p.add_argument("--sysid", type=int, default=None, help="MAVLink system id (default I+1)")
    p.add_argument("--ground-host", default=ports.DEFAULT_GROUND_HOST,
                   help="host of the ground agent (telemetry target)")
    p.add_argument("--bind-host", default=ports.DEFAULT_BIND_HOST)
    p.add_argument("--local-port", type=int, default=None, help="0: any free port")
    p.add_argument("--remote-port", type=int, default=None, help="0: no default remote")
    p.add_argument("--base-port", type=int, default=None,
                   help=f"remote B+I, local B+{ports.BASE_LOCAL_OFFSET}+I for every instance")
    p.add_argument("--gcs", action="store_true", help="also a GCS link 18570+I -> 14550")
    p.add_argument("--gcs-host", default=ports.DEFAULT_GROUND_HOST)
    p.add_argument("--gcs-local-port", type=int, default=None)
    p.add_argument("--gcs-remote-port", type=int, default=None)
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing (no lockstep)")
    p.add_argument("--signing-key-file", default=None,
                   help="32-byte signing key (raw, hex or base64); also "
                        f"${SIGNING_KEY_FILE_ENV} or ${SIGNING_KEY_ENV}")
    p.add_argument("--home", type=_floats(3), default=None, metavar="LAT,LON,ALT")
    p.add_argument("--motor-map", default=None, metavar="A,B,C,D",
                   help="control channel of paper rotors 1..4 (default 0,1,2,3)")
    p.add_argument("--fs-timeout", type=float, default=0.5, metavar="S")
    p.add_argument("--fs-action", choices=["cut", "hover"], default="hover")
    p.add_argument("--resend-ms", type=float, default=20.0)
    p.add_argument("--imu-noise", type=_floats(2), default=None, metavar="ACC_STD,GYRO_STD")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--spin-us", type=float, default=0.0,
                   help="lockstep: busy-poll (yielding the CPU) this long for the next command "
                        "after each step (faster lockstep, CPU kept busy; 0: always block)")
    p.add_argument("--sched", choices=SCHED_CHOICES, default="auto",
                   help="CPU scheduling policy (Linux): auto = batch in lockstep, normal in "
                        "real time (see set_scheduling)")
    p.add_argument("--report-s", type=float, default=STATUS_REPORT_S,
                   help="period of the dropped-input STATUSTEXT")
    g = p.add_argument_group("explicit parameters (override the scenario's)")
    g.add_argument("--mass", type=float)
    g.add_argument("--inertia", type=_floats(3), metavar="IXX,IYY,IZZ")
    g.add_argument("--arm-length", type=float)
    g.add_argument("--yaw-coefficient", type=float)
    g.add_argument("--fmax", type=float)
    g.add_argument("--fmin", type=float)
    g.add_argument("--reversible", type=int, choices=[0, 1], default=None)
    g.add_argument("--motor-tau", type=float)
    g.add_argument("--position", type=_floats(3), metavar="X,Y,Z", help="paper frame, m")
    g.add_argument("--euler-deg", type=_floats(3), metavar="ROLL,PITCH,YAW", help="paper (5)")
    g.add_argument("--physics-rate", type=float)
    g.add_argument("--control-rate", type=float)
    g.add_argument("--gravity", type=float)
    p.add_argument("--quiet", action="store_true", help="log errors only")
    p.add_argument("--log-file", default=None, help="also log to this file")


def config_from_args(a: argparse.Namespace) -> AirframeConfig:
    from ground.scenario.loader import load_scenario
    from sitl.model.quaternion import quat_from_euler

    if not (math.isfinite(a.spin_us) and a.spin_us >= 0.0):
        raise ValueError(f"--spin-us {a.spin_us}: need a finite number >= 0")
    s = load_scenario(a.scenario)
    # aircraft I + 1 of the scenario; a one-aircraft scenario serves every instance
    idx = (a.aircraft - 1) if a.aircraft is not None else (
        0 if s.n_aircraft == 1 else a.instance)
    if not 0 <= idx < s.n_aircraft:
        raise SystemExit(f"quadswarm airframe: scenario {s.name} has {s.n_aircraft} aircraft; "
                         f"give --aircraft 1..{s.n_aircraft} for instance {a.instance}")
    af, init = s.airframes[idx], s.initial[idx]
    plan = ports.PortPlan(base_port=a.base_port)
    x0 = np.concatenate([init.position_m, init.velocity_m_s, init.quaternion,
                         init.body_rate_rad_s]).astype(float)
    if a.position is not None:
        x0[0:3] = a.position
    if a.euler_deg is not None:
        r = np.radians(a.euler_deg)
        x0[6:10] = quat_from_euler(r[0], r[1], r[2])
    inertia = np.array(af.inertia_kg_m2, dtype=float)
    if a.inertia is not None:
        inertia = np.diag(a.inertia)
    reversible = af.model == "ideal" if a.reversible is None else bool(a.reversible)
    key = load_signing_key(a.signing_key_file)
    noise = a.imu_noise or (0.0, 0.0)
    cfg = AirframeConfig(
        instance=a.instance,
        sysid=a.sysid if a.sysid is not None else ports.system_id(a.instance),
        bind_host=a.bind_host,
        local_port=a.local_port if a.local_port is not None else plan.offboard_local(a.instance),
        remote_host=a.ground_host,
        remote_port=(a.remote_port if a.remote_port is not None
                     else plan.offboard_remote(a.instance)),
        gcs=a.gcs, gcs_remote_host=a.gcs_host,
        gcs_local_port=(a.gcs_local_port if a.gcs_local_port is not None
                        else plan.gcs_local(a.instance)),
        gcs_remote_port=(a.gcs_remote_port if a.gcs_remote_port is not None
                         else plan.gcs_remote(a.instance)),
        lockstep=not a.realtime,
        mass=a.mass if a.mass is not None else af.mass_kg,
        inertia=inertia,
        arm_length=a.arm_length if a.arm_length is not None else af.arm_length_m,
        yaw_coefficient=(a.yaw_coefficient if a.yaw_coefficient is not None
                         else af.yaw_coefficient_m),
        fmax=a.fmax if a.fmax is not None else af.rotor_thrust_max_n,
        fmin=a.fmin if a.fmin is not None else af.rotor_thrust_min_n,
        reversible=reversible,
        motor_tau=(a.motor_tau if a.motor_tau is not None
                   else (0.0 if af.model == "ideal" else af.motor_time_constant_s)),
        g=a.gravity if a.gravity is not None else s.g,
        physics_rate_hz=a.physics_rate if a.physics_rate is not None else s.physics_rate_hz,
        control_rate_hz=a.control_rate if a.control_rate is not None else s.control_rate_hz,
        initial_state=x0,
        home=tuple(a.home) if a.home is not None else pm.DEFAULT_HOME,
        fs_timeout_s=a.fs_timeout,
        fs_action=1 if a.fs_action == "hover" else 0,
        resend_ms=a.resend_ms,
        imu_acc_std=noise[0], imu_gyro_std=noise[1], seed=a.seed,
        motor_map=pm.parse_motor_map(a.motor_map),
        signing_key=key,
        report_s=a.report_s,
        spin_us=a.spin_us,
        sched=a.sched,
        label=f"{s.name}[{idx + 1}]",
    )
    return cfg


def _setup_logging(quiet: bool, log_file: str | None) -> None:
    fmt = logging.Formatter("%(asctime)s airframe %(levelname)s %(message)s")
    log.handlers.clear()
    log.setLevel(logging.INFO)
    log.propagate = False
    h = logging.StreamHandler(sys.stderr)
    h.setLevel(logging.ERROR if quiet else logging.INFO)
    h.setFormatter(fmt)
    log.addHandler(h)
    if log_file:
        fh = logging.FileHandler(log_file)
        fh.setFormatter(fmt)
        log.addHandler(fh)


SCHED_CHOICES = ("auto", "batch", "normal")


def set_scheduling(policy: str, lockstep: bool) -> str:
    """Put this process under the CPU scheduling ``policy`` ("auto": "batch" in lockstep,
    "normal" in real time); the policy in force ("normal" where it cannot be set).

    A lockstep airframe has no wall-clock duty, and the ground sends its command to every
    airframe of the swarm in a row: a woken SCHED_NORMAL airframe preempts the ground
    between those sends and holds the whole swarm's step up, a SCHED_BATCH one does not
    preempt on wake-up (it takes the idle core or waits until the ground blocks). Real-time
    pacing needs prompt wake-ups, so it keeps the normal policy. Unprivileged on Linux.
    """
    if policy not in SCHED_CHOICES:
        raise ValueError(f"scheduling policy {policy!r}: not one of {', '.join(SCHED_CHOICES)}")
    if policy == "auto":
        policy = "batch" if lockstep else "normal"
    setter = getattr(os, "sched_setscheduler", None)
    if setter is None:
        return "normal"
    want = os.SCHED_BATCH if policy == "batch" else os.SCHED_OTHER
    try:
        setter(0, want, os.sched_param(0))
    except OSError as exc:
        log.warning("scheduling policy %s not set: %s", policy, exc)
        return "normal" if os.sched_getscheduler(0) == os.SCHED_OTHER else "other"
    return policy


def run(cfg: AirframeConfig) -> int:
    """Open the sockets, print the ready line, run until SIGINT/SIGTERM."""
    af = Airframe(cfg)
    af.open()
    af.sched = set_scheduling(cfg.sched, cfg.lockstep)

    def stop(signum, frame):
        raise _Shutdown()

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(af.ready_line(), flush=True)
        log.info("%s (%s)", af.ready_line(), cfg.label)
        af.run()
    except _Shutdown:
        pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        af.close()
        log.info("%s", af.summary())
    return 0


def run_from_args(a: argparse.Namespace) -> int:
    _setup_logging(a.quiet, a.log_file)
    try:
        cfg = config_from_args(a)
    except (ValueError, SigningKeyError, OSError) as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2
    try:
        return run(cfg)
    except OSError as exc:
        print(f"quadswarm airframe: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="quadswarm airframe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = ["Airframe", "AirframeConfig", "Link", "advance", "add_arguments", "config_from_args",
           "run", "run_from_args", "main", "set_scheduling"]
