"""The physical parameters of one airframe: rigid body (1)-(2) and rotors (3).

A vehicle process is configured with these (``sitl.vehicle``); the ground's scenarios hold
one per aircraft. Pure data: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROTOR_MODELS = ("ideal", "realistic")


@dataclass(frozen=True, eq=False)
class AirframeParams:
    """Rigid-body and rotor parameters of one aircraft ((1)-(3)).

    ``model`` "ideal": signed, unbounded rotors without lag (the paper's); "realistic":
    rotor thrust in [rotor_thrust_min_n, rotor_thrust_max_n] with a first-order lag of
    ``motor_time_constant_s``.
    """

    mass_kg: float
    inertia_kg_m2: np.ndarray  # (3, 3), body FLU
    arm_length_m: float  # L of (3)
    yaw_coefficient_m: float  # E_a of (3)
    rotor_thrust_max_n: float = 4.0
    rotor_thrust_min_n: float = 0.0
    model: str = "ideal"
    motor_time_constant_s: float = 0.0


__all__ = ["AirframeParams", "ROTOR_MODELS"]
