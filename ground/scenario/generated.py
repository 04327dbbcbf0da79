"""Generated scenarios: N aircraft on a sphere swapping to antipodal references."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ground.scenario.checks import check_scenario
from ground.scenario.model import (
    MAX_AIRCRAFT,
    MIN_SPHERE_AIRCRAFT,
    REPO_ROOT,
    InitialState,
    Scenario,
    ScenarioError,
    aircraft_cap_reason,
    read_only,
)
from ground.scenario.references import SwarmReference
from ground.scenario.trajectories import Helix, Hold, Piecewise
from ground.scenario.yaw import ConstantYaw
from sitl.model.quaternion import quat_from_euler


def _fibonacci_sphere(n: int) -> np.ndarray:
    """n nearly uniform unit vectors (Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * np.arange(n)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def generate_sphere_scenario(n: int, *, base: Scenario | None = None) -> Scenario:
    """n aircraft on a sphere swapping to antipodal references, like Section V.

    Start ``R l_i + [0, 0, 2R]``, reference ``-R l_i + [0, 0, 2R]`` held until 40 s, then the
    paper's helix (radius 25 m, -0.05 rad/s, climb 0.5 m/s; errata item 4) from the centre.
    ``l_i`` are Fibonacci points; R >= 25 m is chosen so that (32) holds with ``base``'s
    gains (b <= min l_ij^T K l_ij, with 10 % margin), which also gives chi_ij(0) > a.
    Attitudes follow the paper's ``[4, -4, 1] pi / (6 i)``. Airframe, gains and rates come
    from ``base`` (default: the ``paper`` scenario).
    """
    name = f"sphere-{n}"
    if n < MIN_SPHERE_AIRCRAFT:
        raise ScenarioError(name, "N", f"a generated sphere needs {MIN_SPHERE_AIRCRAFT}.."
                            f"{MAX_AIRCRAFT} aircraft, got {n} (one aircraft: use 'hover')")
    if n > MAX_AIRCRAFT:  # refused before the O(N^2) spacing below
        raise ScenarioError(name, "N", aircraft_cap_reason(n))
    if base is None:
        from ground.scenario.loader import load_scenario  # the loader names sphere-N here

        base = load_scenario(REPO_ROOT / "scenarios" / "paper.toml")
    l = _fibonacci_sphere(n)
    d2 = min(float(np.sum((l[i] - l[j]) ** 2)) for i in range(n) for j in range(i + 1, n))
    kmin = float(np.min(base.gains.K))
    R = max(25.0, math.ceil(math.sqrt(1.1 * base.gains.b / (kmin * d2)) * 2.0) / 2.0)
    top = np.array([0.0, 0.0, 2.0 * R])
    radius = 25.0
    centre = Piecewise(
        [
            (0.0, Hold(top)),
            (40.0, Helix(top + [0.0, -radius, 0.0], radius, -0.05, math.pi / 2, 0.5, 40.0)),
        ]
    )
    reference = SwarmReference(centre, -R * l, ConstantYaw(0.0))
    inits = []
    for i in range(1, n + 1):
        e = np.array([4.0, -4.0, 1.0]) * math.pi / (6 * i)
        q = np.asarray(quat_from_euler(e[0], e[1], e[2]), dtype=float)
        z3 = np.zeros(3)
        inits.append(InitialState(read_only(R * l[i - 1] + top), read_only(z3), read_only(q),
                                  read_only(z3), read_only(e)))
    af = base.airframes[0]
    s = dataclasses.replace(
        base,
        name=name,
        source=None,
        airframes=tuple(af for _ in range(n)),
        initial=tuple(inits),
        reference=reference,
        description=f"{n} aircraft on a sphere of radius {R:g} m swapping to antipodes",
    )
    check_scenario(s)
    return s
