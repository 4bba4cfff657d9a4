"""What the look-ahead row costs per solve (SPEC 7; ``options.lookahead_samples``).

    python -m benchmarks.lookahead [--out benchmarks/results/lookahead.json]

For each scenario (the paper's V in the robust formulation, and the suite's ``headon8``), the
nominal problems its agents met in a flight with the look-ahead (the default, 5 samples) are
recorded, then solved again in the same run by the fast path of that problem and by the fast
path of the same problem without the look-ahead rows (``lookahead_samples: 0``), from the same
parameters and warm starts (no warm multipliers: the rows differ). Prints p50 / p99 / max
per solve [ms] and how many succeeded.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.common import ROOT, machine, record_problems, table, time_solves, write_json
from ndmpc.config import load_scenario
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.problem import build_problem


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "lookahead.json")
    args = ap.parse_args()
    cases = {
        "paper (robust)": load_scenario(ROOT / "configs" / "paper.yaml"),
        "headon8": load_scenario(ROOT / "configs" / "suite" / "headon8.yaml"),
    }
    cases["paper (robust)"] = cases["paper (robust)"].model_copy(
        update={"options": cases["paper (robust)"].options.model_copy(update={"formulation": "robust"})}
    )
    rows, results = [], {}
    for name, sc in cases.items():
        problems, _ = record_problems(sc)
        without = sc.model_copy(update={"options": sc.options.model_copy(update={"lookahead_samples": 0})})
        n = sc.problem_others
        for label, scen in (("look-ahead 5", sc), ("look-ahead 0", without)):
            solver = CompiledSqp(build_problem(scen, n), scen.solver.max_iter)
            timed = time_solves(solver, problems, warm_duals=False)  # the two problems have other rows
            results[f"{name}: {label}"] = {k: v for k, v in timed.items() if k not in ("costs", "ok")}
            rows.append(
                [
                    name,
                    label,
                    len(problems),
                    timed["p50_ms"],
                    timed["p99_ms"],
                    timed["max_ms"],
                    f"{timed['success']}/{timed['solves']}",
                ]
            )
    print(table(rows, ["scenario", "problem", "problems", "p50 ms", "p99 ms", "max ms", "succeeded"]))
    write_json(args.out, {"machine": machine(), "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
