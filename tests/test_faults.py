"""Faults: the emulated network per link, the agents' fault-tolerant policy, and vehicle faults
with real processes (an agent killed and restarted, the virtual leader lost, a link cut,
SIGTERM at random moments)."""

from __future__ import annotations

import itertools
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from ndmpc.config import ConfigError, load_scenario, parse_scenario
from ndmpc.control.information import Broadcast
from ndmpc.control.policy import (
    HOLD,
    NOMINAL,
    PREDICT,
    REPARENT,
    FaultPolicy,
    compose_offsets,
    predict_aged,
    predict_aged_many,
)
from ndmpc.model import displacement, rotate_body_to_earth, step
from ndmpc.record import FlightRecord, compute_metrics
from ndmpc.simulate import simulate
from ndmpc.supervisor.network import Network

from .conftest import CONFIGS, make_scenario, scenario_dict
from .procs import common_flags, processes, router, rrd_verify
from .test_distributed import assert_same_flight, wait_for_line


def bcast(vid: int, k: int) -> Broadcast:
    return Broadcast(vid, k, np.zeros(4), np.zeros((3, 4)))


def deliveries(net: Network, steps: int, senders: list[int]) -> dict[tuple[int, int], list[tuple[int, int]]]:
    """(sender, receiver) -> (stamp, delay) of every copy delivered, each sender sending one
    broadcast a sample for ``steps`` samples."""
    got: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for k in range(steps + 60):
        if k < steps:
            net.send(k, [bcast(v, k) for v in senders])
        for r, msgs in net.due(k).items():
            for m in msgs:
                got.setdefault((m.vehicle, r), []).append((m.k, k - m.k))
    return got


# -- the network ------------------------------------------------------------------------------
def test_network_delays_jitter_and_loss_per_link_are_seeded() -> None:
    faulty = {"tau": 3, "jitter": 2, "loss": 0.2}
    a = deliveries(Network(make_scenario("paper", network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    assert a == deliveries(Network(make_scenario("paper", network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    assert a != deliveries(Network(make_scenario("paper", seed=1, network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    for link, got in a.items():
        assert {d for _, d in got} == {3, 4, 5}, link
        # 2000 Bernoulli(0.8) deliveries: 1600 within 4.5 sigma
        assert abs(len(got) - 1600) < 4.5 * np.sqrt(2000 * 0.2 * 0.8), (link, len(got))
    assert a[(1, 2)] != a[(1, 3)]  # links are independent


def test_paper_network_is_exactly_tau() -> None:
    got = deliveries(Network(make_scenario("paper", network={"tau": 2})), 50, [0, 1, 2, 3, 4, 5])
    assert all(g == [(k, 2) for k in range(50)] for g in got.values())
    # every agent hears its ancestors up to V0 and every other vehicle; V0 hears no one
    assert {r for (_, r) in got} == {1, 2, 3, 4, 5} and (0, 5) in got and (5, 1) in got


def test_cuts_overrides_duplicates_reorder_and_bursts() -> None:
    sc = make_scenario("paper", network={
        "tau": 1,
        "links": [{"sender": 1, "receiver": 2, "duplicate": 1.0},
                  {"sender": 2, "receiver": "*", "reorder": 1.0},
                  {"sender": 4, "receiver": 5, "burst_enter": 0.1, "burst_leave": 0.2}],
        "cuts": [{"from_step": 10, "to_step": 30, "vehicles": [3]}],
    })
    net = Network(sc)
    got = deliveries(net, 400, [1, 2, 3, 4])
    every = list(range(400))
    assert [s for s, _ in got[(1, 2)]] == sorted(every * 2)  # every message twice
    uncut = [k for k in every if not 10 <= k < 30]
    assert [s for s, _ in got[(1, 3)]] == uncut and [s for s, _ in got[(3, 1)]] == uncut  # 3 cut off both ways
    assert got[(1, 4)] == [(k, 1) for k in every]  # other links untouched
    for r in (1, 4, 5):  # from 2 every message is held jitter + 2 more samples: it keeps tau = 1
        assert got[(2, r)] == [(k, 3) for k in every]
    # burst losses come in runs (mean length 1 / burst_leave = 5), unlike Bernoulli losses
    delivered = {s for s, _ in got[(4, 5)]}
    lost = [k for k in every if k not in delivered]
    runs = [len(list(g)) for _, g in itertools.groupby(enumerate(lost), key=lambda t: t[1] - t[0])]
    assert 60 < len(lost) < 220 and np.mean(runs) > 2.5, (len(lost), runs)
    # 20 samples without 3's 4 out-links and the 3 in-links that carry traffic here
    assert net.report()["cut"] == 20 * (4 + 3)
    # the array form of the cut schedule is its definition, link by link (a link cut too)
    net.cuts.append((50, 60, set(), {(2, 4)}))
    for k in (5, 10, 29, 30, 55):
        for sender, links in net.by_sender.items():
            expected = [net.is_cut(k, *net.links[n]) for n in links]
            assert net._cut_mask(k, sender, links).tolist() == expected


def test_network_config_errors_name_the_key() -> None:
    for bad, text in [({"loss": 1.0}, "loss must be < 1"),
                      ({"links": [{"sender": 9, "receiver": 1}]}, "network.links.0.sender: no vehicle 9"),
                      ({"cuts": [{"from_step": 5, "to_step": 5, "vehicles": [1]}]}, "to_step must be after"),
                      ({"cuts": [{"from_step": 5, "to_step": 9}]}, "name the vehicles or the links"),
                      ({"jitter": -1}, "network.jitter")]:
        data = scenario_dict("paper")
        data["network"] = {"tau": 1, **bad}
        with pytest.raises(ConfigError, match=text):
            parse_scenario(data)
    data = scenario_dict("paper")
    data["faults"] = {"fresh_age": 5, "hold_age": 3}
    with pytest.raises(ConfigError, match="fresh_age <= hold_age"):
        parse_scenario(data)


# -- the policy -------------------------------------------------------------------------------
def test_composed_offsets_are_exact() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_l = rng.normal(size=4) * [20, 20, 5, 2]
        d_lj, d_ji = rng.normal(size=4) * [15, 15, 3, 1], rng.normal(size=4) * [15, 15, 3, 1]
        # place j at d_lj behind l, then i at d_ji behind j, by (16)
        psi_j = q_l[3] - d_lj[3]
        q_j = np.r_[q_l[:3] - rotate_body_to_earth(psi_j, d_lj)[:3], psi_j]
        psi_i = psi_j - d_ji[3]
        q_i = np.r_[q_j[:3] - rotate_body_to_earth(psi_i, d_ji)[:3], psi_i]
        np.testing.assert_allclose(displacement(q_j, q_i), d_ji, atol=1e-9)
        np.testing.assert_allclose(displacement(q_l, q_i), compose_offsets(d_ji, d_lj), atol=1e-9)


def test_policy_modes_by_age_and_reparenting() -> None:
    sc = make_scenario("paper")  # tau 1: fresh 1, hold 4, reparent 7
    assert sc.fault_ages == (1, 4, 7)
    pol = FaultPolicy(sc, 4)  # V4 follows V3 follows V2 follows V1 follows V0
    news = {v: bcast(v, 99) for v in (0, 1, 2, 3, 5)}
    assert pol.choose(100, news).mode == NOMINAL
    news[3] = bcast(3, 97)
    assert pol.choose(100, news).mode == PREDICT
    news[3] = bcast(3, 94)
    assert pol.choose(100, news).mode == HOLD
    news[3] = bcast(3, 92)
    c = pol.choose(100, news)
    assert (c.mode, c.leader, c.age) == (REPARENT, 2, 8)
    np.testing.assert_allclose(c.d_des, compose_offsets(sc.vehicle(4).offset, sc.vehicle(3).offset))
    news[2] = bcast(2, 80)  # V2 stale too: the next ancestor with fresh data
    assert pol.choose(100, news).leader == 1
    news[3] = bcast(3, 99)  # fresh again: back at once
    assert (pol.choose(100, news).mode, pol.choose(100, news).leader) == (NOMINAL, 3)
    assert FaultPolicy(sc, 1).choose(100, {0: bcast(0, 50)}).mode == HOLD  # no one above V0
    no_reparent = FaultPolicy(make_scenario("paper", faults={"reparent": False}), 4)
    assert no_reparent.choose(100, {**news, 3: bcast(3, 50)}).mode == HOLD


def test_stale_data_means_a_stopped_vehicle() -> None:
    plan = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    msg = Broadcast(1, 10, np.zeros(4), plan)
    q, future = predict_aged(msg, 13, 3, hold_age=4)  # within hold_age: SPEC 4's prediction
    np.testing.assert_allclose(q[:2], [3.0, 0.0])
    np.testing.assert_allclose(future, plan)
    q, future = predict_aged(msg, 30, 3, hold_age=4)  # stopped where it was at stamp + 4
    np.testing.assert_allclose(q, step(step(step(step(np.zeros(4), plan[0]), plan[1]), plan[2]), plan[2]))
    assert not future.any()


def test_predictions_of_many_vehicles_at_once_equal_one_by_one() -> None:
    rng = np.random.default_rng(3)
    msgs = [Broadcast(v, int(rng.integers(0, 12)), rng.normal(size=4), rng.normal(size=(3, 4)) * 0.3)
            for v in range(1, 9)]
    for k, hold_age in ((12, 4), (15, 2), (11, 20)):
        q, future = predict_aged_many(msgs, k, 4, hold_age)
        for n, msg in enumerate(msgs):
            q1, future1 = predict_aged(msg, k, 4, hold_age)
            np.testing.assert_allclose(q[n], q1, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(future[n], future1)
    with pytest.raises(ValueError, match="stamped 11, after k = 10"):
        predict_aged_many(msgs, 10, 3, 4)


# -- flights ----------------------------------------------------------------------------------
def test_paper_over_a_faulty_network_is_safe_and_converges() -> None:
    """configs/faults.yaml (tau 3, jitter 2, 20 % loss): no collision, no violation, every
    follower ends far closer to its place than it started, and the mode switches are counted."""
    sc = load_scenario(CONFIGS / "faults.yaml")
    net: dict = {}
    rec = simulate(sc, network=net)
    m = compute_metrics(rec, sc, wall_s=0)
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}
    for vid, e in m["final_error"].items():
        assert e["position_m"] < 0.4 * e["initial_position_m"], (vid, e)
    assert m["faults"]["switches"] > 0 and m["faults"]["samples_in_mode"]["predict"] > 0
    assert 0.17 < net["lost"] / net["sent"] < 0.23 and net["delivered"] <= net["sent"] - net["lost"]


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
    handles["supervisor"] = procs.spawn("supervisor", "supervisor", "--config", cfg, "--out", str(out), *flags,
                                        "--pace-ms", str(pace_ms))
    return handles


def test_link_cut_flies_through_and_equals_simulate(tmp_path: Path) -> None:
    """V3 cut off from everyone for 20 samples: V3 holds, V4 re-parents to V2 and back; the
    distributed flight is the single-process flight bit for bit."""
    cfg = write_config(tmp_path, "paper", network={"tau": 1, "cuts": [{"from_step": 100, "to_step": 120,
                                                                         "vehicles": [3]}]})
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
    same agent started again rejoins and V4 follows it again."""
    cfg = write_config(tmp_path, "paper")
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
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
        assert procs.wait("agent3b", 30) == 0
    m = json.loads((out / "metrics.json").read_text())
    rec = FlightRecord.load(out / "trajectories.npz")
    events = m["distributed"]["peer_events"]
    lost = rec.lost[:, 2]
    k_lost = int(np.argmax(lost))
    assert [e["event"] for e in events] == ["lost", "rejoined"]
    assert events[0]["sample"] - k_lost <= 1  # noticed within a sample
    assert lost.sum() >= 40 and m["faults"]["agents"]["3"]["rejoins"] == 1
    # what its 5 sources sent it while it was gone (its first lost sample had its tick already)
    assert m["network"]["undeliverable"] >= 5 * (int(lost.sum()) - 1)
    # while lost, V3 flew out its last plan and then hovered
    speeds = np.linalg.norm(rec.u[k_lost + 15 : k_lost + int(lost.sum()), 3, :3], axis=1)
    assert np.all(speeds < 1e-9)
    agents = m["faults"]["agents"]
    assert 2 in agents["4"]["followed"] and agents["4"]["samples_in_mode"]["reparent"] > 0
    assert rec.followed[-1, 3] == 3 and rec.mode[-1, 3] == NOMINAL  # V4 follows V3 again
    assert m["min_separation_m"] >= 0.75 and m["violations"] == {"box": 0, "rate": 0}
    assert m["distributed"]["stop_reason"] == "done"


def test_virtual_leader_lost_formation_holds(tmp_path: Path) -> None:
    """V0's process killed: V0 stops, V1 holds the last reference, the formation stays whole."""
    cfg = write_config(tmp_path, "paper")
    run, out = f"t-v0-{os.getpid()}", tmp_path / "out"
    with router() as ep, processes(tmp_path) as procs:
        h = spawn_flight(procs, ep, run, cfg, out, [1, 2, 3, 4, 5], pace_ms=10)
        wait_for_line(tmp_path / "supervisor.log", "sample 150/", proc=h["supervisor"])
        os.killpg(h["leader"].pid, signal.SIGKILL)
        assert procs.wait("supervisor", 120) == 0, procs.log("supervisor")[-3000:]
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
    that ran."""
    cfg = write_config(tmp_path, "pair")
    rng = random.Random(5)
    written = 0
    for trial in range(5):
        out = tmp_path / f"out{trial}"
        proc = subprocess.Popen([sys.executable, "-m", "ndmpc", "fly", cfg, "--out", str(out), "--pace-ms", "5"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(rng.uniform(0.5, 4.0))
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


def test_records_from_before_the_fault_arrays_still_load(tmp_path: Path) -> None:
    rec = simulate(make_scenario("paper", steps=4))
    rec.save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz") as z:
        old = {k: z[k] for k in z.files if k not in ("mode", "followed", "leader_age", "lost")}
    np.savez(tmp_path / "old.npz", **old)
    back = FlightRecord.load(tmp_path / "old.npz")
    np.testing.assert_array_equal(back.q, rec.q)
    assert (back.mode == -1).all() and not back.lost.any() and back.followed[0].tolist() == [0, 1, 2, 3, 4]
    del old["q"]
    np.savez(tmp_path / "bad.npz", **old)
    with pytest.raises(ValueError, match="not a flight record"):
        FlightRecord.load(tmp_path / "bad.npz")
