"""The ground service's Zenoh session: configuration, state samples in and out, membership.

Configuration (:func:`make_config`):
- embedded default: peer mode, multicast scouting off, listening on an explicit loopback
  endpoint (``tcp/127.0.0.1:7447`` unless given) — no router needed; other ground processes
  on the host connect to it with ``--zenoh-connect tcp/127.0.0.1:7447``;
- several hosts: ``--zenoh-connect tcp/HOST:7447`` (a Zenoh router or a listening peer);
  ``--zenoh-mode client`` to use a router only;
- everything else (TLS, user/password, access control): ``--zenoh-config FILE`` (a Zenoh
  JSON5 configuration, loaded first; the flags above are applied on top of it).

:class:`SwarmBus` publishes this process's aircraft states on
``quadswarm/<swarm>/aircraft/<id>/state`` (:mod:`protocol.zenoh_schema`), receives every
other aircraft's samples through one subscriber per process, and tracks membership with
liveliness tokens on ``.../alive``. Received samples wait in Zenoh's FIFO until the service
thread drains them (:meth:`SwarmBus.drain`); membership changes arrive by callback and wake
the service through a self-pipe it selects on. Malformed payloads are dropped and counted.

The FIFO is bounded (:data:`FIFO_CAPACITY` samples, about 1.2 kB each in Zenoh): when a
flood fills it, Zenoh's receiving side waits for the service to drain (back-pressure on
the sender's link), so memory stays bounded and no sample that arrived is lost. This
session's own samples do not go through it (``Locality.REMOTE``): Zenoh would deliver
them synchronously inside ``put()``, and a full FIFO would then block the one thread that
drains it. They are handed back by :meth:`SwarmBus.drain` like any other sample instead.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass, field
from time import perf_counter

import zenoh

from protocol.zenoh_schema import (
    PayloadError,
    StateSample,
    aircraft_id_of,
    alive_key,
    all_alive,
    all_states,
    decode_fields,
    state_key,
    status_key,
)

log = logging.getLogger("quadswarm.zenoh")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: Zenoh samples from other sessions waiting for the service thread at most (~10 MB)
FIFO_CAPACITY = 1 << 13


@dataclass
class ZenohOptions:
    """What an operator sets for the Zenoh session (flags or environment)."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None

    @classmethod
    def from_args(cls, args) -> ZenohOptions:
        listen = list(args.zenoh_listen or [])
        connect = list(args.zenoh_connect or [])
        if not listen and not connect and args.zenoh_mode == "peer" and not args.zenoh_config:
            listen = [DEFAULT_LISTEN]
        return cls(mode=args.zenoh_mode, listen=listen, connect=connect,
                   config_file=args.zenoh_config)


def add_zenoh_arguments(p) -> None:
    """The Zenoh options (their ``QUADSWARM_ZENOH_*`` defaults: ``ground.cli``)."""
    g = p.add_argument_group("Zenoh")
    g.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer")
    g.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                   help=f"listen endpoint (repeatable; default {DEFAULT_LISTEN} in peer mode)")
    g.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=None,
                   help="router or peer to connect to, e.g. tcp/HOST:7447 (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="Zenoh JSON5 config file (TLS, auth, access control...)")


def make_config(opts: ZenohOptions) -> zenoh.Config:
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", f'"{opts.mode}"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if opts.listen:
        conf.insert_json5("listen/endpoints", _json_list(opts.listen))
    if opts.connect:
        conf.insert_json5("connect/endpoints", _json_list(opts.connect))
        # A peer that starts before the one it connects to keeps trying, quickly: processes
        # of a swarm start in any order.
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 1000, '
                                          '"period_increase_factor": 2}')
    return conf


def _json_list(items: list[str]) -> str:
    return "[" + ", ".join(f'"{x}"' for x in items) + "]"


class SwarmBus:
    """One Zenoh session of a ground process (module docstring)."""

    def __init__(self, opts: ZenohOptions, swarm: str, local_ids: list[int]) -> None:
        self.swarm = swarm
        self.local_ids = list(local_ids)
        self.session = zenoh.open(make_config(opts))
        self._closed = False
        self._r, self._w = os.pipe()
        os.set_blocking(self._r, False)
        os.set_blocking(self._w, False)
        self.alive: set[int] = set()
        self.departed: list[int] = []
        self.arrived: list[int] = []
        self._lock = threading.Lock()
        self.samples_rx = 0
        self.samples_tx = 0
        self.samples_bad = 0
        self.put_s = 0.0  # wall time inside Zenoh's put of the state samples (the profile's)
        self._key_ids: dict[str, int] = {}
        self._pubs = {i: self.session.declare_publisher(state_key(swarm, i))
                      for i in self.local_ids}
        self._status_pub = self.session.declare_publisher(status_key(swarm))
        # Samples queue in Zenoh's own (Rust) FIFO and the service thread takes them with
        # try_recv: no Python callback thread competing for the GIL. Our own samples are
        # kept here (module docstring), so one published is there the moment put() returns.
        self._own: list[bytes] = []
        self._sub = self.session.declare_subscriber(
            all_states(swarm), zenoh.handlers.FifoChannel(FIFO_CAPACITY),
            allowed_origin=zenoh.Locality.REMOTE)
        self._tokens: list = []  # declared when this process is ready to fly (declare_alive)
        self._live_sub = self.session.liveliness().declare_subscriber(
            all_alive(swarm), self._on_liveliness, history=True)

    def declare_alive(self) -> None:
        """This process's agents are ready to fly (their airframes answered, parameters
        read, controllers built): their liveliness tokens. Declared then, not when the
        session opens, so that a process that sees every member alive knows the others are
        ready too: in real time they arm within Zenoh's propagation of each other, not
        whenever the slowest finished reading its parameters (0.1-0.4 s apart in CI, which
        put neighbours out of step from the first second)."""
        if not self._tokens:
            self._tokens = [self.session.liveliness().declare_token(alive_key(self.swarm, i))
                            for i in self.local_ids]

    # -- Zenoh threads ------------------------------------------------------------------

    def _on_liveliness(self, sample) -> None:
        try:
            aid = aircraft_id_of(sample.key_expr)
        except PayloadError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if aid not in self.alive:
                    self.alive.add(aid)
                    self.arrived.append(aid)
            else:
                self.alive.discard(aid)
                self.departed.append(aid)
        self._wake()

    def _wake(self) -> None:
        if self._closed:
            return
        try:
            os.write(self._w, b"x")
        except BlockingIOError:
            pass  # the pipe is full: the service is awake anyway
        except OSError:
            pass  # closing: a late liveliness callback

    # -- service thread -----------------------------------------------------------------
    def fileno(self) -> int:
        return self._r

    def drain(self, limit: int | None = None) -> list[StateSample]:
        """The state samples received since the last call (at most ``limit``, the oldest
        first); malformed ones are counted.

        Samples of aircraft whose agents run in this process come back through the session
        like any other: agents learn of each other only over Zenoh.
        """
        self.clear_wake()
        return [StateSample.from_fields(f) for f in self.drain_fields(limit)]

    def clear_wake(self) -> None:
        """Empty the wake-up pipe (after select reported it)."""
        try:
            while os.read(self._r, 4096):
                pass
        except BlockingIOError:
            pass

    def drain_fields(self, limit: int | None = None) -> list[tuple]:
        """:meth:`drain` without building samples: ``decode_fields`` tuples
        ``(aircraft_id, sequence, order, flags, time_s, floats)``; malformed ones counted.
        Leaves the wake-up pipe to :meth:`clear_wake` (a system call saved per call).
        ``limit`` bounds the list: a flood waits in Zenoh's queue instead of being decoded
        into Python objects all at once."""
        out = []
        if self._own:
            # Ours first (they were published before anything still in the FIFO was taken);
            # at most ``limit`` of them, the rest the next call.
            n = len(self._own) if limit is None else min(limit, len(self._own))
            for payload in self._own[:n]:
                out.append(decode_fields(payload))
            del self._own[:n]
            self.samples_rx += n
        recv = self._sub.try_recv
        ids = self._key_ids
        while limit is None or len(out) < limit:
            sample = recv()
            if sample is None:
                return out
            key = str(sample.key_expr)
            kid = ids.get(key)
            if kid is None:
                try:
                    kid = aircraft_id_of(key)
                except PayloadError:
                    kid = -1
                if len(ids) < 4096:
                    ids[key] = kid
            try:
                f = decode_fields(sample.payload.to_bytes())
            except PayloadError:
                self.samples_bad += 1
                continue
            if f[0] != kid:
                self.samples_bad += 1  # key and payload name different aircraft
                continue
            self.samples_rx += 1
            out.append(f)
        return out

    def membership_changes(self) -> tuple[list[int], list[int]]:
        """The aircraft that arrived and departed since the last call."""
        # Called on every poll: nothing changed is seen without the lock (a list's length
        # is read atomically; a change appended meanwhile is taken at the next call).
        if not (self.arrived or self.departed):
            return [], []
        with self._lock:
            arrived, departed = self.arrived, self.departed
            self.arrived, self.departed = [], []
        return arrived, departed

    def members(self) -> set[int]:
        with self._lock:
            return set(self.alive)

    def publish(self, sample: StateSample | bytes, aircraft_id: int | None = None, *,
                echo: bool = True) -> None:
        """Publish a state sample (or its encoded payload, naming ``aircraft_id``).
        ``echo``: hand it back through :meth:`drain` like any other sample (False: the
        caller has taken it already, as the lockstep does)."""
        if isinstance(sample, bytes):
            payload = sample
        else:
            payload, aircraft_id = sample.encode(), sample.aircraft_id
        t0 = perf_counter()
        self._pubs[aircraft_id].put(payload)
        self.put_s += perf_counter() - t0
        if echo:
            self._own.append(payload)
        else:
            self.samples_rx += 1  # taken by this process's agents all the same (summary)
        self.samples_tx += 1

    def publish_status(self, text: str) -> None:
        self._status_pub.put(text.encode())

    def close(self) -> None:
        self._closed = True
        self._live_sub.undeclare()
        for t in self._tokens:
            t.undeclare()
        # A flood may hold Zenoh's receiving side on a full FIFO: dropping the FIFO's
        # receiving end lets it go (the rest of the flood is discarded), or the session
        # could not close.
        self._sub.undeclare()
        self._sub = None
        try:
            self.session.close()
        except zenoh.ZError as e:
            log.warning("Zenoh session did not close cleanly: %s", e)
        os.close(self._r)
        os.close(self._w)
