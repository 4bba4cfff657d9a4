"""The robustness suite (:mod:`ndmpc.suite`): a reduced suite through the command line (CI's
form of ``python -m benchmarks.suite``), a sweep, the Dask engine on a local cluster, the
criteria, and the shipped scenarios against their generator."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from ndmpc.config import BUNDLED
from ndmpc.scenarios import suite_scenarios
from ndmpc.suite.criteria import judge
from ndmpc.suite.runner import Job, run_jobs

from .helpers import make_scenario

SUITE = BUNDLED / "suite"
# a few of the suite's scenarios, each a different hazard: a 10-deep chain, vehicles that must
# cross, two groups head-on, a dead agent in the path, a delay longer than the horizon
REDUCED = ["chain10", "crossing6", "headon8", "dead_agent", "tau4"]


def ndmpc(*argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ndmpc", *argv], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_a_reduced_suite_passes_and_reports(tmp_path: Path) -> None:
    res = ndmpc("suite", *[str(SUITE / f"{n}.yaml") for n in REDUCED], "--out", str(tmp_path), "--jobs", "2")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert f"{len(REDUCED)} of {len(REDUCED)} passed" in res.stdout
    with open(tmp_path / "suite.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["scenario"] for r in rows] == REDUCED
    for r in rows:
        assert r["passed"] == "True" and int(r["lost_vehicles"]) == 0 and int(r["violations"]) == 0
        assert float(r["min_separation_m"]) >= 0.75
        assert int(r["last_resorts"]) < 0.01 * int(r["solves"])
    report = json.loads((tmp_path / "suite.json").read_text())
    assert report["summary"] == {"scenarios": len(REDUCED), "passed": len(REDUCED), "failed": []}
    for name in ("robustness_map.png", "string_stability.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    # string stability along the 10-deep chain: the transient does not grow with depth
    chain = next(r for r in report["rows"] if r["scenario"] == "chain10")["along_the_tree"]
    assert [v["depth"] for v in chain] == list(range(1, 11))
    peaks = [v["peak_m"] for v in chain]
    assert max(peaks[5:]) < 2 * max(peaks[:5]) and max(v["final_m"] for v in chain) < 1e-3
    # the robust counters show in the table: the head-on groups needed recoveries
    assert int(next(r for r in rows if r["scenario"] == "headon8")["recoveries"]) > 0


def test_a_sweep_flies_every_combination(tmp_path: Path) -> None:
    res = ndmpc("sweep", "pair", "--param", "network.tau=1,2", "--param", "seed=0,1", "--out", str(tmp_path),
                "--jobs", "1")
    rows = json.loads((tmp_path / "suite.json").read_text())["rows"]
    assert [r["scenario"] for r in rows] == ["pair-tau1-seed0", "pair-tau1-seed1", "pair-tau2-seed0", "pair-tau2-seed1"]
    assert [r["tau"] for r in rows] == [1, 1, 2, 2] and res.returncode in (0, 1)
    assert (tmp_path / "robustness_map.png").exists()
    bad = ndmpc("sweep", "pair", "--param", "network.nope=1", "--out", str(tmp_path))
    assert bad.returncode == 2 and "no key 'nope'" in bad.stderr


def test_the_dask_engine_gives_the_local_engines_rows() -> None:
    pytest.importorskip("dask.distributed", reason="the dask extra (in the test extra: a failure if missing in CI)")
    jobs = [Job(name, make_scenario(name, steps=40).model_dump(by_alias=True)) for name in ("pair", "solo")]
    local = run_jobs(jobs, engine="local", workers=1)
    dask = run_jobs(jobs, engine="dask", workers=2)  # a LocalCluster of 2 worker processes
    keep = ("scenario", "min_separation_m", "worst_final_position_m", "solves", "failures", "passed")
    assert [{k: r[k] for k in keep} for r in dask] == [{k: r[k] for k in keep} for r in local]


def test_each_criterion_can_fail() -> None:
    sc = make_scenario("pair")
    good = {"min_separation_m": 10.0, "violations": {"box": 0, "rate": 0}, "robust": {"last_resort_fraction": 0.0},
            "final_error": {"1": {"position_m": 0.1, "yaw_rad": 0.1, "initial_position_m": 5.0},
                            "2": {"position_m": 0.2, "yaw_rad": 0.1, "initial_position_m": 5.0}}}
    assert judge(good, sc)["passed"]
    for key, value, check in [("min_separation_m", 0.5, "safe"), ("violations", {"box": 1, "rate": 0}, "within_limits"),
                              ("robust", {"last_resort_fraction": 0.02}, "rarely_desperate")]:
        verdict = judge({**good, key: value}, sc)
        assert not verdict[check] and not verdict["passed"]
    lost = {**good, "final_error": {**good["final_error"], "2": {"position_m": 0.7, "yaw_rad": 0.1,
                                                                 "initial_position_m": 50.0}}}
    assert judge(lost, sc)["lost_vehicles"] == [2]  # a good network: 0.5 m, however far it started
    faulty = make_scenario("pair", network={"tau": 2, "loss": 0.1})
    assert judge(lost, faulty)["passed"]  # a faulty one: a tenth of its initial error will do


def test_the_shipped_suite_is_what_its_generator_writes() -> None:
    shipped = {p.stem: yaml.safe_load(p.read_text()) for p in SUITE.glob("*.yaml")}
    assert shipped == suite_scenarios()  # regenerate with: ndmpc make-suite --out src/ndmpc/configs/suite
