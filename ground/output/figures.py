"""The paper's three figures (Section V), one function each, drawn from a simulation log.

- Fig. 1 (:func:`fig1_trajectories`): 3-D trajectories; red circles at the start, red disks
  at the first reference switch (t = 40 s in the paper), blue disks at the end.
- Fig. 2 (:func:`fig2_distances_thrusts_errors`): A) d_a and the geometric mean of the
  pairwise distances (plus the minimum separation), B) rotor thrusts f_il, C) position
  error norms, D) attitude errors.
- Fig. 3 (:func:`fig3_repulsion_euler`): A) repulsive-force norms ||Omega_i^Re||, B-D) roll,
  pitch, yaw on the continuous Euler branch (:func:`ground.output.euler.continuous_euler`).

Only the object-oriented matplotlib API is used (no pyplot); PNGs render through Agg.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ground.output.euler import continuous_euler
from ground.output.figure_parts import (
    LOG_FLOOR,
    MAX_POINTS,
    colors,
    decimate,
    finite,
    legend,
    log_floor,
    pair_distance_stats,
    sample_at,
    time_axes,
)
from ground.output.log import Log

FIG1_NAME = "fig1_trajectories.png"
FIG2_NAME = "fig2_distances_thrusts_errors.png"
FIG3_NAME = "fig3_repulsion_euler.png"

_DPI = 130
_EULER_NOTE = "continuous Euler branch starting from the scenario's initial angles"


def fig1_trajectories(log: Log, path: Path, switch_times_s: Sequence[float], title: str) -> Path:
    n = log.n_aircraft
    t = log.t
    pos = finite(log.positions())
    cols = colors(n)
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
            ps = sample_at(t, pos, sw[0])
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


def _four_panels(fig_title: str, run_title: str) -> tuple[Figure, np.ndarray]:
    """A 2 x 2 figure with the paper's caption and the run's title."""
    fig = Figure(figsize=(12.0, 8.5), layout="constrained")
    axs = fig.subplots(2, 2)
    fig.suptitle(_title(fig_title, run_title), fontsize=11)
    return fig, axs


def fig2_distances_thrusts_errors(log: Log, path: Path, switch_times_s: Sequence[float],
                                  title: str) -> Path:
    n = log.n_aircraft
    t = log.t
    cols = colors(n)
    fig, axs = _four_panels("Fig. 2. A) Normalized value of relative distances, B) control "
                            "inputs, C) Position tracking errors, D) Attitude tracking errors",
                            title)

    # A: d_a (paper) and the geometric mean; min separation for a physical reading
    ax = axs[0, 0]
    d_a, gmean, dmin = pair_distance_stats(finite(log.positions()))
    npairs = n * (n - 1) // 2
    expo = "1/24" if n == 6 else f"1/{4 * n}"
    ax.plot(
        *decimate(t, d_a),
        color="k",
        lw=1.4,
        label=rf"$d_a = (\prod_{{i<j}} \|\eta_{{ij}}\|)^{{{expo}}}$ (paper)",
    )
    ax.plot(
        *decimate(t, gmean),
        color="tab:blue",
        lw=1.2,
        label=rf"geometric mean $(\prod \|\eta_{{ij}}\|)^{{1/{npairs}}}$",
    )
    ax.plot(
        *decimate(t, dmin),
        color="tab:red",
        lw=1.0,
        ls="--",
        label=r"min separation $\min_{i<j} \|\eta_{ij}\|$",
    )
    ax.set_ylim(bottom=0.0)
    time_axes(
        ax,
        "A) relative distances",
        "m (d_a: m^(15/24) for N = 6)" if n == 6 else "m",
        switch_times_s,
    )
    ax.legend(fontsize=7, loc="best")

    # B: rotor thrusts; symlog because they are signed and span decades
    ax = axs[0, 1]
    f = finite(log.thrusts())
    for k in range(n):
        for rotor in range(4):
            ax.plot(
                *decimate(t, f[:, k, rotor]),
                color=cols[k],
                lw=0.7,
                alpha=0.85,
                label=f"aircraft {k + 1}" if rotor == 0 else None,
            )
    ax.set_yscale("symlog", linthresh=1.0)
    time_axes(ax, r"B) rotor thrusts $f_{il}$ (symlog, linear below 1 N)", "N", switch_times_s)
    legend(ax, n)

    # C: position error norms
    ax = axs[1, 0]
    e = np.linalg.norm(finite(log.position_errors()), axis=2)
    for k in range(n):
        ax.plot(*decimate(t, log_floor(e[:, k])), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    ax.set_yscale("log")
    time_axes(ax, r"C) position tracking errors $\|\eta_{1i} - \eta_{1id}\|$", "m", switch_times_s)
    legend(ax, n)

    # D: attitude error angles
    ax = axs[1, 1]
    a = finite(log.attitude_errors())
    for k in range(n):
        ax.plot(*decimate(t, log_floor(a[:, k])), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    ax.set_yscale("log")
    time_axes(ax, "D) attitude tracking errors (angle to desired attitude)", "rad", switch_times_s)
    legend(ax, n)

    fig.savefig(path, dpi=_DPI)
    return path


def fig3_repulsion_euler(
    log: Log,
    path: Path,
    switch_times_s: Sequence[float],
    initial_euler_rad: np.ndarray | None,
    title: str,
) -> Path:
    n = log.n_aircraft
    t = log.t
    cols = colors(n)
    fig, axs = _four_panels("Fig. 3. A) Repulsive forces between quadrotors, B) Roll angles, "
                            "C) Pitch angles, D) Yaw angles", title)

    # A: ||Omega_i^Re||; symlog keeps the exact zeros (inactive repulsion) visible as 0
    ax = axs[0, 0]
    rep = np.linalg.norm(finite(log.repulsion()), axis=2)
    for k in range(n):
        ax.plot(*decimate(t, rep[:, k]), color=cols[k], lw=1.0, label=f"aircraft {k + 1}")
    peak = float(np.nanmax(rep)) if rep.size and np.any(np.isfinite(rep)) else 0.0
    linthresh = max(LOG_FLOOR, 10.0 ** math.floor(math.log10(peak)) * 1e-3) if peak > 0 else 1.0
    ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_ylim(bottom=0.0)
    time_axes(
        ax,
        r"A) repulsive forces $\|\Omega_i^{Re}\|$, "
        r"$\Omega_i^{Re} = -\sum_j \beta'_{ij}\eta_{1ij}$"
        f" (symlog, linear below {linthresh:.0e})",
        "controller units",
        switch_times_s,
    )
    legend(ax, n)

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
                *decimate(t, eul_deg[:, k, j]), color=cols[k], lw=1.0, label=f"aircraft {k + 1}"
            )
        time_axes(ax, f"{name} {sym}\n({note})", "deg", switch_times_s)
        legend(ax, n)

    fig.savefig(path, dpi=_DPI)
    return path


def _title(fig_title: str, run_title: str) -> str:
    return f"{fig_title}\n{run_title}" if run_title else fig_title



__all__ = ["FIG1_NAME", "FIG2_NAME", "FIG3_NAME", "fig1_trajectories",
           "fig2_distances_thrusts_errors", "fig3_repulsion_euler"]
