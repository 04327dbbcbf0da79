"""Run statistics and summaries, one place for every mode (exact, fixed-step, distributed).

Pure math on arrays: no I/O.
"""

from __future__ import annotations

import math

import numpy as np

#: the attitude error under which an aircraft counts as recovered
FIVE_DEG = math.radians(5.0)


def pairwise_min_distance(P: np.ndarray) -> tuple[float, int, int]:
    """Smallest distance between any two rows of P (N,3), with the (0-based) pair."""
    n = P.shape[0]
    if n < 2:
        return math.inf, -1, -1
    d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=-1)
    d[np.arange(n), np.arange(n)] = np.inf
    k = int(np.argmin(d))
    return float(d.flat[k]), k // n, k % n


def summary_from_log(model, mode: str, rows: np.ndarray, cols: list[str],
                    wall: float, duration: float) -> dict:
    n = model.n
    idx = {c: k for k, c in enumerate(cols)}
    t = rows[:, 0]
    P = np.stack([rows[:, [idx[f"a{k}_x_m"], idx[f"a{k}_y_m"], idx[f"a{k}_z_m"]]]
                  for k in range(1, n + 1)], axis=1)
    best = (math.inf, -1, -1, 0.0)
    for r in range(len(t)):
        dmin, i, j = pairwise_min_distance(P[r])
        if dmin < best[0]:
            best = (dmin, i, j, float(t[r]))
    fin = rows[-1]
    err = [float(np.linalg.norm([fin[idx[f"a{k}_e{c}_m"]] for c in "xyz"]))
           for k in range(1, n + 1)]
    yaw = [float(abs(fin[idx[f"a{k}_yaw_err_rad"]])) for k in range(1, n + 1)]
    thr = rows[:, [idx[f"a{k}_f{m}_n"] for k in range(1, n + 1) for m in range(1, 5)]]
    return {
        "scenario": model.scenario.name,
        "mode": mode,
        "n_aircraft": n,
        "duration_s": float(t[-1]),
        "requested_duration_s": float(duration),
        "min_separation_m": best[0],
        "min_separation_pair": [best[1] + 1, best[2] + 1],
        "min_separation_time_s": best[3],
        "final_position_error_m": err,
        "final_yaw_error_rad": yaw,
        "rotor_thrust_min_N": float(np.min(thr)),
        "rotor_thrust_max_N": float(np.max(thr)),
        "wall_time_s": wall,
        "real_time_factor": float(t[-1]) / wall if wall > 0 else math.inf,
        "switch_times_s": [float(b) for b in model.reference.breakpoints
                           if 0.0 < b < duration],
        "initial_euler_rad": [np.asarray(s.euler_rad, float).tolist()
                              for s in model.scenario.initial],
    }


def collision_distance(model) -> float:
    """Centre distance below which two aircraft touch: two rotor spans (2 L each)."""
    return float(2.0 * 2.0 * np.max(model.air.arm_length_m))


def lyapunov_summary(t: np.ndarray, V2: np.ndarray, jumps: np.ndarray) -> dict:
    """Largest one-step relative increase of V2 (relative to V2(0)), switch steps excluded.

    ``jumps[k]`` marks the step k -> k+1 that carries the reference switch (an external
    jump of V2, not a property of the closed loop).
    """
    if len(V2) < 2:
        return {"max_V2_increase": 0.0, "V2_initial": float(V2[0]) if len(V2) else None}
    # Relative to V2(0); an aircraft at rest on its reference has V2(0) = 0: absolute then.
    dV = np.diff(V2) / (V2[0] if V2[0] > 0 else 1.0)
    keep = ~np.asarray(jumps[: len(dV)], dtype=bool)
    inc = float(np.max(dV[keep])) if np.any(keep) else 0.0
    k = int(np.argmax(np.where(keep, dV, -np.inf)))
    return {"max_V2_increase": max(inc, 0.0), "max_V2_increase_time_s": float(t[k + 1]),
            "V2_initial": float(V2[0]), "V2_final": float(V2[-1])}


class RunStats:
    """Per-aircraft statistics of a distributed run, as the fixed-step run reports them."""

    def __init__(self, n: int) -> None:
        self.sat_steps = np.zeros(n, dtype=int)
        self.sat_last = np.full(n, -math.inf)
        self.guard_steps = np.zeros(n, dtype=int)
        self.max_rate = np.zeros(n)
        self.under5 = np.full(n, math.nan)
        self.rot_min = math.inf
        self.rot_max = -math.inf
        self.sep = (math.inf, -1, -1, 0.0)
        self.seen = (math.inf, -1, -1, 0.0)  # closest neighbour any agent here saw
        self._bufs: dict[tuple, dict] = {}

    CHUNK = 256

    def push(self, idx: tuple[int, ...], ids: list[int], t: float, X: np.ndarray,
             rotors: np.ndarray, sat: np.ndarray, guard: np.ndarray, att_err: np.ndarray,
             nb_p: np.ndarray, use: np.ndarray, nb_ids: np.ndarray) -> None:
        """One step of the aircraft ``idx`` (0-based; MAVLink ids ``ids``), one row per
        aircraft; the neighbours they saw are ``nb_p[use[i]]`` (ids ``nb_ids``). Buffered
        per group of aircraft and neighbour set."""
        key = (idx, use.shape)
        b = self._bufs.get(key)
        if b is not None and b["use"] is not use and not (
                np.array_equal(use, b["use"]) and np.array_equal(nb_ids, b["nb_ids"])):
            self._flush(key)
            b = None
        if b is None:
            b = self._bufs[key] = {"rows": [], "use": use, "nb_ids": nb_ids, "ids": ids}
        b["rows"].append((t, X[:, 10:13].copy(), X[:, 0:3].copy(), rotors.copy(), sat.copy(),
                          guard.copy(), att_err.copy(), nb_p.copy()))
        if len(b["rows"]) >= self.CHUNK:
            self._flush(key)

    def flush(self) -> None:
        """Fold every buffered step into the statistics."""
        for key in list(self._bufs):
            self._flush(key)

    def _flush(self, key: tuple) -> None:
        """Fold one group's buffered steps in, vectorised over steps."""
        b = self._bufs.pop(key)
        if not b["rows"]:
            return
        idx = list(key[0])
        t, W, P, ROT, SAT, GUARD, ATT, NB = (np.array(c) for c in zip(*b["rows"],
                                                                        strict=True))
        hit = SAT != 0
        self.sat_steps[idx] += hit.sum(axis=0)
        last = np.where(hit, t[:, None], -math.inf).max(axis=0)
        self.sat_last[idx] = np.maximum(self.sat_last[idx], last)
        self.guard_steps[idx] += (GUARD > 0).sum(axis=0)
        self.max_rate[idx] = np.maximum(self.max_rate[idx],
                                        np.sqrt((W ** 2).sum(axis=2)).max(axis=0))
        under = ATT < FIVE_DEG
        for c, i in enumerate(idx):
            if math.isnan(self.under5[i]) and under[:, c].any():
                self.under5[i] = t[int(under[:, c].argmax())]
        self.rot_min = min(self.rot_min, float(ROT.min()))
        self.rot_max = max(self.rot_max, float(ROT.max()))
        if NB.shape[1]:
            d2 = ((NB[:, None, :, :] - P[:, :, None, :]) ** 2).sum(axis=3)
            d2[:, ~b["use"]] = math.inf
            k, i, j = np.unravel_index(int(d2.argmin()), d2.shape)
            if d2[k, i, j] < self.seen[0] ** 2:
                self.seen = (math.sqrt(d2[k, i, j]), b["ids"][i], int(b["nb_ids"][j]),
                             float(t[k]))

    def separation(self, t, X) -> None:
        d, i, j = pairwise_min_distance(X[:, 0:3])
        if d < self.sep[0]:
            self.sep = (d, i, j, t)

    def summary(self) -> dict:
        fin = [None if not math.isfinite(x) else float(x) for x in self.sat_last]
        return {
            "saturation_steps": self.sat_steps.tolist(), "saturation_last_s": fin,
            "guard_steps": self.guard_steps.tolist(),
            "max_body_rate_rad_s": self.max_rate.tolist(),
            "attitude_under_5deg_s": [None if math.isnan(x) else float(x) for x in self.under5],
            "rotor_thrust_min_N": self.rot_min, "rotor_thrust_max_N": self.rot_max,
        }
