"""The onboard autopilot (sitl.autopilot): PX4's cascade closed with the real dynamics
(sitl.model.dynamics.rk4_step, a one-row swarm) at 250 Hz control / 1000 Hz physics on the
paper's airframe, its setpoint combinations, limits and flags, and the ground's flyable
controller unchanged bit for bit by the move of its attitude, rate and allocation code."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

import sitl.autopilot as ap
from ground.control.flyable import FlyableGains
from protocol.params import AUTOPILOT_PARAMS, COMMANDER_PARAMS
from sitl.autopilot import gains as GN
from sitl.autopilot.attitude import attitude_rate_setpoint, attitude_stage
from sitl.autopilot.cascade import I_KIND
from sitl.autopilot.rate import rate_pid_torque, rate_torque
from sitl.model.dynamics import rk4_step
from sitl.model.quaternion import R1, cross, matvec, quat_from_euler

M, GRAV, L, E, FMAX = 0.5, 9.81, 0.25, 0.05, 4.0
J = 1e-3 * np.diag([5.0, 5.0, 9.0])
PHYS = np.array([M, GRAV, L, E, 0.0, FMAX])
DT = 0.004  # 250 Hz control
NSUB = 4  # 1000 Hz physics
HOVER = 0.25 * M * GRAV


@njit(cache=True)
def _fly(x0, kinds, sps, G, phys_ctrl, mass_plant, rotor_scale, J):
    """Closed loop: one autopilot step per control period (kind and setpoint of row k), the
    rotor thrusts held over NSUB RK4 steps of the plant (mass ``mass_plant``, rotor k
    producing ``rotor_scale[k]`` times its command). Returns states (n+1, 13), rotor
    commands (n, 4), flags (n,)."""
    n = kinds.shape[0]
    X = x0.reshape((1, 13)).copy()
    motor = np.zeros((1, 4))
    cmd = np.zeros((1, 4))
    mass = np.array([mass_plant])
    Lp = np.array([phys_ctrl[2]])
    Ep = np.array([phys_ctrl[3]])
    tau_m = np.zeros(1)
    frozen = np.zeros(1, dtype=np.bool_)
    Jb = J.reshape((1, 3, 3)).copy()
    Jib = np.linalg.inv(J).reshape((1, 3, 3)).copy()
    integ = np.zeros(ap.INTEG_SIZE)
    integ[I_KIND] = -1.0
    out = np.zeros(4)
    hist = np.empty((n + 1, 13))
    rot = np.empty((n, 4))
    flags = np.empty(n, dtype=np.int64)
    hist[0] = X[0]
    for k in range(n):
        flags[k] = ap.autopilot_step(X[0], kinds[k], sps[k], G, integ, DT, phys_ctrl, J, out)
        rot[k] = out
        for r in range(4):
            cmd[0, r] = out[r] * rotor_scale[r]
        for _ in range(NSUB):
            X, motor = rk4_step(X, motor, cmd, DT / NSUB, mass, Jb, Jib, Lp, Ep, tau_m,
                                phys_ctrl[1], frozen)
        hist[k + 1] = X[0]
    return hist, rot, flags


def _state(pos=(0.0, 0.0, 10.0), vel=(0.0, 0.0, 0.0), euler=(0.0, 0.0, 0.0),
           rates=(0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(13)
    x[0:3], x[3:6], x[10:13] = pos, vel, rates
    x[6:10] = quat_from_euler(*euler)
    return x


def _sp(**kw) -> np.ndarray:
    sp = np.full(ap.SP_SIZE, np.nan)
    for name, value in kw.items():
        off = getattr(ap, "SP_" + name.upper())
        v = np.atleast_1d(np.asarray(value, float))
        sp[off:off + v.size] = v
    return sp


def fly(x0, kind, sp, T, G=None, mass_plant=M, rotor_scale=(1.0, 1.0, 1.0, 1.0),
        phys=PHYS):
    """Fly a constant setpoint (or a table (n, SP_SIZE)) for T seconds."""
    n = int(round(T / DT))
    sps = np.array(sp, float)
    sps = np.tile(sps, (n, 1)) if sps.ndim == 1 else sps
    kinds = np.full(n, kind, dtype=np.int64)
    G = ap.default_gains() if G is None else G
    h, r, f = _fly(np.asarray(x0, float), kinds, sps, G, np.asarray(phys, float), mass_plant,
                   np.asarray(rotor_scale, float), J)
    assert np.all(np.isfinite(h)) and np.all(np.isfinite(r))
    assert np.all(r >= phys[4]) and np.all(r <= phys[5])  # rotors always in range
    return np.arange(n + 1) * DT, h, r, f


def _att_err_deg(q, qd) -> np.ndarray:
    dot = np.sum(np.atleast_2d(q) * np.atleast_2d(qd), axis=-1)
    return np.degrees(2.0 * np.arccos(np.clip(np.abs(dot), 0.0, 1.0)))


def _yaw(q) -> float:
    return float(ap.yaw_of(np.asarray(q, float)))


# ---- the API ---------------------------------------------------------------------------

def test_the_setpoint_layout():
    assert (ap.SP_POS, ap.SP_VEL, ap.SP_ACC, ap.SP_YAW, ap.SP_YAWRATE, ap.SP_Q, ap.SP_THRUST,
            ap.SP_RATES, ap.SP_SIZE) == (0, 3, 6, 9, 10, 11, 15, 16, 19)
    assert (ap.AP_IDLE, ap.AP_POSITION, ap.AP_ATTITUDE, ap.AP_RATES) == (0, 1, 2, 3)
    flags = [ap.SAT_COLLECTIVE, ap.SAT_ROLL_PITCH, ap.SAT_YAW, ap.SAT_CLAMP, ap.AP_SAT_TILT,
             ap.AP_SAT_THRUST, ap.AP_SAT_RATE, ap.AP_SAT_VEL, ap.AP_SP_INVALID]
    assert len(set(flags)) == len(flags) and all(f & (f - 1) == 0 for f in flags)


def test_default_gains_are_the_flyable_controllers_and_the_tables():
    G = ap.default_gains()
    fg = FlyableGains()
    assert G.shape == (GN.G_SIZE,)
    assert tuple(G[GN.G_ATT_P:GN.G_ATT_P + 3]) == fg.attitude_p
    assert G[GN.G_YAW_WEIGHT] == fg.yaw_weight
    assert tuple(G[GN.G_RATE_P:GN.G_RATE_P + 3]) == fg.rate_k
    assert tuple(G[GN.G_RATE_MAX:GN.G_RATE_MAX + 3]) == fg.rate_max  # deg/s -> rad/s exact
    assert np.all(G[GN.G_RATE_D:GN.G_RATE_D + 3] == 0.0)
    assert G[GN.G_TILT_MAX] == pytest.approx(math.radians(45.0))
    names = {p.name for p in AUTOPILOT_PARAMS}
    assert set(GN.GAIN_PARAM_NAMES) == names
    for p in (*AUTOPILOT_PARAMS, *COMMANDER_PARAMS):
        assert p.writable and p.in_range(p.default) and len(p.name) <= 16, p.name


def test_gains_from_params_converts_degrees_to_radians():
    vals = {p.name: p.default for p in AUTOPILOT_PARAMS}
    vals.update(MC_ROLLRATE_MAX=180.0, MPC_TILTMAX_AIR=30.0, MPC_XY_P=0.5, MPC_Z_P=2.0)
    G = ap.gains_from_params(vals.__getitem__)
    assert G[GN.G_RATE_MAX] == pytest.approx(math.pi)
    assert G[GN.G_TILT_MAX] == pytest.approx(math.radians(30.0))
    assert tuple(G[GN.G_POS_P:GN.G_POS_P + 3]) == (0.5, 0.5, 2.0)


def test_idle_gives_zero_rotors_and_resets_the_integrators():
    integ = ap.new_state()
    integ[:] = 7.0
    out = np.full(4, 3.0)
    sp = _sp(pos=(0, 0, 10), yaw=0.0)
    flags = ap.autopilot_step(_state(), ap.AP_IDLE, sp, ap.default_gains(), integ, DT, PHYS,
                              J, out)
    assert flags == 0 and np.all(out == 0.0)
    ref = ap.new_state()
    assert np.array_equal(integ, ref)
    integ[:] = 1.0
    ap.reset_state(integ)
    assert np.array_equal(integ, ref)


# ---- position mode ---------------------------------------------------------------------

def test_hover_holds_position_within_centimetres():
    x0 = _state(pos=(1.0, -2.0, 10.0), vel=(0.1, -0.1, 0.05), euler=(0.05, -0.03, 0.4),
                rates=(0.2, -0.1, 0.1))
    t, h, r, _ = fly(x0, ap.AP_POSITION, _sp(pos=(1.0, -2.0, 10.0), yaw=0.4), 10.0)
    err = np.linalg.norm(h[:, 0:3] - [1.0, -2.0, 10.0], axis=1)
    assert err.max() < 0.1
    assert err[t >= 3.0].max() < 0.02
    assert abs(_yaw(h[-1, 6:10]) - 0.4) < 1e-3
    assert np.allclose(r[-1], HOVER, atol=1e-3)


@pytest.mark.parametrize("target", [(5, 0, 10), (0, -5, 10), (0, 0, 15), (0, 0, 5),
                                    (5, 5, 15)])
def test_a_5_m_step_settles_without_overshoot(target):
    x0 = _state()
    t, h, _, _ = fly(x0, ap.AP_POSITION, _sp(pos=target, yaw=0.0), 12.0)
    p = h[:, 0:3]
    d = np.asarray(target, float) - x0[0:3]
    progress = (p - x0[0:3]) @ d / (d @ d)
    assert progress.max() < 1.10  # overshoot under 10 %
    err = np.linalg.norm(p - target, axis=1)
    late = err > 0.05
    settle = t[np.nonzero(late)[0][-1] + 1]
    assert settle < 6.0, settle  # within 0.05 m after a few seconds
    assert err[-1] < 0.025  # the velocity integrals' slow tail (docs/autopilot.md)


def test_a_large_step_keeps_the_velocity_limits():
    G = ap.default_gains()
    t, h, _, f = fly(_state(), ap.AP_POSITION, _sp(pos=(200.0, 0.0, 60.0), yaw=0.0), 10.0)
    vxy = np.linalg.norm(h[:, 3:5], axis=1)
    assert vxy.max() <= G[GN.G_VEL_MAX_XY] * 1.02
    assert h[:, 5].max() <= G[GN.G_VEL_MAX_UP] * 1.05  # the integral overshoots a little
    assert np.bitwise_or.reduce(f) & ap.AP_SAT_VEL
    t, h, _, _ = fly(_state(pos=(0, 0, 50)), ap.AP_POSITION, _sp(pos=(0, 0, 10), yaw=0.0),
                     6.0)
    assert h[:, 5].min() >= -G[GN.G_VEL_MAX_DN] * 1.05


def test_a_velocity_setpoint_is_tracked():
    v = (2.0, -1.0, 0.5)
    t, h, _, _ = fly(_state(), ap.AP_POSITION, _sp(vel=v, yaw=0.0), 20.0)
    err = np.abs(h[:, 3:6] - v).max(axis=1)
    assert err[t >= 2.0].max() < 0.1  # within 5 % in 2 s, then the integral's slow tail
    assert err[t >= 15.0].max() < 0.02


def test_velocity_with_a_position_is_a_feed_forward():
    # a position setpoint moving at 1.5 m/s from a standstill, with and without its velocity
    n = int(round(15.0 / DT))
    t = np.arange(n) * DT
    lag = []
    for with_ff in (True, False):
        sps = np.tile(_sp(yaw=0.0), (n, 1))
        sps[:, ap.SP_POS] = 1.5 * (t + DT)
        sps[:, ap.SP_POS + 1] = 0.0
        sps[:, ap.SP_POS + 2] = 10.0
        if with_ff:
            sps[:, ap.SP_VEL:ap.SP_VEL + 3] = (1.5, 0.0, 0.0)
        _, h, _, _ = fly(_state(), ap.AP_POSITION, sps, 15.0)
        err = np.abs(h[1:, 0] - sps[:, ap.SP_POS])
        lag.append((err[t >= 4.0].max(), err[t >= 14.0].max()))
    assert lag[0][0] < 0.08 and lag[0][1] < 0.03
    assert lag[1][0] > 0.3  # without the feed-forward the P loop trails


def test_acceleration_only_horizontally_with_vertical_velocity():
    # horizontal acceleration only (no position, no velocity) and a vertical velocity 0
    a = (1.0, -0.5)
    t, h, _, f = fly(_state(), ap.AP_POSITION, _sp(acc=(a[0], a[1], np.nan),
                                                   vel=(np.nan, np.nan, 0.0), yaw=0.0), 4.0)
    acc = np.diff(h[:, 3:6], axis=0) / DT
    late = t[1:] >= 1.0
    assert np.abs(acc[late, 0:2] - a).max() < 0.02
    assert np.abs(h[t >= 1.0, 5]).max() < 0.01
    assert not np.bitwise_or.reduce(f) & ap.AP_SP_INVALID


def test_an_axis_without_any_setpoint_is_flagged_and_held():
    # x and y have nothing set: flagged, held at zero velocity; z has its position
    t, h, _, f = fly(_state(vel=(1.0, 0.0, 0.0)), ap.AP_POSITION,
                     _sp(pos=(np.nan, np.nan, 10.0), yaw=0.0), 10.0)
    assert np.all(f & ap.AP_SP_INVALID)
    assert np.abs(h[-1, 3:6]).max() < 0.02


def test_yaw_setpoint_and_yaw_hold():
    t, h, _, _ = fly(_state(), ap.AP_POSITION, _sp(pos=(0, 0, 10), yaw=1.5), 5.0)
    assert abs(_yaw(h[-1, 6:10]) - 1.5) < math.radians(1.0)
    # NaN yaw: the current yaw is held while the aircraft moves
    t, h, _, _ = fly(_state(euler=(0, 0, -0.7)), ap.AP_POSITION, _sp(pos=(5, 3, 12)), 6.0)
    assert abs(_yaw(h[-1, 6:10]) + 0.7) < math.radians(0.5)
    # NaN yaw with a yaw rate: the held yaw advances at that rate
    t, h, _, _ = fly(_state(), ap.AP_POSITION, _sp(pos=(0, 0, 10), yawrate=0.5), 4.0)
    yaw = np.unwrap([_yaw(q) for q in h[:, 6:10]])
    rate = np.diff(yaw) / DT
    assert np.abs(rate[t[1:] >= 2.0] - 0.5).max() < 0.01


def test_integrators_remove_a_mass_error_and_a_weak_rotor():
    # the plant is 10 % heavier than the autopilot believes and rotor 1 gives 5 % less
    target = (0.0, 0.0, 10.0)
    t, h, _, _ = fly(_state(), ap.AP_POSITION, _sp(pos=target, yaw=0.0), 20.0,
                     mass_plant=1.1 * M, rotor_scale=(0.95, 1.0, 1.0, 1.0))
    err = np.linalg.norm(h[:, 0:3] - target, axis=1)
    assert err[t >= 15.0].max() < 0.03
    # without integrators the same airframe keeps an offset
    G = ap.default_gains()
    G[GN.G_VEL_I:GN.G_VEL_I + 3] = 0.0
    G[GN.G_RATE_I:GN.G_RATE_I + 3] = 0.0
    t, h, _, _ = fly(_state(), ap.AP_POSITION, _sp(pos=target, yaw=0.0), 20.0, G=G,
                     mass_plant=1.1 * M, rotor_scale=(0.95, 1.0, 1.0, 1.0))
    assert np.linalg.norm(h[-1, 0:3] - target) > 0.1


def test_tilt_and_thrust_limits_are_flagged():
    G = ap.default_gains()
    # a horizontal acceleration beyond the tilt limit
    sp = _sp(acc=(30.0, 0.0, 0.0), vel=(np.nan, np.nan, 0.0), yaw=0.0)
    t, h, _, f = fly(_state(), ap.AP_POSITION, sp, 1.0)
    assert np.all(f[10:] & ap.AP_SAT_TILT)
    tilt = np.degrees(np.arccos([R1(q)[2, 2] for q in h[:, 6:10]]))
    assert tilt.max() < math.degrees(G[GN.G_TILT_MAX]) + 2.0
    # an upward acceleration beyond MPC_THR_MAX, and a free fall below MPC_THR_MIN
    _, _, r, f = fly(_state(), ap.AP_POSITION, _sp(acc=(0, 0, 100.0), yaw=0.0), 0.5)
    assert np.all(f & ap.AP_SAT_THRUST) and r.sum(axis=1).max() <= 4 * FMAX + 1e-9
    _, _, r, f = fly(_state(pos=(0, 0, 100)), ap.AP_POSITION,
                     _sp(acc=(0, 0, -20.0), yaw=0.0), 0.5)
    assert np.all(f & ap.AP_SAT_THRUST)
    assert r.sum(axis=1).min() >= G[GN.G_THR_MIN] * 4 * FMAX - 1e-9


# ---- attitude and rates modes -------------------------------------------------------------

@pytest.mark.parametrize("euler_deg,settle_s", [((20, 0, 0), 0.5), ((0, -30, 0), 0.5),
                                                ((15, 10, 30), 2.0), ((0, 0, 90), 3.0)])
def test_an_attitude_setpoint_is_followed(euler_deg, settle_s):
    qd = quat_from_euler(*np.radians(euler_deg))
    t, h, _, _ = fly(_state(pos=(0, 0, 50)), ap.AP_ATTITUDE, _sp(q=qd, thrust=0.35), 4.0)
    err = _att_err_deg(h[:, 6:10], qd)
    assert err[t >= settle_s].max() < 2.5
    assert err[-1] < 0.5


def test_the_yaw_rate_feed_forward_in_attitude_mode():
    # the attitude setpoint turns at 1 rad/s about earth z; with the feed-forward the
    # lag is small, without it the P loop trails by rate / (yaw weight P)
    n = int(round(4.0 / DT))
    t = np.arange(n) * DT

    def table(with_ff):
        sps = np.tile(_sp(thrust=0.35), (n, 1))
        for k in range(n):
            sps[k, ap.SP_Q:ap.SP_Q + 4] = quat_from_euler(0.2, 0.0, 1.0 * (t[k] + DT))
        sps[:, ap.SP_YAWRATE] = 1.0 if with_ff else np.nan
        return sps

    lag = []
    for with_ff in (True, False):
        sps = table(with_ff)
        tt, h, _, _ = fly(_state(pos=(0, 0, 50), euler=(0.2, 0.0, 0.0)), ap.AP_ATTITUDE,
                          sps, 4.0)
        err = _att_err_deg(h[1:, 6:10], sps[:, ap.SP_Q:ap.SP_Q + 4])
        lag.append(err[t >= 2.0].max())
    assert lag[0] < 1.0 < lag[1]


def test_body_rates_are_tracked_and_limited():
    w = (0.5, -0.3, 1.0)
    t, h, _, f = fly(_state(pos=(0, 0, 50)), ap.AP_RATES, _sp(rates=w, thrust=0.4), 1.0)
    err = np.abs(h[:, 10:13] - w)
    assert err[t >= 0.25, 0:2].max() < 0.01  # roll, pitch: 1/25 s; yaw: 1/10 s
    assert err[t >= 0.6, 2].max() < 0.025  # + the yaw rate integral's slow tail
    G = ap.default_gains()
    t, h, _, f = fly(_state(pos=(0, 0, 200)), ap.AP_RATES,
                     _sp(rates=(50.0, 0.0, -50.0), thrust=0.4), 1.0)
    assert np.all(f & ap.AP_SAT_RATE)
    assert np.abs(h[:, 10]).max() <= G[GN.G_RATE_MAX] * 1.01
    assert np.abs(h[:, 12]).max() <= G[GN.G_RATE_MAX + 2] * 1.02


def test_bad_or_missing_attitude_and_rate_setpoints_are_flagged():
    out = np.zeros(4)
    G = ap.default_gains()
    for kind, sp in ((ap.AP_ATTITUDE, _sp(thrust=0.3)), (ap.AP_ATTITUDE, _sp(q=(1, 0, 0, 0))),
                     (ap.AP_RATES, _sp(thrust=0.3)), (ap.AP_ATTITUDE,
                                                      _sp(q=(0, 0, 0, 0), thrust=0.3))):
        flags = ap.autopilot_step(_state(), kind, sp, G, ap.new_state(), DT, PHYS, J, out)
        assert flags & ap.AP_SP_INVALID and np.all(np.isfinite(out))


def test_allocation_saturation_flags_come_through():
    out = np.zeros(4)
    flags = ap.autopilot_step(_state(rates=(8.0, 0.0, 0.0)), ap.AP_RATES,
                              _sp(rates=(-8.0, 0.0, 0.0), thrust=0.9), ap.default_gains(),
                              ap.new_state(), DT, PHYS, J, out)
    assert flags & ap.SAT_ROLL_PITCH
    assert np.all(out >= 0.0) and np.all(out <= FMAX)


_f = st.floats(-1e3, 1e3, allow_nan=False)
_maybe = st.one_of(st.just(math.nan), st.floats(-50.0, 50.0))


@settings(max_examples=300, deadline=None)
@given(st.lists(_f, min_size=13, max_size=13), st.lists(_maybe, min_size=19, max_size=19),
       st.sampled_from([1, 2, 3]), st.floats(0.0, 2.0), st.floats(0.5, 10.0))
def test_rotors_are_always_in_range_and_finite(x, sp, kind, fmin, fmax):
    x = np.asarray(x)
    q = x[6:10]
    x[6:10] = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-3 else (1.0, 0.0, 0.0, 0.0)
    x[10:13] = np.clip(x[10:13], -30.0, 30.0)
    phys = np.array([M, GRAV, L, E, fmin, fmin + fmax])
    integ = ap.new_state()
    out = np.zeros(4)
    for _ in range(3):
        ap.autopilot_step(x, kind, np.asarray(sp), ap.default_gains(), integ, DT, phys, J, out)
        assert np.all(np.isfinite(out)) and np.all(np.isfinite(integ))
        assert np.all(out >= phys[4]) and np.all(out <= phys[5])


def test_bodyz_to_attitude_has_the_thrust_axis_and_heading():
    rng = np.random.default_rng(3)
    for _ in range(50):
        bz = rng.normal(size=3)
        bz[2] = abs(bz[2]) + 0.1
        bz /= np.linalg.norm(bz)
        yaw = rng.uniform(-math.pi, math.pi)
        q = ap.bodyz_to_attitude(bz, yaw)
        R = R1(q)
        assert np.allclose(R[:, 2], bz, atol=1e-12)
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12
        # body x lies in the vertical plane of the heading
        assert abs(R[:, 0] @ np.array([-math.sin(yaw), math.cos(yaw), 0.0])) < 1e-12
        assert R[:, 0] @ np.array([math.cos(yaw), math.sin(yaw), 0.0]) > 0.0


# ---- the ground's flyable path, bit for bit ------------------------------------------------

@njit(cache=True)
def _flyable_before_the_move(q, qd, P, yaw_weight, vt_b, vt_b_dot, rate_max, accel_ff_max, w,
                             J, rate_k):
    """flyable_stage2's attitude and rate arithmetic as it was written before the move."""
    rate_sp = attitude_rate_setpoint(q, qd, P, yaw_weight) + vt_b
    a_ff = np.empty(3)
    for k in range(3):
        rate_sp[k] = min(rate_max[k], max(-rate_max[k], rate_sp[k]))
        a_ff[k] = min(accel_ff_max, max(-accel_ff_max, vt_b_dot[k]))
    Jw = matvec(J, w)
    tau = cross(w, Jw) + matvec(J, rate_k * (rate_sp - w) + a_ff)
    return rate_sp, tau


@njit(cache=True)
def _flyable_after_the_move(q, qd, P, yaw_weight, vt_b, vt_b_dot, rate_max, accel_ff_max, w,
                            J, rate_k):
    rate_sp = attitude_stage(q, qd, P, yaw_weight, vt_b, rate_max)
    a_ff = np.empty(3)
    for k in range(3):
        a_ff[k] = min(accel_ff_max, max(-accel_ff_max, vt_b_dot[k]))
    return rate_sp, rate_torque(w, rate_sp, J, rate_k, a_ff)


def test_the_shared_stages_compute_what_flyable_computed_bit_for_bit():
    rng = np.random.default_rng(12)
    P, yw, k, rmax, ffmax = (np.asarray(v, float) if isinstance(v, tuple) else v
                             for v in FlyableGains().arrays())
    Jx = np.array([[5e-3, 1e-4, -2e-4], [1e-4, 6e-3, 3e-5], [-2e-4, 3e-5, 9e-3]])
    for _ in range(2000):
        q = rng.normal(size=4)
        qd = rng.normal(size=4)
        args = (q / np.linalg.norm(q), qd / np.linalg.norm(qd), P, yw,
                rng.normal(size=3) * 5, rng.normal(size=3) * 50, rmax, ffmax,
                rng.normal(size=3) * 8, Jx, k)
        r0, t0 = _flyable_before_the_move(*args)
        r1, t1 = _flyable_after_the_move(*args)
        assert r0.tobytes() == r1.tobytes() and t0.tobytes() == t1.tobytes()
        # the rate PID with K_I = K_D = 0 and no integral is the same core, bit for bit
        z3 = np.zeros(3)
        a_ff = np.clip(args[5], -ffmax, ffmax)
        t2 = rate_pid_torque(args[8], r1, Jx, k, z3, z3, z3, a_ff, z3.copy(),
                             rng.normal(size=3), True, 0, DT)
        assert t2.tobytes() == t1.tobytes()


#: sha256 of the 2 s fixed-step paper run's trajectory and rotor columns, recorded with
#: ground/control/flyable.py as it was before the autopilot took over its stages (9db3c83^),
#: one per kind of machine: the last bits depend on the CPU (numpy's and the C library's
#: SIMD dispatch), not on our code. On another kind, record it from 9db3c83^ the same way.
PAPER_2S_DIGESTS = {
    "26fb16032891a7e23750487053d6cfc5f6af32381cf53d9f25631163a31e7fde": "2026-12-16 VM",
    "02486cf1316ceccf1277d7864e9d74d950d875f02c8e225a53e8e6788fd0b786": "2026-12-18 AMD EPYC",
}
_COLS = ("x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "qw", "qx", "qy", "qz",
         "p_rad_s", "q_rad_s", "r_rad_s", "f1_n", "f2_n", "f3_n", "f4_n")


def test_the_flyable_paper_run_is_unchanged_bit_for_bit():
    from ground.scenario.loader import load_scenario
    from ground.sim.fixed_step import run_fixed_step

    r = run_fixed_step(load_scenario("paper"), duration_s=2.0, progress=False)
    cols = [i for i, c in enumerate(r.columns)
            if c.startswith("a") and c.split("_", 1)[1] in _COLS]
    assert len(cols) == 6 * len(_COLS)
    a = np.ascontiguousarray(r.rows[:, cols], dtype="<f8")
    digest = hashlib.sha256(a.tobytes()).hexdigest()
    assert digest in PAPER_2S_DIGESTS, (
        f"{digest}: not the pre-move run's digest on any machine recorded (PAPER_2S_DIGESTS)")
