"""The three stage-1 passes of :mod:`ground.control.agent` for every agent of one process
at once: one compiled call per pass instead of one Python call per agent.

Each agent still computes from its own state (its airframe's ODOMETRY), its own reference
and the neighbour samples of the step that arrived over Zenoh: ``table`` holds those
samples, one row per aircraft (id - 1), and ``use[i, j]`` says whether aircraft ``j`` is
a neighbour of local agent ``i`` (not itself, not dropped). Agent ``i``'s neighbours are
gathered from the table in ascending id order and handed to the same kernels the
per-agent passes call, so the numbers are the per-agent (and centralised) ones bit for bit.

Rows of neighbours whose samples of an order did not come (inactive pairs, chi_ij >= b:
their derivatives are never read, Remark 4.2) hold zeros in those columns.

Table columns are the state payload's floats (protocol.zenoh_schema): position 0:3,
velocity 3:6, acceleration 6:9, jerk 9:12, quaternion 12:16, rates 16:19.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.control.exact import DIAG_SIZE, S1_SIZE, stage1, thrust_derivative_t
from ground.control.params import ControlParams, stack_params
from ground.control.swarm import (
    AT_SIZE,
    aircraft_command,
    attitude_diagnostics,
    attitude_setpoint,
)
from sitl.model.quaternion import quat_normalize_t
from sitl.model.state import POS, QUAT, RATE, VEL

_JIT = {"cache": True}


@njit(**_JIT)
def _gather(table: np.ndarray, use_row: np.ndarray, orders: int, nb: np.ndarray) -> int:
    """The neighbours' rows of ``table`` (``use_row``, ascending id) into ``nb[o, :m]``
    (o = 0: positions, 1: velocities, 2: accelerations, 3: jerks; the first ``orders``);
    ``m``. ``nb`` (4, N, 3) is the pass's work space: no allocation per agent."""
    r = 0
    for j in range(use_row.shape[0]):
        if use_row[j]:
            for o in range(orders):
                c0 = 3 * o
                nb[o, r, 0] = table[j, c0]
                nb[o, r, 1] = table[j, c0 + 1]
                nb[o, r, 2] = table[j, c0 + 2]
            r += 1
    return r


@njit(**_JIT)
def pair_chi_active(table: np.ndarray, p0: int, v0: int, lo: np.ndarray, hi: np.ndarray,
                    use: np.ndarray, K: np.ndarray, vd: np.ndarray, thr: float) -> np.ndarray:
    """(n, N) bool: ``use[i, j]`` and chi (26) of the pair's order-1 rows ``lo[i, j]``,
    ``hi[i, j]`` of ``table`` (positions from column ``p0``, velocities from ``v0``) below
    ``thr``; elementwise the same operations in the same order as the array expression
    ``t = e (K e + (vi + vi^3 / 2) - (vj + vj^3 / 2))``, ``chi = t_x + t_y + t_z``. Pairs
    outside ``use`` are not evaluated."""
    n, m = use.shape
    out = np.zeros((n, m), dtype=np.bool_)
    for i in range(n):
        for j in range(m):
            if not use[i, j]:
                continue
            a, c = lo[i, j], hi[i, j]
            chi = 0.0
            for k in range(3):
                e = table[a, p0 + k] - table[c, p0 + k]
                vi = table[a, v0 + k] - vd[k]
                vj = table[c, v0 + k] - vd[k]
                t = e * (K[k] * e + (vi + 0.5 * vi ** 3) - (vj + 0.5 * vj ** 3))
                chi = t if k == 0 else chi + t
            out[i, j] = chi < thr
    return out


@njit(**_JIT)
def round_masks(use: np.ndarray, chi: np.ndarray, b: float) -> tuple[np.ndarray, np.ndarray]:
    """After pass 1: which aircraft's derivative samples some local agent reads (a column
    of ``use & (chi < b)`` with any pair active), and which local agents publish theirs
    (a row with any pair near activity: chi is symmetric, but its two evaluations can
    differ in the last bits). ``(need (N,) bool, publish (n,) bool)``."""
    n, m = use.shape
    need = np.zeros(m, dtype=np.bool_)
    publish = np.zeros(n, dtype=np.bool_)
    tol = b + 1e-9 * (abs(b) + 1.0)
    for i in range(n):
        for j in range(m):
            if use[i, j]:
                c = chi[i, j]
                if c < b:
                    need[j] = True
                if c < tol:
                    publish[i] = True
    return need, publish


@njit(**_JIT)
def normalised_controls(rotors: np.ndarray, f_max: np.ndarray,
                        reversible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotor thrusts (m, 4) in N as HIL_ACTUATOR_CONTROLS values, f / f_max clipped to
    [-1, 1] (reversible rotors) or [0, 1]. A row with a non-finite thrust becomes zero
    thrust (never command NaN; the airframe would drop it anyway).
    ``(controls (m, 4), the thrusts commanded (m, 4))``, both new arrays."""
    out = np.empty_like(rotors)
    sent = rotors.copy()
    for i in range(rotors.shape[0]):
        finite = True
        for k in range(rotors.shape[1]):
            if not math.isfinite(rotors[i, k]):
                finite = False
        lo = -1.0 if reversible[i] else 0.0
        for k in range(rotors.shape[1]):
            if not finite:
                sent[i, k] = 0.0
            out[i, k] = min(1.0, max(lo, sent[i, k] / f_max[i]))
    return out, sent


@njit(**_JIT)
def batch_pass(order: int, X: np.ndarray, acc: np.ndarray, table: np.ndarray,
               use: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
               out: np.ndarray, chi_out: np.ndarray, s1_out: np.ndarray) -> None:
    """Pass 1 (order 0: own acceleration into ``out``, chi_ij of every used neighbour into
    ``chi_out[i, j]``) or pass 2 (order 1: own jerk, from ``acc`` and the neighbours'
    accelerations) of every local agent; ``AircraftControl.pass_acceleration`` and
    ``pass_jerk`` of each, in one call.

    X: (n, 13) own states; table: (N, 19); use: (n, N) bool; eta_d: (n, 5, 3);
    cp: the local agents' parameters (row i: agent i); s1_out: (n, S1_SIZE) work rows.
    """
    z3 = np.zeros(3)
    nb = np.empty((4, table.shape[0], 3))
    zn = np.zeros((table.shape[0], 3))
    chi = np.empty(table.shape[0])
    no_chi = np.empty(0)
    for i in range(X.shape[0]):
        m = _gather(table, use[i], 2 + order, nb)
        nb_p, nb_v = nb[0, :m], nb[1, :m]
        q = quat_normalize_t(X[i, QUAT])
        if order == 0:
            stage1(X[i, POS], X[i, VEL], z3, z3, nb_p, nb_v, zn[:m], zn[:m], -1, eta_d[i],
                   psi_d, cp, i, s1_out[i], chi[:m])
            r = 0
            for j in range(use.shape[1]):
                if use[i, j]:
                    chi_out[i, j] = chi[r]
                    r += 1
                else:
                    chi_out[i, j] = math.inf
        else:
            stage1(X[i, POS], X[i, VEL], acc[i], z3, nb_p, nb_v, nb[2, :m], zn[:m], -1,
                   eta_d[i], psi_d, cp, i, s1_out[i], no_chi)
        d = thrust_derivative_t(order, q, X[i, RATE], s1_out[i], cp, i)
        out[i, 0], out[i, 1], out[i, 2] = d[0], d[1], d[2]


@njit(**_JIT)
def batch_command(X: np.ndarray, acc: np.ndarray, jerk: np.ndarray, table: np.ndarray,
                  use: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
                  rotors: np.ndarray, sat: np.ndarray, s1_out: np.ndarray,
                  diag_out: np.ndarray) -> None:
    """Pass 3 of every local agent: the full stage-1 row, stage 2 and the rotor thrusts
    (``AircraftControl.command`` of each). rotors: (n, 4); sat: (n,) int;
    s1_out: (n, S1_SIZE); diag_out: (n, DIAG_SIZE)."""
    nb = np.empty((4, table.shape[0], 3))
    no_chi = np.empty(0)
    for i in range(X.shape[0]):
        m = _gather(table, use[i], 4, nb)
        q = quat_normalize_t(X[i, QUAT])
        stage1(X[i, POS], X[i, VEL], acc[i], jerk[i], nb[0, :m], nb[1, :m], nb[2, :m],
               nb[3, :m], -1, eta_d[i], psi_d, cp, i, s1_out[i], no_chi)
        r, flags = aircraft_command(s1_out[i], q, X[i, RATE], cp, i, diag_out[i])
        rotors[i] = r
        sat[i] = flags


@njit(**_JIT)
def batch_attitude(X: np.ndarray, acc: np.ndarray, jerk: np.ndarray, table: np.ndarray,
                   use: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
                   lead: np.ndarray, at_out: np.ndarray, s1_out: np.ndarray,
                   diag_out: np.ndarray) -> None:
    """Pass 3 of the attitude link for every local agent: the full stage-1 row and the
    attitude setpoint (``ground.control.swarm.attitude_setpoint``, rows ``at_out`` (n,
    AT_SIZE), attitude lead rows ``lead`` (n, 3)) with the diagnostics; the onboard
    autopilot does the rest."""
    nb = np.empty((4, table.shape[0], 3))
    no_chi = np.empty(0)
    for i in range(X.shape[0]):
        m = _gather(table, use[i], 4, nb)
        q = quat_normalize_t(X[i, QUAT])
        stage1(X[i, POS], X[i, VEL], acc[i], jerk[i], nb[0, :m], nb[1, :m], nb[2, :m],
               nb[3, :m], -1, eta_d[i], psi_d, cp, i, s1_out[i], no_chi)
        attitude_setpoint(s1_out[i], cp, i, lead[i], at_out[i])
        attitude_diagnostics(s1_out[i], q, X[i, RATE], diag_out[i])


class BatchControl:
    """Parameters of every local agent (their :class:`AircraftControl` ``params`` stacked,
    i.e. from the airframes' parameters) and the work arrays of the three passes."""

    def __init__(self, controls: list, n_swarm: int) -> None:
        n = len(controls)
        self.n = n
        self.params = stack_params([c.params for c in controls])
        self.flyable = self.params.flyable
        self.b = self.params.b
        self.acc = np.zeros((n, 3))
        self.jerk = np.zeros((n, 3))
        self.chi = np.full((n, n_swarm), math.inf)
        self.s1 = np.zeros((n, S1_SIZE))
        self.diag = np.zeros((n, DIAG_SIZE))
        self.rotors = np.zeros((n, 4))
        self.sat = np.zeros(n, dtype=np.int64)
        self.at = np.zeros((n, AT_SIZE))

    def pass_acceleration(self, X, table, use, eta_d, psi_d) -> np.ndarray:
        batch_pass(0, X, self.acc, table, use, eta_d, psi_d, self.params, self.acc,
                   self.chi, self.s1)
        return self.acc

    def pass_jerk(self, X, table, use, eta_d, psi_d) -> np.ndarray:
        batch_pass(1, X, self.acc, table, use, eta_d, psi_d, self.params, self.jerk,
                   self.chi, self.s1)
        return self.jerk

    def command(self, X, table, use, eta_d, psi_d) -> tuple[np.ndarray, np.ndarray]:
        batch_command(X, self.acc, self.jerk, table, use, eta_d, psi_d, self.params,
                      self.rotors, self.sat, self.s1, self.diag)
        return self.rotors, self.sat

    def attitude(self, X, table, use, eta_d, psi_d, lead) -> np.ndarray:
        """The attitude link's pass 3: the setpoint rows (n, AT_SIZE) (:func:`batch_attitude`;
        ``lead`` (n, 3): each agent's attitude lead)."""
        batch_attitude(X, self.acc, self.jerk, table, use, eta_d, psi_d, self.params,
                       np.ascontiguousarray(lead, dtype=float), self.at, self.s1, self.diag)
        return self.at
