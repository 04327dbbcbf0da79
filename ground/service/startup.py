"""The link handshakes of a run: start-up (heartbeat -> parameters -> swarm members -> arm)
and the end (disarm, the airframes' link counters read back).

Start-up, for every agent of this process, within one deadline
(:data:`STARTUP_TIMEOUT_S` unless given):

1. heartbeats: the agent greets its airframe until the airframe's heartbeat names its
   address;
2. parameters: PARAM_REQUEST_LIST (again each second) until every parameter is in; the
   controller is built from the airframe's physical parameters;
3. the telemetry streams the agent does not use are turned off on its link
   (MAV_CMD_SET_MESSAGE_INTERVAL -1; they stay on for other links, e.g. a GCS);
4. members: this process declares its agents alive (ready to fly), then waits until every
   aircraft of the swarm has an agent alive on Zenoh;
5. arm: MAV_CMD_COMPONENT_ARM_DISARM (again each 0.5 s) until accepted.

The attitude link (docs/attitude-link.md) replaces step 5 by the way a companion computer
starts PX4's offboard control, stream first, then the mode (:meth:`StartUp.offboard`):

5a. step 0's setpoints: the lockstep rounds of step 0 on the telemetry the vehicles send
    before their clock starts, each agent's SET_ATTITUDE_TARGET stamped time_boot_ms 0;
5b. stream: that setpoint :data:`STREAM_COPIES` times more (and once per re-sent step-0
    telemetry) while the vehicle is disarmed (it keeps it as its latest setpoint; its clock
    does not run);
5c. arm (as step 5); from here until OFFBOARD no setpoint may reach the vehicle: it would
    answer step 0 in the mode it is in;
5d. MAV_CMD_DO_SET_MODE (param1 = custom-mode flag, param2 = PX4's OFFBOARD main mode 6)
    again each 0.5 s until the COMMAND_ACK is ACCEPTED;
5e. the step-0 setpoint once more: the vehicle flies it over its first control period and
    answers with step 1's telemetry; the run goes on in lockstep.

It needs a control period of at least 1 ms (``time_boot_ms`` names the step); a vehicle
with a shorter one is refused (:class:`LinkError`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from protocol import px4
from protocol.mavlink import M
from protocol.params import LINK_COUNTERS, param_id_bytes

if TYPE_CHECKING:  # the CLI imports STARTUP_TIMEOUT_S without the controller's kernels
    from ground.service.agent import Agent
    from ground.service.bus import SwarmBus

log = logging.getLogger("quadswarm.ground")

#: how long start-up may take, s (the CLI's --startup-timeout default, too)
STARTUP_TIMEOUT_S = 60.0
POLL_S = 0.05
PARAM_RETRY_S = 1.0
ARM_RETRY_S = 0.5
MODE_RETRY_S = 0.5
#: the attitude link: copies of the step-0 setpoint sent before arming (stream first)
STREAM_COPIES = 5
STREAM_GAP_S = 0.01
#: the attitude link: the shortest control period, us (time_boot_ms must name the step)
MIN_PERIOD_US = 1000
#: how long the end of a run waits for the airframes' counters, s
COUNTERS_TIMEOUT_S = 2.0
QUIET_STREAMS = (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                 M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                 M.MAVLINK_MSG_ID_HIGHRES_IMU, M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS)


class LinkError(RuntimeError):
    """Start-up did not complete (timed out, or stopped by a signal)."""


def _command(agent: Agent, command: int, *params: float) -> None:
    args = list(params) + [0.0] * (7 - len(params))
    agent.send(M.MAVLink_command_long_message(agent.aircraft_id, 1, command, 0, *args))


class StartUp:
    """The start-up handshake of ``agents`` (module docstring). ``poll(timeout)`` runs the
    service's event loop once; ``greet()`` sends every agent's heartbeat now;
    ``stop_reason()`` is why the service is stopping, or None."""

    def __init__(self, agents: list[Agent], bus: SwarmBus, all_ids: list[int], *,
                 poll: Callable[[float], None], greet: Callable[[], None],
                 stop_reason: Callable[[], str | None],
                 timeout_s: float = STARTUP_TIMEOUT_S, link: str = "rotors",
                 advance: Callable[[], None] | None = None,
                 waiting: Callable[[], str] | None = None,
                 prepare: Callable[[], None] | None = None) -> None:
        self.agents = agents
        self.link = link
        self.advance = advance  # the attitude link: take the lockstep rounds on
        self.waiting = waiting  # ... and what they wait for, in words
        self.prepare = prepare  # once the controllers are built (the lockstep's batch)
        self.bus = bus
        self.all_ids = all_ids
        self.poll = poll
        self.greet = greet
        self.stop_reason = stop_reason
        self.deadline = time.monotonic() + timeout_s

    def check(self, what: str) -> None:
        """Raise :class:`LinkError` when stopping or past the deadline (``what`` waits)."""
        reason = self.stop_reason()
        if reason is not None:
            raise LinkError(f"stopped during start-up ({reason})")
        if time.monotonic() > self.deadline:
            raise LinkError(f"start-up timed out: {what}")

    def run(self) -> None:
        self.heartbeats()
        self.parameters()
        for a in self.agents:
            a.build_controller()
        if self.link == "attitude":
            self.check_periods()
        if self.prepare is not None:
            self.prepare()
        self.quiet_streams()
        self.members()
        if self.link == "attitude":
            self.offboard()
        else:
            self.arm()

    def check_periods(self) -> None:
        short = [f"{a.aircraft_id} ({a.period_us} us)" for a in self.agents
                 if a.period_us < MIN_PERIOD_US]
        if short:
            raise LinkError(
                "--link attitude needs a control period >= 1 ms (SET_ATTITUDE_TARGET's "
                "time_boot_ms names the step it answers); airframe(s) " + ", ".join(short))

    def heartbeats(self) -> None:
        agents = self.agents
        while any(a.peer is None for a in agents):
            self.check("no heartbeat from airframe(s) " + ", ".join(
                str(a.aircraft_id) for a in agents if a.peer is None))
            self.poll(POLL_S)
            self.greet()  # every poll until the airframes answer

    def parameters(self) -> None:
        def missing(a: Agent) -> bool:
            return a.param_count is None or len(a.params) < a.param_count

        last_req = 0.0
        while any(missing(a) for a in self.agents):
            self.check("parameters not received")
            if time.monotonic() - last_req > PARAM_RETRY_S:
                last_req = time.monotonic()
                for a in self.agents:
                    if missing(a):
                        a.send(M.MAVLink_param_request_list_message(a.aircraft_id, 1))
            self.poll(POLL_S)

    def quiet_streams(self) -> None:
        for a in self.agents:
            for msg_id in QUIET_STREAMS:
                _command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, -1)

    def members(self) -> None:
        want = set(self.all_ids)
        local = {a.aircraft_id for a in self.agents}
        self.bus.declare_alive()
        while not want <= (self.bus.members() | local):
            self.check("swarm members missing on Zenoh: " + ", ".join(
                str(i) for i in sorted(want - self.bus.members())))
            self.poll(POLL_S)

    def arm(self) -> None:
        last_req = 0.0
        while any(a.arm_result != M.MAV_RESULT_ACCEPTED for a in self.agents):
            self.check("arming not acknowledged")
            if time.monotonic() - last_req > ARM_RETRY_S:
                last_req = time.monotonic()
                for a in self.agents:
                    if a.arm_result != M.MAV_RESULT_ACCEPTED:
                        _command(a, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.poll(POLL_S)
        for a in self.agents:
            a.armed = True
        log.info("armed %s", [a.aircraft_id for a in self.agents])


    def offboard(self) -> None:
        """Steps 5a-5e of the module docstring (the attitude link)."""
        from ground.service.agent import PHASE_FLYING, PHASE_SWITCH, ROUND_COMMANDED

        agents = self.agents
        while not all(a.step == 0 and a.round == ROUND_COMMANDED for a in agents):
            self.check("step 0's setpoints: waiting for "
                       + (self.waiting() if self.waiting else "the rounds of step 0"))
            self.poll(0.002)
            self.advance()
        for _ in range(STREAM_COPIES):
            for a in agents:
                a.send_bytes(a.resend_frame())
                a.stats.command_resends += 1
            self.poll(STREAM_GAP_S)
        for a in agents:
            a.phase = PHASE_SWITCH
        self.arm()
        last_req = 0.0
        while any(a.mode_result != M.MAV_RESULT_ACCEPTED for a in agents):
            self.check("OFFBOARD not accepted (DO_SET_MODE) by airframe(s) " + ", ".join(
                str(a.aircraft_id) for a in agents if a.mode_result != M.MAV_RESULT_ACCEPTED))
            if time.monotonic() - last_req > MODE_RETRY_S:
                last_req = time.monotonic()
                for a in agents:
                    if a.mode_result != M.MAV_RESULT_ACCEPTED:
                        _command(a, M.MAV_CMD_DO_SET_MODE, px4.FLAG_CUSTOM_MODE_ENABLED,
                                 px4.MAIN_OFFBOARD, 0)
            self.poll(POLL_S)
        log.info("OFFBOARD %s", [a.aircraft_id for a in agents])
        for a in agents:
            a.phase = PHASE_FLYING
            a.send_bytes(a.resend_frame())  # answers step 0: step 1's telemetry follows


def finish_links(agents: list[Agent], poll: Callable[[float], None]) -> None:
    """Disarm, then read each airframe's link counters (``protocol.params.LINK_COUNTERS``)
    back over the parameter protocol into its agent's ``stats.airframe``."""
    for a in agents:
        _command(a, M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    deadline = time.monotonic() + COUNTERS_TIMEOUT_S
    for a in agents:
        a.params = {}
        for name in LINK_COUNTERS:
            a.send(M.MAVLink_param_request_read_message(a.aircraft_id, 1,
                                                        param_id_bytes(name), -1))
    while time.monotonic() < deadline and not all(
            all(name in a.params for name in LINK_COUNTERS) for a in agents if a.peer):
        poll(POLL_S)
    for a in agents:
        a.stats.airframe = {name: int(a.params[name]) for name in LINK_COUNTERS
                            if name in a.params}


__all__ = ["StartUp", "LinkError", "STARTUP_TIMEOUT_S", "QUIET_STREAMS", "finish_links",
           "MIN_PERIOD_US", "STREAM_COPIES"]
