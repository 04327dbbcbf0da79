"""A ground agent on its own: the one link class, sequence numbers, signing, flags, the CLI
path. No airframe process: the airframe's side is a second MavlinkLink on loopback."""

from __future__ import annotations

import argparse
import inspect
import socket
import sys
import time

import numpy as np
import pytest

from ground.scenario.loader import load_scenario
from ground.service.agent import Agent, agent_link
from protocol import mavlink as pm
from protocol import ports
from protocol.framing import HIL_ACTUATOR_CONTROLS, frame_v2, hil_actuator_controls_payload
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.signing import signing_timestamp
from protocol.zenoh_schema import FLAG_ARMED, FLAG_CRASHED, FLAG_FAILSAFE, decode_fields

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
    air.send(_odometry(4000))  # signed: takes the full path
    plain = MavlinkLink(udp_socket("127.0.0.1", 0), air.mav.srcSystem, 1)
    plain.set_default_peer(agent.link.sock.getsockname())
    plain.send(_odometry(8000))  # unsigned while signing is on
    got = _receive(agent, 1)
    time.sleep(0.05)
    got += agent.receive()
    assert [m.get_type() for m in got] == ["ODOMETRY"] and got[0].time_usec == 4000
    assert agent.link.rx_refused["badsig"] == 1 and agent.link.rx_refused["unsigned"] == 1
    # what the agent sends is signed and takes one sequence number per frame
    agent.time_usec = 4000
    frame = agent.controls_frame([0.5] * 4)
    assert frame[2] & 1 and agent.link.mav.seq == 1
    for link in (agent.link, air, forger, plain):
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
