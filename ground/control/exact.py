"""The coordination controller of Section IV (exact design), corrected per docs/errata.md.

Stage 1 (Section IV-A) computes, for aircraft i, the bounded thrust f_i (42), the collision
avoiding Omega_i (35) with beta (31), Phi_i (38) and the desired roll/pitch (44)-(45). It is
written over second-order jets (:mod:`ground.control.jets`), so f, Phi, Omega and alpha come with
their exact first and second time derivatives along the closed loop.

Stage 2 (Section IV-B) computes the torque tau_i (58, corrected) from the error quaternion
z (51), Psibar (59, errata item 3), omegabar (61) and tau_ie (63).

What aircraft i reads (and nothing else): its own state, its own reference (eta_id and
derivatives up to 4th order, psi_id up to 2nd) and its neighbours' position, velocity,
acceleration and jerk — the neighbour arrays of :func:`stage1` (one aircraft's distributed
form: :class:`ground.control.agent.AircraftControl`; the whole swarm's:
:mod:`ground.control.swarm`). Neighbours with chi_ij >= b have
beta = beta' = beta'' = beta''' = 0 (Remark 4.2) and are skipped after one dot product.

Accelerations and jerks depend on stage-1 results of every aircraft, so a swarm evaluation
runs stage 1 in three passes (see :func:`ground.control.swarm.swarm_stage1`): order 0 gives
every f_j and thus every acceleration, order 1 every fdot_j and thus every jerk, order 2
everything. A jet's order k depends only on inputs of order <= k, so each pass is exact for
the orders it keeps.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ground.control import jets as jt
from ground.control.preliminaries import beta_derivatives
from sitl.model.quaternion import (
    R1_t,
    cross_t,
    m9,
    matTvec_t,
    matvec_t,
    quat_conjugate_t,
    quat_from_euler_t,
    quat_multiply_t,
)

if TYPE_CHECKING:  # params imports the flyable gains, which import this module
    from ground.control.params import ControlParams

_JIT = {"cache": True}

# Layout of one aircraft's stage-1 result row (jets are 3 consecutive floats: x, x', x'').
S1_F = 0  # f (42) jet
S1_PHI = 3  # Phi (38): 3 components x 3 orders
S1_OMEGA = 12  # Omega (35): 3 x 3
S1_D = 21  # Delta_i + v_ie * v_ie, the diagonal of (38): 3 x 3
S1_ALPHA = 30  # alpha_phi, alpha_theta, alpha_psi: 3 x 3
S1_REP = 39  # repulsive force -sum_j beta'_ij eta_ij (Fig. 3A), 3
S1_BETA = 42  # sum_j beta_ij (enters V1 (33))
S1_W = 43  # 2 K eta_ie + Delta_i v_ie (enters V1 (33)), 3
S1_CHI_MIN = 46  # smallest chi_ij over neighbours (inf without any)
S1_GUARD = 47  # number of neighbours where the finite guard replaced chi (flyable only)
S1_ACTIVE = 48  # number of neighbours with chi_ij < b (repulsion active)
S1_SIZE = 49

# Layout of one aircraft's stage-2 diagnostics row.
D_V2 = 0  # attitude and rate-error terms of V2 (60)
D_ATT_ERR = 1  # attitude error angle, rad
D_WBAR = 2  # omegabar (61), 3
D_WBAR_DOT = 5  # d/dt omegabar, 3
D_VT_B = 8  # R1(z)^T vartheta, 3
D_VT_B_DOT = 11  # d/dt (R1(z)^T vartheta), 3
DIAG_SIZE = 14


@njit(**_JIT)
def _jet(arr: np.ndarray, k: int) -> jt.Jet:
    return (arr[k], arr[k + 1], arr[k + 2])


@njit(**_JIT)
def _put(arr: np.ndarray, k: int, v: jt.Jet) -> None:
    arr[k] = v[0]
    arr[k + 1] = v[1]
    arr[k + 2] = v[2]


@njit(**_JIT)
def stage1(
    p: np.ndarray, v: np.ndarray, acc: np.ndarray, jerk: np.ndarray,
    nb_p: np.ndarray, nb_v: np.ndarray, nb_a: np.ndarray, nb_j: np.ndarray, skip: int,
    eta_d: np.ndarray, psi_d: np.ndarray, cp: ControlParams, i: int,
    out: np.ndarray, chi_out: np.ndarray,
) -> None:
    """Stage 1 of aircraft i with exact time derivatives; writes a row of layout ``S1_*``.

    p, v, acc, jerk: own position and its derivatives (3,). nb_*: neighbours (M,3); row
    ``skip`` is aircraft i itself when the whole swarm is passed (-1: none).
    eta_d: (5,3) own reference and its derivatives; psi_d: (3,) yaw reference jet.
    cp: the controller's parameters, aircraft i is its row ``i``.
    chi_out: receives chi_ij of every neighbour row (an empty array: not wanted); a
    distributed agent uses it to know which neighbours' derivatives it needs.

    eta_1ie, v_1ie (19); Delta_i (27); chi_ij (26); beta (31); Omega_i (35); Phi_i (38);
    f_i (42); alpha_phi (44); alpha_theta (45); alpha_psi = psi_id (22).
    """
    m, g = cp.mass[i], cp.g[i]
    K, C1, d, a, b, chi_floor = cp.K, cp.C1, cp.d, cp.a, cp.b, cp.chi_floor
    # Tracking errors (19) as jets: e = (e, e', e''), ve = (ve, ve', ve'').
    work = np.empty((7, 3, 3))  # one allocation for every jet vector below
    e = work[0]
    ve = work[1]
    gi = work[2]  # Delta_i v_ie, componentwise ve + 0.5 ve^3
    for k in range(3):
        e[k, 0] = p[k] - eta_d[0, k]
        e[k, 1] = v[k] - eta_d[1, k]
        e[k, 2] = acc[k] - eta_d[2, k]
        ve[k, 0] = v[k] - eta_d[1, k]
        ve[k, 1] = acc[k] - eta_d[2, k]
        ve[k, 2] = jerk[k] - eta_d[3, k]
        vk = (ve[k, 0], ve[k, 1], ve[k, 2])
        gk = jt.add(vk, jt.scale(jt.mul(jt.mul(vk, vk), vk), 0.5))
        gi[k, 0], gi[k, 1], gi[k, 2] = gk

    # Omega_i (35): attractive part, then the pairwise repulsion.
    Om = work[3]
    for k in range(3):
        Om[k, 0] = 2.0 * K[k] * e[k, 0] + gi[k, 0]
        Om[k, 1] = 2.0 * K[k] * e[k, 1] + gi[k, 1]
        Om[k, 2] = 2.0 * K[k] * e[k, 2] + gi[k, 2]
        out[S1_W + k] = Om[k, 0]
    rep = work[6, 0]
    rep[:] = 0.0
    beta_sum = 0.0
    chi_min = math.inf
    n_guard = 0
    n_active = 0
    for j in range(nb_p.shape[0]):
        if j == skip:
            continue
        # chi_ij (26) at order 0 first: most pairs stop here (Remark 4.2).
        chi0 = 0.0
        for k in range(3):
            eij = p[k] - nb_p[j, k]
            vje = nb_v[j, k] - eta_d[1, k]
            gj = vje + 0.5 * vje * vje * vje
            chi0 += eij * (K[k] * eij + gi[k, 0] - gj)
        if j < chi_out.shape[0]:
            chi_out[j] = chi0
        if chi0 < chi_min:
            chi_min = chi0
        if chi0 >= b:
            continue
        n_active += 1
        chi = (0.0, 0.0, 0.0)
        eta_ij = work[4]
        for k in range(3):
            ek = (p[k] - nb_p[j, k], v[k] - nb_v[j, k], acc[k] - nb_a[j, k])
            eta_ij[k, 0], eta_ij[k, 1], eta_ij[k, 2] = ek
            vj = (nb_v[j, k] - eta_d[1, k], nb_a[j, k] - eta_d[2, k], nb_j[j, k] - eta_d[3, k])
            gj = jt.add(vj, jt.scale(jt.mul(jt.mul(vj, vj), vj), 0.5))
            inner = jt.sub(jt.add(jt.scale(ek, K[k]), (gi[k, 0], gi[k, 1], gi[k, 2])), gj)
            chi = jt.add(chi, jt.mul(ek, inner))
        if chi[0] < chi_floor:
            # Finite guard (flyable controller only): below the floor beta is continued by
            # its cubic Taylor polynomial at the floor, so beta' stays C^2 and keeps growing
            # in magnitude as chi falls, but is finite where (31) is infinite.
            n_guard += 1
            b0, b1, b2, b3 = beta_derivatives(chi_floor, d, a, b)
            dl = chi[0] - chi_floor
            b0 = b0 + b1 * dl + 0.5 * b2 * dl * dl + b3 * dl * dl * dl / 6.0
            c1 = b2 + b3 * dl
            bp = (b1 + b2 * dl + 0.5 * b3 * dl * dl, c1 * chi[1],
                  b3 * chi[1] * chi[1] + c1 * chi[2])
        else:
            b0, b1, b2, b3 = beta_derivatives(chi[0], d, a, b)
            bp = (b1, b2 * chi[1], b3 * chi[1] * chi[1] + b2 * chi[2])
        beta_sum += b0
        for k in range(3):
            ek = (eta_ij[k, 0], eta_ij[k, 1], eta_ij[k, 2])
            t = jt.mul(bp, ek)
            Om[k, 0] += t[0]
            Om[k, 1] += t[1]
            Om[k, 2] += t[2]
            rep[k] -= t[0]

    # Phi_i (38) and the diagonal D = Delta_i + v_ie * v_ie.
    Phi = work[5]
    for k in range(3):
        vk = (ve[k, 0], ve[k, 1], ve[k, 2])
        Dk = jt.shift(jt.scale(jt.mul(vk, vk), 1.5), 1.0)
        _put(out, S1_D + 3 * k, Dk)
        Omk = (Om[k, 0], Om[k, 1], Om[k, 2])
        _put(out, S1_OMEGA + 3 * k, Omk)
        num = jt.sub(jt.scale(vk, -2.0 * K[k]), jt.scale(jt.tanh(Omk), C1[k]))
        acc_d = (eta_d[2, k], eta_d[3, k], eta_d[4, k])
        Phk = jt.scale(jt.add(acc_d, jt.div(num, Dk)), m)
        if k == 2:
            Phk = jt.shift(Phk, m * g)
        Phi[k, 0], Phi[k, 1], Phi[k, 2] = Phk
        _put(out, S1_PHI + 3 * k, Phk)

    P1 = (Phi[0, 0], Phi[0, 1], Phi[0, 2])
    P2 = (Phi[1, 0], Phi[1, 1], Phi[1, 2])
    P3 = (Phi[2, 0], Phi[2, 1], Phi[2, 2])
    f = jt.sqrt(jt.add(jt.add(jt.mul(P1, P1), jt.mul(P2, P2)), jt.mul(P3, P3)))  # (42)
    _put(out, S1_F, f)
    psi = (psi_d[0], psi_d[1], psi_d[2])
    sp, cp = jt.sin(psi), jt.cos(psi)
    a_phi = jt.asin(jt.div(jt.sub(jt.mul(sp, P1), jt.mul(cp, P2)), f))  # (44)
    a_theta = jt.atan(jt.div(jt.add(jt.mul(cp, P1), jt.mul(sp, P2)), P3))  # (45)
    _put(out, S1_ALPHA, a_phi)
    _put(out, S1_ALPHA + 3, a_theta)
    _put(out, S1_ALPHA + 6, psi)  # (22)
    out[S1_REP:S1_REP + 3] = rep
    out[S1_BETA] = beta_sum
    out[S1_CHI_MIN] = chi_min
    out[S1_GUARD] = n_guard
    out[S1_ACTIVE] = n_active


@njit(**_JIT)
def desired_attitude_t(s1: np.ndarray):
    """alpha_q (24) and its body-frame rate vartheta (49) with d/dt vartheta, as tuples.

    vartheta = W(alpha_phi, alpha_theta) d/dt alpha_eta2 with W the matrix of (49); its
    derivative by the product rule from the second-order jets of alpha.
    """
    ph, ph1, ph2 = s1[S1_ALPHA], s1[S1_ALPHA + 1], s1[S1_ALPHA + 2]
    th, th1, th2 = s1[S1_ALPHA + 3], s1[S1_ALPHA + 4], s1[S1_ALPHA + 5]
    ps, ps1, ps2 = s1[S1_ALPHA + 6], s1[S1_ALPHA + 7], s1[S1_ALPHA + 8]
    alpha_q = quat_from_euler_t(ph, th, ps)
    sf, cf = math.sin(ph), math.cos(ph)
    st, ct = math.sin(th), math.cos(th)
    vt = (
        ph1 - st * ps1,
        cf * th1 + ct * sf * ps1,
        -sf * th1 + ct * cf * ps1,
    )
    vt_dot = (
        ph2 - ct * th1 * ps1 - st * ps2,
        -sf * ph1 * th1 + cf * th2 + (-st * th1 * sf + ct * cf * ph1) * ps1 + ct * sf * ps2,
        -cf * ph1 * th1 - sf * th2 + (-st * th1 * cf - ct * sf * ph1) * ps1 + ct * cf * ps2,
    )
    return alpha_q, vt, vt_dot


@njit(**_JIT)
def desired_attitude(s1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`desired_attitude_t` as arrays: alpha_q (24), vartheta (49), d/dt vartheta."""
    alpha_q, vt, vt_dot = desired_attitude_t(s1)
    return np.array(alpha_q), np.array(vt), np.array(vt_dot)


@njit(**_JIT)
def error_quaternion_t(alpha_q, q):
    """z = conj(alpha_q) (x) q, which is exactly (51) (errata item 6: not Q of (54))."""
    return quat_multiply_t(quat_conjugate_t(alpha_q), q)


@njit(**_JIT)
def body_feedforward_t(s1: np.ndarray, q, w):
    """From a stage-1 row, attitude ``q`` and rates ``w``: alpha_q (24), vartheta (49),
    z (51), vartheta in the body frame R1(z)^T vartheta and its derivative
    R1(z)^T d/dt vartheta - omega x R1(z)^T vartheta; tuples."""
    alpha_q, vt, vt_dot = desired_attitude_t(s1)
    z = error_quaternion_t(alpha_q, q)
    Rz = R1_t(z)
    vt_b = matTvec_t(Rz, vt)
    r = matTvec_t(Rz, vt_dot)
    c = cross_t(w, vt_b)
    return alpha_q, vt, z, vt_b, (r[0] - c[0], r[1] - c[1], r[2] - c[2])


@njit(**_JIT)
def error_quaternion(alpha_q: np.ndarray, q: np.ndarray) -> np.ndarray:
    """z = conj(alpha_q) (x) q, which is exactly (51) (errata item 6: not Q of (54))."""
    return np.array(error_quaternion_t(alpha_q, q))


@njit(**_JIT)
def B_matrix_t(z):
    """B(z) of errata item 3 as a row-major 9-tuple: R1(z) e3 - e3 = B(z) zbar, so Psi0 = 0
    in (59)."""
    return (2.0 * z[3], 2.0 * z[0], 2.0 * 0.0, 2.0 * -z[0], 2.0 * z[3], 2.0 * 0.0,
            2.0 * -z[1], 2.0 * -z[2], 2.0 * 0.0)


@njit(**_JIT)
def B_matrix(z: np.ndarray) -> np.ndarray:
    """B(z) of errata item 3: R1(z) e3 - e3 = B(z) zbar, so Psi0 = 0 in (59)."""
    b = B_matrix_t(z)
    return np.array([[b[0], b[1], b[2]], [b[3], b[4], b[5]], [b[6], b[7], b[8]]])


@njit(**_JIT)
def stage2_exact(
    s1: np.ndarray, q: np.ndarray, w: np.ndarray, cp: ControlParams, i: int,
    out_diag: np.ndarray,
) -> tuple[float, np.ndarray]:
    """Exact stage 2: total thrust f (42) and torque tau (58, corrected).

    z (51); omega_e = omega - R1(z)^T vartheta (errata item 2); Psibar (59, errata item 3);
    omegabar (61) with Psi0 = 0; tau_ie (63); tau = omega x J omega
    + J (d/dt(R1(z)^T vartheta) + tau_ie) (errata items 1-2). out_diag (DIAG_SIZE) receives
    the attitude part of V2 (60), (z0-1)^2 + |zbar|^2 + 0.5 omegatilde^T Gamma^-1 omegatilde;
    the attitude error angle; omegabar and its derivative; R1(z)^T vartheta and its
    derivative (the last four for the derivative tests and the logs).

    Vectors are tuples (no allocation but the returned tau): each component is the
    arithmetic of the array form, in its order.
    """
    m, J, c2, Gamma = cp.mass[i], m9(cp.J[i]), cp.c2, cp.Gamma
    alpha_q, vt, z, vt_b, vt_b_dot = body_feedforward_t(s1, q, w)
    z0 = z[0]
    zb = (z[1], z[2], z[3])
    w_e = (w[0] - vt_b[0], w[1] - vt_b[1], w[2] - vt_b[2])
    z0_dot = -0.5 * (zb[0] * w_e[0] + zb[1] * w_e[1] + zb[2] * w_e[2])  # (55)
    c = cross_t(zb, w_e)
    zb_dot = (0.5 * (z0 * w_e[0] + c[0]), 0.5 * (z0 * w_e[1] + c[1]),
              0.5 * (z0 * w_e[2] + c[2]))
    z_dot = (z0_dot, zb_dot[0], zb_dot[1], zb_dot[2])

    f, f1 = s1[S1_F], s1[S1_F + 1]
    D0, D01 = s1[S1_D], s1[S1_D + 1]
    D1, D11 = s1[S1_D + 3], s1[S1_D + 4]
    D2, D21 = s1[S1_D + 6], s1[S1_D + 7]
    O0, O01 = s1[S1_OMEGA], s1[S1_OMEGA + 1]
    O1, O11 = s1[S1_OMEGA + 3], s1[S1_OMEGA + 4]
    O2, O21 = s1[S1_OMEGA + 6], s1[S1_OMEGA + 7]
    y = (D0 * O0, D1 * O1, D2 * O2)
    y_dot = (D01 * O0 + D0 * O01, D11 * O1 + D1 * O11, D21 * O2 + D2 * O21)
    Ra = R1_t(alpha_q)
    B = B_matrix_t(z)
    B_dot = B_matrix_t(z_dot)
    RaTy = matTvec_t(Ra, y)
    # d/dt Ra^T = -S(vartheta) Ra^T since alpha_q' = R2(alpha_q) vartheta (48).
    c = cross_t(vt, RaTy)
    r = matTvec_t(Ra, y_dot)
    RaTy_dot = (-c[0] + r[0], -c[1] + r[1], -c[2] + r[2])
    fm, f1m = f / m, f1 / m
    BRy = matTvec_t(B, RaTy)
    Bd = matTvec_t(B_dot, RaTy)
    Bdy = matTvec_t(B, RaTy_dot)
    Psi = (fm * BRy[0], fm * BRy[1], fm * BRy[2])  # (59)
    Psi_dot = (f1m * BRy[0] + fm * (Bd[0] + Bdy[0]), f1m * BRy[1] + fm * (Bd[1] + Bdy[1]),
               f1m * BRy[2] + fm * (Bd[2] + Bdy[2]))
    h = -(0.5 + c2)
    wbar = (h * zb[0] - Psi[0], h * zb[1] - Psi[1], h * zb[2] - Psi[2])  # (61), Psi0 = 0
    wbar_dot = (h * zb_dot[0] - Psi_dot[0], h * zb_dot[1] - Psi_dot[1],
                h * zb_dot[2] - Psi_dot[2])
    w_tilde = (w_e[0] - wbar[0], w_e[1] - wbar[1], w_e[2] - wbar[2])
    G0, G1, G2 = Gamma[0], Gamma[1], Gamma[2]
    tau_ie = (wbar_dot[0] - G0 * G0 * w_tilde[0] - G0 * zb[0],  # (63)
              wbar_dot[1] - G1 * G1 * w_tilde[1] - G1 * zb[1],
              wbar_dot[2] - G2 * G2 * w_tilde[2] - G2 * zb[2])
    Jw = matvec_t(J, w)
    c = cross_t(w, Jw)
    r = matvec_t(J, (vt_b_dot[0] + tau_ie[0], vt_b_dot[1] + tau_ie[1],
                     vt_b_dot[2] + tau_ie[2]))
    tau = np.empty(3)
    for k in range(3):
        tau[k] = c[k] + r[k]  # (58) corrected
    out_diag[D_V2] = (z0 - 1.0) ** 2 + zb[0] ** 2 + zb[1] ** 2 + zb[2] ** 2 + 0.5 * (
        w_tilde[0] ** 2 / G0 + w_tilde[1] ** 2 / G1 + w_tilde[2] ** 2 / G2
    )
    out_diag[D_ATT_ERR] = 2.0 * math.atan2(math.sqrt(zb[0] ** 2 + zb[1] ** 2 + zb[2] ** 2),
                                           abs(z0))
    for k in range(3):
        out_diag[D_WBAR + k] = wbar[k]
        out_diag[D_WBAR_DOT + k] = wbar_dot[k]
        out_diag[D_VT_B + k] = vt_b[k]
        out_diag[D_VT_B_DOT + k] = vt_b_dot[k]
    return f, tau


@njit(**_JIT)
def thrust_derivative_t(order: int, q, w, s1: np.ndarray, cp: ControlParams, i: int):
    """:func:`thrust_derivative` as a tuple (no allocation)."""
    m, f_cap, g = cp.mass[i], cp.f_cap[i], cp.g[i]
    R = R1_t(q)
    fa, fa_dot = s1[S1_F], s1[S1_F + 1]
    if fa > f_cap:
        fa, fa_dot = f_cap, 0.0
    if order == 0:
        return (fa / m * R[2], fa / m * R[5], fa / m * R[8] - g)
    # R (omega x e3) = R [w1, -w0, 0]
    return ((fa_dot * R[2] + fa * (R[0] * w[1] - R[1] * w[0])) / m,
            (fa_dot * R[5] + fa * (R[3] * w[1] - R[4] * w[0])) / m,
            (fa_dot * R[8] + fa * (R[6] * w[1] - R[7] * w[0])) / m)


@njit(**_JIT)
def thrust_derivative(order: int, q: np.ndarray, w: np.ndarray, s1: np.ndarray,
                      cp: ControlParams, i: int) -> np.ndarray:
    """The aircraft's acceleration (order 0) or jerk (order 1) under its stage-1 thrust.

    acc = f R1(q) e3 / m - g e3 (1); jerk = (fdot R1(q) e3 + f R1(q) (omega x e3)) / m.
    The applied thrust is f of the stage-1 row, limited to ``cp.f_cap[i]`` (a capped thrust
    has zero rate).
    """
    return np.array(thrust_derivative_t(order, q, w, s1, cp, i))


@njit(**_JIT)
def allocate_rotors(f: float, tau: np.ndarray, L: float, E: float) -> np.ndarray:
    """Rotor allocation (67): the exact inverse of (3)."""
    s13 = 0.25 * (f - tau[2] / E)
    s24 = 0.25 * (f + tau[2] / E)
    return np.array([s13 - 0.5 * tau[1] / L, s24 - 0.5 * tau[0] / L,
                     s13 + 0.5 * tau[1] / L, s24 + 0.5 * tau[0] / L])


@njit(**_JIT)
def lyapunov_V1(S1: np.ndarray) -> float:
    """V1 of (33) from the stage-1 rows: 0.5 (sum |2K e + Delta v_e|^2 + sum_ij beta_ij)."""
    v = 0.0
    for i in range(S1.shape[0]):
        for k in range(3):
            v += S1[i, S1_W + k] ** 2
        v += S1[i, S1_BETA]
    return 0.5 * v


@njit(**_JIT)
def lyapunov_V2(S1: np.ndarray, DIAG: np.ndarray) -> float:
    """V2 of (60): V1 plus each aircraft's attitude and rate-error terms."""
    v = lyapunov_V1(S1)
    for i in range(DIAG.shape[0]):
        v += DIAG[i, D_V2]
    return v
