"""The pieces the figures are drawn with: series reduced for drawing, values for log axes,
colours, time axes with the reference switches, and the pairwise-distance statistics."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes

LOG_FLOOR = 1e-12
"""Values below this are drawn at this level on logarithmic axes (zeros included)."""

MAX_POINTS = 4000
"""Longer series are reduced to a min/max envelope of about this many points for drawing."""


def envelope_index(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Row indices of a min/max envelope of the 1-D series ``y``: keeps spikes, unlike striding.

    Each of ``max_points // 2`` equal buckets of rows contributes the rows of its minimum and
    maximum; first and last rows are always kept. Non-finite values never win a bucket
    unless the whole bucket is non-finite (then they show as a gap).
    """
    rows = y.shape[0]
    if rows <= max_points:
        return np.arange(rows)
    nb = max(1, max_points // 2)
    size = -(-rows // nb)  # ceil
    pad = nb * size - rows
    fin = np.isfinite(y)
    lo = np.pad(np.where(fin, y, np.inf), (0, pad), constant_values=np.inf).reshape(nb, size)
    hi = np.pad(np.where(fin, y, -np.inf), (0, pad), constant_values=-np.inf).reshape(nb, size)
    base = np.arange(nb) * size
    idx = np.concatenate([base + lo.argmin(axis=1), base + hi.argmax(axis=1), [0, rows - 1]])
    return np.unique(np.minimum(idx, rows - 1))


def decimate(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One series ``(t, y)`` reduced to its min/max envelope for drawing."""
    idx = envelope_index(y)
    return t[idx], y[idx]


def log_floor(y: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-finite -> nan, below LOG_FLOOR -> LOG_FLOOR."""
    y = np.asarray(y, dtype=float)
    return np.where(np.isfinite(y), np.maximum(y, LOG_FLOOR), np.nan)


def finite(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    return np.where(np.isfinite(y), y, np.nan)


def colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if n <= 10 else colormaps["tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def mark_switches(ax: Axes, switch_times_s: Sequence[float]) -> None:
    for k, ts in enumerate(switch_times_s):
        ax.axvline(ts, color="0.5", ls=":", lw=0.9, label="reference switch" if k == 0 else None)


def time_axes(ax: Axes, title: str, ylabel: str, switch_times_s: Sequence[float]) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="major", alpha=0.3)
    mark_switches(ax, switch_times_s)


def legend(ax: Axes, n: int) -> None:
    ax.legend(fontsize=7, ncol=2 if n > 3 else 1, loc="best", framealpha=0.8)


def sample_at(t: np.ndarray, y: np.ndarray, ts: float) -> np.ndarray:
    """Linear interpolation of ``y`` (rows, ...) at time ``ts`` (clamped to the log)."""
    flat = y.reshape(y.shape[0], -1)
    vals = np.array([np.interp(ts, t, flat[:, j]) for j in range(flat.shape[1])])
    return vals.reshape(y.shape[1:])


def pair_distance_stats(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-row (d_a, geometric mean, minimum) of the pairwise distances of ``pos`` (rows,N,3).

    d_a = (prod over unordered pairs ||eta_ij||)^(1/(4N)), which is the paper's exponent
    1/24 for N = 6 (a normalisation only: 6 aircraft have 15 pairs); the geometric mean uses
    1/#pairs. Products are taken as sums of logarithms so 15 factors of ~50 m cannot
    overflow.
    """
    n = pos.shape[1]
    if n < 2:
        nan = np.full(pos.shape[0], np.nan)
        return nan, nan, nan
    i, j = np.triu_indices(n, k=1)
    d = np.linalg.norm(pos[:, i, :] - pos[:, j, :], axis=2)
    with np.errstate(divide="ignore"):
        logsum = np.log(d).sum(axis=1)
    d_a = np.exp(logsum / (4.0 * n))
    gmean = np.exp(logsum / len(i))
    return d_a, gmean, d.min(axis=1)


__all__ = ["LOG_FLOOR", "MAX_POINTS", "envelope_index", "decimate", "log_floor", "finite",
           "colors", "mark_switches", "time_axes", "legend", "sample_at", "pair_distance_stats"]
