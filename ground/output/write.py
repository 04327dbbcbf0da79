"""Writing a run's outputs: ``log.csv``, ``summary.json`` and ``figures/``.

Every file is written under a temporary name and renamed when complete, and
``summary.json`` is written last: a directory with a summary is a finished run (a run that
did not finish writes ``summary.incomplete.json`` instead: ``ground.service.records``).
:func:`check_writable` tells a command before any work that it cannot write its outputs.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from ground.output.log import LogWriter, read_log


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def check_writable(out_dir: Path) -> str | None:
    """None when ``out_dir`` exists or can be made and a file can be written in it, else
    why not (for the command's error message)."""
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        probe = out_dir / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"{out_dir}: not a writable directory ({exc.strerror or exc})"
    return None


def write_summary(path: Path, summary: dict) -> None:
    tmp = path.with_suffix(".json.partial")
    tmp.write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    os.replace(tmp, path)


def write_outputs(result, out_dir: Path, *, plots: bool = True,
                  log_written: bool = False) -> dict[str, Path]:
    """Write log, figures and (last) summary of a :class:`ground.sim.model.SimResult`
    (``log_written``: ``log.csv`` is there already, streamed during the run)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary_path = out_dir / "summary.json"
    if summary_path.exists():
        summary_path.unlink()  # an old summary must not vouch for a new, unfinished run
    log_path = out_dir / "log.csv"
    if not log_written:
        with LogWriter(log_path, result.columns) as w:
            w.write_rows(result.rows)
    paths = {"log": log_path, "summary": summary_path}
    if plots:
        from ground.output.plots import plot_all  # matplotlib: only when plotting

        log = read_log(log_path)
        figs = plot_all(
            log, out_dir / "figures",
            switch_times_s=result.summary.get("switch_times_s", ()),
            initial_euler_rad=np.array(result.summary["initial_euler_rad"])
            if result.summary.get("initial_euler_rad") else None,
            title=f"{result.scenario} ({result.mode})",
        )
        for f in figs:
            paths[f.stem] = f
    write_summary(summary_path, result.summary)
    return paths
