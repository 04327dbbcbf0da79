"""Fuzzed and mutated MAVLink frames for ``quadswarm fuzz`` (no I/O: bytes only).

:class:`FrameFuzzer` makes frames aimed at one receiver: random bytes; valid frames of every
message id the receiver handles, their fields mutated (NaN, infinities, huge values, wrong
targets, wrong system ids, stale and far-future times); truncations, bit flips, bad CRCs,
MAVLink 1 frames, unknown message ids, unknown incompatibility flags; and with signing,
frames signed with wrong keys, replays of genuine frames, far-future signing timestamps and
genuine-key frames with one bit flipped. None of them may be accepted: a frame correctly
signed with the genuine key is never sent unaltered.

Without signing a valid-CRC frame from the genuine system with in-range values *is* genuine
(nothing can tell it apart), so unsigned fuzzing keeps to frames the receiver must refuse by
content: valid frames only with a wrong target, or NaN in every float field.
"""

from __future__ import annotations

import math
import os
import random
import struct
from collections import deque
from collections.abc import Sequence

from protocol.mavlink import M
from protocol.signing import signing_timestamp

#: message ids an airframe acts on (``sitl.vehicle.commands`` and the lockstep input)
AIRFRAME_MSGS = ("HIL_ACTUATOR_CONTROLS", "COMMAND_LONG", "COMMAND_INT", "PARAM_SET",
                 "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "HEARTBEAT", "SET_MODE",
                 "SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED",
                 "FILE_TRANSFER_PROTOCOL")
#: message ids a ground agent reads from its airframe
GROUND_MSGS = ("ODOMETRY", "HEARTBEAT", "STATUSTEXT", "COMMAND_ACK", "PARAM_VALUE",
               "SYS_STATUS", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED")
#: float values that break naive code
WILD_FLOATS = (math.nan, math.inf, -math.inf, 1e30, -1e30, 3.4e38, -3.4e38, 1e-40, 0.0, -0.0,
               1.5, -1.5, 1e5)
#: valid base frames made up front (packing is the slow part; mutations are cheap)
POOL_SIZE = 1500
#: most frames one datagram carries (a datagram stays under a typical 1,500-byte MTU)
MAX_FRAMES_PER_DATAGRAM = 16
DATAGRAM_BYTES_MAX = 1400
HASH_BYTES = 6  # the signature's truncated SHA-256
ONE_YEAR_SIGNING_TICKS = 365 * 86400 * 100_000  # signing timestamps count 10 us
INT_MAX = {"uint8_t": 0xFF, "int8_t": 0x7F, "uint16_t": 0xFFFF, "int16_t": 0x7FFF,
           "uint32_t": 0xFFFFFFFF, "int32_t": 0x7FFFFFFF, "uint64_t": 2**64 - 1,
           "int64_t": 2**63 - 1}
KINDS = ("random", "valid", "bitflip", "truncated", "badcrc", "v1", "unknown_id", "incompat",
         "wrongkey", "genuine_flip", "replay", "future_ts")


def _crc(body_after_magic: bytes, extra: int) -> int:
    c = M.x25crc(body_after_magic)
    c.accumulate(bytes((extra,)))
    return c.crc


def recrc(frame: bytearray) -> bytearray:
    """Recompute the checksum of a MAVLink 2 frame in place (its id must be known)."""
    plen = frame[1]
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    frame[10 + plen:12 + plen] = struct.pack(
        "<H", _crc(bytes(frame[1:10 + plen]), M.mavlink_map[msgid].crc_extra))
    return frame


class _Encoder:
    """A pymavlink encoder with fixed ids; signs with ``key`` (None: unsigned)."""

    def __init__(self, sysid: int, compid: int, key: bytes | None, link_id: int = 0) -> None:
        self.mav = M.MAVLink(None, sysid, compid)
        if key is not None:
            s = self.mav.signing
            s.secret_key, s.sign_outgoing, s.link_id = key, True, link_id
            s.timestamp = signing_timestamp()

    def pack(self, msg) -> bytes:
        if self.mav.signing.sign_outgoing:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, signing_timestamp())
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf


class FrameFuzzer:
    """Datagrams of fuzzed frames for one receiver.

    ``target`` ``"airframe"`` (frames a ground would send) or ``"ground"`` (frames an
    airframe would send); ``genuine_sysid``/``genuine_compid`` the identity the receiver
    trusts; ``target_sysid`` the receiver's own system id; ``key`` the genuine signing key
    (None: unsigned link).
    """

    def __init__(self, target: str, *, genuine_sysid: int, genuine_compid: int,
                 target_sysid: int, key: bytes | None, seed: int = 0) -> None:
        self.r = random.Random(seed)
        self.key = key
        self.signed = key is not None
        self.genuine = (genuine_sysid, genuine_compid)
        self.target_sysid = target_sysid
        self.msgs = [getattr(M, f"MAVLink_{n.lower()}_message")
                     for n in (AIRFRAME_MSGS if target == "airframe" else GROUND_MSGS)]
        self.time_us = 0
        self.replayable: deque[bytes] = deque(maxlen=64)  # genuine frames already sent
        self.kinds = [k for k in KINDS if self.signed or k not in
                      ("wrongkey", "genuine_flip", "replay", "future_ts")]
        self.counts = dict.fromkeys(self.kinds, 0)
        self.frames = 0
        self.datagrams = 0
        self._build_pools()

    # -- pools ------------------------------------------------------------------------------
    def _build_pools(self) -> None:
        r = self.r
        gs, gc = self.genuine
        others = [_Encoder(s, c, None) for s, c in ((gs, gc), (r.randrange(1, 255), 1),
                                                    (self.target_sysid, 1), (0, 0))]
        self.valid: list[bytes] = []
        self.v1: list[bytes] = []
        self.wrongkey: list[bytes] = []
        self.genuine_signed: list[bytes] = []
        wrong = [_Encoder(gs, gc, os.urandom(32), lid) for lid in (0, 1, 7)]
        real = _Encoder(gs, gc, self.key) if self.signed else None
        for _ in range(POOL_SIZE):
            msg = self._mutated_message(poison=not self.signed)
            self.valid.append(r.choice(others if self.signed else others[1:2] + others[:1])
                              .pack(msg))
            self.v1.append(self._v1(msg))
            if self.signed:
                self.wrongkey.append(r.choice(wrong).pack(msg))
                self.genuine_signed.append(real.pack(self._mutated_message(poison=False)))

    def _value(self, name: str, ftype: str, poison: bool):
        r = self.r
        if ftype in ("float", "double"):
            return math.nan if poison else r.choice(WILD_FLOATS + (r.uniform(-10, 10),
                                                                    r.random()))
        if ftype == "char":
            return b"QS_" + bytes(r.choice(b"ABCDEFGHIJKLMNOPQRSTUVWXYZ_")
                                  for _ in range(r.randrange(0, 13)))
        top = INT_MAX[ftype]
        if name == "target_system":
            if poison:
                return r.choice([v for v in range(1, 255) if v != self.target_sysid])
            return r.choice([0, self.target_sysid, r.randrange(256)])
        if name == "time_usec":
            return r.choice([0, self.time_us, self.time_us + 4000, max(0, self.time_us - 4000),
                             10**15, top, r.randrange(top)])
        if name == "command":
            return r.choice([400, 519, 520, 512, 246, 176, r.randrange(top + 1)])
        lo = -top - 1 if ftype.startswith("int") else 0
        return r.choice([lo, top, 0, 1, r.randrange(lo, top + 1)])

    def _mutated_message(self, poison: bool):
        """A message of a handled id, every field drawn from :data:`WILD_FLOATS`-style
        edge values; ``poison``: a wrong target or all floats NaN (refusable by content)."""
        cls = self.r.choice(self.msgs)
        args = []
        for i, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes, strict=True)):
            n = cls.array_lengths[cls.orders[i]]
            if n and ftype != "char":
                args.append([self._value(name, ftype, poison) for _ in range(n)])
            else:
                args.append(self._value(name, ftype, poison))
        return cls(*args)

    def _v1(self, msg) -> bytes:
        payload = msg.pack(M.MAVLink(None, *self.genuine))[10:-2]
        if msg.id > 255:
            payload = payload[:8]
        hdr = bytes((0xFE, len(payload), self.r.randrange(256), *self.genuine, msg.id & 0xFF))
        return hdr + struct.pack("<H", _crc(hdr[1:] + payload, msg.crc_extra))

    # -- frames ---------------------------------------------------------------------------
    def note_genuine(self, frame: bytes) -> None:
        """Remember a genuine frame just sent (it may be replayed from now on)."""
        self.replayable.append(frame)

    def frame(self, kind: str | None = None) -> bytes:
        r = self.r
        kind = kind or r.choice(self.kinds)
        self.counts[kind] += 1
        self.frames += 1
        if kind == "random":
            head = bytes((r.choice((0xFD, 0xFE, r.randrange(256))),))
            return head + r.randbytes(r.randrange(0, 280))
        if kind == "valid":
            return r.choice(self.valid)
        if kind == "bitflip":
            f = bytearray(r.choice(self.valid + self.wrongkey))
            f[r.randrange(len(f))] ^= 1 << r.randrange(8)
            return bytes(f)
        if kind == "truncated":
            # a genuine signed frame loses at least its whole hash: the next frame in the
            # datagram must never complete it into a genuine frame (it could, 1/256 per
            # missing byte, and did in tests/test_fuzz.py)
            f = r.choice(self.valid + self.genuine_signed)
            return f[:r.randrange(1, len(f) - (HASH_BYTES - 1 if f[2] & 1 else 0))]
        if kind == "badcrc":
            f = bytearray(r.choice(self.valid))
            plen = f[1]
            f[10 + plen] ^= r.randrange(1, 256)
            return bytes(f)
        if kind == "v1":
            return r.choice(self.v1)
        if kind == "unknown_id":
            plen = r.randrange(0, 60)
            msgid = r.choice([0x3039, 0xFFFFFF, 60000, r.randrange(1 << 24)])
            while msgid in M.mavlink_map:
                msgid = r.randrange(1 << 24)
            hdr = bytes((0xFD, plen, 0, 0, r.randrange(256), *self.genuine, msgid & 0xFF,
                         msgid >> 8 & 0xFF, msgid >> 16))
            return hdr + r.randbytes(plen + 2)
        if kind == "incompat":
            f = bytearray(r.choice(self.valid))
            f[2] |= r.choice((0x02, 0x80, 0xFE))
            return bytes(f)
        if kind == "wrongkey":
            return r.choice(self.wrongkey)
        if kind == "genuine_flip":
            f = bytearray(r.choice(self.genuine_signed))
            i = r.randrange(1, len(f))
            f[i] ^= 1 << r.randrange(8)
            if 10 <= i < 10 + f[1] and r.random() < 0.5:
                recrc(f)  # a payload bit flipped and the CRC made good: only the hash fails
            return bytes(f)
        if kind == "replay":
            return r.choice(self.replayable) if self.replayable else r.choice(self.wrongkey)
        # far-future or backdated signing timestamp, the genuine hash left as it was
        f = bytearray(r.choice(self.genuine_signed))
        ts = int.from_bytes(f[-12:-6], "little")
        ts = r.choice([ts + ONE_YEAR_SIGNING_TICKS, 2**48 - 1, ts + 1, 0])
        f[-12:-6] = ts.to_bytes(6, "little")
        return bytes(f)

    def datagram(self) -> bytes:
        """One datagram: a fuzzed frame, or several back to back (half the time)."""
        self.datagrams += 1
        if self.r.random() < 0.5:
            return self.frame()
        parts, size = [], 0
        for _ in range(self.r.randrange(2, MAX_FRAMES_PER_DATAGRAM + 1)):
            f = self.frame()
            parts.append(f)
            size += len(f)
            if size > DATAGRAM_BYTES_MAX:
                break
        return b"".join(parts)


def kinds_table(counts: dict[str, int]) -> Sequence[tuple[str, int]]:
    """``(kind, frames)`` rows, most frequent first."""
    return sorted(counts.items(), key=lambda kv: -kv[1])
