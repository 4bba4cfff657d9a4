"""The event loop shared by the agent and leader processes: ticks and network bundles in,
one state message out per sample, until the supervisor says stop or disappears."""

from __future__ import annotations

import queue
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    decode_net,
    decode_tick,
    encode_state,
)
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

    For each sample k it waits for its tick (measured configuration, applied input) and the
    network bundle of k, calls ``step(k, q, u_applied, delivered)`` and publishes the
    returned state. Malformed messages (and samples outside ``0..steps-1``) are counted and
    dropped. It ends on the supervisor's stop message, when the supervisor's
    liveliness token disappears, on SIGTERM/SIGINT, or after ``idle_timeout_s`` of silence.
    """
    stats = EndpointStats()
    events: queue.Queue = queue.Queue()

    def receiver(kind: str, decode: Callable[[bytes], tuple]) -> Callable[[zenoh.Sample], None]:
        """A subscriber callback: decode, queue as ``(kind, *decoded)``, or count and drop."""

        def on_sample(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            stats.bytes_in += len(raw)
            try:
                events.put((kind, *decode(raw)))
            except BadMessage as err:
                stats.bad(f"{kind}: {err}")

        return on_sample

    def on_supervisor(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            events.put(("stop", "supervisor gone"))

    def on_signal(signum, _frame) -> None:
        events.put(("stop", signal.Signals(signum).name))

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)} if threading.current_thread() is threading.main_thread() else {}
    subs = [
        session.declare_subscriber(keys.tick(run, vid),
                                   receiver("tick", lambda raw: decode_tick(raw, run=run, vid=vid, steps=steps))),
        session.declare_subscriber(keys.net(run),
                                   receiver("net", lambda raw: decode_net(raw, run=run, horizon=horizon, steps=steps))),
        session.declare_subscriber(keys.stop(run), lambda s: events.put(("stop", "supervisor stop"))),
        session.liveliness().declare_subscriber(keys.alive(run, "supervisor", 0), on_supervisor),
    ]
    pub = publisher(session, keys.state(run, vid))
    token = session.liveliness().declare_token(keys.alive(run, role, vid))  # last: we are ready
    ticks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    bundles: dict[int, list[Broadcast]] = {}
    done = -1  # the last sample flown
    try:
        while True:
            try:
                ev = events.get(timeout=idle_timeout_s)
            except queue.Empty:
                stats.stop_reason = f"idle for {idle_timeout_s:.0f} s"
                break
            if ev[0] == "stop":
                stats.stop_reason = ev[1]
                break
            if ev[0] == "tick":
                ticks[ev[1]] = (ev[2], ev[3])
            else:
                bundles[ev[1]] = ev[2]
            for k in sorted(set(ticks) & set(bundles)):
                if k <= done:
                    continue  # a sample already flown (a duplicate): never twice
                q, u_applied = ticks.pop(k)
                out = step(k, q, u_applied, bundles.pop(k))
                payload = encode_state(run, out)
                stats.bytes_out += len(payload)
                pub.put(payload)
                stats.samples += 1
                done = k
            # what is at or behind the last sample flown can never be used
            for store in (ticks, bundles):
                for k in [k for k in store if k <= done]:
                    del store[k]
    finally:
        token.undeclare()
        pub.undeclare()
        for s in subs:
            s.undeclare()
        for s, h in old.items():
            signal.signal(s, h)
    return stats
