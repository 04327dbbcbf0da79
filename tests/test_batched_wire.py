"""The batched paths of the wire (``protocol.frames``, ``protocol.framing``): many
ODOMETRY messages decoded or made in one pass, each the bytes and bits of the one-message
path (the ground's held telemetry, ``tests/test_held_telemetry.py``; an airframe host's
step)."""

from __future__ import annotations

import math

import numpy as np

from protocol import frames
from protocol import mavlink as pm
from protocol.framing import (
    ODOMETRY_HEAD_DTYPE,
    ODOMETRY_HEAD_SIZE,
    fast_odometry,
    lone_odometry_head,
    odometry_payload,
    odometry_payloads,
)
from protocol.mavlink import M


def _odometry(t_us: int, x0: float = 0.0):
    tel = pm.Telemetry()
    x = np.array([x0, 1.5, 50.0, 0.3, -0.2, 0.1, 0.9, 0.1, -0.2, 0.3, 0.05, -0.04, 0.02])
    return tel.odometry(t_us, tel.convert(x))


def test_the_head_of_a_lone_odometry_is_its_fields():
    mav = M.MAVLink(None, 3, 1)
    for msg in (_odometry(123_456), M.MAVLink_odometry_message(
            8000, 0, 0, 0.0, 1.5, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            [0.0] * 21, [0.0] * 21)):  # the second's zeros trimmed from the payload
        frame = bytes(msg.pack(mav))
        t_us, head = lone_odometry_head(frame)
        o = fast_odometry(frame)
        assert t_us == o.time_usec and len(head) == ODOMETRY_HEAD_SIZE == 60
        rec = np.frombuffer(head, dtype=ODOMETRY_HEAD_DTYPE)[0]
        assert rec["time_usec"] == o.time_usec
        assert rec["f"].astype(float).tolist() == [o.x, o.y, o.z, *o.q, o.vx, o.vy, o.vz,
                                                    o.rollspeed, o.pitchspeed, o.yawspeed]
        bad = bytearray(frame)
        bad[20] ^= 1  # the checksum no longer holds
        assert lone_odometry_head(bytes(bad)) is None
        assert lone_odometry_head(frame + frame) is None  # two frames: the full path
        assert lone_odometry_head(frame, signed=True) is None  # unsigned where signed is due


def test_states_of_many_odometry_messages_are_the_scalar_conversion_bit_for_bit():
    rng = np.random.default_rng(7)
    F = (rng.standard_normal((2000, 13)) * [300, 300, 80, 1, 1, 1, 1, 20, 20, 20, 5, 5, 5])
    F = F.astype(np.float32).astype(np.float64)  # what the wire carries
    F[:5, 3:7] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1], [0.5, 0.5, 0.5, 0.5],
                  [1e-20, 0, 0, 1e-20]]
    out = np.empty_like(F)
    frames.states_from_odometry_rows(F, out)
    ref = np.array([frames.state_from_odometry(f[0:3].tolist(), f[3:7].tolist(),
                                               f[7:10].tolist(), f[10:13].tolist()) for f in F])
    assert np.array_equal(out.view(np.int64), ref.view(np.int64))


def test_odometry_payloads_of_many_states_are_the_one_state_bytes():
    """An airframe host's step: ODOMETRY's fields of all its vehicles in one compiled pass
    and their payloads in one numpy pass, byte for byte odometry_payload(state_to_mavlink);
    a state a float32 cannot hold is left to the one-state path (which refuses it)."""
    rng = np.random.default_rng(3)
    X = rng.standard_normal((3000, 13)) * [300, 300, 80, 20, 20, 20, 1, 1, 1, 1, 5, 5, 5]
    X[0, 0] = 1e39  # beyond float32
    X[1, 3] = math.nan
    X[2, 11] = math.inf
    X[3, 6:10] = [1e-30, 0.0, 0.0, 1e-30]
    F = np.empty_like(X)
    frames.odometry_fields_rows(X, F)
    t = (np.arange(3000) * 4000).tolist()
    got = odometry_payloads(t, F)
    for i in range(len(X)):
        try:
            want = odometry_payload(t[i], frames.state_to_mavlink(X[i].tolist()))
        except OverflowError:
            want = None
        assert got[i] == want, i
    assert got[0] is None and got[1] is not None and got[2] is not None
    one = odometry_payloads(8000, F[5:7])  # one time for all
    assert one == [odometry_payload(8000, frames.state_to_mavlink(X[k].tolist()))
                   for k in (5, 6)]
