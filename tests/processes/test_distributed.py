"""The distributed flight with real OS processes, a real Zenoh router and real recordings:
every distributed run must equal the single-process reference."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from ndmpc.bus.auth import HMAC_TAG
from ndmpc.bus.dataplane import Hearing
from ndmpc.bus.endpoint import CPU_PARTS, serve
from ndmpc.bus.session import free_tcp_port, open_session
from ndmpc.config import load_scenario
from ndmpc.flight.leader_process import leader_step
from ndmpc.flight.local import simulate
from ndmpc.flight.supervisor import Supervisor
from ndmpc.output.record import FlightRecord

from ..helpers import CONFIGS, ROOT, assert_same_flight, make_scenario, require_program
from .procs import (
    TEST_KEYS,
    common_flags,
    fly,
    leftover,
    pair_config,
    processes,
    router,
    rrd_verify,
    session_options,
    spawn_pair_flight,
    wait_for_line,
)

SOLO = CONFIGS / "solo.yaml"


def test_agent_against_leader(tmp_path: Path) -> None:
    """Two processes, ``ndmpc leader`` and ``ndmpc agent``, clocked by a supervisor in the test."""
    sc = make_scenario("solo")
    run = f"t-al-{os.getpid()}"
    with router() as ep, processes(tmp_path) as procs:
        procs.spawn("leader", "leader", "--config", str(SOLO), *common_flags(ep, run))
        procs.spawn("agent", "agent", "--config", str(SOLO), "--id", "1", *common_flags(ep, run))
        with open_session(session_options(ep)) as session:
            sup = Supervisor(sc, session, run, auth=TEST_KEYS)
            sup.open(startup_timeout_s=60)
            assert sup.fly() == sc.steps
            sup.close("done")
        assert procs.wait("agent", 30) == 0 and procs.wait("leader", 30) == 0
        assert '"samples": 60' in procs.log("agent")
    assert sup.stats.bad_messages == 0 and sup.stats.late_messages == 0
    assert_same_flight(sup.record, simulate(sc))


def test_supervisor_and_agent(tmp_path: Path) -> None:
    """Two processes, ``ndmpc supervisor`` and ``ndmpc agent``; V0 is served from the test."""
    sc = make_scenario("solo")
    run = f"t-sa-{os.getpid()}"
    out = tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        procs.spawn("supervisor", "supervisor", "--config", str(SOLO), "--out", str(out), *common_flags(ep, run))
        procs.spawn("agent", "agent", "--config", str(SOLO), "--id", "1", *common_flags(ep, run))
        with open_session(session_options(ep)) as session:
            leader = threading.Thread(
                target=serve,
                kwargs=dict(
                    session=session,
                    run=run,
                    vid=0,
                    role="leader",
                    hearing=Hearing.of(sc, 0),
                    step=leader_step(sc),
                    idle_timeout_s=60,
                    auth=TEST_KEYS,
                ),
            )
            leader.start()
            assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")
            leader.join(timeout=30)
            assert not leader.is_alive()
        assert procs.wait("agent", 30) == 0
    assert_same_flight(FlightRecord.load(out / "trajectories.npz"), simulate(sc))
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 60 and m["distributed"]["stop_reason"] == "done"
    assert m["distributed"]["bad_messages"] == 0
    check = rrd_verify(out / "flight.rrd")
    assert check.returncode == 0, check.stdout + check.stderr
    schema = str(RrdReader(str(out / "flight.rrd")).store().schema())
    for entity in (
        "/world/vehicles",
        "/world/headings",
        "/world/trails/V1",
        "/world/links",
        "/world/plans/V1",
        "/world/reference",
        "/displacement/x/V1",
        "/displacement/psi/V1_desired",
        "/solver/solve_ms/V1",
        "/network/message_age/V1",
        "/modes/fault/V1",
        "/summary",
    ):
        assert f"Entity path: {entity}\n" in schema, entity
    assert "timeline:step" in schema and "timeline:time" in schema
    replay_serves_web_viewer(out / "flight.rrd", tmp_path)


def replay_serves_web_viewer(rrd: Path, tmp_path: Path) -> None:
    """``ndmpc replay --web``: the port it names redirects to the viewer's URL that loads the
    recording (its gRPC server named in ``?url=``), the viewer page is there, everything is on
    127.0.0.1 only, and SIGTERM ends it together with its viewer."""
    port, grpc = free_tcp_port(), free_tcp_port()
    with processes(tmp_path) as procs:
        replay = procs.spawn(
            "replay", "replay", str(rrd), "--web", "--port", str(port), "--grpc-port", str(grpc), "--no-browser"
        )
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as page:
                    assert page.status == 200 and b"<html" in page.read().lower()
                    url = page.geturl()  # where the redirect led
                    break
            except (urllib.error.URLError, ConnectionError):
                assert time.monotonic() < deadline, procs.log("replay")
                time.sleep(0.2)
        assert f"?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in url, url
        assert url in procs.log("replay")  # printed for the user
        listening = subprocess.run([require_program("ss"), "-Hltn"], capture_output=True, text=True).stdout
        for line in listening.splitlines():
            if f":{port} " in line or f":{grpc} " in line:
                assert "127.0.0.1:" in line, line  # not 0.0.0.0
        viewer = [line for line in leftover(str(rrd)) if "rerun" in line and "-m ndmpc" not in line]
        assert viewer, "the viewer process was not found"
        replay.send_signal(signal.SIGTERM)  # to replay alone: it hands the signal to its viewer
        assert replay.wait(timeout=20) in (0, 128 + signal.SIGTERM)
        wait_gone = time.monotonic() + 10
        while [line for line in leftover(str(rrd)) if "rerun" in line] and time.monotonic() < wait_gone:
            time.sleep(0.2)
        assert not [line for line in leftover(str(rrd)) if "rerun" in line], "the viewer outlived replay"


def test_startup_names_who_never_appeared(tmp_path: Path) -> None:
    run = f"t-miss-{os.getpid()}"
    with router() as ep, processes(tmp_path) as procs:
        procs.spawn("leader", "leader", "--config", str(SOLO), *common_flags(ep, run))
        procs.spawn(
            "supervisor",
            "supervisor",
            "--config",
            str(SOLO),
            "--out",
            str(tmp_path / "o"),
            "--startup-timeout",
            "3",
            *common_flags(ep, run),
        )
        assert procs.wait("supervisor", 60) == 3
        log = procs.log("supervisor")
        assert "never appeared" in log and "agent 1" in log and "leader" not in log.split("never appeared")[1]


@pytest.mark.slow
def test_fly_paper_equals_simulate(tmp_path: Path) -> None:
    """``ndmpc fly`` (8 OS processes) gives the single-process trajectories, to 1e-9."""
    run = f"t-fly-{os.getpid()}"
    out = tmp_path / "fly"
    fly(CONFIGS / "paper.yaml", out, "--run-id", run)
    assert leftover(run) == []
    ref = simulate(make_scenario("paper"))
    rec = FlightRecord.load(out / "trajectories.npz")
    assert_same_flight(rec, ref)
    m = json.loads((out / "metrics.json").read_text())
    d = m["distributed"]
    assert d["samples_flown"] == 350 and d["processes"] == 8
    assert d["bad_messages"] == 0 and d["late_messages"] == 0 and m["solver"]["deadline_misses"] == 0
    # near its payload: the configuration and plan, plus the header, the session id and the two
    # tags of role keys (its own and the members')
    assert d["bytes_sent_per_vehicle_sample"] < 2 * d["payload_bytes_per_broadcast"] + 32 + 2 * HMAC_TAG
    check = rrd_verify(out / "flight.rrd")
    assert check.returncode == 0, check.stdout + check.stderr
    for name in ("fig3.png", "fig4.png"):
        assert (out / name).stat().st_size > 1000
    # fly wrote the problems' layouts before the agents started: an agent that never needed
    # the Ipopt rescue never imported CasADi (artefacts.py)
    reports = [json.loads(p.read_text().strip().splitlines()[-1]) for p in sorted((out / "logs").glob("agent_*.log"))]
    plain = [r for r in reports if r["rescues"] == 0 and r["failures"] == 0]
    assert len(reports) == 5 and plain, reports
    assert not any(r["casadi_loaded"] for r in plain), [(r["agent"], r["casadi_loaded"]) for r in reports]
    assert not any(r["rescue_preloaded"] for r in reports)  # the default deadline: lean until a rescue
    # where an agent's CPU went (benchmarks.flight): parts of its threads' CPU over the span
    # of cpu_s_flying (the states, the step and the send the main thread's), so never more
    # than their thread's; each part did some work
    for r in reports:
        parts = r["cpu_s_parts"]
        assert tuple(parts) == CPU_PARTS and all(v > 0 for v in parts.values()), parts
        assert parts["states"] + parts["step"] + parts["send"] <= r["cpu_s_main"], (parts, r["cpu_s_main"])
        assert parts["tick"] <= r["cpu_s_flying"] - r["cpu_s_main"], (parts, r["cpu_s_flying"], r["cpu_s_main"])


def test_fly_sigterm_ends_cleanly(tmp_path: Path) -> None:
    """SIGTERM on ``fly`` mid-flight: no orphans, a verified recording, metrics of what ran."""
    run = f"t-term-{os.getpid()}"
    out = tmp_path / "fly"
    proc = subprocess.Popen(
        [sys.executable, "-m", "ndmpc", "fly", str(CONFIGS / "paper.yaml"), "--out", str(out), "--run-id", run],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    rrd = out / "flight.rrd"
    wait_for_line(out / "logs" / "supervisor.log", "sample 50/", proc=proc)
    proc.send_signal(signal.SIGTERM)
    try:
        rc = proc.wait(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert rc == 130, proc.stdout.read().decode()
    assert leftover(run) == []
    m = json.loads((out / "metrics.json").read_text())
    flown = m["distributed"]["samples_flown"]
    assert 0 < flown < 350 and m["steps"] == flown
    assert m["distributed"]["stop_reason"] == "SIGTERM"
    rec = FlightRecord.load(out / "trajectories.npz")
    assert rec.q.shape[0] == flown + 1 and np.all(np.isfinite(rec.q))
    check = rrd_verify(rrd)
    assert check.returncode == 0, check.stdout + check.stderr


def test_agent_leaving_ends_the_flight_cleanly(tmp_path: Path) -> None:
    """With ``faults.on_agent_loss: end``, SIGTERM on one agent mid-flight: the supervisor
    notices (liveliness), ends the flight, finalises metrics and recording; everyone else exits."""
    cfg = pair_config(tmp_path, 5000, faults={"on_agent_loss": "end"})  # long enough to be cut mid-flight
    run = f"t-left-{os.getpid()}"
    out = tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        agent2 = spawn_pair_flight(procs, ep, run, cfg, out)
        wait_for_line(tmp_path / "supervisor.log", "sample 100/")
        os.killpg(agent2.pid, signal.SIGTERM)
        assert procs.wait("supervisor", 60) == 4, procs.log("supervisor")
        assert procs.wait("agent1", 30) == 0 and procs.wait("leader", 30) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["stop_reason"] == "agent 2 left"
    assert 100 <= m["distributed"]["samples_flown"] < 5000 and m["steps"] == m["distributed"]["samples_flown"]
    check = rrd_verify(out / "flight.rrd")
    assert check.returncode == 0, check.stdout + check.stderr


def test_deadline_misses_are_flown_through_and_counted(tmp_path: Path) -> None:
    """An agent frozen (SIGSTOP) for 1.5 s misses its deadlines: the supervisor applies
    the next element of its last plan and counts every miss; silent for longer than
    SILENCE_S (0.5 s: no beat, no state), it is lost, and rejoins when it speaks again
    (SIGCONT), having skipped the ticks it slept through; the flight goes on within the limits
    and ends with exit 7 (a vehicle flown without its agent, the worst of what it met)."""
    cfg = pair_config(tmp_path, 300, solver={"deadline_ms": 250})
    run = f"t-miss-{os.getpid()}"
    out = tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        # paced: the 200 samples after the freeze last 4 s, so the agent is back before the end
        # (unpaced, the flight without it raced to its end while it was still frozen)
        agent2 = spawn_pair_flight(procs, ep, run, cfg, out, "--pace-ms", "20")
        wait_for_line(tmp_path / "supervisor.log", "sample 100/")
        os.killpg(agent2.pid, signal.SIGSTOP)
        time.sleep(
            1.5
        )  # the fault being injected: 1.5 s without agent 2 (deadlines of 0.25 s: slack for a loaded machine)
        os.killpg(agent2.pid, signal.SIGCONT)
        assert procs.wait("supervisor", 120) == 7, procs.log("supervisor")
        assert procs.wait("agent2", 30) == 0
        agent2_log = json.loads(procs.log("agent2").strip().splitlines()[-1])
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    misses = rec.deadline_miss[:, 1]
    assert misses.sum() >= 1 and not rec.deadline_miss[:, 0].any()
    lost = rec.lost[:, 1]
    assert lost.any() and int(np.argmax(misses)) < int(np.argmax(lost)), "missed deadlines first, then lost"
    events = [(e["event"], e.get("detail", "")) for e in m["distributed"]["peer_events"]]
    assert [e for e, _ in events] == ["lost", "rejoined"] and "silent" in events[0][1], events
    found = m["distributed"]["verdict"]["findings"]
    assert found == {"forged": 0, "lost": int(lost.sum()), "deadline": int(misses.sum())}, found
    assert m["solver"]["deadline_misses"] == int(misses.sum())
    assert np.all(rec.fallback[misses, 1])
    # back from the freeze, what it was sent before it was lost is skipped, or its state arrives
    # late, or before its beat has pinned it again (refused: not pinned)
    stale = m["distributed"]["late_messages"] + m["distributed"]["bad_reasons"].get("state: not pinned", 0)
    assert agent2_log["skipped_ticks"] + stale >= 1, (agent2_log, m["distributed"]["bad_reasons"])
    assert m["violations"] == {"box": 0, "rate": 0} and m["min_separation_m"] >= 0.75
    assert m["distributed"]["samples_flown"] == 300


def test_fly_streams_progress_while_it_flies(tmp_path: Path) -> None:
    """Not on a terminal, ``fly`` prints the run id and the router's endpoint at once, then a
    line every ``--progress-every`` samples as they are flown (not at the end)."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ndmpc",
            "fly",
            "pair",
            "--out",
            str(tmp_path / "out"),
            "--pace-ms",
            "40",
            "--progress-every",
            "20",
            "--no-rerun",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        first = proc.stdout.readline()
        assert first.startswith("ndmpc fly: run pair-") and "router tcp/127.0.0.1:" in first, first
        seen = []
        for line in proc.stdout:
            if "ndmpc supervisor: sample " in line:
                seen.append((line.split("sample ")[1].strip(), proc.poll() is None))
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert [s for s, _ in seen] == ["20/80", "40/80", "60/80", "80/80"], seen
    assert all(running for _, running in seen[:3])  # printed while the flight was still going
    log = (tmp_path / "out" / "logs" / "supervisor.log").read_text()
    assert "sample 40/80" in log and "sample 41/80" not in log  # the log keeps the same lines


@pytest.mark.slow
def test_fly_equals_simulate_on_the_robust_default(tmp_path: Path) -> None:
    """A suite scenario in the robust formulation, with a dead agent whose vehicle hovers in the
    formation's path (its agent is never started): ``ndmpc fly`` gives the single-process
    flight's trajectories to 1e-9, the same robust counts, the dead vehicle lost throughout."""
    cfg = ROOT / "configs" / "suite" / "dead_agent.yaml"
    out = tmp_path / "fly"
    fly(cfg, out, "--no-rerun")
    sc = load_scenario(cfg)
    assert sc.robust and sc.faults.dead_agents == [6]
    ref = simulate(sc)
    rec = FlightRecord.load(out / "trajectories.npz")
    assert_same_flight(rec, ref)
    for name in ("relaxed", "recovery", "last_resort", "neighbours"):
        np.testing.assert_array_equal(getattr(rec, name), getattr(ref, name), err_msg=name)
    assert rec.lost[:, 5].all() and not rec.lost[:, :5].any()
    m = json.loads((out / "metrics.json").read_text())
    assert m["distributed"]["processes"] == 1 + 1 + 5 + 1  # router, V0, five live agents, the supervisor
