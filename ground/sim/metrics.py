"""Run statistics and summaries, one place for every mode (exact, fixed-step, distributed).

Per-aircraft statistics live in one array of layout ``ST_*`` (:func:`new_stats`), folded
one control (or integrator) step at a time by :func:`fold_step`, the same compiled code in
the fixed-step kernel, the exact run and the distributed run (:class:`RunStats`).
:func:`run_summary` builds every mode's summary, with the keys :data:`SUMMARY_KEYS`.

Pure math on arrays: no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sitl.model.state import POS, POS0, RATE, RATE0

#: the attitude error under which an aircraft counts as recovered
FIVE_DEG = math.radians(5.0)

# Columns of the per-aircraft statistics array (N, STATS_SIZE).
ST_SAT_STEPS = 0  # control steps with a saturated allocation
ST_SAT_LAST = 1  # time of the last one, s (-inf: none)
ST_GUARD_STEPS = 2  # steps with the finite guard of beta active
ST_MAX_RATE = 3  # largest body rate norm, rad/s
ST_UNDER5 = 4  # first time the attitude error fell under 5 deg, s (nan: not yet)
ST_ROT_MIN = 5  # smallest applied rotor thrust, N
ST_ROT_MAX = 6  # largest applied rotor thrust, N
ST_CRASH = 7  # ground contact time, s (nan: none)
ST_GUARD_FIRST = 8  # first and last guard time, s (nan: none)
ST_GUARD_LAST = 9
ST_ACTIVE_LAST = 10  # last time any pair of this aircraft had chi_ij < b, s (-inf: none)
ST_CHI_MIN = 11  # smallest chi_ij seen (inf: none)
STATS_SIZE = 12

#: keys every mode's summary carries (exact, fixed-step, distributed)
SUMMARY_KEYS = frozenset({
    "scenario", "mode", "n_aircraft", "duration_s", "requested_duration_s",
    "min_separation_m", "min_separation_pair", "min_separation_time_s",
    "final_position_error_m", "final_yaw_error_rad", "rotor_thrust_min_N",
    "rotor_thrust_max_N", "wall_time_s", "real_time_factor", "switch_times_s",
    "initial_euler_rad",
    "max_V2_increase", "max_V2_increase_time_s", "V2_initial", "V2_final",
    "saturation_steps", "saturation_last_s", "guard_steps", "guard_events",
    "max_body_rate_rad_s", "attitude_under_5deg_s", "repulsion_last_active_s", "chi_min",
    "controller", "airframe", "motor_time_constant_s", "rotor_limits_N", "collision",
    "collision_distance_m", "crash", "physics_rate_hz", "control_rate_hz", "integrator",
})


def new_stats(n: int) -> np.ndarray:
    """The statistics of n aircraft before the first step."""
    st = np.zeros((n, STATS_SIZE))
    st[:, [ST_SAT_LAST, ST_ROT_MAX, ST_ACTIVE_LAST]] = -math.inf
    st[:, [ST_ROT_MIN, ST_CHI_MIN]] = math.inf
    st[:, [ST_UNDER5, ST_CRASH, ST_GUARD_FIRST, ST_GUARD_LAST]] = math.nan
    return st


@njit(cache=True)
def body_rate_norms(X: np.ndarray) -> np.ndarray:
    """|omega| of every aircraft of a swarm state (N,13), summed p^2 + q^2 + r^2 in order."""
    out = np.empty(X.shape[0])
    for i in range(X.shape[0]):
        out[i] = math.sqrt(X[i, RATE0] ** 2 + X[i, RATE0 + 1] ** 2 + X[i, RATE0 + 2] ** 2)
    return out


@njit(cache=True)
def fold_step(stats: np.ndarray, rows: np.ndarray, t: float, rate: np.ndarray,
              rotors: np.ndarray, sat: np.ndarray, guard: np.ndarray, active: np.ndarray,
              chi_min: np.ndarray, att_err: np.ndarray) -> None:
    """Fold one step at time t of the aircraft ``rows`` (their rows of ``stats``) in: body
    rate norms (m,), applied rotor thrusts (m, 4), allocation flags (m,), guarded, active
    pairs and smallest chi_ij (m,) of their stage-1 rows, attitude errors (m,)."""
    for r in range(rows.shape[0]):
        i = rows[r]
        for c in range(rotors.shape[1]):
            f = rotors[r, c]
            stats[i, ST_ROT_MIN] = min(stats[i, ST_ROT_MIN], f)
            stats[i, ST_ROT_MAX] = max(stats[i, ST_ROT_MAX], f)
        # last/first times by max/min: buffered groups of steps may come out of order
        if sat[r] != 0:
            stats[i, ST_SAT_STEPS] += 1
            stats[i, ST_SAT_LAST] = max(stats[i, ST_SAT_LAST], t)
        if guard[r] > 0:
            stats[i, ST_GUARD_STEPS] += 1
            if math.isnan(stats[i, ST_GUARD_FIRST]):
                stats[i, ST_GUARD_FIRST] = t
                stats[i, ST_GUARD_LAST] = t
            else:
                stats[i, ST_GUARD_FIRST] = min(stats[i, ST_GUARD_FIRST], t)
                stats[i, ST_GUARD_LAST] = max(stats[i, ST_GUARD_LAST], t)
        if active[r] > 0:
            stats[i, ST_ACTIVE_LAST] = max(stats[i, ST_ACTIVE_LAST], t)
        stats[i, ST_CHI_MIN] = min(stats[i, ST_CHI_MIN], chi_min[r])
        stats[i, ST_MAX_RATE] = max(stats[i, ST_MAX_RATE], rate[r])
        if math.isnan(stats[i, ST_UNDER5]) and att_err[r] < FIVE_DEG:
            stats[i, ST_UNDER5] = t


@njit(cache=True)
def fold_steps(stats: np.ndarray, rows: np.ndarray, t: np.ndarray, rate: np.ndarray,
               rotors: np.ndarray, sat: np.ndarray, guard: np.ndarray, active: np.ndarray,
               chi_min: np.ndarray, att_err: np.ndarray) -> None:
    """:func:`fold_step` of K steps in order; every array has the step as first axis."""
    for k in range(t.shape[0]):
        fold_step(stats, rows, t[k], rate[k], rotors[k], sat[k], guard[k], active[k],
                  chi_min[k], att_err[k])


@njit(cache=True)
def fold_separation(sep: np.ndarray, t: float, X: np.ndarray) -> None:
    """Fold the smallest pairwise distance of swarm state X (N,13) at time t into
    ``sep`` = [d, i, j, t] (0-based pair; the first smallest pair in (i, j > i) order)."""
    n = X.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            d = math.sqrt((X[i, POS0] - X[j, POS0]) ** 2 + (X[i, POS0 + 1] - X[j, POS0 + 1]) ** 2
                          + (X[i, POS0 + 2] - X[j, POS0 + 2]) ** 2)
            if d < sep[0]:
                sep[0], sep[1], sep[2], sep[3] = d, i, j, t


@njit(cache=True)
def closest_seen(NB: np.ndarray, P: np.ndarray, use: np.ndarray
                 ) -> tuple[float, int, int, int]:
    """The closest neighbour seen over steps: the smallest squared distance between own
    position ``P[k, i]`` (steps k, agents i) and neighbour position ``NB[k, j]`` over the
    pairs ``use[i, j]``, and its (k, i, j); numpy's ``argmin`` of the masked table
    ``((NB[:, None] - P[:, :, None]) ** 2).sum(axis=3)`` without making it (256 steps of
    100 aircraft were a 61 MB temporary): the first smallest in (k, i, j) order, and no
    answer (inf, -1, -1, -1) when a used pair is NaN (argmin would stop there)."""
    best, bk, bi, bj = math.inf, -1, -1, -1
    for k in range(NB.shape[0]):
        for i in range(P.shape[1]):
            for j in range(NB.shape[1]):
                if not use[i, j]:
                    continue
                dx = NB[k, j, 0] - P[k, i, 0]
                dy = NB[k, j, 1] - P[k, i, 1]
                dz = NB[k, j, 2] - P[k, i, 2]
                d2 = dx * dx + dy * dy + dz * dz  # numpy's sum of three: the same bits
                if d2 != d2:
                    return math.inf, -1, -1, -1
                if d2 < best or bk < 0:
                    best, bk, bi, bj = d2, k, i, j
    return best, bk, bi, bj


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def aircraft_summary(stats: np.ndarray) -> dict:
    """The summary keys of the per-aircraft statistics."""
    active = float(stats[:, ST_ACTIVE_LAST].max()) if len(stats) else -math.inf
    return {
        "saturation_steps": stats[:, ST_SAT_STEPS].astype(int).tolist(),
        "saturation_last_s": [_finite_or_none(x) for x in stats[:, ST_SAT_LAST]],
        "guard_steps": stats[:, ST_GUARD_STEPS].astype(int).tolist(),
        "guard_events": [{"aircraft": i + 1, "first_s": float(stats[i, ST_GUARD_FIRST]),
                          "last_s": float(stats[i, ST_GUARD_LAST])}
                         for i in range(len(stats)) if stats[i, ST_GUARD_STEPS] > 0],
        "max_body_rate_rad_s": stats[:, ST_MAX_RATE].tolist(),
        "attitude_under_5deg_s": [None if math.isnan(x) else float(x)
                                  for x in stats[:, ST_UNDER5]],
        "rotor_thrust_min_N": float(stats[:, ST_ROT_MIN].min()),
        "rotor_thrust_max_N": float(stats[:, ST_ROT_MAX].max()),
        "repulsion_last_active_s": active if active > -math.inf else None,
        "chi_min": float(stats[:, ST_CHI_MIN].min()),
    }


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
    """The summary keys that come from the log rows (separation, final errors, thrusts)."""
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
        v0 = float(V2[0]) if len(V2) else None
        return {"max_V2_increase": 0.0, "max_V2_increase_time_s": None, "V2_initial": v0,
                "V2_final": v0}
    # Relative to V2(0); an aircraft at rest on its reference has V2(0) = 0: absolute then.
    dV = np.diff(V2) / (V2[0] if V2[0] > 0 else 1.0)
    keep = ~np.asarray(jumps[: len(dV)], dtype=bool)
    inc = float(np.max(dV[keep])) if np.any(keep) else 0.0
    k = int(np.argmax(np.where(keep, dV, -np.inf)))
    return {"max_V2_increase": max(inc, 0.0), "max_V2_increase_time_s": float(t[k + 1]),
            "V2_initial": float(V2[0]), "V2_final": float(V2[-1])}


def switch_steps(t: np.ndarray, breakpoints) -> np.ndarray:
    """``jumps[k]``: the step from t[k] to t[k+1] crosses a reference switch (for
    :func:`lyapunov_summary`)."""
    jumps = np.zeros(len(t), dtype=bool)
    for b in breakpoints:
        jumps[:-1] |= (t[:-1] < b) & (t[1:] >= b)
    return jumps


def run_summary(model, mode: str, rows: np.ndarray, cols: list[str], wall: float,
                duration: float, stats: np.ndarray, *, step_t: np.ndarray,
                step_V2: np.ndarray, jumps: np.ndarray, controller: str, crash: dict | None,
                physics_rate_hz: float | None, control_rate_hz: float | None,
                integrator: dict, sep: tuple | None = None) -> dict:
    """The summary of one run (keys :data:`SUMMARY_KEYS`): the log's, V2's and the
    per-aircraft statistics' (thrust extremes over the log and every step), plus the run's
    setting. ``sep`` (d, i, j, t): a smaller separation seen between log rows."""
    s = summary_from_log(model, mode, rows, cols, wall, duration)
    s.update(lyapunov_summary(step_t, step_V2, jumps))
    if sep is not None and sep[0] < s["min_separation_m"]:
        s.update({"min_separation_m": sep[0], "min_separation_pair": [sep[1] + 1, sep[2] + 1],
                  "min_separation_time_s": sep[3]})
    rot_min, rot_max = s["rotor_thrust_min_N"], s["rotor_thrust_max_N"]
    s.update(aircraft_summary(stats))
    s["rotor_thrust_min_N"] = min(s["rotor_thrust_min_N"], rot_min)
    s["rotor_thrust_max_N"] = max(s["rotor_thrust_max_N"], rot_max)
    air = model.air
    s.update({
        "controller": controller,
        "airframe": "ideal" if np.all(np.isinf(air.rotor_max_n)) else "realistic",
        "motor_time_constant_s": air.motor_time_constant_s.tolist(),
        "rotor_limits_N": [air.rotor_min_n.tolist(), air.rotor_max_n.tolist()],
        "collision": bool(s["min_separation_m"] < collision_distance(model)),
        "collision_distance_m": collision_distance(model),
        "crash": crash,
        "physics_rate_hz": physics_rate_hz,
        "control_rate_hz": control_rate_hz,
        "integrator": integrator,
    })
    return s


class RunStats:
    """Per-aircraft statistics of a distributed run, as the fixed-step run reports them.

    Steps are buffered per group of aircraft and neighbour set and folded in (by
    :func:`fold_steps`) every :attr:`CHUNK` steps, off the lockstep's critical path. ``seen``
    is the closest neighbour any agent here saw, ``sep`` the closest pair of the log rows.
    """

    CHUNK = 256

    def __init__(self, n: int) -> None:
        self.stats = new_stats(n)
        self.sep = (math.inf, -1, -1, 0.0)
        self.seen = (math.inf, -1, -1, 0.0)
        self._bufs: dict[tuple, dict] = {}
        self._pairs_reported = False  # push() was given active / chi_min

    def push(self, idx: tuple[int, ...], ids: list[int], t: float, X: np.ndarray,
             rotors: np.ndarray, sat: np.ndarray, guard: np.ndarray, att_err: np.ndarray,
             nb_p: np.ndarray, use: np.ndarray, nb_ids: np.ndarray, *,
             active: np.ndarray | None = None, chi_min: np.ndarray | None = None) -> None:
        """One step of the aircraft ``idx`` (0-based; MAVLink ids ``ids``), one row per
        aircraft; the neighbours they saw are ``nb_p[use[i]]`` (ids ``nb_ids``). ``active``
        and ``chi_min``: the S1_ACTIVE and S1_CHI_MIN columns of their stage-1 rows (for
        ``repulsion_last_active_s`` and ``chi_min``; none: not reported). Buffered per group
        of aircraft and neighbour set."""
        key = (idx, use.shape)
        b = self._bufs.get(key)
        if b is not None and b["use"] is not use and not (
                np.array_equal(use, b["use"]) and np.array_equal(nb_ids, b["nb_ids"])):
            self._flush(key)
            b = None
        if b is None:
            b = self._bufs[key] = {"rows": [], "use": use, "nb_ids": nb_ids, "ids": ids}
        m = len(idx)
        self._pairs_reported |= active is not None or chi_min is not None
        act = np.zeros(m) if active is None else np.array(active, dtype=float)
        chi = np.full(m, math.inf) if chi_min is None else np.array(chi_min, dtype=float)
        b["rows"].append((t, X[:, RATE].copy(), X[:, POS].copy(), rotors.copy(), sat.copy(),
                          guard.copy(), att_err.copy(), nb_p.copy(), act, chi))
        if len(b["rows"]) >= self.CHUNK:
            self._flush(key)

    def flush(self) -> None:
        """Fold every buffered step into the statistics."""
        for key in list(self._bufs):
            self._flush(key)

    def _flush(self, key: tuple) -> None:
        """Fold one group's buffered steps in."""
        b = self._bufs.pop(key)
        if not b["rows"]:
            return
        t, W, P, ROT, SAT, GUARD, ATT, NB, ACT, CHI = (np.array(c) for c in zip(*b["rows"],
                                                                               strict=True))
        rate = np.sqrt((W ** 2).sum(axis=2))  # numpy's sum, as this mode always reported it
        fold_steps(self.stats, np.array(key[0], dtype=np.int64), t.astype(float), rate,
                   ROT.astype(float), SAT.astype(np.int64), GUARD.astype(float), ACT, CHI,
                   ATT.astype(float))
        if NB.shape[1]:
            d2, k, i, j = closest_seen(np.ascontiguousarray(NB, dtype=float),
                                       np.ascontiguousarray(P, dtype=float),
                                       np.ascontiguousarray(b["use"], dtype=np.bool_))
            if k >= 0 and d2 < self.seen[0] ** 2:
                self.seen = (math.sqrt(d2), b["ids"][i], int(b["nb_ids"][j]), float(t[k]))

    def separation(self, t, X) -> None:
        d, i, j = pairwise_min_distance(X[:, POS])
        if d < self.sep[0]:
            self.sep = (d, i, j, t)

    # the per-aircraft views the fixed-step run's statistics have
    sat_steps = property(lambda self: self.stats[:, ST_SAT_STEPS].astype(int))
    sat_last = property(lambda self: self.stats[:, ST_SAT_LAST])
    guard_steps = property(lambda self: self.stats[:, ST_GUARD_STEPS].astype(int))
    max_rate = property(lambda self: self.stats[:, ST_MAX_RATE])
    under5 = property(lambda self: self.stats[:, ST_UNDER5])
    rot_min = property(lambda self: float(self.stats[:, ST_ROT_MIN].min()))
    rot_max = property(lambda self: float(self.stats[:, ST_ROT_MAX].max()))

    def summary(self) -> dict:
        """The per-aircraft summary keys (:func:`aircraft_summary`; without
        ``repulsion_last_active_s`` and ``chi_min`` unless push() was given them)."""
        s = aircraft_summary(self.stats)
        if not self._pairs_reported:
            del s["repulsion_last_active_s"], s["chi_min"]
        return s
