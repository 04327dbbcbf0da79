"""The messages the vehicle acts on besides its actuator commands: COMMAND_LONG and the
parameter protocol, one handler per message, each command acknowledged with COMMAND_ACK.

COMMAND_LONG: COMPONENT_ARM_DISARM, SET_MESSAGE_INTERVAL (per link; -1 off, 0 default),
GET_MESSAGE_INTERVAL, REQUEST_MESSAGE (any telemetry message, AUTOPILOT_VERSION,
HEARTBEAT...), REQUEST_AUTOPILOT_CAPABILITIES. Commands and parameter messages for another
system or component are dropped (QS_RX_TARGET). Every answer goes to the link's peers and
once to the address that asked (``MavlinkLink.reply``): without signing an asker is not a
telemetry peer. See ``docs/protocol.md``.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

from protocol.link import Address, MavlinkLink
from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS
from sitl.vehicle.streams import REQUESTABLE

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

_TARGETED = {M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_PARAM_SET,
             M.MAVLINK_MSG_ID_PARAM_REQUEST_READ, M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST}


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
    if mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
        on_command(v, link, msg, src_sys, src_comp, addr)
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
        ok = v.params.set(PARAMS[i], float(msg.param_value))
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


def _arm_disarm(v: Airframe, p1: float) -> int:
    if p1 == 1.0:
        if v.crashed:
            return M.MAV_RESULT_DENIED
        v.armed = True
        v.start_clock()
        v.last_cmd_wall = time.monotonic()
        log.info("armed at t=%.3f s", v.t_us / 1e6)
        return M.MAV_RESULT_ACCEPTED
    if p1 == 0.0:
        v.armed = False
        v.body.cmd[:] = 0.0
        log.info("disarmed at t=%.3f s", v.t_us / 1e6)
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


def on_command(v: Airframe, link: MavlinkLink, msg, src_sys: int, src_comp: int,
               addr: Address) -> None:
    """COMMAND_LONG (module docstring); every command is acknowledged."""
    c = msg.command
    p1, p2 = msg.param1, msg.param2
    if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
        _ack(link, c, _arm_disarm(v, p1), src_sys, src_comp, addr)
    elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        _ack(link, c, _set_message_interval(v, link, p1, p2), src_sys, src_comp, addr)
    elif c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        s = v.streams.schedule[link]
        mid = _msgid(p1)
        if mid in s.interval:
            _ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp, addr)
            link.reply(M.MAVLink_message_interval_message(mid, s.interval[mid]), addr)
        else:
            _ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp, addr)
    elif c in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
        mid = (_msgid(p1) if c == M.MAV_CMD_REQUEST_MESSAGE
               else M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if mid in REQUESTABLE:
            _ack(link, c, M.MAV_RESULT_ACCEPTED, src_sys, src_comp, addr)
            v.streams.update(v)
            answer = v.streams.build_safe(v, mid, link)
            if answer is not None:
                link.reply(answer, addr)
        else:
            _ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp, addr)
    else:
        v.count("QS_RX_UNHANDLED")
        _ack(link, c, M.MAV_RESULT_UNSUPPORTED, src_sys, src_comp, addr)


__all__ = ["on_message", "on_command"]
