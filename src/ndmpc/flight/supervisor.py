"""The supervisor process (``ndmpc supervisor``): ground truth, the lock-step clock, the
network emulator, the record and the Rerun stream.

Sample k begins when the supervisor publishes, for every vehicle, its tick: its measured
configuration, the input applied at k-1 and what its network links deliver at k
(:class:`~ndmpc.plant.network.Network`). It then waits for every vehicle's state of k, up
to ``solver.deadline_ms`` after the tick. A vehicle that misses the deadline gets the next
element of its last plan applied (clipped to the limits, a hover beyond the plan), counted as
a deadline miss, and its late broadcast is never delivered. All inputs of k are applied
together.

Vehicle faults (``faults.on_agent_loss: continue``, the default): when an agent's or V0's
process disappears (its liveliness token goes: milliseconds for a killed process on one host,
the zenoh lease across a broken link) the supervisor stops waiting for it from that sample on;
its vehicle's inner loop flies the rest of its last plan and hovers, recorded as ``lost``, and
its broadcasts stop. When the same agent comes back it gets its ticks again, the first one
carrying the newest broadcast of every vehicle it listens to, and resumes. With ``end`` a
departing peer ends the flight (exit code 4).
"""

from __future__ import annotations

import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    broadcast_entry,
    decode_state,
    encode_stop,
    encode_tick,
)
from ndmpc.bus.session import (
    SessionOptions,
    alive_ids,
    open_session,
    publisher,
    wait_for,
)
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.formation.information import Broadcast
from ndmpc.formation.topology import listens_to
from ndmpc.model import fallback_plan
from ndmpc.output.artefacts import write_artefacts
from ndmpc.output.metrics import summary
from ndmpc.output.record import FlightRecord
from ndmpc.plant.network import Network
from ndmpc.plant.world import World

PROGRESS_EVERY = 50  # samples between progress lines on stdout, by default
PROGRESS = "ndmpc supervisor: sample "  # a progress line: PROGRESS + "k/K" (ndmpc fly parses it)


class StartupError(RuntimeError):
    """A peer never appeared; the message names it."""


class Supervisor:
    """One flight's supervisor over an open zenoh session."""

    def __init__(self, scenario: Scenario, session: zenoh.Session, run: str, *, recorder=None,
                 pace_s: float = 0.0, stop: threading.Event | None = None, progress_every: int = PROGRESS_EVERY) -> None:
        self.sc = scenario
        self.progress_every = max(1, progress_every)
        self.pace_s = pace_s  # each sample lasts at least this long (0: as fast as the agents)
        self.session = session
        self.run = run
        self.recorder = recorder
        self.world = World(scenario)
        self.net = Network(scenario)
        self.sources = {vid: listens_to(scenario, vid) for vid in scenario.ids}
        self.sources[VIRTUAL_LEADER_ID] = []
        self.dead = set(scenario.faults.dead_agents)  # agents that never run (faults.dead_agents)
        self.gone: set[int] = set(self.dead)  # vehicles whose process is gone (read by the clock thread)
        self.membership: queue.SimpleQueue[tuple[str, int]] = queue.SimpleQueue()  # ("lost" | "back", id)
        self.events: list[dict] = []  # lost and rejoined, with the sample they took effect
        self.leader_lost_samples = 0
        self.record = FlightRecord.empty(scenario)
        self.record.q[0] = self.world.q
        self.inbox: queue.SimpleQueue[StateMessage] = queue.SimpleQueue()  # in C: one hand-off per state
        self.bad_messages = 0
        self.bad_reasons: dict[str, int] = {}
        self.late_messages = 0
        self.bytes_in = 0
        self.bytes_ticks = 0
        self.stop_requested = stop or threading.Event()  # set by a signal or a peer that left
        self.stop_reason = ""
        self.k = 0
        self.wait_s: list[float] = []  # per sample: from ticks published to the last state in
        self.cpu_s = 0.0  # CPU time of this process over the flight (set by run)
        self.compute_s: list[float] = []  # per sample: the longest a process took from tick to state
        self.startup_s = float("nan")
        self.first_tick_unix = float("nan")
        # carried from sample to sample by fly
        self._u_applied = np.zeros_like(self.world.q)  # (N + 1, 4) the inputs applied at k-1
        self._last_plan = np.zeros((len(self.world.ids), scenario.horizon, 4))
        self._newest: dict[int, Broadcast] = {}  # the newest broadcast of each vehicle delivered to anyone
        self._rejoining: set[int] = set()

    # -- bus --------------------------------------------------------------------------------
    def _on_state(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        self.bytes_in += len(raw)
        sender = keys.parse_state_key(str(sample.key_expr))
        try:
            if sender is None or sender not in self.world.row:
                raise BadMessage(f"key {sample.key_expr} is no vehicle of this run")
            self.inbox.put(decode_state(raw, run=self.run, horizon=self.sc.horizon, sender=sender,
                                        steps=self.sc.steps))
        except BadMessage as err:
            self.bad_messages += 1
            reason = str(err).split(":")[0]
            self.bad_reasons[reason] = self.bad_reasons.get(reason, 0) + 1

    def open(self, startup_timeout_s: float) -> None:
        t0 = time.monotonic()
        s = self.session
        self._sub = s.declare_subscriber(f"{keys.PREFIX}/{self.run}/vehicle/*/state", self._on_state)
        self._ticks = {vid: publisher(s, keys.tick(self.run, vid)) for vid in self.world.ids}
        self._stop = publisher(s, keys.stop(self.run))
        self._token = s.liveliness().declare_token(keys.alive(self.run, "supervisor", 0))
        expected = {"agent": {str(v) for v in self.sc.ids if v not in self.dead}, "leader": {"0"}}
        deadline = time.monotonic() + startup_timeout_s
        missing: dict[str, set[str]] = dict(expected)
        while time.monotonic() < deadline and not self.stop_requested.is_set():
            missing = {role: ids - alive_ids(s, f"{keys.PREFIX}/{self.run}/alive/{role}", 0.5)
                       for role, ids in expected.items()}
            if not any(missing.values()):
                break
            time.sleep(0.05)
        if any(missing.values()):
            names = [f"agent {i}" for i in sorted(missing["agent"], key=int)] + (["leader"] if missing["leader"] else [])
            raise StartupError(f"run {self.run!r}: never appeared within {startup_timeout_s:.0f} s: {', '.join(names)}")
        pubs = list(self._ticks.values())

        def matched() -> bool:
            return all(p.matching_status.matching for p in pubs)

        wait_for(lambda: self.stop_requested.is_set() or matched(), max(1.0, deadline - time.monotonic()))
        if not matched():
            raise StartupError(f"run {self.run!r}: peers are alive but not subscribed to their ticks")
        # from now on a peer that leaves (its process ended, its token gone) is lost, or ends
        # the flight (faults.on_agent_loss)
        self._peers = s.liveliness().declare_subscriber(f"{keys.PREFIX}/{self.run}/alive/*/*", self._on_peer)
        self.startup_s = time.monotonic() - t0

    def _on_peer(self, sample: zenoh.Sample) -> None:
        role, vid_text = str(sample.key_expr).split("/")[-2:]
        if role not in ("agent", "leader") or not vid_text.isdigit() or int(vid_text) not in self.world.row:
            return
        vid = int(vid_text)
        if vid in self.dead:
            return  # its agent is not part of this flight, whoever runs it
        if sample.kind == zenoh.SampleKind.DELETE:
            if self.sc.faults.on_agent_loss == "end":
                if not self.stop_requested.is_set():
                    self.stop_reason = f"{role} {vid} left" if role == "agent" else "leader left"
                    self.stop_requested.set()
                return
            self.gone.add(vid)  # at once: the clock stops waiting for it within this sample
            self.membership.put(("lost", vid))
        else:
            self.membership.put(("back", vid))

    def close(self, reason: str) -> None:
        try:
            self._stop.put(encode_stop(self.run, reason))
        finally:
            peers = [self._peers] if hasattr(self, "_peers") else []
            for h in (*peers, self._token, self._sub, self._stop, *self._ticks.values()):
                h.undeclare()

    # -- the clock --------------------------------------------------------------------------
    def _membership(self, k: int, rejoining: set[int]) -> None:
        """Apply the peers that left or came back since the last sample."""
        while True:
            try:
                what, vid = self.membership.get_nowait()
            except queue.Empty:
                return
            who = "leader" if vid == VIRTUAL_LEADER_ID else f"agent {vid}"
            if what == "lost":
                self.events.append({"event": "lost", "who": who, "sample": k})
                print(f"ndmpc supervisor: {who} lost at sample {k}; its vehicle hovers", flush=True)
            elif vid in self.gone:
                self.gone.discard(vid)
                rejoining.add(vid)
                self.events.append({"event": "rejoined", "who": who, "sample": k})
                print(f"ndmpc supervisor: {who} rejoined at sample {k}", flush=True)

    def fly(self) -> int:
        """Fly until the end or a stop request; returns the number of samples flown."""
        t_first = time.monotonic()
        for k in range(self.sc.steps):
            if self.pace_s > 0:  # sample k starts no earlier than k pace_s after sample 0
                self.stop_requested.wait(max(0.0, t_first + k * self.pace_s - time.monotonic()))
            if self.stop_requested.is_set():
                return k
            self.k = k
            self._membership(k, self._rejoining)
            expected = self._send_ticks(k)
            t_tick = time.monotonic()
            if k == 0:
                self.first_tick_unix = time.time()
            got = self._collect(k, expected, t_tick)
            if self.stop_requested.is_set() and not expected - self.gone <= got.keys():
                return k  # this sample never completed: the record keeps samples < k
            self._apply(k, got)
            if self.recorder is not None:
                self.recorder.sample(k, self.record)
            if (k + 1) % self.progress_every == 0:
                print(f"{PROGRESS}{k + 1}/{self.sc.steps}", flush=True)
        return self.sc.steps

    def _send_ticks(self, k: int) -> set[int]:
        """Publish every present vehicle's tick of sample k (what its links deliver at k);
        returns the vehicles whose state is now awaited."""
        world = self.world
        due = self.net.due(k)
        # the N^2 deliveries carry at most a few broadcasts per sender: work on those
        distinct = {id(b): b for msgs in due.values() for b in msgs}
        for b in distinct.values():
            if b.vehicle not in self._newest or self._newest[b.vehicle].k < b.k:
                self._newest[b.vehicle] = b
        entries = {key: broadcast_entry(b) for key, b in distinct.items()}  # encoded once, sent to many
        expected = set()
        for n, vid in enumerate(world.ids):
            msgs = due.get(vid, [])
            if vid in self.gone:
                self.net.stats.undeliverable += len(msgs)  # its process is gone
                continue
            if vid in self._rejoining:  # catch up: the newest data of every vehicle it listens to
                msgs = [self._newest[s] for s in self.sources[vid] if s in self._newest] + msgs
                self._rejoining.discard(vid)
            items = [entries[id(b)] if id(b) in entries else broadcast_entry(b) for b in msgs]
            payload = encode_tick(self.run, vid, k, world.q[n], self._u_applied[n], items)
            self._ticks[vid].put(payload)
            self.bytes_ticks += len(payload)
            expected.add(vid)
        return expected

    def _collect(self, k: int, expected: set[int], t_tick: float) -> dict[int, StateMessage]:
        """The states of sample k that arrive before the deadline (or until every expected
        vehicle that is still there has answered, or a stop)."""
        deadline_s = self.sc.solver.deadline_ms / 1e3
        got: dict[int, StateMessage] = {}
        while not expected - self.gone <= got.keys():
            left = deadline_s - (time.monotonic() - t_tick)
            if left <= 0 or self.stop_requested.is_set():
                break
            try:
                msg = self.inbox.get(timeout=min(left, 0.01))
            except queue.Empty:
                continue
            if msg.broadcast.k != k:
                self.late_messages += 1
                continue
            got[msg.broadcast.vehicle] = msg
        self.wait_s.append(time.monotonic() - t_tick)
        steps = [m.step_ms for m in got.values() if np.isfinite(m.step_ms)]
        self.compute_s.append(max(steps, default=0.0) / 1e3)
        return got

    def _apply(self, k: int, got: dict[int, StateMessage]) -> None:
        """Apply every vehicle's input of sample k together, record the sample, and offer the
        broadcasts that reached the supervisor to the network. A vehicle without a state (a
        deadline miss, a process gone) flies the next element of its last plan (clipped)."""
        sc, world, rec = self.sc, self.world, self.record
        u = np.empty_like(world.q)
        sent = []
        for n, vid in enumerate(world.ids):
            msg = got.get(vid)
            if msg is None:  # deadline miss or a lost process: the inner loop flies on
                plan = fallback_plan(self._last_plan[n], self._u_applied[n], sc.u_max, sc.du_max)
                lost = vid in self.gone
                if vid == VIRTUAL_LEADER_ID:
                    self.leader_lost_samples += int(lost)
                else:
                    rec.lost[k, n - 1] = lost
                    rec.deadline_miss[k, n - 1] = not lost
                    rec.fallback[k, n - 1] = True
            else:
                plan = msg.broadcast.plan
                sent.append(msg.broadcast)
                if vid != VIRTUAL_LEADER_ID:
                    rec.put_diagnostics(k, n - 1, msg.diagnostics)
            u[n] = plan[0]
            rec.plans[k, n] = plan
            self._last_plan[n] = plan
        self.net.send(k, sent)
        rec.u[k] = u
        world.apply(u)
        rec.q[k + 1] = world.q
        self._u_applied = u


@dataclass(frozen=True)
class SupervisorOptions:
    """What ``ndmpc supervisor`` is told besides the scenario and the session.

    Attributes
    ----------
    out : the output folder (metrics, trajectories, figures, ``flight.rrd``, ``logs/``).
    run_id : the run's id (its keys are ``ndmpc/<run_id>/...``).
    startup_timeout_s : how long to wait for every agent and the leader [s].
    rerun_connect : also stream to a viewer at this URL.
    spawn_viewer : spawn a native viewer and stream to it.
    record : write ``flight.rrd`` (off for benchmarks).
    pace_ms : each sample lasts at least this long [ms] (0: as fast as the agents).
    progress_every : samples between progress lines on stdout.
    """

    out: Path
    run_id: str
    startup_timeout_s: float = 60.0
    rerun_connect: str | None = None
    spawn_viewer: bool = False
    record: bool = True
    pace_ms: float = 0.0
    progress_every: int = PROGRESS_EVERY


def run(scenario: Scenario, session: SessionOptions, options: SupervisorOptions) -> int:
    """``ndmpc supervisor``: fly, write the artefacts and finalise the recording, and only then
    tell the other processes that the flight is over (so nothing that stops with them, a
    ``docker compose`` abort say, can cut the record short).

    SIGTERM and SIGINT are handled from the start: one that comes before the recording exists
    leaves nothing behind; one that comes later, in start-up or in flight, leaves a finalised
    recording and metrics covering every sample flown (none, in start-up)."""
    from ndmpc.output.recording import Recorder

    stop = threading.Event()
    signalled: list[str] = []

    def on_signal(signum, _frame) -> None:
        signalled.append(signal.Signals(signum).name)
        stop.set()

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, on_signal)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    with open_session(session) as zs:
        if stop.is_set():
            return exit_code(signalled[0])
        recorder = Recorder(scenario, out / "flight.rrd", run_id=options.run_id, connect=options.rerun_connect,
                            spawn=options.spawn_viewer, enabled=options.record)
        sup = Supervisor(scenario, zs, options.run_id, recorder=recorder, pace_s=options.pace_ms / 1e3, stop=stop,
                         progress_every=options.progress_every)
        reason = "aborted"
        try:
            t0 = time.monotonic()
            flown, fly_s, reason = _start_and_fly(sup, options, stop)
            if reason is None:
                return 3  # start-up failed (said on stderr); nothing was recorded
            reason = reason or sup.stop_reason or (signalled[0] if signalled else "")
            reason = reason or ("done" if flown == scenario.steps else "aborted")
            metrics = _write_outputs(sup, recorder, out, flown, fly_s, reason, wall_s=time.monotonic() - t0)
        finally:
            recorder.finish()  # no-op when already finished
            try:
                sup.close(reason if reason is not None else "startup failed")
            except Exception as err:  # the record is safe already; say why the goodbye failed
                print(f"ndmpc supervisor: could not announce the end: {err!r}", file=sys.stderr)
    print(summary(metrics, out))
    return exit_code(reason)


def _start_and_fly(sup: Supervisor, options: SupervisorOptions, stop: threading.Event) -> tuple[int, float, str | None]:
    """Wait for the peers, then fly; returns the samples flown, the flight's wall time [s] and
    a stop reason of its own: ``None`` when start-up failed, ``error: ...`` when the flight
    aborted on an exception (the samples before it are kept), ``""`` otherwise."""
    try:
        sup.open(options.startup_timeout_s)
    except StartupError as err:
        if stop.is_set():
            return 0, 0.0, ""
        print(f"ndmpc supervisor: {err}", file=sys.stderr)
        return 0, 0.0, None
    if stop.is_set():
        return 0, 0.0, ""
    sc = sup.sc
    print(f"ndmpc supervisor: run {options.run_id!r}: {len(sc.vehicles)} agents and the leader are up "
          f"after {sup.startup_s:.2f} s; flying {sc.steps} samples", flush=True)
    t_fly, cpu_fly = time.monotonic(), time.process_time()
    try:
        flown, reason = sup.fly(), ""
    except Exception as err:  # a bug must not lose the samples already flown
        flown, reason = sup.k, f"error: {err!r}"
        print(f"ndmpc supervisor: flight aborted at sample {sup.k}: {err!r}", file=sys.stderr)
    sup.cpu_s = time.process_time() - cpu_fly
    return flown, time.monotonic() - t_fly, reason


def _write_outputs(sup: Supervisor, recorder, out: Path, flown: int, fly_s: float, reason: str, *,
                   wall_s: float) -> dict:
    """Metrics, trajectories and figures of the samples flown, then the finished recording."""
    sc = sup.sc
    rec = sup.record if flown == sc.steps else sup.record.truncated(flown)
    extra = {"network": sup.net.report(), "recording": recorder.drain(),
             "distributed": distributed_metrics(sup, sc, rec, flown, fly_s, reason, sup.run)}
    metrics = write_artefacts(rec, sc, out, wall_s=wall_s, extra=extra)
    recorder.finish(metrics)
    if metrics["recording"]["errors"]:
        print(f"ndmpc supervisor: the recording lost {metrics['recording']['errors']} samples "
              f"({metrics['recording']['last_error']})", file=sys.stderr)
    return metrics


def exit_code(reason: str) -> int:
    """0 for a finished flight, 130 when stopped by a signal, 4 when a peer left, 1 on error."""
    if reason == "done":
        return 0
    if reason in ("SIGTERM", "SIGINT"):
        return 130
    if reason.endswith(" left"):
        return 4
    return 1


def distributed_metrics(sup: Supervisor, scenario: Scenario, rec: FlightRecord, flown: int, fly_s: float,
                        reason: str, run_id: str) -> dict:
    """The ``distributed`` block of ``metrics.json``."""
    wait = np.asarray(sup.wait_s[:flown])
    compute = np.asarray(sup.compute_s[:flown])
    n_veh = len(scenario.vehicles) + 1
    return {
        "run_id": run_id,
        "stop_reason": reason,
        "samples_flown": flown,
        "startup_s": sup.startup_s,
        "first_tick_unix": sup.first_tick_unix,
        "fly_s": fly_s,
        # CPU time of the supervisor process over the flight (all its threads: Rerun included)
        "supervisor_cpu_s": sup.cpu_s,
        "sample_ms_p50": float(np.median(wait) * 1e3) if flown else float("nan"),
        # the wait for the last state of a sample, less the longest time any process spent
        # from its tick to its state (decoding, prediction, solve, encoding): what the
        # messages and the synchronisation cost
        "messaging_ms_per_sample_p50": float(np.median(wait - compute) * 1e3) if flown else float("nan"),
        "compute_ms_per_sample_p50": float(np.median(compute) * 1e3) if flown else float("nan"),
        "bad_messages": sup.bad_messages,
        "bad_reasons": sup.bad_reasons,
        "late_messages": sup.late_messages,
        "peer_events": sup.events,
        "leader_lost_samples": sup.leader_lost_samples,
        # what one vehicle sends a sample (its state: configuration, plan, diagnostics)
        "bytes_sent_per_vehicle_sample": sup.bytes_in / max(1, flown * n_veh),
        # what one vehicle receives a sample: its tick, which carries the broadcasts its links
        # deliver (each agent listens to every other vehicle and its ancestors)
        "bytes_received_per_vehicle_sample": sup.bytes_ticks / max(1, flown * n_veh),
        "payload_bytes_per_broadcast": 8 * (4 + 4 * scenario.horizon),
    }
