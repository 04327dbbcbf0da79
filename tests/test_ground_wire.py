"""The ground side's fast MAVLink paths are byte-for-byte pymavlink's."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import frames
from protocol import mavlink as pm
from protocol.framing import (
    HIL_ACTUATOR_CONTROLS,
    fast_hil_actuator_controls,
    fast_odometry,
    frame_v2,
    hil_actuator_controls_payload,
    odometry_of_frame,
    scan_frames,
)
from protocol.link import MavlinkLink, udp_socket
from protocol.mavlink import M
from protocol.signing import signing_timestamp


def hil_frame(mav, time_usec, controls, mode, flags) -> bytes:
    """A HIL_ACTUATOR_CONTROLS frame of our framing; takes one sequence number of ``mav``."""
    frame = frame_v2(mav, *HIL_ACTUATOR_CONTROLS,
                     hil_actuator_controls_payload(time_usec, controls, mode, flags))
    mav.seq = (mav.seq + 1) % 256
    return frame



def _mav(sysid=1, comp=1, key=None):
    m = M.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    if key:
        m.signing.secret_key = key
        m.signing.sign_outgoing = True
        m.signing.link_id = 3
        m.signing.timestamp = 12345
    return m


def test_fast_odometry_decodes_what_pymavlink_decodes():
    x = np.array([3.0, -4.0, 50.0, 0.5, -0.2, 0.1, 0.9, 0.1, -0.3, 0.0, 0.01, -0.02, 0.3])
    x[6:10] /= np.linalg.norm(x[6:10])
    tel = pm.Telemetry()
    msg = tel.odometry(123456789, tel.convert(x))
    frame = msg.pack(_mav(sysid=4))
    o = fast_odometry(frame)
    ref = _mav(255, 190).parse_buffer(frame)[0]
    assert o is not None and o.sysid == 4 and o.time_usec == ref.time_usec == 123456789
    for f in ("x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed"):
        assert getattr(o, f) == getattr(ref, f)
    assert list(o.q) == list(ref.q)
    back = frames.state_from_odometry((o.x, o.y, o.z), o.q, (o.vx, o.vy, o.vz),
                                      (o.rollspeed, o.pitchspeed, o.yawspeed))
    np.testing.assert_allclose(back, x, atol=1e-5)  # float32 on the wire


def test_a_signed_odometry_is_decoded_without_pymavlink_once_verified():
    """Signed links (the default of quadswarm run) take the ODOMETRY fast path too, after
    the signature check; fields equal pymavlink's; a bad signature never gets there."""
    key = bytes(range(32))
    x = np.array([3.0, -4.0, 50.0, 0.5, -0.2, 0.1, 0.9, 0.1, -0.3, 0.0, 0.01, -0.02, 0.3])
    x[6:10] /= np.linalg.norm(x[6:10])
    tel = pm.Telemetry()
    mav = _mav(sysid=4, key=key)
    mav.signing.timestamp = signing_timestamp()  # a new stream must be recent
    data = tel.odometry(987654321, tel.convert(x)).pack(mav)
    ref = _mav(255, 190).parse_buffer(data)[0]
    link = MavlinkLink(udp_socket("127.0.0.1", 0), 255, 190, key=key)
    try:
        (frame,) = list(link.frames(data))
        o = odometry_of_frame(frame)
        assert o is not None and o.sysid == 4 and o.time_usec == ref.time_usec
        for f in ("x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed"):
            assert getattr(o, f) == getattr(ref, f)
        assert list(o.q) == list(ref.q)
        forged = data[:-1] + bytes([data[-1] ^ 1])
        assert list(link.frames(forged)) == []  # refused before any decoding
    finally:
        link.close()
    hb = M.MAVLink_heartbeat_message(2, 0, 0, 0, 3, 3).pack(_mav())
    assert odometry_of_frame(next(iter(scan_frames(hb)))) is None


@pytest.mark.parametrize("mutate", [
    lambda b: b[:-1],
    lambda b: b[:20] + bytes([b[20] ^ 0xFF]) + b[21:],
    lambda b: b + b"\x00",
])
def test_fast_odometry_refuses_anything_else(mutate):
    tel = pm.Telemetry()
    x = np.zeros(13)
    x[6] = 1.0
    frame = tel.odometry(1, tel.convert(x)).pack(_mav())
    assert fast_odometry(mutate(frame)) is None
    hb = M.MAVLink_heartbeat_message(2, 0, 0, 0, 3, 3).pack(_mav())
    assert fast_odometry(hb) is None


@pytest.mark.parametrize("controls", [[0.25, 0.5, 0.75, 1.0], [0.0] * 4, [-1.0, 0.0, 0.3, 0.0]])
def test_fast_actuator_decode_is_what_pymavlink_decodes(controls):
    """The airframe's per-step fast path reads what the full parser reads, and refuses
    anything else (the full path then counts it)."""
    mav = _mav(255, 190)
    frame = hil_frame(mav, 123456, controls, pm.MODE_ARMED,
                                           pm.FLAG_LOCKSTEP)
    t = fast_hil_actuator_controls(frame)
    m = _mav(1, 1).parse_char(bytearray(frame))
    assert t == (m.time_usec, m.flags, *m.controls, m.mode)
    for bad in (frame[:-1], frame + b"\x00", frame[:14] + bytes([frame[14] ^ 1]) + frame[15:],
                hil_frame(_mav(255, 190, bytes(range(32))), 1, controls,
                                               0, 0),
                M.MAVLink_heartbeat_message(2, 0, 0, 0, 3, 3).pack(_mav())):
        assert fast_hil_actuator_controls(bad) is None


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_fast_actuator_frame_is_pymavlink_pack(key):
    a, b = _mav(255, 190, key), _mav(255, 190, key)
    ctl = [0.25, 0.5, 0.75, 1.0]
    for t in (0, 4000, 8000):
        fast = hil_frame(a, t, ctl, pm.MODE_ARMED, pm.FLAG_LOCKSTEP)
        ref = M.MAVLink_hil_actuator_controls_message(t, ctl + [0.0] * 12, pm.MODE_ARMED,
                                                      pm.FLAG_LOCKSTEP).pack(b)
        b.seq = (b.seq + 1) % 256  # as pymavlink's send() does after pack()
        assert fast == ref
    assert a.seq == 3


def test_buffered_run_statistics_equal_a_direct_computation():
    """The ground folds its per-step statistics in every few hundred steps: the result is
    the one of taking every step at once, also across a neighbour-set change."""
    import math

    from ground.sim.metrics import FIVE_DEG, RunStats

    rng = np.random.default_rng(3)
    n, steps = 3, 700
    st = RunStats(n)
    t = np.arange(steps) * 0.004
    X = rng.normal(size=(steps, n, 13))
    ROT = rng.uniform(0, 4, size=(steps, n, 4))
    SAT = (rng.uniform(size=(steps, n)) < 0.01).astype(int)
    GUARD = (rng.uniform(size=(steps, n)) < 0.02).astype(float)
    ATT = np.linspace(0.5, 0.0, steps)[:, None] + rng.uniform(0, 0.01, size=(steps, n))
    NB = rng.normal(scale=20, size=(steps, 4, 3))
    use_a = np.array([[False, True, True, True], [True, False, True, True],
                      [True, True, False, True]])
    use_b = use_a.copy()
    use_b[:, 3] = False  # aircraft 4 dropped half way
    ids = np.array([1, 2, 3, 4])
    for k in range(steps):
        use = use_a if k < 400 else use_b
        st.push((0, 1, 2), [1, 2, 3], t[k], X[k], ROT[k], SAT[k], GUARD[k], ATT[k], NB[k],
                use, ids)
    st.flush()
    np.testing.assert_array_equal(st.sat_steps, SAT.sum(axis=0))
    np.testing.assert_array_equal(st.guard_steps, (GUARD > 0).sum(axis=0))
    np.testing.assert_allclose(st.max_rate, np.linalg.norm(X[:, :, 10:13], axis=2).max(0))
    for i in range(n):
        hit = np.flatnonzero(SAT[:, i])
        assert st.sat_last[i] == (t[hit[-1]] if len(hit) else -math.inf)
        assert st.under5[i] == t[np.flatnonzero(ATT[:, i] < FIVE_DEG)[0]]
    assert (st.rot_min, st.rot_max) == (ROT.min(), ROT.max())
    best = (math.inf,)
    for k in range(steps):
        use = use_a if k < 400 else use_b
        for i in range(n):
            for j in np.flatnonzero(use[i]):
                d = float(np.linalg.norm(NB[k, j] - X[k, i, 0:3]))
                if d < best[0]:
                    best = (d, i + 1, int(ids[j]), float(t[k]))
    assert st.seen[1:] == best[1:]
    assert st.seen[0] == pytest.approx(best[0], rel=1e-12)


@pytest.mark.parametrize("kind", ["odometry", "hil"])
def test_signed_datagram_fast_paths_take_one_signed_frame_only(kind):
    """The signed fast paths (ground: ODOMETRY, airframe: HIL_ACTUATOR_CONTROLS) decode a
    datagram that is exactly one signed frame with a valid checksum, the same fields as
    pymavlink, and refuse unsigned frames, truncations, extra bytes and bad checksums (the
    full path then counts them). The signature is the caller's to check: a datagram with a
    forged signature decodes here and is refused by the link's verifier."""
    key = bytes(range(32))
    mav = _mav(sysid=4, key=key)
    mav.signing.timestamp = signing_timestamp()
    if kind == "odometry":
        tel = pm.Telemetry()
        x = np.array([3.0, -4.0, 50.0, 0.5, -0.2, 0.1, 0.9, 0.1, -0.3, 0.0, 0.01, -0.02, 0.3])
        x[6:10] /= np.linalg.norm(x[6:10])
        data = tel.odometry(987654321, tel.convert(x)).pack(mav)
        fast = fast_odometry
        unsigned = tel.odometry(987654321, tel.convert(x)).pack(_mav(sysid=4))
    else:
        data = hil_frame(mav, 123456, [0.25, 0.5, 0.75, 1.0], pm.MODE_ARMED, pm.FLAG_LOCKSTEP)
        fast = fast_hil_actuator_controls
        unsigned = hil_frame(_mav(sysid=4), 123456, [0.25, 0.5, 0.75, 1.0], pm.MODE_ARMED,
                             pm.FLAG_LOCKSTEP)
    got = fast(data, True)
    ref = _mav(255, 190).parse_buffer(data)[0]
    if kind == "odometry":
        assert got.time_usec == ref.time_usec and list(got.q) == list(ref.q)
        assert (got.x, got.vy, got.yawspeed) == (ref.x, ref.vy, ref.yawspeed)
    else:
        assert got[0] == ref.time_usec and list(got[2:6]) == list(ref.controls[:4])
    assert fast(data) is None  # a signed frame is not an unsigned one
    assert fast(unsigned, True) is None  # nor the other way round
    assert fast(data[:-1], True) is None
    assert fast(data + b"\x00", True) is None
    assert fast(data[:12] + bytes([data[12] ^ 0xFF]) + data[13:], True) is None  # checksum
    link = MavlinkLink(udp_socket("127.0.0.1", 0), 255, 190, key=key)
    try:
        forged = data[:-1] + bytes([data[-1] ^ 1])
        assert fast(forged, True) is not None  # the checksum does not cover the signature
        assert link.verifier.check(forged, True, forged[5], forged[6]) == "badsig"
        assert link.verifier.check(data, True, data[5], data[6]) is None
        assert link.verifier.check(data, True, data[5], data[6]) == "replay"
    finally:
        link.close()
