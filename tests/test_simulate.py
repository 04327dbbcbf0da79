"""Whole-swarm runs: the exact reproduction of Section V and the fixed-step mode.

The paper run goes through the real command line (``quadswarm sim --exact``) in its own
process, exactly as a user runs it, and its summary is checked against the acceptance
numbers of the exact reproduction.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground.output.log import read_log
from ground.scenario.loader import load_scenario, with_overrides
from ground.sim.exact import run_exact
from ground.sim.fixed_step import run_fixed_step
from ground.sim.model import SwarmModel


@pytest.fixture(scope="module")
def paper_exact(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("paper-exact")
    cmd = [sys.executable, "-m", "ground.cli", "sim", "--scenario", "paper", "--exact",
           "--out", str(out), "--quiet"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1500,
                          env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "summary.json").read_text()), out


@pytest.mark.slow
def test_paper_exact_meets_the_acceptance_numbers(paper_exact):
    s, _ = paper_exact
    assert s["mode"] == "exact" and s["n_aircraft"] == 6
    assert s["duration_s"] == pytest.approx(180.0, abs=0.05)
    assert s["collision"] is False and s["crash"] is None
    assert max(s["final_position_error_m"]) < 1e-6
    assert max(s["final_yaw_error_rad"]) < 1e-6
    assert s["min_separation_m"] > 10.0  # reported: ~15.8 m, aircraft 4-5 at ~20 s
    assert s["repulsion_last_active_s"] is not None and s["repulsion_last_active_s"] > 1.0
    # The design demands signed rotor thrusts of the order of 1e8 N (docs/errata.md, last section).
    assert s["rotor_thrust_min_N"] < 0.0 and s["rotor_thrust_max_N"] > 1e6


@pytest.mark.slow
def test_paper_exact_lyapunov_V2_never_increases(paper_exact):
    """Acceptance 2: largest one-step relative increase of V2 <= 1e-9 of V2(0), evaluated at
    every accepted integrator step, the t = 40 s switch excluded."""
    s, _ = paper_exact
    assert s["max_V2_increase"] <= 1e-9
    assert s["V2_final"] < 1e-6 * s["V2_initial"]


@pytest.mark.slow
def test_paper_exact_outputs_are_complete(paper_exact):
    s, out = paper_exact
    log = read_log(out / "log.csv")
    assert log.n_aircraft == 6
    assert log.t[0] == 0.0 and log.t[-1] == pytest.approx(180.0, abs=0.05)
    assert np.all(np.isfinite(log.data))
    assert np.all(np.diff(log.col("V2")[log.t > 40.0]) <= 1e-9 * s["V2_initial"])
    for name in ("fig1_trajectories", "fig2_distances_thrusts_errors", "fig3_repulsion_euler"):
        assert (out / "figures" / f"{name}.png").stat().st_size > 10_000
    assert not list(out.glob("*.partial"))


@pytest.mark.slow
def test_tighter_tolerance_does_not_move_the_headline_numbers(paper_exact):
    """docs/errata.md: the run must stay finite through the switch and the numbers must not
    depend on the tolerance. Compared over the first 45 s (through the t = 40 s switch)."""
    s_full, out = paper_exact
    scenario = load_scenario("paper")
    tight = run_exact(scenario, duration_s=45.0, rtol=1e-9, atol=1e-11, progress=False).summary
    log = read_log(out / "log.csv")
    upto = log.t <= 45.0 + 1e-9
    P = log.positions()[upto]
    d = np.linalg.norm(P[:, :, None, :] - P[:, None, :, :], axis=-1)
    d[:, np.arange(6), np.arange(6)] = np.inf
    assert tight["crash"] is None and tight["max_V2_increase"] <= 1e-9
    assert tight["min_separation_m"] == pytest.approx(float(d.min()), abs=1e-2)
    assert tight["min_separation_pair"] == s_full["min_separation_pair"]


def test_exact_run_refuses_a_bad_scenario_before_running(tmp_path):
    bad = Path("scenarios/paper.toml").read_text().replace("b = 140.0", "b = 400.0")
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    proc = subprocess.run([sys.executable, "-m", "ground.cli", "sim", "--scenario", str(path),
                           "--exact", "--out", str(tmp_path / "o"), "--quiet"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "gains.b" in proc.stderr and "(32)" in proc.stderr and "bad.toml" in proc.stderr
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("model", ["ideal", "realistic"])
def test_fixed_step_hover_holds(model):
    s = load_scenario("hover")
    s = with_overrides(s, airframes=tuple(
        type(a)(**{**a.__dict__, "model": model}) for a in s.airframes))
    r = run_fixed_step(s, progress=False)
    log_P = r.rows[:, 1:4]
    start = np.asarray(s.initial[0].position_m)
    assert np.max(np.linalg.norm(log_P - start, axis=1)) < 1e-9
    assert r.summary["crash"] is None


def test_fixed_step_gentle_scenario_converges():
    r = run_fixed_step(load_scenario("gentle"), progress=False)
    s = r.summary
    assert s["collision"] is False and s["crash"] is None
    assert max(s["final_position_error_m"]) < 1e-6
    assert max(s["final_yaw_error_rad"]) < 1e-6


def test_fixed_step_reports_a_crash_and_keeps_the_aircraft_down():
    s = load_scenario("hover")
    s = with_overrides(s, initial=(type(s.initial[0])(**{
        **s.initial[0].__dict__, "position_m": np.array([0.0, 0.0, 0.05])}),))

    def cut_motors(model, t, X, motor):
        dg = model.exact_diagnostics(t, X)
        return np.zeros((model.n, 4)), dg

    r = run_fixed_step(s, duration_s=1.0, controller=cut_motors, progress=False)
    crash = r.summary["crash"]
    assert crash is not None and crash["aircraft"] == [1] and crash["time_s"] < 0.2
    assert np.all(r.rows[-10:, 3] == 0.0)


def test_swarm_model_packs_heterogeneous_airframes():
    s = load_scenario("paper")
    airframes = list(s.airframes)
    airframes[2] = type(airframes[2])(**{**airframes[2].__dict__, "mass_kg": 0.8})
    m = SwarmModel(with_overrides(s, airframes=tuple(airframes)))
    assert m.air.mass_kg.tolist() == [0.5, 0.5, 0.8, 0.5, 0.5, 0.5]
