"""A compiled adaptive explicit Runge-Kutta integrator for the exact closed loop: scipy's
``RK23``, ``RK45`` and ``DOP853`` step for step, without Python per stage.

What scipy's solvers do (``scipy/integrate/_ivp/rk.py``, ``common.py``, ``base.py``) is done
here in the same order and with the same arithmetic: their own Butcher tableaux (read from
the scipy classes, :func:`tableau`), the initial step of ``select_initial_step`` (Hairer,
Norsett, Wanner, Sec. II.4), the RMS error norm (DOP853: its combined 5th/3rd order
estimate), the step-size controller (safety 0.9, factors 0.2..10, no growth right after a
rejection, the minimum step of ten float spacings), and the dense output (RK23/RK45: the
interpolating polynomial ``K^T P``; DOP853: three extra stages and its 7th-degree
interpolant), built only for steps that contain an output time. The linear combinations of
stages are ``np.dot`` calls on the same memory layout as scipy's, which numba hands to the
same BLAS routines numpy calls, and powers go through ``math.pow`` with exponents read from
data, as numpy's ``**`` calls the C library's ``pow``. The result is scipy's trajectory bit
for bit on this machine (tests/test_sim_compiled.py compares them).

The right-hand side is the exact closed loop of (1)-(3) under the exact design, stage 1
(19)-(45) and stage 2 (51)-(67) with the corrections of docs/errata.md, on ideal rotors
(:func:`ground.sim.model.exact_rhs`, evaluated here on the compiled references of
:mod:`ground.sim.reference_kernel`). Every accepted step is recorded (statistics, V2 (60))
from the controller evaluation at its end, which is the step's last stage (first same as
last); output rows are made at the output times from the dense output.

Pure math: no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.integrate
from numba import njit
from scipy.integrate._ivp import dop853_coefficients

from ground.control.exact import (
    D_ATT_ERR,
    DIAG_SIZE,
    S1_ACTIVE,
    S1_CHI_MIN,
    S1_GUARD,
    S1_SIZE,
    lyapunov_V2,
)
from ground.control.params import ControlParams
from ground.control.swarm import swarm_control
from ground.sim.log_kernel import log_row_into
from ground.sim.metrics import body_rate_norms, fold_step
from ground.sim.model import Physics, swarm_references
from ground.sim.reference_kernel import CompiledReference, centre_at, yaw_at
from sitl.model.dynamics import swarm_rhs
from sitl.model.state import STATE_SIZE, Z

_JIT = {"cache": True}
# helpers inlined into the one entry point: each compiled function that reaches the
# controller optimises all of it again, which made the first compile four times longer
_INLINE = {"cache": True, "inline": "always"}

# scipy's rk.py constants
SAFETY = 0.9
MIN_FACTOR = 0.2
MAX_FACTOR = 10.0

# what exact_advance returns
RUNNING, FINISHED, FAILED, CRASHED, NONFINITE, ROWS_FULL = range(6)
# the float state fs of an interval's integration
FS_T, FS_H_ABS, FS_NEXT_OUT, FS_MIN_STEP, FS_T_FAIL, FS_SIZE = range(6)
# the integer counters ic
IC_STEPS, IC_ROWS, IC_REC, IC_SIZE = range(4)


class Tableau(NamedTuple):
    """One of scipy's explicit Runge-Kutta methods as arrays (one numba argument)."""

    dop853: bool
    n_stages: int  # S: stages of a step (K has S + 1 rows: the last is f at the new point)
    A: np.ndarray  # (S_ext, S_ext), S_ext = S + 1 (RK23, RK45) or 16 (DOP853's extra stages)
    B: np.ndarray  # (S,)
    C: np.ndarray  # (S_ext,)
    E: np.ndarray  # (S + 1,) error weights (RK23, RK45)
    E3: np.ndarray  # (S + 1,) DOP853's 3rd and 5th order error weights
    E5: np.ndarray
    P: np.ndarray  # (S + 1, m) dense output (RK23, RK45)
    D: np.ndarray  # (4, 16) DOP853's dense output
    error_exponent: float  # -1 / (q + 1), q the error estimator's order
    initial_exponent: float  # 1 / (q + 1), select_initial_step
    two: float  # 2.0 as data: numpy's x ** 2 is pow(x, 2), not x * x


def tableau(method: str) -> Tableau:
    """scipy's ``method`` ("RK23" | "RK45" | "DOP853") as a :class:`Tableau`."""
    cls = getattr(scipy.integrate, method)
    q = cls.error_estimator_order
    S = cls.n_stages
    none1, none2 = np.zeros(1), np.zeros((1, 1))
    f = np.ascontiguousarray
    if method == "DOP853":
        dc = dop853_coefficients
        return Tableau(True, S, f(dc.A, dtype=float), f(cls.B, dtype=float),
                       f(dc.C, dtype=float), none1, f(cls.E3, dtype=float),
                       f(cls.E5, dtype=float), none2, f(cls.D, dtype=float),
                       -1 / (q + 1), 1 / (q + 1), 2.0)
    A = np.zeros((S + 1, S + 1))
    A[:S, :cls.A.shape[1]] = cls.A
    C = np.zeros(S + 1)
    C[:S] = cls.C
    return Tableau(False, S, A, f(cls.B, dtype=float), C, f(cls.E, dtype=float), none1, none1,
                   f(cls.P, dtype=float), none2, -1 / (q + 1), 1 / (q + 1), 2.0)


class Work(NamedTuple):
    """Work space of one run (:func:`new_work`)."""

    K: np.ndarray  # (S_ext, ny) stages
    y_old: np.ndarray  # (ny,)
    y_new: np.ndarray
    f_new: np.ndarray
    y_tmp: np.ndarray
    y_out: np.ndarray
    F: np.ndarray  # (7, ny) DOP853 interpolant
    S1: np.ndarray  # controller outputs of the last evaluation
    ROT: np.ndarray
    DIAG: np.ndarray
    SAT: np.ndarray
    no_sat: np.ndarray  # zeros: the exact design has no saturation
    centre: np.ndarray  # (5, 3) reference jets of the last evaluation
    yaw: np.ndarray  # (3,)
    p: np.ndarray  # (m,) powers of the dense output


def new_work(tab: Tableau, n: int) -> Work:
    """Work space for n aircraft."""
    ny = n * STATE_SIZE
    return Work(np.zeros((tab.A.shape[0], ny)), np.empty(ny), np.empty(ny), np.empty(ny),
                np.empty(ny), np.empty(ny), np.empty((7, ny)), np.empty((n, S1_SIZE)),
                np.empty((n, 4)), np.empty((n, DIAG_SIZE)), np.zeros(n, dtype=np.int64),
                np.zeros(n, dtype=np.int64), np.empty((5, 3)), np.empty(3),
                np.empty(tab.P.shape[1]))


@njit(**_INLINE)
def _rhs(cr: CompiledReference, piece: int, cp: ControlParams, ph: Physics, t: float,
         y: np.ndarray, w: Work, out: np.ndarray) -> None:
    """f(t, y) of the exact closed loop (ground.sim.model.exact_rhs on reference piece
    ``piece``) into ``out``; the controller's S1, ROT, DIAG stay in ``w``."""
    n = w.S1.shape[0]
    centre_at(cr, t, piece, w.centre)
    yaw_at(cr, t, w.yaw)
    X = y.reshape((n, STATE_SIZE))
    eta_d, psi_d = swarm_references(w.centre, cr.offsets, w.yaw)
    swarm_control(X, eta_d, psi_d, cp, w.S1, w.ROT, w.DIAG, w.SAT)
    d = swarm_rhs(X, w.ROT, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, ph.g)
    out[:] = d.ravel()


@njit(**_INLINE)
def _rms(x: np.ndarray, sqrt_ny: float) -> float:
    """scipy's norm: numpy's vector norm sqrt(x . x) over sqrt(size)."""
    return math.sqrt(np.dot(x, x)) / sqrt_ny


@njit(**_INLINE)
def _record(t: float, y: np.ndarray, w: Work, stats: np.ndarray, rec_t: np.ndarray,
            rec_V2: np.ndarray, ic: np.ndarray) -> None:
    """Fold one accepted step (the controller evaluation in ``w`` at (t, y)) into the
    statistics and record its time and V2 (60)."""
    n = w.S1.shape[0]
    X = y.reshape((n, STATE_SIZE))
    fold_step(stats, np.arange(n), t, body_rate_norms(X), w.ROT, w.no_sat, w.S1[:, S1_GUARD],
              w.S1[:, S1_ACTIVE], w.S1[:, S1_CHI_MIN], w.DIAG[:, D_ATT_ERR])
    k = ic[IC_REC]
    rec_t[k] = t
    rec_V2[k] = lyapunov_V2(w.S1, w.DIAG)
    ic[IC_REC] = k + 1


@njit(**_INLINE)
def _emit(cr: CompiledReference, piece: int, cp: ControlParams, ph: Physics, t: float,
          y: np.ndarray, w: Work, rows: np.ndarray, ic: np.ndarray) -> bool:
    """The log row at (t, y): the controller on reference piece ``piece``, the errors against
    the reference valid at t (SwarmModel.log_row). False when ``rows`` is full."""
    r = ic[IC_ROWS]
    if r >= rows.shape[0]:
        return False
    _rhs(cr, piece, cp, ph, t, y, w, w.y_tmp)  # the derivative itself is not needed
    n = w.S1.shape[0]
    centre_at(cr, t, -1, w.centre)
    yaw_at(cr, t, w.yaw)
    log_row_into(t, y.reshape((n, STATE_SIZE)), w.S1, w.ROT, w.DIAG, w.centre[0], cr.offsets,
                 w.yaw[0], w.SAT, False, rows[r])
    ic[IC_ROWS] = r + 1
    return True


@njit(**_INLINE)
def _start(tab: Tableau, cr: CompiledReference, piece: int, cp: ControlParams, ph: Physics,
           t0: float, t_bound: float, rtol: float, atol: float, sqrt_ny: float, dt_out: float,
           y: np.ndarray, f: np.ndarray, fs: np.ndarray, ic: np.ndarray, w: Work,
           stats: np.ndarray, rec_t: np.ndarray, rec_V2: np.ndarray, rows: np.ndarray) -> bool:
    """Start an interval [t0, t_bound] from state y: record t0, emit its row if an output is
    due, f = f(t0, y) and the initial step of scipy's select_initial_step. False when
    ``rows`` is full."""
    _rhs(cr, piece, cp, ph, t0, y, w, f)
    _record(t0, y, w, stats, rec_t, rec_V2, ic)
    if fs[FS_NEXT_OUT] <= t0 + 1e-12:
        if not _emit(cr, piece, cp, ph, t0, y, w, rows, ic):
            return False
        fs[FS_NEXT_OUT] = t0 + dt_out
    fs[FS_T] = t0
    # select_initial_step (direction +1)
    interval = abs(t_bound - t0)
    ny = y.shape[0]
    scale = np.empty(ny)
    for c in range(ny):
        scale[c] = atol + abs(y[c]) * rtol
    d0 = _rms(y / scale, sqrt_ny)
    d1 = _rms(f / scale, sqrt_ny)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    if interval < h0:
        h0 = interval
    y1 = y + h0 * f
    f1 = np.empty(ny)
    _rhs(cr, piece, cp, ph, t0 + h0, y1, w, f1)
    d2 = _rms((f1 - f) / scale, sqrt_ny) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = 1e-6 if not (h0 * 1e-3 > 1e-6) else h0 * 1e-3
    else:
        dm = d2 if d2 > d1 else d1
        h1 = math.pow(0.01 / dm, tab.initial_exponent)
    h = 100 * h0
    if h1 < h:
        h = h1
    if interval < h:
        h = interval
    fs[FS_H_ABS] = h
    return True


@njit(**_INLINE)
def _error_norm(tab: Tableau, K: np.ndarray, h: float, scale: np.ndarray,
                sqrt_ny: float) -> float:
    """RungeKutta._estimate_error_norm (DOP853's own for DOP853)."""
    S = tab.n_stages
    Ks = K[:S + 1]
    if not tab.dop853:
        return _rms(np.dot(Ks.T, tab.E) * h / scale, sqrt_ny)
    err5 = np.dot(Ks.T, tab.E5) / scale
    err3 = np.dot(Ks.T, tab.E3) / scale
    e5 = math.pow(math.sqrt(np.dot(err5, err5)), tab.two)
    e3 = math.pow(math.sqrt(np.dot(err3, err3)), tab.two)
    if e5 == 0 and e3 == 0:
        return 0.0
    denom = e5 + 0.01 * e3
    return abs(h) * e5 / math.sqrt(denom * scale.shape[0])


@njit(**_JIT)
def exact_advance(tab: Tableau, cr: CompiledReference, piece: int, cp: ControlParams,
                  ph: Physics, t0: float, t_bound: float, rtol: float, atol: float,
                  sqrt_ny: float, dt_out: float, max_steps: int, y: np.ndarray, f: np.ndarray,
                  fs: np.ndarray, ic: np.ndarray, w: Work, stats: np.ndarray,
                  rec_t: np.ndarray, rec_V2: np.ndarray, rows: np.ndarray) -> int:
    """Integrate the interval [t0, t_bound] of reference piece ``piece``.

    ``max_steps`` = 0 starts it from state y (:func:`_start`: the record at t0, its row if
    an output is due, f(t0, y) and scipy's initial step). Otherwise take up to ``max_steps``
    accepted steps (scipy's RungeKutta._step_impl and OdeSolver.step), recording each and
    emitting the rows due in it. y, f, fs, ic carry the integration between calls (one
    compiled entry point: see _INLINE). Returns RUNNING (started, or budget spent), FINISHED
    (t_bound reached), FAILED (step below the minimum; fs[FS_T_FAIL] the time), CRASHED (an
    aircraft at z <= 0), NONFINITE or ROWS_FULL."""
    if max_steps == 0:
        if not _start(tab, cr, piece, cp, ph, t0, t_bound, rtol, atol, sqrt_ny, dt_out, y, f,
                      fs, ic, w, stats, rec_t, rec_V2, rows):
            return ROWS_FULL
        return RUNNING
    K = w.K
    S = tab.n_stages
    ny = y.shape[0]
    n = w.S1.shape[0]
    y_old, y_new, f_new = w.y_old, w.y_new, w.f_new
    scale = np.empty(ny)
    taken = 0
    while True:
        t = fs[FS_T]
        if t == t_bound:
            return FINISHED
        min_step = 10 * abs(np.nextafter(t, np.inf) - t)
        h_abs = fs[FS_H_ABS]
        if h_abs < min_step:
            h_abs = min_step
        accepted = False
        rejected = False
        h = 0.0
        t_new = t
        while not accepted:
            if h_abs < min_step:
                fs[FS_T_FAIL] = t
                return FAILED
            h = h_abs
            t_new = t + h
            if t_new - t_bound > 0:
                t_new = t_bound
            h = t_new - t
            h_abs = abs(h)
            # rk_step
            K[0] = f
            for s in range(1, S):
                dy = np.dot(K[:s].T, tab.A[s][:s]) * h
                _rhs(cr, piece, cp, ph, t + tab.C[s] * h, y + dy, w, K[s])
            y_new[:] = y + h * np.dot(K[:S].T, tab.B)
            _rhs(cr, piece, cp, ph, t + h, y_new, w, f_new)
            K[S] = f_new
            for c in range(ny):  # atol + np.maximum(|y|, |y_new|) rtol
                a, b = abs(y[c]), abs(y_new[c])
                m = a if a >= b else b
                if a != a or b != b:
                    m = np.nan
                scale[c] = atol + m * rtol
            error_norm = _error_norm(tab, K, h, scale, sqrt_ny)
            if error_norm < 1:
                if error_norm == 0:
                    factor = MAX_FACTOR
                else:
                    factor = SAFETY * math.pow(error_norm, tab.error_exponent)
                    if not (factor < MAX_FACTOR):
                        factor = MAX_FACTOR
                if rejected and not (factor < 1.0):
                    factor = 1.0
                h_abs *= factor
                accepted = True
            else:
                factor = SAFETY * math.pow(error_norm, tab.error_exponent)
                h_abs *= factor if factor > MIN_FACTOR else MIN_FACTOR
                rejected = True
        t_fsal = t + h  # where the last stage evaluated the controller
        y_old[:] = y
        y[:] = y_new
        f[:] = f_new
        fs[FS_T] = t_new
        fs[FS_H_ABS] = h_abs
        ic[IC_STEPS] += 1
        taken += 1
        if t_new - t < fs[FS_MIN_STEP]:
            fs[FS_MIN_STEP] = t_new - t
        for c in range(ny):
            if not math.isfinite(y[c]):
                return NONFINITE
        if t_fsal != t_new:  # the controller at the recorded time itself
            _rhs(cr, piece, cp, ph, t_new, y, w, w.y_tmp)
        _record(t_new, y, w, stats, rec_t, rec_V2, ic)
        if fs[FS_NEXT_OUT] <= t_new + 1e-12:
            if not _dense_rows(tab, cr, piece, cp, ph, t, t_new, h, y_old, y, f, w, fs,
                               dt_out, rows, ic):
                return ROWS_FULL
        X = y.reshape((n, STATE_SIZE))
        for i in range(n):
            if X[i, Z] <= 0.0:
                return CRASHED
        if t_new - t_bound >= 0:
            return FINISHED
        if taken >= max_steps:
            return RUNNING


@njit(**_INLINE)
def _dense_rows(tab: Tableau, cr: CompiledReference, piece: int, cp: ControlParams,
                ph: Physics, t_old: float, t: float, h: float, y_old: np.ndarray,
                y: np.ndarray, f: np.ndarray, w: Work, fs: np.ndarray, dt_out: float,
                rows: np.ndarray, ic: np.ndarray) -> bool:
    """The rows of the output times in the step [t_old, t] from its dense output
    (RkDenseOutput; DOP853's _dense_output_impl and Dop853DenseOutput)."""
    K = w.K
    S = tab.n_stages
    hd = t - t_old
    if tab.dop853:
        for s in range(S + 1, K.shape[0]):
            dy = np.dot(K[:s].T, tab.A[s][:s]) * h
            _rhs(cr, piece, cp, ph, t_old + tab.C[s] * h, y_old + dy, w, K[s])
        F = w.F
        f_old = K[0]
        delta_y = y - y_old
        F[0] = delta_y
        F[1] = h * f_old - delta_y
        F[2] = 2 * delta_y - h * (f + f_old)
        F[3:] = h * np.dot(tab.D, K)
        Q = F  # unused for DOP853
    else:
        Q = np.dot(K[:S + 1].T, tab.P)
    yo = w.y_out
    while fs[FS_NEXT_OUT] <= t + 1e-12:
        tq = fs[FS_NEXT_OUT]
        x = (tq - t_old) / hd
        if tab.dop853:
            yo[:] = 0.0
            for i in range(7):
                yo += w.F[6 - i]
                if i % 2 == 0:
                    yo *= x
                else:
                    yo *= 1 - x
            yo += y_old
        else:
            p = w.p
            p[0] = x
            for j in range(1, p.shape[0]):
                p[j] = p[j - 1] * x
            yo[:] = hd * np.dot(Q, p)
            yo += y_old
        if not _emit(cr, piece, cp, ph, tq, yo, w, rows, ic):
            return False
        fs[FS_NEXT_OUT] = tq + dt_out
    return True


__all__ = ["Tableau", "Work", "exact_advance", "new_work", "tableau"]
