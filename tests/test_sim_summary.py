"""Every run mode reports the same summary keys; only runnable exact methods are accepted."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.control.flyable import FlyableGains
from ground.scenario.loader import load_scenario, scenario_from_dict
from ground.scenario.model import EXACT_METHODS, IMPLICIT_METHODS, REPO_ROOT, ScenarioError
from ground.sim.exact import run_exact
from ground.sim.fixed_step import FlyableController, run_fixed_step
from ground.sim.metrics import SUMMARY_KEYS, RunStats, aircraft_summary, fold_step, new_stats
from ground.sim.model import SwarmModel


def test_exact_and_fixed_step_summaries_have_the_same_keys():
    s = load_scenario("paper")
    exact = run_exact(s, duration_s=0.05, progress=False).summary
    fixed = run_fixed_step(s, duration_s=0.05, progress=False).summary
    exact_zoh = run_fixed_step(s, duration_s=0.05, controller="exact", progress=False).summary

    def hold(model, t, X, motor):
        dg = model.exact_diagnostics(t, X)
        return dg.rotor_n, dg

    custom = run_fixed_step(s, duration_s=0.05, controller=hold, progress=False).summary
    assert set(exact) == set(fixed) == set(exact_zoh) == set(custom) == SUMMARY_KEYS


def test_the_python_controller_branch_folds_the_same_statistics():
    """The kernel and the Python loop of run_fixed_step share one statistics fold: the
    flyable controller run both ways reports the same per-aircraft statistics."""
    s = load_scenario("paper")
    kernel = run_fixed_step(s, duration_s=0.3, controller="flyable", progress=False).summary
    python = run_fixed_step(s, duration_s=0.3, progress=False,
                            controller=FlyableController(SwarmModel(s), FlyableGains())).summary
    for key in ("saturation_steps", "saturation_last_s", "guard_steps", "guard_events",
                "max_body_rate_rad_s", "attitude_under_5deg_s", "rotor_thrust_min_N",
                "rotor_thrust_max_N", "repulsion_last_active_s", "chi_min", "min_separation_m"):
        assert kernel[key] == python[key], key


def test_guard_events_are_first_and_last_time_per_aircraft():
    st = new_stats(2)
    assert aircraft_summary(st)["guard_events"] == []
    rows = np.array([0, 1])
    for t in (0.5, 0.7):
        fold_step(st, rows, t, np.zeros(2), np.ones((2, 4)), np.zeros(2, dtype=np.int64),
                  np.array([1.0, 0.0]), np.zeros(2), np.full(2, 9.0), np.zeros(2))
    assert aircraft_summary(st)["guard_events"] == [
        {"aircraft": 1, "first_s": 0.5, "last_s": 0.7}]


def test_distributed_statistics_carry_the_per_aircraft_keys():
    st = RunStats(2)
    X = np.zeros((2, 13))
    st.push((0, 1), [1, 2], 0.0, X, np.ones((2, 4)), np.zeros(2, dtype=int), np.zeros(2),
            np.zeros(2), np.zeros((2, 3)), np.array([[False, True], [True, False]]),
            np.array([1, 2]), active=np.array([1.0, 0.0]), chi_min=np.array([5.0, 6.0]))
    st.flush()
    out = st.summary()
    assert set(out) <= SUMMARY_KEYS
    assert out["repulsion_last_active_s"] == 0.0 and out["chi_min"] == 5.0


@pytest.mark.parametrize("method", EXACT_METHODS)
def test_every_accepted_exact_method_runs(method):
    s = load_scenario("paper")
    r = run_exact(s, duration_s=0.02, method=method, progress=False)
    assert r.summary["integrator"]["method"] == method
    assert r.summary["integrator"]["steps"] > 0 and np.all(np.isfinite(r.rows))


@pytest.mark.parametrize("method", IMPLICIT_METHODS + ("Euler",))
def test_unrunnable_exact_methods_are_refused_at_load(method, tmp_path):
    import tomllib

    path = REPO_ROOT / "scenarios" / "paper.toml"
    data = tomllib.loads(path.read_text())
    data.setdefault("simulation", {})["exact_method"] = method
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(data, path)
    msg = str(err.value)
    assert str(path) in msg and "simulation.exact_method" in msg and "RK45" in msg
    if method in IMPLICIT_METHODS:
        assert "implicit" in msg and "Jacobian" in msg


def _closest_seen_numpy(NB, P, use):
    """RunStats' closest neighbour seen as it was computed before closest_seen."""
    d2 = ((NB[:, None, :, :] - P[:, :, None, :]) ** 2).sum(axis=3)
    d2[:, ~use] = math.inf
    k, i, j = np.unravel_index(int(d2.argmin()), d2.shape)
    return d2[k, i, j], k, i, j


def test_closest_seen_is_the_masked_argmin():
    """closest_seen against numpy's masked table and argmin: random steps, ties (the first
    in (k, i, j) order), a masked NaN (ignored), a used NaN (no answer), nothing used."""
    from ground.sim.metrics import closest_seen

    rng = np.random.default_rng(3)
    for trial in range(60):
        steps, m, M = rng.integers(1, 9), rng.integers(1, 5), rng.integers(1, 7)
        NB = rng.normal(size=(steps, M, 3)) * 10
        P = rng.normal(size=(steps, m, 3)) * 10
        if trial % 3 == 0:  # ties: whole-number positions on a small grid
            NB, P = np.round(NB / 10), np.round(P / 10)
        use = rng.random((m, M)) < 0.6
        want = _closest_seen_numpy(NB, P, use)
        got = closest_seen(NB, P, use)
        if use.any():
            assert got[0] == want[0] and got[1:] == tuple(int(x) for x in want[1:])
        else:
            assert got == (math.inf, -1, -1, -1) and want[0] == math.inf
    NB = rng.normal(size=(4, 3, 3))
    P = rng.normal(size=(4, 2, 3))
    use = np.ones((2, 3), dtype=bool)
    use[1, 2] = False
    NB[2, 2] = math.nan  # neighbour 2 at step 2: pair (0, 2) is used, (1, 2) masked
    d2, k, i, j = _closest_seen_numpy(NB, P, use)
    assert math.isnan(d2)  # numpy's argmin stops at the NaN: no update followed
    assert closest_seen(NB, P, use) == (math.inf, -1, -1, -1)
    use[0, 2] = False  # the NaN only where it is masked: ignored by both
    want = _closest_seen_numpy(NB, P, use)
    got = closest_seen(NB, P, use)
    assert got[0] == want[0] and got[1:] == tuple(int(x) for x in want[1:])
