"""Which aircraft of the swarm an agent still counts as neighbours.

A neighbour whose liveliness token goes away, or (real time) whose samples stop, is
*dropped*: a departed agent's airframe fails safe on its own (hover thrust or motor cut),
and keeping a stale estimate as an obstacle would move the swarm's references for an
aircraft nobody controls. A dropped aircraft whose samples come again is taken back.
Departures are kept for the summary.
"""

from __future__ import annotations

import numpy as np


class Membership:
    """The present aircraft of the swarm as this process sees them (module docstring)."""

    def __init__(self, all_ids: list[int]) -> None:
        self.all_ids = list(all_ids)
        self.dropped: set[int] = set()
        self.departures: list[dict] = []
        self._nbs_cache: dict = {}
        self._use_cache: dict = {}

    def drop(self, aircraft_id: int, **record) -> None:
        """Drop an aircraft; ``record`` (how it was noticed, when) goes to the summary."""
        self.departures.append({"aircraft": aircraft_id, **record})
        self.dropped.add(aircraft_id)

    def record(self, aircraft_id: int, **record) -> None:
        """Record a departure without dropping the aircraft (its samples decide, e.g. a
        real-time neighbour too far out of step to be extrapolated)."""
        self.departures.append({"aircraft": aircraft_id, **record})

    def heard(self, aircraft_id: int) -> None:
        """A sample of ``aircraft_id`` arrived: a dropped aircraft came back."""
        if aircraft_id in self.dropped:
            self.dropped.discard(aircraft_id)

    def neighbours(self, aircraft_id: int) -> list[int]:
        """Every other aircraft still present, ascending ids (the order the centralised
        controller sums in). Neighbours are known only through Zenoh, also those whose
        agent runs in this process."""
        key = (aircraft_id, frozenset(self.dropped))
        nbs = self._nbs_cache.get(key)
        if nbs is None:
            nbs = [i for i in self.all_ids if i != aircraft_id and i not in self.dropped]
            self._nbs_cache[key] = nbs
        return nbs

    def use_mask(self, local_ids: list[int]) -> tuple[np.ndarray, list[int]]:
        """The neighbour mask (n, N) of the agents ``local_ids`` and the aircraft whose
        samples some of them read."""
        key = frozenset(self.dropped)
        got = self._use_cache.get(key)
        if got is None:
            use = np.array([[j != a and j not in self.dropped for j in self.all_ids]
                            for a in local_ids])
            got = self._use_cache[key] = (use, np.flatnonzero(use.any(axis=0)).tolist())
        return got


__all__ = ["Membership"]
