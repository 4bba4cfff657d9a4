"""The library a script or a notebook imports (:mod:`ndmpc.api`, exported from ``ndmpc``):
cheap to import, a scenario from a name, a file, a mapping or code, a flight's result with
named fields that agree with the record and the metrics, and its other forms."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import matplotlib
import numpy as np
import pytest

import ndmpc
from ndmpc.config import BUNDLED, ConfigError
from ndmpc.errors import UserError
from ndmpc.flight.local import simulate as simulate_record
from ndmpc.output.metrics import compute_metrics

from .helpers import make_scenario


def test_import_ndmpc_is_cheap_and_names_the_api() -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import ndmpc, sys; print(sorted(m for m in ('casadi', 'zenoh', "
            "'rerun', 'matplotlib', 'ndmpc.api') if m in sys.modules)); print(ndmpc.__version__)",
        ],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split("\n")
    assert out[0] == "[]" and out[1] == "0.1.0"  # nothing heavy until a name is used
    assert {"simulate", "fly", "load", "fly_suite", "sweep", "FlightResult", "Scenario"} <= set(dir(ndmpc))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = ndmpc.nope


def test_a_scenario_from_a_name_a_file_a_mapping_or_code(tmp_path: Path) -> None:
    by_name = ndmpc.load("pair")
    by_file = ndmpc.load(BUNDLED / "pair.yaml")
    by_map = ndmpc.load(by_name.model_dump(by_alias=True))
    assert by_name == by_file == by_map == ndmpc.load(by_name)
    tuned = ndmpc.load("pair", weights={"mu": 2.0}, network={"tau": 2})
    assert tuned.weights.mu == 2.0 and tuned.weights.rho == by_name.weights.rho  # merged, the rest kept
    assert tuned.network.tau == 2 and tuned.vehicles == by_name.vehicles
    with pytest.raises(ConfigError, match="mu"):
        ndmpc.load("pair", weights={"mu": -1.0})
    with pytest.raises(ConfigError, match=r"missing\.yaml: cannot read"):
        ndmpc.load(tmp_path / "missing.yaml")


def test_simulate_returns_named_fields_that_agree_with_the_record_and_the_metrics(tmp_path: Path) -> None:
    sc = make_scenario("pair")
    result = ndmpc.simulate(sc)
    ref = simulate_record(sc)
    np.testing.assert_array_equal(result.q, ref.q)  # the same flight as the reference loop
    K, n = sc.steps, len(sc.vehicles)
    assert result.q.shape == (K + 1, n + 1, 4) and result.u.shape == (K, n + 1, 4)
    assert result.ids == [0, *sc.ids] and result.t[-1] == pytest.approx(K * sc.sample_time_s)
    assert result.errors.shape == (K + 1, n, 4)
    metrics = compute_metrics(ref, sc, wall_s=0.0)
    assert set(result.final_error) == set(sc.ids)
    for vid, e in result.final_error.items():
        assert e["position_m"] == pytest.approx(metrics["final_error"][str(vid)]["position_m"], abs=1e-12)
        # the error at the end is the norm of the errors array there
        assert e["end_position_m"] == pytest.approx(
            np.linalg.norm(result.errors[-10:, sc.ids.index(vid), :3], axis=-1).max(), abs=1e-12
        )
    assert result.min_separation_m == pytest.approx(metrics["min_separation_m"])
    assert result.diagnostics["solve_ms"].shape == (K, n) and "leader_age" in result.diagnostics
    assert "pair" in repr(result) and result.out is None
    df = result.to_pandas()
    assert len(df) == (K + 1) * (n + 1) and list(df.columns[:4]) == ["sample", "time_s", "vehicle", "x"]
    assert df[df.vehicle == 0].error_x.isna().all() and not df[df.vehicle == 1].error_x.isna().any()
    np.testing.assert_array_equal(df[df.vehicle == 2].y.to_numpy(), result.q[:, 2, 1])
    for kind in ("trajectories", "displacements"):
        assert isinstance(result.plot(kind), matplotlib.figure.Figure)
    with pytest.raises(UserError, match="trajectories or displacements"):
        result.plot("nope")


def test_a_result_saved_reads_back_the_same(tmp_path: Path) -> None:
    result = ndmpc.simulate("solo", out=tmp_path / "solo")
    assert result.out == tmp_path / "solo"
    for name in ("metrics.json", "trajectories.npz", "fig3.png", "fig4.png", "scenario.yaml"):
        assert (tmp_path / "solo" / name).stat().st_size > 0
    again = ndmpc.FlightResult.from_folder(tmp_path / "solo")
    np.testing.assert_array_equal(again.q, result.q)
    assert again.scenario == result.scenario
    assert again.metrics["final_error"] == json.loads(json.dumps(result.metrics["final_error"]))
    with pytest.raises(UserError, match="holds a flight already"):
        ndmpc.simulate("solo", out=tmp_path / "solo")  # nothing recorded is overwritten


def test_suite_and_sweep_in_memory() -> None:
    res = ndmpc.fly_suite(["pair", make_scenario("solo", steps=40)], perturb=1, jobs=1)
    assert [r["scenario"] for r in res.rows] == ["pair", "pair~1", "solo", "solo~1"]
    assert [v["scenario"] for v in res.scenarios] == ["pair", "solo"]
    assert res.summary["flights"] == 4 and res.out is None
    assert res.passed == (not res.summary["failed"])
    assert len(res.to_pandas()) == 4
    sweep = ndmpc.sweep("solo", {"network.tau": [1, 2]}, jobs=1)
    assert [r["tau"] for r in sweep.rows] == [1, 2]
    with pytest.raises(UserError, match="negative"):
        ndmpc.fly_suite(["solo"], perturb=-1)


def test_simulate_calls_on_sample_each_sample_and_stops_where_it_says() -> None:
    """``on_sample`` sees every sample as it closes (copies of the plant's configurations and
    inputs, which agree with the record), and a true answer ends the flight there: the result
    is the first k + 1 samples of the full flight, to the bit."""
    sc = make_scenario("pair", steps=30)
    full = ndmpc.simulate(sc)
    seen: list[ndmpc.Sample] = []
    whole = ndmpc.simulate(sc, on_sample=seen.append)
    np.testing.assert_array_equal(whole.q, full.q)  # watching changes nothing
    assert [s.k for s in seen] == list(range(sc.steps)) and seen[0].ids == (0, *sc.ids)
    for s in seen:
        np.testing.assert_array_equal(s.q, full.q[s.k + 1])
        np.testing.assert_array_equal(s.u, full.u[s.k])
        assert s.t_s == pytest.approx((s.k + 1) * sc.sample_time_s)
    stopped = ndmpc.simulate(sc, on_sample=lambda s: s.k == 11)
    assert stopped.record.steps == 12
    np.testing.assert_array_equal(stopped.q, full.q[:13])
    np.testing.assert_array_equal(stopped.u, full.u[:12])


def test_a_result_says_whether_it_passed_and_a_sweep_takes_a_scenario_object() -> None:
    result = ndmpc.simulate("pair")
    assert result.passed and result.verdict["safe"] and result.verdict["lost_vehicles"] == []
    close = dataclasses.replace(result, metrics={**result.metrics, "min_separation_m": 0.1})
    assert not close.verdict["safe"] and not close.passed  # judged by what its metrics say
    assert not dataclasses.replace(result, exit_code=6).passed  # flown distributed, harmed
    sweep = ndmpc.sweep(make_scenario("solo", steps=30), {"network.tau": [1, 2]}, jobs=1)
    assert [r["tau"] for r in sweep.rows] == [1, 2] and [r["scenario"] for r in sweep.rows] == [
        "solo-tau1",
        "solo-tau2",
    ]


def test_compare_tabulates_and_plots_runs_side_by_side() -> None:
    sc = make_scenario("pair", steps=40)
    a, b = ndmpc.simulate(sc), ndmpc.simulate(ndmpc.load(sc, weights={"mu": 2.0}))
    both = ndmpc.compare({"as is": a, "mu 2": b})
    table = both.table()
    assert list(table.run) == ["as is", "mu 2"] and list(table.samples) == [40, 40]
    assert table.min_separation_m[0] == pytest.approx(a.min_separation_m)
    worst = max(e["end_position_m"] for e in b.final_error.values())
    assert table.worst_end_error_m[1] == pytest.approx(worst) and table.passed.tolist() == [a.passed, b.passed]
    frame = both.samples()
    assert len(frame) == 2 * 41 * 3 and set(frame.run) == {"as is", "mu 2"}
    np.testing.assert_array_equal(frame[(frame.run == "mu 2") & (frame.vehicle == 1)].x.to_numpy(), b.q[:, 1, 0])
    assert isinstance(both.plot(), matplotlib.figure.Figure)
    assert list(ndmpc.compare([a, a]).table().run) == ["pair", "pair#2"]  # named after their scenarios
    with pytest.raises(UserError, match="not a FlightResult"):
        ndmpc.compare({"x": a.record})
    with pytest.raises(UserError, match="no flights"):
        ndmpc.compare([])
