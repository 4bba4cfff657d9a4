"""The data plane (SPEC 8) with a real Zenoh router and real sessions: states travel on their
senders' own keys and the supervisor's ticks only name them; a named message that never
arrives is a real loss, one the subscription missed is fetched from its sender's history."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.dataplane import DataPlane, Hearing
from ndmpc.bus.endpoint import EndpointStats
from ndmpc.bus.messages import (
    StateMessage,
    _f64,
    decode_state,
    decode_tick,
    encode_state,
)
from ndmpc.bus.session import open_session, wait_for
from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate
from ndmpc.formation.information import Broadcast
from ndmpc.output.record import FlightRecord

from ..helpers import ROOT, assert_same_flight, make_scenario
from .procs import (
    TEST_KEYS,
    fly,
    pair_config,
    processes,
    router,
    session_options,
    spawn_pair_flight,
)


def test_states_travel_on_their_senders_keys_and_ticks_only_name_them(tmp_path: Path) -> None:
    """A plain Zenoh subscriber on everything of the run: every vehicle's state is on its own
    state key, and no tick carries another vehicle's configuration or plan, only the
    (sender, sample, digest) of states that were really published; the flight equals the
    single-process one."""
    run = f"t-dp-{os.getpid()}"
    cfg = pair_config(tmp_path, 40)
    seen: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            seen.append((str(sample.key_expr), sample.payload.to_bytes()))

    out = tmp_path / "out"
    with router() as endpoint, processes(tmp_path) as procs:
        watcher = open_session(session_options(endpoint))
        sub = watcher.declare_subscriber(f"{keys.PREFIX}/{run}/**", on_sample)
        try:
            spawn_pair_flight(procs, endpoint, run, cfg, out, "--no-rerun")
            assert procs.wait("supervisor", 300) == 0, procs.log("supervisor")[-3000:]
        finally:
            sub.undeclare()
            watcher.close()
    sc = load_scenario(cfg)
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))

    states: dict[int, list] = {0: [], 1: [], 2: []}
    ticks: dict[int, list[bytes]] = {0: [], 1: [], 2: []}
    for key, payload in seen:
        sender = keys.parse_state_key(key)
        if sender is not None:
            msg = decode_state(payload, run=run, horizon=sc.horizon, keys=TEST_KEYS, sender=sender)
            assert msg.broadcast.vehicle == sender
            states[sender].append(msg)
        elif "/supervisor/tick/" in key:
            ticks[int(key.rsplit("/", 1)[1])].append(payload)
    assert all(len(states[v]) == 40 for v in states), {v: len(s) for v, s in states.items()}
    published = {(v, m.broadcast.k, m.digest) for v, ms in states.items() for m in ms}
    own = {v: {_f64(m.broadcast.q) for m in ms} for v, ms in states.items()}
    for receiver, payloads in ticks.items():
        assert len(payloads) == 40
        for payload in payloads:
            tick = decode_tick(payload, run=run, vid=receiver, keys=TEST_KEYS)
            assert set(tick.named) <= published
            assert bool(tick.named) == (receiver != 0 and tick.k > 0)  # V0 hears no one
            for sender, ms in states.items():
                if sender == receiver:
                    continue
                for m in ms:  # no other vehicle's configuration or plan travels in a tick
                    # (V1 flies exactly at V0: its configuration is V0's own, which V0's tick carries)
                    assert _f64(m.broadcast.q) in own[receiver] or _f64(m.broadcast.q) not in payload
                    assert _f64(m.broadcast.plan) not in payload
    sizes = [len(p) for ps in ticks.values() for p in ps]
    # the measured configuration, the applied input, a name per delivered state, header and tag
    assert max(sizes) < 300, max(sizes)


def _state(sc, vid: int, k: int, q: np.ndarray) -> tuple[bytes, bytes]:
    b = Broadcast(vid, k, q, np.tile(q, (sc.horizon, 1)))
    payload = encode_state("t-rl", StateMessage(b), keys=TEST_KEYS, sid="s")
    return payload, decode_state(payload, run="t-rl", horizon=sc.horizon, keys=TEST_KEYS, sender=vid).digest


def test_named_messages_are_heard_fetched_or_really_lost() -> None:
    """Vehicle 1's data plane (a 30 m listen radius) and vehicle 2's, each on its own session:
    a state of V2 nearby is heard; one published far away (no subscription of V1 covers it)
    is fetched from V2's history when a tick names it; a named state nobody published, and
    one whose digest is not the published one's, are real losses, counted."""
    sc = make_scenario("pair", network={"listen_radius_m": 30.0})
    with router() as endpoint:
        s1, s2 = open_session(session_options(endpoint)), open_session(session_options(endpoint))
        try:
            stats1, stats2 = EndpointStats(), EndpointStats()
            p1 = DataPlane(s1, run="t-rl", vid=1, hearing=Hearing.of(sc, 1), auth=TEST_KEYS, stats=stats1)
            p2 = DataPlane(s2, run="t-rl", vid=2, hearing=Hearing.of(sc, 2), auth=TEST_KEYS, stats=stats2)
            here = np.array(sc.vehicle(1).start, float)
            p1.follow(0, here, here)
            near, d_near = _state(sc, 2, 3, here + [5.0, 0.0, 0.0, 0.0])
            far_q = here + [500.0, 0.0, 0.0, 0.0]
            far, d_far = _state(sc, 2, 4, far_q)
            time.sleep(0.5)  # the subscriptions reach the router
            p2.publish(3, here + [5.0, 0.0, 0.0, 0.0], near)
            p2.publish(4, far_q, far)
            got = p1.named(5, [(2, 3, d_near)], wait_s=2.0)
            assert [(b.vehicle, b.k) for b in got] == [(2, 3)] and stats1.fetched == 0 and stats1.real_losses == 0
            got = p1.named(5, [(2, 4, d_far)], wait_s=0.2)
            assert [(b.vehicle, b.k) for b in got] == [(2, 4)] and stats1.fetched == 1 and stats1.real_losses == 0
            np.testing.assert_array_equal(got[0].q, far_q)
            got = p1.named(6, [(2, 5, b"\x00" * 16), (2, 4, b"\x01" * 16)], wait_s=0.2)
            assert got == [] and stats1.real_losses == 2 and stats1.fetched == 1
            assert p1.received().real_losses == 2 and stats1.bad_messages == 0
            assert stats1.states_dropped == {}
            p1.close()
            p2.close()
        finally:
            s1.close()
            s2.close()


def test_states_not_kept_are_counted(monkeypatch) -> None:
    """What the data plane does not keep of authentic states is counted by why: a state of a
    sample beyond CLOCK_LEAD of the newest tick, beyond MAX_COPIES different states of one
    sender and sample, a state older than what it holds,
    and a subscription found full (a flood between two looks; the ring here made small)."""
    import ndmpc.bus.dataplane as dataplane

    monkeypatch.setattr(dataplane, "RING", 16)
    sc = make_scenario("pair", network={"listen_radius_m": 30.0})
    here = np.array(sc.vehicle(1).start, float)
    with router() as endpoint:
        s1, s2 = open_session(session_options(endpoint)), open_session(session_options(endpoint))
        try:
            stats1 = EndpointStats()
            p1 = DataPlane(s1, run="t-rl", vid=1, hearing=Hearing.of(sc, 1), auth=TEST_KEYS, stats=stats1)
            p2 = DataPlane(s2, run="t-rl", vid=2, hearing=Hearing.of(sc, 2), auth=TEST_KEYS, stats=EndpointStats())
            p1.follow(0, here, here)
            time.sleep(0.5)  # the subscriptions reach the router
            # a state of sample 3 before any tick: ahead of the clock (no genuine one exists yet)
            ahead = here + [5.0, -1.0, 0.0, 0.0]
            p2.publish(3, ahead, _state(sc, 2, 3, ahead)[0])
            assert wait_for(lambda: (p1.drain() or stats1.states_dropped.get("ahead of the clock", 0)) >= 1, 5)
            p1.saw_tick(1)  # tick 1 arrived: sample 3 is within CLOCK_LEAD of it
            # six different states of V2 at sample 3 (an insider's): four kept, two not
            for j in range(6):
                p2.publish(3, here + [5.0, 0.1 * j, 0.0, 0.0], _state(sc, 2, 3, here + [5.0, 0.1 * j, 0.0, 0.0])[0])
            assert wait_for(lambda: (p1.drain() or stats1.states_dropped.get("too many copies", 0)) >= 2, 5)
            assert stats1.states_dropped == {"ahead of the clock": 1, "too many copies": 2}
            # the one a tick names was crowded out (the last, which V2's history holds): fetched
            last = here + [5.0, 0.5, 0.0, 0.0]
            got = p1.named(4, [(2, 3, _state(sc, 2, 3, last)[1])], wait_s=2.0)
            assert [b.q.tolist() for b in got] == [last.tolist()] and stats1.fetched == 1 and stats1.real_losses == 0
            p1.named(100, [], wait_s=0.0)  # now it holds samples from 36 on
            p2.publish(5, here, _state(sc, 2, 5, here)[0])
            assert wait_for(lambda: (p1.drain() or stats1.states_dropped.get("too old", 0)) >= 1, 5)
            # a flood of 40 between two looks fills the ring of 16
            for j in range(40):
                p2.publish(40 + j, here, _state(sc, 2, 40 + j, here)[0])
            time.sleep(1.0)
            p1.drain()
            assert stats1.states_dropped.get("ring full", 0) == 1, stats1.states_dropped
            assert stats1.bad_messages == 0
            p1.close()
            p2.close()
        finally:
            s1.close()
            s2.close()


def test_subscriptions_follow_the_formation(tmp_path: Path) -> None:
    """The paper's V in the robust formulation (the suite's tau1) flies hundreds of metres:
    every agent's cells change as it goes (subscribed and left), it never listens to more than
    two discs' worth of cells, nothing named goes missing, and the flight equals the
    single-process one."""
    cfg = ROOT / "configs" / "suite" / "tau1.yaml"
    out = tmp_path / "fly"
    fly(cfg, out, "--no-rerun")
    sc = load_scenario(cfg)
    assert sc.robust and np.isfinite(sc.listen_radius_m)
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
    for v in sc.ids:
        last = json.loads((out / "logs" / f"agent_{v}.log").read_text().strip().splitlines()[-1])
        assert last["subscription_changes"] >= 4, last
        assert 0 < last["cells_max"] <= 2 * 32, last
        assert last["real_losses"] == 0 and last["fetched"] == 0, last
    m = json.loads((out / "metrics.json").read_text())
    assert m["network"]["real_losses"] == 0
    assert m["distributed"]["bytes_received_per_agent_sample"] > 0
