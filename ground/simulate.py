"""In-process swarm simulations: the exact continuous-time closed loop and fixed-step runs.

Exact mode (reference quality, reproduces Section V): the controller is evaluated at every
stage of an adaptive Dormand-Prince integrator (scipy), ideal signed rotors, exact
derivatives. The integration is split at every reference breakpoint so no step straddles a
switch (t = 40 s in (69)); each interval uses the reference piece valid on it (right-hand
derivatives from the switch on).

Fixed-step mode (what the SITL does): RK4 physics at ``physics_rate_hz`` with rotor thrusts
held between controller updates at ``control_rate_hz``.

Both produce a :class:`SimResult`: the log rows, per-step diagnostics and the summary.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.integrate import DOP853, RK45

from ground.controller import (
    D_ATT_ERR,
    DIAG_SIZE,
    S1_ACTIVE,
    S1_CHI_MIN,
    S1_REP,
    S1_SIZE,
    exact_closed_loop,
    lyapunov_V1,
    lyapunov_V2,
)
from ground.log import log_columns
from sitl.dynamics import AirframeArrays, initial_state, rk4_step, swarm_rhs
from sitl.quaternion import euler_from_quat

_JIT = {"cache": True}

class CrashError(RuntimeError):
    pass


@njit(**_JIT)
def swarm_references(centre: np.ndarray, offsets: np.ndarray, yaw: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """eta_id (N,5,3) and psi_id (N,3) of the virtual structure: centre + offset (Remark 2.1.2)."""
    n = offsets.shape[0]
    eta_d = np.empty((n, 5, 3))
    psi_d = np.empty((n, 3))
    for i in range(n):
        eta_d[i] = centre
        for k in range(3):
            eta_d[i, 0, k] += offsets[i, k]
        psi_d[i] = yaw
    return eta_d, psi_d


@njit(**_JIT)
def exact_rhs(
    X: np.ndarray, centre: np.ndarray, offsets: np.ndarray, yaw: np.ndarray,
    mass: np.ndarray, J: np.ndarray,
    Jinv: np.ndarray, L: np.ndarray, E: np.ndarray, g: float,
    K: np.ndarray, C1: np.ndarray, c2: float, Gamma: np.ndarray, d: float, a: float, b: float,
) -> np.ndarray:
    """Right-hand side of the exact closed loop: controller + (1)-(3) with ideal rotors.

    centre: (5,3) centre trajectory derivatives, offsets: (N,3), yaw: (3,) psi_d jet.
    """
    n = X.shape[0]
    eta_d, psi_d = swarm_references(centre, offsets, yaw)
    S1 = np.empty((n, S1_SIZE))
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, DIAG_SIZE))
    exact_closed_loop(X, eta_d, psi_d, mass, J, L, E, g, K, C1, c2, Gamma, d, a, b,
                      S1, ROT, DIAG)
    return swarm_rhs(X, ROT, mass, J, Jinv, L, E, g).ravel()


@dataclass
class Diagnostics:
    """Controller quantities at one time: what the log and summary need besides the state."""

    S1: np.ndarray
    rotor_n: np.ndarray
    DIAG: np.ndarray


@dataclass
class SimResult:
    scenario: str
    mode: str
    columns: list[str]
    rows: np.ndarray
    summary: dict
    step_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    step_V2: np.ndarray = field(default_factory=lambda: np.zeros(0))


class Progress:
    """A one-line progress bar on stderr; silent when stderr is not a TTY or quiet."""

    def __init__(self, total_s: float, label: str, enabled: bool | None = None) -> None:
        import sys

        self.total = total_s
        self.label = label
        self.stream = sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._last = -1.0
        self._t0 = time.perf_counter()

    def update(self, t: float) -> None:
        if not self.enabled or time.perf_counter() - self._last < 0.2:
            return
        self._last = time.perf_counter()
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        wall = time.perf_counter() - self._t0
        self.stream.write(
            f"\r{self.label} [{bar:<30}] t={t:7.2f}/{self.total:.0f} s  wall {wall:6.1f} s"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def pairwise_min_distance(P: np.ndarray) -> tuple[float, int, int]:
    """Smallest distance between any two rows of P (N,3), with the (0-based) pair."""
    n = P.shape[0]
    if n < 2:
        return math.inf, -1, -1
    d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
    d[np.arange(n), np.arange(n)] = np.inf
    k = int(np.argmin(d))
    return float(d.flat[k]), k // n, k % n


class SwarmModel:
    """A scenario packed for the kernels: airframe arrays, gains and references."""

    def __init__(self, scenario, *, ideal: bool | None = None) -> None:
        self.scenario = scenario
        self.n = scenario.n_aircraft
        self.g = float(scenario.g)
        self.air = AirframeArrays.from_airframes(scenario.airframes, ideal=ideal)
        gn = scenario.gains
        self.K = np.asarray(gn.K, float)
        self.C1 = np.asarray(gn.C1, float)
        self.c2 = float(gn.c2)
        self.Gamma = np.asarray(gn.Gamma, float)
        self.d, self.a, self.b = float(gn.d), float(gn.a), float(gn.b)
        self.reference = scenario.reference

    def initial_states(self) -> np.ndarray:
        return np.array([
            initial_state(s.position_m, s.velocity_m_s, s.quaternion, s.body_rate_rad_s)
            for s in self.scenario.initial
        ])

    def references(self, t: float, piece=None) -> tuple[np.ndarray, np.ndarray]:
        return self.reference.eta_d(t, piece), self.reference.psi_d(t)

    def exact_diagnostics(self, t: float, X: np.ndarray, piece=None) -> Diagnostics:
        eta_d, psi_d = self.references(t, piece)
        S1 = np.empty((self.n, S1_SIZE))
        ROT = np.empty((self.n, 4))
        DIAG = np.empty((self.n, DIAG_SIZE))
        a = self.air
        exact_closed_loop(X, eta_d, psi_d, a.mass_kg, a.inertia_kg_m2, a.arm_length_m,
                          a.yaw_coefficient_m, self.g, self.K, self.C1, self.c2, self.Gamma,
                          self.d, self.a, self.b, S1, ROT, DIAG)
        return Diagnostics(S1, ROT, DIAG)

    def exact_rhs(self, piece) -> Callable[[float, np.ndarray], np.ndarray]:
        a = self.air
        n = self.n
        args = (a.mass_kg, a.inertia_kg_m2, a.inertia_inv, a.arm_length_m, a.yaw_coefficient_m,
                self.g, self.K, self.C1, self.c2, self.Gamma, self.d, self.a, self.b)
        centre = piece if piece is not None else self.reference.centre
        offsets = np.ascontiguousarray(self.reference.offsets_m, dtype=float)
        yaw = self.reference.yaw

        def fun(t: float, y: np.ndarray) -> np.ndarray:
            return exact_rhs(y.reshape(n, 13), centre.derivatives(t), offsets,
                             yaw.derivatives(t), *args)

        return fun

    def log_row(self, t: float, X: np.ndarray, diag: Diagnostics, extra=None) -> np.ndarray:
        """One log row in :func:`ground.log.log_columns` order; ``extra`` values go last."""
        eta_d, psi_d = self.references(t, None)
        parts = [np.array([t])]
        for i in range(self.n):
            q = X[i, 6:10] / np.linalg.norm(X[i, 6:10])
            eul = euler_from_quat(q)
            err = X[i, 0:3] - eta_d[i, 0]
            yaw_err = _wrap(np.array([eul[2] - psi_d[i, 0]]))
            parts += [X[i, 0:6], q, eul, X[i, 10:13], diag.rotor_n[i], err, yaw_err,
                      diag.DIAG[i, D_ATT_ERR:D_ATT_ERR + 1], diag.S1[i, S1_REP:S1_REP + 3]]
        V1 = lyapunov_V1(diag.S1)
        V2 = lyapunov_V2(diag.S1, diag.DIAG)
        dmin, _, _ = pairwise_min_distance(X[:, 0:3])
        parts.append(np.array([V1, V2, dmin]))
        if extra is not None:
            parts.append(np.ravel(extra))
        return np.concatenate(parts)


def _summary_common(model: SwarmModel, mode: str, rows: np.ndarray, cols: list[str],
                    wall: float, duration: float) -> dict:
    n = model.n
    idx = {c: k for k, c in enumerate(cols)}
    t = rows[:, 0]
    P = np.stack([rows[:, [idx[f"a{k}_x_m"], idx[f"a{k}_y_m"], idx[f"a{k}_z_m"]]]
                  for k in range(1, n + 1)], axis=1)
    best = (math.inf, -1, -1, 0.0)
    for r in range(len(t)):
        dmin, i, j = pairwise_min_distance(P[r])
        if dmin < best[0]:
            best = (dmin, i, j, float(t[r]))
    fin = rows[-1]
    err = [float(np.linalg.norm([fin[idx[f"a{k}_e{c}_m"]] for c in "xyz"]))
           for k in range(1, n + 1)]
    yaw = [float(abs(fin[idx[f"a{k}_yaw_err_rad"]])) for k in range(1, n + 1)]
    thr = rows[:, [idx[f"a{k}_f{m}_n"] for k in range(1, n + 1) for m in range(1, 5)]]
    return {
        "scenario": model.scenario.name,
        "mode": mode,
        "n_aircraft": n,
        "duration_s": float(t[-1]),
        "requested_duration_s": float(duration),
        "min_separation_m": best[0],
        "min_separation_pair": [best[1] + 1, best[2] + 1],
        "min_separation_time_s": best[3],
        "final_position_error_m": err,
        "final_yaw_error_rad": yaw,
        "rotor_thrust_min_N": float(np.min(thr)),
        "rotor_thrust_max_N": float(np.max(thr)),
        "wall_time_s": wall,
        "real_time_factor": float(t[-1]) / wall if wall > 0 else math.inf,
        "switch_times_s": [float(b) for b in model.reference.breakpoints
                           if 0.0 < b < duration],
        "initial_euler_rad": [np.asarray(s.euler_rad, float).tolist()
                              for s in model.scenario.initial],
    }


def _collision_distance(model: SwarmModel) -> float:
    """Centre distance below which two aircraft touch: two rotor spans (2 L each)."""
    return float(2.0 * 2.0 * np.max(model.air.arm_length_m))


def run_exact(
    scenario, *, duration_s: float | None = None, method: str | None = None,
    rtol: float | None = None, atol: float | None = None, progress: bool | None = None,
    on_row: Callable[[np.ndarray], None] | None = None,
) -> SimResult:
    """Exact continuous-time closed loop of the whole swarm (module docstring).

    Diagnostics (V2, rotor thrust extremes, repulsion activity) are evaluated at every
    accepted integrator step; the log is sampled at the scenario's output rate from the
    integrator's dense output.
    """
    model = SwarmModel(scenario, ideal=True)
    T = float(scenario.duration_s if duration_s is None else duration_s)
    method = method or scenario.exact_method
    rtol = scenario.exact_rtol if rtol is None else rtol
    atol = scenario.exact_atol if atol is None else atol
    solver_cls = {"RK45": RK45, "DOP853": DOP853}[method]
    dt_out = 1.0 / scenario.output_rate_hz
    cols = log_columns(model.n)
    X = model.initial_states()
    rows: list[np.ndarray] = []
    step_t: list[float] = []
    step_V2: list[float] = []
    rot_min, rot_max = math.inf, -math.inf
    last_active = -math.inf
    chi_min = math.inf
    n_steps = 0
    min_step = math.inf
    crash = None
    bar = Progress(T, f"exact {scenario.name}", progress)
    wall0 = time.perf_counter()

    step_jump: list[bool] = []  # step_jump[k]: sample k follows a reference switch

    def record(t: float, Xs: np.ndarray, piece, jump: bool = False) -> Diagnostics:
        nonlocal rot_min, rot_max, last_active, chi_min
        dg = model.exact_diagnostics(t, Xs, piece)
        rot_min = min(rot_min, float(dg.rotor_n.min()))
        rot_max = max(rot_max, float(dg.rotor_n.max()))
        if np.any(dg.S1[:, S1_ACTIVE] > 0):
            last_active = t
        chi_min = min(chi_min, float(dg.S1[:, S1_CHI_MIN].min()))
        step_t.append(t)
        step_V2.append(_V2(dg))
        step_jump.append(jump)
        return dg

    def emit(t: float, Xs: np.ndarray, piece) -> None:
        dg = model.exact_diagnostics(t, Xs, piece)
        row = model.log_row(t, Xs, dg)
        rows.append(row)
        if on_row is not None:
            on_row(row)

    intervals = model.reference.centre.intervals(0.0, T)
    next_out = 0.0
    y = X.ravel().copy()
    for (ta, tb, piece) in intervals:
        if tb <= ta:
            continue
        fun = model.exact_rhs(piece)
        record(ta, y.reshape(model.n, 13), piece, jump=bool(step_t))
        if next_out <= ta + 1e-12:
            emit(ta, y.reshape(model.n, 13), piece)
            next_out = ta + dt_out
        solver = solver_cls(fun, ta, y, tb, rtol=rtol, atol=atol)
        while solver.status == "running":
            t_old = solver.t
            msg = solver.step()
            if solver.status == "failed":
                raise RuntimeError(f"exact integration failed at t={t_old:.6g} s: {msg}")
            n_steps += 1
            min_step = min(min_step, solver.t - t_old)
            Xs = solver.y.reshape(model.n, 13)
            if not np.all(np.isfinite(solver.y)):
                raise RuntimeError(f"exact integration produced non-finite state at t={solver.t}")
            if next_out <= solver.t + 1e-12:
                dense = solver.dense_output()
                while next_out <= solver.t + 1e-12:
                    emit(next_out, dense(next_out).reshape(model.n, 13), piece)
                    next_out += dt_out
            record(solver.t, Xs, piece)
            if np.any(Xs[:, 2] <= 0.0):
                crash = {"time_s": float(solver.t),
                         "aircraft": [int(i) + 1 for i in np.nonzero(Xs[:, 2] <= 0.0)[0]]}
                break
            bar.update(solver.t)
        y = solver.y.copy()
        if crash:
            break
    bar.close()
    wall = time.perf_counter() - wall0
    R = np.array(rows)
    summary = _summary_common(model, "exact", R, cols, wall, T)
    st = np.array(step_t)
    sv = np.array(step_V2)
    summary.update(_lyapunov_summary(st, sv, np.array(step_jump[1:] + [False])))
    summary.update({
        "collision": bool(summary["min_separation_m"] < _collision_distance(model)),
        "collision_distance_m": _collision_distance(model),
        "crash": crash,
        "repulsion_last_active_s": float(last_active) if last_active > -math.inf else None,
        "chi_min": chi_min,
        "rotor_thrust_min_N": min(rot_min, summary["rotor_thrust_min_N"]),
        "rotor_thrust_max_N": max(rot_max, summary["rotor_thrust_max_N"]),
        "integrator": {"method": method, "rtol": rtol, "atol": atol, "steps": n_steps,
                       "min_step_s": min_step},
    })
    return SimResult(scenario.name, "exact", cols, R, summary, st, sv)


def _V2(dg: Diagnostics) -> float:
    return lyapunov_V2(dg.S1, dg.DIAG)


def _lyapunov_summary(t: np.ndarray, V2: np.ndarray, jumps: np.ndarray) -> dict:
    """Largest one-step relative increase of V2 (relative to V2(0)), switch steps excluded.

    ``jumps[k]`` marks the step k -> k+1 that carries the reference switch (an external
    jump of V2, not a property of the closed loop).
    """
    if len(V2) < 2:
        return {"max_V2_increase": 0.0, "V2_initial": float(V2[0]) if len(V2) else None}
    # Relative to V2(0); an aircraft at rest on its reference has V2(0) = 0: absolute then.
    dV = np.diff(V2) / (V2[0] if V2[0] > 0 else 1.0)
    keep = ~np.asarray(jumps[: len(dV)], dtype=bool)
    inc = float(np.max(dV[keep])) if np.any(keep) else 0.0
    k = int(np.argmax(np.where(keep, dV, -np.inf)))
    return {"max_V2_increase": max(inc, 0.0), "max_V2_increase_time_s": float(t[k + 1]),
            "V2_initial": float(V2[0]), "V2_final": float(V2[-1])}


def run_fixed_step(
    scenario, *, duration_s: float | None = None, controller: Callable | None = None,
    progress: bool | None = None, ideal: bool | None = None,
) -> SimResult:
    """Fixed-step run: RK4 physics, rotor thrusts held between control updates.

    ``controller(model, t, X, motor) -> (rotor_cmd (N,4), Diagnostics, extra)`` defaults to
    the exact design evaluated at each control step (zero-order hold). Rotor commands are
    clamped to each airframe's rotor range; the thrusts actually produced are logged.
    """
    model = SwarmModel(scenario, ideal=ideal)
    T = float(scenario.duration_s if duration_s is None else duration_s)
    ratio = int(round(scenario.physics_rate_hz / scenario.control_rate_hz))
    dt = 1.0 / scenario.physics_rate_hz
    n_ctrl = int(round(T * scenario.control_rate_hz))
    out_every = max(1, int(round(scenario.control_rate_hz / scenario.output_rate_hz)))
    air = model.air
    X = model.initial_states()
    motor = np.zeros((model.n, 4))
    frozen = np.zeros(model.n, dtype=np.bool_)
    cols = log_columns(model.n)
    rows: list[np.ndarray] = []
    crash = None
    step_t: list[float] = []
    step_V2: list[float] = []
    bar = Progress(T, f"fixed-step {scenario.name}", progress)
    ctrl = controller or _exact_zoh
    wall0 = time.perf_counter()
    for k in range(n_ctrl + 1):
        t = k / scenario.control_rate_hz
        cmd, dg = ctrl(model, t, X, motor)
        cmd = np.clip(cmd, air.rotor_min_n[:, None], air.rotor_max_n[:, None])
        cmd[frozen] = 0.0
        if not np.all(np.isfinite(cmd)):
            raise RuntimeError(f"controller produced non-finite rotor thrusts at t={t:.4f} s")
        step_t.append(t)
        step_V2.append(_V2(dg))
        if k % out_every == 0:
            applied = np.where(air.motor_time_constant_s[:, None] > 0, motor, cmd)
            rows.append(model.log_row(t, X, Diagnostics(dg.S1, applied, dg.DIAG)))
        if k == n_ctrl:
            break
        for _ in range(ratio):
            X, motor = rk4_step(X, motor, cmd, dt, air.mass_kg, air.inertia_kg_m2,
                                air.inertia_inv, air.arm_length_m, air.yaw_coefficient_m,
                                air.motor_time_constant_s, model.g, frozen)
        down = (X[:, 2] <= 0.0) & ~frozen
        if np.any(down):
            frozen |= down
            X[down, 2] = 0.0
            X[down, 3:6] = 0.0
            X[down, 10:13] = 0.0
            crash = crash or {"time_s": t + 1.0 / scenario.control_rate_hz,
                              "aircraft": [int(i) + 1 for i in np.nonzero(down)[0]]}
        if not np.all(np.isfinite(X)):
            raise RuntimeError(f"fixed-step state became non-finite at t={t:.4f} s")
        bar.update(t)
    bar.close()
    wall = time.perf_counter() - wall0
    R = np.array(rows)
    summary = _summary_common(model, "fixed-step", R, cols, wall, T)
    st = np.array(step_t)
    crossing = np.zeros(len(st), dtype=bool)
    for b in model.reference.breakpoints:
        crossing[:-1] |= (st[:-1] < b) & (st[1:] >= b)
    summary.update(_lyapunov_summary(st, np.array(step_V2), crossing))
    summary.update({
        "collision": bool(summary["min_separation_m"] < _collision_distance(model)),
        "collision_distance_m": _collision_distance(model),
        "crash": crash,
        "physics_rate_hz": scenario.physics_rate_hz,
        "control_rate_hz": scenario.control_rate_hz,
    })
    return SimResult(scenario.name, "fixed-step", cols, R, summary,
                     np.array(step_t), np.array(step_V2))


def _exact_zoh(model: SwarmModel, t: float, X: np.ndarray, motor: np.ndarray):
    dg = model.exact_diagnostics(t, X)
    return dg.rotor_n, dg
