"""The floor of the lockstep chain on this machine: the datagrams of a step and nothing else.

``null_chain(n)`` starts OS processes whose ``n`` sockets each answer one datagram with one
(the size of a signed ODOMETRY); the parent sends ``n`` datagrams (the size of a signed
HIL_ACTUATOR_CONTROLS) and takes ``n`` answers per step, all in Python on loopback, waiting
as ``quadswarm run`` does: spinning on non-blocking sockets with ``sched_yield()`` between
polls, or blocking. No MAVLink, no Zenoh, no physics, no control. What a step of the swarm
takes beyond this is the work of its processes, not the sockets and the process switches
(``quadswarm bench run`` prints both).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np

COMMAND_BYTES = 106  # HIL_ACTUATOR_CONTROLS, MAVLink 2, signed (four rotors, armed)
TELEMETRY_BYTES = 258  # ODOMETRY with its extensions, MAVLink 2, signed

_ANSWERER = """
import os, select, socket, sys
spin, k, size = sys.argv[1] == "1", int(sys.argv[2]), int(sys.argv[3])
socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(k)]
for s in socks:
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
print(" ".join(str(s.getsockname()[1]) for s in socks), flush=True)
out = bytes(size)
while True:
    if not spin:
        select.select(socks, [], [])
    idle = True
    for s in socks:
        try:
            d, peer = s.recvfrom(2048)
        except BlockingIOError:
            continue
        if d == b"q":
            sys.exit(0)
        idle = False
        s.sendto(out, peer)
    if idle and spin:
        os.sched_yield()
"""


def _wait_all(g: socket.socket, n: int, spin: bool, deadline: float) -> None:
    got = 0
    while got < n:
        try:
            g.recv(2048)
            got += 1
        except BlockingIOError:
            if spin:
                os.sched_yield()
            if time.monotonic() > deadline:
                raise TimeoutError(f"null chain: {got} of {n} answers") from None
        except TimeoutError:
            raise TimeoutError(f"null chain: {got} of {n} answers") from None


def null_chain(n: int, per_process: int = 1, steps: int = 2000, spin: bool = True,
               warm: int = 200) -> dict:
    """Wall time per step of ``n`` answering sockets, ``per_process`` of them in each
    process (as ``--airframes-per-process``; module docstring): the median and the mean
    over ``steps`` steps after ``warm`` steps, in microseconds, and the real-time factor a
    250 Hz lockstep could reach with that step and no work."""
    if n < 1 or per_process < 1 or steps < 1:
        raise ValueError("null_chain: n, per_process and steps must be at least 1")
    sizes = [min(per_process, n - i) for i in range(0, n, per_process)]
    kids = [subprocess.Popen([sys.executable, "-c", _ANSWERER, "1" if spin else "0", str(k),
                              str(TELEMETRY_BYTES)], stdout=subprocess.PIPE, text=True)
            for k in sizes]
    g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ports: list[int] = []
    try:
        ports = [int(p) for k in kids for p in k.stdout.readline().split()]
        g.bind(("127.0.0.1", 0))
        if spin:
            g.setblocking(False)
        else:
            g.settimeout(5.0)
        cmd = bytes(COMMAND_BYTES)
        dest = [("127.0.0.1", p) for p in ports]
        dts = []
        for k in range(warm + steps):
            t0 = time.perf_counter()
            for d in dest:
                g.sendto(cmd, d)
            _wait_all(g, n, spin, time.monotonic() + 5.0)
            if k >= warm:
                dts.append(time.perf_counter() - t0)
    finally:
        for p in ports:
            g.sendto(b"q", ("127.0.0.1", p))
        g.close()
        for k in kids:
            try:
                k.wait(5)
            except subprocess.TimeoutExpired:
                k.kill()
                k.wait()
    dt = np.array(dts)
    return {"sockets": n, "processes": len(kids), "spin": spin, "steps": steps,
            "median_us": float(np.median(dt) * 1e6), "mean_us": float(np.mean(dt) * 1e6),
            "real_time_factor_at_250_hz": float(0.004 / np.mean(dt))}


__all__ = ["null_chain", "COMMAND_BYTES", "TELEMETRY_BYTES"]
