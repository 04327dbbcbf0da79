"""One aircraft's controller as a distributed agent computes it: three staged passes.

The exact derivatives of stage 1 need the neighbours' accelerations and jerks, which depend
on the neighbours' own stage-1 results. An agent therefore evaluates stage 1 in three
passes, exchanging what the next pass needs in between (over Zenoh in the ground service):

1. ``pass_acceleration``: own and neighbour positions/velocities -> own acceleration
   (stage-1 thrust f applied along the current thrust axis).
2. ``pass_jerk``: + neighbour accelerations -> own jerk (needs fdot).
3. ``command``: + neighbour jerks -> the full stage-1 row, then stage 2 and the rotor
   thrusts (:func:`ground.control.swarm.aircraft_command`: flyable: bounded attitude stage
   and thrust-priority allocation; exact: (58) and (67)); or, for the attitude link,
   ``setpoint``: the full stage-1 row and the attitude setpoint
   (:func:`ground.control.swarm.attitude_setpoint`) the vehicle's autopilot flies.

Each pass is the centralised :func:`ground.control.swarm.swarm_stage1` restricted to one
aircraft, with the neighbours given in ascending id order: a distributed run computes the
same numbers as an in-process run fed the same states. Neighbours whose chi_ij >= b are
skipped after one dot product, so their acceleration and jerk are never read: an agent
need not wait for them in passes 2 and 3 (``AircraftControl.chi`` after pass 1 says which).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ground.control.exact import DIAG_SIZE, S1_SIZE, stage1, thrust_derivative
from ground.control.flyable import FlyableGains
from ground.control.params import ControlParams, control_params
from ground.control.swarm import AT_SIZE, aircraft_command, attitude_setpoint
from sitl.model.quaternion import quat_normalize

_NO_CHI = np.empty(0)


@dataclass
class AircraftControl:
    """Stage-1 passes and stage 2 of one aircraft; holds its parameters and gains.

    ``params`` (:class:`ground.control.params.ControlParams` of this one aircraft) is built
    from the fields; the kernels read nothing else.
    """

    mass_kg: float
    inertia_kg_m2: np.ndarray
    arm_length_m: float
    yaw_coefficient_m: float
    rotor_min_n: float
    rotor_max_n: float
    g: float
    gains: object  # ground.scenario.model.Gains
    controller: str = "flyable"
    flyable: FlyableGains | None = None

    def __post_init__(self) -> None:
        self.params: ControlParams = control_params(
            self.gains, self.controller, mass_kg=self.mass_kg,
            inertia_kg_m2=self.inertia_kg_m2, arm_length_m=self.arm_length_m,
            yaw_coefficient_m=self.yaw_coefficient_m, rotor_min_n=self.rotor_min_n,
            rotor_max_n=self.rotor_max_n, g=self.g, flyable=self.flyable)
        self.s1 = np.empty(S1_SIZE)
        self.diag = np.empty(DIAG_SIZE)
        self.chi = np.empty(0)

    def _stage1(self, p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d,
                chi_out=_NO_CHI) -> np.ndarray:
        stage1(p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, -1, eta_d, psi_d, self.params, 0,
               self.s1, chi_out)
        return self.s1

    def pass_acceleration(self, p, v, q, w, nb_p, nb_v, eta_d, psi_d) -> np.ndarray:
        """Own acceleration; also sets ``self.chi`` (chi_ij of each neighbour, exactly as
        stage 1 evaluated it: ``chi < b`` are the neighbours whose derivatives it reads)."""
        q = quat_normalize(q)
        z = np.zeros(3)
        zn = np.zeros_like(nb_p)
        self.chi = np.empty(len(nb_p))
        s1 = self._stage1(p, v, z, z, nb_p, nb_v, zn, zn, eta_d, psi_d, self.chi)
        return thrust_derivative(0, q, w, s1, self.params, 0)

    def pass_jerk(self, p, v, q, w, acc, nb_p, nb_v, nb_a, eta_d, psi_d) -> np.ndarray:
        q = quat_normalize(q)
        s1 = self._stage1(p, v, acc, np.zeros(3), nb_p, nb_v, nb_a, np.zeros_like(nb_p),
                          eta_d, psi_d)
        return thrust_derivative(1, q, w, s1, self.params, 0)

    def command(self, p, v, q, w, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d
                ) -> tuple[np.ndarray, int]:
        """Rotor thrusts (4,) in N and the allocation's saturation flags."""
        q = quat_normalize(q)
        s1 = self._stage1(p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d)
        rotors, flags = aircraft_command(s1, q, w, self.params, 0, self.diag)
        return rotors, int(flags)

    def setpoint(self, p, v, q, w, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d,
                 lead=None) -> np.ndarray:
        """The attitude link's pass 3: the attitude setpoint row (``AT_*`` of
        :mod:`ground.control.swarm`, paper frames, not rounded for the wire); ``lead`` (3,)
        the attitude lead (default none)."""
        s1 = self._stage1(p, v, acc, jerk, nb_p, nb_v, nb_a, nb_j, eta_d, psi_d)
        out = np.empty(AT_SIZE)
        attitude_setpoint(s1, self.params, 0,
                          np.zeros(3) if lead is None else np.asarray(lead, dtype=float), out)
        return out
