"""One NMPC over all vehicles against the decentralized agents: the paper's computational claim.

    python -m benchmarks.centralized [--sizes 2 5 10 20] [--steps 100]

The centralised problem stacks every agent's cost (24) and constraints (25) (the same
expressions, :func:`ndmpc.control.problem.agent_terms`), with each leader's plan a decision
variable instead of a delayed broadcast, and the collision constraint (21) for every ordered
pair. It is solved by the same fast path (SQP + DAQP, exact Hessian, compiled; Ipopt retry)
each sample, on the same generated grid formations as ``benchmarks.scaling``. Prints, per N:
solve time per sample of the centralised controller, and of the decentralized agents both
as the sum over agents (one computer doing all the work: total CPU) and as the slowest agent
(N computers in parallel: the sample's wall time), with each flight's outcome.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

from benchmarks.common import ROOT, machine, table, write_json
from ndmpc.config import Scenario, parse_scenario
from ndmpc.control.controller import auxiliary_warm_start
from ndmpc.control.problem import agent_terms
from ndmpc.control.solver import NlpSolver
from ndmpc.flight.local import simulate
from ndmpc.formation.reference import reference_inputs
from ndmpc.model import (
    displacement,
    fallback_plan,
    horizontal_separations,
    step,
    wrap_angle,
)
from ndmpc.model import symbolic as sym
from ndmpc.output.metrics import count_violations
from ndmpc.scenarios import grid_scenario


class Centralised:
    """The stacked NLP for all vehicles of a scenario (rows as in :class:`World`: V0 first)."""

    def __init__(self, sc: Scenario) -> None:
        self.sc = sc
        n, p = len(sc.vehicles), sc.horizon
        self.n, self.p = n, p
        row = {v.id: i + 1 for i, v in enumerate(sc.vehicles)}
        Q = ca.SX.sym("q", 4, n + 1)  # current configurations, column 0 is V0
        U0 = ca.SX.sym("u0", 4, p)  # V0's known inputs
        UA = ca.SX.sym("ua", 4, n)  # inputs applied at k-1
        UP = ca.SX.sym("up", 4, n * max(p - 1, 1))  # previous plans u[k..k+p-2|k-1]
        U = [ca.SX.sym(f"U{i}", 4, p) for i in range(n)]
        A = [ca.SX.sym(f"a{i}", 4) for i in range(n)]
        S = [ca.SX.sym(f"s{i}", 4) for i in range(n)]
        f, g, lbg, ubg = 0, [], [], []
        r2 = sc.collision_radius_m**2
        for i, v in enumerate(sc.vehicles):
            j = row.get(v.leader, 0)
            d0 = sym.rotate_earth_to_body(Q[3, i + 1], Q[:, j] - Q[:, i + 1])
            u_lead = U0 if j == 0 else U[j - 1]
            prev = UP[:, i * (p - 1) : (i + 1) * (p - 1)] if p > 1 else None
            fi, rate, contr = agent_terms(sc, U[i], A[i], S[i], d0, ca.DM(v.offset), u_lead, UA[:, i], prev)
            f += fi
            for row_ in rate:
                g.append(row_)
                lbg += list(-sc.du_max)
                ubg += list(sc.du_max)
            g += contr
            lbg += [-np.inf] * p
            ubg += [0.0] * p
            for m in range(n):
                if m == i:
                    continue
                d_li = sym.rotate_earth_to_body(Q[3, i + 1], Q[:, m + 1] - Q[:, i + 1])
                g.append(ca.sumsqr(d_li[0:2] - U[i][0:2, 0]) - r2)
                lbg.append(0.0)
                ubg.append(np.inf)
        self.x = ca.vertcat(*[ca.vertcat(ca.reshape(U[i], -1, 1), A[i], S[i]) for i in range(n)])
        self.P = ca.vertcat(ca.reshape(Q, -1, 1), ca.reshape(U0, -1, 1), ca.reshape(UA, -1, 1), ca.reshape(UP, -1, 1))
        self.f, self.g = f, ca.vertcat(*g)
        self.lbg, self.ubg = np.array(lbg, float), np.array(ubg, float)
        per = np.concatenate([np.tile(-sc.u_max, p), np.full(4, -np.inf), np.zeros(4)])
        self.lbx = np.tile(per, n)
        self.ubx = np.tile(np.concatenate([np.tile(sc.u_max, p), np.full(4, np.inf), np.full(4, sc.safety.s_max)]), n)
        self.nx = 4 * p + 8

    def pack(self, q: np.ndarray, u0: np.ndarray, ua: np.ndarray, plans: np.ndarray) -> np.ndarray:
        """q (N+1, 4), u0 (p, 4), ua (N, 4), plans (N, p, 4) -> parameter vector (column-major)."""
        up = np.concatenate([plans[i, 1:].T for i in range(self.n)], axis=1) if self.p > 1 else np.zeros((4, self.n))
        return np.concatenate([q.T.ravel(order="F"), u0.T.ravel(order="F"), ua.T.ravel(order="F"), up.ravel(order="F")])


class _Problem:  # the minimal interface NlpSolver needs
    def __init__(self, c: Centralised) -> None:
        self.x, self.p, self.f, self.g = c.x, c.P, c.f, c.g
        self.lbx, self.ubx, self.lbg, self.ubg = c.lbx, c.ubx, c.lbg, c.ubg

    def hash(self) -> str:
        import hashlib

        return hashlib.sha256(f"central|{self.f}|{self.g}|{ca.__version__}".encode()).hexdigest()[:16]


def fly_centralised(sc: Scenario) -> dict:
    c = Centralised(sc)
    prob = _Problem(c)
    t0 = time.perf_counter()
    fast = NlpSolver(prob, "sqp", sc.solver.max_iter, jit=True)  # type: ignore[arg-type]
    rescue = NlpSolver(prob, "ipopt", 200, jit=True)  # type: ignore[arg-type]
    build_s = time.perf_counter() - t0
    n, p, K = c.n, c.p, sc.steps
    u0_all = reference_inputs(sc, K + p)
    q = np.array([sc.leader.start] + [v.start for v in sc.vehicles], float)
    qs = [q.copy()]
    plans = np.zeros((n, p, 4))
    ua = np.zeros((n, 4))
    x = np.zeros(n * c.nx)
    lam_x = lam_g = None
    wall, cpu, failures, applied = [], [], 0, []
    row = {v.id: i + 1 for i, v in enumerate(sc.vehicles)}
    rescues = 0
    for k in range(K):
        params = c.pack(q, u0_all[k : k + p], ua, plans)
        x0 = x.copy().reshape(n, c.nx)
        shifted = np.stack([np.vstack([pl[1:], pl[-1:]]) for pl in x0[:, : 4 * p].reshape(n, p, 4)])
        for i, v in enumerate(sc.vehicles):
            j = row.get(v.leader, 0)
            lead_plan = u0_all[k : k + p] if j == 0 else shifted[j - 1]
            d0 = displacement(q[j], q[i + 1])
            x0[i, : 4 * p] = shifted[i].ravel()
            x0[i, 4 * p : 4 * p + 4], x0[i, 4 * p + 4 :] = auxiliary_warm_start(
                d0, np.asarray(v.offset), shifted[i], lead_plan, sc.safety.d_contraction_m, sc.safety.s_max
            )
        x0 = x0.ravel()
        t_w, t_c = time.perf_counter(), time.process_time()
        res = fast.solve(params, x0, lam_x, lam_g)
        if not res.success:
            res = rescue.solve(params, x0)
            rescues += int(res.success)
        wall.append((time.perf_counter() - t_w) * 1e3)
        cpu.append((time.process_time() - t_c) * 1e3)
        if res.success:
            x, lam_x, lam_g = res.x, res.lam_x, res.lam_g
            plans = x.reshape(n, c.nx)[:, : 4 * p].reshape(n, p, 4).copy()
        else:
            failures += 1
            plans = np.stack([fallback_plan(plans[i], ua[i], sc.u_max, sc.du_max) for i in range(n)])
            lam_x = lam_g = None
        u = np.vstack(
            [
                u0_all[k],
                np.clip(plans[:, 0], np.maximum(-sc.u_max, ua - sc.du_max), np.minimum(sc.u_max, ua + sc.du_max)),
            ]
        )
        applied.append(u[1:])
        q = step(q, u)
        qs.append(q.copy())
        ua = u[1:]
    return {
        "wall_ms": wall,
        "cpu_ms": cpu,
        "failures": failures,
        "rescues": rescues,
        "q": np.asarray(qs),
        "u": np.asarray(applied),
        "build_s": build_s,
    }


def outcome(sc: Scenario, q: np.ndarray, u: np.ndarray) -> dict:
    row = {v.id: i + 1 for i, v in enumerate(sc.vehicles)}
    lead = [row.get(v.leader, 0) for v in sc.vehicles]
    d = displacement(q[:, lead], q[:, 1:])
    e = d - np.array([v.offset for v in sc.vehicles])[None]
    e[..., 3] = wrap_angle(e[..., 3])
    window = slice(max(0, len(q) - 50), len(q))
    sep = min(horizontal_separations(qk[1:]).min() for qk in q) if len(sc.vehicles) > 1 else float("inf")
    return {
        "final_position_m": float(np.max(np.linalg.norm(e[window, :, :3], axis=-1))),
        "min_separation_m": float(sep),
        "violations": count_violations(u, sc.u_max, sc.du_max),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[2, 5, 10, 20])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "centralized.json")
    args = ap.parse_args()
    rows, results = [], []
    for n in args.sizes:
        sc = parse_scenario(grid_scenario(n, steps=args.steps))
        cen = fly_centralised(sc)
        simulate(sc.model_copy(update={"steps": 1}))  # compile the agents' shape outside the timing
        rec = simulate(sc)
        dec_sum = np.nansum(rec.solve_ms, axis=1)
        dec_max = np.nanmax(rec.solve_ms, axis=1)
        o_c = outcome(sc, cen["q"], cen["u"])
        o_d = outcome(sc, rec.q, rec.u[:, 1:])
        r = {
            "n": n,
            "centralised_ms_p50": float(np.median(cen["wall_ms"])),
            "centralised_cpu_ms_p50": float(np.median(cen["cpu_ms"])),
            "centralised_failures": cen["failures"],
            "centralised_sqp_rescued_by_ipopt": cen["rescues"],
            "centralised_build_s": cen["build_s"],
            "decentralized_total_cpu_ms_p50": float(np.median(dec_sum)),
            "decentralized_parallel_ms_p50": float(np.median(dec_max)),
            "decentralized_failures": int(rec.fallback.sum()),
            "outcome_centralised": o_c,
            "outcome_decentralized": o_d,
        }
        results.append(r)
        rows.append(
            [
                n,
                r["centralised_ms_p50"],
                r["decentralized_total_cpu_ms_p50"],
                r["decentralized_parallel_ms_p50"],
                r["centralised_ms_p50"] / r["decentralized_parallel_ms_p50"],
                f"{o_c['final_position_m']:.3f} / {o_d['final_position_m']:.3f}",
                f"{o_c['min_separation_m']:.2f} / {o_d['min_separation_m']:.2f}",
                f"{cen['failures']} / {r['decentralized_failures']}",
            ]
        )
        print(f"N={n} done", file=sys.stderr)
    print(f"generated grid formations, {args.steps} samples; per-sample medians; centralised / decentralized")
    print(
        table(
            rows,
            [
                "N",
                "central ms",
                "decentr. total CPU ms",
                "decentr. slowest agent ms",
                "central / parallel",
                "final err m (c / d)",
                "min sep m (c / d)",
                "failures (c / d)",
            ],
        )
    )
    write_json(args.out, {"machine": machine(), "steps": args.steps, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
