"""Second-order forward-mode jets: exact time derivatives without finite differences.

A jet is a tuple ``(x, x', x'')`` of a quantity and its first two time derivatives along the
closed loop. Stage 1 of the controller is written once over jets; the outputs then carry
alpha, alpha-dot and alpha-ddot (needed by vartheta (49), its derivative, and d/dt omegabar
(61)) exactly, by the chain and product rules. Order k of an output depends only on orders
<= k of the inputs, which lets the controller fill neighbour accelerations and jerks in
successive passes.
"""

from __future__ import annotations

import math

from numba import njit

_JIT = {"cache": True, "inline": "always"}

Jet = tuple[float, float, float]


@njit(**_JIT)
def const(x: float) -> Jet:
    return (x, 0.0, 0.0)


@njit(**_JIT)
def add(a: Jet, b: Jet) -> Jet:
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@njit(**_JIT)
def sub(a: Jet, b: Jet) -> Jet:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@njit(**_JIT)
def scale(a: Jet, k: float) -> Jet:
    return (k * a[0], k * a[1], k * a[2])


@njit(**_JIT)
def shift(a: Jet, k: float) -> Jet:
    return (a[0] + k, a[1], a[2])


@njit(**_JIT)
def mul(a: Jet, b: Jet) -> Jet:
    return (
        a[0] * b[0],
        a[1] * b[0] + a[0] * b[1],
        a[2] * b[0] + 2.0 * a[1] * b[1] + a[0] * b[2],
    )


@njit(**_JIT)
def div(a: Jet, b: Jet) -> Jet:
    c0 = a[0] / b[0]
    c1 = (a[1] - c0 * b[1]) / b[0]
    c2 = (a[2] - 2.0 * c1 * b[1] - c0 * b[2]) / b[0]
    return (c0, c1, c2)


@njit(**_JIT)
def compose(a: Jet, g0: float, g1: float, g2: float) -> Jet:
    """g(a) for a scalar function with value g0, g'(a0) = g1, g''(a0) = g2."""
    return (g0, g1 * a[1], g2 * a[1] * a[1] + g1 * a[2])


@njit(**_JIT)
def sqrt(a: Jet) -> Jet:
    s = math.sqrt(a[0])
    return compose(a, s, 0.5 / s, -0.25 / (s * a[0]))


@njit(**_JIT)
def sin(a: Jet) -> Jet:
    s, c = math.sin(a[0]), math.cos(a[0])
    return compose(a, s, c, -s)


@njit(**_JIT)
def cos(a: Jet) -> Jet:
    s, c = math.sin(a[0]), math.cos(a[0])
    return compose(a, c, -s, -c)


@njit(**_JIT)
def asin(a: Jet) -> Jet:
    x = a[0]
    r = 1.0 / math.sqrt(1.0 - x * x)
    return compose(a, math.asin(x), r, x * r * r * r)


@njit(**_JIT)
def atan(a: Jet) -> Jet:
    x = a[0]
    r = 1.0 / (1.0 + x * x)
    return compose(a, math.atan(x), r, -2.0 * x * r * r)


@njit(**_JIT)
def tanh(a: Jet) -> Jet:
    t = math.tanh(a[0])
    d1 = 1.0 - t * t
    return compose(a, t, d1, -2.0 * t * d1)
