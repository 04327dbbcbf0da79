"""The flyable controller: allocation, attitude loop, guard, and the paper scenario at 250 Hz
on realistic rotors (the acceptance numbers of the flyable issue)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground.control import exact as C
from ground.control.flyable import (
    SAT_COLLECTIVE,
    SAT_ROLL_PITCH,
    SAT_YAW,
    allocate_thrust_priority,
    attitude_rate_setpoint,
)
from ground.control.params import control_params
from ground.scenario.loader import load_scenario, with_overrides
from ground.scenario.model import Gains
from ground.sim.fixed_step import run_fixed_step
from ground.sim.studies import randomized, sweep
from sitl.model.dynamics import thrust_and_torque
from sitl.model.quaternion import quat_conjugate, quat_from_euler, quat_multiply

L, E, FMAX = 0.25, 0.05, 4.0


def _axis_angle(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


# ---- allocation (67) with thrust priority ---------------------------------------------

def test_allocation_is_the_exact_inverse_when_feasible():
    tau = np.array([0.05, -0.08, 0.01])
    rot, flags = allocate_thrust_priority(6.0, tau, L, E, 0.0, FMAX)
    assert flags == 0
    np.testing.assert_allclose(rot, C.allocate_rotors(6.0, tau, L, E), rtol=1e-14)
    f, t = thrust_and_torque(rot, L, E)
    assert f == pytest.approx(6.0) and np.allclose(t, tau)


def test_allocation_keeps_thrust_and_scales_roll_pitch_before_yaw():
    tau = np.array([2.0, 0.0, 0.05])  # far more roll torque than the rotors can make
    rot, flags = allocate_thrust_priority(4.9, tau, L, E, 0.0, FMAX)
    f, t = thrust_and_torque(rot, L, E)
    assert f == pytest.approx(4.9)  # collective kept
    assert flags & SAT_ROLL_PITCH
    assert 0.0 < t[0] < tau[0] and np.sign(t[0]) == np.sign(tau[0])
    assert np.all(rot >= 0.0) and np.all(rot <= FMAX)


def test_allocation_clips_an_impossible_collective():
    rot, flags = allocate_thrust_priority(50.0, np.zeros(3), L, E, 0.0, FMAX)
    assert flags & SAT_COLLECTIVE and np.allclose(rot, FMAX)


def test_yaw_is_given_up_first_when_only_yaw_does_not_fit():
    rot, flags = allocate_thrust_priority(4.9, np.array([0.0, 0.0, 0.5]), L, E, 0.0, FMAX)
    f, t = thrust_and_torque(rot, L, E)
    assert flags == SAT_YAW and f == pytest.approx(4.9) and 0.0 < t[2] < 0.5


@settings(max_examples=300, deadline=None)
@given(st.floats(-5, 30), st.lists(st.floats(-5, 5), min_size=3, max_size=3))
def test_allocation_always_stays_in_the_rotor_range(f, tau):
    rot, _ = allocate_thrust_priority(f, np.array(tau), L, E, 0.0, FMAX)
    assert np.all(rot >= 0.0) and np.all(rot <= FMAX)


# ---- attitude loop --------------------------------------------------------------------

@pytest.mark.parametrize("axis", [[1, 0, 0], [0, 1, 0], [1, 1, 0]])
def test_rate_setpoint_is_minus_k_sign_z0_zbar_for_tilt_errors(axis):
    """With z = conj(alpha_q) (x) q the proportional term is -k sign(z0) zbar (issue text),
    here -P 2 sign(z0) zbar for a pure tilt error (no yaw to weight)."""
    qd = quat_from_euler(0.1, -0.2, 0.3)
    P = np.array([8.0, 8.0, 4.0])
    for angle in (0.05, 1.0, 2.5):
        q = quat_multiply(qd, _axis_angle(axis, angle))
        z = quat_multiply(quat_conjugate(qd), q)
        w = attitude_rate_setpoint(q, qd, P, 0.4)
        np.testing.assert_allclose(w, -P * 2.0 * np.sign(z[0]) * z[1:], atol=1e-12)
        assert np.dot(w, np.asarray(axis, float)) < 0.0  # turns back towards qd


def test_yaw_error_is_weighted_less_than_tilt():
    qd = np.array([1.0, 0.0, 0.0, 0.0])
    q = _axis_angle([0, 0, 1], 0.4)
    P = np.array([8.0, 8.0, 8.0])
    w_full = attitude_rate_setpoint(q, qd, P, 1.0)
    w_weighted = attitude_rate_setpoint(q, qd, P, 0.4)
    assert w_full[2] < 0.0 and w_weighted[2] < 0.0
    assert abs(w_weighted[2]) == pytest.approx(0.4 * abs(w_full[2]), rel=0.05)


# ---- finite guard of beta -------------------------------------------------------------

def _two_aircraft_stage1(distance: float, chi_floor: float) -> np.ndarray:
    P = np.array([[0.0, 0.0, 50.0], [distance, 0.0, 50.0]])
    V = np.zeros((2, 3))
    eta_d = np.zeros((5, 3))
    eta_d[0] = [0.0, 0.0, 50.0]
    out = np.empty(C.S1_SIZE)
    K = np.full(3, 0.25)
    gains = Gains(K, np.full(3, 0.5), 1.0, np.ones(3), 1.0, 75.0, 140.0, 1.0)
    cp = control_params(gains, "exact", mass_kg=0.5, inertia_kg_m2=np.eye(3), arm_length_m=0.25,
                        yaw_coefficient_m=0.05, rotor_min_n=0.0, rotor_max_n=4.0, g=9.81)
    C.stage1(P[0], V[0], np.zeros(3), np.zeros(3), P, V, np.zeros((2, 3)), np.zeros((2, 3)), 0,
             eta_d, np.zeros(3), cp._replace(chi_floor=chi_floor), 0, out, np.empty(0))
    return out


def test_guard_keeps_the_controller_finite_where_beta_is_infinite():
    floor = 75.0 + 0.05 * 65.0
    d_in = math.sqrt(60.0 / 0.25)  # chi = 60 < a: the exact barrier is infinite here
    exact = _two_aircraft_stage1(d_in, -math.inf)
    assert not np.isfinite(exact[C.S1_OMEGA])
    out = _two_aircraft_stage1(d_in, floor)
    assert out[C.S1_GUARD] == 1 and np.all(np.isfinite(out))
    assert out[C.S1_REP] < 0.0  # pushes aircraft 1 away from aircraft 2 (at +x)


def test_guard_continues_beta_prime_smoothly_at_the_floor():
    floor = 75.0 + 0.05 * 65.0
    d_f = math.sqrt(floor / 0.25)
    below = _two_aircraft_stage1(d_f - 1e-10, floor)
    above = _two_aircraft_stage1(d_f + 1e-10, floor)
    assert below[C.S1_GUARD] == 1 and above[C.S1_GUARD] == 0
    assert below[C.S1_REP] == pytest.approx(above[C.S1_REP], rel=1e-6)  # no jump
    deeper = _two_aircraft_stage1(d_f - 1.0, floor)
    assert abs(deeper[C.S1_REP]) > abs(below[C.S1_REP])  # stronger as chi falls


# ---- the paper scenario at 250 Hz on realistic rotors ---------------------------------

def _check_flyable_acceptance(s: dict) -> None:
    assert s["controller"] == "flyable" and s["airframe"] == "realistic"
    assert s["control_rate_hz"] == 250.0 and s["physics_rate_hz"] == 1000.0
    assert s["collision"] is False and s["crash"] is None
    assert s["min_separation_m"] >= 15.0
    assert max(s["final_position_error_m"]) < 1e-3
    assert max(s["final_yaw_error_rad"]) < 1e-3
    assert s["rotor_thrust_min_N"] >= 0.0 and s["rotor_thrust_max_N"] <= 4.0
    assert max(s["max_body_rate_rad_s"]) <= 20.0
    assert all(t is None or t <= 3.0 for t in s["saturation_last_s"])
    assert s["attitude_under_5deg_s"][0] is not None and s["attitude_under_5deg_s"][0] <= 2.0


@pytest.mark.system
def test_paper_flyable_through_the_cli(tmp_path):
    out = tmp_path / "paper"
    proc = subprocess.run(
        [sys.executable, "-m", "ground.cli", "sim", "--scenario", "paper", "--out", str(out),
         "--quiet"], capture_output=True, text=True, timeout=900,
        env={**os.environ, "MPLBACKEND": "Agg"})
    assert proc.returncode == 0, proc.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "fixed-step" and s["duration_s"] == pytest.approx(180.0)
    _check_flyable_acceptance(s)
    assert (out / "figures" / "fig2_distances_thrusts_errors.png").exists()


@pytest.mark.slow
def test_paper_flyable_with_20ms_motor_lag():
    s = load_scenario("paper")
    s = with_overrides(s, airframes=tuple(
        dataclasses.replace(a, motor_time_constant_s=0.02) for a in s.airframes))
    summary = run_fixed_step(s, progress=False).summary
    assert summary["motor_time_constant_s"] == [0.02] * 6
    _check_flyable_acceptance(summary)


def test_randomized_scenarios_are_seeded_and_valid():
    s = load_scenario("paper")
    a, b, c = randomized(s, 3), randomized(s, 3), randomized(s, 4)
    qa = np.array([x.quaternion for x in a.initial])
    assert np.array_equal(qa, np.array([x.quaternion for x in b.initial]))
    assert not np.array_equal(qa, np.array([x.quaternion for x in c.initial]))
    tilt = np.degrees(np.arccos(1 - 2 * (qa[:, 1] ** 2 + qa[:, 2] ** 2)))
    assert np.all(tilt <= 120.0 + 1e-9)


def test_sweep_writes_its_table(tmp_path):
    rep = sweep(load_scenario("paper"), 2, tmp_path, jobs=2, duration_s=8.0)
    rows = (tmp_path / "sweep.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("case,collision,min_separation_m")
    assert rep["worst"]["collisions"] == 0
    assert rep["worst"]["worst_min_separation_m"] > 10.0


@pytest.mark.slow
def test_sweep_of_20_seeds_has_no_collision(tmp_path):
    """Acceptance 2 of the flyable issue: 20 seeds (tilt up to 120 deg, any yaw, +-2 m), the
    full 180 s each, zero collisions; the worst minimum separation is reported."""
    rep = sweep(load_scenario("paper"), 20, tmp_path, jobs=2)
    assert len(rep["rows"]) == 20
    assert rep["worst"]["collisions"] == 0
    assert all(r["min_separation_m"] > 1.0 for r in rep["rows"])
    assert rep["worst"]["worst_min_separation_m"] >= 15.0  # measured: 18.57 m (seed 10)
