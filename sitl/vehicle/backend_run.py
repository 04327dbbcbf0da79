"""The process around a simulator backend (``--backend px4|ardupilot``): the ready line,
serving until SIGINT/SIGTERM, the stopped line with the counters. One place for both."""

from __future__ import annotations

import logging
import socket
from collections.abc import Callable

from sitl.vehicle.config import AirframeConfig
from sitl.vehicle.loop import stopped_by_signals

log = logging.getLogger("quadswarm.airframe")


def serve_until_signal(backend: str, cfg: AirframeConfig, af, sock: socket.socket,
                       serve: Callable[[object, socket.socket], None], detail: str) -> int:
    """Print ``quadswarm-airframe ready backend=.. instance=.. port=..``, run
    ``serve(af, sock)`` until SIGINT/SIGTERM, close ``sock``, print the stopped line with
    ``af.t_s`` and ``af.summary()``; exit code 0. ``detail``: for the log line."""
    bound = sock.getsockname()[1]
    line = f"quadswarm-airframe ready backend={backend} instance={cfg.instance} port={bound}"
    try:
        with stopped_by_signals():
            print(line, flush=True)
            log.info("%s (%s, %s)", line, cfg.label or "-", detail)
            serve(af, sock)
    finally:
        sock.close()
        summary = af.summary()
        print(f"quadswarm-airframe stopped backend={backend} t={af.t_s:.6f} "
              f"counters={summary}", flush=True)
        log.info("%s airframe stopped at t=%.3f s, counters %s", backend, af.t_s, summary)
    return 0


__all__ = ["serve_until_signal"]
