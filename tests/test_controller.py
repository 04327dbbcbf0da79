"""Exact derivatives of the controller against finite differences along the closed loop.

The analytic (jet) derivatives of alpha (44)-(45), f (42), Omega (35), vartheta (49) and its
derivative, d/dt (R1(z)^T vartheta) and d/dt omegabar (61) are compared with 4-point central
differences of the same quantities along a trajectory of the exact closed loop, integrated
with DOP853 at tight tolerance. Two trajectories: the paper scenario during the repulsion
phase (t = 0.5 s, beta'' and beta''' active), and a moving reference (helix with a
sinusoidal yaw, so reference derivatives up to 4th order and psi_d', psi_d'' enter).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ground.control import exact as C
from ground.control.swarm import swarm_stage1
from ground.scenario.loader import load_scenario, with_overrides
from ground.scenario.references import SwarmReference
from ground.scenario.trajectories import Helix
from ground.scenario.yaw import SinusoidYaw
from ground.sim.model import SwarmModel
from sitl.model.quaternion import quat_conjugate, quat_multiply

REL_TOL = 1e-5
H = 2e-5  # the transients are fast (body rates of hundreds of rad/s): FD error ~ H^4


def _integrate(fun, t0, y0, t1):
    if t1 == t0:
        return y0.copy()
    sol = solve_ivp(fun, (t0, t1), y0, method="DOP853", rtol=1e-13, atol=1e-12)
    assert sol.success
    return sol.y[:, -1]


def _evaluate(model: SwarmModel, t: float, y: np.ndarray) -> dict:
    n = model.n
    X = y.reshape(n, 13)
    eta_d, psi_d = model.references(t)
    S1 = np.empty((n, C.S1_SIZE))
    ACC = np.empty((n, 3))
    JERK = np.empty((n, 3))
    Q = X[:, 6:10] / np.linalg.norm(X[:, 6:10], axis=1)[:, None]
    swarm_stage1(X[:, 0:3].copy(), X[:, 3:6].copy(), Q, X[:, 10:13].copy(), eta_d, psi_d,
                 model.control, S1, ACC, JERK)
    dg = model.exact_diagnostics(t, X)
    vt = np.empty((n, 3))
    vt_dot = np.empty((n, 3))
    aq = np.empty((n, 4))
    for i in range(n):
        aq[i], vt[i], vt_dot[i] = C.desired_attitude(S1[i])
    return {"S1": S1, "ACC": ACC, "JERK": JERK, "DIAG": dg.DIAG, "vt": vt, "vt_dot": vt_dot,
            "alpha_q": aq, "V": X[:, 3:6].copy()}


# the moving reference's integration to t* takes ~30 s (DOP853 at rtol 1e-13): slow
@pytest.fixture(scope="module", params=[
    "paper", pytest.param("moving-reference", marks=pytest.mark.slow)])
def samples(request):
    s = load_scenario("paper")
    if request.param == "moving-reference":
        ref = SwarmReference(
            Helix([0.0, 0.0, 50.0], 10.0, 0.3, 0.0, 0.5, t0_s=0.0),
            np.asarray(s.reference.offsets_m), SinusoidYaw(0.4, 0.2, phase_rad=0.3),
        )
        s = with_overrides(s, reference=ref)
        t_star = 0.3
    else:
        t_star = 0.5
    model = SwarmModel(s, ideal=True)
    fun = model.exact_rhs(None)
    y0 = model.initial_states().ravel()
    y_star = _integrate(fun, 0.0, y0, t_star)
    out = {}
    for k in (-2, -1, 0, 1, 2):
        t = t_star + k * H
        out[k] = _evaluate(model, t, _integrate(fun, t_star, y_star, t))
    return request.param, out


def _fd(samples: dict, getter) -> np.ndarray:
    g = {k: getter(v) for k, v in samples.items()}
    return (-g[2] + 8 * g[1] - 8 * g[-1] + g[-2]) / (12 * H)


def _assert_close(analytic: np.ndarray, numeric: np.ndarray, what: str) -> None:
    """Relative error per aircraft (row), with the swarm's largest row as floor for rows
    whose value is ~0 (e.g. the yaw channel of a constant yaw reference)."""
    a = np.atleast_2d(analytic)
    nmr = np.atleast_2d(numeric)
    scale = np.maximum(np.linalg.norm(a, axis=-1), 1e-3 * np.max(np.linalg.norm(a, axis=-1)))
    rel = np.linalg.norm(a - nmr, axis=-1) / scale
    assert np.max(rel) <= REL_TOL, f"{what}: relative error {np.max(rel):.3g} (rows {rel})"
    assert np.max(np.linalg.norm(a, axis=-1)) > 0.0, f"{what}: analytic derivative is zero"


def _orders(S1: np.ndarray, base: int, n: int, order: int) -> np.ndarray:
    return np.stack([S1[:, base + 3 * c + order] for c in range(n)], axis=-1)


def test_alpha_first_and_second_derivative(samples):
    _, s = samples
    for order in (1, 2):
        analytic = _orders(s[0]["S1"], C.S1_ALPHA, 3, order)
        numeric = _fd(s, lambda v, o=order: _orders(v["S1"], C.S1_ALPHA, 3, o - 1))
        _assert_close(analytic, numeric, f"alpha order {order}")


def test_thrust_and_omega_derivatives(samples):
    _, s = samples
    for order in (1, 2):
        _assert_close(s[0]["S1"][:, [C.S1_F + order]],
                      _fd(s, lambda v, o=order: v["S1"][:, [C.S1_F + o - 1]]), f"f order {order}")
        _assert_close(_orders(s[0]["S1"], C.S1_OMEGA, 3, order),
                      _fd(s, lambda v, o=order: _orders(v["S1"], C.S1_OMEGA, 3, o - 1)),
                      f"Omega order {order}")
        _assert_close(_orders(s[0]["S1"], C.S1_PHI, 3, order),
                      _fd(s, lambda v, o=order: _orders(v["S1"], C.S1_PHI, 3, o - 1)),
                      f"Phi order {order}")


def test_repulsion_is_exercised(samples):
    name, s = samples
    if name == "paper":
        assert np.any(s[0]["S1"][:, C.S1_ACTIVE] > 0), "no active pair at the sample time"


def test_accelerations_and_jerks_of_the_passes(samples):
    _, s = samples
    _assert_close(s[0]["ACC"], _fd(s, lambda v: v["V"]), "acceleration")
    _assert_close(s[0]["JERK"], _fd(s, lambda v: v["ACC"]), "jerk")


def test_vartheta_is_the_body_rate_of_alpha_q(samples):
    """(48): alpha_q' = R2(alpha_q) vartheta, i.e. vartheta = 2 vec(conj(alpha_q) x alpha_q')."""
    _, s = samples
    aq_dot = _fd(s, lambda v: v["alpha_q"])
    aq = s[0]["alpha_q"]
    vt_num = np.array([2.0 * quat_multiply(quat_conjugate(aq[i]), aq_dot[i])[1:]
                       for i in range(len(aq))])
    _assert_close(s[0]["vt"], vt_num, "vartheta (49)")
    _assert_close(s[0]["vt_dot"], _fd(s, lambda v: v["vt"]), "d/dt vartheta")


def test_body_frame_rate_and_omegabar_derivatives(samples):
    _, s = samples
    D = C
    _assert_close(s[0]["DIAG"][:, D.D_VT_B_DOT:D.D_VT_B_DOT + 3],
                  _fd(s, lambda v: v["DIAG"][:, D.D_VT_B:D.D_VT_B + 3]),
                  "d/dt R1(z)^T vartheta")
    _assert_close(s[0]["DIAG"][:, D.D_WBAR_DOT:D.D_WBAR_DOT + 3],
                  _fd(s, lambda v: v["DIAG"][:, D.D_WBAR:D.D_WBAR + 3]), "d/dt omegabar (61)")
