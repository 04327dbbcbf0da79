"""ArduPilot SITL's "JSON" simulator interface: the wire format, pure functions (no sockets).

Followed from ArduPilot's sources (``libraries/SITL/SIM_JSON.h``, ``SIM_JSON.cpp``,
``libraries/SITL/examples/JSON/readme.md`` and the reference peer
``libraries/SITL/examples/JSON/pybullet/robot.py``; ports from
``libraries/AP_HAL_SITL/SITL_cmdline.cpp``):

* the physics simulator binds UDP ``9002 + 10 * I`` (``SIM_OUT_PORT``, instance ``-I``) and
  answers every servo packet to the address it came from;
* ArduPilot sends a little-endian binary servo packet: ``uint16 magic, uint16 frame_rate,
  uint32 frame_count, uint16 pwm[16]`` (magic 18458, 40 bytes) or ``pwm[32]`` (magic 29569,
  72 bytes, with ``SERVO_32_ENABLE = 1``);
* the simulator answers one JSON text record; ArduPilot turns each ``"\\n"`` into a NUL and
  parses the text between the last two NULs, so a record is sent as ``"\\n{...}\\n"`` (the
  readme: "preceded by and terminated with" a newline; otherwise the very first record is
  not parsed). The parser is ``strstr`` + ``sscanf("[%f, %f, %f]")`` right after ``"key":``,
  so the JSON is written compactly (no blank after ``:``). Required: ``timestamp`` (s),
  ``imu.gyro`` (rad/s, body FRD), ``imu.accel_body`` (m/s^2, body FRD specific force),
  ``position`` (m, NED), ``velocity`` (m/s, NED) and one of ``attitude`` (roll, pitch, yaw
  rad) or ``quaternion`` (``[q1, q2, q3, q4]`` = ``[w, x, y, z]``, body FRD -> NED: ArduPilot
  calls ``Quaternion::rotation_matrix(dcm)``); the quaternion wins when both are present.

Conversions from the paper's frames (ENU earth, FLU body) happen here (:func:`state_record`,
``protocol.frames``): SI and paper frames inside, wire frames only in ``protocol/``.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from protocol.frames import enu_to_ned, flu_to_frd, quat_paper_to_ned

MAGIC_16 = 18458  # SIM_JSON.h servo_packet_16
MAGIC_32 = 29569  # SIM_JSON.h servo_packet_32
HEADER = struct.Struct("<HHI")  # magic, frame_rate, frame_count
SIZE_16 = HEADER.size + 2 * 16  # 40 bytes
SIZE_32 = HEADER.size + 2 * 32  # 72 bytes
_PWM_16 = struct.Struct("<16H")
_PWM_32 = struct.Struct("<32H")
#: SITL_cmdline.cpp: SIM_OUT_PORT = 9002, "+= _instance * 10"
JSON_BASE_PORT = 9002
JSON_INSTANCE_STRIDE = 10
PWM_MIN_US = 1000.0  # MOT_PWM_MIN of docker/ardupilot/quadswarm-plus.parm
PWM_MAX_US = 2000.0  # MOT_PWM_MAX


class ServoPacketError(ValueError):
    """A datagram that is not an ArduPilot servo packet; ``reason`` is "size" or "magic"."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class ServoPacket(NamedTuple):
    magic: int
    frame_rate: int  # Hz: the time step ArduPilot wants, 1 / frame_rate
    frame_count: int  # increments per frame; repeated on a resend, reset on a restart
    pwm: tuple[int, ...]  # 16 or 32 pulse widths, us (0: channel not output)


def json_port(instance: int) -> int:
    """The UDP port the simulator of SITL instance ``instance`` binds (SITL_cmdline.cpp)."""
    if instance < 0:
        raise ValueError(f"instance {instance}: need >= 0")
    port = JSON_BASE_PORT + JSON_INSTANCE_STRIDE * instance
    if port > 65535:
        raise ValueError(f"instance {instance}: port {port} out of range")
    return port


def parse_servo_packet(data: bytes) -> ServoPacket:
    """One servo packet (SIM_JSON.h ``servo_packet_16`` / ``_32``); ServoPacketError if the
    size or the magic is wrong (both are checked, as ``pybullet/robot.py`` does)."""
    n = len(data)
    if n not in (SIZE_16, SIZE_32):
        raise ServoPacketError("size", f"{n} bytes, need {SIZE_16} or {SIZE_32}")
    magic, rate, count = HEADER.unpack_from(data, 0)
    want = MAGIC_16 if n == SIZE_16 else MAGIC_32
    if magic != want:
        raise ServoPacketError("magic", f"magic {magic} in a {n}-byte packet, need {want}")
    pwm = (_PWM_16 if n == SIZE_16 else _PWM_32).unpack_from(data, HEADER.size)
    return ServoPacket(magic, rate, count, pwm)


def encode_servo_packet(frame_rate: int, frame_count: int, pwm: Sequence[int]) -> bytes:
    """ArduPilot's side (SIM_JSON.cpp ``output_servos``): 16 or 32 channels. For tests and
    tools that play ArduPilot."""
    pwm = tuple(int(p) for p in pwm)
    if len(pwm) == 16:
        return HEADER.pack(MAGIC_16, frame_rate, frame_count) + _PWM_16.pack(*pwm)
    if len(pwm) == 32:
        return HEADER.pack(MAGIC_32, frame_rate, frame_count) + _PWM_32.pack(*pwm)
    raise ValueError(f"{len(pwm)} channels: need 16 or 32")


def pwm_to_unit(pwm: float) -> float:
    """A motor pulse width (us) as a throttle in [0, 1]: 1000 -> 0, 2000 -> 1, clipped; 0
    (a channel ArduPilot does not output) and anything not finite -> 0."""
    if not math.isfinite(pwm) or pwm <= 0:
        return 0.0
    u = (float(pwm) - PWM_MIN_US) / (PWM_MAX_US - PWM_MIN_US)
    return min(1.0, max(0.0, u))


def _vec(name: str, v, n: int) -> list[float]:
    out = [float(c) + 0.0 for c in v]  # + 0.0: no "-0.0"
    if len(out) != n:
        raise ValueError(f"{name}: {len(out)} values, need {n}")
    if not all(math.isfinite(c) for c in out):
        raise ValueError(f"{name}: not finite: {out}")
    return out


def encode_state(t_s: float, gyro_frd, accel_frd, pos_ned, vel_ned, q_ned_frd) -> bytes:
    """One JSON record for ArduPilot (readme.md "SITL input", keys of SIM_JSON.h's keytable):
    ``"\\n{...}\\n"``, compact, floats at repr precision; ValueError for a value not finite
    (ArduPilot's parser would read NaN / Infinity as garbage)."""
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"timestamp: not finite: {t}")
    record = {
        "timestamp": t,
        "imu": {"gyro": _vec("gyro", gyro_frd, 3), "accel_body": _vec("accel_body", accel_frd, 3)},
        "position": _vec("position", pos_ned, 3),
        "velocity": _vec("velocity", vel_ned, 3),
        "quaternion": _vec("quaternion", q_ned_frd, 4),
    }
    text = json.dumps(record, separators=(",", ":"), allow_nan=False)
    return ("\n" + text + "\n").encode("ascii")


def state_record(t_s: float, x13, specific_force_flu) -> bytes:
    """The record of a paper 13-state ``[x, y, z, vx, vy, vz, q0..q3, p, q, r]`` (ENU earth,
    FLU body, quaternion body -> earth; ``sitl.model.state``) and the accelerometer's
    specific force (body FLU), converted with ``protocol.frames``."""
    x = np.asarray(x13, dtype=float)
    if x.shape != (13,):
        raise ValueError(f"state: shape {x.shape}, need (13,)")
    q = x[6:10]
    norm = float(np.linalg.norm(q))
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError(f"quaternion: {q.tolist()}")
    return encode_state(t_s, flu_to_frd(x[10:13]), flu_to_frd(specific_force_flu),
                        enu_to_ned(x[0:3]), enu_to_ned(x[3:6]), quat_paper_to_ned(q / norm))


__all__ = ["MAGIC_16", "MAGIC_32", "SIZE_16", "SIZE_32", "JSON_BASE_PORT", "PWM_MIN_US",
           "PWM_MAX_US", "ServoPacket", "ServoPacketError", "json_port", "parse_servo_packet",
           "encode_servo_packet", "pwm_to_unit", "encode_state", "state_record"]
