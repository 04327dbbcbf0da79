"""The log row of :meth:`ground.sim.model.SwarmModel.log_row` in machine code.

:func:`log_row_into` writes the same numbers, bit for bit, as the Python method (which
stays the plain reference path and the distributed run's): the quaternion normalised by
numpy's norm (``sqrt(q . q)``, the same BLAS dot product numpy calls), the principal Euler
angles, the position and yaw errors against the reference, V1 (33), V2 (60) and the
smallest pairwise distance summed as numpy's ``norm(axis=-1)`` sums three squares.
tests/test_sim_compiled.py checks rows of both paths for equality.

Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.control.exact import D_ATT_ERR, S1_GUARD, S1_REP, lyapunov_V1, lyapunov_V2
from sitl.model.quaternion import euler_from_quat
from sitl.model.state import POS0, QUAT0, RATE0, VEL0

_JIT = {"cache": True}

#: log columns per aircraft (ground.output.log.AIRCRAFT_FIELDS) and swarm columns after them
AIRCRAFT_COLS = 28
SWARM_COLS = 3


@njit(**_JIT)
def min_pair_distance(X: np.ndarray) -> float:
    """Smallest distance between two aircraft of swarm state X (N, 13), as
    :func:`ground.sim.metrics.pairwise_min_distance` computes it (inf for N < 2)."""
    n = X.shape[0]
    best = math.inf
    for i in range(n):
        for j in range(i + 1, n):
            a = X[i, POS0] - X[j, POS0]
            b = X[i, POS0 + 1] - X[j, POS0 + 1]
            c = X[i, POS0 + 2] - X[j, POS0 + 2]
            d = math.sqrt(a * a + b * b + c * c)
            if d < best:
                best = d
    return best


@njit(**_JIT)
def log_row_into(t: float, X: np.ndarray, S1: np.ndarray, rotor: np.ndarray,
                 DIAG: np.ndarray, centre0: np.ndarray, offsets: np.ndarray, psi0: float,
                 sat: np.ndarray, extra: bool, out: np.ndarray) -> None:
    """One log row (ground.output.log.log_columns order) at time t into ``out``: swarm
    state X (N, 13), stage-1 rows S1, rotor thrusts (N, 4), DIAG; the reference centre's
    position ``centre0`` (3,) (the aircraft's is centre0 + offsets[i], Remark 2.1.2) and
    yaw psi0; with ``extra`` the columns a{k}_sat (from ``sat``) and a{k}_guard last."""
    n = X.shape[0]
    q = np.empty(4)
    out[0] = t
    col = 1
    for i in range(n):
        for c in range(4):
            q[c] = X[i, QUAT0 + c]
        nrm = math.sqrt(np.dot(q, q))  # numpy's norm of a vector: the log's bits
        for c in range(4):
            q[c] = q[c] / nrm
        eul = euler_from_quat(q)
        for c in range(3):
            out[col + c] = X[i, POS0 + c]
            out[col + 3 + c] = X[i, VEL0 + c]
        for c in range(4):
            out[col + 6 + c] = q[c]
        for c in range(3):
            out[col + 10 + c] = eul[c]
            out[col + 13 + c] = X[i, RATE0 + c]
        for c in range(4):
            out[col + 16 + c] = rotor[i, c]
        for c in range(3):
            out[col + 20 + c] = X[i, POS0 + c] - (centre0[c] + offsets[i, c])
        out[col + 23] = (eul[2] - psi0 + np.pi) % (2.0 * np.pi) - np.pi
        out[col + 24] = DIAG[i, D_ATT_ERR]
        for c in range(3):
            out[col + 25 + c] = S1[i, S1_REP + c]
        col += AIRCRAFT_COLS
    out[col] = lyapunov_V1(S1)
    out[col + 1] = lyapunov_V2(S1, DIAG)
    out[col + 2] = min_pair_distance(X)
    if extra:
        col += SWARM_COLS
        for i in range(n):
            out[col + 2 * i] = sat[i]
            out[col + 2 * i + 1] = S1[i, S1_GUARD]


def row_size(n: int, extra: bool) -> int:
    """Columns of a log row of n aircraft (with or without the sat/guard columns)."""
    return 1 + AIRCRAFT_COLS * n + SWARM_COLS + (2 * n if extra else 0)

