"""How the distributed flight grows with the number of agents.

    python -m benchmarks.scaling [--sizes 5 10 25 50 100] [--steps 150] [--obstacles M] [--baseline REF]

For each N, a generated grid formation (``ndmpc make-scenario N``, the robust default; with
``--obstacles M``, M pillars scattered over its path, ``ndmpc make-scenario N --obstacles M``) is
flown by ``ndmpc simulate`` and by ``ndmpc fly`` (N agents + V0 + supervisor + router, all
separate processes, no Rerun recording) in the same run. Prints per-sample wall time of both,
the part of fly's sample that is messaging and synchronisation, launch to first sample, the
memory of an agent process (its peak resident set and its proportional set, read from
``/proc`` while it flies: :class:`AgentMemory`), how many agents loaded CasADi, CPU per agent
process and sample (and by part: ``benchmarks.common.agent_cpu_parts_us``), the collision
sets (largest, median), the bytes an agent receives per sample (its tick and the states it
hears, SPEC 8) and the size of a tick; then the ratios the data-plane issue sets targets on.
Writes JSON and a plot.

``--baseline REF`` flies the same sizes, in the same run, on the code of the git commit REF (a
worktree of it, ``benchmarks.common.at_commit``) and prints its table after this checkout's,
with this checkout's figures over the baseline's for the per-sample times, the CPU and the
memory. The sizes run one after another, this checkout's first: on a shared machine, compare
only figures of one run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from benchmarks.common import (
    AGENT_CPU_COLUMNS,
    ROOT,
    agent_cpu_parts_us,
    at_commit,
    flight_cpu_s,
    machine,
    table,
    write_json,
)
from ndmpc.config import parse_scenario
from ndmpc.flight.agent_process import proc_mib
from ndmpc.flight.local import simulate
from ndmpc.scenarios import grid_scenario, with_forest


class AgentMemory:
    """The agent processes' memory, read from outside while a flight runs (so that this
    checkout and a baseline are measured alike, whatever their agents report): per agent
    process, the last ``VmHWM`` (its own peak resident set; ``getrusage`` would add its
    launcher's, see ``ndmpc.flight.agent_process.peak_resident_mib``) and the largest ``Pss``
    (its private pages plus its share of those the agents share) seen, every ``every_s``."""

    def __init__(self, every_s: float = 1.0) -> None:
        self.peak: dict[int, float] = {}
        self.pss: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, args=(every_s,), daemon=True)
        self._thread.start()

    def _poll(self, every_s: float) -> None:
        while not self._stop.wait(every_s):
            for proc in Path("/proc").iterdir():
                if proc.name.isdigit():
                    self._read(proc)

    def _read(self, proc: Path) -> None:
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:  # gone meanwhile
            return
        if b"ndmpc" not in argv or b"agent" not in argv:
            return
        pid = int(proc.name)
        peak, pss = proc_mib(proc / "status", "VmHWM:"), proc_mib(proc / "smaps_rollup", "Pss:")
        if peak is not None:
            self.peak[pid] = peak
        if pss is not None:
            self.pss[pid] = max(self.pss.get(pid, 0.0), pss)

    def stop(self) -> tuple[list[float], list[float]]:
        self._stop.set()
        self._thread.join()
        return list(self.peak.values()), list(self.pss.values())


def fly_once(cfg: Path, out: Path, n: int) -> dict:
    memory = AgentMemory()
    try:
        res = subprocess.run(
            [sys.executable, "-m", "ndmpc", "fly", str(cfg), "--out", str(out), "--no-rerun"],
            capture_output=True,
            text=True,
            timeout=3600,
        )
    finally:
        peak, pss = memory.stop()
    if res.returncode != 0:
        metrics = out / "metrics.json"
        if not metrics.exists():
            raise RuntimeError(f"fly N={n} failed:\n{res.stdout[-3000:]}{res.stderr[-3000:]}")
        d = json.loads(metrics.read_text())["distributed"]  # a flight that ended early: a row that says so
        return {"failed": f"exit {res.returncode}, {d['stop_reason']} after sample {d['samples_flown']}"}
    if len(peak) != n:
        raise RuntimeError(f"fly N={n}: the memory of {len(peak)} agent processes was read, not {n}")
    m = json.loads((out / "metrics.json").read_text())
    agents = [
        json.loads(log.read_text().strip().splitlines()[-1]) for log in sorted((out / "logs").glob("agent_*.log"))
    ]
    return {
        "metrics": m,
        "peak_rss_mib": peak,
        "pss_mib": pss,
        # None for a baseline whose agents do not report it
        "casadi_loaded": [a.get("casadi_loaded") for a in agents],
        "agent_cpu_s": [a["cpu_s_flying"] for a in agents],
        "cpu_s": flight_cpu_s(out, m),
        "agent_cpu_parts_us": agent_cpu_parts_us(out),
    }


def measure(n: int, steps: int, obstacles: int, tmp: Path) -> dict:
    """simulate and fly of the generated grid of ``n`` agents; one row of the table."""
    data = grid_scenario(n, steps=steps)
    if obstacles:
        data = with_forest(data, obstacles)
    cfg = tmp / f"grid{n}.yaml"
    cfg.write_text(yaml.safe_dump(data))
    sc = parse_scenario(data)
    simulate(sc.model_copy(update={"steps": 1}))  # compile this shape once, outside the timing
    t0 = time.perf_counter()
    simulate(sc)
    sim_ms = (time.perf_counter() - t0) / sc.steps * 1e3
    r = fly_once(cfg, tmp / f"fly{n}", n)
    if "failed" in r:
        return {"n": n, "simulate_ms_per_sample": sim_ms, "failed": r["failed"]}
    d, m = r["metrics"]["distributed"], r["metrics"]
    row = {
        "n": n,
        "simulate_ms_per_sample": sim_ms,
        "fly_ms_per_sample": d["fly_s"] / sc.steps * 1e3,
        "messaging_ms_per_sample": d["messaging_ms_per_sample_p50"],
        "launch_to_first_sample_s": d["launch_to_first_sample_s"],
        "peak_rss_mib_per_agent": float(np.median(r["peak_rss_mib"])),
        "pss_mib_per_agent": float(np.median(r["pss_mib"])),
        "agents_with_casadi": None if None in r["casadi_loaded"] else sum(r["casadi_loaded"]),
        "bytes_sent_per_vehicle_sample": d["bytes_sent_per_vehicle_sample"],
        "bytes_received_per_agent_sample": d["bytes_received_per_agent_sample"],
        "tick_bytes_per_vehicle_sample": d["tick_bytes_per_vehicle_sample"],
        # from its first tick to its end (its start-up, waiting for N others, excluded)
        "agent_cpu_ms_per_sample": float(np.median(r["agent_cpu_s"])) / sc.steps * 1e3,
        # where it goes (None for a baseline whose agents do not report it)
        "agent_cpu_parts_us": r["agent_cpu_parts_us"],
        "collision_set_max": m["robust"]["collision_set"]["max"],
        "collision_set_median": m["robust"]["collision_set"]["median"],
        "solver_failures": m["solver"]["failures"],
        "deadline_misses": m["solver"]["deadline_misses"],
        "min_separation_m": m["min_separation_m"],
        # CPU the agents, V0 and the supervisor spent per sample (the router's is not
        # counted), and how many of the machine's cores that keeps busy
        "cpu_ms_per_sample": r["cpu_s"] / sc.steps * 1e3,
    }
    row["cores_busy"] = row["cpu_ms_per_sample"] / row["fly_ms_per_sample"]
    return row


COLUMNS = {
    "N": "n",
    "simulate ms/sample": "simulate_ms_per_sample",
    "fly ms/sample": "fly_ms_per_sample",
    "messaging ms": "messaging_ms_per_sample",
    "launch s": "launch_to_first_sample_s",
    "RSS MiB/agent": "peak_rss_mib_per_agent",
    "PSS MiB/agent": "pss_mib_per_agent",
    "agents w/ CasADi": "agents_with_casadi",
    "agent CPU ms/sample": "agent_cpu_ms_per_sample",
    "coll. set max/med": None,
    "B sent/veh": "bytes_sent_per_vehicle_sample",
    "B recv/agent": "bytes_received_per_agent_sample",
    "tick B": "tick_bytes_per_vehicle_sample",
    "CPU ms/sample": "cpu_ms_per_sample",
    "cores busy": "cores_busy",
    "failures/misses": None,
}
# the figures compared with the baseline's, this checkout's over the baseline's
COMPARED = (
    "simulate_ms_per_sample",
    "fly_ms_per_sample",
    "agent_cpu_ms_per_sample",
    "peak_rss_mib_per_agent",
    "pss_mib_per_agent",
)


def rows_of(results: list[dict]) -> list[list]:
    rows = []
    for row in results:
        if "failed" in row:  # N and simulate's figure, then why fly has none
            why = f"fly failed: {row['failed']}"
            rows.append([row["n"], row["simulate_ms_per_sample"], why, *"-" * (len(COLUMNS) - 3)])
            continue
        cells = {
            "coll. set max/med": f"{row['collision_set_max']}/{row['collision_set_median']:g}",
            "failures/misses": f"{row['solver_failures']}/{row['deadline_misses']}",
        }
        rows.append([cells[col] if key is None else row[key] for col, key in COLUMNS.items()])
    return rows


def report(results: list[dict], label: str) -> None:
    """This run's table and the ratios the data-plane and speed issues set targets on."""
    print(f"{label}:")
    print(table(rows_of(results), list(COLUMNS)))
    results = [r for r in results if "failed" not in r]
    parted = [r for r in results if r.get("agent_cpu_parts_us")]
    if parted:
        print("an agent's CPU in fly by part [us per agent-sample, median over the agents]:")
        rows = [[r["n"], *(r["agent_cpu_parts_us"][c] for c in AGENT_CPU_COLUMNS)] for r in parted]
        print(table(rows, ["N", *AGENT_CPU_COLUMNS]))
    by_n = {r["n"]: r for r in results}
    for key, a, b, what in (
        ("agent_cpu_ms_per_sample", 10, 100, "CPU per agent per sample"),
        ("bytes_received_per_agent_sample", 25, 100, "bytes an agent receives per sample"),
        ("tick_bytes_per_vehicle_sample", 5, 50, "tick size"),
    ):
        if a in by_n and b in by_n:
            print(f"{what}: N = {b} / N = {a} = {by_n[b][key] / by_n[a][key]:.2f}")
    ns = np.array([r["n"] for r in results], float)
    if len(ns) >= 2:
        for key, what in (
            ("fly_ms_per_sample", "fly per-sample time"),
            ("simulate_ms_per_sample", "simulate per-sample time"),
            ("cpu_ms_per_sample", "fly CPU per sample"),
        ):
            slope = np.polyfit(np.log(ns), np.log([r[key] for r in results]), 1)[0]
            print(f"{what} grows as N^{slope:.2f} over N = {int(ns[0])}..{int(ns[-1])}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[5, 10, 25, 50, 100])
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--obstacles", type=int, default=0, help="a forest of this many pillars over each grid's path")
    ap.add_argument("--baseline", metavar="REF", help="also fly the sizes on a git commit's code, in the same run")
    ap.add_argument("--json", action="store_true", help="print the rows as one JSON line (for --baseline)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "scaling.json")
    args = ap.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            results.append(measure(n, args.steps, args.obstacles, Path(tmp)))
            print(f"N={n} done", file=sys.stderr)
    if args.json:
        print(json.dumps(results))
        return 0
    print(f"generated grid formations, {args.steps} samples each; fly without recording")
    report(results, "this checkout")
    out: dict = {"machine": machine(), "steps": args.steps, "results": results}
    if args.baseline:
        argv = ["--json", "--steps", str(args.steps), "--obstacles", str(args.obstacles), "--sizes"]
        printed = at_commit(args.baseline, "benchmarks.scaling", [*argv, *map(str, args.sizes)])
        base = json.loads(printed.strip().splitlines()[-1])
        report(base, f"baseline {args.baseline}")
        ratios = [
            [r["n"], *(r[key] / b[key] if key in r and key in b else "-" for key in COMPARED)]
            for r, b in zip(results, base, strict=True)
        ]
        print(f"this checkout / baseline {args.baseline}:")
        print(table(ratios, ["N", *COMPARED]))
        out["baseline"] = {"ref": args.baseline, "results": base}
    write_json(args.out, out)
    plot([r for r in results if "failed" not in r], args.out.with_suffix(".png"))
    return 0


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in results]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(n, [r["fly_ms_per_sample"] for r in results], "o-", label="fly (distributed)")
    ax.plot(n, [r["simulate_ms_per_sample"] for r in results], "s-", label="simulate (one process)")
    ax.plot(n, [r["messaging_ms_per_sample"] for r in results], "^--", label="fly: messaging + sync")
    ax.set_xlabel("agents N")
    ax.set_ylabel("wall time per sample [ms]")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
