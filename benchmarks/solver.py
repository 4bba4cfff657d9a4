"""Per-solve time of the local problem on problems recorded from the paper flight.

    python -m benchmarks.solver [--out benchmarks/results/solver.json]

Every solver solves the same recorded problems (parameters and warm start as the agent met
them) in the same run: the fast path (SQP + DAQP, exact Hessian, the whole solver generated as C
and called through ctypes), the same SQP inside CasADi (compiled functions), CasADi Ipopt with
its default options, Ipopt tuned (compiled functions, warm start, small initial barrier),
do-mpc (what a user would reach for; it cannot express the auxiliary ``a``, ``S`` of
(25b)-(25d), so it solves a nearby problem, see ``benchmarks/dompc.py``) and scipy's SLSQP (an
SQP active-set method like the paper's MATLAB solver) on every ``--slsqp-every``-th problem;
do-mpc and scipy need the ``bench`` extra. Prints p50 / p99 / max per solve, the ratio to
the fast path, and how far each solver's cost is from Ipopt's.

Then the robust formulation (SPEC 7, every scenario's default but the paper's) on the same
scenario: the nominal problems its agents met (recorded from a robust flight of
``configs/paper.yaml``), solved by its fast path and by Ipopt in this run, beside the paper
formulation's fast path: the robust default's cost per solve against the paper's.

Then what stands behind the robust nominal solve (``--behind``, suite scenarios): the recovery
solve and the Ipopt rescue, timed as the agents of a ``simulate`` flight met them, beside the
nominal solves of the same flights, with how often each comes per nominal solve.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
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
from ndmpc.config import load_scenario
from ndmpc.control.agent import make_agents
from ndmpc.control.artefacts import expressions
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.solver import NlpSolver
from ndmpc.flight.local import simulate


class Slsqp:
    """scipy SLSQP on the same NLP, with CasADi-generated exact gradients and Jacobians."""

    def __init__(self, problem) -> None:
        from scipy.optimize import minimize

        self.minimize = minimize
        x, p = problem.x, problem.p
        self.fg = ca.Function("fg", [x, p], [problem.f, ca.gradient(problem.f, x)])
        self.gj = ca.Function("gj", [x, p], [problem.g, ca.jacobian(problem.g, x)])
        self.problem = problem

    def solve(self, params: np.ndarray, x0: np.ndarray) -> tuple[bool, float]:
        """Solve from ``x0``; returns (success, cost)."""
        pr = self.problem
        lo, hi = pr.lbg, pr.ubg
        fin_lo, fin_hi = np.isfinite(lo), np.isfinite(hi)

        def f(x):
            v, g = self.fg(x, params)
            return float(v), np.asarray(g).ravel()

        def cons(x):
            g = np.asarray(self.gj(x, params)[0]).ravel()
            return np.concatenate([g[fin_lo] - lo[fin_lo], hi[fin_hi] - g[fin_hi]])

        def cons_jac(x):
            J = np.asarray(ca.densify(self.gj(x, params)[1]))
            return np.vstack([J[fin_lo], -J[fin_hi]])

        bounds = [
            (a if np.isfinite(a) else None, b if np.isfinite(b) else None) for a, b in zip(pr.lbx, pr.ubx, strict=True)
        ]
        res = self.minimize(
            f,
            np.clip(x0, pr.lbx, pr.ubx),
            jac=True,
            method="SLSQP",
            bounds=bounds,
            constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
            options={"maxiter": 200, "ftol": 1e-10},
        )
        return bool(res.success), float(res.fun)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "solver.json")
    ap.add_argument("--slsqp-every", type=int, default=5, help="SLSQP solves every n-th problem (it is slow)")
    ap.add_argument(
        "--behind",
        nargs="+",
        default=["headon8", "headon12", "crossing_obstacle", "grid25"],
        help="suite scenarios whose recovery solves and Ipopt rescues are timed in flight",
    )
    args = ap.parse_args()
    sc = paper()
    problems, ctrls = record_problems(sc)
    problem = expressions(next(iter(ctrls.values())).problem)  # SLSQP evaluates its expressions
    tuned = {
        "ipopt": {
            "warm_start_init_point": "yes",
            "mu_init": 1e-3,
            "warm_start_bound_push": 1e-6,
            "warm_start_mult_bound_push": 1e-6,
            "tol": 1e-8,
        }
    }
    solvers = {
        "fast path (sqp+daqp as C, ctypes)": (CompiledSqp(problem, sc.solver.max_iter), True),
        "sqp+daqp in CasADi (compiled fns)": (NlpSolver(problem, "sqp", sc.solver.max_iter, jit=True), True),
        "ipopt (CasADi defaults)": (NlpSolver(problem, "ipopt", 3000, jit=False, ipopt_defaults=True), False),
        "ipopt tuned (jit, warm)": (NlpSolver(problem, "ipopt", 200, jit=True, options=tuned), True),
        # the reference of "the same solution": tight, and without Ipopt's default relaxation of
        # every bound by 1e-8 (which lowers its cost below the exact problem's)
        "ipopt reference (tol 1e-10, exact bounds)": (
            NlpSolver(
                problem,
                "ipopt",
                500,
                options={"ipopt": {"tol": 1e-10, "acceptable_tol": 1e-10, "bound_relax_factor": 0.0}},
            ),
            False,
        ),
    }
    results = {name: time_solves(s, problems, warm_duals=duals) for name, (s, duals) in solvers.items()}
    fast = solvers["fast path (sqp+daqp as C, ctypes)"][0]
    results["fast path (sqp+daqp as C, ctypes)"]["second_calls"] = fast.resolves  # see CompiledSqp.solve
    f, r = results["fast path (sqp+daqp as C, ctypes)"], results["ipopt reference (tol 1e-10, exact bounds)"]
    both = [i for i in range(len(problems)) if f["ok"][i] and r["ok"][i]]
    same = sum(abs(f["costs"][i] - r["costs"][i]) <= 1e-6 * max(1.0, abs(r["costs"][i])) for i in both)
    f["same_cost_as_reference"] = {"same": int(same), "compared": len(both)}
    try:
        slsqp = Slsqp(problem)
    except ImportError:
        print("scipy is not installed (pip install '.[bench]'): SLSQP skipped", file=sys.stderr)
    else:
        subset = problems[:: args.slsqp_every]
        ms, ok, costs = [], 0, []
        for pr in subset:
            t0 = time.perf_counter()
            success, cost = slsqp.solve(pr.params, pr.x0)
            ms.append((time.perf_counter() - t0) * 1e3)
            ok += int(success)
            costs.append(cost)
        a = np.asarray(ms)
        results[f"scipy SLSQP (every {args.slsqp_every}th)"] = {
            "p50_ms": float(np.median(a)),
            "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()),
            "success": ok,
            "solves": len(subset),
            "costs": costs,
            "subset_every": args.slsqp_every,
        }
    try:
        from benchmarks.dompc import DoMpcAgent

        agents = {v: DoMpcAgent(sc, problem) for v in sc.ids}
    except ImportError:
        print("do-mpc is not installed (pip install '.[bench]'): do-mpc skipped", file=sys.stderr)
    else:
        for agent in agents.values():  # its first make_step builds the solver: not timed
            agent.solve(problems[0].params)
        ms, ok = [], 0
        for pr in problems:  # each agent's controller sees its own problems in flight order
            t0 = time.perf_counter()
            ok += int(agents[pr.vehicle].solve(pr.params)[0])
            ms.append((time.perf_counter() - t0) * 1e3)
        a = np.asarray(ms)
        results["do-mpc (Ipopt; without (25b)-(25d))"] = {
            "p50_ms": float(np.median(a)),
            "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max()),
            "success": ok,
            "solves": len(problems),
            "costs": [float("nan")] * len(problems),
            "note": "a nearby problem: do-mpc cannot express the auxiliary a, S of (25b)-(25d)",
        }
    base = results["fast path (sqp+daqp as C, ctypes)"]
    ref_all = np.asarray(results["ipopt (CasADi defaults)"]["costs"])
    rows = []
    for name, r in results.items():
        ref_cost = ref_all[:: r.get("subset_every", 1)]
        rel = np.abs(np.asarray(r["costs"]) - ref_cost) / np.maximum(1.0, np.abs(ref_cost))
        r["cost_rel_diff_to_ipopt_p99"] = float(np.percentile(rel, 99))
        rows.append(
            [
                name,
                r["p50_ms"],
                r["p99_ms"],
                r["max_ms"],
                f"{r['success']}/{r['solves']}",
                r["p50_ms"] / base["p50_ms"],
                r["cost_rel_diff_to_ipopt_p99"],
            ]
        )
        del r["costs"]
        r.pop("ok", None)
    print(
        f"{len(problems)} local problems recorded from configs/paper.yaml ({sc.horizon=}, "
        f"{len(sc.vehicles)} agents), solved once each by every solver in this run"
    )
    print(table(rows, ["solver", "p50 ms", "p99 ms", "max ms", "success", "p50 / fast", "cost rel diff p99"]))
    print(
        f"fast path: {fast.resolves} solves needed the second call (complementarity), timed within their solve; "
        f"the same cost as the reference (1e-6 relative) on {same} of the {len(both)} problems both solved"
    )
    robust = robust_formulation(sc, results["fast path (sqp+daqp as C, ctypes)"], problem)
    in_flight = behind_the_nominal(args.behind)
    write_json(
        args.out,
        {"machine": machine(), "problems": len(problems), "results": results, "robust": robust, "behind": in_flight},
    )
    return 0


def behind_the_nominal(names: list[str]) -> dict:
    """The solves behind the robust nominal one, timed as the agents met them: each named suite
    scenario flown by ``simulate`` with every agent's nominal solver, recovery solver and Ipopt
    rescue wrapped in a timer. Prints, per kind, how many and how long (p50, p99, max), and how
    often per nominal solve."""
    times: dict[str, list[float]] = {"nominal": [], "recovery": [], "rescue (ipopt)": []}
    for name in names:
        sc = load_scenario(ROOT / "configs" / "suite" / f"{name}.yaml")
        agents = make_agents(sc)
        for agent in agents.values():
            c = agent.controller
            for kind, solver in (("nominal", c.solver), ("recovery", c.recovery), ("rescue (ipopt)", c.rescue)):
                if solver is None:
                    continue

                def timed(*args, _solve=solver.solve, _kind=kind, **kwargs):
                    t0 = time.perf_counter()
                    try:
                        return _solve(*args, **kwargs)
                    finally:
                        times[_kind].append((time.perf_counter() - t0) * 1e3)

                solver.solve = timed
        simulate(sc, agents=agents)
    nominal = max(1, len(times["nominal"]))
    rows, out = [], {}
    for kind, ms in times.items():
        a = np.asarray(ms) if ms else np.full(1, np.nan)
        out[kind] = {"solves": len(ms), "p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99))}
        out[kind]["max_ms"] = float(a.max())
        rows.append([kind, len(ms), len(ms) / nominal, out[kind]["p50_ms"], out[kind]["p99_ms"], out[kind]["max_ms"]])
    print(f"\nbehind the robust nominal solve, as the agents met them in simulate of {', '.join(names)}")
    print(table(rows, ["solve", "count", "per nominal solve", "p50 ms", "p99 ms", "max ms"]))
    return out


def robust_formulation(sc, paper_fast: dict, paper_problem) -> dict:
    """The robust formulation's nominal problems on the paper's scenario, fast path and Ipopt."""
    rsc = sc.model_copy(update={"options": sc.options.model_copy(update={"formulation": "robust"})})
    problems, ctrls = record_problems(rsc)
    problem = next(iter(ctrls.values())).problem
    solvers = {
        "robust: fast path (sqp+daqp as C, ctypes)": (CompiledSqp(problem, rsc.solver.max_iter), True),
        "robust: ipopt (CasADi defaults)": (NlpSolver(problem, "ipopt", 3000, ipopt_defaults=True), False),
    }
    out = {name: time_solves(s, problems, warm_duals=duals) for name, (s, duals) in solvers.items()}
    rows = [
        [
            "paper: fast path (the first table)",
            paper_fast["p50_ms"],
            paper_fast["p99_ms"],
            paper_fast["max_ms"],
            f"{paper_fast['success']}/{paper_fast['solves']}",
        ]
    ]
    for name, r in out.items():
        rows.append([name, r["p50_ms"], r["p99_ms"], r["max_ms"], f"{r['success']}/{r['solves']}"])
        del r["costs"], r["ok"]
    recoveries = sum(c.stats.recoveries for c in ctrls.values())
    print(
        f"\nthe robust formulation on the same scenario: {len(problems)} nominal problems "
        f"({problem.shape.n_x} variables, {problem.n_g} constraints; paper: {paper_problem.shape.n_x}, "
        f"{paper_problem.n_g}), "
        f"{recoveries} recovery solves in the flight"
    )
    print(table(rows, ["solver", "p50 ms", "p99 ms", "max ms", "success"]))
    return {"problems": len(problems), "recoveries": recoveries, "results": out}


if __name__ == "__main__":
    sys.exit(main())
