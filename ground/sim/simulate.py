"""Transitional: the old import path of the in-process simulations (issue 11).

The code lives in :mod:`ground.sim.exact` (``run_exact``), :mod:`ground.sim.fixed_step`
(``run_fixed_step``), :mod:`ground.sim.model` (``SwarmModel``, ``Diagnostics``,
``SimResult``) and :mod:`ground.sim.progress` (``Progress``). This module goes once
ground/cli.py, ground/bench/run.py, ground/service/service.py, tests/test_ground.py and
tests/test_netns.py import from there.
"""

from __future__ import annotations

from ground.sim.exact import run_exact
from ground.sim.fixed_step import run_fixed_step
from ground.sim.model import Diagnostics, SimResult, SwarmModel
from ground.sim.progress import Progress

__all__ = ["Diagnostics", "Progress", "SimResult", "SwarmModel", "run_exact", "run_fixed_step"]
