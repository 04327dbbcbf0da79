"""Wire conventions: ports and ids, frame conversions, MAVLink helpers, framing, signing keys."""

from __future__ import annotations

import base64
import math

import numpy as np
import pytest

from protocol import frames as fr
from protocol import mavlink as pm
from protocol import ports
from protocol.framing import Frame, Junk, frame_v2, odometry_payload, scan_frames
from protocol.mavlink import M
from protocol.params import PARAM_INDEX, PARAMS
from protocol.signing import (
    SIGNING_KEY_ENV,
    SIGNING_KEY_FILE_ENV,
    SigningKeyError,
    StreamVerifier,
    load_signing_key,
    parse_signing_key,
    signature_fields,
    signing_timestamp,
    verify_signature,
)
from sitl.model.quaternion import R1, euler_from_quat, quat_from_euler

RNG = np.random.default_rng(4)


def _rand_quats(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# ------------------------------------------------------------------------------ ports

def test_px4_ports_for_instances_0_to_9():
    for i in range(10):
        assert ports.offboard_local_port(i) == 14580 + i
        assert ports.offboard_remote_port(i) == 14540 + i
        assert ports.gcs_local_port(i) == 18570 + i
        assert ports.DEFAULT_PORTS.gcs_remote(i) == 14550
        assert ports.system_id(i) == i + 1
    assert ports.AUTOPILOT_COMPONENT_ID == 1


def test_swarm_scheme_is_collision_free_for_a_thousand_instances():
    plan = ports.DEFAULT_PORTS
    assert plan.offboard_remote(10) == 20010 and plan.offboard_local(10) == 25010
    assert plan.offboard_remote(999) == 20999 and plan.offboard_local(999) == 25999
    assert plan.collisions(1000, gcs=True) == []
    # the remote port never reaches QGroundControl's 14550
    assert all(plan.offboard_remote(i) != 14550 for i in range(1000))
    with pytest.raises(ValueError):
        plan.offboard_local(1000)


def test_px4_sharing_would_collide_and_base_port_scheme():
    # what PX4 does above instance 9 (one shared remote port) is what the check catches
    px4_like = ports.PortPlan(px4_max_instance=999, max_instance=999)
    assert px4_like.collisions(20, gcs=True)  # 14540 + 10 == 14550
    plan = ports.PortPlan(base_port=30000)
    assert plan.offboard_remote(0) == 30000 and plan.offboard_local(0) == 35000
    assert plan.offboard_remote(300) == 30300
    assert plan.collisions(500, gcs=False) == []


def test_system_id_range():
    assert ports.system_id(253) == 254
    with pytest.raises(ValueError):
        ports.system_id(254)


# ------------------------------------------------------------------------------ frames

def test_vector_round_trips_and_values():
    v = RNG.normal(size=(20, 3))
    assert np.allclose(fr.ned_to_enu(fr.enu_to_ned(v)), v)
    assert np.allclose(fr.frd_to_flu(fr.flu_to_frd(v)), v)
    assert np.allclose(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])  # E,N,U -> N,E,D
    assert np.allclose(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])


def test_quaternion_conversion_is_the_frame_change_of_the_rotation():
    for q in _rand_quats(50):
        qn = fr.quat_paper_to_ned(q)
        assert math.isclose(np.linalg.norm(qn), 1.0, rel_tol=1e-12)
        expect = fr.T_EARTH @ np.asarray(R1(q)) @ fr.T_BODY
        assert np.allclose(fr.quat_to_matrix(qn), expect, atol=1e-12)
        assert np.allclose(fr.quat_ned_to_paper(qn), q, atol=1e-12)


@pytest.mark.parametrize("euler_deg", [(0, 0, 0), (10, -20, 30), (-35, 15, 170), (5, 60, -90)])
def test_known_attitudes_read_in_ned(euler_deg):
    phi, theta, psi = np.radians(euler_deg)
    q = np.asarray(quat_from_euler(phi, theta, psi))
    roll, pitch, yaw = fr.euler_from_quat_ned(fr.quat_paper_to_ned(q))
    exp = fr.euler_paper_to_ned(phi, theta, psi)
    assert np.allclose([roll, pitch], exp[:2], atol=1e-12)
    assert abs(fr.wrap_pi(yaw - exp[2])) < 1e-12
    # positive paper roll (left side up) is right wing down: positive MAVLink roll too
    assert np.allclose(fr.euler_ned_to_paper(*exp), (phi, theta, fr.wrap_pi(psi)), atol=1e-12)


def test_level_hover_reads_level_nose_east():
    q = np.array([1.0, 0.0, 0.0, 0.0])
    roll, pitch, yaw = fr.euler_from_quat_ned(fr.quat_paper_to_ned(q))
    assert abs(roll) < 1e-15 and abs(pitch) < 1e-15
    assert math.isclose(yaw, math.pi / 2)
    # the body x axis (nose) points East in NED: R[:, 0] = (0, 1, 0)
    assert np.allclose(fr.quat_to_matrix(fr.quat_paper_to_ned(q))[:, 0], [0, 1, 0])
    # and thrust (body up) points up: body FRD z (down) maps to NED down
    assert np.allclose(fr.quat_to_matrix(fr.quat_paper_to_ned(q))[:, 2], [0, 0, 1])


def test_scalar_state_conversion_matches_array_functions_and_round_trips():
    for q in _rand_quats(20):
        x = np.concatenate([RNG.normal(size=6), q, RNG.normal(size=3)])
        pos, qn, vn, vb, w = fr.state_to_mavlink(x.tolist())
        assert np.allclose(pos, fr.enu_to_ned(x[0:3]))
        assert np.allclose(vn, fr.enu_to_ned(x[3:6]))
        assert np.allclose(qn, fr.quat_paper_to_ned(q))
        R = fr.quat_to_matrix(qn)
        assert np.allclose(R @ vb, vn)  # body FRD velocity rotates to NED velocity
        assert np.allclose(w, fr.flu_to_frd(x[10:13]))
        back = fr.state_from_odometry(pos, qn, vb, w)
        assert np.allclose(back, x)
        assert np.allclose(euler_from_quat(back[6:10]), euler_from_quat(q))


# ------------------------------------------------------------------------------ commands

def test_decode_controls_ranges_and_map():
    assert pm.decode_controls([0.5, 0.25, 1.0, 0.0] + [0.0] * 12, 4.0, False) == [2, 1, 4, 0]
    assert pm.decode_controls([-0.5, 0, 0, 0] + [0.0] * 12, 4.0, True) == [-2, 0, 0, 0]
    for bad in (-1.01, 1.01, math.nan, math.inf, -math.inf):
        assert pm.decode_controls([0.5, bad, 0.5, 0.5] + [0.0] * 12, 4.0, True) is None
    assert pm.decode_controls([-0.5, 0, 0, 0] + [0.0] * 12, 4.0, False) is None
    c = [0.0] * 16
    c[4], c[5], c[6], c[7] = 0.1, 0.2, 0.3, 0.4
    c[0] = math.nan  # unmapped channels are not read
    assert pm.decode_controls(c, 10.0, False, (7, 6, 5, 4)) == pytest.approx([4, 3, 2, 1])
    assert pm.parse_motor_map("3,2,1,0") == (3, 2, 1, 0)
    for bad in ("0,1,2", "0,0,1,2", "0,1,2,16"):
        with pytest.raises(ValueError):
            pm.parse_motor_map(bad)


def test_param_table():
    names = [p.name for p in PARAMS]
    assert len(names) == len(set(names))
    assert all(len(n) <= 16 and n.isascii() for n in names)
    for n in ("QS_MASS", "QS_IXX", "QS_IYY", "QS_IZZ", "QS_IXY", "QS_ARM_L", "QS_YAW_E",
              "QS_FMAX", "QS_FMIN", "QS_REVERSIBLE", "QS_MOTOR_TAU", "QS_CTRL_RATE",
              "QS_PHYS_RATE", "QS_FS_TIMEOUT", "QS_FS_ACTION", "QS_RX_BAD"):
        assert n in PARAM_INDEX
    assert not PARAMS[PARAM_INDEX["QS_RX_BAD"]].writable


# ------------------------------------------------------------------------------ framing

def _frame(msg, mav=None):
    mav = mav or M.MAVLink(None, 255, 190)
    return msg.pack(mav)


def test_scan_frames_classifies_junk_and_finds_frames_behind_it():
    mav = M.MAVLink(None, 255, 190)
    good = _frame(mav.heartbeat_encode(6, 8, 0, 0, 0), mav)
    def kinds_of(items):
        return [k.kind if isinstance(k, Junk) else "ok" for k in items]

    assert kinds_of(scan_frames(good)) == ["ok"]
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    out = scan_frames(b"\x01\x02junk" + bytes(bad_crc) + good[:5] + good)
    kinds = kinds_of(out)
    assert kinds[0] == "garbage" and "crc" in kinds and kinds[-1] == "ok"
    assert isinstance(out[-1], Frame) and out[-1].data == good
    assert (out[-1].sysid, out[-1].compid, out[-1].msgid) == (255, 190, 0)
    assert "truncated" in kinds_of(scan_frames(good[:-3]))
    unknown = bytearray(good)
    unknown[7:10] = (0xFF, 0xFF, 0x00)  # message id 65535: not in the dialect
    assert Junk("unknown", 65535) in scan_frames(bytes(unknown))
    assert scan_frames(b"") == []


def test_signature_verification():
    key = bytes(range(32))
    mav = M.MAVLink(None, 255, 190)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp()
    f = _frame(mav.heartbeat_encode(6, 8, 0, 0, 0), mav)
    out = scan_frames(f)
    assert isinstance(out[0], Frame) and out[0].signed is True
    assert verify_signature(key, f)
    assert not verify_signature(bytes(32), f)
    forged = bytearray(f)
    forged[-1] ^= 1
    assert not verify_signature(key, bytes(forged))
    link, ts = signature_fields(f)
    assert link == 0 and abs(ts - signing_timestamp()) < 10 * 1e5


def test_signing_key_loading(tmp_path):
    key = bytes(range(1, 33))
    assert parse_signing_key(key.hex()) == key
    assert parse_signing_key(base64.b64encode(key).decode()) == key
    assert parse_signing_key(key) == key
    f = tmp_path / "k"
    f.write_text(key.hex() + "\n")
    assert load_signing_key(f, environ={}) == key
    assert load_signing_key(None, environ={SIGNING_KEY_FILE_ENV: str(f)}) == key
    assert load_signing_key(None, environ={SIGNING_KEY_ENV: key.hex()}) == key
    assert load_signing_key(None, environ={}) is None
    for bad in ("abc", "00" * 31, base64.b64encode(b"x" * 16).decode()):
        with pytest.raises(SigningKeyError):
            parse_signing_key(bad)


# ------------------------------------------------------------------------------ telemetry

def test_telemetry_units():
    tel = pm.Telemetry((47.0, 8.0, 500.0))
    q = np.asarray(quat_from_euler(0.0, 0.0, 0.0))
    x = [100.0, 200.0, 30.0, 1.0, 2.0, 3.0, *q, 0.1, 0.2, 0.3]  # E 100, N 200, U 30
    conv = tel.convert(x)
    g = tel.global_position_int(1_234_567, conv)
    assert g.time_boot_ms == 1234
    assert g.relative_alt == 30000 and g.alt == 530000
    assert g.lat == round((47.0 + 200.0 / (math.pi / 180 * pm.EARTH_RADIUS_M)) * 1e7)
    assert g.lon > 80000000 and (g.vx, g.vy, g.vz) == (200, 100, -300)
    assert g.hdg == 9000  # nose East
    o = tel.odometry(4000, conv)
    assert (o.frame_id, o.child_frame_id) == (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD)
    assert (o.x, o.y, o.z) == (200.0, 100.0, -30.0)
    # body FRD velocity of a nose-East aircraft: forward = East speed, right = -North...
    assert np.allclose((o.vx, o.vy, o.vz), (1.0, -2.0, -3.0))
    imu = tel.highres_imu(0, conv, (0.0, 0.0, 9.81))
    assert math.isclose(imu.zacc, -9.81) and imu.xacc == 0.0
    # an extreme state does not overflow the integer fields
    wild = list(x)
    wild[3] = 1e9
    wild[2] = math.nan
    tel.global_position_int(0, tel.convert(wild)).pack(M.MAVLink(None, 1, 1))
    hb = pm.heartbeat(True, M.MAV_STATE_ACTIVE)
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.parametrize("signed", [False, True])
def test_fast_odometry_frame_is_byte_identical_to_pymavlink(signed):
    tel = pm.Telemetry()
    x = [1.5, -2.0, 7.25, 0.1, 0.2, -0.3, *_rand_quats(1)[0], 0.01, -0.02, 0.03]
    conv = tel.convert(x)
    a, b = M.MAVLink(None, 3, 1), M.MAVLink(None, 3, 1)
    for m in (a, b):
        m.seq = 77
        if signed:
            m.signing.secret_key = bytes(range(32))
            m.signing.sign_outgoing = True
            m.signing.link_id = 2
            m.signing.timestamp = 123456789
    ref = tel.odometry(4000, conv).pack(a)
    fast = frame_v2(b, M.MAVLINK_MSG_ID_ODOMETRY, M.MAVLink_odometry_message.crc_extra,
                       odometry_payload(4000, conv))
    assert fast == ref and b.signing.timestamp == a.signing.timestamp


def test_stream_verifier_checks_the_hash_before_the_timestamp():
    key = bytes(range(32))
    mav = M.MAVLink(None, 1, 1)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp()
    genuine = _frame(mav.heartbeat_encode(6, 8, 0, 0, 0), mav)
    v = StreamVerifier(key)
    # a forgery a year ahead, with a wrong hash, must not move the stream's timestamp
    forged = bytearray(genuine)
    forged[-12:-6] = (signing_timestamp() + 365 * 86400 * 100_000).to_bytes(6, "little")
    assert v.check(bytes(forged), True, 1, 1) == "badsig"
    assert v.check(genuine, True, 1, 1) is None
    assert v.check(genuine, True, 1, 1) == "replay"
    assert v.check(genuine[:-13], False, 1, 1) == "unsigned"
    newer = _frame(mav.heartbeat_encode(6, 8, 0, 0, 0), mav)
    assert v.check(newer, True, 1, 1) is None


def test_integer_parameters_are_encoded_bytewise_as_px4_does():
    """MAVSDK, QGroundControl and MAVProxy read a PX4 vehicle's INT32 parameters from the
    float's bytes: ours are encoded so (and large counters stay exact)."""
    import struct

    from protocol.params import PARAM_BY_NAME

    p = PARAM_BY_NAME["QS_LOCKSTEP"]
    for v in (0, 1, 7, 2**24 + 1, 2**31 - 1, -5):
        raw = p.encode(v)
        assert struct.unpack("<i", struct.pack("<f", raw))[0] == v  # the tools' reading
        assert p.decode(raw) == v
    real = PARAM_BY_NAME["QS_MASS"]
    assert real.encode(0.5) == 0.5 and real.decode(0.5) == 0.5
    assert math.isnan(p.decode(math.inf))


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("msg", [
    M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),  # trailing zeros
    M.MAVLink_hil_actuator_controls_message(4000, [0.0] * 16, 0, 0),  # all zeros but time
    M.MAVLink_hil_actuator_controls_message(2**40, [0.5, -1.0] * 8, 128, 1),
    M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
    M.MAVLink_param_value_message(b"QS_MASS", 1.5, 9, 100, 3),
], ids=["heartbeat", "hil-zeros", "hil", "command", "param"])
def test_frame_v2_is_pymavlinks_pack_byte_for_byte(msg, signed):
    """Our frame encoder (the per-step messages of both ends) against pymavlink's pack: any
    payload (trailing zeros truncated down to one byte), any sequence number, signing with
    a timestamp beyond 32 bits; the signing timestamp advances alike."""
    for seq in (0, 200, 255):
        a, b = M.MAVLink(None, 3, 1), M.MAVLink(None, 3, 1)
        for m in (a, b):
            m.seq = seq
            if signed:
                m.signing.secret_key = bytes(range(32))
                m.signing.sign_outgoing = True
                m.signing.link_id = 7
                m.signing.timestamp = 2**40 + 12345
        ref = msg.pack(a)
        (frame,) = scan_frames(ref)
        full = frame.payload + bytes(type(msg).unpacker.size - len(frame.payload))
        assert frame_v2(b, frame.msgid, type(msg).crc_extra, full) == ref
        assert b.signing.timestamp == a.signing.timestamp
