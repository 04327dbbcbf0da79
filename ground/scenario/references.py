"""Reference trajectories for the swarm (Assumption 2.1.2, Remark 2.1.2, (69)).

Every position trajectory returns its value and its first four time derivatives as a
``(5, 3)`` array (Assumption 2.1.2 asks for references four times differentiable; the
attitude stage uses derivatives up to the fourth). Positions are in metres in the paper's
earth frame (z up), times in seconds.

A ``Piecewise`` reference may be only piecewise smooth (the printed (69) has a velocity
jump at t = 40 s). It is right-continuous: at a breakpoint the later piece is used, and
``intervals`` splits a time span at breakpoints so that an integrator never straddles one.

``ramp_s = T > 0`` on ``Line`` and ``Helix`` warps time so that the piece starts from rest:
``s(tau) = 0`` for ``tau <= 0``, ``s'(tau) = S(tau/T)`` on ``[0, T]`` with ``S`` the degree-9
smoothstep (derivatives 1..4 zero at both ends), ``s' = 1`` afterwards (so
``s = tau - T/2``). The composed derivatives follow from Faa di Bruno's formula exactly.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

__all__ = [
    "Trajectory",
    "Hold",
    "Line",
    "Helix",
    "Waypoints",
    "Piecewise",
    "YawTrajectory",
    "ConstantYaw",
    "LinearYaw",
    "SinusoidYaw",
    "SwarmReference",
    "max_vertical_acceleration",
    "smoothstep9",
]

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


def _s9(order: int, u: float) -> float:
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
    return _s9(order, u)


def _warp(tau: float, ramp_s: float) -> tuple[float, float, float, float, float]:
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
        _s9(0, u),
        _s9(1, u) / T,
        _s9(2, u) / (T * T),
        _s9(3, u) / (T * T * T),
    )


def _compose(f: np.ndarray, s1: float, s2: float, s3: float, s4: float) -> np.ndarray:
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


def _vec3(x: object, name: str) -> np.ndarray:
    v = np.array(x, dtype=float).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return v


class _PiecewiseLike:
    """Lets a single piece stand wherever a ``Piecewise`` is expected."""

    breakpoints: tuple[float, ...] = ()

    def piece_at(self, t: float) -> Trajectory:
        return self  # type: ignore[return-value]

    def intervals(self, t0: float, t1: float) -> list[tuple[float, float, Trajectory]]:
        if t1 < t0:
            raise ValueError(f"intervals: t1={t1} < t0={t0}")
        return [(float(t0), float(t1), self)]  # type: ignore[list-item]


class Trajectory(_PiecewiseLike, ABC):
    """One smooth (C^4) piece of a position reference."""

    @abstractmethod
    def derivatives(self, t: float) -> np.ndarray:
        """(5, 3): position and its 1st..4th time derivatives at ``t``."""


class Hold(Trajectory):
    """Constant position (the first part of (69))."""

    def __init__(self, position_m: np.ndarray) -> None:
        self.position_m = _vec3(position_m, "position_m")
        self._d = np.zeros((5, 3))
        self._d[0] = self.position_m

    def derivatives(self, t: float) -> np.ndarray:
        return self._d.copy()

    def __repr__(self) -> str:
        return f"Hold(position_m={self.position_m.tolist()})"


class _Warped(Trajectory):
    """A piece defined as f(s) with s = warp(t - t0)."""

    def __init__(self, t0_s: float, ramp_s: float) -> None:
        if not (math.isfinite(t0_s) and math.isfinite(ramp_s)) or ramp_s < 0.0:
            raise ValueError(f"need finite t0_s and ramp_s >= 0, got {t0_s}, {ramp_s}")
        self.t0_s = float(t0_s)
        self.ramp_s = float(ramp_s)

    @abstractmethod
    def _f(self, s: float) -> np.ndarray:
        """(5, 3): f and its derivatives 1..4 with respect to s."""

    def derivatives(self, t: float) -> np.ndarray:
        s, s1, s2, s3, s4 = _warp(float(t) - self.t0_s, self.ramp_s)
        return _compose(self._f(s), s1, s2, s3, s4)


class Line(_Warped):
    """Straight line ``start + velocity * s``, s = warp(t - t0)."""

    def __init__(
        self,
        start_m: np.ndarray,
        velocity_m_s: np.ndarray,
        t0_s: float = 0.0,
        ramp_s: float = 0.0,
    ) -> None:
        super().__init__(t0_s, ramp_s)
        self.start_m = _vec3(start_m, "start_m")
        self.velocity_m_s = _vec3(velocity_m_s, "velocity_m_s")

    def _f(self, s: float) -> np.ndarray:
        f = np.zeros((5, 3))
        f[0] = self.start_m + self.velocity_m_s * s
        f[1] = self.velocity_m_s
        return f

    def __repr__(self) -> str:
        return (
            f"Line(start_m={self.start_m.tolist()}, velocity_m_s={self.velocity_m_s.tolist()}, "
            f"t0_s={self.t0_s}, ramp_s={self.ramp_s})"
        )


class Helix(_Warped):
    """Helix about a vertical axis (the second part of (69), errata item 4).

    ``position = centre + radius [cos(w s + phase), sin(w s + phase), 0] + [0, 0, climb s]``,
    ``s = warp(t - t0)``.
    """

    def __init__(
        self,
        centre_m: np.ndarray,
        radius_m: float,
        angular_rate_rad_s: float,
        phase_rad: float,
        climb_rate_m_s: float,
        t0_s: float = 0.0,
        ramp_s: float = 0.0,
    ) -> None:
        super().__init__(t0_s, ramp_s)
        self.centre_m = _vec3(centre_m, "centre_m")
        for name, v in (
            ("radius_m", radius_m),
            ("angular_rate_rad_s", angular_rate_rad_s),
            ("phase_rad", phase_rad),
            ("climb_rate_m_s", climb_rate_m_s),
        ):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
        self.radius_m = float(radius_m)
        self.angular_rate_rad_s = float(angular_rate_rad_s)
        self.phase_rad = float(phase_rad)
        self.climb_rate_m_s = float(climb_rate_m_s)

    def _f(self, s: float) -> np.ndarray:
        w, r = self.angular_rate_rad_s, self.radius_m
        a = w * s + self.phase_rad
        c, sn = math.cos(a), math.sin(a)
        f = np.zeros((5, 3))
        f[0] = self.centre_m
        f[0, 0] += r * c
        f[0, 1] += r * sn
        f[0, 2] += self.climb_rate_m_s * s
        # d^k/ds^k [cos a, sin a] = w^k [cos(a + k pi/2), sin(a + k pi/2)]
        f[1, 0], f[1, 1], f[1, 2] = -r * w * sn, r * w * c, self.climb_rate_m_s
        w2, w3, w4 = w * w, w**3, w**4
        f[2, 0], f[2, 1] = -r * w2 * c, -r * w2 * sn
        f[3, 0], f[3, 1] = r * w3 * sn, -r * w3 * c
        f[4, 0], f[4, 1] = r * w4 * c, r * w4 * sn
        return f

    def __repr__(self) -> str:
        return (
            f"Helix(centre_m={self.centre_m.tolist()}, radius_m={self.radius_m}, "
            f"angular_rate_rad_s={self.angular_rate_rad_s}, phase_rad={self.phase_rad}, "
            f"climb_rate_m_s={self.climb_rate_m_s}, t0_s={self.t0_s}, ramp_s={self.ramp_s})"
        )


class Waypoints(Trajectory):
    """Rest-to-rest waypoints: ``p_k + (p_{k+1} - p_k) S((t - t_k)/(t_{k+1} - t_k))`` per leg.

    S is the degree-9 smoothstep, so derivatives 1..4 vanish at every waypoint and the whole
    trajectory is C^4. Holds the first point before ``times_s[0]`` and the last after the end.
    """

    def __init__(self, points_m: np.ndarray, times_s: np.ndarray) -> None:
        p = np.array(points_m, dtype=float)
        t = np.array(times_s, dtype=float).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 1:
            raise ValueError(f"points_m must have shape (K, 3) with K >= 1, got {p.shape}")
        if t.shape != (p.shape[0],):
            raise ValueError(f"times_s must have {p.shape[0]} entries, got {t.shape[0]}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
            raise ValueError("points_m and times_s must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError(f"times_s must be strictly increasing, got {t.tolist()}")
        self.points_m = p
        self.times_s = t

    def derivatives(self, t: float) -> np.ndarray:
        out = np.zeros((5, 3))
        p, ts = self.points_m, self.times_s
        if t <= ts[0]:
            out[0] = p[0]
            return out
        if t >= ts[-1]:
            out[0] = p[-1]
            return out
        k = int(np.searchsorted(ts, t, side="right")) - 1
        h = ts[k + 1] - ts[k]
        u = (t - ts[k]) / h
        dp = p[k + 1] - p[k]
        out[0] = p[k] + dp * _s9(0, u)
        for n in range(1, 5):
            out[n] = dp * (_s9(n, u) / h**n)
        return out

    def __repr__(self) -> str:
        return f"Waypoints(points_m={self.points_m.tolist()}, times_s={self.times_s.tolist()})"


class Piecewise:
    """Right-continuous concatenation of pieces ``[(start_s, piece), ...]``.

    The first piece also covers all times before its start. At a breakpoint the later
    piece is used (right-hand derivatives; errata: "using right-hand derivatives from t = 40
    on").
    """

    def __init__(self, pieces: list[tuple[float, Trajectory]]) -> None:
        if not pieces:
            raise ValueError("Piecewise needs at least one piece")
        starts = [float(s) for s, _ in pieces]
        if not all(math.isfinite(s) for s in starts):
            raise ValueError(f"piece start times must be finite, got {starts}")
        if any(b <= a for a, b in zip(starts, starts[1:], strict=False)):
            raise ValueError(f"piece start times must be strictly increasing, got {starts}")
        for _, p in pieces:
            if not isinstance(p, Trajectory):
                raise TypeError(f"piece {p!r} is not a Trajectory")
        self.starts: tuple[float, ...] = tuple(starts)
        self.pieces: tuple[Trajectory, ...] = tuple(p for _, p in pieces)
        self.breakpoints: tuple[float, ...] = self.starts[1:]

    def piece_at(self, t: float) -> Trajectory:
        """The piece valid at ``t`` (at a breakpoint: the later piece)."""
        k = int(np.searchsorted(self.breakpoints, t, side="right"))
        return self.pieces[k]

    def derivatives(self, t: float) -> np.ndarray:
        """(5, 3) right-continuous derivatives 0..4 at ``t``."""
        return self.piece_at(t).derivatives(t)

    def intervals(self, t0: float, t1: float) -> list[tuple[float, float, Trajectory]]:
        """Split [t0, t1] at the breakpoints inside it; each with the piece valid on it."""
        if t1 < t0:
            raise ValueError(f"intervals: t1={t1} < t0={t0}")
        cuts = [float(t0)] + [b for b in self.breakpoints if t0 < b < t1] + [float(t1)]
        if t0 == t1:
            return [(float(t0), float(t1), self.piece_at(t0))]
        return [(a, b, self.piece_at(a)) for a, b in zip(cuts, cuts[1:], strict=False)]

    def __repr__(self) -> str:
        body = ", ".join(f"({s}, {p!r})" for s, p in zip(self.starts, self.pieces, strict=True))
        return f"Piecewise([{body}])"


# --------------------------------------------------------------------------------------
# Yaw
# --------------------------------------------------------------------------------------


class YawTrajectory(ABC):
    """Reference yaw psi_d(t), twice differentiable (Assumption 2.1.2)."""

    @abstractmethod
    def derivatives(self, t: float) -> np.ndarray:
        """(3,): psi_d, psidot_d, psiddot_d at ``t`` (rad, rad/s, rad/s^2)."""


class ConstantYaw(YawTrajectory):
    """psi_d = value (Section V uses 0)."""

    def __init__(self, value_rad: float = 0.0) -> None:
        self.value_rad = float(value_rad)

    def derivatives(self, t: float) -> np.ndarray:
        return np.array([self.value_rad, 0.0, 0.0])

    def __repr__(self) -> str:
        return f"ConstantYaw(value_rad={self.value_rad})"


class LinearYaw(YawTrajectory):
    """psi_d = value + rate t."""

    def __init__(self, value_rad: float, rate_rad_s: float) -> None:
        self.value_rad = float(value_rad)
        self.rate_rad_s = float(rate_rad_s)

    def derivatives(self, t: float) -> np.ndarray:
        return np.array([self.value_rad + self.rate_rad_s * t, self.rate_rad_s, 0.0])

    def __repr__(self) -> str:
        return f"LinearYaw(value_rad={self.value_rad}, rate_rad_s={self.rate_rad_s})"


class SinusoidYaw(YawTrajectory):
    """psi_d = offset + amplitude sin(2 pi f t + phase)."""

    def __init__(
        self,
        amplitude_rad: float,
        frequency_hz: float,
        phase_rad: float = 0.0,
        offset_rad: float = 0.0,
    ) -> None:
        self.amplitude_rad = float(amplitude_rad)
        self.frequency_hz = float(frequency_hz)
        self.phase_rad = float(phase_rad)
        self.offset_rad = float(offset_rad)

    def derivatives(self, t: float) -> np.ndarray:
        w = 2.0 * math.pi * self.frequency_hz
        a = w * t + self.phase_rad
        A = self.amplitude_rad
        return np.array(
            [self.offset_rad + A * math.sin(a), A * w * math.cos(a), -A * w * w * math.sin(a)]
        )

    def __repr__(self) -> str:
        return (
            f"SinusoidYaw(amplitude_rad={self.amplitude_rad}, frequency_hz={self.frequency_hz}, "
            f"phase_rad={self.phase_rad}, offset_rad={self.offset_rad})"
        )


# --------------------------------------------------------------------------------------
# Swarm
# --------------------------------------------------------------------------------------


class SwarmReference:
    """Virtual structure (Remark 2.1.2): eta_id(t) = eta_od(t) + l_i, psi_id(t) = psi_d(t).

    Constant offsets make (8)'s second line hold by construction; (8)'s first line needs
    distinct offsets (checked by ``ground.scenario.loader.check_scenario``).
    """

    def __init__(
        self,
        centre: Piecewise | Trajectory,
        offsets_m: np.ndarray,
        yaw: YawTrajectory,
    ) -> None:
        off = np.array(offsets_m, dtype=float)
        if off.ndim != 2 or off.shape[1] != 3 or off.shape[0] < 1:
            raise ValueError(f"offsets_m must have shape (N, 3), got {off.shape}")
        if not np.all(np.isfinite(off)):
            raise ValueError("offsets_m must be finite")
        self.centre = centre
        self.offsets_m = off
        self.yaw = yaw
        self.n_aircraft: int = off.shape[0]

    @property
    def breakpoints(self) -> tuple[float, ...]:
        return tuple(self.centre.breakpoints)

    def piece_at(self, t: float) -> Trajectory:
        """The centre piece valid at ``t`` (right-continuous)."""
        return self.centre.piece_at(t)

    def intervals(self, t0: float, t1: float) -> list[tuple[float, float, Trajectory]]:
        """The centre's ``intervals``."""
        return self.centre.intervals(t0, t1)

    def eta_d(self, t: float, piece: Trajectory | None = None) -> np.ndarray:
        """(N, 5, 3): eta_id and its derivatives 1..4 (from ``piece`` if given)."""
        c = (piece if piece is not None else self.centre).derivatives(t)
        out = np.repeat(c[None, :, :], self.n_aircraft, axis=0)
        out[:, 0, :] += self.offsets_m
        return out

    def psi_d(self, t: float) -> np.ndarray:
        """(N, 3): psi_d, psidot_d, psiddot_d, the same for every aircraft."""
        return np.tile(self.yaw.derivatives(t), (self.n_aircraft, 1))

    def __repr__(self) -> str:
        return (
            f"SwarmReference(centre={self.centre!r}, offsets_m={self.offsets_m.tolist()}, "
            f"yaw={self.yaw!r})"
        )


def _max_vertical_acceleration(
    centre: Piecewise | Trajectory, t0_s: float, t1_s: float, samples: int = 20001
) -> tuple[float, float]:
    """(sup |zddot|, time of the sup) by dense sampling of each interval incl. both ends."""
    best, t_best = 0.0, float(t0_s)
    for a, b, piece in centre.intervals(t0_s, t1_s):
        if isinstance(piece, Hold):
            continue
        if isinstance(piece, Line | Helix):
            # f''_z(s) = 0 for both, so zddot = v_z s''(t): nonzero only inside the ramp.
            a, b = max(a, piece.t0_s), min(b, piece.t0_s + piece.ramp_s)
            if b <= a:
                continue
        ts = np.linspace(a, b, max(int(samples), 2))
        for t in ts:
            z = abs(float(piece.derivatives(float(t))[2, 2]))
            if z > best:
                best, t_best = z, float(t)
    return best, t_best


def max_vertical_acceleration(
    centre: Piecewise | Trajectory, t0_s: float, t1_s: float, samples: int = 20001
) -> float:
    """sup |zddot_od(t)| over [t0_s, t1_s] for condition (9), by dense sampling.

    Each smooth interval (split at breakpoints) is sampled at ``samples`` points including
    both ends, using that interval's piece (so one-sided values at breakpoints count).
    """
    return _max_vertical_acceleration(centre, t0_s, t1_s, samples)[0]
