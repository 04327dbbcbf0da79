"""Edges of the command line and the scenarios (issue 15, finding 7): degenerate generated
scenarios, bad durations and control rates, the aircraft cap, unwritable ``--out``."""

from __future__ import annotations

import dataclasses
import math

import pytest

from ground.cli import main
from ground.scenario.checks import check_scenario, run_duration_s
from ground.scenario.loader import load_scenario, with_overrides
from ground.scenario.model import AIRFRAME_PROCESS_MB, MAX_AIRCRAFT, ScenarioError

BAD_DURATIONS = ["nan", "-1", "inf", "0", "-inf", "abc"]


def _fail(work_name: str):
    def never(*a, **k):
        raise AssertionError(f"{work_name} ran although the input was refused")
    return never


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation started by the CLI fails the test (nothing may be computed)."""
    import ground.sim.exact as exact
    import ground.sim.fixed_step as fixed_step
    import ground.sim.studies as studies

    monkeypatch.setattr(fixed_step, "run_fixed_step", _fail("run_fixed_step"))
    monkeypatch.setattr(exact, "run_exact", _fail("run_exact"))
    monkeypatch.setattr(studies, "sweep", _fail("sweep"))
    monkeypatch.setattr(studies, "degrade", _fail("degrade"))


@pytest.mark.parametrize("n", [0, 1])
def test_degenerate_sphere_is_a_scenario_error(n):
    with pytest.raises(ScenarioError) as e:
        load_scenario(f"sphere-{n}")
    assert e.value.file == f"sphere-{n}" and e.value.key == "N"
    assert "2.." in e.value.reason and "hover" in e.value.reason


@pytest.mark.parametrize("n", [MAX_AIRCRAFT + 1, 1000, 10**12])
def test_sphere_over_the_cap_is_refused_at_once_with_the_memory_needed(n):
    with pytest.raises(ScenarioError) as e:
        load_scenario(f"sphere-{n}")  # 10**12 would never finish the O(N^2) spacing
    assert f"cap of {MAX_AIRCRAFT}" in e.value.reason
    assert f"{AIRFRAME_PROCESS_MB} MB" in e.value.reason
    if n == 1000:
        assert "~174 GB" in e.value.reason


@pytest.mark.parametrize("n", [2, MAX_AIRCRAFT])
def test_spheres_from_two_up_to_the_cap_load(n):
    assert load_scenario(f"sphere-{n}").n_aircraft == n


def test_a_file_scenario_over_the_cap_is_refused():
    s = load_scenario("paper")
    big = dataclasses.replace(s, initial=s.initial * 40)  # 240 aircraft
    with pytest.raises(ScenarioError) as e:
        check_scenario(big)
    assert e.value.key == "aircraft" and "240 aircraft exceed" in e.value.reason


@pytest.mark.parametrize("argv", [
    ["sim", "--scenario", "sphere-1", "--out", "OUT"],
    ["sim", "--scenario", "sphere-0", "--out", "OUT", "--exact"],
    ["sweep", "--scenario", "sphere-1000", "--out", "OUT"],
    ["degrade", "--scenario", "sphere-1", "--out", "OUT"],
])
def test_cli_degenerate_scenarios_exit_2_with_the_reason(argv, tmp_path, capsys, no_work):
    argv = [str(tmp_path / "o") if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "scenario error: sphere-" in err and "Traceback" not in err


@pytest.mark.parametrize("command", ["sim", "sweep", "degrade"])
@pytest.mark.parametrize("value", BAD_DURATIONS)
def test_bad_duration_exits_2(command, value, tmp_path, capsys, no_work):
    with pytest.raises(SystemExit) as e:
        main([command, "--scenario", "paper", "--out", str(tmp_path / "o"),
              f"--duration={value}"])
    assert e.value.code == 2
    assert "argument --duration" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["0", "-250", "nan", "inf"])
def test_bad_control_rate_exits_2(value, tmp_path, capsys, no_work):
    with pytest.raises(SystemExit) as e:
        main(["sim", "--scenario", "paper", "--out", str(tmp_path / "o"),
              f"--control-rate={value}"])
    assert e.value.code == 2
    assert "argument --control-rate" in capsys.readouterr().err


def test_control_rate_not_dividing_the_physics_rate_is_refused(tmp_path, capsys, no_work):
    assert main(["sim", "--scenario", "paper", "--out", str(tmp_path / "o"),
                 "--control-rate", "300"]) == 2
    err = capsys.readouterr().err
    assert "<command line>: simulation.control_rate_hz" in err and "1000 / 300" in err


def test_control_rate_override_is_applied(tmp_path):
    from argparse import Namespace

    from ground.cli import apply_overrides

    s = load_scenario("paper")
    args = Namespace(controller=None, control_rate=500.0, airframe=None, motor_lag=None,
                     rotor_max=None)
    assert apply_overrides(s, args).control_rate_hz == 500.0


@pytest.mark.parametrize("command", ["sim", "sweep", "degrade"])
def test_unwritable_out_exits_2_before_any_work(command, tmp_path, capsys, no_work):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main([command, "--scenario", "paper", "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err
    assert f"--out {blocker / 'out'}: not a writable directory" in err


def test_library_durations_are_checked():
    s = load_scenario("paper")
    for bad in (math.nan, -1.0, math.inf, 0.0, 1e-4):
        with pytest.raises(ScenarioError) as e:
            run_duration_s(s, bad)
        assert e.value.key == "duration_s"
    assert run_duration_s(s, None) == s.duration_s and run_duration_s(s, 2.5) == 2.5

    from ground.sim.fixed_step import run_fixed_step

    with pytest.raises(ScenarioError):
        run_fixed_step(s, duration_s=math.nan)


@pytest.mark.parametrize("key, value, why", [
    ("motor_time_constant_s", 1e-5, "shorter than one physics step"),
    ("arm_length_m", 1e30, "QS_ARM_L"),
    ("rotor_thrust_max_n", 5000.0, "QS_FMAX"),
])
def test_a_scenario_the_airframes_would_refuse_is_refused_on_load(tmp_path, key, value, why):
    """The scenario checks use the vehicle's table (protocol.params): a swarm the airframe
    processes would refuse at start-up never starts."""
    from sitl.model.airframe import AirframeParams

    s = load_scenario("paper")
    af = s.airframes[0]
    bad = AirframeParams(**{**{f: getattr(af, f) for f in af.__dataclass_fields__},
                            key: value})
    with pytest.raises(ScenarioError) as e:
        check_scenario(with_overrides(s, airframes=(bad, *s.airframes[1:])))
    assert e.value.key.endswith(key) and why in str(e.value)
