"""The references of this process's agents: the swarm centre's jet plus each agent's
formation offset (``eta_id`` and 4 derivatives), and the yaw reference jet (``psi_d`` and
2 derivatives), cached for the few times in flight (the next step's are made while its
telemetry is awaited, off the lockstep's critical path).

With the control period known (``period_us``), the jets of the next :data:`BLOCK_STEPS`
control times are evaluated in one compiled call (``ground.sim.reference_kernel``, the
Python classes' arithmetic operation for operation: the same bits) instead of the Python
objects once a step. The block's times are those the ground asks for, ``time_usec * 1e-6``
of the airframes' whole-microsecond clocks; any other time is evaluated on its own."""

from __future__ import annotations

import numpy as np

from ground.sim.reference_kernel import compile_reference, reference_at_times

_CACHE_SIZE = 4
#: control steps of one compiled block of references (~1 s at 250 Hz), the first
#: BLOCK_BACK of them before the time that asked for it (in real time the agents of a
#: process are a step or two apart: one slightly behind needs no block of its own)
BLOCK_STEPS = 256
BLOCK_BACK = 4


class LocalReferences:
    """References of the agents of ``instances`` (in that order) from ``model.reference``
    (:class:`ground.sim.model.SwarmModel`); ``period_us``: the control step (0: every time
    from the Python objects)."""

    def __init__(self, model, offsets_m: np.ndarray, instances: list[int],
                 period_us: int = 0) -> None:
        self.reference = model.reference
        self.offsets_m = np.asarray(offsets_m, dtype=float)[instances]
        self.row = {inst: r for r, inst in enumerate(instances)}
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self.period_us = int(period_us)
        self._compiled = compile_reference(self.reference) if self.period_us > 0 else None
        self._block: dict[float, int] = {}  # time -> row of the block's jets
        self._block_us = (0, -1)  # the block's first and last time, us
        self._centre = self._yaw = None
        self.blocks_made = 0

    @classmethod
    def of_scenario(cls, scenario, model, instances: list[int]) -> LocalReferences:
        """The references of a scenario's ``instances``, in blocks of the scenario's control
        step (the airframes' period, rounded as :attr:`Agent.period_us` rounds it)."""
        return cls(model, scenario.reference.offsets_m, instances,
                   period_us=int(round(1e6 / scenario.control_rate_hz)))

    def _jets(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The centre's (5, 3) and the yaw's (3,) jets at t."""
        j = self._block.get(t)
        if j is None and self._compiled is not None:
            t_us = round(t * 1e6)
            first, last = self._block_us
            # a new block for a time of the airframes' clock beyond the block (one inside
            # it but off its grid is evaluated alone: no block per odd time)
            if t_us * 1e-6 == t and not first <= t_us <= last:
                back = min(BLOCK_BACK, max(0, t_us) // self.period_us)
                times_us = t_us + self.period_us * np.arange(-back, BLOCK_STEPS - back,
                                                             dtype=np.int64)
                times = times_us.astype(float) * 1e-6  # as the callers' int * 1e-6
                self._centre, self._yaw = reference_at_times(self._compiled, times)
                self._block = {float(x): i for i, x in enumerate(times)}
                self._block_us = (int(times_us[0]), int(times_us[-1]))
                self.blocks_made += 1
                j = back
        if j is not None:
            return self._centre[j], self._yaw[j]
        ref = self.reference
        return ref.centre.derivatives(t), ref.yaw.derivatives(t)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The agents' references (n, 5, 3) and the yaw reference jet (3,) at time t (s)."""
        got = self._cache.get(t)
        if got is None:
            centre, yaw = self._jets(t)
            eta = np.repeat(centre[None], len(self.offsets_m), axis=0)
            eta[:, 0] += self.offsets_m
            got = (eta, yaw.copy())
            if len(self._cache) > _CACHE_SIZE:
                self._cache.clear()
            self._cache[t] = got
        return got

    def of(self, instance: int, t: float) -> tuple[np.ndarray, np.ndarray]:
        """One agent's reference (5, 3) and the yaw jet at time t."""
        eta, psi = self.at(t)
        return eta[self.row[instance]], psi


__all__ = ["LocalReferences", "BLOCK_BACK", "BLOCK_STEPS"]
