"""Several vehicles in one process: ``quadswarm airframe --instances 0-11``.

Every hosted vehicle is the very :class:`sitl.vehicle.vehicle.Airframe` a process of its
own runs (``--instance I``): its own links, ports (``protocol.ports``), system id,
parameters, failsafe, signing and signing replay-state file, its own ready line. What the
host shares is the process (one interpreter, one numba cache load: a hosted vehicle costs
a few MB instead of a process's ~170) and one event loop: one ``poll()`` over every hosted
vehicle's sockets, the wall-clock duties of each vehicle when they are due
(``sitl.vehicle.loop.EventLoop.timers``, per vehicle), real-time pacing per vehicle.

Lockstep physics in one call: a vehicle whose command for its step came does not step at
once (``Airframe.defer_step``); when every vehicle being flown has its command (or
:data:`BATCH_WAIT_S` after the first one came), the physics of all of them is stepped by one
call of ``sitl.vehicle.physics.advance_rows`` over the host's stacked state
(``physics.BodyRows``; every body is a row), then each vehicle handles its outcome and sends
its next step's telemetry, as it would have at once. Per vehicle nothing is reordered: any
other input for a vehicle whose step is pending first steps that vehicle alone, and its
wall-clock duties wait until its step is done (as they come after it on its own).
``advance_rows`` applies per row the very operations of a one-vehicle ``advance``, so the
telemetry is bit for bit that of one process per vehicle; only when it is sent changes. The
batch waits for the vehicles whose clocks are at the same step (in a lockstep swarm all of
them); one whose command does not come waits as on its own (its re-send timer is unchanged)
and holds the others up by :data:`BATCH_WAIT_S` at most; one left behind at an earlier step
(no longer flown) is not waited for.

Real time: each vehicle is paced by the wall clock on its own, as in its own process.
"""

from __future__ import annotations

import logging
import math
import os
import select
import time
from pathlib import Path

import numpy as np

from protocol.frames import odometry_fields_rows
from protocol.framing import odometry_payloads
from protocol.link import MavlinkLink
from protocol.ports import MAX_INSTANCE
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.loop import RECV_SIZE, EventLoop, Shutdown, stopped_by_signals, wait_then_drain
from sitl.vehicle.physics import BodyRows, advance_rows, compile_rows
from sitl.vehicle.sched import set_scheduling
from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

_yield = getattr(os, "sched_yield", lambda: time.sleep(0))
#: lockstep: the longest a vehicle whose command came waits for the commands of the other
#: hosted vehicles at its step before the batch is stepped without them (the ground sends its
#: commands in a row, ~10-20 us apart; a lost one must not hold the others up for a re-send
#: interval, 20 ms by default)
BATCH_WAIT_S = 0.005
#: datagrams read from one socket before the next socket gets its turn
READS_PER_SOCKET = 64


def parse_instances(text: str) -> list[int]:
    """``0-11``, ``0,3,5-7``: the instances, in the order given; ValueError for anything
    else (empty, reversed ranges, repeats, outside 0..MAX_INSTANCE)."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"--instances {text!r}: expected instances like 0-11 or "
                             "0,3,5-7") from None
        if not 0 <= a <= b <= MAX_INSTANCE:
            raise ValueError(f"--instances {text!r}: {part!r} is not a range within "
                             f"0..{MAX_INSTANCE}")
        out.extend(range(a, b + 1))
    if len(set(out)) != len(out):
        raise ValueError(f"--instances {text!r}: an instance is given twice")
    return out


def format_instances(instances: list[int]) -> str:
    """The shortest ``--instances`` text of ``instances`` (``0-5``, ``0,3,5-7``)."""
    parts: list[str] = []
    i = 0
    while i < len(instances):
        j = i
        while j + 1 < len(instances) and instances[j + 1] == instances[j] + 1:
            j += 1
        parts.append(str(instances[i]) if i == j else f"{instances[i]}-{instances[j]}")
        i = j + 1
    return ",".join(parts)


def rss_kb() -> int:
    """This process's resident set size (kB, /proc/self/status VmRSS; 0 where unknown)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def process_age_s() -> float:
    """Seconds since this process started (Linux /proc; NaN where unknown)."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return float("nan")


class Host:
    """The vehicles of ``cfgs`` in this process (module docstring); single-threaded."""

    def __init__(self, cfgs: list[AirframeConfig]) -> None:
        if not cfgs:
            raise ValueError("a host needs at least one vehicle")
        self.vehicles = [Airframe(c) for c in cfgs]
        n = len(self.vehicles)
        self.rows = BodyRows(n)
        self.row_of: dict[int, int] = {}
        for i, v in enumerate(self.vehicles):
            v.body.bind_rows(self.rows, i)
            self.row_of[id(v)] = i
        self.lockstep = all(v.lockstep for v in self.vehicles)
        self.spin_s = max(v.spin_s for v in self.vehicles) if self.lockstep else 0.0
        self.duties: list[EventLoop] = []
        self.poller = select.poll()
        self.by_fd: dict[int, tuple[int, MavlinkLink]] = {}
        # lockstep batches: a vehicle whose clock runs is counted at its step's time
        self.pending: list[int] = []
        self.is_pending = [False] * n
        self.at_t: list[int | None] = [None] * n  # the step time it is counted at
        self.count_at: dict[int, int] = {}  # vehicles whose clock runs, by step time
        self.pending_at: dict[int, int] = {}  # of them, those whose command came
        self.batch_t0 = 0.0
        self.p_src: list[np.ndarray | None] = [None] * n  # the P each row was copied from
        self.calls = self.stepped = self.waits = self.singles = 0
        # wall-clock duties
        self.deadline = [0.0] * n
        self.next_due = 0.0
        self.touched = [False] * n  # real time: input or physics since its last duties
        self.any_touched = False
        self.opened: list[Airframe] = []

    # -- set-up ---------------------------------------------------------------------------
    def open(self) -> None:
        """Bind every vehicle's links, compile the physics (before the ready lines)."""
        try:
            for v in self.vehicles:
                try:
                    v.open()
                except BaseException as exc:
                    for link in v.links:  # not Airframe.close: its replay state was not read
                        link.close()
                    if isinstance(exc, OSError):  # say which of the vehicles could not bind
                        raise OSError(f"instance {v.cfg.instance} (local port "
                                      f"{v.cfg.bind_host}:{v.cfg.local_port}): {exc}") from exc
                    raise
                self.opened.append(v)
        except BaseException:
            self.close()
            raise
        compile_rows()
        X = np.zeros((1, 13))
        X[0, 6] = 1.0
        F = np.empty((1, 13))
        odometry_fields_rows(X, F)
        odometry_payloads([0], F)  # loaded before the first step
        for i, v in enumerate(self.vehicles):
            if v.lockstep:
                v.defer_step = self._defer
            self.duties.append(EventLoop(v))
            for link in v.links:
                self.poller.register(link.fileno(), select.POLLIN)
                self.by_fd[link.fileno()] = (i, link)

    def close(self) -> None:
        """Close every opened vehicle (its links, its signing replay state)."""
        for v in self.opened:
            try:
                v.close()
            except Exception:  # noqa: BLE001 - close the others
                log.exception("closing sysid %s", v.sysid)
            log.info("%s", v.summary())
        self.opened = []

    def ready_lines(self) -> list[str]:
        """One ready line per vehicle (each the line its own process prints)."""
        return [v.ready_line() for v in self.vehicles]

    def host_line(self, word: str) -> str:
        insts = format_instances([v.cfg.instance for v in self.vehicles])
        return (f"quadswarm-airframe-host {word} instances={insts} "
                f"vehicles={len(self.vehicles)} rss_kb={rss_kb()}")

    # -- lockstep batches -----------------------------------------------------------------
    def _defer(self, v: Airframe) -> None:
        """``Airframe.defer_step``: ``v``'s command for its step came."""
        i = self.row_of[id(v)]
        t = v.t_us
        if self.at_t[i] is None:  # its clock has just started: counted from now on
            self.at_t[i] = t
            self.count_at[t] = self.count_at.get(t, 0) + 1
        self.pending.append(i)
        self.is_pending[i] = True
        self.pending_at[t] = self.pending_at.get(t, 0) + 1
        if len(self.pending) == 1:
            self.batch_t0 = time.monotonic()

    def complete(self) -> bool:
        """Every vehicle at the pending steps' times has its command (vehicles left behind
        at an earlier step, e.g. no longer flown, are not waited for)."""
        return all(k >= self.count_at[t] for t, k in self.pending_at.items())

    def maybe_flush(self, now: float) -> None:
        """Step the pending batch when it is complete or has waited long enough."""
        if not self.pending:
            return
        if self.complete():
            self.flush()
        elif now - self.batch_t0 >= BATCH_WAIT_S:
            self.waits += 1
            self.flush()

    def flush(self) -> None:
        """The pending vehicles' physics (one ``advance_rows`` per group of equal physics
        step and gravity), then each vehicle's outcome and next step's telemetry."""
        pending, self.pending = self.pending, []
        self.pending_at.clear()
        groups: dict[tuple[int, float, float], list[int]] = {}
        for i in pending:
            self.is_pending[i] = False
            v = self.vehicles[i]
            if v.crashed:  # as Airframe.physics: down, the state stays as it is
                v.body.cmd[0, :] = 0.0
                continue
            P = v.body.P
            if P is not self.p_src[i]:  # a parameter changed (Body.pack makes a new P)
                self.rows.P[i] = P
                self.p_src[i] = P
            groups.setdefault((v.nsub, float(P[0]), float(P[1])), []).append(i)
        outcome: dict[int, int] = {}
        r = self.rows
        for (nsub, _, _), rows in groups.items():
            idx = np.array(rows, dtype=np.int64)
            ev = np.zeros(len(rows), dtype=np.int64)
            advance_rows(r.X, r.motor, r.cmd, r.P, r.frozen, r.landed, idx, nsub, ev)
            outcome.update(zip(rows, ev.tolist(), strict=True))
            self.calls += 1
            self.stepped += len(rows)
        # Each vehicle's outcome first, then the next step's ODOMETRY payloads of all in one
        # pass (odometry_fields_rows: state_to_mavlink's bits), then each one's telemetry.
        stepping = []
        for i in pending:
            if i in outcome and not self._guarded(i, self.vehicles[i].on_physics, outcome[i]):
                continue  # an error in its outcome: the clock stays, as on its own
            stepping.append(i)
        if not stepping:
            return
        idx = np.array(stepping, dtype=np.int64)
        F = np.empty((len(stepping), 13))
        odometry_fields_rows(r.X[idx], F)
        payloads = odometry_payloads(
            [(self.vehicles[i].k + 1) * self.vehicles[i].period_us for i in stepping], F)
        for i, odo in zip(stepping, payloads, strict=True):
            self._end_step(i, None, odo)

    def step_one(self, i: int) -> None:
        """Step pending vehicle ``i`` alone (its own ``advance``: the same bits), leaving the
        others' batch as it is: more input for it came first (e.g. a command the ground sent
        again after the vehicle's re-sent telemetry, stale once it has stepped)."""
        v = self.vehicles[i]
        self.pending.remove(i)
        self.is_pending[i] = False
        t = v.t_us
        self.pending_at[t] -= 1
        if not self.pending_at[t]:
            del self.pending_at[t]
        self.singles += 1
        self._end_step(i, lambda: v.physics(v.nsub))

    def _end_step(self, i: int, physics, odometry: bytes | None = None) -> None:
        """Vehicle ``i``'s step after its physics (``physics()`` first when given): the
        clock, the next telemetry (``odometry``: its payload, made in the batch), the step
        counts; an error there is logged and counted as a datagram's error on its own
        would be, never the end of the host."""
        self._guarded(i, self._finish_step, i, physics, odometry)

    def _finish_step(self, i: int, physics, odometry: bytes | None) -> None:
        v = self.vehicles[i]
        if physics is not None:
            physics()
        v.end_step(odometry)
        self._recount(i, v.t_us)

    def _guarded(self, i: int, f, *args) -> bool:
        """``f(*args)`` for vehicle ``i``; an error is logged and counted as in
        :meth:`_end_step` (False)."""
        try:
            f(*args)
            return True
        except Shutdown:
            raise
        except Exception:  # noqa: BLE001 - one vehicle's error must not stop the others
            v = self.vehicles[i]
            log.exception("error ending the step of sysid %s", v.sysid)
            v.counters["QS_RX_BAD"] += 1
            return False

    def _recount(self, i: int, t: int) -> None:
        old = self.at_t[i]
        if old is not None:
            self.count_at[old] -= 1
            if not self.count_at[old]:
                del self.count_at[old]
        self.at_t[i] = t
        self.count_at[t] = self.count_at.get(t, 0) + 1

    # -- input ----------------------------------------------------------------------------
    def _read(self, i: int, link: MavlinkLink) -> bool:
        try:  # the socket directly, as EventLoop.read
            data, addr = link.sock.recvfrom(RECV_SIZE)
        except OSError:
            return False
        if self.is_pending[i]:  # its step first: nothing overtakes it (module docstring)
            self.step_one(i)
        v = self.vehicles[i]
        try:
            v.on_datagram(link, data, addr)
        except Shutdown:
            raise
        except Exception:  # a bug must not take the vehicles down: log, count, go on
            log.exception("error handling a datagram from %s", addr)
            v.counters["QS_RX_BAD"] += 1
        return True

    def _handle(self, events: list[tuple[int, int]]) -> bool:
        got = False
        for fd, _ in events:
            i, link = self.by_fd[fd]
            v = self.vehicles[i]
            if not v.lockstep:
                if v.started:
                    v.step_realtime(time.monotonic())  # the sub-steps before this input
                self.touched[i] = self.any_touched = True
            for _ in range(READS_PER_SOCKET):
                if not self._read(i, link):
                    break
                got = True
                if self.is_pending[i]:
                    break  # its step's command: the rest (if any) at the next poll, after it
        return got

    def drain(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for datagrams on any vehicle's links, handle them; in
        lockstep spin (``--spin-us``) for the next ones, as one vehicle does."""
        events = self.poller.poll(max(0, int(math.ceil(timeout_s * 1000.0))))
        got = self._handle(events)
        self.maybe_flush(time.monotonic())
        if not (got and self.spin_s > 0.0 and self.lockstep):
            return
        end = time.perf_counter() + self.spin_s
        while time.perf_counter() < end:
            events = self.poller.poll(0)
            if events:
                self._handle(events)
                self.maybe_flush(time.monotonic())
                end = time.perf_counter() + self.spin_s
                continue
            now = time.monotonic()
            self.maybe_flush(now)
            if now >= self.next_due:  # the wall-clock duties are not starved by spinning
                return
            _yield()

    # -- wall clock -----------------------------------------------------------------------
    def _timers(self, now: float) -> None:
        """Every vehicle's wall-clock duties that are due (real time: also after input or
        physics, as its own loop runs them on every turn), but those of a vehicle whose
        step is pending; the next deadline of all."""
        nxt = math.inf
        for i, v in enumerate(self.vehicles):
            d = self.deadline[i]
            if v.lockstep and v.started:
                d = min(d, v.last_emit_wall + v.resend_after())
            if self.is_pending[i]:
                # its command came: on its own it would have stepped and sent its telemetry
                # (no re-send due then); its duties wait for the batch, at most until the
                # batch's deadline (flushing here would cut the batch short whenever a step
                # takes longer than the re-send interval)
                nxt = min(nxt, self.batch_t0 + BATCH_WAIT_S)
                continue
            if now >= d or self.touched[i]:
                d = self.duties[i]._timers_guarded(now)
                self.touched[i] = False
            self.deadline[i] = d
            nxt = min(nxt, d)
        self.any_touched = False
        self.next_due = nxt

    def _step_realtime(self, now: float) -> float:
        """Real time: the physics every vehicle's clock has reached; the next tick of all."""
        nxt = math.inf
        for i, v in enumerate(self.vehicles):
            if not v.started:
                continue
            if now >= v.rt_next:
                v.step_realtime(now)
                self.touched[i] = self.any_touched = True
            nxt = min(nxt, v.next_tick_wall())
        return nxt

    def run(self) -> None:
        """Serve every vehicle until :class:`Shutdown`."""
        now = time.monotonic()
        for d in self.duties:
            d.next_report = now + d.v.cfg.report_s
        while True:
            now = time.monotonic()
            tick = math.inf if self.lockstep else self._step_realtime(now)
            if now >= self.next_due or self.any_touched:
                self._timers(now)
            nxt = min(self.next_due, tick)
            if self.pending:
                nxt = min(nxt, self.batch_t0 + BATCH_WAIT_S)
            wait_then_drain(self.drain, nxt - time.monotonic(), self.lockstep)


def run_host(cfgs: list[AirframeConfig]) -> int:
    """Open every vehicle, print one ready line per vehicle and the host's line
    (``quadswarm-airframe-host ready instances=.. vehicles=.. rss_kb=.. startup_s=..``),
    serve until SIGINT/SIGTERM, print the stopped line (batch statistics); exit code 0."""
    host = Host(cfgs)
    host.open()
    sched = set_scheduling(cfgs[0].sched, host.lockstep)
    for v in host.vehicles:
        v.sched = sched
    try:
        with stopped_by_signals():
            for line in host.ready_lines():
                print(line, flush=True)
                log.info("%s", line)
            print(f"{host.host_line('ready')} startup_s={process_age_s():.2f}", flush=True)
            host.run()
    finally:
        host.close()
        mean = host.stepped / host.calls if host.calls else 0.0
        print(f"{host.host_line('stopped')} physics_calls={host.calls} "
              f"rows_stepped={host.stepped} rows_per_call={mean:.2f} "
              f"batch_timeouts={host.waits} stepped_alone={host.singles}", flush=True)
    return 0


__all__ = ["BATCH_WAIT_S", "Host", "format_instances", "parse_instances", "process_age_s",
           "rss_kb", "run_host"]
