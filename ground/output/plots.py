"""PNG replicas of the paper's Figs. 1-3 (Section V) drawn from a simulation log.

:func:`plot_all` writes

- ``fig1_trajectories.png``: 3-D trajectories; red circles at the start, red disks at the
  first reference switch (t = 40 s in the paper), blue disks at the end.
- ``fig2_distances_thrusts_errors.png``: A) d_a and the geometric mean of the pairwise
  distances (plus the minimum separation), B) rotor thrusts f_il, C) position error norms,
  D) attitude errors.
- ``fig3_repulsion_euler.png``: A) repulsive-force norms ||Omega_i^Re||, B-D) roll, pitch,
  yaw on the continuous Euler branch (see :func:`continuous_euler`).

Only the object-oriented matplotlib API is used (no pyplot), so nothing here touches the
global backend or figure registry; PNGs render through Agg.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ground.output.log import Log, read_log

LOG_FLOOR = 1e-12
"""Values below this are drawn at this level on logarithmic axes (zeros included)."""

MAX_POINTS = 4000
"""Longer series are reduced to a min/max envelope of about this many points for drawing."""

FIG1_NAME = "fig1_trajectories.png"
FIG2_NAME = "fig2_distances_thrusts_errors.png"
FIG3_NAME = "fig3_repulsion_euler.png"

_DPI = 130
_EULER_NOTE = "continuous Euler branch starting from the scenario's initial angles"
_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------
# Euler angles
# --------------------------------------------------------------------------------------
def principal_euler(quats: np.ndarray) -> np.ndarray:
    """Principal ZYX (roll, pitch, yaw) of Hamilton scalar-first quaternions ``(..., 4)``.

    Same convention as :func:`sitl.model.quaternion.euler_from_quat` (``R1 = Rz Ry Rx``), but
    vectorised numpy so plotting does not need numba.
    """
    q = np.asarray(quats, dtype=float)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    phi = np.arctan2(2.0 * (q0 * q1 + q2 * q3), 1.0 - 2.0 * (q1 * q1 + q2 * q2))
    theta = np.arcsin(np.clip(2.0 * (q0 * q2 - q3 * q1), -1.0, 1.0))
    psi = np.arctan2(2.0 * (q0 * q3 + q1 * q2), 1.0 - 2.0 * (q2 * q2 + q3 * q3))
    return np.stack([phi, theta, psi], axis=-1)


def _nearest_2pi(a: float, ref: float) -> float:
    """``a + 2*pi*n`` closest to ``ref``."""
    return a + _TWO_PI * round((ref - a) / _TWO_PI)


def continuous_euler(quats: np.ndarray, initial_euler_rad: np.ndarray | None) -> np.ndarray:
    """Euler angles ``(rows, 3)`` (roll, pitch, yaw; rad) for the plots.

    Convention: ZYX angles with ``R1 = Rz(psi) Ry(theta) Rx(phi)`` as in the paper's (5).
    Every attitude has two ZYX triples modulo 2*pi, the principal one ``(phi, theta, psi)``
    with ``|theta| <= pi/2`` and ``(phi + pi, pi - theta, psi + pi)``. The plots use the
    principal triple, except that a run whose ``initial_euler_rad`` is not principal
    (|theta0| > pi/2) starts on that branch and follows it continuously (at each sample the
    candidate nearest the previous one) until the pitch has passed closest to +-pi/2
    (within ~11 deg, ``|cos theta| < 0.2``), where both branches meet; from there on the
    principal triple is used. So aircraft 1 of the paper, started at (120, -120, 30) deg,
    shows its pitch going from -120 deg through -90 deg to 0, as the paper describes. Roll
    and yaw are wrapped into (-pi, pi]: an aircraft that tumbles shows jumps of 2 pi.
    """
    q = np.asarray(quats, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ValueError(f"quats must have shape (rows, 4), got {q.shape}")
    rows = q.shape[0]
    if rows == 0:
        return np.empty((0, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    out = principal_euler(q)
    if initial_euler_rad is None:
        return out
    prev = np.asarray(initial_euler_rad, dtype=float).reshape(3).copy()
    pi = math.pi
    if abs(math.cos(prev[1])) > 0.0 and math.cos(prev[1]) >= 0.0:
        return out  # a principal initial triple: principal throughout
    last_cos = math.inf
    for i in range(rows):
        phi, theta, psi = out[i]
        if not (math.isfinite(phi) and math.isfinite(theta) and math.isfinite(psi)):
            continue
        c = abs(math.cos(theta))
        if c < 0.2 and c > last_cos:
            break  # closest to the lock was the previous sample: principal from here on
        last_cos = c
        best, best_d = None, math.inf
        for a, b, c in ((phi, theta, psi), (phi + pi, pi - theta, psi + pi)):
            a, b, c = (_nearest_2pi(a, prev[0]), _nearest_2pi(b, prev[1]),
                       _nearest_2pi(c, prev[2]))
            d = (a - prev[0]) ** 2 + (b - prev[1]) ** 2 + (c - prev[2]) ** 2
            if d < best_d:
                best, best_d = (a, b, c), d
        prev = np.asarray(best)
        out[i] = prev
    out[:, 0] = (out[:, 0] + pi) % _TWO_PI - pi
    out[:, 2] = (out[:, 2] + pi) % _TWO_PI - pi
    return out


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def _envelope_index(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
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


def _decimate(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One series ``(t, y)`` reduced to its min/max envelope for drawing."""
    idx = _envelope_index(y)
    return t[idx], y[idx]


def _floor(y: np.ndarray) -> np.ndarray:
    """Values for a log axis: non-finite -> nan, below LOG_FLOOR -> LOG_FLOOR."""
    y = np.asarray(y, dtype=float)
    return np.where(np.isfinite(y), np.maximum(y, LOG_FLOOR), np.nan)


def _finite(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    return np.where(np.isfinite(y), y, np.nan)


def _colors(n: int) -> list:
    from matplotlib import colormaps

    cmap = colormaps["tab10"] if n <= 10 else colormaps["tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _mark_switches(ax: Axes, switch_times_s: Sequence[float]) -> None:
    for k, ts in enumerate(switch_times_s):
        ax.axvline(ts, color="0.5", ls=":", lw=0.9, label="reference switch" if k == 0 else None)


def _time_axes(ax: Axes, title: str, ylabel: str, switch_times_s: Sequence[float]) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="major", alpha=0.3)
    _mark_switches(ax, switch_times_s)


def _legend(ax: Axes, n: int) -> None:
    ax.legend(fontsize=7, ncol=2 if n > 3 else 1, loc="best", framealpha=0.8)


def _sample_at(t: np.ndarray, y: np.ndarray, ts: float) -> np.ndarray:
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


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------
def _fig1(log: Log, path: Path, switch_times_s: Sequence[float], title: str) -> Path:
    n = log.n_aircraft
    t = log.t
    pos = _finite(log.positions())
    cols = _colors(n)
    fig = Figure(figsize=(8.0, 7.0), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    # a trajectory is smooth: plain striding is enough here
    stride = max(1, -(-log.rows // MAX_POINTS))
    for k in range(n):
        p = np.concatenate([pos[::stride, k, :], pos[-1:, k, :]])
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=cols[k], lw=1.2, label=f"aircraft {k + 1}")
    if log.rows:
        p0 = pos[0]
        ax.scatter(
            p0[:, 0],
            p0[:, 1],
            p0[:, 2],
            s=50,
            facecolors="none",
            edgecolors="red",
            linewidths=1.5,
            label="start",
            depthshade=False,
        )
        sw = [ts for ts in switch_times_s if t[0] <= ts <= t[-1]]
        if sw:
            ps = _sample_at(t, pos, sw[0])
            ax.scatter(
                ps[:, 0],
                ps[:, 1],
                ps[:, 2],
                s=40,
                color="red",
                label=f"t = {sw[0]:g} s",
                depthshade=False,
            )
        pe = pos[-1]
        ax.scatter(
            pe[:, 0],
            pe[:, 1],
            pe[:, 2],
            s=40,
            color="blue",
            label=f"t = {t[-1]:g} s (final)",
            depthshade=False,
        )
        # equal scaling on all axes, so the sphere of starts looks like a sphere
        lo = np.nanmin(pos.reshape(-1, 3), axis=0)
        hi = np.nanmax(pos.reshape(-1, 3), axis=0)
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
            span = np.maximum(hi - lo, 1e-6 * max(1.0, float(np.max(hi - lo))))
            ax.set_box_aspect(tuple(span / span.max()))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(_title("Fig. 1. Trajectories of the aircraft", title), fontsize=11)
    fig.savefig(path, dpi=_DPI)
    return path


def _fig2(log: Log, path: Path, switch_times_s: Sequence[float], title: str) -> Path:
    n = log.n_aircraft
    t = log.t
    cols = _colors(n)
    fig = Figure(figsize=(12.0, 8.5), layout="constrained")
    axs = fig.subplots(2, 2)
    fig.suptitle(
        _title(
            "Fig. 2. A) Normalized value of relative distances, B) control inputs, "
            "C) Position tracking errors, D) Attitude tracking errors",
            title,
        ),
        fontsize=11,
    )

    # A: d_a (paper) and the geometric mean; min separation for a physical reading
    ax = axs[0, 0]
    d_a, gmean, dmin = pair_distance_stats(_finite(log.positions()))
    npairs = n * (n - 1) // 2
    expo = "1/24" if n == 6 else f"1/{4 * n}"
    ax.plot(
        *_decimate(t, d_a),
        color="k",
        lw=1.4,
        label=rf"$d_a = (\prod_{{i<j}} \|\eta_{{ij}}\|)^{{{expo}}}$ (paper)",
    )
    ax.plot(
        *_decimate(t, gmean),
        color="tab:blue",
        lw=1.2,
        label=rf"geometric mean $(\prod \|\eta_{{ij}}\|)^{{1/{npairs}}}$",
    )
    ax.plot(
        *_decimate(t, dmin),
        color="tab:red",
        lw=1.0,
        ls="--",
        label=r"min separation $\min_{i<j} \|\eta_{ij}\|$",
    )
    ax.set_ylim(bottom=0.0)
    _time_axes(
        ax,
        "A) relative distances",
        "m (d_a: m^(15/24) for N = 6)" if n == 6 else "m",
        switch_times_s,
    )
    ax.legend(fontsize=7, loc="best")

    # B: rotor thrusts; symlog because they are signed and span decades
    ax = axs[0, 1]
    f = _finite(log.thrusts())
    for k in range(n):
        for rotor in range(4):
            ax.plot(
                *_decimate(t, f[:, k, rotor]),
                color=cols[k],
                lw=0.7,
                alpha=0.85,
                label=f"aircraft {k + 1}" if rotor == 0 else None,
            )
    ax.set_yscale("symlog", linthresh=1.0)
    _time_axes(ax, r"B) rotor thrusts $f_{il}$ (symlog, linear below 1 N)", "N", switch_times_s)
    _legend(ax, n)

    # C: position error norms
    ax = axs[1, 0]
    e = np.linalg.norm(_finite(log.position_errors()), axis=2)
    for k in range(n):
        ax.plot(*_decimate(t, _floor(e[:, k])), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    ax.set_yscale("log")
    _time_axes(ax, r"C) position tracking errors $\|\eta_{1i} - \eta_{1id}\|$", "m", switch_times_s)
    _legend(ax, n)

    # D: attitude error angles
    ax = axs[1, 1]
    a = _finite(log.attitude_errors())
    for k in range(n):
        ax.plot(*_decimate(t, _floor(a[:, k])), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    ax.set_yscale("log")
    _time_axes(ax, "D) attitude tracking errors (angle to desired attitude)", "rad", switch_times_s)
    _legend(ax, n)

    fig.savefig(path, dpi=_DPI)
    return path


def _fig3(
    log: Log,
    path: Path,
    switch_times_s: Sequence[float],
    initial_euler_rad: np.ndarray | None,
    title: str,
) -> Path:
    n = log.n_aircraft
    t = log.t
    cols = _colors(n)
    fig = Figure(figsize=(12.0, 8.5), layout="constrained")
    axs = fig.subplots(2, 2)
    fig.suptitle(
        _title(
            "Fig. 3. A) Repulsive forces between quadrotors, B) Roll angles, "
            "C) Pitch angles, D) Yaw angles",
            title,
        ),
        fontsize=11,
    )

    # A: ||Omega_i^Re||; symlog keeps the exact zeros (inactive repulsion) visible as 0
    ax = axs[0, 0]
    rep = np.linalg.norm(_finite(log.repulsion()), axis=2)
    for k in range(n):
        ax.plot(*_decimate(t, rep[:, k]), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    peak = float(np.nanmax(rep)) if rep.size and np.any(np.isfinite(rep)) else 0.0
    linthresh = max(LOG_FLOOR, 10.0 ** math.floor(math.log10(peak)) * 1e-3) if peak > 0 else 1.0
    ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_ylim(bottom=0.0)
    _time_axes(
        ax,
        r"A) repulsive forces $\|\Omega_i^{Re}\|$, "
        r"$\Omega_i^{Re} = -\sum_j \beta'_{ij}\eta_{1ij}$"
        f" (symlog, linear below {linthresh:.0e})",
        "controller units",
        switch_times_s,
    )
    _legend(ax, n)

    # B-D: Euler angles on the continuous branch
    quats = log.quaternions()
    init = None if initial_euler_rad is None else np.asarray(initial_euler_rad, dtype=float)
    if init is not None and init.shape != (n, 3):
        raise ValueError(f"initial_euler_rad must have shape ({n}, 3), got {init.shape}")
    eul = np.stack(
        [continuous_euler(quats[:, k, :], None if init is None else init[k]) for k in range(n)],
        axis=1,
    )
    eul_deg = np.degrees(eul)
    note = _EULER_NOTE if init is not None else "continuous Euler branch from the principal angles"
    for j, (name, sym) in enumerate(
        (
            ("B) Roll angles", r"$\phi_i$"),
            ("C) Pitch angles", r"$\theta_i$"),
            ("D) Yaw angles", r"$\psi_i$"),
        )
    ):
        ax = axs.flat[j + 1]
        for k in range(n):
            ax.plot(
                *_decimate(t, eul_deg[:, k, j]), color=cols[k], lw=1.0, label=f"aircraft {k + 1}"
            )
        _time_axes(ax, f"{name} {sym}\n({note})", "deg", switch_times_s)
        _legend(ax, n)

    fig.savefig(path, dpi=_DPI)
    return path


def _title(fig_title: str, run_title: str) -> str:
    return f"{fig_title}\n{run_title}" if run_title else fig_title


def plot_all(
    log: Log,
    out_dir: Path,
    *,
    switch_times_s: Sequence[float] = (),
    initial_euler_rad: np.ndarray | None = None,
    title: str = "",
) -> list[Path]:
    """Write the three figure PNGs for ``log`` into ``out_dir`` (created) and return paths.

    ``switch_times_s``: reference switch times (drawn as dotted lines; the first places the
    red disks of Fig. 1). ``initial_euler_rad``: (N, 3) scenario initial (roll, pitch, yaw),
    rad, the start of the continuous Euler branch of Fig. 3. ``title``: a run label added
    under each figure title.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sw = [float(s) for s in switch_times_s]
    return [
        _fig1(log, out_dir / FIG1_NAME, sw, title),
        _fig2(log, out_dir / FIG2_NAME, sw, title),
        _fig3(log, out_dir / FIG3_NAME, sw, initial_euler_rad, title),
    ]


def read_summary(out_dir: Path, n_aircraft: int) -> dict:
    """``plot_all`` keyword arguments from ``out_dir/summary.json`` (missing file/keys ok).

    Keys used: ``switch_times_s`` (list of s), ``initial_euler_rad`` (N lists of 3 rad; one
    of another shape is ignored), ``scenario`` (title; defaults to the directory name).
    """
    out_dir = Path(out_dir)
    summary: dict = {}
    spath = out_dir / "summary.json"
    if spath.exists():
        try:
            loaded = json.loads(spath.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{spath}: not valid JSON: {e}") from None
        if isinstance(loaded, dict):
            summary = loaded
    switch = [float(s) for s in (summary.get("switch_times_s") or ())]
    init = summary.get("initial_euler_rad")
    init_arr = None
    if init is not None:
        try:
            init_arr = np.asarray(init, dtype=float)
        except (TypeError, ValueError):
            init_arr = None
        if init_arr is not None and init_arr.shape != (n_aircraft, 3):
            init_arr = None  # a summary from another scenario must not break redrawing
    scenario = summary.get("scenario")
    return {
        "switch_times_s": switch,
        "initial_euler_rad": init_arr,
        "title": str(scenario) if scenario else out_dir.name,
    }


def redraw(out_dir: Path) -> list[Path]:
    """Redraw the figures of a run directory: ``out_dir/log.csv`` -> ``out_dir/figures/``.

    Plot options come from ``out_dir/summary.json`` via :func:`read_summary`.
    """
    out_dir = Path(out_dir)
    log = read_log(out_dir / "log.csv")
    return plot_all(log, out_dir / "figures", **read_summary(out_dir, log.n_aircraft))
