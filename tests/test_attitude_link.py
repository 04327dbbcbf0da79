"""The attitude link (issue 12, deliver 6; docs/attitude-link.md): the ground flies stage 1
through SET_ATTITUDE_TARGET and the vehicle's onboard autopilot.

Fast: the setpoint of stage 1 (alpha_q, normalised thrust, yaw-rate feed-forward), its
wire rounding equal to protocol.setpoints' encode/decode bit for bit, the per-agent,
batched and centralised forms equal, the agent's frame, the ground's autopilot replica
equal to the in-process run, refusals. Slow: the paper scenario over 180 s in process
(acceptance 3). System: the distributed lockstep run equals the in-process run.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground.control import exact as C
from ground.control.agent import AircraftControl
from ground.control.batch import BatchControl
from ground.control.swarm import (
    AT_Q,
    AT_SIZE,
    AT_THRUST,
    AT_YAWRATE,
    attitude_setpoint,
    swarm_attitude,
    wire_setpoint,
)
from ground.scenario.loader import load_scenario
from ground.sim.fixed_step import (
    ALLOCATION_FLAGS,
    attitude_link_refusal,
    autopilot_physics,
    run_fixed_step,
)
from ground.sim.model import SwarmModel
from protocol.setpoints import (
    ATTITUDE_WITH_YAW_RATE,
    SP_Q,
    SP_THRUST,
    SP_YAWRATE,
    attitude_target_from_paper,
    attitude_target_to_paper,
)
from sitl.model.quaternion import R1

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


def _f32(x: float) -> float:
    return float(np.float32(x))


def _random_setpoints(rng, m=200):
    q = rng.normal(size=(m, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    at = np.empty((m, AT_SIZE))
    at[:, AT_Q:AT_Q + 4] = q
    at[:, AT_THRUST] = rng.uniform(0, 1, m)
    at[:, AT_YAWRATE] = rng.normal(scale=3.0, size=m)
    return at


def test_wire_setpoint_is_the_wire_round_trip_bit_for_bit():
    """What the in-process run flies is what the vehicle decodes from the ground's
    SET_ATTITUDE_TARGET: the fields through float32, then protocol.setpoints' decode."""
    rng = np.random.default_rng(12)
    out = np.empty(AT_SIZE)
    for at in _random_setpoints(rng):
        mask, q, rates, thrust = attitude_target_from_paper(at[AT_Q:AT_Q + 4], at[AT_THRUST],
                                                            at[AT_YAWRATE])
        assert mask == ATTITUDE_WITH_YAW_RATE
        kind, sp = attitude_target_to_paper(mask, [_f32(c) for c in q],
                                            tuple(_f32(r) for r in rates), _f32(thrust))
        wire_setpoint(at, out)
        assert out[AT_Q:AT_Q + 4].tobytes() == sp[SP_Q:SP_Q + 4].tobytes()
        assert out[AT_THRUST] == sp[SP_THRUST]
        assert out[AT_YAWRATE] == sp[SP_YAWRATE]


def _state_and_refs(t_state: float):
    s = load_scenario("paper")
    model = SwarmModel(s)
    X = model.initial_states()
    if t_state > 0:
        from tests.test_agent_control import _state_from_row

        X = _state_from_row(s, run_fixed_step(s, duration_s=t_state, progress=False).rows[-1])
    eta_d, psi_d = model.references(t_state)
    return s, model, X, eta_d, psi_d


def test_the_setpoint_is_stage_one_alpha_thrust_and_earth_z_rate():
    s, model, X, eta_d, psi_d = _state_and_refs(0.0)
    cp = model.control_params("flyable")
    n = model.n
    S1, AT, DIAG = np.empty((n, C.S1_SIZE)), np.empty((n, AT_SIZE)), np.empty((n, C.DIAG_SIZE))
    swarm_attitude(X, eta_d, psi_d, cp, np.zeros((n, 3)), S1, AT, DIAG)
    for i in range(n):
        alpha_q, vt, _ = C.desired_attitude(S1[i])
        np.testing.assert_array_equal(AT[i, AT_Q:AT_Q + 4], alpha_q)
        f = S1[i, C.S1_F]
        assert AT[i, AT_THRUST] == min(1.0, max(0.0, f / (4.0 * cp.f_max[i])))
        assert AT[i, AT_YAWRATE] == pytest.approx((R1(alpha_q) @ vt)[2], rel=1e-12, abs=1e-12)
        assert 0.0 <= DIAG[i, C.D_ATT_ERR] <= math.pi
    # thrust limited to [0, 1]
    row = S1[0].copy()
    out = np.empty(AT_SIZE)
    row[C.S1_F] = 1e3
    attitude_setpoint(row, cp, 0, np.zeros(3), out)
    assert out[AT_THRUST] == 1.0
    row[C.S1_F] = -5.0
    attitude_setpoint(row, cp, 0, np.zeros(3), out)
    assert out[AT_THRUST] == 0.0


def test_the_attitude_lead_carries_the_roll_pitch_feed_forward():
    """With the lead, the vehicle's attitude stage tracking alpha_q asks for vartheta, the
    full body rate of alpha_q (roll/pitch included), not only its earth-z part."""
    from ground.sim.fixed_step import attitude_lead
    from sitl.autopilot import attitude_rate_setpoint, default_gains
    from sitl.autopilot.gains import G_ATT_P, G_YAW_WEIGHT

    s, model, X, eta_d, psi_d = _state_and_refs(2.0)
    cp = model.control_params("flyable")
    G = default_gains()
    lead = attitude_lead(G)
    np.testing.assert_allclose(lead, [1 / 8, 1 / 8, 1 / (4 * 0.4)])
    assert not attitude_lead(G, on=False).any()
    n = model.n
    S1, AT, DIAG = np.empty((n, C.S1_SIZE)), np.empty((n, AT_SIZE)), np.empty((n, C.DIAG_SIZE))
    swarm_attitude(X, eta_d, psi_d, cp, np.tile(lead, (n, 1)), S1, AT, DIAG)
    for i in range(n):
        alpha_q, vt, _ = C.desired_attitude(S1[i])
        Ra = R1(alpha_q)
        rate = attitude_rate_setpoint(alpha_q, AT[i, AT_Q:AT_Q + 4], G[G_ATT_P:G_ATT_P + 3],
                                      G[G_YAW_WEIGHT]) + Ra[2, :] * AT[i, AT_YAWRATE]
        assert np.linalg.norm(rate - vt) <= 1e-3 * max(1.0, np.linalg.norm(vt)) ** 2
        assert np.linalg.norm(vt - Ra[2, :] * AT[i, AT_YAWRATE]) > 0  # something to carry


@pytest.mark.parametrize("t_state", [0.0, 2.0])
def test_agent_batch_and_centralised_setpoints_are_equal(t_state):
    """The per-agent pass, the batched pass and the centralised evaluation give the same
    setpoint bits from the same states (the rotor link's property, for this link)."""
    s, model, X, eta_d, psi_d = _state_and_refs(t_state)
    cp = model.control_params("flyable")
    n = model.n
    S1, AT, DIAG = np.empty((n, C.S1_SIZE)), np.empty((n, AT_SIZE)), np.empty((n, C.DIAG_SIZE))
    lead = np.tile([0.125, 0.125, 0.625], (n, 1))
    swarm_attitude(X, eta_d, psi_d, cp, lead, S1, AT, DIAG)
    agents = [AircraftControl(a.mass_kg, a.inertia_kg_m2, a.arm_length_m, a.yaw_coefficient_m,
                              a.rotor_thrust_min_n, a.rotor_thrust_max_n, s.g, s.gains,
                              controller="flyable") for a in s.airframes]
    P, V, Q, W = X[:, 0:3], X[:, 3:6], X[:, 6:10], X[:, 10:13]
    oth = [np.array([j for j in range(n) if j != i]) for i in range(n)]
    acc = np.array([agents[i].pass_acceleration(P[i], V[i], Q[i], W[i], P[oth[i]], V[oth[i]],
                                                eta_d[i], psi_d[i]) for i in range(n)])
    jerk = np.array([agents[i].pass_jerk(P[i], V[i], Q[i], W[i], acc[i], P[oth[i]], V[oth[i]],
                                         acc[oth[i]], eta_d[i], psi_d[i]) for i in range(n)])
    per_agent = np.array([agents[i].setpoint(P[i], V[i], Q[i], W[i], acc[i], jerk[i],
                                             P[oth[i]], V[oth[i]], acc[oth[i]], jerk[oth[i]],
                                             eta_d[i], psi_d[i], lead[i]) for i in range(n)])
    np.testing.assert_array_equal(per_agent, AT)
    # batched: the table of every aircraft's samples (position, velocity, acc, jerk, q, w)
    table = np.zeros((n, 19))
    table[:, 0:3], table[:, 3:6], table[:, 6:9], table[:, 9:12] = P, V, acc, jerk
    table[:, 12:16], table[:, 16:19] = Q, W
    use = ~np.eye(n, dtype=bool)
    bc = BatchControl(agents, n)
    psi = psi_d[0]  # one yaw reference for the swarm (ground.service.references)
    assert (psi_d == psi).all()
    bc.pass_acceleration(X, table, use, eta_d, psi)
    bc.pass_jerk(X, table, use, eta_d, psi)
    np.testing.assert_array_equal(bc.attitude(X, table, use, eta_d, psi, lead), AT)


def test_in_process_attitude_run_is_deterministic_and_bounded():
    s = load_scenario("paper")
    a = run_fixed_step(s, duration_s=0.4, progress=False, link="attitude")
    b = run_fixed_step(s, duration_s=0.4, progress=False, link="attitude")
    assert a.rows.tobytes() == b.rows.tobytes()
    assert a.summary["link"] == "attitude" and a.summary["controller"] == "flyable"
    assert "link" not in run_fixed_step(s, duration_s=0.04, progress=False).summary
    assert 0.0 <= a.summary["rotor_thrust_min_N"] <= a.summary["rotor_thrust_max_N"] <= 4.0
    # the rotor link's first step differs (a different stage 2), stage 1 is the same
    r = run_fixed_step(s, duration_s=0.4, progress=False)
    assert a.rows[0, 1] == r.rows[0, 1]  # the same initial state
    assert not np.array_equal(a.rows[-1], r.rows[-1])


def test_attitude_link_refusals():
    s = load_scenario("paper")
    assert attitude_link_refusal(s) is None
    assert "flyable" in attitude_link_refusal(s, "exact")
    with pytest.raises(ValueError, match="flyable"):
        run_fixed_step(s, duration_s=0.1, progress=False, link="attitude", controller="exact")
    with pytest.raises(ValueError, match="link"):
        run_fixed_step(s, duration_s=0.1, progress=False, link="rates")
    from ground.scenario.loader import with_overrides

    fast = with_overrides(s, control_rate_hz=2000.0, physics_rate_hz=4000.0)
    assert ">= 1 ms" in attitude_link_refusal(fast)


def test_cli_refuses_attitude_with_exact_or_realtime(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for args in (["sim", "--scenario", "paper", "--out", str(tmp_path / "a"), "--exact",
                  "--link", "attitude"],
                 ["sim", "--scenario", "paper", "--out", str(tmp_path / "b"), "--link",
                  "attitude", "--controller", "exact"],
                 ["run", "--scenario", "paper", "--out", str(tmp_path / "c"), "--link",
                  "attitude", "--realtime"],
                 ["ground", "--scenario", "paper", "--link", "attitude", "--realtime"]):
        p = subprocess.run([PY, "-m", "ground.cli", *args], capture_output=True, text=True,
                           timeout=120, cwd=ROOT, env=env)
        assert p.returncode == 2, (args, p.stdout, p.stderr)
        assert "attitude" in p.stderr
    assert not (tmp_path / "c" / "logs").exists()  # nothing was started


def test_the_agents_setpoint_frame(tmp_path):
    """The agent's SET_ATTITUDE_TARGET: addressed to its airframe, time_boot_ms of the step,
    attitude + yaw-rate feed-forward; decoded as the vehicle decodes it, it is the setpoint
    the in-process run flies."""
    from ground.service.agent import PHASE_STREAM, Agent, agent_link
    from protocol import ports
    from protocol.link import MavlinkLink, udp_socket
    from protocol.mavlink import M

    s = load_scenario("paper")
    link = agent_link(2, "127.0.0.1", 0, None)
    agent = Agent(2, s, link, "flyable", link_kind="attitude")
    assert agent.phase == PHASE_STREAM
    with pytest.raises(ValueError):
        Agent(2, s, link, "flyable", link_kind="rates")
    air = MavlinkLink(udp_socket("127.0.0.1", 0), ports.system_id(2), 1, link_id=9)
    try:
        agent.time_usec = 123_456_000 + 4000
        at = _random_setpoints(np.random.default_rng(3), 1)[0]
        frame = agent.setpoint_frame(at)
        msgs = list(air.frames(frame))
        assert len(msgs) == 1
        m = air.decode(msgs[0])
        assert m.get_msgId() == M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET
        assert m.time_boot_ms == agent.time_usec // 1000
        assert (m.target_system, m.target_component) == (ports.system_id(2), 1)
        assert m.type_mask == ATTITUDE_WITH_YAW_RATE
        kind, sp = attitude_target_to_paper(m.type_mask, m.q, (m.body_roll_rate,
                                            m.body_pitch_rate, m.body_yaw_rate), m.thrust)
        out = np.empty(AT_SIZE)
        wire_setpoint(at, out)
        assert out[AT_Q:AT_Q + 4].tobytes() == sp[SP_Q:SP_Q + 4].tobytes()
        assert (out[AT_THRUST], out[AT_YAWRATE]) == (sp[SP_THRUST], sp[SP_YAWRATE])
        agent.last_setpoint = at
        assert air.decode(next(iter(air.frames(agent.resend_frame())))).thrust == m.thrust
    finally:
        link.close()
        air.close()


def test_the_grounds_autopilot_replica_is_the_in_process_autopilot():
    """OnboardReplica (the distributed log's rotor thrusts) computes, from the same states
    and setpoints, the in-process run's rotor thrusts bit for bit."""
    from types import SimpleNamespace

    from ground.service.lockstep import OnboardReplica
    from sitl.autopilot import default_gains
    from sitl.autopilot.gains import GAIN_PARAMS

    s = load_scenario("paper")
    model = SwarmModel(s)
    cp = model.control_params("flyable")
    G = default_gains()
    params = {name: (math.degrees(G[off]) if conv == "deg" else G[off])
              for off, name, conv in GAIN_PARAMS}
    agents = []
    for i in range(model.n):
        ctl = SimpleNamespace(params=cp._replace(**{k: getattr(cp, k)[i:i + 1] for k in (
            "g", "mass", "J", "L", "E", "f_min", "f_max", "f_cap")}))
        agents.append(SimpleNamespace(params={**params, "QS_FMIN": 0.0}, control=ctl,
                                      reversible=False, period_us=4000))
    rep = OnboardReplica(agents)
    np.testing.assert_array_equal(np.array(rep.phys), autopilot_physics(model, cp))
    # one in-process step: the log row of t = 0 holds the thrusts of step 0
    r = run_fixed_step(s, duration_s=0.004, progress=False, link="attitude")
    X = model.initial_states()
    eta_d, psi_d = model.references(0.0)
    n = model.n
    S1, AT, DIAG = np.empty((n, C.S1_SIZE)), np.empty((n, AT_SIZE)), np.empty((n, C.DIAG_SIZE))
    from ground.sim.fixed_step import attitude_lead

    swarm_attitude(X, eta_d, psi_d, cp, np.tile(attitude_lead(G), (n, 1)), S1, AT, DIAG)
    rot, sat = rep.rotors(X, AT)
    cols = r.columns
    for i in range(n):
        got = [r.rows[0, cols.index(f"a{i + 1}_f{k}_n")] for k in range(1, 5)]
        np.testing.assert_array_equal(rot[i], got)
        assert r.rows[0, cols.index(f"a{i + 1}_sat")] == sat[i]
    assert np.all(sat == sat & ALLOCATION_FLAGS)


# -- acceptance 3 (in process) and the distributed run ------------------------------------
def _final_errors(result):
    s = result.summary
    return max(s["final_position_error_m"]), max(s["final_yaw_error_rad"])


@pytest.mark.slow
def test_paper_scenario_over_the_attitude_link_180_s():
    """Acceptance 3 in process: paper scenario, realistic rotors, 250 Hz, lockstep's
    arithmetic: no collision, separation >= 15 m, errors < 1e-3 at 180 s, rotors in
    [0, 4 N]."""
    r = run_fixed_step(load_scenario("paper"), progress=False, link="attitude")
    s = r.summary
    assert s["duration_s"] == pytest.approx(180.0)
    assert not s["collision"] and s["crash"] is None
    assert s["min_separation_m"] >= 15.0
    pos, yaw = _final_errors(r)
    assert pos < 1e-3 and yaw < 1e-3
    assert 0.0 <= s["rotor_thrust_min_N"] and s["rotor_thrust_max_N"] <= 4.0


@pytest.mark.system
def test_distributed_attitude_link_equals_the_in_process_run(tmp_path):
    """`quadswarm run --link attitude` in lockstep (vehicles in OFFBOARD, flying the
    ground's SET_ATTITUDE_TARGET with their onboard autopilot) equals the in-process
    `--link attitude` run within 1 cm over 20 s."""
    from ground.output.log import Log, read_log
    from sitl.pytest_plugin import free_base_port

    out = tmp_path / "run"
    base = free_base_port(6)
    proc = subprocess.run([PY, "-m", "ground.cli", "run", "--scenario", "paper", "--out",
                           str(out), "--duration", "20", "--base-port", str(base), "--quiet",
                           "--timeout", "1500", "--link", "attitude", "--spin-us", "0"],
                          capture_output=True, text=True, timeout=1600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "distributed-lockstep" and s["completed"] is True
    assert s["link"] == "attitude"
    for st in s["link_statistics"].values():
        assert st["mavlink_bad_dropped"] == 0
        assert st["commands_sent"] >= 20 * 250
    d = read_log(out / "log.csv")
    ref = run_fixed_step(load_scenario("paper"), duration_s=float(d.t[-1]), progress=False,
                         link="attitude")
    want = Log(ref.columns, ref.rows, d.n_aircraft)
    assert len(want.t) == len(d.t) and np.allclose(want.t, d.t)
    diff = float(np.max(np.linalg.norm(want.positions() - d.positions(), axis=-1)))
    print(f"distributed vs in-process, attitude link: max position difference {diff:.3g} m")
    assert diff <= 0.01
