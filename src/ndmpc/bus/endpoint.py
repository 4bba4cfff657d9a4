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
from ndmpc.formation.information import Broadcast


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


class _Stop(Exception):
    """The loop ends; the message is the reason."""


class _Events:
    """What reaches one vehicle's process: its ticks (decoded, or counted as bad), the
    supervisor's stop message or disappearance, and SIGTERM/SIGINT, in one queue."""

    def __init__(self, session: zenoh.Session, *, run: str, vid: int, horizon: int, steps: int | None,
                 stats: EndpointStats) -> None:
        self.stats = stats
        # SimpleQueue: in C, and reentrant (the signal handler puts into it on the main thread)
        self.queue: queue.SimpleQueue = queue.SimpleQueue()

        def on_tick(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            stats.bytes_in += len(raw)
            try:
                self.queue.put(("tick", decode_tick(raw, run=run, vid=vid, horizon=horizon, steps=steps)))
            except BadMessage as err:
                stats.bad(f"tick: {err}")

        def on_supervisor(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.queue.put(("stop", "supervisor gone"))

        self._subs = [
            session.declare_subscriber(keys.tick(run, vid), on_tick),
            session.declare_subscriber(keys.stop(run), lambda s: self.queue.put(("stop", "supervisor stop"))),
            session.liveliness().declare_subscriber(keys.alive(run, "supervisor", 0), on_supervisor),
        ]
        self._old_handlers = {}
        if threading.current_thread() is threading.main_thread():
            self._old_handlers = {s: signal.signal(s, self._on_signal) for s in (signal.SIGTERM, signal.SIGINT)}

    def _on_signal(self, signum, _frame) -> None:
        self.queue.put(("stop", signal.Signals(signum).name))

    def pending_ticks(self, timeout_s: float) -> list[Tick]:
        """Every tick waiting (at least one: waits up to ``timeout_s``), oldest first; raises
        :class:`_Stop` on a stop event or a silence of ``timeout_s``."""
        try:
            pending = [self.queue.get(timeout=timeout_s)]
        except queue.Empty:
            raise _Stop(f"idle for {timeout_s:.0f} s") from None
        while True:
            try:
                pending.append(self.queue.get_nowait())
            except queue.Empty:
                break
        stop = next((e for e in pending if e[0] == "stop"), None)
        if stop is not None:
            raise _Stop(stop[1])
        return [tick for _, tick in pending]

    def close(self) -> None:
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
    horizon: int,
    step: Step,
    steps: int | None = None,
    idle_timeout_s: float = 600.0,
) -> EndpointStats:
    """Run one vehicle's process until the flight ends.

    For each sample k it waits for its tick (measured configuration, applied input, and what
    its network links deliver at k), calls ``step(k, q, u_applied, delivered)`` and publishes
    the returned state. Malformed messages (and samples outside ``0..steps-1``) are counted and
    dropped; a tick of a sample already flown is counted (``stale_ticks``) and ignored. An
    agent that fell behind (a slow solve, a stopped process) solves only the newest sample
    waiting, but keeps what the skipped ticks delivered. It ends on the supervisor's stop
    message, when the supervisor's liveliness token disappears, on SIGTERM/SIGINT, or after
    ``idle_timeout_s`` of silence.
    """
    stats = EndpointStats()
    events = _Events(session, run=run, vid=vid, horizon=horizon, steps=steps, stats=stats)
    pub = publisher(session, keys.state(run, vid))
    token = session.liveliness().declare_token(keys.alive(run, role, vid))  # last: we are ready
    done = -1  # the last sample flown
    try:
        while True:
            ticks = []
            for tick in events.pending_ticks(idle_timeout_s):
                if tick.k <= done:
                    stats.stale_ticks += 1  # a sample already flown (a duplicate): never twice
                else:
                    ticks.append(tick)
            if not ticks:
                continue
            ticks.sort(key=lambda t: t.k)
            tick = ticks[-1]
            stats.skipped_ticks += len(ticks) - 1
            t0 = time.perf_counter()
            out = step(tick.k, tick.q, tick.u_applied, [b for t in ticks for b in t.delivered])
            payload = encode_state(run, dataclasses.replace(out, step_ms=(time.perf_counter() - t0) * 1e3))
            stats.bytes_out += len(payload)
            pub.put(payload)
            stats.samples += 1
            done = tick.k
    except _Stop as stop:
        stats.stop_reason = str(stop)
    finally:
        token.undeclare()
        pub.undeclare()
        events.close()
    return stats
