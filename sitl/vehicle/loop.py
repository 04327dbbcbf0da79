"""The vehicle's event loop: sockets, timers and pacing on one thread.

Lockstep: nothing to pace, the loop wakes on the next command at once; with ``spin_us``
it busy-polls (yielding the CPU) that long for the next command after each datagram, which
skips the wake-up of a blocking wait for us and for the ground's send. Real time: physics
steps at the wall clock's pace (``Airframe.step_realtime``), sleeping the last
milliseconds (poll()'s milliseconds are too coarse). Wall-clock duties (:meth:`timers`):
wall streams, idle telemetry before the start, the lockstep re-send, the failsafe, the
dropped-input report, peer expiry, the signing replay state's periodic save and the
background name lookups.
"""

from __future__ import annotations

import logging
import math
import os
import select
import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from protocol.link import RESOLVE_RETRY_S, MavlinkLink
from protocol.mavlink import M
from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

_yield = getattr(os, "sched_yield", lambda: time.sleep(0))
RECV_SIZE = 8192
TIMER_RETRY_S = 0.01  # after an error in the wall-clock duties, try again this soon


class Shutdown(Exception):
    """Raised by the signal handler to leave the loop."""


@contextmanager
def stopped_by_signals() -> Iterator[None]:
    """SIGINT or SIGTERM ends the block (:class:`Shutdown`, swallowed here); the previous
    handlers are back when it ends, however it ends."""

    def stop(signum, frame):
        raise Shutdown()

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    except Shutdown:
        pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class EventLoop:
    """Runs one :class:`Airframe` until :class:`Shutdown`."""

    def __init__(self, vehicle: Airframe) -> None:
        self.v = vehicle
        self.poller = select.poll()
        self.by_fd: dict[int, MavlinkLink] = {}
        for link in vehicle.links:
            self.poller.register(link.fileno(), select.POLLIN)
            self.by_fd[link.fileno()] = link
        self.running = True
        self.next_report = 0.0
        self.next_resolve = 0.0
        self.reported_bad = 0

    def timers(self, now: float) -> float:
        """Run the wall-clock duties; return the next monotonic deadline."""
        v = self.v
        v.streams.wall_tick(v, now)
        nxt = now + 0.25
        if not v.started:
            v.streams.idle_tick(v, now, v.resend_s)
            nxt = min(nxt, now + v.resend_s)
        elif v.lockstep:
            due = v.last_emit_wall + v.resend_after()
            if now >= due:
                v.count("QS_TX_RESEND")
                v.last_emit_wall = now
                v.streams.resend_step(v)
                due = now + v.resend_after()
            nxt = min(nxt, due)
        else:
            if v.failsafe.due(v, now):
                v.failsafe.enter(v, now)
            fs = v.failsafe.deadline(v)
            if fs is not None:
                nxt = min(nxt, fs)
        if now >= self.next_report:
            self.next_report = now + v.cfg.report_s
            self._report()
            for link in v.links:
                link.expire_peers(now)
        if v.signing_state is not None:
            v.signing_state.maybe_save(now)
        if now >= self.next_resolve:
            self.next_resolve = now + RESOLVE_RETRY_S
            for link in v.links:
                link.install_resolved()
        nxt = min(nxt, self.next_report)
        if any(link.unresolved for link in v.links):
            nxt = min(nxt, self.next_resolve)
        return min(nxt, v.streams.next_wall_due(now))

    def _timers_guarded(self, now: float) -> float:
        """:meth:`timers`; an error there (a bug, a message that cannot be sent) is logged
        and counted (QS_TX_ERROR), never the end of the vehicle."""
        try:
            return self.timers(now)
        except Shutdown:
            raise
        except Exception:  # noqa: BLE001 - the vehicle must not die of one message
            log.exception("error in the wall-clock duties")
            self.v.count("QS_TX_ERROR")
            return now + TIMER_RETRY_S

    def _report(self) -> None:
        """A STATUSTEXT and a log line while the dropped-input count grows."""
        v = self.v
        bad = v.counters["QS_RX_BAD"]
        if bad != self.reported_bad:
            text = f"rx dropped {bad} (+{bad - self.reported_bad}), see QS_RX_*"
            v.statustext(M.MAV_SEVERITY_WARNING, text)
            log.warning("%s: %s", text, {k: n for k, n in v.counters.items() if n})
            self.reported_bad = bad

    def read(self, link: MavlinkLink) -> bool:
        """Handle one datagram of ``link`` if there is one."""
        try:  # the socket directly, not MavlinkLink.recv: this is the spin loop's poll
            data, addr = link.sock.recvfrom(RECV_SIZE)
        except OSError:  # BlockingIOError: nothing there; ICMP errors are not counted
            return False
        try:
            self.v.on_datagram(link, data, addr)
        except Shutdown:
            raise
        except Exception:  # a bug must not take the vehicle down: log, count, go on
            log.exception("error handling a datagram from %s", addr)
            self.v.counters["QS_RX_BAD"] += 1
        return True

    def drain(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for datagrams and handle what came (then spin)."""
        ms = max(0, int(math.ceil(timeout_s * 1000.0)))
        got = False
        events = self.poller.poll(ms)
        v = self.v
        if events and v.started and not v.lockstep:
            v.step_realtime(time.monotonic())  # the sub-steps before this input came
        for fd, _ in events:
            link = self.by_fd[fd]
            for _ in range(64):
                if not self.read(link):
                    break
                got = True
        if got and v.spin_s > 0.0 and v.lockstep:
            # polling for the next command skips the wake-up of a blocking wait, for us and
            # for the ground's send (tens of us each on a VM); yielding between polls hands
            # the CPU to any process that has work (costs CPU while spinning)
            link = v.links[0]
            end = time.perf_counter() + v.spin_s
            while time.perf_counter() < end:
                if self.read(link):
                    end = time.perf_counter() + v.spin_s
                else:
                    _yield()

    def run(self) -> None:
        v = self.v
        self.next_report = time.monotonic() + v.cfg.report_s
        deadline = 0.0
        while self.running:
            now = time.monotonic()
            if v.started and not v.lockstep:
                v.step_realtime(now)
            if v.lockstep and v.started:
                deadline = min(deadline, v.last_emit_wall + v.resend_after())
            if now >= deadline or not v.lockstep:
                deadline = self._timers_guarded(now)
            nxt = deadline
            if v.started and not v.lockstep:
                nxt = min(nxt, v.next_tick_wall())
            wait_then_drain(self.drain, nxt - time.monotonic(), v.lockstep)


def wait_then_drain(drain: Callable[[float], None], wait: float, lockstep: bool) -> None:
    """Wait ``wait`` s for input and handle it (``drain(timeout)``). Lockstep: nothing to
    pace, wake on the next command at once (a blind sleep before a wall-clock duty would
    hold the whole swarm's step up). Real time: poll until the last 1.5 ms, then sleep:
    poll()'s milliseconds are too coarse for the pacing."""
    if lockstep:
        drain(max(0.0, wait))
    elif wait > 0.002:
        drain(wait - 0.0015)
    elif wait > 0:
        time.sleep(wait)
        drain(0)
    else:
        drain(0)


__all__ = ["EventLoop", "Shutdown", "RECV_SIZE", "stopped_by_signals", "wait_then_drain"]
