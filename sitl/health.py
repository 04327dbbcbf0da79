"""``quadswarm health``: is an airframe answering MAVLink? (the compose healthcheck)

    quadswarm health --port 14580 [--host 127.0.0.1] [--timeout 3] [--signing-key-file F]

From an ephemeral UDP socket it sends the airframe's local port a MAVLink 2 HEARTBEAT (as a
GCS) and a COMMAND_LONG MAV_CMD_REQUEST_MESSAGE for HEARTBEAT, repeated every 0.5 s (UDP may
drop a datagram), and exits 0 as soon as a HEARTBEAT of a vehicle arrives, 1 (with the
reason on stderr) if none does within the timeout. The airframe answers REQUEST_MESSAGE at
once to the address that asked (without signing it sends the asker no streams), in lockstep
before the ground agent's first command as well as in real time, so a healthy airframe
answers in milliseconds. With signing (``--signing-key-file`` or the airframe's own
``QUADSWARM_SIGNING_KEY_FILE`` / ``QUADSWARM_SIGNING_KEY``) the probe signs its frames and
accepts only correctly signed answers.
"""

from __future__ import annotations

import argparse
import select
import socket
import sys
import time
from dataclasses import dataclass

from protocol import ports
from protocol.link import MavlinkLink
from protocol.mavlink import M
from protocol.signing import (
    SIGNING_KEY_ENV,
    SIGNING_KEY_FILE_ENV,
    SigningKeyError,
    load_signing_key,
)

DEFAULT_TIMEOUT_S = 3.0
RETRY_S = 0.5
#: The probe's own MAVLink ids: the ground's system id with its own component and signing
#: link, so its signed stream never shares replay-protection state with the ground agent's.
PROBE_COMPONENT_ID = M.MAV_COMP_ID_USER1
PROBE_LINK_ID = 7
_HEARTBEAT = (M.MAVLINK_MSG_ID_HEARTBEAT,)


@dataclass
class ProbeResult:
    ok: bool
    message: str
    sysid: int | None = None
    elapsed_s: float = 0.0


def probe(port: int, host: str = "127.0.0.1", timeout_s: float = DEFAULT_TIMEOUT_S,
          key: bytes | None = None) -> ProbeResult:
    """Ask the airframe at ``host:port`` for a HEARTBEAT; see the module docstring."""
    t0 = time.monotonic()
    end = t0 + timeout_s
    try:
        addr = socket.getaddrinfo(host, port, socket.AF_INET, socket.SOCK_DGRAM)[0][4]
    except OSError as exc:
        return ProbeResult(False, f"cannot resolve {host}: {exc}")
    sent = datagrams = refused = 0
    # a connected socket: the kernel picks the source address and reports ICMP
    # port-unreachable, so "nothing listening" is told apart from "no answer"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect(addr)
        link = MavlinkLink(sock, ports.GROUND_SYSTEM_ID, PROBE_COMPONENT_ID, key=key,
                           link_id=PROBE_LINK_ID, name="health")
        mav = link.mav
        heartbeat = mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                         M.MAV_STATE_ACTIVE)
        # target 0/0: the probe does not know the airframe's system id, the airframe
        # accepts broadcast commands
        request = mav.command_long_encode(0, 0, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                          float(M.MAVLINK_MSG_ID_HEARTBEAT), 0, 0, 0, 0, 0, 0)
        next_send = 0.0
        now = time.monotonic()
        while sent == 0 or (now := time.monotonic()) < end:  # always one request
            if now >= next_send:
                for msg in (heartbeat, request):
                    try:
                        sock.send(link.pack(msg))
                    except ConnectionRefusedError:
                        refused += 1
                sent += 1
                next_send = now + RETRY_S
            r, _, _ = select.select([sock], [], [], max(0.0, min(end, next_send) - now))
            if not r:
                continue
            try:
                data = sock.recv(65535)
            except ConnectionRefusedError:
                refused += 1
                continue
            datagrams += 1
            for frame in link.frames(data, msgids=_HEARTBEAT):
                m = link.decode(frame)
                if m is None or m.type == M.MAV_TYPE_GCS:
                    continue
                sysid = m.get_srcSystem()
                dt = time.monotonic() - t0
                return ProbeResult(True, f"{host}:{port} is up: system {sysid}, type "
                                         f"{m.type}, state {m.system_status} "
                                         f"({dt * 1000:.0f} ms)", sysid, dt)
        r = link.rx_refused
        bad = r["unsigned"] + r["badsig"] + r["replay"] + r["decode"]
    why = [f"no HEARTBEAT from {host}:{port} within {timeout_s:g} s",
           f"{sent} request(s) sent", f"{datagrams} datagram(s) received"]
    if refused:
        why.append(f"port unreachable {refused} time(s): nothing listening on {host}:{port}?")
    if bad:
        why.append(f"{bad} heartbeat(s) with a bad or missing signature: wrong key?")
    return ProbeResult(False, "; ".join(why), None, time.monotonic() - t0)


def add_health_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, required=True,
                   help=f"the airframe's local UDP port ({ports.PX4_OFFBOARD_LOCAL_BASE}+I)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S")
    p.add_argument("--signing-key-file", default=None,
                   help=f"signing key (also ${SIGNING_KEY_FILE_ENV} or ${SIGNING_KEY_ENV})")


def main_health(args: argparse.Namespace) -> int:
    try:
        key = load_signing_key(args.signing_key_file)
    except (SigningKeyError, OSError) as exc:
        print(f"quadswarm health: signing key: {exc}", file=sys.stderr)
        return 1
    if not 1 <= args.port <= 65535 or not args.timeout > 0:
        print(f"quadswarm health: need a port in 1..65535 and a timeout > 0, got "
              f"{args.port} and {args.timeout}", file=sys.stderr)
        return 1
    res = probe(args.port, args.host, args.timeout, key)
    if res.ok:
        print(f"quadswarm health: {res.message}")
        return 0
    print(f"quadswarm health: unhealthy: {res.message}", file=sys.stderr)
    return 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="quadswarm health", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_health_arguments(p)
    return main_health(p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
