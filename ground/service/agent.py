"""One aircraft's agent: its MAVLink link to its airframe and what it knows of that airframe.

:class:`Agent` owns one :class:`protocol.link.MavlinkLink` (UDP ``14540 + I``, PX4's offboard
port; ``protocol.ports``). It keeps only frames whose source system is its airframe (others
are counted), is pinned to the airframe's address from the first frame it hears (the link's
default peer). Without signing, datagrams from any other address are dropped and counted,
they never re-point it. With signing the signature is the protection: an authenticated
frame of the airframe (fresh timestamp) from another address re-points it (counted), so a
genuine frame that an on-path attacker replays from elsewhere before the original arrives
(e.g. the original lost in a flood) cannot lock the agent onto the attacker's address for
good; the next genuine frame moves it back. In lockstep it takes only the
telemetry of the step it waits for (``time_usec`` of the current step + the airframe's
control period, or the current step's re-send); any other time is dropped and counted, so
a forged ``time_usec = 1e15`` cannot end a run. It reads the airframe's physical parameters
with the parameter protocol (the controller uses those, not the scenario's, so
heterogeneous swarms work), takes ODOMETRY as its state (NED/FRD -> the paper's frames in
``protocol.frames``) and answers with HIL_ACTUATOR_CONTROLS, or, on the attitude link
(``link_kind="attitude"``, docs/attitude-link.md), with SET_ATTITUDE_TARGET (the stage-1
attitude setpoint; its ``time_boot_ms`` is the step's ``time_usec // 1000``, which is how
the vehicle knows the step it answers). Message semantics: ``docs/protocol.md``.

Datagrams holding one ODOMETRY take the fast path (:func:`protocol.framing.fast_odometry`;
signed: the link's verifier checks the datagram's signature hash, then its timestamp);
everything else goes through the link's checked frames (checksum, then the signature)
and pymavlink's decoder.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ground.control.agent import AircraftControl
from ground.control.batch import normalised_controls
from protocol import frames, ports
from protocol import mavlink as pm
from protocol.framing import (
    HIL_ACTUATOR_CONTROLS,
    fast_odometry,
    hil_actuator_controls_payload,
    lone_odometry_head,
    odometry_of_frame,
)
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.params import PARAM_BY_NAME, param_id_text
from protocol.setpoints import attitude_target_from_paper
from protocol.zenoh_schema import FLAG_ARMED, FLAG_CRASHED, FLAG_FAILSAFE, encode_state

log = logging.getLogger("quadswarm.ground")

#: after the last command of a step: the airframe re-sending that step's telemetry means
#: the command was lost
ROUND_COMMANDED = 4
LINKS = ("rotors", "attitude")
#: the attitude link's start-up phases (``Agent.phase``): streaming the step-0 setpoint
#: (re-sent on every re-sent telemetry), switching (armed, OFFBOARD requested: no
#: setpoint may reach the vehicle, it would answer step 0 in the mode it is in), flying
PHASE_STREAM, PHASE_SWITCH, PHASE_FLYING = "stream", "switch", "flying"


@dataclass
class LinkStats:
    """What one agent's link saw (``link_statistics`` of the summary)."""

    mavlink_rx: int = 0  # frames from our airframe, taken
    mavlink_ignored: int = 0  # checked frames from another system
    odometry_rx: int = 0
    odometry_skipped: int = 0  # real time: superseded by newer telemetry in the same read
    wrong_address: int = 0  # datagrams from an address other than the pinned airframe's
    repointed: int = 0  # signed links: the airframe's authenticated frames from a new address
    odometry_out_of_step: int = 0  # lockstep: ODOMETRY of a step not waited for
    odometry_nonfinite: int = 0  # ODOMETRY with a NaN or infinite field, dropped
    commands_tx: int = 0
    command_resends: int = 0
    airframe: dict[str, int] = field(default_factory=dict)  # its counters, read at the end


def agent_link(instance: int, bind_host: str, port: int, key: bytes | None) -> MavlinkLink:
    """The ground side of instance ``instance``'s link, bound to ``(bind_host, port)``."""
    return MavlinkLink(udp_socket(bind_host, port), ports.GROUND_SYSTEM_ID,
                       ports.GROUND_COMPONENT_ID, key=key, link_id=(instance % 255) + 1,
                       name=f"agent {ports.system_id(instance)}")


@dataclass(eq=False)
class Agent:
    """One aircraft's agent (module docstring). Every field is declared here; the service
    and the round machines change them only through the methods below or as the step's
    bookkeeping (``step`` .. ``round``)."""

    instance: int
    scenario: Any  # ground.scenario: the fallbacks of QS_GRAVITY / QS_CTRL_RATE, the gains
    link: MavlinkLink
    controller_name: str
    lockstep: bool = True  # take only the next step's telemetry (module docstring)
    link_kind: str = "rotors"  # "rotors": HIL_ACTUATOR_CONTROLS; "attitude": SET_ATTITUDE_TARGET
    aircraft_id: int = field(init=False)
    stats: LinkStats = field(default_factory=LinkStats)
    # the airframe's parameters and the controller built from them
    params: dict[str, float] = field(default_factory=dict)
    param_count: int | None = None
    control: AircraftControl | None = None
    ctrl_rate: float = field(init=False)  # Hz, the airframe's step rate
    period_us: int = 0  # the airframe's step, as it rounds it
    f_max: float = 0.0  # N, control 1.0
    reversible: bool = False
    # what the airframe reported
    arm_result: int | None = None  # COMMAND_ACK result of the last arm/disarm
    mode_result: int | None = None  # COMMAND_ACK result of the last DO_SET_MODE
    phase: str = PHASE_FLYING  # the attitude link's start-up phase (PHASE_*)
    armed: bool = False  # armed by us (the handshake completed)
    failsafe: bool = False  # its heartbeat says CRITICAL while armed
    crashed: bool = False  # its heartbeat said CRITICAL and disarmed (ground contact)
    crash_time_s: float | None = None  # the agent's time when it first saw the crash
    # the current step
    step: int = -1
    time_s: float = 0.0
    time_usec: int = -1
    t_rx: float = 0.0  # perf_counter of the step's telemetry
    held_usec: int = -1  # the step whose telemetry waits in a batch (Lockstep.held), if any
    state: np.ndarray | None = None  # (13,) paper state (sitl.model.state layout)
    acc: np.ndarray | None = None
    jerk: np.ndarray | None = None
    round: int = 0  # 1..3: that order published; ROUND_COMMANDED: command sent
    last_command: bytes | None = None
    last_rotors: np.ndarray = field(default_factory=lambda: np.zeros(4))
    last_setpoint: np.ndarray | None = None  # attitude link: the step's AT_* row
    done: bool = False

    def __post_init__(self) -> None:
        if self.link_kind not in LINKS:
            raise ValueError(f"link_kind must be one of {LINKS}, got {self.link_kind!r}")
        self.aircraft_id = ports.system_id(self.instance)
        self.ctrl_rate = self.scenario.control_rate_hz
        if self.link_kind == "attitude":
            self.phase = PHASE_STREAM

    # -- link ---------------------------------------------------------------------------
    @property
    def peer(self) -> tuple[str, int] | None:
        """The airframe's address once heard."""
        return self.link.default_peer

    def send(self, msg) -> None:
        """Send a pymavlink message to the airframe (nothing before it is heard)."""
        if self.link.peer_list:
            self.link.send(msg)

    def send_bytes(self, frame: bytes) -> None:
        if self.link.peer_list:
            self.link.send_bytes(frame)

    def receive(self, held: list | None = None) -> list:
        """Every message from our airframe waiting on the socket (module docstring). In
        lockstep the read stops at the first ODOMETRY: the step's telemetry is in, and
        anything behind it waits for the next poll (saves a read that finds nothing).
        With ``held`` (the lockstep's batch, :meth:`hold`), a datagram of one ODOMETRY is
        checked as on the fast path and, when it is a new step, its fields are left to the
        batch instead of decoded here."""
        out = []
        link = self.link
        stats = self.stats
        target = self.aircraft_id
        verifier = link.verifier
        fast = verifier is None
        while True:
            got = link.recv()
            if got is None:
                return out
            data, addr = got
            pinned = link.default_peer
            moved = pinned is not None and addr != pinned
            if moved and fast:
                stats.wrong_address += 1  # unsigned: never re-points the link
                continue
            # the per-step message without pymavlink or the frame scan (signed: verified
            # first, as the link's checked frames are)
            if held is not None:
                got = lone_odometry_head(data, not fast)
                if got is not None:
                    if fast or link.verified(data):
                        if data[5] != target:  # the frame's system id
                            stats.mavlink_ignored += 1
                        else:
                            self._took(addr, pinned, moved)
                            stats.odometry_rx += 1
                            self.hold(got, held)
                            return out
                    if moved:
                        stats.wrong_address += 1
                    continue
            odo = fast_odometry(data, not fast)
            if odo is not None:
                if fast or link.verified(data):
                    if odo.sysid != target:
                        stats.mavlink_ignored += 1
                    else:
                        moved = self._took(addr, pinned, moved)
                        out.append(odo)
                        if self.lockstep:
                            return out
            else:
                for frame in link.frames(data):
                    if frame.sysid != target:
                        stats.mavlink_ignored += 1
                        continue
                    m = odometry_of_frame(frame) or link.decode(frame)  # several frames
                    if m is not None:
                        moved = self._took(addr, pinned, moved)
                        out.append(m)
                        pinned = addr
            if moved:
                stats.wrong_address += 1  # nothing authenticated came from there

    def _took(self, addr, pinned, moved: bool) -> bool:
        """A checked (with signing: authenticated) message of our airframe from ``addr``:
        pins the link to it, or re-points it (counted) when it ``moved``; False (moved no
        longer)."""
        if pinned is None or moved:
            if moved:
                self.stats.repointed += 1
            self.link.set_default_peer(addr)
        self.stats.mavlink_rx += 1
        return False

    def hold(self, got: tuple[int, bytes], held: list) -> None:
        """ODOMETRY ``got`` = ``(time_usec, head)`` (``protocol.framing.lone_odometry_head``)
        of a checked datagram: a new step's goes into ``held`` as ``(agent, time_usec, head,
        perf_counter)`` for the lockstep's batch (``Lockstep.take_held``: the fields'
        check and conversion, then :meth:`take_state`); the rest as :meth:`admits` says."""
        t_us, head = got
        if self.admits(t_us):
            self.held_usec = t_us
            held.append((self, t_us, head, time.perf_counter()))

    def refused(self) -> int:
        """Datagram parts the link refused (junk, signing, decode, socket errors)."""
        return sum(self.link.rx_refused.values())

    # -- what the airframe reports --------------------------------------------------------
    def on_param_value(self, m) -> None:
        name = param_id_text(m.param_id)
        p = PARAM_BY_NAME.get(name)
        self.params[name] = p.decode(float(m.param_value)) if p is not None else float(
            m.param_value)
        self.param_count = m.param_count

    def on_command_ack(self, m) -> None:
        if m.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.arm_result = m.result
        elif m.command == M.MAV_CMD_DO_SET_MODE:
            self.mode_result = m.result

    def on_heartbeat(self, m) -> None:
        # The airframe reports CRITICAL both in failsafe (still armed) and after ground
        # contact (it disarms).
        critical = m.system_status == M.MAV_STATE_CRITICAL
        armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        self.failsafe = critical and armed
        if critical and not armed and self.armed and not self.crashed:
            self.crashed = True
            self.crash_time_s = self.time_s

    @property
    def flags(self) -> int:
        """The ``protocol.zenoh_schema`` flags of this agent's samples."""
        return ((FLAG_ARMED if self.armed else 0) | (FLAG_FAILSAFE if self.failsafe else 0)
                | (FLAG_CRASHED if self.crashed else 0))

    def build_controller(self) -> None:
        """The controller of the airframe's parameters (all read by now)."""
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
            controller=self.controller_name)
        self.ctrl_rate = p.get("QS_CTRL_RATE", self.scenario.control_rate_hz)
        self.period_us = int(round(1e6 / self.ctrl_rate))
        self.f_max = f_max
        self.reversible = reversible

    # -- telemetry and commands -----------------------------------------------------------
    def take_odometry(self, m) -> bool:
        """Take the ODOMETRY of a new step (True); a repeat of the commanded step is
        answered with the command again."""
        if not self.admits(m.time_usec):
            return False
        total = (m.x + m.y + m.z + m.q[0] + m.q[1] + m.q[2] + m.q[3] + m.vx + m.vy + m.vz
                 + m.rollspeed + m.pitchspeed + m.yawspeed)
        if total - total != 0.0:  # a NaN or an infinity among them
            self.drop_nonfinite(m.time_usec)
            return False
        self.take_state(m.time_usec, time.perf_counter(), frames.state_from_odometry(
            (m.x, m.y, m.z), m.q, (m.vx, m.vy, m.vz), (m.rollspeed, m.pitchspeed, m.yawspeed)))
        return True

    def admits(self, time_usec: int) -> bool:
        """Whether ODOMETRY stamped ``time_usec`` is a new step to take (its fields not yet
        looked at): not after the last step or before the controller exists, not the
        step held for a batch (:meth:`hold`), not older, in lockstep only the step waited
        for (else counted); a repeat of the commanded step is answered with the command
        again (the airframe re-sent it: our answer was lost)."""
        # The attitude link computes step 0's setpoint before arming (it is streamed first).
        if self.done or self.control is None or not (self.armed or self.link_kind == "attitude"):
            return False
        if time_usec == self.time_usec:
            if (self.last_command is not None and self.round == ROUND_COMMANDED
                    and self.phase != PHASE_SWITCH):
                # A fresh frame (new sequence number and, with signing, timestamp: a byte
                # copy would be a replay).
                self.send_bytes(self.resend_frame())
                self.stats.command_resends += 1
            return False
        if time_usec < self.time_usec or time_usec == self.held_usec:
            return False
        if self.lockstep and not self._in_step(time_usec):
            self.stats.odometry_out_of_step += 1
            return False
        return True

    def drop_nonfinite(self, time_usec: int) -> None:
        """ODOMETRY with a NaN or an infinity among its fields (e.g. an estimator that is
        not ready, MAVLink's "unknown"): no state of this step, and never a sample."""
        self.stats.odometry_nonfinite += 1
        if self.stats.odometry_nonfinite == 1:
            log.warning("aircraft %d: ODOMETRY with non-finite fields dropped (t=%d us)",
                        self.aircraft_id, time_usec)

    def take_state(self, time_usec: int, t_rx: float, state: np.ndarray) -> None:
        """The new step: its time, when its telemetry came (perf_counter) and the paper
        state (13,) of its ODOMETRY."""
        self.t_rx = t_rx
        self.time_usec = time_usec
        self.time_s = time_usec * 1e-6
        self.step = int(round(self.time_s * self.ctrl_rate))
        self.state = state
        self.acc = self.jerk = None

    def _in_step(self, time_usec: int) -> bool:
        """Lockstep: ``time_usec`` is the step the agent waits for (the next one; the
        first a whole number of control periods)."""
        period = self.period_us
        if self.time_usec < 0:
            return period <= 0 or time_usec % period == 0
        return time_usec == self.time_usec + period

    def controls_message(self, rotors: np.ndarray) -> bytes:
        """The HIL_ACTUATOR_CONTROLS frame of rotor thrusts (N) answering the current step
        (rotor k -> channel k - 1, PX4's convention and the airframe's default motor map)."""
        ctl, _ = normalised_controls(rotors[None, :], np.array([self.f_max]),
                                     np.array([self.reversible]))
        return self.controls_frame(ctl[0].tolist())

    def controls_frame(self, controls: list[float]) -> bytes:
        """The frame of normalised controls (:func:`ground.control.batch.normalised_controls`);
        takes one sequence number of the link."""
        payload = hil_actuator_controls_payload(self.time_usec, controls,
                                                pm.MODE_ARMED if self.armed else 0,
                                                pm.FLAG_LOCKSTEP)
        return self.link.pack_payload(*HIL_ACTUATOR_CONTROLS, payload)

    def setpoint_frame(self, at: np.ndarray) -> bytes:
        """The SET_ATTITUDE_TARGET frame of the attitude setpoint ``at`` (an ``AT_*`` row of
        :mod:`ground.control.swarm`, paper frames) answering the current step:
        ``time_boot_ms`` = the step's ``time_usec // 1000``, attitude with the yaw-rate
        feed-forward (``protocol.setpoints.attitude_target_from_paper``); takes one sequence
        number of the link."""
        mask, q, rates, thrust = attitude_target_from_paper(at[0:4], float(at[4]),
                                                            float(at[5]))
        return self.link.pack(M.MAVLink_set_attitude_target_message(
            self.time_usec // 1000, self.aircraft_id, 1, mask, q, *rates, thrust))

    def resend_frame(self) -> bytes:
        """A fresh frame of the current step's answer (the last command again)."""
        if self.link_kind == "attitude":
            return self.setpoint_frame(self.last_setpoint)
        return self.controls_message(self.last_rotors)

    def commanded(self, rotors: np.ndarray, frame: bytes, t_sent: float,
                  duration_s: float) -> float:
        """Book the command ``frame`` (thrusts ``rotors``) sent at ``t_sent``
        (perf_counter); the latency from the step's telemetry, us."""
        self.last_rotors = rotors
        self.last_command = frame
        self.stats.commands_tx += 1
        self.round = ROUND_COMMANDED
        if self.time_s >= duration_s - 1e-9:
            self.done = True
        return (t_sent - self.t_rx) * 1e6

    def sample(self, order: int) -> bytes:
        """The agent's state payload of the current step (protocol.zenoh_schema)."""
        return encode_state(self.aircraft_id, self.step, self.time_s, order, self.flags,
                            self.state, self.acc, self.jerk)


__all__ = ["Agent", "LinkStats", "agent_link", "ROUND_COMMANDED", "LINKS", "PHASE_STREAM",
           "PHASE_SWITCH", "PHASE_FLYING"]
