"""Problem layouts in the cache (:mod:`ndmpc.control.artefacts`): a process whose solvers are
cached builds no expressions and imports no CasADi, and flies the same flight bit for bit; a
layout is never reused for another problem, and a damaged one is reported and replaced."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ndmpc.control.agent import Agent, make_agents
from ndmpc.control.artefacts import expressions, layout_key, layouts_dir, problem_layout
from ndmpc.control.codegen import cache_dir
from ndmpc.control.layout import ProblemLayout
from ndmpc.control.problem import build_problem
from ndmpc.flight.local import simulate

from .helpers import CONFIGS, make_scenario

# one process's flight of configs/solo.yaml: whether it loaded CasADi, whether its Ipopt rescue
# was ever built, what it flew
FLIGHT = """
import sys, numpy as np
from ndmpc.config import load_scenario
from ndmpc.control.agent import make_agents
from ndmpc.flight.local import simulate
sc = load_scenario(sys.argv[1])
agents = make_agents(sc)
rec = simulate(sc, agents=agents)
np.savez(sys.argv[2], q=rec.q, u=rec.u, plans=rec.plans)
rescue = any(a.controller.rescue is not None and a.controller.rescue.built for a in agents.values())
print("casadi" in sys.modules, rescue)
"""


def fly_in_a_process(cache: Path, out: Path) -> tuple[bool, bool]:
    env = dict(os.environ, NDMPC_CACHE=str(cache))
    res = subprocess.run(
        [sys.executable, "-c", FLIGHT, str(CONFIGS / "solo.yaml"), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    casadi, rescue = res.stdout.split()
    return casadi == "True", rescue == "True"


def test_a_process_with_cached_solvers_imports_no_casadi_and_flies_the_same(tmp_path: Path) -> None:
    sc = make_scenario("solo")
    problems = make_agents(sc)[1].controller.problems  # the solvers compiled in this session's cache
    cache = tmp_path / "cache"
    cache.mkdir()
    digests = [problems.nominal.digest, problems.recovery.digest]
    for digest in digests:  # only the libraries, no layout
        for lib in cache_dir().glob(f"*_{digest}_*.so"):
            shutil.copy(lib, cache / lib.name)
    # the SQP solvers of both problems, Ipopt's NLP functions of the recovery one (the rescue's)
    assert len(list(cache.glob("*.so"))) == 3, "solo's compiled solvers were not found"
    cold = fly_in_a_process(cache, tmp_path / "cold.npz")
    assert cold[0], "the first process had no layout: it must have built the expressions (CasADi)"
    assert len(list((cache / "layouts").glob("*.json"))) == 2  # the nominal problem's, the recovery's
    warm = fly_in_a_process(cache, tmp_path / "warm.npz")
    assert not warm[1], "solo needed the Ipopt rescue: this test would not show what it claims"
    assert not warm[0], "a process whose solvers and layout are cached imported CasADi"
    a, b, ref = np.load(tmp_path / "cold.npz"), np.load(tmp_path / "warm.npz"), simulate(sc)
    for name in ("q", "u", "plans"):
        assert np.array_equal(a[name], b[name]) and np.array_equal(a[name], getattr(ref, name)), name


@pytest.mark.parametrize(
    ("solver", "preloaded"),
    [
        ({}, False),  # the default deadline, 1000 ms: lean until a rescue
        ({"deadline_ms": 100}, True),  # a first rescue's import would eat the budget
        ({"deadline_ms": 100, "preload_rescue": False}, False),
        ({"preload_rescue": True}, True),
    ],
)
def test_an_agent_with_a_tight_deadline_builds_its_rescue_before_the_flight(solver: dict, preloaded: bool) -> None:
    sc = make_scenario("solo", **{f"solver__{key}": value for key, value in solver.items()})
    assert sc.solver.preloads_rescue is preloaded
    agent = Agent(sc, 1)
    assert agent.controller.rescue is not None and agent.controller.rescue.built is preloaded


def test_the_cached_layout_is_the_built_problems_to_the_bit() -> None:
    sc = make_scenario("pair")
    for stage in ("nominal", "recovery"):
        built = build_problem(sc, sc.problem_others, stage=stage, n_obstacles=2)
        problem_layout(sc, sc.problem_others, stage=stage, n_obstacles=2)  # written, if it was not
        read = problem_layout(sc, sc.problem_others, stage=stage, n_obstacles=2)
        assert not hasattr(read, "f"), "the second call must come from the cache"
        assert read.digest == built.digest and read.shape == built.shape and read.slices == built.slices
        for name in ("lbx", "ubx", "lbg", "ubg"):
            assert np.array_equal(getattr(read, name), getattr(built, name)), name
        assert expressions(read).digest == built.digest


def test_a_layout_is_never_another_problems() -> None:
    sc = make_scenario("pair")
    key = layout_key(sc, sc.problem_others, stage="nominal", n_obstacles=0)
    heavier = make_scenario("pair", weights__sigma=sc.weights.sigma * 2)
    assert layout_key(heavier, heavier.problem_others, stage="nominal", n_obstacles=0) != key
    assert layout_key(sc, sc.problem_others + 1, stage="nominal", n_obstacles=0) != key
    assert layout_key(sc, sc.problem_others, stage="recovery", n_obstacles=0) != key
    # a layout whose digest is not its expressions' (a stale file) is refused by name
    read = problem_layout(sc, sc.problem_others)
    read = ProblemLayout(read.scenario, read.shape, read.lbx, read.ubx, read.lbg, read.ubg, digest="0" * 16)
    with pytest.raises(RuntimeError, match="stale layout"):
        expressions(read)


@pytest.mark.parametrize("damage", ["{not json", '{"format": "l0"}', "", '{"format": "l1", "digest": ""}', "[]"])
def test_a_damaged_layout_is_reported_and_replaced(damage: str) -> None:
    sc = make_scenario("pair", weights__mu=0.123)  # a key of its own
    path = layouts_dir() / f"{layout_key(sc, sc.problem_others, stage='nominal', n_obstacles=0)}.json"
    good = problem_layout(sc, sc.problem_others)
    path.write_text(damage)
    with pytest.warns(UserWarning, match=str(path.name)):
        again = problem_layout(sc, sc.problem_others)
    assert again.digest == good.digest and np.array_equal(again.lbg, good.lbg)
    assert json.loads(path.read_text())["digest"] == good.digest


def test_a_cache_that_cannot_be_written_is_reported_and_the_problem_still_built(tmp_path: Path, monkeypatch) -> None:
    sc = make_scenario("pair")
    built = build_problem(sc, sc.problem_others)
    (tmp_path / "layouts").write_text("a file where the folder should be")  # unwritable, even for root
    monkeypatch.setenv("NDMPC_CACHE", str(tmp_path))
    with pytest.warns(UserWarning, match="could not be written"):
        problem = problem_layout(sc, sc.problem_others)
    assert problem.digest == built.digest and np.array_equal(problem.ubg, built.ubg)
