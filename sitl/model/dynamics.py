"""Rigid-body quadrotor dynamics, equations (1)-(3), and the fixed-step RK4 integrator.

State of one aircraft, 13 floats, paper earth frame (z up), SI:
``[x, y, z, vx, vy, vz, q0, q1, q2, q3, p, q, r]`` — position, earth-frame velocity,
unit quaternion (Hamilton, scalar first, body -> earth) and body rates. A swarm is an
``(N, 13)`` array. Airframe parameters are per aircraft (heterogeneous swarms) and packed
into flat arrays by :class:`AirframeArrays` so the numba kernels take them directly.

Pure math: no I/O. Both the SITL (fixed-step RK4, rotor thrusts held between control
updates) and the exact continuous-time closed loop use :func:`rigid_body_rhs`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from sitl.model.quaternion import quat_normalize
from sitl.model.state import POS, QUAT, RATE, STATE_SIZE, VEL

_JIT = {"cache": True}


@dataclass(frozen=True)
class AirframeArrays:
    """Per-aircraft physical parameters as arrays (the numba kernels' view of the swarm).

    mass_kg (N,), inertia_kg_m2 (N,3,3), inertia_inv (N,3,3), arm_length_m (N,),
    yaw_coefficient_m (N,), rotor_min_n / rotor_max_n (N,) (-inf/inf for ideal rotors),
    motor_time_constant_s (N,) (0: no lag).
    """

    mass_kg: np.ndarray
    inertia_kg_m2: np.ndarray
    inertia_inv: np.ndarray
    arm_length_m: np.ndarray
    yaw_coefficient_m: np.ndarray
    rotor_min_n: np.ndarray
    rotor_max_n: np.ndarray
    motor_time_constant_s: np.ndarray

    @property
    def n(self) -> int:
        return len(self.mass_kg)

    @classmethod
    def from_airframes(cls, airframes: Sequence, *, ideal: bool | None = None) -> AirframeArrays:
        """Pack scenario airframes. ``ideal=True`` forces signed unbounded rotors, no lag."""
        J = np.array([np.asarray(a.inertia_kg_m2, dtype=float) for a in airframes])
        is_ideal = [
            (a.model == "ideal") if ideal is None else ideal for a in airframes
        ]
        return cls(
            mass_kg=np.array([a.mass_kg for a in airframes], dtype=float),
            inertia_kg_m2=J,
            inertia_inv=np.linalg.inv(J),
            arm_length_m=np.array([a.arm_length_m for a in airframes], dtype=float),
            yaw_coefficient_m=np.array([a.yaw_coefficient_m for a in airframes], dtype=float),
            rotor_min_n=np.array(
                [-np.inf if ideal_i else a.rotor_thrust_min_n
                 for a, ideal_i in zip(airframes, is_ideal, strict=True)], dtype=float),
            rotor_max_n=np.array(
                [np.inf if ideal_i else a.rotor_thrust_max_n
                 for a, ideal_i in zip(airframes, is_ideal, strict=True)], dtype=float),
            motor_time_constant_s=np.array(
                [0.0 if ideal_i else a.motor_time_constant_s
                 for a, ideal_i in zip(airframes, is_ideal, strict=True)], dtype=float),
        )


@njit(**_JIT)
def thrust_and_torque(rotor_n: np.ndarray, L: float, E: float) -> tuple[float, np.ndarray]:
    """Total thrust and body torque of four rotor thrusts, (3)."""
    f1, f2, f3, f4 = rotor_n[0], rotor_n[1], rotor_n[2], rotor_n[3]
    tau = np.array([(f4 - f2) * L, (f3 - f1) * L, (f2 - f1 + f4 - f3) * E])
    return f1 + f2 + f3 + f4, tau


@njit(**_JIT)
def rigid_body_rhs_into(
    x: np.ndarray, rotor_n: np.ndarray, m: float, J: np.ndarray, Jinv: np.ndarray,
    L: float, E: float, g: float, out: np.ndarray,
) -> None:
    """Write the time derivative of one aircraft's 13-state under rotor thrusts, (1)-(3).

    Scalar code without temporaries: this is the innermost loop of every simulation. The
    quaternion is normalised before use so integrator drift of |q| never changes the
    physics.
    """
    f1, f2, f3, f4 = rotor_n[0], rotor_n[1], rotor_n[2], rotor_n[3]
    f = f1 + f2 + f3 + f4
    tx, ty, tz = (f4 - f2) * L, (f3 - f1) * L, (f2 - f1 + f4 - f3) * E  # (3)
    nq = 1.0 / math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    q0, q1, q2, q3 = x[6] * nq, x[7] * nq, x[8] * nq, x[9] * nq
    p, q, r = x[10], x[11], x[12]
    out[0] = x[3]
    out[1] = x[4]
    out[2] = x[5]
    a = f / m  # thrust along the body z axis, R1(q) e3 = third column of (2)
    out[3] = a * 2.0 * (q1 * q3 + q0 * q2)
    out[4] = a * 2.0 * (q2 * q3 - q0 * q1)
    out[5] = a * (q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3) - g
    out[6] = 0.5 * (-q1 * p - q2 * q - q3 * r)  # R2(q) omega
    out[7] = 0.5 * (q0 * p - q3 * q + q2 * r)
    out[8] = 0.5 * (q3 * p + q0 * q - q1 * r)
    out[9] = 0.5 * (-q2 * p + q1 * q + q0 * r)
    jx = J[0, 0] * p + J[0, 1] * q + J[0, 2] * r
    jy = J[1, 0] * p + J[1, 1] * q + J[1, 2] * r
    jz = J[2, 0] * p + J[2, 1] * q + J[2, 2] * r
    mx = tx - (q * jz - r * jy)  # tau - omega x J omega
    my = ty - (r * jx - p * jz)
    mz = tz - (p * jy - q * jx)
    out[10] = Jinv[0, 0] * mx + Jinv[0, 1] * my + Jinv[0, 2] * mz
    out[11] = Jinv[1, 0] * mx + Jinv[1, 1] * my + Jinv[1, 2] * mz
    out[12] = Jinv[2, 0] * mx + Jinv[2, 1] * my + Jinv[2, 2] * mz


@njit(**_JIT)
def rigid_body_rhs(
    x: np.ndarray, rotor_n: np.ndarray, m: float, J: np.ndarray, Jinv: np.ndarray,
    L: float, E: float, g: float,
) -> np.ndarray:
    """Time derivative of one aircraft's 13-state under rotor thrusts, (1)-(3)."""
    out = np.empty(STATE_SIZE)
    rigid_body_rhs_into(x, rotor_n, m, J, Jinv, L, E, g, out)
    return out


@njit(**_JIT)
def swarm_rhs(
    X: np.ndarray, rotor_n: np.ndarray, mass: np.ndarray, J: np.ndarray, Jinv: np.ndarray,
    L: np.ndarray, E: np.ndarray, g: float,
) -> np.ndarray:
    """(N,13) derivative of the swarm under held rotor thrusts (N,4)."""
    out = np.empty_like(X)
    for i in range(X.shape[0]):
        rigid_body_rhs_into(X[i], rotor_n[i], mass[i], J[i], Jinv[i], L[i], E[i], g, out[i])
    return out


@njit(**_JIT)
def _motor_rhs(motor: np.ndarray, cmd: np.ndarray, tau_m: np.ndarray) -> np.ndarray:
    out = np.zeros_like(motor)
    for i in range(motor.shape[0]):
        if tau_m[i] > 0.0:
            for k in range(4):
                out[i, k] = (cmd[i, k] - motor[i, k]) / tau_m[i]
    return out


@njit(**_JIT)
def rk4_step(
    X: np.ndarray, motor: np.ndarray, cmd: np.ndarray, dt: float, mass: np.ndarray,
    J: np.ndarray, Jinv: np.ndarray, L: np.ndarray, E: np.ndarray, tau_m: np.ndarray,
    g: float, frozen: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One classical RK4 step of the swarm with rotor commands ``cmd`` held over ``dt``.

    ``motor`` holds the rotor thrusts actually produced: with a motor time constant > 0 they
    follow ``cmd`` by a first-order lag integrated with the body; otherwise they equal
    ``cmd``. Crashed aircraft (``frozen``) do not move. Quaternions are renormalised.
    """
    n = X.shape[0]
    lag = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        lag[i] = tau_m[i] > 0.0
    m_eff = motor.copy()
    for i in range(n):
        if not lag[i]:
            m_eff[i] = cmd[i]
    k1 = swarm_rhs(X, m_eff, mass, J, Jinv, L, E, g)
    l1 = _motor_rhs(m_eff, cmd, tau_m)
    k2 = swarm_rhs(X + 0.5 * dt * k1, m_eff + 0.5 * dt * l1, mass, J, Jinv, L, E, g)
    l2 = _motor_rhs(m_eff + 0.5 * dt * l1, cmd, tau_m)
    k3 = swarm_rhs(X + 0.5 * dt * k2, m_eff + 0.5 * dt * l2, mass, J, Jinv, L, E, g)
    l3 = _motor_rhs(m_eff + 0.5 * dt * l2, cmd, tau_m)
    k4 = swarm_rhs(X + dt * k3, m_eff + dt * l3, mass, J, Jinv, L, E, g)
    l4 = _motor_rhs(m_eff + dt * l3, cmd, tau_m)
    Xn = X + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    Mn = m_eff + dt / 6.0 * (l1 + 2.0 * l2 + 2.0 * l3 + l4)
    for i in range(n):
        if frozen[i]:
            Xn[i] = X[i]
            Mn[i] = 0.0
            continue
        Xn[i, QUAT] = quat_normalize(Xn[i, QUAT])
    return Xn, Mn


def clamp_rotors(cmd: np.ndarray, arrays: AirframeArrays) -> np.ndarray:
    """Rotor commands limited to each airframe's [min, max] (identity for ideal rotors)."""
    return np.clip(cmd, arrays.rotor_min_n[:, None], arrays.rotor_max_n[:, None])


def hover_thrust_n(mass_kg: float, g: float) -> float:
    """Per-rotor thrust that holds a level aircraft still."""
    return 0.25 * mass_kg * g


def initial_state(position_m, velocity_m_s, quaternion, body_rate_rad_s) -> np.ndarray:
    """Pack one aircraft's 13-state."""
    x = np.empty(STATE_SIZE)
    x[POS] = position_m
    x[VEL] = velocity_m_s
    q = np.asarray(quaternion, dtype=float)
    x[QUAT] = q / np.linalg.norm(q)
    x[RATE] = body_rate_rad_s
    return x
