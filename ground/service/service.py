"""The ground coordination service: one agent per aircraft, neighbour states over Zenoh.

``quadswarm ground --scenario FILE [--aircraft I [J ...]]`` runs the agents of the given
instances (default: all) in one process; agents of one swarm can be spread over processes
and hosts, they only meet on Zenoh.

An agent (:class:`Agent`) owns the MAVLink link to its airframe: it listens on UDP
``14540 + I`` (PX4's offboard port; ``protocol.ports``), learns the airframe's address from
its heartbeat, reads the airframe's physical parameters with the parameter protocol (the
controller uses those, not the scenario's, so heterogeneous swarms work), arms it, takes
ODOMETRY as its state (converted from NED/FRD to the paper's frames in ``protocol.frames``)
and answers with HIL_ACTUATOR_CONTROLS. It computes its control from its own state, its own
reference and the neighbour samples that arrived over Zenoh — nothing else; agents in one
process share the Zenoh session, never controller state.

Lockstep (default). Step k of every agent uses the neighbours' step-k data exactly. The
exact derivatives of stage 1 need the neighbours' accelerations and jerks, which depend on
their own stage-1 results, so each step has three rounds on
``quadswarm/<swarm>/aircraft/<id>/state`` (:mod:`ground.control.agent`):

1. every agent publishes its step-k position, velocity, attitude and rates (order 1) as soon
   as its ODOMETRY for step k arrives;
2. with every member's order-1 sample of step k it computes its acceleration and publishes
   it (order 2);
3. with the order-2 samples of its *active* neighbours (chi_ij < b; the others do not enter
   its control at all, Remark 4.2) it computes its jerk and publishes it (order 3);
   with their order-3 samples it computes the command and sends it to the airframe.

An agent publishes rounds 2 and 3 whenever some chi_ij is below b (with a margin for the
last bits of chi's two evaluations), so an agent that considers a pair active never waits
for a sample that is not coming, whatever its neighbour decided. The result equals the
in-process fixed-step run fed the same states; the only differences are the float32 fields
of ODOMETRY and HIL_ACTUATOR_CONTROLS.

The agents of one process go through the rounds together: once every one of them has its
step-k telemetry and the samples a round needs have arrived, one compiled call
(:mod:`ground.control.batch`) computes that round for all of them, each from its own state
and the samples in the step's table (bit for bit the per-agent passes). Samples are decoded
straight into the step's table (``protocol.zenoh_schema.decode_fields``); all commands go
out before the step's records are written.

Real time (``--realtime``). Each agent computes on every telemetry arrival with the newest
neighbour samples, extrapolated to its own time with their derivatives, and publishes one
order-3 sample per step (its acceleration and jerk from that computation). A neighbour
whose samples stop for ``--neighbour-timeout`` (0.5 s) or whose liveliness token goes away
is dropped from the neighbour set with a warning: a departed agent's airframe fails safe on
its own (hover thrust or motor cut), and keeping a stale estimate as an obstacle would move
the swarm's references for an aircraft nobody controls.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground.control.agent import AircraftControl
from ground.control.batch import BatchControl, normalised_controls, round_masks
from ground.control.exact import D_ATT_ERR, S1_GUARD
from ground.output.log import log_columns
from ground.service.bus import SwarmBus, ZenohOptions, add_zenoh_arguments
from ground.sim.metrics import RunStats, collision_distance, summary_from_log
from protocol import frames, ports
from protocol import mavlink as pm
from protocol.framing import fast_odometry, hil_actuator_controls_frame
from protocol.mavlink import M
from protocol.params import param_id_bytes
from protocol.signing import SIGNING_KEY_FILE_ENV, load_signing_key, signing_timestamp
from protocol.zenoh_schema import StateSample, encode_state

log = logging.getLogger("quadswarm.ground")


HEARTBEAT_S = 1.0
QUIET_STREAMS = (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                 M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                 M.MAVLINK_MSG_ID_HIGHRES_IMU, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)


class LinkError(RuntimeError):
    pass


@dataclass
class LinkStats:
    mavlink_rx: int = 0
    mavlink_tx: int = 0
    mavlink_bad: int = 0
    mavlink_ignored: int = 0
    odometry_rx: int = 0
    odometry_skipped: int = 0
    commands_tx: int = 0
    command_resends: int = 0
    airframe: dict = field(default_factory=dict)


_yield = getattr(os, "sched_yield", lambda: time.sleep(0))


class MavlinkLink:
    """The ground side of one airframe's MAVLink 2 link on UDP."""

    def __init__(self, instance: int, bind_host: str, port: int,
                 key: bytes | None = None) -> None:
        self.instance = instance
        self.target_system = ports.system_id(instance)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((bind_host, port))
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, srcSystem=ports.GROUND_SYSTEM_ID,
                             srcComponent=ports.GROUND_COMPONENT_ID)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = (instance % 255) + 1
            self.mav.signing.timestamp = signing_timestamp()
        self.key = key
        self.peer: tuple[str, int] | None = None
        self.stats = LinkStats()

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, msg) -> None:
        if self.peer is None:
            return
        if not isinstance(msg, bytes):
            msg = msg.pack(self.mav)
            self.mav.seq = (self.mav.seq + 1) % 256  # as pymavlink's send() does
        self.sock.sendto(msg, self.peer)
        self.stats.mavlink_tx += 1

    def receive(self) -> list:
        """Every valid MAVLink message waiting on the socket from our airframe."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return out
            if self.key is None:
                odo = fast_odometry(data)  # the per-step message, without pymavlink
                if odo is not None:
                    if odo.sysid != self.target_system:
                        self.stats.mavlink_ignored += 1
                        continue
                    self.peer = addr
                    self.stats.mavlink_rx += 1
                    out.append(odo)
                    continue
            try:
                msgs = self.mav.parse_buffer(data) or []
            except M.MAVError:
                self.stats.mavlink_bad += 1
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.stats.mavlink_bad += 1
                    continue
                if m.get_srcSystem() != self.target_system:
                    self.stats.mavlink_ignored += 1
                    continue
                self.peer = addr
                self.stats.mavlink_rx += 1
                out.append(m)

    def close(self) -> None:
        self.sock.close()


class Agent:
    """One aircraft's agent (module docstring)."""

    def __init__(self, instance: int, scenario, link: MavlinkLink, controller: str,
                 flyable_gains=None) -> None:
        self.instance = instance
        self.aircraft_id = ports.system_id(instance)
        self.scenario = scenario
        self.link = link
        self.controller_name = controller
        self.flyable_gains = flyable_gains
        self.params: dict[str, float] = {}
        self.param_count: int | None = None
        self.control: AircraftControl | None = None
        self.armed = False
        self.ctrl_rate = scenario.control_rate_hz
        # lockstep bookkeeping of the current step
        self.step = -1
        self.time_s = 0.0
        self.time_usec = -1
        self.state: np.ndarray | None = None
        self.acc: np.ndarray | None = None
        self.jerk: np.ndarray | None = None
        self.round = 0  # 1: order-1 published, 2: order-2 published, 3: order-3 published
        self.last_command = None
        self.last_rotors = np.zeros(4)
        self.last_sat = 0
        self.done = False
        self.crashed = False
        self.failsafe = False

    # -- parameters and arming ------------------------------------------------------------
    def on_param_value(self, m) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
        name = name.rstrip("\x00")
        self.params[name] = float(m.param_value)
        self.param_count = m.param_count

    def build_controller(self) -> None:
        p = self.params
        J = np.array([[p["QS_IXX"], p["QS_IXY"], p["QS_IXZ"]],
                      [p["QS_IXY"], p["QS_IYY"], p["QS_IYZ"]],
                      [p["QS_IXZ"], p["QS_IYZ"], p["QS_IZZ"]]])
        reversible = bool(int(p["QS_REVERSIBLE"]))
        f_max = p["QS_FMAX"]
        f_min = -f_max if reversible else p["QS_FMIN"]
        if reversible and self.controller_name == "flyable":
            f_min = 0.0  # the flyable allocation keeps rotors pushing
        self.control = AircraftControl(
            p["QS_MASS"], J, p["QS_ARM_L"], p["QS_YAW_E"], f_min, f_max,
            p.get("QS_GRAVITY", self.scenario.g), self.scenario.gains,
            controller=self.controller_name, flyable=self.flyable_gains)
        self.ctrl_rate = p.get("QS_CTRL_RATE", self.scenario.control_rate_hz)
        self.period_us = int(round(1e6 / self.ctrl_rate))  # the airframe's step, as it rounds
        self.f_max = f_max
        self.reversible = reversible

    def controls_message(self, rotors: np.ndarray) -> bytes:
        """The HIL_ACTUATOR_CONTROLS frame answering the current step (rotor k -> channel
        k - 1, PX4's convention and the airframe's default motor map)."""
        ctl, _ = normalised_controls(rotors[None, :], np.array([self.f_max]),
                                     np.array([self.reversible]))
        return self.controls_frame(ctl[0].tolist())

    def controls_frame(self, controls: list[float]) -> bytes:
        """The frame of normalised controls (:func:`ground.control.batch.normalised_controls`)."""
        return hil_actuator_controls_frame(self.link.mav, self.time_usec, controls,
                                              pm.MODE_ARMED if self.armed else 0,
                                              pm.FLAG_LOCKSTEP)


def _sample_from(agent: Agent, order: int) -> bytes:
    """The agent's state payload of the current step (protocol.zenoh_schema)."""
    return encode_state(agent.aircraft_id, agent.step, agent.time_s, order,
                        (1 if agent.armed else 0) | (4 if agent.crashed else 0),
                        agent.state, agent.acc, agent.jerk)


class GroundService:
    """All agents of this process, one event loop (module docstring)."""

    def __init__(self, scenario, instances: list[int], *, swarm: str, zenoh: ZenohOptions,
                 realtime: bool = False, bind_host: str = "0.0.0.0",
                 port_plan: ports.PortPlan = ports.DEFAULT_PORTS, key: bytes | None = None,
                 duration_s: float | None = None, out_dir: Path | None = None,
                 progress: bool | None = None, neighbour_timeout_s: float = 0.5,
                 controller: str | None = None, startup_timeout_s: float = 30.0,
                 spin_us: float = 0.0) -> None:
        from ground.sim.simulate import Progress, SwarmModel

        self.scenario = scenario
        self.instances = sorted(instances)
        self.all_ids = [ports.system_id(i) for i in range(scenario.n_aircraft)]
        self.realtime = realtime
        self.duration = float(scenario.duration_s if duration_s is None else duration_s)
        self.out_dir = Path(out_dir) if out_dir else None
        self.neighbour_timeout = neighbour_timeout_s
        self.startup_timeout = startup_timeout_s
        controller = controller or scenario.controller
        self.model = SwarmModel(scenario)
        self.bus = SwarmBus(zenoh, swarm, [ports.system_id(i) for i in self.instances])
        self.agents = [Agent(i, scenario, MavlinkLink(i, bind_host, port_plan.offboard_remote(i),
                                                       key), controller)
                       for i in self.instances]
        self.by_id = {a.aircraft_id: a for a in self.agents}
        self.by_fd = {a.link.fileno(): a for a in self.agents}
        self._row = {a.instance: r for r, a in enumerate(self.agents)}
        self._fds = [a.link.fileno() for a in self.agents] + [self.bus.fileno()]
        # lockstep: step -> (samples' payload floats (N, 19) by aircraft id - 1, orders (N,))
        self.tables: dict[int, tuple[np.ndarray, list[int]]] = {}
        self.batch: BatchControl | None = None
        self.lock_round = 0  # of this process's agents: 0 waiting for telemetry, 1..3 rounds
        self.lock_step = -1
        self._n_round1 = 0  # telemetry arrivals since the last step began (a cheap gate)
        self._deferred: tuple | None = None  # the last commanded step's bookkeeping
        self.spin_s = 0.0 if realtime else spin_us * 1e-6
        self._spin_until = 0.0  # lockstep: poll without blocking until then
        self.latest: dict[int, tuple[StateSample, float]] = {}  # real time: newest per id
        self.dropped: set[int] = set()
        self.departures: list[dict] = []
        self.stop_reason: str | None = None
        self.out_every = max(1, int(round(scenario.control_rate_hz / scenario.output_rate_hz)))
        self.logging = set(self.by_id) == set(self.all_ids)
        self.rows: list[np.ndarray] = []
        self.pending_rows: dict[int, dict[int, tuple]] = {}
        self.complete_rows: list[tuple[float, dict]] = []
        self.latency_us: list[float] = []
        self.stats = RunStats(len(self.all_ids))
        self._nbs_cache: dict = {}
        self._use_cache: dict = {}
        self._ref_cache: dict = {}
        self.offsets = np.asarray(scenario.reference.offsets_m, dtype=float)
        self.progress = Progress(self.duration, f"ground {scenario.name}", progress)
        self._last_hb = 0.0
        self._last_status = 0.0
        self._stopping = False

    # -- lifecycle ----------------------------------------------------------------------
    def run(self) -> dict:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        wall0 = time.perf_counter()
        self.loop_wall = math.nan
        try:
            self._start_up()
            t_loop = time.perf_counter()
            self._loop()
            self.loop_wall = time.perf_counter() - t_loop
            self._finish_links()
        finally:
            self.progress.close()
        self.stats.flush()
        self._make_rows()
        wall = time.perf_counter() - wall0
        summary = self._summary(wall)
        if self.out_dir is not None:
            self._write_outputs(summary)
        return summary

    def _on_signal(self, signum, frame) -> None:
        self.stop_reason = self.stop_reason or f"signal {signal.Signals(signum).name}"
        self._stopping = True

    def close(self) -> None:
        for a in self.agents:
            a.link.close()
        self.bus.close()

    def _poll(self, timeout: float) -> None:
        fds = self._fds
        self._drain_bus()  # first: in real time the newest neighbour data counts
        try:
            ready, _, _ = select.select(fds, [], [], 0.0 if self._deferred else timeout)
            if not ready and self._deferred is not None:
                self._finish_step()  # nothing is waiting: the last step's bookkeeping
                ready, _, _ = select.select(fds, [], [], timeout)
        except InterruptedError:
            ready = []
        now = time.monotonic()
        if now - self._last_hb >= HEARTBEAT_S:
            self._last_hb = now
            for a in self.agents:
                a.link.send(M.MAVLink_heartbeat_message(
                    M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3))
        for fd in ready:
            if fd == self.bus.fileno():
                self.bus.clear_wake()
                self._drain_bus()
            else:
                agent = self.by_fd[fd]
                msgs = agent.link.receive()
                if self.realtime:
                    # Only the newest telemetry is worth a command; older queued steps are
                    # superseded (counted as skipped).
                    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
                    agent.link.stats.odometry_skipped += max(0, len(odo) - 1)
                    msgs = [m for m in msgs if m.get_type() != "ODOMETRY"] + odo[-1:]
                for m in msgs:
                    self._on_mavlink(agent, m)
        arrived, departed = self.bus.membership_changes()
        for aid in departed:
            if aid not in self.by_id:
                log.warning("aircraft %d's agent departed (liveliness lost)", aid)
                self.departures.append({"aircraft": aid, "wall_s": now, "via": "liveliness",
                                        "step": max((a.step for a in self.agents), default=-1)})
                self.dropped.add(aid)

    def _on_mavlink(self, agent: Agent, m) -> None:
        t = m.get_type()
        if t == "ODOMETRY":
            agent.link.stats.odometry_rx += 1
            self._on_odometry(agent, m)
        elif t == "PARAM_VALUE":
            agent.on_param_value(m)
        elif t == "COMMAND_ACK":
            if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                agent.ack_arm = m.result
        elif t == "HEARTBEAT":
            agent.armed_reported = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            if m.system_status == M.MAV_STATE_CRITICAL:
                agent.failsafe = True

    def _start_up(self) -> None:
        """Heartbeats -> parameters -> all swarm members alive -> arm."""
        deadline = time.monotonic() + self.startup_timeout
        for a in self.agents:
            a.ack_arm = None
            a.armed_reported = False
        while any(a.link.peer is None for a in self.agents):
            self._check_deadline(deadline, "no heartbeat from airframe(s) " + ", ".join(
                str(a.aircraft_id) for a in self.agents if a.link.peer is None))
            self._poll(0.05)
            self._last_hb = 0.0  # greet every poll until the airframes answer
        last_req = 0.0
        while any(a.param_count is None or len(a.params) < a.param_count for a in self.agents):
            self._check_deadline(deadline, "parameters not received")
            if time.monotonic() - last_req > 1.0:
                last_req = time.monotonic()
                for a in self.agents:
                    if a.param_count is None or len(a.params) < a.param_count:
                        a.link.send(M.MAVLink_param_request_list_message(a.link.target_system,
                                                                         1))
            self._poll(0.05)
        for a in self.agents:
            a.build_controller()
        self.batch = BatchControl([a.control for a in self.agents], len(self.all_ids))
        self._local_offsets = self.offsets[[a.instance for a in self.agents]]
        self._ids = np.array(self.all_ids, dtype=np.int64)
        self._f_max = np.array([a.f_max for a in self.agents])
        self._reversible = np.array([a.reversible for a in self.agents])
        for a in self.agents:
            # The agent needs ODOMETRY only; the other streams stay on for other links (GCS).
            for msg_id in QUIET_STREAMS:
                a.link.send(M.MAVLink_command_long_message(
                    a.link.target_system, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1,
                    0, 0, 0, 0, 0))
        while not set(self.all_ids) <= (self.bus.members() | set(self.by_id)):
            self._check_deadline(deadline, "swarm members missing on Zenoh: " + ", ".join(
                str(i) for i in sorted(set(self.all_ids) - self.bus.members())))
            self._poll(0.05)
        last_req = 0.0
        while any(a.ack_arm != M.MAV_RESULT_ACCEPTED for a in self.agents):
            self._check_deadline(deadline, "arming not acknowledged")
            if time.monotonic() - last_req > 0.5:
                last_req = time.monotonic()
                for a in self.agents:
                    if a.ack_arm != M.MAV_RESULT_ACCEPTED:
                        a.link.send(M.MAVLink_command_long_message(
                            a.link.target_system, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                            1, 0, 0, 0, 0, 0, 0))
            self._poll(0.05)
        for a in self.agents:
            a.armed = True
        log.info("armed %s", [a.aircraft_id for a in self.agents])

    def _check_deadline(self, deadline: float, what: str) -> None:
        if self._stopping:
            raise LinkError(f"stopped during start-up ({self.stop_reason})")
        if time.monotonic() > deadline:
            raise LinkError(f"start-up timed out: {what}")

    def _loop(self) -> None:
        while not self._stopping and not all(a.done for a in self.agents):
            # Samples from other processes arrive in Zenoh's FIFO without waking select:
            # poll briefly while the agents wait for them.
            if not self.lock_round and time.perf_counter() < self._spin_until:
                self._poll(0.0)  # spinning for the step's telemetry (spin_us)
                _yield()
            else:
                self._poll(0.0002 if self.lock_round else 0.05)
            if not self.realtime:
                # A round's own samples come back through the session at once: go on with
                # them before waiting on the sockets again.
                while True:
                    self._advance_lockstep()
                    if not self._drain_bus():
                        break
            self._status()
        self._finish_step()

    def _status(self) -> None:
        now = time.monotonic()
        if now - self._last_status < 1.0:
            return
        self._last_status = now
        t = min((a.time_s for a in self.agents), default=0.0)
        self.progress.update(t)
        self.bus.publish_status(json.dumps({
            "aircraft": [a.aircraft_id for a in self.agents], "time_s": t,
            "members": sorted(self.bus.members()), "dropped": sorted(self.dropped),
            "mode": "realtime" if self.realtime else "lockstep"}))

    # -- telemetry -> rounds -> command ---------------------------------------------------
    def _on_odometry(self, agent: Agent, m) -> None:
        if agent.done or agent.control is None or not agent.armed:
            return
        if m.time_usec == agent.time_usec:
            if agent.last_command is not None and agent.round == 4:
                # The airframe re-sent: our answer was lost. A fresh frame (new sequence
                # number and, with signing, timestamp: a byte copy would be a replay).
                agent.link.send(agent.controls_message(agent.last_rotors))
                agent.link.stats.command_resends += 1
            return
        if m.time_usec < agent.time_usec:
            return
        agent.t_rx = time.perf_counter()
        agent.time_usec = m.time_usec
        agent.time_s = m.time_usec * 1e-6
        agent.step = int(round(agent.time_s * agent.ctrl_rate))
        agent.state = frames.state_from_odometry((m.x, m.y, m.z), m.q, (m.vx, m.vy, m.vz),
                                                 (m.rollspeed, m.pitchspeed, m.yawspeed))
        agent.acc = agent.jerk = None
        if self.realtime:
            self._command_realtime(agent)
            return
        agent.round = 1
        self._n_round1 += 1
        self._spin_until = agent.t_rx + self.spin_s
        self.bus.publish(_sample_from(agent, 1), agent.aircraft_id)

    def _drain_bus(self) -> int:
        """Take the samples that arrived; how many."""
        if self.realtime:
            got = self.bus.drain()
            for s in got:
                self._on_sample(s)
            return len(got)
        got = self.bus.drain_fields()
        if got:
            self._on_fields(got)
        return len(got)

    def _on_sample(self, s: StateSample) -> None:
        """Real time: the newest sample of each aircraft."""
        if s.aircraft_id in self.dropped:
            self.dropped.discard(s.aircraft_id)  # it came back
        self.latest[s.aircraft_id] = (s, time.monotonic())

    def _on_fields(self, got: list[tuple]) -> None:
        """Lockstep: samples into the table of their step (the highest order counts)."""
        n = len(self.all_ids)
        for aid, seq, order, _flags, _t, floats in got:
            if aid in self.dropped:
                self.dropped.discard(aid)  # it came back
            k = aid - 1
            if not 0 <= k < n or seq < self.lock_step:
                continue  # not of this swarm, or of a step every agent here is done with
            tab = self.tables.get(seq)
            if tab is None:
                tab = self.tables[seq] = (np.zeros((n, 19)), [0] * n)
            T, have = tab
            if order > have[k]:
                T[k] = floats
                T[k, 3 * order + 3:12] = 0.0  # derivatives not sent: never read (Remark 4.2)
                have[k] = order

    def _reference(self, agent: Agent) -> tuple[np.ndarray, np.ndarray]:
        """The agent's own reference (eta_id and 4 derivatives, psi_id and 2) at its time."""
        eta, psi = self._references_at(agent.time_s)
        return eta[self._row[agent.instance]], psi

    def _neighbours(self, agent: Agent) -> list[int]:
        """Every other aircraft of the swarm still present, ascending ids (the order the
        centralised controller sums in). Neighbours are known only through Zenoh, also
        those whose agent runs in this process."""
        key = (agent.aircraft_id, frozenset(self.dropped))
        nbs = self._nbs_cache.get(key)
        if nbs is None:
            nbs = [i for i in self.all_ids if i != agent.aircraft_id and i not in self.dropped]
            self._nbs_cache[key] = nbs
        return nbs

    def _lockstep_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
        """Own states (n, 13), references (n, 5, 3), the neighbour mask (n, N) of this
        process's agents at the current step and the aircraft whose samples they read."""
        X = np.array([a.state for a in self.agents])
        eta, self._ref_y = self._references_at(self.agents[0].time_s)
        key = frozenset(self.dropped)
        got = self._use_cache.get(key)
        if got is None:
            use = np.array([[j != a.aircraft_id and j not in self.dropped for j in self.all_ids]
                            for a in self.agents])
            got = self._use_cache[key] = (use, np.flatnonzero(use.any(axis=0)).tolist())
        return X, eta, got[0], got[1]

    def _references_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The agents' references (n, 5, 3) and the yaw reference jet (3,) at time t; the
        next step's are made while its telemetry is awaited (off the critical path)."""
        got = self._ref_cache.get(t)
        if got is None:
            ref = self.model.reference
            eta = np.repeat(ref.centre.derivatives(t)[None], len(self.agents), axis=0)
            eta[:, 0] += self._local_offsets
            got = (eta, ref.yaw.derivatives(t))
            if len(self._ref_cache) > 4:
                self._ref_cache.clear()
            self._ref_cache[t] = got
        return got

    def _advance_lockstep(self) -> None:
        """Take this process's agents through the rounds of their step (module docstring)
        as far as the samples that arrived allow; one batched pass per round
        (:mod:`ground.control.batch`)."""
        agents = self.agents
        while True:
            if self.lock_round == 0:
                if self._n_round1 < len(agents):
                    return  # waiting for telemetry from every airframe
                k = agents[0].step
                if any(a.round != 1 or a.step != k or a.done for a in agents):
                    return  # ... of the same step
                self._finish_step()
                self.lock_step = k
                self.lock_round = 1
                self._n_round1 = 0
                self._X, self._eta, self._use, self._need = self._lockstep_arrays()
            tab = self.tables.get(self.lock_step)
            if tab is None:
                return
            T, have = tab
            bc = self.batch
            if self.lock_round == 1:
                if not all(have[j] >= 1 for j in self._need):
                    return
                acc = bc.pass_acceleration(self._X, T, self._use, self._eta, self._ref_y)
                # The derivative rounds: what some agent here reads, what some neighbour
                # may read.
                need, publish = round_masks(self._use, bc.chi, bc.b)
                self._need = np.flatnonzero(need).tolist()
                self._publish = publish.tolist()
                for i, a in enumerate(agents):
                    a.acc = acc[i]
                    a.round = 2
                    if self._publish[i]:
                        self.bus.publish(_sample_from(a, 2), a.aircraft_id)
                self.lock_round = 2
            elif self.lock_round == 2:
                if not all(have[j] >= 2 for j in self._need):
                    return
                jerk = bc.pass_jerk(self._X, T, self._use, self._eta, self._ref_y)
                for i, a in enumerate(agents):
                    a.jerk = jerk[i]
                    a.round = 3
                    if self._publish[i]:
                        self.bus.publish(_sample_from(a, 3), a.aircraft_id)
                self.lock_round = 3
            else:
                if not all(have[j] >= 3 for j in self._need):
                    return
                rotors, sat = bc.command(self._X, T, self._use, self._eta, self._ref_y)
                ctl, rotors = normalised_controls(rotors, self._f_max, self._reversible)
                ctl = ctl.tolist()
                frames = [a.controls_frame(ctl[i]) for i, a in enumerate(agents)]
                # Back to back: every airframe can start its step before any bookkeeping.
                t_sent = []
                for a, f in zip(agents, frames, strict=True):
                    a.link.send(f)
                    t_sent.append(time.perf_counter())
                for i, a in enumerate(agents):
                    self._commanded(a, rotors[i], int(sat[i]), frames[i], t_sent[i])
                self._spin_until = t_sent[-1] + self.spin_s
                self.lock_round = 0
                # The records wait until nothing else does (the first telemetry of the next
                # step is often in already); at the latest, before the next step's passes
                # overwrite the batch's work rows.
                self._deferred = (agents[0].time_usec, self.lock_step, self._X, rotors, T,
                                  self._use)
                return

    def _finish_step(self) -> None:
        """The commanded lockstep step's records, the next step's references and the
        step's sample tables freed (deferred from :meth:`_advance_lockstep`)."""
        if self._deferred is None:
            return
        t_us, step, X, rotors, T, use = self._deferred
        self._deferred = None
        bc = self.batch
        self._record(self.agents, t_us * 1e-6, step, X, rotors, bc.sat, bc.s1, bc.diag,
                     T[:, 0:3], use, self._ids)
        self._references_at((t_us + self.agents[0].period_us) * 1e-6)
        for k in [k for k in self.tables if k <= self.lock_step]:
            del self.tables[k]

    def _send_command(self, agent: Agent, rotors: np.ndarray, sat: int) -> None:
        """Send the step's command."""
        if not np.all(np.isfinite(rotors)):
            rotors = np.zeros(4)  # never command NaN; the airframe would drop it anyway
        frame = agent.controls_message(rotors)
        agent.link.send(frame)
        self._commanded(agent, rotors, sat, frame, time.perf_counter())

    def _commanded(self, agent: Agent, rotors: np.ndarray, sat: int, frame: bytes,
                   t_sent: float) -> None:
        """Book the command ``frame`` (thrusts ``rotors``) sent to the agent's airframe at
        ``t_sent`` (perf_counter)."""
        agent.last_rotors = rotors
        agent.last_sat = sat
        agent.last_command = frame
        agent.link.stats.commands_tx += 1
        agent.round = 4
        self.latency_us.append((t_sent - agent.t_rx) * 1e6)
        if agent.time_s >= self.duration - 1e-9:
            agent.done = True

    def _command_realtime(self, agent: Agent) -> None:
        now = time.monotonic()
        ids, samples = [], []
        for j in self._neighbours(agent):
            got = self.latest.get(j)
            if got is None:
                continue
            s, t_rx = got
            # Silent both on the wall clock and in simulation time (a stall of this process
            # alone is not a neighbour's silence).
            if (now - t_rx > self.neighbour_timeout
                    and agent.time_s - s.time_s > self.neighbour_timeout):
                if j not in self.dropped:
                    log.warning("aircraft %d silent for %.2f s: dropped from the neighbour "
                                "set", j, now - t_rx)
                    self.departures.append({"aircraft": j, "wall_s": now, "via": "timeout",
                                            "time_s": agent.time_s})
                    self.dropped.add(j)
                continue
            ids.append(j)
            samples.append(_extrapolate(s, agent.time_s))
        X = agent.state
        agent.eta_d, agent.psi_d = self._reference(agent)
        P = _stack(samples, "position_m")
        V = _stack(samples, "velocity_m_s")
        A = _stack(samples, "acceleration_m_s2")
        Jk = _stack(samples, "jerk_m_s3")
        c = agent.control
        agent.acc = c.pass_acceleration(X[0:3], X[3:6], X[6:10], X[10:13], P, V, agent.eta_d,
                                        agent.psi_d)
        agent.jerk = c.pass_jerk(X[0:3], X[3:6], X[6:10], X[10:13], agent.acc, P, V, A,
                                 agent.eta_d, agent.psi_d)
        rotors, sat = c.command(X[0:3], X[3:6], X[6:10], X[10:13], agent.acc, agent.jerk, P,
                                V, A, Jk, agent.eta_d, agent.psi_d)
        self._send_command(agent, rotors, sat)
        self._record([agent], agent.time_s, agent.step, X[None, :], agent.last_rotors[None, :],
                     np.array([sat]),
                     c.s1[None, :], c.diag[None, :], P, np.ones((1, len(P)), dtype=bool),
                     np.array(ids, dtype=np.int64))
        self.bus.publish(_sample_from(agent, 3), agent.aircraft_id)
        agent.round = 0

    # -- records ------------------------------------------------------------------------
    def _record(self, agents: list[Agent], t: float, step: int, X: np.ndarray,
                rotors: np.ndarray, sat: np.ndarray, S1: np.ndarray, DIAG: np.ndarray,
                nb_p: np.ndarray, use: np.ndarray, nb_ids: np.ndarray) -> None:
        """Statistics and log rows of the given agents' commands at one step (time t, control
        step ``step``; the agents may have moved on since): own states
        X (m, 13), rotors (m, 4), sat (m,), stage-1 rows S1 and diagnostics DIAG; the
        neighbour positions they used are ``nb_p[use[i]]`` (ids ``nb_ids``). Buffered:
        the statistics are folded in every few hundred steps and the log rows are made
        after the run, off the lockstep's critical path."""
        self.stats.push(tuple(a.instance for a in agents), [a.aircraft_id for a in agents],
                        t, X, rotors, sat, S1[:, S1_GUARD], DIAG[:, D_ATT_ERR], nb_p, use,
                        nb_ids)
        if not self.logging:
            return
        if step % self.out_every:
            return
        slot = self.pending_rows.setdefault(step, {})
        for i, a in enumerate(agents):
            slot[a.instance] = (X[i].copy(), S1[i].copy(), DIAG[i].copy(), rotors[i].copy(),
                                sat[i])
        if len(slot) == len(self.all_ids):
            self.complete_rows.append((t, slot))
            del self.pending_rows[step]

    def _make_rows(self) -> None:
        """The log rows of the run (after it)."""
        for t, slot in self.complete_rows:
            self._emit_row(t, slot)
        self.complete_rows = []

    def _emit_row(self, t: float, slot: dict) -> None:
        from ground.sim.simulate import Diagnostics

        n = len(self.all_ids)
        X = np.array([slot[i][0] for i in range(n)])
        S1 = np.array([slot[i][1] for i in range(n)])
        DIAG = np.array([slot[i][2] for i in range(n)])
        ROT = np.array([slot[i][3] for i in range(n)])
        sat = np.array([slot[i][4] for i in range(n)])
        self.rows.append(self.model.log_row(t, X, Diagnostics(S1, ROT, DIAG),
                                            extra=np.stack([sat, S1[:, S1_GUARD]], axis=1)))
        self.stats.separation(t, X)

    def _finish_links(self) -> None:
        """Disarm, then read each airframe's link counters back over the param protocol."""
        for a in self.agents:
            a.link.send(M.MAVLink_command_long_message(
                a.link.target_system, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0,
                0))
            a.counters = {}
        names = ("QS_RX_OK", "QS_RX_BAD", "QS_RX_STALE", "QS_RX_RANGE", "QS_TX_RESEND",
                 "QS_RX_UNSIGNED", "QS_RX_BADSIG", "QS_RX_REPLAY", "QS_FS_COUNT")
        deadline = time.monotonic() + 2.0
        for a in self.agents:
            a.params = {}
            for nm in names:
                a.link.send(M.MAVLink_param_request_read_message(
                    a.link.target_system, 1, param_id_bytes(nm), -1))
        while time.monotonic() < deadline and not all(
                all(nm in a.params for nm in names) for a in self.agents if a.link.peer):
            self._poll(0.05)
        for a in self.agents:
            a.link.stats.airframe = {nm: int(a.params[nm]) for nm in names if nm in a.params}

    def _summary(self, wall: float) -> dict:

        link = {}
        for a in self.agents:
            st = a.link.stats
            link[str(a.aircraft_id)] = {
                "mavlink_packets_received": st.mavlink_rx, "mavlink_packets_sent": st.mavlink_tx,
                "mavlink_bad_dropped": st.mavlink_bad, "mavlink_other_system": st.mavlink_ignored,
                "odometry_received": st.odometry_rx, "odometry_skipped": st.odometry_skipped,
                "commands_sent": st.commands_tx,
                "command_resends": st.command_resends, "airframe_counters": st.airframe}
        lat = np.array(self.latency_us) if self.latency_us else np.array([math.nan])
        out = {"ground_cpu_s": time.process_time(),
               "loop_wall_s": self.loop_wall,
               "zenoh_samples_sent": self.bus.samples_tx,
               "zenoh_samples_received": self.bus.samples_rx,
               "zenoh_samples_bad": self.bus.samples_bad,
               "link_statistics": link,
               "command_latency_us": {"median": float(np.median(lat)),
                                      "p99": float(np.percentile(lat, 99)),
                                      "max": float(np.max(lat)), "count": len(self.latency_us)},
               "departures": self.departures, "stop_reason": self.stop_reason,
               "min_separation_seen_m": self.stats.seen[0],
               "min_separation_seen_pair": [self.stats.seen[1], self.stats.seen[2]],
               "min_separation_seen_time_s": self.stats.seen[3],
               "mode": "distributed-realtime" if self.realtime else "distributed-lockstep",
               "spin_us": self.spin_s * 1e6,
               "completed": all(a.done for a in self.agents) and self.stop_reason is None}
        if self.logging and self.rows:
            R = np.array(self.rows)
            cols = self.columns()
            mode = "distributed-realtime" if self.realtime else "distributed-lockstep"
            s = summary_from_log(self.model, mode, R, cols, wall, self.duration)
            s.update(self.stats.summary())
            s["collision"] = bool(s["min_separation_m"] < collision_distance(self.model))
            s["collision_distance_m"] = collision_distance(self.model)
            s["controller"] = self.agents[0].controller_name
            s["control_rate_hz"] = self.agents[0].ctrl_rate
            s.update(out)
            return s
        return {"scenario": self.scenario.name, "aircraft": sorted(self.by_id),
                "wall_time_s": wall, **out}

    def columns(self) -> list[str]:
        n = len(self.all_ids)
        return log_columns(n, tuple(f"a{k}_{f}" for k in range(1, n + 1)
                                    for f in ("sat", "guard")))

    def _write_outputs(self, summary: dict) -> None:
        from ground.output.write import write_outputs, write_summary
        from ground.sim.simulate import SimResult

        self.out_dir.mkdir(parents=True, exist_ok=True)
        if self.logging and self.rows:
            write_outputs(SimResult(self.scenario.name, summary["mode"], self.columns(),
                                    np.array(self.rows), summary), self.out_dir)
        else:
            write_summary(self.out_dir / "summary.json", summary)


def _stack(samples: list, name: str) -> np.ndarray:
    if not samples:
        return np.zeros((0, 3))
    return np.array([getattr(s, name) for s in samples], dtype=float)


def _extrapolate(s: StateSample, t: float) -> StateSample:
    """A neighbour sample aged to time t with its derivatives (Taylor to the jerk)."""
    dt = t - s.time_s
    a = s.acceleration_m_s2 if s.order >= 2 else np.zeros(3)
    j = s.jerk_m_s3 if s.order >= 3 else np.zeros(3)
    if dt == 0.0:
        return StateSample(s.aircraft_id, s.sequence, t, s.position_m, s.velocity_m_s,
                           s.quaternion, s.body_rate_rad_s, a, j, 3, s.flags)
    p = s.position_m + s.velocity_m_s * dt + a * dt ** 2 / 2 + j * dt ** 3 / 6
    v = s.velocity_m_s + a * dt + j * dt ** 2 / 2
    return StateSample(s.aircraft_id, s.sequence, t, p, v, s.quaternion, s.body_rate_rad_s,
                       a + j * dt, j, 3, s.flags)


def add_ground_arguments(p: argparse.ArgumentParser) -> None:
    env = os.environ.get
    p.add_argument("--scenario", required=True, default=env("QUADSWARM_SCENARIO"))
    p.add_argument("--aircraft", type=int, nargs="+", metavar="I", default=None,
                   help="instances (0-based) whose agents run here (default: all)")
    p.add_argument("--swarm", default=env("QUADSWARM_SWARM", "default"),
                   help="swarm name in the Zenoh key space")
    p.add_argument("--bind", default=env("QUADSWARM_GROUND_BIND", "0.0.0.0"),
                   help="address the agents' MAVLink sockets bind")
    p.add_argument("--base-port", type=int, default=None,
                   help="one port scheme for all instances (protocol.ports)")
    p.add_argument("--realtime", action="store_true", help="real-time mode (no lockstep)")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--out", type=Path, default=None, help="write log/summary/figures here")
    p.add_argument("--controller", choices=["exact", "flyable"], default=None)
    p.add_argument("--signing-key-file", default=env(SIGNING_KEY_FILE_ENV))
    p.add_argument("--neighbour-timeout", type=float, default=0.5, metavar="S")
    p.add_argument("--startup-timeout", type=float, default=60.0, metavar="S")
    p.add_argument("--spin-us", type=float, default=0.0, metavar="US",
                   help="lockstep: busy-poll (yielding the CPU) this long for telemetry after "
                        "each command and arrival (faster lockstep, CPU kept busy; 0: block)")
    p.add_argument("--quiet", action="store_true")
    add_zenoh_arguments(p)


def main_ground(args: argparse.Namespace) -> int:
    from ground.scenario.loader import load_scenario

    logging.basicConfig(level=logging.INFO if not args.quiet else logging.WARNING,
                        format="%(asctime)s ground %(levelname)s %(message)s")
    if not (math.isfinite(args.spin_us) and args.spin_us >= 0.0):
        print(f"quadswarm ground: --spin-us {args.spin_us}: need a finite number >= 0",
              file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    instances = args.aircraft if args.aircraft else list(range(scenario.n_aircraft))
    bad = [i for i in instances if not 0 <= i < scenario.n_aircraft]
    if bad:
        print(f"quadswarm ground: instances {bad} not in the scenario's "
              f"0..{scenario.n_aircraft - 1}", file=sys.stderr)
        return 2
    key = load_signing_key(args.signing_key_file)
    plan = ports.PortPlan(base_port=args.base_port) if args.base_port else ports.DEFAULT_PORTS
    svc = GroundService(scenario, instances, swarm=args.swarm,
                        zenoh=ZenohOptions.from_args(args), realtime=args.realtime,
                        bind_host=args.bind, port_plan=plan, key=key,
                        duration_s=args.duration, out_dir=args.out,
                        progress=False if args.quiet else None,
                        neighbour_timeout_s=args.neighbour_timeout, controller=args.controller,
                        startup_timeout_s=args.startup_timeout, spin_us=args.spin_us)
    try:
        summary = svc.run()
    except LinkError as exc:
        print(f"quadswarm ground: {exc}", file=sys.stderr)
        return 3
    finally:
        svc.close()
    print(json.dumps({k: summary.get(k) for k in (
        "scenario", "mode", "completed", "stop_reason", "min_separation_m",
        "final_position_error_m", "command_latency_us", "wall_time_s")}, default=str))
    return 0 if summary.get("completed") else 4


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="quadswarm ground", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_ground_arguments(p)
    return main_ground(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
