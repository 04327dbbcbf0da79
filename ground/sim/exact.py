"""The exact continuous-time closed loop of the whole swarm (reference quality, Section V).

The controller is evaluated at every stage of an adaptive explicit Runge-Kutta integrator
(scipy's RK45 = Dormand-Prince by default; RK23 and DOP853 too), ideal signed rotors, exact
derivatives. The integrator runs compiled (:mod:`ground.sim.ode`: scipy's methods step for
step, with the right-hand side, the records and the rows in machine code); ``engine="scipy"``
runs scipy's own solver classes with a Python right-hand side, as the run always did, and
is what a reference of a trajectory class :mod:`ground.sim.reference_kernel` does not know
gets. The integration is split at every reference breakpoint so no step straddles a
switch (t = 40 s in (69)); each interval uses the reference piece valid on it (right-hand
derivatives from the switch on). Statistics (V2, rotor thrust extremes, repulsion
activity, body rates, attitude errors) are taken at every accepted integrator step; the
log is sampled at the scenario's output rate from the integrator's dense output.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import scipy.integrate

from ground.control.exact import D_ATT_ERR, S1_ACTIVE, S1_CHI_MIN, S1_GUARD, lyapunov_V2
from ground.output.log import log_columns
from ground.scenario.checks import run_duration_s
from ground.scenario.model import EXACT_METHODS
from ground.sim.log_kernel import row_size
from ground.sim.metrics import body_rate_norms, fold_step, new_stats, run_summary
from ground.sim.model import Diagnostics, SimResult, SwarmModel
from ground.sim.ode import (
    CRASHED,
    FAILED,
    FINISHED,
    FS_MIN_STEP,
    FS_SIZE,
    FS_T,
    FS_T_FAIL,
    IC_REC,
    IC_ROWS,
    IC_SIZE,
    IC_STEPS,
    NONFINITE,
    ROWS_FULL,
    exact_advance,
    new_work,
    tableau,
)
from ground.sim.progress import Progress
from ground.sim.reference_kernel import compile_reference, piece_index
from sitl.model.state import STATE_SIZE, Z

ENGINES = ("compiled", "scipy")
#: accepted steps per compiled call (the progress bar's grain)
STEPS_PER_CALL = 2000


def run_exact(
    scenario, *, duration_s: float | None = None, method: str | None = None,
    rtol: float | None = None, atol: float | None = None, progress: bool | None = None,
    on_row: Callable[[np.ndarray], None] | None = None, engine: str = "compiled",
) -> SimResult:
    """Exact continuous-time closed loop of the whole swarm (module docstring).

    ``method``: one of :data:`ground.scenario.model.EXACT_METHODS` (default: the
    scenario's ``exact_method``). ``engine``: "compiled" (:mod:`ground.sim.ode`) or "scipy"
    (scipy's solvers); both give the same trajectory, the compiled one several times faster.
    """
    T = run_duration_s(scenario, duration_s)  # refused before any work
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    model = SwarmModel(scenario, ideal=True)
    method = method or scenario.exact_method
    if method not in EXACT_METHODS:
        raise ValueError(f"exact method must be one of {EXACT_METHODS}, got {method!r}")
    rtol = scenario.exact_rtol if rtol is None else rtol
    atol = scenario.exact_atol if atol is None else atol
    cr = compile_reference(model.reference) if engine == "compiled" else None
    if cr is not None:
        return _run_compiled(model, cr, T, method, float(rtol), float(atol), progress, on_row)
    return _run_scipy(model, T, method, rtol, atol, progress, on_row)


def _run_scipy(model: SwarmModel, T: float, method: str, rtol: float, atol: float,
               progress: bool | None, on_row) -> SimResult:
    """The exact run on scipy's solver classes (``engine="scipy"``)."""
    scenario = model.scenario
    solver_cls = getattr(scipy.integrate, method)
    dt_out = 1.0 / scenario.output_rate_hz
    n = model.n
    cols = log_columns(n)
    rows: list[np.ndarray] = []
    step_t: list[float] = []
    step_V2: list[float] = []
    step_jump: list[bool] = []  # step_jump[k]: sample k follows a reference switch
    stats = new_stats(n)
    every = np.arange(n, dtype=np.int64)
    no_sat = np.zeros(n, dtype=np.int64)
    n_steps = 0
    min_step = math.inf
    crash = None
    bar = Progress(T, f"exact {scenario.name}", progress)
    wall0 = time.perf_counter()

    def record(t: float, Xs: np.ndarray, piece, jump: bool = False) -> None:
        dg = model.exact_diagnostics(t, Xs, piece)
        S1 = dg.S1
        fold_step(stats, every, t, body_rate_norms(Xs), dg.rotor_n, no_sat,
                  np.ascontiguousarray(S1[:, S1_GUARD]), np.ascontiguousarray(S1[:, S1_ACTIVE]),
                  np.ascontiguousarray(S1[:, S1_CHI_MIN]),
                  np.ascontiguousarray(dg.DIAG[:, D_ATT_ERR]))
        step_t.append(t)
        step_V2.append(_V2(dg))
        step_jump.append(jump)

    def emit(t: float, Xs: np.ndarray, piece) -> None:
        dg = model.exact_diagnostics(t, Xs, piece)
        row = model.log_row(t, Xs, dg)
        rows.append(row)
        if on_row is not None:
            on_row(row)

    intervals = model.reference.centre.intervals(0.0, T)
    next_out = 0.0
    y = model.initial_states().ravel().copy()
    for (ta, tb, piece) in intervals:
        if tb <= ta:
            continue
        fun = model.exact_rhs(piece)
        record(ta, y.reshape(n, STATE_SIZE), piece, jump=bool(step_t))
        if next_out <= ta + 1e-12:
            emit(ta, y.reshape(n, STATE_SIZE), piece)
            next_out = ta + dt_out
        solver = solver_cls(fun, ta, y, tb, rtol=rtol, atol=atol)
        while solver.status == "running":
            t_old = solver.t
            msg = solver.step()
            if solver.status == "failed":
                raise RuntimeError(f"exact integration failed at t={t_old:.6g} s: {msg}")
            n_steps += 1
            min_step = min(min_step, solver.t - t_old)
            Xs = solver.y.reshape(n, STATE_SIZE)
            if not np.all(np.isfinite(solver.y)):
                raise RuntimeError(f"exact integration produced non-finite state at t={solver.t}")
            if next_out <= solver.t + 1e-12:
                dense = solver.dense_output()
                while next_out <= solver.t + 1e-12:
                    emit(next_out, dense(next_out).reshape(n, STATE_SIZE), piece)
                    next_out += dt_out
            record(solver.t, Xs, piece)
            if np.any(Xs[:, Z] <= 0.0):
                crash = {"time_s": float(solver.t),
                         "aircraft": [int(i) + 1 for i in np.nonzero(Xs[:, Z] <= 0.0)[0]]}
                break
            bar.update(solver.t)
        y = solver.y.copy()
        if crash:
            break
    bar.close()
    wall = time.perf_counter() - wall0
    R = np.array(rows)
    st = np.array(step_t)
    sv = np.array(step_V2)
    summary = run_summary(
        model, "exact", R, cols, wall, T, stats, step_t=st, step_V2=sv,
        jumps=np.array(step_jump[1:] + [False]), controller="exact", crash=crash,
        physics_rate_hz=None, control_rate_hz=None,
        integrator={"method": method, "rtol": rtol, "atol": atol, "steps": n_steps,
                    "min_step_s": min_step})
    return SimResult(scenario.name, "exact", cols, R, summary, st, sv)


def _run_compiled(model: SwarmModel, cr, T: float, method: str, rtol: float, atol: float,
                  progress: bool | None, on_row) -> SimResult:
    """The exact run on :mod:`ground.sim.ode`: what :func:`_run_scipy` does, compiled."""
    scenario = model.scenario
    n = model.n
    tab = tableau(method)
    rtol_used = max(rtol, 100 * float(np.finfo(float).eps))  # scipy's validate_tol
    dt_out = 1.0 / scenario.output_rate_hz
    cols = log_columns(n)
    intervals = model.reference.centre.intervals(0.0, T)
    rows = np.zeros((int(T / dt_out * (1.0 + 1e-9)) + 3 + len(intervals), row_size(n, False)))
    stats = new_stats(n)
    w = new_work(tab, n)
    y = model.initial_states().ravel().copy()
    f = np.empty_like(y)
    fs = np.zeros(FS_SIZE)
    fs[FS_MIN_STEP] = math.inf
    ic = np.zeros(IC_SIZE, dtype=np.int64)
    sqrt_ny = float(y.size) ** 0.5  # scipy's norm: / x.size ** 0.5
    rec_t = np.empty(STEPS_PER_CALL + 1)
    rec_V2 = np.empty(STEPS_PER_CALL + 1)
    step_t: list[np.ndarray] = []
    step_V2: list[np.ndarray] = []
    step_jump: list[np.ndarray] = []  # step_jump[k]: sample k follows a reference switch
    crash = None
    sent = 0
    bar = Progress(T, f"exact {scenario.name}", progress)
    wall0 = time.perf_counter()

    def collect(first_jump: bool) -> None:
        nonlocal sent
        k = int(ic[IC_REC])
        step_t.append(rec_t[:k].copy())
        step_V2.append(rec_V2[:k].copy())
        jump = np.zeros(k, dtype=bool)
        jump[:1] = first_jump
        step_jump.append(jump)
        ic[IC_REC] = 0
        if on_row is not None:
            for r in range(sent, int(ic[IC_ROWS])):
                on_row(rows[r].copy())
        sent = int(ic[IC_ROWS])

    for (ta, tb, piece) in intervals:
        if tb <= ta:
            continue
        pk = piece_index(model.reference, piece)
        first_jump = bool(step_t)
        budget = 0  # the first call starts the interval
        while True:
            status = exact_advance(tab, cr, pk, model.control, model.physics, float(ta),
                                   float(tb), rtol_used, atol, sqrt_ny, dt_out, budget, y, f,
                                   fs, ic, w, stats, rec_t, rec_V2, rows)
            budget = STEPS_PER_CALL
            collect(first_jump)
            first_jump = False
            if status == FAILED:
                t_fail = float(fs[FS_T_FAIL])
                raise RuntimeError(f"exact integration failed at t={t_fail:.6g} s: Required "
                                   f"step size is less than spacing between numbers.")
            if status == NONFINITE:
                raise RuntimeError(f"exact integration produced non-finite state at "
                                   f"t={float(fs[FS_T])}")
            if status == ROWS_FULL:
                raise RuntimeError("exact run: more output rows than expected")
            if status == CRASHED:
                Xs = y.reshape(n, STATE_SIZE)
                crash = {"time_s": float(fs[FS_T]),
                         "aircraft": [int(i) + 1 for i in np.nonzero(Xs[:, Z] <= 0.0)[0]]}
                break
            bar.update(float(fs[FS_T]))
            if status == FINISHED:
                break
        if crash:
            break
    bar.close()
    wall = time.perf_counter() - wall0
    R = rows[:int(ic[IC_ROWS])].copy()
    st = np.concatenate(step_t)
    sv = np.concatenate(step_V2)
    jumps = np.concatenate(step_jump)
    summary = run_summary(
        model, "exact", R, cols, wall, T, stats, step_t=st, step_V2=sv,
        jumps=np.append(jumps[1:], False), controller="exact", crash=crash,
        physics_rate_hz=None, control_rate_hz=None,
        integrator={"method": method, "rtol": rtol, "atol": atol,
                    "steps": int(ic[IC_STEPS]), "min_step_s": float(fs[FS_MIN_STEP])})
    return SimResult(scenario.name, "exact", cols, R, summary, st, sv)


def _V2(dg: Diagnostics) -> float:
    return lyapunov_V2(dg.S1, dg.DIAG)
