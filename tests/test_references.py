"""Tests for ground.scenario.references: derivatives, time warp, waypoints, piecewise, (69)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.scenario.references import SwarmReference
from ground.scenario.smoothstep import smoothstep9
from ground.scenario.trajectories import (
    Helix,
    Hold,
    Line,
    Piecewise,
    Waypoints,
    max_vertical_acceleration,
)
from ground.scenario.yaw import ConstantYaw, LinearYaw, SinusoidYaw

R0 = 25.0


def paper_centre() -> Piecewise:
    return Piecewise(
        [
            (0.0, Hold([0.0, 0.0, 50.0])),
            (40.0, Helix([0.0, -25.0, 50.0], 25.0, -0.05, math.pi / 2, 0.5, t0_s=40.0)),
        ]
    )


TRAJECTORIES = {
    "hold": Hold([1.0, 2.0, 3.0]),
    "line": Line([1.0, -2.0, 3.0], [0.5, -1.5, 2.0], t0_s=1.0),
    "line-ramp": Line([1.0, -2.0, 3.0], [0.5, -1.5, 2.0], t0_s=1.0, ramp_s=4.0),
    "helix": Helix([0.0, -25.0, 50.0], 25.0, -0.05, 0.3, 0.5, t0_s=2.0),
    "helix-fast-ramp": Helix([1.0, 2.0, 3.0], 3.0, 1.3, -0.4, -0.7, t0_s=1.0, ramp_s=3.0),
    "waypoints": Waypoints([[0, 0, 0], [4, -2, 6], [4, 5, 1], [-3, 0, 2]], [0.0, 2.0, 3.5, 6.0]),
}
TIMES = [-0.5, 0.7, 1.9, 2.6, 3.3, 4.7, 5.5, 8.0]


@pytest.mark.parametrize("name", list(TRAJECTORIES))
def test_derivatives_match_finite_differences(name: str) -> None:
    traj = TRAJECTORIES[name]
    h = 1e-5
    for t in TIMES:
        d = traj.derivatives(t)
        assert d.shape == (5, 3)
        dp, dm = traj.derivatives(t + h), traj.derivatives(t - h)
        fd = (dp[:4] - dm[:4]) / (2 * h)
        scale = max(1.0, float(np.max(np.abs(d[1:]))))
        np.testing.assert_allclose(d[1:], fd, rtol=0, atol=1e-6 * scale, err_msg=f"{name} t={t}")


def test_smoothstep_properties() -> None:
    assert smoothstep9(0.0) == 0.0 and smoothstep9(1.0) == 1.0
    assert smoothstep9(0.5) == pytest.approx(0.5)
    # derivatives 1..4 vanish at both ends (the 4th only linearly: S^(4)(u) ~ 15120 u)
    for k in range(1, 5):
        for u in (1e-12, 1 - 1e-12):
            assert abs(smoothstep9(u, k)) < 2e4 * 1e-12
        assert smoothstep9(0.0, k) == 0.0 and smoothstep9(1.0, k) == 0.0


@pytest.mark.parametrize(
    "traj",
    [
        Line([1.0, -2.0, 3.0], [0.5, -1.5, 2.0], t0_s=1.0, ramp_s=4.0),
        Helix([1.0, 2.0, 3.0], 3.0, 1.3, -0.4, -0.7, t0_s=1.0, ramp_s=3.0),
    ],
)
def test_warp_is_c4_at_both_ends(traj) -> None:
    eps = 1e-11
    for t in (traj.t0_s, traj.t0_s + traj.ramp_s):
        left, right = traj.derivatives(t - eps), traj.derivatives(t + eps)
        np.testing.assert_allclose(left, right, rtol=0, atol=1e-9)
    # starts from rest: derivatives 1..4 vanish at t0
    np.testing.assert_allclose(traj.derivatives(traj.t0_s)[1:], 0.0, atol=1e-12)
    # after the ramp, s = tau - T/2
    if isinstance(traj, Line):
        t = traj.t0_s + traj.ramp_s + 2.0
        expect = traj.start_m + traj.velocity_m_s * (t - traj.t0_s - traj.ramp_s / 2)
        np.testing.assert_allclose(traj.derivatives(t)[0], expect, atol=1e-12)
        np.testing.assert_allclose(traj.derivatives(t)[1], traj.velocity_m_s, atol=1e-12)


def test_no_warp_extrapolates_before_t0() -> None:
    line = Line([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], t0_s=5.0)
    np.testing.assert_allclose(line.derivatives(3.0)[0], [-2.0, -4.0, -6.0])


def test_waypoints_pass_through_points_at_rest() -> None:
    pts = np.array([[0, 0, 0], [4, -2, 6], [4, 5, 1], [-3, 0, 2]], dtype=float)
    ts = [0.0, 2.0, 3.5, 6.0]
    w = Waypoints(pts, ts)
    for p, t in zip(pts, ts, strict=True):
        d = w.derivatives(t)
        np.testing.assert_allclose(d[0], p, atol=1e-12)
        np.testing.assert_allclose(d[1:], 0.0, atol=1e-9)
    np.testing.assert_allclose(w.derivatives(-1.0)[0], pts[0])
    np.testing.assert_allclose(w.derivatives(10.0)[0], pts[-1])
    # C^4 across an interior waypoint
    np.testing.assert_allclose(w.derivatives(2.0 - 1e-13), w.derivatives(2.0 + 1e-13), atol=1e-8)
    with pytest.raises(ValueError):
        Waypoints(pts, [0.0, 2.0, 2.0, 6.0])


def test_piecewise_right_continuity_and_intervals() -> None:
    a, b, c = Hold([0, 0, 0]), Line([0, 0, 0], [1, 0, 0], t0_s=1.0), Hold([5, 5, 5])
    pw = Piecewise([(0.0, a), (1.0, b), (3.0, c)])
    assert pw.breakpoints == (1.0, 3.0)
    assert pw.piece_at(-1.0) is a and pw.piece_at(0.999) is a
    assert pw.piece_at(1.0) is b and pw.piece_at(2.9) is b
    assert pw.piece_at(3.0) is c and pw.piece_at(100.0) is c
    np.testing.assert_allclose(pw.derivatives(1.0)[1], [1, 0, 0])  # right-hand derivative
    assert pw.intervals(0.0, 5.0) == [(0.0, 1.0, a), (1.0, 3.0, b), (3.0, 5.0, c)]
    assert pw.intervals(1.0, 2.0) == [(1.0, 2.0, b)]
    assert pw.intervals(0.5, 3.0) == [(0.5, 1.0, a), (1.0, 3.0, b)]
    assert pw.intervals(3.0, 3.0) == [(3.0, 3.0, c)]
    with pytest.raises(ValueError):
        Piecewise([(0.0, a), (0.0, b)])
    # a single Trajectory acts like a one-piece Piecewise
    assert b.breakpoints == () and b.piece_at(7.0) is b
    assert b.intervals(0.0, 2.0) == [(0.0, 2.0, b)]


def test_paper_reference_69_with_errata() -> None:
    centre = paper_centre()
    assert centre.breakpoints == (40.0,)
    for t in (40.0, 41.0, 77.7, 123.4, 180.0):
        tau = t - 40.0
        expect = np.array(
            [R0 * math.sin(0.05 * tau), R0 * math.cos(0.05 * tau), 0.5 * tau]
        ) + [0.0, -R0, 2 * R0]
        np.testing.assert_allclose(centre.derivatives(t)[0], expect, atol=1e-12)
        assert abs(centre.derivatives(t)[2, 2]) < 1e-15
    # position-continuous at 40 (velocity jumps: right-hand value is the helix's)
    np.testing.assert_allclose(centre.derivatives(40.0 - 1e-12)[0], [0, 0, 50], atol=1e-9)
    np.testing.assert_allclose(centre.derivatives(40.0)[0], [0, 0, 50], atol=1e-12)
    np.testing.assert_allclose(centre.derivatives(40.0)[1], [R0 * 0.05, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(centre.derivatives(39.0)[1], 0.0)
    assert max_vertical_acceleration(centre, 0.0, 180.0) == 0.0


def test_swarm_reference_offsets_and_yaw() -> None:
    l = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    ref = SwarmReference(paper_centre(), -R0 * l, ConstantYaw(0.0))
    assert ref.n_aircraft == 6 and ref.breakpoints == (40.0,)
    e = ref.eta_d(10.0)
    assert e.shape == (6, 5, 3)
    np.testing.assert_allclose(e[:, 0], -R0 * l + [0, 0, 50])
    e40 = ref.eta_d(40.0)
    np.testing.assert_allclose(e40[:, 1], np.tile([1.25, 0, 0.5], (6, 1)), atol=1e-12)
    left = ref.eta_d(40.0, piece=ref.centre.pieces[0])  # left-hand values on request
    np.testing.assert_allclose(left[:, 1], 0.0)
    np.testing.assert_allclose(left[:, 0], e40[:, 0], atol=1e-12)
    assert ref.psi_d(3.0).shape == (6, 3)
    np.testing.assert_allclose(ref.psi_d(3.0), 0.0)


@pytest.mark.parametrize(
    "yaw", [ConstantYaw(0.3), LinearYaw(0.2, -0.1), SinusoidYaw(0.4, 0.25, 0.3, -0.1)]
)
def test_yaw_derivatives(yaw) -> None:
    h = 1e-5
    for t in (0.0, 1.3, 7.9):
        d = yaw.derivatives(t)
        fd = (yaw.derivatives(t + h)[:2] - yaw.derivatives(t - h)[:2]) / (2 * h)
        np.testing.assert_allclose(d[1:], fd, atol=1e-7)


def test_max_vertical_acceleration_ramp_and_waypoints() -> None:
    ramped = Helix([0, 0, 0], 25.0, -0.05, 0.0, 0.5, t0_s=40.0, ramp_s=10.0)
    pw = Piecewise([(0.0, Hold([0, 0, 0])), (40.0, ramped)])
    # zddot = climb * S'(u) / T, max S' = S'(1/2) = 630/256
    assert max_vertical_acceleration(pw, 0.0, 180.0) == pytest.approx(0.5 * 630 / 256 / 10)
    w = Waypoints([[0, 0, 0], [0, 0, 10]], [0.0, 10.0])
    ts = np.linspace(0, 10, 100001)
    brute = max(abs(w.derivatives(t)[2, 2]) for t in ts)
    assert max_vertical_acceleration(w, -1.0, 11.0) == pytest.approx(brute, rel=1e-6)
