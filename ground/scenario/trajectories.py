"""Position reference trajectories (Assumption 2.1.2, Remark 2.1.2, (69)).

Every position trajectory returns its value and its first four time derivatives as a
``(5, 3)`` array (Assumption 2.1.2 asks for references four times differentiable; the
attitude stage uses derivatives up to the fourth). Positions are in metres in the paper's
earth frame (z up), times in seconds.

A ``Piecewise`` reference may be only piecewise smooth (the printed (69) has a velocity
jump at t = 40 s). It is right-continuous: at a breakpoint the later piece is used, and
``intervals`` splits a time span at breakpoints so that an integrator never straddles one.

``ramp_s = T > 0`` on ``Line`` and ``Helix`` starts the piece from rest by the C^4 time
warp of :mod:`ground.scenario.smoothstep`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from ground.scenario.smoothstep import compose, s9, warp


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
        s, s1, s2, s3, s4 = warp(float(t) - self.t0_s, self.ramp_s)
        return compose(self._f(s), s1, s2, s3, s4)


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
        out[0] = p[k] + dp * s9(0, u)
        for n in range(1, 5):
            out[n] = dp * (s9(n, u) / h**n)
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


def sup_vertical_acceleration(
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
    return sup_vertical_acceleration(centre, t0_s, t1_s, samples)[0]
