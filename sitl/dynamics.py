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

from sitl.quaternion import R1, R2, matvec

_JIT = {"cache": True}

STATE_SIZE = 13
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
RATE = slice(10, 13)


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
def rigid_body_rhs(
    x: np.ndarray, rotor_n: np.ndarray, m: float, J: np.ndarray, Jinv: np.ndarray,
    L: float, E: float, g: float,
) -> np.ndarray:
    """Time derivative of one aircraft's 13-state under rotor thrusts, (1)-(3).

    The quaternion is normalised before use so that integrator drift of |q| never
    changes the physics.
    """
    out = np.empty(STATE_SIZE)
    q = x[6:10]
    q = q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w = x[10:13]
    f, tau = thrust_and_torque(rotor_n, L, E)
    R = R1(q)
    out[0:3] = x[3:6]
    out[3] = f / m * R[0, 2]
    out[4] = f / m * R[1, 2]
    out[5] = f / m * R[2, 2] - g
    out[6:10] = matvec(R2(q), w)
    Jw = matvec(J, w)
    gyro = np.array(
        [w[1] * Jw[2] - w[2] * Jw[1], w[2] * Jw[0] - w[0] * Jw[2], w[0] * Jw[1] - w[1] * Jw[0]]
    )
    out[10:13] = matvec(Jinv, tau - gyro)
    return out


@njit(**_JIT)
def swarm_rhs(
    X: np.ndarray, rotor_n: np.ndarray, mass: np.ndarray, J: np.ndarray, Jinv: np.ndarray,
    L: np.ndarray, E: np.ndarray, g: float,
) -> np.ndarray:
    """(N,13) derivative of the swarm under held rotor thrusts (N,4)."""
    n = X.shape[0]
    out = np.empty_like(X)
    for i in range(n):
        out[i] = rigid_body_rhs(X[i], rotor_n[i], mass[i], J[i], Jinv[i], L[i], E[i], g)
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
        q = Xn[i, 6:10]
        Xn[i, 6:10] = q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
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
