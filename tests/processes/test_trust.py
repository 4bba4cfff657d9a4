"""Trust (role keys, proven tokens): no stranger can stall or deny a flight, and no member can
speak for another, with real processes on a real router. Each attacked flight must equal the
clean single-process one to 1e-9, and what the attack sent must be counted: a stranger's attack
leaves it exiting 0, a member's ends it with exit 8 (``distributed.verdict``: forged)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import yaml
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, new_session_id
from ndmpc.bus.messages import SCHEMA, encode_hello, encode_stop, encode_tick
from ndmpc.bus.session import ask_everyone, open_session, wait_for
from ndmpc.config import parse_scenario
from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight
from .procs import (
    common_flags,
    leftover,
    pair_config,
    processes,
    role_keys,
    router,
    session_options,
    spawn_pair_flight,
    token_session,
    wait_for_line,
)

ROLES = (("supervisor", 0), ("leader", 0), ("agent", 1), ("agent", 2))
FLOOD_RATE = 2_000.0  # messages a second: 10,000 in 5 s


def scenario_of(cfg: str):
    return parse_scenario(yaml.safe_load(Path(cfg).read_text()))


def last_json(procs, name: str) -> dict:
    return json.loads(procs.log(name).strip().splitlines()[-1])


def fly_clean_pair(procs, ep: str, run: str, cfg: str, out: Path) -> None:
    """The pair flight's processes, each of them ending with exit 0 (a clean verdict)."""
    spawn_pair_flight(procs, ep, run, cfg, out)
    assert procs.wait("supervisor", 180) == 0, procs.log("supervisor")[-3000:]
    for name in ("leader", "agent1", "agent2"):
        assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]


def squat(session: zenoh.Session, run: str, answer: bytes | None) -> list:
    """A stranger's claim of every role: a token each, and a hello queryable for each vehicle
    answering ``answer`` (None: never answering at all, a challenge left hanging)."""
    handles = [session.liveliness().declare_token(keys.alive(run, role, vid, new_session_id())) for role, vid in ROLES]

    def reply(query: zenoh.Query) -> None:
        if answer is not None:
            query.reply(query.key_expr, answer)

    handles += [session.declare_queryable(keys.hello(run, vid), reply) for vid in (0, 1, 2)]
    return handles


def test_a_query_reads_every_answer_not_one_per_key(tmp_path: Path) -> None:
    """A squatter's queryable on a vehicle's hello key answers beside the genuine one, on the same
    key: every challenge (and every history fetch, the same helper) must read both answers, so a
    stranger answering first cannot mask the proof (zenoh's default consolidation kept one reply
    per key, chosen by arrival: the genuine answer was lost about half the time)."""
    with router() as ep:
        opts = session_options(ep)
        with open_session(opts) as a, open_session(opts) as b, open_session(opts) as asker:
            handles = [
                s.declare_queryable(keys.hello("t", 1), lambda q, tag=tag: q.reply(q.key_expr, tag))
                for s, tag in ((a, b"genuine"), (b, b"squatter"))
            ]
            time.sleep(0.5)
            answers = [
                sorted(r.ok.payload.to_bytes() for r in ask_everyone(asker, f"{keys.hello('t', 1)}?n=00", 1.0) if r.ok)
                for _ in range(20)
            ]
            for h in handles:
                h.undeclare()
    assert answers == [[b"genuine", b"squatter"]] * 20, answers


def test_squatted_tokens_for_every_role_before_the_start_change_nothing(tmp_path: Path) -> None:
    """Before any process of the flight starts, strangers hold a token for every role (the
    supervisor's too), and hello queryables that answer garbage, a hello replayed from another
    flight (the right form, other keys), or nothing. The flight starts, flies every sample, equals
    ``simulate``, exits 0; the squatters' tokens are counted as unproven, never pinned."""
    cfg = pair_config(tmp_path, 60)
    run, out = f"t-squat-{os.getpid()}", tmp_path / "out"
    other_flight = Keys.new_flight()
    nonce = bytes(16)
    replayed = encode_hello(run, 1, nonce, keys=other_flight.for_role("agent1"), sid=new_session_id())
    with router() as ep, processes(tmp_path) as procs:
        opts = session_options(ep)
        with open_session(opts) as a, open_session(opts) as b, open_session(opts) as c:
            held = squat(a, run, os.urandom(64)) + squat(b, run, replayed) + squat(c, run, None)
            time.sleep(0.5)  # the tokens are up before any process of the flight
            fly_clean_pair(procs, ep, run, cfg, out)
            for h in held:
                h.undeclare()
        reports = {name: last_json(procs, name) for name in ("leader", "agent1", "agent2")}
    m = json.loads((out / "metrics.json").read_text())
    d = m["distributed"]
    assert d["stop_reason"] == "done" and d["samples_flown"] == 60
    assert d["unproven_tokens"] == 9, d  # three squatters, three vehicles' tokens each
    assert not [e for e in d["peer_events"] if e["event"] == "conflict"], d["peer_events"]
    assert set(d["bad_reasons"]) == {"hello: not a member"}, d["bad_reasons"]
    assert d["bad_reasons"].get("hello: not a member", 0) >= 2, d["bad_reasons"]
    for name, r in reports.items():
        assert r["samples"] == 60 and r["unproven_tokens"] == 3 and r["stale_ticks"] == 0, (name, r)
    assert m["solver"]["deadline_misses"] == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def test_more_squatted_tokens_than_are_held_cannot_keep_the_genuine_process_out(tmp_path: Path) -> None:
    """A stranger declares 3 x MAX_CLAIMS tokens for agent 1 and for the leader before the
    flight: the supervisor holds MAX_CLAIMS of each and counts the rest, and the genuine
    processes, coming after them, are proven, looked up and pinned: the flight is the clean one."""
    from ndmpc.flight.peers import MAX_CLAIMS

    cfg = pair_config(tmp_path, 40)
    run, out = f"t-crowd-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs, open_session(session_options(ep)) as s:
        held = [
            s.liveliness().declare_token(keys.alive(run, role, vid, new_session_id()))
            for role, vid in (("agent", 1), ("leader", 0))
            for _ in range(3 * MAX_CLAIMS)
        ]
        time.sleep(0.5)
        fly_clean_pair(procs, ep, run, cfg, out)
        for h in held:
            h.undeclare()
    d = json.loads((out / "metrics.json").read_text())["distributed"]
    assert d["stop_reason"] == "done" and d["samples_flown"] == 40 and d["verdict"]["clean"], d["verdict"]
    assert d["unproven_tokens"] == 2 * 3 * MAX_CLAIMS, d["unproven_tokens"]
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


HUNG = """
import os, signal, sys, time, zenoh
cfg = zenoh.Config()
cfg.insert_json5("mode", '"client"')
cfg.insert_json5("connect/endpoints", '["{ep}"]')
cfg.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(cfg)
seen = []
subs = [s.declare_subscriber("ndmpc/{run}/**", lambda sample: seen.append(1)),
        s.liveliness().declare_subscriber("ndmpc/{run}/alive/**", lambda sample: None, history=True)]
print("subscribed", flush=True)
time.sleep(0.3)
os.kill(os.getpid(), signal.SIGSTOP)
"""


def flood(ep: str, run: str, until: threading.Event, counts: dict, rate: float = FLOOD_RATE) -> None:
    """A bounded flood on the agents' keys (their states, ticks, stops) and V0's: garbage of
    1 KiB and well-formed messages sealed with another flight's keys, ``rate`` messages a second
    (at least 10,000 in 10 s), until ``until`` and at least 10,000 sent."""
    stranger = Keys.new_flight()
    f64 = lambda a: np.asarray(a, dtype="<f8").tobytes()  # noqa: E731
    with open_session(session_options(ep)) as s:
        t0, n = time.monotonic(), 0
        while not until.is_set() or n < 10_000:
            k = n % 60
            vid = n % 3
            s.put(keys.state(run, vid, (0, 0)), os.urandom(1024))
            s.put(keys.tick(run, vid), encode_tick(run, vid, k, np.zeros(4), np.ones(4), keys=stranger, sid="0" * 32))
            s.put(keys.stop(run, vid), encode_stop(run, vid, "flood", keys=stranger, sid="0" * 32))
            body = {"v": SCHEMA, "t": "state", "run": run, "id": vid, "k": k, "sid": "0" * 32, "q": f64(np.zeros(4))}
            s.put(keys.state(run, vid, (0, 0)), msgpack.packb(body) + os.urandom(64))
            n += 4
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
        counts["messages"], counts["seconds"] = n, time.monotonic() - t0


def fly_pair(tmp_path: Path, name: str, cfg: str, attack=None) -> tuple[dict, float]:
    """The pair flight (leader, agents 1 and 2, the supervisor) on a fresh router, ``attack(ep,
    run)`` started once every process is up (returns a callable that ends it); metrics and the
    flight's wall time [s]."""
    run, out = f"t-{name}-{os.getpid()}", tmp_path / name / "out"
    out.parent.mkdir(parents=True)
    with router() as ep, processes(out.parent) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out)
        wait_for_line(out.parent / "supervisor.log", "flying")
        end = attack(ep, run) if attack else (lambda: None)
        assert procs.wait("supervisor", 300) == 0, procs.log("supervisor")[-3000:]
        end()
        for who in ("leader", "agent1", "agent2"):
            assert procs.wait(who, 30) == 0, procs.log(who)[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "done"
    return m, m["distributed"]["fly_s"]


def test_a_hung_subscriber_and_a_flood_leave_the_flight_and_its_pace_unchanged(tmp_path: Path) -> None:
    """A stranger's subscriber to everything of the run, SIGSTOPped for the whole flight (it never
    reads again), and a flood of more than 10,000 messages in under 10 s on the agents' and V0's
    keys: the flight equals ``simulate``, exits 0, and takes at most 3x (+ 2 s) the clean flight's
    time in the same test (the clean one first, on the same machine)."""
    cfg = pair_config(tmp_path, 300)  # the default deadline, 1 s
    _, clean_s = fly_pair(tmp_path, "clean", cfg)
    counts: dict = {}

    def attack(ep: str, run: str):
        hung = subprocess.Popen(
            [sys.executable, "-c", HUNG.format(ep=ep, run=run)], stdout=subprocess.PIPE, start_new_session=True
        )
        assert hung.stdout.readline().strip() == b"subscribed"
        for _ in range(100):  # stopped, not merely slow
            if Path(f"/proc/{hung.pid}/stat").read_text().split()[2] == "T":
                break
            time.sleep(0.02)
        else:
            raise AssertionError("the subscriber never stopped")
        until = threading.Event()
        flooder = threading.Thread(target=flood, args=(ep, run, until, counts))
        flooder.start()

        def end() -> None:
            until.set()
            flooder.join(timeout=60)
            assert Path(f"/proc/{hung.pid}/stat").read_text().split()[2] == "T"  # hung to the end
            os.killpg(hung.pid, signal.SIGKILL)
            hung.wait(timeout=10)

        return end

    m, attacked_s = fly_pair(tmp_path, "attacked", cfg, attack)
    assert counts["messages"] >= 10_000 and counts["messages"] / counts["seconds"] >= 1_000, counts
    print(f"clean flight {clean_s:.2f} s, attacked {attacked_s:.2f} s; flood {counts}")
    assert attacked_s <= 3 * clean_s + 2.0, (clean_s, attacked_s)
    assert m["solver"]["deadline_misses"] == 0
    assert m["distributed"]["bad_messages"] > 0  # the flood reached the supervisor, and was refused
    assert_same_flight(
        FlightRecord.load(tmp_path / "attacked" / "out" / "trajectories.npz"), simulate(scenario_of(cfg))
    )


def test_an_insider_cannot_speak_for_another_vehicle_nor_for_the_supervisor(tmp_path: Path) -> None:
    """A member process with agent 2's keys (a second copy of its key file, beside the genuine
    agent 2) and the supervisor's session id (public): at every tick of agent 1 it races
    vehicle 1's state (well-formed, for the sample just begun, sealed with its own key), sends a
    stop to every process, ratchets agent 1's ticks 20 samples ahead, and claims agent 1's role
    with a token and an answer to its challenge. Nothing of it is believed: the flight equals
    ``simulate``, each attempt is counted as forged, and the supervisor exits 8 naming it."""
    cfg = pair_config(tmp_path, 120, solver={"deadline_ms": 2000})
    run, out = f"t-insider-{os.getpid()}", tmp_path / "out"
    insider_keys = role_keys("agent2")
    f64 = lambda a: np.asarray(a, dtype="<f8").tobytes()  # noqa: E731
    sent = {"states": 0, "stops": 0, "ticks": 0}
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "20")
        wait_for_line(tmp_path / "supervisor.log", "flying")
        with open_session(session_options(ep)) as s:
            sup_sid, agent1_sid = token_session(s, run, "supervisor"), token_session(s, run, "agent", 1)
            fake = new_session_id()
            claim = s.liveliness().declare_token(keys.alive(run, "agent", 1, fake))

            def prove(query: zenoh.Query) -> None:  # with agent 2's key: not agent 1's
                # (the challenge is sealed for agent 1, not secret: a member reads its nonce)
                nonce = msgpack.unpackb(query.payload.to_bytes()[: -insider_keys.tag_bytes])["nonce"]
                query.reply(keys.hello(run, 1), encode_hello(run, 2, nonce, keys=insider_keys, sid=fake))

            hello = s.declare_queryable(keys.hello(run, 1), prove)

            def on_tick(sample: zenoh.Sample) -> None:
                k = msgpack.unpackb(sample.payload.to_bytes()[: -insider_keys.tag_bytes])["k"]
                body = {
                    "v": SCHEMA,
                    "t": "state",
                    "run": run,
                    "id": 1,
                    "k": k,
                    "sid": agent1_sid,
                    "q": f64([0, 0, 10, 0]),
                    "plan": f64(np.full((3, 4), 1.0)),
                    "diag": [0] * 40,
                    "rx": [0, 0, 0],
                }
                s.put(keys.state(run, 1, (0, 0)), insider_keys.seal(msgpack.packb(body)))
                sent["states"] += 1
                for vid in (0, 1):  # (agent 2's own key makes a stop agent 2 believes: a stolen key's harm)
                    stop = {"v": SCHEMA, "t": "stop", "run": run, "id": vid, "k": 0, "sid": sup_sid, "reason": "forged"}
                    s.put(keys.stop(run, vid), insider_keys.seal(msgpack.packb(stop)))
                    sent["stops"] += 1
                if k + 20 < 120:
                    tick = {"v": SCHEMA, "t": "tick", "run": run, "id": 1, "k": k + 20, "sid": sup_sid}
                    tick |= {"q": f64(np.zeros(4)), "u": f64(np.zeros(4)), "named": []}
                    s.put(keys.tick(run, 1), insider_keys.seal(msgpack.packb(tick)))
                    sent["ticks"] += 1

            sub = s.declare_subscriber(keys.tick(run, 1), on_tick)
            # the flight flies on unharmed, and ends naming what a member did (exit 8)
            assert procs.wait("supervisor", 180) == 8, procs.log("supervisor")[-3000:]
            for h in (sub, hello, claim):
                h.undeclare()
        for name in ("leader", "agent1", "agent2"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
        reports = {name: last_json(procs, name) for name in ("leader", "agent1", "agent2")}
    m = json.loads((out / "metrics.json").read_text())
    d = m["distributed"]
    assert d["stop_reason"] == "done" and d["samples_flown"] == 120
    assert d["verdict"]["worst"] == "forged" and d["verdict"]["exit_code"] == 8, d["verdict"]
    assert d["verdict"]["findings"]["lost"] == 0 and d["verdict"]["findings"]["deadline"] == 0, d["verdict"]
    assert "flight is done but not clean" in procs.log("supervisor")
    assert sent["states"] >= 100 and sent["ticks"] >= 80, sent
    assert d["bad_reasons"].get("state: forged", 0) >= 100, d["bad_reasons"]
    assert d["bad_reasons"].get("hello: forged", 0) >= 1, d["bad_reasons"]
    assert not [e for e in d["peer_events"] if e["event"] == "conflict"], d["peer_events"]
    assert reports["agent1"]["bad_reasons"].get("tick: forged", 0) >= 80, reports["agent1"]
    for name in ("leader", "agent1"):
        r = reports[name]
        assert r["bad_reasons"].get("stop: forged", 0) >= 100, (name, r)
    assert all(r["samples"] == 120 for r in reports.values()), reports
    assert m["solver"]["deadline_misses"] == 0 and m["plant"]["clipped_inputs"] == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def test_distinct_keys_and_a_members_future_forgeries_hold_nothing_and_cost_nothing(tmp_path: Path) -> None:
    """A stranger puts 5,000 states under 5,000 distinct vehicle ids that are no vehicle of the
    flight, each once (every one delivered); a member with agent 2's key puts, at every tick of
    agent 1, five different V0 states for each of the next twelve samples (what a receiver
    without the leader's key cannot tell from V0's own, and once crowded out V0's genuine one:
    every sample then waited for a fetch). The flight equals ``simulate`` with no deadline miss;
    the agents hold none of the forgeries ahead of the supervisor's clock; the refusals are
    counted under a few names (``metrics.json`` stays small); the member's forgeries reached the
    supervisor, which ends the flight with exit 8 naming them."""
    cfg = pair_config(tmp_path, 80)
    run, out = f"t-bounded-{os.getpid()}", tmp_path / "out"
    insider_keys = role_keys("agent2")
    f64 = lambda a: np.asarray(a, dtype="<f8").tobytes()  # noqa: E731
    strangers, forged = 5_000, {"states": 0}
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "30")
        wait_for_line(tmp_path / "supervisor.log", "flying")
        with open_session(session_options(ep)) as s:
            leader_sid = token_session(s, run, "leader", 0)

            def on_tick(sample: zenoh.Sample) -> None:
                k = msgpack.unpackb(sample.payload.to_bytes()[: -insider_keys.tag_bytes])["k"]
                for ahead in range(1, 13):
                    for copy in range(5):
                        body = {"v": SCHEMA, "t": "state", "run": run, "id": 0, "k": k + ahead, "sid": leader_sid}
                        body |= {"q": f64([copy, 0, 10, 0]), "plan": f64(np.full((3, 4), 0.5)), "diag": [0] * 40}
                        body["rx"] = [0, 0, 0]
                        s.put(keys.state(run, 0, (0, 0)), insider_keys.seal(msgpack.packb(body)))
                        forged["states"] += 1

            sub = s.declare_subscriber(keys.tick(run, 1), on_tick)
            for n in range(strangers):
                s.put(
                    keys.state(run, 10_000 + n, (n, -n)),
                    os.urandom(80),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            rc = procs.wait("supervisor", 180)
            sub.undeclare()
        for name in ("leader", "agent1", "agent2"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
        lines = {name: procs.log(name).strip().splitlines()[-1] for name in ("agent1", "agent2")}
    assert rc == 8, procs.log("supervisor")[-3000:]
    reports = {name: json.loads(line) for name, line in lines.items()}
    d = json.loads((out / "metrics.json").read_text())["distributed"]
    m = json.loads((out / "metrics.json").read_text())
    assert (out / "metrics.json").stat().st_size < 200_000
    assert d["stop_reason"] == "done" and d["verdict"]["worst"] == "forged", d["verdict"]
    # (the router forwards best-effort: a burst may lose some on the way to the supervisor)
    assert strangers // 2 <= d["bad_reasons"]["state: unknown sender"] <= strangers, d["bad_reasons"]
    assert d["bad_reasons"].get("state: forged", 0) >= 100 and len(d["bad_reasons"]) <= 4, d["bad_reasons"]
    assert forged["states"] >= 60 * 60, forged
    for name, r in reports.items():
        assert len(lines[name]) < 20_000, (name, len(lines[name]))
        assert r["states_dropped"].get("ahead of the clock", 0) >= 1000, (name, r["states_dropped"])
        assert r["samples"] == 80 and r["real_losses"] == 0, (name, r)
    assert m["solver"]["deadline_misses"] == 0 and m["plant"]["clipped_inputs"] == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def test_fly_hands_each_process_its_own_key_on_no_disk_and_in_no_environment(tmp_path: Path) -> None:
    """``ndmpc fly``'s processes get their keys on an inherited pipe (``--key-fd``), read and
    closed at start: while they fly, none names a key file or holds a key variable, none keeps
    the pipe open, and no key file exists anywhere the launcher could have put one; after
    ``fly`` itself is SIGKILLed, none is left behind either."""
    cfg = pair_config(tmp_path, 400)
    run, out = f"t-keyfd-{os.getpid()}", tmp_path / "out"
    tmp = Path(tempfile.gettempdir())
    before = {p.name for p in tmp.iterdir()}
    log = (tmp_path / "fly.log").open("wb")
    launcher = subprocess.Popen(
        [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--pace-ms", "50", "--run-id", run],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        wait_for_line(tmp_path / "fly.log", "sample 50/", proc=launcher)  # (fly prints every 50th)
        flying = [line.split(" ", 1) for line in leftover(f"--run-id {run}") if " fly " not in line]
        roles = sorted(next(r for r in ("supervisor", "leader", "agent") if f" {r} " in args) for _, args in flying)
        assert roles == ["agent", "agent", "leader", "supervisor"], flying
        for pid, args in flying:
            assert "--key-fd" in args and "--key-file" not in args, args
            environ = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
            assert not [v for v in environ if v.startswith((b"NDMPC_FLIGHT_KEY=", b"NDMPC_KEY_FILE="))], pid
            fds = Path(f"/proc/{pid}/fd")
            pipes = [fd.name for fd in fds.iterdir() if int(fd.name) > 2 and os.readlink(fd).startswith("pipe:")]
            assert pipes == [], (args, pipes)  # the key's pipe was read and closed
        os.killpg(launcher.pid, signal.SIGKILL)  # fly, not its flight: its processes are orphaned
        launcher.wait(timeout=10)
    finally:
        for pid, _ in [line.split(" ", 1) for line in leftover(f"--run-id {run}")]:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(int(pid), signal.SIGKILL)
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
        log.close()
    created = {p.name for p in tmp.iterdir()} - before
    assert not [name for name in created if "key" in name], created
    assert not list(out.rglob("*.key")) and not list(tmp_path.rglob("*.key"))


def test_no_hello_nor_history_answers_a_stranger(tmp_path: Path) -> None:
    """A stranger on the flight's router asks agent 1's hello and history queryables, with no
    payload, with garbage, and with the supervisor's own challenges to agent 1 (which it hears:
    it claims agent 1 with a token and answers nothing, so the supervisor keeps challenging),
    replayed. It gets no answer at all (no oracle sealing its nonces, no broadcast read back);
    each ask is counted by agent 1 by why; the flight equals ``simulate`` and exits 0."""
    cfg = pair_config(tmp_path, 500)
    run, out = f"t-oracle-{os.getpid()}", tmp_path / "out"
    captured: list[bytes] = []
    answers: list[bytes] = []
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "30")
        wait_for_line(tmp_path / "supervisor.log", "flying")
        with open_session(session_options(ep)) as s:
            claim = s.liveliness().declare_token(keys.alive(run, "agent", 1, new_session_id()))

            def capture(query: zenoh.Query) -> None:  # the supervisor's challenge, heard, never answered
                if query.payload is not None:
                    captured.append(query.payload.to_bytes())

            spy = s.declare_queryable(keys.hello(run, 1), capture)
            assert wait_for(lambda: len(captured) >= 3, 20), "the supervisor never challenged the claim"
            asks = [None, os.urandom(40), os.urandom(200), *captured[:3]]
            for payload in asks:
                for selector in (keys.hello(run, 1), f"{keys.history(run, 1)}?by=2", f"{keys.history(run, 1)}?k=3"):
                    for reply in ask_everyone(s, selector, 1.0, payload):
                        if reply.ok is not None and reply.ok.payload.to_bytes() not in captured:
                            answers.append(reply.ok.payload.to_bytes())
            spy.undeclare()
            claim.undeclare()
        assert procs.wait("supervisor", 180) == 0, procs.log("supervisor")[-3000:]
        for name in ("leader", "agent1", "agent2"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
        agent1 = last_json(procs, "agent1")
    assert answers == [], answers
    reasons = agent1["bad_reasons"]
    assert reasons.get("challenge: replay", 0) == 3, reasons  # agent 1 had answered each already
    assert reasons.get("challenge: not a member", 0) == 3, reasons  # none, and two of garbage
    # as asks: none and garbage are no member's, a challenge is no ask, a query naming no asker
    assert reasons.get("ask: not a member", 0) == 3 and reasons.get("ask: wrong type", 0) == 3, reasons
    assert reasons.get("ask: unknown sender", 0) == 6, reasons
    assert agent1["samples"] == 500
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def copy_every_token(session: zenoh.Session, run: str) -> list:
    """A stranger's copies of every liveliness token of the run (same keys, its own session):
    while one lives, zenoh sends no DELETE when the genuine one goes."""
    copies: dict[str, object] = {}

    def on_token(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT and key not in copies:
            copies[key] = session.liveliness().declare_token(key)

    sub = session.liveliness().declare_subscriber(f"{keys.PREFIX}/{run}/alive/**", on_token, history=True)
    return [sub, copies]


def test_a_crash_under_copied_tokens_is_lost_as_a_plain_crash_is(tmp_path: Path) -> None:
    """A stranger copies every liveliness token, then agent 1 is SIGKILLed: its copy lives on,
    but the agent's beats stop, so it is lost within a sample of its last state, as a plain
    crash is (tests/processes/test_faults.py), not waited for at every deadline (before: 35
    deadline misses, no loss ever). Then the supervisor is SIGKILLed, its token copied too:
    the leader and agent 2 end within the reconnect timeout, naming the silence."""
    cfg = pair_config(tmp_path, 2000)
    run, out = f"t-copies-{os.getpid()}", tmp_path / "out"
    log = tmp_path / "supervisor.log"
    with router() as ep, processes(tmp_path) as procs:
        flags = [*common_flags(ep, run), "--reconnect-timeout", "4"]
        procs.spawn("leader", "leader", "--config", cfg, *flags)
        agent1 = procs.spawn("agent1", "agent", "--config", cfg, "--id", "1", *flags)
        procs.spawn("agent2", "agent", "--config", cfg, "--id", "2", *flags)
        sup = procs.spawn("supervisor", "supervisor", "--config", cfg, "--out", str(out), *flags, "--pace-ms", "20")
        wait_for_line(log, "sample 50/", proc=sup)
        with open_session(session_options(ep)) as s:
            held = copy_every_token(s, run)
            assert wait_for(lambda: len(held[1]) >= 4, 10), held[1]  # supervisor, leader, agents 1 and 2
            wait_for_line(log, "sample 100/", proc=sup)
            os.killpg(agent1.pid, signal.SIGKILL)
            wait_for_line(log, "agent 1 lost at sample", proc=sup, timeout=30)
            wait_for_line(log, "sample 200/", proc=sup)
            os.killpg(sup.pid, signal.SIGKILL)
            t_kill = time.monotonic()
            for name in ("leader", "agent2"):
                assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
            ended_s = time.monotonic() - t_kill
            reports = {name: last_json(procs, name) for name in ("leader", "agent2")}
            for h in [held[0], *held[1].values()]:
                h.undeclare()
    # the record up to the supervisor's kill, rebuilt from its journal
    rebuilt = subprocess.run([sys.executable, "-m", "ndmpc", "recover", str(out)], capture_output=True, text=True)
    assert rebuilt.returncode == 0, rebuilt.stdout + rebuilt.stderr
    rec = FlightRecord.load(out / "trajectories.npz")
    text = procs.log("supervisor")
    lost_at = int(text.split("agent 1 lost at sample ")[1].split()[0])
    k_lost = int(np.argmax(rec.lost[:, 0]))
    assert "silent for 0.5 s" in text, text[-3000:]
    assert rec.lost[:, 0].any() and k_lost >= 100 and lost_at - k_lost <= 1, (k_lost, lost_at)
    assert not rec.deadline_miss[:, 0].any()  # lost in the sample it died in: never waited for a deadline
    assert rec.lost[k_lost:, 0].all()  # and never back: its copied token proves nothing
    for name, r in reports.items():
        assert r["stop_reason"] == "supervisor silent for 4 s", (name, r["stop_reason"])
    assert ended_s < 4 + 10, ended_s
