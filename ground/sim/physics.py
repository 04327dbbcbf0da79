"""RK4 sub-steps of the fixed-step run without temporaries.

:func:`rk4_steps` advances the swarm by ``count`` classical RK4 steps of (1)-(3) with the
rotor commands held, exactly as that many calls of :func:`sitl.model.dynamics.rk4_step`
(the vehicle's integrator) would, bit for bit: the same right-hand side
(:func:`sitl.model.dynamics.rigid_body_rhs_into`), the same motor lag, the same sums in the
same order and the same quaternion renormalisation. It works one aircraft at a time in
fixed 13-float buffers instead of allocating about twenty (N, 13) arrays per step, which
made the four sub-steps of a control step cost about as much as the controller.
tests/test_sim_compiled.py checks it against ``rk4_step``.

Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.model.dynamics import rigid_body_rhs_into
from sitl.model.state import QUAT0, STATE_SIZE

_JIT = {"cache": True}


class RK4Work:
    """Buffers of :func:`rk4_steps` (allocated once per run)."""

    def __init__(self) -> None:
        self.buf = np.empty((9, STATE_SIZE))
        self.mbuf = np.empty((9, 4))


@njit(**_JIT)
def _motor_rhs(m: np.ndarray, cmd: np.ndarray, tau: float, lag: bool, out: np.ndarray) -> None:
    for c in range(4):
        out[c] = (cmd[c] - m[c]) / tau if lag else 0.0


@njit(**_JIT)
def rk4_steps(X: np.ndarray, motor: np.ndarray, cmd: np.ndarray, dt: float, count: int,
              mass: np.ndarray, J: np.ndarray, Jinv: np.ndarray, L: np.ndarray,
              E: np.ndarray, tau_m: np.ndarray, g: float, frozen: np.ndarray,
              buf: np.ndarray, mbuf: np.ndarray) -> None:
    """``count`` RK4 steps of length dt of swarm state X (N, 13) and produced rotor thrusts
    ``motor`` (N, 4), in place, under held commands ``cmd`` (N, 4): ``rk4_step`` repeated
    (module docstring). ``buf`` (9, 13) and ``mbuf`` (9, 4) are work space."""
    k1, k2, k3, k4, xs = buf[0], buf[1], buf[2], buf[3], buf[4]
    l1, l2, l3, l4, ms, me = mbuf[0], mbuf[1], mbuf[2], mbuf[3], mbuf[4], mbuf[5]
    h = 0.5 * dt
    w = dt / 6.0
    for i in range(X.shape[0]):
        if frozen[i]:  # rk4_step keeps the state and zeroes the motors
            if count > 0:
                for c in range(4):
                    motor[i, c] = 0.0
            continue
        x = X[i]
        lag = tau_m[i] > 0.0
        for _ in range(count):
            for c in range(4):
                me[c] = motor[i, c] if lag else cmd[i, c]
            rigid_body_rhs_into(x, me, mass[i], J[i], Jinv[i], L[i], E[i], g, k1)
            _motor_rhs(me, cmd[i], tau_m[i], lag, l1)
            for c in range(STATE_SIZE):
                xs[c] = x[c] + h * k1[c]
            for c in range(4):
                ms[c] = me[c] + h * l1[c]
            rigid_body_rhs_into(xs, ms, mass[i], J[i], Jinv[i], L[i], E[i], g, k2)
            _motor_rhs(ms, cmd[i], tau_m[i], lag, l2)
            for c in range(STATE_SIZE):
                xs[c] = x[c] + h * k2[c]
            for c in range(4):
                ms[c] = me[c] + h * l2[c]
            rigid_body_rhs_into(xs, ms, mass[i], J[i], Jinv[i], L[i], E[i], g, k3)
            _motor_rhs(ms, cmd[i], tau_m[i], lag, l3)
            for c in range(STATE_SIZE):
                xs[c] = x[c] + dt * k3[c]
            for c in range(4):
                ms[c] = me[c] + dt * l3[c]
            rigid_body_rhs_into(xs, ms, mass[i], J[i], Jinv[i], L[i], E[i], g, k4)
            _motor_rhs(ms, cmd[i], tau_m[i], lag, l4)
            for c in range(STATE_SIZE):
                x[c] = x[c] + w * (k1[c] + 2.0 * k2[c] + 2.0 * k3[c] + k4[c])
            for c in range(4):
                motor[i, c] = me[c] + w * (l1[c] + 2.0 * l2[c] + 2.0 * l3[c] + l4[c])
            q0, q1, q2, q3 = x[QUAT0], x[QUAT0 + 1], x[QUAT0 + 2], x[QUAT0 + 3]
            nq = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
            for c in range(4):
                x[QUAT0 + c] = x[QUAT0 + c] / nq
