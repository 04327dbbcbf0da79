"""UDP datagrams with a forged source address, and copies of other processes' datagrams
(raw IPv4 sockets; both need CAP_NET_RAW).

An attacker on the host or on the path can make a datagram look as if it came from the
genuine peer's address and port, which defeats any address-based filter (pinning a link to
its peer): only the MAVLink 2 signature is left. The same attacker can read the genuine
frames and replay them. ``quadswarm fuzz`` uses both, when it may open raw sockets, to reach
the receivers' parsers and verifiers behind their pinning.
"""

from __future__ import annotations

import socket
import struct

IPV4_HEADER = struct.Struct("!BBHHHBBH4s4s")
UDP_HEADER = struct.Struct("!HHHH")
TTL = 64


class SpoofedSender:
    """Sends UDP datagrams from a chosen ``(host, port)``; :meth:`open` returns None when
    raw sockets are not allowed here."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    @classmethod
    def open(cls) -> SpoofedSender | None:
        try:
            return cls(socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW))
        except OSError:  # not root / no CAP_NET_RAW
            return None

    def sendto(self, data: bytes, source: tuple[str, int], dest: tuple[str, int]) -> None:
        """One datagram ``source -> dest`` (the kernel fills the IP checksum and length;
        a UDP checksum of 0 means none, allowed over IPv4)."""
        udp = UDP_HEADER.pack(source[1], dest[1], UDP_HEADER.size + len(data), 0)
        ip = IPV4_HEADER.pack(0x45, 0, IPV4_HEADER.size + len(udp) + len(data), 0, 0, TTL,
                              socket.IPPROTO_UDP, 0, socket.inet_aton(source[0]),
                              socket.inet_aton(dest[0]))
        try:
            self.sock.sendto(ip + udp + data, (dest[0], 0))
        except OSError:  # buffer full: the datagram is lost, as on a wire
            pass

    def close(self) -> None:
        self.sock.close()


class Sniffer:
    """Copies of the UDP datagrams arriving on this host (a raw socket sees them all);
    :meth:`open` returns None when raw sockets are not allowed here."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock

    @classmethod
    def open(cls) -> Sniffer | None:
        try:
            s = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_UDP)
        except OSError:
            return None
        s.setblocking(False)
        return cls(s)

    def poll(self, max_packets: int = 64):
        """Up to ``max_packets`` waiting datagrams as ``(src_port, dst_port, payload)``."""
        for _ in range(max_packets):
            try:
                pkt = self.sock.recv(65535)
            except OSError:  # nothing waiting
                return
            ihl = (pkt[0] & 0x0F) * 4
            if len(pkt) < ihl + UDP_HEADER.size:
                continue
            sport, dport, _, _ = UDP_HEADER.unpack_from(pkt, ihl)
            yield sport, dport, pkt[ihl + UDP_HEADER.size:]

    def close(self) -> None:
        self.sock.close()
