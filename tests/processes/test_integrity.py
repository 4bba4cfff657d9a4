"""Nothing forged, nothing lost: the flight's integrity under intruders and crashes, with real
processes on a real router. Each attack of the integrity issue is replayed and counted, the
flight equal to the clean single-process one; each crash leaves a record that covers every
sample flown."""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import yaml
import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys
from ndmpc.bus.dataplane import Hearing
from ndmpc.bus.endpoint import serve
from ndmpc.bus.messages import SCHEMA, StateMessage, encode_tick
from ndmpc.bus.session import free_tcp_port, open_session
from ndmpc.config import parse_scenario
from ndmpc.flight.local import simulate
from ndmpc.formation.information import Broadcast
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight
from .procs import (
    TEST_KEYS,
    common_flags,
    pair_config,
    processes,
    router,
    rrd_verify,
    session_options,
    spawn_pair_flight,
    token_session,
    wait_for_line,
)


def scenario_of(cfg: str):
    return parse_scenario(yaml.safe_load(Path(cfg).read_text()))


def test_intruders_without_the_key_change_nothing_and_are_counted(tmp_path: Path) -> None:
    """A plain client on the flight's router, without the flight key: garbage and a well-formed
    stop message on the stop key (once enough to end every agent), well-formed states for V1
    racing the real agent (once applied as its input, beyond its limits), and a far-future tick
    for agent 1 (once enough to silence it for the rest of the flight)."""
    cfg = pair_config(tmp_path, 200, solver={"deadline_ms": 1000})
    run, out = f"t-intr-{os.getpid()}", tmp_path / "out"
    f64 = lambda a: np.asarray(a, dtype="<f8").tobytes()  # noqa: E731
    stranger = Keys.new_flight()  # keys, just not the flight's
    with router() as ep, processes(tmp_path) as procs:
        procs.spawn("leader", "leader", "--config", cfg, *common_flags(ep, run))
        procs.spawn("agent1", "agent", "--config", cfg, "--id", "1", *common_flags(ep, run))
        procs.spawn("agent2", "agent", "--config", cfg, "--id", "2", *common_flags(ep, run))
        procs.spawn(
            "supervisor", "supervisor", "--config", cfg, "--out", str(out), "--pace-ms", "20", *common_flags(ep, run)
        )
        wait_for_line(tmp_path / "supervisor.log", "sample 50/")
        with open_session(session_options(ep)) as s:
            # every one delivered (each is counted): zenoh's default DROP may lose some under load
            put = functools.partial(s.put, congestion_control=zenoh.CongestionControl.BLOCK)
            for k in range(60, 110):
                for vid in (0, 1, 2):
                    put(keys.stop(run, vid), os.urandom(10))
                    put(
                        keys.stop(run, vid),
                        msgpack.packb(
                            {"v": SCHEMA, "t": "stop", "run": run, "id": vid, "k": 0, "sid": "0" * 32, "reason": "x"}
                        ),
                    )
                forged = {
                    "v": SCHEMA,
                    "t": "state",
                    "run": run,
                    "id": 1,
                    "k": k,
                    "sid": "0" * 32,
                    "q": f64([0, 0, 10, 0]),
                    "plan": f64(np.full((3, 4), 9.0)),
                    "diag": [],
                }
                put(keys.state(run, 1, (0, 0)), msgpack.packb(forged))
                put(keys.tick(run, 1), encode_tick(run, 1, 199, np.zeros(4), np.zeros(4), keys=stranger, sid="0" * 32))
                time.sleep(0.02)
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
        logs = {n: json.loads(procs.log(n).strip().splitlines()[-1]) for n in ("agent1", "agent2", "leader")}
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "done"
    assert m["distributed"]["bad_reasons"] == {"state: not a member": 50}, m["distributed"]["bad_reasons"]
    for name in ("agent1", "agent2", "leader"):
        assert logs[name]["samples"] == 200 and logs[name]["bad_reasons"]["stop: not a member"] == 100, logs[name]
    assert logs["agent1"]["bad_reasons"]["tick: not a member"] == 50
    assert m["plant"]["clipped_inputs"] == 0 and m["solver"]["deadline_misses"] == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def test_a_far_future_tick_of_the_supervisors_is_refused(tmp_path: Path) -> None:
    """A tick for sample 119 at sample ~50, sealed for agent 1 with the supervisor's session id
    (public, in its token's key): what only the supervisor (or agent 1's own stolen key) can
    make, and still refused as not on the supervisor's clock, and counted; agent 1 flies every
    real tick and the flight equals ``simulate``. (A member with another role's key cannot make
    it at all: tests/processes/test_trust.py.)"""
    cfg = pair_config(tmp_path, 120, solver={"deadline_ms": 1000})
    run, out = f"t-jump-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "20")
        wait_for_line(tmp_path / "supervisor.log", "sample 50/")
        with open_session(session_options(ep)) as s:
            sid, to = token_session(s, run, "supervisor"), token_session(s, run, "agent", 1)
            for _ in range(3):
                tick = encode_tick(run, 1, 119, np.zeros(4), np.zeros(4), keys=TEST_KEYS, sid=sid, to=to)
                s.put(keys.tick(run, 1), tick)
                time.sleep(0.05)
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
        agent1 = json.loads(procs.log("agent1").strip().splitlines()[-1])
    assert agent1["bad_reasons"] == {"tick: ahead of the clock": 3}, agent1
    assert agent1["samples"] == 120 and agent1["stale_ticks"] == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["solver"]["deadline_misses"] == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(scenario_of(cfg)))


def test_the_plant_obeys_physics_whoever_asks(tmp_path: Path) -> None:
    """A flight member (it has the key) that asks for inputs beyond its vehicle's limits: the
    supervisor applies only what the vehicle can do, and counts every clipped input against
    its agent."""
    cfg = pair_config(tmp_path, 60)
    sc = scenario_of(cfg)
    run, out = f"t-phys-{os.getpid()}", tmp_path / "out"

    def wild(k, q, _u, _delivered):
        return StateMessage(Broadcast(2, k, q, np.full((sc.horizon, 4), 50.0)))  # 50 m a sample

    with router() as ep, processes(tmp_path) as procs:
        procs.spawn("leader", "leader", "--config", cfg, *common_flags(ep, run))
        procs.spawn("agent1", "agent", "--config", cfg, "--id", "1", *common_flags(ep, run))
        procs.spawn("supervisor", "supervisor", "--config", cfg, "--out", str(out), *common_flags(ep, run))
        with open_session(session_options(ep)) as s:
            stats = serve(
                s, run=run, vid=2, role="agent", hearing=Hearing.of(sc, 2), step=wild, auth=TEST_KEYS, idle_timeout_s=60
            )
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
    assert stats.samples == 60
    m = json.loads((out / "metrics.json").read_text())
    assert m["violations"] == {"box": 0, "rate": 0}
    assert (m["plant"]["clipped_inputs"], m["plant"]["agents"]) == (60, {"2": 60})
    assert not m["plant"]["disturbed"]  # the clipping is the agent's doing: the world is the model
    rec = FlightRecord.load(out / "trajectories.npz")
    assert rec.clipped[:, 1].all() and not rec.clipped[:, 0].any()
    np.testing.assert_allclose(np.abs(rec.u[:, 2]).max(axis=0), sc.u_max, rtol=0, atol=1e-12)


def spawn_router(procs, name: str, port: int):
    return procs.spawn(name, "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting")


def flight_on_router_process(tmp_path: Path, procs, run: str, cfg: str, out: Path, reconnect_s: float):
    """A paced pair flight on a router *process* (so it can be killed), its processes waiting
    ``reconnect_s`` for what they lose; returns the router's and the supervisor's processes
    once sample 100 has flown."""
    port = free_tcp_port()
    flags = [*common_flags(f"tcp/127.0.0.1:{port}", run), "--reconnect-timeout", str(reconnect_s)]
    r1 = spawn_router(procs, "router", port)
    wait_for_line(tmp_path / "router.log", "listening on")
    for name, argv in (("leader", ["leader"]), ("agent1", ["agent", "--id", "1"]), ("agent2", ["agent", "--id", "2"])):
        procs.spawn(name, *argv, "--config", cfg, *flags)
    sup = procs.spawn("supervisor", "supervisor", "--config", cfg, "--out", str(out), "--pace-ms", "20", *flags)
    wait_for_line(tmp_path / "supervisor.log", "sample 100/", proc=sup)
    return r1, sup, port


def test_a_lost_router_pauses_the_clock_and_its_return_resumes_the_flight(tmp_path: Path) -> None:
    cfg = pair_config(tmp_path, 300)
    run, out = f"t-rtr-{os.getpid()}", tmp_path / "out"
    with processes(tmp_path) as procs:
        r1, sup, port = flight_on_router_process(tmp_path, procs, run, cfg, out, 30)
        os.killpg(r1.pid, signal.SIGKILL)
        wait_for_line(tmp_path / "supervisor.log", "router lost at sample", proc=sup)
        time.sleep(2.0)  # the flight waits, its clock stopped
        spawn_router(procs, "router2", port)
        rc = procs.wait("supervisor", 120)
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 30) == 0
            last = json.loads(procs.log(name).strip().splitlines()[-1])
            assert last["samples"] >= 290 and last["stop_reason"].startswith("supervisor stop"), last
    m = json.loads((out / "metrics.json").read_text())
    events = [e["event"] for e in m["distributed"]["peer_events"]]
    assert "paused" in events and "resumed" in events, events
    assert m["distributed"]["stop_reason"] == "done" and m["distributed"]["samples_flown"] == 300
    # the clock stood still while the router was away: at most the samples it died in were flown
    # without agents (lost, or missed the deadline), and the exit code says which (7, 6; else 0)
    verdict = m["distributed"]["verdict"]
    assert rc == verdict["exit_code"] and rc in (0, 6, 7), (rc, verdict, procs.log("supervisor")[-3000:])
    assert verdict["findings"]["forged"] == 0 and verdict["findings"]["lost"] + verdict["findings"]["deadline"] <= 6
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}


def test_a_router_that_never_returns_ends_the_flight_by_name(tmp_path: Path) -> None:
    cfg = pair_config(tmp_path, 300)
    run, out = f"t-rtr2-{os.getpid()}", tmp_path / "out"
    with processes(tmp_path) as procs:
        r1, _sup, _ = flight_on_router_process(tmp_path, procs, run, cfg, out, 3)
        os.killpg(r1.pid, signal.SIGKILL)
        assert procs.wait("supervisor", 60) == 5, procs.log("supervisor")[-3000:]
        for name in ("agent1", "agent2", "leader"):
            assert procs.wait(name, 30) == 0
            assert "supervisor gone for 3 s" in procs.log(name)
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "router lost for 3 s"
    assert 100 <= m["distributed"]["samples_flown"] < 300 and m["steps"] == m["distributed"]["samples_flown"]
    assert rrd_verify(out / "flight.rrd").returncode == 0


def test_a_killed_supervisor_leaves_a_record_that_recover_completes(tmp_path: Path) -> None:
    """SIGKILL of the supervisor mid-flight: no metrics, a recording that fails to verify, but
    the journal; ``ndmpc recover`` rebuilds metrics, trajectories, figures and a verified
    recording covering every sample flown (equal to the clean flight's)."""
    cfg = pair_config(tmp_path, 400)
    run, out = f"t-kill-sup-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "10")
        sup = dict(procs.procs)["supervisor"]
        wait_for_line(tmp_path / "supervisor.log", "sample 150/", proc=sup)
        os.killpg(sup.pid, signal.SIGKILL)
        sup.wait(timeout=10)
    assert not (out / "metrics.json").exists() and (out / "flight.journal").exists()
    assert rrd_verify(out / "flight.rrd").returncode != 0  # no footer: what SIGKILL leaves
    res = subprocess.run(
        [sys.executable, "-m", "ndmpc", "recover", str(out)], capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stdout + res.stderr
    m = json.loads((out / "metrics.json").read_text())
    flown = m["recovered"]["samples"]
    assert flown >= 150 and m["steps"] == flown
    rec = FlightRecord.load(out / "trajectories.npz")
    ref = simulate(scenario_of(cfg))
    np.testing.assert_allclose(rec.q, ref.q[: flown + 1], rtol=0, atol=1e-9)  # every sample up to the crash
    np.testing.assert_allclose(rec.u, ref.u[:flown], rtol=0, atol=1e-9)
    assert rrd_verify(out / "flight.rrd").returncode == 0 and (out / "flight.rrd.partial").exists()
    for name in ("fig3.png", "fig4.png"):
        assert (out / name).stat().st_size > 1000
    # and the folder is a finished flight now: a new one there is refused
    again = subprocess.run(
        [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out)], capture_output=True, text=True, timeout=60
    )
    assert again.returncode == 2 and "holds a flight already" in again.stderr


def test_a_second_flight_into_a_finished_folder_is_refused(tmp_path: Path) -> None:
    cfg = pair_config(tmp_path, 30)
    out = tmp_path / "out"
    first = subprocess.run(
        [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--no-rerun"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert first.returncode == 0, first.stdout + first.stderr
    before = (out / "trajectories.npz").read_bytes()
    again = subprocess.run(
        [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--no-rerun"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert again.returncode == 2 and "holds a flight already" in again.stderr, again.stderr
    assert (out / "trajectories.npz").read_bytes() == before
    forced = subprocess.run(
        [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--no-rerun", "--force"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert forced.returncode == 0, forced.stdout + forced.stderr
