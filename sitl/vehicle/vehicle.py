"""The vehicle's state machine: one simulated quadrotor behind MAVLink 2 links on UDP.

:class:`Airframe` composes the physics (``physics.Body``), the telemetry streams
(``streams``), the parameter server (``params``), the command handlers (``commands``) and
the failsafe (``failsafe``) around its clock and arm state; ``loop`` runs it.

Clock: in lockstep (default) step k's telemetry is sent and the clock advances by one
control period (physics at QS_PHYS_RATE with the thrusts held) only when the
HIL_ACTUATOR_CONTROLS for step k's ``time_usec`` arrives; commands for other steps are
dropped (QS_RX_STALE); while none comes, step k's ODOMETRY is re-sent every QS_RESEND_MS
(QS_TX_RESEND). The same configuration and commands give identical telemetry payloads. In
real time physics is paced by the wall clock, commands are applied as they arrive and held
(``failsafe`` on command loss). Either way the clock does not start before the first arm or
actuator command. Thrust is applied only while the vehicle is armed *and* the command
carries the armed flag. After ground contact (z <= 0) the vehicle stays down, disarmed,
CRITICAL, and keeps reporting; a non-finite or diverged state (``physics.STATE_LIMIT``) is a
crash too (QS_NONFINITE): the last finite state is kept and reported. Bad input is dropped
and counted (QS_RX_*); a message that cannot be packed is counted (QS_TX_ERROR), never
raised. Telemetry streams go to the configured remote and, with signing, to peers whose
frames passed the signature check; without signing a sender gets only the answers to its
requests. The protocol in full: ``docs/protocol.md``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from protocol import mavlink as pm
from protocol.framing import Frame, fast_hil_actuator_controls
from protocol.link import RESOLVE_RETRY_S, MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.params import COUNTER_NAMES, RX_DROP_COUNTERS
from protocol.signing import StreamVerifier
from sitl.vehicle import commands
from sitl.vehicle.commander import Commander
from sitl.vehicle.config import AirframeConfig, Timing, control_timing
from sitl.vehicle.failsafe import Failsafe
from sitl.vehicle.params import ParamServer, commander_values
from sitl.vehicle.physics import GROUND_CONTACT, LIFTOFF, NONFINITE, TOUCHDOWN, Body
from sitl.vehicle.signing_state import SigningState
from sitl.vehicle.streams import GCS_STEP_STREAMS, STEP_STREAMS, Streams

log = logging.getLogger("quadswarm.airframe")

#: real time: the longest hold-up caught up with (beyond it, the process was stopped)
RT_CATCHUP_MAX_S = 1.0

_HIL_ID = M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_HIL = M.MAVLink_hil_actuator_controls_message
assert _HIL.ordered_fieldnames == ["time_usec", "flags", "controls", "mode"]
_HIL_UNPACK = _HIL.unpacker
_HIL_SIZE = _HIL_UNPACK.size
#: the link's refusal reasons -> the vehicle's counters (socket errors are not counted)
_REFUSED = {"garbage": "QS_RX_GARBAGE", "truncated": "QS_RX_TRUNC", "crc": "QS_RX_CRC",
            "unknown": "QS_RX_UNKNOWN", "flags": "QS_RX_GARBAGE", "decode": "QS_RX_CRC",
            "unsigned": "QS_RX_UNSIGNED", "badsig": "QS_RX_BADSIG", "replay": "QS_RX_REPLAY"}
RESOLVE_FIRST_WAIT_S = 0.5
TX_ERRORS_LOGGED = 10  # the first few send errors are logged, all are counted
#: lockstep re-send: this many times the ground's usual answer time at least (resend_after)
RESEND_PATIENCE = 4.0


class Airframe:
    """One vehicle (module docstring); single-threaded."""

    def __init__(self, cfg: AirframeConfig) -> None:
        self.cfg = cfg
        self.sysid, self.compid = cfg.sysid, cfg.compid
        self.lockstep = cfg.lockstep
        self.key = cfg.signing_key
        self.sched = "normal"  # the CPU scheduling policy in force (sitl.vehicle.sched)
        self.timing: Timing = control_timing(cfg.control_rate_hz, cfg.physics_rate_hz)
        self.nsub, self.period_us = self.timing.nsub, self.timing.period_us
        self.body = Body(cfg, self.timing.dt_s)
        self.streams = Streams(cfg, self.body.X[0])
        self.params = ParamServer(self)
        self.personality = cfg.personality
        self.commander = Commander(self, commander_values())
        self.failsafe = Failsafe(cfg.fs_timeout_s, cfg.fs_action)
        self.motor_map = tuple(cfg.motor_map)
        self.resend_s = cfg.resend_ms / 1000.0
        self.spin_s = cfg.spin_us / 1e6
        self.links: list[MavlinkLink] = []
        self.verifier = StreamVerifier(self.key) if self.key is not None else None
        self.signing_state = (SigningState(cfg.signing_state_path, self.verifier)
                              if self.verifier is not None and cfg.signing_state_path
                              else None)
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        self.k = 0  # control step
        self.t_us = 0  # simulation time of step k
        self.sub_step = 0  # real time: physics steps into the control period
        self.started = False
        self.armed = False
        self.crashed = False
        self.last_cmd_time_usec = -1
        self.rt_next = float("inf")  # real time: monotonic time of the next physics step
        self.last_cmd_wall = self.last_emit_wall = time.monotonic()
        self.cmd_wait_s = 0.0  # lockstep: the ground's usual answer time (resend_after)
        self.step_sent_wall = self.last_emit_wall  # ... measured from the step's telemetry
        #: lockstep: called with the vehicle instead of stepping its physics and sending the
        #: next step's telemetry; the caller (``sitl.vehicle.host``) then steps the physics
        #: and calls :meth:`on_physics` and :meth:`end_step`. None: stepped here at once.
        self.defer_step: Callable[[Airframe], None] | None = None

    # -- set-up ---------------------------------------------------------------------------
    def set_rates(self, control_rate_hz: float, physics_rate_hz: float) -> None:
        """New rates (ValueError if the rate rule refuses them)."""
        t = control_timing(control_rate_hz, physics_rate_hz)
        self.timing = t
        self.nsub, self.period_us = t.nsub, t.period_us
        self.body.dt = t.dt_s
        self.streams.set_period(t.period_us)

    def open(self) -> None:
        """Bind the links and compile the physics (before the ready line)."""
        cfg = self.cfg
        self._open_link("offboard", cfg.local_port,
                        (cfg.remote_host, cfg.remote_port) if cfg.remote_port else None,
                        STEP_STREAMS, 0)
        if cfg.gcs:
            self._open_link("gcs", cfg.gcs_local_port,
                            (cfg.gcs_remote_host, cfg.gcs_remote_port), GCS_STEP_STREAMS, 1)
        if self.signing_state is not None:
            self.signing_state.open()
        self.compile()

    def compile(self) -> None:
        """Compile (or load from numba's cache) the physics and the autopilot; no sockets
        needed (a launcher compiles once before it starts many vehicles)."""
        self.body.compile()
        self.commander.compile()

    def _open_link(self, name: str, port: int, peer: tuple[str, int] | None,
                   step_streams: dict, link_id: int) -> None:
        link = MavlinkLink(udp_socket(self.cfg.bind_host, port), self.sysid, self.compid,
                           key=self.key, link_id=link_id, name=name, verifier=self.verifier,
                           on_refused=self._refused, on_tx_error=self._tx_error)
        self.links.append(link)
        self.streams.add_link(link, step_streams, self.period_us)
        if peer is not None:
            link.resolve_in_background(peer[0], int(peer[1]), RESOLVE_FIRST_WAIT_S)
            if link.unresolved:
                log.warning("%s link: %s does not resolve yet; looking it up every %g s, "
                            "answering requests meanwhile", name, peer[0], RESOLVE_RETRY_S)

    def close(self) -> None:
        """Close the links; save the signing replay state (a clean end)."""
        for link in self.links:
            link.close()
        if self.signing_state is not None:
            self.signing_state.save(clean=True)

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

    # -- status ---------------------------------------------------------------------------
    @property
    def mode(self):
        """The PX4 flight mode (``protocol.px4.Mode``)."""
        return self.commander.mode

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE_* (EXTENDED_SYS_STATE)."""
        return self.commander.landed_state()

    def armable(self) -> str | None:
        """None when arming would be accepted, else why not."""
        return self.commander.arm_refusal()

    def disarm(self, why: str) -> None:
        if self.armed:
            log.info("disarmed at t=%.3f s (%s)", self.t_us / 1e6, why)
        self.armed = False
        self.body.cmd[:] = 0.0

    @property
    def system_status(self) -> int:
        if self.crashed or self.failsafe.active:
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n
        if name in RX_DROP_COUNTERS:
            self.counters["QS_RX_BAD"] += n

    def _refused(self, why: str) -> None:
        name = _REFUSED.get(why)
        if name is not None:
            self.count(name)

    def _tx_error(self, exc: Exception) -> None:
        """A message that could not be built or packed (e.g. a float32 overflow): counted
        in QS_TX_ERROR and logged (the first few), never raised."""
        self.count("QS_TX_ERROR")
        if self.counters["QS_TX_ERROR"] <= TX_ERRORS_LOGGED:
            log.error("telemetry not sent: %s: %s", type(exc).__name__, exc)

    def statustext(self, severity: int, text: str) -> None:
        self.streams.send_all(pm.statustext(severity, text))

    def summary(self) -> str:
        c = {k: n for k, n in self.counters.items() if n}
        return (f"airframe sysid={self.sysid} stopped at t={self.t_us / 1e6:.3f} s, step {self.k}, "
                f"crashed={self.crashed}, counters {c}")

    # -- clock and physics ----------------------------------------------------------------
    def start_clock(self) -> None:
        if self.started:
            return
        self.started = True
        now = time.monotonic()
        self.rt_next = now + self.body.dt
        self.last_cmd_wall = now
        self.last_emit_wall = self.step_sent_wall = now
        self.streams.start(self.t_us)
        log.info("clock started at t=%.3f s (%s)", self.t_us / 1e6,
                 "lockstep" if self.lockstep else "real time")

    def physics(self, nsub: int) -> None:
        if self.crashed:  # down (or diverged): the state stays as it is
            self.body.cmd[0, :] = 0.0
            return
        self.on_physics(self.body.advance(nsub))

    def on_physics(self, outcome: int) -> None:
        """What the physics steps returned (``physics.advance``): the commander's touchdown
        or lift-off, or the crash."""
        if outcome == TOUCHDOWN:
            self.commander.on_touchdown()
        elif outcome == LIFTOFF:
            self.commander.on_liftoff()
        elif outcome in (GROUND_CONTACT, NONFINITE):
            self._crash(outcome)

    def _crash(self, outcome: int) -> None:
        """Ground contact, or a non-finite state (counted in QS_NONFINITE: the last finite
        state is kept and reported): disarmed, CRITICAL, no more integration."""
        self.crashed = True
        self.armed = False
        self.failsafe.active = False
        if outcome == NONFINITE:
            self.count("QS_NONFINITE")
            self.body.hold_still()
            text = f"crash: non-finite state at t={self.t_us / 1e6:.3f} s"
        else:
            self.body.rest_on_ground()
            text = f"crash: ground contact at t={self.t_us / 1e6:.3f} s"
        log.error(text)
        self.statustext(M.MAV_SEVERITY_CRITICAL, text)

    def step_setpoint(self) -> None:
        """Lockstep: an offboard setpoint answered the current step: the onboard autopilot's
        thrusts over one control period, then the next step's telemetry."""
        self.commander.control()
        self.step_lockstep()

    def resend_after(self) -> float:
        """Lockstep: how long a step's telemetry waits for its command before it is sent
        again: QS_RESEND_MS, or :data:`RESEND_PATIENCE` times the ground's usual answer
        time when that is longer (a 100-aircraft ground takes tens of ms a step; asking
        it twice a step only made it slower)."""
        return max(self.resend_s, RESEND_PATIENCE * self.cmd_wait_s)

    def step_lockstep(self) -> None:
        # the ground's answer time, averaged over ~10 steps (resend_after); from the step's
        # first telemetry, not a re-send's
        self.cmd_wait_s += 0.1 * (time.monotonic() - self.step_sent_wall - self.cmd_wait_s)
        if self.defer_step is not None:  # a host steps the physics of several vehicles at once
            self.defer_step(self)
            return
        self.physics(self.nsub)
        self.end_step()

    def end_step(self, odometry: bytes | None = None) -> None:
        """Lockstep, after the step's physics: the clock advances, the next step's telemetry
        (``odometry``: its ODOMETRY payload when a host made it, ``Streams.emit_step``)."""
        self.k += 1
        self.t_us = self.k * self.period_us
        self.streams.emit_step(self, odometry)
        self.last_emit_wall = self.step_sent_wall = time.monotonic()

    def step_realtime(self, now: float) -> None:
        """The physics steps the wall clock has reached, at most 10 control periods per call
        (the loop comes back at once while behind, so datagrams are still handled).

        A process held up by the machine catches up with the command it holds, keeping its
        simulation clock on the wall clock's and so in step with the rest of the swarm
        (stopping the catch-up after 0.1 s left it behind for the rest of the run, out of
        step with its neighbours). Only beyond :data:`RT_CATCHUP_MAX_S` (the process was
        stopped, not held up) does the clock resume from now, said on stderr."""
        dt = self.body.dt
        behind = now - self.rt_next
        if behind > RT_CATCHUP_MAX_S:
            log.warning("%.2f s behind real time at t=%.3f s: clock resumed from now (the "
                        "simulation is that much behind the wall clock from here)", behind,
                        self.t_us / 1e6)
            self.rt_next = now
        n = 0
        while now >= self.rt_next and n < 10 * self.nsub:
            if self.sub_step == 0:
                self.commander.control()  # the onboard autopilot, once per control period
            self.physics(1)
            self.rt_next += dt
            self.sub_step += 1
            n += 1
            if self.sub_step >= self.nsub:
                self.sub_step = 0
                self.k += 1
                self.t_us = self.k * self.period_us
                self.streams.emit_step(self)

    def next_tick_wall(self) -> float:
        """Real time: the monotonic time of the next control tick (the physics step that
        ends the period and sends its telemetry). Between ticks nothing is observable, so
        the loop sleeps until then or until a datagram comes; the sub-steps due by then are
        taken in one go (:meth:`step_realtime`, also called before a datagram is handled,
        so a command applies from the sub-step it arrived in, as before)."""
        return self.rt_next + (self.nsub - 1 - self.sub_step) * self.body.dt

    # -- input ----------------------------------------------------------------------------
    def on_datagram(self, link: MavlinkLink, data: bytes, addr: tuple[str, int]) -> None:
        """One datagram. With signing a sender whose frame passed the signature check
        becomes a telemetry peer; without, nobody does (only the configured remote gets the
        streams; a request is answered to the address that asked, ``commands``)."""
        signed = self.key is not None
        t = fast_hil_actuator_controls(data, signed)  # the per-step command, quickly
        if t is not None:
            if signed:
                if not link.verified(data):
                    return
                link.add_peer(addr, time.monotonic())
            if self.on_actuators(t):
                self.count("QS_RX_OK")
            return
        for frame in link.frames(data):
            if self.key is not None:
                link.add_peer(addr, time.monotonic())
            if frame.msgid == _HIL_ID:
                ok = self.on_actuators(_hil_fields(frame))
            else:
                msg = link.decode(frame)
                if msg is None:
                    continue
                ok = commands.on_message(self, link, msg, frame.sysid, frame.compid, addr)
            if ok:
                self.count("QS_RX_OK")

    def on_actuators(self, t: tuple) -> bool:
        """HIL_ACTUATOR_CONTROLS fields (wire order); False when dropped (and counted)."""
        time_usec, mode = t[0], t[18]  # t[1] = flags: bit 0 lockstep (informative)
        body = self.body
        thrusts = pm.decode_controls(t[2:18], body.fmax, body.reversible, self.motor_map)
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
        if self.armed and (mode & pm.MODE_ARMED) and not self.crashed:
            body.command(thrusts)
        else:
            body.cmd[0, :] = 0.0
        self.commander.on_direct()
        self.start_clock()
        if self.lockstep:
            self.step_lockstep()
        else:
            self.last_cmd_wall = time.monotonic()
            self.failsafe.clear(self)
        return True


def _hil_fields(frame: Frame) -> tuple:
    """The fields of a checked HIL_ACTUATOR_CONTROLS frame (MAVLink 2 truncates zeros)."""
    payload = frame.payload
    if len(payload) < _HIL_SIZE:
        payload = payload + bytes(_HIL_SIZE - len(payload))
    return _HIL_UNPACK.unpack(payload[:_HIL_SIZE])


__all__ = ["Airframe", "RESOLVE_FIRST_WAIT_S"]
