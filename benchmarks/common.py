"""Shared helpers for the benchmarks: recorded problems of a real flight, timing, tables."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ndmpc.config import Scenario, load_scenario
from ndmpc.control.agent import make_agents
from ndmpc.control.solver import NlpSolver
from ndmpc.flight.local import simulate
from ndmpc.provenance import environment

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class RecordedSolve:
    """One local problem as an agent met it in a flight: its parameters and warm start."""

    vehicle: int
    params: np.ndarray
    x0: np.ndarray
    lam_x0: np.ndarray | None
    lam_g0: np.ndarray | None
    cost: float


def record_problems(scenario: Scenario) -> tuple[list[RecordedSolve], dict]:
    """Fly ``scenario`` in one process and keep every local problem each agent solved; returns
    them and the agents' controllers."""
    recorded: list[RecordedSolve] = []
    agents = make_agents(scenario)
    for vid, agent in agents.items():
        solver = agent.controller.solver
        solve = solver.solve

        def wrapped(params, x0, lam_x0=None, lam_g0=None, _solve=solve, _vid=vid):
            res = _solve(params, x0, lam_x0, lam_g0)
            recorded.append(
                RecordedSolve(
                    _vid,
                    params.copy(),
                    x0.copy(),
                    None if lam_x0 is None else lam_x0.copy(),
                    None if lam_g0 is None else lam_g0.copy(),
                    res.f,
                )
            )
            return res

        solver.solve = wrapped
    simulate(scenario, agents=agents)
    return recorded, {vid: agent.controller for vid, agent in agents.items()}


def time_solves(solver: NlpSolver, problems: list[RecordedSolve], *, warm_duals: bool = True) -> dict:
    """Solve every recorded problem once; per-solve wall time [ms] and outcome."""
    ms, ok, costs = [], [], []
    for pr in problems:
        t0 = time.perf_counter()
        res = solver.solve(pr.params, pr.x0, pr.lam_x0 if warm_duals else None, pr.lam_g0 if warm_duals else None)
        ms.append((time.perf_counter() - t0) * 1e3)
        ok.append(bool(res.success))
        costs.append(res.f)
    a = np.asarray(ms)
    return {
        "p50_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "success": int(sum(ok)),
        "solves": len(problems),
        "costs": costs,
        "ok": ok,
    }


def flight_cpu_s(out: Path, metrics: dict) -> float:
    """CPU seconds the agents, V0 and the supervisor of a finished ``ndmpc fly`` in ``out``
    spent (each process's own count from session start to the end, in its log's last line;
    the router's is not included)."""
    total = metrics["distributed"]["supervisor_cpu_s"]
    for log in [*(out / "logs").glob("agent_*.log"), *(out / "logs").glob("leader*.log")]:
        total += json.loads(log.read_text().strip().splitlines()[-1])["cpu_s_flight"]
    return float(total)


#: an agent's CPU in ``fly``, per agent-sample: the parts its endpoint counts
#: (``ndmpc.bus.endpoint.CPU_PARTS``: the tick decoded on Zenoh's callback thread; the states
#: heard taken, the decision, its state sent on the main thread), the rest of the main thread's
#: (its loop, its waits), the rest of Zenoh's threads' (receiving, sending), the whole
AGENT_CPU_COLUMNS = ("tick", "states", "step", "send", "main, rest", "zenoh, rest", "total")


def agent_cpu_parts_us(out: Path) -> dict[str, float] | None:
    """Where the agents of a finished ``ndmpc fly`` in ``out`` spent their CPU [us per
    agent-sample, medians over the agents] (:data:`AGENT_CPU_COLUMNS`), from their logs' last
    lines; None where the agents do not report their parts (an older version's)."""
    agents = [json.loads(log.read_text().strip().splitlines()[-1]) for log in (out / "logs").glob("agent_*.log")]
    if not agents or any("cpu_s_parts" not in a for a in agents):
        return None
    per: dict[str, list[float]] = {c: [] for c in AGENT_CPU_COLUMNS}
    for a in agents:
        n = max(1, a["samples"])
        parts = a["cpu_s_parts"]
        on_main = parts["states"] + parts["step"] + parts["send"]
        figures = dict(parts)
        figures["main, rest"] = a["cpu_s_main"] - on_main
        figures["zenoh, rest"] = a["cpu_s_flying"] - a["cpu_s_main"] - parts["tick"]
        figures["total"] = a["cpu_s_flying"]
        for c in AGENT_CPU_COLUMNS:
            per[c].append(figures[c] / n * 1e6)
    return {c: float(np.median(v)) for c, v in per.items()}


def at_commit(ref: str, module: str, argv: list[str]) -> str:
    """Run this checkout's benchmark ``python -m module *argv`` on the code of the git commit
    ``ref`` (a worktree of it, its ``src`` first on ``PYTHONPATH``, so the processes a flight
    spawns import it too); returns its stdout. A baseline measured in the same run as this
    checkout's figures, on the same machine."""
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), ref], check=True)
        try:
            env = dict(os.environ, PYTHONPATH=f"{tree / 'src'}{os.pathsep}{ROOT}")
            res = subprocess.run(
                [sys.executable, "-m", module, *argv], env=env, cwd=ROOT, capture_output=True, text=True, check=False
            )
            if res.returncode != 0:
                raise RuntimeError(f"{module} on the baseline {ref} failed:\n{res.stderr[-3000:]}")
            return res.stdout
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "environment": environment(),
    }


def write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2) + "\n")


def table(rows: list[list], header: list[str]) -> str:
    cols = [header, *[[f"{c:.3f}" if isinstance(c, float) else str(c) for c in r] for r in rows]]
    widths = [max(len(r[i]) for r in cols) for i in range(len(header))]
    lines = [" | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in cols]
    lines.insert(1, "-+-".join("-" * w for w in widths))
    return "\n".join(lines)


def paper() -> Scenario:
    return load_scenario(ROOT / "configs" / "paper.yaml")
