"""The robustness suite in full, in both formulations, in the same run.

    python -m benchmarks.suite [--jobs N] [--perturb K] [--out benchmarks/results/suite.json]

Flies every scenario of ``configs/suite/`` with the robust formulation (the default, as
shipped), as written and as K perturbed variants (:mod:`ndmpc.suite.perturb`, default 5: a
scenario passes when every variant passes), and once with the paper's (``options.formulation:
paper``), on a pool of worker processes; prints, per scenario and formulation, whether it
passed the suite's criteria (:mod:`ndmpc.suite.criteria`), the local solve's p50 / p99 [ms],
the failed solves and (robust) the variants passed and the worst figures over them; writes the
robust run's report (tables, robustness map, string stability) into ``benchmarks/results/suite/``
and every figure into the JSON file, with the environment it ran in.
"""

from __future__ import annotations

import argparse
import copy
import sys
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, machine, table, write_json
from ndmpc.suite.perturb import VARIANT_SEP, perturbed_jobs, scenario_verdicts
from ndmpc.suite.report import write_report
from ndmpc.suite.runner import Job, run_jobs
from ndmpc.suite.sources import scenario_jobs


def paper_variant(job: Job) -> Job:
    data = copy.deepcopy(job.scenario)
    data["options"]["formulation"] = "paper"
    data["options"]["effort_reference"] = None  # the paper's own: mu |u|^2
    return Job(f"{job.name}-paper", data)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: one per core)")
    ap.add_argument("--perturb", type=int, default=5, help="perturbed variants of each robust flight")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "suite.json")
    args = ap.parse_args()
    scenarios = scenario_jobs([])
    robust = perturbed_jobs(scenarios, args.perturb)
    rows = run_jobs(
        robust + [paper_variant(j) for j in scenarios],
        workers=args.jobs,
        on_row=lambda r: print(
            f"  {r['scenario']}: {'passed' if r['passed'] else 'FAILED'} ({r['wall_s']:.0f} s)",
            file=sys.stderr,
            flush=True,
        ),
    )
    by_name = {r["scenario"]: r for r in rows}
    summary = write_report([by_name[j.name] for j in robust], args.out.parent / "suite")
    verdicts = {v["scenario"]: v for v in scenario_verdicts([by_name[j.name] for j in robust])}
    table_rows = []
    for j in scenarios:
        v, r, p = verdicts[j.name], by_name[j.name], by_name[f"{j.name}-paper"]
        variants = [by_name[f"{j.name}{VARIANT_SEP}{i}"] for i in range(1, args.perturb + 1)] + [r]
        table_rows.append(
            [
                j.name,
                r["N"],
                f"{v['variants_passed']}/{v['variants']}",
                v["min_separation_m"],
                "-" if v["reform_s"] is None else round(v["reform_s"]),
                r["solve_ms_p50"],
                max(x["solve_ms_p99"] for x in variants),
                sum(x["failures"] for x in variants),
                v["last_resorts_max"],
                "yes" if p["passed"] else "NO",
                p["solve_ms_p50"],
                p["solve_ms_p99"],
                p["failures"],
            ]
        )
    print(
        table(
            table_rows,
            [
                "scenario",
                "N",
                "robust passed",
                "min sep m",
                "re-formed s",
                "p50 ms",
                "p99 ms",
                "failures",
                "last resorts (max)",
                "paper passed",
                "p50 ms",
                "p99 ms",
                "failures",
            ],
        )
    )
    rob = [by_name[j.name] for j in robust]
    pap = [by_name[f"{j.name}-paper"] for j in scenarios]
    totals = {
        "robust": {
            "scenarios_passed": summary["passed"],
            "scenarios": summary["scenarios"],
            "perturbed_variants": args.perturb,
            "flights": len(rob),
            "passed": sum(r["passed"] for r in rob),
            "failures": sum(r["failures"] for r in rob),
            "solves": sum(r["solves"] for r in rob),
            "last_resorts": sum(r["last_resorts"] for r in rob),
            "solve_ms_p50_median": float(np.median([r["solve_ms_p50"] for r in rob])),
            "solve_ms_p99_median": float(np.median([r["solve_ms_p99"] for r in rob])),
        },
        "paper": {
            "passed": sum(r["passed"] for r in pap),
            "failures": sum(r["failures"] for r in pap),
            "solves": sum(r["solves"] for r in pap),
            "solve_ms_p50_median": float(np.median([r["solve_ms_p50"] for r in pap])),
            "solve_ms_p99_median": float(np.median([r["solve_ms_p99"] for r in pap])),
        },
    }
    print(
        f"robust: {summary['passed']} of {summary['scenarios']} scenarios passed every variant "
        f"({totals['robust']['passed']} "
        f"of {len(rob)} flights), {totals['robust']['failures']} failed solves of "
        f"{totals['robust']['solves']}; paper: {totals['paper']['passed']} of {len(pap)} passed, "
        f"{totals['paper']['failures']} failed solves of {totals['paper']['solves']}"
    )
    for r in rows:
        r.pop("along_the_tree", None)
    write_json(args.out, {"machine": machine(), "summary": summary, "totals": totals, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
