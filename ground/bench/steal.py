"""CPU steal on a virtual machine: the time the hypervisor gave to other guests while a
benchmark ran (``/proc/stat``). On a shared VM it is why two runs of the same code differ;
the benches report it with their ratios."""

from __future__ import annotations

import math


def cpu_times() -> list[int] | None:
    """The machine's CPU time counters (``/proc/stat``'s ``cpu`` line, clock ticks), None
    where there are none."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def steal_percent(before: list[int] | None, after: list[int] | None) -> float:
    """Of the CPU time between two :func:`cpu_times`, the percentage the hypervisor gave to
    other guests (steal): on a shared VM the reason two runs of the same code differ."""
    if before is None or after is None or len(before) < 8:
        return math.nan
    d = [b - a for a, b in zip(before, after, strict=False)]
    total = sum(d[:8])  # user .. steal (guest time is inside user)
    return 100.0 * d[7] / total if total > 0 else math.nan


__all__ = ["cpu_times", "steal_percent"]
