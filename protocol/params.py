"""The vehicle parameter table, declared once (PX4 declares each parameter once, too).

Each :class:`ParamDef` names one parameter of the MAVLink parameter protocol (id <= 16
characters) with its wire type, unit, the range a PARAM_SET must fall in, its default for a
stand-alone vehicle and what it changes. The vehicle's parameter server
(``sitl.vehicle``), the ground's parameter reads and ``docs/protocol.md`` use this table;
the vehicle binds each writable name to its effect.

Pure data: no I/O.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from protocol.mavlink import M


@dataclass(frozen=True)
class ParamDef:
    """One parameter: ``kind`` "real" (MAV_PARAM_TYPE_REAL32) or "int" (INT32, bytewise
    encoding: the float field carries the integer's four bytes, :meth:`encode`);
    ``writable`` False = read-only
    (a PARAM_SET is answered with the unchanged value). A PARAM_SET is refused unless the
    value is finite and inside the range: ``minimum <= v <= maximum``, or
    ``minimum < v`` when ``minimum_exclusive`` (e.g. a mass must be > 0), and integral for
    "int". The vehicle may refuse more (structural checks: inertia positive definite,
    QS_FMIN < QS_FMAX, the rate rule). ``default`` is the stand-alone vehicle's (a scenario
    or the command line sets the physical ones)."""

    name: str
    kind: str
    writable: bool
    unit: str
    doc: str
    minimum: float = -math.inf
    maximum: float = math.inf
    default: float = 0.0
    minimum_exclusive: bool = False

    @property
    def mav_type(self) -> int:
        return M.MAV_PARAM_TYPE_REAL32 if self.kind == "real" else M.MAV_PARAM_TYPE_INT32

    def encode(self, value: float) -> float:
        """``PARAM_VALUE.param_value`` of ``value``: PX4's bytewise encoding (an INT32's
        four bytes carried in the float, as MAVSDK, QGroundControl and MAVProxy read a PX4
        vehicle's integers), reals as they are."""
        if self.kind == "real":
            return float(value)
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]

    def decode(self, raw: float) -> float:
        """The value a ``param_value`` of this parameter carries (:meth:`encode` undone);
        NaN when the float cannot hold one (a NaN or infinite raw value for an integer)."""
        if self.kind == "real":
            return float(raw)
        if not math.isfinite(raw) and not math.isnan(raw):
            return math.nan
        try:
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])
        except (OverflowError, struct.error):
            return math.nan

    def in_range(self, value: float) -> bool:
        """True for a finite value inside the range (integral for "int")."""
        if not math.isfinite(value) or value > self.maximum:
            return False
        if value < self.minimum or (self.minimum_exclusive and value == self.minimum):
            return False
        return self.kind != "int" or float(value).is_integer()

    def range_text(self) -> str:
        """The range as the docs print it, e.g. ``(0, inf)`` or ``[1, inf)``."""
        lo = "(" if self.minimum_exclusive or self.minimum == -math.inf else "["
        hi = ")" if self.maximum == math.inf else "]"
        return f"{lo}{self.minimum:g}, {self.maximum:g}{hi}"


def _p(name: str, kind: str, writable: bool, unit: str, doc: str, minimum: float = -math.inf,
       maximum: float = math.inf, default: float = 0.0, *, above: bool = False) -> ParamDef:
    """A table row; ``above=True``: the value must be strictly above ``minimum``."""
    assert len(name) <= 16, name
    return ParamDef(name, kind, writable, unit, doc, minimum, maximum, default, above)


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
    ("QS_TX_ERROR", "telemetry messages that could not be built or packed (not sent)"),
    ("QS_NONFINITE", "crashes on a non-finite or diverged state (|x| >= 1e15)"),
    ("QS_FS_COUNT", "failsafe activations"),
]

_INF = math.inf
# Limits (each one line why). Values of every shipped scenario lie well inside them.
MASS_MAX_KG = 1000.0  # beyond any multirotor; keeps thrust/mass and g*mass finite
INERTIA_MIN_KG_M2 = 1e-7  # a 27 g Crazyflie has 1.4e-5; smaller makes J^-1 blow the rates up
INERTIA_MAX_KG_M2 = 100.0  # beyond any multirotor
ARM_MIN_M, ARM_MAX_M = 1e-3, 10.0  # a physical arm; 1e30 gave NaN torques (issue 15)
YAW_E_MAX_M = 1.0  # |E| = yaw torque per thrust; real rotors are ~0.01-0.1 m
THRUST_MAX_N = 1000.0  # per rotor; bounds the force and the float32 telemetry
MOTOR_TAU_MAX_S = 10.0  # a lag longer than this is no rotor
FS_TIMEOUT_MAX_S = 10.0  # a longer command loss than this is no failsafe (1e30 disabled it)
RESEND_MAX_MS = 5000.0  # lockstep re-send; longer stalls a lost datagram's step for seconds
CTRL_RATE_MAX_HZ = 1000.0  # control steps: each costs a telemetry burst (CPU denial of service)
PHYS_RATE_MAX_HZ = 10000.0  # physics steps cost CPU in real time (denial of service)
GRAVITY_MAX_M_S2 = 100.0  # ten Earth gravities
IMU_ACC_STD_MAX = 100.0  # m/s^2: noise beyond 10 g is no sensor
IMU_GYR_STD_MAX = 10.0  # rad/s: noise beyond this is no sensor
#: RK4 on the motor lag tau dm/dt = cmd - m is stable for dt/tau < 2.785 (|R(-dt/tau)| <= 1,
#: R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24); requiring tau >= dt keeps a margin of 2.8 and an
#: accurate, non-oscillating lag (R(-1) = 0.375). tau = 0 means no lag (thrust = command).
MOTOR_TAU_MIN_STEPS = 1.0


def motor_lag_stable(tau_s: float, physics_rate_hz: float) -> bool:
    """The stability limit of QS_MOTOR_TAU at a physics rate: ``tau = 0`` (no lag) or
    ``tau >= MOTOR_TAU_MIN_STEPS / physics_rate`` (see the constant)."""
    return tau_s == 0.0 or tau_s * physics_rate_hz >= MOTOR_TAU_MIN_STEPS


#: Onboard autopilot (``sitl.autopilot``, docs/autopilot.md). PX4's names and, where the
#: units agree, PX4's defaults; rate-loop gains act on angular acceleration (ours, not PX4's
#: normalised torque) and default to the flyable controller's. Angles and rates in PX4's
#: deg and deg/s on the wire, rad inside.
RATE_GAIN_MAX = 1000.0  # 1/s: a rate loop faster than the 1 kHz physics is no loop
RATE_I_MAX = 1e5  # 1/s^2
RATE_INT_LIM_MAX = 1000.0  # rad/s^2 of integral authority
POS_GAIN_MAX = 20.0  # 1/s (or m/s^2 per m/s): well beyond any multirotor tuning
VEL_MAX_M_S = 100.0  # m/s
AUTOPILOT_PARAMS: tuple[ParamDef, ...] = (
    _p("MC_ROLL_P", "real", True, "1/s", "roll attitude P: body rate per rad of error",
       0.0, 100.0, 8.0),
    _p("MC_PITCH_P", "real", True, "1/s", "pitch attitude P", 0.0, 100.0, 8.0),
    _p("MC_YAW_P", "real", True, "1/s", "yaw attitude P", 0.0, 100.0, 4.0),
    _p("MC_YAW_WEIGHT", "real", True, "", "weight of yaw against tilt in the attitude error",
       0.0, 1.0, 0.4, above=True),
    _p("MC_ROLLRATE_P", "real", True, "1/s", "roll rate P: angular acceleration per rate "
       "error (PX4: normalised torque)", 0.0, RATE_GAIN_MAX, 25.0),
    _p("MC_ROLLRATE_I", "real", True, "1/s^2", "roll rate I: angular acceleration per "
       "integrated rate error", 0.0, RATE_I_MAX, 5.0),
    _p("MC_ROLLRATE_D", "real", True, "", "roll rate D on the measured angular acceleration",
       0.0, 10.0, 0.0),
    _p("MC_PITCHRATE_P", "real", True, "1/s", "pitch rate P", 0.0, RATE_GAIN_MAX, 25.0),
    _p("MC_PITCHRATE_I", "real", True, "1/s^2", "pitch rate I", 0.0, RATE_I_MAX, 5.0),
    _p("MC_PITCHRATE_D", "real", True, "", "pitch rate D", 0.0, 10.0, 0.0),
    _p("MC_YAWRATE_P", "real", True, "1/s", "yaw rate P", 0.0, RATE_GAIN_MAX, 10.0),
    _p("MC_YAWRATE_I", "real", True, "1/s^2", "yaw rate I", 0.0, RATE_I_MAX, 2.0),
    _p("MC_YAWRATE_D", "real", True, "", "yaw rate D", 0.0, 10.0, 0.0),
    _p("MC_RR_INT_LIM", "real", True, "rad/s^2", "roll rate integral limit (PX4: "
       "normalised torque)", 0.0, RATE_INT_LIM_MAX, 20.0),
    _p("MC_PR_INT_LIM", "real", True, "rad/s^2", "pitch rate integral limit", 0.0,
       RATE_INT_LIM_MAX, 20.0),
    _p("MC_YR_INT_LIM", "real", True, "rad/s^2", "yaw rate integral limit", 0.0,
       RATE_INT_LIM_MAX, 5.0),
    _p("MC_ROLLRATE_MAX", "real", True, "deg/s", "roll rate setpoint limit", 0.0, 3600.0,
       math.degrees(10.0), above=True),
    _p("MC_PITCHRATE_MAX", "real", True, "deg/s", "pitch rate setpoint limit", 0.0, 3600.0,
       math.degrees(10.0), above=True),
    _p("MC_YAWRATE_MAX", "real", True, "deg/s", "yaw rate setpoint limit", 0.0, 3600.0,
       math.degrees(5.0), above=True),
    _p("MPC_XY_P", "real", True, "1/s", "horizontal position P: velocity per m of error",
       0.0, POS_GAIN_MAX, 0.95),
    _p("MPC_Z_P", "real", True, "1/s", "vertical position P", 0.0, POS_GAIN_MAX, 1.2),
    _p("MPC_XY_VEL_P_ACC", "real", True, "1/s", "horizontal velocity P: m/s^2 per m/s",
       0.0, POS_GAIN_MAX, 3.0, above=True),
    _p("MPC_XY_VEL_I_ACC", "real", True, "1/s^2", "horizontal velocity I", 0.0,
       POS_GAIN_MAX, 0.4),
    _p("MPC_XY_VEL_D_ACC", "real", True, "", "horizontal velocity D (on the measurement)",
       0.0, POS_GAIN_MAX, 0.2),
    _p("MPC_Z_VEL_P_ACC", "real", True, "1/s", "vertical velocity P", 0.0, POS_GAIN_MAX,
       4.0, above=True),
    _p("MPC_Z_VEL_I_ACC", "real", True, "1/s^2", "vertical velocity I", 0.0, POS_GAIN_MAX,
       1.0),
    _p("MPC_Z_VEL_D_ACC", "real", True, "", "vertical velocity D", 0.0, POS_GAIN_MAX, 0.0),
    _p("MPC_XY_VEL_MAX", "real", True, "m/s", "horizontal velocity limit", 0.0,
       VEL_MAX_M_S, 12.0, above=True),
    _p("MPC_Z_VEL_MAX_UP", "real", True, "m/s", "ascent velocity limit", 0.0, VEL_MAX_M_S,
       3.0, above=True),
    _p("MPC_Z_VEL_MAX_DN", "real", True, "m/s", "descent velocity limit", 0.0, VEL_MAX_M_S,
       1.5, above=True),
    _p("MPC_TILTMAX_AIR", "real", True, "deg", "tilt limit of the thrust axis in flight",
       1.0, 89.0, 45.0),
    _p("MPC_THR_MIN", "real", True, "", "minimum collective thrust in flight (of 4 QS_FMAX)",
       0.0, 1.0, 0.12),
    _p("MPC_THR_MAX", "real", True, "", "maximum collective thrust (of 4 QS_FMAX)", 0.0, 1.0,
       1.0, above=True),
    _p("MPC_THR_XY_MARG", "real", True, "", "horizontal thrust margin kept when the "
       "vertical thrust has priority (of 4 QS_FMAX)", 0.0, 0.5, 0.3),
    _p("MPC_THR_HOVER", "real", True, "", "hover thrust (of 4 QS_FMAX); informative: the "
       "autopilot uses QS_MASS QS_GRAVITY", 0.0, 1.0, 0.5 * 9.81 / 16.0, above=True),
)
#: Commander (arming, take-off, landing, offboard loss; read by the vehicle's commander).
COMMANDER_PARAMS: tuple[ParamDef, ...] = (
    _p("COM_OF_LOSS_T", "real", True, "s", "offboard setpoint loss before the failsafe",
       0.0, 60.0, 1.0, above=True),
    _p("MIS_TAKEOFF_ALT", "real", True, "m", "take-off altitude above the ground", 0.0,
       1000.0, 2.5, above=True),
    _p("MPC_TKO_SPEED", "real", True, "m/s", "take-off climb speed", 0.0, VEL_MAX_M_S, 1.5,
       above=True),
    _p("MPC_LAND_SPEED", "real", True, "m/s", "landing descent speed", 0.0, VEL_MAX_M_S,
       0.7, above=True),
    _p("COM_DISARM_LAND", "real", True, "s", "disarm this long after landing (< 0: never)",
       -1.0, 60.0, 2.0),
    _p("QS_LAND_VZ_MAX", "real", True, "m/s", "touchdown vertical speed above which ground "
       "contact is a crash", 0.0, VEL_MAX_M_S, 2.0, above=True),
    _p("QS_LAND_TILT_MAX", "real", True, "deg", "tilt above which ground contact is a crash",
       0.0, 180.0, 30.0, above=True),
)

PARAMS: tuple[ParamDef, ...] = (
    _p("QS_MASS", "real", True, "kg", "mass", 0.0, MASS_MAX_KG, 0.5, above=True),
    _p("QS_IXX", "real", True, "kg m^2", "inertia J[0,0] (body FLU = paper); J stays "
       "positive definite", INERTIA_MIN_KG_M2, INERTIA_MAX_KG_M2, 0.005),
    _p("QS_IYY", "real", True, "kg m^2", "inertia J[1,1]", INERTIA_MIN_KG_M2,
       INERTIA_MAX_KG_M2, 0.005),
    _p("QS_IZZ", "real", True, "kg m^2", "inertia J[2,2]", INERTIA_MIN_KG_M2,
       INERTIA_MAX_KG_M2, 0.009),
    _p("QS_IXY", "real", True, "kg m^2", "product of inertia J[0,1] = J[1,0]",
       -INERTIA_MAX_KG_M2, INERTIA_MAX_KG_M2),
    _p("QS_IXZ", "real", True, "kg m^2", "product of inertia J[0,2] = J[2,0]",
       -INERTIA_MAX_KG_M2, INERTIA_MAX_KG_M2),
    _p("QS_IYZ", "real", True, "kg m^2", "product of inertia J[1,2] = J[2,1]",
       -INERTIA_MAX_KG_M2, INERTIA_MAX_KG_M2),
    _p("QS_ARM_L", "real", True, "m", "arm length L of (3)", ARM_MIN_M, ARM_MAX_M, 0.25),
    _p("QS_YAW_E", "real", True, "m", "yaw coefficient E of (3)", -YAW_E_MAX_M, YAW_E_MAX_M,
       0.05),
    _p("QS_FMAX", "real", True, "N", "maximum rotor thrust (control 1.0); > QS_FMIN",
       0.0, THRUST_MAX_N, 4.0, above=True),
    _p("QS_FMIN", "real", True, "N", "minimum rotor thrust (realistic rotors); < QS_FMAX",
       -THRUST_MAX_N, THRUST_MAX_N),
    _p("QS_REVERSIBLE", "int", True, "", "1: signed thrust, controls in [-1, 1], unclamped",
       0, 1, 1),
    _p("QS_MOTOR_TAU", "real", True, "s", "first-order motor time constant (0: none); "
       "0 or >= one physics step (RK4 stability)", 0.0, MOTOR_TAU_MAX_S, 0.0),
    _p("QS_CTRL_RATE", "real", True, "Hz", "control (telemetry step) rate; before start only",
       0.0, CTRL_RATE_MAX_HZ, 250.0, above=True),
    _p("QS_PHYS_RATE", "real", True, "Hz", "physics rate, a multiple of QS_CTRL_RATE (whole "
       "microseconds per control period); before start only", 0.0, PHYS_RATE_MAX_HZ, 1000.0,
       above=True),
    _p("QS_GRAVITY", "real", False, "m/s^2", "gravity", 0.0, GRAVITY_MAX_M_S2, 9.81),
    _p("QS_LOCKSTEP", "int", False, "", "1: lockstep, 0: real time", default=1),
    _p("QS_FS_TIMEOUT", "real", True, "s", "real time: command loss before failsafe",
       0.0, FS_TIMEOUT_MAX_S, 0.5, above=True),
    _p("QS_FS_ACTION", "int", True, "", "failsafe action: 0 cut motors, 1 hover thrust",
       0, 1, 1),
    _p("QS_RESEND_MS", "real", True, "ms", "lockstep: re-send interval of step telemetry "
       "(at least; 4 x the ground's usual answer time when longer)",
       1.0, RESEND_MAX_MS, 20.0),
    _p("QS_IMU_ACC_STD", "real", True, "m/s^2", "HIGHRES_IMU accelerometer noise std",
       0.0, IMU_ACC_STD_MAX, 0.0),
    _p("QS_IMU_GYR_STD", "real", True, "rad/s", "HIGHRES_IMU gyro noise std", 0.0,
       IMU_GYR_STD_MAX, 0.0),
    _p("QS_SIGNING", "int", False, "", "1: MAVLink 2 signing required"),
    _p("QS_STEP", "int", False, "", "current telemetry step k"),
    _p("QS_CRASHED", "int", False, "", "1 after ground contact or a non-finite state"),
    *(_p(n, "int", False, "", d) for n, d in _COUNTERS),
)
# the autopilot's and the commander's after the vehicle's own (their indices stay as they were)
PARAMS = PARAMS + AUTOPILOT_PARAMS + COMMANDER_PARAMS
PARAM_INDEX = {p.name: i for i, p in enumerate(PARAMS)}
PARAM_BY_NAME = {p.name: p for p in PARAMS}
COUNTER_NAMES = tuple(n for n, _ in _COUNTERS)
RX_DROP_COUNTERS = tuple(n for n in COUNTER_NAMES if n.startswith("QS_RX_")
                         and n not in ("QS_RX_OK", "QS_RX_BAD", "QS_RX_UNHANDLED"))
#: the airframe's physical parameters the ground's controller reads back
PHYSICAL_PARAMS = ("QS_MASS", "QS_IXX", "QS_IYY", "QS_IZZ", "QS_IXY", "QS_IXZ", "QS_IYZ",
                   "QS_ARM_L", "QS_YAW_E", "QS_FMAX", "QS_FMIN", "QS_REVERSIBLE",
                   "QS_GRAVITY", "QS_CTRL_RATE")
#: the link counters the ground reads back at the end of a run
LINK_COUNTERS = ("QS_RX_OK", "QS_RX_BAD", "QS_RX_STALE", "QS_RX_RANGE", "QS_TX_RESEND",
                 "QS_RX_UNSIGNED", "QS_RX_BADSIG", "QS_RX_REPLAY", "QS_FS_COUNT",
                 "QS_TX_ERROR", "QS_NONFINITE")


def param_id_bytes(name: str) -> bytes:
    """The 16-byte PARAM_* ``param_id`` field of a name."""
    return name.encode("ascii")[:16]


def param_id_text(raw: str | bytes) -> str:
    """A received ``param_id`` as text (pymavlink gives str or bytes, NUL padded)."""
    text = raw if isinstance(raw, str) else raw.decode("ascii", "replace")
    return text.rstrip("\x00")


__all__ = ["ParamDef", "PARAMS", "AUTOPILOT_PARAMS", "COMMANDER_PARAMS", "PARAM_INDEX",
           "PARAM_BY_NAME", "COUNTER_NAMES",
           "MOTOR_TAU_MIN_STEPS", "motor_lag_stable", "RX_DROP_COUNTERS", "PHYSICAL_PARAMS",
           "LINK_COUNTERS", "param_id_bytes", "param_id_text"]
