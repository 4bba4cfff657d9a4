"""Where an agent's sample goes in ``simulate``, phase by phase, at a small and a large size.

    python -m benchmarks.profile [--sizes 5 100] [--steps 40] [--baseline REF]

Each size is the generated grid formation (``ndmpc make-scenario N``, the robust default);
N = 5 is the paper's own scenario. The agents are built outside the timing; the flight's loop
is timed phase by phase by wrapping the functions that make each phase (exclusive time: a
phase's figure leaves out the phases it calls), then divided by the agent-samples flown:

- ``receive``: the inbox taking in what the links delivered (:meth:`Inbox.receive`);
- ``others``: the collision set and the others' predicted paths (``others_ahead``);
- ``parameters``: the rest of the parameters (the leader's and V0's predictions, who is out of
  hearing, packing);
- ``warm start``: the shifted plan and the auxiliary variables;
- ``solve``: the nominal solve, and the recovery, the rescue and the last resort where it fails;
- ``decide, rest``: the rest of a decision (the plan accepted, clipped, diagnostics);
- ``plant``: the sample closed (ground truth, the emulated network's send and due);
- ``loop, rest``: the remaining loop (broadcasts built, the calls themselves).

A wrapper costs about 1 us a call (measured against the loop's total without wrappers, printed
as ``unwrapped``, which includes the plant's set-up; ``median sample / N`` is the loop's median
sample without wrappers, divided by N: no set-up in it). ``--baseline REF`` runs the same in a
git worktree of REF (its ``src`` first on ``PYTHONPATH``) and prints both, this checkout first.
``--repeats R`` (with a baseline) alternates R runs of each, every run a process of its own, and
prints each figure's median over the R, and the median of the R paired ratios of the median
sample: on a machine whose speed drifts within minutes, pairs taken close together compare
better than one run of each.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np

from benchmarks.common import ROOT, at_commit, machine, table

PHASES = ("receive", "others", "parameters", "warm start", "solve", "decide, rest", "plant", "loop, rest")


class PhaseClock:
    """Exclusive wall time by phase: a wrapped call's time less its wrapped callees'."""

    def __init__(self) -> None:
        self.total: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[float] = []  # per open call: the time its wrapped callees took
        self._wrapped: list[tuple[object, str, object]] = []  # (owner, name, the original)

    def wrap(self, owner: object, name: str, phase: str) -> None:
        fn = getattr(owner, name)

        @functools.wraps(fn)
        def timed(*args, **kwargs):
            self._stack.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                took = time.perf_counter() - t0
                inner = self._stack.pop()
                self.total[phase] += took - inner
                self.calls[phase] += 1
                if self._stack:
                    self._stack[-1] += took

        self._wrapped.append((owner, name, fn))
        setattr(owner, name, timed)

    def restore(self) -> None:
        """Put every wrapped function back (the next size is timed without these wrappers)."""
        for owner, name, fn in reversed(self._wrapped):
            setattr(owner, name, fn)
        self._wrapped.clear()


def scenario_for(n: int, steps: int):
    from ndmpc.config import load_scenario, parse_scenario
    from ndmpc.scenarios import grid_scenario

    if n == 5:
        sc = load_scenario(ROOT / "configs" / "paper.yaml")
        return sc.model_copy(update={"steps": min(steps, sc.steps)})
    return parse_scenario(grid_scenario(n, steps=steps))


def profile(n: int, steps: int) -> dict:
    """The phases of ``simulate``'s loop for size n [us per agent-sample], and the loop's total
    with and without the wrappers."""
    import ndmpc.control.controller as controller
    from ndmpc.control.agent import make_agents
    from ndmpc.flight import local
    from ndmpc.formation.information import Inbox
    from ndmpc.plant.network import Network
    from ndmpc.plant.sample import Plant

    sc = scenario_for(n, steps)
    local.simulate(sc.model_copy(update={"steps": 1}))  # compiled once, outside the timing
    t0 = time.perf_counter()
    agents = make_agents(sc)
    build_s = time.perf_counter() - t0
    stamps: list[float] = []
    t0 = time.perf_counter()
    local.simulate(sc, agents=agents, progress=lambda k: stamps.append(time.perf_counter()))
    unwrapped = time.perf_counter() - t0
    sample_ms = float(np.median(np.diff(stamps))) * 1e3  # the loop's median sample: no set-up in it

    clock = PhaseClock()
    for owner, name, phase in (
        (Inbox, "receive", "receive"),
        (controller, "others_ahead", "others"),
        (controller.AgentController, "parameters", "parameters"),
        (controller.AgentController, "_warm_start", "warm start"),
        (controller.AgentController, "_solve_robust", "solve"),
        (controller.AgentController, "_solve", "solve"),
        (controller.AgentController, "_last_resort", "solve"),
        (controller.AgentController, "decide", "decide, rest"),
        (Plant, "close", "plant"),
        (Network, "due", "plant"),
        (local, "simulate", "loop, rest"),
    ):
        clock.wrap(owner, name, phase)
    agents = make_agents(sc)
    try:
        local.simulate(sc, agents=agents)
    finally:
        clock.restore()
    agent_samples = sum(len(a.controller.stats.solve_ms) for a in agents.values())
    us = {phase: clock.total[phase] / agent_samples * 1e6 for phase in PHASES}
    solves = sorted(ms for a in agents.values() for ms in a.controller.stats.solve_ms)
    return {
        "n": n,
        "agent_samples": agent_samples,
        "phases_us": us,
        "wrapped_us": sum(us.values()),
        "unwrapped_us": unwrapped / agent_samples * 1e6,
        "median_sample_us": sample_ms / n * 1e3,
        "solve_p50_us": solves[len(solves) // 2] * 1e3,
        "agents_built_s": build_s,
    }


def run_baseline(ref: str, sizes: list[int], steps: int) -> list[dict]:
    """This benchmark's figures for the commit ``ref``, run in a worktree of it."""
    out = at_commit(ref, "benchmarks.profile", ["--json", "--steps", str(steps), "--sizes", *map(str, sizes)])
    return json.loads(out.strip().splitlines()[-1])


def run_here(sizes: list[int], steps: int) -> list[dict]:
    """This benchmark's figures for this checkout, in a process of its own."""
    argv = [sys.executable, "-m", "benchmarks.profile", "--json", "--steps", str(steps), "--sizes", *map(str, sizes)]
    out = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def medians(runs: list[list[dict]]) -> list[dict]:
    """Each size's figures, the median over several runs of them (lists of one dict a size)."""
    out = []
    for by_size in zip(*runs, strict=True):
        merged = {key: statistics.median(r[key] for r in by_size) for key in by_size[0] if key != "phases_us"}
        merged["phases_us"] = {ph: statistics.median(r["phases_us"][ph] for r in by_size) for ph in PHASES}
        merged["n"] = by_size[0]["n"]
        out.append(merged)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 100])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--baseline", metavar="REF", help="also run a git commit's code, in the same run")
    ap.add_argument("--repeats", type=int, default=1, help="with --baseline: alternated runs of each, medians")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON line (for --baseline)")
    args = ap.parse_args()
    if args.json or not args.baseline or args.repeats <= 1:
        results = [profile(n, args.steps) for n in args.sizes]
        if args.json:
            print(json.dumps(results))
            return 0
        runs = [("this checkout", results)]
        if args.baseline:
            runs.append((args.baseline, run_baseline(args.baseline, args.sizes, args.steps)))
        ratios = None
    else:
        here, base = [], []
        for _ in range(args.repeats):
            here.append(run_here(args.sizes, args.steps))
            base.append(run_baseline(args.baseline, args.sizes, args.steps))
        runs = [("this checkout", medians(here)), (args.baseline, medians(base))]
        pairs = list(zip(here, base, strict=True))
        ratios = [
            statistics.median(h[i]["median_sample_us"] / b[i]["median_sample_us"] for h, b in pairs)
            for i in range(len(args.sizes))
        ]
    m = machine()
    what = f"medians of {args.repeats} alternated runs" if ratios else "one run"
    print(
        f"simulate's loop by phase [us per agent-sample], {args.steps} samples, {what}; "
        f"{m['processor']}, {m['cpus']} CPUs"
    )
    header = ["phase"] + [f"N={r['n']} {label}" for label, rs in runs for r in rs]
    rows = [[phase] + [r["phases_us"][phase] for _, rs in runs for r in rs] for phase in PHASES]
    rows.append(["all, wrapped"] + [r["wrapped_us"] for _, rs in runs for r in rs])
    rows.append(["all, unwrapped"] + [r["unwrapped_us"] for _, rs in runs for r in rs])
    rows.append(["all but the solve"] + [r["wrapped_us"] - r["phases_us"]["solve"] for _, rs in runs for r in rs])
    rows.append(["median sample / N"] + [r["median_sample_us"] for _, rs in runs for r in rs])
    rows.append(["solve p50"] + [r["solve_p50_us"] for _, rs in runs for r in rs])
    rows.append(["agents built [s]"] + [r["agents_built_s"] for _, rs in runs for r in rs])
    print(table(rows, header))
    if ratios:
        for n, r in zip(args.sizes, ratios, strict=True):
            print(f"N={n}: median sample / N, this checkout over {args.baseline}, median of the paired ratios: {r:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
