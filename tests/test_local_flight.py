"""Whole single-process flights (:mod:`ndmpc.flight.local`): the paper's case study, one nobody
tuned for, the paper over a faulty network; determinism and interruption."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ndmpc.cli import main
from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate
from ndmpc.output.metrics import compute_metrics
from ndmpc.output.record import FlightRecord

from .helpers import CONFIGS, make_scenario


def fly(name: str, out: Path, *extra: str) -> dict:
    assert main(["simulate", str(CONFIGS / f"{name}.yaml"), "--out", str(out), "--quiet", *extra]) == 0
    return json.loads((out / "metrics.json").read_text())


def common_checks(m: dict) -> None:
    assert m["violations"] == {"box": 0, "rate": 0}
    assert m["min_separation_m"] >= 0.75
    assert m["solver"]["failures"] < 0.01 * m["solver"]["solves"]


@pytest.mark.slow
def test_paper_scenario(tmp_path: Path) -> None:
    m = fly("paper", tmp_path)
    common_checks(m)
    assert m["steps"] == 350 and m["vehicles"] == 5
    assert m["leader_heading_change_deg"] >= 90
    for vid, e in m["final_error"].items():
        assert e["position_m"] <= 0.3 and e["yaw_rad"] <= 0.3, (vid, e)
    for name in ("fig3.png", "fig4.png", "trajectories.npz"):
        assert (tmp_path / name).stat().st_size > 1000
    rec = FlightRecord.load(tmp_path / "trajectories.npz")
    assert rec.q.shape == (351, 6, 4) and rec.plans.shape == (350, 6, 3, 4)
    with np.load(tmp_path / "trajectories.npz") as z:
        assert z["d"].shape == (351, 5, 4)


# The paper's flight with the paper's formulation, as this project has reproduced it since the
# fast path (README "Results"): the robust default must leave it untouched, bit for bit.
PAPER_FIGURES = {
    "min_separation_m": 12.0631255270163,
    "final_position_m": {
        "1": 0.0015397499299843755,
        "2": 0.02245716103676189,
        "3": 0.13113151886276855,
        "4": 0.1700101643472404,
        "5": 0.16987842577981235,
    },
    "final_yaw_rad": {
        "1": 0.00011535343689583755,
        "2": 0.03753186263750585,
        "3": 0.08830985060586061,
        "4": 0.13376052179237208,
        "5": 0.24012408377560668,
    },
}


def test_the_paper_flight_reproduces_its_figures_in_paper_mode() -> None:
    sc = make_scenario("paper")
    assert sc.options.formulation == "paper"  # set explicitly in configs/paper.yaml
    m = compute_metrics(simulate(sc), sc, wall_s=0)
    assert m["min_separation_m"] == pytest.approx(PAPER_FIGURES["min_separation_m"], rel=1e-9)
    for vid, e in m["final_error"].items():
        assert e["position_m"] == pytest.approx(PAPER_FIGURES["final_position_m"][vid], rel=1e-6, abs=1e-9), vid
        assert e["yaw_rad"] == pytest.approx(PAPER_FIGURES["final_yaw_rad"][vid], rel=1e-6, abs=1e-9), vid
    assert m["solver"]["failures"] == 0 and m["robust"]["formulation"] == "paper"


@pytest.mark.slow
def test_paper_scenario_leader_effort(tmp_path: Path) -> None:
    sc = make_scenario(options__effort_reference="leader")
    cfg = tmp_path / "leader.yaml"
    cfg.write_text(json.dumps(sc.model_dump(by_alias=True)))  # JSON is YAML
    assert main(["simulate", str(cfg), "--out", str(tmp_path), "--quiet"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    common_checks(m)
    for vid, e in m["final_error"].items():
        assert e["position_m"] <= 0.15 and e["yaw_rad"] <= 0.15, (vid, e)


@pytest.mark.slow
def test_untuned_tree_of_seven(tmp_path: Path) -> None:
    m = fly("tree7", tmp_path)
    common_checks(m)
    assert m["vehicles"] == 7
    for vid, e in m["final_error"].items():
        assert e["position_m"] < max(0.1, e["initial_position_m"] / 10), (vid, e)


def test_same_config_same_trajectories() -> None:
    sc = make_scenario(steps=25)
    a, b = simulate(sc), simulate(sc)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.plans, b.plans)


def test_interrupted_flight_keeps_what_ran() -> None:
    sc = make_scenario(steps=30)
    calls = iter(range(100))
    rec = simulate(sc, should_stop=lambda: next(calls) >= 12)
    assert rec.steps == 12 and rec.q.shape[0] == 13
    assert np.all(np.isfinite(rec.q)) and np.all(np.isfinite(rec.u))


@pytest.mark.slow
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
