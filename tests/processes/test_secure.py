"""Who may speak: a flight over TLS with passwords and access control (``ndmpc secure-config``),
with a stranger who cannot connect and an insider who cannot speak for others."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import load_keys
from ndmpc.bus.messages import SCHEMA, StateMessage, decode_challenge, encode_hello, encode_state, encode_stop
from ndmpc.bus.router import READY
from ndmpc.bus.session import free_tcp_port
from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate
from ndmpc.formation.information import Broadcast
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight
from .procs import pair_config, processes, wait_for_line

pytest.importorskip("cryptography")


def client(config: Path | None, endpoint: str) -> zenoh.Session:
    cfg = zenoh.Config.from_file(str(config)) if config else zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "2000")
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def spawn_secure_pair(procs, logs: Path, sec: Path, run: str, cfg: str, *supervisor_args: str):
    """The router of ``secure-config``'s folder ``sec``, then the pair flight's processes, each
    with its own credentials and key file; returns the supervisor's process."""
    procs.spawn("router", "router", "--zenoh-config", str(sec / "router.json5"), "--run-id", run)
    wait_for_line(logs / "router.log", READY)
    roles = {
        "leader": ["leader"],
        "agent1": ["agent", "--id", "1"],
        "agent2": ["agent", "--id", "2"],
        "supervisor": ["supervisor", *supervisor_args],
    }
    spawned = {
        name: procs.spawn(
            name,
            *argv,
            "--config",
            cfg,
            "--zenoh-config",
            str(sec / f"{name}.json5"),
            "--key-file",
            str(sec / f"{name}.key"),
            "--run-id",
            run,
        )
        for name, argv in roles.items()
    }
    return spawned["supervisor"]


def test_secure_flight_refuses_strangers_and_impostors(tmp_path: Path) -> None:
    from ndmpc.bus.secure import write_secure_configs

    cfg = pair_config(tmp_path, 800)
    run, out, sec = f"t-sec-{os.getpid()}", tmp_path / "out", tmp_path / "secure"
    port = free_tcp_port()
    write_secure_configs(load_scenario(cfg), sec, run_id=run, router_host="127.0.0.1", port=port)
    endpoint = f"tls/127.0.0.1:{port}"
    assert oct((sec / "users.txt").stat().st_mode)[-3:] == "600"
    # the router listens where it was told it is (127.0.0.1), not on every interface
    assert json.loads((sec / "router.json5").read_text())["listen"]["endpoints"] == [endpoint]
    with processes(tmp_path) as procs:
        sup = spawn_secure_pair(procs, tmp_path, sec, run, cfg, "--out", str(out))
        wait_for_line(tmp_path / "supervisor.log", "sample 50/", proc=sup)
        # a stranger: no password, or a wrong one, cannot even connect
        for bad in (None, sec / "agent1.json5"):
            if bad is not None:
                forged = json.loads(bad.read_text())
                forged["transport"]["auth"]["usrpwd"]["password"] = "guess"
                bad = tmp_path / "forged.json5"
                bad.write_text(json.dumps(forged))
            with pytest.raises(zenoh.ZError):
                client(bad, endpoint)
        # an insider (agent 1's credentials and key) tries to speak for agent 2 and for the
        # supervisor, and, as a second session of agent 1, for agent 1 itself
        agent1_keys = load_keys(sec / "agent1.key")
        with client(sec / "agent1.json5", endpoint) as insider:
            nan = np.full(12, np.nan).astype("<f8").tobytes()
            forged_state = msgpack.packb(
                {"v": SCHEMA, "t": "state", "run": run, "id": 2, "k": 60, "q": np.zeros(4).tobytes(), "plan": nan}
            )
            second = insider.liveliness().declare_token(keys.alive(run, "agent", 1, "e" * 32))

            def prove(query: zenoh.Query) -> None:  # it holds agent 1's key: its session is proven
                nonce = decode_challenge(query.payload.to_bytes(), run=run, vid=1, keys=agent1_keys)
                query.reply(keys.hello(run, 1), encode_hello(run, 1, nonce, keys=agent1_keys, sid="e" * 32))

            hello = insider.declare_queryable(keys.hello(run, 1), prove)
            wild = StateMessage(Broadcast(1, 0, np.zeros(4), np.full((3, 4), 2.0)))
            for k in range(60, 90):
                insider.put(keys.state(run, 2, (0, 0)), forged_state)
                insider.put(keys.stop(run, 2), encode_stop(run, 2, "forged", keys=agent1_keys, sid="e" * 32))
                insider.put(keys.tick(run, 2), b"not msgpack")
                # signed with agent 1's own key, at every sample it may meet: not its token's session
                signed = encode_state(
                    run,
                    StateMessage(Broadcast(1, k, wild.broadcast.q, wild.broadcast.plan)),
                    keys=agent1_keys,
                    sid="e" * 32,
                )
                insider.put(keys.state(run, 1, (0, 0)), signed)
                time.sleep(0.01)
            # held until the supervisor's challenger (every second, while agent 1 is pinned) has
            # proven the second session and reported the conflict
            conflict = "a second session claims agent 1"
            wait_for_line(tmp_path / "supervisor.log", conflict, timeout=30, proc=sup)
            second.undeclare()
            hello.undeclare()
        # a second process with agent 1's own key: a conflict, which ends the flight with exit 8
        assert procs.wait("supervisor", 120) == 8, procs.log("supervisor")[-3000:]
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
        agent2 = json.loads(procs.log("agent2").strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "done", m["distributed"]
    # the second session's states reached the supervisor (agent 1 may publish its own key) and
    # were refused for their session; the conflict of two sessions for agent 1 is reported
    reasons = m["distributed"]["bad_reasons"]
    assert reasons.get("state: not pinned", 0) >= 1, reasons
    assert set(reasons) == {"state: not pinned"}, reasons
    events = m["distributed"]["peer_events"]
    assert any(e["event"] == "conflict" and e["who"] == "agent 1" for e in events), events
    assert m["plant"]["clipped_inputs"] == 0
    # the forged stop never reached agent 2, nor the forged tick: it flew every sample
    assert agent2["bad_messages"] == 0 and agent2["samples"] == 800, agent2
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(load_scenario(cfg)))


MEMBER_FLOOD = """
import json, os, sys, time, zenoh
cfg = zenoh.Config.from_file(sys.argv[1])
s = zenoh.open(cfg)
key, seconds = sys.argv[2], float(sys.argv[3])
small, big = os.urandom(1024), os.urandom(64 * 1024)
print("flooding", flush=True)
t0, n = time.monotonic(), 0
while time.monotonic() - t0 < seconds:
    s.put(key, big if n % 10 == 0 else small)
    n += 1
print(json.dumps({"sent": n, "big": (n + 9) // 10, "seconds": time.monotonic() - t0}), flush=True)
s.close()
"""


def test_a_paced_secure_flight_keeps_its_members_and_bounds_a_members_flood(tmp_path: Path) -> None:
    """Over the secure config in real time (paced 700 ms a sample, so that states alone cannot
    keep a process alive between samples: its sealed beats must pass the access rules both
    ways), while a second session with agent 2's credentials pushes its own state key as fast
    as it can (1 KiB junk, every tenth 64 KiB). The router forwards none of the 64 KiB messages
    (over the flight's size limit) and at most ``2 x max_sample_hz`` a second of the rest: what
    the supervisor and agent 1 refused of it stays within that bound. No agent is lost, none
    misses a deadline, the flight equals ``simulate`` and exits as its verdict says."""
    from ndmpc.bus.secure import message_size_limit, write_secure_configs

    steps, pace_ms, max_hz = 16, 700, 50.0
    cfg = pair_config(tmp_path, steps)
    run, out, sec = f"t-secp-{os.getpid()}", tmp_path / "out", tmp_path / "secure"
    port = free_tcp_port()
    scenario = load_scenario(cfg)
    write_secure_configs(scenario, sec, run_id=run, router_host="127.0.0.1", port=port, max_sample_hz=max_hz)
    assert message_size_limit(scenario) < 64 * 1024
    with processes(tmp_path) as procs:
        sup = spawn_secure_pair(procs, tmp_path, sec, run, cfg, "--out", str(out), "--pace-ms", str(pace_ms))
        wait_for_line(tmp_path / "supervisor.log", "flying", proc=sup, timeout=120)
        time.sleep(1.0)
        flood = subprocess.run(
            [
                "nice",
                "-n",
                "10",
                sys.executable,
                "-c",
                MEMBER_FLOOD,
                str(sec / "agent2.json5"),
                keys.state(run, 2, (0, 0)),
                "3",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert flood.returncode == 0, flood.stderr[-2000:]
        sent = json.loads(flood.stdout.strip().splitlines()[-1])
        code = procs.wait("supervisor", 120)
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 30) == 0, procs.log(name)[-2000:]
        agent1 = json.loads(procs.log("agent1").strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    d = m["distributed"]
    print(f"member flood {sent}; refused: supervisor {d['bad_reasons']}, agent 1 {agent1['bad_reasons']}")
    print(f"agent 1 received {agent1['bytes_in']} bytes")
    assert sent["sent"] > 20 * 2 * max_hz * sent["seconds"], sent  # a flood: far above what passes
    passed = 2 * max_hz * (sent["seconds"] + 0.5) + 10  # the router's bound, with its start
    assert 0 < d["bad_messages"] <= passed, (d["bad_messages"], passed)
    assert agent1["bad_messages"] <= passed, agent1
    # of what reached agent 1, the flight's own bytes are some kB: no 64 KiB message came through
    assert agent1["bytes_in"] <= passed * 1100 + 100_000, agent1["bytes_in"]
    assert code == d["verdict"]["exit_code"], (code, d["verdict"])
    assert not [e for e in d["peer_events"] if e["event"] in ("lost", "silent")], d["peer_events"]
    assert m["solver"]["deadline_misses"] == 0 and d["samples_flown"] == steps
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario))
