"""The ground service's records: run statistics, log rows, the summary and the outputs.

Statistics (:class:`ground.sim.metrics.RunStats`) are pushed every step and folded in every
few hundred; log rows are buffered per step until every aircraft's command of that step is
in (a process that runs only some of the swarm's agents writes no log), then made and
streamed to ``log.csv.partial`` about once a second (:meth:`Records.stream`, called off
the lockstep's critical path), so a ground that dies keeps what was flown. The file is
written by a thread of its own (:class:`BackgroundLog`): a write that waits on the disk
(a journal commit took 0.2-0.9 s on this VM's disk) never holds the control loop up. A finished run
renames it to ``log.csv`` and writes ``summary.json`` last; a run that did not finish
(interrupted, stalled) keeps ``log.csv.partial`` and writes ``summary.incomplete.json``,
never a summary that looks finished. The summary is built as every other mode's
(:func:`ground.sim.metrics.run_summary`, the same keys), V2's increase taken between log
rows, plus the distributed run's own keys.
"""

from __future__ import annotations

import math
import queue
import threading
from pathlib import Path

import numpy as np

from ground.control.exact import D_ATT_ERR, S1_ACTIVE, S1_CHI_MIN, S1_GUARD
from ground.output.log import LogWriter, log_columns
from ground.service.agent import Agent
from ground.sim.log_kernel import log_row_into, row_size
from ground.sim.metrics import RunStats, run_summary, switch_steps
from ground.sim.model import Diagnostics, SimResult, SwarmModel
from ground.sim.reference_kernel import compile_reference, reference_at_times

SUMMARY = "summary.json"
INCOMPLETE_SUMMARY = "summary.incomplete.json"


class BackgroundLog:
    """A :class:`LogWriter` fed from the control loop and written by its own thread, in
    order. A write error is raised by the next call (and by :meth:`close`), never lost."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self._writer = LogWriter(path, columns)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="log-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while (rows := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._writer.write_rows(rows)
                except BaseException as exc:  # kept for the control loop to raise
                    self._error = exc

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def write_rows(self, rows: np.ndarray) -> None:
        self._raise()
        self._queue.put(rows)

    def _drain(self) -> None:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()

    def close(self) -> None:
        """Every row written, then the log renamed into place (:meth:`LogWriter.close`)."""
        self._drain()
        self._raise()
        self._writer.close()

    def abort(self) -> None:
        """Every row written that can be, the log left ``.partial``."""
        self._drain()
        self._writer.abort()


class Records:
    """Statistics and log rows of one ground process (module docstring)."""

    def __init__(self, scenario, model: SwarmModel, all_ids: list[int], logging: bool) -> None:
        self.scenario_name = scenario.name
        self.model = model
        self.n = len(all_ids)
        self.logging = logging
        self.out_every = max(1, int(round(scenario.control_rate_hz / scenario.output_rate_hz)))
        self.stats = RunStats(self.n)
        self.rows: list[np.ndarray] = []
        self.pending_rows: dict[int, dict[int, tuple]] = {}  # step -> instance -> (chunk, row)
        self.complete_rows: list[tuple[float, dict]] = []
        self.latency_us: list[float] = []
        self.writer: BackgroundLog | None = None
        self._streamed = 0  # rows already written to the log
        # the rows in machine code (ground.sim.log_kernel: SwarmModel.log_row's bits), the
        # references of a stream's rows in one call; None: the Python method
        self._cr = compile_reference(model.reference) if logging else None
        self._offsets = np.ascontiguousarray(model.reference.offsets_m, dtype=float)

    def open_log(self, out_dir: Path) -> None:
        """Start streaming the log into ``out_dir`` (a previous run's outputs removed
        first: they must not vouch for this one)."""
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in (SUMMARY, INCOMPLETE_SUMMARY, "log.csv"):
            (out_dir / name).unlink(missing_ok=True)
        if self.logging:
            self.writer = BackgroundLog(out_dir / "log.csv", self.columns())

    def stream(self) -> None:
        """Make the complete log rows and append them to the log file."""
        done = self.complete_rows
        self.complete_rows = []
        if done and self._cr is not None:
            centre, yaw = reference_at_times(self._cr, np.array([t for t, _ in done]))
            for j, (t, slot) in enumerate(done):
                self._emit_row(t, slot, (centre[j, 0], yaw[j, 0]))
        else:
            for t, slot in done:
                self._emit_row(t, slot)
        if self.writer is not None and len(self.rows) > self._streamed:
            self.writer.write_rows(np.array(self.rows[self._streamed:]))
            self._streamed = len(self.rows)

    def abort_log(self) -> None:
        """Close the log file, keeping its ``.partial`` name (the run did not finish)."""
        if self.writer is not None:
            self.writer.abort()

    def record(self, agents: list[Agent], t: float, step: int, X: np.ndarray,
               rotors: np.ndarray, sat: np.ndarray, S1: np.ndarray, DIAG: np.ndarray,
               nb_p: np.ndarray, use: np.ndarray, nb_ids: np.ndarray) -> None:
        """Statistics and log rows of the given agents' commands at one step (time t, control
        step ``step``; the agents may have moved on since): own states X (m, 13), rotors
        (m, 4), sat (m,), stage-1 rows S1 and diagnostics DIAG; the neighbour positions they
        used are ``nb_p[use[i]]`` (ids ``nb_ids``). Buffered (module docstring)."""
        self.stats.push(tuple(a.instance for a in agents), [a.aircraft_id for a in agents],
                        t, X, rotors, sat, S1[:, S1_GUARD], DIAG[:, D_ATT_ERR], nb_p, use,
                        nb_ids, active=S1[:, S1_ACTIVE], chi_min=S1[:, S1_CHI_MIN])
        if not self.logging:
            return
        if step % self.out_every:
            return
        # the agents' rows as one copy per array (a batch of agents is recorded together),
        # by instance: a later record of the same instances replaces them
        slot = self.pending_rows.setdefault(step, {})
        chunk = (X.copy(), S1.copy(), DIAG.copy(), rotors.copy(), np.array(sat))
        for i, a in enumerate(agents):
            slot[a.instance] = (chunk, i)
        if len(slot) == self.n:
            self.complete_rows.append((t, slot))
            del self.pending_rows[step]

    def finish(self) -> None:
        """Fold the last statistics in and make the last log rows (after the run)."""
        self.stats.flush()
        self.stream()

    def _emit_row(self, t: float, slot: dict, ref: tuple | None = None) -> None:
        """The log row of time t from a complete slot; ``ref``: the reference centre's
        position and yaw at t for the compiled row (None: :meth:`SwarmModel.log_row`)."""
        n = self.n
        chunks: dict[int, tuple] = {}  # id -> (chunk, instances, its rows)
        for inst in range(n):
            chunk, i = slot[inst]
            got = chunks.get(id(chunk))
            if got is None:
                got = chunks[id(chunk)] = (chunk, [], [])
            got[1].append(inst)
            got[2].append(i)
        first = next(iter(chunks.values()))[0]
        X, S1, DIAG, ROT, sat = (np.empty((n, *a.shape[1:]), dtype=a.dtype) for a in first)
        for chunk, insts, rows in chunks.values():
            for dst, src in zip((X, S1, DIAG, ROT, sat), chunk, strict=True):
                dst[insts] = src[rows]
        if ref is None:
            row = self.model.log_row(t, X, Diagnostics(S1, ROT, DIAG),
                                     extra=np.stack([sat, S1[:, S1_GUARD]], axis=1))
        else:
            row = np.empty(row_size(n, True))
            # float: one compiled kind for every caller's sat (int64 in lockstep, float64
            # with an autopilot); a new kind compiled in a real-time loop stalls it
            log_row_into(t, X, S1, ROT, DIAG, ref[0], self._offsets, ref[1],
                         np.asarray(sat, dtype=float), True, row)
        self.rows.append(row)
        self.stats.separation(t, X)

    def columns(self) -> list[str]:
        n = self.n
        return log_columns(n, tuple(f"a{k}_{f}" for k in range(1, n + 1)
                                    for f in ("sat", "guard")))

    def latency_summary(self) -> dict:
        lat = np.array(self.latency_us) if self.latency_us else np.array([math.nan])
        return {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                "max": float(np.max(lat)), "count": len(self.latency_us)}

    def summary(self, mode: str, wall_s: float, duration_s: float, agents: list[Agent],
                process: dict) -> dict:
        """The run's summary: with the whole swarm's log, :func:`run_summary`'s keys (those
        of every mode), then ``process`` (this process's own: link statistics, Zenoh
        counters, latency, ...); without, only ``process``."""
        if self.logging and self.rows:
            R = np.array(self.rows)
            cols = self.columns()
            t, V2 = R[:, 0], R[:, cols.index("V2")]
            down = [a for a in agents if a.crashed]
            crash = ({"time_s": min(a.crash_time_s for a in down),
                      "aircraft": sorted(a.aircraft_id for a in down)} if down else None)
            phys = agents[0].params.get("QS_PHYS_RATE", self.model.scenario.physics_rate_hz)
            s = run_summary(
                self.model, mode, R, cols, wall_s, duration_s, self.stats.stats, step_t=t,
                step_V2=V2, jumps=switch_steps(t, self.model.reference.breakpoints),
                controller=agents[0].controller_name, crash=crash, physics_rate_hz=phys,
                control_rate_hz=agents[0].ctrl_rate,
                integrator={"method": "RK4", "step_s": 1.0 / phys})
            s.update(process)
            return s
        return {"scenario": self.scenario_name, "aircraft": sorted(a.aircraft_id for a in agents),
                "wall_time_s": wall_s, **process}

    def write(self, out_dir: Path, summary: dict) -> None:
        """A finished run (``summary["completed"]``): ``log.csv``, figures and (last)
        ``summary.json`` into ``out_dir``, only the summary without the whole swarm's log.
        Otherwise ``summary.incomplete.json`` and the log left ``.partial``."""
        from ground.output.write import write_outputs, write_summary  # matplotlib: at the end

        out_dir.mkdir(parents=True, exist_ok=True)
        if not summary.get("completed"):
            self.abort_log()
            write_summary(out_dir / INCOMPLETE_SUMMARY, summary)
            return
        if self.logging and self.rows:
            if self.writer is None:  # not streamed (no out_dir at the start)
                self.open_log(out_dir)
            self.stream()
            self.writer.close()
            write_outputs(SimResult(self.scenario_name, summary["mode"], self.columns(),
                                    np.array(self.rows), summary), out_dir, log_written=True)
        else:
            self.abort_log()
            write_summary(out_dir / SUMMARY, summary)


def link_statistics(agents: list[Agent]) -> dict[str, dict]:
    """Each agent's link counters by aircraft id."""
    link = {}
    for a in agents:
        st = a.stats
        link[str(a.aircraft_id)] = {
            "mavlink_packets_received": st.mavlink_rx,
            "mavlink_packets_sent": a.link.tx_frames,
            "mavlink_bad_dropped": a.refused(),
            "mavlink_refused": dict(a.link.rx_refused),
            "mavlink_other_system": st.mavlink_ignored,
            "odometry_received": st.odometry_rx, "odometry_skipped": st.odometry_skipped,
            "commands_sent": st.commands_tx,
            "command_resends": st.command_resends,
            "wrong_address_dropped": st.wrong_address, "peer_repointed": st.repointed,
            "odometry_out_of_step": st.odometry_out_of_step,
            "odometry_nonfinite": st.odometry_nonfinite,
            "airframe_counters": st.airframe}
    return link


__all__ = ["Records", "link_statistics", "SUMMARY", "INCOMPLETE_SUMMARY"]
