"""The event loop shared by the agent and leader processes: one tick in, one state message
out per sample, until the supervisor says stop or disappears."""

from __future__ import annotations

import dataclasses
import queue
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import BadMessage, StateMessage, Tick, decode_tick, encode_state
from ndmpc.bus.session import publisher
from ndmpc.control.information import Broadcast


@dataclass
class EndpointStats:
    samples: int = 0
    bad_messages: int = 0
    bad_reasons: dict[str, int] = field(default_factory=dict)
    bytes_out: int = 0
    bytes_in: int = 0
    stop_reason: str = ""
    stale_ticks: int = 0
    skipped_ticks: int = 0  # ticks of samples passed over to catch up with the newest one

    def bad(self, reason: str) -> None:
        """Count a dropped message under the first part of its reason (``tick: q``...)."""
        self.bad_messages += 1
        key = ":".join(reason.split(":")[:2]).strip()
        self.bad_reasons[key] = self.bad_reasons.get(key, 0) + 1


Step = Callable[[int, np.ndarray, np.ndarray, list[Broadcast]], StateMessage]


def serve(
    session: zenoh.Session,
    *,
    run: str,
    vid: int,
    role: str,
    horizon: int,
    step: Step,
    steps: int | None = None,
    idle_timeout_s: float = 600.0,
) -> EndpointStats:
    """Run one vehicle's process until the flight ends.

    For each sample k it waits for its tick (measured configuration, applied input, and what
    its network links deliver at k), calls ``step(k, q, u_applied, delivered)`` and publishes
    the returned state. Malformed messages (and samples outside ``0..steps-1``) are counted and
    dropped; a tick of a sample already flown is counted (``stale_ticks``) and ignored. It
    ends on the supervisor's stop message, when the supervisor's liveliness token disappears,
    on SIGTERM/SIGINT, or after ``idle_timeout_s`` of silence.
    """
    stats = EndpointStats()
    # SimpleQueue: in C, and reentrant (the signal handler puts into it on the main thread)
    events: queue.SimpleQueue = queue.SimpleQueue()

    def on_tick(sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        stats.bytes_in += len(raw)
        try:
            events.put(("tick", decode_tick(raw, run=run, vid=vid, horizon=horizon, steps=steps)))
        except BadMessage as err:
            stats.bad(f"tick: {err}")

    def on_supervisor(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            events.put(("stop", "supervisor gone"))

    def on_signal(signum, _frame) -> None:
        events.put(("stop", signal.Signals(signum).name))

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)} if threading.current_thread() is threading.main_thread() else {}
    subs = [
        session.declare_subscriber(keys.tick(run, vid), on_tick),
        session.declare_subscriber(keys.stop(run), lambda s: events.put(("stop", "supervisor stop"))),
        session.liveliness().declare_subscriber(keys.alive(run, "supervisor", 0), on_supervisor),
    ]
    pub = publisher(session, keys.state(run, vid))
    token = session.liveliness().declare_token(keys.alive(run, role, vid))  # last: we are ready
    done = -1  # the last sample flown
    try:
        while True:
            try:
                ev = events.get(timeout=idle_timeout_s)
            except queue.Empty:
                stats.stop_reason = f"idle for {idle_timeout_s:.0f} s"
                break
            # An agent that fell behind (a slow solve, a stopped process) solves only the newest
            # sample waiting, but keeps what the skipped ticks delivered.
            pending = [ev]
            while True:
                try:
                    pending.append(events.get_nowait())
                except queue.Empty:
                    break
            stop = next((e for e in pending if e[0] == "stop"), None)
            if stop is not None:
                stats.stop_reason = stop[1]
                break
            ticks: list[Tick] = []
            for _, tick in pending:
                if tick.k <= done:
                    stats.stale_ticks += 1  # a sample already flown (a duplicate): never twice
                else:
                    ticks.append(tick)
            if not ticks:
                continue
            ticks.sort(key=lambda t: t.k)
            tick = ticks[-1]
            stats.skipped_ticks += len(ticks) - 1
            delivered = [b for t in ticks for b in t.delivered]
            t0 = time.perf_counter()
            out = step(tick.k, tick.q, tick.u_applied, delivered)
            out = dataclasses.replace(out, step_ms=(time.perf_counter() - t0) * 1e3)
            payload = encode_state(run, out)
            stats.bytes_out += len(payload)
            pub.put(payload)
            stats.samples += 1
            done = tick.k
    finally:
        token.undeclare()
        pub.undeclare()
        for s in subs:
            s.undeclare()
        for s, h in old.items():
            signal.signal(s, h)
    return stats
