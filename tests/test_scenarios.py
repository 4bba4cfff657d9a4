"""Generated scenarios (``ndmpc make-scenario``): grid formations valid for any N, shallow
trees; worlds laid along V0's path and never on it (a forest, a wall with a gap, a corridor,
crossers), in any formation, with the world family's disturbances."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ndmpc.cli import main
from ndmpc.config import load_scenario, parse_scenario
from ndmpc.model.obstacles import path_positions, surface_gap
from ndmpc.scenarios import DISTURBANCES, WORLDS, generated, grid_scenario, leader_path, world_family
from ndmpc.scenarios.worlds import obstacle_worlds


def depth(sc, vid: int) -> int:
    d = 0
    while vid != 0:
        vid = sc.vehicle(vid).leader
        d += 1
    return d


@pytest.mark.parametrize("n", [1, 2, 5, 7, 20, 50, 100])
def test_grid_is_a_valid_shallow_tree(n: int) -> None:
    sc = parse_scenario(grid_scenario(n, seed=3))  # refuses cycles, missing leaders, close starts
    assert len(sc.vehicles) == n and sc.ids == list(range(1, n + 1))
    assert max(depth(sc, v) for v in sc.ids) <= min(n, 4)


def test_make_scenario_cli_writes_a_loadable_file(tmp_path: Path) -> None:
    out = tmp_path / "g12.yaml"
    assert main(["make-scenario", "12", "--out", str(out), "--steps", "40", "--seed", "5"]) == 0
    sc = load_scenario(out)
    assert sc.steps == 40 and len(sc.vehicles) == 12 and sc.seed == 5
    assert grid_scenario(12, steps=40, seed=5) == grid_scenario(12, steps=40, seed=5)  # seeded


@pytest.mark.parametrize("world", WORLDS)
@pytest.mark.parametrize(("n", "formation"), [(5, "v"), (25, "grid")])
def test_a_generated_world_keeps_v0s_path_clear_and_lies_across_it(world: str, n: int, formation: str) -> None:
    """Static obstacles stay farther than d_safe from V0's reference path at every sample (its
    path is the scenario's to keep clear, SPEC 9); the wall and the corridor close the
    formation's band except for their gap, centred on the path; every crosser reaches V0's
    path where V0 is (within its radius) at a sample of the flight's middle."""
    sc = parse_scenario(generated(n, formation=formation, steps=300, world=world, plant="all"))
    assert sc.flown and sc.plant.velocity_lag_s == DISTURBANCES["all"]["velocity_lag_s"]
    path = leader_path(sc.model_dump(by_alias=True))
    v0 = np.column_stack([path[:, :2], np.full(len(path), sc.leader.start[2])])
    for ob in sc.obstacles:
        if ob.moving:
            track = path_positions(ob, np.arange(len(path)))[:, :2]
            assert np.min(np.hypot(*(track - path[:, :2]).T)) <= ob.radius_m
        else:
            assert np.min(surface_gap(ob, v0)) > sc.safety.d_safe_m
    if world in ("wall", "corridor"):
        widths = {"wall": 8.0, "corridor": 10.0}
        ends = [e for ob in sc.obstacles[:2] for e in ob.ends]
        span = max(abs(e[1]) for e in ends)  # V0 flies along +x: the wall spans y
        starts = max(abs(v.start[1]) for v in sc.vehicles)
        assert span >= starts + 20.0 - 1e-3 and min(abs(e[1]) for e in ends) == pytest.approx(widths[world] / 2)
    if world == "corridor":  # walls along V0's path to each side, 60 m long, the gap's width apart
        sides = sc.obstacles[2:]
        assert sum(math.dist(*ob.ends) for ob in sides) == pytest.approx(2 * 60.0, rel=0.02)
        for ob in sides:
            assert np.min(surface_gap(ob, v0)) == pytest.approx(5.0 - 0.5, abs=0.1)  # chords where V0 turns


def test_the_world_family_is_every_world_in_every_disturbance_and_network() -> None:
    family = world_family()
    assert len(family) == len(obstacle_worlds()) * (len(DISTURBANCES) + 2)
    assert {"pillars-lag", "wall_gap-all-tau2-loss10", "crossers-all-tau3"} <= set(family)
    sc = parse_scenario(family["wall_gap-all-tau2-loss10"])
    assert sc.network.tau == 2 and sc.network.loss == 0.1 and sc.plant.active and sc.flown


def test_make_scenario_writes_a_world_and_refuses_what_cannot_be(tmp_path: Path, capsys) -> None:
    out = tmp_path / "v.yaml"
    assert (
        main(["make-scenario", "5", "--formation", "v", "--world", "corridor", "--plant", "all", "--out", str(out)])
        == 0
    )
    sc = load_scenario(out)
    assert len(sc.obstacles) == 4 and sc.plant.wind.gust_mps > 0 and sc.name == "v5-corridor-all"
    assert main(["make-scenario", "4", "--formation", "v", "--out", str(tmp_path / "x.yaml")]) == 2
    assert "the paper's V has 5 vehicles, not 4" in capsys.readouterr().err
