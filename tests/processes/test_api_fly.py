"""``ndmpc.fly`` from Python: the distributed flight (a router, V0, an agent process per
vehicle, the supervisor) started and awaited from a script, its result the same flight as
``ndmpc.simulate``'s."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import ndmpc

from ..helpers import make_scenario


def test_fly_from_python_returns_the_simulated_flight(tmp_path: Path) -> None:
    sc = make_scenario("pair")
    flown = ndmpc.fly(sc, out=tmp_path / "pair", record=False)
    assert flown.exit_code == 0 and flown.out == tmp_path / "pair"
    assert flown.metrics["distributed"]["samples_flown"] == sc.steps
    reference = ndmpc.simulate(sc)
    np.testing.assert_allclose(flown.q, reference.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(flown.u, reference.u, rtol=0, atol=1e-9)
    assert (tmp_path / "pair" / "scenario.yaml").exists()  # what every process loaded
    again = ndmpc.FlightResult.from_folder(tmp_path / "pair")
    np.testing.assert_array_equal(again.q, flown.q)
    # without out: a temporary folder, removed once read
    kept = ndmpc.fly("solo", record=False)
    assert kept.out is None and kept.exit_code == 0 and kept.q.shape[0] == make_scenario("solo").steps + 1
