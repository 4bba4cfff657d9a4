"""The world over the bus (SPEC 9, 10, 11): a moving obstacle's measured state sent by the
supervisor on its own key under the spatial cells, heard by the agents through the emulated
network's delay; localisation noise in the ticks and the filter's drift on the wire; the flown
prediction's plans (motions, their commands beside) and margins through a disturbed obstacle
world. The distributed flight equals the single-process one to 1e-9."""

from __future__ import annotations

import copy
import re
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

import ndmpc
from ndmpc.config import parse_scenario
from ndmpc.scenarios import world_family, world_scenarios


@pytest.mark.parametrize(
    ("name", "steps"), [("crossing_obstacle", 120), ("windy", 60), ("crossers-all-tau2-loss10", 110)]
)
def test_fly_equals_simulate_in_the_world(name: str, steps: int, tmp_path: Path) -> None:
    data = copy.deepcopy({**world_scenarios(), **world_family()}[name])
    data["steps"] = steps
    sc = parse_scenario(data)
    flown = ndmpc.fly(sc, out=tmp_path / name)
    assert flown.exit_code == 0
    reference = ndmpc.simulate(sc)
    np.testing.assert_allclose(flown.q, reference.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(flown.u, reference.u, rtol=0, atol=1e-9)
    if name.startswith("crossers"):  # lag, wind, gusts, noise, delay and loss: the margins too
        np.testing.assert_allclose(flown.record.margin_m, reference.record.margin_m, rtol=0, atol=1e-9)
        assert reference.metrics["plant"]["margins"]["margin_m"]["max"] > 0.5
        assert int(np.max(reference.record.obstacles)) >= 1
        seen = {"/world/obstacles/moving/spheres", "/plant/wind/x"}
    elif name == "crossing_obstacle":
        # the obstacle came within reach, and was avoided from what the network delivered
        assert int(np.max(reference.record.obstacles)) >= 1
        assert flown.metrics["min_obstacle_clearance_m"] == pytest.approx(
            reference.metrics["min_obstacle_clearance_m"], abs=1e-9
        )
        seen = {"/world/obstacles/moving/spheres", "/safety/obstacle_clearance/V1"}
    else:
        assert flown.metrics["plant"]["localisation_rms_m"] > 0.05
        seen = {"/plant/wind/x", "/plant/localisation_m/V1", "/world/measured", "/world/wind"}
    schema = str(RrdReader(str(tmp_path / name / "flight.rrd")).store().schema())
    assert seen <= set(re.findall(r"Entity path: (\S+)", schema))
    assert flown.metrics["recording"]["errors"] == 0
