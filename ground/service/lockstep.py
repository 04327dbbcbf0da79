"""The lockstep round machine of one ground process (the rounds: ``ground.service.service``).

Step k of every agent uses the neighbours' step-k data exactly. The agents of one process
go through the rounds together: once every one of them has its step-k telemetry and the
samples a round needs have arrived, one compiled call (:mod:`ground.control.batch`)
computes that round for all of them, each from its own state and the samples in the step's
table (bit for bit the per-agent passes). Samples are decoded straight into the step's
table (``protocol.zenoh_schema.decode_fields``); all commands go out before the step's
records are made.

Defences (a sample on Zenoh is not trusted to be well-behaved):

* one sample per (aircraft, step, round): a second sample that disagrees with the one
  taken (different fields for the same aircraft, step and order) is dropped and counted
  by aircraft (``conflicts``); a local agent's own samples go into the table as they are
  published, so nobody else's can take their place;
* pair activity (which derivative samples a round waits for and who publishes them) is
  decided from the published order-1 samples of both aircraft of a pair, evaluated in one
  canonical order (:func:`pair_active`), so both agents of a pair decide alike; the control
  values themselves are computed as before;
* step tables exist only for steps in ``[step, step + STEP_WINDOW]``; samples outside are
  dropped and counted (memory and the per-step work bounded under a flood);
* a watchdog (:meth:`Lockstep.check_stall`) stops a step that made no progress for
  ``step_timeout_s`` with :class:`StallError` naming the missing aircraft and round.

The attitude link (``link="attitude"``, docs/attitude-link.md): round 3 ends with each
agent's attitude setpoint instead of rotor thrusts, sent as SET_ATTITUDE_TARGET stamped
with the step's ``time_boot_ms``; the vehicle's onboard autopilot computes the rotor
thrusts from its true state. The rotor thrusts and saturation flags in this process's log
are those of a replica of that autopilot (:class:`OnboardReplica`: the same code, gains
and integrator reset, on the telemetry's float32 state), computed in the deferred
bookkeeping after the setpoints went out.
"""

from __future__ import annotations

import logging
import time
from collections import Counter

import numpy as np

from ground.control.batch import BatchControl, normalised_controls, pair_chi_active
from ground.control.swarm import AT_Q, AT_SIZE, AT_THRUST, AT_YAWRATE, wire_setpoint
from ground.service.agent import PHASE_SWITCH, Agent
from ground.service.bus import SwarmBus
from ground.service.membership import Membership
from ground.service.profile import StepProfile
from ground.service.records import Records
from ground.service.references import LocalReferences
from ground.sim.fixed_step import attitude_lead
from protocol.frames import states_from_odometry_rows
from protocol.framing import ODOMETRY_HEAD_DTYPE
from protocol.params import AUTOPILOT_PARAMS
from protocol.zenoh_schema import (
    PAYLOAD_FLOATS,
    PAYLOAD_POS,
    PAYLOAD_VEL,
    decode_fields,
    payload_floats,
    split_records,
    state_floats,
    state_records,
)
from sitl.autopilot import (
    AP_ATTITUDE,
    SAT_CLAMP,
    SAT_COLLECTIVE,
    SAT_ROLL_PITCH,
    SAT_YAW,
    SP_Q,
    SP_SIZE,
    SP_THRUST,
    SP_YAWRATE,
    autopilot_step,
    gains_from_params,
    new_state,
)

log = logging.getLogger("quadswarm.ground")

#: steps ahead of the current one a sample may be for: a genuine agent of another process
#: cannot finish step k without this process's step-k samples, so it is at most one ahead
STEP_WINDOW = 8
#: samples published together from which one numpy pass beats a ``struct`` call each
BATCH_MIN = 8
#: the longest the first held telemetry of a step waits for the other agents' (s)
HOLD_S = 0.002
#: the default wall-clock time a lockstep step may wait without progress, s
STEP_TIMEOUT_S = 10.0
#: conflicting samples kept for the summary (the first ones; all are counted)
MAX_CONFLICT_RECORDS = 32


#: the allocation's SAT_* bits of the autopilot's flags (what the rotor link counts)
ALLOCATION_FLAGS = SAT_COLLECTIVE | SAT_ROLL_PITCH | SAT_YAW | SAT_CLAMP
_AUTOPILOT_DEFAULTS = {p.name: p.default for p in AUTOPILOT_PARAMS}


class OnboardReplica:
    """The ground's replica of each local vehicle's onboard autopilot on the attitude link
    (module docstring): gains from the vehicle's parameters as read at start-up (the
    parameter table's defaults for any the vehicle did not list), integrators reset at
    step 0 as the vehicle's are at arming. For the log and the summary only: the vehicle's
    own thrusts are computed on its float64 state and are not sent back per step."""

    def __init__(self, agents: list[Agent]) -> None:
        self.G = []
        self.phys = []
        self.J = []
        for a in agents:
            p = a.params
            self.G.append(gains_from_params(lambda k, p=p: p.get(k, _AUTOPILOT_DEFAULTS[k])))
            cp = a.control.params
            f_max = float(cp.f_max[0])
            f_min = -f_max if a.reversible else float(p["QS_FMIN"])
            self.phys.append(np.array([cp.mass[0], cp.g[0], cp.L[0], cp.E[0], f_min, f_max]))
            self.J.append(np.ascontiguousarray(cp.J[0]))
        self.dt = [a.period_us * 1e-6 for a in agents]
        self.integ = [new_state() for _ in agents]
        self.sp = np.full(SP_SIZE, np.nan)
        self.wire = np.empty(AT_SIZE)

    def rotors(self, X: np.ndarray, AT: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotor thrusts (n, 4) and allocation flags (n,) for states X and setpoints AT."""
        n = X.shape[0]
        rot = np.zeros((n, 4))
        sat = np.zeros(n, dtype=np.int64)
        sp, wire = self.sp, self.wire
        for i in range(n):
            wire_setpoint(AT[i], wire)
            sp[SP_Q:SP_Q + 4] = wire[AT_Q:AT_Q + 4]
            sp[SP_THRUST] = wire[AT_THRUST]
            sp[SP_YAWRATE] = wire[AT_YAWRATE]
            flags = autopilot_step(X[i], AP_ATTITUDE, sp, self.G[i], self.integ[i], self.dt[i],
                                   self.phys[i], self.J[i], rot[i])
            sat[i] = flags & ALLOCATION_FLAGS
        return rot, sat


class StallError(RuntimeError):
    """A lockstep step made no progress for the step timeout (the message names the
    missing aircraft and round)."""


def pair_active(table: np.ndarray, lo: np.ndarray, hi: np.ndarray, use: np.ndarray,
                K: np.ndarray, vd: np.ndarray, b: float) -> np.ndarray:
    """(n, N) bool: pair (i, j) in ``use`` near activity, chi_ij (26) < b (with a margin
    for the last bits of the agents' own evaluations), from the order-1 samples of both
    aircraft in ``table`` (N, 19). ``lo``/``hi`` (n, N): the table rows of each pair's
    lower and higher id (:func:`pair_rows`): every pair is evaluated from its lower id's
    side, so both agents of a pair get the same bits. ``vd``: the reference velocity (3,)."""
    # one compiled pass (ground.control.batch): the array expression made ~10 (n, N, 3)
    # temporaries a step, most of a 100-aircraft ground's round 1
    return pair_chi_active(table, PAYLOAD_POS.start, PAYLOAD_VEL.start, lo, hi, use,
                           np.asarray(K, dtype=float), np.asarray(vd, dtype=float),
                           b + 1e-9 * (abs(b) + 1.0))


def pair_rows(rows: np.ndarray, n_swarm: int) -> tuple[np.ndarray, np.ndarray]:
    """The (lo, hi) table rows of :func:`pair_active` for local agents in table rows
    ``rows`` and every aircraft of an ``n_swarm`` swarm."""
    cols = np.arange(n_swarm)
    return (np.minimum(rows[:, None], cols[None, :]), np.maximum(rows[:, None], cols[None, :]))


class Lockstep:
    """The rounds of this process's agents (module docstring). ``round`` 0: waiting for
    every agent's telemetry of the next step; 1..3: that round's samples published, waiting
    for the neighbours'."""

    def __init__(self, agents: list[Agent], bus: SwarmBus, records: Records,
                 references: LocalReferences, members: Membership, *, duration_s: float,
                 spin_s: float, step_timeout_s: float = STEP_TIMEOUT_S,
                 link: str = "rotors", attitude_lead: bool = True,
                 profile: StepProfile | None = None) -> None:
        self.agents = agents
        self.profile = profile if profile is not None else StepProfile()
        self.link = link
        self.attitude_lead = attitude_lead
        self.replica: OnboardReplica | None = None
        self.lead = np.zeros((len(agents), 3))  # the attitude link's leads (from the gains)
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
        self.rows = np.array([a.aircraft_id - 1 for a in agents])  # the local agents' rows
        self.pair_lo, self.pair_hi = pair_rows(self.rows, self.n)
        # step -> (samples' payload floats (N, 19) by aircraft id - 1, orders (N,), the
        # samples' floats as taken (N,), for the one-sample rule)
        self.tables: dict[int, tuple[np.ndarray, list[int], list]] = {}
        self.step_timeout_s = step_timeout_s
        self.t_progress = time.monotonic()  # when the rounds last moved on
        self.conflicts: Counter[int] = Counter()  # conflicting samples by aircraft id
        self.conflict_records: list[dict] = []
        self.out_of_window = 0  # samples for steps beyond the window, dropped
        self.stale = 0  # samples of steps every local agent is done with
        self.batch: BatchControl | None = None
        self.round = 0
        self.step = -1
        self.n_telemetry = 0  # telemetry arrivals since the last step began (a cheap gate)
        # the next step's telemetry checked and waiting for the others' (Agent.hold):
        # (agent, time_usec, ODOMETRY head, perf_counter)
        self.held: list[tuple[Agent, int, bytes, float]] = []
        self.hold_s = HOLD_S
        # Fewer agents take each telemetry as it comes, overlapping their airframes' sends
        # (held, the paper's six lost 40-80 us a step waiting for the last one)
        self.hold_telemetry = len(agents) >= BATCH_MIN
        self.held_batches = 0  # the passes of take_held
        self.deferred: tuple | None = None  # the last commanded step's bookkeeping
        self.n_commanded = 0  # command rounds sent (the agents' ``done`` changes with one)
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
        if self.link == "attitude":
            self.replica = OnboardReplica(agents)
            self.lead = np.array([attitude_lead(G, self.attitude_lead)
                                  for G in self.replica.G])
        self.t_progress = time.monotonic()

    # -- arrivals -------------------------------------------------------------------------
    def on_telemetry(self, agent: Agent) -> None:
        """Round 1 of the agent's new step: its order-1 sample."""
        agent.round = 1
        self.n_telemetry += 1
        self.spin_until = agent.t_rx + self.spin_s
        self._publish_one(agent, 1)

    def take_held(self, now: float) -> None:
        """The held telemetry (:attr:`held`) taken as :meth:`on_telemetry` takes one, in one
        pass, once every agent here has its step's (or the first has waited
        :attr:`hold_s`, :data:`HOLD_S` by default): the fields checked (a NaN or an
        infinity: dropped, counted) and converted in one compiled call
        (``protocol.frames.states_from_odometry_rows``, the bits of
        ``state_from_odometry``), the order-1 samples published and taken together.
        A process's agents cannot begin a round before all of them have their telemetry,
        and nobody else can either, so holding the first ones back loses no time;
        ``now``: perf_counter."""
        held = self.held
        if not held:
            return
        self.spin_until = held[-1][3] + self.spin_s
        if len(held) + self.n_telemetry < len(self.agents) and now - held[0][3] < self.hold_s:
            return
        self.held = []
        self.held_batches += 1
        heads = np.frombuffer(b"".join([h[2] for h in held]), dtype=ODOMETRY_HEAD_DTYPE)
        F = heads["f"].astype(np.float64)
        X = np.empty((len(held), 13))
        states_from_odometry_rows(F, X)
        finite = np.isfinite(F).all(axis=1).tolist()
        taken = []
        for (a, t_us, _, t_rx), ok, x in zip(held, finite, X, strict=True):
            a.held_usec = -1
            if not ok:
                a.drop_nonfinite(t_us)
                continue
            a.take_state(t_us, t_rx, x)
            a.round = 1
            taken.append(a)
        if not taken:
            return
        self.n_telemetry += len(taken)
        self._publish(taken, 1, X if len(taken) == len(held) else
                      X[[i for i, ok in enumerate(finite) if ok]])

    def _publish_round(self, order: int) -> None:
        """Round ``order``'s samples of the agents that publish derivatives this step."""
        agents = [a for a, p in zip(self.agents, self.publish, strict=True) if p]
        if not agents:
            return
        rows = [i for i, p in enumerate(self.publish) if p]
        put0 = self.bus.put_s
        self._publish(agents, order, self.X[rows], np.array([a.acc for a in agents]),
                      np.array([a.jerk for a in agents]) if order >= 3 else None)
        self.profile.inner["derivative_puts"] += self.bus.put_s - put0

    def _publish(self, agents: list[Agent], order: int, X: np.ndarray,
                 acc: np.ndarray | None = None, jerk: np.ndarray | None = None) -> None:
        """Publish the samples of ``order`` of ``agents`` (states ``X``, their rows) and
        take them into the tables at once (no echo back through :meth:`SwarmBus.drain`: it
        would be a duplicate). A round's many samples are encoded in one pass
        (``state_records``) and their rows taken from the same records; our own payloads
        are never decoded again."""
        if len(agents) < BATCH_MIN:
            payloads = [a.sample(order) for a in agents]
            # the payloads' floats, the derivatives not sent zeroed (never read, Remark 4.2)
            rows = state_floats(X, order, acc, jerk, unsent=0.0)
        else:
            rec = state_records([a.aircraft_id for a in agents], [a.step for a in agents],
                                [a.time_s for a in agents], order, [a.flags for a in agents],
                                X, acc, jerk)
            payloads = split_records(rec)
            rows = rec["data"]
            rows[:, 3 * order + 3:12] = 0.0  # derivatives not sent: never read (Remark 4.2)
        publish = self.bus.publish
        for a, payload in zip(agents, payloads, strict=True):
            publish(payload, a.aircraft_id, echo=False)
        self._take_own_rows(agents, order, payloads, rows)

    def _table(self, seq: int) -> tuple[np.ndarray, list[int], list]:
        """Step ``seq``'s sample table, made when its first sample comes."""
        tab = self.tables.get(seq)
        if tab is None:
            n = self.n
            tab = self.tables[seq] = (np.zeros((n, PAYLOAD_FLOATS)), [0] * n, [None] * n)
        return tab

    def _take_own_rows(self, agents: list[Agent], order: int, payloads: list[bytes],
                       rows: np.ndarray) -> None:
        """:meth:`_take_own` of many samples of one step at once (one table write) when
        each is the next of its row, as a round's are; else one by one."""
        seq = agents[0].step
        n = self.n
        ks = [a.aircraft_id - 1 for a in agents]
        if (self.step <= seq <= self.step + STEP_WINDOW and all(a.step == seq for a in agents)
                and all(0 <= k < n for k in ks)):
            T, have, taken = self._table(seq)
            before = order - 1
            if all(have[k] == before for k in ks) and len(set(ks)) == len(ks):
                T[ks] = rows
                heard = self.members.heard
                for k, payload in zip(ks, payloads, strict=True):
                    have[k] = order
                    taken[k] = payload
                    heard(k + 1)
                return
        for a, payload, row in zip(agents, payloads, rows, strict=True):
            self._take_own(a, order, payload, row)

    def _publish_one(self, a: Agent, order: int) -> None:
        payload = a.sample(order)
        self.bus.publish(payload, a.aircraft_id, echo=False)
        self._take_own(a, order, payload, None)

    def _take_own(self, a: Agent, order: int, payload: bytes, row: np.ndarray | None) -> None:
        """Our own sample into its step's table: its floats ``row`` (None: from the
        payload) with the derivatives not sent zeroed, the payload kept for the one-sample
        rule (:meth:`on_fields`)."""
        k = a.aircraft_id - 1
        seq = a.step
        step = self.step
        if 0 <= k < self.n and step <= seq <= step + STEP_WINDOW:
            T, have, taken = self._table(seq)
            # A row at order - 1 is ours: our order-1 sample replaces anyone's, and anyone's
            # of a higher order leaves the row above.
            if have[k] == order - 1:
                if row is None:
                    T[k] = payload_floats(payload)
                    T[k, 3 * order + 3:12] = 0.0  # not sent: never read (Remark 4.2)
                else:
                    T[k] = row
                have[k] = order
                taken[k] = payload
                self.members.heard(a.aircraft_id)
                return
        # outside the window, or someone else's sample in the row: as a sample on its own
        # (its checks and counts)
        self.on_fields([decode_fields(payload)], own=True)

    def on_fields(self, got: list[tuple], own: bool = False) -> None:
        """Samples into the table of their step, one per (aircraft, step, order)
        (module docstring); the highest order's row counts. ``own``: samples of this
        process's agents, which replace a conflicting sample taken before them."""
        n = self.n
        heard = self.members.heard
        step = self.step
        for aid, seq, order, _flags, _t, floats in got:
            k = aid - 1
            if not 0 <= k < n:
                continue  # not of this swarm
            if seq < step:
                self.stale += 1  # of a step every agent here is done with
                continue
            if seq > step + STEP_WINDOW:
                self.out_of_window += 1
                continue
            T, have, taken = self._table(seq)
            had = have[k]
            if had:
                m = 3 * min(order, had) + 3  # the fields both samples carry
                old = taken[k]
                if isinstance(old, bytes):  # one of ours (_publish)
                    old = decode_fields(old)[5]
                if floats[:m] != old[:m] or floats[12:] != old[12:]:
                    self._conflict(aid, seq, order)
                    if not own:
                        continue
                elif order <= had:
                    continue  # the same sample again (e.g. the echo of our own)
            T[k] = floats
            T[k, 3 * order + 3:12] = 0.0  # derivatives not sent: never read (Remark 4.2)
            have[k] = order
            taken[k] = floats
            heard(aid)  # only a sample taken brings a dropped aircraft back

    def _conflict(self, aid: int, seq: int, order: int) -> None:
        self.conflicts[aid] += 1
        if len(self.conflict_records) < MAX_CONFLICT_RECORDS:
            self.conflict_records.append({"aircraft": aid, "step": seq, "order": order})
        if self.conflicts[aid] == 1:
            log.warning("aircraft %d: a conflicting second sample for step %d, order %d "
                        "dropped (two publishers of one aircraft?)", aid, seq, order)

    def rejected(self) -> dict:
        """The samples this round machine dropped (the summary's ``rejected``)."""
        return {"zenoh_conflicting_samples": {str(a): c for a, c in
                                              sorted(self.conflicts.items())},
                "zenoh_conflicts": self.conflict_records,
                "zenoh_out_of_window": self.out_of_window,
                "zenoh_stale": self.stale}

    # -- the watchdog ---------------------------------------------------------------------
    def missing(self) -> str:
        """What the current round waits for, in words."""
        if self.round == 0:
            late = [a.aircraft_id for a in self.agents
                    if not (a.round == 1 and a.step == self.step + 1) and not a.done]
            return f"telemetry of step {self.step + 1} from airframe(s) {late}"
        tab = self.tables.get(self.step)
        have = tab[1] if tab is not None else [0] * self.n
        late = [j + 1 for j in self.need if have[j] < self.round]
        return f"order-{self.round} samples of step {self.step} from aircraft {late}"

    def check_stall(self, now: float) -> None:
        """Raise :class:`StallError` when the rounds made no progress for the step timeout
        (``now``: time.monotonic())."""
        if now - self.t_progress > self.step_timeout_s:
            raise StallError(f"lockstep stalled for {now - self.t_progress:.1f} s "
                             f"(--step-timeout {self.step_timeout_s:g}): waiting for "
                             f"{self.missing()}")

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
                self.t_progress = time.monotonic()
            tab = self.tables.get(self.step)
            if tab is None:
                return
            T, have, _ = tab
            bc = self.batch
            prof = self.profile.s
            inner = self.profile.inner
            if self.round == 1:
                if not all(have[j] >= 1 for j in self.need):
                    return
                t0 = time.perf_counter()
                acc = bc.pass_acceleration(self.X, T, self.use, self.eta, self.psi)
                # The derivative rounds: what some agent here reads, what some neighbour
                # may read, decided from the samples both agents of a pair have.
                active = pair_active(T, self.pair_lo, self.pair_hi, self.use, bc.params.K,
                                     self.eta[0, 1], bc.b)
                inner["kernels"] += time.perf_counter() - t0
                self.need = np.flatnonzero(active.any(axis=0)).tolist()
                self.publish = active.any(axis=1).tolist()
                for i, a in enumerate(agents):
                    a.acc = acc[i]
                    a.round = 2
                t1 = time.perf_counter()
                self._publish_round(2)
                t2 = time.perf_counter()
                prof["control"] += t1 - t0
                prof["publish"] += t2 - t1
                self.round = 2
                self.t_progress = time.monotonic()
            elif self.round == 2:
                if not all(have[j] >= 2 for j in self.need):
                    return
                t0 = time.perf_counter()
                jerk = bc.pass_jerk(self.X, T, self.use, self.eta, self.psi)
                inner["kernels"] += time.perf_counter() - t0
                for i, a in enumerate(agents):
                    a.jerk = jerk[i]
                    a.round = 3
                t1 = time.perf_counter()
                self._publish_round(3)
                t2 = time.perf_counter()
                prof["control"] += t1 - t0
                prof["publish"] += t2 - t1
                self.round = 3
                self.t_progress = time.monotonic()
            else:
                if not all(have[j] >= 3 for j in self.need):
                    return
                self._command(T)
                return

    def _command(self, T: np.ndarray) -> None:
        if self.link == "attitude":
            self._setpoints(T)
            return
        agents = self.agents
        t0 = time.perf_counter()
        rotors, sat = self.batch.command(self.X, T, self.use, self.eta, self.psi)
        self.profile.inner["kernels"] += time.perf_counter() - t0
        ctl, rotors = normalised_controls(rotors, self.f_max, self.reversible)
        t1 = time.perf_counter()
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
        self.n_commanded += 1
        self.spin_until = t_sent[-1] + self.spin_s
        self.round = 0
        self.t_progress = time.monotonic()
        prof = self.profile.s
        prof["control"] += t1 - t0
        prof["command"] += time.perf_counter() - t1
        # The records wait until nothing else does (the first telemetry of the next step is
        # often in already); at the latest, before the next step's passes overwrite the
        # batch's work rows.
        self.deferred = (agents[0].time_usec, self.step, self.X, rotors, T, self.use)

    def _setpoints(self, T: np.ndarray) -> None:
        """The attitude link's round 3: every agent's SET_ATTITUDE_TARGET of the step, back
        to back (none while an agent switches to OFFBOARD: the start-up sends it then)."""
        agents = self.agents
        t0 = time.perf_counter()
        at = self.batch.attitude(self.X, T, self.use, self.eta, self.psi, self.lead).copy()
        t1 = time.perf_counter()
        self.profile.inner["kernels"] += t1 - t0
        frames = [a.setpoint_frame(at[i]) for i, a in enumerate(agents)]
        t_sent = []
        for a, f in zip(agents, frames, strict=True):
            if a.phase != PHASE_SWITCH:
                a.send_bytes(f)
            t_sent.append(time.perf_counter())
        latency = self.records.latency_us
        zero = np.zeros(4)
        for i, a in enumerate(agents):
            a.last_setpoint = at[i]
            latency.append(a.commanded(zero, frames[i], t_sent[i], self.duration_s))
        self.n_commanded += 1
        self.spin_until = t_sent[-1] + self.spin_s
        self.round = 0
        self.t_progress = time.monotonic()
        prof = self.profile.s
        prof["control"] += t1 - t0
        prof["command"] += time.perf_counter() - t1
        self.deferred = (agents[0].time_usec, self.step, self.X, at, T, self.use)

    def finish_step(self) -> None:
        """The commanded step's records, the next step's references and the step's sample
        tables freed (deferred from the command)."""
        if self.deferred is None:
            return
        t0 = time.perf_counter()
        t_us, step, X, rotors, T, use = self.deferred
        self.deferred = None
        bc = self.batch
        sat = bc.sat
        if self.replica is not None:  # attitude link: ``rotors`` holds the setpoints
            rotors, sat = self.replica.rotors(X, rotors)
            for i, a in enumerate(self.agents):
                a.last_rotors = rotors[i]
        self.records.record(self.agents, t_us * 1e-6, step, X, rotors, sat, bc.s1,
                            bc.diag, T[:, PAYLOAD_POS], use, self.ids)
        self.references.at((t_us + self.agents[0].period_us) * 1e-6)
        for k in [k for k in self.tables if k <= self.step]:
            del self.tables[k]
        self.profile.s["records"] += time.perf_counter() - t0


__all__ = ["Lockstep", "OnboardReplica", "StallError", "STEP_TIMEOUT_S", "STEP_WINDOW",
           "pair_active", "pair_rows"]
