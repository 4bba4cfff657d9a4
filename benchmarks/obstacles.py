"""What obstacles in reach cost per solve (SPEC 9; ``options.obstacle_slots``).

    python -m benchmarks.obstacles [--out benchmarks/results/obstacles.json]

For each scenario (the suite's ``pillars``, ``wall_gap`` and ``crossing_obstacle``, and a
generated 25-vehicle grid through a forest of 30 pillars, ``ndmpc make-scenario 25
--obstacles 30``), the nominal problems its agents met in a flight are recorded, those with at
least one obstacle in reach kept, then solved again in the same run by the fast path of that
problem (its vehicle slots and its obstacle slots) and by the fast path of the obstacle-free
robust problem of the same scenario (the same parameters less the obstacle slots, the same
warm starts; no warm multipliers: the rows differ). Prints p50 / p99 / max per solve [ms],
how many succeeded, and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, machine, record_problems, table, time_solves, write_json
from ndmpc.config import load_scenario, parse_scenario
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.problem import build_problem
from ndmpc.scenarios import grid_scenario, with_forest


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
    args = ap.parse_args()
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
    write_json(args.out, {"machine": machine(), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
