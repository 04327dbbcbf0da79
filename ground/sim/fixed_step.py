"""Fixed-step swarm runs (what the SITL does): RK4 physics at ``physics_rate_hz`` with
rotor thrusts held between controller updates at ``control_rate_hz``.

The exact and flyable controllers run in one compiled kernel (:func:`fixed_step_block`)
with everything a control step does: the references (:mod:`ground.sim.reference_kernel`),
the controller, the rotor commands held over the physics sub-steps, the statistics and the
log rows (:mod:`ground.sim.log_kernel`), about 16 s of simulated time per call. A Python
controller (a callable) runs in a Python loop around the same physics step and the same
statistics (:mod:`ground.sim.metrics`).

``link="attitude"`` (docs/attitude-link.md) flies the swarm the way ``quadswarm run --link
attitude`` does: each control step the flyable controller's stage 1 gives every aircraft's
attitude setpoint (alpha_q, normalised thrust, yaw-rate feed-forward), rounded and decoded
as SET_ATTITUDE_TARGET is on the wire, and the vehicle's onboard autopilot
(``sitl.autopilot.autopilot_step``, AP_ATTITUDE, its default gains, one integrator state
per aircraft reset at t = 0) turns it into rotor thrusts on the step's true state
(:func:`fixed_step_block` with ``attitude``). ``link="rotors"`` (default) is the
rotor-thrust link.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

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
from ground.sim.log_kernel import log_row_into, row_size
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
from ground.sim.physics import rk4_steps
from ground.sim.progress import Progress
from ground.sim.reference_kernel import compile_reference, reference_table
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


@njit(**_JIT)
def fixed_step_block(
    X: np.ndarray, motor: np.ndarray, frozen: np.ndarray, k0: int, rate_hz: float,
    chunk: int, ratio: int, centre: np.ndarray, yaw: np.ndarray, offsets: np.ndarray,
    cp: ControlParams, ph: Physics, attitude: bool, G: np.ndarray, INTEG: np.ndarray,
    PHYS: np.ndarray, LEAD: np.ndarray, out_every: int, rows: np.ndarray,
    step_V2: np.ndarray, stats: np.ndarray, sep: np.ndarray,
) -> int:
    """Advance the swarm over the control steps K = k0 .. k0 + M - 1 (M = len(centre)) in
    machine code: references, controller, held rotor commands, physics, statistics, log.

    Step K: the controller ``cp`` on the current state with the reference jets centre[K -
    k0] (5, 3) and yaw[K - k0] (3,) at K / rate_hz; commands clamped to the rotor range and
    held over ``ratio`` RK4 physics steps (:func:`ground.sim.physics.rk4_steps`, (1)-(3)); ground
    contact freezes an aircraft. With ``attitude`` (the attitude link, module docstring)
    stage 1 (flyable parameters ``cp``) gives each aircraft's attitude setpoint, rounded for
    the wire (:func:`ground.control.swarm.wire_setpoint`), and the onboard autopilot (gains
    ``G``, integrator rows ``INTEG`` (N, INTEG_SIZE) in/out, ``PHYS`` (N, PHYS_SIZE),
    attitude leads ``LEAD`` (N, 3), :func:`attitude_lead`) computes the rotor thrusts from
    the step's state; its SAT statistics and log column hold the allocation's SAT_* flags.

    V2 (60) of step K goes to step_V2[K]; every ``out_every``-th step's log row (with the
    a{k}_sat and a{k}_guard columns) to rows[K // out_every]; every step is folded into the
    per-aircraft ``stats`` (:func:`ground.sim.metrics.fold_step`, plus the crash time) and
    the smallest pairwise distance ``sep`` = [d, i, j, t]. The statistics' clock is the one
    the run has always had, t0 + k / rate_hz counted from the start of each ``chunk`` of
    steps (t0 = its first step's K / rate_hz), so results do not depend on how the run is
    split into calls. Lagged motors start at the first command (K = 0). Returns -1, or the
    K after which the state became non-finite.
    """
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
    buf = np.empty((9, STATE_SIZE))
    mbuf = np.empty((9, 4))
    rows_n = np.arange(n)
    dt_ctrl = 1.0 / rate_hz
    dt = dt_ctrl / ratio
    for j in range(m_steps):
        K = k0 + j
        c0 = (K // chunk) * chunk
        t = c0 / rate_hz + (K - c0) * dt_ctrl
        eta_d, psi_d = swarm_references(centre[j], offsets, yaw[j])
        if attitude:
            swarm_attitude(X, eta_d, psi_d, cp, LEAD, S1, AT, DIAG)
            for i in range(n):
                wire_setpoint(AT[i], AW)
                for c in range(4):
                    sp[SP_Q + c] = AW[AT_Q + c]
                sp[SP_THRUST] = AW[AT_THRUST]
                sp[SP_YAWRATE] = AW[AT_YAWRATE]
                flags = autopilot_step(X[i], AP_ATTITUDE, sp, G, INTEG[i], dt_ctrl, PHYS[i],
                                       ph.J[i], rot)
                SAT[i] = flags & ALLOCATION_FLAGS  # rotor saturation, as the rotor link
                for c in range(4):
                    ROT[i, c] = rot[c]
        else:
            swarm_control(X, eta_d, psi_d, cp, S1, ROT, DIAG, SAT)
        for i in range(n):
            for c in range(4):
                v = ROT[i, c]
                if frozen[i]:
                    v = 0.0
                ROT[i, c] = min(ph.rotor_hi[i], max(ph.rotor_lo[i], v))
        step_V2[K] = lyapunov_V2(S1, DIAG)
        if K == 0:
            for i in range(n):
                motor[i] = ROT[i]
        for i in range(n):
            for c in range(4):
                applied[i, c] = ROT[i, c] if ph.tau_m[i] <= 0.0 else motor[i, c]
        fold_separation(sep, t, X)
        fold_step(stats, rows_n, t, body_rate_norms(X), applied, SAT, S1[:, S1_GUARD],
                  S1[:, S1_ACTIVE], S1[:, S1_CHI_MIN], DIAG[:, D_ATT_ERR])
        if K % out_every == 0:
            log_row_into(K / rate_hz, X, S1, applied, DIAG, centre[j, 0], offsets,
                         yaw[j, 0], SAT, True, rows[K // out_every])
        # ratio rk4_step calls, bit for bit, without their temporaries
        rk4_steps(X, motor, ROT, dt, ratio, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, ph.tau_m,
                  ph.g, frozen, buf, mbuf)
        for i in range(n):
            if not frozen[i] and X[i, Z] <= 0.0:
                frozen[i] = True
                X[i, Z] = 0.0
                X[i, VEL] = 0.0
                X[i, RATE] = 0.0
                stats[i, ST_CRASH] = t + dt_ctrl
            for c in range(STATE_SIZE):
                if not math.isfinite(X[i, c]):
                    return K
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
        R, st, sv = _run_compiled(model, cp, X, motor, frozen, n_ctrl, ratio, out_every,
                                  stats, sep, bar, onboard)
    else:
        _run_python(model, controller, X, motor, frozen, n_ctrl, ratio, out_every, stats,
                    sep, rows, step_t, step_V2, bar)
        R, st, sv = np.array(rows), np.array(step_t), np.array(step_V2)
    bar.close()
    wall = time.perf_counter() - wall0
    crossing = switch_steps(st, model.reference.breakpoints)
    down = np.nonzero(np.isfinite(stats[:, ST_CRASH]))[0]
    crash = ({"time_s": float(stats[down, ST_CRASH].min()),
              "aircraft": [int(i) + 1 for i in down]} if len(down) else None)
    summary = run_summary(
        model, "fixed-step", R, cols, wall, T, stats, step_t=st,
        step_V2=sv, jumps=crossing, controller=name, crash=crash,
        physics_rate_hz=scenario.physics_rate_hz, control_rate_hz=scenario.control_rate_hz,
        integrator={"method": "RK4", "step_s": 1.0 / scenario.physics_rate_hz},
        sep=(float(sep[0]), int(sep[1]), int(sep[2]), float(sep[3])))
    if link == "attitude":  # only then: the rotor link's summary stays byte for byte
        summary["link"] = "attitude"
        summary["attitude_lead"] = bool(lead)
    return SimResult(scenario.name, "fixed-step", cols, R, summary, st, sv)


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


#: control steps per compiled call (a multiple of every chunk): the progress bar's grain
BLOCK_STEPS = 4096


def _run_compiled(model: SwarmModel, cp: ControlParams, X, motor, frozen, n_ctrl: int,
                  ratio: int, out_every: int, stats, sep, bar,
                  onboard: tuple | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact or flyable controller: :func:`fixed_step_block` over blocks of about
    :data:`BLOCK_STEPS` steps (references from :func:`reference_table`, or from the Python
    objects for a trajectory class it does not know); ``onboard`` (G, INTEG, PHYS, LEAD): the
    attitude link. Returns the log rows, the step times and V2 of every step."""
    sc = model.scenario
    n = model.n
    rate = float(sc.control_rate_hz)
    ref = model.reference
    offsets = np.ascontiguousarray(ref.offsets_m, dtype=float)
    cr = compile_reference(ref)
    # the statistics' clock restarts every chunk of steps (fixed_step_block); ~1 s
    chunk = out_every * max(1, int(round(sc.output_rate_hz)))
    block = max(1, BLOCK_STEPS // chunk) * chunk
    rows = np.zeros((n_ctrl // out_every + 1, row_size(n, True)))
    step_V2 = np.empty(n_ctrl + 1)
    step_t = np.arange(n_ctrl + 1) / rate
    if onboard is None:
        attitude = False
        G, INTEG, PHYS, LEAD = np.zeros(1), np.zeros((n, 1)), np.zeros((n, 1)), np.zeros((n, 3))
    else:
        attitude = True
        G, INTEG, PHYS, LEAD = onboard
    k = 0
    while k <= n_ctrl:
        m_steps = min(block, n_ctrl + 1 - k)
        if cr is not None:
            centre, yaw = reference_table(cr, k, m_steps, rate)
        else:
            ts = step_t[k:k + m_steps]
            centre = np.array([ref.centre.derivatives(t) for t in ts])
            yaw = np.array([ref.yaw.derivatives(t) for t in ts])
        bad = fixed_step_block(X, motor, frozen, k, rate, chunk, ratio, centre, yaw, offsets,
                               cp, model.physics, attitude, G, INTEG, PHYS, LEAD, out_every,
                               rows, step_V2, stats, sep)
        if bad >= 0:
            raise RuntimeError(f"fixed-step state became non-finite at t={step_t[bad]:.4f} s")
        k += m_steps
        bar.update(float(step_t[k - 1]))
    return rows, step_t, step_V2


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
