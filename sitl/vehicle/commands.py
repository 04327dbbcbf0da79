"""The messages the vehicle acts on besides its actuator commands: commands, modes, offboard
setpoints, the parameter protocol and MAVLink FTP, one handler per message.

COMMAND_LONG and COMMAND_INT (each answered with a COMMAND_ACK at once; UNSUPPORTED for a
command we do not do): COMPONENT_ARM_DISARM (refused with a reason when not armable, forced
with param2 = 21196), DO_SET_MODE, NAV_TAKEOFF, NAV_LAND (``sitl.vehicle.commander``),
SET_MESSAGE_INTERVAL (per link; -1 off, 0 default), GET_MESSAGE_INTERVAL, REQUEST_MESSAGE
(any telemetry message, AUTOPILOT_VERSION, HOME_POSITION, ...),
REQUEST_AUTOPILOT_CAPABILITIES. SET_MODE (PX4's custom mode). SET_ATTITUDE_TARGET and
SET_POSITION_TARGET_LOCAL_NED (:func:`on_setpoint`). FILE_TRANSFER_PROTOCOL: a NAK
(``sitl.vehicle.ftp``). With the "generic" personality only today's GENERIC vehicle's
commands are done. Commands, setpoints and parameter messages for another system or
component are dropped (QS_RX_TARGET). Every answer goes to the link's peers and
once to the address that asked (``MavlinkLink.reply``): without signing an asker is not a
telemetry peer. See ``docs/protocol.md``.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

from protocol import px4
from protocol.link import Address, MavlinkLink
from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS
from protocol.setpoints import (
    AP_POSITION,
    SetpointError,
    attitude_target_to_paper,
    position_target_to_paper,
)
from sitl.vehicle import ftp
from sitl.vehicle.commander import FORCE_MAGIC
from sitl.vehicle.streams import REQUESTABLE

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

_TARGETED = {M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT,
             M.MAVLINK_MSG_ID_PARAM_SET, M.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
             M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST, M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET,
             M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
             M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL}
_SETPOINTS = {M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED}
#: COMMAND_INT frames whose z is relative to home
_RELATIVE_FRAMES = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


def _for_us(v: Airframe, msg) -> bool:
    ts, tc = msg.target_system, msg.target_component
    return ts in (0, v.sysid) and tc in (0, v.compid)


def on_message(v: Airframe, link: MavlinkLink, msg, src_sys: int, src_comp: int,
               addr: Address) -> bool:
    """Handle a decoded message from ``addr``; False when it was dropped (and counted).
    Answers go to the link's peers and to ``addr`` (``MavlinkLink.reply``)."""
    mid = msg.get_msgId()
    if mid in _TARGETED and not _for_us(v, msg):
        v.count("QS_RX_TARGET")
        return False
    if mid == M.MAVLINK_MSG_ID_COMMAND_LONG or mid == M.MAVLINK_MSG_ID_COMMAND_INT:
        on_command(v, link, msg, src_sys, src_comp, addr)
    elif mid in _SETPOINTS:
        return on_setpoint(v, msg)
    elif mid == M.MAVLINK_MSG_ID_SET_MODE:
        return on_set_mode(v, msg)
    elif mid == M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
        answer = ftp.answer(v, msg)
        if answer is not None:
            link.reply(answer, addr)
    elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
        for i in range(len(PARAMS)):
            link.reply(v.params.value_msg(i), addr)
    elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
        i = msg.param_index if msg.param_index >= 0 else PARAM_INDEX.get(msg.param_id, -1)
        if 0 <= i < len(PARAMS):
            link.reply(v.params.value_msg(i), addr)
    elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
        i = PARAM_INDEX.get(msg.param_id, -1)
        if i < 0:
            v.count("QS_RX_UNHANDLED")
            return True
        ok = v.params.set(PARAMS[i], PARAMS[i].decode(float(msg.param_value)))
        link.reply(v.params.value_msg(i), addr)
        return ok
    else:
        v.count("QS_RX_UNHANDLED")
    return True


def _ack(link: MavlinkLink, command: int, result: int, src_sys: int, src_comp: int,
         addr: Address) -> None:
    link.reply(M.MAVLink_command_ack_message(command, result, 0, 0, src_sys, src_comp), addr)


def _msgid(p: float) -> int:
    return int(p) if math.isfinite(p) else -1


def _refuse(v: Airframe, why: str) -> int:
    """A refused command: said in a STATUSTEXT and the log, DENIED."""
    log.warning("denied: %s (t=%.3f s)", why, v.t_us / 1e6)
    v.statustext(M.MAV_SEVERITY_WARNING, why[:50])
    return M.MAV_RESULT_DENIED


def _arm_disarm(v: Airframe, p1: float, p2: float) -> int:
    force = p2 == FORCE_MAGIC
    if p1 == 1.0:
        if v.armed:
            return M.MAV_RESULT_ACCEPTED
        why = v.commander.arm_refusal() if v.personality == "px4" else (
            "vehicle crashed" if v.crashed else None)
        if why is not None and not (force and not v.crashed):
            return _refuse(v, f"arming denied: {why}")
        v.armed = True
        v.start_clock()
        v.last_cmd_wall = time.monotonic()
        log.info("armed at t=%.3f s", v.t_us / 1e6)
        return M.MAV_RESULT_ACCEPTED
    if p1 == 0.0:
        c = v.commander
        flying = v.started and not v.crashed and not c.landed
        if (v.personality == "px4" and v.armed and flying and not c.direct and not force):
            return _refuse(v, "disarming denied: not landed")
        v.disarm("command")
        return M.MAV_RESULT_ACCEPTED
    v.count("QS_RX_RANGE")
    return M.MAV_RESULT_DENIED


def _set_message_interval(v: Airframe, link: MavlinkLink, p1: float, p2: float) -> int:
    s = v.streams.schedule[link]
    mid = _msgid(p1)
    if mid not in s.interval:
        return M.MAV_RESULT_UNSUPPORTED
    if not math.isfinite(p2) or p2 < -1 or p2 > 2**31 - 1 or mid == M.MAVLINK_MSG_ID_HEARTBEAT:
        v.count("QS_RX_RANGE")
        return M.MAV_RESULT_DENIED
    s.set_interval(mid, int(p2), v.t_us)
    return M.MAV_RESULT_ACCEPTED


def _set_mode(v: Airframe, p1: float, p2: float, p3: float) -> int:
    """MAV_CMD_DO_SET_MODE as PX4 reads it: param1 base mode with the custom-mode flag,
    param2 PX4's main mode, param3 its sub mode."""
    if not all(math.isfinite(p) for p in (p1, p2, p3)) or not int(p1) & \
            px4.FLAG_CUSTOM_MODE_ENABLED:
        v.count("QS_RX_RANGE")
        return M.MAV_RESULT_DENIED
    mode = px4.mode_of(int(p2), int(p3))
    if mode is None:
        return _refuse(v, f"mode {int(p2)}.{int(p3)} not flown")
    why = v.commander.set_mode(mode, "DO_SET_MODE")
    return M.MAV_RESULT_ACCEPTED if why is None else _refuse(v, why)


def _takeoff(v: Airframe, altitude_amsl: float) -> int:
    why = v.commander.takeoff(altitude_amsl)
    return M.MAV_RESULT_ACCEPTED if why is None else _refuse(v, why)


def _land(v: Airframe) -> int:
    if v.crashed:
        return _refuse(v, "land: vehicle crashed")
    why = v.commander.set_mode(px4.LAND, "NAV_LAND")
    return M.MAV_RESULT_ACCEPTED if why is None else _refuse(v, why)


def on_command(v: Airframe, link: MavlinkLink, msg, src_sys: int, src_comp: int,
               addr: Address) -> None:
    """COMMAND_LONG or COMMAND_INT (module docstring); every command is acknowledged."""
    c = msg.command
    p1, p2, p3 = msg.param1, msg.param2, msg.param3
    if msg.get_msgId() == M.MAVLINK_MSG_ID_COMMAND_INT:
        p7 = float(msg.z)
        if c == M.MAV_CMD_NAV_TAKEOFF and msg.frame in _RELATIVE_FRAMES and math.isfinite(p7):
            p7 += v.streams.tel.home_alt  # relative to home -> AMSL
    else:
        p7 = msg.param7
    px4_only = v.personality == "px4"
    if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
        result = _arm_disarm(v, p1, p2)
    elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        result = _set_message_interval(v, link, p1, p2)
    elif c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        s = v.streams.schedule[link]
        mid = _msgid(p1)
        if mid in s.interval:
            _ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp, addr)
            link.reply(M.MAVLink_message_interval_message(mid, s.interval[mid]), addr)
            return
        result = M.MAV_RESULT_UNSUPPORTED
    elif c in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
        mid = (_msgid(p1) if c == M.MAV_CMD_REQUEST_MESSAGE
               else M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if mid in REQUESTABLE:
            _ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp, addr)
            v.streams.update(v)
            answer = v.streams.build_safe(v, mid, link)
            if answer is not None:
                link.reply(answer, addr)
            return
        result = M.MAV_RESULT_UNSUPPORTED
    elif c == M.MAV_CMD_DO_SET_MODE and px4_only:
        result = _set_mode(v, p1, p2, p3)
    elif c == M.MAV_CMD_NAV_TAKEOFF and px4_only:
        result = _takeoff(v, p7)
    elif c == M.MAV_CMD_NAV_LAND and px4_only:
        result = _land(v)
    else:
        v.count("QS_RX_UNHANDLED")
        result = M.MAV_RESULT_UNSUPPORTED
    _ack(link, c, result, src_sys, src_comp, addr)


def on_set_mode(v: Airframe, msg) -> bool:
    """SET_MODE (the deprecated message some GCSs still send): PX4's custom mode."""
    if msg.target_system not in (0, v.sysid):
        v.count("QS_RX_TARGET")
        return False
    main, sub = px4.decode_custom_mode(msg.custom_mode)
    mode = px4.mode_of(main, sub)
    if mode is None or not msg.base_mode & px4.FLAG_CUSTOM_MODE_ENABLED:
        v.count("QS_RX_RANGE")
        return False
    why = v.commander.set_mode(mode, "SET_MODE")
    if why is not None:
        _refuse(v, why)
    return True


def on_setpoint(v: Airframe, msg) -> bool:
    """SET_ATTITUDE_TARGET or SET_POSITION_TARGET_LOCAL_NED (``protocol.setpoints``): a
    valid one is the latest offboard setpoint and, in lockstep, answers the current step
    when its time_boot_ms is the step's (``Airframe.on_step_setpoint``); anything else is
    dropped and counted, never applied."""
    c = v.commander
    try:
        if msg.get_msgId() == M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            kind, sp = attitude_target_to_paper(
                msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate,
                                       msg.body_yaw_rate), msg.thrust)
        else:
            sp = position_target_to_paper(
                msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz), msg.yaw,
                msg.yaw_rate, c.current_yaw(), c.current_position())
            kind = AP_POSITION
    except SetpointError as e:
        v.count(e.counter)
        c.report_refused(str(e))
        return False
    if v.lockstep and msg.time_boot_ms != v.t_us // 1000:
        v.count("QS_RX_STALE")
        return False
    c.on_setpoint(kind, sp)
    if v.lockstep and v.started:
        v.step_setpoint()
    return True


__all__ = ["on_message", "on_command", "on_set_mode", "on_setpoint"]
