"""``quadswarm airframe --backend ardupilot`` against a peer that plays ArduPilot's side of
its JSON simulator interface as ``libraries/SITL/SIM_JSON.cpp`` does: binary servo packets
to UDP 9002 + 10 * I (or the ``--json-port``), one JSON record back per packet, parsed the way
SIM_JSON.cpp parses it (newlines to NULs, the text between the last two NULs, ``strstr`` for
the keys, ``sscanf("[%f, %f, %f]")`` right after ``"key":``). No ArduPilot binary is run."""

from __future__ import annotations

import json
import math
import re
import select
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import ardupilot_json as aj
from sitl.vehicle.ardupilot_backend import ROTOR_CHANNELS

REPO = Path(__file__).resolve().parents[1]
RATE = 400  # Hz, ArduCopter's loop rate
DT = 1.0 / RATE
G = 9.81  # the landed scenario's gravity
IDLE = [1000] * 4 + [0] * 12


# -- ArduPilot's parser (SIM_JSON.cpp recv_fdm / parse_sensors), mimicked -----------------
_FLOAT = r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)"
_VEC = {n: re.compile(r"\[" + r"\s*,".join([_FLOAT] * n) + r"\s*\]") for n in (3, 4)}
#: (section, key, values) of the mandatory keys and the quaternion (SIM_JSON.h keytable)
_KEYS = (("", "timestamp", 1), ("imu", "gyro", 3), ("imu", "accel_body", 3),
         ("", "position", 3), ("", "quaternion", 4), ("", "velocity", 3))


def ardupilot_parse(buffer: bytes) -> dict[str, list[float]]:
    """What SIM_JSON.cpp reads from its receive buffer; AssertionError where it would not."""
    buf = buffer.replace(b"\n", b"\0")
    p2 = buf.rfind(b"\0")
    assert p2 > 0, "no record terminated by a newline"
    p1 = buf.rfind(b"\0", 0, p2)
    assert p1 >= 0, "ArduPilot parses only a record after a NUL: the first one is lost"
    text = buf[p1 + 1:p2].decode("ascii")
    out = {}
    for section, key, n in _KEYS:
        i = text.find(section)
        assert i >= 0, section
        j = text.find(key, i + len(section) + 1)
        assert j >= 0, key
        rest = text[j + len(key) + 2:]
        if n == 1:
            m = re.match(_FLOAT, rest)
            assert m, (key, rest[:20])
            out[key] = [float(m.group(1))]
        else:
            m = _VEC[n].match(rest)  # sscanf: "[" must come right after "key":
            assert m, (key, rest[:40])
            out[key] = [float(v) for v in m.groups()]
    return out


# -- pure protocol -----------------------------------------------------------------------
def test_servo_packet_layout_follows_sim_json_h():
    pkt = aj.encode_servo_packet(1200, 7, list(range(1000, 1016)))
    assert len(pkt) == aj.SIZE_16 == 40 and pkt[:2] == (18458).to_bytes(2, "little")
    p = aj.parse_servo_packet(pkt)
    assert (p.magic, p.frame_rate, p.frame_count) == (18458, 1200, 7)
    assert p.pwm == tuple(range(1000, 1016))
    p32 = aj.parse_servo_packet(aj.encode_servo_packet(400, 2**32 - 1, [1500] * 32))
    assert (aj.SIZE_32, p32.magic, p32.frame_count, len(p32.pwm)) == (72, 29569, 2**32 - 1, 32)
    for bad, reason in ((pkt[:-1], "size"), (pkt + b"\0", "size"), (b"", "size"),
                        (b"\x00\x00" + pkt[2:], "magic"),
                        (aj.encode_servo_packet(400, 0, [0] * 32)[:2] + pkt[2:], "magic")):
        with pytest.raises(aj.ServoPacketError) as e:
            aj.parse_servo_packet(bad)
        assert e.value.reason == reason
    assert [aj.json_port(i) for i in (0, 1, 5)] == [9002, 9012, 9052]
    with pytest.raises(ValueError):
        aj.json_port(-1)


def test_pwm_to_unit():
    assert [aj.pwm_to_unit(p) for p in (0, 900, 1000, 1250, 1500, 2000, 2200)] == \
        [0.0, 0.0, 0.0, 0.25, 0.5, 1.0, 1.0]
    assert aj.pwm_to_unit(float("nan")) == 0.0


def test_record_is_what_ardupilot_parses_and_never_nan():
    rec = aj.encode_state(0.0025, [0.1, -0.2, 0.3], [0, 0, -9.81], [1, 2, -3], [4, 5, 6],
                          [1, 0, 0, 0])
    assert rec.startswith(b"\n{") and rec.endswith(b"}\n") and rec.count(b"\n") == 2
    assert b" " not in rec  # sscanf("[%f...") needs "[" right after "key":
    # the very first record, alone in ArduPilot's buffer, is parsed (the leading newline)
    got = ardupilot_parse(rec)
    assert got["timestamp"] == [0.0025] and got["gyro"] == [0.1, -0.2, 0.3]
    assert got["accel_body"] == [0.0, 0.0, -9.81] and got["quaternion"] == [1, 0, 0, 0]
    assert json.loads(rec) == json.loads(rec.strip())
    for bad in ({"t_s": math.nan}, {"gyro_frd": [0, math.inf, 0]}, {"q_ned_frd": [1, 0, 0]},
                {"pos_ned": [0, 0, math.nan]}):
        args = dict(t_s=0.0, gyro_frd=[0, 0, 0], accel_frd=[0, 0, 0], pos_ned=[0, 0, 0],
                    vel_ned=[0, 0, 0], q_ned_frd=[1, 0, 0, 0]) | bad
        with pytest.raises(ValueError):
            aj.encode_state(**args)


def test_state_record_converts_the_paper_frames():
    # paper: at (east 1, north 2, up 3), moving up, yaw 0 (nose East), rolling left (p > 0)
    x = np.array([1, 2, 3, 0, 0, 1, 1, 0, 0, 0, 0.5, 0, 0], dtype=float)
    r = json.loads(aj.state_record(1.5, x, [0.0, 0.0, G]))
    assert r["position"] == [2.0, 1.0, -3.0] and r["velocity"] == [0.0, 0.0, -1.0]
    assert r["imu"]["accel_body"] == [0.0, 0.0, -G] and r["imu"]["gyro"] == [0.5, 0.0, 0.0]
    s = 1 / math.sqrt(2)
    assert r["quaternion"] == pytest.approx([s, 0, 0, s])  # heading 90 deg: nose East
    x[6:10] = math.nan
    with pytest.raises(ValueError):
        aj.state_record(0.0, x, [0, 0, G])


# -- the airframe process ----------------------------------------------------------------
class Airframe:
    """A ``quadswarm airframe --backend ardupilot`` process."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ground.cli", "airframe", "--backend", "ardupilot",
             "--quiet", *args],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self._line(60.0)
        assert line.startswith("quadswarm-airframe ready backend=ardupilot "), line
        self.ready = dict(kv.split("=", 1) for kv in line.split()[2:])
        self.port = int(self.ready["port"])

    def _line(self, timeout: float) -> str:
        r, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not r:
            self.close()
            raise AssertionError("no ready line")
        return self.proc.stdout.readline().strip()

    def stop(self) -> dict[str, int]:
        """SIGTERM; exit 0 and the counters of the stopped line."""
        self.proc.send_signal(signal.SIGTERM)
        out, err = self.proc.communicate(timeout=20)
        assert self.proc.returncode == 0, err
        line = [ln for ln in out.splitlines() if "stopped backend=ardupilot" in ln][-1]
        return json.loads(line.split("counters=", 1)[1])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()


class ArduPilotPeer:
    """ArduPilot's side: a UDP socket that sends servo packets and reads the records."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", port)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def recv(self, timeout: float = 2.0) -> bytes | None:
        self.sock.settimeout(timeout)
        try:
            return self.sock.recv(65536)
        except (TimeoutError, BlockingIOError):
            return None

    def frame(self, count: int, motors=(1000, 1000, 1000, 1000), rate: int = RATE,
              channels: int = 16) -> dict:
        """One frame; the record as json.loads reads it, checked against ArduPilot's
        parser."""
        pwm = list(motors) + [0] * (channels - 4)
        self.send(aj.encode_servo_packet(rate, count, pwm))
        data = self.recv()
        assert data is not None, f"no answer to frame {count}"
        assert self.recv(0.0) is None, "one answer per packet"
        got = ardupilot_parse(data)
        rec = json.loads(data)
        assert got["timestamp"] == [rec["timestamp"]]
        assert got["accel_body"] == pytest.approx(rec["imu"]["accel_body"], rel=1e-6, abs=1e-6)
        return rec

    def close(self) -> None:
        self.sock.close()


@pytest.fixture(scope="module")
def airframe():
    a = Airframe("--instance", "7", "--json-port", "0")
    yield a
    a.close()


@pytest.fixture
def ap(airframe):
    """A new ArduPilot (a new address starting at frame 0: the airframe resets)."""
    p = ArduPilotPeer(airframe.port)
    yield p
    p.close()


@pytest.mark.system
def test_at_rest_on_the_ground(ap):
    for k in range(20):
        r = ap.frame(k)
        assert r["timestamp"] == pytest.approx((k + 1) * DT, abs=1e-12)
        assert r["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -G], abs=1e-6)
        assert r["imu"]["gyro"] == [0.0, 0.0, 0.0]
        assert r["position"] == [0.0, 0.0, 0.0] and r["velocity"] == [0.0, 0.0, 0.0]
        s = 1 / math.sqrt(2)
        assert r["quaternion"] == pytest.approx([s, 0.0, 0.0, s])  # level, heading East
    # the 32-channel packet is served the same way
    r = ap.frame(20, channels=32)
    assert r["timestamp"] == pytest.approx(21 * DT, abs=1e-12) and r["position"][2] == 0.0


@pytest.mark.system
def test_full_throttle_climbs_one_frame_period_per_frame(ap):
    ts, downs = [], []
    for k in range(100):
        r = ap.frame(k, (2000, 2000, 2000, 2000))
        ts.append(r["timestamp"])
        downs.append(r["position"][2])
    assert np.allclose(np.diff(ts), DT, rtol=0, atol=1e-12) and ts[0] == pytest.approx(DT)
    assert all(b < a for a, b in zip(downs[1:], downs[2:], strict=False))  # D decreasing
    assert downs[-1] < -0.5 and r["velocity"][2] < 0
    # 4 x 4 N on 0.5 kg: specific force 32 m/s^2 up, -32 along body z (FRD)
    assert r["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -32.0], abs=1e-6)


@pytest.mark.system
def test_a_resent_frame_is_answered_without_a_step(ap):
    for k in range(10):
        r = ap.frame(k, (2000,) * 4)
    again = ap.frame(9, (2000,) * 4)
    assert again == r
    nxt = ap.frame(10, (2000,) * 4)
    assert nxt["timestamp"] == pytest.approx(r["timestamp"] + DT, abs=1e-12)
    # a jump forward (lost frames) is stepped once
    jump = ap.frame(15, (2000,) * 4)
    assert jump["timestamp"] == pytest.approx(nxt["timestamp"] + DT, abs=1e-12)


@pytest.mark.system
def test_frame_count_backwards_resets(ap):
    for k in range(50):
        r = ap.frame(k, (2000,) * 4)
    assert r["position"][2] < -0.05
    r = ap.frame(3)  # ArduPilot restarted
    assert r["timestamp"] == pytest.approx(DT, abs=1e-12)
    assert r["position"] == [0.0, 0.0, 0.0]
    assert r["imu"]["accel_body"] == pytest.approx([0.0, 0.0, -G], abs=1e-6)


def _rates_after(ap: ArduPilotPeer, motors: tuple[int, ...], frames: int = 60) -> list[float]:
    for k in range(frames):
        r = ap.frame(k, motors)
    assert r["position"][2] < 0  # airborne
    return r["imu"]["gyro"]


@pytest.mark.system
@pytest.mark.parametrize("motor, axis, sign, yaw", [
    (1, 0, -1, +1),  # right motor (CCW) higher: rolls left, roll rate < 0 (FRD), yaws right
    (2, 0, +1, +1),  # left (CCW) higher: rolls right
    (3, 1, +1, -1),  # front (CW) higher: nose up, pitch rate > 0, yaws left
    (4, 1, -1, -1),  # back (CW) higher: nose down
])
def test_motor_order_is_arducopter_quad_plus(airframe, motor, axis, sign, yaw):
    ap = ArduPilotPeer(airframe.port)
    try:
        motors = [1500] * 4
        motors[motor - 1] = 1700
        gyro = _rates_after(ap, tuple(motors))
    finally:
        ap.close()
    assert sign * gyro[axis] > 0.1 and abs(gyro[axis]) > 10 * abs(gyro[1 - axis]), gyro
    assert yaw * gyro[2] > 0.01, gyro  # AP_MotorsMatrix's yaw factors: CCW +1, CW -1


@pytest.mark.system
def test_yaw_follows_arducopter_propeller_directions(ap):
    # motors 1, 2 (right, left) spin CCW in ArduCopter's "+": more thrust yaws right (r > 0)
    gyro = _rates_after(ap, (1700, 1700, 1500, 1500))
    assert gyro[2] > 0.01 and abs(gyro[0]) < 1e-9 and abs(gyro[1]) < 1e-9, gyro
    assert ROTOR_CHANNELS == (2, 0, 3, 1)


def _free_instance() -> int:
    for i in range(40, 120):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", aj.json_port(i)))
            return i
        except OSError:
            continue
        finally:
            s.close()
    pytest.skip("no free 9002 + 10 * I port")


@pytest.mark.system
def test_bad_input_is_dropped_counted_and_survived():
    i = _free_instance()
    a = Airframe("--instance", str(i))
    try:
        assert a.port == 9002 + 10 * i and a.ready["instance"] == str(i)
        ap = ArduPilotPeer(a.port)
        ap.frame(0)
        good = aj.encode_servo_packet(RATE, 1, IDLE)
        bad = [b"", b"garbage", good[:-1], good + b"x", b"\x00" * 40,
               (12345).to_bytes(2, "little") + good[2:],
               aj.encode_servo_packet(RATE, 1, [0] * 32)[:2] + good[2:],  # 32's magic, 40 B
               aj.encode_servo_packet(10, 1, IDLE), aj.encode_servo_packet(65535, 1, IDLE),
               bytes(range(256)) * 4]
        for b in bad:
            ap.send(b)
        assert ap.recv(0.3) is None
        r = ap.frame(1)
        assert r["timestamp"] == pytest.approx(2 * DT, abs=1e-12)
        # a change of frame rate: the step follows it
        r2 = ap.frame(2, rate=200)
        assert r2["timestamp"] == pytest.approx(2 * DT + 1 / 200, abs=1e-12)
        ap.frame(2, rate=200)  # resent
        ap.frame(6, rate=200)  # 3 lost
        ap.close()
        # another ArduPilot from frame 0 (a reconnect): reset
        ap2 = ArduPilotPeer(a.port)
        r3 = ap2.frame(0)
        assert r3["timestamp"] == pytest.approx(DT, abs=1e-12)
        ap2.close()
        counters = a.stop()
    finally:
        a.close()
    assert counters == {"rx_ok": 6, "rx_size": 5, "rx_magic": 3, "rx_rate": 2, "rx_dup": 1,
                        "rx_lost": 3, "rate_changes": 1, "peer_changes": 1, "resets": 1}, \
        counters


@pytest.mark.system
def test_a_taken_port_exits_2_with_the_reason():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        r = subprocess.run([sys.executable, "-m", "ground.cli", "airframe", "--backend",
                            "ardupilot", "--json-port", str(s.getsockname()[1])],
                           cwd=REPO, capture_output=True, text=True, timeout=60)
    finally:
        s.close()
    assert r.returncode == 2 and "quadswarm airframe:" in r.stderr, r.stderr
    assert "ready" not in r.stdout


def test_a_non_finite_state_is_counted_never_sent():
    from sitl.vehicle.ardupilot_backend import ArduPilotAirframe
    from sitl.vehicle.config import AirframeConfig

    af = ArduPilotAirframe(AirframeConfig())
    first = af.on_datagram(aj.encode_servo_packet(RATE, 0, IDLE), ("127.0.0.1", 1))
    assert json.loads(first)["timestamp"] == DT
    af.body.X[0, 3] = math.nan  # as if the state had diverged
    assert af.record() is None and af.counters["tx_nonfinite"] == 1
    assert af.on_datagram(b"junk", ("127.0.0.1", 1)) is None and af.counters["rx_size"] == 1


# -- acceptance: the parameter file's motor geometry, and a hover held ---------------------
PARM = REPO / "docker" / "ardupilot" / "quadswarm-plus.parm"
#: ArduCopter QUAD PLUS (AP_MotorsMatrix.cpp, FRAME_TYPE 0): motor -> (angle deg from the
#: nose, clockwise seen from above; yaw factor: +1 CCW propeller, -1 CW)
ARDUCOPTER_PLUS = {1: (90, +1), 2: (-90, +1), 3: (0, -1), 4: (180, -1)}


def _parm() -> dict[str, float]:
    out = {}
    for line in PARM.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, value = line.split()
            out[name] = float(value)
    return out


def test_the_parameter_file_gives_each_motor_the_torque_arducopter_expects():
    """For every ArduCopter motor: the SERVO channel the parameter file gives it, the rotor
    of ours that channel drives (the backend's map), and that rotor's torque in our (3)
    (sitl.model.dynamics.thrust_and_torque, with the backend's yaw sign), in FRD: the sign
    ArduCopter's mixer expects from a motor at that angle with that propeller direction."""
    from sitl.model.dynamics import thrust_and_torque
    from sitl.vehicle.ardupilot_backend import YAW_SIGN

    p = _parm()
    assert (p["FRAME_CLASS"], p["FRAME_TYPE"]) == (1, 0)  # Quad, Plus
    L, E = 0.2, 0.01
    for motor, (angle, yaw_factor) in ARDUCOPTER_PLUS.items():
        channels = [n for n in range(1, 17) if p.get(f"SERVO{n}_FUNCTION") == 32 + motor]
        assert len(channels) == 1, (motor, channels)  # Motor1..4 = functions 33..36
        rotor = ROTOR_CHANNELS.index(channels[0] - 1)
        f = np.zeros(4)
        f[rotor] = 1.0
        _, tau_flu = thrust_and_torque(f, L, YAW_SIGN * E)
        roll, pitch, yaw = tau_flu[0], -tau_flu[1], -tau_flu[2]  # FLU -> FRD
        # a motor at angle a (from the nose, clockwise) lifts its side: roll ~ -sin a,
        # pitch ~ cos a; a CCW propeller's drag turns the body clockwise: yaw ~ +factor
        a = math.radians(angle)
        for got, want in ((roll, -math.sin(a) * L), (pitch, math.cos(a) * L),
                          (yaw, yaw_factor * E)):
            assert got == pytest.approx(want, abs=1e-12), (motor, rotor + 1, tau_flu)
    # the hover throttle the file states is ours: m g / (4 f_max) of the landed airframe
    from ground.ops.vehicle import airframe_config_from_scenario
    from ground.scenario.loader import load_scenario

    cfg = airframe_config_from_scenario(load_scenario("landed", check=False), 0)
    hover = cfg.mass_kg * cfg.g_m_s2 / (4 * cfg.rotor_thrust_max_n)
    assert p["MOT_THST_HOVER"] == pytest.approx(hover, abs=0.005)
    assert (p["MOT_PWM_MIN"], p["MOT_PWM_MAX"]) == (aj.PWM_MIN_US, aj.PWM_MAX_US)


@pytest.mark.system
def test_an_altitude_loop_climbs_to_2_m_and_holds_within_10_cm_for_10_s(ap):
    """The peer closes a P-D altitude loop on the records (as ArduCopter's would on its
    estimate) with equal motors: the airframe climbs and holds 2 m for 10 s of sim time."""
    target, k, r = 2.0, 0, None
    pos = vel = np.zeros(3)
    heights = []
    for k in range(int(18.0 * RATE)):
        h, vz = -pos[2], -vel[2]
        a = 2.0 * (target - h) - 2.5 * vz  # m/s^2 wanted upwards
        u = min(1.0, max(0.0, (G + a) / 32.0))  # 4 x 4 N on 0.5 kg: 32 m/s^2 at u = 1
        pwm = int(round(1000 + 1000 * u))
        r = ap.frame(k, (pwm,) * 4)
        pos, vel = np.array(r["position"]), np.array(r["velocity"])
        if r["timestamp"] > 8.0:
            heights.append(-pos[2])
    assert r["timestamp"] == pytest.approx(18.0, abs=1e-9)
    err = np.abs(np.array(heights) - target)
    assert len(heights) >= 10 * RATE and err.max() < 0.1, err.max()
    assert abs(r["position"][0]) < 1e-9 and abs(r["position"][1]) < 1e-9  # straight up
