"""The figures at any size: the paper's panels for a handful of followers, bands beyond, a
readable PNG either way and no layout warning from matplotlib."""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from ndmpc.config import parse_scenario
from ndmpc.output.plots import PANELS_UP_TO, depths, figure3, figure4
from ndmpc.output.record import FlightRecord
from ndmpc.scenarios import grid_scenario

from .helpers import make_scenario


def record_of(scenario, steps: int = 30) -> FlightRecord:
    """A record whose vehicles drift from their starts (no flight needed to draw one)."""
    rec = FlightRecord.empty(scenario)
    starts = np.array([scenario.leader.start] + [v.start for v in scenario.vehicles], dtype=float)
    drift = np.random.default_rng(0).normal(size=starts.shape) * [0.1, 0.1, 0.01, 0.001]
    rec.q[:] = starts[None] + np.arange(rec.q.shape[0])[:, None, None] * drift[None]
    return rec.truncated(steps)


@pytest.mark.parametrize("n", [5, 100])
def test_fig4_stays_readable_at_any_size(tmp_path: Path, n: int) -> None:
    sc = make_scenario("paper") if n == 5 else parse_scenario(grid_scenario(n, steps=30))
    rec = record_of(sc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "Tight layout not applied" among them
        figure4(rec, tmp_path / "fig4.png")
        figure3(rec, tmp_path / "fig3.png")
    height, width = matplotlib.image.imread(tmp_path / "fig4.png").shape[:2]
    assert width <= 2000 and height <= 1200, (width, height)  # was 33,110 x 990 at N = 100
    assert (n > PANELS_UP_TO) == (width == 1430)  # the banded summary is 13 x 8 in at 110 dpi


def test_depths_follow_the_leader_tree() -> None:
    sc = parse_scenario(grid_scenario(12, steps=10))
    d = depths(record_of(sc, steps=5))
    leader = {v.id: v.leader for v in sc.vehicles}
    for vid, depth in zip(sc.ids, d, strict=True):
        expect, v = 0, vid
        while v != 0:
            v, expect = leader[v], expect + 1
        assert depth == expect
    assert d.min() == 1 and d.max() >= 2
