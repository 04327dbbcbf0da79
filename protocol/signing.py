"""MAVLink 2 message signing: keys, timestamps, and the one receive-side verifier.

A signed frame carries ``link_id`` (1 byte), a 48-bit timestamp (10 us units since
2015-01-01 00:00:00 UTC) and the first 6 bytes of SHA-256(key + frame up to the
signature). A receiver must check the hash *before* it believes the timestamp:
:class:`StreamVerifier` does exactly that, then refuses a timestamp that is not newer than
the last one of the same (link, system, component) stream. Both the vehicle and the ground
use it. See ``docs/protocol.md``.

Pure functions and one small class: no I/O besides reading a key file.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import os
import time
from pathlib import Path

#: MAVLink signing timestamps count 10 us since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX = 1420070400
SIGNING_KEY_ENV = "QUADSWARM_SIGNING_KEY"
SIGNING_KEY_FILE_ENV = "QUADSWARM_SIGNING_KEY_FILE"
#: a stream first seen with a timestamp older than this (10 us units, 60 s) is a replay
NEW_STREAM_MAX_AGE = 6_000_000
MAX_STREAMS = 4096


def verify_signature(key: bytes, frame: bytes) -> bool:
    """True when the MAVLink 2 signature of ``frame`` (signed) was made with ``key``."""
    if len(frame) < 25:
        return False
    sig = hashlib.sha256(key + frame[:-6]).digest()[:6]
    return hmac.compare_digest(sig, frame[-6:])


def signature_fields(frame: bytes) -> tuple[int, int]:
    """``(link_id, timestamp)`` of a signed MAVLink 2 frame."""
    return frame[-13], int.from_bytes(frame[-12:-6], "little")


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) of a UNIX time."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH_UNIX) * 1e5)


def configure_signing(mav, key: bytes | None, link_id: int) -> None:
    """Make a pymavlink encoder sign what it packs with ``key`` on ``link_id`` (no-op for
    None). Incoming signatures are checked by :class:`StreamVerifier`, not by pymavlink."""
    if key is None:
        return
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = signing_timestamp()


class StreamVerifier:
    """The receive side of signing: hash first, then the stream's timestamp.

    :meth:`check` returns None for a genuine new frame, else the reason it is refused:
    "unsigned", "badsig" or "replay". A refused frame never changes any stream's state, so
    a forged frame with a far-future timestamp cannot lock the genuine stream out.
    """

    def __init__(self, key: bytes, *, max_streams: int = MAX_STREAMS) -> None:
        self.key = key
        self.max_streams = max_streams
        self.streams: dict[tuple[int, int, int], int] = {}  # (link, sys, comp) -> last ts
        self.accepted = 0  # frames accepted so far (a persister saves when this moves)
        self.new_stream_floor = 0  # a new stream's first timestamp must be above this

    def check(self, frame: bytes, signed: bool, sysid: int, compid: int) -> str | None:
        if not signed:
            return "unsigned"
        if not verify_signature(self.key, frame):
            return "badsig"
        link_id, ts = signature_fields(frame)
        stream = (link_id, sysid, compid)
        last = self.streams.get(stream)
        if last is None:
            if ts + NEW_STREAM_MAX_AGE < signing_timestamp() or ts <= self.new_stream_floor:
                return "replay"
            if len(self.streams) >= self.max_streams:
                self.streams.pop(next(iter(self.streams)))
        elif ts <= last:
            return "replay"
        self.streams[stream] = ts
        self.accepted += 1
        return None

    def snapshot(self) -> list[list[int]]:
        """The streams' last timestamps as ``[[link, sys, comp, ts], ...]`` (JSON-able)."""
        return [[*stream, ts] for stream, ts in self.streams.items()]

    def restore(self, entries, margin: int = 0, saved_at: int = 0) -> int:
        """Take last timestamps saved by :meth:`snapshot` at signing time ``saved_at`` (a
        restart must not accept what was accepted before it): each stream's last becomes
        ``max(current, saved + margin)`` and a new stream's first frame must be newer than
        ``saved_at + margin`` (``margin``: timestamps that may have been accepted after the
        save). Malformed entries are skipped; returns how many were taken."""
        if isinstance(saved_at, int) and not isinstance(saved_at, bool) and saved_at > 0:
            self.new_stream_floor = max(self.new_stream_floor, saved_at + margin)
        n = 0
        for e in entries:
            if not (isinstance(e, list | tuple) and len(e) == 4
                    and all(isinstance(x, int) and not isinstance(x, bool) for x in e)):
                continue
            link_id, sysid, compid, ts = e
            if not (0 <= link_id < 256 and 0 <= sysid < 256 and 0 <= compid < 256
                    and 0 <= ts < 1 << 48):
                continue
            if len(self.streams) >= self.max_streams:
                break
            stream = (link_id, sysid, compid)
            self.streams[stream] = max(self.streams.get(stream, -1), ts + margin)
            n += 1
        return n


class SigningKeyError(ValueError):
    pass


def parse_signing_key(text: str | bytes) -> bytes:
    """A 32-byte key from 32 raw bytes, 64 hex digits or base64 text."""
    if isinstance(text, bytes):
        if len(text) == 32:
            return text
        try:
            text = text.decode("ascii")
        except UnicodeDecodeError:
            raise SigningKeyError("signing key file: not 32 raw bytes, hex or base64") from None
    s = text.strip()
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    try:
        k = base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError):
        k = b""
    if len(k) == 32:
        return k
    raise SigningKeyError("signing key must be 32 bytes: 64 hex digits or base64 of 32 bytes")


def load_signing_key(path: str | Path | None = None, environ=None) -> bytes | None:
    """The signing key: ``path`` if given, else the file named by
    ``QUADSWARM_SIGNING_KEY_FILE``, else ``QUADSWARM_SIGNING_KEY`` (hex or base64); None
    when none is configured."""
    env = os.environ if environ is None else environ
    if path is None and env.get(SIGNING_KEY_FILE_ENV):
        path = env[SIGNING_KEY_FILE_ENV]
    if path is not None:
        return parse_signing_key(Path(path).read_bytes())
    if env.get(SIGNING_KEY_ENV):
        return parse_signing_key(env[SIGNING_KEY_ENV])
    return None


__all__ = ["SIGNING_KEY_ENV", "SIGNING_KEY_FILE_ENV", "StreamVerifier", "SigningKeyError",
           "configure_signing", "load_signing_key", "parse_signing_key", "signature_fields",
           "signing_timestamp", "verify_signature"]
