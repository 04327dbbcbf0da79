"""Tests for the scenario loader: the paper scenario, the checks, the loader, generated swarms."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ground.scenario.checks import check_scenario, chi_star
from ground.scenario.generated import generate_sphere_scenario
from ground.scenario.loader import load_scenario, scenario_from_dict, with_overrides
from ground.scenario.model import REPO_ROOT, Scenario, ScenarioError
from ground.scenario.trajectories import Helix, Hold, Piecewise
from sitl.model.quaternion import quat_from_euler

SCEN = REPO_ROOT / "scenarios"
PAPER = SCEN / "paper.toml"
L = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
R0 = 25.0


def paper_dict() -> dict:
    return tomllib.loads(PAPER.read_text())


def build(data: dict) -> Scenario:
    return scenario_from_dict(data, Path("paper.toml"))


def expect_error(data: dict, key: str, *fragments: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        build(data)
    err = info.value
    msg = str(err)
    assert msg.startswith(f"paper.toml: {key}: "), msg
    assert err.key == key and err.file == "paper.toml"
    for frag in fragments:
        assert frag in msg, msg
    return err


# --------------------------------------------------------------------------------------
# The paper's scenario
# --------------------------------------------------------------------------------------


def test_paper_loads_with_section_v_values() -> None:
    s = load_scenario("paper")
    assert s.name == "paper" and s.source == PAPER
    assert s.n_aircraft == 6 and s.g == 9.81 and s.duration_s == 180.0
    assert s.controller == "flyable"  # --exact selects the exact design
    assert (s.physics_rate_hz, s.control_rate_hz, s.output_rate_hz) == (1000.0, 250.0, 50.0)
    for af in s.airframes:
        assert af.mass_kg == 0.5 and af.arm_length_m == 0.25 and af.yaw_coefficient_m == 0.05
        np.testing.assert_array_equal(af.inertia_kg_m2, np.diag([0.005, 0.005, 0.009]))
        assert af.model == "realistic" and af.rotor_thrust_max_n == 4.0
    g = s.gains
    np.testing.assert_array_equal(g.K, [0.25] * 3)
    np.testing.assert_array_equal(g.C1, [0.5] * 3)
    np.testing.assert_array_equal(g.Gamma, [5.0] * 3)
    assert (g.c2, g.d, g.a, g.b) == (2.0, 1.0, 75.0, 140.0)
    assert g.rho == pytest.approx(9.81)  # sup |zddot_d| = 0
    for i, x in enumerate(s.initial, 1):
        np.testing.assert_allclose(x.position_m, R0 * L[i - 1] + [0, 0, 2 * R0])
        np.testing.assert_array_equal(x.velocity_m_s, 0.0)
        np.testing.assert_array_equal(x.body_rate_rad_s, 0.0)
        e = np.array([4.0, -4.0, 1.0]) * math.pi / (6 * i)
        np.testing.assert_allclose(x.euler_rad, e, atol=1e-15)
        np.testing.assert_allclose(x.quaternion, quat_from_euler(*e), atol=1e-15)
    ref = s.reference
    np.testing.assert_allclose(ref.offsets_m, -R0 * L)
    assert ref.breakpoints == (40.0,)
    for t in (0.0, 20.0, 39.999):
        np.testing.assert_allclose(ref.eta_d(t)[:, 0], -R0 * L + [0, 0, 2 * R0])
    for t in (40.0, 60.0, 180.0):  # errata item 4
        tau = t - 40.0
        helix = np.array([R0 * math.sin(0.05 * tau), R0 * math.cos(0.05 * tau), 0.5 * tau])
        np.testing.assert_allclose(
            ref.eta_d(t)[:, 0], -R0 * L + helix + [0, -R0, 2 * R0], atol=1e-12
        )
    np.testing.assert_array_equal(ref.psi_d(50.0), 0.0)


def test_chi_star_is_312_5() -> None:
    s = load_scenario(PAPER)
    cs, pair = chi_star(s.reference, s.gains.K)
    assert cs == 312.5 and pair == (1, 2)


def test_paper_smooth_is_paper_with_c4_ramp() -> None:
    p, sm = load_scenario("paper"), load_scenario("paper-smooth")
    assert sm.name == "paper-smooth"
    helix = sm.reference.centre.pieces[1]
    assert isinstance(helix, Helix) and helix.ramp_s > 0
    left, right = sm.reference.eta_d(40.0 - 1e-12), sm.reference.eta_d(40.0)
    np.testing.assert_allclose(left, right, atol=1e-9)
    assert sm.gains.rho < sm.g and sm.gains.rho == pytest.approx(9.81 - 0.5 * 630 / 256 / 10)
    for a, b in zip(p.initial, sm.initial, strict=True):
        np.testing.assert_array_equal(a.position_m, b.position_m)
        np.testing.assert_array_equal(a.quaternion, b.quaternion)


def test_hover_and_gentle() -> None:
    h = load_scenario("hover")
    assert h.n_aircraft == 1
    np.testing.assert_allclose(h.reference.eta_d(0.0)[0, 0], h.initial[0].position_m)
    np.testing.assert_allclose(h.initial[0].quaternion, [1, 0, 0, 0])
    g = load_scenario("gentle")
    assert g.n_aircraft == 3
    err = np.linalg.norm(
        np.array([x.position_m for x in g.initial]) - g.reference.eta_d(0.0)[:, 0], axis=1
    )
    assert np.all(err > 0.5) and np.all(err < 5.0)
    for x in g.initial:
        assert np.all(np.abs(np.degrees(x.euler_rad[:2])) <= 10.0)


def test_bare_name_prefers_cwd(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "scenarios").mkdir()
    text = PAPER.read_text().replace('name = "paper"', 'name = "local-paper"')
    (tmp_path / "scenarios" / "paper.toml").write_text(text)
    monkeypatch.chdir(tmp_path)
    assert load_scenario("paper").name == "local-paper"
    assert load_scenario("hover").name == "hover"  # falls back to the repository's


def test_with_overrides_and_recheck() -> None:
    s = load_scenario("paper")
    t = with_overrides(s, duration_s=10.0, controller="flyable")
    assert t.duration_s == 10.0 and t.controller == "flyable" and s.duration_s == 180.0
    check_scenario(t)
    with pytest.raises(ScenarioError, match="scenario.controller"):
        check_scenario(with_overrides(s, controller="magic"))


def test_quaternion_input_and_airframe_override() -> None:
    d = paper_dict()
    ac = d["aircraft"][1]
    del ac["euler_deg"]
    q = np.asarray(quat_from_euler(0.1, -0.2, 0.3))
    ac["quaternion"] = q.tolist()
    d["aircraft"][2]["airframe"] = {"mass_kg": 0.7}
    s = build(d)
    np.testing.assert_allclose(s.initial[1].quaternion, q)
    np.testing.assert_allclose(s.initial[1].euler_rad, [0.1, -0.2, 0.3], atol=1e-12)
    assert s.airframes[2].mass_kg == 0.7 and s.airframes[1].mass_kg == 0.5


def test_single_piece_centre_and_scalar_gains() -> None:
    d = paper_dict()
    d["reference"]["centre"] = {"type": "line", "start_m": [0, 0, 50], "velocity_m_s": [1, 0, 0]}
    d["gains"]["K"] = 0.25
    s = build(d)
    np.testing.assert_array_equal(s.gains.K, [0.25] * 3)
    np.testing.assert_allclose(s.reference.eta_d(2.0)[0, 0], [-25 + 2, 0, 50])


# --------------------------------------------------------------------------------------
# Checks reject bad scenarios
# --------------------------------------------------------------------------------------


def test_rejects_a_not_below_b() -> None:
    d = paper_dict()
    d["gains"]["a"] = 150.0
    expect_error(d, "gains.a", "(32) requires 0 < a < b <= chi* = 312.5", "a=150, b=140")


def test_rejects_b_above_chi_star() -> None:
    d = paper_dict()
    d["gains"]["b"] = 400.0
    err = expect_error(d, "gains.b", "(32) requires 0 < a < b <= chi* = 312.5", "a=75, b=400")
    assert "pair (1, 2)" in err.reason


def test_rejects_huge_c13_breaking_40() -> None:
    d = paper_dict()
    d["gains"]["C1"] = [0.5, 0.5, 5.0]
    expect_error(d, "gains.C1", "(40) requires m_i (rho - k_3 - 2 c_13) > 0", "aircraft 1")


def test_rejects_rho_breaking_9() -> None:
    d = tomllib.loads((SCEN / "paper-smooth.toml").read_text())
    d["gains"]["rho"] = 9.81
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(d, Path("paper.toml"))
    assert info.value.key == "gains.rho"
    assert "(9) requires sup |zddot_d| <= g - rho" in str(info.value)
    assert "at t = 45 s" in str(info.value)
    d["gains"]["rho"] = -1.0
    with pytest.raises(ScenarioError, match=r"gains.rho: \(9\) requires rho > 0"):
        scenario_from_dict(d, Path("paper.toml"))


def test_rejects_same_start() -> None:
    d = paper_dict()
    d["aircraft"][1]["position_m"] = list(d["aircraft"][0]["position_m"])
    expect_error(d, "aircraft[2].position_m", "(6) requires ||eta_ij(0)|| > 0", "pair (1, 2)")


def test_rejects_chi0_below_a_close_start() -> None:
    d = paper_dict()
    d["aircraft"][1]["position_m"] = [20.0, 5.0, 50.0]
    expect_error(
        d, "aircraft[2].position_m", "(6)/(31) requires chi_ij(0) > a = 75", "pair (1, 2)",
        "chi_12(0) = 12.5",
    )


def test_rejects_chi0_below_a_approaching() -> None:
    d = paper_dict()
    d["aircraft"][0]["velocity_m_s"] = [-10.0, 10.0, 0.0]
    expect_error(d, "aircraft[2].position_m", "chi_ij(0) > a", "pair (1, 2)")


def test_rejects_identical_offsets() -> None:
    d = paper_dict()
    d["aircraft"][5]["offset_m"] = list(d["aircraft"][4]["offset_m"])
    expect_error(d, "aircraft[6].offset_m", "(8)", "pair (5, 6)")


def test_rejects_nan_in_vector() -> None:
    d = paper_dict()
    d["aircraft"][2]["position_m"] = [float("nan"), 0.0, 50.0]
    expect_error(d, "aircraft[3].position_m", "finite")
    d = tomllib.loads(PAPER.read_text().replace("K = [0.25, 0.25, 0.25]", "K = [0.25, nan, 0.25]"))
    expect_error(d, "gains.K", "finite")


@pytest.mark.parametrize(
    ("section", "key", "expected_key"),
    [
        ("gains", "Gama", "gains.Gama"),
        ("scenario", "duration", "scenario.duration"),
        ("simulation", "physics_hz", "simulation.physics_hz"),
        ("airframe", "mass", "airframe.mass"),
        (None, "gain", "gain"),
    ],
)
def test_rejects_typo_keys(section: str | None, key: str, expected_key: str) -> None:
    d = paper_dict()
    (d[section] if section else d)[key] = 1.0
    expect_error(d, expected_key, "unknown key")


def test_rejects_typo_in_aircraft_and_pieces() -> None:
    d = paper_dict()
    d["aircraft"][2]["offest_m"] = [0, 0, 0]
    expect_error(d, "aircraft[3].offest_m", "unknown key")
    d = paper_dict()
    d["reference"]["centre"]["pieces"][1]["radius"] = 3.0
    expect_error(d, "reference.centre.pieces[2].radius", "unknown key")
    d = paper_dict()
    d["aircraft"][0]["airframe"] = {"mas_kg": 1.0}
    expect_error(d, "aircraft[1].airframe.mas_kg", "unknown key")


def test_rejects_wrong_types() -> None:
    d = paper_dict()
    d["airframe"]["mass_kg"] = "0.5"
    expect_error(d, "airframe.mass_kg", "expected a number")
    d = paper_dict()
    d["aircraft"][0]["position_m"] = [1.0, 2.0]
    expect_error(d, "aircraft[1].position_m", "list of 3 numbers")
    d = paper_dict()
    d["scenario"]["controller"] = "pid"
    expect_error(d, "scenario.controller", "must be one of")
    d = paper_dict()
    d["airframe"]["model"] = "toy"
    expect_error(d, "airframe.model", "must be one of")
    d = paper_dict()
    d["gains"]["d"] = True
    expect_error(d, "gains.d", "expected a number")
    d = paper_dict()
    d["reference"]["centre"]["pieces"][1]["type"] = "spiral"
    expect_error(d, "reference.centre.pieces[2].type", "must be one of")


def test_rejects_bad_airframe_values() -> None:
    d = paper_dict()
    d["airframe"]["mass_kg"] = -0.5
    expect_error(d, "aircraft[1].airframe.mass_kg", "must be > 0")
    d = paper_dict()
    d["aircraft"][3]["airframe"] = {"mass_kg": 0.0}
    expect_error(d, "aircraft[4].airframe.mass_kg", "must be > 0")
    d = paper_dict()
    d["airframe"]["inertia_kg_m2"] = [[0.005, 0.001, 0], [0, 0.005, 0], [0, 0, 0.009]]
    expect_error(d, "aircraft[1].airframe.inertia_kg_m2", "symmetric")
    d = paper_dict()
    d["airframe"]["inertia_kg_m2"] = [0.005, -0.005, 0.009]
    expect_error(d, "aircraft[1].airframe.inertia_kg_m2", "positive definite")
    d = paper_dict()
    d["airframe"]["arm_length_m"] = 0.0
    expect_error(d, "aircraft[1].airframe.arm_length_m", "must be > 0")
    d = paper_dict()
    d["airframe"]["rotor_thrust_min_n"] = 4.0
    expect_error(d, "aircraft[1].airframe.rotor_thrust_max_n", "rotor_thrust_max_n > rotor")


def test_rejects_bad_rates_and_duration() -> None:
    d = paper_dict()
    d["simulation"]["control_rate_hz"] = 300.0
    expect_error(d, "simulation.control_rate_hz", "must be an integer", "1000 / 300")
    d = paper_dict()
    d["simulation"]["control_rate_hz"] = 2000.0
    expect_error(d, "simulation.control_rate_hz", "must be an integer")
    d = paper_dict()
    d["simulation"]["output_rate_hz"] = 0.0
    expect_error(d, "simulation.output_rate_hz", "must be > 0")
    d = paper_dict()
    d["scenario"]["duration_s"] = -1.0
    expect_error(d, "scenario.duration_s", "must be > 0")


def test_rejects_bad_gains_and_quaternion() -> None:
    d = paper_dict()
    d["gains"]["Gamma"] = [5.0, 0.0, 5.0]
    expect_error(d, "gains.Gamma", "positive")
    d = paper_dict()
    d["gains"]["c2"] = -2.0
    expect_error(d, "gains.c2", "must be > 0")
    d = paper_dict()
    del d["aircraft"][0]["euler_deg"]
    d["aircraft"][0]["quaternion"] = [1.0, 0.1, 0.0, 0.0]
    expect_error(d, "aircraft[1].quaternion", "unit quaternion")
    d = paper_dict()
    d["aircraft"][0]["euler_rad"] = [0.0, 0.0, 0.0]
    expect_error(d, "aircraft[1].euler_rad", "only one of")


def test_rejects_missing_keys() -> None:
    d = paper_dict()
    del d["gains"]["a"]
    expect_error(d, "gains.a", "required key is missing")
    d = paper_dict()
    del d["aircraft"][4]["offset_m"]
    expect_error(d, "aircraft[5].offset_m", "required key is missing")


def test_nonexistent_file() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("/nonexistent/dir/nothing.toml")
    assert str(info.value) == "/nonexistent/dir/nothing.toml: (file): no such scenario file"
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario("no-such-scenario-name")


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    p = tmp_path / "broken.toml"
    p.write_text('[scenario]\nname = "x\nduration_s = 1\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(p)
    assert str(info.value).startswith(f"{p}: (syntax): invalid TOML")
    assert "line" in str(info.value)


def test_check_scenario_on_programmatic_scenario() -> None:
    s = load_scenario("paper")
    centre = Piecewise([(0.0, Hold([0, 0, 50]))])
    ref = type(s.reference)(centre, np.zeros((6, 3)) + np.arange(6)[:, None] * 0.1, s.reference.yaw)
    with pytest.raises(ScenarioError) as info:
        check_scenario(with_overrides(s, reference=ref))
    assert info.value.file == str(PAPER) and info.value.key == "gains.b"


# --------------------------------------------------------------------------------------
# Generated sphere swarms
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [12, 24])
def test_generate_sphere_scenario(n: int) -> None:
    s = generate_sphere_scenario(n)
    check_scenario(s)
    assert s.n_aircraft == n and len(s.airframes) == n and s.name == f"sphere-{n}"
    cs, _ = chi_star(s.reference, s.gains.K)
    assert s.gains.b <= cs
    pos = np.array([x.position_m for x in s.initial])
    centre0 = s.reference.centre.derivatives(0.0)[0]
    radii = np.linalg.norm(pos - centre0, axis=1)
    R = radii[0]
    np.testing.assert_allclose(radii, R)
    assert R >= 25.0 and centre0[2] == pytest.approx(2 * R)
    # references at the antipodes
    np.testing.assert_allclose(s.reference.eta_d(0.0)[:, 0] - centre0, -(pos - centre0))
    # the paper's attitude pattern
    for i, x in enumerate(s.initial, 1):
        np.testing.assert_allclose(x.euler_rad, np.array([4.0, -4.0, 1.0]) * math.pi / (6 * i))
    # helix after 40 s, position-continuous
    np.testing.assert_allclose(
        s.reference.eta_d(40.0 - 1e-12)[:, 0], s.reference.eta_d(40.0)[:, 0], atol=1e-9
    )


def test_dict_is_not_mutated() -> None:
    d = paper_dict()
    before = copy.deepcopy(d)
    build(d)
    assert d == before
