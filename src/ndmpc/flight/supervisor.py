"""The supervisor: ground truth, the lock-step clock, the network emulator, the record.

Sample k begins when the supervisor publishes, for every vehicle, its tick: its measured
configuration, the input applied at k-1 and what its network links deliver at k
(:class:`~ndmpc.plant.network.Network`). It then waits for every vehicle's state of k, up
to ``solver.deadline_ms`` after the tick. A vehicle that misses the deadline gets the next
element of its last plan applied (clipped to the limits, a hover beyond the plan), counted as
a deadline miss, and its late broadcast is never delivered. All inputs of k are applied
together.

Integrity (:mod:`ndmpc.bus.auth`): every state is authenticated (with role keys, as its own
vehicle's), and believed only from the session pinned for its vehicle. A liveliness token only
claims a vehicle: the supervisor challenges the claiming session (a fresh nonce, answered
sealed with the role's key, :func:`~ndmpc.bus.messages.encode_hello`) and pins it once it has
answered; an unproven token is ignored and counted (``unproven_tokens``). A second proven
session claiming a vehicle is a conflict, reported; its states are dropped; two different
states of one vehicle and sample are a conflict too (the first stands). The sample is closed by the plant
(:class:`ndmpc.plant.sample.Plant`), which obeys physics: an input beyond the vehicle's box or
rate limits is clipped to them, and counted against its agent. The supervisor itself is the
bus and the clock; its counters are :class:`SupervisorStats`.

Vehicle faults (``faults.on_agent_loss: continue``, the default): when an agent's or V0's
process disappears (its liveliness token goes: milliseconds for a killed process on one host,
the zenoh lease across a broken link) the supervisor stops waiting for it from that sample on;
its vehicle's inner loop flies the rest of its last plan and hovers, recorded as ``lost``, and
its broadcasts stop. When the same agent comes back it gets its ticks again, the first one
carrying the newest broadcast of every vehicle it listens to, and resumes. With ``end`` a
departing peer ends the flight (exit code 4). When every peer goes at once (the router died,
taking every token with it) the clock stops: the flight resumes when they are back, or ends
after the reconnect timeout with its reason (exit code 5).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, new_session_id
from ndmpc.bus.dataplane import DataPlane, Hearing
from ndmpc.bus.endpoint import BEAT_S, EndpointStats
from ndmpc.bus.messages import (
    BadMessage,
    Received,
    StateMessage,
    decode_beat,
    decode_state,
    encode_beat,
    encode_state,
    encode_stop,
    encode_tick,
    state_digest,
)
from ndmpc.bus.refusals import CountsRefusals, Refusals
from ndmpc.bus.session import Beater, alive_tokens, beat_publisher, publisher, wait_for
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.defaults import PROGRESS_EVERY, RECONNECT_TIMEOUT_S
from ndmpc.flight.peers import Challenger, Change, Membership, PeerEvent, Peers, role_of
from ndmpc.plant.sample import Plant

#: a pinned session that has neither beaten nor sent a state for this long is lost [s] (its token
#: may be up still: a stranger's copy keeps it after the process died); five beat periods
#: (:data:`ndmpc.bus.endpoint.BEAT_S`), under the default deadline, so that a dead process is
#: lost within the sample it died in, as when its token goes
SILENCE_S = 0.5
PROGRESS = "ndmpc supervisor: sample "  # a progress line: PROGRESS + "k/K" (ndmpc fly parses it)


@dataclass
class SupervisorStats(CountsRefusals):
    """What the supervisor counts over a flight (``metrics.json``'s ``distributed`` block).

    Attributes
    ----------
    refusals : messages refused (unauthentic, malformed, from a session not pinned, ahead of the
        clock, conflicts, wrong answers to a challenge), by ``<where>: <why>``
        (:class:`~ndmpc.bus.refusals.Refusals`: a fixed vocabulary, whatever was sent).
    late_messages : states of a sample already closed.
    conflicting_states : second, different states of one vehicle and sample.
    bytes_in : bytes of every state received [B] (the zenoh callback thread adds to it).
    bytes_ticks : bytes of every tick published [B].
    wait_s : per sample, from the ticks published to the last state in [s].
    compute_s : per sample, the longest a process took from tick to state [s].
    cpu_s : CPU time of this process over the flight [s].
    startup_s : from opening to every peer up and subscribed [s].
    first_tick_unix : wall-clock time of sample 0's ticks [s since the epoch].
    silence_max_s : per vehicle, the longest it was silent (between two beats or states of its
        pinned session, as they arrived) [s]: how close it came to :data:`SILENCE_S`.
    """

    refusals: Refusals = field(default_factory=Refusals)
    late_messages: int = 0
    conflicting_states: int = 0
    bytes_in: int = 0
    bytes_ticks: int = 0
    wait_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)
    cpu_s: float = 0.0
    startup_s: float = float("nan")
    first_tick_unix: float = float("nan")
    silence_max_s: dict[int, float] = field(default_factory=dict)


class StartupError(RuntimeError):
    """A peer never appeared; the message names it."""


class Supervisor:
    """One flight's supervisor over an open zenoh session, authenticating with ``auth``."""

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        run: str,
        *,
        auth: Keys,
        recorder=None,
        journal=None,
        pace_s: float = 0.0,
        stop: threading.Event | None = None,
        progress_every: int = PROGRESS_EVERY,
        reconnect_s: float = RECONNECT_TIMEOUT_S,
    ) -> None:
        self.sc = scenario
        self.auth = auth
        self.sid = new_session_id()
        self.progress_every = max(1, progress_every)
        self.pace_s = pace_s  # each sample lasts at least this long (0: as fast as the agents)
        self.reconnect_s = reconnect_s  # how long the clock waits for every peer lost at once
        self.session = session
        self.run = run
        self.recorder = recorder
        self.journal = journal
        self.plant = Plant(scenario)  # ground truth, the network emulator, the record
        self.world = self.plant.world
        self.net = self.plant.network
        self.record = self.plant.record
        self.stats = SupervisorStats()
        self.dead = set(scenario.faults.dead_agents)  # agents that never run (faults.dead_agents)
        self.gone: set[int] = set(self.dead)  # vehicles whose process is gone (read by the clock thread)
        self.peers = Peers()
        self.membership: queue.SimpleQueue[Change] = queue.SimpleQueue()  # applied by the clock
        self.events: list[dict] = []  # lost, rejoined, conflicts, pauses, with the sample they took effect
        self.inbox: queue.SimpleQueue[StateMessage] = queue.SimpleQueue()  # in C: one hand-off per state
        self.stop_requested = stop or threading.Event()  # set by a signal or a peer that left
        self.stop_reason = ""
        self.k = 0
        self._newest: dict[int, int] = {}  # the newest sample of each vehicle delivered to anyone
        self._digests: dict[tuple[int, int], bytes] = {}  # (vehicle, sample) -> the accepted state's digest
        # how long a digest is kept: a message is due at most tau + 2 jitter + 2 after it was sent
        self._digest_window = int((self.net.tau + 2 * self.net.jitter).max(initial=1)) + 12
        self.received: dict[int, Received] = {}  # what each agent says it received, the latest
        self._rejoining: set[int] = set()
        self._heard: dict[int, float] = {}  # when each pinned vehicle last spoke (a beat, a state) [monotonic s]
        self._beat_n: dict[tuple[int, str], int] = {}  # each session's newest beat (an older one: a replay)
        self._flying = False  # set once every peer is up: from then on a peer that leaves is lost
        # the session's handles, made by open() (close() undeclares those it made)
        self._sub: zenoh.Subscriber | None = None
        self._obstacle_planes: list[DataPlane] = []
        self._ticks: dict[int, zenoh.Publisher] = {}
        self._stops: dict[int, zenoh.Publisher] = {}
        self._challenger: Challenger | None = None
        self._beat_sub: zenoh.Subscriber | None = None
        self._beats: dict[int, zenoh.Publisher] = {}
        self._beater: Beater | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._token_sub: zenoh.Subscriber | None = None

    # -- bus --------------------------------------------------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        self.stats.bytes_in += len(raw)
        sender = keys.parse_state_key(str(sample.key_expr))
        try:
            if sender is None or sender not in self.world.row:
                raise BadMessage("unknown sender", "its key names no vehicle of this run")
            msg = decode_state(
                raw, run=self.run, horizon=self.sc.horizon, keys=self.auth, sender=sender, steps=self.sc.steps
            )
            if not self.peers.believes(sender, msg.sid):
                raise BadMessage("not pinned", "not the session holding the vehicle's token")
            if msg.broadcast.k > self.k + 1:  # a state answers a tick: none of a sample not begun
                raise BadMessage("ahead of the clock", f"sample {msg.broadcast.k} while the clock is at {self.k}")
            self._heard[sender] = time.monotonic()
            self.inbox.put(msg)
        except BadMessage as err:
            self.stats.bad("state", err)

    def _on_beat(self, sample: zenoh.Sample) -> None:
        """A vehicle's process beats: its pinned session is alive (or, silenced before, pins again)."""
        vid = keys.parse_beat_key(str(sample.key_expr))
        try:
            if vid is None or vid not in self.world.row:
                raise BadMessage("unknown sender", "its key names no vehicle of this run")
            sid, n, _ = decode_beat(sample.payload.to_bytes(), run=self.run, vid=vid, keys=self.auth)
            if n <= self._beat_n.get((vid, sid), -1):
                raise BadMessage("replay", f"beat {n} after {self._beat_n[(vid, sid)]}")
        except BadMessage as err:
            self.stats.bad("beat", err)
            return
        self._beat_n[(vid, sid)] = n
        if self.peers.believes(vid, sid):
            now = time.monotonic()
            gap = now - self._heard.get(vid, now)
            self.stats.silence_max_s[vid] = max(gap, self.stats.silence_max_s.get(vid, 0.0))
            self._heard[vid] = now
        elif vid not in self.dead:
            self._peer_changed(role_of(vid), vid, self.peers.spoke(vid, sid))

    def open(self, startup_timeout_s: float) -> None:
        t0 = time.monotonic()
        s = self.session
        # REMOTE: the moving obstacles' states it publishes itself are not handed back to it
        self._sub = s.declare_subscriber(
            keys.state(self.run, "*", "*"), self._on_state, allowed_origin=zenoh.Locality.REMOTE
        )
        self._obstacle_planes = [
            DataPlane(
                s, run=self.run, vid=oid, hearing=Hearing.publisher(self.sc), auth=self.auth, stats=EndpointStats()
            )
            for oid in self.plant.obstacles.ids
        ]
        self._ticks = {vid: publisher(s, keys.tick(self.run, vid)) for vid in self.world.ids if vid not in self.dead}
        self._stops = {vid: publisher(s, keys.stop(self.run, vid)) for vid in self._ticks}
        self._challenger = Challenger(
            s,
            self.run,
            auth=self.auth,
            sid=self.sid,
            peers=self.peers,
            skip=self.dead,
            stats=self.stats,
            on_change=self._peer_changed,
        )
        self._beat_sub = s.declare_subscriber(keys.beat(self.run, "*"), self._on_beat)
        self._beats = {vid: beat_publisher(s, keys.supervisor_beat(self.run, vid)) for vid in self._ticks}
        self._beater = Beater(self._beat, BEAT_S, "supervisor-beat")
        self._token = s.liveliness().declare_token(keys.alive(self.run, "supervisor", 0, self.sid))
        # every token from now on: joins, losses, rejoins and second sessions (history: the
        # tokens already up are reported too)
        self._token_sub = s.liveliness().declare_subscriber(
            f"{keys.PREFIX}/{self.run}/alive/**", self._on_peer, history=True
        )
        expected = {vid for vid in self.world.ids if vid not in self.dead}
        deadline = time.monotonic() + startup_timeout_s
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            for role, vid, sid in alive_tokens(s, f"{keys.PREFIX}/{self.run}/alive", 0.5):
                if role in ("agent", "leader") and vid in self.world.row:
                    self._token_changed(role, vid, sid, True)
            if expected <= set(self.peers.pinned):
                break
            time.sleep(0.05)
        missing = expected - set(self.peers.pinned)
        if missing:
            names = [f"agent {i}" for i in sorted(missing) if i != VIRTUAL_LEADER_ID]
            names += ["leader"] if VIRTUAL_LEADER_ID in missing else []
            raise StartupError(f"run {self.run!r}: never appeared within {startup_timeout_s:.0f} s: {', '.join(names)}")
        pubs = list(self._ticks.values())

        def matched() -> bool:
            return all(p.matching_status.matching for p in pubs)

        wait_for(lambda: self.stop_requested.is_set() or matched(), max(1.0, deadline - time.monotonic()))
        if not matched():
            raise StartupError(f"run {self.run!r}: peers are alive but not subscribed to their ticks")
        self._flying = True  # from now on a peer that leaves is lost, or ends the flight
        self.stats.startup_s = time.monotonic() - t0

    def _beat(self, n: int) -> None:
        """The supervisor's ``n``-th beat, to every vehicle's process (sealed for each)."""
        for vid, pub in self._beats.items():
            pub.put(encode_beat(self.run, vid, n, keys=self.auth, sid=self.sid, clock=self.k))

    def _on_peer(self, sample: zenoh.Sample) -> None:
        parsed = keys.parse_alive_key(str(sample.key_expr))
        if parsed is None:
            return
        role, vid, sid = parsed
        if role in ("agent", "leader") and vid in self.world.row:
            self._token_changed(role, vid, sid, sample.kind != zenoh.SampleKind.DELETE)

    def _token_changed(self, role: str, vid: int, sid: str, present: bool) -> None:
        if vid in self.dead:
            return  # its agent is not part of this flight, whoever runs it
        self._peer_changed(role, vid, self.peers.token(vid, sid, present))

    def _peer_changed(self, role: str, vid: int, what: PeerEvent | None, *, silent: bool = False) -> None:
        who = "leader" if vid == VIRTUAL_LEADER_ID else f"agent {vid}"
        if what is PeerEvent.JOINED:
            self._heard[vid] = time.monotonic()
        if what is PeerEvent.CONFLICT:
            self._event(
                "conflict",
                who,
                self.k,
                f"a second session claims {who}: refused",
                detail="a second session claims this vehicle; its messages are refused",
            )
        if not self._flying or what not in (PeerEvent.JOINED, PeerEvent.LOST):
            return
        if what is PeerEvent.LOST:
            if self.sc.faults.on_agent_loss == "end":
                if not self.stop_requested.is_set():
                    self.stop_reason = f"{role} {vid} left" if role == "agent" else "leader left"
                    self.stop_requested.set()
                return
            self.gone.add(vid)  # at once: the clock stops waiting for it within this sample
            self.membership.put(Change(Membership.SILENT if silent else Membership.LOST, vid))
        else:
            self.membership.put(Change(Membership.BACK, vid))

    def _event(self, event: str, who: str, k: int, say: str, detail: str | None = None) -> None:
        """Keep a peer event of sample k (``metrics.json``'s ``peer_events``) and say it on stdout."""
        self.events.append({"event": event, "who": who, "sample": k, **({"detail": detail} if detail else {})})
        print(f"ndmpc supervisor: {say}", flush=True)

    def close(self, reason: str) -> None:
        try:
            pinned = dict(self.peers.pinned)
            for vid, pub in self._stops.items():
                pub.put(encode_stop(self.run, vid, reason, keys=self.auth, sid=self.sid, to=pinned.get(vid, "")))
        finally:
            if self._challenger is not None:
                self._challenger.close()
            if self._beater is not None:
                self._beater.close()
            handles = (self._token_sub, self._beat_sub, self._token, self._sub)
            for h in (*handles, *self._beats.values(), *self._stops.values(), *self._ticks.values()):
                if h is not None:
                    h.undeclare()
            for plane in self._obstacle_planes:
                plane.close()

    # -- the clock --------------------------------------------------------------------------
    def _apply_membership(self, k: int, rejoining: set[int]) -> None:
        """Apply the peers that left or came back since the last sample."""
        while True:
            try:
                what, vid = self.membership.get_nowait()
            except queue.Empty:
                return
            who = "leader" if vid == VIRTUAL_LEADER_ID else f"agent {vid}"
            if what is Membership.LOST:
                self._event("lost", who, k, f"{who} lost at sample {k}; its vehicle hovers")
            elif what is Membership.SILENT:
                detail = f"silent for {SILENCE_S:g} s (no beat, no state) while its token is up"
                self._event("lost", who, k, f"{who} lost at sample {k} ({detail}); its vehicle hovers", detail=detail)
            elif vid in self.gone:
                self.gone.discard(vid)
                rejoining.add(vid)
                self._event("rejoined", who, k, f"{who} rejoined at sample {k}")

    def _everyone_gone(self) -> bool:
        return all(vid in self.gone for vid in self.world.ids)

    def _router_lost(self) -> bool:
        try:
            return not list(self.session.info.routers_zid())
        except Exception:  # a closed session: as lost as it gets
            return True

    def _pause_until_back(self, k: int) -> bool:
        """Every peer is gone at once (their tokens went together: the router died, or the
        network): the clock stops until every one of them is back, or ``reconnect_s`` passes.
        Returns whether the flight goes on; otherwise ``stop_reason`` names the loss."""
        lost = set(self.world.ids) - self.dead
        cause = "router lost" if self._router_lost() else "every peer lost"
        self._event("paused", cause, k, f"{cause} at sample {k}; the clock waits up to {self.reconnect_s:.0f} s")
        deadline = time.monotonic() + self.reconnect_s
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            self._apply_membership(k, self._rejoining)
            if not lost & self.gone:
                self._event("resumed", cause, k, f"every peer is back; resuming at sample {k}")
                return True
            time.sleep(0.05)
        if not self.stop_requested.is_set():
            self.stop_reason = f"{cause} for {self.reconnect_s:.0f} s"
            self.stop_requested.set()
        return False

    def fly(self) -> int:
        """Fly until the end or a stop request; returns the number of samples flown."""
        t_first = time.monotonic()
        paused_s = 0.0  # the time the clock stood still: paced samples keep their spacing
        for k in range(self.sc.steps):
            if self.pace_s > 0:  # sample k starts no earlier than k pace_s after sample 0
                self.stop_requested.wait(max(0.0, t_first + paused_s + k * self.pace_s - time.monotonic()))
            if self.stop_requested.is_set():
                return k
            self.k = k
            self._apply_membership(k, self._rejoining)
            if self._everyone_gone() and len(self.gone) > len(self.dead):
                t_pause = time.monotonic()
                if not self._pause_until_back(k):
                    return k
                paused_s += time.monotonic() - t_pause
            expected = self._send_ticks(k)
            t_tick = time.monotonic()
            if k == 0:
                self.stats.first_tick_unix = time.time()
            got = self._collect(k, expected, t_tick)
            if self.stop_requested.is_set() and not expected - self.gone <= got.keys():
                return k  # this sample never completed: the record keeps samples < k
            self._apply(k, got)
            if self.journal is not None:
                self.journal.append(k, self.record)
            if self.recorder is not None:
                self.recorder.sample(k, self.record)
            if (k + 1) % self.progress_every == 0:
                print(f"{PROGRESS}{k + 1}/{self.sc.steps}", flush=True)
        return self.sc.steps

    def _send_ticks(self, k: int) -> set[int]:
        """Publish every present vehicle's tick of sample k: its configuration, the input
        applied at k-1, and which broadcasts its links deliver at k (names only: the agent
        has heard them itself, SPEC 8; with a real network, none); returns the vehicles whose
        state is now awaited."""
        world = self.world
        real = self.sc.network.mode == "real"
        due = {} if real else self.net.due(k)
        if k % self._digest_window == 0:
            self._digests = {
                key: d
                for key, d in self._digests.items()
                if key[1] >= k - self._digest_window or self._newest.get(key[0]) == key[1]
            }
        for msgs in due.values():
            for b in msgs:
                if self._newest.get(b.vehicle, -1) < b.k:
                    self._newest[b.vehicle] = b.k
        expected = set()
        for n, vid in enumerate(world.ids):
            msgs = due.get(vid, [])
            if vid in self.gone:
                self.net.stats.undeliverable += len(msgs)  # its process is gone
                continue
            named = None if real else [(b.vehicle, b.k, self._digests[(b.vehicle, b.k)]) for b in msgs]
            if vid in self._rejoining:  # catch up: the newest data of every vehicle it listens to
                if named is not None:
                    heard = self.net.audible(vid, self.plant.positions)
                    named = [
                        (s, self._newest[s], self._digests[(s, self._newest[s])]) for s in heard if s in self._newest
                    ] + named
                self._rejoining.discard(vid)
            q, u = self.plant.measured[n], self.plant.u_applied[n]
            to = self.peers.pinned.get(vid, "")  # the session proven for it (a replayed tick names another)
            payload = encode_tick(self.run, vid, k, q, u, named, keys=self.auth, sid=self.sid, to=to)
            self._ticks[vid].put(payload)
            self.stats.bytes_ticks += len(payload)
            expected.add(vid)
        return expected

    def _collect(self, k: int, expected: set[int], t_tick: float) -> dict[int, StateMessage]:
        """The states of sample k that arrive before the deadline (or until every expected
        vehicle that is still there has answered, or a stop). A second, different state of a
        vehicle for the same sample is a conflict: counted, refused (the first stands)."""
        deadline_s = self.sc.solver.deadline_ms / 1e3
        got: dict[int, StateMessage] = {}
        while not expected - self.gone <= got.keys():
            left = deadline_s - (time.monotonic() - t_tick)
            if left <= 0 or self.stop_requested.is_set():
                break
            try:
                msg = self.inbox.get(timeout=min(left, 0.01))
            except queue.Empty:
                msg = None
            if msg is not None and msg.broadcast.k != k:
                self.stats.late_messages += 1
            elif msg is not None:
                self._take(got, msg)
            self._silenced(expected - self.gone - got.keys())
        while True:  # what is already waiting: a conflicting twin is counted now, not next sample
            try:
                msg = self.inbox.get_nowait()
            except queue.Empty:
                break
            if msg.broadcast.k == k:
                self._take(got, msg)
            else:
                self.inbox.put(msg)  # a later sample's (cannot be: states answer ticks); keep it
                break
        self.stats.wait_s.append(time.monotonic() - t_tick)
        steps = [m.step_ms for m in got.values() if np.isfinite(m.step_ms)]
        self.stats.compute_s.append(max(steps, default=0.0) / 1e3)
        return got

    def _silenced(self, waiting: set[int]) -> None:
        """Those of ``waiting`` silent for longer than :data:`SILENCE_S` are lost (a process
        whose token a stranger copied died: no beat, no state)."""
        now = time.monotonic()
        for vid in waiting:
            if now - self._heard.get(vid, now) > SILENCE_S:
                role = "leader" if vid == VIRTUAL_LEADER_ID else "agent"
                self._peer_changed(role, vid, self.peers.silence(vid), silent=True)

    def _take(self, got: dict[int, StateMessage], msg: StateMessage) -> None:
        vid = msg.broadcast.vehicle
        first = got.get(vid)
        if first is None:
            got[vid] = msg
            self.received[vid] = msg.received
            self._digests[(vid, msg.broadcast.k)] = msg.digest
        elif not (
            np.array_equal(first.broadcast.q, msg.broadcast.q)
            and np.array_equal(first.broadcast.plan, msg.broadcast.plan)
        ):
            self.stats.conflicting_states += 1
            self.stats.bad("state", BadMessage("conflict", "a second, different state of this vehicle and sample"))

    def _apply(self, k: int, got: dict[int, StateMessage]) -> None:
        """Close sample k with the states that arrived (:meth:`ndmpc.plant.sample.Plant.close`:
        the rule the single-process flight applies too)."""
        self.plant.close(
            k,
            {vid: m.broadcast for vid, m in got.items()},
            {vid: m.diagnostics for vid, m in got.items() if vid != VIRTUAL_LEADER_ID},
            self.gone,
        )
        self._publish_obstacles(k)

    def _publish_obstacles(self, k: int) -> None:
        """Send every moving obstacle's measured state of k (SPEC 9) under its cell's key, as
        the supervisor's, and keep its digest for the ticks that deliver it."""
        for plane, b in zip(self._obstacle_planes, self.plant.obstacle_states, strict=True):
            payload = encode_state(self.run, StateMessage(b), keys=self.auth, sid=self.sid)
            plane.publish(k, b.q, payload)
            self._digests[(b.vehicle, k)] = state_digest(payload)
