"""One aircraft's controller as a distributed agent computes it: three staged passes.

The exact derivatives of stage 1 need the neighbours' accelerations and jerks, which depend
on the neighbours' own stage-1 results. An agent therefore evaluates stage 1 in three
passes, exchanging what the next pass needs in between (over Zenoh in the ground service):

1. ``pass_acceleration``: own and neighbour positions/velocities -> own acceleration
   (stage-1 thrust f applied along the current thrust axis).
2. ``pass_jerk``: + neighbour accelerations -> own jerk (needs fdot).
3. ``command``: + neighbour jerks -> the full stage-1 row, then stage 2 and the rotor
   thrusts (flyable: bounded attitude stage and thrust-priority allocation; exact:
   (58) and (67)).

Each pass is the centralised :func:`ground.control.exact.swarm_stage1` restricted to one
aircraft, with the neighbours given in ascending id order: a distributed run computes the
same numbers as an in-process run fed the same states. Neighbours whose chi_ij >= b are
skipped after one dot product, so their acceleration and jerk are never read: an agent
need not wait for them in passes 2 and 3 (``AircraftControl.chi`` after pass 1 says which).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from ground.control.exact import (
    DIAG_SIZE,
    S1_F,
    S1_SIZE,
    allocate_rotors,
    stage1,
    stage2_exact,
    thrust_derivative,
)
from ground.control.flyable import FlyableGains, allocate_thrust_priority, flyable_stage2

_JIT = {"cache": True}
_NO_CHI = np.empty(0)


@njit(**_JIT)
def _unit(q: np.ndarray) -> np.ndarray:
    # the same normalisation as the centralised kernels, bit for bit
    return q / math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)


@dataclass
class AircraftControl:
    """Stage-1 passes and stage 2 of one aircraft; holds its parameters and gains."""

    mass_kg: float
    inertia_kg_m2: np.ndarray
    arm_length_m: float
    yaw_coefficient_m: float
    rotor_min_n: float
    rotor_max_n: float
    g: float
    gains: object  # ground.scenario.loader.Gains
    controller: str = "flyable"
    flyable: FlyableGains | None = None

    def __post_init__(self) -> None:
        gn = self.gains
        self.K = np.asarray(gn.K, float)
        self.C1 = np.asarray(gn.C1, float)
        self.Gamma = np.asarray(gn.Gamma, float)
        self.d, self.a, self.b, self.c2 = float(gn.d), float(gn.a), float(gn.b), float(gn.c2)
        self.J = np.ascontiguousarray(self.inertia_kg_m2, dtype=float)
        if self.controller == "flyable":
            fl = self.flyable or FlyableGains()
            self.fly = fl.arrays()
            self.chi_floor = self.a + fl.guard_fraction * (self.b - self.a)
            self.f_cap = 4.0 * self.rotor_max_n
        else:
            self.fly = None
            self.chi_floor = -math.inf
            self.f_cap = math.inf
        self.s1 = np.empty(S1_SIZE)
        self.diag = np.empty(DIAG_SIZE)

    def _stage1(self, p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d,
                chi_out=_NO_CHI) -> np.ndarray:
        stage1(p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, -1, eta_d, psi_d, self.mass_kg,
               self.g, self.K, self.C1, self.d, self.a, self.b, self.chi_floor, self.s1,
               chi_out)
        return self.s1

    def pass_acceleration(self, p, v, q, w, nb_p, nb_v, eta_d, psi_d) -> np.ndarray:
        """Own acceleration; also sets ``self.chi`` (chi_ij of each neighbour, exactly as
        stage 1 evaluated it: ``chi < b`` are the neighbours whose derivatives it reads)."""
        q = _unit(q)
        z = np.zeros(3)
        zn = np.zeros_like(nb_p)
        self.chi = np.empty(len(nb_p))
        s1 = self._stage1(p, v, z, z, nb_p, nb_v, zn, zn, eta_d, psi_d, self.chi)
        return thrust_derivative(0, q, w, s1, self.mass_kg, self.f_cap, self.g)

    def pass_jerk(self, p, v, q, w, acc, nb_p, nb_v, nb_a, eta_d, psi_d) -> np.ndarray:
        q = _unit(q)
        s1 = self._stage1(p, v, acc, np.zeros(3), nb_p, nb_v, nb_a, np.zeros_like(nb_p),
                          eta_d, psi_d)
        return thrust_derivative(1, q, w, s1, self.mass_kg, self.f_cap, self.g)

    def command(self, p, v, q, w, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d
                ) -> tuple[np.ndarray, int]:
        """Rotor thrusts (4,) in N and the allocation's saturation flags."""
        q = _unit(q)
        s1 = self._stage1(p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d)
        if self.fly is not None:
            P, yw, rk, rm, am = self.fly
            tau = flyable_stage2(s1, q, w, self.J, P, yw, rk, rm, am, self.diag)
            return allocate_thrust_priority(s1[S1_F], tau, self.arm_length_m,
                                            self.yaw_coefficient_m, self.rotor_min_n,
                                            self.rotor_max_n)
        f, tau = stage2_exact(s1, q, w, self.mass_kg, self.J, self.c2, self.Gamma, self.diag)
        return allocate_rotors(f, tau, self.arm_length_m, self.yaw_coefficient_m), 0
