"""Tests for ground.control.preliminaries: Definition 3.1, (13), (16)-(17), (28) and (31)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from ground.control.preliminaries import (
    beta_derivatives,
    bounded_law,
    sigma,
    sigma_derivatives,
    smooth_step,
)

# Paper values of Section V for beta (31): d = 1, a = 75, b = 140.
D, A, B = 1.0, 75.0, 140.0

wide = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False, allow_infinity=False)
# |x| <= 1e100 keeps k x1 + (1 + 0.5 x2^2) x2 finite in float64 (no inf - inf).
huge = st.floats(min_value=-1e100, max_value=1e100, allow_nan=False, allow_infinity=False)
gain = st.floats(min_value=1e-3, max_value=10.0)


def central(fun, x: float, h: float, order: int = 1) -> float:
    """Central finite difference of order 1..3 with step h."""
    if order == 1:
        return (fun(x + h) - fun(x - h)) / (2.0 * h)
    if order == 2:
        return (fun(x + h) - 2.0 * fun(x) + fun(x - h)) / (h * h)
    if order == 3:
        return (fun(x + 2 * h) - 2 * fun(x + h) + 2 * fun(x - h) - fun(x - 2 * h)) / (2 * h**3)
    raise ValueError(order)


# --------------------------------------------------------------------------- Definition 3.1


def test_sigma_zero_at_origin() -> None:
    """Definition 3.1: sigma(0) = 0."""
    assert sigma(0.0) == 0.0
    assert sigma(-0.0) == 0.0


@settings(max_examples=300, deadline=None)
@given(wide)
def test_sigma_definition_3_1_single(x: float) -> None:
    """Definition 3.1: sigma(x) x > 0, odd, |sigma| <= 1, |sigma(x)/x| <= 1, |sigma'| <= 1."""
    s = sigma(x)
    if x != 0.0:
        # sigma(x) x > 0, written as a sign test so subnormal x**2 cannot underflow to 0.
        assert math.copysign(1.0, s) == math.copysign(1.0, x) and s != 0.0
        # |sigma(x) / x| <= 1, up to one ulp: libm's tanh(x) rounds up to x (1 + eps) for
        # some tiny x (e.g. 5.33628481517707e-14)
        assert abs(s) <= np.nextafter(abs(x), math.inf)
    assert sigma(-x) == -s
    assert abs(s) <= 1.0
    t, d1, _ = sigma_derivatives(x)
    assert t == s
    assert 0.0 <= d1 <= 1.0


@settings(max_examples=300, deadline=None)
@given(wide, wide)
def test_sigma_monotone(x: float, y: float) -> None:
    """Definition 3.1: (x - y)(sigma(x) - sigma(y)) >= 0 (written without overflow)."""
    if x > y:
        assert sigma(x) >= sigma(y)
    elif x < y:
        assert sigma(x) <= sigma(y)
    else:
        assert sigma(x) == sigma(y)


@pytest.mark.parametrize("x", [-4.0, -1.3, -0.2, 0.0, 0.07, 0.9, 2.5, 6.0])
def test_sigma_derivatives_finite_difference(x: float) -> None:
    """sigma' and sigma'' of sigma_derivatives vs central differences of tanh."""
    s, d1, d2 = sigma_derivatives(x)
    assert s == pytest.approx(math.tanh(x), abs=1e-15)
    h = 1e-5
    assert d1 == pytest.approx(central(sigma, x, h), rel=1e-8, abs=1e-10)
    d1_of = lambda z: sigma_derivatives(z)[1]  # noqa: E731
    assert d2 == pytest.approx(central(d1_of, x, h), rel=1e-7, abs=1e-9)


# --------------------------------------------------------------------------- Lemma 3.1, (13)


def test_bounded_law_formula() -> None:
    """(13) written out at one point."""
    x1, x2, k, c = 0.7, -1.2, 1.3, 0.4
    ref = (-k * x2 - c * math.tanh(k * x1 + (1 + 0.5 * x2**2) * x2)) / (1 + 1.5 * x2**2)
    assert bounded_law(x1, x2, k, c) == pytest.approx(ref, rel=1e-15)
    assert bounded_law(0.0, 0.0, k, c) == 0.0


@settings(max_examples=400, deadline=None)
@given(huge, huge, gain, gain)
def test_bounded_law_bound_hypothesis(x1: float, x2: float, k: float, c: float) -> None:
    """Lemma 3.1: |u| <= 0.5 k + c for all states, including huge ones."""
    u = bounded_law(x1, x2, k, c)
    assert math.isfinite(u)
    assert abs(u) <= 0.5 * k + c + 1e-12


def test_bounded_law_bound_grid_and_tightness() -> None:
    """|u| <= 0.5k + c on a wide grid; the sup over the grid is the analytic sup.

    With sigma -> +-1 (|x1| large) the sup is max_y (k y + c)/(1 + 1.5 y^2) (>= c), so the
    bound 0.5k + c is approached within the factor that this formula gives.
    """
    k, c = 1.0, 0.5
    vals = np.concatenate([-np.logspace(-6, 12, 120), [0.0], np.logspace(-6, 12, 120)])
    x2s = np.concatenate([vals, np.linspace(-3, 3, 601)])
    umax = 0.0
    for x1 in vals:
        for x2 in x2s:
            u = bounded_law(float(x1), float(x2), k, c)
            assert abs(u) <= 0.5 * k + c
            umax = max(umax, abs(u))
    y = np.linspace(0.0, 3.0, 300001)
    sup = float(np.max((k * y + c) / (1.0 + 1.5 * y * y)))
    assert umax == pytest.approx(sup, rel=1e-3)
    assert umax >= 0.7 * (0.5 * k + c)
    assert umax > c  # the k x2 term adds to the saturated sigma term


@pytest.mark.parametrize(
    "x0", [(1.0, 0.0), (-50.0, 3.0), (20.0, -2.0), (-30.0, 0.0), (0.0, 5.0), (-80.0, -2.0)]
)
def test_bounded_law_closed_loop_converges(x0: tuple[float, float]) -> None:
    """Lemma 3.1: x1' = x2, x2' = u of (13) is driven to the origin, |u| stays bounded.

    Far from the origin the law cruises at |x2| = c/k, so t = 200 s suffices for these.
    """
    k, c = 1.0, 0.5

    def rhs(_t, x):
        return [x[1], bounded_law(x[0], x[1], k, c)]

    sol = solve_ivp(rhs, (0.0, 200.0), list(x0), method="LSODA", rtol=1e-9, atol=1e-12,
                    dense_output=False)
    assert sol.success
    assert np.hypot(*sol.y[:, -1]) < 1e-3
    u = [bounded_law(a, b, k, c) for a, b in sol.y.T]
    assert np.max(np.abs(u)) <= 0.5 * k + c


# --------------------------------------------------------------------------- Lemma 3.3, (16)-(17)


def test_smooth_step_outside() -> None:
    """(16) 1)-2): h = 0 on (-inf, a], h = 1 on [b, inf)."""
    for x in [-1e300, -5.0, 0.0, 74.0, A - 1e-9, A]:
        assert smooth_step(x, A, B) == 0.0
    for x in [B, B + 1e-9, 141.0, 1e6, 1e300]:
        assert smooth_step(x, A, B) == 1.0


def test_smooth_step_formula() -> None:
    """(17) written out: h = f(tau)/(f(tau) + f(1 - tau)), f(t) = exp(-1/t)."""
    for tau in [0.05, 0.3, 0.5, 0.77, 0.96]:
        f0, f1 = math.exp(-1 / tau), math.exp(-1 / (1 - tau))
        assert smooth_step(A + tau * (B - A), A, B) == pytest.approx(f0 / (f0 + f1), rel=1e-12)
    assert smooth_step(0.5 * (A + B), A, B) == pytest.approx(0.5, abs=1e-15)


def test_smooth_step_interior_and_increasing() -> None:
    """(16) 3)-4): 0 < h < 1 and h' > 0 on (a, b).

    Only where float64 resolves it: h = exp(-1/tau)/... underflows to 0 for tau < ~1/745 and
    1 - h rounds away for tau > ~0.97.
    """
    xs = A + (B - A) * np.linspace(0.01, 0.96, 951)
    h = np.array([smooth_step(float(x), A, B) for x in xs])
    assert np.all((h > 0.0) & (h < 1.0))
    assert np.all(np.diff(h) > 0.0)
    dh = np.array([central(lambda z: smooth_step(z, A, B), float(x), 1e-4) for x in xs])
    assert np.all(dh > 0.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(min_value=-10.0, max_value=10.0), st.floats(min_value=0.1, max_value=50.0),
       st.floats(min_value=-1.0, max_value=2.0))
def test_smooth_step_symmetry(a: float, width: float, tau: float) -> None:
    """h(a + b - x) = 1 - h(x), from (17)."""
    b = a + width
    x = a + tau * width
    assert smooth_step(a + b - x, a, b) == pytest.approx(1.0 - smooth_step(x, a, b), abs=1e-12)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_smooth_step_flat_at_ends(order: int) -> None:
    """h is C-infinity at a and b: derivatives of order 1..3 vanish there.

    Central differences straddling a or b are ~0 (a C^0/C^1 ramp would give O(1/(b-a)^n)),
    and approaching a, b from inside (distances below the peak of |h^(n)|) the derivative
    magnitudes decay monotonically to tiny.
    """
    fun = lambda z: smooth_step(z, A, B)  # noqa: E731
    w = B - A
    step = 0.01 * w
    for end in (A, B):
        assert abs(central(fun, end, step, order)) < 1e-12
    interior = abs(central(fun, 0.5 * (A + B) + 0.1 * w, step, order))
    assert interior > 1e-6
    for side, sign in ((A, 1.0), (B, -1.0)):
        dists = [0.1, 0.07, 0.05, 0.035, 0.025]  # h^(n) peaks near tau ~ 1/(2n)
        mags = []
        for s in dists:
            hstep = 0.05 * s * s * w  # the local scale of h near the ends is tau^2
            mags.append(abs(central(fun, side + sign * s * w, hstep, order)))
        assert all(m1 > m2 for m1, m2 in zip(mags, mags[1:], strict=False)), mags
        assert mags[-1] < 1e-4 * interior
    # at tau = 1e-3 from a or b the derivatives are numerically zero
    tiny_step = 1e-4 * w
    for x in (A + 1e-3 * w, B - 1e-3 * w):
        assert abs(central(fun, x, tiny_step, order)) < 1e-100


# --------------------------------------------------------------------------- beta, (28) and (31)


def test_beta_zero_beyond_b() -> None:
    """(28) 1): beta = beta' = beta'' = beta''' = 0 for chi >= b."""
    for chi in [B, B + 1e-12, 150.0, 312.5, 1e9]:
        assert beta_derivatives(chi, D, A, B) == (0.0, 0.0, 0.0, 0.0)


def test_beta_barrier_at_a() -> None:
    """(31): the barrier is at chi = a: +inf/-inf at chi <= a, unbounded as chi -> a+."""
    for chi in [A, A - 1e-9, 0.0, -1e3]:
        b0, b1, b2, b3 = beta_derivatives(chi, D, A, B)
        assert b0 == math.inf and b1 == -math.inf and b2 == math.inf and b3 == -math.inf
    b0, b1, b2, _ = beta_derivatives(A + 0.01 * (B - A), D, A, B)
    assert b0 > 1e40 and -b1 > 1e42 and b2 > 1e44
    prev = (0.0, 0.0, 0.0)
    for tau in [0.5, 0.3, 0.2, 0.1, 0.05, 0.02, 0.01, 0.005]:
        b0, b1, b2, _ = beta_derivatives(A + tau * (B - A), D, A, B)
        cur = (b0, -b1, b2)
        assert all(c > p for c, p in zip(cur, prev, strict=True))
        prev = cur


def test_beta_signs_on_interval() -> None:
    """(28) 2): beta > 0 on (a, b) and beta' <= 0 for all chi."""
    for chi in np.concatenate([np.linspace(-10.0, 300.0, 3101), A + np.logspace(-8, 1.8, 50)]):
        b0, b1, _, _ = beta_derivatives(float(chi), D, A, B)
        assert b1 <= 0.0
        if A < chi < B:
            assert b0 > 0.0
        assert b0 >= 0.0


def test_beta_equals_step_form() -> None:
    """(31): beta = d (1 - h)/h with h of (17), for several d."""
    for d in [1.0, 0.3, 7.0]:
        for tau in np.linspace(0.005, 0.995, 199):
            chi = A + tau * (B - A)
            h = smooth_step(chi, A, B)
            assert beta_derivatives(chi, d, A, B)[0] == pytest.approx(d * (1 - h) / h, rel=1e-11)


@pytest.mark.parametrize("d,a,b", [(1.0, 75.0, 140.0), (2.5, 0.5, 3.0)])
def test_beta_derivatives_finite_difference(d: float, a: float, b: float) -> None:
    """beta', beta'', beta''' vs central differences of the next-lower one (rel 1e-6)."""
    for tau in np.concatenate([np.linspace(0.01, 0.99, 99), [0.003, 0.997]]):
        chi = a + tau * (b - a)
        # local scale of log(beta) is ~ min(tau, 1-tau)^2 (b - a)
        h = 1e-4 * min(tau, 1.0 - tau) ** 2 * (b - a)
        vals = beta_derivatives(chi, d, a, b)
        for n in range(1, 4):
            fn = lambda z, n=n: beta_derivatives(z, d, a, b)[n - 1]  # noqa: E731
            fd = central(fn, chi, h)
            assert math.isfinite(vals[n])
            assert abs(fd - vals[n]) <= 1e-6 * abs(vals[n]), (tau, n, fd, vals[n])
