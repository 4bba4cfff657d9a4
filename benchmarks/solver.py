"""Per-solve time of the local problem on problems recorded from the paper flight.

    python -m benchmarks.solver [--out benchmarks/results/solver.json]

Every solver solves the same recorded problems (parameters and warm start as the agent met
them) in the same run: the fast path (SQP + DAQP, exact Hessian, compiled), and CasADi Ipopt
with its default options. Prints p50 / p99 / max per solve and the ratio to the fast path.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import (
    ROOT,
    machine,
    paper,
    record_problems,
    table,
    time_solves,
    write_json,
)
from ndmpc.control.solver import NlpSolver


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "solver.json")
    args = ap.parse_args()
    sc = paper()
    problems, ctrls = record_problems(sc)
    problem = next(iter(ctrls.values())).problem
    solvers = {
        "fast path (sqp+daqp, jit)": (NlpSolver(problem, "sqp", sc.solver.max_iter, jit=True), True),
        "ipopt (CasADi defaults)": (NlpSolver(problem, "ipopt", 3000, jit=False, ipopt_defaults=True), False),
    }
    results = {name: time_solves(s, problems, warm_duals=duals) for name, (s, duals) in solvers.items()}
    base = results["fast path (sqp+daqp, jit)"]
    ref_cost = np.asarray(results["ipopt (CasADi defaults)"]["costs"])
    rows = []
    for name, r in results.items():
        rel = np.abs(np.asarray(r["costs"]) - ref_cost) / np.maximum(1.0, np.abs(ref_cost))
        r["cost_rel_diff_to_ipopt_p99"] = float(np.percentile(rel, 99))
        rows.append([name, r["p50_ms"], r["p99_ms"], r["max_ms"], f"{r['success']}/{r['solves']}",
                     r["p50_ms"] / base["p50_ms"], r["cost_rel_diff_to_ipopt_p99"]])
        del r["costs"]
    print(f"{len(problems)} local problems recorded from configs/paper.yaml ({sc.horizon=}, "
          f"{len(sc.vehicles)} agents), solved once each by every solver in this run")
    print(table(rows, ["solver", "p50 ms", "p99 ms", "max ms", "success", "p50 / fast", "cost rel diff p99"]))
    write_json(args.out, {"machine": machine(), "problems": len(problems), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
