"""Studies users run on the flyable controller: seed sweeps and graceful-degradation runs.

``sweep``: the scenario with random initial attitudes (tilt up to ``max_tilt_deg`` about a
random horizontal axis, any yaw) and uniform position jitter of +-``jitter_m`` per axis,
one fixed-step run per seed, one table of per-seed results and the worst case.

``degrade``: the scenario at lower control rates and weaker rotors, each run reported with
the first place it breaks the flyable acceptance (collision, crash, non-finite state,
saturation after the initial recovery, body rate over the limit, final error too large).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ground.scenario.checks import check_scenario
from ground.scenario.loader import with_overrides
from ground.scenario.model import Scenario
from ground.sim.fixed_step import run_fixed_step
from sitl.model.quaternion import euler_from_quat, quat_multiply

RECOVERY_S = 3.0  # saturation is expected only while recovering from the initial attitude
RECOVERY_AIRCRAFT1_S = 2.0  # the paper's aircraft 1 starts at (120, -120, 30) deg
RATE_LIMIT_RAD_S = 20.0
FINAL_ERROR_M = 1e-3
FINAL_YAW_RAD = 1e-3


def randomized(scenario: Scenario, seed: int, *, max_tilt_deg: float = 120.0,
               jitter_m: float = 2.0) -> Scenario:
    """The scenario with seeded random initial attitudes and positions (module docstring)."""
    rng = np.random.default_rng(seed)
    initial = []
    for s0 in scenario.initial:
        yaw = rng.uniform(-math.pi, math.pi)
        tilt = math.radians(rng.uniform(0.0, max_tilt_deg))
        axis = rng.uniform(0.0, 2.0 * math.pi)
        q_yaw = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        q_tilt = np.array([math.cos(tilt / 2), math.sin(tilt / 2) * math.cos(axis),
                           math.sin(tilt / 2) * math.sin(axis), 0.0])
        q = quat_multiply(q_yaw, q_tilt)
        pos = np.asarray(s0.position_m, float) + rng.uniform(-jitter_m, jitter_m, 3)
        initial.append(dataclasses.replace(
            s0, position_m=pos, quaternion=q, euler_rad=euler_from_quat(q)))
    out = with_overrides(scenario, initial=tuple(initial), name=f"{scenario.name}-seed{seed}")
    check_scenario(out)
    return out


def evaluate(summary: dict) -> dict:
    """The flyable acceptance checks of one run, with where the run breaks them."""
    sat_late = [t for t in summary.get("saturation_last_s", []) if t is not None
                and t > RECOVERY_S]
    breaks = []
    if summary.get("error"):
        breaks.append(summary["error"])
    if summary.get("crash"):
        breaks.append(f"crash at t={summary['crash']['time_s']:.2f} s")
    if summary.get("collision"):
        breaks.append(f"collision (min separation {summary['min_separation_m']:.3f} m at "
                      f"t={summary['min_separation_time_s']:.2f} s)")
    if sat_late:
        breaks.append(f"rotor saturation until t={max(sat_late):.2f} s")
    rate = max(summary.get("max_body_rate_rad_s", [0.0]))
    if rate > RATE_LIMIT_RAD_S:
        breaks.append(f"body rate {rate:.1f} rad/s > {RATE_LIMIT_RAD_S:.0f}")
    under = summary.get("attitude_under_5deg_s") or [None]
    if under[0] is None or under[0] > RECOVERY_AIRCRAFT1_S:
        breaks.append("aircraft 1 attitude error not under 5 deg within "
                      f"{RECOVERY_AIRCRAFT1_S:g} s ({_fmt(under[0])} s)")
    err = max(summary.get("final_position_error_m", [math.inf]))
    yaw = max(summary.get("final_yaw_error_rad", [math.inf]))
    if not err < FINAL_ERROR_M or not yaw < FINAL_YAW_RAD:
        breaks.append(f"final errors {err:.3g} m / {yaw:.3g} rad")
    return {"passes": not breaks, "breaks": "; ".join(breaks)}


def _row(label: str, summary: dict) -> dict:
    under = [t for t in summary.get("attitude_under_5deg_s", []) if t is not None]
    ev = evaluate(summary)
    return {
        "case": label,
        "collision": summary.get("collision"),
        "min_separation_m": summary.get("min_separation_m"),
        "min_separation_pair": "-".join(map(str, summary.get("min_separation_pair", []))),
        "min_separation_time_s": summary.get("min_separation_time_s"),
        "max_final_position_error_m": max(summary.get("final_position_error_m", [math.nan])),
        "max_final_yaw_error_rad": max(summary.get("final_yaw_error_rad", [math.nan])),
        "max_body_rate_rad_s": max(summary.get("max_body_rate_rad_s", [math.nan])),
        "last_saturation_s": max([t for t in summary.get("saturation_last_s", [])
                                  if t is not None], default=None),
        "guard_steps": sum(summary.get("guard_steps", [])),
        "slowest_attitude_under_5deg_s": max(under) if len(under) == len(
            summary.get("attitude_under_5deg_s", [])) and under else None,
        "passes": ev["passes"],
        "breaks": ev["breaks"],
    }


def _run_one(args: tuple) -> dict:
    label, scenario, kwargs = args
    try:
        s = run_fixed_step(scenario, progress=False, **kwargs).summary
    except RuntimeError as exc:  # a diverging run is a result here, not a crash of the study
        s = {"error": str(exc), "collision": None}
    return _row(label, s)


def _pool(jobs: int) -> ProcessPoolExecutor:
    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("fork"))


def _write_table(rows: list[dict], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.partial")
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def print_table(rows: list[dict], keys: list[str]) -> None:
    widths = [max(len(k), *(len(_fmt(r[k])) for r in rows)) for k in keys]
    print("  ".join(k.ljust(w) for k, w in zip(keys, widths, strict=True)))
    for r in rows:
        print("  ".join(_fmt(r[k]).ljust(w) for k, w in zip(keys, widths, strict=True)))


def sweep(scenario: Scenario, seeds: int, out_dir: Path, *, jobs: int = 2,
          duration_s: float | None = None, max_tilt_deg: float = 120.0,
          jitter_m: float = 2.0, first_seed: int = 0) -> dict:
    """Run the seed sweep, write ``out_dir/sweep.csv``, print it, return rows and worst case."""
    work = [(f"seed {k}", randomized(scenario, k, max_tilt_deg=max_tilt_deg, jitter_m=jitter_m),
             {"duration_s": duration_s}) for k in range(first_seed, first_seed + seeds)]
    with _pool(jobs) as ex:
        rows = list(ex.map(_run_one, work))
    _write_table(rows, Path(out_dir) / "sweep.csv")
    seps = [r["min_separation_m"] for r in rows if r["min_separation_m"] is not None]
    worst = {
        "collisions": sum(1 for r in rows if r["collision"]),
        "failures": sum(1 for r in rows if not r["passes"]),
        "worst_min_separation_m": min(seps) if seps else None,
        "worst_min_separation_case": rows[int(np.argmin(seps))]["case"] if seps else None,
        "worst_final_position_error_m": max(r["max_final_position_error_m"] for r in rows),
        "worst_body_rate_rad_s": max(r["max_body_rate_rad_s"] for r in rows),
    }
    print_table(rows, ["case", "collision", "min_separation_m", "min_separation_pair",
                       "max_final_position_error_m", "max_body_rate_rad_s",
                       "last_saturation_s", "guard_steps", "slowest_attitude_under_5deg_s",
                       "passes"])
    print("worst case: " + ", ".join(f"{k}={_fmt(v)}" for k, v in worst.items()))
    return {"rows": rows, "worst": worst}


def degrade_cases(scenario: Scenario) -> list[tuple[str, Scenario]]:
    """Lower control rates (down to 10 Hz) and weaker rotors (down to f_max = 1.3 N, just
    above the 1.23 N a rotor needs to hover), each without and with 20 ms motor lag."""
    def airframes(f_max: float, lag: float) -> tuple:
        return tuple(dataclasses.replace(a, model="realistic", rotor_thrust_max_n=f_max,
                                         motor_time_constant_s=lag) for a in scenario.airframes)

    cases = []
    f0 = scenario.airframes[0].rotor_thrust_max_n
    for lag in (0.0, 0.02):
        tag = " + 20 ms lag" if lag else ""
        for rate in (250.0, 100.0, 50.0, 25.0, 10.0):
            cases.append((f"{rate:.0f} Hz, f_max {f0:g} N{tag}",
                          with_overrides(scenario, control_rate_hz=rate,
                                         airframes=airframes(f0, lag))))
        for f_max in (2.0, 1.5, 1.3):
            cases.append((f"250 Hz, f_max {f_max:g} N{tag}",
                          with_overrides(scenario, control_rate_hz=250.0,
                                         airframes=airframes(f_max, lag))))
    return cases


def degrade(scenario: Scenario, out_dir: Path, *, jobs: int = 2,
            duration_s: float | None = None) -> list[dict]:
    """Run every degradation case, write ``out_dir/degrade.csv``, print where each breaks."""
    work = [(label, s, {"duration_s": duration_s, "controller": "flyable"})
            for label, s in degrade_cases(scenario)]
    with _pool(jobs) as ex:
        rows = list(ex.map(_run_one, work))
    _write_table(rows, Path(out_dir) / "degrade.csv")
    print_table(rows, ["case", "collision", "min_separation_m", "max_final_position_error_m",
                       "max_body_rate_rad_s", "last_saturation_s", "guard_steps", "passes",
                       "breaks"])
    return rows


__all__ = ["degrade", "degrade_cases", "evaluate", "randomized", "sweep"]
