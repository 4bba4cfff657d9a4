"""The distributed flight against the single-process reference, in the same run.

    python -m benchmarks.flight [--config configs/paper.yaml] [--repeats 3] [--baseline CHECKOUT]

For each repeat: ``ndmpc simulate`` (in this process) and ``ndmpc fly`` (8 OS processes over
a Zenoh router on loopback). Prints the wall time of the flight proper (first sample to
last; fly's start-up reported separately), messaging and synchronisation per sample, launch
to first sample, CPU per sample, and bytes per vehicle per sample. Medians over the repeats.
Then where an agent process's CPU goes in ``fly``, per agent-sample (its endpoint's parts:
the tick decoded, the states heard taken, the decision, the state sent; the rest of its main
thread and of Zenoh's threads: ``benchmarks.common.AGENT_CPU_COLUMNS``), beside ``simulate``'s
wall time per agent-sample (the same decisions and the plant, in one process).

``--baseline CHECKOUT``: another checkout of this project with its own ``.venv`` (``git
worktree add /tmp/base <commit>``, then ``scripts/ndmpc --help`` there) whose ``ndmpc fly``
of the same config is flown alternately with this one's, in the same run: the comparison of
two versions on one noisy machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import AGENT_CPU_COLUMNS, ROOT, agent_cpu_parts_us, flight_cpu_s, machine, table, write_json
from ndmpc.config import load_scenario
from ndmpc.flight.local import simulate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "paper.yaml")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "flight.json")
    ap.add_argument("--baseline", type=Path, help="another checkout (with .venv) to fly alternately")
    args = ap.parse_args()
    base_fly_s, base_sample_ms, base_cpu_ms = [], [], []
    sc = load_scenario(args.config)
    simulate(sc.model_copy(update={"steps": 2}))  # warm the compile cache for both
    sim_s, fly_s, launch_s, msg_ms, comp_ms, sample_ms, sent_b, recv_b = [], [], [], [], [], [], [], []
    cpu_ms, cores = [], []  # CPU of all processes but the router per sample, and the cores it keeps busy
    parts: list[dict[str, float]] = []  # an agent's CPU by part [us per agent-sample], per repeat
    for r in range(args.repeats):
        t0 = time.perf_counter()
        simulate(sc)
        sim_s.append(time.perf_counter() - t0)
        with tempfile.TemporaryDirectory() as tmp:
            res = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "ndmpc",
                    "fly",
                    str(args.config),
                    "--out",
                    tmp,
                    "--run-id",
                    f"bench-{r}",
                    "--no-rerun",
                ],
                capture_output=True,
                text=True,
            )
            if res.returncode != 0:
                print(res.stdout + res.stderr, file=sys.stderr)
                return 1
            m = json.loads((Path(tmp) / "metrics.json").read_text())
            d = m["distributed"]
            cpu_ms.append(flight_cpu_s(Path(tmp), m) / sc.steps * 1e3)
            parts.append(agent_cpu_parts_us(Path(tmp)))
            cores.append(cpu_ms[-1] / (d["fly_s"] / sc.steps * 1e3))
        if args.baseline is not None:
            with tempfile.TemporaryDirectory() as tmp:
                res = subprocess.run(
                    [
                        str(args.baseline / ".venv" / "bin" / "python"),
                        "-m",
                        "ndmpc",
                        "fly",
                        str(args.baseline / "configs" / args.config.name),
                        "--out",
                        tmp,
                        "--run-id",
                        f"base-{r}",
                        "--no-rerun",
                    ],
                    capture_output=True,
                    text=True,
                    cwd=args.baseline,
                )
                if res.returncode != 0:
                    print(res.stdout + res.stderr, file=sys.stderr)
                    return 1
                bm = json.loads((Path(tmp) / "metrics.json").read_text())
                base_fly_s.append(bm["distributed"]["fly_s"])
                base_sample_ms.append(bm["distributed"]["sample_ms_p50"])
                base_cpu_ms.append(flight_cpu_s(Path(tmp), bm) / sc.steps * 1e3)
        fly_s.append(d["fly_s"])
        launch_s.append(d["launch_to_first_sample_s"])
        msg_ms.append(d["messaging_ms_per_sample_p50"])
        comp_ms.append(d["compute_ms_per_sample_p50"])
        sample_ms.append(d["sample_ms_p50"])
        sent_b.append(d["bytes_sent_per_vehicle_sample"])
        recv_b.append(d["bytes_received_per_agent_sample"])
    med = {
        k: float(np.median(v))
        for k, v in dict(
            simulate_s=sim_s,
            fly_s=fly_s,
            launch_to_first_sample_s=launch_s,
            messaging_ms_per_sample=msg_ms,
            compute_ms_per_sample=comp_ms,
            sample_ms=sample_ms,
            bytes_sent_per_vehicle_sample=sent_b,
            bytes_received_per_agent_sample=recv_b,
            cpu_ms_per_sample=cpu_ms,
            cores_busy=cores,
        ).items()
    }
    med["fly_over_simulate"] = med["fly_s"] / med["simulate_s"]
    if base_fly_s:
        med |= {
            "baseline_fly_s": float(np.median(base_fly_s)),
            "baseline_sample_ms": float(np.median(base_sample_ms)),
            "baseline_cpu_ms_per_sample": float(np.median(base_cpu_ms)),
        }
        med["fly_over_baseline"] = med["fly_s"] / med["baseline_fly_s"]
    print(
        f"{sc.name}: {sc.steps} samples, {len(sc.vehicles)} agents; medians of {args.repeats} repeats "
        "(fly without the Rerun recording)"
    )
    print(table([[k, v] for k, v in med.items()], ["figure", "value"]))
    agent_us = {c: float(np.median([p[c] for p in parts])) for c in AGENT_CPU_COLUMNS}
    simulate_us = med["simulate_s"] / (sc.steps * len(sc.vehicles)) * 1e6
    print("\nan agent's CPU in fly [us per agent-sample, median over agents and repeats]:")
    rows = [[c, agent_us[c]] for c in AGENT_CPU_COLUMNS] + [["simulate: wall per agent-sample", simulate_us]]
    print(table(rows, ["part", "us"]))
    med["agent_cpu_us_per_sample"] = agent_us
    med["simulate_us_per_agent_sample"] = simulate_us
    write_json(
        args.out,
        {
            "machine": machine(),
            "config": str(args.config.name),
            "repeats": args.repeats,
            "median": med,
            "raw": dict(
                simulate_s=sim_s, fly_s=fly_s, launch_s=launch_s, messaging_ms=msg_ms, baseline_fly_s=base_fly_s
            ),
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
