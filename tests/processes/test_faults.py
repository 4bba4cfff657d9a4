"""Faults with real processes: a link cut in the emulator, an agent killed and restarted, the
virtual leader lost, SIGTERM at random moments."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ndmpc.config import load_scenario
from ndmpc.control.policy import NOMINAL
from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import assert_same_flight, scenario_dict
from .procs import common_flags, processes, router, rrd_verify, wait_for_line


def write_config(tmp_path: Path, name: str, **sections) -> str:
    """``configs/NAME.yaml`` with whole sections replaced, written into ``tmp_path``."""
    data = scenario_dict(name)
    data.update(sections)
    path = tmp_path / f"{name}-{len(list(tmp_path.iterdir()))}.yaml"
    path.write_text(yaml.safe_dump(data))
    return str(path)


def spawn_flight(procs, ep: str, run: str, cfg: str, out: Path, ids: list[int], *, pace_ms: float = 0.0) -> dict:
    """The leader, one agent per id and the supervisor as processes; returns them by name."""
    flags = common_flags(ep, run)
    handles = {"leader": procs.spawn("leader", "leader", "--config", cfg, *flags)}
    for v in ids:
        handles[f"agent{v}"] = procs.spawn(f"agent{v}", "agent", "--config", cfg, "--id", str(v), *flags)
    handles["supervisor"] = procs.spawn(
        "supervisor", "supervisor", "--config", cfg, "--out", str(out), *flags, "--pace-ms", str(pace_ms)
    )
    return handles


def test_link_cut_flies_through_and_equals_simulate(tmp_path: Path) -> None:
    """V3 cut off from everyone for 20 samples: V3 holds, V4 re-parents to V2 and back; the
    distributed flight is the single-process flight bit for bit."""
    cfg = write_config(
        tmp_path, "paper", network={"tau": 1, "cuts": [{"from_step": 100, "to_step": 120, "vehicles": [3]}]}
    )
    run, out = f"t-cut-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        spawn_flight(procs, ep, run, cfg, out, [1, 2, 3, 4, 5])
        assert procs.wait("supervisor", 180) == 0, procs.log("supervisor")[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    assert_same_flight(rec, simulate(load_scenario(cfg)))
    agents = m["faults"]["agents"]
    assert agents["3"]["samples_in_mode"]["hold"] > 0 and agents["3"]["switches"] >= 2
    assert agents["4"]["followed"] == [2, 3] and agents["4"]["samples_in_mode"]["reparent"] > 0
    assert rec.mode[-1].tolist() == [NOMINAL] * 5  # every agent back to normal
    assert m["network"]["cut"] == 20 * (4 + 5)  # V3's links to V1, 2, 4, 5 and from V0, 1, 2, 4, 5
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}


def test_agent_killed_and_restarted_rejoins(tmp_path: Path) -> None:
    """SIGKILL on agent 3 mid-flight: the flight goes on, V3 hovers, V4 re-parents to V2; the
    same agent started again rejoins and V4 follows it again, clear of everyone.

    The paper's flight under the robust default (SPEC 7): when V3 rejoins far behind, V4 and V5
    turn back to it while it hurries forward, a head-on that the paper formulation's one-step
    radius cannot resolve (0.43 to 9 m of minimum separation, depending on the sample the
    restart lands on; docs/DESIGN.md "A rejoin is a head-on")."""
    cfg = write_config(tmp_path, "paper", options={})
    run, out = f"t-kill-{os.getpid()}", tmp_path / "out"
    log = tmp_path / "supervisor.log"
    with router() as ep, processes(tmp_path) as procs:
        h = spawn_flight(procs, ep, run, cfg, out, [1, 2, 3, 4, 5], pace_ms=30)
        wait_for_line(log, "sample 100/", proc=h["supervisor"])
        os.killpg(h["agent3"].pid, signal.SIGKILL)
        wait_for_line(log, "agent 3 lost at sample", proc=h["supervisor"])
        wait_for_line(log, "sample 150/", proc=h["supervisor"])
        procs.spawn("agent3b", "agent", "--config", cfg, "--id", "3", *common_flags(ep, run))
        wait_for_line(log, "agent 3 rejoined at sample", proc=h["supervisor"])
        # finished, but a vehicle flew without its agent: exit 7, named in the verdict
        assert procs.wait("supervisor", 120) == 7, procs.log("supervisor")[-3000:]
        assert procs.wait("agent3b", 30) == 0
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    events = m["distributed"]["peer_events"]
    lost = rec.lost[:, 2]
    k_lost = int(np.argmax(lost))
    assert [e["event"] for e in events] == ["lost", "rejoined"]
    assert events[0]["sample"] - k_lost <= 1  # noticed within a sample
    assert lost.sum() >= 40 and m["faults"]["agents"]["3"]["rejoins"] == 1
    # what its sources sent it while it was gone (its first lost sample had its tick already):
    # its ancestors V0, V1, V2 always, the others while near it (5 at most)
    assert 3 * (int(lost.sum()) - 1) <= m["network"]["undeliverable"] <= 5 * int(lost.sum())
    # while lost, V3 flew out its last plan and then hovered
    speeds = np.linalg.norm(rec.u[k_lost + 15 : k_lost + int(lost.sum()), 3, :3], axis=1)
    assert np.all(speeds < 1e-9)
    agents = m["faults"]["agents"]
    assert 2 in agents["4"]["followed"] and agents["4"]["samples_in_mode"]["reparent"] > 0
    assert rec.followed[-1, 3] == 3 and rec.mode[-1, 3] == NOMINAL  # V4 follows V3 again
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}
    assert m["distributed"]["stop_reason"] == "done"
    verdict = m["distributed"]["verdict"]
    assert verdict["worst"] == "lost" and verdict["findings"]["lost"] == int(lost.sum()), verdict


def test_virtual_leader_lost_formation_holds(tmp_path: Path) -> None:
    """V0's process killed: V0 stops, V1 holds the last reference, the formation stays whole."""
    cfg = write_config(tmp_path, "paper")
    run, out = f"t-v0-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        h = spawn_flight(procs, ep, run, cfg, out, [1, 2, 3, 4, 5], pace_ms=10)
        wait_for_line(tmp_path / "supervisor.log", "sample 150/", proc=h["supervisor"])
        os.killpg(h["leader"].pid, signal.SIGKILL)
        assert procs.wait("supervisor", 120) == 7, procs.log("supervisor")[-3000:]
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    assert m["distributed"]["leader_lost_samples"] >= 100
    assert m["faults"]["agents"]["1"]["samples_in_mode"]["hold"] >= 90
    assert np.all(np.abs(rec.u[-20:, :, :3]) < 1e-2)  # everyone has come to rest
    for vid in ("2", "3", "4", "5"):
        assert m["final_error"][vid]["position_m"] < 0.5, m["final_error"]
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}


def test_sigterm_at_random_moments_leaves_verified_recordings(tmp_path: Path) -> None:
    """``ndmpc fly`` stopped by SIGTERM at seeded random moments, start-up included: every
    recording written passes ``rerun rrd verify`` and the metrics cover exactly the samples
    that ran. Two trials stop it at a moment after launch (often in start-up, however long
    that takes on the machine); three at a moment after its flight began (so that at least
    three recordings are written whatever the machine's load)."""
    cfg = write_config(tmp_path, "pair")
    rng = random.Random(5)
    written = 0
    for trial in range(5):
        out = tmp_path / f"out{trial}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--pace-ms", "5"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        if trial % 2:
            time.sleep(rng.uniform(0.5, 4.0))
        else:
            # the supervisor says "flying" once every process is up, as its first sample starts
            wait_for_line(out / "logs" / "supervisor.log", "flying", timeout=120, proc=proc)
            time.sleep(rng.uniform(0.05, 0.3))
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=60) in (0, 130)
        rrd = out / "flight.rrd"
        if not rrd.exists():  # stopped before the supervisor had recorded anything
            assert not (out / "metrics.json").exists()
            continue
        written += 1
        check = rrd_verify(rrd)
        assert check.returncode == 0, check.stdout + check.stderr
        m = json.loads((out / "metrics.json").read_text())
        rec = FlightRecord.load(out / "trajectories.npz")
        assert rec.steps == m["steps"] == m["distributed"]["samples_flown"]
        assert np.all(np.isfinite(rec.q)) and np.all(np.isfinite(rec.u))
    assert written >= 3
