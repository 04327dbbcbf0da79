"""The configuration of one vehicle process: :class:`AirframeConfig` and its checks.

Physical values and their ranges come from the parameter table (``protocol.params``): a
value the vehicle would refuse as a PARAM_SET is refused at start-up as well, so a vehicle
never runs with parameters it could not have been given. ``sitl.vehicle.cli`` builds a
configuration from explicit options; the ground's composition root
(``ground.ops.vehicle``) builds one from a scenario.

Pure data and checks: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from protocol import mavlink as pm
from protocol import ports
from protocol.params import PARAM_BY_NAME, motor_lag_stable
from sitl.model.state import STATE_SIZE

STATUS_REPORT_S = 5.0
PERSONALITIES = ("px4", "generic")


def default(name: str) -> float:
    """The stand-alone vehicle's default of a parameter (the table's)."""
    return PARAM_BY_NAME[name].default


def _initial_state() -> np.ndarray:
    return np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=float)  # landed at the origin


def _inertia() -> np.ndarray:
    return np.diag([default("QS_IXX"), default("QS_IYY"), default("QS_IZZ")])


@dataclass
class AirframeConfig:
    """Everything one vehicle process needs (ports and ids: ``protocol.ports``)."""

    instance: int = 0
    sysid: int = 1
    compid: int = ports.AUTOPILOT_COMPONENT_ID
    bind_host: str = ports.DEFAULT_BIND_HOST
    local_port: int = ports.PX4_OFFBOARD_LOCAL_BASE
    remote_host: str = ports.DEFAULT_GROUND_HOST
    remote_port: int | None = ports.PX4_OFFBOARD_REMOTE_BASE  # None / 0: no default peer
    gcs: bool = False
    gcs_local_port: int = ports.GCS_LOCAL_BASE
    gcs_remote_host: str = ports.DEFAULT_GROUND_HOST
    gcs_remote_port: int = ports.GCS_REMOTE_PORT
    lockstep: bool = True
    mass_kg: float = default("QS_MASS")
    inertia_kg_m2: np.ndarray = field(default_factory=_inertia)  # (3, 3), body FLU
    arm_length_m: float = default("QS_ARM_L")
    yaw_coefficient_m: float = default("QS_YAW_E")
    rotor_thrust_max_n: float = default("QS_FMAX")
    rotor_thrust_min_n: float = default("QS_FMIN")
    reversible: bool = bool(default("QS_REVERSIBLE"))
    motor_time_constant_s: float = default("QS_MOTOR_TAU")
    g_m_s2: float = default("QS_GRAVITY")
    physics_rate_hz: float = default("QS_PHYS_RATE")
    control_rate_hz: float = default("QS_CTRL_RATE")
    initial_state: np.ndarray = field(default_factory=_initial_state)  # sitl.model.state
    home: tuple[float, float, float] = pm.DEFAULT_HOME  # latitude deg, longitude deg, m AMSL
    fs_timeout_s: float = default("QS_FS_TIMEOUT")
    fs_action: int = int(default("QS_FS_ACTION"))  # 0 cut motors, 1 hover thrust
    resend_ms: float = default("QS_RESEND_MS")
    imu_acc_std: float = default("QS_IMU_ACC_STD")  # m/s^2
    imu_gyro_std: float = default("QS_IMU_GYR_STD")  # rad/s
    seed: int = 0
    motor_map: tuple[int, int, int, int] = pm.DEFAULT_MOTOR_MAP
    signing_key: bytes | None = None
    signing_state_path: str | None = None  # signing replay state file (None: not kept)
    report_s: float = STATUS_REPORT_S
    spin_us: float = 0.0
    sched: str = "auto"
    label: str = ""
    personality: str = "px4"  # HEARTBEAT identity: "px4" or "generic" (sitl.vehicle.streams)


class Timing(NamedTuple):
    """The vehicle's clock: ``nsub`` physics steps of ``dt_s`` per control period."""

    control_rate_hz: float
    physics_rate_hz: float
    nsub: int
    period_us: int
    dt_s: float


def control_timing(control_rate_hz: float, physics_rate_hz: float) -> Timing:
    """The timing of a pair of rates; ValueError unless ``0 < control <= physics``, the
    physics rate is a multiple of the control rate and the control period a whole number
    of microseconds."""
    ctrl, phys = float(control_rate_hz), float(physics_rate_hz)
    if not (math.isfinite(ctrl) and math.isfinite(phys) and 0 < ctrl <= phys):
        raise ValueError(f"need 0 < control rate <= physics rate, got {ctrl}, {phys}")
    ratio = phys / ctrl
    period = 1e6 / ctrl
    if abs(ratio - round(ratio)) > 1e-9 or abs(period - round(period)) > 1e-6:
        raise ValueError("physics rate must be a multiple of the control rate and the "
                         f"control period a whole number of microseconds ({ctrl}, {phys})")
    return Timing(ctrl, phys, int(round(ratio)), int(round(period)), 1.0 / phys)


def inertia_ok(J: np.ndarray) -> bool:
    """The structural check of an inertia matrix: finite, positive definite."""
    return bool(np.all(np.isfinite(J)) and np.min(np.linalg.eigvalsh(J)) > 0)


def motor_tau_ok(tau_s: float, physics_rate_hz: float) -> bool:
    """The stability limit of the motor lag at the physics rate
    (``protocol.params.motor_lag_stable``: 0 or at least one physics step)."""
    return motor_lag_stable(float(tau_s), float(physics_rate_hz))


#: configuration fields checked against the parameter table's range (one table for the
#: command line, the scenario and PARAM_SET)
_RANGED = (("mass_kg", "QS_MASS"), ("arm_length_m", "QS_ARM_L"),
           ("yaw_coefficient_m", "QS_YAW_E"), ("rotor_thrust_max_n", "QS_FMAX"),
           ("rotor_thrust_min_n", "QS_FMIN"), ("motor_time_constant_s", "QS_MOTOR_TAU"),
           ("g_m_s2", "QS_GRAVITY"), ("control_rate_hz", "QS_CTRL_RATE"),
           ("physics_rate_hz", "QS_PHYS_RATE"),
           ("fs_timeout_s", "QS_FS_TIMEOUT"), ("fs_action", "QS_FS_ACTION"),
           ("resend_ms", "QS_RESEND_MS"), ("imu_acc_std", "QS_IMU_ACC_STD"),
           ("imu_gyro_std", "QS_IMU_GYR_STD"))
#: inertia matrix elements -> their table rows
INERTIA_PARAMS = {"QS_IXX": (0, 0), "QS_IYY": (1, 1), "QS_IZZ": (2, 2), "QS_IXY": (0, 1),
                  "QS_IXZ": (0, 2), "QS_IYZ": (1, 2)}


def _check_range(what: str, v: float, param: str) -> None:
    p = PARAM_BY_NAME[param]
    if not p.in_range(v):
        raise ValueError(f"{what} {v:g}: {param} must be in {p.range_text()}")


def check_config(cfg: AirframeConfig) -> None:
    """ValueError naming the first value of ``cfg`` the vehicle would refuse (the same
    table and structural checks as a PARAM_SET)."""
    for name, param in _RANGED:
        _check_range(name, float(getattr(cfg, name)), param)
    if not cfg.rotor_thrust_min_n < cfg.rotor_thrust_max_n:
        raise ValueError(f"rotor thrust range [{cfg.rotor_thrust_min_n:g}, "
                         f"{cfg.rotor_thrust_max_n:g}] N: need min < max")
    J = np.asarray(cfg.inertia_kg_m2, dtype=float)
    if (J.shape != (3, 3) or not np.all(np.isfinite(J))
            or not np.allclose(J, J.T, rtol=1e-12, atol=1e-15) or not inertia_ok(J)):
        raise ValueError(f"inertia {J.tolist()}: need a symmetric positive definite 3x3")
    for param, (i, j) in INERTIA_PARAMS.items():
        _check_range(f"inertia[{i}][{j}]", float(J[i, j]), param)
    control_timing(cfg.control_rate_hz, cfg.physics_rate_hz)
    if not motor_tau_ok(cfg.motor_time_constant_s, cfg.physics_rate_hz):
        raise ValueError(f"motor_time_constant_s {cfg.motor_time_constant_s:g}: QS_MOTOR_TAU "
                         f"must be 0 or >= one physics step ({1 / cfg.physics_rate_hz:g} s) "
                         "for a stable RK4 motor lag")
    x0 = np.asarray(cfg.initial_state, dtype=float)
    if x0.shape != (STATE_SIZE,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"initial state: need {STATE_SIZE} finite numbers, got {x0.tolist()}")
    if x0[2] < 0.0:
        raise ValueError(f"initial altitude {x0[2]:g} m: below the ground (z = 0)")
    if cfg.personality not in PERSONALITIES:
        raise ValueError(f"personality {cfg.personality!r}: need one of {', '.join(PERSONALITIES)}")
    if not (math.isfinite(cfg.spin_us) and cfg.spin_us >= 0.0):
        raise ValueError(f"--spin-us {cfg.spin_us}: need a finite number >= 0")


__all__ = ["AirframeConfig", "Timing", "STATUS_REPORT_S", "check_config", "control_timing",
           "default", "inertia_ok", "motor_tau_ok", "INERTIA_PARAMS", "PERSONALITIES"]
