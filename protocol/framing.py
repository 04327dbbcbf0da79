"""MAVLink 2 framing without pymavlink objects: the scan of a datagram into frames and
junk, the frame encoder, and the fast paths of the two per-step messages (ODOMETRY from
the vehicle, HIL_ACTUATOR_CONTROLS from the ground).

Every frame made here is byte-identical to pymavlink's pack; every frame accepted here
has a valid checksum. Pure functions: no I/O.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from protocol.mavlink import NAN21, M

_MAP = M.mavlink_map
_V2, _V1 = 0xFD, 0xFE
try:  # pymavlink depends on fastcrc; fall back to its own CRC class otherwise
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx

    _EXTRA = [bytes((i,)) for i in range(256)]

    def _crc(data: bytes, extra: int) -> int:
        return _mcrf4xx(_EXTRA[extra], _mcrf4xx(data))
except Exception:  # pragma: no cover
    def _crc(data: bytes, extra: int) -> int:
        c = M.x25crc(bytes(data))
        c.accumulate(bytes((extra,)))
        return c.crc


class Frame(NamedTuple):
    """One frame of a datagram with a valid checksum (its signature not yet checked)."""

    data: bytes  # the whole frame, header to signature
    msgid: int
    signed: bool
    sysid: int
    compid: int

    @property
    def payload(self) -> bytes:
        """The payload bytes as sent (MAVLink 2 truncates trailing zeros)."""
        hdr = 10 if self.data[0] == _V2 else 6
        return self.data[hdr:hdr + self.data[1]]


class Junk(NamedTuple):
    """Bytes of a datagram that are not a usable frame; ``kind`` is one of JUNK_KINDS."""

    kind: str
    size: int = 0  # bytes skipped (garbage) or the message id (crc / unknown)


#: garbage: not a frame; truncated; crc: bad checksum; unknown: message id not in the
#: dialect; flags: unknown MAVLink 2 incompatibility flags
JUNK_KINDS = ("garbage", "truncated", "crc", "unknown", "flags")


def scan_frames(data: bytes) -> list[Frame | Junk]:
    """Split one datagram into :class:`Frame` and :class:`Junk` items, in order.

    After a bad frame the scan resumes at the next byte that could start a frame, so a
    genuine frame behind junk in the same datagram is found.
    """
    out: list[Frame | Junk] = []
    n = len(data)
    i = 0
    while i < n:
        b = data[i]
        if b != _V2 and b != _V1:
            j2, j1 = data.find(b"\xfd", i), data.find(b"\xfe", i)
            j = min(j for j in (j2, j1, n) if j >= 0)
            out.append(Junk("garbage", j - i))
            i = j
            continue
        if b == _V2:
            if n - i < 12:
                out.append(Junk("truncated"))
                i += 1
                continue
            plen, iflags = data[i + 1], data[i + 2]
            if iflags & ~1:
                out.append(Junk("flags"))
                i += 1
                continue
            signed = bool(iflags & 1)
            flen = 12 + plen + (13 if signed else 0)
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            hdr = 10
        else:
            if n - i < 8:
                out.append(Junk("truncated"))
                i += 1
                continue
            plen = data[i + 1]
            signed = False
            flen = 8 + plen
            msgid = data[i + 5]
            hdr = 6
        if i + flen > n:
            out.append(Junk("truncated"))
            i += 1
            continue
        cls = _MAP.get(msgid)
        if cls is None:
            # Without the message's CRC_EXTRA the checksum cannot be checked: skip the frame.
            out.append(Junk("unknown", msgid))
            i += flen
            continue
        end_crc = i + hdr + plen
        got = data[end_crc] | (data[end_crc + 1] << 8)
        if _crc(data[i + 1:end_crc], cls.crc_extra) != got:
            out.append(Junk("crc", msgid))
            i += 1
            continue
        v2 = b == _V2
        out.append(Frame(bytes(data[i:i + flen]), msgid, signed,
                         data[i + (5 if v2 else 3)], data[i + (6 if v2 else 4)]))
        i += flen
    return out


_ODO_CLS = M.MAVLink_odometry_message
_ODO_HEAD = struct.Struct("<Qfff4fffffff")
_ODO_TAIL = struct.Struct("<21f21fBBBBb").pack(
    *NAN21, *NAN21, M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_FRD, 0, M.MAV_ESTIMATOR_TYPE_MOCAP,
    100)


def odometry_payload(t_us: int, conv: tuple) -> bytes:
    """ODOMETRY payload bytes (wire order) as :meth:`Telemetry.odometry` + pymavlink pack
    would make them (covariances unknown, LOCAL_NED / BODY_FRD, quality 100)."""
    pos, q, _vn, vb, w = conv
    return _ODO_HEAD.pack(t_us, pos[0], pos[1], pos[2], q[0], q[1], q[2], q[3],
                          vb[0], vb[1], vb[2], w[0], w[1], w[2]) + _ODO_TAIL


#: the first fields of ODOMETRY's payload as numpy reads them: ``time_usec``, then the 13
#: floats :func:`protocol.frames.states_from_odometry_rows` takes and
#: :func:`protocol.frames.odometry_fields_rows` gives (the batched paths)
ODOMETRY_HEAD_DTYPE = np.dtype([("time_usec", "<u8"), ("f", "<f4", (13,))])
ODOMETRY_HEAD_SIZE = ODOMETRY_HEAD_DTYPE.itemsize


def odometry_payloads(t_us, F: np.ndarray) -> list[bytes | None]:
    """The ODOMETRY payloads of many states at once (:func:`odometry_payload`'s bytes):
    ``t_us`` each one's time (or one for all), ``F`` (n, 13) their fields in wire order
    (:func:`protocol.frames.odometry_fields_rows`). None for a state a float32 field cannot
    hold (its :func:`odometry_payload` raises; the caller takes that path)."""
    heads = np.empty(F.shape[0], dtype=ODOMETRY_HEAD_DTYPE)
    heads["time_usec"] = t_us
    f32 = heads["f"]
    with np.errstate(over="ignore"):
        f32[...] = F
    buf = heads.tobytes()
    size = ODOMETRY_HEAD_SIZE
    out: list[bytes | None] = [buf[i:i + size] + _ODO_TAIL for i in range(0, len(buf), size)]
    bad = np.isinf(f32) & ~np.isinf(F)  # too large for a float32: struct refuses it
    if bad.any():
        for i in np.flatnonzero(bad.any(axis=1)).tolist():
            out[i] = None
    return out


_HDR_V2 = struct.Struct("<BBBBBBBHB")  # magic .. component id, message id (24 bits)
_TAIL = struct.Struct("<H")  # checksum
_TAIL_SIGNED = struct.Struct("<HBIH")  # checksum, link id, 48-bit timestamp


def frame_v2(mav, msgid: int, crc_extra: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame of ``payload`` with ``mav``'s ids, sequence number and signing state
    (advances the signing timestamp, not ``mav.seq``: the caller increments it) —
    byte-identical to pymavlink."""
    plen = len(payload)
    if payload[plen - 1] == 0:  # MAVLink 2 sends no trailing zeros (one byte at least)
        while plen > 1 and payload[plen - 1] == 0:
            plen -= 1
        payload = payload[:plen]
    s = mav.signing
    sign = s.sign_outgoing
    body = _HDR_V2.pack(0xFD, plen, 1 if sign else 0, 0, mav.seq, mav.srcSystem,
                        mav.srcComponent, msgid & 0xFFFF, msgid >> 16) + payload
    crc = _crc(body[1:], crc_extra)
    if not sign:
        return body + _TAIL.pack(crc)
    ts = s.timestamp
    frame = body + _TAIL_SIGNED.pack(crc, s.link_id, ts & 0xFFFFFFFF, ts >> 32)
    s.timestamp = ts + 1
    return frame + hashlib.sha256(s.secret_key + frame).digest()[:6]


_ODO_ID = M.MAVLINK_MSG_ID_ODOMETRY
_ODO_EXTRA = _ODO_CLS.crc_extra
_ODO_LEN = _ODO_CLS.unpacker.size
_HIL_CLS = M.MAVLink_hil_actuator_controls_message
_HIL_ID = M.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS
_HIL_PACK = struct.Struct("<QQ16fB")
_HIL_EXTRA = _HIL_CLS.crc_extra
assert _HIL_PACK.size == _HIL_CLS.unpacker.size


class Odometry:
    """The ODOMETRY fields the ground agents use (pymavlink names)."""

    __slots__ = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed",
                 "pitchspeed", "yawspeed", "sysid")

    def get_type(self) -> str:
        return "ODOMETRY"

    def get_srcSystem(self) -> int:  # noqa: N802 - pymavlink's name
        return self.sysid


def fast_odometry(data: bytes, signed: bool = False) -> Odometry | None:
    """An unsigned (``signed``: a signed) MAVLink 2 datagram holding exactly one ODOMETRY
    with a valid checksum, decoded without pymavlink; None for anything else (the caller
    then uses the full parser). A signed frame's signature is not checked here: the caller
    checks it (``StreamVerifier.check`` of the datagram) before it takes the message."""
    plen = _lone_frame(data, _ODO_ID, _ODO_EXTRA, signed)
    return None if plen is None else _odometry(data, plen)


_Q = struct.Struct("<Q")


def lone_odometry_head(data: bytes, signed: bool = False) -> tuple[int, bytes] | None:
    """``(time_usec, head)`` of a datagram :func:`fast_odometry` would decode: ``head`` the
    payload's first :data:`ODOMETRY_HEAD_SIZE` bytes (``ODOMETRY_HEAD_DTYPE``; MAVLink 2's
    trimmed zeros put back); None for anything else. The signature is the caller's to
    check, as for :func:`fast_odometry`."""
    plen = _lone_frame(data, _ODO_ID, _ODO_EXTRA, signed)
    if plen is None:
        return None
    if plen >= ODOMETRY_HEAD_SIZE:
        head = data[10:10 + ODOMETRY_HEAD_SIZE]
    else:
        head = data[10:10 + plen] + bytes(ODOMETRY_HEAD_SIZE - plen)
    return _Q.unpack_from(head)[0], head


def _lone_frame(data: bytes, msgid: int, crc_extra: int, signed: bool) -> int | None:
    """The payload length when ``data`` is exactly one MAVLink 2 frame of ``msgid``,
    unsigned (``signed``: signed), with a valid checksum; None otherwise."""
    if len(data) < 12 or data[0] != _V2 or data[2] != (1 if signed else 0):
        return None
    plen = data[1]
    if len(data) != (25 if signed else 12) + plen or (
            data[7] | (data[8] << 8) | (data[9] << 16)) != msgid:
        return None
    if _crc(data[1:10 + plen], crc_extra) != data[10 + plen] | (data[11 + plen] << 8):
        return None
    return plen


def odometry_of_frame(frame: Frame) -> Odometry | None:
    """The ODOMETRY of a frame :func:`scan_frames` accepted (checksum checked; with
    signing, the caller checks the signature first), decoded without pymavlink; None for
    another message or a MAVLink 1 frame."""
    data = frame.data
    if frame.msgid != _ODO_ID or data[0] != _V2:
        return None
    return _odometry(data, data[1])


def _odometry(data: bytes, plen: int) -> Odometry:
    payload = data[10:10 + plen]
    if plen < _ODO_LEN:
        payload = payload + bytes(_ODO_LEN - plen)
    v = _ODO_HEAD.unpack_from(payload)
    o = Odometry()
    o.sysid = data[5]
    o.time_usec, o.x, o.y, o.z = v[0], v[1], v[2], v[3]
    o.q = v[4:8]
    o.vx, o.vy, o.vz, o.rollspeed, o.pitchspeed, o.yawspeed = v[8:14]
    return o


def fast_hil_actuator_controls(data: bytes, signed: bool = False) -> tuple | None:
    """The fields of an unsigned (``signed``: a signed) MAVLink 2 datagram holding exactly
    one HIL_ACTUATOR_CONTROLS with a valid checksum (``(time_usec, flags, 16 controls,
    mode)``, wire order), decoded without pymavlink or :func:`scan_frames`; None for
    anything else (the airframe's per-step message; the caller then takes the full path).
    A signed frame's signature is the caller's to check (``StreamVerifier.check``) before
    it uses the fields."""
    plen = _lone_frame(data, _HIL_ID, _HIL_EXTRA, signed)
    if plen is None:
        return None
    payload = data[10:10 + plen]
    if plen < _HIL_PACK.size:
        payload = payload + bytes(_HIL_PACK.size - plen)
    return _HIL_PACK.unpack_from(payload)


def hil_actuator_controls_payload(time_usec: int, controls: Sequence[float], mode: int,
                                  flags: int) -> bytes:
    """The wire-order HIL_ACTUATOR_CONTROLS payload (channels beyond ``controls`` zero), to
    frame with ``MavlinkLink.pack_payload(*HIL_ACTUATOR_CONTROLS, payload)``."""
    ctl = list(controls) + [0.0] * (16 - len(controls))
    return _HIL_PACK.pack(time_usec, flags, *ctl, mode)


#: (message id, CRC_EXTRA) of HIL_ACTUATOR_CONTROLS, for framing its payload
HIL_ACTUATOR_CONTROLS = (_HIL_ID, _HIL_EXTRA)


__all__ = ["Frame", "Junk", "JUNK_KINDS", "Odometry", "scan_frames", "frame_v2",
           "odometry_payload", "fast_odometry", "odometry_of_frame", "lone_odometry_head",
           "ODOMETRY_HEAD_DTYPE", "ODOMETRY_HEAD_SIZE", "odometry_payloads",
           "fast_hil_actuator_controls",
           "hil_actuator_controls_payload", "HIL_ACTUATOR_CONTROLS"]
