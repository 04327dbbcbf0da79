"""The vehicle's parameter server (PARAM_REQUEST_LIST / READ / SET) over ``protocol.params``.

The table declares every parameter once (name, type, unit, range, default); here each name
is bound to where its value lives (``_GET``) and, when writable, to its effect (``_SET``).
A PARAM_SET is refused (counted in QS_RX_RANGE, answered with the unchanged value, a
STATUSTEXT and a log line) when the parameter is read-only, the value is outside the
table's range, or a structural check fails: inertia positive definite, QS_FMIN < QS_FMAX,
the rate rule (``sitl.vehicle.config.control_timing``), rates only before the start, and
QS_MOTOR_TAU 0 or at least one physics step (checked again when QS_PHYS_RATE changes).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

from protocol.mavlink import M
from protocol.params import COUNTER_NAMES, PARAM_BY_NAME, PARAMS, ParamDef, param_id_bytes
from sitl.vehicle.config import INERTIA_PARAMS, inertia_ok, motor_tau_ok

if TYPE_CHECKING:
    from sitl.vehicle.vehicle import Airframe

log = logging.getLogger("quadswarm.airframe")

#: where each parameter's value lives (the counters: ``Airframe.counters``)
_GET: dict[str, Callable[[Airframe], float]] = {
    "QS_MASS": lambda v: v.body.mass[0],
    "QS_IXX": lambda v: v.body.J[0, 0, 0],
    "QS_IYY": lambda v: v.body.J[0, 1, 1],
    "QS_IZZ": lambda v: v.body.J[0, 2, 2],
    "QS_IXY": lambda v: v.body.J[0, 0, 1],
    "QS_IXZ": lambda v: v.body.J[0, 0, 2],
    "QS_IYZ": lambda v: v.body.J[0, 1, 2],
    "QS_ARM_L": lambda v: v.body.L[0],
    "QS_YAW_E": lambda v: v.body.E[0],
    "QS_FMAX": lambda v: v.body.fmax,
    "QS_FMIN": lambda v: v.body.fmin,
    "QS_REVERSIBLE": lambda v: int(v.body.reversible),
    "QS_MOTOR_TAU": lambda v: v.body.tau[0],
    "QS_CTRL_RATE": lambda v: v.timing.control_rate_hz,
    "QS_PHYS_RATE": lambda v: v.timing.physics_rate_hz,
    "QS_GRAVITY": lambda v: v.body.g,
    "QS_LOCKSTEP": lambda v: int(v.lockstep),
    "QS_FS_TIMEOUT": lambda v: v.failsafe.timeout_s,
    "QS_FS_ACTION": lambda v: v.failsafe.action,
    "QS_RESEND_MS": lambda v: v.resend_s * 1000.0,
    "QS_IMU_ACC_STD": lambda v: v.streams.imu_std[0],
    "QS_IMU_GYR_STD": lambda v: v.streams.imu_std[1],
    "QS_SIGNING": lambda v: int(v.key is not None),
    "QS_STEP": lambda v: v.k,
    "QS_CRASHED": lambda v: int(v.crashed),
}
_INERTIA = INERTIA_PARAMS
#: the autopilot's and commander's parameters (PX4's names): their values live in the
#: commander (``Commander.values``); the landing limits are also the physics'
COMMANDER_PARAMS = tuple(p.name for p in PARAMS if p.name not in _GET
                         and p.name not in COUNTER_NAMES)
_LAND_LIMITS = {"QS_LAND_VZ_MAX": "land_vz_max", "QS_LAND_TILT_MAX": "land_tilt_max_deg"}


def commander_values() -> dict[str, float]:
    """The commander's parameters at their defaults."""
    return {name: float(PARAM_BY_NAME[name].default) for name in COMMANDER_PARAMS}


def _set_commander(name: str) -> Callable[[Airframe, float], bool]:
    def setter(v: Airframe, x: float) -> bool:
        if name in _LAND_LIMITS:
            setattr(v.body, _LAND_LIMITS[name], float(x))
        return v.commander.set_value(name, x)
    return setter


for _name in COMMANDER_PARAMS:
    _GET[_name] = (lambda n: lambda v: v.commander.value(n))(_name)


def _set_inertia(name: str) -> Callable[[Airframe, float], bool]:
    i, j = _INERTIA[name]

    def setter(v: Airframe, x: float) -> bool:
        J = v.body.J[0].copy()
        J[i, j] = J[j, i] = x
        if not inertia_ok(J):
            return False
        v.body.set_inertia(J)
        return True
    return setter


def _set_attr(obj: Callable[[Airframe], object], attr: str,
              conv: Callable[[float], object] = float) -> Callable[[Airframe, float], bool]:
    def setter(v: Airframe, x: float) -> bool:
        setattr(obj(v), attr, conv(x))
        return True
    return setter


def _set_item(arr: Callable[[Airframe], list], index: int) -> Callable[[Airframe, float], bool]:
    def setter(v: Airframe, x: float) -> bool:
        arr(v)[index] = x
        return True
    return setter


def _set_fmax(v: Airframe, x: float) -> bool:
    if x <= v.body.fmin:
        return False
    v.body.fmax = x
    return True


def _set_fmin(v: Airframe, x: float) -> bool:
    if x >= v.body.fmax:
        return False
    v.body.fmin = x
    return True


def _set_rate(name: str) -> Callable[[Airframe, float], bool]:
    def setter(v: Airframe, x: float) -> bool:
        if v.started:
            return False
        t = v.timing
        ctrl = x if name == "QS_CTRL_RATE" else t.control_rate_hz
        phys = x if name == "QS_PHYS_RATE" else t.physics_rate_hz
        if not motor_tau_ok(v.body.tau[0], phys):  # the motor lag must stay stable
            return False
        try:
            v.set_rates(ctrl, phys)
        except ValueError:
            return False
        return True
    return setter


def _set_motor_tau(v: Airframe, x: float) -> bool:
    if not motor_tau_ok(x, v.timing.physics_rate_hz):
        return False
    v.body.tau[0] = x
    return True


def _set_resend(v: Airframe, x: float) -> bool:
    v.resend_s = x / 1000.0
    return True


#: the effect of each writable parameter (called with a value inside the table's range;
#: False: a structural check refused it and nothing changed)
_SET: dict[str, Callable[[Airframe, float], bool]] = {
    "QS_MASS": _set_item(lambda v: v.body.mass, 0),
    **{name: _set_inertia(name) for name in _INERTIA},
    "QS_ARM_L": _set_item(lambda v: v.body.L, 0),
    "QS_YAW_E": _set_item(lambda v: v.body.E, 0),
    "QS_FMAX": _set_fmax,
    "QS_FMIN": _set_fmin,
    "QS_REVERSIBLE": _set_attr(lambda v: v.body, "reversible", lambda x: x == 1.0),
    "QS_MOTOR_TAU": _set_motor_tau,
    "QS_CTRL_RATE": _set_rate("QS_CTRL_RATE"),
    "QS_PHYS_RATE": _set_rate("QS_PHYS_RATE"),
    "QS_FS_TIMEOUT": _set_attr(lambda v: v.failsafe, "timeout_s"),
    "QS_FS_ACTION": _set_attr(lambda v: v.failsafe, "action", int),
    "QS_RESEND_MS": _set_resend,
    "QS_IMU_ACC_STD": _set_item(lambda v: v.streams.imu_std, 0),
    "QS_IMU_GYR_STD": _set_item(lambda v: v.streams.imu_std, 1),
    **{name: _set_commander(name) for name in COMMANDER_PARAMS if PARAM_BY_NAME[name].writable},
}
assert set(_GET) | set(COUNTER_NAMES) == {p.name for p in PARAMS}
assert set(_SET) == {p.name for p in PARAMS if p.writable}


class ParamServer:
    """The parameter protocol of one vehicle."""

    def __init__(self, vehicle: Airframe) -> None:
        self.v = vehicle

    def get(self, name: str) -> float:
        getter = _GET.get(name)
        return float(getter(self.v) if getter is not None else self.v.counters[name])

    def value_msg(self, i: int):
        """PARAM_VALUE of parameter ``i``."""
        p = PARAMS[i]
        return M.MAVLink_param_value_message(param_id_bytes(p.name), p.encode(self.get(p.name)),
                                             p.mav_type, len(PARAMS), i)

    def set(self, p: ParamDef, x: float) -> bool:
        """PARAM_SET: apply ``x`` or refuse it (module docstring)."""
        v = self.v
        ok = p.writable and p.in_range(x) and _SET[p.name](v, x)
        v.body.pack()
        if not ok:
            v.count("QS_RX_RANGE")
            why = "read-only" if not p.writable else "rejected"
            v.statustext(M.MAV_SEVERITY_WARNING, f"{p.name} {why}: {x:g}")
            log.warning("param %s %s: %r", p.name, why, x)
        else:
            log.info("param %s = %r", p.name, x)
        return ok


__all__ = ["ParamServer", "COMMANDER_PARAMS", "commander_values"]
