"""Bad input: thousands of malformed messages on the run's keys during a real flight are all
rejected and counted, none is fatal, and the trajectories equal a clean run's. Malformed
configs get a message, never a traceback."""

from __future__ import annotations

import json
import os
import random
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.messages import SCHEMA, BadMessage, decode_broadcast, sender_role
from ndmpc.bus.session import open_session, wait_for
from ndmpc.config import parse_scenario
from ndmpc.control.diagnostics import FIELDS, Diagnostics
from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight
from .procs import (
    TEST_KEYS,
    pair_config,
    processes,
    role_keys,
    router,
    session_options,
    spawn_pair_flight,
    wait_for_line,
)

# a valid state's diagnostics, in wire order: the fields of Diagnostics, then step_ms
DIAG = [*(getattr(Diagnostics(solve_ms=0.1, iterations=3, followed=1, leader_age=1), f) for f in FIELDS), 0.1]


FAR = (10**5, 10**5)  # a cell no vehicle of the flight comes near


def malformed(rng: random.Random, run: str, kind: str, vid: int, steps: int) -> bytes:
    """One message of ``kind`` (state, tick) that a receiver must refuse."""
    f64 = lambda n, v=1.0: np.full(n, v).astype("<f8").tobytes()  # noqa: E731
    good = {
        "state": {"q": f64(4), "plan": f64(12), "diag": list(DIAG)},
        "tick": {"q": f64(4), "u": f64(4), "named": [1, 0, bytes(16)]},
    }[kind]
    base = {"v": SCHEMA, "t": kind, "run": run, "id": vid, "k": rng.randrange(steps), "sid": "f" * 32, **good}
    choice = rng.randrange(15)
    if choice == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))  # garbage
    if choice == 1:
        return msgpack.packb([1, 2, 3])
    d = dict(base)
    if choice == 2:
        d["v"] = SCHEMA + rng.randrange(1, 5)
    elif choice == 3:
        d["run"] = run + "-other"
    elif choice == 4:
        d["t"] = "stop" if kind != "stop" else "state"
    elif choice == 5:
        d["id"] = vid + 7  # not the key's vehicle
    elif choice == 6:
        arr = "plan" if kind == "state" else "u"
        d[arr] = f64(12 if arr == "plan" else 4, float("nan"))
    elif choice == 7:
        d["q"] = f64(3)  # wrong shape
    elif choice == 8:
        d["q"] = f64(4, 1e12)
    elif choice == 9:
        d["k"] = rng.choice([-3, steps + 5, 2**62])
    elif choice == 10:
        d["k"] = "seven"
    elif choice == 11:
        if kind == "state":
            d["diag"] = ["slow", *d["diag"][1:]]
        else:
            d["u"] = [0.0, 0.0, 0.0, 0.0]
    elif kind == "state":
        mode = FIELDS.index("mode")
        d["diag"] = rng.choice([[*d["diag"][:mode], 9, *d["diag"][mode + 1 :]], [0.1], None, "diag"])
    elif choice == 12:
        d["named"] = [1, d["k"] + 3, bytes(16)]  # a broadcast stamped in the future
    elif choice == 13:
        d["named"] = [1, 0, "digest"]
    else:
        d["named"] = [1, 0]
    return msgpack.packb(d)


def test_fuzzed_flight_is_clean(tmp_path: Path) -> None:
    steps = 1200
    cfg = pair_config(tmp_path, steps)
    run = f"t-fuzz-{os.getpid()}"
    out = tmp_path / "out"
    rng = random.Random(7)
    sent = {"state": 0, "tick1": 0, "tick2": 0, "tick0": 0}
    v1_forgeries: list[bytes] = []
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out)
        wait_for_line(tmp_path / "supervisor.log", "sample 50/")
        with open_session(session_options(ep)) as session:
            captured: list[bytes] = []  # a genuine tick of agent 1, to replay later
            # REMOTE: the genuine supervisor's, never one of this session's own forgeries below
            spy = session.declare_subscriber(
                keys.tick(run, 1),
                lambda s: captured.append(s.payload.to_bytes()) if not captured else None,
                allowed_origin=zenoh.Locality.REMOTE,
            )
            assert wait_for(lambda: bool(captured), 30), "no tick of agent 1 was seen"
            pubs = {
                # far from the flight: only the supervisor (every state) and agent 2 (its
                # leader's, by id) listen there
                "state": [
                    session.declare_publisher(keys.state(run, v, FAR), congestion_control=zenoh.CongestionControl.BLOCK)
                    for v in (1, 2)
                ],
                "tick0": session.declare_publisher(keys.tick(run, 0), congestion_control=zenoh.CongestionControl.BLOCK),
                "tick1": session.declare_publisher(keys.tick(run, 1), congestion_control=zenoh.CongestionControl.BLOCK),
                "tick2": session.declare_publisher(keys.tick(run, 2), congestion_control=zenoh.CongestionControl.BLOCK),
            }
            for i in range(3000):
                target = rng.choice(list(sent))
                if target == "state":
                    v = rng.choice((1, 2))
                    body = malformed(rng, run, "state", v, steps)
                else:
                    body = malformed(rng, run, "tick", int(target[-1]), steps)
                # half from outside the flight (no key), half sealed with the very key the
                # receiver checks (the master's power: the sender's role for a state, the
                # receiver's for a tick): both refused, the second by validation (or its session)
                party = f"agent{v}" if target == "state" else sender_role(int(target[-1]))
                payload = TEST_KEYS.seal(body, party) if i % 2 else body
                (pubs["state"][v - 1] if target == "state" else pubs[target]).put(payload)
                if target == "state" and v == 1:
                    v1_forgeries.append(payload)
                sent[target] += 1
                if i % 100 == 0:
                    time.sleep(0.005)  # spread over the flight
            # a genuine tick of a sample already flown, replayed: ignored and counted
            assert captured, "no tick of agent 1 was seen"
            for _ in range(20):
                pubs["tick1"].put(captured[0])
            spy.undeclare()
            assert "sample 1200/" not in (tmp_path / "supervisor.log").read_text(), "fuzzing outlasted the flight"
            for p in [*pubs["state"], pubs["tick0"], pubs["tick1"], pubs["tick2"]]:
                p.undeclare()
        assert procs.wait("supervisor", 300) == 0, procs.log("supervisor")[-3000:]
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 60) == 0, procs.log(name)[-3000:]
        logs = {name: json.loads(procs.log(name).strip().splitlines()[-1]) for name in ("agent1", "agent2", "leader")}
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["bad_messages"] == sent["state"], m["distributed"]["bad_reasons"]
    assert logs["agent1"]["bad_messages"] == sent["tick1"], logs["agent1"]["bad_reasons"]
    assert logs["agent1"]["stale_ticks"] == 20 and logs["agent2"]["stale_ticks"] == 0

    def count(log: dict, kind: str) -> int:
        return sum(n for reason, n in log["bad_reasons"].items() if reason.startswith(kind))

    # agent 2 hears its leader's states directly (SPEC 8): V1's forgeries reached it too, and
    # it refuses each one whose broadcast is bad (the diagnostics, which only the supervisor
    # records, it does not examine: such a forgery is held under a digest no tick names)
    def refused_by_a_receiver(payload: bytes) -> bool:
        try:
            decode_broadcast(payload, run=run, horizon=3, keys=role_keys("agent2"), sender=1, steps=steps)
        except BadMessage:
            return True
        return False

    bad_broadcasts = sum(map(refused_by_a_receiver, v1_forgeries))
    assert 0 < bad_broadcasts < len(v1_forgeries)
    assert count(logs["agent2"], "tick") == sent["tick2"] and count(logs["agent2"], "state") == bad_broadcasts
    assert logs["agent1"]["real_losses"] == logs["agent2"]["real_losses"] == 0
    assert logs["leader"]["bad_messages"] == sent["tick0"]
    assert m["solver"]["deadline_misses"] == 0
    sc = parse_scenario(__import__("yaml").safe_load(Path(cfg).read_text()))
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
