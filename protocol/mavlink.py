"""Thin MAVLink 2 helpers shared by the airframe process and its clients.

* :class:`Telemetry` builds every telemetry message of the airframe from a paper 13-state,
  converting frames (``protocol.frames``) and SI units to each message's units; message
  objects are reused, so building is cheap (pack them at once).
* :func:`decode_controls` turns ``HIL_ACTUATOR_CONTROLS.controls`` into rotor thrusts in
  newtons through a motor map, refusing NaN / inf / out-of-range values.
* :data:`PARAMS` is the parameter table (names <= 16 characters) of the parameter protocol.
* :func:`scan_frames` splits one UDP datagram into MAVLink frames and classifies junk;
  :func:`verify_signature` checks a MAVLink 2 signature (the replay check is the caller's).
* :func:`load_signing_key` reads the 32-byte signing key from a file or the environment.

HIL_ACTUATOR_CONTROLS (93) as the airframe reads it: ``controls[map[i]]`` is paper rotor
``i + 1``'s thrust divided by the airframe's maximum rotor thrust (``QS_FMAX``), in
[0, 1] ([-1, 1] with ``QS_REVERSIBLE`` = 1); ``mode`` carries ``MAV_MODE_FLAG_SAFETY_ARMED``
(128); ``flags`` bit 0 = lockstep; ``time_usec`` = the ``time_usec`` of the telemetry step
the command answers.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import math
import os
import struct
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from protocol.frames import euler_from_quat_ned, state_to_mavlink

M = mavlink2
MODE_ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED  # 128
FLAG_LOCKSTEP = 1
DEFAULT_MOTOR_MAP = (0, 1, 2, 3)
EARTH_RADIUS_M = 6378137.0
#: PX4 SITL's default home (Zurich): latitude deg, longitude deg, altitude m AMSL.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
#: MAVLink signing timestamps count 10 us since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX = 1420070400
SIGNING_KEY_ENV = "QUADSWARM_SIGNING_KEY"
SIGNING_KEY_FILE_ENV = "QUADSWARM_SIGNING_KEY_FILE"
NAN21 = [math.nan] + [0.0] * 20  # "unknown" covariance: NaN in the first element

__all__ = [
    "M", "MODE_ARMED", "FLAG_LOCKSTEP", "DEFAULT_MOTOR_MAP", "DEFAULT_HOME", "ParamDef",
    "PARAMS", "PARAM_INDEX", "Telemetry", "decode_controls", "parse_motor_map",
    "scan_frames", "verify_signature", "signing_timestamp", "load_signing_key",
    "parse_signing_key", "param_id_bytes", "SigningKeyError",
]


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ParamDef:
    """One parameter: ``kind`` "real" (MAV_PARAM_TYPE_REAL32) or "int" (INT32, C-cast
    encoding: the float field holds the integer's value); ``writable`` False = read-only
    (a PARAM_SET is answered with the unchanged value)."""

    name: str
    kind: str
    writable: bool
    unit: str
    doc: str

    @property
    def mav_type(self) -> int:
        return M.MAV_PARAM_TYPE_REAL32 if self.kind == "real" else M.MAV_PARAM_TYPE_INT32


def _p(name, kind, writable, unit, doc) -> ParamDef:
    assert len(name) <= 16, name
    return ParamDef(name, kind, writable, unit, doc)


_COUNTERS = [
    ("QS_RX_OK", "valid frames received and handled"),
    ("QS_RX_BAD", "frames or bytes dropped for any reason (sum of the QS_RX_* below)"),
    ("QS_RX_GARBAGE", "runs of bytes that are not a MAVLink frame"),
    ("QS_RX_TRUNC", "truncated frames"),
    ("QS_RX_CRC", "frames with a bad checksum"),
    ("QS_RX_UNKNOWN", "frames of an unknown message id"),
    ("QS_RX_TARGET", "commands for another system or component"),
    ("QS_RX_RANGE", "controls or values NaN, infinite or out of range"),
    ("QS_RX_STALE", "actuator commands for a step other than the current one"),
    ("QS_RX_UNSIGNED", "unsigned frames while signing is on"),
    ("QS_RX_BADSIG", "frames with a wrong signature"),
    ("QS_RX_REPLAY", "correctly signed frames with an old timestamp (replays)"),
    ("QS_RX_UNHANDLED", "valid frames of messages the airframe does not act on"),
    ("QS_TX_RESEND", "lockstep telemetry re-sent because a command did not come"),
    ("QS_FS_COUNT", "failsafe activations"),
]

PARAMS: tuple[ParamDef, ...] = (
    _p("QS_MASS", "real", True, "kg", "mass"),
    _p("QS_IXX", "real", True, "kg m^2", "inertia J[0,0] (body FLU = paper)"),
    _p("QS_IYY", "real", True, "kg m^2", "inertia J[1,1]"),
    _p("QS_IZZ", "real", True, "kg m^2", "inertia J[2,2]"),
    _p("QS_IXY", "real", True, "kg m^2", "product of inertia J[0,1] = J[1,0]"),
    _p("QS_IXZ", "real", True, "kg m^2", "product of inertia J[0,2] = J[2,0]"),
    _p("QS_IYZ", "real", True, "kg m^2", "product of inertia J[1,2] = J[2,1]"),
    _p("QS_ARM_L", "real", True, "m", "arm length L of (3)"),
    _p("QS_YAW_E", "real", True, "m", "yaw coefficient E of (3)"),
    _p("QS_FMAX", "real", True, "N", "maximum rotor thrust (control 1.0)"),
    _p("QS_FMIN", "real", True, "N", "minimum rotor thrust (realistic rotors)"),
    _p("QS_REVERSIBLE", "int", True, "", "1: signed thrust, controls in [-1, 1], unclamped"),
    _p("QS_MOTOR_TAU", "real", True, "s", "first-order motor time constant (0: none)"),
    _p("QS_CTRL_RATE", "real", True, "Hz", "control (telemetry step) rate; before start only"),
    _p("QS_PHYS_RATE", "real", True, "Hz", "physics rate, a multiple of QS_CTRL_RATE"),
    _p("QS_GRAVITY", "real", False, "m/s^2", "gravity"),
    _p("QS_LOCKSTEP", "int", False, "", "1: lockstep, 0: real time"),
    _p("QS_FS_TIMEOUT", "real", True, "s", "real time: command loss before failsafe"),
    _p("QS_FS_ACTION", "int", True, "", "failsafe action: 0 cut motors, 1 hover thrust"),
    _p("QS_RESEND_MS", "real", True, "ms", "lockstep: re-send interval of step telemetry"),
    _p("QS_IMU_ACC_STD", "real", True, "m/s^2", "HIGHRES_IMU accelerometer noise std"),
    _p("QS_IMU_GYR_STD", "real", True, "rad/s", "HIGHRES_IMU gyro noise std"),
    _p("QS_SIGNING", "int", False, "", "1: MAVLink 2 signing required"),
    _p("QS_STEP", "int", False, "", "current telemetry step k"),
    _p("QS_CRASHED", "int", False, "", "1 after ground contact"),
    *(_p(n, "int", False, "", d) for n, d in _COUNTERS),
)
PARAM_INDEX = {p.name: i for i, p in enumerate(PARAMS)}
COUNTER_NAMES = tuple(n for n, _ in _COUNTERS)
RX_DROP_COUNTERS = tuple(n for n in COUNTER_NAMES if n.startswith("QS_RX_")
                         and n not in ("QS_RX_OK", "QS_RX_BAD", "QS_RX_UNHANDLED"))


def param_id_bytes(name: str) -> bytes:
    return name.encode("ascii")[:16]


# --------------------------------------------------------------------------------------
# Commands in
# --------------------------------------------------------------------------------------

def parse_motor_map(text: str | Sequence[int] | None) -> tuple[int, int, int, int]:
    """``"0,1,2,3"`` -> control channel of paper rotors 1..4 (distinct, each in 0..15)."""
    if text is None:
        return DEFAULT_MOTOR_MAP
    vals = [int(v) for v in (text.split(",") if isinstance(text, str) else text)]
    if len(vals) != 4 or len(set(vals)) != 4 or not all(0 <= v <= 15 for v in vals):
        raise ValueError(f"motor map needs 4 distinct channels in 0..15, got {text!r}")
    return tuple(vals)  # type: ignore[return-value]


def decode_controls(controls: Sequence[float], fmax: float, reversible: bool,
                    motor_map: Sequence[int] = DEFAULT_MOTOR_MAP) -> list[float] | None:
    """Rotor thrusts (N, paper rotors 1..4) of HIL_ACTUATOR_CONTROLS.controls, or None when
    a mapped control is NaN, infinite or outside [0, 1] ([-1, 1] if reversible)."""
    lo = -1.0 if reversible else 0.0
    out = []
    for ch in motor_map:
        c = controls[ch]
        if not (lo <= c <= 1.0):  # also False for NaN
            return None
        out.append(c * fmax)
    return out


# --------------------------------------------------------------------------------------
# Framing and signing
# --------------------------------------------------------------------------------------

_MAP = M.mavlink_map
_V2, _V1 = 0xFD, 0xFE
try:  # pymavlink depends on fastcrc; fall back to its own CRC class otherwise
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    def _crc(data: bytes, extra: int) -> int:
        return _mcrf4xx(bytes((extra,)), _mcrf4xx(data))
except Exception:  # pragma: no cover
    def _crc(data: bytes, extra: int) -> int:
        c = M.x25crc(bytes(data))
        c.accumulate(bytes((extra,)))
        return c.crc


def scan_frames(data: bytes) -> list[tuple]:
    """Classify the bytes of one datagram.

    Returns a list of ``("ok", frame, msgid, signed)``, ``("garbage", nbytes)``,
    ``("truncated",)``, ``("crc", msgid)``, ``("unknown", msgid)`` and ``("flags",)``
    (unknown incompatibility flags). After a bad frame the scan resumes at the next byte
    that could start a frame, so a genuine frame behind junk in the same datagram is found.
    """
    out: list[tuple] = []
    n = len(data)
    i = 0
    while i < n:
        b = data[i]
        if b != _V2 and b != _V1:
            j2, j1 = data.find(b"\xfd", i), data.find(b"\xfe", i)
            j = min(j for j in (j2, j1, n) if j >= 0)
            out.append(("garbage", j - i))
            i = j
            continue
        if b == _V2:
            if n - i < 12:
                out.append(("truncated",))
                i += 1
                continue
            plen, iflags = data[i + 1], data[i + 2]
            if iflags & ~1:
                out.append(("flags",))
                i += 1
                continue
            signed = bool(iflags & 1)
            flen = 12 + plen + (13 if signed else 0)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            hdr = 10
        else:
            if n - i < 8:
                out.append(("truncated",))
                i += 1
                continue
            plen = data[i + 1]
            signed = False
            flen = 8 + plen
            msgid = data[i + 5]
            hdr = 6
        if i + flen > n:
            out.append(("truncated",))
            i += 1
            continue
        cls = _MAP.get(msgid)
        if cls is None:
            # Without the message's CRC_EXTRA the checksum cannot be checked: skip the frame.
            out.append(("unknown", msgid))
            i += flen
            continue
        end_crc = i + hdr + plen
        got = data[end_crc] | (data[end_crc + 1] << 8)
        if _crc(data[i + 1:end_crc], cls.crc_extra) != got:
            out.append(("crc", msgid))
            i += 1
            continue
        out.append(("ok", data[i:i + flen], msgid, signed))
        i += flen
    return out


def verify_signature(key: bytes, frame: bytes) -> bool:
    """True when the MAVLink 2 signature of ``frame`` (signed) was made with ``key``."""
    if len(frame) < 25:
        return False
    sig = hashlib.sha256(key + frame[:-6]).digest()[:6]
    return hmac.compare_digest(sig, frame[-6:])


def signature_fields(frame: bytes) -> tuple[int, int]:
    """``(link_id, timestamp)`` of a signed MAVLink 2 frame."""
    return frame[-13], int.from_bytes(frame[-12:-6], "little")


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a UNIX time."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH_UNIX) * 1e5)


class SigningKeyError(ValueError):
    pass


def parse_signing_key(text: str | bytes) -> bytes:
    """A 32-byte key from 32 raw bytes, 64 hex digits or base64 text."""
    if isinstance(text, bytes):
        if len(text) == 32:
            return text
        try:
            text = text.decode("ascii")
        except UnicodeDecodeError:
            raise SigningKeyError("signing key file: not 32 raw bytes, hex or base64") from None
    s = text.strip()
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    try:
        k = base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError):
        k = b""
    if len(k) == 32:
        return k
    raise SigningKeyError("signing key must be 32 bytes: 64 hex digits or base64 of 32 bytes")


def load_signing_key(path: str | Path | None = None, environ=None) -> bytes | None:
    """The signing key: ``path`` if given, else the file named by
    ``QUADSWARM_SIGNING_KEY_FILE``, else ``QUADSWARM_SIGNING_KEY`` (hex or base64); None
    when none is configured."""
    env = os.environ if environ is None else environ
    if path is None and env.get(SIGNING_KEY_FILE_ENV):
        path = env[SIGNING_KEY_FILE_ENV]
    if path is not None:
        return parse_signing_key(Path(path).read_bytes())
    if env.get(SIGNING_KEY_ENV):
        return parse_signing_key(env[SIGNING_KEY_ENV])
    return None


# --------------------------------------------------------------------------------------
# Telemetry out
# --------------------------------------------------------------------------------------

def _i(v: float, lo: int, hi: int) -> int:
    """Round to an integer field, NaN -> 0, clamped to the field's range."""
    if v != v:
        return 0
    return int(max(lo, min(hi, round(v))))


class Telemetry:
    """Builds the airframe's messages from a paper state. Times: ``t_us`` simulation
    microseconds (``time_usec``; ``time_boot_ms`` = t_us // 1000)."""

    def __init__(self, home: Sequence[float] = DEFAULT_HOME) -> None:
        self.home_lat, self.home_lon, self.home_alt = (float(v) for v in home)
        self._m_per_deg_lat = math.pi / 180.0 * EARTH_RADIUS_M
        self._m_per_deg_lon = self._m_per_deg_lat * math.cos(math.radians(self.home_lat))
        o = M.MAVLink_odometry_message(0, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, 0, 0, 0,
                                       [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, NAN21, NAN21, 0,
                                       M.MAV_ESTIMATOR_TYPE_MOCAP, 100)
        self._odo = o
        self._att = M.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0)
        self._attq = M.MAVLink_attitude_quaternion_message(0, 1, 0, 0, 0, 0, 0, 0, [0, 0, 0, 0])
        self._lpos = M.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0)
        self._gpos = M.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0)
        self._imu = M.MAVLink_highres_imu_message(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                  15.0, 0x3F | 512 | 2048 | 4096, 0)
        self._act = M.MAVLink_actuator_output_status_message(0, 0, [0.0] * 32)

    # The scalar conversion is shared by all messages of one step.
    @staticmethod
    def convert(x: Sequence[float]) -> tuple:
        return state_to_mavlink(x)

    def odometry(self, t_us: int, conv: tuple):
        pos, q, _vn, vb, w = conv
        o = self._odo
        o.time_usec = t_us
        o.x, o.y, o.z = pos
        o.q = q
        o.vx, o.vy, o.vz = vb
        o.rollspeed, o.pitchspeed, o.yawspeed = w
        return o

    def attitude(self, t_us: int, conv: tuple):
        a = self._att
        a.time_boot_ms = (t_us // 1000) & 0xFFFFFFFF
        a.roll, a.pitch, a.yaw = euler_from_quat_ned(conv[1])
        a.rollspeed, a.pitchspeed, a.yawspeed = conv[4]
        return a

    def attitude_quaternion(self, t_us: int, conv: tuple):
        a = self._attq
        a.time_boot_ms = (t_us // 1000) & 0xFFFFFFFF
        a.q1, a.q2, a.q3, a.q4 = conv[1]
        a.rollspeed, a.pitchspeed, a.yawspeed = conv[4]
        return a

    def local_position_ned(self, t_us: int, conv: tuple):
        m = self._lpos
        m.time_boot_ms = (t_us // 1000) & 0xFFFFFFFF
        m.x, m.y, m.z = conv[0]
        m.vx, m.vy, m.vz = conv[2]
        return m

    def latlon(self, north_m: float, east_m: float) -> tuple[float, float]:
        """Flat-earth latitude/longitude (deg) of a local NED offset from home."""
        return (self.home_lat + north_m / self._m_per_deg_lat,
                self.home_lon + east_m / self._m_per_deg_lon)

    def global_position_int(self, t_us: int, conv: tuple):
        (n, e, d), q, (vn, ve, vd) = conv[0], conv[1], conv[2]
        lat, lon = self.latlon(n, e)
        m = self._gpos
        m.time_boot_ms = (t_us // 1000) & 0xFFFFFFFF
        m.lat = _i(lat * 1e7, -900000000, 900000000)
        m.lon = _i(lon * 1e7, -1800000000, 1800000000)
        m.alt = _i((self.home_alt - d) * 1000.0, -2**31, 2**31 - 1)
        m.relative_alt = _i(-d * 1000.0, -2**31, 2**31 - 1)
        m.vx = _i(vn * 100.0, -32768, 32767)
        m.vy = _i(ve * 100.0, -32768, 32767)
        m.vz = _i(vd * 100.0, -32768, 32767)
        yaw = euler_from_quat_ned(q)[2]
        m.hdg = _i(math.degrees(yaw) % 360.0 * 100.0, 0, 35999)
        return m

    def home_position(self, t_us: int):
        return M.MAVLink_home_position_message(
            _i(self.home_lat * 1e7, -900000000, 900000000),
            _i(self.home_lon * 1e7, -1800000000, 1800000000),
            _i(self.home_alt * 1000.0, -2**31, 2**31 - 1), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
            0.0, 0.0, 0.0, t_us)

    def highres_imu(self, t_us: int, conv: tuple, specific_force_flu: Sequence[float],
                    acc_noise: Sequence[float] = (0.0, 0.0, 0.0),
                    gyro_noise: Sequence[float] = (0.0, 0.0, 0.0)):
        """Specific force (accelerometer, m/s^2) and gyro (rad/s) in body FRD."""
        fx, fy, fz = specific_force_flu
        m = self._imu
        m.time_usec = t_us
        m.xacc, m.yacc, m.zacc = fx + acc_noise[0], -fy + acc_noise[1], -fz + acc_noise[2]
        w = conv[4]
        m.xgyro, m.ygyro, m.zgyro = w[0] + gyro_noise[0], w[1] + gyro_noise[1], w[2] + gyro_noise[2]
        alt = self.home_alt - conv[0][2]
        m.pressure_alt = alt
        m.abs_pressure = 1013.25 * max(0.0, 1.0 - 2.25577e-5 * alt) ** 5.25588  # hPa, ISA
        return m

    def actuator_output_status(self, t_us: int, rotor_n: Sequence[float]):
        """Rotor thrusts actually applied, N, paper rotors 1..4 in ``actuator[0..3]``."""
        m = self._act
        m.time_usec = t_us
        m.active = 0b1111
        a = m.actuator
        a[0], a[1], a[2], a[3] = rotor_n[0], rotor_n[1], rotor_n[2], rotor_n[3]
        return m


def heartbeat(armed: bool, system_status: int):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MODE_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_GENERIC, base, 0,
                                       system_status, 3)


def sys_status(rx_ok: int, rx_bad: int, resends: int, load_permille: int):
    sensors = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    total = rx_ok + rx_bad
    drop = _i(10000.0 * rx_bad / total, 0, 10000) if total else 0
    return M.MAVLink_sys_status_message(sensors, sensors, sensors, _i(load_permille, 0, 1000),
                                        65535, -1, -1, drop, min(rx_bad, 65535),
                                        min(resends, 65535), 0, 0, 0, 0, 0, 0)


def system_time(t_us: int, now: float | None = None):
    now = time.time() if now is None else now
    return M.MAVLink_system_time_message(int(now * 1e6), (t_us // 1000) & 0xFFFFFFFF)


def statustext(severity: int, text: str):
    return M.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


def autopilot_version(sysid: int, version: tuple[int, int, int] = (0, 1, 0)):
    caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
    sw = (version[0] << 24) | (version[1] << 16) | (version[2] << 8) | M.FIRMWARE_VERSION_TYPE_DEV
    return M.MAVLink_autopilot_version_message(
        caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x5153000000000000 | sysid, [0] * 18)


# --------------------------------------------------------------------------------------
# Fast path: the per-step ODOMETRY, framed without building pymavlink objects
# --------------------------------------------------------------------------------------

_ODO_CLS = M.MAVLink_odometry_message
_ODO_HEAD = struct.Struct("<Qfff4fffffff")
_ODO_TAIL = struct.Struct("<21f21fBBBBb").pack(
    *NAN21, *NAN21, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, 0, M.MAV_ESTIMATOR_TYPE_MOCAP,
    100)


def odometry_payload(t_us: int, conv: tuple) -> bytes:
    """ODOMETRY payload bytes (wire order) as :meth:`Telemetry.odometry` + pymavlink pack
    would make them (covariances unknown, LOCAL_NED / BODY_FRD, quality 100)."""
    pos, q, _vn, vb, w = conv
    return _ODO_HEAD.pack(t_us, pos[0], pos[1], pos[2], q[0], q[1], q[2], q[3],
                          vb[0], vb[1], vb[2], w[0], w[1], w[2]) + _ODO_TAIL


def frame_v2(mav, msgid: int, crc_extra: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame of ``payload`` with ``mav``'s ids, sequence number and signing state
    (advances neither; the caller increments ``mav.seq``) — byte-identical to pymavlink."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    sign = mav.signing.sign_outgoing
    hdr = bytes((0xFD, plen, 1 if sign else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                 msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
    body = hdr + payload[:plen]
    crc = _crc(body[1:], crc_extra)
    frame = body + bytes((crc & 0xFF, crc >> 8))
    if sign:
        s = mav.signing
        frame += bytes((s.link_id,)) + s.timestamp.to_bytes(6, "little")
        frame += hashlib.sha256(s.secret_key + frame).digest()[:6]
        s.timestamp += 1
    return frame


# --------------------------------------------------------------------------------------
# Fast path of the ground side: ODOMETRY in, HIL_ACTUATOR_CONTROLS out
# --------------------------------------------------------------------------------------

_ODO_ID = M.MAVLINK_MSG_ID_ODOMETRY
_ODO_EXTRA = _ODO_CLS.crc_extra
_ODO_LEN = _ODO_CLS.unpacker.size
_HIL_CLS = M.MAVLink_hil_actuator_controls_message
_HIL_ID = M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_HIL_PACK = struct.Struct("<QQ16fB")
_HIL_EXTRA = _HIL_CLS.crc_extra
assert _HIL_PACK.size == _HIL_CLS.unpacker.size


class Odometry:
    """The ODOMETRY fields the ground agents use (pymavlink names)."""

    __slots__ = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed",
                 "pitchspeed", "yawspeed", "sysid")

    def get_type(self) -> str:
        return "ODOMETRY"

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self.sysid


def fast_odometry(data: bytes) -> Odometry | None:
    """An unsigned MAVLink 2 datagram holding exactly one valid ODOMETRY, decoded without
    pymavlink; None for anything else (the caller then uses the full parser)."""
    if len(data) < 12 or data[0] != _V2 or data[2] != 0:
        return None
    plen = data[1]
    if len(data) != 12 + plen or (data[7] | (data[8] << 8) | (data[9] << 16)) != _ODO_ID:
        return None
    got = data[10 + plen] | (data[11 + plen] << 8)
    if _crc(data[1:10 + plen], _ODO_EXTRA) != got:
        return None
    payload = data[10:10 + plen]
    if plen < _ODO_LEN:
        payload = payload + bytes(_ODO_LEN - plen)
    v = _ODO_HEAD.unpack_from(payload)
    o = Odometry()
    o.sysid = data[5]
    o.time_usec, o.x, o.y, o.z = v[0], v[1], v[2], v[3]
    o.q = v[4:8]
    o.vx, o.vy, o.vz, o.rollspeed, o.pitchspeed, o.yawspeed = v[8:14]
    return o


def fast_hil_actuator_controls(data: bytes) -> tuple | None:
    """The fields of an unsigned MAVLink 2 datagram holding exactly one valid
    HIL_ACTUATOR_CONTROLS (``(time_usec, flags, 16 controls, mode)``, wire order), decoded
    without pymavlink or :func:`scan_frames`; None for anything else (the airframe's
    per-step message; the caller then takes the full path)."""
    if len(data) < 12 or data[0] != _V2 or data[2] != 0:
        return None
    plen = data[1]
    if len(data) != 12 + plen or (data[7] | (data[8] << 8) | (data[9] << 16)) != _HIL_ID:
        return None
    if _crc(data[1:10 + plen], _HIL_EXTRA) != data[10 + plen] | (data[11 + plen] << 8):
        return None
    payload = data[10:10 + plen]
    if plen < _HIL_PACK.size:
        payload = payload + bytes(_HIL_PACK.size - plen)
    return _HIL_PACK.unpack_from(payload)


def hil_actuator_controls_frame(mav, time_usec: int, controls: Sequence[float], mode: int,
                                flags: int) -> bytes:
    """A HIL_ACTUATOR_CONTROLS frame byte-identical to pymavlink's pack (signed if ``mav``
    signs); advances ``mav.seq``."""
    ctl = list(controls) + [0.0] * (16 - len(controls))
    frame = frame_v2(mav, _HIL_ID, _HIL_CLS.crc_extra,
                     _HIL_PACK.pack(time_usec, flags, *ctl, mode))
    mav.seq = (mav.seq + 1) % 256
    return frame
