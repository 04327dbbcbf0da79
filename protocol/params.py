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
from dataclasses import dataclass

from protocol.mavlink import M


@dataclass(frozen=True)
class ParamDef:
    """One parameter: ``kind`` "real" (MAV_PARAM_TYPE_REAL32) or "int" (INT32, C-cast
    encoding: the float field holds the integer's value); ``writable`` False = read-only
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
    ("QS_FS_COUNT", "failsafe activations"),
]

_INF = math.inf
PARAMS: tuple[ParamDef, ...] = (
    _p("QS_MASS", "real", True, "kg", "mass", 0.0, _INF, 0.5, above=True),
    _p("QS_IXX", "real", True, "kg m^2", "inertia J[0,0] (body FLU = paper); J stays "
       "positive definite", 0.0, _INF, 0.005, above=True),
    _p("QS_IYY", "real", True, "kg m^2", "inertia J[1,1]", 0.0, _INF, 0.005, above=True),
    _p("QS_IZZ", "real", True, "kg m^2", "inertia J[2,2]", 0.0, _INF, 0.009, above=True),
    _p("QS_IXY", "real", True, "kg m^2", "product of inertia J[0,1] = J[1,0]"),
    _p("QS_IXZ", "real", True, "kg m^2", "product of inertia J[0,2] = J[2,0]"),
    _p("QS_IYZ", "real", True, "kg m^2", "product of inertia J[1,2] = J[2,1]"),
    _p("QS_ARM_L", "real", True, "m", "arm length L of (3)", 0.0, _INF, 0.25, above=True),
    _p("QS_YAW_E", "real", True, "m", "yaw coefficient E of (3)", -_INF, _INF, 0.05),
    _p("QS_FMAX", "real", True, "N", "maximum rotor thrust (control 1.0); > QS_FMIN",
       0.0, _INF, 4.0, above=True),
    _p("QS_FMIN", "real", True, "N", "minimum rotor thrust (realistic rotors); < QS_FMAX"),
    _p("QS_REVERSIBLE", "int", True, "", "1: signed thrust, controls in [-1, 1], unclamped",
       0, 1, 1),
    _p("QS_MOTOR_TAU", "real", True, "s", "first-order motor time constant (0: none)",
       0.0, _INF, 0.0),
    _p("QS_CTRL_RATE", "real", True, "Hz", "control (telemetry step) rate; before start only",
       0.0, _INF, 250.0, above=True),
    _p("QS_PHYS_RATE", "real", True, "Hz", "physics rate, a multiple of QS_CTRL_RATE (whole "
       "microseconds per control period); before start only", 0.0, _INF, 1000.0, above=True),
    _p("QS_GRAVITY", "real", False, "m/s^2", "gravity", default=9.81),
    _p("QS_LOCKSTEP", "int", False, "", "1: lockstep, 0: real time", default=1),
    _p("QS_FS_TIMEOUT", "real", True, "s", "real time: command loss before failsafe",
       0.0, _INF, 0.5, above=True),
    _p("QS_FS_ACTION", "int", True, "", "failsafe action: 0 cut motors, 1 hover thrust",
       0, 1, 1),
    _p("QS_RESEND_MS", "real", True, "ms", "lockstep: re-send interval of step telemetry",
       1.0, _INF, 20.0),
    _p("QS_IMU_ACC_STD", "real", True, "m/s^2", "HIGHRES_IMU accelerometer noise std",
       0.0, _INF, 0.0),
    _p("QS_IMU_GYR_STD", "real", True, "rad/s", "HIGHRES_IMU gyro noise std", 0.0, _INF, 0.0),
    _p("QS_SIGNING", "int", False, "", "1: MAVLink 2 signing required"),
    _p("QS_STEP", "int", False, "", "current telemetry step k"),
    _p("QS_CRASHED", "int", False, "", "1 after ground contact"),
    *(_p(n, "int", False, "", d) for n, d in _COUNTERS),
)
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
                 "QS_RX_UNSIGNED", "QS_RX_BADSIG", "QS_RX_REPLAY", "QS_FS_COUNT")


def param_id_bytes(name: str) -> bytes:
    """The 16-byte PARAM_* ``param_id`` field of a name."""
    return name.encode("ascii")[:16]


def param_id_text(raw: str | bytes) -> str:
    """A received ``param_id`` as text (pymavlink gives str or bytes, NUL padded)."""
    text = raw if isinstance(raw, str) else raw.decode("ascii", "replace")
    return text.rstrip("\x00")


__all__ = ["ParamDef", "PARAMS", "PARAM_INDEX", "PARAM_BY_NAME", "COUNTER_NAMES",
           "RX_DROP_COUNTERS", "PHYSICAL_PARAMS", "LINK_COUNTERS", "param_id_bytes",
           "param_id_text"]
