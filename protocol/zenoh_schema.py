"""The Zenoh key space and the aircraft-state payload shared between ground agents.

Key space (``<swarm>`` defaults to ``default``; aircraft ids are MAVLink system ids, 1-based):

- ``quadswarm/<swarm>/aircraft/<id>/state``: :class:`StateSample` payload (below),
  published by the aircraft's agent every control step;
- ``quadswarm/<swarm>/aircraft/<id>/alive``: liveliness token of the aircraft's agent;
- ``quadswarm/<swarm>/status``: JSON swarm status (members, step, time, counters),
  published by each ground process about once a second.

Subscribe to ``quadswarm/**`` to see everything.

Payload, version 1: a fixed 180-byte little-endian record (``struct`` format
``<4sHBBIQd19d``), all SI, in the paper's earth frame (x east, y north, z up) and
body frame (x forward, y left, z up):

| offset | type | field |
|---|---|---|
| 0 | 4 bytes | magic ``b"QSWS"`` |
| 4 | uint16 | version (1) |
| 6 | uint8 | order: highest valid derivative of position (1: velocity, 2: + acc., 3: + jerk) |
| 7 | uint8 | flags (bit 0: armed, bit 1: failsafe, bit 2: crashed; ``FLAG_*``) |
| 8 | uint32 | aircraft id (MAVLink system id) |
| 12 | uint64 | sequence: the control step the sample belongs to |
| 20 | float64 | time, s (simulation time of that step) |
| 28 | 3 x float64 | position, m |
| 52 | 3 x float64 | velocity, m/s |
| 76 | 3 x float64 | acceleration, m/s^2 (NaN unless order >= 2) |
| 100 | 3 x float64 | jerk, m/s^3 (NaN unless order >= 3) |
| 124 | 4 x float64 | attitude quaternion, Hamilton, scalar first, body -> earth |
| 156 | 3 x float64 | body rates, rad/s |

Decoding for outside tools: ``struct.unpack("<4sHBBIQd19d", payload)``, or many at once
with numpy: ``np.frombuffer(b"".join(payloads), dtype=STATE_DTYPE)``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

import numpy as np

MAGIC = b"QSWS"
VERSION = 1
_FMT = struct.Struct("<4sHBBIQd19d")
PAYLOAD_SIZE = _FMT.size

# The same record as a numpy structured type: ``data`` holds the 19 floats.
STATE_DTYPE = np.dtype([("magic", "S4"), ("version", "<u2"), ("order", "u1"), ("flags", "u1"),
                        ("aircraft_id", "<u4"), ("sequence", "<u8"), ("time_s", "<f8"),
                        ("data", "<f8", (19,))])
assert STATE_DTYPE.itemsize == PAYLOAD_SIZE

#: the 19 floats of a payload (``StateSample.data``, :func:`decode_fields`' floats), by field
PAYLOAD_FLOATS = 19
PAYLOAD_POS = slice(0, 3)
PAYLOAD_VEL = slice(3, 6)
PAYLOAD_ACC = slice(6, 9)
PAYLOAD_JERK = slice(9, 12)
PAYLOAD_QUAT = slice(12, 16)
PAYLOAD_RATE = slice(16, 19)

FLAG_ARMED = 1  # the agent armed its airframe
FLAG_FAILSAFE = 2  # the airframe reports failsafe (no valid command for its timeout)
FLAG_CRASHED = 4  # the airframe reported ground contact

ROOT = "quadswarm"


class PayloadError(ValueError):
    """A state payload that is not a valid version-1 record."""


def state_key(swarm: str, aircraft_id: int) -> str:
    return f"{ROOT}/{swarm}/aircraft/{aircraft_id}/state"


def alive_key(swarm: str, aircraft_id: int) -> str:
    return f"{ROOT}/{swarm}/aircraft/{aircraft_id}/alive"


def status_key(swarm: str) -> str:
    return f"{ROOT}/{swarm}/status"


def all_states(swarm: str) -> str:
    return f"{ROOT}/{swarm}/aircraft/*/state"


def all_alive(swarm: str) -> str:
    return f"{ROOT}/{swarm}/aircraft/*/alive"


def aircraft_id_of(key: str) -> int:
    """The aircraft id in ``quadswarm/<swarm>/aircraft/<id>/...``."""
    parts = str(key).split("/")
    try:
        return int(parts[parts.index("aircraft") + 1])
    except (ValueError, IndexError) as exc:
        raise PayloadError(f"not an aircraft key: {key!r}") from exc


_NAN3 = (math.nan, math.nan, math.nan)


def encode_state(aircraft_id: int, sequence: int, time_s: float, order: int, flags: int,
                 x, acceleration=None, jerk=None) -> bytes:
    """The version-1 payload of a paper 13-state ``x`` (position, velocity, quaternion,
    rates: the ``sitl.model.state`` layout) and, for orders 2 and 3, its acceleration and
    jerk — without building a :class:`StateSample` (the ground service's per-step path)."""
    if isinstance(x, np.ndarray):  # Python floats pack faster than numpy scalars
        x = x.tolist()
    a = acceleration.tolist() if isinstance(acceleration, np.ndarray) else acceleration
    j = jerk.tolist() if isinstance(jerk, np.ndarray) else jerk
    a = a if order >= 2 else _NAN3
    j = j if order >= 3 else _NAN3
    return _FMT.pack(MAGIC, VERSION, order, flags, aircraft_id, sequence, time_s,
                     x[0], x[1], x[2], x[3], x[4], x[5], a[0], a[1], a[2], j[0], j[1], j[2],
                     x[6], x[7], x[8], x[9], x[10], x[11], x[12])


def state_records(aircraft_ids, sequences, times_s, order: int, flags, X: np.ndarray,
                  acceleration: np.ndarray | None = None,
                  jerk: np.ndarray | None = None) -> np.ndarray:
    """The payloads of many aircraft at once as ``STATE_DTYPE`` records (``tobytes()`` of
    record i is :func:`encode_state` of row i, byte for byte): 13-state rows ``X`` (m, 13),
    ``acceleration``/``jerk`` rows (m, 3) for orders 2 and 3. One numpy pass instead of a
    ``struct`` call per aircraft (a ground process's round)."""
    rec = np.empty(X.shape[0], dtype=STATE_DTYPE)
    rec["magic"] = MAGIC
    rec["version"] = VERSION
    rec["order"] = order
    rec["flags"] = flags
    rec["aircraft_id"] = aircraft_ids
    rec["sequence"] = sequences
    rec["time_s"] = times_s
    state_floats(X, order, acceleration, jerk, out=rec["data"])
    return rec


def state_floats(X: np.ndarray, order: int, acceleration: np.ndarray | None = None,
                 jerk: np.ndarray | None = None, *, unsent: float = math.nan,
                 out: np.ndarray | None = None) -> np.ndarray:
    """The 19 payload floats of each 13-state row of ``X`` (m, 13) (the ``data`` of
    :func:`state_records`): the derivatives an ``order`` does not send are ``unsent``
    (NaN on the wire); ``out`` (m, 19): where to write them."""
    d = np.empty((X.shape[0], PAYLOAD_FLOATS)) if out is None else out
    d[:, PAYLOAD_POS] = X[:, 0:3]
    d[:, PAYLOAD_VEL] = X[:, 3:6]
    d[:, PAYLOAD_ACC] = acceleration if order >= 2 else unsent
    d[:, PAYLOAD_JERK] = jerk if order >= 3 else unsent
    d[:, PAYLOAD_QUAT.start:] = X[:, 6:13]
    return d


def payload_floats(payload: bytes) -> tuple[float, ...]:
    """The 19 floats of a payload this process encoded (no checks: see
    :func:`decode_fields` for anyone else's)."""
    return _FMT.unpack(payload)[7:]


def split_records(rec: np.ndarray) -> list[bytes]:
    """The payload bytes of each record of :func:`state_records`."""
    buf = rec.tobytes()
    return [buf[i:i + PAYLOAD_SIZE] for i in range(0, len(buf), PAYLOAD_SIZE)]


@dataclass(slots=True)
class StateSample:
    """One aircraft's state at one control step (payload version 1). ``data`` holds the 19
    floats in payload order (position, velocity, acceleration, jerk, quaternion, rates);
    the named fields are views of it when decoded."""

    aircraft_id: int
    sequence: int
    time_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    quaternion: np.ndarray
    body_rate_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acceleration_m_s2: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    jerk_m_s3: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    order: int = 1
    flags: int = 0
    data: np.ndarray | None = None

    def encode(self) -> bytes:
        return _FMT.pack(
            MAGIC, VERSION, self.order, self.flags, self.aircraft_id, self.sequence,
            self.time_s, *self.position_m, *self.velocity_m_s, *self.acceleration_m_s2,
            *self.jerk_m_s3, *self.quaternion, *self.body_rate_rad_s,
        )

    @classmethod
    def decode(cls, payload: bytes) -> StateSample:
        return cls.from_fields(decode_fields(payload))

    @classmethod
    def from_fields(cls, fields: tuple) -> StateSample:
        """The sample of :func:`decode_fields`' tuple."""
        aid, seq, order, flags, t, floats = fields
        d = np.array(floats, dtype=float)  # one array; the fields are views of it
        return cls(aircraft_id=aid, sequence=seq, time_s=t, position_m=d[PAYLOAD_POS],
                   velocity_m_s=d[PAYLOAD_VEL], acceleration_m_s2=d[PAYLOAD_ACC],
                   jerk_m_s3=d[PAYLOAD_JERK], quaternion=d[PAYLOAD_QUAT],
                   body_rate_rad_s=d[PAYLOAD_RATE], order=order, flags=flags, data=d)


def decode_fields(payload: bytes) -> tuple[int, int, int, int, float, tuple[float, ...]]:
    """``(aircraft_id, sequence, order, flags, time_s, floats)`` of a valid version-1
    payload, ``floats`` the 19 in payload order; :class:`PayloadError` otherwise (size,
    magic, version, order, non-finite time or fields up to the order, attitude, rates).
    The ground service's lockstep path uses it without building a :class:`StateSample`."""
    if len(payload) != PAYLOAD_SIZE:
        raise PayloadError(f"state payload of {len(payload)} bytes, expected {PAYLOAD_SIZE}")
    v = _FMT.unpack(payload)
    if v[0] != MAGIC:
        raise PayloadError(f"bad magic {v[0]!r}")
    if v[1] != VERSION:
        raise PayloadError(f"unsupported payload version {v[1]}")
    order = v[2]
    if order not in (1, 2, 3):
        raise PayloadError(f"bad derivative order {order}")
    needed = 7 + 6 + 3 * (order - 1)
    fin = math.isfinite
    if not (fin(v[6]) and all(map(fin, v[7:needed])) and all(map(fin, v[19:26]))):
        raise PayloadError("non-finite values in a state payload")
    return v[4], v[5], order, v[3], v[6], v[7:]
