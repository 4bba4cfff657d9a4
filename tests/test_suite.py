"""The robustness suite (:mod:`ndmpc.suite`): a reduced suite through the command line (CI's
form of ``python -m benchmarks.suite``), a sweep, the Dask engine on a local cluster, the
criteria, and the shipped scenarios against their generator."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from ndmpc.config import BUNDLED, parse_scenario
from ndmpc.output.metrics import IN_PLACE_POSITION_M, reform_step
from ndmpc.scenarios import suite_scenarios
from ndmpc.suite.criteria import judge, reform_s
from ndmpc.suite.perturb import START_SCALE_M, YAW_PER_M, base_name, perturbed_jobs, scenario_verdicts
from ndmpc.suite.runner import Job, run_jobs

from .helpers import make_scenario

SUITE = BUNDLED / "suite"
# a few of the suite's scenarios, each a different hazard: a 10-deep chain, vehicles that must
# cross, two groups head-on, a dead agent in the path, a delay longer than the horizon
REDUCED = ["chain10", "crossing6", "headon8", "dead_agent", "tau4"]


def ndmpc(*argv: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ndmpc", *argv], capture_output=True, text=True, timeout=timeout)


PERTURB = 5  # variants per scenario: enough to catch a verdict that flips on round-off (issue 20)


@pytest.mark.slow
def test_a_reduced_suite_passes_every_perturbed_variant_and_reports(tmp_path: Path) -> None:
    res = ndmpc(
        "suite",
        *[str(SUITE / f"{n}.yaml") for n in REDUCED],
        "--out",
        str(tmp_path),
        "--jobs",
        "2",
        "--perturb",
        str(PERTURB),
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    flights = len(REDUCED) * (PERTURB + 1)
    assert f"{len(REDUCED)} of {len(REDUCED)} passed ({flights} of {flights} flights" in res.stdout
    with open(tmp_path / "suite.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["scenario"] for r in rows] == [n if i == 0 else f"{n}~{i}" for n in REDUCED for i in range(PERTURB + 1)]
    assert [int(r["variant"]) for r in rows] == list(range(PERTURB + 1)) * len(REDUCED)
    for r in rows:
        assert r["passed"] == "True" and int(r["lost_vehicles"]) == 0 and int(r["violations"]) == 0
        assert float(r["min_separation_m"]) >= 0.75
        assert int(r["last_resorts"]) < 0.01 * int(r["solves"])
        assert float(r["worst_end_position_m"]) < 0.5 and r["reform_s"] != ""
    with open(tmp_path / "scenarios.csv") as f:
        verdicts = list(csv.DictReader(f))
    assert [(v["scenario"], v["variants"], v["variants_passed"], v["passed"]) for v in verdicts] == [
        (n, str(PERTURB + 1), str(PERTURB + 1), "True") for n in REDUCED
    ]
    report = json.loads((tmp_path / "suite.json").read_text())
    assert report["summary"] == {
        "scenarios": len(REDUCED),
        "passed": len(REDUCED),
        "failed": [],
        "flights": flights,
        "flights_passed": flights,
    }
    for name in ("robustness_map.png", "string_stability.png"):
        assert (tmp_path / name).stat().st_size > 10_000
    # the variants are other flights, not copies: their starts differ, and so do their trajectories' figures
    by_name = {r["scenario"]: r for r in report["rows"]}
    variants = [by_name["headon8"], *(by_name[f"headon8~{i}"] for i in range(1, PERTURB + 1))]
    assert len({v["min_separation_m"] for v in variants}) > 1
    # string stability along the 10-deep chain: the transient does not grow with depth
    chain = by_name["chain10"]["along_the_tree"]
    assert [v["depth"] for v in chain] == list(range(1, 11))
    peaks = [v["peak_m"] for v in chain]
    assert max(peaks[5:]) < 2 * max(peaks[:5]) and max(v["final_m"] for v in chain) < 1e-3
    # the robust counters show in the table: the head-on groups needed recoveries
    assert int(next(r for r in rows if r["scenario"] == "headon8")["recoveries"]) > 0


def test_a_sweep_flies_every_combination(tmp_path: Path) -> None:
    res = ndmpc(
        "sweep", "pair", "--param", "network.tau=1,2", "--param", "seed=0,1", "--out", str(tmp_path), "--jobs", "1"
    )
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


def _error(
    end_m: float,
    *,
    window_m: float | None = None,
    end_rad: float = 0.1,
    initial_m: float = 5.0,
    reform_s: float | None = 30.0,
) -> dict:
    return {
        "position_m": end_m if window_m is None else window_m,
        "yaw_rad": end_rad,
        "end_position_m": end_m,
        "end_yaw_rad": end_rad,
        "initial_position_m": initial_m,
        "reform_s": reform_s,
    }


def test_each_criterion_can_fail() -> None:
    sc = make_scenario("pair")
    good = {
        "min_separation_m": 10.0,
        "violations": {"box": 0, "rate": 0},
        "robust": {"last_resort_fraction": 0.0},
        "final_error": {"1": _error(0.1), "2": _error(0.2)},
    }
    assert judge(good, sc)["passed"]
    for key, value, check in [
        ("min_separation_m", 0.5, "safe"),
        ("violations", {"box": 1, "rate": 0}, "within_limits"),
        ("robust", {"last_resort_fraction": 0.02}, "rarely_desperate"),
    ]:
        verdict = judge({**good, key: value}, sc)
        assert not verdict[check] and not verdict["passed"]
    lost = {**good, "final_error": {**good["final_error"], "2": _error(0.7, initial_m=50.0, reform_s=None)}}
    assert judge(lost, sc)["lost_vehicles"] == [2]  # a good network: 0.5 m, however far it started
    faulty = make_scenario("pair", network={"tau": 2, "loss": 0.1})
    assert judge(lost, faulty)["passed"]  # a faulty one: a tenth of its initial error will do
    turned = {**good, "final_error": {**good["final_error"], "2": _error(0.1, end_rad=0.4, reform_s=None)}}
    assert judge(turned, sc)["lost_vehicles"] == [2]  # in place but facing the wrong way


def test_a_vehicle_back_in_place_by_the_end_is_not_lost_however_late() -> None:
    """What a user means by lost (issue 20): not back in its place at the end of the flight. A
    vehicle that was 2 m off during the last 100 samples but is in place over the last ten is
    re-formed (late: its reform_s says when), not lost; the verdict does not sit on a window's edge."""
    sc = make_scenario("pair")
    late = {
        "min_separation_m": 10.0,
        "violations": {"box": 0, "rate": 0},
        "robust": {"last_resort_fraction": 0.0},
        "final_error": {"1": _error(0.0), "2": _error(0.01, window_m=2.2, reform_s=157.0)},
    }
    verdict = judge(late, sc)
    assert verdict["passed"] and verdict["lost_vehicles"] == []
    assert reform_s(late, sc) == 157.0
    assert reform_s({"final_error": {"1": _error(0.0), "2": _error(0.9, reform_s=None)}}, sc) is None


def test_reform_step_is_the_first_sample_from_which_the_follower_stays_in_place() -> None:
    pos = np.array([5.0, 3.0, 0.4, 0.6, 0.3, 0.2, 0.1, 0.1])
    yaw = np.zeros_like(pos)
    assert reform_step(pos, yaw) == 4  # 0.4 at 2 was in place, but 0.6 at 3 left it again
    assert reform_step(np.zeros(5), np.zeros(5)) == 0
    assert reform_step(pos, np.where(np.arange(pos.size) == 6, 0.31, 0.0)) == 7  # the heading counts too
    assert reform_step(np.r_[pos, 0.7], np.zeros(pos.size + 1)) is None  # not in place at the end
    assert reform_step(np.array([0.1, IN_PLACE_POSITION_M]), np.zeros(2)) is None  # the bound is strict


def test_variants_move_the_starts_by_micrometres_to_a_centimetre_and_reseed_random_networks() -> None:
    base = make_scenario("pair", network={"tau": 1, "loss": 0.1}).model_dump(by_alias=True)
    calm = make_scenario("pair").model_dump(by_alias=True)
    jobs = perturbed_jobs([Job("lossy", base), Job("calm", calm)], 4, seed=0)
    assert [j.name for j in jobs] == [
        "lossy",
        "lossy~1",
        "lossy~2",
        "lossy~3",
        "lossy~4",
        "calm",
        "calm~1",
        "calm~2",
        "calm~3",
        "calm~4",
    ]
    assert jobs[0].scenario is base and jobs[5].scenario is calm  # variant 0 is the scenario as written
    moves, yaws = [], []
    for job in jobs[1:5]:
        parse_scenario(job.scenario, source=job.name)  # every variant is a valid scenario
        assert job.scenario["leader"] == base["leader"]  # V0's task is not perturbed
        for v, v0 in zip(job.scenario["vehicles"], base["vehicles"], strict=True):
            moves.append(np.linalg.norm(np.subtract(v["start"][:3], v0["start"][:3])))
            yaws.append(abs(v["start"][3] - v0["start"][3]))
    assert START_SCALE_M[0] * (1 - 1e-9) <= min(moves) and max(moves) <= START_SCALE_M[1] * (1 + 1e-9)
    assert max(yaws) <= YAW_PER_M * START_SCALE_M[1] * (1 + 1e-9) and min(yaws) > 0
    assert len({j.scenario["seed"] for j in jobs[:5]}) == 5  # a random network: a new seed per variant
    assert {j.scenario["seed"] for j in jobs[5:]} == {calm["seed"]}  # a deterministic one: the seed kept
    again = perturbed_jobs([Job("lossy", base)], 4, seed=0)
    assert [j.scenario for j in again] == [j.scenario for j in jobs[:5]]  # a function of name, variant, seed
    other = perturbed_jobs([Job("lossy", base)], 1, seed=1)[1]
    assert other.scenario["vehicles"] != jobs[1].scenario["vehicles"]
    with pytest.raises(ValueError, match="negative"):
        perturbed_jobs(jobs, -1)


def test_a_scenario_fails_when_any_of_its_variants_fails() -> None:
    def row(name: str, passed: bool, sep: float) -> dict:
        return {
            "scenario": name,
            "passed": passed,
            "min_separation_m": sep,
            "worst_end_position_m": 0.1,
            "reform_s": 40.0 if passed else None,
            "last_resorts": 0 if passed else 30,
            "lost_vehicles": 1 - passed,
        }

    verdicts = scenario_verdicts(
        [
            row("a", True, 3.0),
            row("a~1", True, 2.0),
            row("b", True, 3.0),
            row("b~1", True, 3.0),
            row("b~2", False, 0.5),
            row("a~2", True, 4.0),
        ]
    )
    assert [
        (v["scenario"], v["variants"], v["variants_passed"], v["failed_variants"], v["passed"]) for v in verdicts
    ] == [("a", 3, 3, [], True), ("b", 3, 2, [2], False)]
    assert verdicts[0]["min_separation_m"] == 2.0 and verdicts[1]["reform_s"] is None
    assert base_name("headon8~12") == ("headon8", 12) and base_name("tau~x") == ("tau~x", 0)


def test_a_negative_perturb_is_refused_by_name(tmp_path: Path) -> None:
    res = ndmpc("suite", str(SUITE / "tau1.yaml"), "--out", str(tmp_path), "--perturb", "-2")
    assert res.returncode == 2 and "--perturb -2" in res.stderr


def test_the_shipped_suite_is_what_its_generator_writes() -> None:
    shipped = {str(p.relative_to(SUITE).with_suffix("")): yaml.safe_load(p.read_text()) for p in SUITE.rglob("*.yaml")}
    assert shipped == suite_scenarios()  # regenerate with: ndmpc make-suite --out src/ndmpc/configs/suite
