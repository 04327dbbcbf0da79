"""The ground side's fast MAVLink paths are byte-for-byte pymavlink's."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import frames
from protocol import mavlink as pm
from protocol.mavlink import M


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
    o = pm.fast_odometry(frame)
    ref = _mav(255, 190).parse_buffer(frame)[0]
    assert o is not None and o.sysid == 4 and o.time_usec == ref.time_usec == 123456789
    for f in ("x", "y", "z", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed"):
        assert getattr(o, f) == getattr(ref, f)
    assert list(o.q) == list(ref.q)
    back = frames.state_from_odometry((o.x, o.y, o.z), o.q, (o.vx, o.vy, o.vz),
                                      (o.rollspeed, o.pitchspeed, o.yawspeed))
    np.testing.assert_allclose(back, x, atol=1e-5)  # float32 on the wire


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
    assert pm.fast_odometry(mutate(frame)) is None
    hb = M.MAVLink_heartbeat_message(2, 0, 0, 0, 3, 3).pack(_mav())
    assert pm.fast_odometry(hb) is None


@pytest.mark.parametrize("key", [None, bytes(range(32))])
def test_fast_actuator_frame_is_pymavlink_pack(key):
    a, b = _mav(255, 190, key), _mav(255, 190, key)
    ctl = [0.25, 0.5, 0.75, 1.0]
    for t in (0, 4000, 8000):
        fast = pm.hil_actuator_controls_frame(a, t, ctl, pm.MODE_ARMED, pm.FLAG_LOCKSTEP)
        ref = M.MAVLink_hil_actuator_controls_message(t, ctl + [0.0] * 12, pm.MODE_ARMED,
                                                      pm.FLAG_LOCKSTEP).pack(b)
        b.seq = (b.seq + 1) % 256  # as pymavlink's send() does after pack()
        assert fast == ref
    assert a.seq == 3
