"""End to end with the stock autopilots (issue 13, acceptance 3): PX4 / ArduPilot arms, takes
off and holds on our physics, and the paper scenario flies with ``--autopilot``.

They need the binaries (``QUADSWARM_PX4_BIN``, ``QUADSWARM_ARDUPILOT_BIN``;
docs/autopilot-in-the-loop.md) and are skipped with the reason when one is missing: on the
machine this was written on neither exists, so these tests have never run."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ground.ops import autopilots as ap

REPO = Path(__file__).resolve().parents[1]
QUADSWARM = [sys.executable, "-m", "ground.cli"]
NO_BINARY = {"px4": "no PX4 SITL binary on this machine",
             "ardupilot": "no ArduPilot SITL binary on this machine"}

pytestmark = [pytest.mark.system, pytest.mark.slow]


def _need(autopilot: str) -> None:
    items = ap.missing(autopilot)
    if items:
        first = items[0].split(":")[0]
        if first.endswith("is not set"):
            pytest.skip(f"{first}: {NO_BINARY[autopilot]}")
        pytest.skip("; ".join(items))


def _run(autopilot: str, scenario: str, out: Path, duration: float | None,
         timeout_s: float) -> tuple[subprocess.CompletedProcess, dict]:
    argv = [*QUADSWARM, "run", "--scenario", scenario, "--out", str(out), "--autopilot",
            autopilot, "--quiet", "--timeout", str(timeout_s)]
    if duration is not None:
        argv += ["--duration", str(duration)]
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("QUADSWARM_") or k in (ap.PX4_BIN_ENV, ap.ARDUPILOT_BIN_ENV)}
    r = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s + 120,
                       cwd=REPO, env=env)
    summary = out / "summary.json"
    return r, json.loads(summary.read_text()) if summary.exists() else {}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_one_vehicle_arms_takes_off_and_holds(tmp_path: Path, autopilot: str) -> None:
    """``hover``: one aircraft; the autopilot takes it from the ground to the scenario's
    altitude, then the agent's attitude setpoints hold it there."""
    _need(autopilot)
    out = tmp_path / "hover"
    r, s = _run(autopilot, "hover", out, 30.0, 600)
    assert r.returncode == 0, r.stderr[-4000:]
    run = json.loads((out / "run.json").read_text())
    assert run["completed"] and run["autopilot"] == autopilot
    assert set(run["exit_codes"].values()) == {0}
    assert s["collision"] is False
    assert max(s["final_position_error_m"]) < 0.5, s


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_paper_scenario_flies_with_the_autopilot(tmp_path: Path, autopilot: str) -> None:
    _need(autopilot)
    out = tmp_path / "paper"
    r, s = _run(autopilot, "paper", out, None, 1800)
    assert r.returncode == 0, r.stderr[-4000:]
    run = json.loads((out / "run.json").read_text())
    assert run["completed"] and run["autopilot"] == autopilot
    assert s["collision"] is False and s["min_separation_m"] > 0.0, s
