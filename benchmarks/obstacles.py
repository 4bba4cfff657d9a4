"""What obstacles in reach cost per solve (SPEC 9; ``options.obstacle_slots``), and what the
tightening for a disturbed world costs the solves and the formation (SPEC 11).

    python -m benchmarks.obstacles [--part slots|tightening|formation|all] [--out benchmarks/results/obstacles.json]

For each scenario (the suite's ``pillars``, ``wall_gap`` and ``crossing_obstacle``, and a
generated 25-vehicle grid through a forest of 30 pillars, ``ndmpc make-scenario 25
--obstacles 30``), the nominal problems its agents met in a flight are recorded, those with at
least one obstacle in reach kept, then solved again in the same run by the fast path of that
problem (its vehicle slots and its obstacle slots) and by the fast path of the obstacle-free
robust problem of the same scenario (the same parameters less the obstacle slots, the same
warm starts; no warm multipliers: the rows differ). Prints p50 / p99 / max per solve [ms],
how many succeeded, and the ratio of the medians.

**The tightening** (``--part tightening``): in each obstacle world of the suite in every
disturbance at once (``<world>-all``), the nominal problems the flown agents met are recorded
with the tube each was widened by, and solved again in the same run three ways: as met (the
flown prediction, tightened), the same with every radius less the tube (flown, not tightened),
and as today's agents pose them (SPEC 1's model: the same parameters less the loop's state and
the drift, not tightened, the same warm starts); p50 / p99 / max and successes.

**The formation** (``--part formation``): each obstacle world flown as written (SPEC 1's
model, nothing to tighten), and in every disturbance at once by today's agents
(``model.prediction: commanded``) and by the flown ones: the least clearance of each vehicle
(median over the vehicles, and the least), when the formation re-formed for good, and whether
it was safe: how much wider it passes, how much later it re-forms.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, RecordedSolve, machine, record_problems, table, time_solves, write_json
from ndmpc.config import Scenario, load_scenario, parse_scenario
from ndmpc.control.agent import make_agents
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.problem import build_problem
from ndmpc.flight.local import simulate
from ndmpc.scenarios import disturbed, grid_scenario, obstacle_worlds, with_forest

WORLDS = ("pillars", "wall_gap", "crossing_obstacle", "forest", "corridor", "crossers")


def without_obstacles(params: np.ndarray, with_slots: dict, free_slots: dict, n: int, p: int) -> np.ndarray:
    """The parameter vector of the obstacle-free problem: every entry but the obstacle slots'
    (the slot-major layout of :meth:`ndmpc.control.layout.ProblemLayout.pack`)."""
    keep = {"others_pos": 2 * (p + 1) * n, "others_r": p * n, "others_active": n}
    parts = []
    for name in free_slots:
        src = params[with_slots[name]]
        parts.append(src[: keep[name]] if name in keep else src)
    return np.concatenate(parts)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "obstacles.json")
    ap.add_argument("--part", choices=("slots", "tightening", "formation", "all"), default="all")
    ap.add_argument("--jobs", type=int, default=2, help="flights in parallel (the formation part)")
    args = ap.parse_args()
    results: dict = {"machine": machine()}
    if args.part in ("slots", "all"):
        results["slots"] = slots()
    if args.part in ("tightening", "all"):
        results["tightening"] = tightening()
    if args.part in ("formation", "all"):
        results["formation"] = formation(args.jobs)
    write_json(args.out, results)
    return 0


def slots() -> dict:
    """The cost of the obstacle slots (module docstring), printed; returns the figures."""
    cases = {
        name: load_scenario(ROOT / "configs" / "suite" / f"{name}.yaml")
        for name in ("pillars", "wall_gap", "crossing_obstacle")
    }
    cases["grid25 + 30 pillars"] = parse_scenario(with_forest(grid_scenario(25, steps=200), 30))
    rows, results = [], {}
    for name, sc in cases.items():
        recorded, _ = record_problems(sc)
        n, m, p = sc.problem_others, sc.problem_obstacles, sc.horizon
        with_problem = build_problem(sc, n, n_obstacles=m)
        free_problem = build_problem(sc.model_copy(update={"obstacles": []}), n)
        active = with_problem.slices["others_active"]
        problems = [pr for pr in recorded if pr.params[active][n:].any()]
        stripped = [
            dataclasses.replace(pr, params=without_obstacles(pr.params, with_problem.slices, free_problem.slices, n, p))
            for pr in problems
        ]
        timed = {
            f"{m} obstacle slots": time_solves(
                CompiledSqp(with_problem, sc.solver.max_iter), problems, warm_duals=False
            ),
            "no obstacle slot": time_solves(CompiledSqp(free_problem, sc.solver.max_iter), stripped, warm_duals=False),
        }
        base = timed["no obstacle slot"]["p50_ms"]
        for label, t in timed.items():
            results[f"{name}: {label}"] = {k: v for k, v in t.items() if k not in ("costs", "ok")}
            rows.append(
                [
                    name,
                    label,
                    len(problems),
                    t["p50_ms"],
                    t["p99_ms"],
                    t["max_ms"],
                    f"{t['success']}/{t['solves']}",
                    f"{t['p50_ms'] / base:.2f}x",
                ]
            )
    print(table(rows, ["scenario", "problem", "problems", "p50 ms", "p99 ms", "max ms", "succeeded", "p50 / free"]))
    return results


def record_flown(scenario: Scenario) -> list[tuple[RecordedSolve, np.ndarray]]:
    """Fly ``scenario`` in one process; every nominal problem its flown agents met, with the
    tube (p,) [m] its rows were widened by."""
    out: list[tuple[RecordedSolve, np.ndarray]] = []
    agents = make_agents(scenario)
    for vid, agent in agents.items():
        controller, solve = agent.controller, agent.controller.solver.solve

        def wrapped(params, x0, lam_x0=None, lam_g0=None, _solve=solve, _vid=vid, _c=controller):
            res = _solve(params, x0, lam_x0, lam_g0)
            out.append((RecordedSolve(_vid, params.copy(), x0.copy(), None, None, res.f), _c.margin.copy()))
            return res

        controller.solver.solve = wrapped
    simulate(scenario, agents=agents)
    return out


def tightening() -> dict:
    """The tightening's cost per solve (module docstring), printed; returns the figures."""
    rows, results = [], {}
    for world in WORLDS:
        sc = parse_scenario(disturbed(obstacle_worlds()[world], "all"))
        today = sc.model_copy(update={"model": sc.model.model_copy(update={"prediction": "commanded"})})
        n, m, p = sc.problem_others, sc.problem_obstacles, sc.horizon
        flown, commanded = build_problem(sc, n, n_obstacles=m), build_problem(today, n, n_obstacles=m)
        recorded = record_flown(sc)
        tight, loose, old = [], [], []
        radius = flown.slices["others_r"]
        for pr, tube in recorded:
            params = pr.params.copy()
            params[radius] = (params[radius].reshape(-1, p) - tube[None, :]).ravel()  # slot-major (n, p)
            tight.append(pr)
            loose.append(dataclasses.replace(pr, params=params))
            old.append(
                dataclasses.replace(pr, params=np.concatenate([params[commanded.slices[k]] for k in commanded.slices]))
            )
        timed = {
            "flown, tightened (this)": time_solves(CompiledSqp(flown, sc.solver.max_iter), tight, warm_duals=False),
            "flown, not tightened": time_solves(CompiledSqp(flown, sc.solver.max_iter), loose, warm_duals=False),
            "SPEC 1's model, not tightened (today's)": time_solves(
                CompiledSqp(commanded, sc.solver.max_iter), old, warm_duals=False
            ),
        }
        base = timed["SPEC 1's model, not tightened (today's)"]["p50_ms"]
        for label, t in timed.items():
            results[f"{world}-all: {label}"] = {k: v for k, v in t.items() if k not in ("costs", "ok")}
            rows.append(
                [f"{world}-all", label, len(recorded), t["p50_ms"], t["p99_ms"], t["max_ms"],
                 f"{t['success']}/{t['solves']}", f"{t['p50_ms'] / base:.2f}x"]
            )  # fmt: skip
    print(table(rows, ["world", "problem", "problems", "p50 ms", "p99 ms", "max ms", "succeeded", "p50 / today's"]))
    return results


def _fly(job: tuple[str, str, dict]) -> dict:
    """One flight of the formation part: its figures (module docstring)."""
    from ndmpc.output.metrics import compute_metrics
    from ndmpc.suite.criteria import judge, reform_s

    world, how, data = job
    sc = parse_scenario(data)
    m = compute_metrics(simulate(sc), sc, wall_s=0.0)
    each = list(m["obstacles"]["clearance_m"].values())
    return {
        "world": world,
        "flown as": how,
        "median clearance m": float(np.median(each)),
        "least clearance m": float(min(each)),
        "reform s": reform_s(m, sc),
        "margin m (max)": m["plant"]["margins"]["margin_m"]["max"],
        "safe": bool(judge(m, sc)["safe"]),
    }


def formation(jobs: int) -> list[dict]:
    """What the tightening costs the formation (module docstring), printed; returns the rows."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    flights = []
    for world in WORLDS:
        base = obstacle_worlds()[world]
        rough = disturbed(base, "all")
        flights += [
            (world, "as written (SPEC 1)", base),
            (world, "all, SPEC 1's model", {**rough, "model": {"prediction": "commanded"}}),
            (world, "all, flown (this)", rough),
        ]
    with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as pool:
        rows = list(pool.map(_fly, flights))
    header = list(rows[0])
    print(table([[r[h] if r[h] is not None else "never" for h in header] for r in rows], header))
    return rows


if __name__ == "__main__":
    sys.exit(main())
