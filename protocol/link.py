"""One MAVLink 2 link on one UDP socket: the encoder, the peers and the receive checks.

Every MAVLink endpoint of quadswarm uses :class:`MavlinkLink`: the vehicle's offboard and
GCS links, each ground agent's link to its airframe, the pytest client and the health
probe. One rule for sequence numbers (each frame sent takes ``seq``, then ``seq`` advances
by one modulo 256), one for signing (each frame is stamped with ``max(last + 1, now)``;
received signatures are checked hash first by :class:`protocol.signing.StreamVerifier`),
one for peers:

* the *default peer* (the configured remote; its host name may be looked up in the
  background until it resolves) never expires;
* a peer the owner adds (``add_peer``; the vehicle adds a sender only when its frame passed
  the signature check) expires after ``peer_expiry_s`` of silence; at most ``max_peers``
  are kept, the oldest learned one gives way.

Frames go to every current peer; :meth:`reply` also answers one asker that is not a peer.
A message that cannot be packed is counted (``tx_pack_errors``, ``on_tx_error``), not
raised. :meth:`frames` splits a datagram into checked frames and
counts what it refused by reason in ``rx_refused`` (the junk kinds of
``protocol.framing.JUNK_KINDS``, the signing reasons "unsigned", "badsig", "replay",
"decode" and "socket"); an ``on_refused`` callback sees each refusal as it happens (the
vehicle counts them into its QS_RX_* parameters). Links of one endpoint that must share
replay protection (the vehicle's offboard and GCS links) share one ``verifier``.

I/O: sockets only; no threads but the optional background name lookup.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Iterator

from protocol.framing import Frame, frame_v2, scan_frames
from protocol.mavlink import M
from protocol.signing import StreamVerifier, configure_signing, signing_timestamp

log = logging.getLogger("quadswarm.link")

PEER_EXPIRY_S = 30.0
MAX_PEERS = 16
RESOLVE_RETRY_S = 1.0
RCVBUF_BYTES = 1 << 20
Address = tuple[str, int]


def udp_socket(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to ``(host, port)`` (0: any free port) with a 1 MiB
    receive buffer (a lockstep swarm's bursts must not be dropped by the kernel)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
        s.bind((host, port))
        s.setblocking(False)
    except OSError:
        s.close()
        raise
    return s


class MavlinkLink:
    """A MAVLink 2 endpoint (module docstring)."""

    def __init__(self, sock: socket.socket, sysid: int, compid: int, *,
                 key: bytes | None = None, link_id: int = 0, name: str = "mavlink",
                 max_peers: int = MAX_PEERS, peer_expiry_s: float = PEER_EXPIRY_S,
                 verifier: StreamVerifier | None = None,
                 on_refused: Callable[[str], None] | None = None,
                 on_tx_error: Callable[[Exception], None] | None = None) -> None:
        self.name = name
        self.sock = sock
        self.mav = M.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        configure_signing(self.mav, key, link_id)
        self.key = key
        self.signing = key is not None
        if key is not None and verifier is None:
            verifier = StreamVerifier(key)
        self.verifier = verifier if key is not None else None
        self.on_refused = on_refused
        self.on_tx_error = on_tx_error
        self.max_peers = max_peers
        self.peer_expiry_s = peer_expiry_s
        self.default_peer: Address | None = None
        self.peers: dict[Address, float] = {}  # address -> last heard (inf: default peer)
        self.peer_list: list[Address] = []
        self.unresolved: Address | None = None  # default peer's host name, no address yet
        self._found: list[Address] = []
        self._rxd = M.MAVLink(None, sysid, compid)  # decoder (signatures checked here)
        self.rx_refused: Counter[str] = Counter()
        self.tx_frames = 0
        self.tx_errors = 0  # datagrams the socket refused
        self.tx_pack_errors = 0  # messages that could not be packed (not sent)

    # -- peers ----------------------------------------------------------------------------
    def set_default_peer(self, addr: Address | None) -> None:
        """Send to ``addr`` always (None: no default peer)."""
        if self.default_peer is not None:
            self.peers.pop(self.default_peer, None)
        self.default_peer = addr
        if addr is not None:
            self.peers[addr] = math.inf
        self.peer_list = list(self.peers)

    def resolve_in_background(self, host: str, port: int, first_wait_s: float) -> None:
        """Look the default peer's host name up in a thread until it resolves: in a compose
        deployment the ground container starts after its airframes, and a failing lookup
        can take seconds, which an event loop must not wait for."""
        self.unresolved = (host, port)
        found: list[Address] = []

        def lookup() -> None:
            while True:
                try:
                    found.append((socket.gethostbyname(host), port))
                    return
                except OSError:
                    time.sleep(RESOLVE_RETRY_S)

        self._found = found
        t = threading.Thread(target=lookup, name=f"resolve-{host}", daemon=True)
        t.start()
        t.join(first_wait_s)
        self.install_resolved()

    def install_resolved(self) -> None:
        """Use the background lookup's address once it is there."""
        if self.unresolved is None or not self._found:
            return
        addr = self._found[0]
        log.info("%s link: %s resolved to %s:%d", self.name, self.unresolved[0], *addr)
        self.unresolved = None
        self.set_default_peer(addr)

    def add_peer(self, addr: Address, now: float) -> None:
        """A peer that just sent a checked frame: add it or refresh its time."""
        last = self.peers.get(addr)
        if last is not None:
            if last != math.inf:
                self.peers[addr] = now
            return
        if len(self.peers) >= self.max_peers:
            old = min((a for a, t in self.peers.items() if t != math.inf),
                      key=lambda a: self.peers[a], default=None)
            if old is None:
                return
            del self.peers[old]
        self.peers[addr] = now
        self.peer_list = list(self.peers)

    def expire_peers(self, now: float) -> None:
        gone = [a for a, t in self.peers.items()
                if t != math.inf and now - t > self.peer_expiry_s]
        for a in gone:
            del self.peers[a]
        if gone:
            self.peer_list = list(self.peers)

    # -- sending --------------------------------------------------------------------------
    def _stamp(self) -> None:
        """Signing: the next frame's timestamp is max(last + 1, now) (the encoder adds 1)."""
        if self.signing:
            s = self.mav.signing
            ts = signing_timestamp()
            if ts > s.timestamp:
                s.timestamp = ts

    def pack(self, msg) -> bytes:
        """The frame of a pymavlink message; takes a sequence number."""
        self._stamp()
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def pack_payload(self, msgid: int, crc_extra: int, payload: bytes) -> bytes:
        """The frame of wire-order payload bytes (``protocol.framing.frame_v2``); takes a
        sequence number."""
        self._stamp()
        buf = frame_v2(self.mav, msgid, crc_extra, payload)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        return buf

    def tx_failed(self, exc: Exception) -> None:
        """A message that could not be built or packed: counted, never raised."""
        self.tx_pack_errors += 1
        if self.on_tx_error is not None:
            self.on_tx_error(exc)

    def send(self, msg) -> None:
        """Pack ``msg`` and send it to every peer (a packing error, e.g. a float32 overflow
        or a value out of its field's range, is counted by :meth:`tx_failed`)."""
        try:
            buf = self.pack(msg)
        except (struct.error, OverflowError, ValueError, TypeError, AttributeError) as exc:
            self.tx_failed(exc)
            return
        self.send_bytes(buf)

    def reply(self, msg, addr: Address) -> None:
        """An answer to a request from ``addr``: to every peer, and to ``addr`` once if it
        is not one (an unauthenticated asker gets its answer, never the streams)."""
        try:
            buf = self.pack(msg)
        except (struct.error, OverflowError, ValueError, TypeError, AttributeError) as exc:
            self.tx_failed(exc)
            return
        self.send_bytes(buf)
        if addr not in self.peers:
            self.send_to(buf, addr)

    def send_payload(self, msgid: int, crc_extra: int, payload: bytes) -> None:
        """Frame ``payload`` and send it to every peer (the per-step ODOMETRY)."""
        self.send_bytes(self.pack_payload(msgid, crc_extra, payload))

    def send_bytes(self, buf: bytes) -> None:
        """Send a framed datagram to every peer (send errors are counted, not raised)."""
        sock = self.sock
        for addr in self.peer_list:
            try:
                sock.sendto(buf, addr)
                self.tx_frames += 1
            except OSError:
                self.tx_errors += 1

    def send_to(self, buf: bytes, addr: Address) -> None:
        """Send a framed datagram to one address."""
        try:
            self.sock.sendto(buf, addr)
            self.tx_frames += 1
        except OSError:
            self.tx_errors += 1

    # -- receiving ------------------------------------------------------------------------
    def refuse(self, why: str) -> None:
        """Count a refused datagram, frame or byte run (``rx_refused``, ``on_refused``)."""
        self.rx_refused[why] += 1
        if self.on_refused is not None:
            self.on_refused(why)

    def recv(self, size: int = 65535) -> tuple[bytes, Address] | None:
        """The next datagram waiting on the socket, or None."""
        try:
            return self.sock.recvfrom(size)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:  # e.g. ICMP port unreachable reported on a UDP socket
            self.refuse("socket")
            return None

    def frames(self, data: bytes, msgids: Collection[int] | None = None) -> Iterator[Frame]:
        """The frames of a datagram that pass the checksum and (with signing) the signature
        checks; what is refused is counted by reason (:meth:`refuse`). With ``msgids``,
        valid frames of other messages are skipped before the signature check, uncounted
        (a receiver that waits for one message)."""
        verifier = self.verifier
        for item in scan_frames(data):
            if not isinstance(item, Frame):
                self.refuse(item.kind)
                continue
            if msgids is not None and item.msgid not in msgids:
                continue
            if verifier is not None and not self.verified(item.data):
                continue
            yield item

    def verified(self, frame: bytes) -> bool:
        """A signing link's check of one whole frame (the hash, then its stream's
        timestamp; ``StreamVerifier.check``), a refusal counted (:meth:`refuse`). The fast
        paths of datagrams holding one frame call it as :meth:`frames` does."""
        why = self.verifier.check(frame, bool(frame[2] & 1), frame[5], frame[6])
        if why is not None:
            self.refuse(why)
            return False
        return True

    def decode(self, frame: Frame):
        """The pymavlink message of a checked frame, or None (refused as "decode") when
        pymavlink refuses what the scan accepted. ``get_signed()`` is True for a frame
        whose signature the link verified."""
        try:
            msg = self._rxd.decode(bytearray(frame.data))
        except Exception:  # noqa: BLE001 - pymavlink raises plain Exceptions
            self.refuse("decode")
            return None
        if self.verifier is not None and frame.signed:  # verified by frames(): say so, as
            msg._signed = True  # pymavlink's own check would (``get_signed()``)
            msg._link_id = frame.data[-13]
        return msg

    # -- lifetime -------------------------------------------------------------------------
    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:  # pragma: no cover
            pass


__all__ = ["MavlinkLink", "udp_socket", "PEER_EXPIRY_S", "MAX_PEERS", "RESOLVE_RETRY_S"]
