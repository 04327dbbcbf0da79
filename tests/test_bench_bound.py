"""The compiled bound of ``quadswarm bench run`` (ground.bench.bound): its measured parts
are of the real frames and bodies, and the bound adds them as the module says."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.bench.bound import RATE_HZ, compiled_bound, physics_cost, signing_cost
from ground.scenario.loader import load_scenario


def test_signing_cost_hashes_the_frames_of_the_wire():
    sig = signing_cost(reps=200)
    # the sizes the ground and the airframe send every step (docs/protocol.md): a signed
    # ODOMETRY of 258 bytes, a signed HIL_ACTUATOR_CONTROLS of 106
    assert sig["odometry_frame_bytes"] == 258 and sig["controls_frame_bytes"] == 106
    assert 0.0 < sig["odometry_us"] < 1e4 and 0.0 < sig["controls_us"] < 1e4


@pytest.mark.parametrize("rows", [1, 3, 8])
def test_physics_cost_steps_flying_bodies(rows):
    us = physics_cost(load_scenario("paper"), rows, reps=20)  # 8 rows: the six repeated
    assert math.isfinite(us) and us > 0.0


def test_physics_cost_refuses_no_rows():
    with pytest.raises(ValueError, match="at least 1"):
        physics_cost(load_scenario("paper"), 0)


def test_compiled_bound_adds_the_parts_of_the_critical_path():
    row = {"n_aircraft": 24, "airframes_per_process": 12, "loop_wall_s": 10.0, "sim_s": 5.0,
           "ground_step_profile_us": {"control": 300.0, "publish": 90.0,
                                      "inner": {"kernels": 200.0, "derivative_puts": 40.0}}}
    sig = {"odometry_us": 2.0, "controls_us": 1.0}
    b = compiled_bound(row, 300.0, sig, 60.0)
    # the ground signs 24 commands and checks one telemetry message; a host signs its 12
    # telemetry messages and checks one command
    assert b["signing_us"] == pytest.approx(25 * 1.0 + 13 * 2.0)
    parts = [b[k] for k in ("floor_us", "kernels_us", "derivative_puts_us", "signing_us",
                            "physics_us")]
    assert parts == [300.0, 200.0, 40.0, 51.0, 60.0]
    assert b["bound_us"] == pytest.approx(sum(parts))
    assert b["step_us"] == pytest.approx(1e6 * 10.0 / (5.0 * RATE_HZ))  # 8000 us
    assert b["bound_real_time_factor"] == pytest.approx(1e6 / (RATE_HZ * sum(parts)))
    assert b["python_share"] == pytest.approx(1.0 - sum(parts) / 8000.0)
    assert np.isfinite(list(b.values())).all()


def test_compiled_bound_of_a_summary_without_the_inner_parts():
    """A summary of before the inner parts were measured: the bound without them (lower
    still), never an error."""
    row = {"n_aircraft": 6, "airframes_per_process": 1, "loop_wall_s": 1.0, "sim_s": 1.0,
           "ground_step_profile_us": {}}
    b = compiled_bound(row, 100.0, {"odometry_us": 1.0, "controls_us": 1.0}, 5.0)
    assert b["kernels_us"] == 0.0 and b["bound_us"] == pytest.approx(100.0 + 7.0 + 2.0 + 5.0)
