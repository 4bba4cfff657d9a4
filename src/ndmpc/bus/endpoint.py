"""The event loop shared by the agent and leader processes: one tick in, one state message
out per sample, until the supervisor says stop or is gone for good. The broadcasts of the
other vehicles come over the process's own data plane (:mod:`ndmpc.bus.dataplane`): the tick
only names which of them its links deliver.

Every tick and stop message is authenticated (:mod:`ndmpc.bus.auth`: with role keys, sealed
with this process's own key, which only the supervisor shares) and must come from the
supervisor's session, pinned by its first authentic message (a liveliness token proves nothing:
anyone on the router can declare one; tokens of other sessions are counted, never believed);
anything else is counted by its reason and dropped. The process answers the supervisor's
challenge (:func:`~ndmpc.bus.messages.encode_hello`) so that its own token is believed. When
the pinned supervisor's token goes (its process ended, or the router is gone and
with it every token), the loop waits up to ``reconnect_s`` for it to come back (a router
restarted: zenoh reconnects by itself) before it gives up.
"""

from __future__ import annotations

import dataclasses
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, new_session_id
from ndmpc.bus.dataplane import DataPlane, Hearing
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    Tick,
    decode_beat,
    decode_challenge,
    decode_stop,
    decode_tick,
    encode_beat,
    encode_hello,
    encode_state,
)
from ndmpc.bus.refusals import CountsRefusals, Rate, Refusals, Seen
from ndmpc.bus.session import Beater, beat_publisher
from ndmpc.defaults import RECONNECT_TIMEOUT_S
from ndmpc.formation.information import Broadcast
from ndmpc.model import step as kinematics_step

# while waiting for a tick, how often the data plane's subscriptions are emptied: often enough
# that a flood cannot fill their ring buffers, seldom enough that 100 waiting agents cost nothing
IDLE_POLL_S = 0.1
ARRIVAL_WAIT_S = 0.2  # how long a named broadcast that has not arrived is waited for, before it is asked for
# the supervisor challenges a claimed session every 0.1 s while none is proven, every 1 s after:
# a few answers a second, so 20 a second (40 at once) never refuses its own
HELLO_RATE_PER_S, HELLO_BURST = 20.0, 40
SEEN_NONCES = 256  # challenges remembered: one met again is a replay
#: how often a vehicle's process beats (the supervisor takes it as lost after
#: :data:`ndmpc.flight.supervisor.SILENCE_S` without a beat or a state) [s]
BEAT_S = 0.1


#: the parts of a flying process's CPU that :class:`EndpointStats` counts: its ticks decoded and
#: checked (on Zenoh's callback thread), the states heard taken from the subscriptions (decoded,
#: checked, kept: at a tick and while waiting for one), the ``step`` (an agent's decision), and
#: its state encoded, sealed and published (the last three on the main thread)
CPU_PARTS = ("tick", "states", "step", "send")


@dataclass
class EndpointStats(CountsRefusals):
    samples: int = 0
    refusals: Refusals = field(default_factory=Refusals)  # messages refused, by where and why
    bytes_out: int = 0
    bytes_in: int = 0
    stop_reason: str = ""
    stale_ticks: int = 0
    skipped_ticks: int = 0  # ticks of samples passed over to catch up with the newest one
    supervisor_absences: int = 0  # times its token went and came back within the window
    real_losses: int = 0  # named broadcasts that never arrived (the real network's losses)
    fetched: int = 0  # named broadcasts asked of their sender's history instead
    subscription_changes: int = 0  # cells listened to and left
    cells_max: int = 0  # the most cells listened to at once
    cpu_s_flying: float = 0.0  # the process's CPU from its first tick to its end [s] (start-up excluded)
    cpu_s_main: float = 0.0  # the main thread's share of it [s]; the rest is Zenoh's threads'
    #: where it went [s], each part its own thread's CPU over the same span (:data:`CPU_PARTS`)
    cpu_s_parts: dict[str, float] = field(default_factory=lambda: dict.fromkeys(CPU_PARTS, 0.0))
    unproven_tokens: int = 0  # supervisor tokens of sessions that never sent an authentic message
    challenges: int = 0  # the supervisor's challenges answered (its token's session proven)
    states_dropped: dict[str, int] = field(default_factory=dict)  # authentic states not kept, by why
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def received(self, n: int) -> None:
        """Count ``n`` bytes that reached the process (from zenoh's threads and the main one)."""
        with self._lock:
            self.bytes_in += n

    def dropped(self, why: str) -> None:
        """Count an authentic state that was not kept, by why."""
        self.states_dropped[why] = self.states_dropped.get(why, 0) + 1


Step = Callable[[int, np.ndarray, np.ndarray, list[Broadcast]], StateMessage]


# how far ahead of the newest believed tick a tick may be: the supervisor's clock advances one
# sample at a time and ticks are sent every sample, so only lost ticks (best-effort delivery
# under congestion) open a gap; 25 in a row with the supervisor's token up does not happen
MAX_TICK_JUMP = 25


class _Stop(Exception):
    """The loop ends; the message is the reason."""


class EventKind(Enum):
    """What reached a vehicle's process (:class:`EndpointEvent`)."""

    TICK = "tick"  # a tick of the supervisor's, authentic
    STOP = "stop"  # the supervisor's stop message, or a signal
    UP = "up"  # a supervisor's liveliness token appeared (believed only for the pinned session)
    DOWN = "down"  # a supervisor's liveliness token went
    BEAT = "beat"  # the supervisor's beat, authentic (it is alive, whatever the tokens say)


@dataclass(frozen=True)
class EndpointEvent:
    """One event of a vehicle's process, as its queue holds it.

    Attributes
    ----------
    kind : which event (:class:`EventKind`).
    tick : the tick (``TICK`` only).
    reason : why the flight ends (``STOP`` only: the supervisor's reason, or the signal's name).
    sid : the supervisor session it came from (``UP``, ``DOWN``, ``BEAT``, a supervisor's
        ``STOP``); None for a signal.
    n : the beat's number (``BEAT`` only).
    k : the sample the supervisor's clock is at (``BEAT`` only).
    """

    kind: EventKind
    tick: Tick | None = None
    reason: str = ""
    sid: str | None = None
    n: int = -1
    k: int = -1


class _Events:
    """What reaches one vehicle's process, in one queue: its ticks, the supervisor's stop
    message, its token coming and going, and SIGTERM/SIGINT; the supervisor's session pinned
    by its first authentic message, and every later message checked against it."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        run: str,
        vid: int,
        sid: str,
        steps: int | None,
        auth: Keys,
        stats: EndpointStats,
        clock: Callable[[int], None] = lambda k: None,
    ) -> None:
        """``clock`` is told the sample of every authentic tick as it arrives (on zenoh's
        thread): the data plane holds no state of a sample the supervisor has not reached."""
        self.stats = stats
        # SimpleQueue: in C, and reentrant (the signal handler puts into it on the main thread)
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.supervisor: str | None = None  # the pinned supervisor session
        self.token_sids: set[str] = set()  # sessions whose supervisor token was seen, the first 64
        self.more_tokens = 0  # and how many more (a stranger may make them without end)
        self.absent_since: float | None = None
        self.newest: int | None = None  # the newest tick believed since the supervisor's token came
        self.heard_at: float | None = None  # when the pinned supervisor last spoke (a tick, a beat)
        self.beat_n = -1  # the pinned supervisor's newest beat: an older one again is a replay

        def on_tick(sample: zenoh.Sample) -> None:
            t0 = time.thread_time()
            raw = sample.payload.to_bytes()
            stats.received(len(raw))
            try:
                tick = decode_tick(raw, run=run, vid=vid, keys=auth, steps=steps, session=sid)
            except BadMessage as err:
                stats.bad("tick", err)
                tick = None
            # counted before it is handed over (only this thread adds to it): the main thread
            # that takes the first tick opens the span the parts are counted over
            stats.cpu_s_parts["tick"] += time.thread_time() - t0
            if tick is not None:
                clock(tick.k)
                self.queue.put(EndpointEvent(EventKind.TICK, tick=tick, sid=tick.sid))

        def on_stop(sample: zenoh.Sample) -> None:
            try:
                reason, sender = decode_stop(sample.payload.to_bytes(), run=run, vid=vid, keys=auth, session=sid)
            except BadMessage as err:
                stats.bad("stop", err)
                return
            self.queue.put(EndpointEvent(EventKind.STOP, reason=f"supervisor stop ({reason})", sid=sender))

        def on_beat(sample: zenoh.Sample) -> None:
            try:
                sender, n, k = decode_beat(sample.payload.to_bytes(), run=run, vid=vid, keys=auth, supervisor=True)
            except BadMessage as err:
                stats.bad("beat", err)
                return
            clock(k)  # the supervisor's clock, as a tick would say it (only it seals for this process)
            self.queue.put(EndpointEvent(EventKind.BEAT, sid=sender, n=n, k=k))

        def on_supervisor(sample: zenoh.Sample) -> None:
            parsed = keys.parse_alive_key(str(sample.key_expr))
            if parsed is not None:
                kind = EventKind.DOWN if sample.kind == zenoh.SampleKind.DELETE else EventKind.UP
                self.queue.put(EndpointEvent(kind, sid=parsed[2]))

        self._subs = [
            session.declare_subscriber(keys.tick(run, vid), on_tick),
            session.declare_subscriber(keys.stop(run, vid), on_stop),
            session.declare_subscriber(keys.supervisor_beat(run, vid), on_beat),
            session.liveliness().declare_subscriber(keys.alive(run, "supervisor", 0), on_supervisor, history=True),
        ]
        self._old_handlers = {}
        if threading.current_thread() is threading.main_thread():
            self._old_handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def _on_signal(self, signum, _frame) -> None:
        self.queue.put(EndpointEvent(EventKind.STOP, reason=signal.Signals(signum).name))

    def _from_supervisor(self, sid: str, what: str) -> bool:
        """Whether an authentic message of session ``sid`` is the pinned supervisor's (the
        first one pins it: only the supervisor can seal a message for this process, and
        address it to this process's session)."""
        if self.supervisor is None:
            self.supervisor = sid
        if sid != self.supervisor:
            self.stats.bad(what, "not pinned", "not the session holding the supervisor's token")
            return False
        return True

    def _next_event(self, timeout: float, while_waiting: Callable[[], None]) -> EndpointEvent:
        """The next event, waiting up to ``timeout`` [s] and calling ``while_waiting`` every
        :data:`IDLE_POLL_S` meanwhile; raises :class:`queue.Empty` when none came."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                return self.queue.get(timeout=max(0.0, min(IDLE_POLL_S, deadline - time.monotonic())))
            except queue.Empty:
                while_waiting()
                if time.monotonic() >= deadline:
                    raise

    def pending_ticks(
        self, idle_s: float, reconnect_s: float, while_waiting: Callable[[], None] = lambda: None
    ) -> list[Tick]:
        """Every tick waiting (at least one: waits up to ``idle_s``, calling ``while_waiting``
        every :data:`IDLE_POLL_S` meanwhile), oldest first; raises :class:`_Stop` on an
        authentic stop, a signal, a silence of ``idle_s``, a supervisor gone (its token) for
        longer than ``reconnect_s``, or, once it has spoken, silent (no tick, no beat: its
        token may be a stranger's copy) for longer than ``reconnect_s``."""
        ticks: list[Tick] = []
        while not ticks:
            now = time.monotonic()
            timeout = idle_s
            if self.absent_since is not None:
                timeout = min(timeout, max(0.0, self.absent_since + reconnect_s - now))
            if self.heard_at is not None:
                timeout = min(timeout, max(0.0, self.heard_at + reconnect_s - now))
            try:
                events = [self._next_event(timeout, while_waiting)]
            except queue.Empty:
                if self.absent_since is not None:
                    raise _Stop(f"supervisor gone for {reconnect_s:.0f} s") from None
                if self.heard_at is not None and time.monotonic() - self.heard_at >= reconnect_s:
                    raise _Stop(f"supervisor silent for {reconnect_s:.0f} s") from None
                raise _Stop(f"idle for {idle_s:.0f} s") from None
            while True:
                try:
                    events.append(self.queue.get_nowait())
                except queue.Empty:
                    break
            for ev in events:
                kind = ev.kind
                if kind is EventKind.STOP and (ev.sid is None or self._from_supervisor(ev.sid, "stop")):
                    raise _Stop(ev.reason)
                if kind is EventKind.UP and ev.sid not in self.token_sids:
                    if len(self.token_sids) < 64:
                        self.token_sids.add(ev.sid)
                    else:
                        self.more_tokens += 1
                if kind is EventKind.UP and ev.sid == self.supervisor:
                    self.newest = None  # a clock that was away may have moved on
                    if self.absent_since is not None:
                        self.stats.supervisor_absences += 1
                    self.absent_since = None
                elif kind is EventKind.DOWN and ev.sid == self.supervisor:
                    self.absent_since = time.monotonic()
                elif kind is EventKind.BEAT and self.supervisor is not None and ev.sid == self.supervisor:
                    if ev.n > self.beat_n:
                        self.beat_n, self.heard_at = ev.n, time.monotonic()
                        # its clock moved on while this process was silent to it (lost, then back):
                        # the next tick is not a jump
                        self.newest = ev.k if self.newest is None else max(self.newest, ev.k)
                    else:
                        self.stats.bad("beat", "replay", f"beat {ev.n} after {self.beat_n}")
                elif kind is EventKind.TICK and self._from_supervisor(ev.sid, "tick") and self._on_clock(ev.tick.k):
                    self.heard_at = time.monotonic()
                    ticks.append(ev.tick)
        return ticks

    def _on_clock(self, k: int) -> bool:
        """Whether tick ``k`` follows the supervisor's clock: the clock moves one sample at a
        time, so a tick more than :data:`MAX_TICK_JUMP` ahead of the newest one believed is
        refused (it would make every real tick below it look already flown)."""
        if self.newest is not None and k > self.newest + MAX_TICK_JUMP:
            self.stats.bad("tick", "ahead of the clock", "far ahead of the supervisor's clock")
            return False
        self.newest = k if self.newest is None else max(self.newest, k)
        return True

    def close(self) -> None:
        self.stats.unproven_tokens = len(self.token_sids - {self.supervisor}) + self.more_tokens
        for s in self._subs:
            s.undeclare()
        for s, h in self._old_handlers.items():
            signal.signal(s, h)


def serve(
    session: zenoh.Session,
    *,
    run: str,
    vid: int,
    role: str,
    hearing: Hearing,
    step: Step,
    auth: Keys,
    idle_timeout_s: float = 600.0,
    reconnect_s: float = RECONNECT_TIMEOUT_S,
    wait_s: float = ARRIVAL_WAIT_S,
) -> EndpointStats:
    """Run one vehicle's process until the flight ends.

    For each sample k it waits for its tick (measured configuration, applied input, and which
    broadcasts its network links deliver at k), takes those broadcasts from its data plane
    (``hearing``: whom it listens to), calls ``step(k, q, u_applied, delivered)`` and
    publishes the returned state, authenticated with ``auth`` and stamped with this process's
    session. Malformed or unauthentic messages (and samples outside the flight) are counted
    and dropped; a tick of a sample already flown is counted (``stale_ticks``) and ignored. An
    agent that fell behind (a slow solve, a stopped process) solves only the newest sample
    waiting, but keeps what the skipped ticks delivered. It ends on the supervisor's stop
    message, when the supervisor has been gone for ``reconnect_s``, on SIGTERM/SIGINT, or
    after ``idle_timeout_s`` of silence.
    """
    stats = EndpointStats()
    sid = new_session_id()
    plane = DataPlane(session, run=run, vid=vid, hearing=hearing, auth=auth, stats=stats)
    events = _Events(
        session, run=run, vid=vid, sid=sid, steps=hearing.steps, auth=auth, stats=stats, clock=plane.saw_tick
    )

    answers, seen = Rate(HELLO_RATE_PER_S, HELLO_BURST), Seen(SEEN_NONCES)

    def on_challenge(query: zenoh.Query) -> None:
        # only the supervisor's sealed challenge is answered, each nonce once, at a bounded rate:
        # no stranger makes this process seal what it chose, nor spend its CPU sealing
        raw = b"" if query.payload is None else query.payload.to_bytes()
        try:
            nonce = decode_challenge(raw, run=run, vid=vid, keys=auth)
            if not seen.first(nonce):
                raise BadMessage("replay", "a challenge answered before")
            if not answers.allow():
                raise BadMessage("rate limited", f"more than {HELLO_RATE_PER_S:g} challenges a second")
        except BadMessage as err:
            stats.bad("challenge", err)
            return
        query.reply(keys.hello(run, vid), encode_hello(run, vid, nonce, keys=auth, sid=sid))
        stats.challenges += 1

    hello = session.declare_queryable(keys.hello(run, vid), on_challenge)
    beats = beat_publisher(session, keys.beat(run, vid))
    beater = Beater(lambda n: beats.put(encode_beat(run, vid, n, keys=auth, sid=sid)), BEAT_S, f"beat-{vid}")
    token = session.liveliness().declare_token(keys.alive(run, role, vid, sid))  # last: we are ready
    done = -1  # the last sample flown
    cpu_first_tick: float | None = None
    main_first_tick = 0.0
    parts_before: dict[str, float] = {}  # what the parts held before the first tick (start-up's)
    try:
        while True:
            ticks = []
            # while waiting, the states heard are taken from their subscriptions' ring buffers
            # (a flood between two ticks is seen, counted, and cannot push out a genuine one)
            for tick in events.pending_ticks(idle_timeout_s, reconnect_s, plane.drain):
                if tick.k <= done:
                    stats.stale_ticks += 1  # a sample already flown (a duplicate, a replay): never twice
                else:
                    ticks.append(tick)
            if not ticks:
                continue
            ticks.sort(key=lambda t: t.k)
            tick = ticks[-1]
            stats.skipped_ticks += len(ticks) - 1
            if cpu_first_tick is None:
                cpu_first_tick, main_first_tick = time.process_time(), time.thread_time()
                parts_before = dict(stats.cpu_s_parts)
            t0 = time.perf_counter()
            plane.follow(tick.k, tick.q, tick.q)  # the first tick, or a jump: listen where it is now
            delivered = [
                b
                for t in ticks
                for b in (plane.freshest(t.k) if t.named is None else plane.named(t.k, t.named, wait_s))
            ]
            c1 = time.thread_time()
            out = step(tick.k, tick.q, tick.u_applied, delivered)
            c2 = time.thread_time()
            out = dataclasses.replace(out, step_ms=(time.perf_counter() - t0) * 1e3, received=plane.received())
            payload = encode_state(run, out, keys=auth, sid=sid)
            stats.bytes_out += len(payload)
            plane.publish(tick.k, tick.q, payload)
            parts = stats.cpu_s_parts
            parts["step"] += c2 - c1
            parts["send"] += time.thread_time() - c2
            # and where its plan takes it next: the next tick's cells are listened to already
            plane.follow(tick.k, tick.q, kinematics_step(tick.q, out.broadcast.plan[0]))
            stats.cells_max = max(stats.cells_max, plane.cells)
            stats.samples += 1
            done = tick.k
    except _Stop as stop:
        stats.stop_reason = str(stop)
    finally:
        if cpu_first_tick is not None:
            stats.cpu_s_flying = time.process_time() - cpu_first_tick
            stats.cpu_s_main = time.thread_time() - main_first_tick
            for name, before in parts_before.items():
                stats.cpu_s_parts[name] -= before
        beater.close()
        beats.undeclare()
        token.undeclare()
        hello.undeclare()
        plane.close()
        events.close()
    return stats
