"""The scenario: airframes, initial states, references, gains and run settings.

Plain frozen data (arrays read-only); :mod:`ground.scenario.loader` reads one from TOML,
:mod:`ground.scenario.checks` checks it. Pure data: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground.scenario.references import SwarmReference
from sitl.model.airframe import AirframeParams

#: ``exact_method`` values: the explicit Runge-Kutta methods of scipy's solve_ivp
EXACT_METHODS = ("RK45", "RK23", "DOP853")
#: scipy's implicit methods, refused: each would need the Jacobian of the N x 13 closed loop
IMPLICIT_METHODS = ("Radau", "BDF", "LSODA")
REPO_ROOT = Path(__file__).resolve().parents[2]
QUAT_TOL = 1e-6  # |q| tolerance of an initial quaternion
#: most aircraft of a scenario: a distributed run starts one airframe process per aircraft
#: (~174 MB resident each today: Python, numpy, numba and the compiled physics), so 128
#: already need ~22 GB; the in-process modes' pairwise terms also grow as N^2
MAX_AIRCRAFT = 128
#: resident memory of one airframe process (measured, quadswarm airframe, lockstep hover)
AIRFRAME_PROCESS_MB = 174
#: fewest aircraft of a generated sphere (one aircraft has no antipode: use ``hover``)
MIN_SPHERE_AIRCRAFT = 2


def aircraft_cap_reason(n: int) -> str:
    """Why ``n`` aircraft (> :data:`MAX_AIRCRAFT`) are refused, with the memory they need."""
    gb = n * AIRFRAME_PROCESS_MB / 1000.0
    return (f"{n} aircraft exceed the cap of {MAX_AIRCRAFT}: a distributed run starts one "
            f"airframe process per aircraft, ~{AIRFRAME_PROCESS_MB} MB each, ~{gb:.3g} GB "
            f"for {n}")


class ScenarioError(ValueError):
    """A bad scenario: ``"<file>: <key>: <reason>"``."""

    def __init__(self, file: str | Path | None, key: str, reason: str) -> None:
        self.file = str(file) if file is not None else "<scenario>"
        self.key = key
        self.reason = reason
        super().__init__(f"{self.file}: {key}: {reason}")


def read_only(a: np.ndarray) -> np.ndarray:
    """A read-only float copy (scenarios are immutable)."""
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Gains:
    """Controller gains of (31)-(32), (38), (58); ``rho`` is the varrho of (9)/(40)."""

    K: np.ndarray
    C1: np.ndarray
    c2: float
    Gamma: np.ndarray
    d: float
    a: float
    b: float
    rho: float


@dataclass(frozen=True, eq=False)
class InitialState:
    """Initial state of one aircraft; ``euler_rad`` as given (continuous-branch seed)."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    quaternion: np.ndarray
    body_rate_rad_s: np.ndarray
    euler_rad: np.ndarray


@dataclass(frozen=True, eq=False)
class Scenario:
    """Everything needed to run one simulation."""

    name: str
    source: Path | None
    g: float
    duration_s: float
    airframes: tuple[AirframeParams, ...]
    initial: tuple[InitialState, ...]
    reference: SwarmReference
    gains: Gains
    controller: str = "exact"
    physics_rate_hz: float = 1000.0
    control_rate_hz: float = 250.0
    output_rate_hz: float = 50.0
    exact_method: str = "RK45"
    exact_rtol: float = 1e-7
    exact_atol: float = 1e-9
    description: str = ""

    @property
    def n_aircraft(self) -> int:
        return len(self.initial)
