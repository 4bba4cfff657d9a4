"""The data plane of one vehicle's process (SPEC 8): it publishes its own broadcasts and hears
the others' directly, never through the supervisor.

- **Publishing**: each state goes out under the key of the spatial cell the vehicle is in
  (:func:`ndmpc.bus.keys.state`), and is kept a while in a queryable
  (:func:`ndmpc.bus.keys.history`) that answers a receiver which missed it.
- **Hearing**: a subscription per ancestor (by id, wherever it is) and one per cell that meets
  the disc of the listen radius around the vehicle now and where its plan puts it a sample
  later (:mod:`ndmpc.formation.neighbourhood`); a cell's subscription is kept
  :data:`KEEP_CELL_SAMPLES` samples after it was last needed (hysteresis: a vehicle on a cell's
  border does not resubscribe every sample). With an infinite radius, one subscription to
  every vehicle's key. What arrives waits in the subscription's ring buffer (Zenoh's
  ``RingChannel``: no Python thread is woken per message) until the process takes a tick's
  broadcasts; then it is authenticated, decoded and held by (sender, sample), all on the
  process's main thread.
- **Taking what a tick names**: the named broadcasts are taken from what arrived, each the
  copy whose bytes hash to the named digest (the message the supervisor accepted: a second,
  different state of that sender and sample, an insider's forgery, is never taken); one
  missing is waited for up to ``wait_s``, then asked of its sender's history; one that still
  is not there is a real loss, counted (:attr:`~ndmpc.bus.messages.Received.real_losses`). With a real network
  the tick names nothing and the freshest broadcast of each sender that has arrived is taken
  (there no tick vouches for a state: a member could race another vehicle's state to its
  neighbours, which per-process signatures prevent: ``fly`` uses them for such a flight).

Zenoh's own means do the matching: key expressions per cell route each state to the processes
that listen there, the router's subscriptions table is the neighbourhood; nothing keeps a
registry of who is where.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys
from ndmpc.bus.messages import NONCE_BYTES, BadMessage, Named, Received, decode_ask, decode_broadcast, encode_ask
from ndmpc.bus.refusals import Rate, Seen
from ndmpc.bus.session import ask_everyone, publisher
from ndmpc.config import Scenario
from ndmpc.formation.information import Broadcast
from ndmpc.formation.neighbourhood import cell_of, cell_size_m, cells_meeting_disc
from ndmpc.formation.topology import ancestors

KEEP_CELL_SAMPLES = 5  #: a cell no longer needed is left after this many samples
HISTORY_SAMPLES = 256  # own broadcasts kept for receivers that missed them (a rejoin's catch-up)
HELD_SAMPLES = 64  # received broadcasts kept this many samples behind the newest tick
FETCH_TIMEOUT_S = 0.25  # how long a missing broadcast is asked of its sender
MAX_COPIES = 4  # different states held for one (sender, sample): the genuine one and a few forgeries
#: how far beyond the newest authentic tick a state's sample may be and still be held: a state of
#: sample k is sent once its sender has tick k, which reaches this process at about the same time
#: (one sample for a tick overtaken by a state, one of margin); what is further ahead cannot be
#: genuine yet (a member's forgery, to crowd out the genuine one): not kept, as ``ahead of the clock``
CLOCK_LEAD = 2
RING = 8192  #: states a subscription keeps until they are taken (emptied every 0.1 s while waiting, and at
# each tick: a flood of more than this in between would push out the oldest, a genuine one then fetched)
POLL_S = 0.0005  # while a named broadcast is missing, how often the subscriptions are looked at again
# a history is asked for what a receiver missed (a real loss; a rejoin's catch-up: one ask per
# vehicle it hears): 200 asks a second, 400 at once, is far beyond what members need
HISTORY_RATE_PER_S, HISTORY_BURST = 200.0, 400
SEEN_ASKS = 1024  # asks remembered: one met again is a replay


@dataclass(frozen=True)
class Hearing:
    """What one vehicle's process listens to.

    Attributes
    ----------
    ancestors : the vehicles it hears by id, wherever they are (its leaders up to V0).
    radius_m : the listen radius [m] (``inf``: every vehicle; 0: no one, V0).
    cell_m : the side of a spatial cell [m].
    horizon : the plans' length (to decode them).
    steps : the flight's samples (to refuse a sample outside it).
    start : (4,) where the vehicle starts [m, rad; earth frame]: it listens there before its
        first tick.
    senders : the ids that may send a state in this flight (its vehicles, V0, its moving
        obstacles); a state under any other id is refused before it is decoded. None: any.
    """

    ancestors: tuple[int, ...]
    radius_m: float
    cell_m: float
    horizon: int
    steps: int | None
    start: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    senders: frozenset[int] | None = None

    @classmethod
    def of(cls, scenario: Scenario, vid: int) -> Hearing:
        """An agent's hearing in ``scenario`` (V0, id 0, hears no one)."""
        radius = scenario.listen_radius_m
        cell = cell_size_m(radius) if math.isfinite(radius) else math.inf
        if vid == 0:
            return cls((), 0.0, cell, scenario.horizon, scenario.steps, senders=frozenset(scenario.senders))
        start = tuple(float(x) for x in scenario.vehicle(vid).start)
        return cls(
            tuple(ancestors(scenario, vid)),
            radius,
            cell,
            scenario.horizon,
            scenario.steps,
            start,
            frozenset(scenario.senders),
        )

    @classmethod
    def publisher(cls, scenario: Scenario) -> Hearing:
        """A plane that only publishes (the supervisor's, for a moving obstacle): it hears no one,
        and its cells are the agents'."""
        radius = scenario.listen_radius_m
        cell = cell_size_m(radius) if math.isfinite(radius) else math.inf
        return cls((), 0.0, cell, scenario.horizon, scenario.steps, senders=frozenset(scenario.senders))

    @property
    def everyone(self) -> bool:
        return math.isinf(self.radius_m)

    def knows(self, sender: int | None) -> bool:
        """Whether ``sender`` (an id from a key; None: none parsed) may send in this flight."""
        return sender is not None and (self.senders is None or sender in self.senders)


class DataPlane:
    """One process's own broadcasts out, the others' in (module docstring).

    ``stats`` is the process's :class:`ndmpc.bus.endpoint.EndpointStats`: what this plane
    counts is counted there (bad messages by reason, bytes in, real losses, fetches,
    subscription changes, states not kept), and :meth:`received` reads it.
    """

    def __init__(self, session: zenoh.Session, *, run: str, vid: int, hearing: Hearing, auth: Keys, stats) -> None:
        self.session, self.run, self.vid, self.hearing, self.auth, self.stats = session, run, vid, hearing, auth, stats
        self._held: dict[tuple[int, int], dict[bytes, Broadcast]] = {}  # (sender, sample) -> digest -> it
        self._newest: dict[int, int] = {}  # sender -> newest sample held
        self._floor = 0  # broadcasts older than this are not kept
        self._clock = -1  # the newest sample of an authentic tick (zenoh's thread writes it)
        self._contested: set[tuple[int, int]] = set()  # (sender, sample) that met more than MAX_COPIES
        self._subs: dict[str, zenoh.Subscriber] = {}
        self._cells: dict[str, int] = {}  # cell key -> last sample it was needed
        self._history: OrderedDict[int, bytes] = OrderedDict()
        self._history_lock = threading.Lock()
        self._pubs: dict[str, tuple[zenoh.Publisher, int]] = {}  # cell key -> (publisher, last sample used)
        self._answers, self._asks_seen = Rate(HISTORY_RATE_PER_S, HISTORY_BURST), Seen(SEEN_ASKS)
        self._queryable = session.declare_queryable(keys.history(run, vid), self._on_query)
        if hearing.everyone:
            self._subscribe(keys.state(run, "*", "*"))
        else:
            for a in hearing.ancestors:
                self._subscribe(keys.state(run, a, "*"))
            start = np.asarray(hearing.start, dtype=float)
            self.follow(-1, start, start)

    # -- hearing ---------------------------------------------------------------------------
    def _subscribe(self, key: str) -> None:
        # REMOTE: its own states (its cell is one it listens to) are not handed back to it.
        # A ring buffer drained on the main thread, not a Python callback per state (a thread
        # woken and the GIL taken for each message: what it cost is in benchmarks/README.md)
        self._subs[key] = self.session.declare_subscriber(
            key, zenoh.handlers.RingChannel(RING), allowed_origin=zenoh.Locality.REMOTE
        )

    def drain(self) -> None:
        """Take every state waiting in the subscriptions. A subscription found holding
        :data:`RING` states was full: older ones may have been pushed out (Zenoh's ring does
        not say), counted as ``ring full`` in the states not kept. Its CPU is counted as the
        ``states`` part of the process's (:data:`ndmpc.bus.endpoint.CPU_PARTS`)."""
        t0 = time.thread_time()
        for sub in self._subs.values():
            taken = 0
            while (sample := sub.try_recv()) is not None:
                self._on_state(sample)
                taken += 1
            if taken >= RING:
                self.stats.dropped("ring full")
        self.stats.cpu_s_parts["states"] += time.thread_time() - t0

    def follow(self, k: int, q_now: np.ndarray, q_next: np.ndarray) -> None:
        """Listen to the cells within the radius of ``q_now`` and ``q_next`` (4,) [m; earth
        frame], this sample's and the next one's positions; leave those unused for
        :data:`KEEP_CELL_SAMPLES` samples."""
        h = self.hearing
        if h.everyone or h.radius_m <= 0:
            return
        wanted = cells_meeting_disc(q_now[:2], h.radius_m, h.cell_m) | cells_meeting_disc(
            q_next[:2], h.radius_m, h.cell_m
        )
        for cell in wanted:
            key = keys.state(self.run, "*", cell)
            if key not in self._cells:
                self._subscribe(key)
                self.stats.subscription_changes += 1
            self._cells[key] = k
        left = [key for key, last in self._cells.items() if k - last > KEEP_CELL_SAMPLES]
        if left:
            self.drain()  # what the cells' subscriptions hold still counts
        for key in left:
            self._subs.pop(key).undeclare()
            del self._cells[key]
            self.stats.subscription_changes += 1

    @property
    def cells(self) -> int:
        """How many cells it listens to now."""
        return len(self._cells)

    def _decode(self, raw: bytes, sender: int) -> tuple[Broadcast, bytes]:
        return decode_broadcast(
            raw, run=self.run, horizon=self.hearing.horizon, keys=self.auth, sender=sender, steps=self.hearing.steps
        )

    def saw_tick(self, k: int) -> None:
        """An authentic tick of sample ``k`` arrived: states up to ``k +`` :data:`CLOCK_LEAD`
        are held from now on."""
        if k > self._clock:
            self._clock = k

    def _on_state(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        sender = keys.parse_state_key(str(sample.key_expr))
        try:
            if not self.hearing.knows(sender):
                # before any decoding: an id that is no vehicle of this flight costs the receive only
                raise BadMessage("unknown sender", "its key names no vehicle of this flight")
            b, digest = self._decode(raw, sender)
        except BadMessage as err:
            self.stats.received(len(raw))
            self.stats.bad("state", err)
            return
        if self._hold(b, digest):
            # counted once: a state that matches two of its subscriptions (an ancestor's, in a
            # cell it listens to) crosses the network once and is handed to both
            self.stats.received(len(raw))

    def _hold(self, b: Broadcast, digest: bytes, *, named: bool = False) -> bool:
        """Keep ``b`` by (sender, sample, digest); returns whether it was new. Beyond
        :data:`MAX_COPIES` different states of one sender and sample only a ``named`` one
        (fetched for a tick) is kept: forgeries cannot crowd out the genuine one. What is not
        kept, but for a second copy of one held, is counted (``too old``, ``ahead of the clock``,
        ``too many copies``)."""
        if b.k < self._floor:
            self.stats.dropped("too old")
            return False
        if b.k > self._clock + CLOCK_LEAD and not named:
            self.stats.dropped("ahead of the clock")  # (a new process before its first tick: fetched if named)
            return False
        copies = self._held.setdefault((b.vehicle, b.k), {})
        if digest in copies:
            return False
        if len(copies) >= MAX_COPIES and not named:
            self.stats.dropped("too many copies")
            self._contested.add((b.vehicle, b.k))
            return False
        copies[digest] = b
        if b.k > self._newest.get(b.vehicle, -1):
            self._newest[b.vehicle] = b.k
        return True

    def _find(self, name: Named) -> Broadcast | None:
        return self._held.get(name[:2], {}).get(name[2])

    def _forget_before(self, k: int) -> None:
        """Drop what is older than ``k - HELD_SAMPLES``."""
        floor = k - HELD_SAMPLES
        if floor > self._floor:
            self._floor = floor
            for key in [key for key in self._held if key[1] < floor]:
                del self._held[key]
            self._contested = {key for key in self._contested if key[1] >= floor}

    def named(self, k: int, names: list[Named], wait_s: float) -> list[Broadcast]:
        """The broadcasts ``names`` of tick k, in order: waited for up to ``wait_s``, then asked
        of their senders (at once where more copies came than are held: a member's forgeries
        crowded it out, it will not arrive); those still missing are real losses (counted, left
        out)."""
        deadline = time.monotonic() + wait_s
        self.saw_tick(k)
        self._forget_before(k)
        self.drain()

        def awaited() -> bool:
            return any(self._find(n) is None and n[:2] not in self._contested for n in names)

        while awaited() and time.monotonic() < deadline:
            time.sleep(POLL_S)
            self.drain()
        missing = [n for n in names if self._find(n) is None]
        for name in missing:
            b = self._fetch(name)
            if b is None:
                self.stats.real_losses += 1
            else:
                self.stats.fetched += 1
                self._hold(b, name[2], named=True)
        found = [self._find(n) for n in names]
        return [b for b in found if b is not None]

    def freshest(self, k: int) -> list[Broadcast]:
        """With a real network: the freshest broadcast of each sender that has arrived by
        tick k (stamped k at the latest; of two different ones, the first that arrived)."""
        self.saw_tick(k)
        self._forget_before(k)
        self.drain()
        out = []
        for sender, newest in self._newest.items():
            for stamp in range(min(newest, k), self._floor - 1, -1):
                copies = self._held.get((sender, stamp))
                if copies:
                    out.append(next(iter(copies.values())))
                    break
        return out

    def _fetch(self, name: Named) -> Broadcast | None:
        """Ask the sender's history for the named broadcast (a sealed ask: a member's)."""
        sender, stamp, digest = name
        ask = encode_ask(self.run, self.vid, sender, stamp, secrets.token_bytes(NONCE_BYTES), keys=self.auth, sid="")
        selector = f"{keys.history(self.run, sender)}?by={self.vid}"
        try:
            for reply in ask_everyone(self.session, selector, FETCH_TIMEOUT_S, ask):
                if reply.ok is None:
                    continue
                raw = reply.ok.payload.to_bytes()
                self.stats.received(len(raw))
                try:
                    b, got = self._decode(raw, sender)
                except BadMessage as err:
                    self.stats.bad("history", err)
                    continue
                if b.k == stamp and got == digest:
                    return b
        except zenoh.ZError:
            return None
        return None

    def received(self) -> Received:
        s = self.stats
        return Received(s.real_losses, s.fetched, s.bytes_in)

    # -- publishing ------------------------------------------------------------------------
    def publish(self, k: int, q: np.ndarray, payload: bytes) -> None:
        """Send this process's state of sample k, under the key of the cell ``q`` (4,) [m;
        earth frame] is in, and keep it for the history queryable."""
        cell = cell_of(q[:2], self.hearing.cell_m) if math.isfinite(self.hearing.cell_m) else (0, 0)
        key = keys.state(self.run, self.vid, cell)
        pub = self._pubs.get(key)
        if pub is None:
            # not express: the router batches the states it forwards to one receiver while that
            # link is busy, and each receiver wakes once per batch, not per state (at N = 100 a
            # third of a sample's time; benchmarks/README.md)
            pub = (publisher(self.session, key, express=False), k)
        self._pubs[key] = (pub[0], k)
        with self._history_lock:
            self._history[k] = payload
            while len(self._history) > HISTORY_SAMPLES:
                self._history.popitem(last=False)
        pub[0].put(payload)
        for old, (p, last) in list(self._pubs.items()):
            if k - last > KEEP_CELL_SAMPLES:
                p.undeclare()
                del self._pubs[old]

    def _on_query(self, query: zenoh.Query) -> None:
        """Answer a member's sealed ask for one of this process's broadcasts, each ask once, at a
        bounded rate (no stranger reads the history, nor makes this process send without end)."""
        raw = b"" if query.payload is None else query.payload.to_bytes()
        by = query.parameters.get("by") or ""
        asker = int(by) if by.isdigit() else None
        try:
            if not self.hearing.knows(asker):
                raise BadMessage("unknown sender", "its query names no vehicle of this flight")
            stamp, nonce = decode_ask(
                raw, run=self.run, asker=asker, sender=self.vid, keys=self.auth, steps=self.hearing.steps
            )
            if not self._asks_seen.first(nonce):
                raise BadMessage("replay", "an ask answered before")
            if not self._answers.allow():
                raise BadMessage("rate limited", f"more than {HISTORY_RATE_PER_S:g} asks a second")
        except BadMessage as err:
            self.stats.bad("ask", err)
            return
        with self._history_lock:
            payload = self._history.get(stamp)
        if payload is not None:
            query.reply(keys.history(self.run, self.vid), payload)

    def close(self) -> None:
        self._queryable.undeclare()
        for s in self._subs.values():
            s.undeclare()
        for p, _ in self._pubs.values():
            p.undeclare()
