"""The controller of N aircraft evaluated centrally on the swarm state, and the per-aircraft
command every form of the controller shares.

:func:`swarm_stage1` runs stage 1 of every aircraft in three passes (order 0 gives every
f_j and so every acceleration, order 1 every fdot_j and so every jerk, order 2 everything;
:mod:`ground.control.exact`). :func:`aircraft_command` is stage 2 and the rotor
allocation of one aircraft, for the exact design ((58), (67)) or the flyable one (bounded
attitude stage and thrust-priority allocation, :mod:`ground.control.flyable`); the
centralised loop (:func:`swarm_control`), the per-agent passes (:mod:`ground.control.agent`)
and the batched passes (:mod:`ground.control.batch`) all call it, so the four forms compute
the same numbers from the same states. Which design runs is ``cp.flyable`` of the
:class:`ground.control.params.ControlParams`.

Pure math: no I/O.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ground.control.exact import (
    S1_F,
    allocate_rotors,
    stage1,
    stage2_exact,
    thrust_derivative,
)
from ground.control.flyable import allocate_thrust_priority, flyable_stage2
from ground.control.params import ControlParams
from sitl.model.quaternion import quat_normalize
from sitl.model.state import POS, QUAT, RATE, VEL

_JIT = {"cache": True}


@njit(**_JIT)
def aircraft_command(s1: np.ndarray, q: np.ndarray, w: np.ndarray, cp: ControlParams, i: int,
                     diag: np.ndarray) -> tuple[np.ndarray, int]:
    """Stage 2 and the rotor thrusts (4,) in N of aircraft row ``i`` from its stage-1 row;
    with the allocation's SAT_* flags (flyable; 0 for the exact design). ``diag`` receives
    the stage-2 diagnostics (``D_*`` layout)."""
    if cp.flyable:
        tau = flyable_stage2(s1, q, w, cp, i, diag)
        return allocate_thrust_priority(s1[S1_F], tau, cp.L[i], cp.E[i], cp.f_min[i],
                                        cp.f_max[i])
    f, tau = stage2_exact(s1, q, w, cp, i, diag)
    return allocate_rotors(f, tau, cp.L[i], cp.E[i]), 0


@njit(**_JIT)
def swarm_stage1(
    P: np.ndarray, V: np.ndarray, Q: np.ndarray, W: np.ndarray,
    eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
    S1: np.ndarray, ACC: np.ndarray, JERK: np.ndarray,
) -> None:
    """Stage 1 of every aircraft in three passes (module docstring), centralised.

    Aircraft i only sees row i of P, V, Q, W and of its reference plus neighbour positions,
    velocities, accelerations and jerks. The thrust that produces an aircraft's acceleration
    is its stage-1 f, limited to ``cp.f_cap[i]`` (inf for the exact design's ideal rotors; a
    capped thrust has zero rate).
    Fills S1 (N, S1_SIZE) and the accelerations/jerks ACC, JERK (N,3).
    """
    n = P.shape[0]
    ACC[:] = 0.0
    JERK[:] = 0.0
    no_chi = np.empty(0)
    for order in range(3):
        for i in range(n):
            stage1(P[i], V[i], ACC[i], JERK[i], P, V, ACC, JERK, i, eta_d[i], psi_d[i],
                   cp, i, S1[i], no_chi)
        if order == 2:
            break
        for i in range(n):
            if order == 0:
                ACC[i] = thrust_derivative(0, Q[i], W[i], S1[i], cp, i)
            else:
                JERK[i] = thrust_derivative(1, Q[i], W[i], S1[i], cp, i)


@njit(**_JIT)
def unpack_swarm(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities, unit quaternions and body rates of a swarm state (N,13)."""
    n = X.shape[0]
    Q = np.empty((n, 4))
    for i in range(n):
        Q[i] = quat_normalize(X[i, QUAT])
    return X[:, POS].copy(), X[:, VEL].copy(), Q, X[:, RATE].copy()


@njit(**_JIT)
def swarm_control(
    X: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
    S1: np.ndarray, ROTOR: np.ndarray, DIAG: np.ndarray, SAT: np.ndarray,
) -> None:
    """The controller of every aircraft on swarm state X (N,13): rotor thrusts ROTOR (N,4).

    Stage 1 as in the exact design (three passes for accelerations and jerks); with the
    flyable parameters each aircraft's applied thrust is capped at 4 f_max and beta has its
    finite guard at chi_floor. Writes S1 (stage-1 rows), ROTOR, DIAG (N, DIAG_SIZE) and the
    allocation's SAT_* flags SAT (N,).
    """
    n = X.shape[0]
    P, V, Q, W = unpack_swarm(X)
    ACC = np.empty((n, 3))
    JERK = np.empty((n, 3))
    swarm_stage1(P, V, Q, W, eta_d, psi_d, cp, S1, ACC, JERK)
    for i in range(n):
        rot, flags = aircraft_command(S1[i], Q[i], W[i], cp, i, DIAG[i])
        ROTOR[i] = rot
        SAT[i] = flags
