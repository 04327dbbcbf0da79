"""``quadswarm airframe`` as users run it: configured from a scenario at the composition
root (ground.ops.vehicle), never refused for the ground's controller gains."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from protocol.mavlink import M

REPO = Path(__file__).resolve().parents[1]


def _scenario(tmp_path: Path, old: str, new: str) -> Path:
    text = (REPO / "scenarios" / "paper.toml").read_text()
    assert old in text
    path = tmp_path / "s.toml"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.system
def test_airframe_starts_from_a_scenario_whose_gains_fail_the_grounds_checks(
        airframe_factory, tmp_path):
    bad = _scenario(tmp_path, "b = 140.0", "b = 1e9")  # b > chi*: (32) fails
    sim = subprocess.run([sys.executable, "-m", "ground.cli", "sim", "--scenario", str(bad),
                          "--out", str(tmp_path / "out"), "--quiet", "--no-plots"],
                         capture_output=True, text=True, timeout=300, cwd=REPO)
    assert sim.returncode == 2 and "gains.b" in sim.stderr, sim.stderr
    a = airframe_factory("--instance", "2", scenario=str(bad))
    assert a.ready["sysid"] == "3"
    c = a.client
    assert c.param_get("QS_MASS") == pytest.approx(0.5)
    assert c.param_get("QS_REVERSIBLE") == 0.0  # paper: realistic rotors
    assert c.arm().result == M.MAV_RESULT_ACCEPTED


@pytest.mark.system
def test_airframe_refuses_physical_values_the_vehicle_would_refuse(tmp_path):
    bad = _scenario(tmp_path, "mass_kg = 0.5", "mass_kg = -1.0")
    r = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--scenario", str(bad),
                        "--local-port", "0", "--remote-port", "0"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2
    assert "quadswarm airframe: mass_kg -1: QS_MASS must be in (0, 1000]" in r.stderr
    r = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--scenario", "hover",
                        "--local-port", "0", "--remote-port", "0", "--fmin", "5"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 2 and "need min < max" in r.stderr


def test_scenario_to_vehicle_configuration():
    from ground.cli import build_parser
    from ground.ops.vehicle import airframe_config_from_args

    args = build_parser().parse_args(["airframe", "--scenario", "paper", "--instance", "1",
                                      "--mass", "0.7", "--euler-deg", "0,0,90"])
    cfg = airframe_config_from_args(args)
    assert cfg.label == "paper[2]" and cfg.mass_kg == 0.7 and not cfg.reversible
    assert cfg.initial_state[6] == pytest.approx(2 ** -0.5)
    landed = airframe_config_from_args(build_parser().parse_args(["airframe", "--instance",
                                                                 "4"]))
    # the default: one vehicle on the ground at the origin, realistic rotors
    assert landed.label == "landed[1]" and not landed.reversible and landed.sysid == 5
    assert landed.initial_state[2] == 0.0 and landed.personality == "px4"
