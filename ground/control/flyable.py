"""The flyable coordination controller: the paper's stage 1 with a bounded attitude stage.

The exact design's stage 2 cannot be flown at 250 Hz with rotors in [0, f_max]
(docs/errata.md, last section). This controller keeps stage 1 exactly — f_i (42), Omega_i
(35) with beta (31), alpha_q (44)-(45), (24) and its exact body rate vartheta (49) — and
replaces stage 2 with the cascade real autopilots use (PX4's multicopter attitude and rate
controllers are the model), each stage with a documented limit:

1. Attitude loop (:func:`attitude_rate_setpoint`). The desired attitude alpha_q is split
   into a reduced attitude (the shortest rotation that aligns the thrust axis R1(q) e3 with
   R1(alpha_q) e3) and a yaw rotation about the new thrust axis that is weighted by
   ``yaw_weight`` < 1, so tilt is corrected first. The body-rate setpoint is
   ``P * 2 sign(qe0) qe_bar`` with ``qe = conj(q) (x) q_mixed``; for yaw_weight = 1 this is
   ``-P 2 sign(z0) zbar`` with ``z = conj(alpha_q) (x) q`` (51). The feed-forward
   R1(z)^T vartheta (vartheta of (49) in the body frame) is added, then every axis is
   limited to ``rate_max``.
2. Rate loop: ``tau = omega x J omega + J (K_rate (omega_sp - omega) + a_ff)`` with the
   exact feed-forward angular acceleration a_ff = d/dt (R1(z)^T vartheta) limited to
   ``accel_ff_max`` per axis.
3. Allocation (67) with rotor limits [f_min, f_max] and thrust priority
   (:func:`allocate_thrust_priority`).

The attitude stage, the rate core and the allocation are the onboard autopilot's
(``sitl.autopilot``: ``attitude_stage``, ``rate_torque``, ``allocate_thrust_priority``),
shared so that this link and the vehicle fly the same code; they are re-exported here.

The barrier beta (31) is infinite for chi_ij <= a. A discrete controller with a real
attitude lag can land there (a reference jump such as (69)'s at t = 40 s moves every
velocity error at once and can drop chi_ij below a). Below ``chi_floor = a +
guard_fraction (b - a)`` beta is continued by its cubic Taylor polynomial at the floor (so
beta' is C^2, finite, and still grows as chi falls) and every such step is counted: the
collision guarantee of the paper is then no longer a theorem, only a strong repulsion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ground.control.exact import (
    D_ATT_ERR,
    D_V2,
    D_VT_B,
    D_VT_B_DOT,
    D_WBAR,
    D_WBAR_DOT,
    body_feedforward_t,
)
from sitl.autopilot.allocation import (  # moved to the onboard autopilot; re-exported
    SAT_CLAMP,
    SAT_COLLECTIVE,
    SAT_ROLL_PITCH,
    SAT_YAW,
    allocate_thrust_priority,
)
from sitl.autopilot.attitude import _shortest_arc, attitude_rate_setpoint, attitude_stage_t
from sitl.autopilot.rate import rate_torque_t
from sitl.model.quaternion import m9

if TYPE_CHECKING:  # params imports FlyableGains from here
    from ground.control.params import ControlParams

_JIT = {"cache": True}

# The allocation's saturation flags (SAT_*, a bit field) live in sitl.autopilot.allocation.


@dataclass(frozen=True)
class FlyableGains:
    """Attitude/rate gains for the paper's airframe (J = 1e-3 diag(5,5,9) kg m^2, m = 0.5 kg,
    L = 0.25 m, E_a = 0.05 m, f_max = 4 N per rotor).

    attitude_p: body-rate setpoint per rad of attitude error, (roll, pitch, yaw) [1/s]
    yaw_weight: weight of yaw relative to tilt in the attitude error, in (0, 1]
    rate_k: rate-loop bandwidth per axis [rad/s]: tau = J k (omega_sp - omega) + ...
    rate_max: body-rate setpoint limit per axis [rad/s]
    accel_ff_max: limit of the feed-forward angular acceleration per axis [rad/s^2]
    guard_fraction: finite guard of beta at chi = a + guard_fraction (b - a)
    """

    attitude_p: tuple[float, float, float] = (8.0, 8.0, 4.0)
    yaw_weight: float = 0.4
    rate_k: tuple[float, float, float] = (25.0, 25.0, 10.0)
    rate_max: tuple[float, float, float] = (10.0, 10.0, 5.0)
    accel_ff_max: float = 40.0
    guard_fraction: float = 0.05

    def arrays(self) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float]:
        return (np.asarray(self.attitude_p, float), float(self.yaw_weight),
                np.asarray(self.rate_k, float), np.asarray(self.rate_max, float),
                float(self.accel_ff_max))


@njit(**_JIT)
def flyable_stage2(
    s1: np.ndarray, q: np.ndarray, w: np.ndarray, cp: ControlParams, i: int,
    out_diag: np.ndarray,
) -> np.ndarray:
    """Bounded attitude stage (module docstring, steps 1-2): body torque of one aircraft.

    out_diag (exact.DIAG_SIZE): attitude error terms (z0-1)^2 + |zbar|^2, the attitude
    error angle, the rate setpoint (in the omegabar slot), R1(z)^T vartheta and its
    derivative. cp: the controller's parameters (:class:`ground.control.params.ControlParams`),
    the aircraft is its row ``i``.
    """
    J, P, yaw_weight, rate_k = m9(cp.J[i]), cp.P, cp.yaw_weight, cp.rate_k
    rate_max, accel_ff_max = cp.rate_max, cp.accel_ff_max
    # tuples throughout (the array forms' arithmetic, no allocation but tau)
    alpha_q, _, z, vt_b, vt_b_dot = body_feedforward_t(s1, q, w)
    rate_sp = attitude_stage_t(q, alpha_q, P, yaw_weight, vt_b, rate_max)
    a_ff = (min(accel_ff_max, max(-accel_ff_max, vt_b_dot[0])),
            min(accel_ff_max, max(-accel_ff_max, vt_b_dot[1])),
            min(accel_ff_max, max(-accel_ff_max, vt_b_dot[2])))
    # the autopilot's rate core, K_I = K_D = 0
    t = rate_torque_t(w, rate_sp, J, rate_k, a_ff)
    tau = np.empty(3)
    for k in range(3):
        tau[k] = t[k]
    out_diag[D_V2] = (z[0] - 1.0) ** 2 + z[1] ** 2 + z[2] ** 2 + z[3] ** 2
    out_diag[D_ATT_ERR] = 2.0 * math.atan2(math.sqrt(z[1] ** 2 + z[2] ** 2 + z[3] ** 2),
                                         abs(z[0]))
    for k in range(3):
        out_diag[D_WBAR + k] = rate_sp[k]
        out_diag[D_WBAR_DOT + k] = 0.0
        out_diag[D_VT_B + k] = vt_b[k]
        out_diag[D_VT_B_DOT + k] = vt_b_dot[k]
    return tau


__all__ = ["FlyableGains", "flyable_stage2", "SAT_COLLECTIVE", "SAT_ROLL_PITCH", "SAT_YAW",
           "SAT_CLAMP", "allocate_thrust_priority", "attitude_rate_setpoint", "_shortest_arc"]
