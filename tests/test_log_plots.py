"""Tests of the log format (ground.output.log) and the figure replicas (ground.output.plots)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from ground.output.euler import continuous_euler, principal_euler
from ground.output.figure_parts import pair_distance_stats
from ground.output.figures import FIG1_NAME, FIG2_NAME, FIG3_NAME
from ground.output.log import (
    AIRCRAFT_FIELDS,
    SWARM_FIELDS,
    Log,
    LogFormatError,
    LogWriter,
    log_columns,
    partial_path,
    read_log,
)
from ground.output.plots import plot_all, read_summary, redraw


def quat_from_euler(phi: np.ndarray, theta: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """Vectorised (4) of the paper (same as sitl.model.quaternion.quat_from_euler)."""
    cf, sf = np.cos(0.5 * phi), np.sin(0.5 * phi)
    ct, st = np.cos(0.5 * theta), np.sin(0.5 * theta)
    cp, sp = np.cos(0.5 * psi), np.sin(0.5 * psi)
    return np.stack(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ],
        axis=-1,
    )


def paper_initial_euler(n: int) -> np.ndarray:
    """[phi, theta, psi]_i(0) = [4, -4, 1] pi / (6 i) of Section V."""
    return np.array([[4.0, -4.0, 1.0]]) * math.pi / (6.0 * np.arange(1, n + 1)[:, None])


def synthetic_log(n: int, rows: int, t_end: float = 180.0, extra: tuple[str, ...] = ()) -> Log:
    """A log shaped like a Section V run: aircraft swap through the sphere's centre."""
    rng = np.random.default_rng(n * 1000 + rows)
    cols = log_columns(n, extra)
    data = np.zeros((rows, len(cols)))
    t = np.linspace(0.0, t_end, rows)
    data[:, 0] = t
    idx = {c: i for i, c in enumerate(cols)}
    dirs = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    eul0 = paper_initial_euler(n)
    decay = np.exp(-t / 5.0)
    for k in range(1, n + 1):
        d = dirs[(k - 1) % 6] + 0.01 * (k - 1)
        start = 25.0 * d + [0, 0, 50]
        goal = -25.0 * d + [0, 0, 50]
        s = np.clip(t / 30.0, 0, 1)[:, None]
        pos = start + (goal - start) * (3 * s**2 - 2 * s**3)
        after = t > 40.0
        pos[after] += (
            np.stack(
                [
                    np.sin(0.05 * (t[after] - 40)),
                    np.cos(0.05 * (t[after] - 40)) - 1,
                    0.02 * (t[after] - 40),
                ],
                axis=1,
            )
            * 25.0
        )
        err = 50.0 * decay[:, None] * d + 1e-9 * rng.standard_normal((rows, 3))
        eul = eul0[k - 1] * decay[:, None]  # continuous branch converging to level
        q = quat_from_euler(eul[:, 0], eul[:, 1], eul[:, 2])
        for j, f in enumerate(("x_m", "y_m", "z_m")):
            data[:, idx[f"a{k}_{f}"]] = pos[:, j]
            data[:, idx[f"a{k}_e{f[0]}_m"]] = err[:, j]
        for j, f in enumerate(("qw", "qx", "qy", "qz")):
            data[:, idx[f"a{k}_{f}"]] = q[:, j]
        pe = principal_euler(q)
        for j, f in enumerate(("roll_rad", "pitch_rad", "yaw_rad")):
            data[:, idx[f"a{k}_{f}"]] = pe[:, j]
        for rotor in range(1, 5):
            # huge signed spikes after the switch, as in exact mode
            spike = np.where((t > 40) & (t < 41), (-1) ** rotor * 1e8 * np.exp(-(t - 40) * 5), 0)
            data[:, idx[f"a{k}_f{rotor}_n"]] = 1.2 + 30 * decay * (-1) ** rotor + spike
        data[:, idx[f"a{k}_att_err_rad"]] = 2.0 * decay**3
        data[:, idx[f"a{k}_yaw_err_rad"]] = eul[:, 2]
        rep = np.where(t < 22, np.sin(np.pi * t / 22) * 5.0, 0.0)
        data[:, idx[f"a{k}_rep_x"]] = rep * d[0]
        data[:, idx[f"a{k}_rep_y"]] = rep * d[1]
        data[:, idx[f"a{k}_rep_z"]] = rep * d[2]
    pos_all = np.stack(
        [data[:, [idx[f"a{k}_x_m"], idx[f"a{k}_y_m"], idx[f"a{k}_z_m"]]] for k in range(1, n + 1)],
        axis=1,
    )
    data[:, idx["min_sep_m"]] = pair_distance_stats(pos_all)[2]
    data[:, idx["V1"]] = 1e3 * decay
    data[:, idx["V2"]] = 2e3 * decay
    for c in extra:
        data[:, idx[c]] = rng.integers(0, 2, rows)
    return Log(columns=cols, data=data, n_aircraft=n)


# --------------------------------------------------------------------------------------
# log format
# --------------------------------------------------------------------------------------
def test_columns_layout() -> None:
    cols = log_columns(2, extra=("a1_sat",))
    assert cols[0] == "t_s"
    assert cols[1:29] == [f"a1_{f}" for f in AIRCRAFT_FIELDS]
    assert cols[29:57] == [f"a2_{f}" for f in AIRCRAFT_FIELDS]
    assert cols[57:60] == list(SWARM_FIELDS)
    assert cols[-1] == "a1_sat"
    assert len(AIRCRAFT_FIELDS) == 28
    with pytest.raises(ValueError):
        log_columns(1, extra=("V1",))  # duplicate


def test_round_trip(tmp_path: Path) -> None:
    n = 3
    cols = log_columns(n, extra=("a1_sat", "note_x"))
    rng = np.random.default_rng(1)
    # values spanning many decades and signs, including exact-mode thrust magnitudes
    data = rng.standard_normal((57, len(cols))) * 10.0 ** rng.integers(-12, 9, (57, len(cols)))
    data[:, 0] = np.arange(57) * 0.02
    data[3, 5] = np.nan
    data[4, 6] = -np.inf
    path = tmp_path / "log.csv"
    with LogWriter(path, cols) as w:
        w.write_rows(data[:10])
        w.write_rows(data[10])  # a single 1-D row
        w.write_rows(data[11:11])  # empty batch is a no-op
        w.write_rows(data[11:])
        assert partial_path(path).exists() and not path.exists()
    assert path.exists() and not partial_path(path).exists()
    assert w.rows_written == 57

    log = read_log(path)
    assert log.columns == cols
    assert log.n_aircraft == n
    assert log.data.shape == data.shape
    np.testing.assert_allclose(log.data, data, rtol=1e-9, atol=0, equal_nan=True)
    assert np.isnan(log.data[3, 5]) and log.data[4, 6] == -np.inf
    assert log.extra_columns == ["a1_sat", "note_x"]
    np.testing.assert_allclose(log.col("note_x"), data[:, -1], rtol=1e-9)
    np.testing.assert_allclose(log.aircraft(2, "z_m"), data[:, cols.index("a2_z_m")], rtol=1e-9)
    np.testing.assert_allclose(log.t, data[:, 0], rtol=1e-9)
    # stacked accessors pick the right columns for every aircraft
    pos = log.positions()
    assert pos.shape == (57, n, 3)
    for k in range(1, n + 1):
        for arr, fields in (
            (log.positions(), ("x_m", "y_m", "z_m")),
            (log.velocities(), ("vx_m_s", "vy_m_s", "vz_m_s")),
            (log.quaternions(), ("qw", "qx", "qy", "qz")),
            (log.euler(), ("roll_rad", "pitch_rad", "yaw_rad")),
            (log.body_rates(), ("p_rad_s", "q_rad_s", "r_rad_s")),
            (log.thrusts(), ("f1_n", "f2_n", "f3_n", "f4_n")),
            (log.position_errors(), ("ex_m", "ey_m", "ez_m")),
            (log.repulsion(), ("rep_x", "rep_y", "rep_z")),
        ):
            for j, f in enumerate(fields):
                np.testing.assert_array_equal(arr[:, k - 1, j], log.aircraft(k, f))
        np.testing.assert_array_equal(
            log.attitude_errors()[:, k - 1], log.aircraft(k, "att_err_rad")
        )
        np.testing.assert_array_equal(log.yaw_errors()[:, k - 1], log.aircraft(k, "yaw_err_rad"))
    with pytest.raises(IndexError):
        log.aircraft(4, "x_m")
    with pytest.raises(KeyError):
        log.col("nope")


def test_ten_significant_digits(tmp_path: Path) -> None:
    cols = log_columns(1)
    row = np.full(len(cols), math.pi * 1e7)
    path = tmp_path / "l.csv"
    with LogWriter(path, cols) as w:
        w.write_rows(row)
    text = path.read_text().splitlines()
    assert text[0] == ",".join(cols)
    assert text[1].split(",")[0] == "31415926.54"  # '%.10g'
    assert read_log(path).data[0, 0] == pytest.approx(math.pi * 1e7, rel=5e-10)


def test_header_only_log(tmp_path: Path) -> None:
    path = tmp_path / "empty.csv"
    LogWriter(path, log_columns(2)).close()
    log = read_log(path)
    assert log.data.shape == (0, len(log_columns(2)))
    assert log.n_aircraft == 2


def test_partial_kept_on_exception(tmp_path: Path) -> None:
    path = tmp_path / "run" / "log.csv"
    cols = log_columns(1)
    with pytest.raises(RuntimeError, match="boom"):
        with LogWriter(path, cols) as w:
            w.write_rows(np.ones((3, len(cols))))
            raise RuntimeError("boom")
    assert not path.exists()
    part = partial_path(path)
    assert part.name == "log.csv.partial" and part.exists()
    # the partial file holds everything written before the crash
    assert len(part.read_text().splitlines()) == 4
    with pytest.raises(ValueError):
        w.write_rows(np.ones(len(cols)))


def test_write_rows_shape_checked(tmp_path: Path) -> None:
    with LogWriter(tmp_path / "l.csv", log_columns(1)) as w:
        with pytest.raises(ValueError, match="shape"):
            w.write_rows(np.ones((2, 3)))


@pytest.mark.parametrize(
    "content, match",
    [
        ("", "empty file"),
        ("x,y\n1,2\n", "first column"),
        ("t_s,foo\n1,2\n", "no aircraft columns"),
        ("t_s,a1_x_m,a1_y_m\n1,2,3\n", "lacks"),
        (None, "malformed data"),  # a bad number in an otherwise valid log
        ("ragged", "malformed data"),  # a short row
    ],
)
def test_read_log_malformed(tmp_path: Path, content: str | None, match: str) -> None:
    path = tmp_path / "bad.csv"
    cols = log_columns(1)
    good = ",".join(["1"] * len(cols))
    if content is None:
        content = ",".join(cols) + "\n" + good + "\n" + good.replace("1", "x", 3) + "\n"
    elif content == "ragged":
        content = ",".join(cols) + "\n" + good + "\n1,2,3\n"
    path.write_text(content)
    with pytest.raises(LogFormatError, match=match) as info:
        read_log(path)
    assert str(path) in str(info.value)


def test_read_log_missing_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        read_log(tmp_path / "none.csv")


# --------------------------------------------------------------------------------------
# Euler branch
# --------------------------------------------------------------------------------------
def test_principal_euler_matches_sitl() -> None:
    quaternion = pytest.importorskip("sitl.model.quaternion")
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(principal_euler(q), quaternion.euler_from_quat(q), atol=1e-12)


def test_paper_aircraft1_is_principal_equivalent() -> None:
    e = np.radians([120.0, -120.0, 30.0])
    q = quat_from_euler(*e)
    np.testing.assert_allclose(np.degrees(principal_euler(q)), [-60.0, -60.0, -150.0], atol=1e-9)


@pytest.mark.parametrize("through_lock", [True, False])
def test_continuous_euler_pitch_sweep(through_lock: bool) -> None:
    # pitch -120 -> 0 deg with roll/yaw sweeping too; step 0.2 deg hits -90 exactly
    m = 601 if through_lock else 577
    theta = np.radians(np.linspace(-120.0, 0.0, m))
    phi = np.radians(np.linspace(120.0, 10.0, m))
    psi = np.radians(np.linspace(30.0, -200.0, m))  # yaw leaves (-pi, pi]: needs unwrapping
    if through_lock:
        assert np.any(np.isclose(np.degrees(theta), -90.0, atol=1e-12))
    q = quat_from_euler(phi, theta, psi)
    q[::7] *= -1.0  # the quaternion sign must not matter
    truth = np.stack([phi, theta, psi], axis=1)

    principal = principal_euler(q)
    assert np.max(np.abs(np.diff(principal, axis=0))) > 1.0  # the principal triple jumps

    eul = continuous_euler(q, truth[0])
    # starts on the initial (non-principal) branch, pitch passes -90 deg continuously
    np.testing.assert_allclose(eul[0], _wrap_rp(truth[0]), atol=1e-9)
    assert np.max(np.abs(np.diff(eul[:, 1]))) < 1.5 * np.radians(0.21)
    # roll/yaw match the sweep modulo 2 pi, except close to the lock where they are ill-posed
    lock = np.abs(np.cos(theta)) < 1e-2  # within 0.6 deg of the lock (the switch sample)
    err = _wrap_rp(eul - truth)
    err[:, 1] = eul[:, 1] - truth[:, 1]
    np.testing.assert_allclose(err[~lock], 0.0, atol=1e-7)
    np.testing.assert_allclose(eul[lock, 1], truth[lock, 1], atol=1e-6)
    # without initial angles: the principal triple
    np.testing.assert_allclose(continuous_euler(q, None)[~lock], principal[~lock], atol=1e-12)


def _wrap_rp(e: np.ndarray) -> np.ndarray:
    out = np.array(e, dtype=float)
    out[..., 0] = (out[..., 0] + np.pi) % (2 * np.pi) - np.pi
    out[..., 2] = (out[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return out


def test_continuous_euler_nan_rows() -> None:
    q = quat_from_euler(np.zeros(5), np.linspace(0, 0.4, 5), np.zeros(5))
    q[2] = np.nan
    eul = continuous_euler(q, None)
    assert np.isnan(eul[2]).all() and np.isfinite(eul[[0, 1, 3, 4]]).all()


# --------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------
def test_pair_distance_stats() -> None:
    pos = np.zeros((1, 6, 3))
    pos[0, :, 0] = np.arange(6) * 2.0
    d_a, g, dmin = pair_distance_stats(pos)
    i, j = np.triu_indices(6, 1)
    dist = np.abs(pos[0, i, 0] - pos[0, j, 0])
    assert len(dist) == 15
    assert d_a[0] == pytest.approx(np.prod(dist) ** (1 / 24))
    assert g[0] == pytest.approx(np.prod(dist) ** (1 / 15))
    assert dmin[0] == pytest.approx(2.0)


@pytest.mark.parametrize("n, rows", [(2, 300), (6, 9000)])
def test_plot_all(tmp_path: Path, n: int, rows: int) -> None:
    log = synthetic_log(n, rows, extra=("a1_sat",))
    t0 = time.perf_counter()
    paths = plot_all(
        log,
        tmp_path / "figs",
        switch_times_s=[40.0],
        initial_euler_rad=paper_initial_euler(n),
        title=f"synthetic N={n}",
    )
    elapsed = time.perf_counter() - t0
    assert [p.name for p in paths] == [FIG1_NAME, FIG2_NAME, FIG3_NAME]
    for p in paths:
        assert p.exists() and p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert elapsed < 20.0, f"plot_all took {elapsed:.1f} s"


def test_redraw(tmp_path: Path) -> None:
    n = 6
    log = synthetic_log(n, 500)
    with LogWriter(tmp_path / "log.csv", log.columns) as w:
        w.write_rows(log.data)
    # no summary.json at all
    paths = redraw(tmp_path)
    assert [p.name for p in paths] == [FIG1_NAME, FIG2_NAME, FIG3_NAME]
    assert all(p.parent == tmp_path / "figures" and p.stat().st_size > 10_000 for p in paths)
    for p in paths:
        p.unlink()
    summary = {
        "scenario": "paper_section_v",
        "switch_times_s": [40.0],
        "initial_euler_rad": paper_initial_euler(n).tolist(),
        "other": 1,
    }
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    paths = redraw(tmp_path)
    assert len(paths) == 3 and all(p.stat().st_size > 10_000 for p in paths)


def test_read_summary(tmp_path: Path) -> None:
    assert read_summary(tmp_path, 2) == {
        "switch_times_s": [],
        "initial_euler_rad": None,
        "title": tmp_path.name,
    }
    spath = tmp_path / "summary.json"
    spath.write_text(json.dumps({"scenario": "x", "initial_euler_rad": [[1, 2, 3]]}))
    kw = read_summary(tmp_path, 2)  # wrong shape for 2 aircraft: ignored
    assert kw["title"] == "x" and kw["initial_euler_rad"] is None and kw["switch_times_s"] == []
    spath.write_text(json.dumps({"switch_times_s": [40], "initial_euler_rad": [[1, 2, 3]] * 2}))
    kw = read_summary(tmp_path, 2)
    assert kw["switch_times_s"] == [40.0] and kw["initial_euler_rad"].shape == (2, 3)
    spath.write_text("{not json")
    with pytest.raises(ValueError, match="summary.json"):
        read_summary(tmp_path, 2)


def test_envelope_keeps_spikes() -> None:
    from ground.output.figure_parts import MAX_POINTS
    from ground.output.figure_parts import envelope_index as _envelope_index

    y = np.zeros(100_003)
    y[54_321] = 1e8
    y[7] = -3.0
    idx = _envelope_index(y)
    assert len(idx) <= MAX_POINTS + 2
    assert {0, 7, 54_321, 100_002} <= set(idx.tolist())
    np.testing.assert_array_equal(_envelope_index(y[:50]), np.arange(50))
