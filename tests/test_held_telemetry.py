"""The lockstep's batched telemetry (``Agent.receive(held)``, ``Lockstep.take_held``): the
same checks as the per-message path, the same bits, one pass for the agents of a process.
Real sockets (an airframe's side is a MavlinkLink on loopback) and a real Zenoh session."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest

from ground.scenario.loader import load_scenario
from ground.service.agent import Agent, agent_link
from ground.service.bus import SwarmBus, ZenohOptions
from ground.service.lockstep import HOLD_S, Lockstep
from ground.service.membership import Membership
from ground.service.profile import StepProfile
from protocol import frames, ports
from protocol import mavlink as pm
from protocol.framing import (
    fast_odometry,
)
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.zenoh_schema import PAYLOAD_FLOATS, payload_floats

KEY = bytes(range(32))


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper")


@pytest.fixture
def bus():
    b = SwarmBus(ZenohOptions(listen=[f"tcp/127.0.0.1:{_free_port()}"]), "held",
                 list(range(1, 7)))
    yield b
    b.close()


def _odometry(t_us: int, x0: float = 0.0):
    tel = pm.Telemetry()
    x = np.array([x0, 1.5, 50.0, 0.3, -0.2, 0.1, 0.9, 0.1, -0.2, 0.3, 0.05, -0.04, 0.02])
    return tel.odometry(t_us, tel.convert(x))


def _agents(scenario, n: int, key: bytes | None):
    pairs = []
    for inst in range(n):
        link = agent_link(inst, "127.0.0.1", 0, key)
        agent = Agent(inst, scenario, link, "flyable")
        agent.period_us = 4000
        agent.control = object()  # built (the step checks only look for one)
        agent.armed = True
        air = MavlinkLink(udp_socket("127.0.0.1", 0), ports.system_id(inst), 1, key=key,
                          link_id=9)
        air.set_default_peer(link.sock.getsockname())
        pairs.append((agent, air))
    return pairs


def _poll(lock: Lockstep, agents: list[Agent], timeout_s: float = 2.0,
          until=lambda: False) -> None:
    """What the ground's poll does in lockstep: every agent's socket read into the batch,
    then the batch offered to the round machine."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for a in agents:
            assert a.receive(lock.held) == []
        lock.take_held(time.perf_counter())
        if until():
            return
        time.sleep(0.001)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_held_telemetry_is_checked_as_each_message_was_and_taken_together(scenario, bus,
                                                                          key):
    pairs = _agents(scenario, 2, key)
    agents = [a for a, _ in pairs]
    (a1, air1), (a2, air2) = pairs
    lock = Lockstep(agents, bus, None, None, Membership([1, 2, 3, 4, 5, 6]), duration_s=10.0,
                    spin_s=0.0, profile=StepProfile())
    lock.hold_s = 30.0  # held until both are in, however slow the machine
    attacker = MavlinkLink(udp_socket("127.0.0.1", 0), air1.mav.srcSystem, 1,
                           key=None if key is None else bytes(32))  # not the link's key
    attacker.set_default_peer(a1.link.sock.getsockname())
    try:
        air1.send(_odometry(0, 1.0))
        air1.send(_odometry(0, 1.0))  # its re-send while it is held: held once
        _poll(lock, agents, 0.2)
        assert [h[0] for h in lock.held] == [a1] and a1.time_usec == -1  # waits for a2
        attacker.send(_odometry(0, 9.0))  # another address: dropped, never held
        air2.send(_odometry(1000))  # not a whole number of steps: not waited for
        air2.send(_odometry(0, 2.0))
        _poll(lock, agents, until=lambda: not lock.held)
        assert a1.stats.wrong_address == 1 and a2.stats.odometry_out_of_step == 1
        assert a1.link.rx_refused["badsig"] == (0 if key is None else 1)
        assert a1.peer == air1.sock.getsockname() and a1.stats.repointed == 0
        assert a1.time_usec == a2.time_usec == 0 and a1.round == a2.round == 1
        assert lock.n_telemetry == 2 and a1.held_usec == a2.held_usec == -1
        for a, x0 in ((a1, 1.0), (a2, 2.0)):
            o = fast_odometry(bytes(_odometry(0, x0).pack(M.MAVLink(None, 1, 1))))
            want = frames.state_from_odometry((o.x, o.y, o.z), o.q, (o.vx, o.vy, o.vz),
                                              (o.rollspeed, o.pitchspeed, o.yawspeed))
            assert np.array_equal(a.state, want)  # the float32 fields' bits, converted
            assert a.stats.odometry_rx >= 1 and a.stats.mavlink_rx >= 1
        # the order-1 samples: published (ours are kept, not echoed) and in the step's
        # table as their payloads' floats, the derivatives not sent zeroed
        T, have, taken = lock.tables[0]
        assert have[:2] == [1, 1] and bus.samples_tx == 2
        for k, a in enumerate(agents):
            row = np.array(payload_floats(taken[k]))
            row[6:12] = 0.0
            assert np.array_equal(T[k], row) and T[k].shape == (PAYLOAD_FLOATS,)
            assert np.array_equal(T[k, 0:3], a.state[0:3])
        # a non-finite field: dropped and counted, the step not taken; a finite re-send is
        lock.n_telemetry = 0
        for a, air in pairs:
            a.round = 4
            msg = _odometry(4000)
            msg.yawspeed = math.nan if a is a1 else msg.yawspeed
            air.send(msg)
        _poll(lock, agents, until=lambda: not lock.held)
        assert a1.stats.odometry_nonfinite == 1 and a1.time_usec == 0 and a1.held_usec == -1
        assert a2.time_usec == 4000 and lock.n_telemetry == 1
        air1.send(_odometry(4000))
        _poll(lock, agents, until=lambda: not lock.held)
        assert a1.time_usec == 4000 and lock.n_telemetry == 2
    finally:
        for a, air in pairs:
            a.link.close()
            air.close()
        attacker.close()


def test_a_lone_held_telemetry_is_taken_after_the_hold(scenario, bus):
    """An agent whose neighbour here never reports is not held back for longer than the
    hold (HOLD_S by default; the step cannot begin without the other, the watchdog's to
    say so)."""
    pairs = _agents(scenario, 2, None)
    agents = [a for a, _ in pairs]
    lock = Lockstep(agents, bus, None, None, Membership([1, 2]), duration_s=10.0,
                    spin_s=0.0, profile=StepProfile())
    try:
        pairs[0][1].send(_odometry(0))
        _poll(lock, agents, 1.0, until=lambda: bool(lock.held))
        t_held = lock.held[0][3]
        _poll(lock, agents, 1.0, until=lambda: not lock.held)
        assert not lock.held and agents[0].round == 1 and agents[0].time_usec == 0
        assert time.perf_counter() - t_held >= lock.hold_s == HOLD_S
        assert agents[1].time_usec == -1 and lock.n_telemetry == 1
    finally:
        for a, air in pairs:
            a.link.close()
            air.close()
