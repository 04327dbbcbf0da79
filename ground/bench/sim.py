"""``quadswarm bench sim``: sim-seconds per wall-second of the in-process simulations.

Measured in one run on the current machine, so the ratios between rows are meaningful even
when the machine is shared; absolute numbers move with load. Numba compilation is done (or
loaded from its cache) before any timing starts; how long that took is reported
(``warm_up_s``: seconds of compiling after an install or a change of the kernels, well under
one second from numba's cache). Every ratio is the run's loop only (``real_time_factor``:
simulated seconds over the wall time of the integration, outputs and summary excluded).
The exact rows run the compiled integrator (:mod:`ground.sim.ode`); one row runs scipy's
solvers on the same problem (``engine="scipy"``, the run before the compiled integrator),
so the gain is measured in the same run.
"""

from __future__ import annotations

import time

import numpy as np

from ground.bench.steal import cpu_times, steal_percent
from ground.scenario.generated import generate_sphere_scenario
from ground.scenario.loader import load_scenario
from ground.sim.exact import run_exact
from ground.sim.fixed_step import run_fixed_step
from ground.sim.model import SwarmModel
from sitl.model.dynamics import rk4_step


def _warm_up() -> float:
    """Compile (or load from numba's cache) every kernel the benchmark runs; seconds taken."""
    t0 = time.perf_counter()
    s = load_scenario("paper")
    run_exact(s, duration_s=0.01, progress=False)
    run_exact(s, duration_s=0.01, progress=False, engine="scipy")
    run_fixed_step(load_scenario("gentle"), duration_s=0.02, progress=False)
    run_fixed_step(s, duration_s=0.02, progress=False)
    return time.perf_counter() - t0


def _exact_row(label: str, scenario, duration: float, engine: str = "compiled") -> dict:
    r = run_exact(scenario, duration_s=duration, progress=False, engine=engine)
    s = r.summary
    return {
        "case": label, "mode": "exact", "engine": engine, "n_aircraft": s["n_aircraft"],
        "sim_s": s["duration_s"], "wall_s": s["wall_time_s"],
        "sim_s_per_wall_s": s["real_time_factor"],
        "steps": s["integrator"]["steps"],
        "wall_us_per_step": 1e6 * s["wall_time_s"] / max(1, s["integrator"]["steps"]),
    }


def _physics_row(n: int, seconds: float) -> dict:
    """Raw RK4 physics stepping of n aircraft at 1 kHz with held hover thrusts."""
    s = generate_sphere_scenario(n) if n > 6 else load_scenario("paper")
    m = SwarmModel(s, ideal=False)
    ph = m.physics
    X = m.initial_states()
    cmd = np.tile((0.25 * ph.mass * ph.g)[:, None], (1, 4))
    motor = cmd.copy()
    frozen = np.zeros(n, dtype=np.bool_)
    steps = int(seconds * 1000)
    t0 = time.perf_counter()
    for _ in range(steps):
        X, motor = rk4_step(X, motor, cmd, 1e-3, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, ph.tau_m,
                            ph.g, frozen)
    wall = time.perf_counter() - t0
    return {"case": f"RK4 physics 1 kHz, N={n}", "mode": "physics", "n_aircraft": n,
            "sim_s": seconds, "wall_s": wall, "sim_s_per_wall_s": seconds / wall}


def _fixed_row(label: str, scenario, duration: float) -> dict:
    r = run_fixed_step(scenario, duration_s=duration, progress=False)
    s = r.summary
    return {"case": label, "mode": "fixed-step", "n_aircraft": s["n_aircraft"],
            "sim_s": s["duration_s"], "wall_s": s["wall_time_s"],
            "sim_s_per_wall_s": s["real_time_factor"]}


def bench_sim(quick: bool = False) -> dict:
    """Run the benchmark set, print a table, return the rows and the headline ratios."""
    warm = _warm_up()
    ticks0 = cpu_times()
    rows = []
    paper = load_scenario("paper")
    rows.append(_exact_row("paper, exact, full" if not quick else "paper, exact, 5 s",
                           paper, 5.0 if quick else paper.duration_s))
    horizon = 2.0 if quick else 20.0
    rows.append(_exact_row(f"paper, exact, first {horizon:.0f} s, scipy's solver", paper,
                           horizon, engine="scipy"))
    for n in (6, 12, 24):
        s = paper if n == 6 else generate_sphere_scenario(n)
        rows.append(_exact_row(f"exact, first {horizon:.0f} s, N={n}", s, horizon))
    gentle = load_scenario("gentle")
    rows.append(_fixed_row("fixed-step exact ctrl (ZOH 250 Hz), gentle",
                           gentle, 5.0 if quick else 60.0))
    for n in (6, 12, 24):
        rows.append(_physics_row(n, 2.0 if quick else 10.0))
    rows.extend(_extra_rows(quick))
    flyable = next(r for r in rows if r["case"].startswith("fixed-step flyable 250 Hz"))
    headline = {"flyable_paper_real_time_factor": flyable["sim_s_per_wall_s"],
                "exact_paper_real_time_factor": rows[0]["sim_s_per_wall_s"], "warm_up_s": warm,
                "cpu_steal_percent": steal_percent(ticks0, cpu_times())}
    _print(rows)
    print(f"in process, loop only: flyable paper {headline['flyable_paper_real_time_factor']:.1f}x"
          f" real time, exact paper {headline['exact_paper_real_time_factor']:.1f}x; kernels "
          f"ready in {warm:.1f} s (compiled or loaded from numba's cache); CPU steal "
          f"{headline['cpu_steal_percent']:.1f} % (time the hypervisor gave other guests: a "
          f"shared VM's noise)")
    return {"rows": rows, **headline}


def _extra_rows(quick: bool) -> list[dict]:
    """The fixed-step flyable runs: the paper scenario end to end, then N = 6, 12, 24."""
    paper = load_scenario("paper")
    rows = [_fixed_row("fixed-step flyable 250 Hz / RK4 1 kHz, paper, full", paper,
                       10.0 if quick else paper.duration_s)]
    horizon = 5.0 if quick else 60.0
    for n in (6, 12, 24):
        s = paper if n == 6 else generate_sphere_scenario(n)
        rows.append(_fixed_row(f"fixed-step flyable, first {horizon:.0f} s, N={n}", s,
                               horizon))
    return rows


def _print(rows: list[dict]) -> None:
    print(f"{'case':<52} {'N':>3} {'sim s':>8} {'wall s':>8} {'sim s / wall s':>15}")
    for r in rows:
        print(f"{r['case']:<52} {r['n_aircraft']:>3} {r['sim_s']:>8.2f} {r['wall_s']:>8.2f} "
              f"{r['sim_s_per_wall_s']:>15.2f}")
    exact = [r for r in rows if r["mode"] == "exact" and "wall_us_per_step" in r]
    for r in exact:
        print(f"  {r['case']}: {r['steps']} adaptive steps, {r['wall_us_per_step']:.0f} us/step")


__all__ = ["bench_sim"]
