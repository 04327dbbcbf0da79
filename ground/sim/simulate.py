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

from ground.control.exact import (
    D_ATT_ERR,
    DIAG_SIZE,
    S1_ACTIVE,
    S1_CHI_MIN,
    S1_GUARD,
    S1_REP,
    S1_SIZE,
    exact_closed_loop,
    lyapunov_V1,
    lyapunov_V2,
)
from ground.control.flyable import FlyableGains, flyable_swarm_control
from ground.output.log import log_columns
from ground.sim.metrics import (
    collision_distance,
    lyapunov_summary,
    pairwise_min_distance,
    summary_from_log,
)
from sitl.model.dynamics import AirframeArrays, initial_state, rk4_step, swarm_rhs
from sitl.model.quaternion import euler_from_quat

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


@njit(**_JIT)
def fixed_step_chunk(
    X: np.ndarray, motor: np.ndarray, frozen: np.ndarray, t0: float, dt_ctrl: float,
    ratio: int, centre: np.ndarray, yaw: np.ndarray, offsets: np.ndarray, flyable: bool,
    mass: np.ndarray, J: np.ndarray, Jinv: np.ndarray, L: np.ndarray, E: np.ndarray,
    tau_m: np.ndarray, rotor_lo: np.ndarray, rotor_hi: np.ndarray, ctrl_lo: np.ndarray,
    ctrl_hi: np.ndarray, g: float, K: np.ndarray, C1: np.ndarray, c2: float,
    Gamma: np.ndarray, d: float, a: float, b: float, chi_floor: float, P: np.ndarray,
    yaw_weight: float, rate_k: np.ndarray, rate_max: np.ndarray, accel_ff_max: float,
    out_every: int, X_out: np.ndarray, S1_out: np.ndarray, ROT_out: np.ndarray,
    DIAG_out: np.ndarray, SAT_out: np.ndarray,
    stats: np.ndarray, sep: np.ndarray, V2_out: np.ndarray,
) -> int:
    """Advance the swarm over M = len(centre) control steps in machine code.

    Step k: controller at t0 + k dt_ctrl on the current state (flyable or exact design),
    commands clamped to the rotor range and held over ``ratio`` RK4 physics steps; ground
    contact freezes an aircraft. centre (M,5,3) and yaw (M,3) are the reference derivatives
    at the control times. Every ``out_every``-th step (from step 0) the state and the
    controller's diagnostics are recorded in X_out, S1_out, ROT_out (applied thrusts),
    DIAG_out, SAT_out (the log rows). Per-aircraft statistics are accumulated in ``stats``
    (N, 10): saturated steps, last saturation time, guard steps, max body rate, time the
    attitude error first fell under 5 deg (nan: not yet), min/max applied rotor thrust,
    crash time (nan: none), first and last guard time; the smallest pairwise distance in
    ``sep`` = [d, i, j, t]; V2 of every step in V2_out. Lagged motors start at the first
    command (t0 = 0). Returns -1, or the step index after which the state became
    non-finite.
    """
    n = X.shape[0]
    m_steps = centre.shape[0]
    S1 = np.empty((n, S1_out.shape[2]))
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, DIAG_out.shape[2]))
    SAT = np.zeros(n, dtype=np.int64)
    five = math.radians(5.0)
    dt = dt_ctrl / ratio
    for k in range(m_steps):
        t = t0 + k * dt_ctrl
        eta_d, psi_d = swarm_references(centre[k], offsets, yaw[k])
        if flyable:
            flyable_swarm_control(X, eta_d, psi_d, mass, J, L, E, ctrl_lo, ctrl_hi, g, K, C1,
                                  d, a, b, chi_floor, P, yaw_weight, rate_k, rate_max,
                                  accel_ff_max, S1, ROT, DIAG, SAT)
        else:
            exact_closed_loop(X, eta_d, psi_d, mass, J, L, E, g, K, C1, c2, Gamma, d, a, b,
                              S1, ROT, DIAG)
        for i in range(n):
            for c in range(4):
                v = ROT[i, c]
                if frozen[i]:
                    v = 0.0
                ROT[i, c] = min(rotor_hi[i], max(rotor_lo[i], v))
        V2_out[k] = lyapunov_V2(S1, DIAG)
        if k == 0 and t0 == 0.0:
            for i in range(n):
                motor[i] = ROT[i]
        for i in range(n):
            for j in range(i + 1, n):
                dd = math.sqrt((X[i, 0] - X[j, 0]) ** 2 + (X[i, 1] - X[j, 1]) ** 2
                               + (X[i, 2] - X[j, 2]) ** 2)
                if dd < sep[0]:
                    sep[0], sep[1], sep[2], sep[3] = dd, i, j, t
            for c in range(4):
                f = ROT[i, c] if tau_m[i] <= 0.0 else motor[i, c]
                stats[i, 5] = min(stats[i, 5], f)
                stats[i, 6] = max(stats[i, 6], f)
                if k % out_every == 0:
                    ROT_out[k // out_every, i, c] = f
            if SAT[i] != 0:
                stats[i, 0] += 1
                stats[i, 1] = t
            if S1[i, S1_GUARD] > 0:
                stats[i, 2] += 1
                if math.isnan(stats[i, 8]):
                    stats[i, 8] = t
                stats[i, 9] = t
            wn = math.sqrt(X[i, 10] ** 2 + X[i, 11] ** 2 + X[i, 12] ** 2)
            stats[i, 3] = max(stats[i, 3], wn)
            if math.isnan(stats[i, 4]) and DIAG[i, D_ATT_ERR] < five:
                stats[i, 4] = t
        if k % out_every == 0:
            j = k // out_every
            X_out[j] = X
            S1_out[j] = S1
            DIAG_out[j] = DIAG
            SAT_out[j] = SAT
        for _ in range(ratio):
            X_new, motor_new = rk4_step(X, motor, ROT, dt, mass, J, Jinv, L, E, tau_m, g,
                                        frozen)
            X[:] = X_new
            motor[:] = motor_new
        for i in range(n):
            if not frozen[i] and X[i, 2] <= 0.0:
                frozen[i] = True
                X[i, 2] = 0.0
                X[i, 3:6] = 0.0
                X[i, 10:13] = 0.0
                stats[i, 7] = t + dt_ctrl
            for c in range(13):
                if not math.isfinite(X[i, c]):
                    return k
    return -1


@dataclass
class Diagnostics:
    """Controller quantities at one time: what the log and summary need besides the state."""

    S1: np.ndarray
    rotor_n: np.ndarray
    DIAG: np.ndarray
    SAT: np.ndarray | None = None  # flyable allocation's SAT_* flags per aircraft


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
        """One log row in :func:`ground.output.log.log_columns` order; ``extra`` values go last."""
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
    summary = summary_from_log(model, "exact", R, cols, wall, T)
    st = np.array(step_t)
    sv = np.array(step_V2)
    summary.update(lyapunov_summary(st, sv, np.array(step_jump[1:] + [False])))
    summary.update({
        "collision": bool(summary["min_separation_m"] < collision_distance(model)),
        "collision_distance_m": collision_distance(model),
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


def run_fixed_step(
    scenario, *, duration_s: float | None = None, controller: str | Callable | None = None,
    progress: bool | None = None, ideal: bool | None = None,
    flyable_gains: FlyableGains | None = None,
) -> SimResult:
    """Fixed-step run: RK4 physics, rotor thrusts held between control updates.

    ``controller`` is "exact" (the exact design, zero-order hold), "flyable"
    (:mod:`ground.control.flyable`), or a callable ``(model, t, X, motor) -> (rotor_cmd (N,4),
    Diagnostics)``; default: the scenario's ``controller``. Rotor commands are clamped to
    each airframe's rotor range; the thrusts actually produced are logged. Statistics per
    aircraft: saturated control steps and the last one, guard activations, the largest
    body rate, and the first time the attitude error came under 5 degrees.
    """
    model = SwarmModel(scenario, ideal=ideal)
    T = float(scenario.duration_s if duration_s is None else duration_s)
    ratio = int(round(scenario.physics_rate_hz / scenario.control_rate_hz))
    dt = 1.0 / scenario.physics_rate_hz
    n_ctrl = int(round(T * scenario.control_rate_hz))
    out_every = max(1, int(round(scenario.control_rate_hz / scenario.output_rate_hz)))
    name = controller if isinstance(controller, str) else (
        "custom" if controller is not None else scenario.controller)
    if name == "flyable":
        fly = FlyableController(model, flyable_gains or FlyableGains())
        ctrl = fly
    elif name == "exact":
        ctrl = _exact_zoh
    else:
        ctrl = controller
    air = model.air
    n = model.n
    X = model.initial_states()
    motor = np.zeros((n, 4))
    frozen = np.zeros(n, dtype=np.bool_)
    extra = tuple(f"a{k}_{f}" for k in range(1, n + 1) for f in ("sat", "guard"))
    cols = log_columns(n, extra)
    rows: list[np.ndarray] = []
    crash = None
    step_t: list[float] = []
    step_V2: list[float] = []
    sat_steps = np.zeros(n, dtype=int)
    sat_last = np.full(n, -math.inf)
    guard_steps = np.zeros(n, dtype=int)
    guard_events: list[dict] = []
    max_rate = np.zeros(n)
    under5 = np.full(n, math.nan)
    rot_min, rot_max = math.inf, -math.inf
    sep = (math.inf, -1, -1, 0.0)
    five_deg = math.radians(5.0)
    bar = Progress(T, f"fixed-step {name} {scenario.name}", progress)
    wall0 = time.perf_counter()
    if name in ("exact", "flyable"):
        chi_floor = -math.inf
        flyable_args = (np.zeros(3), 1.0, np.zeros(3), np.zeros(3), 0.0)
        ctrl_lo, ctrl_hi = air.rotor_min_n, air.rotor_max_n
        if name == "flyable":
            chi_floor, flyable_args = ctrl.chi_floor, (ctrl.P, ctrl.yaw_weight, ctrl.rate_k,
                                                       ctrl.rate_max, ctrl.acc_max)
            ctrl_lo, ctrl_hi = ctrl.f_min, ctrl.f_max
        stats = np.zeros((n, 10))
        stats[:, 1] = -math.inf
        stats[:, 4] = math.nan
        stats[:, 5] = math.inf
        stats[:, 6] = -math.inf
        stats[:, 7] = math.nan
        stats[:, 8] = math.nan
        stats[:, 9] = math.nan
        sepa = np.array([math.inf, -1.0, -1.0, 0.0])
        offsets = np.ascontiguousarray(model.reference.offsets_m, dtype=float)
        ref = model.reference
        chunk = out_every * max(1, int(round(scenario.output_rate_hz)))  # ~1 s per call
        k = 0
        while k <= n_ctrl:
            m_steps = min(chunk, n_ctrl + 1 - k)
            ts = (k + np.arange(m_steps)) / scenario.control_rate_hz
            centre = np.array([ref.centre.derivatives(t) for t in ts])
            yaw = np.array([ref.yaw.derivatives(t) for t in ts])
            V2s = np.empty(m_steps)
            n_out = (m_steps + out_every - 1) // out_every
            X_out = np.empty((n_out, n, 13))
            S1_out = np.empty((n_out, n, S1_SIZE))
            ROT_out = np.empty((n_out, n, 4))
            DIAG_out = np.empty((n_out, n, DIAG_SIZE))
            SAT_out = np.zeros((n_out, n), dtype=np.int64)
            bad = fixed_step_chunk(
                X, motor, frozen, float(ts[0]), 1.0 / scenario.control_rate_hz, ratio,
                centre, yaw, offsets, name == "flyable", air.mass_kg, air.inertia_kg_m2,
                air.inertia_inv, air.arm_length_m, air.yaw_coefficient_m,
                air.motor_time_constant_s, air.rotor_min_n, air.rotor_max_n, ctrl_lo, ctrl_hi,
                model.g, model.K, model.C1, model.c2, model.Gamma, model.d, model.a, model.b,
                chi_floor, *flyable_args, out_every, X_out, S1_out, ROT_out, DIAG_out,
                SAT_out, stats, sepa, V2s)
            for j in range(n_out):
                rows.append(model.log_row(
                    float(ts[j * out_every]), X_out[j],
                    Diagnostics(S1_out[j], ROT_out[j], DIAG_out[j]),
                    extra=np.stack([SAT_out[j], S1_out[j, :, S1_GUARD]], axis=1)))
            step_t.extend(ts.tolist())
            step_V2.extend(V2s.tolist())
            if bad >= 0:
                raise RuntimeError(
                    f"fixed-step state became non-finite at t={ts[bad]:.4f} s")
            k += m_steps
            bar.update(float(ts[-1]))
        sat_steps = stats[:, 0].astype(int)
        sat_last = stats[:, 1]
        guard_steps = stats[:, 2].astype(int)
        guard_events = [{"aircraft": i + 1, "first_s": float(stats[i, 8]),
                         "last_s": float(stats[i, 9])} for i in range(n) if stats[i, 2] > 0]
        max_rate = stats[:, 3]
        under5 = stats[:, 4]
        rot_min, rot_max = float(stats[:, 5].min()), float(stats[:, 6].max())
        sep = (float(sepa[0]), int(sepa[1]), int(sepa[2]), float(sepa[3]))
        down = np.nonzero(np.isfinite(stats[:, 7]))[0]
        if len(down):
            crash = {"time_s": float(stats[down, 7].min()),
                     "aircraft": [int(i) + 1 for i in down]}
    else:
        for k in range(n_ctrl + 1):
            t = k / scenario.control_rate_hz
            cmd, dg = ctrl(model, t, X, motor)
            cmd = np.clip(cmd, air.rotor_min_n[:, None], air.rotor_max_n[:, None])
            cmd[frozen] = 0.0
            if not np.all(np.isfinite(cmd)):
                raise RuntimeError(
                    f"controller produced non-finite rotor thrusts at t={t:.4f} s")
            applied = np.where(air.motor_time_constant_s[:, None] > 0, motor, cmd) if k else cmd
            rot_min = min(rot_min, float(applied.min()))
            rot_max = max(rot_max, float(applied.max()))
            sat = dg.SAT if dg.SAT is not None else np.zeros(n, dtype=np.int64)
            hit = sat != 0
            sat_steps += hit
            sat_last[hit] = t
            g_now = dg.S1[:, S1_GUARD]
            guard_steps += g_now > 0
            for i in np.nonzero(g_now > 0)[0]:
                if len(guard_events) < 1000:
                    guard_events.append({"time_s": t, "aircraft": int(i) + 1,
                                         "pairs": int(g_now[i])})
            max_rate = np.maximum(max_rate, np.linalg.norm(X[:, 10:13], axis=1))
            newly = np.isnan(under5) & (dg.DIAG[:, D_ATT_ERR] < five_deg)
            under5[newly] = t
            dmin, i, j = pairwise_min_distance(X[:, 0:3])
            if dmin < sep[0]:
                sep = (dmin, i, j, t)
            step_t.append(t)
            step_V2.append(_V2(dg))
            if k % out_every == 0:
                rows.append(model.log_row(t, X, Diagnostics(dg.S1, applied, dg.DIAG),
                                          extra=np.stack([sat, g_now], axis=1)))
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
    summary = summary_from_log(model, "fixed-step", R, cols, wall, T)
    st = np.array(step_t)
    crossing = np.zeros(len(st), dtype=bool)
    for b in model.reference.breakpoints:
        crossing[:-1] |= (st[:-1] < b) & (st[1:] >= b)
    summary.update(lyapunov_summary(st, np.array(step_V2), crossing))
    if sep[0] < summary["min_separation_m"]:
        summary.update({"min_separation_m": sep[0],
                        "min_separation_pair": [sep[1] + 1, sep[2] + 1],
                        "min_separation_time_s": sep[3]})
    summary.update({
        "controller": name,
        "airframe": "ideal" if np.all(np.isinf(air.rotor_max_n)) else "realistic",
        "motor_time_constant_s": air.motor_time_constant_s.tolist(),
        "rotor_thrust_min_N": rot_min,
        "rotor_thrust_max_N": rot_max,
        "rotor_limits_N": [air.rotor_min_n.tolist(), air.rotor_max_n.tolist()],
        "collision": bool(summary["min_separation_m"] < collision_distance(model)),
        "collision_distance_m": collision_distance(model),
        "crash": crash,
        "physics_rate_hz": scenario.physics_rate_hz,
        "control_rate_hz": scenario.control_rate_hz,
        "saturation_steps": sat_steps.tolist(),
        "saturation_last_s": [None if not math.isfinite(x) else float(x) for x in sat_last],
        "guard_steps": guard_steps.tolist(),
        "guard_events": guard_events,
        "max_body_rate_rad_s": max_rate.tolist(),
        "attitude_under_5deg_s": [None if math.isnan(x) else float(x) for x in under5],
    })
    return SimResult(scenario.name, "fixed-step", cols, R, summary,
                     np.array(step_t), np.array(step_V2))


class FlyableController:
    """The flyable controller of :mod:`ground.control.flyable` bound to a swarm model."""

    def __init__(self, model: SwarmModel, gains: FlyableGains) -> None:
        self.model = model
        self.gains = gains
        self.P, self.yaw_weight, self.rate_k, self.rate_max, self.acc_max = gains.arrays()
        self.chi_floor = model.a + gains.guard_fraction * (model.b - model.a)
        n = model.n
        air = model.air
        # rotor range of the controller: the airframe's, or [0, f_max] for ideal airframes
        self.f_min = np.where(np.isinf(air.rotor_min_n), 0.0, air.rotor_min_n)
        self.f_max = np.where(np.isinf(air.rotor_max_n),
                              [a.rotor_thrust_max_n for a in model.scenario.airframes],
                              air.rotor_max_n)
        self.S1 = np.empty((n, S1_SIZE))
        self.ROT = np.empty((n, 4))
        self.DIAG = np.empty((n, DIAG_SIZE))
        self.SAT = np.empty(n, dtype=np.int64)

    def __call__(self, model: SwarmModel, t: float, X: np.ndarray, motor: np.ndarray):
        m = self.model
        eta_d, psi_d = m.references(t)
        a = m.air
        flyable_swarm_control(
            X, eta_d, psi_d, a.mass_kg, a.inertia_kg_m2, a.arm_length_m, a.yaw_coefficient_m,
            self.f_min, self.f_max, m.g, m.K, m.C1, m.d, m.a, m.b, self.chi_floor,
            self.P, self.yaw_weight, self.rate_k, self.rate_max, self.acc_max,
            self.S1, self.ROT, self.DIAG, self.SAT)
        return self.ROT.copy(), Diagnostics(self.S1.copy(), self.ROT.copy(), self.DIAG.copy(),
                                            self.SAT.copy())


def _exact_zoh(model: SwarmModel, t: float, X: np.ndarray, motor: np.ndarray):
    dg = model.exact_diagnostics(t, X)
    return dg.rotor_n, dg
