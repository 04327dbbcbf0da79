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

from ground.control.agent import _unit  # the per-agent normalisation, bit for bit
from ground.control.exact import (
    DIAG_SIZE,
    S1_F,
    S1_SIZE,
    allocate_rotors,
    stage1,
    stage2_exact,
    thrust_derivative,
)
from ground.control.flyable import allocate_thrust_priority, flyable_stage2

_JIT = {"cache": True}


@njit(**_JIT)
def _gather(table: np.ndarray, use_row: np.ndarray, c0: int) -> np.ndarray:
    m = 0
    for j in range(use_row.shape[0]):
        if use_row[j]:
            m += 1
    out = np.empty((m, 3))
    r = 0
    for j in range(use_row.shape[0]):
        if use_row[j]:
            out[r, 0] = table[j, c0]
            out[r, 1] = table[j, c0 + 1]
            out[r, 2] = table[j, c0 + 2]
            r += 1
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
               use: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, mass: np.ndarray,
               g: np.ndarray, f_cap: np.ndarray, chi_floor: np.ndarray, K: np.ndarray,
               C1: np.ndarray, d: float, a: float, b: float, out: np.ndarray,
               chi_out: np.ndarray, s1_out: np.ndarray) -> None:
    """Pass 1 (order 0: own acceleration into ``out``, chi_ij of every used neighbour into
    ``chi_out[i, j]``) or pass 2 (order 1: own jerk, from ``acc`` and the neighbours'
    accelerations) of every local agent; ``AircraftControl.pass_acceleration`` and
    ``pass_jerk`` of each, in one call.

    X: (n, 13) own states; table: (N, 19); use: (n, N) bool; eta_d: (n, 5, 3);
    mass, g, f_cap, chi_floor: (n,); s1_out: (n, S1_SIZE) work rows.
    """
    z3 = np.zeros(3)
    for i in range(X.shape[0]):
        nb_p = _gather(table, use[i], 0)
        nb_v = _gather(table, use[i], 3)
        zn = np.zeros_like(nb_p)
        q = _unit(X[i, 6:10])
        if order == 0:
            chi = np.empty(nb_p.shape[0])
            stage1(X[i, 0:3], X[i, 3:6], z3, z3, nb_p, nb_v, zn, zn, -1, eta_d[i], psi_d,
                   mass[i], g[i], K, C1, d, a, b, chi_floor[i], s1_out[i], chi)
            r = 0
            for j in range(use.shape[1]):
                if use[i, j]:
                    chi_out[i, j] = chi[r]
                    r += 1
                else:
                    chi_out[i, j] = math.inf
        else:
            nb_a = _gather(table, use[i], 6)
            stage1(X[i, 0:3], X[i, 3:6], acc[i], z3, nb_p, nb_v, nb_a, zn, -1, eta_d[i],
                   psi_d, mass[i], g[i], K, C1, d, a, b, chi_floor[i], s1_out[i],
                   np.empty(0))
        out[i] = thrust_derivative(order, q, X[i, 10:13], s1_out[i], mass[i], f_cap[i], g[i])


@njit(**_JIT)
def batch_command(flyable: bool, X: np.ndarray, acc: np.ndarray, jerk: np.ndarray,
                  table: np.ndarray, use: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray,
                  mass: np.ndarray, g: np.ndarray, J: np.ndarray, L: np.ndarray,
                  E: np.ndarray, f_min: np.ndarray, f_max: np.ndarray,
                  chi_floor: np.ndarray, K: np.ndarray, C1: np.ndarray, d: float, a: float,
                  b: float, c2: float, Gamma: np.ndarray, P: np.ndarray, yaw_weight: float,
                  rate_k: np.ndarray, rate_max: np.ndarray, accel_ff_max: float,
                  rotors: np.ndarray, sat: np.ndarray, s1_out: np.ndarray,
                  diag_out: np.ndarray) -> None:
    """Pass 3 of every local agent: the full stage-1 row, stage 2 and the rotor thrusts
    (``AircraftControl.command`` of each). J: (n, 3, 3); L, E, f_min, f_max: (n,);
    rotors: (n, 4); sat: (n,) int; s1_out: (n, S1_SIZE); diag_out: (n, DIAG_SIZE)."""
    for i in range(X.shape[0]):
        nb_p = _gather(table, use[i], 0)
        nb_v = _gather(table, use[i], 3)
        nb_a = _gather(table, use[i], 6)
        nb_j = _gather(table, use[i], 9)
        q = _unit(X[i, 6:10])
        w = X[i, 10:13]
        stage1(X[i, 0:3], X[i, 3:6], acc[i], jerk[i], nb_p, nb_v, nb_a, nb_j, -1, eta_d[i],
               psi_d, mass[i], g[i], K, C1, d, a, b, chi_floor[i], s1_out[i], np.empty(0))
        if flyable:
            tau = flyable_stage2(s1_out[i], q, w, J[i], P, yaw_weight, rate_k, rate_max,
                                 accel_ff_max, diag_out[i])
            r, flags = allocate_thrust_priority(s1_out[i, S1_F], tau, L[i], E[i], f_min[i],
                                                f_max[i])
            rotors[i] = r
            sat[i] = flags
        else:
            f, tau = stage2_exact(s1_out[i], q, w, mass[i], J[i], c2, Gamma, diag_out[i])
            rotors[i] = allocate_rotors(f, tau, L[i], E[i])
            sat[i] = 0


class BatchControl:
    """Parameters of every local agent (from their :class:`AircraftControl`, i.e. from the
    airframes' parameters) and the work arrays of the three passes."""

    def __init__(self, controls: list, n_swarm: int) -> None:
        c0 = controls[0]
        n = len(controls)
        self.n = n
        self.flyable = c0.fly is not None
        self.mass = np.array([c.mass_kg for c in controls], float)
        self.g = np.array([c.g for c in controls], float)
        self.f_cap = np.array([c.f_cap for c in controls], float)
        self.chi_floor = np.array([c.chi_floor for c in controls], float)
        self.J = np.ascontiguousarray([c.J for c in controls], dtype=float)
        self.L = np.array([c.arm_length_m for c in controls], float)
        self.E = np.array([c.yaw_coefficient_m for c in controls], float)
        self.f_min = np.array([c.rotor_min_n for c in controls], float)
        self.f_max = np.array([c.rotor_max_n for c in controls], float)
        self.K, self.C1, self.Gamma = c0.K, c0.C1, c0.Gamma
        self.d, self.a, self.b, self.c2 = c0.d, c0.a, c0.b, c0.c2
        if self.flyable:
            self.P, self.yaw_weight, self.rate_k, self.rate_max, self.accel_ff_max = c0.fly
        else:
            self.P, self.yaw_weight = np.zeros(3), 0.0
            self.rate_k, self.rate_max, self.accel_ff_max = np.zeros(3), np.zeros(3), 0.0
        self.acc = np.zeros((n, 3))
        self.jerk = np.zeros((n, 3))
        self.chi = np.full((n, n_swarm), math.inf)
        self.s1 = np.zeros((n, S1_SIZE))
        self.diag = np.zeros((n, DIAG_SIZE))
        self.rotors = np.zeros((n, 4))
        self.sat = np.zeros(n, dtype=np.int64)

    def pass_acceleration(self, X, table, use, eta_d, psi_d) -> np.ndarray:
        batch_pass(0, X, self.acc, table, use, eta_d, psi_d, self.mass, self.g, self.f_cap,
                   self.chi_floor, self.K, self.C1, self.d, self.a, self.b, self.acc,
                   self.chi, self.s1)
        return self.acc

    def pass_jerk(self, X, table, use, eta_d, psi_d) -> np.ndarray:
        batch_pass(1, X, self.acc, table, use, eta_d, psi_d, self.mass, self.g, self.f_cap,
                   self.chi_floor, self.K, self.C1, self.d, self.a, self.b, self.jerk,
                   self.chi, self.s1)
        return self.jerk

    def command(self, X, table, use, eta_d, psi_d) -> tuple[np.ndarray, np.ndarray]:
        batch_command(self.flyable, X, self.acc, self.jerk, table, use, eta_d, psi_d,
                      self.mass, self.g, self.J, self.L, self.E, self.f_min, self.f_max,
                      self.chi_floor, self.K, self.C1, self.d, self.a, self.b, self.c2,
                      self.Gamma, self.P, self.yaw_weight, self.rate_k, self.rate_max,
                      self.accel_ff_max, self.rotors, self.sat, self.s1, self.diag)
        return self.rotors, self.sat
