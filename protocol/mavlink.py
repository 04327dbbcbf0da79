"""MAVLink 2 messages of the vehicle, built from SI state in the paper's frames.

* :class:`Telemetry` builds every telemetry message of the airframe from a paper 13-state,
  converting frames (``protocol.frames``) and SI units to each message's units; message
  objects are reused, so building is cheap (pack them at once).
* :func:`heartbeat`, :func:`sys_status`, :func:`extended_sys_state`, :func:`system_time`,
  :func:`statustext`, :func:`autopilot_version`: the vehicle's status messages, in the
  GENERIC identity by default and PX4's with the arguments ``docs/px4.md`` describes.
* :func:`decode_controls` turns ``HIL_ACTUATOR_CONTROLS.controls`` into rotor thrusts in
  newtons through a motor map, refusing NaN / inf / out-of-range values.

Framing lives in ``protocol.framing``, signing in ``protocol.signing``, the parameter table
in ``protocol.params``, the link (socket, peers, sequence numbers) in ``protocol.link``.
Message semantics, units and frames: ``docs/protocol.md``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

from pymavlink.dialects.v20 import common as mavlink2

from protocol.frames import euler_from_quat_ned, state_to_mavlink

M = mavlink2
MODE_ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED  # 128
FLAG_LOCKSTEP = 1
DEFAULT_MOTOR_MAP = (0, 1, 2, 3)
EARTH_RADIUS_M = 6378137.0
#: PX4 SITL's default home (Zurich): latitude deg, longitude deg, altitude m AMSL.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
NAN21 = [math.nan] + [0.0] * 20  # "unknown" covariance: NaN in the first element

__all__ = [
    "M", "MODE_ARMED", "FLAG_LOCKSTEP", "DEFAULT_MOTOR_MAP", "DEFAULT_HOME", "NAN21",
    "Telemetry", "decode_controls", "parse_motor_map", "heartbeat", "sys_status",
    "system_time", "statustext", "autopilot_version", "extended_sys_state", "sw_version",
    "SENSORS_GENERIC", "SENSORS_PX4", "PREARM_CHECK", "HEALTHY_ABSENT_PX4", "CAPS_GENERIC",
    "CAPS_PX4",
]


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


def heartbeat(armed: bool, system_status: int, autopilot: int = M.MAV_AUTOPILOT_GENERIC,
              base_mode: int | None = None, custom_mode: int = 0):
    """HEARTBEAT of a quadrotor. Default: the GENERIC identity (base mode CUSTOM_MODE_ENABLED
    plus SAFETY_ARMED when armed, custom mode 0). The PX4 identity passes
    ``autopilot=MAV_AUTOPILOT_PX4`` with ``protocol.px4.base_mode`` and the mode's
    ``custom_mode`` (``docs/px4.md``)."""
    if base_mode is None:
        base_mode = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MODE_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, autopilot, base_mode & 0xFF,
                                       int(custom_mode) & 0xFFFFFFFF, system_status, 3)


#: SYS_STATUS sensors of the GENERIC identity (an IMU only)
SENSORS_GENERIC = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
#: SYS_STATUS sensors of the PX4 identity: the IMU, magnetometer, barometer and GPS whose
#: health MAVSDK's ``health_all_ok`` reads (``telemetry_impl.cpp``), and the attitude
#: estimate (AHRS) PX4 reports with them (``streams/SYS_STATUS.hpp``). The simulated
#: vehicle's state is exact, so each is present, enabled and healthy.
SENSORS_PX4 = (SENSORS_GENERIC | M.MAV_SYS_STATUS_SENSOR_3D_MAG
               | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
               | M.MAV_SYS_STATUS_AHRS)
PREARM_CHECK = M.MAV_SYS_STATUS_PREARM_CHECK
#: healthy though absent (PX4 sets the health bit of every component without an error,
#: present or not, ``SYS_STATUS.hpp``): without it MAVProxy's fence module, which starts
#: "healthy", announces a fence breach on the first SYS_STATUS
HEALTHY_ABSENT_PX4 = M.MAV_SYS_STATUS_GEOFENCE


def sys_status(rx_ok: int, rx_bad: int, resends: int, load_permille: int,
               sensors: int = SENSORS_GENERIC, prearm_ok: bool | None = None,
               healthy_absent: int = 0):
    """SYS_STATUS: ``sensors`` present, enabled and healthy, ``healthy_absent`` only
    healthy; with ``prearm_ok`` not None
    also MAV_SYS_STATUS_PREARM_CHECK present and enabled, healthy when ``prearm_ok`` (PX4:
    healthy when the vehicle can arm in its mode). No battery: voltage UINT16_MAX, current
    and remaining -1 (as PX4 without one). ``drop_rate_comm`` = dropped / all received frames
    (c%), ``errors_comm`` = dropped frames, ``errors_count1`` = lockstep re-sends."""
    present = sensors
    health = sensors | healthy_absent
    if prearm_ok is not None:
        present |= PREARM_CHECK
        if prearm_ok:
            health |= PREARM_CHECK
    total = rx_ok + rx_bad
    drop = _i(10000.0 * rx_bad / total, 0, 10000) if total else 0
    return M.MAVLink_sys_status_message(present, present, health, _i(load_permille, 0, 1000),
                                        65535, -1, -1, drop, min(rx_bad, 65535),
                                        min(resends, 65535), 0, 0, 0, 0, 0, 0)


def extended_sys_state(landed_state: int):
    """EXTENDED_SYS_STATE of a multicopter: VTOL state undefined, MAV_LANDED_STATE_*."""
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, int(landed_state))


def system_time(t_us: int, now: float | None = None):
    now = time.time() if now is None else now
    return M.MAVLink_system_time_message(int(now * 1e6), (t_us // 1000) & 0xFFFFFFFF)


def statustext(severity: int, text: str):
    return M.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50], 0, 0)


#: AUTOPILOT_VERSION capabilities of the GENERIC identity: MAVLink 2, and the parameter
#: protocol's bytewise encoding of integers (``protocol.params.ParamDef.encode``)
CAPS_GENERIC = M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
#: ... of the PX4 identity: also what its commander does (float parameters, COMMAND_INT,
#: SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED offboard setpoints). Not FTP (it
#: only answers NAK), missions, fences, rally points or actuator targets (RESERVED2), which
#: PX4 claims.
CAPS_PX4 = (CAPS_GENERIC | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)


def sw_version(version: tuple[int, int, int], kind: int = M.FIRMWARE_VERSION_TYPE_DEV) -> int:
    """PX4's packing of a software version: major << 24 | minor << 16 | patch << 8 | type."""
    return (version[0] << 24) | (version[1] << 16) | (version[2] << 8) | kind


def autopilot_version(sysid: int, version: tuple[int, int, int] = (0, 1, 0),
                      capabilities: int = CAPS_GENERIC):
    """AUTOPILOT_VERSION: ``capabilities``, flight software version ``version`` (dev),
    uid ``"QS"`` << 48 | sysid."""
    return M.MAVLink_autopilot_version_message(
        capabilities, sw_version(version), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
        0x5153000000000000 | sysid, [0] * 18)
