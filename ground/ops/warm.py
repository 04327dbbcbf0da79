"""Compile the swarm's numba kernels once, before a launcher starts its processes.

numba compiles a kernel at its first call and keeps it in its on-disk cache. After an
install (or any change to the kernels' sources) the cache is empty: every airframe process
then compiles the same physics and autopilot at once (~30 s of CPU each), N of them sharing
the machine's cores, while the ground's start-up timeout runs. Compiled here, in one
process, the children load the cache instead (well under a second each). With a warm cache
this costs the loads only.
"""

from __future__ import annotations

import sys
import threading
import time

from ground.ops.vehicle import airframe_config_from_scenario
from ground.service.references import LocalReferences
from ground.service.warm import warm_kernels, warm_lockstep_kernels, warm_records_kernels
from ground.sim.model import SwarmModel
from sitl.vehicle.vehicle import Airframe

#: a warm-up longer than this was a compile: worth a line on stderr
COMPILE_NOTICE_S = 3.0


def warm_caches(scenario, announce: str | None = None) -> float:
    """Compile (or load) the kernels an airframe and a ground process of ``scenario`` run:
    the vehicle's physics and autopilot, the ground's controller (per agent and batched).
    The types, not the values, decide what is compiled, so aircraft 1 stands for all.
    ``announce``: a program name; when the warm-up turns out to be a compile, say so on
    stderr while it runs and when it is done. Returns the seconds it took."""
    t0 = time.perf_counter()
    notice = None
    if announce:
        notice = threading.Timer(COMPILE_NOTICE_S, lambda: print(
            f"{announce}: compiling the numba kernels (the first run after an install or "
            f"an update, about a minute on 2 cores; cached for the next runs) ...",
            file=sys.stderr, flush=True))
        notice.daemon = True
        notice.start()
    try:
        Airframe(airframe_config_from_scenario(scenario, 0)).compile()
        model = SwarmModel(scenario)
        refs = LocalReferences.of_scenario(scenario, model, [0])  # its compiled blocks too
        warm_kernels(scenario, scenario.controller, refs, 0)
        warm_lockstep_kernels(scenario, scenario.controller, refs, 0)
        warm_records_kernels(model)
    finally:
        if notice is not None:
            notice.cancel()
    took = time.perf_counter() - t0
    if announce and took > COMPILE_NOTICE_S:
        print(f"{announce}: kernels compiled in {took:.0f} s", file=sys.stderr, flush=True)
    return took


__all__ = ["COMPILE_NOTICE_S", "warm_caches"]
