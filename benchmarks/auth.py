"""What authenticating every message costs (issues 16, 23, 34): per message, encode and decode.

    python -m benchmarks.auth [--out benchmarks/results/auth.json] [--repeat 20000]

The state message of the paper's scenario (horizon 3) and of a horizon-10 plan, and the
supervisor's tick, each encoded (msgpack + tag) and decoded (authenticate, unpack, validate) in
this run under the three schemes of :mod:`ndmpc.bus.auth`: ``roles`` (the default: two
HMAC-SHA256 tags, a role key and the members' key; a neighbour checks the members' tag and
digests the bytes with SHA-256, which its tick names), ``hmac`` (one shared key, the earlier
default) and ``ed25519`` (a signature per process, what ``secure-config`` writes, and ``fly``
with a real network). The baseline, in the same run, is the bare msgpack round trip of the
same body, and the scheme's own seal/open of it: what authentication adds. The tick names the
five broadcasts an agent of the paper's flight uses (SPEC 8: (sender, sample, digest)), and a
receiver's decode of another vehicle's state (``decode_broadcast``: its broadcast, not its
diagnostics) is timed apart. Prints the median [us] per message, the bytes on the wire, and
what one sample of the paper's flight pays in all (the supervisor encodes 5 ticks and decodes 5
states; each of the 5 agents decodes its tick and the 5 states it hears, and encodes its own).

Then what liveness and the queryables add (issue 34): a vehicle's beat and the supervisor's
beat to it (each 10 a second per process), the supervisor's sealed challenge and a member's
sealed ask (a few a second at most), each encoded and decoded; what the beats cost a second at
N = 5 and N = 100 (the supervisor seals N beats and opens N, ten times a second; an agent seals
one and opens one); and what refusing a state under an id that is no vehicle costs before any
decoding (its key parsed, its id looked up), beside decoding it as a stranger's.

Then what the router's own bounds cost (``secure-config``'s session limits,
:func:`ndmpc.bus.secure.session_limits`): a router with them and one without, alternated in
the same run, each carrying a state-sized message from one client to a subscriber under a
vehicle's state key, one at a time (the sender waits for it to arrive): the median time
through the router per message, and what a flood of that key at full speed lets through a
second.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import msgpack
import numpy as np

from benchmarks.common import ROOT, machine, table, write_json
from ndmpc.bus import keys as wire_keys
from ndmpc.bus.auth import Keys, make_shared_key
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    decode_ask,
    decode_beat,
    decode_broadcast,
    decode_challenge,
    decode_state,
    decode_tick,
    encode_ask,
    encode_beat,
    encode_challenge,
    encode_state,
    encode_tick,
)
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.formation.information import Broadcast


def keys_of(scheme: str) -> tuple[Keys, Keys, Keys]:
    """Agent 1's keys (it seals its state, opens its tick), the supervisor's (it opens the state,
    seals the tick) and a neighbour's (agent 2: it opens agent 1's state) under one scheme."""
    if scheme == "hmac":
        k = Keys("hmac", shared=make_shared_key())
        return k, k, k
    if scheme == "roles":
        master = Keys.new_flight()
        return master.for_role("agent1"), master, master.for_role("agent2")
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    raw = serialization.Encoding.Raw
    private = {role: Ed25519PrivateKey.generate() for role in ("agent1", "supervisor", "agent2")}
    table_ = {role: k.public_key().public_bytes(raw, serialization.PublicFormat.Raw) for role, k in private.items()}

    def holder(role: str) -> Keys:
        own = private[role].private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
        return Keys("ed25519", private=own, public=table_)

    return holder("agent1"), holder("supervisor"), holder("agent2")


def median_us(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` [us], over ``repeat`` calls timed in batches of 50."""
    batch, times = 50, []
    for _ in range(max(1, repeat // batch)):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t0) / batch * 1e6)
    return float(np.median(times))


def measure(scheme: str, horizon: int, repeat: int) -> dict:
    send, recv, neighbour = keys_of(scheme)
    sid = "ab" * 16
    rng = np.random.default_rng(0)
    msg = StateMessage(Broadcast(1, 7, rng.normal(size=4), rng.normal(size=(horizon, 4))), Diagnostics())
    state = encode_state("bench", msg, keys=send, sid=sid)
    entries = [(v, 6, bytes(range(v, v + 16))) for v in (0, 2, 3, 4, 5)]  # the five it hears
    tick = encode_tick("bench", 1, 7, rng.normal(size=4), rng.normal(size=4), entries, keys=recv, sid=sid)
    body = msgpack.packb(msgpack.unpackb(state[: -send.tag_bytes]))
    return {
        "state_bytes": len(state),
        "tag_bytes": send.tag_bytes,
        "state_encode_us": median_us(lambda: encode_state("bench", msg, keys=send, sid=sid), repeat),
        "state_decode_us": median_us(
            lambda: decode_state(state, run="bench", horizon=horizon, keys=recv, sender=1), repeat
        ),
        "tick_bytes": len(tick),
        "tick_encode_us": median_us(
            lambda: encode_tick("bench", 1, 7, msg.broadcast.q, msg.broadcast.q, entries, keys=recv, sid=sid), repeat
        ),
        "tick_decode_us": median_us(lambda: decode_tick(tick, run="bench", vid=1, keys=send), repeat),
        # a neighbour's: it checks what it can (roles: the members' tag) and digests the bytes
        "broadcast_decode_us": median_us(
            lambda: decode_broadcast(state, run="bench", horizon=horizon, keys=neighbour, sender=1), repeat
        ),
        # what the scheme itself costs on the state's body, of the figures above
        "seal_us": median_us(lambda: send.seal(body), repeat),
        "open_us": median_us(lambda: recv.open(state, "agent1"), repeat),
        "msgpack_roundtrip_us": median_us(lambda: msgpack.unpackb(msgpack.packb(msgpack.unpackb(body))), repeat),
    }


def measure_liveness(scheme: str, repeat: int) -> dict:
    """Issue 34's messages under one scheme [us per message], and the beats' cost a second."""
    agent, sup, neighbour = keys_of(scheme)
    sid, nonce = "ab" * 16, bytes(range(16))
    beat = encode_beat("bench", 1, 9, keys=agent, sid=sid)
    pulse = encode_beat("bench", 1, 9, keys=sup, sid=sid, clock=120)
    challenge = encode_challenge("bench", 1, nonce, keys=sup, sid=sid)
    ask = encode_ask("bench", 2, 1, 7, nonce, keys=neighbour, sid="")
    junk = b"\x00" * len(beat)
    unknown = wire_keys.state("bench", 777_777, (3, 4))
    senders = frozenset(range(6))

    def refuse_unread() -> bool:
        sender = wire_keys.parse_state_key(unknown)
        return sender is None or sender not in senders

    def refuse_decoded() -> None:
        with contextlib.suppress(BadMessage):
            decode_broadcast(junk, run="bench", horizon=3, keys=neighbour, sender=1)

    r = {
        "beat_encode_us": median_us(lambda: encode_beat("bench", 1, 9, keys=agent, sid=sid), repeat),
        "beat_decode_us": median_us(lambda: decode_beat(beat, run="bench", vid=1, keys=sup), repeat),
        "pulse_encode_us": median_us(lambda: encode_beat("bench", 1, 9, keys=sup, sid=sid, clock=120), repeat),
        "pulse_decode_us": median_us(
            lambda: decode_beat(pulse, run="bench", vid=1, keys=agent, supervisor=True), repeat
        ),
        "challenge_decode_us": median_us(lambda: decode_challenge(challenge, run="bench", vid=1, keys=agent), repeat),
        "ask_decode_us": median_us(
            lambda: decode_ask(ask, run="bench", asker=2, sender=1, keys=agent, steps=100), repeat
        ),
        "unknown_id_refused_us": median_us(refuse_unread, repeat),
        "junk_state_refused_us": median_us(refuse_decoded, repeat),
        "beat_bytes": len(beat),
    }
    per_pair = r["pulse_encode_us"] + r["beat_decode_us"]  # the supervisor, per vehicle and beat
    r["supervisor_beats_ms_per_s"] = {n: 10 * n * per_pair / 1e3 for n in (5, 100)}
    r["agent_beats_ms_per_s"] = 10 * (r["beat_encode_us"] + r["pulse_decode_us"]) / 1e3
    return r


def measure_router(repeat: int, rounds: int = 3) -> dict:
    """Median one-way time [us] of a 327-byte message through a router with the paper's
    session limits and through one without, alternated ``rounds`` times; and how many of a
    full-speed flood of one state key (2 s) each passes a second."""
    import json
    import threading

    import zenoh

    from ndmpc.bus.secure import session_limits
    from ndmpc.bus.session import free_tcp_port
    from ndmpc.config import load_scenario

    run, key = "bench", wire_keys.state("bench", 1, (0, 0))
    limits = session_limits(load_scenario("paper"), run)

    def through(limited: bool) -> tuple[float, float]:
        port = free_tcp_port()
        rc = zenoh.Config()
        rc.insert_json5("mode", '"router"')
        rc.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        rc.insert_json5("scouting/multicast/enabled", "false")
        for section, value in limits.items() if limited else ():
            rc.insert_json5(section, json.dumps(value))

        def client() -> zenoh.Session:
            c = zenoh.Config()
            c.insert_json5("mode", '"client"')
            c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
            c.insert_json5("scouting/multicast/enabled", "false")
            return zenoh.open(c)

        with zenoh.open(rc), client() as a, client() as b:
            arrived, count = threading.Event(), [0]

            def on(sample: zenoh.Sample) -> None:
                count[0] += 1
                arrived.set()

            sub = b.declare_subscriber(key, on)
            time.sleep(0.3)
            payload = bytes(327)
            times = []
            for _ in range(repeat):
                arrived.clear()
                t0 = time.perf_counter()
                a.put(key, payload)
                arrived.wait(1.0)
                times.append(time.perf_counter() - t0)
                time.sleep(0.011)  # slower than the limit's 500 a second: none dropped
            count[0] = 0
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0:
                a.put(key, payload)
            time.sleep(0.3)
            passed = count[0] / 2.0
            sub.undeclare()
        return float(np.median(times) * 1e6), passed

    out: dict = {"limited_us": [], "open_us": [], "limited_flood_per_s": [], "open_flood_per_s": []}
    for _ in range(rounds):
        for limited in (True, False):
            us, passed = through(limited)
            name = "limited" if limited else "open"
            out[f"{name}_us"].append(us)
            out[f"{name}_flood_per_s"].append(passed)
    return {name: float(np.median(v)) for name, v in out.items()} | {"rounds": rounds, "repeat": repeat}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "auth.json")
    ap.add_argument("--repeat", type=int, default=20000, help="messages timed per figure")
    ap.add_argument("--router-repeat", type=int, default=300, help="messages timed through each router per round")
    args = ap.parse_args(argv)
    results = {"machine": machine(), "repeat": args.repeat, "cases": {}}
    rows = []
    for scheme in ("roles", "hmac", "ed25519"):
        for horizon in (3, 10):
            r = measure(scheme, horizon, args.repeat)
            # one paper sample: the supervisor's 5 ticks out and 5 states in, each agent's tick
            # in and state out
            r["paper_sample_us"] = 5 * (
                r["tick_encode_us"]
                + r["state_decode_us"]
                + r["tick_decode_us"]
                + r["state_encode_us"]
                + 5 * r["broadcast_decode_us"]
            )
            results["cases"][f"{scheme}/h{horizon}"] = r
            rows.append(
                [
                    scheme,
                    horizon,
                    r["state_bytes"],
                    r["state_encode_us"],
                    r["state_decode_us"],
                    r["broadcast_decode_us"],
                    r["tick_encode_us"],
                    r["tick_decode_us"],
                    r["seal_us"],
                    r["open_us"],
                    r["msgpack_roundtrip_us"],
                    r["paper_sample_us"],
                ]
            )
    print(
        table(
            rows,
            [
                "scheme",
                "horizon",
                "state B",
                "state enc us",
                "state dec us",
                "heard dec us",
                "tick enc us",
                "tick dec us",
                "seal us",
                "open us",
                "msgpack only us",
                "paper sample us",
            ],
        )
    )
    live_rows = []
    for scheme in ("roles", "ed25519"):
        r = measure_liveness(scheme, args.repeat)
        results["cases"][f"{scheme}/liveness"] = r
        live_rows.append(
            [
                scheme,
                r["beat_encode_us"],
                r["beat_decode_us"],
                r["pulse_encode_us"],
                r["pulse_decode_us"],
                r["challenge_decode_us"],
                r["ask_decode_us"],
                r["unknown_id_refused_us"],
                r["junk_state_refused_us"],
                r["supervisor_beats_ms_per_s"][5],
                r["supervisor_beats_ms_per_s"][100],
                r["agent_beats_ms_per_s"],
            ]
        )
    print(
        table(
            live_rows,
            [
                "scheme",
                "beat enc us",
                "beat dec us",
                "sup beat enc us",
                "sup beat dec us",
                "challenge dec us",
                "ask dec us",
                "unknown id refused us",
                "junk refused us",
                "sup beats ms/s N=5",
                "N=100",
                "agent beats ms/s",
            ],
        )
    )
    r = measure_router(args.router_repeat)
    results["cases"]["router"] = r
    print(
        table(
            [
                ["with session limits", r["limited_us"], r["limited_flood_per_s"]],
                ["without", r["open_us"], r["open_flood_per_s"]],
            ],
            ["router", "through it us (median)", "one key flooded: passed a second"],
        )
    )
    write_json(args.out, results)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
