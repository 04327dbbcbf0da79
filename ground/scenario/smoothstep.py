"""The degree-9 smoothstep S and the C^4 time warp of ramped references.

S(u) = 126u^5 - 420u^6 + 540u^7 - 315u^8 + 70u^9 has derivatives 1..4 zero at both ends of
[0, 1]. ``ramp_s = T > 0`` warps time so that a piece starts from rest: ``s(tau) = 0`` for
``tau <= 0``, ``s'(tau) = S(tau/T)`` on ``[0, T]``, ``s' = 1`` afterwards (so
``s = tau - T/2``); :func:`compose` gives the derivatives of f(s(t)) by Faa di Bruno's
formula exactly. Pure math: no I/O.
"""

from __future__ import annotations

import numpy as np

# Degree-9 smoothstep S(u) = 126u^5 - 420u^6 + 540u^7 - 315u^8 + 70u^9, dS/du = 630 (u(1-u))^4.
# Ascending coefficients of S and of its antiderivative I(u) = int_0^u S (I(1) = 1/2); used
# only on [0, 1/2], the other half by the symmetry S(u) = 1 - S(1 - u).
_S9 = np.polynomial.Polynomial([0, 0, 0, 0, 0, 126, -420, 540, -315, 70])
_S9_COEFS = tuple(float(c) for c in _S9.coef)
_S9_INT_COEFS = tuple(float(c) for c in _S9.integ().coef)


def _horner(coefs: tuple[float, ...], u: float) -> float:
    acc = 0.0
    for c in reversed(coefs):
        acc = acc * u + c
    return acc


def s9(order: int, u: float) -> float:
    """S^(order)(u) for u in [0, 1], in a form accurate near both ends.

    With p = u (1 - u), w = 1 - 2u: S^(1) = 630 p^4, S^(2) = 2520 p^3 w,
    S^(3) = 630 (12 p^2 w^2 - 8 p^3), S^(4) = 630 (24 p w^3 - 72 p^2 w).
    """
    if order == 0:
        return _horner(_S9_COEFS, u) if u <= 0.5 else 1.0 - _horner(_S9_COEFS, 1.0 - u)
    p = u * (1.0 - u)
    w = 1.0 - 2.0 * u
    if order == 1:
        return 630.0 * p**4
    if order == 2:
        return 2520.0 * p**3 * w
    if order == 3:
        return 630.0 * (12.0 * p * p * w * w - 8.0 * p**3)
    if order == 4:
        return 630.0 * (24.0 * p * w**3 - 72.0 * p * p * w)
    raise ValueError(f"order must be 0..4, got {order}")


def _s9_integral(u: float) -> float:
    """I(u) = int_0^u S for u in [0, 1]; I(u) = u - 1/2 + I(1 - u) on the upper half."""
    if u <= 0.5:
        return _horner(_S9_INT_COEFS, u)
    return u - 0.5 + _horner(_S9_INT_COEFS, 1.0 - u)


def smoothstep9(u: float, order: int = 0) -> float:
    """Degree-9 smoothstep S(u) on [0, 1] (clamped outside) or its ``order``-th derivative."""
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0 if order == 0 else 0.0
    return s9(order, u)


def warp(tau: float, ramp_s: float) -> tuple[float, float, float, float, float]:
    """Time warp s(tau) and its derivatives 1..4 (C^4 start from rest over ``ramp_s``)."""
    if ramp_s <= 0.0:
        return tau, 1.0, 0.0, 0.0, 0.0
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if tau >= ramp_s:
        return tau - 0.5 * ramp_s, 1.0, 0.0, 0.0, 0.0
    T = ramp_s
    u = tau / T
    return (
        T * _s9_integral(u),
        s9(0, u),
        s9(1, u) / T,
        s9(2, u) / (T * T),
        s9(3, u) / (T * T * T),
    )


def compose(f: np.ndarray, s1: float, s2: float, s3: float, s4: float) -> np.ndarray:
    """Faa di Bruno: derivatives of f(s(t)) given f^(k)(s) (rows of ``f``) and s^(k)(t)."""
    out = np.empty((5, 3))
    out[0] = f[0]
    out[1] = f[1] * s1
    out[2] = f[2] * s1 * s1 + f[1] * s2
    out[3] = f[3] * s1**3 + 3.0 * f[2] * s1 * s2 + f[1] * s3
    out[4] = (
        f[4] * s1**4
        + 6.0 * f[3] * s1 * s1 * s2
        + f[2] * (3.0 * s2 * s2 + 4.0 * s1 * s3)
        + f[1] * s4
    )
    return out
