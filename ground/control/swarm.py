"""The controller of N aircraft evaluated centrally on the swarm state, and the per-aircraft
command every form of the controller shares.

:func:`swarm_stage1` runs stage 1 of every aircraft in three passes (order 0 gives every
f_j and so every acceleration, order 1 every fdot_j and so every jerk, order 2 everything;
:mod:`ground.control.exact`). :func:`aircraft_command` is stage 2 and the rotor
allocation of one aircraft, for the exact design ((58), (67)) or the flyable one (bounded
attitude stage and thrust-priority allocation, :mod:`ground.control.flyable`); the
centralised loop (:func:`swarm_control`), the per-agent passes (:mod:`ground.control.agent`)
and the batched passes (:mod:`ground.control.batch`) all call it, so the four forms compute
the same numbers from the same states. Which design runs is ``cp.flyable`` of the
:class:`ground.control.params.ControlParams`.

The attitude link (``--link attitude``, docs/attitude-link.md) stops after stage 1: each
aircraft's setpoint is its desired attitude alpha_q (44)-(45), (24), its stage-1 thrust f
(42) normalised by 4 f_max, and the yaw-rate feed-forward, the earth-z component of the
desired attitude's angular velocity R1(alpha_q) vartheta (49)
(:func:`attitude_setpoint`, rows in the ``AT_*`` layout); the vehicle's onboard autopilot
(``sitl.autopilot``) flies it. :func:`wire_setpoint` is that setpoint as the vehicle
decodes SET_ATTITUDE_TARGET (float32 fields, NED/FRD and back, the quaternion
normalised): the arithmetic of ``protocol.setpoints`` repeated in compiled code (this
package may not import the wire layer; tests/test_attitude_link.py keeps the two equal).

Pure math: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ground.control.exact import (
    D_ATT_ERR,
    D_V2,
    D_VT_B,
    D_VT_B_DOT,
    D_WBAR,
    D_WBAR_DOT,
    S1_F,
    allocate_rotors,
    body_feedforward_t,
    desired_attitude_t,
    stage1,
    stage2_exact,
    thrust_derivative_t,
)
from ground.control.flyable import allocate_thrust_priority, flyable_stage2
from ground.control.params import ControlParams
from sitl.model.quaternion import R1_t, quat_multiply_t, quat_normalize
from sitl.model.state import POS, QUAT, RATE, VEL

_JIT = {"cache": True}

# An attitude setpoint row (paper frames): quaternion body -> earth (4), collective thrust
# normalised by 4 f_max in [0, 1], yaw-rate feed-forward about earth z (up) [rad/s].
AT_Q = 0
AT_THRUST = 4
AT_YAWRATE = 5
AT_SIZE = 6
#: 1/sqrt(2) of the NED/FRD <-> ENU/FLU quaternion map (protocol.frames.S)
_S = 1.0 / math.sqrt(2.0)


@njit(**_JIT)
def aircraft_command(s1: np.ndarray, q: np.ndarray, w: np.ndarray, cp: ControlParams, i: int,
                     diag: np.ndarray) -> tuple[np.ndarray, int]:
    """Stage 2 and the rotor thrusts (4,) in N of aircraft row ``i`` from its stage-1 row;
    with the allocation's SAT_* flags (flyable; 0 for the exact design). ``diag`` receives
    the stage-2 diagnostics (``D_*`` layout)."""
    if cp.flyable:
        tau = flyable_stage2(s1, q, w, cp, i, diag)
        return allocate_thrust_priority(s1[S1_F], tau, cp.L[i], cp.E[i], cp.f_min[i],
                                        cp.f_max[i])
    f, tau = stage2_exact(s1, q, w, cp, i, diag)
    return allocate_rotors(f, tau, cp.L[i], cp.E[i]), 0


@njit(**_JIT)
def swarm_stage1(
    P: np.ndarray, V: np.ndarray, Q: np.ndarray, W: np.ndarray,
    eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
    S1: np.ndarray, ACC: np.ndarray, JERK: np.ndarray,
) -> None:
    """Stage 1 of every aircraft in three passes (module docstring), centralised.

    Aircraft i only sees row i of P, V, Q, W and of its reference plus neighbour positions,
    velocities, accelerations and jerks. The thrust that produces an aircraft's acceleration
    is its stage-1 f, limited to ``cp.f_cap[i]`` (inf for the exact design's ideal rotors; a
    capped thrust has zero rate).
    Fills S1 (N, S1_SIZE) and the accelerations/jerks ACC, JERK (N,3).
    """
    n = P.shape[0]
    ACC[:] = 0.0
    JERK[:] = 0.0
    no_chi = np.empty(0)
    for order in range(3):
        for i in range(n):
            stage1(P[i], V[i], ACC[i], JERK[i], P, V, ACC, JERK, i, eta_d[i], psi_d[i],
                   cp, i, S1[i], no_chi)
        if order == 2:
            break
        for i in range(n):
            d = thrust_derivative_t(order, Q[i], W[i], S1[i], cp, i)
            D = ACC if order == 0 else JERK
            D[i, 0], D[i, 1], D[i, 2] = d[0], d[1], d[2]


@njit(**_JIT)
def unpack_swarm(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities, unit quaternions and body rates of a swarm state (N,13)."""
    n = X.shape[0]
    Q = np.empty((n, 4))
    for i in range(n):
        Q[i] = quat_normalize(X[i, QUAT])
    return X[:, POS].copy(), X[:, VEL].copy(), Q, X[:, RATE].copy()


@njit(**_JIT)
def swarm_control(
    X: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
    S1: np.ndarray, ROTOR: np.ndarray, DIAG: np.ndarray, SAT: np.ndarray,
) -> None:
    """The controller of every aircraft on swarm state X (N,13): rotor thrusts ROTOR (N,4).

    Stage 1 as in the exact design (three passes for accelerations and jerks); with the
    flyable parameters each aircraft's applied thrust is capped at 4 f_max and beta has its
    finite guard at chi_floor. Writes S1 (stage-1 rows), ROTOR, DIAG (N, DIAG_SIZE) and the
    allocation's SAT_* flags SAT (N,).
    """
    n = X.shape[0]
    P, V, Q, W = unpack_swarm(X)
    ACC = np.empty((n, 3))
    JERK = np.empty((n, 3))
    swarm_stage1(P, V, Q, W, eta_d, psi_d, cp, S1, ACC, JERK)
    for i in range(n):
        rot, flags = aircraft_command(S1[i], Q[i], W[i], cp, i, DIAG[i])
        ROTOR[i] = rot
        SAT[i] = flags


# -- the attitude link ----------------------------------------------------------------------
@njit(**_JIT)
def attitude_setpoint(s1: np.ndarray, cp: ControlParams, i: int, lead: np.ndarray,
                      out: np.ndarray) -> None:
    """The attitude setpoint (``AT_*`` row ``out``) of aircraft row ``i`` from its stage-1
    row: alpha_q, f / (4 f_max) limited to [0, 1], and the yaw-rate feed-forward
    ``yr = (R1(alpha_q) vartheta)_z`` (module docstring).

    ``lead`` (3,) [s]: the attitude lead that carries the rest of the feed-forward, which
    SET_ATTITUDE_TARGET cannot (PX4 reads only a yaw rate with an attitude): the body rate
    of alpha_q without its earth-z part, ``r = vartheta - yr R1(alpha_q)^T e3``, is turned
    into the rotation ``d = lead * r`` and the attitude sent is ``alpha_q (x) exp(d / 2)``.
    With ``lead = 1 / (MC_ROLL_P, MC_PITCH_P, MC_YAW_P MC_YAW_WEIGHT)`` the vehicle's
    attitude P loop, tracking alpha_q, asks for the rate ``r + yr R1^T e3 = vartheta``: the
    full feed-forward (to first order in d). ``lead = 0``: alpha_q itself."""
    alpha_q, vt, _ = desired_attitude_t(s1)
    thrust = s1[S1_F] / (4.0 * cp.f_max[i])
    Ra = R1_t(alpha_q)
    yr = Ra[6] * vt[0] + Ra[7] * vt[1] + Ra[8] * vt[2]
    q = alpha_q
    if lead[0] != 0.0 or lead[1] != 0.0 or lead[2] != 0.0:
        d = (lead[0] * (vt[0] - yr * Ra[6]), lead[1] * (vt[1] - yr * Ra[7]),
             lead[2] * (vt[2] - yr * Ra[8]))
        ang = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        if ang > 0.0:
            sh = math.sin(0.5 * ang) / ang
            q = quat_multiply_t(alpha_q, (math.cos(0.5 * ang), sh * d[0], sh * d[1],
                                          sh * d[2]))
    for k in range(4):
        out[AT_Q + k] = q[k]
    out[AT_THRUST] = min(1.0, max(0.0, thrust))
    out[AT_YAWRATE] = yr


@njit(**_JIT)
def wire_setpoint(at: np.ndarray, out: np.ndarray) -> None:
    """The setpoint ``at`` as the vehicle flies it after SET_ATTITUDE_TARGET: q to NED/FRD
    (protocol.frames), each field rounded to float32, the quaternion normalised and mapped
    back (protocol.setpoints.attitude_target_to_paper); the same operations in the same
    order, so the same bits."""
    w, x, y, z = at[AT_Q], at[AT_Q + 1], at[AT_Q + 2], at[AT_Q + 3]
    a = np.float64(np.float32(_S * (w + z)))
    b = np.float64(np.float32(_S * (x + y)))
    c = np.float64(np.float32(_S * (x - y)))
    d = np.float64(np.float32(_S * (w - z)))
    n = math.sqrt(a * a + b * b + c * c + d * d)
    a, b, c, d = a / n, b / n, c / n, d / n
    out[AT_Q] = _S * (a + d)
    out[AT_Q + 1] = _S * (b + c)
    out[AT_Q + 2] = _S * (b - c)
    out[AT_Q + 3] = _S * (a - d)
    out[AT_THRUST] = np.float64(np.float32(at[AT_THRUST]))
    out[AT_YAWRATE] = -np.float64(np.float32(-at[AT_YAWRATE]))


@njit(**_JIT)
def attitude_diagnostics(s1: np.ndarray, q: np.ndarray, w: np.ndarray, diag: np.ndarray
                         ) -> None:
    """The stage-2 diagnostics (``D_*``) the log and V2 read, for the attitude link: the
    attitude error terms and angle of z = conj(alpha_q) (x) q and R1(z)^T vartheta with its
    derivative (what the rotor link would feed forward); no rate setpoint (onboard)."""
    _, _, z, vt_b, vt_b_dot = body_feedforward_t(s1, q, w)
    diag[D_V2] = (z[0] - 1.0) ** 2 + z[1] ** 2 + z[2] ** 2 + z[3] ** 2
    diag[D_ATT_ERR] = 2.0 * math.atan2(math.sqrt(z[1] ** 2 + z[2] ** 2 + z[3] ** 2), abs(z[0]))
    for k in range(3):
        diag[D_WBAR + k] = 0.0
        diag[D_WBAR_DOT + k] = 0.0
        diag[D_VT_B + k] = vt_b[k]
        diag[D_VT_B_DOT + k] = vt_b_dot[k]


@njit(**_JIT)
def swarm_attitude(
    X: np.ndarray, eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams,
    LEAD: np.ndarray, S1: np.ndarray, AT: np.ndarray, DIAG: np.ndarray,
) -> None:
    """Stage 1 of every aircraft on swarm state X (N,13), as :func:`swarm_control`, and
    each aircraft's attitude setpoint AT (N, AT_SIZE) (:func:`attitude_setpoint` with lead
    row LEAD[i], not yet rounded for the wire) and diagnostics DIAG."""
    n = X.shape[0]
    P, V, Q, W = unpack_swarm(X)
    ACC = np.empty((n, 3))
    JERK = np.empty((n, 3))
    swarm_stage1(P, V, Q, W, eta_d, psi_d, cp, S1, ACC, JERK)
    for i in range(n):
        attitude_setpoint(S1[i], cp, i, LEAD[i], AT[i])
        attitude_diagnostics(S1[i], Q[i], W[i], DIAG[i])
