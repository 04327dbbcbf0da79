"""Preliminaries of Section III: saturation, the bounded law of Lemma 3.1, the smooth step h
and the pairwise collision-avoidance function beta.

Pure numba functions on floats; the controller inlines them. Each is callable from Python.
"""

from __future__ import annotations

import math

from numba import njit

_JIT = {"cache": True}


@njit(**_JIT)
def sigma(x: float) -> float:
    """Smooth saturation function of Definition 3.1: sigma(x) = tanh(x)."""
    return math.tanh(x)


@njit(**_JIT)
def sigma_derivatives(x: float) -> tuple[float, float, float]:
    """(sigma, sigma', sigma'') of tanh, for the derivative jets of the controller."""
    t = math.tanh(x)
    d1 = 1.0 - t * t
    return t, d1, -2.0 * t * d1


@njit(**_JIT)
def bounded_law(x1: float, x2: float, k: float, c: float) -> float:
    """Bounded control of Lemma 3.1, (13), for the double integrator x1' = x2, x2' = u.

    u = (-k x2 - c sigma(k x1 + (1 + 0.5 x2^2) x2)) / (1 + 1.5 x2^2); |u| <= 0.5 k + c.
    """
    den = 1.0 + 1.5 * x2 * x2
    if math.isinf(den):  # |x2| > ~1e154: u -> 0 like 1/x2; avoid inf - inf inside sigma
        return -k / (1.5 * x2)
    arg = k * x1 + (1.0 + 0.5 * x2 * x2) * x2
    if math.isnan(arg):  # opposite infinities: the saturation is bounded either way
        arg = 0.0
    return (-k * x2 - c * sigma(arg)) / den


@njit(**_JIT)
def _f(tau: float) -> float:
    return math.exp(-1.0 / tau) if tau > 0.0 else 0.0


@njit(**_JIT)
def smooth_step(x: float, a: float, b: float) -> float:
    """Smooth step function h(x, a, b) of Lemma 3.3, (17): f(tau) / (f(tau) + f(1 - tau))."""
    tau = (x - a) / (b - a)
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return 1.0
    return _f(tau) / (_f(tau) + _f(1.0 - tau))


@njit(**_JIT)
def beta_derivatives(chi: float, d: float, a: float, b: float) -> tuple[float, float, float, float]:
    """beta of (31) and its analytic derivatives beta', beta'', beta''' with respect to chi.

    beta = d (1 - h)/h with h of (17). With tau = (chi - a)/(b - a) this is
    beta = d exp(u), u = 1/tau - 1/(1 - tau) on (0, 1), so every derivative is exp(u) times
    a polynomial in u', u'', u'''. beta = 0 with all derivatives for chi >= b (property 1 of
    (28)); for chi <= a the barrier is infinite and +inf / -inf are returned.
    """
    tau = (chi - a) / (b - a)
    if tau >= 1.0:
        return 0.0, 0.0, 0.0, 0.0
    if tau <= 0.0:
        return math.inf, -math.inf, math.inf, -math.inf
    s = 1.0 / (b - a)
    r = 1.0 - tau
    u = 1.0 / tau - 1.0 / r
    if u > 700.0:  # exp overflow: the barrier is numerically infinite here
        return math.inf, -math.inf, math.inf, -math.inf
    e = d * math.exp(u)
    # Chain-rule factors s = dtau/dchi applied before exp(u) so values near the overflow
    # limit stay finite.
    u1 = (-1.0 / (tau * tau) - 1.0 / (r * r)) * s
    u2 = (2.0 / tau**3 - 2.0 / r**3) * s * s
    u3 = (-6.0 / tau**4 - 6.0 / r**4) * s * s * s
    return (
        e,
        e * u1,
        e * (u1 * u1 + u2),
        e * (u1 * u1 * u1 + 3.0 * u1 * u2 + u3),
    )
