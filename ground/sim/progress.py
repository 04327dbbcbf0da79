"""A one-line progress bar of a simulation on stderr (silent when not a TTY or quiet)."""

from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress bar on stderr; silent when stderr is not a TTY or quiet."""

    def __init__(self, total_s: float, label: str, enabled: bool | None = None) -> None:
        self.total = total_s
        self.label = label
        self.stream = sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self._last = -1.0
        self._t0 = time.perf_counter()

    def update(self, t: float) -> None:
        if not self.enabled or time.perf_counter() - self._last < 0.2:
            return
        self._last = time.perf_counter()
        frac = min(1.0, t / self.total) if self.total > 0 else 1.0
        bar = "#" * int(30 * frac)
        wall = time.perf_counter() - self._t0
        self.stream.write(
            f"\r{self.label} [{bar:<30}] t={t:7.2f}/{self.total:.0f} s  wall {wall:6.1f} s"
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
