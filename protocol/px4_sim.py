"""PX4 SITL's simulator link ("simulator_mavlink"): sensor models and message fields.

Pure (no sockets, no clock): the values the simulator sends to a stock PX4 over its
MAVLink TCP link, in the units ``src/modules/simulation/simulator_mavlink/
SimulatorMavlink.cpp`` reads them, and the decoding of PX4's HIL_ACTUATOR_CONTROLS.

* HIL_SENSOR (``update_sensors``): accel m/s^2 body FRD, gyro rad/s body FRD, mag gauss
  body FRD, ``abs_pressure`` hPa (PX4 multiplies by 100 to Pa), ``temperature`` degC,
  ``pressure_alt`` m, ``diff_pressure`` hPa. PX4 uses a sensor only when *all* of its bits
  of ``fields_updated`` are set (``SensorSource`` in SimulatorMavlink.hpp): ACCEL 0b111,
  GYRO 0b111000, MAG 0b111000000, BARO 0b1101000000000 = 0x1A00 (abs_pressure bit 9,
  pressure_alt bit 11 and temperature bit 12 together), DIFF_PRESS 0b10000000000 (bit 10,
  not sent: a multicopter has no pitot). ``id`` 0 is the IMU whose ``time_usec`` sets PX4's
  clock (``handle_message_hil_sensor``: ``px4_clock_settime`` then
  ``px4_lockstep_progress``).
* HIL_GPS (``handle_message_hil_gps``): lat/lon degE7, alt mm (AMSL), eph/epv cm, vel and
  vn/ve/vd cm/s, cog cdeg (65535: unknown -> NaN), ``fix_type``, ``satellites_visible``.
* HIL_STATE_QUATERNION (``handle_message_hil_state_quaternion``, ground truth only): q
  body FRD -> NED, rates rad/s, lat/lon degE7, alt mm, vx/vy/vz cm/s NED, and
  xacc/yacc/zacc divided by 1000 into m/s^2 (PX4 and jMAVSim use mm/s^2 although
  common.xml says mG).
* HIL_ACTUATOR_CONTROLS (``actuator_controls_from_outputs``): ``controls`` are
  ``actuator_outputs_sim`` (``pwm_out_sim/PWMSim.cpp`` scales non-reversible motors to
  [0, 1]), all zero unless armed; ``mode`` = 1 (custom) | 128 (MAV_MODE_FLAG_SAFETY_ARMED)
  when armed; ``flags`` bit 0 set by a lockstep build.

Models and their errors:

* Barometer: ISA troposphere, p = 101325 (1 - 2.25577e-5 h)^5.25588 Pa, T = 15 - 6.5 h/km
  degC, h = home altitude + height. Exact for the standard atmosphere; no noise or drift.
* Magnetometer: within 2 deg of latitude and longitude of PX4's default home (Zurich) a
  one-entry table of the WMM there (declination +3.2 deg, inclination 63.6 deg, 0.480
  gauss; rounded values for 2024, error against the WMM < ~0.5 deg and ~1 %, and so
  against PX4's own WMM lookup in ``src/lib/world_magnetic_model`` as well); elsewhere a
  centred tilted dipole with the IGRF-13 (2020) first-degree coefficients (g10 -29404.8,
  g11 -1450.9, h11 4652.5 nT; pole 80.2 N, 72.7 W), whose error against the WMM is several
  degrees and in places 15-20 deg in declination (at Zurich itself -14 deg instead of +3
  deg, inclination 65.8 instead of 63.6 deg, 0.486 gauss) and up to ~20 % in magnitude.
  PX4's EKF2 takes the declination from its WMM table, so a dipole field means a yaw error
  of that size and may fail ``EKF2_MAG_CHECK``: fly near the table entries or add one.
* GPS: a local tangent-plane approximation on the WGS-84 ellipsoid: metres to degrees with
  the meridian and prime-vertical radii of curvature at the home latitude (error < 1 mm per
  km of offset for offsets of a few km); no noise, eph 0.3 m, epv 0.4 m.

Home: (lat deg, lon deg, alt m AMSL), default PX4's (``PX4_HOME_LAT/LON/ALT`` defaults of
the SITL: Zurich 47.397742, 8.545594, 488 m).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from protocol.frames import quat_paper_to_ned, quat_to_matrix

#: PX4 connects to the simulator on TCP 4560 + instance (px4-rc.simulator)
PX4_SIM_PORT_BASE = 4560
#: one HIL_SENSOR per 4 ms (IMU_INTEG_RATE 250 in px4-rc.simulator)
SENSOR_PERIOD_US = 4000
#: PX4's default SITL home (Zurich): latitude deg, longitude deg, altitude m AMSL
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

# HIL_SENSOR fields_updated (SimulatorMavlink.hpp SensorSource)
FIELDS_ACCEL = 0b111
FIELDS_GYRO = 0b111000
FIELDS_MAG = 0b111000000
FIELDS_BARO = 0b1101000000000  # abs_pressure (bit 9), pressure_alt (11), temperature (12)
FIELDS_DIFF_PRESS = 0b10000000000  # bit 10: not sent
FIELDS_ALL = FIELDS_ACCEL | FIELDS_GYRO | FIELDS_MAG | FIELDS_BARO  # 0x1BFF

MODE_FLAG_CUSTOM = 1
MODE_FLAG_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED
FLAG_LOCKSTEP = 1
GPS_FIX_3D = 3
GPS_SATELLITES = 10
GPS_EPH_CM = 30
GPS_EPV_CM = 40
COG_UNKNOWN = 65535

# ISA troposphere
P0_PA = 101325.0
T0_C = 15.0
LAPSE_K_PER_M = 0.0065
# WGS-84
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3
# IGRF-13 (2020) degree-1 Gauss coefficients, nT
IGRF_G10, IGRF_G11, IGRF_H11 = -29404.8, -1450.9, 4652.5

__all__ = [
    "PX4_SIM_PORT_BASE", "SENSOR_PERIOD_US", "DEFAULT_HOME", "FIELDS_ACCEL", "FIELDS_GYRO",
    "FIELDS_MAG", "FIELDS_BARO", "FIELDS_DIFF_PRESS", "FIELDS_ALL", "MODE_FLAG_ARMED",
    "MODE_FLAG_CUSTOM", "FLAG_LOCKSTEP", "sim_port", "isa_pressure_pa", "isa_temperature_c",
    "earth_field_ned_gauss", "dipole_field_ned_gauss", "MAG_TABLE", "LocalGeo",
    "hil_sensor_fields", "hil_gps_fields",
    "hil_state_quaternion_fields", "actuator_controls_to_thrusts",
]


def sim_port(instance: int) -> int:
    """TCP port PX4 instance ``instance`` connects to (``4560 + instance``)."""
    i = int(instance)
    if not 0 <= i <= 65535 - PX4_SIM_PORT_BASE:
        raise ValueError(f"instance {instance}: gives no TCP port")
    return PX4_SIM_PORT_BASE + i


def isa_pressure_pa(alt_m: float) -> float:
    """ISA static pressure at altitude ``alt_m`` AMSL (troposphere formula)."""
    return P0_PA * (1.0 - 2.25577e-5 * alt_m) ** 5.25588


def isa_temperature_c(alt_m: float) -> float:
    return T0_C - LAPSE_K_PER_M * alt_m


#: (lat deg, lon deg, declination deg, inclination deg, total field gauss): rounded WMM
#: values near PX4's default home (module doc)
MAG_TABLE = ((47.397742, 8.545594, 3.2, 63.6, 0.480),)
MAG_TABLE_RADIUS_DEG = 2.0


def dipole_field_ned_gauss(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Earth magnetic field (gauss, local NED) of the centred tilted IGRF dipole."""
    b0 = math.sqrt(IGRF_G10 ** 2 + IGRF_G11 ** 2 + IGRF_H11 ** 2)
    m = np.array([IGRF_G11, IGRF_H11, IGRF_G10]) / b0  # dipole moment direction, ECEF
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    r = np.array([math.cos(phi) * math.cos(lam), math.cos(phi) * math.sin(lam), math.sin(phi)])
    b_ecef = b0 * (3.0 * float(m @ r) * r - m) * 1e-5  # nT -> gauss
    north = np.array([-math.sin(phi) * math.cos(lam), -math.sin(phi) * math.sin(lam),
                      math.cos(phi)])
    east = np.array([-math.sin(lam), math.cos(lam), 0.0])
    return np.array([b_ecef @ north, b_ecef @ east, -(b_ecef @ r)])


def earth_field_ned_gauss(lat_deg: float, lon_deg: float) -> np.ndarray:
    """Earth magnetic field (gauss, local NED): the table entry near (lat, lon), else the
    tilted dipole (module doc: models and errors)."""
    for lat0, lon0, decl, incl, total in MAG_TABLE:
        near = max(abs(lat_deg - lat0), abs(lon_deg - lon0)) <= MAG_TABLE_RADIUS_DEG
        if near:
            d, i = math.radians(decl), math.radians(incl)
            h = total * math.cos(i)
            return np.array([h * math.cos(d), h * math.sin(d), total * math.sin(i)])
    return dipole_field_ned_gauss(lat_deg, lon_deg)


class LocalGeo:
    """Home and the local NED <-> geodetic map of the module doc (WGS-84 tangent plane)."""

    def __init__(self, home: Sequence[float] = DEFAULT_HOME) -> None:
        self.lat0, self.lon0, self.alt0 = (float(v) for v in home)
        s = math.sin(math.radians(self.lat0))
        w = math.sqrt(1.0 - WGS84_E2 * s * s)
        self.r_meridian = WGS84_A * (1.0 - WGS84_E2) / w ** 3
        self.r_prime = WGS84_A / w
        self.mag_ned = earth_field_ned_gauss(self.lat0, self.lon0)

    def latlon(self, north_m: float, east_m: float) -> tuple[float, float]:
        lat = self.lat0 + math.degrees(north_m / self.r_meridian)
        lon = self.lon0 + math.degrees(east_m / (self.r_prime * math.cos(math.radians(self.lat0))))
        return lat, lon


def _i(v: float, lo: int, hi: int) -> int:
    return int(max(lo, min(hi, round(v))))


def _geo(home) -> LocalGeo:
    return home if isinstance(home, LocalGeo) else LocalGeo(home)


def hil_sensor_fields(t_us: int, x13: Sequence[float], specific_force_flu: Sequence[float],
                      home: Sequence[float] | LocalGeo = DEFAULT_HOME,
                      rng: np.random.Generator | None = None,
                      noise: tuple[float, float] = (0.0, 0.0)) -> dict:
    """HIL_SENSOR's fields (``hil_sensor_encode`` keywords) in PX4's units for the paper
    state ``x13`` and the accelerometer's specific force (body FLU, m/s^2); white noise of
    ``noise = (acc_std, gyro_std)`` when ``rng`` is given."""
    geo = _geo(home)
    x = [float(v) for v in x13]
    q_ned = quat_paper_to_ned(x[6:10])
    q_ned = q_ned / np.linalg.norm(q_ned)
    r_nb = quat_to_matrix(q_ned)  # body FRD -> NED
    mag = r_nb.T @ geo.mag_ned
    f = specific_force_flu
    acc = [float(f[0]), -float(f[1]), -float(f[2])]
    gyro = [x[10], -x[11], -x[12]]
    if rng is not None and (noise[0] > 0.0 or noise[1] > 0.0):
        da = rng.normal(0.0, noise[0], 3) if noise[0] > 0.0 else np.zeros(3)
        dg = rng.normal(0.0, noise[1], 3) if noise[1] > 0.0 else np.zeros(3)
        acc = [a + float(d) for a, d in zip(acc, da, strict=True)]
        gyro = [g + float(d) for g, d in zip(gyro, dg, strict=True)]
    alt = geo.alt0 + x[2]
    return dict(time_usec=int(t_us), xacc=acc[0], yacc=acc[1], zacc=acc[2],
                xgyro=gyro[0], ygyro=gyro[1], zgyro=gyro[2],
                xmag=float(mag[0]), ymag=float(mag[1]), zmag=float(mag[2]),
                abs_pressure=isa_pressure_pa(alt) * 0.01, diff_pressure=0.0,
                pressure_alt=alt, temperature=isa_temperature_c(alt),
                fields_updated=FIELDS_ALL, id=0)


def hil_gps_fields(t_us: int, x13: Sequence[float],
                   home: Sequence[float] | LocalGeo = DEFAULT_HOME) -> dict:
    """HIL_GPS's fields (``hil_gps_encode`` keywords): a perfect 3D fix of the paper state."""
    geo = _geo(home)
    px, py, pz, vx, vy, vz = (float(v) for v in list(x13)[:6])
    vn, ve, vd = vy, vx, -vz  # ENU -> NED
    lat, lon = geo.latlon(py, px)
    speed = math.hypot(vn, ve)
    cog = COG_UNKNOWN if speed < 0.01 else _i(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0,
                                              0, 35999)
    return dict(time_usec=int(t_us), fix_type=GPS_FIX_3D,
                lat=_i(lat * 1e7, -900000000, 900000000),
                lon=_i(lon * 1e7, -1800000000, 1800000000),
                alt=_i((geo.alt0 + pz) * 1000.0, -2 ** 31, 2 ** 31 - 1),
                eph=GPS_EPH_CM, epv=GPS_EPV_CM, vel=_i(speed * 100.0, 0, 65534),
                vn=_i(vn * 100.0, -32768, 32767), ve=_i(ve * 100.0, -32768, 32767),
                vd=_i(vd * 100.0, -32768, 32767), cog=cog,
                satellites_visible=GPS_SATELLITES, id=0, yaw=0)


def hil_state_quaternion_fields(t_us: int, x13: Sequence[float],
                                specific_force_flu: Sequence[float], g: float,
                                home: Sequence[float] | LocalGeo = DEFAULT_HOME) -> dict:
    """HIL_STATE_QUATERNION's fields (``hil_state_quaternion_encode`` keywords): ground
    truth; acceleration = kinematic NED acceleration in mm/s^2 (what PX4 reads)."""
    geo = _geo(home)
    x = [float(v) for v in x13]
    q = quat_paper_to_ned(x[6:10])
    q = q / np.linalg.norm(q)
    f = specific_force_flu
    a_ned = quat_to_matrix(q) @ np.array([f[0], -f[1], -f[2]], dtype=float)
    a_ned[2] += g
    lat, lon = geo.latlon(x[1], x[0])
    vn, ve, vd = x[4], x[3], -x[5]
    speed = math.sqrt(vn * vn + ve * ve + vd * vd)
    return dict(time_usec=int(t_us), attitude_quaternion=[float(c) for c in q],
                rollspeed=x[10], pitchspeed=-x[11], yawspeed=-x[12],
                lat=_i(lat * 1e7, -900000000, 900000000),
                lon=_i(lon * 1e7, -1800000000, 1800000000),
                alt=_i((geo.alt0 + x[2]) * 1000.0, -2 ** 31, 2 ** 31 - 1),
                vx=_i(vn * 100.0, -32768, 32767), vy=_i(ve * 100.0, -32768, 32767),
                vz=_i(vd * 100.0, -32768, 32767),
                ind_airspeed=_i(speed * 100.0, 0, 65535), true_airspeed=_i(speed * 100.0, 0, 65535),
                xacc=_i(a_ned[0] * 1000.0, -32768, 32767),
                yacc=_i(a_ned[1] * 1000.0, -32768, 32767),
                zacc=_i(a_ned[2] * 1000.0, -32768, 32767))


#: tolerance on the [0, 1] range of a motor control (float32 rounding of PX4's scaling)
CONTROL_EPS = 1e-6


def actuator_controls_to_thrusts(controls: Sequence[float], mode: int, f_max: float,
                                 motor_map: Sequence[int] = (0, 1, 2, 3)) -> list[float] | None:
    """Rotor thrusts (N, paper rotors 1..4; ``controls[motor_map[i - 1]]`` drives rotor i)
    of a HIL_ACTUATOR_CONTROLS: zero when not armed (``mode & 128 == 0``), else
    ``control * f_max``; None (refuse the message) when a mapped control of an armed message
    is NaN, infinite or outside [0, 1]."""
    if not int(mode) & MODE_FLAG_ARMED:
        return [0.0, 0.0, 0.0, 0.0]
    out = []
    for ch in motor_map:
        c = float(controls[ch])
        if not (-CONTROL_EPS <= c <= 1.0 + CONTROL_EPS):  # also False for NaN
            return None
        out.append(min(1.0, max(0.0, c)) * f_max)
    return out
