"""The compiled in-process runs against their plain reference paths, bit for bit.

The fixed-step run does everything of a control step in one kernel (references, controller,
physics sub-steps, statistics, log rows); each part is compared with the Python code it
replaces: the reference classes, ``sitl.model.dynamics.rk4_step``, ``SwarmModel.log_row``, and
the whole run with the Python controller loop (``FlyableController``), which still takes the
old route. The exact run's compiled integrator is compared with scipy's solvers.
"""

from __future__ import annotations

import numpy as np
import pytest

import ground.sim.fixed_step as fixed_step
from ground.control.exact import DIAG_SIZE, S1_GUARD, S1_SIZE
from ground.control.flyable import FlyableGains
from ground.control.swarm import swarm_control
from ground.scenario.generated import generate_sphere_scenario
from ground.scenario.loader import load_scenario, with_overrides
from ground.scenario.references import SwarmReference
from ground.scenario.trajectories import Helix, Hold, Line, Piecewise, Trajectory, Waypoints
from ground.scenario.yaw import ConstantYaw, LinearYaw, SinusoidYaw
from ground.sim.exact import run_exact
from ground.sim.fixed_step import FlyableController, run_fixed_step
from ground.sim.log_kernel import log_row_into, row_size
from ground.sim.model import Diagnostics, SwarmModel
from ground.sim.physics import rk4_steps
from ground.sim.reference_kernel import centre_at, compile_reference, reference_table, yaw_at
from sitl.model.dynamics import rk4_step


def _bits(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float).view(np.int64)


def _same(a, b) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and np.array_equal(_bits(a), _bits(b))


OFFSETS = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
REFERENCES = {
    "every-piece": SwarmReference(Piecewise([
        (0.0, Hold([0.0, 0.0, 50.0])),
        (7.3, Line([1.0, 2.0, 3.0], [0.3, -0.2, 0.1], 7.3, 4.1)),
        (20.0, Helix([0.0, -25.0, 50.0], 25.0, -0.05, 1.3, 0.5, 20.0, 10.0)),
        (45.0, Waypoints([[0.0, 0.0, 1.0], [3.0, 4.0, 5.0], [-2.0, 1.0, 7.0]],
                         [46.0, 50.0, 57.5])),
        (60.0, Helix([1.0, 2.0, 3.0], 10.0, 0.3, 0.0, 0.5, 60.0, 0.0)),
    ]), OFFSETS, SinusoidYaw(0.4, 0.2, 0.3, 0.1)),
    "helix": SwarmReference(Helix([0.0, 0.0, 50.0], 10.0, 0.3, 0.0, 0.5, t0_s=0.0), OFFSETS,
                            LinearYaw(0.2, -0.01)),
    "line": SwarmReference(Line([0.0, 0.0, 5.0], [1.0, 1.0, 0.0], 2.0, 3.0), OFFSETS,
                           ConstantYaw(0.7)),
    "paper-smooth": load_scenario("paper-smooth").reference,
}


@pytest.mark.parametrize("name", REFERENCES)
def test_compiled_references_are_the_python_references_bit_for_bit(name):
    ref = REFERENCES[name]
    cr = compile_reference(ref)
    assert cr is not None
    rng = np.random.default_rng(5)
    ts = np.concatenate([np.arange(0.0, 75.0, 0.013), rng.uniform(-1.0, 80.0, 3000),
                         [0.0, 7.3, 11.4, 20.0, 30.0, 45.0, 46.0, 50.0, 57.5, 60.0]])
    out, y = np.empty((5, 3)), np.empty(3)
    for t in ts:
        centre_at(cr, float(t), -1, out)
        yaw_at(cr, float(t), y)
        assert _same(out, ref.centre.derivatives(float(t))), t
        assert _same(y, ref.yaw.derivatives(float(t))), t
    centre, yaw = reference_table(cr, 3, 2000, 250.0)
    tt = (3 + np.arange(2000)) / 250.0
    assert _same(centre, [ref.centre.derivatives(t) for t in tt])
    assert _same(yaw, [ref.yaw.derivatives(t) for t in tt])


def test_an_unknown_trajectory_class_is_not_compiled():
    class Slow(Hold):
        pass

    ref = SwarmReference(Slow([0.0, 0.0, 1.0]), OFFSETS, ConstantYaw(0.0))
    assert compile_reference(ref) is None


def test_rk4_steps_are_rk4_step_bit_for_bit():
    model = SwarmModel(load_scenario("paper"))
    ph = model.physics
    rng = np.random.default_rng(3)
    for _ in range(100):
        X = model.initial_states() + rng.normal(size=(6, 13)) * 0.5
        motor, cmd = rng.uniform(0, 4, (6, 4)), rng.uniform(0, 4, (6, 4))
        tau = np.where(rng.random(6) < 0.5, 0.02, 0.0)
        frozen = rng.random(6) < 0.2
        count = int(rng.integers(1, 5))
        Xa, Ma = X.copy(), motor.copy()
        for _ in range(count):
            Xa, Ma = rk4_step(Xa, Ma, cmd, 1e-3, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, tau,
                              ph.g, frozen)
        rk4_steps(X, motor, cmd, 1e-3, count, ph.mass, ph.J, ph.Jinv, ph.L, ph.E, tau, ph.g,
                  frozen, np.empty((9, 13)), np.empty((9, 4)))
        assert _same(X, Xa) and _same(motor, Ma)


def test_compiled_log_row_is_the_model_log_row_bit_for_bit():
    s = load_scenario("paper")
    model = SwarmModel(s)
    cp = model.control_params("flyable", FlyableGains())
    rng = np.random.default_rng(11)
    n = model.n
    out = np.empty(row_size(n, True))
    for _ in range(200):
        X = model.initial_states() + rng.normal(size=(n, 13)) * rng.uniform(0.01, 20.0)
        t = float(rng.uniform(0.0, 180.0))
        eta_d, psi_d = model.references(t)
        S1, ROT = np.empty((n, S1_SIZE)), np.empty((n, 4))
        DIAG, SAT = np.empty((n, DIAG_SIZE)), np.zeros(n, dtype=np.int64)
        swarm_control(X, eta_d, psi_d, cp, S1, ROT, DIAG, SAT)
        centre = s.reference.centre.derivatives(t)
        log_row_into(t, X, S1, ROT, DIAG, centre[0], s.reference.offsets_m,
                     s.reference.yaw.derivatives(t)[0], SAT, True, out)
        want = model.log_row(t, X, Diagnostics(S1, ROT, DIAG),
                             extra=np.stack([SAT, S1[:, S1_GUARD]], axis=1))
        assert _same(out, want)


def _lagged(s, tau=0.02):
    return with_overrides(s, airframes=tuple(
        type(a)(**{**a.__dict__, "motor_time_constant_s": tau}) for a in s.airframes))


@pytest.mark.parametrize("case", ["paper", "sphere-8", "gentle"])
def test_compiled_run_equals_the_python_controller_loop(case):
    """The kernel against the Python loop of a Python controller (the same controller,
    references by the Python objects, sitl's rk4_step, SwarmModel.log_row): the same log
    rows and V2 bit for bit, so the same statistics. (Not with a motor lag: that loop starts
    lagged motors at zero, the kernel at the first command; the stored numbers below cover
    the lag and the attitude link.)"""
    s = {"paper": lambda: load_scenario("paper"),
         "sphere-8": lambda: generate_sphere_scenario(8),
         "gentle": lambda: load_scenario("gentle")}[case]()
    kernel = run_fixed_step(s, duration_s=1.5, controller="flyable", progress=False)
    python = run_fixed_step(s, duration_s=1.5, progress=False,
                            controller=FlyableController(SwarmModel(s), FlyableGains()))
    assert kernel.rows.shape == python.rows.shape
    assert _same(kernel.rows, python.rows)
    assert _same(kernel.step_V2, python.step_V2)
    assert _same(kernel.step_times, python.step_times)
    for key in ("saturation_steps", "guard_steps", "max_body_rate_rad_s", "rotor_thrust_min_N",
                "rotor_thrust_max_N", "chi_min", "min_separation_m", "final_position_error_m"):
        assert kernel.summary[key] == python.summary[key], key


def test_compiled_run_does_not_depend_on_the_block_size(monkeypatch):
    s = load_scenario("paper")
    one = run_fixed_step(s, duration_s=3.0, progress=False)
    monkeypatch.setattr(fixed_step, "BLOCK_STEPS", 1)  # one chunk (~1 s) per call
    many = run_fixed_step(s, duration_s=3.0, progress=False)
    for link in ("rotors", "attitude"):
        if link == "attitude":
            one = run_fixed_step(s, duration_s=1.0, progress=False, link=link)
            monkeypatch.setattr(fixed_step, "BLOCK_STEPS", 4096)
            many = run_fixed_step(s, duration_s=1.0, progress=False, link=link)
        assert _same(one.rows, many.rows) and _same(one.step_V2, many.step_V2)
        drop = {"wall_time_s", "real_time_factor"}
        assert ({k: v for k, v in one.summary.items() if k not in drop}
                == {k: v for k, v in many.summary.items() if k not in drop})


def test_an_unknown_reference_class_flies_from_the_python_objects():
    class Shifted(Trajectory):  # not a class the reference kernel knows
        def derivatives(self, t: float) -> np.ndarray:
            d = np.zeros((5, 3))
            d[0] = [0.0, 0.0, 50.0]
            return d

    s = load_scenario("paper")
    ref = s.reference
    plain = run_fixed_step(with_overrides(s, reference=SwarmReference(
        Hold([0.0, 0.0, 50.0]), ref.offsets_m, ref.yaw)), duration_s=0.5, progress=False)
    custom = run_fixed_step(with_overrides(s, reference=SwarmReference(
        Shifted(), ref.offsets_m, ref.yaw)), duration_s=0.5, progress=False)
    assert _same(plain.rows, custom.rows)


# The paper's flyable run at t = 2 s (the last row of a 2 s run), stored from the code before
# the kernel took in the references and records (commit 477c8c4): a change of any bit fails.
PAPER_ROW_AT_2S = {
    "t_s": "0x1.0000000000000p+1",
    "a1_x_m": "0x1.99c6ab333e6dap+4",
    "a4_z_m": "0x1.8ee4bb03c055ap+5",
    "a2_qw": "0x1.fff55698227b8p-1",
    "a3_roll_rad": "-0x1.29565803f6f4dp-5",
    "a5_f2_n": "0x1.36116eac13b83p+0",
    "a6_att_err_rad": "0x1.d7eacbf81a85cp-9",
    "V2": "0x1.b17a942ca8b6ep+10",
    "min_sep_m": "0x1.0745c4b1fbef5p+5",
}


# the same at t = 1 s with a 20 ms motor lag and over the attitude link
LAG_ROW_AT_1S = {"a1_x_m": "0x1.977cb0b9ea008p+4", "a3_roll_rad": "-0x1.3b8d84e3f3810p-5",
                 "a5_f2_n": "0x1.3430f8f47e5b7p+0", "V2": "0x1.c39c60ab684c0p+10"}
ATTITUDE_ROW_AT_1S = {"a1_x_m": "0x1.99752089dd07ep+4", "a3_roll_rad": "-0x1.403bab4bc4480p-5",
                      "a5_f2_n": "0x1.34948e175d168p+0", "V2": "0x1.c468fd9fe1343p+10"}


def _last_row_hex(r, keys) -> dict:
    row = dict(zip(r.columns, r.rows[-1], strict=True))
    return {k: float(row[k]).hex() for k in keys}


def test_paper_flyable_run_keeps_its_stored_numbers():
    r = run_fixed_step(load_scenario("paper"), duration_s=2.0, progress=False)
    assert _last_row_hex(r, PAPER_ROW_AT_2S) == PAPER_ROW_AT_2S
    assert float(r.step_V2[500]).hex() == "0x1.b17a942ca8b6ep+10"
    lag = run_fixed_step(_lagged(load_scenario("paper")), duration_s=1.0, progress=False)
    assert _last_row_hex(lag, LAG_ROW_AT_1S) == LAG_ROW_AT_1S
    att = run_fixed_step(load_scenario("paper"), duration_s=1.0, progress=False,
                         link="attitude")
    assert _last_row_hex(att, ATTITUDE_ROW_AT_1S) == ATTITUDE_ROW_AT_1S


# -- the exact run: the compiled integrator against scipy's solvers --------------------------
def _same_run(a, b) -> None:
    assert _same(a.rows, b.rows)
    assert _same(a.step_times, b.step_times) and _same(a.step_V2, b.step_V2)
    drop = {"wall_time_s", "real_time_factor"}
    assert ({k: v for k, v in a.summary.items() if k not in drop}
            == {k: v for k, v in b.summary.items() if k not in drop})


@pytest.mark.parametrize("method,duration", [("RK45", 0.2), ("RK23", 0.05), ("DOP853", 0.2)])
def test_compiled_exact_run_is_scipys_bit_for_bit(method, duration):
    """Every accepted step, every record and every dense-output row of the paper's
    stiff start (repulsion active, body rates of hundreds of rad/s)."""
    s = load_scenario("paper")
    compiled = run_exact(s, duration_s=duration, method=method, progress=False)
    scipy_ = run_exact(s, duration_s=duration, method=method, progress=False, engine="scipy")
    assert compiled.summary["integrator"]["steps"] > 20
    _same_run(compiled, scipy_)


def test_compiled_exact_run_through_a_switch_and_a_moving_yaw():
    """A reference switch inside the run (the integration restarts on the later piece with
    right-hand derivatives), a warped helix and a sinusoidal yaw; rows streamed to on_row."""
    s = load_scenario("paper")
    top = np.array([0.0, 0.0, 50.0])
    ref = SwarmReference(Piecewise([
        (0.0, Hold(top)), (0.13, Helix(top + [0.0, -25.0, 0.0], 25.0, -0.05, np.pi / 2, 0.5,
                                       0.13, 0.05))]),
        s.reference.offsets_m, SinusoidYaw(0.3, 0.5, 0.2))
    s = with_overrides(s, reference=ref)
    got: list[np.ndarray] = []
    compiled = run_exact(s, duration_s=0.25, method="DOP853", progress=False, on_row=got.append)
    scipy_ = run_exact(s, duration_s=0.25, method="DOP853", progress=False, engine="scipy")
    _same_run(compiled, scipy_)
    assert compiled.summary["switch_times_s"] == [0.13]
    assert _same(np.array(got), compiled.rows)


def test_an_unknown_reference_class_runs_exact_on_scipy():
    class Still(Trajectory):
        def derivatives(self, t: float) -> np.ndarray:
            d = np.zeros((5, 3))
            d[0] = [0.0, 0.0, 50.0]
            return d

    s = load_scenario("paper")
    ref = s.reference
    known = run_exact(with_overrides(s, reference=SwarmReference(
        Hold([0.0, 0.0, 50.0]), ref.offsets_m, ref.yaw)), duration_s=0.05, progress=False)
    unknown = run_exact(with_overrides(s, reference=SwarmReference(
        Still(), ref.offsets_m, ref.yaw)), duration_s=0.05, progress=False)
    _same_run(known, unknown)
