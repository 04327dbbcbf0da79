"""``quadswarm ground --autopilot px4|ardupilot``: the ground flies stock autopilots.

A stock PX4 or ArduCopter flies our airframe physics (``quadswarm airframe --backend
px4|ardupilot``) with its own estimator and controllers; the ground talks to it as a
companion computer does, on the autopilot's normal MAVLink port, in real time:

* **parameters**: a stock autopilot has none of our QS_* parameters, so each agent's
  controller is built from the scenario's airframe (:func:`scenario_params`: the values our
  own vehicle would report), and only the autopilot's attitude gains are read
  (PARAM_REQUEST_READ), for the attitude lead (docs/attitude-link.md);
* **telemetry**: LOCAL_POSITION_NED and ATTITUDE_QUATERNION, which both autopilots stream
  (asked for at ``telemetry_hz`` with MAV_CMD_SET_MESSAGE_INTERVAL), combined when their
  ``time_boot_ms`` agree to within :data:`PAIR_MS`
  (:func:`protocol.frames.state_from_local_position`). Their local frame has its origin
  where the estimator started, under the airframe: the agent adds the offset that puts the
  landed vehicle at its scenario position (x0, y0, 0);
* **take-off by the autopilot**: the airframes start landed below their scenario
  positions. PX4: MIS_TAKEOFF_ALT = z0 (PARAM_SET), arm, MAV_CMD_NAV_TAKEOFF (param7 NaN:
  MIS_TAKEOFF_ALT; PX4 ``Commander::handle_command``), AUTO_TAKEOFF then HOLD. ArduCopter:
  GUID_OPTIONS |= 8 (SetAttitudeTarget_ThrustAsThrust: ``thrust`` is thrust, not a climb
  rate; ``ModeGuided::set_attitude_target_provides_thrust``), mode GUIDED (custom mode 4,
  ArduCopter ``mode.h``), arm, MAV_CMD_NAV_TAKEOFF param7 = z0 above home;
* **the paper's t = 0**: once every local agent has been within :data:`AT_START_M` of its
  start altitude and slower than :data:`AT_REST_M_S` for :data:`SETTLE_S`. Each agent's
  time is then its autopilot's ``time_boot_ms`` since that moment; every telemetry pair
  is answered with the stage-1 attitude setpoint
  (:meth:`ground.control.agent.AircraftControl.setpoint`) as SET_ATTITUDE_TARGET (real
  time: neighbours extrapolated, ``ground.service.realtime``);
* **into attitude control**: PX4: the setpoints are streamed for :data:`STREAM_S`, then
  MAV_CMD_DO_SET_MODE OFFBOARD until accepted (PX4 refuses OFFBOARD without a fresh
  setpoint); ArduCopter in GUIDED takes SET_ATTITUDE_TARGET at once. ArduCopter needs the
  three body-rate bits all set or all clear (``GCS_MAVLINK_Copter`` handling of
  SET_ATTITUDE_TARGET: a partial mask re-initialises GUIDED), so it gets attitude and
  thrust only; PX4 also takes the yaw-rate feed-forward;
* **the end**: HOLD (PX4 AUTO_LOITER) / LOITER (ArduCopter mode 5): a stock autopilot
  refuses to disarm in the air.

MAVLink signing is off on these links (a stock autopilot starts unsigned). Agents of
several ground processes each start their own t = 0 when their own aircraft are up.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ground.control.swarm import AT_Q, AT_THRUST, AT_YAWRATE
from ground.service.agent import Agent
from ground.service.realtime import RealTime
from ground.service.startup import LinkError, StartUp
from protocol import frames, px4
from protocol.mavlink import M
from protocol.params import param_id_bytes
from protocol.setpoints import attitude_target_from_paper
from sitl.model.state import POS, QUAT, RATE, VEL

log = logging.getLogger("quadswarm.ground")

AUTOPILOTS = ("px4", "ardupilot")
#: ArduCopter's custom modes (ArduCopter/mode.h)
ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LOITER = 5
#: ArduCopter GUID_OPTIONS bit: SET_ATTITUDE_TARGET's thrust is thrust (not a climb rate)
GUID_THRUST_AS_THRUST = 8
#: telemetry pairs: LOCAL_POSITION_NED and ATTITUDE_QUATERNION this close in time, ms
PAIR_MS = 30
#: the take-off is over within this of the start altitude, m, and slower than this, m/s
AT_START_M = 0.5
AT_REST_M_S = 0.3
#: ... for this long, s
SETTLE_S = 1.0
#: how long PX4 gets setpoints before OFFBOARD is asked for, s
STREAM_S = 0.2
#: climb budget: the take-off may take this long per metre, s/m, plus TAKEOFF_SLACK_S
TAKEOFF_S_PER_M = 2.0
TAKEOFF_SLACK_S = 30.0
RETRY_S = 0.5


@dataclass(frozen=True)
class Dialect:
    """What differs between the stock autopilots."""

    name: str
    gains: tuple[str, ...]  # attitude P gains (roll, pitch, yaw[, yaw weight])
    yaw_rate: bool  # SET_ATTITUDE_TARGET may carry the yaw-rate feed-forward alone


DIALECTS = {
    "px4": Dialect("px4", ("MC_ROLL_P", "MC_PITCH_P", "MC_YAW_P", "MC_YAW_WEIGHT"), True),
    "ardupilot": Dialect("ardupilot", ("ATC_ANG_RLL_P", "ATC_ANG_PIT_P", "ATC_ANG_YAW_P"),
                         False),
}


def scenario_params(scenario, instance: int) -> dict[str, float]:
    """The physical parameters our vehicle of ``instance`` would report (QS_* names of
    ``protocol.params``), from the scenario: what the controller is built from."""
    from ground.ops.vehicle import airframe_config_from_scenario

    cfg = airframe_config_from_scenario(scenario, instance)
    J = np.asarray(cfg.inertia_kg_m2, dtype=float)
    if J.shape == (3,):
        J = np.diag(J)
    return {"QS_MASS": cfg.mass_kg, "QS_IXX": J[0, 0], "QS_IYY": J[1, 1], "QS_IZZ": J[2, 2],
            "QS_IXY": J[0, 1], "QS_IXZ": J[0, 2], "QS_IYZ": J[1, 2],
            "QS_ARM_L": cfg.arm_length_m, "QS_YAW_E": cfg.yaw_coefficient_m,
            "QS_FMAX": cfg.rotor_thrust_max_n, "QS_FMIN": cfg.rotor_thrust_min_n,
            "QS_REVERSIBLE": float(cfg.reversible), "QS_GRAVITY": cfg.g_m_s2,
            "QS_CTRL_RATE": cfg.control_rate_hz}


@dataclass
class Track:
    """One agent's view of its autopilot (module docstring)."""

    start: np.ndarray  # (3,) paper position of the landed start (x0, y0, 0)
    z0: float  # the scenario's start altitude, m
    pos: tuple | None = None  # newest LOCAL_POSITION_NED: (time_boot_ms, pos, vel)
    state: np.ndarray | None = None  # newest combined paper state (origin corrected)
    boot_ms: int = -1  # its time_boot_ms
    offset: np.ndarray | None = None  # paper position = local + offset
    boot0_ms: int | None = None  # time_boot_ms at the paper's t = 0
    lead: np.ndarray = field(default_factory=lambda: np.zeros(3))
    pairs: int = 0
    unpaired: int = 0


class AutopilotFlight:
    """Start-up, telemetry and setpoints of the agents of one process flying stock
    autopilots (module docstring)."""

    def __init__(self, dialect: str, agents: list[Agent], rt: RealTime, scenario, *,
                 telemetry_hz: float, attitude_lead: bool = True) -> None:
        if dialect not in DIALECTS:
            raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {dialect!r}")
        if not (math.isfinite(telemetry_hz) and 1.0 <= telemetry_hz <= 1000.0):
            raise ValueError(f"telemetry rate {telemetry_hz} Hz: need 1..1000")
        self.d = DIALECTS[dialect]
        self.agents = agents
        self.rt = rt
        self.scenario = scenario
        self.telemetry_hz = float(telemetry_hz)
        self.attitude_lead = attitude_lead
        self.tracks: dict[int, Track] = {}
        for a in agents:
            init = scenario.initial[a.instance if scenario.n_aircraft > 1 else 0]
            p = np.asarray(init.position_m, dtype=float)
            self.tracks[a.aircraft_id] = Track(start=np.array([p[0], p[1], 0.0]),
                                               z0=float(p[2]))
        self.flying = False  # the paper's clock runs
        self.setpoints_rejected = 0  # non-finite setpoints not sent (held the last)

    # -- telemetry --------------------------------------------------------------------
    def on_message(self, agent: Agent, m) -> None:
        t = m.get_type()
        tr = self.tracks[agent.aircraft_id]
        if t == "LOCAL_POSITION_NED":
            tr.pos = (int(m.time_boot_ms), (m.x, m.y, m.z), (m.vx, m.vy, m.vz))
        elif t == "ATTITUDE_QUATERNION":
            if tr.pos is None or abs(int(m.time_boot_ms) - tr.pos[0]) > PAIR_MS:
                tr.unpaired += 1
                return
            if int(m.time_boot_ms) <= tr.boot_ms:
                return  # not newer than what was taken
            X = frames.state_from_local_position(tr.pos[1], tr.pos[2],
                                                 (m.q1, m.q2, m.q3, m.q4),
                                                 (m.rollspeed, m.pitchspeed, m.yawspeed))
            if not np.all(np.isfinite(X)):
                tr.unpaired += 1
                return
            tr.pairs += 1
            tr.boot_ms = int(m.time_boot_ms)
            if tr.offset is None:
                tr.offset = tr.start - X[POS]  # landed below its scenario position
            X[POS] += tr.offset
            tr.state = X
            agent.stats.odometry_rx += 1
            if self.flying and not agent.done:
                self._take(agent, tr)
                self.command(agent)

    def _take(self, agent: Agent, tr: Track) -> None:
        t_ms = tr.boot_ms - tr.boot0_ms
        agent.t_rx = time.perf_counter()
        agent.time_usec = t_ms * 1000
        agent.time_s = t_ms * 1e-3
        agent.step = int(round(agent.time_s * agent.ctrl_rate))
        agent.state = tr.state
        agent.acc = agent.jerk = None

    def command(self, agent: Agent) -> None:
        """The stage-1 attitude setpoint of the agent's newest telemetry, sent."""
        rt = self.rt
        ids, samples = rt._present(agent)
        X = agent.state
        eta_d, psi_d = rt.references.of(agent.instance, agent.time_s)
        P, V, A, Jk = (np.array([getattr(s, n) for s in samples], dtype=float).reshape(-1, 3)
                       for n in ("position_m", "velocity_m_s", "acceleration_m_s2",
                                 "jerk_m_s3"))
        c = agent.control
        p, v, q, w = X[POS], X[VEL], X[QUAT], X[RATE]
        agent.acc = c.pass_acceleration(p, v, q, w, P, V, eta_d, psi_d)
        agent.jerk = c.pass_jerk(p, v, q, w, agent.acc, P, V, A, eta_d, psi_d)
        at = c.setpoint(p, v, q, w, agent.acc, agent.jerk, P, V, A, Jk, eta_d, psi_d,
                        self.tracks[agent.aircraft_id].lead)
        if not np.all(np.isfinite(at)):
            self.setpoints_rejected += 1
            if agent.last_setpoint is None:
                return
            at = agent.last_setpoint  # never send NaN: hold the last setpoint
        agent.last_setpoint = at
        frame = self.setpoint_frame(agent, at)
        agent.send_bytes(frame)
        rt.records.latency_us.append(agent.commanded(np.full(4, np.nan), frame,
                                                     time.perf_counter(), rt.duration_s))
        rt.records.record([agent], agent.time_s, agent.step, X[None, :],
                          np.full((1, 4), np.nan), np.zeros(1), c.s1[None, :],
                          c.diag[None, :], P, np.ones((1, len(P)), dtype=bool),
                          np.array(ids, dtype=np.int64))
        rt.bus.publish(agent.sample(3), agent.aircraft_id)
        agent.round = 0

    def setpoint_frame(self, agent: Agent, at: np.ndarray) -> bytes:
        """SET_ATTITUDE_TARGET of the setpoint ``at`` stamped with the autopilot's own
        ``time_boot_ms`` of the telemetry it answers; PX4: attitude + yaw rate, ArduCopter:
        attitude only (module docstring)."""
        mask, q, rates, thrust = attitude_target_from_paper(
            at[AT_Q:AT_Q + 4], float(at[AT_THRUST]),
            float(at[AT_YAWRATE]) if self.d.yaw_rate else None)
        return agent.link.pack(M.MAVLink_set_attitude_target_message(
            self.tracks[agent.aircraft_id].boot_ms & 0xFFFFFFFF, agent.aircraft_id, 1, mask,
            q, *rates, thrust))

    # -- start-up ---------------------------------------------------------------------
    def start(self, su: StartUp) -> None:
        """Heartbeats, gains, streams, members, take-off, t = 0, attitude control."""
        agents = self.agents
        su.heartbeats()
        for a in agents:
            a.params = scenario_params(self.scenario, a.instance)
            a.param_count = len(a.params)
            a.build_controller()
            a.ctrl_rate = self.telemetry_hz  # steps are telemetry pairs here
        self._read_gains(su)
        self._streams()
        su.members()
        self._wait(su, "telemetry (LOCAL_POSITION_NED + ATTITUDE_QUATERNION) from "
                   "autopilot(s)", lambda tr: tr.state is not None)
        self._takeoff(su)
        for a in agents:
            tr = self.tracks[a.aircraft_id]
            tr.boot0_ms = tr.boot_ms
            a.phase = "flying"
            a.armed = True
            self._take(a, tr)
        self.flying = True
        for a in agents:
            self.command(a)
        if self.d.name == "px4":
            t_end = time.monotonic() + STREAM_S
            while time.monotonic() < t_end:
                su.check("streaming setpoints before OFFBOARD")
                su.poll(0.01)
            self._until_ack(su, "OFFBOARD", lambda a: self._command(
                a, M.MAV_CMD_DO_SET_MODE, px4.FLAG_CUSTOM_MODE_ENABLED, px4.MAIN_OFFBOARD, 0))
        log.info("%s: attitude control of %s", self.d.name, [a.aircraft_id for a in agents])

    def _read_gains(self, su: StartUp) -> None:
        names = self.d.gains
        self._read(su, {a: list(names) for a in self.agents})
        for a in self.agents:
            g = [float(a.params[n]) for n in names]
            weight = g[3] if len(g) > 3 else 1.0
            bad = [n for n, x in zip(names, g, strict=True) if not (math.isfinite(x) and x > 0)]
            if bad:
                raise LinkError(f"aircraft {a.aircraft_id}: attitude gain(s) {bad} not > 0")
            if self.attitude_lead:
                self.tracks[a.aircraft_id].lead = np.array(
                    [1.0 / g[0], 1.0 / g[1], 1.0 / (g[2] * weight)])

    def _streams(self) -> None:
        us = 1e6 / self.telemetry_hz
        for a in self.agents:
            for msg in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
                self._command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, msg, us)
            # not used here (ours streams it at every step; PX4 on request)
            self._command(a, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ODOMETRY, -1)

    def _takeoff(self, su: StartUp) -> None:
        if self.d.name == "px4":
            self._set_params(su, {a: {"MIS_TAKEOFF_ALT": self.tracks[a.aircraft_id].z0}
                                  for a in self.agents})
        else:
            self._read(su, {a: ["GUID_OPTIONS"] for a in self.agents})
            self._set_params(su, {a: {"GUID_OPTIONS": float(
                int(a.params["GUID_OPTIONS"]) | GUID_THRUST_AS_THRUST)} for a in self.agents})
            self._until_ack(su, "GUIDED", lambda a: self._command(
                a, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                ARDUCOPTER_GUIDED))
        for a in self.agents:
            a.arm_result = None
        su.arm()
        for a in self.agents:
            a.armed = False  # our flag: the paper's run has not started
        deadline = time.monotonic() + TAKEOFF_SLACK_S + TAKEOFF_S_PER_M * max(
            tr.z0 for tr in self.tracks.values())
        su.deadline = max(su.deadline, deadline)  # a climb of tens of metres takes a while
        takeoff = {a.aircraft_id: None for a in self.agents}

        def send_takeoff(a: Agent) -> None:
            alt = math.nan if self.d.name == "px4" else self.tracks[a.aircraft_id].z0
            self._command(a, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                          alt)

        self._until_ack(su, "take-off", send_takeoff, command=M.MAV_CMD_NAV_TAKEOFF,
                        results=takeoff)

        settled: dict[int, float] = {}

        def up(tr: Track) -> bool:
            """At the start altitude and at rest for SETTLE_S (the take-off is over)."""
            X = tr.state
            near = (X is not None and abs(X[2] - tr.z0) < AT_START_M
                    and float(np.linalg.norm(X[VEL])) < AT_REST_M_S)
            key = id(tr)
            if not near:
                settled.pop(key, None)
                return False
            return time.monotonic() - settled.setdefault(key, time.monotonic()) >= SETTLE_S

        self._wait(su, "take-off to the start altitude", up, deadline=deadline)
        log.info("%s: at the start altitudes %s", self.d.name,
                 {a.aircraft_id: round(float(self.tracks[a.aircraft_id].state[2]), 2)
                  for a in self.agents})

    def _set_params(self, su: StartUp, values: dict[Agent, dict[str, float]]) -> None:
        """PARAM_SET again every RETRY_S until each PARAM_VALUE echoes the value (float32 on
        the wire; ArduPilot's integers as floats, PX4's REAL32 as they are)."""
        for a, kv in values.items():
            for n in kv:
                a.params.pop(n, None)

        def differs(a: Agent, n: str) -> bool:
            got = a.params.get(n)
            return got is None or np.float32(got) != np.float32(values[a][n])

        last = 0.0
        while True:
            todo = {a: [n for n in kv if differs(a, n)] for a, kv in values.items()}
            if not any(todo.values()):
                return
            su.check("parameters not set: " + "; ".join(
                f"{a.aircraft_id}: {', '.join(n)}" for a, n in todo.items() if n))
            if time.monotonic() - last > RETRY_S:
                last = time.monotonic()
                for a, names in todo.items():
                    for n in names:
                        ptype = (M.MAV_PARAM_TYPE_INT32 if n == "GUID_OPTIONS"
                                 else M.MAV_PARAM_TYPE_REAL32)
                        a.send(M.MAVLink_param_set_message(a.aircraft_id, 1, param_id_bytes(n),
                                                           float(values[a][n]), ptype))
            su.poll(0.05)

    def _read(self, su: StartUp, want: dict[Agent, list[str]]) -> None:
        last = 0.0
        while any(n not in a.params for a, names in want.items() for n in names):
            su.check("parameters not received: " + ", ".join(sorted(
                {n for a, names in want.items() for n in names if n not in a.params})))
            if time.monotonic() - last > RETRY_S:
                last = time.monotonic()
                for a, names in want.items():
                    for n in names:
                        if n not in a.params:
                            a.send(M.MAVLink_param_request_read_message(
                                a.aircraft_id, 1, param_id_bytes(n), -1))
            su.poll(0.05)

    def _until_ack(self, su: StartUp, what: str, send: Callable[[Agent], None], *,
                   command: int = M.MAV_CMD_DO_SET_MODE,
                   results: dict[int, int | None] | None = None) -> None:
        """Send again every RETRY_S until each agent's COMMAND_ACK of ``command`` is
        ACCEPTED (DO_SET_MODE: ``Agent.mode_result``; others: ``results``, filled here)."""
        for a in self.agents:
            if command == M.MAV_CMD_DO_SET_MODE:
                a.mode_result = None
        self._acks = results
        self._ack_command = command
        last = 0.0

        def accepted(a: Agent) -> bool:
            if command == M.MAV_CMD_DO_SET_MODE:
                return a.mode_result == M.MAV_RESULT_ACCEPTED
            return results.get(a.aircraft_id) == M.MAV_RESULT_ACCEPTED

        try:
            while not all(accepted(a) for a in self.agents):
                su.check(f"{what} not accepted by autopilot(s) " + ", ".join(
                    str(a.aircraft_id) for a in self.agents if not accepted(a)))
                if time.monotonic() - last > RETRY_S:
                    last = time.monotonic()
                    for a in self.agents:
                        if not accepted(a):
                            send(a)
                su.poll(0.05)
        finally:
            self._acks = None

    _acks: dict[int, int | None] | None = None
    _ack_command: int = 0

    def on_command_ack(self, agent: Agent, m) -> None:
        """COMMAND_ACKs other than arming and DO_SET_MODE (``Agent.on_command_ack``)."""
        if self._acks is not None and m.command == self._ack_command:
            self._acks[agent.aircraft_id] = m.result

    def _wait(self, su: StartUp, what: str, ok: Callable[[Track], bool],
              deadline: float | None = None) -> None:
        while not all(ok(self.tracks[a.aircraft_id]) for a in self.agents):
            su.check(f"{what}: " + ", ".join(str(a.aircraft_id) for a in self.agents
                                             if not ok(self.tracks[a.aircraft_id])))
            if deadline is not None and time.monotonic() > deadline:
                raise LinkError(f"{what} timed out: " + ", ".join(
                    str(a.aircraft_id) for a in self.agents
                    if not ok(self.tracks[a.aircraft_id])))
            su.poll(0.05)

    @staticmethod
    def _command(a: Agent, command: int, *params: float) -> None:
        args = list(params) + [0.0] * (7 - len(params))
        a.send(M.MAVLink_command_long_message(a.aircraft_id, 1, command, 0, *args))

    # -- the end ----------------------------------------------------------------------
    def finish(self, poll: Callable[[float], None]) -> None:
        """Hold position: a stock autopilot does not disarm in the air."""
        for a in self.agents:
            if self.d.name == "px4":
                self._command(a, M.MAV_CMD_DO_SET_MODE, px4.FLAG_CUSTOM_MODE_ENABLED,
                              px4.MAIN_AUTO, px4.SUB_AUTO_LOITER)
            else:
                self._command(a, M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              ARDUCOPTER_LOITER)
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            poll(0.05)

    def statistics(self) -> dict:
        return {"autopilot": self.d.name, "telemetry_hz": self.telemetry_hz,
                "setpoints_rejected": self.setpoints_rejected,
                "telemetry_unpaired": {str(i): tr.unpaired for i, tr in self.tracks.items()},
                "start_offset_m": {str(i): (tr.offset.tolist() if tr.offset is not None
                                            else None) for i, tr in self.tracks.items()},
                "attitude_lead_s": {str(i): tr.lead.tolist() for i, tr in self.tracks.items()}}


__all__ = ["AutopilotFlight", "AUTOPILOTS", "DIALECTS", "scenario_params"]
