"""Generated grid formations (``ndmpc make-scenario``): valid for any N, shallow trees."""

from __future__ import annotations

from pathlib import Path

import pytest

from ndmpc.cli import main
from ndmpc.config import load_scenario, parse_scenario
from ndmpc.scenarios import grid_scenario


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
