"""Fixed-step swarm runs (what the SITL does): RK4 physics at ``physics_rate_hz`` with
rotor thrusts held between controller updates at ``control_rate_hz``.

The exact and flyable controllers run in one compiled kernel (:func:`fixed_step_chunk`)
about a second of simulated time per call; a Python controller (a callable) runs in a
Python loop around the same physics step and the same statistics
(:mod:`ground.sim.metrics`).

``link="attitude"`` (docs/attitude-link.md) flies the swarm the way ``quadswarm run --link
attitude`` does: each control step the flyable controller's stage 1 gives every aircraft's
attitude setpoint (alpha_q, normalised thrust, yaw-rate feed-forward), rounded and decoded
as SET_ATTITUDE_TARGET is on the wire, and the vehicle's onboard autopilot
(``sitl.autopilot.autopilot_step``, AP_ATTITUDE, its default gains, one integrator state
per aircraft reset at t = 0) turns it into rotor thrusts on the step's true state
(:func:`fixed_step_chunk_attitude`). ``link="rotors"`` (default) is the rotor-thrust link.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numba import njit

from ground.control.exact import (
    D_ATT_ERR,
    DIAG_SIZE,
    S1_ACTIVE,
    S1_CHI_MIN,
    S1_GUARD,
    S1_SIZE,
    lyapunov_V2,
)
from ground.control.flyable import FlyableGains
from ground.control.params import ControlParams
from ground.control.swarm import (
    AT_Q,
    AT_SIZE,
    AT_THRUST,
    AT_YAWRATE,
    swarm_attitude,
    swarm_control,
    wire_setpoint,
)
from ground.output.log import log_columns
from ground.scenario.checks import run_duration_s
from ground.sim.metrics import (
    ST_CRASH,
    body_rate_norms,
    fold_separation,
    fold_step,
    new_stats,
    run_summary,
    switch_steps,
)
from ground.sim.model import Diagnostics, Physics, SimResult, SwarmModel, swarm_references
from ground.sim.progress import Progress
from sitl.autopilot import (
    AP_ATTITUDE,
    PHYS_SIZE,
    SAT_CLAMP,
    SAT_COLLECTIVE,
    SAT_ROLL_PITCH,
    SAT_YAW,
    SP_Q,
    SP_SIZE,
    SP_THRUST,
    SP_YAWRATE,
    autopilot_step,
    default_gains,
    new_state,
)
from sitl.autopilot.gains import G_ATT_P, G_YAW_WEIGHT
from sitl.model.dynamics import rk4_step
from sitl.model.state import RATE, STATE_SIZE, VEL, Z

_JIT = {"cache": True}

LINKS = ("rotors", "attitude")
#: the allocation's SAT_* bits of the autopilot's flags
ALLOCATION_FLAGS = SAT_COLLECTIVE | SAT_ROLL_PITCH | SAT_YAW | SAT_CLAMP


class ChunkLog(NamedTuple):
    """What :func:`fixed_step_chunk` records: every ``out_every``-th step's state and
    controller diagnostics (the log rows), and V2 of every step."""

    X: np.ndarray  # (n_out, N, 13)
    S1: np.ndarray  # (n_out, N, S1_SIZE)
    ROT: np.ndarray  # (n_out, N, 4) applied rotor thrusts
    DIAG: np.ndarray  # (n_out, N, DIAG_SIZE)
    SAT: np.ndarray  # (n_out, N) int64
    V2: np.ndarray  # (M,)


def _chunk_log(m_steps: int, out_every: int, n: int) -> ChunkLog:
    n_out = (m_steps + out_every - 1) // out_every
    return ChunkLog(np.empty((n_out, n, STATE_SIZE)), np.empty((n_out, n, S1_SIZE)),
                    np.empty((n_out, n, 4)), np.empty((n_out, n, DIAG_SIZE)),
                    np.zeros((n_out, n), dtype=np.int64), np.empty(m_steps))


@njit(**_JIT)
def fixed_step_chunk(
    X: np.ndarray, motor: np.ndarray, frozen: np.ndarray, t0: float, dt_ctrl: float,
    ratio: int, centre: np.ndarray, yaw: np.ndarray, offsets: np.ndarray,
    cp: ControlParams, ph: Physics, out_every: int, log: ChunkLog,
    stats: np.ndarray, sep: np.ndarray,
) -> int:
    """Advance the swarm over M = len(centre) control steps in machine code.

    Step k: controller ``cp`` at t0 + k dt_ctrl on the current state, commands clamped to
    the rotor range and held over ``ratio`` RK4 physics steps; ground contact freezes an
    aircraft. centre (M,5,3) and yaw (M,3) are the reference derivatives at the control
    times. Every ``out_every``-th step (from step 0) is recorded in ``log``; every step is
    folded into the per-aircraft ``stats`` (:func:`ground.sim.metrics.fold_step`, plus the
    crash time) and the smallest pairwise distance ``sep`` = [d, i, j, t]. Lagged motors
    start at the first command (t0 = 0). Returns -1, or the step index after which the
    state became non-finite.
    """
    n = X.shape[0]
    m_steps = centre.shape[0]
    S1 = np.empty((n, S1_SIZE))
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, DIAG_SIZE))
    SAT = np.zeros(n, dtype=np.int64)
    applied = np.empty((n, 4))
    rows = np.arange(n)
    dt = dt_ctrl / ratio
    for k in range(m_steps):
        t = t0 + k * dt_ctrl
        eta_d, psi_d = swarm_references(centre[k], offsets, yaw[k])
        swarm_control(X, eta_d, psi_d, cp, S1, ROT, DIAG, SAT)
        for i in range(n):
            for c in range(4):
                v = ROT[i, c]
                if frozen[i]:
                    v = 0.0
                ROT[i, c] = min(ph.rotor_hi[i], max(ph.rotor_lo[i], v))
        log.V2[k] = lyapunov_V2(S1, DIAG)
        if k == 0 and t0 == 0.0:
            for i in range(n):
                motor[i] = ROT[i]
        for i in range(n):
            for c in range(4):
                applied[i, c] = ROT[i, c] if ph.tau_m[i] <= 0.0 else motor[i, c]
        fold_separation(sep, t, X)
        fold_step(stats, rows, t, body_rate_norms(X), applied, SAT, S1[:, S1_GUARD],
                  S1[:, S1_ACTIVE], S1[:, S1_CHI_MIN], DIAG[:, D_ATT_ERR])
        if k % out_every == 0:
            j = k // out_every
            log.X[j] = X
            log.S1[j] = S1
            log.ROT[j] = applied
            log.DIAG[j] = DIAG
            log.SAT[j] = SAT
        for _ in range(ratio):
            X_new, motor_new = rk4_step(X, motor, ROT, dt, ph.mass, ph.J, ph.Jinv, ph.L, ph.E,
                                        ph.tau_m, ph.g, frozen)
            X[:] = X_new
            motor[:] = motor_new
        for i in range(n):
            if not frozen[i] and X[i, Z] <= 0.0:
                frozen[i] = True
                X[i, Z] = 0.0
                X[i, VEL] = 0.0
                X[i, RATE] = 0.0
                stats[i, ST_CRASH] = t + dt_ctrl
            for c in range(STATE_SIZE):
                if not math.isfinite(X[i, c]):
                    return k
    return -1


@njit(**_JIT)
def fixed_step_chunk_attitude(
    X: np.ndarray, motor: np.ndarray, frozen: np.ndarray, t0: float, dt_ctrl: float,
    ratio: int, centre: np.ndarray, yaw: np.ndarray, offsets: np.ndarray,
    cp: ControlParams, ph: Physics, G: np.ndarray, INTEG: np.ndarray, PHYS: np.ndarray,
    LEAD: np.ndarray, out_every: int, log: ChunkLog, stats: np.ndarray, sep: np.ndarray,
) -> int:
    """:func:`fixed_step_chunk` with the attitude link: step k's stage 1 (flyable
    parameters ``cp``) gives each aircraft's attitude setpoint, rounded for the wire
    (:func:`ground.control.swarm.wire_setpoint`); the onboard autopilot (gains ``G``,
    integrator rows ``INTEG`` (N, INTEG_SIZE) in/out, ``PHYS`` (N, PHYS_SIZE); attitude
    leads ``LEAD`` (N, 3), :func:`attitude_lead`) computes the
    rotor thrusts from the step's state, held over ``ratio`` physics steps as the vehicle
    holds them. The SAT statistics and log column hold the allocation's SAT_* flags of the
    autopilot (its rate-limit and setpoint flags are not rotor saturation)."""
    n = X.shape[0]
    m_steps = centre.shape[0]
    S1 = np.empty((n, S1_SIZE))
    AT = np.empty((n, AT_SIZE))
    AW = np.empty(AT_SIZE)
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, DIAG_SIZE))
    SAT = np.zeros(n, dtype=np.int64)
    sp = np.full(SP_SIZE, np.nan)
    rot = np.empty(4)
    applied = np.empty((n, 4))
    rows = np.arange(n)
    dt = dt_ctrl / ratio
    for k in range(m_steps):
        t = t0 + k * dt_ctrl
        eta_d, psi_d = swarm_references(centre[k], offsets, yaw[k])
        swarm_attitude(X, eta_d, psi_d, cp, LEAD, S1, AT, DIAG)
        for i in range(n):
            wire_setpoint(AT[i], AW)
            for c in range(4):
                sp[SP_Q + c] = AW[AT_Q + c]
            sp[SP_THRUST] = AW[AT_THRUST]
            sp[SP_YAWRATE] = AW[AT_YAWRATE]
            flags = autopilot_step(X[i], AP_ATTITUDE, sp, G, INTEG[i], dt_ctrl, PHYS[i],
                                   ph.J[i], rot)
            SAT[i] = flags & ALLOCATION_FLAGS  # rotor saturation, as the rotor link counts
            for c in range(4):
                v = rot[c]
                if frozen[i]:
                    v = 0.0
                ROT[i, c] = min(ph.rotor_hi[i], max(ph.rotor_lo[i], v))
        log.V2[k] = lyapunov_V2(S1, DIAG)
        if k == 0 and t0 == 0.0:
            for i in range(n):
                motor[i] = ROT[i]
        for i in range(n):
            for c in range(4):
                applied[i, c] = ROT[i, c] if ph.tau_m[i] <= 0.0 else motor[i, c]
        fold_separation(sep, t, X)
        fold_step(stats, rows, t, body_rate_norms(X), applied, SAT, S1[:, S1_GUARD],
                  S1[:, S1_ACTIVE], S1[:, S1_CHI_MIN], DIAG[:, D_ATT_ERR])
        if k % out_every == 0:
            j = k // out_every
            log.X[j] = X
            log.S1[j] = S1
            log.ROT[j] = applied
            log.DIAG[j] = DIAG
            log.SAT[j] = SAT
        for _ in range(ratio):
            X_new, motor_new = rk4_step(X, motor, ROT, dt, ph.mass, ph.J, ph.Jinv, ph.L, ph.E,
                                        ph.tau_m, ph.g, frozen)
            X[:] = X_new
            motor[:] = motor_new
        for i in range(n):
            if not frozen[i] and X[i, Z] <= 0.0:
                frozen[i] = True
                X[i, Z] = 0.0
                X[i, VEL] = 0.0
                X[i, RATE] = 0.0
                stats[i, ST_CRASH] = t + dt_ctrl
            for c in range(STATE_SIZE):
                if not math.isfinite(X[i, c]):
                    return k
    return -1


def attitude_lead(G: np.ndarray, on: bool = True) -> np.ndarray:
    """The attitude lead (3,) [s] for an autopilot of gains ``G``:
    ``1 / (MC_ROLL_P, MC_PITCH_P, MC_YAW_P MC_YAW_WEIGHT)`` (zeros when ``on`` is False:
    alpha_q is sent as it is; :func:`ground.control.swarm.attitude_setpoint`)."""
    if not on:
        return np.zeros(3)
    P = G[G_ATT_P:G_ATT_P + 3]
    return np.array([1.0 / P[0], 1.0 / P[1], 1.0 / (P[2] * G[G_YAW_WEIGHT])])


def autopilot_physics(model: SwarmModel, cp: ControlParams) -> np.ndarray:
    """(N, PHYS_SIZE): each airframe as its vehicle's autopilot sees it (mass, g, L, E and
    the allocation's rotor range: the realistic rotors' [f_min, f_max], [-f_max, f_max] for
    ideal (reversible) ones, as ``sitl.vehicle.physics`` packs it)."""
    n = model.n
    ph = model.physics
    out = np.empty((n, PHYS_SIZE))
    for i in range(n):
        f_max = float(cp.f_max[i])
        lo = float(ph.rotor_lo[i]) if math.isfinite(ph.rotor_lo[i]) else -f_max
        out[i] = [ph.mass[i], ph.g, ph.L[i], ph.E[i], lo, f_max]
    return out


class FlyableController:
    """The flyable controller of :mod:`ground.control.flyable` bound to a swarm model: a
    callable ``(model, t, X, motor) -> (rotor thrusts (N,4), Diagnostics)``."""

    def __init__(self, model: SwarmModel, gains: FlyableGains) -> None:
        self.model = model
        self.gains = gains
        self.params = model.control_params("flyable", gains)
        n = model.n
        self.S1 = np.empty((n, S1_SIZE))
        self.ROT = np.empty((n, 4))
        self.DIAG = np.empty((n, DIAG_SIZE))
        self.SAT = np.empty(n, dtype=np.int64)

    def __call__(self, model: SwarmModel, t: float, X: np.ndarray, motor: np.ndarray):
        eta_d, psi_d = self.model.references(t)
        swarm_control(X, eta_d, psi_d, self.params, self.S1, self.ROT, self.DIAG, self.SAT)
        return self.ROT.copy(), Diagnostics(self.S1.copy(), self.ROT.copy(), self.DIAG.copy(),
                                            self.SAT.copy())


def _col(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def run_fixed_step(
    scenario, *, duration_s: float | None = None, controller: str | Callable | None = None,
    progress: bool | None = None, ideal: bool | None = None,
    flyable_gains: FlyableGains | None = None, link: str = "rotors",
    autopilot_gains: np.ndarray | None = None, lead: bool = True,
) -> SimResult:
    """Fixed-step run: RK4 physics, rotor thrusts held between control updates.

    ``controller`` is "exact" (the exact design, zero-order hold), "flyable"
    (:mod:`ground.control.flyable`), or a callable ``(model, t, X, motor) -> (rotor_cmd (N,4),
    Diagnostics)``; default: the scenario's ``controller``. Rotor commands are clamped to
    each airframe's rotor range; the thrusts actually produced are logged. Statistics per
    aircraft (:mod:`ground.sim.metrics`): saturated control steps and the last one, guard
    activations, the largest body rate, the first time the attitude error came under 5
    degrees, repulsion activity.

    ``link``: "rotors" (the controller's rotor thrusts) or "attitude" (the flyable
    controller's stage 1 -> SET_ATTITUDE_TARGET -> the onboard autopilot, module docstring;
    ``autopilot_gains``: its G vector, default ``sitl.autopilot.default_gains()``;
    ``lead``: carry the roll/pitch feed-forward in the attitude, :func:`attitude_lead`). The
    attitude link needs the flyable controller and a control period of at least 1 ms (a
    setpoint answers the step whose time_boot_ms it carries).
    """
    if link not in LINKS:
        raise ValueError(f"link must be one of {LINKS}, got {link!r}")
    if link == "attitude":
        why = attitude_link_refusal(scenario, controller)
        if why is not None:
            raise ValueError(why)
    T = run_duration_s(scenario, duration_s)  # refused before any work
    model = SwarmModel(scenario, ideal=ideal)
    ratio = int(round(scenario.physics_rate_hz / scenario.control_rate_hz))
    n_ctrl = int(round(T * scenario.control_rate_hz))
    out_every = max(1, int(round(scenario.control_rate_hz / scenario.output_rate_hz)))
    name = controller if isinstance(controller, str) else (
        "custom" if controller is not None else scenario.controller)
    n = model.n
    X = model.initial_states()
    motor = np.zeros((n, 4))
    frozen = np.zeros(n, dtype=np.bool_)
    cols = log_columns(n, tuple(f"a{k}_{f}" for k in range(1, n + 1) for f in ("sat", "guard")))
    rows: list[np.ndarray] = []
    step_t: list[float] = []
    step_V2: list[float] = []
    stats = new_stats(n)
    sep = np.array([math.inf, -1.0, -1.0, 0.0])
    bar = Progress(T, f"fixed-step {name} {scenario.name}", progress)
    wall0 = time.perf_counter()
    if name in ("exact", "flyable"):
        cp = model.control_params(name, flyable_gains or FlyableGains())
        onboard = None
        if link == "attitude":
            G = default_gains() if autopilot_gains is None else np.asarray(
                autopilot_gains, dtype=float)
            onboard = (G, np.array([new_state() for _ in range(n)]),
                       autopilot_physics(model, cp), np.tile(attitude_lead(G, lead), (n, 1)))
        _run_compiled(model, cp, X, motor, frozen, n_ctrl, ratio, out_every, stats, sep,
                      rows, step_t, step_V2, bar, onboard)
    else:
        _run_python(model, controller, X, motor, frozen, n_ctrl, ratio, out_every, stats,
                    sep, rows, step_t, step_V2, bar)
    bar.close()
    wall = time.perf_counter() - wall0
    st = np.array(step_t)
    crossing = switch_steps(st, model.reference.breakpoints)
    down = np.nonzero(np.isfinite(stats[:, ST_CRASH]))[0]
    crash = ({"time_s": float(stats[down, ST_CRASH].min()),
              "aircraft": [int(i) + 1 for i in down]} if len(down) else None)
    summary = run_summary(
        model, "fixed-step", np.array(rows), cols, wall, T, stats, step_t=st,
        step_V2=np.array(step_V2), jumps=crossing, controller=name, crash=crash,
        physics_rate_hz=scenario.physics_rate_hz, control_rate_hz=scenario.control_rate_hz,
        integrator={"method": "RK4", "step_s": 1.0 / scenario.physics_rate_hz},
        sep=(float(sep[0]), int(sep[1]), int(sep[2]), float(sep[3])))
    if link == "attitude":  # only then: the rotor link's summary stays byte for byte
        summary["link"] = "attitude"
        summary["attitude_lead"] = bool(lead)
    return SimResult(scenario.name, "fixed-step", cols, np.array(rows), summary,
                     np.array(step_t), np.array(step_V2))


def attitude_link_refusal(scenario, controller=None) -> str | None:
    """Why ``scenario`` cannot be flown over the attitude link (None: it can)."""
    name = controller if controller is not None else scenario.controller
    if name != "flyable":
        return (f"--link attitude flies the flyable controller's stage 1 through the onboard "
                f"autopilot; controller {name!r} cannot be")
    if scenario.control_rate_hz > 1000.0:
        return (f"--link attitude needs a control period >= 1 ms (a setpoint answers the "
                f"step of its time_boot_ms); control rate {scenario.control_rate_hz:g} Hz")
    return None


def _run_compiled(model: SwarmModel, cp: ControlParams, X, motor, frozen, n_ctrl: int,
                  ratio: int, out_every: int, stats, sep, rows, step_t, step_V2, bar,
                  onboard: tuple | None = None) -> None:
    """The exact or flyable controller: :func:`fixed_step_chunk` about 1 s at a time;
    ``onboard`` (G, INTEG, PHYS, LEAD): the attitude link (:func:`fixed_step_chunk_attitude`)."""
    sc = model.scenario
    n = model.n
    offsets = np.ascontiguousarray(model.reference.offsets_m, dtype=float)
    ref = model.reference
    chunk = out_every * max(1, int(round(sc.output_rate_hz)))  # ~1 s per call
    k = 0
    while k <= n_ctrl:
        m_steps = min(chunk, n_ctrl + 1 - k)
        ts = (k + np.arange(m_steps)) / sc.control_rate_hz
        centre = np.array([ref.centre.derivatives(t) for t in ts])
        yaw = np.array([ref.yaw.derivatives(t) for t in ts])
        log = _chunk_log(m_steps, out_every, n)
        if onboard is None:
            bad = fixed_step_chunk(X, motor, frozen, float(ts[0]), 1.0 / sc.control_rate_hz,
                                   ratio, centre, yaw, offsets, cp, model.physics, out_every,
                                   log, stats, sep)
        else:
            G, INTEG, PHYS, LEAD = onboard
            bad = fixed_step_chunk_attitude(
                X, motor, frozen, float(ts[0]), 1.0 / sc.control_rate_hz, ratio, centre, yaw,
                offsets, cp, model.physics, G, INTEG, PHYS, LEAD, out_every, log, stats, sep)
        for j in range(log.X.shape[0]):
            rows.append(model.log_row(
                float(ts[j * out_every]), log.X[j],
                Diagnostics(log.S1[j], log.ROT[j], log.DIAG[j]),
                extra=np.stack([log.SAT[j], log.S1[j, :, S1_GUARD]], axis=1)))
        step_t.extend(ts.tolist())
        step_V2.extend(log.V2.tolist())
        if bad >= 0:
            raise RuntimeError(f"fixed-step state became non-finite at t={ts[bad]:.4f} s")
        k += m_steps
        bar.update(float(ts[-1]))


def _run_python(model: SwarmModel, ctrl: Callable, X, motor, frozen, n_ctrl: int, ratio: int,
                out_every: int, stats, sep, rows, step_t, step_V2, bar) -> None:
    """A Python controller: the kernel's loop in Python, with the same physics step and
    the same statistics."""
    sc = model.scenario
    ph = model.physics
    n = model.n
    every = np.arange(n, dtype=np.int64)
    dt_ctrl = 1.0 / sc.control_rate_hz
    dt = 1.0 / sc.physics_rate_hz
    for k in range(n_ctrl + 1):
        t = k / sc.control_rate_hz
        cmd, dg = ctrl(model, t, X, motor)
        cmd = np.clip(cmd, ph.rotor_lo[:, None], ph.rotor_hi[:, None])
        cmd[frozen] = 0.0
        if not np.all(np.isfinite(cmd)):
            raise RuntimeError(f"controller produced non-finite rotor thrusts at t={t:.4f} s")
        applied = np.where(ph.tau_m[:, None] > 0, motor, cmd) if k else cmd
        sat = dg.SAT if dg.SAT is not None else np.zeros(n, dtype=np.int64)
        fold_separation(sep, t, X)
        fold_step(stats, every, t, body_rate_norms(X), _col(applied), sat.astype(np.int64),
                  _col(dg.S1[:, S1_GUARD]), _col(dg.S1[:, S1_ACTIVE]),
                  _col(dg.S1[:, S1_CHI_MIN]), _col(dg.DIAG[:, D_ATT_ERR]))
        step_t.append(t)
        step_V2.append(lyapunov_V2(dg.S1, dg.DIAG))
        if k % out_every == 0:
            rows.append(model.log_row(t, X, Diagnostics(dg.S1, applied, dg.DIAG),
                                      extra=np.stack([sat, dg.S1[:, S1_GUARD]], axis=1)))
        if k == n_ctrl:
            break
        for _ in range(ratio):
            X, motor = rk4_step(X, motor, cmd, dt, ph.mass, ph.J, ph.Jinv, ph.L, ph.E,
                                ph.tau_m, ph.g, frozen)
        down = (X[:, Z] <= 0.0) & ~frozen
        if np.any(down):
            frozen |= down
            X[down, Z] = 0.0
            X[down, VEL] = 0.0
            X[down, RATE] = 0.0
            stats[down, ST_CRASH] = t + dt_ctrl
        if not np.all(np.isfinite(X)):
            raise RuntimeError(f"fixed-step state became non-finite at t={t:.4f} s")
        bar.update(t)
