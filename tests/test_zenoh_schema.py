"""The documented Zenoh key space and the version-1 state payload."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from protocol.zenoh_schema import (
    PAYLOAD_SIZE,
    PayloadError,
    StateSample,
    aircraft_id_of,
    alive_key,
    decode_fields,
    encode_state,
    split_records,
    state_key,
    state_records,
    status_key,
)


def _sample(order=3):
    return StateSample(aircraft_id=4, sequence=12345, time_s=49.38, position_m=np.array(
        [1.0, -2.0, 50.0]), velocity_m_s=np.array([0.1, 0.2, -0.3]), quaternion=np.array(
        [0.9, 0.1, -0.3, np.sqrt(1 - 0.81 - 0.01 - 0.09)]), body_rate_rad_s=np.array(
        [0.01, -0.02, 0.03]), acceleration_m_s2=np.array([1.0, 2.0, 3.0]),
        jerk_m_s3=np.array([-1.0, 0.5, 0.25]), order=order, flags=1)


def test_round_trip_is_exact():
    s = _sample()
    t = StateSample.decode(s.encode())
    assert (t.aircraft_id, t.sequence, t.time_s, t.order, t.flags) == (4, 12345, 49.38, 3, 1)
    for name in ("position_m", "velocity_m_s", "quaternion", "body_rate_rad_s",
                 "acceleration_m_s2", "jerk_m_s3"):
        np.testing.assert_array_equal(getattr(t, name), getattr(s, name))


def test_layout_is_the_documented_one():
    b = _sample().encode()
    assert len(b) == PAYLOAD_SIZE == 180
    v = struct.unpack("<4sHBBIQd19d", b)
    assert v[0] == b"QSWS" and v[1] == 1 and v[4] == 4 and v[5] == 12345
    assert v[7:10] == (1.0, -2.0, 50.0)  # position first
    assert v[23:26] == (0.01, -0.02, 0.03)  # body rates last


@pytest.mark.parametrize("mutate", [
    lambda b: b[:-1],
    lambda b: b"XXXX" + b[4:],
    lambda b: b[:4] + struct.pack("<H", 2) + b[6:],
    lambda b: b[:6] + bytes([7]) + b[7:],
    lambda b: b[:28] + struct.pack("<d", float("nan")) + b[36:],
])
def test_bad_payloads_are_refused(mutate):
    with pytest.raises(PayloadError):
        StateSample.decode(mutate(_sample().encode()))


def test_nan_acceleration_is_fine_when_not_claimed():
    s = _sample(order=1)
    s.acceleration_m_s2 = np.full(3, np.nan)
    s.jerk_m_s3 = np.full(3, np.nan)
    assert StateSample.decode(s.encode()).order == 1


def test_decode_fields_are_the_payload_numbers():
    """The ground's lockstep path takes the fields without building a sample."""
    s = _sample(order=2)
    aid, seq, order, flags, t, floats = decode_fields(s.encode())
    assert (aid, seq, order, flags, t) == (4, 12345, 2, 1, 49.38)
    assert floats == struct.unpack("<4sHBBIQd19d", s.encode())[7:]


def test_keys():
    assert state_key("demo", 3) == "quadswarm/demo/aircraft/3/state"
    assert alive_key("demo", 3) == "quadswarm/demo/aircraft/3/alive"
    assert status_key("demo") == "quadswarm/demo/status"
    assert aircraft_id_of("quadswarm/demo/aircraft/17/state") == 17
    with pytest.raises(PayloadError):
        aircraft_id_of("quadswarm/demo/status")


@pytest.mark.parametrize("order", [1, 2, 3])
def test_state_records_are_encode_state_byte_for_byte(order):
    """A round's samples encoded in one pass are the per-aircraft payloads, bit for bit
    (NaN acceleration and jerk beyond the order, -0.0 and denormals kept)."""
    rng = np.random.default_rng(order)
    X = rng.normal(size=(7, 13))
    X[0, 2] = -0.0
    X[1, 5] = 5e-324
    A = rng.normal(size=(7, 3))
    J = rng.normal(size=(7, 3))
    ids, seqs = list(range(3, 10)), [11 + i for i in range(7)]
    times, flags = [0.044 + 1e-3 * i for i in range(7)], [i % 8 for i in range(7)]
    rec = state_records(ids, seqs, times, order, flags, X, A if order >= 2 else None,
                        J if order >= 3 else None)
    want = [encode_state(ids[i], seqs[i], times[i], order, flags[i], X[i], A[i], J[i])
            for i in range(7)]
    assert split_records(rec) == want
