"""Where a lockstep ground's step goes: wall time of the loop by phase (the summary's
``step_profile``, printed by ``quadswarm bench run``).

A few ``perf_counter`` reads per step (well under a microsecond each), always on, so every
run says where its time went on the machine it ran on:

- ``telemetry``: the airframes' datagrams read, verified and decoded, the order-1 samples
  published and taken (per aircraft, as the telemetry comes in);
- ``zenoh_in``: other processes' samples taken from the session;
- ``control``: the compiled passes of the three rounds (and the pair activity);
- ``publish``: the derivative rounds' samples encoded, published and taken;
- ``command``: the command frames made, signed and sent, and their bookkeeping;
- ``records``: the step's statistics and log rows (deferred until nothing waits);
- ``status``: the once-a-second status, progress and streamed log;
- ``waiting``: the rest of the loop's wall time — polling for datagrams and samples that
  have not come yet, i.e. the airframes' steps, the network and the other processes.

Two parts of those phases are kept apart as well (``INNER``; not added to the loop's time
again): ``kernels``, the wall time inside the compiled passes of ``control`` (no Python but
their calls), and ``derivative_puts``, Zenoh's ``put`` of the rounds-2 and 3 samples inside
``publish``. Both lie on every step's critical path (between the step's last telemetry and
its first command); ``quadswarm bench run`` adds them to the floor of the chain
(``ground.bench.bound``).
"""

from __future__ import annotations

PHASES = ("telemetry", "zenoh_in", "control", "publish", "command", "records", "status")
INNER = ("kernels", "derivative_puts")


class StepProfile:
    """Seconds of the loop by phase (module docstring); ``s[name] += dt``."""

    def __init__(self) -> None:
        self.s: dict[str, float] = dict.fromkeys(PHASES, 0.0)
        self.inner: dict[str, float] = dict.fromkeys(INNER, 0.0)

    def reset(self) -> None:
        """From now on (the loop starts: the start-up's polls are not steps)."""
        for d in (self.s, self.inner):
            for k in d:
                d[k] = 0.0

    def report(self, loop_wall_s: float, steps: int) -> dict:
        """Microseconds per step of each phase and ``waiting``, the steps counted, and the
        ``INNER`` parts (``inner``: their microseconds per step)."""
        steps = max(1, steps)
        out = {k: round(1e6 * v / steps, 1) for k, v in self.s.items()}
        out["waiting"] = round(1e6 * max(0.0, loop_wall_s - sum(self.s.values())) / steps, 1)
        out["steps"] = steps
        out["inner"] = {k: round(1e6 * v / steps, 1) for k, v in self.inner.items()}
        return out


__all__ = ["INNER", "PHASES", "StepProfile"]
