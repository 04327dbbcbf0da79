"""The vehicle's telemetry: which message each link is sent, and when.

Step streams (``STEP_STREAMS``: ODOMETRY every control step, the others at their
intervals) are paced by simulation time and sent with the step telemetry; before the clock
starts they go out on the wall clock at most every QS_RESEND_MS. Wall streams
(``WALL_STREAMS``: HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, SYSTEM_TIME) are paced by the
wall clock; HEARTBEAT and EXTENDED_SYS_STATE also go out at once (within
``STATUS_CHECK_US`` and the next wall tick) when the arm state, mode, system status or
landed state changes. Each link has its own intervals (:class:`StreamSchedule`, set by
SET_MESSAGE_INTERVAL); the GCS link's defaults are lower (``GCS_STEP_STREAMS``). A message
the state cannot be put into (a float32 overflow, an integer field out of range) is counted
(QS_TX_ERROR) and skipped, never raised.

The identity (``Airframe.personality``): "px4" (default) is PX4's HEARTBEAT (autopilot PX4,
base and custom mode of the commander's mode), SYS_STATUS (the sensors MAVSDK's health
needs, PREARM_CHECK) and AUTOPILOT_VERSION capabilities (``docs/px4.md``); "generic" is the
rotor-thrust vehicle's (MAV_AUTOPILOT_GENERIC, custom mode 0, an IMU only). Message
contents: ``docs/protocol.md``.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

import numpy as np

from protocol import mavlink as pm
from protocol import px4
from protocol.framing import odometry_payload
from protocol.link import MavlinkLink
from protocol.mavlink import M
from protocol.setpoints import AP_RATES
from sitl.vehicle.config import AirframeConfig

if TYPE_CHECKING:  # the vehicle reads its state from here, the vehicle holds this
    from sitl.vehicle.vehicle import Airframe

# Streams paced by simulation time, default intervals in us (None = every control step).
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
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1_000_000,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: 1_000_000,
}
#: wall streams sent at once when the vehicle's status changes
_ON_CHANGE = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
STATUS_CHECK_US = 20_000  # how often the wall tick looks for a status change (wall us)
REQUESTABLE = set(STEP_STREAMS) | set(WALL_STREAMS) | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
_ODO_ID = M.MAVLINK_MSG_ID_ODOMETRY
_ODO_EXTRA = M.MAVLink_odometry_message.crc_extra


class StreamSchedule:
    """The stream intervals of one link (us; -1 off) and when each is next due (simulation
    us for step streams, wall us for wall streams)."""

    def __init__(self, step_streams: dict[int, int | None], period_us: int) -> None:
        self.step_streams = step_streams
        self.defaults = {k: (period_us if v is None else v) for k, v in step_streams.items()}
        self.defaults.update(WALL_STREAMS)
        self.interval = dict(self.defaults)
        self.due = dict.fromkeys(self.interval, 0)
        self.idle_due = dict.fromkeys(STEP_STREAMS, 0)  # before the start, wall us

    def set_period(self, period_us: int) -> None:
        """A new control period: streams sent every step follow it (unless set otherwise)."""
        for sid, iv in self.step_streams.items():
            if iv is None:
                if self.interval.get(sid) == self.defaults.get(sid):
                    self.interval[sid] = period_us
                self.defaults[sid] = period_us

    def set_interval(self, msgid: int, interval_us: int, t_us: int) -> None:
        """SET_MESSAGE_INTERVAL (0: the default); a step stream is due at once."""
        self.interval[msgid] = self.defaults[msgid] if interval_us == 0 else interval_us
        if msgid in STEP_STREAMS:
            self.due[msgid] = min(self.due[msgid], t_us)


class Streams:
    """The telemetry of the vehicle's links: builds messages from the vehicle's state and
    sends each when its schedule says."""

    def __init__(self, cfg: AirframeConfig, x0: np.ndarray) -> None:
        self.tel = pm.Telemetry(cfg.home)
        self.imu_std = [float(cfg.imu_acc_std), float(cfg.imu_gyro_std)]
        self.rng = np.random.default_rng(cfg.seed)
        self.links: list[tuple[MavlinkLink, StreamSchedule]] = []
        self.schedule: dict[MavlinkLink, StreamSchedule] = {}
        self._x = x0.tolist()  # the state of the last update, converted when a message needs it
        self._conv: tuple | None = None
        self.status_sent = None  # the status the wall streams last reported (status_key)
        self.status_check_due = 0  # wall us

    def add_link(self, link: MavlinkLink, step_streams: dict, period_us: int) -> None:
        s = StreamSchedule(step_streams, period_us)
        self.links.append((link, s))
        self.schedule[link] = s

    def set_period(self, period_us: int) -> None:
        for _, s in self.links:
            s.set_period(period_us)

    def update(self, v: Airframe) -> None:
        """Take the vehicle's current state (once per step, shared by all messages)."""
        self._x = v.body.X[0].tolist()
        self._conv = None

    @property
    def conv(self) -> tuple:
        """The state of the last :meth:`update` in MAVLink's frames (converted once, when a
        message is first built from it: a step whose ODOMETRY came converted in a host's
        batch needs no conversion here)."""
        if self._conv is None:
            self._conv = self.tel.convert(self._x)
        return self._conv

    def build(self, v: Airframe, msgid: int):
        """The message ``msgid`` of the current state (None if not buildable)."""
        t, conv, tel = v.t_us, self.conv, self.tel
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
            force = v.body.specific_force(v.started and not v.crashed)
            sa, sg = self.imu_std
            if sa > 0.0 or sg > 0.0:
                nz = self.rng.standard_normal(6).tolist()
                return tel.highres_imu(t, conv, force, [sa * x for x in nz[:3]],
                                       [sg * x for x in nz[3:]])
            return tel.highres_imu(t, conv, force)
        if msgid == M.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            return tel.actuator_output_status(t, v.body.motor[0].tolist())
        if msgid == M.MAVLINK_MSG_ID_HOME_POSITION:
            return tel.home_position(t)
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return heartbeat(v)
        if msgid == M.MAVLINK_MSG_ID_SYS_STATUS:
            return sys_status(v)
        if msgid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return pm.extended_sys_state(landed_state(v))
        if msgid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return pm.system_time(t)
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = pm.CAPS_PX4 if is_px4(v) else pm.CAPS_GENERIC
            return pm.autopilot_version(v.sysid, capabilities=caps)
        return None

    def build_safe(self, v: Airframe, msgid: int, link: MavlinkLink):
        """:meth:`build`, or None when the state cannot be put into the message (counted
        as a send error of ``link``, never raised)."""
        try:
            return self.build(v, msgid)
        except (struct.error, OverflowError, ValueError, TypeError) as exc:
            link.tx_failed(exc)
            return None

    def emit_step(self, v: Airframe, odometry: bytes | None = None) -> None:
        """Telemetry of the current step: every step stream due at ``t_us`` (``odometry``:
        its ODOMETRY payload, made with the others of a host, ``Host.flush``)."""
        self.update(v)
        t = v.t_us
        built = {}
        odo = odometry
        for link, s in self.links:
            interval, due = s.interval, s.due
            for sid in STEP_STREAMS:
                iv = interval[sid]
                if iv < 0 or t < due[sid]:
                    continue
                nxt = due[sid] + max(iv, 1)
                due[sid] = nxt if nxt > t else t + max(iv, 1)
                if sid == _ODO_ID:
                    if odo is None:
                        try:
                            odo = odometry_payload(t, self.conv)  # the per-step fast path
                        except (struct.error, OverflowError, ValueError, TypeError) as exc:
                            link.tx_failed(exc)
                            continue
                    link.send_payload(_ODO_ID, _ODO_EXTRA, odo)
                    continue
                msg = built.get(sid)
                if msg is None:
                    msg = built[sid] = self.build_safe(v, sid, link)
                if msg is not None:
                    link.send(msg)

    def start(self, t_us: int) -> None:
        """The clock starts: every step stream is due now."""
        for _, s in self.links:
            for sid in STEP_STREAMS:
                s.due[sid] = t_us

    def idle_tick(self, v: Airframe, now: float, resend_s: float) -> None:
        """Before the clock starts: the initial state's streams on the wall clock."""
        self.update(v)
        now_us = int(now * 1e6)
        built = {}
        for link, s in self.links:
            for sid in STEP_STREAMS:
                iv = s.interval[sid]
                if iv < 0:
                    continue
                iv = max(iv, int(resend_s * 1e6))
                if now_us < s.idle_due[sid]:
                    continue
                s.idle_due[sid] = now_us + iv
                msg = built.get(sid)
                if msg is None:
                    msg = built[sid] = self.build_safe(v, sid, link)
                if msg is not None:
                    link.send(msg)

    def wall_tick(self, v: Airframe, now: float) -> None:
        """The wall streams that are due; HEARTBEAT and EXTENDED_SYS_STATE at once when the
        status changed since the last look (every ``STATUS_CHECK_US``)."""
        now_us = int(now * 1e6)
        changed = False
        if now_us >= self.status_check_due:  # not at every real-time physics step
            self.status_check_due = now_us + STATUS_CHECK_US
            key = status_key(v)
            changed = key != self.status_sent
            self.status_sent = key
        for link, s in self.links:
            for sid in WALL_STREAMS:
                iv = s.interval[sid]
                if iv < 0 or (now_us < s.due[sid] and not (changed and sid in _ON_CHANGE)):
                    continue
                s.due[sid] = now_us + iv
                msg = self.build_safe(v, sid, link)
                if msg is not None:
                    link.send(msg)

    def next_wall_due(self, now: float) -> float:
        """The monotonic time the next wall stream is due (inf: none on)."""
        now_us = int(now * 1e6)
        nxt = float("inf")
        for _, s in self.links:
            for sid in WALL_STREAMS:
                if s.interval[sid] >= 0:
                    nxt = min(nxt, now + max(0, s.due[sid] - now_us) / 1e6)
        return nxt

    def resend_step(self, v: Airframe) -> None:
        """Lockstep, no command came: the step's ODOMETRY again."""
        for link, s in self.links:
            if s.interval[_ODO_ID] >= 0:
                msg = self.build_safe(v, _ODO_ID, link)
                if msg is not None:
                    link.send(msg)

    def send_all(self, msg) -> None:
        """One message on every link (status text, heartbeat on a status change)."""
        for link, _ in self.links:
            link.send(msg)


def is_px4(v: Airframe) -> bool:
    """The vehicle speaks as PX4 (``Airframe.personality``, "px4" unless "generic")."""
    return getattr(v, "personality", "px4") != "generic"


def landed_state(v: Airframe) -> int:
    """MAV_LANDED_STATE_* of the vehicle (``Airframe.landed_state``; without one: on the
    ground when crashed or at z <= 0, else in the air)."""
    ls = getattr(v, "landed_state", None)
    if ls is not None:
        return int(ls)
    on_ground = v.crashed or v.body.X[0, 2] <= 0.0
    return M.MAV_LANDED_STATE_ON_GROUND if on_ground else M.MAV_LANDED_STATE_IN_AIR


def _mode(v: Airframe) -> px4.Mode:
    return getattr(v, "mode", None) or px4.HOLD


def _attitude_controlled(v: Airframe) -> bool:
    """False in OFFBOARD under direct actuator control or body-rate setpoints (PX4's
    vehicle_control_mode has no attitude control there: no STABILIZE flag)."""
    c = getattr(v, "commander", None)
    if c is None:
        return True
    kind = getattr(c, "offboard_kind", getattr(c, "kind", None))  # what OFFBOARD flies
    return not (getattr(c, "direct", False) or kind == AP_RATES)


def armable(v: Airframe) -> bool:
    """PREARM_CHECK healthy: armed (the MAVLink definition: always healthy when armed), or
    ``Airframe.armable()`` has no objection."""
    if v.armed:
        return True
    f = getattr(v, "armable", None)
    return (f() is None) if callable(f) else not v.crashed


def status_key(v: Airframe) -> tuple:
    """What HEARTBEAT and EXTENDED_SYS_STATE report: a change sends them at once."""
    if is_px4(v):
        m = _mode(v)
        base = px4.base_mode(m, v.armed, _attitude_controlled(v))
        return (base, m.custom_mode, v.system_status, landed_state(v))
    return (v.armed, v.system_status, landed_state(v))


def heartbeat(v: Airframe):
    """HEARTBEAT of the vehicle's identity: PX4 (``protocol.px4``: custom mode main << 16 |
    sub << 24, base mode as PX4's HEARTBEAT.hpp sets it) or GENERIC (custom mode 0)."""
    if is_px4(v):
        m = _mode(v)
        return pm.heartbeat(v.armed, v.system_status, M.MAV_AUTOPILOT_PX4,
                            px4.base_mode(m, v.armed, _attitude_controlled(v)), m.custom_mode)
    return pm.heartbeat(v.armed, v.system_status)


def sys_status(v: Airframe):
    """SYS_STATUS of the vehicle's identity (PX4: ``pm.SENSORS_PX4`` and PREARM_CHECK)."""
    c = v.counters
    if is_px4(v):
        return pm.sys_status(c["QS_RX_OK"], c["QS_RX_BAD"], c["QS_TX_RESEND"], 0,
                             pm.SENSORS_PX4, armable(v), pm.HEALTHY_ABSENT_PX4)
    return pm.sys_status(c["QS_RX_OK"], c["QS_RX_BAD"], c["QS_TX_RESEND"], 0)


__all__ = ["STEP_STREAMS", "GCS_STEP_STREAMS", "WALL_STREAMS", "REQUESTABLE",
           "StreamSchedule", "Streams", "heartbeat", "sys_status", "status_key", "is_px4",
           "landed_state", "armable"]
