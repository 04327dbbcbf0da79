"""The references of this process's agents: the swarm centre's jet plus each agent's
formation offset (``eta_id`` and 4 derivatives), and the yaw reference jet (``psi_d`` and
2 derivatives), cached for the few times in flight (the next step's are made while its
telemetry is awaited, off the lockstep's critical path)."""

from __future__ import annotations

import numpy as np

_CACHE_SIZE = 4


class LocalReferences:
    """References of the agents of ``instances`` (in that order) from ``model.reference``
    (:class:`ground.sim.model.SwarmModel`)."""

    def __init__(self, model, offsets_m: np.ndarray, instances: list[int]) -> None:
        self.reference = model.reference
        self.offsets_m = np.asarray(offsets_m, dtype=float)[instances]
        self.row = {inst: r for r, inst in enumerate(instances)}
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The agents' references (n, 5, 3) and the yaw reference jet (3,) at time t (s)."""
        got = self._cache.get(t)
        if got is None:
            ref = self.reference
            eta = np.repeat(ref.centre.derivatives(t)[None], len(self.offsets_m), axis=0)
            eta[:, 0] += self.offsets_m
            got = (eta, ref.yaw.derivatives(t))
            if len(self._cache) > _CACHE_SIZE:
                self._cache.clear()
            self._cache[t] = got
        return got

    def of(self, instance: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One agent's reference (5, 3) and the yaw jet at time t."""
        eta, psi = self.at(t)
        return eta[self.row[instance]], psi


__all__ = ["LocalReferences"]
