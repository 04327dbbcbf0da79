"""The swarm's references (:mod:`ground.scenario.trajectories`, :mod:`ground.scenario.yaw`)
evaluated in machine code, for the in-process kernels.

:func:`compile_reference` packs a :class:`ground.scenario.references.SwarmReference` whose
centre is made of the scenario file's pieces (``Hold``, ``Line``, ``Helix``, ``Waypoints``, in a
``Piecewise`` or alone) and whose yaw is ``ConstantYaw``, ``LinearYaw`` or ``SinusoidYaw``
into one record of arrays; :func:`centre_at` and :func:`yaw_at` give the (5, 3) position
jet (Assumption 2.1.2, Remark 2.1.2, (69); errata item 4) and the (3,) yaw jet at a time.
Any other trajectory class gives None: the caller then evaluates the Python objects.

The arithmetic is the Python classes' own, operation for operation, so the results are the
same bits: ``x ** n`` of a Python float is the C library's ``pow(x, n)``, which is not always
``x * x`` for n = 2, so powers go through ``math.pow`` with the exponent read from data
(:attr:`CompiledReference.pw`), where the compiler cannot turn ``pow(x, 2.0)`` into a
product. tests/test_sim_compiled.py compares every piece and yaw type bit for bit.

Pure math: no I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ground.scenario.smoothstep import _S9_COEFS, _S9_INT_COEFS
from ground.scenario.trajectories import Helix, Hold, Line, Piecewise, Waypoints
from ground.scenario.yaw import ConstantYaw, LinearYaw, SinusoidYaw

_JIT = {"cache": True}

# piece kinds
HOLD, LINE, HELIX, WAYPOINTS = 0, 1, 2, 3
# yaw kinds
YAW_CONSTANT, YAW_LINEAR, YAW_SINUSOID = 0, 1, 2
#: columns of a piece's parameter row; the warped pieces keep t0_s and ramp_s last
PAR_SIZE = 16
_T0, _RAMP = 14, 15


class CompiledReference(NamedTuple):
    """A swarm reference as arrays (one numba argument)."""

    starts: np.ndarray  # (P,) piece start times, s (the first piece covers all before)
    kind: np.ndarray  # (P,) int64 HOLD | LINE | HELIX | WAYPOINTS
    par: np.ndarray  # (P, PAR_SIZE)
    wp_t: np.ndarray  # (W,) waypoint times of every Waypoints piece, concatenated
    wp_p: np.ndarray  # (W, 3) waypoints
    yaw_kind: int
    yaw_par: np.ndarray  # (4,)
    offsets: np.ndarray  # (N, 3) formation offsets l_i
    s9c: np.ndarray  # ascending coefficients of the smoothstep S and of its integral
    s9i: np.ndarray
    pw: np.ndarray  # (5,) = 0, 1, 2, 3, 4: exponents as data (module docstring)


def _piece_row(p) -> tuple[int, np.ndarray, np.ndarray | None, np.ndarray | None] | None:
    par = np.zeros(PAR_SIZE)
    if type(p) is Hold:
        par[0:3] = p.position_m
        return HOLD, par, None, None
    if type(p) is Line:
        par[0:3], par[3:6] = p.start_m, p.velocity_m_s
        par[_T0], par[_RAMP] = p.t0_s, p.ramp_s
        return LINE, par, None, None
    if type(p) is Helix:
        par[0:3] = p.centre_m
        par[3:7] = (p.radius_m, p.angular_rate_rad_s, p.phase_rad, p.climb_rate_m_s)
        par[_T0], par[_RAMP] = p.t0_s, p.ramp_s
        return HELIX, par, None, None
    if type(p) is Waypoints:
        return WAYPOINTS, par, np.asarray(p.times_s, float), np.asarray(p.points_m, float)
    return None


def compile_reference(reference) -> CompiledReference | None:
    """``reference`` (a SwarmReference) as a :class:`CompiledReference`, or None when one of
    its parts is not a class this module reproduces."""
    centre = reference.centre
    if type(centre) is Piecewise:
        starts, pieces = list(centre.starts), list(centre.pieces)
    else:
        starts, pieces = [0.0], [centre]
    kinds, pars, wts, wps = [], [], [], []
    n_wp = 0
    for p in pieces:
        row = _piece_row(p)
        if row is None:
            return None
        kind, par, wt, wp = row
        if kind == WAYPOINTS:
            par[0], par[1] = n_wp, len(wt)
            n_wp += len(wt)
            wts.append(wt)
            wps.append(wp)
        kinds.append(kind)
        pars.append(par)
    yaw = reference.yaw
    ypar = np.zeros(4)
    if type(yaw) is ConstantYaw:
        ykind = YAW_CONSTANT
        ypar[0] = yaw.value_rad
    elif type(yaw) is LinearYaw:
        ykind = YAW_LINEAR
        ypar[0:2] = yaw.value_rad, yaw.rate_rad_s
    elif type(yaw) is SinusoidYaw:
        ykind = YAW_SINUSOID
        ypar[:] = yaw.amplitude_rad, yaw.frequency_hz, yaw.phase_rad, yaw.offset_rad
    else:
        return None
    return CompiledReference(
        np.array(starts, dtype=float), np.array(kinds, dtype=np.int64), np.array(pars),
        np.concatenate(wts) if wts else np.zeros(1),
        np.concatenate(wps) if wps else np.zeros((1, 3)), ykind, ypar,
        np.ascontiguousarray(reference.offsets_m, dtype=float),
        np.array(_S9_COEFS), np.array(_S9_INT_COEFS), np.arange(5, dtype=float))


def piece_index(reference, piece) -> int:
    """The index of centre piece ``piece`` (an object of ``reference.centre``) in
    :attr:`CompiledReference.kind`."""
    centre = reference.centre
    if type(centre) is not Piecewise:
        return 0
    for k, p in enumerate(centre.pieces):
        if p is piece:
            return k
    raise ValueError(f"{piece!r} is not a piece of {centre!r}")


@njit(**_JIT)
def _horner(coefs: np.ndarray, u: float) -> float:
    acc = 0.0
    for k in range(coefs.shape[0] - 1, -1, -1):
        acc = acc * u + coefs[k]
    return acc


@njit(**_JIT)
def _s9(cr: CompiledReference, order: int, u: float) -> float:
    """ground.scenario.smoothstep.s9: S^(order)(u) of the degree-9 smoothstep."""
    if order == 0:
        if u <= 0.5:
            return _horner(cr.s9c, u)
        return 1.0 - _horner(cr.s9c, 1.0 - u)
    pw = cr.pw
    p = u * (1.0 - u)
    w = 1.0 - 2.0 * u
    if order == 1:
        return 630.0 * math.pow(p, pw[4])
    if order == 2:
        return 2520.0 * math.pow(p, pw[3]) * w
    if order == 3:
        return 630.0 * (12.0 * p * p * w * w - 8.0 * math.pow(p, pw[3]))
    return 630.0 * (24.0 * p * math.pow(w, pw[3]) - 72.0 * p * p * w)


@njit(**_JIT)
def _warp(cr: CompiledReference, tau: float, T: float
          ) -> tuple[float, float, float, float, float]:
    """ground.scenario.smoothstep.warp: the C^4 time warp s(tau) and derivatives 1..4."""
    if T <= 0.0:
        return tau, 1.0, 0.0, 0.0, 0.0
    if tau <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0
    if tau >= T:
        return tau - 0.5 * T, 1.0, 0.0, 0.0, 0.0
    u = tau / T
    if u <= 0.5:
        integral = _horner(cr.s9i, u)
    else:
        integral = u - 0.5 + _horner(cr.s9i, 1.0 - u)
    return (T * integral, _s9(cr, 0, u), _s9(cr, 1, u) / T, _s9(cr, 2, u) / (T * T),
            _s9(cr, 3, u) / (T * T * T))


@njit(**_JIT)
def _compose(cr: CompiledReference, f: np.ndarray, s1: float, s2: float, s3: float,
             s4: float, out: np.ndarray) -> None:
    """ground.scenario.smoothstep.compose (Faa di Bruno), into ``out`` (5, 3)."""
    pw = cr.pw
    s1_3 = math.pow(s1, pw[3])
    s1_4 = math.pow(s1, pw[4])
    for c in range(3):
        out[0, c] = f[0, c]
        out[1, c] = f[1, c] * s1
        out[2, c] = f[2, c] * s1 * s1 + f[1, c] * s2
        out[3, c] = f[3, c] * s1_3 + 3.0 * f[2, c] * s1 * s2 + f[1, c] * s3
        out[4, c] = (f[4, c] * s1_4 + 6.0 * f[3, c] * s1 * s1 * s2
                     + f[2, c] * (3.0 * s2 * s2 + 4.0 * s1 * s3) + f[1, c] * s4)


@njit(**_JIT)
def _waypoints(cr: CompiledReference, par: np.ndarray, t: float, out: np.ndarray) -> None:
    """ground.scenario.trajectories.Waypoints.derivatives."""
    o, m = int(par[0]), int(par[1])
    ts = cr.wp_t[o:o + m]
    p = cr.wp_p[o:o + m]
    out[:] = 0.0
    if t <= ts[0]:
        out[0] = p[0]
        return
    if t >= ts[m - 1]:
        out[0] = p[m - 1]
        return
    k = 0
    while k + 1 < m and ts[k + 1] <= t:  # searchsorted(ts, t, "right") - 1
        k += 1
    h = ts[k + 1] - ts[k]
    u = (t - ts[k]) / h
    s0 = _s9(cr, 0, u)
    for c in range(3):
        out[0, c] = p[k, c] + (p[k + 1, c] - p[k, c]) * s0
    for n in range(1, 5):
        g = _s9(cr, n, u) / math.pow(h, cr.pw[n])
        for c in range(3):
            out[n, c] = (p[k + 1, c] - p[k, c]) * g


@njit(**_JIT)
def centre_at(cr: CompiledReference, t: float, piece: int, out: np.ndarray) -> None:
    """The centre's position and its derivatives 1..4 at ``t`` into ``out`` (5, 3): from
    piece ``piece``, or (piece < 0) from the piece valid at t (right-continuous)."""
    k = piece
    if k < 0:
        k = 0
        while k + 1 < cr.starts.shape[0] and cr.starts[k + 1] <= t:
            k += 1
    kind = cr.kind[k]
    par = cr.par[k]
    if kind == HOLD:
        out[:] = 0.0
        for c in range(3):
            out[0, c] = par[c]
        return
    if kind == WAYPOINTS:
        _waypoints(cr, par, t, out)
        return
    s, s1, s2, s3, s4 = _warp(cr, t - par[_T0], par[_RAMP])
    f = np.zeros((5, 3))
    if kind == LINE:
        for c in range(3):
            f[0, c] = par[c] + par[3 + c] * s
            f[1, c] = par[3 + c]
    else:  # HELIX, Helix._f
        r, w, ph, climb = par[3], par[4], par[5], par[6]
        a = w * s + ph
        co, sn = math.cos(a), math.sin(a)
        f[0, 0] = par[0] + r * co
        f[0, 1] = par[1] + r * sn
        f[0, 2] = par[2] + climb * s
        f[1, 0], f[1, 1], f[1, 2] = -r * w * sn, r * w * co, climb
        w2, w3, w4 = w * w, math.pow(w, cr.pw[3]), math.pow(w, cr.pw[4])
        f[2, 0], f[2, 1] = -r * w2 * co, -r * w2 * sn
        f[3, 0], f[3, 1] = r * w3 * sn, -r * w3 * co
        f[4, 0], f[4, 1] = r * w4 * co, r * w4 * sn
    _compose(cr, f, s1, s2, s3, s4, out)


@njit(**_JIT)
def yaw_at(cr: CompiledReference, t: float, out: np.ndarray) -> None:
    """psi_d, psidot_d, psiddot_d at ``t`` into ``out`` (3,)."""
    p = cr.yaw_par
    if cr.yaw_kind == YAW_CONSTANT:
        out[0], out[1], out[2] = p[0], 0.0, 0.0
    elif cr.yaw_kind == YAW_LINEAR:
        out[0], out[1], out[2] = p[0] + p[1] * t, p[1], 0.0
    else:
        A = p[0]
        w = 2.0 * math.pi * p[1]
        a = w * t + p[2]
        out[0], out[1], out[2] = p[3] + A * math.sin(a), A * w * math.cos(a), \
            -A * w * w * math.sin(a)


@njit(**_JIT)
def reference_at_times(cr: CompiledReference, times: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Centre (m, 5, 3) and yaw (m, 3) jets at the given times (s)."""
    m = times.shape[0]
    centre = np.empty((m, 5, 3))
    yaw = np.empty((m, 3))
    for j in range(m):
        centre_at(cr, times[j], -1, centre[j])
        yaw_at(cr, times[j], yaw[j])
    return centre, yaw


@njit(**_JIT)
def reference_table(cr: CompiledReference, k0: int, m: int, rate_hz: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Centre (m, 5, 3) and yaw (m, 3) jets at the control times (k0 + j) / rate_hz."""
    times = np.empty(m)
    for j in range(m):
        times[j] = (k0 + j) / rate_hz
    return reference_at_times(cr, times)


__all__ = ["CompiledReference", "centre_at", "compile_reference", "piece_index",
           "reference_at_times", "reference_table", "yaw_at"]
