"""A ground agent on its own: the one link class, sequence numbers, signing, flags, the CLI
path; and the ground's defences piece by piece (issue 15: the address pin and the step
check, the one-sample rule, the step window, the watchdog, pair activity, bounded
extrapolation, the ``--out`` check; live attacks: ``tests/test_trust_ground.py``). No
airframe process: the airframe's side is a second MavlinkLink on loopback."""

from __future__ import annotations

import argparse
import inspect
import math
import socket
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from ground.scenario.loader import load_scenario
from ground.service.agent import Agent, agent_link
from ground.service.lockstep import STEP_WINDOW, Lockstep, StallError, pair_active, pair_rows
from ground.service.membership import Membership
from ground.service.realtime import RealTime
from protocol import mavlink as pm
from protocol import ports
from protocol.framing import HIL_ACTUATOR_CONTROLS, frame_v2, hil_actuator_controls_payload
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.signing import signing_timestamp
from protocol.zenoh_schema import (
    FLAG_ARMED,
    FLAG_CRASHED,
    FLAG_FAILSAFE,
    StateSample,
    decode_fields,
    encode_state,
)

KEY = bytes(range(32))

def hil_frame(mav, time_usec, controls, mode, flags) -> bytes:
    """A HIL_ACTUATOR_CONTROLS frame of our framing; takes one sequence number of ``mav``."""
    frame = frame_v2(mav, *HIL_ACTUATOR_CONTROLS,
                     hil_actuator_controls_payload(time_usec, controls, mode, flags))
    mav.seq = (mav.seq + 1) % 256
    return frame



@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper")


def _pair(scenario, instance: int = 2, key: bytes | None = None):
    """An agent on a free loopback port and its airframe's link aimed at it."""
    link = agent_link(instance, "127.0.0.1", 0, key)
    agent = Agent(instance, scenario, link, "flyable")
    air = MavlinkLink(udp_socket("127.0.0.1", 0), ports.system_id(instance), 1, key=key,
                      link_id=9)
    air.set_default_peer(link.sock.getsockname())
    return agent, air


def _receive(agent: Agent, want: int, timeout_s: float = 2.0) -> list:
    got: list = []
    deadline = time.monotonic() + timeout_s
    while len(got) < want and time.monotonic() < deadline:
        got += agent.receive()
        time.sleep(0.001)
    return got


def _odometry(t_us: int):
    tel = pm.Telemetry()
    x = np.zeros(13)
    x[6] = 1.0
    x[2] = 50.0
    return tel.odometry(t_us, tel.convert(x))


def test_controls_frame_is_pymavlink_pack_and_takes_one_sequence_number(scenario):
    agent, air = _pair(scenario)
    ref = M.MAVLink(None, ports.GROUND_SYSTEM_ID, ports.GROUND_COMPONENT_ID)
    agent.armed = True
    for k, t_us in enumerate((0, 4000, 8000)):
        agent.time_usec = t_us
        ctl = [0.25, 0.5, 0.75, 1.0]
        assert agent.link.mav.seq == k
        assert agent.controls_frame(ctl) == hil_frame(
            ref, t_us, ctl, pm.MODE_ARMED, pm.FLAG_LOCKSTEP)
    assert agent.link.mav.seq == 3
    agent.link.close()
    air.close()


def test_agent_takes_its_airframe_only_and_learns_its_address(scenario):
    agent, air = _pair(scenario)
    other = MavlinkLink(udp_socket("127.0.0.1", 0), 99, 1)
    other.set_default_peer(agent.link.sock.getsockname())
    assert agent.peer is None
    other.send(_odometry(4000))  # fast path, another system
    other.send(pm.heartbeat(False, M.MAV_STATE_STANDBY))  # full path, another system
    air.send_bytes(b"\x00garbage")
    air.send(_odometry(4000))
    air.send(pm.heartbeat(False, M.MAV_STATE_STANDBY))
    got = _receive(agent, 2)
    assert [m.get_type() for m in got] == ["ODOMETRY", "HEARTBEAT"]
    assert agent.peer == air.sock.getsockname()
    assert agent.stats.mavlink_rx == 2 and agent.stats.mavlink_ignored == 2
    assert agent.link.rx_refused["garbage"] == 1 and agent.refused() == 1
    for link in (agent.link, air, other):
        link.close()


def test_signed_link_checks_the_hash_before_the_timestamp(scenario):
    """A forged frame with a far-future timestamp (wrong key) must not lock the genuine
    stream out (pymavlink's own check stored the timestamp first)."""
    agent, air = _pair(scenario, key=KEY)
    forger = MavlinkLink(udp_socket("127.0.0.1", 0), air.mav.srcSystem, 1, key=bytes(32),
                         link_id=9)
    forger.mav.signing.timestamp = signing_timestamp() + 10**9
    forger.set_default_peer(agent.link.sock.getsockname())
    forger.send(pm.heartbeat(False, M.MAV_STATE_STANDBY))
    forger.send(_odometry(4000))  # one signed ODOMETRY: the fast path, refused by its hash
    genuine = air.pack(_odometry(4000))
    air.send_bytes(genuine)  # signed, alone in its datagram: the fast path once verified
    got = _receive(agent, 1)
    air.send_bytes(genuine)  # the same frame again: a replay
    time.sleep(0.05)
    got += agent.receive()
    plain = MavlinkLink(air.sock, air.mav.srcSystem, 1)  # the airframe's address, unsigned
    plain.set_default_peer(agent.link.sock.getsockname())
    plain.send(_odometry(8000))  # unsigned while signing is on
    time.sleep(0.05)
    got += agent.receive()
    assert [m.get_type() for m in got] == ["ODOMETRY"] and got[0].time_usec == 4000
    assert agent.link.rx_refused["badsig"] == 2 and agent.link.rx_refused["unsigned"] == 1
    assert agent.link.rx_refused["replay"] == 1
    assert agent.peer == air.sock.getsockname()  # pinned by the authenticated frame only
    # what the agent sends is signed and takes one sequence number per frame
    agent.time_usec = 4000
    frame = agent.controls_frame([0.5] * 4)
    assert frame[2] & 1 and agent.link.mav.seq == 1
    for link in (agent.link, air, forger):
        link.close()


def test_agent_is_pinned_to_its_airframe_and_takes_only_the_next_step(scenario):
    """Finding 3 on one link: a valid-CRC ODOMETRY "from" the airframe's system id but from
    another address is dropped and counted (the peer is never re-pointed); in lockstep only
    the step after the current one (or its re-send) is taken."""
    agent, air = _pair(scenario)
    agent.period_us = 4000
    agent.control = object()  # built (take_odometry only checks that there is one)
    agent.armed = True
    attacker = MavlinkLink(udp_socket("127.0.0.1", 0), air.mav.srcSystem, 1)
    attacker.set_default_peer(agent.link.sock.getsockname())
    air.send(_odometry(0))
    got = _receive(agent, 1)
    assert agent.take_odometry(got[0]) and agent.time_usec == 0
    attacker.send(_odometry(10**15))  # fast path
    attacker.send(pm.heartbeat(False, M.MAV_STATE_STANDBY))  # full path
    time.sleep(0.05)
    assert agent.receive() == []
    assert agent.stats.wrong_address == 2 and agent.peer == air.sock.getsockname()
    # from the airframe's own address (a forger on its host): only the next step counts
    for t_us, taken in ((10**15, False), (8000, False), (4000, True), (4000, False),
                        (12000, False), (8000, True)):
        air.send(_odometry(t_us))
        got = _receive(agent, 1)
        assert agent.take_odometry(got[0]) is taken, t_us
    assert agent.time_usec == 8000 and agent.stats.odometry_out_of_step == 3
    # a non-finite field (NaN: "unknown"; an infinity) is dropped and counted, never a state
    tel = pm.Telemetry()
    for field, value in (("x", math.nan), ("q", [math.nan, 0.0, 0.0, 1.0]),
                         ("yawspeed", math.inf)):
        msg = _odometry(12000)
        setattr(msg, field, value)
        air.send(msg)
        got = _receive(agent, 1)
        assert agent.take_odometry(got[0]) is False
    assert agent.stats.odometry_nonfinite == 3 and agent.time_usec == 8000
    air.send(tel.odometry(12000, tel.convert(agent.state)))  # a finite re-send is taken
    assert agent.take_odometry(_receive(agent, 1)[0]) and agent.time_usec == 12000
    for link in (agent.link, air, attacker):
        link.close()


def test_sample_flags_follow_the_airframes_heartbeat(scenario):
    agent, air = _pair(scenario)
    agent.state = np.zeros(13)
    agent.state[6] = 1.0
    agent.step = 0

    def flags() -> int:
        return decode_fields(agent.sample(1))[3]

    hb = M.MAVLink_heartbeat_message
    armed_bit = M.MAV_MODE_FLAG_SAFETY_ARMED
    assert flags() == 0
    agent.armed = True
    agent.on_heartbeat(hb(M.MAV_TYPE_QUADROTOR, 0, armed_bit, 0, M.MAV_STATE_ACTIVE, 3))
    assert flags() == FLAG_ARMED
    agent.on_heartbeat(hb(M.MAV_TYPE_QUADROTOR, 0, armed_bit, 0, M.MAV_STATE_CRITICAL, 3))
    assert flags() == FLAG_ARMED | FLAG_FAILSAFE  # failsafe while armed
    agent.on_heartbeat(hb(M.MAV_TYPE_QUADROTOR, 0, armed_bit, 0, M.MAV_STATE_ACTIVE, 3))
    assert flags() == FLAG_ARMED  # commands resumed
    agent.on_heartbeat(hb(M.MAV_TYPE_QUADROTOR, 0, 0, 0, M.MAV_STATE_CRITICAL, 3))
    assert flags() == FLAG_ARMED | FLAG_CRASHED  # a crash disarms: not a failsafe
    agent.link.close()
    air.close()


def test_one_startup_timeout():
    from ground.cli import build_parser
    from ground.service.service import GroundService
    from ground.service.startup import STARTUP_TIMEOUT_S, StartUp

    args = build_parser().parse_args(["ground", "--scenario", "paper"])
    assert args.startup_timeout == STARTUP_TIMEOUT_S
    for f in (GroundService.__init__, StartUp.__init__):
        assert inspect.signature(f).parameters[
            "startup_timeout_s" if f is GroundService.__init__ else "timeout_s"
        ].default == STARTUP_TIMEOUT_S


def test_ground_options_read_the_environment_only_through_the_cli(monkeypatch):
    from ground.cli import build_parser
    from ground.service.args import add_ground_arguments

    for k in ("QUADSWARM_SWARM", "QUADSWARM_GROUND_BIND", "QUADSWARM_ZENOH_MODE",
              "QUADSWARM_SCENARIO", "QUADSWARM_SIGNING_KEY_FILE"):
        monkeypatch.setenv(k, {"QUADSWARM_ZENOH_MODE": "client"}.get(k, "x"))
    plain = argparse.ArgumentParser()
    add_ground_arguments(plain)
    a = plain.parse_args(["--scenario", "s"])
    assert (a.swarm, a.bind, a.zenoh_mode, a.signing_key_file) == ("default", "0.0.0.0",
                                                                   "peer", None)
    a = build_parser().parse_args(["ground"])
    assert (a.scenario, a.swarm, a.bind, a.zenoh_mode, a.signing_key_file) == (
        "x", "x", "x", "client", "x")


def test_the_launcher_runs_the_quadswarm_commands(tmp_path, monkeypatch):
    import subprocess

    from ground.ops import launcher

    started: list[tuple[list[str], dict]] = []

    class FakePopen:
        def __init__(self, cmd, **kw):
            started.append((cmd, kw["env"]))

    monkeypatch.setattr(subprocess, "Popen", FakePopen)
    monkeypatch.setenv("QUADSWARM_GROUND_HOST", "elsewhere")  # a deployment's setting
    monkeypatch.setenv("QUADSWARM_SIGNING_KEY", KEY.hex())
    la = launcher.Launcher("paper", 2, tmp_path, spin_us=0.0)
    la.start()
    cmds = [c for c, _ in started]
    assert [c[:4] for c in cmds] == [[sys.executable, "-m", "ground.cli", "airframe"]] * 2 + [
        [sys.executable, "-m", "ground.cli", "ground"]]
    for _, env in started:
        assert "QUADSWARM_GROUND_HOST" not in env and env["QUADSWARM_SIGNING_KEY"] == KEY.hex()


@pytest.mark.system
def test_python_m_ground_cli_runs():
    import subprocess

    p = subprocess.run([sys.executable, "-m", "ground.cli", "ground", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and "--startup-timeout" in p.stdout


def test_socket_errors_are_counted_not_raised(scenario):
    """ICMP port unreachable on a UDP socket: counted, the agent goes on."""
    agent, air = _pair(scenario)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    gone = s.getsockname()
    s.close()
    agent.link.set_default_peer(gone)
    agent.send(pm.heartbeat(False, M.MAV_STATE_ACTIVE))
    time.sleep(0.05)
    assert agent.receive() == []
    agent.link.close()
    air.close()


# -- the defences, piece by piece -------------------------------------------------------
def _fields(aid: int, step: int, order: int, x: float = 1.0) -> tuple:
    state = np.zeros(13)
    state[0], state[2], state[6] = x, 50.0, 1.0
    acc = np.full(3, 0.5) if order >= 2 else None
    jerk = np.full(3, 0.25) if order >= 3 else None
    return decode_fields(encode_state(aid, step, step * 0.004, order, 1, state, acc, jerk))


def _lockstep(n: int = 3, local: tuple[int, ...] = (1,)) -> Lockstep:
    agents = [SimpleNamespace(aircraft_id=a, round=0, step=-1, done=False) for a in local]
    return Lockstep(agents, None, None, None, Membership(list(range(1, n + 1))),
                    duration_s=1.0, spin_s=0.0, step_timeout_s=5.0)


def test_one_sample_per_aircraft_step_and_round():
    lock = _lockstep()
    lock.on_fields([_fields(2, 0, 1), _fields(2, 0, 1)])  # a duplicate (an echo): no harm
    assert lock.tables[0][1] == [0, 1, 0] and not lock.conflicts
    lock.on_fields([_fields(2, 0, 1, x=3.0)])  # the same round, other values
    lock.on_fields([_fields(2, 0, 2, x=3.0)])  # a higher round disagreeing with the first
    assert lock.conflicts == {2: 2} and lock.tables[0][0][1, 0] == 1.0
    lock.on_fields([_fields(2, 0, 2)])  # the genuine next round
    assert lock.tables[0][1][1] == 2 and lock.tables[0][0][1, 6] == 0.5
    rej = lock.rejected()
    assert rej["zenoh_conflicting_samples"] == {"2": 2}
    assert rej["zenoh_conflicts"][0] == {"aircraft": 2, "step": 0, "order": 1}


def test_step_tables_are_bounded_to_a_window():
    lock = _lockstep()
    lock.step = 100
    lock.on_fields([_fields(3, s, 1) for s in range(0, 100_000, 7)])
    assert len(lock.tables) <= STEP_WINDOW + 1
    assert all(100 <= s <= 100 + STEP_WINDOW for s in lock.tables)
    assert lock.out_of_window + lock.stale == len(range(0, 100_000, 7)) - len(lock.tables)
    assert lock.out_of_window > 14_000 and lock.stale == 15


def test_the_watchdog_names_the_missing_aircraft_and_round():
    lock = _lockstep()
    lock.step, lock.round, lock.need = 7, 2, [1, 2]
    lock.on_fields([_fields(2, 7, 2), _fields(3, 7, 1)])
    lock.check_stall(lock.t_progress + 4.0)  # within the timeout: nothing
    with pytest.raises(StallError, match=r"order-2 samples of step 7 from aircraft \[3\]"):
        lock.check_stall(lock.t_progress + 6.0)
    lock.round = 0
    with pytest.raises(StallError, match=r"telemetry of step 8 from airframe\(s\) \[1\]"):
        lock.check_stall(lock.t_progress + 6.0)


def test_pair_activity_is_the_same_from_both_sides_and_covers_each_agents_own():
    """Both agents of a pair decide from the same two samples (bit for bit the same
    decision), and an agent's own chi_ij < b always lies inside it (so it never reads a
    derivative nobody was asked for)."""
    from ground.control.agent import AircraftControl
    from ground.control.batch import BatchControl
    from ground.scenario.loader import load_scenario
    from ground.sim.model import SwarmModel

    s = load_scenario("paper")
    model = SwarmModel(s)
    ctl = [AircraftControl(a.mass_kg, a.inertia_kg_m2, a.arm_length_m, a.yaw_coefficient_m,
                           a.rotor_thrust_min_n, a.rotor_thrust_max_n, s.g, s.gains,
                           controller="flyable") for a in s.airframes]
    n = len(ctl)
    rng = np.random.default_rng(15)
    bc = BatchControl(ctl, n)
    use = ~np.eye(n, dtype=bool)
    eta_d, psi_d = model.references(0.0)
    hits = 0
    for _ in range(40):
        X = model.initial_states()
        X[:, 0:3] = rng.normal(0.0, 2.5, (n, 3)) + [0.0, 0.0, 50.0]
        X[:, 3:6] = rng.normal(0.0, 1.0, (n, 3))
        table = np.zeros((n, 19))
        table[:, 0:6], table[:, 12:19] = X[:, 0:6], X[:, 6:13]
        bc.pass_acceleration(X, table, use, eta_d, psi_d[0])
        act = pair_active(table, *pair_rows(np.arange(n), n), use, bc.params.K, eta_d[0, 1],
                          bc.b)
        assert np.array_equal(act, act.T)
        own = use & (bc.chi < bc.b)
        assert not np.any(own & ~act)
        hits += int(own.sum())
    assert hits > 20  # the draw makes near pairs


def test_realtime_neighbours_out_of_step_are_not_extrapolated():
    members = Membership([1, 2])
    rt = RealTime(None, None, None, members, duration_s=10.0, neighbour_timeout_s=0.5,
                  max_extrapolation_s=0.5)
    agent = SimpleNamespace(aircraft_id=1, time_s=5.0)

    def sample(t):
        return StateSample(2, int(t * 250), t, np.zeros(3), np.ones(3), np.array([1., 0, 0, 0]),
                           np.zeros(3), np.zeros(3), np.zeros(3), 3, 1)

    for t_nb in (2.0, 2.1):  # 3 s behind (a stopped airframe that rejoined)
        rt.on_sample(sample(t_nb))
        assert rt._present(agent) == ([], [])
    assert [d["via"] for d in members.departures] == ["out of step"]  # recorded once
    rt.on_sample(sample(4.8))  # in step again: re-admitted, extrapolated 0.2 s
    ids, got = rt._present(agent)
    assert ids == [2] and got[0].position_m[0] == pytest.approx(0.2)
    assert rt.out_of_step_samples == 2


def test_ground_refuses_an_unwritable_out_before_any_work(tmp_path, capsys):
    from ground.service.args import add_ground_arguments, main_ground

    (tmp_path / "file").write_text("")
    p = argparse.ArgumentParser()
    add_ground_arguments(p)
    args = p.parse_args(["--scenario", "no-such-scenario", "--out",
                         str(tmp_path / "file" / "out"), "--quiet"])
    assert main_ground(args) == 2  # before the scenario is even loaded
    assert "not a writable directory" in capsys.readouterr().err


def _pair_active_arrays(table, lo, hi, use, K, vd, b):
    """The array expression pair_active was (the compiled pass must give its bits)."""
    P, V = table[:, 0:3], table[:, 3:6]
    e = P[lo] - P[hi]
    vi, vj = V[lo] - vd, V[hi] - vd
    t = e * (K * e + (vi + 0.5 * vi ** 3) - (vj + 0.5 * vj ** 3))
    chi = t[..., 0] + t[..., 1] + t[..., 2]
    return use & (chi < b + 1e-9 * (abs(b) + 1.0)), chi


def test_the_compiled_pair_activity_equals_the_array_expression():
    rng = np.random.default_rng(7)
    K = np.array([0.25, 0.3, 0.2])
    for n_swarm, local in ((6, [0, 3]), (24, list(range(24))), (100, list(range(50, 100)))):
        table = np.zeros((n_swarm, 19))
        table[:, 0:3] = rng.normal(0, 8, (n_swarm, 3))
        table[:, 3:6] = rng.normal(0, 2, (n_swarm, 3))
        lo, hi = pair_rows(np.array(local), n_swarm)
        use = rng.random((len(local), n_swarm)) < 0.9
        vd = rng.normal(0, 1, 3)
        _, chi = _pair_active_arrays(table, lo, hi, use, K, vd, 0.0)
        # thresholds at computed chis (plus the margin: the pair is just inside) and away
        # from them: the same decisions
        for b in (float(np.median(chi)), float(np.quantile(chi, 0.1)), 140.0, -5.0):
            want, _ = _pair_active_arrays(table, lo, hi, use, K, vd, b)
            assert np.array_equal(pair_active(table, lo, hi, use, K, vd, b), want)
