"""The lockstep round machine of one ground process (the rounds: ``ground.service.service``).

Step k of every agent uses the neighbours' step-k data exactly. The agents of one process
go through the rounds together: once every one of them has its step-k telemetry and the
samples a round needs have arrived, one compiled call (:mod:`ground.control.batch`)
computes that round for all of them, each from its own state and the samples in the step's
table (bit for bit the per-agent passes). Samples are decoded straight into the step's
table (``protocol.zenoh_schema.decode_fields``); all commands go out before the step's
records are made.
"""

from __future__ import annotations

import time

import numpy as np

from ground.control.batch import BatchControl, normalised_controls, round_masks
from ground.service.agent import Agent
from ground.service.bus import SwarmBus
from ground.service.membership import Membership
from ground.service.records import Records
from ground.service.references import LocalReferences
from protocol.zenoh_schema import PAYLOAD_FLOATS, PAYLOAD_POS


class Lockstep:
    """The rounds of this process's agents (module docstring). ``round`` 0: waiting for
    every agent's telemetry of the next step; 1..3: that round's samples published, waiting
    for the neighbours'."""

    def __init__(self, agents: list[Agent], bus: SwarmBus, records: Records,
                 references: LocalReferences, members: Membership, *, duration_s: float,
                 spin_s: float) -> None:
        self.agents = agents
        self.bus = bus
        self.records = records
        self.references = references
        self.members = members
        self.n = len(members.all_ids)
        self.ids = np.array(members.all_ids, dtype=np.int64)
        self.local_ids = [a.aircraft_id for a in agents]
        self.duration_s = duration_s
        self.spin_s = spin_s
        self.spin_until = 0.0  # poll without blocking until then (perf_counter)
        # step -> (samples' payload floats (N, 19) by aircraft id - 1, orders (N,))
        self.tables: dict[int, tuple[np.ndarray, list[int]]] = {}
        self.batch: BatchControl | None = None
        self.round = 0
        self.step = -1
        self.n_telemetry = 0  # telemetry arrivals since the last step began (a cheap gate)
        self.deferred: tuple | None = None  # the last commanded step's bookkeeping
        self.f_max = np.zeros(0)
        self.reversible = np.zeros(0, dtype=bool)
        # the current step's arrays (made when its rounds begin)
        self.X = self.eta = self.psi = self.use = None
        self.need: list[int] = []
        self.publish: list[bool] = []

    def prepare(self) -> None:
        """After start-up: the batch of the agents' controllers."""
        agents = self.agents
        self.batch = BatchControl([a.control for a in agents], self.n)
        self.f_max = np.array([a.f_max for a in agents])
        self.reversible = np.array([a.reversible for a in agents])

    # -- arrivals -------------------------------------------------------------------------
    def on_telemetry(self, agent: Agent) -> None:
        """Round 1 of the agent's new step: its order-1 sample."""
        agent.round = 1
        self.n_telemetry += 1
        self.spin_until = agent.t_rx + self.spin_s
        self.bus.publish(agent.sample(1), agent.aircraft_id)

    def on_fields(self, got: list[tuple]) -> None:
        """Samples into the table of their step (the highest order counts)."""
        n = self.n
        heard = self.members.heard
        for aid, seq, order, _flags, _t, floats in got:
            heard(aid)
            k = aid - 1
            if not 0 <= k < n or seq < self.step:
                continue  # not of this swarm, or of a step every agent here is done with
            tab = self.tables.get(seq)
            if tab is None:
                tab = self.tables[seq] = (np.zeros((n, PAYLOAD_FLOATS)), [0] * n)
            T, have = tab
            if order > have[k]:
                T[k] = floats
                T[k, 3 * order + 3:12] = 0.0  # derivatives not sent: never read (Remark 4.2)
                have[k] = order

    # -- the rounds -----------------------------------------------------------------------
    def _begin_step(self) -> None:
        """Own states (n, 13), references (n, 5, 3), the neighbour mask (n, N) of the
        step and the aircraft whose samples it reads."""
        self.X = np.array([a.state for a in self.agents])
        self.eta, self.psi = self.references.at(self.agents[0].time_s)
        self.use, self.need = self.members.use_mask(self.local_ids)

    def advance(self) -> None:
        """Take the agents through the rounds of their step as far as the samples that
        arrived allow; one batched pass per round."""
        agents = self.agents
        while True:
            if self.round == 0:
                if self.n_telemetry < len(agents):
                    return  # waiting for telemetry from every airframe
                k = agents[0].step
                if any(a.round != 1 or a.step != k or a.done for a in agents):
                    return  # ... of the same step
                self.finish_step()
                self.step = k
                self.round = 1
                self.n_telemetry = 0
                self._begin_step()
            tab = self.tables.get(self.step)
            if tab is None:
                return
            T, have = tab
            bc = self.batch
            if self.round == 1:
                if not all(have[j] >= 1 for j in self.need):
                    return
                acc = bc.pass_acceleration(self.X, T, self.use, self.eta, self.psi)
                # The derivative rounds: what some agent here reads, what some neighbour
                # may read.
                need, publish = round_masks(self.use, bc.chi, bc.b)
                self.need = np.flatnonzero(need).tolist()
                self.publish = publish.tolist()
                for i, a in enumerate(agents):
                    a.acc = acc[i]
                    a.round = 2
                    if self.publish[i]:
                        self.bus.publish(a.sample(2), a.aircraft_id)
                self.round = 2
            elif self.round == 2:
                if not all(have[j] >= 2 for j in self.need):
                    return
                jerk = bc.pass_jerk(self.X, T, self.use, self.eta, self.psi)
                for i, a in enumerate(agents):
                    a.jerk = jerk[i]
                    a.round = 3
                    if self.publish[i]:
                        self.bus.publish(a.sample(3), a.aircraft_id)
                self.round = 3
            else:
                if not all(have[j] >= 3 for j in self.need):
                    return
                self._command(T)
                return

    def _command(self, T: np.ndarray) -> None:
        agents = self.agents
        rotors, sat = self.batch.command(self.X, T, self.use, self.eta, self.psi)
        ctl, rotors = normalised_controls(rotors, self.f_max, self.reversible)
        ctl = ctl.tolist()
        frames = [a.controls_frame(ctl[i]) for i, a in enumerate(agents)]
        # Back to back: every airframe can start its step before any bookkeeping.
        t_sent = []
        for a, f in zip(agents, frames, strict=True):
            a.send_bytes(f)
            t_sent.append(time.perf_counter())
        latency = self.records.latency_us
        for i, a in enumerate(agents):
            latency.append(a.commanded(rotors[i], frames[i], t_sent[i], self.duration_s))
        self.spin_until = t_sent[-1] + self.spin_s
        self.round = 0
        # The records wait until nothing else does (the first telemetry of the next step is
        # often in already); at the latest, before the next step's passes overwrite the
        # batch's work rows.
        self.deferred = (agents[0].time_usec, self.step, self.X, rotors, T, self.use)

    def finish_step(self) -> None:
        """The commanded step's records, the next step's references and the step's sample
        tables freed (deferred from the command)."""
        if self.deferred is None:
            return
        t_us, step, X, rotors, T, use = self.deferred
        self.deferred = None
        bc = self.batch
        self.records.record(self.agents, t_us * 1e-6, step, X, rotors, bc.sat, bc.s1,
                            bc.diag, T[:, PAYLOAD_POS], use, self.ids)
        self.references.at((t_us + self.agents[0].period_us) * 1e-6)
        for k in [k for k in self.tables if k <= self.step]:
            del self.tables[k]


__all__ = ["Lockstep"]
