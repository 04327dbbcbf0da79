"""Real-time control (``--realtime``): each agent on its own telemetry, neighbours
extrapolated.

Each agent computes on every telemetry arrival with the newest neighbour samples,
extrapolated to its own time with their derivatives, and publishes one order-3 sample per
step (its acceleration and jerk from that computation). A neighbour whose samples stop for
``--neighbour-timeout`` (0.5 s, on the wall clock and in simulation time) is dropped from
the neighbour set with a warning (:mod:`ground.service.membership`).

Extrapolation is bounded: a neighbour sample more than ``--max-extrapolation`` (0.5 s)
away from the agent's own time, ahead or behind, is not used; the neighbour counts as
departed (recorded once per neighbour while it is still sending, ``via: "out of step"``;
a neighbour that went silent is the timeout's) until its samples are in step again. An
airframe that was stopped for seconds thus rejoins only when its telemetry has caught up,
never as a phantom extrapolated seconds ahead.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ground.service.agent import Agent
from ground.service.bus import SwarmBus
from ground.service.membership import Membership
from ground.service.records import Records
from ground.service.references import LocalReferences
from protocol.zenoh_schema import StateSample
from sitl.model.state import POS, QUAT, RATE, VEL

log = logging.getLogger("quadswarm.ground")

#: the default bound of neighbour extrapolation, s (``--max-extrapolation``)
MAX_EXTRAPOLATION_S = 0.5


class RealTime:
    """The real-time controller of this process's agents (module docstring)."""

    def __init__(self, bus: SwarmBus, records: Records, references: LocalReferences,
                 members: Membership, *, duration_s: float, neighbour_timeout_s: float,
                 max_extrapolation_s: float = MAX_EXTRAPOLATION_S) -> None:
        self.bus = bus
        self.records = records
        self.references = references
        self.members = members
        self.duration_s = duration_s
        self.neighbour_timeout_s = neighbour_timeout_s
        self.max_extrapolation_s = max_extrapolation_s
        self.latest: dict[int, tuple[StateSample, float]] = {}  # newest sample per id
        # (agent, neighbour) pairs too far apart in time to use the neighbour's samples
        self.out_of_step: set[tuple[int, int]] = set()
        self.out_of_step_samples = 0  # neighbour samples not used for that (summary)
        self.max_extrapolated_s = 0.0  # the furthest a used sample was aged, s (summary)

    def on_sample(self, s: StateSample) -> None:
        """The newest sample of each aircraft."""
        self.members.heard(s.aircraft_id)
        self.latest[s.aircraft_id] = (s, time.monotonic())

    def _present(self, agent: Agent) -> tuple[list[int], list[StateSample]]:
        """The neighbours heard from recently, their samples aged to the agent's time."""
        now = time.monotonic()
        members = self.members
        timeout = self.neighbour_timeout_s
        ids, samples = [], []
        for j in members.neighbours(agent.aircraft_id):
            got = self.latest.get(j)
            if got is None:
                continue
            s, t_rx = got
            # Silent both on the wall clock and in simulation time (a stall of this process
            # alone is not a neighbour's silence).
            if now - t_rx > timeout and agent.time_s - s.time_s > timeout:
                if j not in members.dropped:
                    log.warning("aircraft %d silent for %.2f s: dropped from the neighbour "
                                "set", j, now - t_rx)
                    members.drop(j, wall_s=now, via="timeout", time_s=agent.time_s)
                continue
            lag = abs(agent.time_s - s.time_s)
            if lag > self.max_extrapolation_s:
                self.out_of_step_samples += 1
                # Out of step = still sending, but at another time (e.g. an airframe that
                # was stopped and resumed); a neighbour whose samples just stopped is the
                # timeout's above, once its silence is long enough.
                sending = now - t_rx < 0.5 * timeout
                pair = (agent.aircraft_id, j)
                if sending and pair not in self.out_of_step:
                    self.out_of_step.add(pair)
                    log.warning("aircraft %d: neighbour %d out of step by %.2f s: not "
                                "extrapolated, treated as departed until in step",
                                agent.aircraft_id, j, agent.time_s - s.time_s)
                    if not any(p[1] == j for p in self.out_of_step if p != pair):
                        members.record(j, wall_s=now, via="out of step",
                                       time_s=agent.time_s, seen_by=agent.aircraft_id,
                                       lag_s=agent.time_s - s.time_s)
                continue
            if (agent.aircraft_id, j) in self.out_of_step:
                self.out_of_step.discard((agent.aircraft_id, j))
                log.warning("aircraft %d: neighbour %d in step again: re-admitted",
                            agent.aircraft_id, j)
            if lag > self.max_extrapolated_s:
                self.max_extrapolated_s = lag
            ids.append(j)
            samples.append(extrapolate(s, agent.time_s))
        return ids, samples

    def command(self, agent: Agent) -> None:
        """The agent's command of its new telemetry, its record and its order-3 sample."""
        ids, samples = self._present(agent)
        X = agent.state
        eta_d, psi_d = self.references.of(agent.instance, agent.time_s)
        P = _stack(samples, "position_m")
        V = _stack(samples, "velocity_m_s")
        A = _stack(samples, "acceleration_m_s2")
        Jk = _stack(samples, "jerk_m_s3")
        c = agent.control
        p, v, q, w = X[POS], X[VEL], X[QUAT], X[RATE]
        agent.acc = c.pass_acceleration(p, v, q, w, P, V, eta_d, psi_d)
        agent.jerk = c.pass_jerk(p, v, q, w, agent.acc, P, V, A, eta_d, psi_d)
        rotors, sat = c.command(p, v, q, w, agent.acc, agent.jerk, P, V, A, Jk, eta_d, psi_d)
        if not np.all(np.isfinite(rotors)):
            rotors = np.zeros(4)  # never command NaN; the airframe would drop it anyway
        frame = agent.controls_message(rotors)
        agent.send_bytes(frame)
        self.records.latency_us.append(
            agent.commanded(rotors, frame, time.perf_counter(), self.duration_s))
        self.records.record([agent], agent.time_s, agent.step, X[None, :], rotors[None, :],
                            np.array([sat]), c.s1[None, :], c.diag[None, :], P,
                            np.ones((1, len(P)), dtype=bool), np.array(ids, dtype=np.int64))
        self.bus.publish(agent.sample(3), agent.aircraft_id)
        agent.round = 0


def _stack(samples: list[StateSample], name: str) -> np.ndarray:
    if not samples:
        return np.zeros((0, 3))
    return np.array([getattr(s, name) for s in samples], dtype=float)


def extrapolate(s: StateSample, t: float) -> StateSample:
    """A neighbour sample aged to time t with its derivatives (Taylor to the jerk)."""
    dt = t - s.time_s
    a = s.acceleration_m_s2 if s.order >= 2 else np.zeros(3)
    j = s.jerk_m_s3 if s.order >= 3 else np.zeros(3)
    if dt == 0.0:
        return StateSample(s.aircraft_id, s.sequence, t, s.position_m, s.velocity_m_s,
                           s.quaternion, s.body_rate_rad_s, a, j, 3, s.flags)
    p = s.position_m + s.velocity_m_s * dt + a * dt ** 2 / 2 + j * dt ** 3 / 6
    v = s.velocity_m_s + a * dt + j * dt ** 2 / 2
    return StateSample(s.aircraft_id, s.sequence, t, p, v, s.quaternion, s.body_rate_rad_s,
                       a + j * dt, j, 3, s.flags)


__all__ = ["RealTime", "extrapolate", "MAX_EXTRAPOLATION_S"]
