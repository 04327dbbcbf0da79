"""Bad input and MAVLink 2 signing, against real airframe processes (and one in-process)."""

from __future__ import annotations

import math
import os
import random
import socket
import struct

import numpy as np
import pytest

from protocol.mavlink import M
from protocol.params import PARAMS, RX_DROP_COUNTERS
from protocol.signing import signing_timestamp
from sitl.pytest_plugin import MavClient, payload, step_messages
from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.vehicle import Airframe

G, MASS, FMAX = 9.81, 0.5, 4.0
HOVER_C = 0.25 * MASS * G / FMAX
DT_US = 4000


def _controls(n: int, seed: int = 3) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    return [np.clip(HOVER_C + 0.02 * rng.standard_normal(4), 0, 1).tolist() for _ in range(n)]


def _recrc(frame: bytearray) -> bytearray:
    """Recompute the checksum of an (unsigned or signed) MAVLink 2 frame in place."""
    plen = frame[1]
    extra = M.mavlink_map[frame[7] | frame[8] << 8 | frame[9] << 16].crc_extra
    c = M.x25crc(bytes(frame[1:10 + plen]))
    c.accumulate(bytes((extra,)))
    frame[10 + plen:12 + plen] = struct.pack("<H", c.crc)
    return frame


#: PARAM_SETs every vehicle must refuse: NaN, inf, out of range, unstable
_BAD_PARAMS = [(n, v) for n in (b"QS_MASS", b"QS_FMAX", b"QS_IXX")
               for v in (math.nan, math.inf, -1.0, 0.0)] + [
    (b"QS_MOTOR_TAU", 1e-5), (b"QS_ARM_L", 1e30), (b"QS_YAW_E", -1e30),
    (b"QS_FS_TIMEOUT", 1e30), (b"QS_RESEND_MS", 1e9), (b"QS_PHYS_RATE", 1e9),
    (b"QS_CTRL_RATE", 1e9), (b"QS_IMU_ACC_STD", 1e30), (b"QS_IXY", 1e30)]


class Junk:
    """Generator of malformed or unwelcome datagrams for the airframe at step time ``t``."""

    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)
        self.mav = M.MAVLink(None, 66, 1)

    def valid(self, t: int) -> bytes:
        r, m = self.r, self.mav
        k = r.randrange(8)
        c = [r.random() for _ in range(16)]
        if k == 0:  # a command for a past or future step (well formed, not applicable)
            other = t + r.choice([-2, -1, 1, 3]) * DT_US
            msg = m.hil_actuator_controls_encode(other if other >= 0 else t + DT_US, c, 128, 1)
        elif k == 1:  # NaN / inf / out-of-range controls for the current step
            c[r.randrange(4)] = r.choice([math.nan, math.inf, -math.inf, 1.5, -1.5, 1e30])
            msg = m.hil_actuator_controls_encode(t, c, 128, 1)
        elif k == 2:  # commands and parameters for another system
            msg = r.choice([
                m.command_long_encode(99, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),
                m.command_long_encode(1, 77, 400, 0, 0, 0, 0, 0, 0, 0, 0),
                m.param_set_encode(42, 1, b"QS_MASS", 5.0, 9)])
        elif k == 3:  # bad parameter values (with issue 15's finding 5: each broke a vehicle)
            name, value = r.choice(_BAD_PARAMS)
            msg = m.param_set_encode(1, 1, name, value, 9)
        elif k == 4:
            msg = m.param_set_encode(1, 1, b"QS_RX_BAD", 0.0, 6)  # read-only
        elif k == 5:
            msg = m.command_long_encode(1, 1, 400, 0, math.nan, 0, 0, 0, 0, 0, 0)
        elif k == 6:  # offboard setpoints that must not be flown: bad values, a past step,
            # another target; modes, commands and FTP for another system
            bad = r.choice([math.nan, math.inf, -0.5, 1.5])  # no thrust
            nan = r.choice([math.nan, math.inf, -math.inf])  # no value at all
            ms = t // 1000
            msg = r.choice([
                m.set_attitude_target_encode(ms, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, bad),
                m.set_attitude_target_encode(ms, 1, 1, 7, [1e-5, 0, 0, 0], 0, 0, 0, 0.3),
                m.set_attitude_target_encode(ms, 1, 1, 3, [1, 0, 0, 0], 0, 0, nan, 0.3),
                m.set_attitude_target_encode(max(0, ms - 4), 1, 1, 7, [1, 0, 0, 0], 0, 0, 0,
                                             0.3) if ms >= 4 else
                m.set_attitude_target_encode(ms + 4, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.3),
                m.set_attitude_target_encode(ms, 9, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.3),
                m.set_position_target_local_ned_encode(ms, 1, 1, 1, 0, nan, 0, -10, 0, 0, 0,
                                                       0, 0, 0, 0, 0),
                m.set_position_target_local_ned_encode(ms, 1, 1, 1, 512, 0, 0, -10, 0, 0, 0,
                                                       0, 0, 0, 0, 0),
                m.set_mode_encode(9, 1, 4 << 16 | 6 << 24),
                m.command_int_encode(9, 1, 0, 176, 0, 0, 1, 4, 6, 0, 0, 0, 0),
                m.command_int_encode(1, 1, 0, 176, 0, 0, nan, 4, 6, 0, 0, 0, 0),
                m.file_transfer_protocol_encode(0, 9, 1, [0] * 251)])
        else:
            msg = m.heartbeat_encode(6, 8, 0, 0, 0, 3)
        buf = msg.pack(m)
        m.seq = (m.seq + 1) & 0xFF
        return buf

    def datagram(self, t: int) -> bytes:
        r = self.r
        k = r.randrange(8)
        if k == 0:
            return r.randbytes(r.randrange(1, 300))
        if k == 1:
            return bytes([r.choice([0xFD, 0xFE])]) + r.randbytes(r.randrange(0, 300))
        if k == 2:  # one flipped bit: bad CRC (or a broken header)
            f = bytearray(self.valid(t))
            i = r.randrange(1, len(f))
            f[i] ^= 1 << r.randrange(8)
            return bytes(f)
        if k == 3:  # truncated
            f = self.valid(t)
            return f[:r.randrange(1, len(f))]
        if k == 4:  # an unknown message id with a plausible frame
            plen = r.randrange(0, 40)
            return bytes([0xFD, plen, 0, 0, r.randrange(256), 66, 1, 0x39, 0x30, 0]) + \
                r.randbytes(plen + 2)
        if k == 5:  # several things in one datagram
            return b"".join(self.datagram(t) for _ in range(r.randrange(2, 4)))
        if k == 6:  # incompatibility flags we do not know
            f = bytearray(self.valid(t))
            f[2] = 0x80
            return bytes(f)
        return self.valid(t)


def test_in_process_fuzz_never_raises_and_never_moves_the_state():
    """Feed tens of thousands of junk datagrams straight into the datagram handler."""
    af = Airframe(AirframeConfig(bind_host="127.0.0.1", local_port=0, remote_port=None))
    af.open()
    try:
        link = af.links[0]
        x0 = af.body.X.copy()
        params0 = {p.name: af.params.get(p.name) for p in PARAMS if p.writable}
        junk = Junk(11)
        for i in range(20000):
            af.on_datagram(link, junk.datagram(0), ("127.0.0.1", 9))
            if i % 1000 == 0:
                af.on_datagram(link, os.urandom(1500), ("127.0.0.1", 9))
        assert np.array_equal(af.body.X, x0) and af.k == 0 and not af.armed
        assert {p.name: af.params.get(p.name) for p in PARAMS if p.writable} == params0
        c = af.counters
        for name in ("QS_RX_GARBAGE", "QS_RX_TRUNC", "QS_RX_CRC", "QS_RX_UNKNOWN",
                     "QS_RX_TARGET", "QS_RX_RANGE", "QS_RX_STALE"):
            assert c[name] > 0, name
        assert c["QS_RX_BAD"] == sum(c[n] for n in RX_DROP_COUNTERS)
    finally:
        af.close()


def test_fuzzing_the_port_keeps_telemetry_flowing_and_the_state_unchanged(airframe_factory):
    clean = airframe_factory()
    fuzzed = airframe_factory("--report-s", "0.5")
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    attacker.bind(("127.0.0.1", 0))
    junk = Junk(5)
    controls = _controls(300)
    try:
        for a in (clean, fuzzed):
            assert a.client.arm().result == M.MAV_RESULT_ACCEPTED
            a.client.log.clear()
        oc = clean.client.odometry(0)
        of = fuzzed.client.odometry(0)
        for k in range(300):
            t = k * DT_US
            for _ in range(3):
                d = junk.datagram(t)
                attacker.sendto(d, fuzzed.addr)
                if k % 7 == 0:
                    fuzzed.client.send_raw(junk.datagram(t))  # junk from the genuine peer too
            clean.client.actuators(t, controls[k])
            fuzzed.client.actuators(t, controls[k])
            oc = clean.client.odometry(t + DT_US)
            of = fuzzed.client.odometry(t + DT_US)
            assert all(math.isfinite(v) for v in (*of.q, of.x, of.y, of.z, of.vx, of.vy, of.vz))
        sc = [payload(m) for m in step_messages(clean.client.log)]
        sf = [payload(m) for m in step_messages(fuzzed.client.log)]
        assert len(sc) > 600 and sf == sc  # the junk changed nothing
        assert of.time_usec == oc.time_usec == 300 * DT_US
        txt = fuzzed.client.wait("STATUSTEXT", 2.0, lambda m: "rx dropped" in m.text, past=True)
        assert txt.severity == M.MAV_SEVERITY_WARNING
        p = fuzzed.client.params()
        for name in ("QS_RX_GARBAGE", "QS_RX_TRUNC", "QS_RX_CRC", "QS_RX_UNKNOWN",
                     "QS_RX_TARGET", "QS_RX_RANGE", "QS_RX_STALE"):
            assert p[name] > 0, name
        assert p["QS_RX_BAD"] == sum(p[n] for n in RX_DROP_COUNTERS)
        assert p["QS_MASS"] == pytest.approx(MASS) and p["QS_STEP"] == 300
        sys_status = fuzzed.client.wait("SYS_STATUS", 2.0)
        assert sys_status.errors_comm > 0
        assert fuzzed.proc.poll() is None
        assert clean.client.params()["QS_RX_BAD"] == 0
    finally:
        attacker.close()


# ------------------------------------------------------------------ signing

def _signed_client(sock_target, key, link_id=0, sysid=255):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return MavClient(s, sock_target, sysid=sysid, key=key, link_id=link_id)


def test_signing_accepts_only_genuine_signed_frames(airframe_factory, tmp_path):
    key = os.urandom(32)
    kf = tmp_path / "key"
    kf.write_text(key.hex())
    a = airframe_factory("--signing-key-file", str(kf), client_key=key)
    c = a.client
    hb = c.wait("HEARTBEAT")
    assert hb.get_signed() and c.rejected == 0  # telemetry is signed with the key
    assert c.param_get("QS_SIGNING") == 1.0

    unsigned = _signed_client(a.addr, None)
    wrong = _signed_client(a.addr, os.urandom(32))
    others = (unsigned, wrong)
    try:
        unsigned.send(unsigned.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        wrong.send(wrong.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        for o in others:
            with pytest.raises(TimeoutError):
                o.wait("COMMAND_ACK", 0.3)  # not answered, not even added as a peer
        # a forgery of the genuine stream: same link/system/component, timestamp far ahead,
        # payload changed after signing -> must not poison the stream's replay state
        forged = bytearray(c.pack(c.mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
        forged[-12:-6] = (signing_timestamp() + 10**9).to_bytes(6, "little")
        a.client.send_raw(bytes(forged))
        tampered = bytearray(c.pack(c.mav.param_set_encode(1, 1, b"QS_MASS", 9.0, 9)))
        tampered[10] ^= 0x40
        a.client.send_raw(bytes(_recrc(tampered)))
        hb = c.wait("HEARTBEAT", 2.0)
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert c.param_get("QS_MASS") == pytest.approx(MASS)

        # the genuine signed stream goes on undisturbed
        assert c.arm().result == M.MAV_RESULT_ACCEPTED
        controls = _controls(60)
        o = c.odometry(0)
        for k in range(60):
            t = k * DT_US
            buf = c.actuators(t, controls[k])
            if k % 10 == 5:
                c.send_raw(buf)  # replay of a genuine frame
                unsigned.actuators(t, [1.0] * 4)  # unsigned command for the current step
                wrong.actuators(t, [1.0] * 4)
            o = c.odometry(t + DT_US)
        assert o.time_usec == 60 * DT_US
        disarm = c.pack(c.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
        a.client.send_raw(disarm)
        c.wait("COMMAND_ACK")
        a.client.send_raw(disarm)  # replayed: dropped
        p = c.params()
        assert p["QS_RX_REPLAY"] == 7 and p["QS_RX_BADSIG"] == 2 + 6 + 1
        assert p["QS_RX_UNSIGNED"] == 1 + 6 and p["QS_STEP"] == 60
        assert all(m.get_signed() for m in c.log) and c.rejected == 0
    finally:
        for o in others:
            o.close()


def test_signing_key_from_environment(airframe_factory):
    key = os.urandom(32)
    a = airframe_factory(key=key)  # QUADSWARM_SIGNING_KEY=<hex>
    assert a.ready["signing"] == "1"
    assert a.client.wait("HEARTBEAT").get_signed()
    assert a.client.arm().result == M.MAV_RESULT_ACCEPTED
    other = _signed_client(None, os.urandom(32))
    try:
        # telemetry signed with another key does not verify at a client holding this one
        raw = a.client.sock.recv(65535)
        assert other.decode(raw) == [] and other.rejected > 0
    finally:
        other.close()
