"""``quadswarm bench run``: the distributed swarm's speed, all processes, real MAVLink and
Zenoh, and the full-length check that it equals the in-process run.

Reported per case: simulated seconds per wall second of the lockstep loop (start-up and
shut-down excluded; they are reported separately), the command latency (telemetry arrival
-> command sent, which in lockstep is the critical path of a step), and the CPU seconds of
the ground process and of all airframe processes together (where the time goes).
"""

from __future__ import annotations

import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from ground.launcher import Launcher
from ground.log import Log, read_log
from ground.scenario import load_scenario
from ground.simulate import run_fixed_step


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_case(scenario: str, duration: float | None, out: Path) -> dict:
    s = load_scenario(scenario)
    cpu0 = _children_cpu()
    t0 = time.perf_counter()
    la = Launcher(scenario, s.n_aircraft, out, duration=duration, quiet=True)
    la.start()
    rc = la.wait()
    rep = la.report()
    wall = time.perf_counter() - t0
    cpu = _children_cpu() - cpu0
    if rc:
        raise RuntimeError(f"{scenario}: {rep['reason']}")
    summ = json.loads((out / "summary.json").read_text())
    sim = summ["duration_s"]
    return {
        "case": f"{scenario}, lockstep, N={s.n_aircraft}", "n_aircraft": s.n_aircraft,
        "sim_s": sim, "loop_wall_s": summ["loop_wall_s"], "total_wall_s": wall,
        "sim_s_per_wall_s": sim / summ["loop_wall_s"],
        "latency_median_us": summ["command_latency_us"]["median"],
        "latency_p99_us": summ["command_latency_us"]["p99"],
        "ground_cpu_s": summ["ground_cpu_s"], "airframes_cpu_s": cpu - summ["ground_cpu_s"],
        "zenoh_samples_per_step": summ["zenoh_samples_sent"] / max(1, round(sim * 250)),
    }


def max_difference_to_in_process(out: Path, scenario: str) -> float:
    d = read_log(out / "log.csv")
    r = run_fixed_step(load_scenario(scenario), duration_s=float(d.t[-1]), progress=False)
    ref = Log(r.columns, r.rows, d.n_aircraft)
    return float(np.max(np.linalg.norm(ref.positions() - d.positions(), axis=-1)))


def bench_run(quick: bool = False) -> dict:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        paper_dur = 10.0 if quick else None
        out = Path(tmp) / "paper"
        row = run_case("paper", paper_dur, out)
        row["max_position_difference_to_in_process_m"] = max_difference_to_in_process(
            out, "paper")
        rows.append(row)
        for n in (12, 24):
            rows.append(run_case(f"sphere-{n}", 3.0 if quick else 20.0, Path(tmp) / f"s{n}"))
    print(f"{'case':<32} {'sim s':>7} {'loop s':>7} {'sim/wall':>9} {'lat med':>8} "
          f"{'lat p99':>8} {'ground cpu':>10} {'airframes cpu':>13} {'zenoh/step':>10}")
    for r in rows:
        print(f"{r['case']:<32} {r['sim_s']:>7.1f} {r['loop_wall_s']:>7.1f} "
              f"{r['sim_s_per_wall_s']:>9.2f} {r['latency_median_us']:>7.0f}u "
              f"{r['latency_p99_us']:>7.0f}u {r['ground_cpu_s']:>10.1f} "
              f"{r['airframes_cpu_s']:>13.1f} {r['zenoh_samples_per_step']:>10.1f}")
    print(f"paper: max position difference to the in-process fixed-step run over "
          f"{rows[0]['sim_s']:.0f} s: {rows[0]['max_position_difference_to_in_process_m']:.3g} m")
    return {"rows": rows}
