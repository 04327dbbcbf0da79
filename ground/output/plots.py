"""PNG replicas of the paper's Figs. 1-3 (Section V) drawn from a simulation log.

:func:`plot_all` writes

- ``fig1_trajectories.png``: 3-D trajectories; red circles at the start, red disks at the
  first reference switch (t = 40 s in the paper), blue disks at the end.
- ``fig2_distances_thrusts_errors.png``: A) d_a and the geometric mean of the pairwise
  distances (plus the minimum separation), B) rotor thrusts f_il, C) position error norms,
  D) attitude errors.
- ``fig3_repulsion_euler.png``: A) repulsive-force norms ||Omega_i^Re||, B-D) roll, pitch,
  yaw on the continuous Euler branch (see :func:`ground.output.euler.continuous_euler`).

:func:`redraw` draws them again from a run directory's ``log.csv`` and ``summary.json``.
The figures themselves: :mod:`ground.output.figures` (drawn with
:mod:`ground.output.figure_parts`). Only the object-oriented matplotlib API is used (no
pyplot), so nothing here touches the global backend or figure registry; PNGs render
through Agg.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ground.output.figures import (
    FIG1_NAME,
    FIG2_NAME,
    FIG3_NAME,
    fig1_trajectories,
    fig2_distances_thrusts_errors,
    fig3_repulsion_euler,
)
from ground.output.log import Log, read_log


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
        fig1_trajectories(log, out_dir / FIG1_NAME, sw, title),
        fig2_distances_thrusts_errors(log, out_dir / FIG2_NAME, sw, title),
        fig3_repulsion_euler(log, out_dir / FIG3_NAME, sw, initial_euler_rad, title),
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


__all__ = ["plot_all", "read_summary", "redraw"]
