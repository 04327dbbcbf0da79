"""The ground coordination service: one agent per aircraft, neighbour states over Zenoh.

``quadswarm ground --scenario FILE [--aircraft I [J ...]]`` runs the agents of the given
instances (default: all) in one process; agents of one swarm can be spread over processes
and hosts, they only meet on Zenoh. Each agent (:mod:`ground.service.agent`) owns the
MAVLink link to its airframe and computes its control from its own state, its own
reference and the neighbour samples that arrived over Zenoh — nothing else; agents in one
process share the Zenoh session (:mod:`ground.service.bus`), never controller state.
Wire details (messages, parameters, the state payload): ``docs/protocol.md``.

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
of ODOMETRY and HIL_ACTUATOR_CONTROLS. The round machine: :mod:`ground.service.lockstep`.

Real time (``--realtime``, :mod:`ground.service.realtime`). Each agent computes on every
telemetry arrival with the newest neighbour samples, extrapolated to its own time. A
neighbour whose samples stop or whose liveliness token goes away is dropped from the
neighbour set (:mod:`ground.service.membership`).

Trust (issue 15). Each agent is pinned to its airframe's address and, in lockstep, takes
only the telemetry of the step it waits for (:mod:`ground.service.agent`); the lockstep
keeps one sample per (aircraft, step, round), decides pair activity from samples both
agents of a pair hold, bounds its step tables to a window and stops a stalled step after
``--step-timeout`` (:mod:`ground.service.lockstep`); real-time extrapolation is bounded
(``--max-extrapolation``). What was refused is counted in the summary's ``rejected`` (and
per aircraft in ``link_statistics``). Log rows stream to ``log.csv.partial`` during the
run; a run that did not finish leaves ``summary.incomplete.json``, never ``summary.json``
(:mod:`ground.service.records`).

This module composes the pieces — start-up (:mod:`ground.service.startup`), the mode,
records (:mod:`ground.service.records`) — around one event loop.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import resource
import select
import signal
import time
from pathlib import Path

from ground.service.agent import Agent, agent_link
from ground.service.autopilot import AutopilotFlight
from ground.service.bus import SwarmBus, ZenohOptions
from ground.service.lockstep import STEP_TIMEOUT_S, Lockstep, StallError
from ground.service.membership import Membership
from ground.service.profile import StepProfile
from ground.service.realtime import MAX_EXTRAPOLATION_S, RealTime
from ground.service.records import Records, link_statistics
from ground.service.references import LocalReferences
from ground.service.startup import STARTUP_TIMEOUT_S, StartUp, finish_links
from ground.service.warm import (
    compiled_since,
    kernel_signatures,
    warm_kernels,
    warm_lockstep_kernels,
    warm_records_kernels,
)
from ground.sim.model import SwarmModel
from ground.sim.progress import Progress
from protocol import ports
from protocol.mavlink import M

log = logging.getLogger("quadswarm.ground")

HEARTBEAT_S = 1.0
STATUS_S = 1.0
HOLDUP_S = 0.2  # a real-time loop iteration longer than this is logged (_held_up)


class _GcClock:
    """Seconds the cyclic garbage collector ran (gc.callbacks): a hold-up's share of it."""

    def __init__(self) -> None:
        self.total_s = 0.0
        self.longest_s = 0.0
        self.collections = 0
        self._t0 = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            d = time.perf_counter() - self._t0
            self.total_s += d
            self.collections += 1
            if d > self.longest_s:
                self.longest_s = d
DRAIN_CHUNK = 256  # Zenoh samples taken into Python per drain (a bounded list)
_yield = getattr(os, "sched_yield", lambda: time.sleep(0))


class BindError(OSError):
    """An agent's MAVLink port could not be bound (the message names aircraft and port)."""


class Poller:
    """The ground's sockets and the bus's wake-up pipe, registered once: epoll where there is
    one (Linux: the cost of a wait grows with the ready descriptors, not with the 100 idle
    ones of a large swarm, and no descriptor lists are built per call), poll elsewhere."""

    def __init__(self, fds: list[int]) -> None:
        self.fds = list(fds)
        if hasattr(select, "epoll"):
            self._ep = select.epoll(len(fds))
            for fd in fds:
                self._ep.register(fd, select.EPOLLIN)
            self._poll = self._ep.poll
            self._scale = 1.0
        else:  # pragma: no cover - macOS, BSD
            p = select.poll()
            for fd in fds:
                p.register(fd, select.POLLIN)
            self._poll = p.poll
            self._scale = 1000.0  # ms

    def wait(self, timeout: float) -> list[int]:
        """The descriptors ready within ``timeout`` s. Both wait in whole milliseconds (a
        timeout is rounded up): a wait shorter than one (the lockstep rounds' 0.2 ms for
        other processes' samples) is select's, which has microseconds."""
        if 0.0 < timeout < 0.001:
            return select.select(self.fds, [], [], timeout)[0]
        return [fd for fd, _ in self._poll(timeout * self._scale)]

    def close(self) -> None:
        if hasattr(self, "_ep"):
            self._ep.close()


class GroundService:
    """All agents of this process, one event loop (module docstring)."""

    def __init__(self, scenario, instances: list[int], *, swarm: str, zenoh: ZenohOptions,
                 realtime: bool = False, bind_host: str = "0.0.0.0",
                 port_plan: ports.PortPlan = ports.DEFAULT_PORTS, key: bytes | None = None,
                 duration_s: float | None = None, out_dir: Path | None = None,
                 progress: bool | None = None, neighbour_timeout_s: float = 0.5,
                 controller: str | None = None, startup_timeout_s: float = STARTUP_TIMEOUT_S,
                 spin_us: float = 0.0, step_timeout_s: float = STEP_TIMEOUT_S,
                 max_extrapolation_s: float = MAX_EXTRAPOLATION_S, link: str = "rotors",
                 attitude_lead: bool = True, autopilot: str | None = None,
                 telemetry_hz: float = 100.0) -> None:
        if autopilot is not None:  # stock autopilots: real time, attitude setpoints
            realtime, link = True, "attitude"
        elif link == "attitude" and realtime:
            raise ValueError("--link attitude is lockstep only (not with --realtime)")
        self.autopilot = autopilot
        self.scenario = scenario
        self.link = link
        self.attitude_lead = attitude_lead
        self.instances = sorted(instances)
        self.all_ids = [ports.system_id(i) for i in range(scenario.n_aircraft)]
        self.realtime = realtime
        self.duration = float(scenario.duration_s if duration_s is None else duration_s)
        self.out_dir = Path(out_dir) if out_dir else None
        self.startup_timeout = startup_timeout_s
        controller = controller or scenario.controller
        model = SwarmModel(scenario)
        # Every kernel the loop calls, loaded now (kernels_compiled_in_flight in the
        # summary: one loaded in flight stalls a real-time loop and adds to a lockstep
        # loop's time); in real time before this process shows itself on Zenoh
        # (warm_kernels).
        refs = LocalReferences.of_scenario(scenario, model, self.instances)
        if realtime:
            warm_kernels(scenario, controller, refs, self.instances[0])
        else:
            warm_lockstep_kernels(scenario, controller, refs, self.instances[0])
        warm_records_kernels(model)
        # The sockets first: a port in use is a clear error before any Zenoh session (whose
        # threads would keep a failed process from exiting).
        self.agents: list[Agent] = []
        for i in self.instances:
            port = port_plan.offboard_remote(i)
            try:
                link_i = agent_link(i, bind_host, port, key)
            except OSError as exc:
                for a in self.agents:
                    a.link.close()
                raise BindError(f"aircraft {ports.system_id(i)}: cannot bind UDP "
                                f"{bind_host}:{port}: {exc.strerror or exc}") from exc
            self.agents.append(Agent(i, scenario, link_i, controller, link_kind=link))
        try:
            self.bus = SwarmBus(zenoh, swarm, [ports.system_id(i) for i in self.instances])
        except BaseException:
            for a in self.agents:
                a.link.close()
            raise
        for a in self.agents:
            a.lockstep = not realtime
        self.by_id = {a.aircraft_id: a for a in self.agents}
        self.by_fd = {a.link.fileno(): a for a in self.agents}
        self._bus_fd = self.bus.fileno()
        self._fds = [a.link.fileno() for a in self.agents] + [self._bus_fd]
        self._poller = Poller(self._fds)
        self.members = Membership(self.all_ids)
        self.records = Records(scenario, model, self.all_ids,
                               logging=set(self.by_id) == set(self.all_ids))
        self.profile = StepProfile()
        self.spin_s = 0.0 if realtime else spin_us * 1e-6
        self.lockstep: Lockstep | None = None
        self.rt: RealTime | None = None
        if realtime:
            self.rt = RealTime(self.bus, self.records, refs, self.members,
                               duration_s=self.duration, neighbour_timeout_s=neighbour_timeout_s,
                               max_extrapolation_s=max_extrapolation_s)
        else:
            self.lockstep = Lockstep(self.agents, self.bus, self.records, refs, self.members,
                                     duration_s=self.duration, spin_s=self.spin_s,
                                     step_timeout_s=step_timeout_s, link=link,
                                     attitude_lead=attitude_lead, profile=self.profile)
        self.ap: AutopilotFlight | None = None
        if autopilot is not None:
            self.ap = AutopilotFlight(autopilot, self.agents, self.rt, scenario,
                                      telemetry_hz=telemetry_hz, attitude_lead=attitude_lead)
        self.stop_reason: str | None = None
        self.stalled: str | None = None  # the watchdog's message when the lockstep stalled
        self.loop_wall = math.nan
        self.loop_start_unix = math.nan
        self.peak_rss_flight_kb = 0  # this process's peak resident memory when the loop ended
        self.holdups: list[dict] = []  # real time: loop iterations that took too long
        self.compiled_in_flight: list[str] = []  # kernels first compiled in the loop
        self._gc = _GcClock()
        self._cpu_mark = 0.0
        self.progress = Progress(self.duration, f"ground {scenario.name}", progress)
        self._last_hb = 0.0
        self._last_status = 0.0
        self._stopping = False

    # -- lifecycle ----------------------------------------------------------------------
    def run(self) -> dict:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        wall0 = time.perf_counter()
        gc.callbacks.append(self._gc)
        try:
            lock = self.lockstep
            su = StartUp(self.agents, self.bus, self.all_ids, poll=self.poll,
                         greet=self.send_heartbeats, stop_reason=lambda: self.stop_reason,
                         timeout_s=self.startup_timeout, link=self.link,
                         advance=self._advance, waiting=lock.missing if lock else None,
                         prepare=lock.prepare if lock and self.link == "attitude" else None)
            if self.ap is not None:
                self.ap.start(su)
            else:
                su.run()
            if lock is not None:
                if self.link == "attitude":  # prepared for step 0 during start-up
                    lock.t_progress = time.monotonic()
                else:
                    lock.prepare()
            if self.out_dir is not None:
                self.records.open_log(self.out_dir)  # rows streamed from now on
            kinds = kernel_signatures()
            t_loop = time.perf_counter()
            self.loop_start_unix = time.time()  # the first step (bench run: start-up)
            try:
                self._loop()
            except StallError as exc:
                log.error("%s", exc)
                self.stalled = str(exc)
                self.stop_reason = self.stop_reason or f"stalled: {exc}"
            self.loop_wall = time.perf_counter() - t_loop
            self.compiled_in_flight = compiled_since(kinds)
            if self.compiled_in_flight:
                log.warning("numba kernels compiled or loaded in flight (not warmed): %s",
                            ", ".join(self.compiled_in_flight))
            # before the outputs (matplotlib's figures add ~50 MB): what flying cost
            self.peak_rss_flight_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            if self.ap is not None:
                self.ap.finish(self.poll)
            else:
                finish_links(self.agents, self.poll)
        except BaseException:
            self.records.abort_log()  # what was flown stays in log.csv.partial
            raise
        finally:
            self.progress.close()
            gc.callbacks.remove(self._gc)
        self.records.finish()
        wall = time.perf_counter() - wall0
        summary = self.summary(wall)
        if self.out_dir is not None:
            self.records.write(self.out_dir, summary)
        return summary

    def _on_signal(self, signum, frame) -> None:
        self.stop_reason = self.stop_reason or f"signal {signal.Signals(signum).name}"
        self._stopping = True

    def close(self) -> None:
        self._poller.close()
        for a in self.agents:
            a.link.close()
        self.bus.close()

    # -- the event loop -----------------------------------------------------------------
    def send_heartbeats(self) -> None:
        self._last_hb = time.monotonic()
        for a in self.agents:
            a.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                               M.MAV_STATE_ACTIVE, 3))

    def poll(self, timeout: float) -> None:
        """Take what arrived on Zenoh and the agents' sockets, waiting up to ``timeout`` s."""
        wait = self._poller.wait
        lock = self.lockstep
        self._drain_bus()  # first: in real time the newest neighbour data counts
        deferred = lock is not None and lock.deferred is not None
        try:
            ready = wait(0.0 if deferred else timeout)
            if not ready and deferred:
                lock.finish_step()  # nothing is waiting: the last step's bookkeeping
                ready = wait(timeout)
        except InterruptedError:
            ready = []
        now = time.monotonic()
        if now - self._last_hb >= HEARTBEAT_S:
            self.send_heartbeats()
        t_agents = 0.0
        # lockstep with our airframes: the step's telemetry is taken in one batch
        held = (lock.held if lock is not None and lock.hold_telemetry and self.ap is None
                else None)
        for fd in ready:
            if fd == self._bus_fd:
                self.bus.clear_wake()
                self._drain_bus()
            else:
                t0 = time.perf_counter()
                agent = self.by_fd[fd]
                msgs = agent.receive(held)
                if self.realtime:
                    # Only the newest telemetry is worth a command; older queued steps are
                    # superseded (counted as skipped).
                    msgs = _newest(msgs, agent, _TELEMETRY if self.ap else ("ODOMETRY",))
                for m in msgs:
                    self._on_mavlink(agent, m)
                t_agents += time.perf_counter() - t0
        if held:
            t0 = time.perf_counter()
            lock.take_held(t0)
            t_agents += time.perf_counter() - t0
        self.profile.s["telemetry"] += t_agents
        _arrived, departed = self.bus.membership_changes()
        if not departed:
            return
        # Once every agent here has reached the last step, the others leaving is the end of
        # the run (a process that finished first), not a departure in flight.
        flown = all(a.done or a.time_s >= self.duration - 1e-9 for a in self.agents)
        for aid in departed:
            if aid in self.by_id:
                continue
            if flown:
                log.info("aircraft %d's agent left after the last step", aid)
                continue
            log.warning("aircraft %d's agent departed (liveliness lost)", aid)
            self.members.drop(aid, wall_s=now, via="liveliness",
                              step=max((a.step for a in self.agents), default=-1))

    def _on_mavlink(self, agent: Agent, m) -> None:
        t = m.get_type()
        if self.ap is not None:
            if t in _TELEMETRY:
                self.ap.on_message(agent, m)
                return
            if t == "ODOMETRY":
                return  # not used with a stock autopilot (ours may still send it)
            if t == "COMMAND_ACK":
                self.ap.on_command_ack(agent, m)
        if t == "ODOMETRY":
            agent.stats.odometry_rx += 1
            if agent.take_odometry(m):
                if self.rt is not None:
                    self.rt.command(agent)
                else:
                    self.lockstep.on_telemetry(agent)
        elif t == "PARAM_VALUE":
            agent.on_param_value(m)
        elif t == "COMMAND_ACK":
            agent.on_command_ack(m)
        elif t == "HEARTBEAT":
            agent.on_heartbeat(m)

    def _drain_bus(self) -> int:
        """Take the samples that arrived, a chunk at a time (a flood of samples never
        lives in Python all at once); how many."""
        total = 0
        t0 = time.perf_counter()
        while True:
            if self.rt is not None:
                got = self.bus.drain(DRAIN_CHUNK)
                for s in got:
                    self.rt.on_sample(s)
            else:
                got = self.bus.drain_fields(DRAIN_CHUNK)
                if got:
                    self.lockstep.on_fields(got)
            total += len(got)
            if len(got) < DRAIN_CHUNK:
                if total:
                    self.profile.s["zenoh_in"] += time.perf_counter() - t0
                return total

    def _loop(self) -> None:
        lock = self.lockstep
        agents = self.agents
        self.profile.reset()
        looked = -1  # the lockstep's commands when the agents' ``done`` was last looked at
        while not self._stopping:
            # ``done`` changes only with a command (Agent.commanded): in lockstep a look per
            # command round, not one over every agent per poll (~100 polls a step at N = 100)
            if lock is None or lock.n_commanded != looked:
                if all(a.done for a in agents):
                    break
                if lock is not None:
                    looked = lock.n_commanded
            if lock is None:  # real time
                t0 = time.monotonic()
                gc0 = self._gc.total_s
                self._cpu_mark = time.process_time()
                self.poll(0.05)
                status = self._status()
                self._held_up(time.monotonic() - t0, status, self._gc.total_s - gc0)
                continue
            # Samples from other processes arrive in Zenoh's FIFO without waking select:
            # poll briefly while the agents wait for them.
            if not lock.round and time.perf_counter() < lock.spin_until:
                self.poll(0.0)  # spinning for the step's telemetry (spin_us)
                _yield()
            else:
                # (held telemetry: back soon to take it, HOLD_S)
                self.poll(0.0002 if lock.round or lock.held else 0.05)
            self._advance()
            if self._status():
                lock.check_stall(self._last_status)
        if lock is not None:
            lock.finish_step()

    def _held_up(self, took: float, status: bool, gc_s: float = 0.0) -> None:
        """Real time: an iteration of the loop (a poll of at most 50 ms and the work it
        found) that took longer than HOLDUP_S held every agent's commands up for as long;
        logged and kept for the summary (the airframes' failsafe starts at 0.5 s)."""
        if took < HOLDUP_S:
            return
        t = min((a.time_s for a in self.agents), default=0.0)
        cpu = time.process_time() - self._cpu_mark
        log.warning("real-time loop held up %.3f s at t=%.3f s%s (garbage collection %.3f s, "
                    "process CPU %.3f s)", took, t, " (with the status)" if status else "",
                    gc_s, cpu)
        if len(self.holdups) < 100:
            self.holdups.append({"took_s": round(took, 4), "time_s": t, "status": status,
                                 "gc_s": round(gc_s, 4), "cpu_s": round(cpu, 4)})

    def _advance(self) -> None:
        """The lockstep rounds as far as the samples allow. A round's own samples come back
        through the session at once: go on with them before waiting on the sockets again."""
        lock = self.lockstep
        while True:
            lock.advance()
            if not self._drain_bus():
                break

    def _status(self) -> bool:
        """About once a second: progress, the swarm status on Zenoh and the log rows
        streamed to disk; True when it ran."""
        now = time.monotonic()
        if now - self._last_status < STATUS_S:
            return False
        t0 = time.perf_counter()
        self._last_status = now
        self.records.stream()
        t = min((a.time_s for a in self.agents), default=0.0)
        self.progress.update(t)
        self.bus.publish_status(json.dumps({
            "aircraft": [a.aircraft_id for a in self.agents], "time_s": t,
            "members": sorted(self.bus.members()), "dropped": sorted(self.members.dropped),
            "mode": "realtime" if self.realtime else "lockstep"}))
        self.profile.s["status"] += time.perf_counter() - t0
        return True

    # -- the summary --------------------------------------------------------------------
    def summary(self, wall_s: float) -> dict:
        mode = "distributed-realtime" if self.realtime else "distributed-lockstep"
        seen = self.records.stats.seen
        process = {"ground_cpu_s": time.process_time(),
                   "loop_wall_s": self.loop_wall,
                   "step_profile_us": self.profile.report(
                       self.loop_wall, self.lockstep.step + 1 if self.lockstep else
                       max((a.step + 1 for a in self.agents), default=0)),
                   "loop_start_unix_s": self.loop_start_unix,
                   "peak_rss_flight_kb": self.peak_rss_flight_kb,
                   "zenoh_samples_sent": self.bus.samples_tx,
                   "zenoh_samples_received": self.bus.samples_rx,
                   "zenoh_samples_bad": self.bus.samples_bad,
                   "link_statistics": link_statistics(self.agents),
                   "command_latency_us": self.records.latency_summary(),
                   "departures": self.members.departures, "stop_reason": self.stop_reason,
                   "min_separation_seen_m": seen[0],
                   "min_separation_seen_pair": [seen[1], seen[2]],
                   "min_separation_seen_time_s": seen[3],
                   "mode": mode,
                   "spin_us": self.spin_s * 1e6,
                   "rejected": self.rejected(),
                   "stalled": self.stalled,
                   "loop_holdups": self.holdups,
                   "kernels_compiled_in_flight": self.compiled_in_flight,
                   # steps whose telemetry was taken in one pass (Lockstep.take_held)
                   "telemetry_batches": self.lockstep.held_batches if self.lockstep else 0,
                   "gc": {"collections": self._gc.collections,
                          "total_s": round(self._gc.total_s, 4),
                          "longest_s": round(self._gc.longest_s, 4)},
                   "completed": all(a.done for a in self.agents) and self.stop_reason is None}
        if self.link == "attitude":  # only then: the rotor link's summary keeps its keys
            process["link"] = "attitude"
            process["attitude_lead"] = self.attitude_lead
        if self.ap is not None:
            process["autopilot"] = self.ap.statistics()
        return self.records.summary(mode, wall_s, self.duration, self.agents, process)

    def rejected(self) -> dict:
        """What this process refused from the links and the bus (the summary's
        ``rejected``; per aircraft details in ``link_statistics``)."""
        refused: dict[str, int] = {}
        for a in self.agents:
            for why, c in a.link.rx_refused.items():
                refused[why] = refused.get(why, 0) + c
        out = {"mavlink_refused": refused,
               "mavlink_wrong_address": sum(a.stats.wrong_address for a in self.agents),
               "odometry_out_of_step": sum(a.stats.odometry_out_of_step for a in self.agents),
               "odometry_nonfinite": sum(a.stats.odometry_nonfinite for a in self.agents),
               "zenoh_samples_bad": self.bus.samples_bad}
        if self.lockstep is not None:
            out.update(self.lockstep.rejected())
        if self.rt is not None:
            out["neighbour_samples_out_of_step"] = self.rt.out_of_step_samples
            out["neighbour_extrapolation_max_s"] = self.rt.max_extrapolated_s
        return out


#: a stock autopilot's telemetry (ground.service.autopilot)
_TELEMETRY = ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION")


def _newest(msgs: list, agent: Agent, kinds: tuple[str, ...]) -> list:
    """``msgs`` with only the last message of each telemetry kind (the older ones counted
    as skipped)."""
    last: dict[str, object] = {}
    rest = []
    for m in msgs:
        t = m.get_type()
        if t in kinds:
            if t in last:
                agent.stats.odometry_skipped += 1
            last[t] = m
        else:
            rest.append(m)
    return rest + [last[k] for k in kinds if k in last]


__all__ = ["BindError", "GroundService", "HEARTBEAT_S"]
