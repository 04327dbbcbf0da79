"""PX4's flight modes on the wire: HEARTBEAT ``custom_mode`` and DO_SET_MODE.

PX4 packs its mode into ``custom_mode`` as ``main_mode << 16 | sub_mode << 24``
(``px4_custom_mode.h``: a union of a 16-bit reserved half, the main mode byte and the sub
mode byte) and sets MAV_MODE_FLAG_CUSTOM_MODE_ENABLED in ``base_mode``. Ground stations
(MAVSDK, QGroundControl, pymavlink's ``mode_string_v10``) read it back the same way.

Our vehicle flies a subset: MANUAL (idle on the ground, the state before any mode is
chosen), AUTO.TAKEOFF, AUTO.LOITER (HOLD), AUTO.LAND, OFFBOARD. Pure data: no I/O.
"""

from __future__ import annotations

from typing import NamedTuple

# main modes (px4_custom_mode.h)
MAIN_MANUAL = 1
MAIN_ALTCTL = 2
MAIN_POSCTL = 3
MAIN_AUTO = 4
MAIN_ACRO = 5
MAIN_OFFBOARD = 6
MAIN_STABILIZED = 7
# AUTO sub modes
SUB_AUTO_READY = 1
SUB_AUTO_TAKEOFF = 2
SUB_AUTO_LOITER = 3
SUB_AUTO_MISSION = 4
SUB_AUTO_RTL = 5
SUB_AUTO_LAND = 6
SUB_AUTO_RTGS = 7
SUB_AUTO_FOLLOW_TARGET = 8
SUB_AUTO_PRECLAND = 9

# MAV_MODE_FLAG bits (common.xml)
FLAG_CUSTOM_MODE_ENABLED = 1
FLAG_TEST_ENABLED = 2
FLAG_AUTO_ENABLED = 4
FLAG_GUIDED_ENABLED = 8
FLAG_STABILIZE_ENABLED = 16
FLAG_HIL_ENABLED = 32
FLAG_MANUAL_INPUT_ENABLED = 64
FLAG_SAFETY_ARMED = 128


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode of a main and sub mode."""
    return (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    c = int(custom_mode)
    return (c >> 16) & 0xFF, (c >> 24) & 0xFF


class Mode(NamedTuple):
    """One PX4 mode: its main and sub mode bytes and its name as PX4's tools print it."""

    main: int
    sub: int
    name: str

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(self.main, self.sub)


MANUAL = Mode(MAIN_MANUAL, 0, "MANUAL")
TAKEOFF = Mode(MAIN_AUTO, SUB_AUTO_TAKEOFF, "TAKEOFF")
HOLD = Mode(MAIN_AUTO, SUB_AUTO_LOITER, "HOLD")  # PX4 "Hold", AUTO_LOITER
LAND = Mode(MAIN_AUTO, SUB_AUTO_LAND, "LAND")
OFFBOARD = Mode(MAIN_OFFBOARD, 0, "OFFBOARD")
#: the modes our vehicle can be put in (DO_SET_MODE); others are refused
FLOWN = (MANUAL, TAKEOFF, HOLD, LAND, OFFBOARD)
_BY_CUSTOM = {m.custom_mode: m for m in FLOWN}


def mode_of(main: int, sub: int) -> Mode | None:
    """The flown mode of DO_SET_MODE's (main, sub), None if we do not fly it. A main
    mode of AUTO without a sub mode is refused (PX4 needs one); OFFBOARD and MANUAL
    ignore the sub mode."""
    main, sub = int(main), int(sub)
    if main in (MAIN_OFFBOARD, MAIN_MANUAL):
        sub = 0
    return _BY_CUSTOM.get(encode_custom_mode(main, sub))


def base_mode(mode: Mode, armed: bool, attitude_controlled: bool = True) -> int:
    """HEARTBEAT base_mode as PX4 sets it for a multicopter (``streams/HEARTBEAT.hpp`` from
    ``vehicle_control_mode``, which ``commander/ModeUtil/control_mode.cpp`` fills per mode):
    CUSTOM_MODE_ENABLED always, SAFETY_ARMED when armed; MANUAL_INPUT for the manual modes
    (MANUAL, STABILIZED, ALTCTL, POSCTL, ACRO); STABILIZE when the attitude is controlled
    (every mode but ACRO; in OFFBOARD only when the setpoints are not body rates or
    actuators: ``attitude_controlled``); AUTO | GUIDED | STABILIZE for the AUTO modes. PX4
    never sets GUIDED outside AUTO (not in OFFBOARD either), nor HIL in SITL."""
    flags = FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= FLAG_SAFETY_ARMED
    if mode.main in (MAIN_MANUAL, MAIN_STABILIZED, MAIN_ALTCTL, MAIN_POSCTL):
        flags |= FLAG_MANUAL_INPUT_ENABLED | FLAG_STABILIZE_ENABLED
    elif mode.main == MAIN_ACRO:
        flags |= FLAG_MANUAL_INPUT_ENABLED
    elif mode.main == MAIN_AUTO:
        flags |= FLAG_AUTO_ENABLED | FLAG_GUIDED_ENABLED | FLAG_STABILIZE_ENABLED
    elif mode.main == MAIN_OFFBOARD and attitude_controlled:
        flags |= FLAG_STABILIZE_ENABLED
    return flags


__all__ = [name for name in dir() if name.isupper()] + [
    "Mode", "encode_custom_mode", "decode_custom_mode", "mode_of", "base_mode"]
