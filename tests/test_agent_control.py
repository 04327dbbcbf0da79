"""A distributed agent's three staged passes compute exactly what the centralised
in-process controller computes from the same states."""

from __future__ import annotations

import numpy as np
import pytest

from ground.control import exact as C
from ground.control.agent import AircraftControl
from ground.control.flyable import FlyableGains
from ground.control.swarm import swarm_control
from ground.scenario.loader import load_scenario
from ground.sim.fixed_step import FlyableController, run_fixed_step
from ground.sim.model import SwarmModel


def _agents(s, controller):
    return [AircraftControl(a.mass_kg, a.inertia_kg_m2, a.arm_length_m, a.yaw_coefficient_m,
                            a.rotor_thrust_min_n, a.rotor_thrust_max_n, s.g, s.gains,
                            controller=controller) for a in s.airframes]


def _distributed(agents, X, eta_d, psi_d):
    n = len(agents)
    P, V, Q, W = X[:, 0:3], X[:, 3:6], X[:, 6:10], X[:, 10:13]
    others = [np.array([j for j in range(n) if j != i]) for i in range(n)]
    acc = np.array([agents[i].pass_acceleration(P[i], V[i], Q[i], W[i], P[others[i]],
                                                V[others[i]], eta_d[i], psi_d[i])
                    for i in range(n)])
    jerk = np.array([agents[i].pass_jerk(P[i], V[i], Q[i], W[i], acc[i], P[others[i]],
                                         V[others[i]], acc[others[i]], eta_d[i], psi_d[i])
                     for i in range(n)])
    out = [agents[i].command(P[i], V[i], Q[i], W[i], acc[i], jerk[i], P[others[i]],
                             V[others[i]], acc[others[i]], jerk[others[i]], eta_d[i], psi_d[i])
           for i in range(n)]
    return np.array([o[0] for o in out]), np.array([o[1] for o in out])


@pytest.mark.parametrize("t_state", [0.0, 2.0, 20.0])
def test_flyable_agents_equal_the_centralised_controller(t_state):
    s = load_scenario("paper")
    model = SwarmModel(s)
    X = model.initial_states()
    if t_state > 0:
        X = _state_from_row(s, run_fixed_step(s, duration_s=t_state, progress=False).rows[-1])
    eta_d, psi_d = model.references(t_state)
    rot, sat = _distributed(_agents(s, "flyable"), X, eta_d, psi_d)
    ref = FlyableController(model, FlyableGains())
    n = model.n
    S1 = np.empty((n, C.S1_SIZE))
    ROT = np.empty((n, 4))
    DIAG = np.empty((n, C.DIAG_SIZE))
    SAT = np.empty(n, dtype=np.int64)
    swarm_control(X, eta_d, psi_d, ref.params, S1, ROT, DIAG, SAT)
    np.testing.assert_array_equal(rot, ROT)
    np.testing.assert_array_equal(sat, SAT)


def test_exact_agents_equal_the_centralised_exact_controller():
    s = load_scenario("paper")
    model = SwarmModel(s, ideal=True)
    X = model.initial_states()
    eta_d, psi_d = model.references(0.0)
    rot, _ = _distributed(_agents(s, "exact"), X, eta_d, psi_d)
    dg = model.exact_diagnostics(0.0, X)
    np.testing.assert_array_equal(rot, dg.rotor_n)


def test_pass_one_reports_chi_as_stage_1_evaluates_it():
    """Which neighbours an agent waits for in passes 2-3: those with chi_ij < b."""
    s = load_scenario("paper")
    model = SwarmModel(s)
    X = model.initial_states()
    eta_d, psi_d = model.references(0.0)
    ag = _agents(s, "flyable")[4]
    nb = [0, 1, 5]
    ag.pass_acceleration(X[4, 0:3], X[4, 3:6], X[4, 6:10], X[4, 10:13], X[nb, 0:3],
                         X[nb, 3:6], eta_d[4], psi_d[4])
    # aircraft 5 and 6 start 50 m apart on the z axis, 1 and 2 35 m away: chi = 625, 312.5
    np.testing.assert_allclose(ag.chi, [312.5, 312.5, 625.0])
    near = X[4, 0:3] + [0.0, 0.0, 5.0]
    ag.pass_acceleration(X[4, 0:3], X[4, 3:6], X[4, 6:10], X[4, 10:13], near[None, :],
                         np.zeros((1, 3)), eta_d[4], psi_d[4])
    assert ag.chi[0] < model.control.b


def _state_from_row(s, row):
    from ground.output.log import log_columns

    cols = {c: k for k, c in enumerate(log_columns(s.n_aircraft))}
    X = np.empty((s.n_aircraft, 13))
    names = ["x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "qw", "qx", "qy", "qz",
             "p_rad_s", "q_rad_s", "r_rad_s"]
    for i in range(s.n_aircraft):
        X[i] = [row[cols[f"a{i + 1}_{n}"]] for n in names]
    return X


def _batched(agents, local, X, eta_d, psi_d, dropped=()):
    """The batch passes of the agents ``local`` with every aircraft's sample in a table."""
    from ground.control.batch import BatchControl

    n = len(agents)
    bc = BatchControl([agents[i] for i in local], n)
    use = np.array([[j != i and j not in dropped for j in range(n)] for i in local])
    table = np.zeros((n, 19))
    table[:, 0:6] = X[:, 0:6]
    table[:, 12:19] = X[:, 6:13]
    Xl = np.ascontiguousarray(X[local])
    acc = bc.pass_acceleration(Xl, table, use, eta_d[local], psi_d[0]).copy()
    chi = bc.chi.copy()
    # every aircraft's acceleration, as the order-2 samples would bring it
    full = BatchControl(agents, n)
    use_all = np.array([[j != i and j not in dropped for j in range(n)] for i in range(n)])
    table[:, 6:9] = full.pass_acceleration(X, table, use_all, eta_d, psi_d[0])
    bc.pass_jerk(Xl, table, use, eta_d[local], psi_d[0])
    table[:, 9:12] = full.pass_jerk(X, table, use_all, eta_d, psi_d[0])
    rot, sat = bc.command(Xl, table, use, eta_d[local], psi_d[0])
    return acc, chi, rot.copy(), sat.copy()


@pytest.mark.parametrize("controller,t_state", [("flyable", 0.0), ("flyable", 20.0),
                                                ("exact", 0.0)])
def test_batched_passes_equal_the_per_agent_passes(controller, t_state):
    """One compiled call per pass for the agents of a process: the same bits as each
    agent's own passes (and so as the centralised controller)."""
    s = load_scenario("paper")
    model = SwarmModel(s, ideal=controller == "exact")
    X = model.initial_states()
    if t_state > 0:
        X = _state_from_row(s, run_fixed_step(s, duration_s=t_state, progress=False).rows[-1])
    eta_d, psi_d = model.references(t_state)
    rot, sat = _distributed(_agents(s, controller), X, eta_d, psi_d)
    local = [1, 3, 4]
    acc, chi, brot, bsat = _batched(_agents(s, controller), local, X, eta_d, psi_d)
    np.testing.assert_array_equal(brot, rot[local])
    np.testing.assert_array_equal(bsat, sat[local])
    ag = _agents(s, controller)[4]
    nb = [j for j in range(6) if j != 4]
    a4 = ag.pass_acceleration(X[4, 0:3], X[4, 3:6], X[4, 6:10], X[4, 10:13], X[nb, 0:3],
                              X[nb, 3:6], eta_d[4], psi_d[4])
    np.testing.assert_array_equal(acc[2], a4)
    np.testing.assert_array_equal(chi[2, nb], ag.chi)
    assert chi[2, 4] == np.inf  # itself: not a neighbour


def test_batched_passes_leave_dropped_neighbours_out():
    s = load_scenario("paper")
    model = SwarmModel(s)
    X = model.initial_states()
    eta_d, psi_d = model.references(0.0)
    acc, chi, rot, _ = _batched(_agents(s, "flyable"), [0, 5], X, eta_d, psi_d, dropped=(2,))
    ag = _agents(s, "flyable")[5]
    nb = [0, 1, 3, 4]
    ag.pass_acceleration(X[5, 0:3], X[5, 3:6], X[5, 6:10], X[5, 10:13], X[nb, 0:3],
                         X[nb, 3:6], eta_d[5], psi_d[5])
    np.testing.assert_array_equal(chi[1, nb], ag.chi)
    assert np.isinf(chi[:, 2]).all()


def test_round_masks_and_normalised_controls_are_the_array_expressions():
    """The compiled helpers of the lockstep rounds against the numpy they replace."""
    from ground.control.batch import normalised_controls, round_masks

    rng = np.random.default_rng(3)
    b = 2.5
    for _ in range(50):
        use = rng.random((4, 7)) < 0.7
        chi = rng.uniform(0.0, 5.0, (4, 7))
        chi[0, 1] = b  # exactly at the range: inactive, but published
        chi[1, 2] = np.nextafter(b, 0.0)
        need, publish = round_masks(use, chi, b)
        np.testing.assert_array_equal(need, (use & (chi < b)).any(axis=0))
        np.testing.assert_array_equal(publish,
                                      (use & (chi < b + 1e-9 * (abs(b) + 1.0))).any(axis=1))
    rotors = rng.uniform(-6.0, 6.0, (5, 4))
    rotors[1, 2] = np.nan
    rotors[3, 0] = np.inf
    f_max = rng.uniform(2.0, 5.0, 5)
    reversible = np.array([True, False, True, False, False])
    before = rotors.copy()
    ctl, sent = normalised_controls(rotors, f_max, reversible)
    np.testing.assert_array_equal(rotors, before)  # not changed in place
    want_sent = np.where(np.isfinite(rotors).all(axis=1)[:, None], rotors, 0.0)
    lo = np.where(reversible, -1.0, 0.0)[:, None]
    np.testing.assert_array_equal(sent, want_sent)
    np.testing.assert_array_equal(ctl, np.minimum(1.0, np.maximum(lo, want_sent / f_max[:, None])))
    assert (sent[[1, 3]] == 0.0).all() and ctl[1].tolist() == [0.0] * 4
