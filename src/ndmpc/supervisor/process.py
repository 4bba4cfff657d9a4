"""The supervisor process (``ndmpc supervisor``): ground truth, the lock-step clock, the
network emulator, the record and the Rerun stream.

Sample k begins when the supervisor publishes, for every vehicle, its measured configuration
and the input applied at k-1 (``tick``), together with the network bundle of k: every
broadcast stamped ``k - tau`` (:class:`~ndmpc.supervisor.world.DelayLine`). It then waits
for every vehicle's state of k, up to ``solver.deadline_ms`` after the tick. A vehicle that
misses the deadline gets the next element of its last plan applied (clipped to the limits),
counted as a deadline miss, and its late broadcast is never delivered. All inputs of k are
applied together.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    decode_state,
    encode_net,
    encode_stop,
    encode_tick,
)
from ndmpc.bus.session import alive_ids, open_session, publisher, wait_for
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.controller import fallback_plan
from ndmpc.outputs import write_artefacts
from ndmpc.record import FlightRecord
from ndmpc.supervisor.world import DelayLine, World

PROGRESS_EVERY = 50  # samples between progress lines on stdout


class StartupError(RuntimeError):
    """A peer never appeared; the message names it."""


class Supervisor:
    """One flight's supervisor over an open zenoh session."""

    def __init__(self, scenario: Scenario, session: zenoh.Session, run: str, *, recorder=None) -> None:
        self.sc = scenario
        self.session = session
        self.run = run
        self.recorder = recorder
        self.world = World(scenario)
        self.net = DelayLine(scenario.network.tau)
        self.record = FlightRecord.empty(scenario)
        self.record.q[0] = self.world.q
        self.inbox: queue.Queue[StateMessage] = queue.Queue()
        self.bad_messages = 0
        self.bad_reasons: dict[str, int] = {}
        self.late_messages = 0
        self.bytes_in = 0
        self.bytes_ticks = 0
        self.bytes_net = 0
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self.k = 0
        self.wait_s: list[float] = []  # per sample: from ticks published to the last state in
        self.startup_s = float("nan")
        self.first_tick_unix = float("nan")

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
        self._net = publisher(s, keys.net(self.run))
        self._stop = publisher(s, keys.stop(self.run))
        self._token = s.liveliness().declare_token(keys.alive(self.run, "supervisor", 0))
        expected = {"agent": {str(v) for v in self.sc.ids}, "leader": {"0"}}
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
        pubs = [*self._ticks.values(), self._net]
        if not wait_for(lambda: all(p.matching_status.matching for p in pubs), max(1.0, deadline - time.monotonic())):
            raise StartupError(f"run {self.run!r}: peers are alive but not subscribed to their ticks")
        # from now on a peer that leaves (its process ended, its token gone) ends the flight
        self._peers = s.liveliness().declare_subscriber(f"{keys.PREFIX}/{self.run}/alive/*/*", self._on_peer)
        self.startup_s = time.monotonic() - t0

    def _on_peer(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        role, vid = str(sample.key_expr).split("/")[-2:]
        if role in ("agent", "leader") and not self.stop_requested.is_set():
            self.stop_reason = f"{role} {vid} left" if role == "agent" else "leader left"
            self.stop_requested.set()

    def close(self, reason: str) -> None:
        try:
            self._stop.put(encode_stop(self.run, reason))
        finally:
            peers = [self._peers] if hasattr(self, "_peers") else []
            for h in (*peers, self._token, self._sub, self._net, self._stop, *self._ticks.values()):
                h.undeclare()

    # -- the clock --------------------------------------------------------------------------
    def fly(self) -> int:
        """Fly until the end or a stop request; returns the number of samples flown."""
        sc, world, rec = self.sc, self.world, self.record
        n_all = len(world.ids)
        deadline_s = sc.solver.deadline_ms / 1e3
        u_applied = np.zeros_like(world.q)
        last_plan = np.zeros((n_all, sc.horizon, 4))
        stamp = {vid: -sc.network.tau for vid in world.ids}  # newest delivered broadcast
        leader_of = {v.id: v.leader for v in sc.vehicles}
        for k in range(sc.steps):
            if self.stop_requested.is_set():
                return k
            self.k = k
            bundle = self.net.due(k)
            for b in bundle:
                stamp[b.vehicle] = max(stamp[b.vehicle], b.k)
            payload = encode_net(self.run, k, bundle)
            self._net.put(payload)
            self.bytes_net += len(payload)
            for n, vid in enumerate(world.ids):
                payload = encode_tick(self.run, vid, k, world.q[n], u_applied[n])
                self._ticks[vid].put(payload)
                self.bytes_ticks += len(payload)
            t_tick = time.monotonic()
            if k == 0:
                self.first_tick_unix = time.time()
            got: dict[int, StateMessage] = {}
            while len(got) < n_all:
                left = deadline_s - (time.monotonic() - t_tick)
                if left <= 0 or self.stop_requested.is_set():
                    break
                try:
                    msg = self.inbox.get(timeout=min(left, 0.05))
                except queue.Empty:
                    continue
                if msg.broadcast.k != k:
                    self.late_messages += 1
                    continue
                got[msg.broadcast.vehicle] = msg
            self.wait_s.append(time.monotonic() - t_tick)
            if self.stop_requested.is_set() and len(got) < n_all:
                return k  # this sample never completed: the record keeps samples < k
            u = np.empty_like(world.q)
            for n, vid in enumerate(world.ids):
                msg = got.get(vid)
                if msg is None:  # deadline miss: the inner loop flies on along the last plan
                    plan = fallback_plan(last_plan[n], u_applied[n], sc.u_max, sc.du_max)
                    if vid != VIRTUAL_LEADER_ID:
                        rec.deadline_miss[k, n - 1] = True
                        rec.fallback[k, n - 1] = True
                else:
                    plan = msg.broadcast.plan
                    self.net.send(msg.broadcast)
                    if vid != VIRTUAL_LEADER_ID:
                        rec.solve_ms[k, n - 1] = msg.solve_ms
                        rec.success[k, n - 1] = msg.success
                        rec.rescued[k, n - 1] = msg.rescued
                        rec.fallback[k, n - 1] = msg.fallback
                        rec.iterations[k, n - 1] = msg.iterations
                u[n] = plan[0]
                rec.plans[k, n] = plan
                last_plan[n] = plan
            rec.u[k] = u
            world.apply(u)
            rec.q[k + 1] = world.q
            u_applied = u
            if self.recorder is not None:
                self.recorder.sample(k, rec, {vid: k - stamp[lead] for vid, lead in leader_of.items()})
            if (k + 1) % PROGRESS_EVERY == 0:
                print(f"ndmpc supervisor: sample {k + 1}/{sc.steps}", flush=True)
        return sc.steps


def run(scenario: Scenario, args: argparse.Namespace) -> int:
    """``ndmpc supervisor``: fly, write the artefacts and finalise the recording, and only then
    tell the other processes that the flight is over (so nothing that stops with them, a
    ``docker compose`` abort say, can cut the record short)."""
    from ndmpc.supervisor.recording import Recorder

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recorder = Recorder(scenario, out / "flight.rrd", run_id=args.run_id, connect=args.rerun_connect,
                        spawn=args.spawn, enabled=not args.no_rerun)
    with open_session(args) as session:
        sup = Supervisor(scenario, session, args.run_id, recorder=recorder)

        def on_signal(signum, _frame) -> None:
            sup.stop_reason = sup.stop_reason or signal.Signals(signum).name
            sup.stop_requested.set()

        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, on_signal)
        t0 = time.monotonic()
        reason, rc = "aborted", 1
        try:
            try:
                sup.open(args.startup_timeout)
            except StartupError as err:
                print(f"ndmpc supervisor: {err}", file=sys.stderr)
                reason, rc = "startup failed", 3
                return rc
            print(f"ndmpc supervisor: run {args.run_id!r}: {len(scenario.vehicles)} agents and the leader are up "
                  f"after {sup.startup_s:.2f} s; flying {scenario.steps} samples", flush=True)
            t_fly = time.monotonic()
            try:
                flown = sup.fly()
            except Exception as err:  # a bug must not lose the samples already flown
                flown, reason = sup.k, f"error: {err!r}"
                print(f"ndmpc supervisor: flight aborted at sample {sup.k}: {err!r}", file=sys.stderr)
            fly_s = time.monotonic() - t_fly
            if not reason.startswith("error"):
                reason = sup.stop_reason or ("done" if flown == scenario.steps else "aborted")
            rec = sup.record if flown == scenario.steps else sup.record.truncated(flown)
            extra = {"distributed": distributed_metrics(sup, scenario, rec, flown, fly_s, reason, args.run_id)}
            metrics = write_artefacts(rec, scenario, out, wall_s=time.monotonic() - t0, extra=extra)
            recorder.finish(metrics)
            rc = exit_code(reason)
        finally:
            recorder.finish()  # no-op when already finished
            try:
                sup.close(reason)
            except Exception as err:  # the record is safe already; say why the goodbye failed
                print(f"ndmpc supervisor: could not announce the end: {err!r}", file=sys.stderr)
    from ndmpc.cli import summary

    print(summary(metrics, out))
    return rc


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
    solve_wall = np.nanmax(rec.solve_ms, axis=1) / 1e3 if flown else np.zeros(0)
    n_veh = len(scenario.vehicles) + 1
    return {
        "run_id": run_id,
        "stop_reason": reason,
        "samples_flown": flown,
        "startup_s": sup.startup_s,
        "first_tick_unix": sup.first_tick_unix,
        "fly_s": fly_s,
        "sample_ms_p50": float(np.median(wait) * 1e3) if flown else float("nan"),
        # the wait for the slowest agent, less that agent's solve: messaging and synchronisation
        "messaging_ms_per_sample_p50": float(np.median(wait - solve_wall) * 1e3) if flown else float("nan"),
        "bad_messages": sup.bad_messages,
        "bad_reasons": sup.bad_reasons,
        "late_messages": sup.late_messages,
        # what one vehicle sends a sample (its state: configuration, plan, diagnostics)
        "bytes_sent_per_vehicle_sample": sup.bytes_in / max(1, flown * n_veh),
        # what one vehicle receives a sample: its tick plus the network bundle, which carries
        # every vehicle's delayed broadcast (each agent listens to all of them)
        "bytes_received_per_vehicle_sample": (sup.bytes_ticks + sup.bytes_net * n_veh) / max(1, flown * n_veh),
        "payload_bytes_per_broadcast": 8 * (4 + 4 * scenario.horizon),
    }
