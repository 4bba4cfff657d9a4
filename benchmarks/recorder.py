"""What the supervisor's Rerun recording costs, fed a whole flight as fast as it takes it.

    python -m benchmarks.recorder [--scenario configs/paper.yaml] [--repeats 5] [--baseline REF]

The scenario is flown once with ``simulate`` and its record saved; each repeat then feeds that
record, sample by sample, to a fresh :class:`~ndmpc.output.rerun_log.Recorder` writing a file
(what ``ndmpc fly`` does with every sample, without the flight around it) and prints, per
sample: the recorder thread's own CPU (``time.thread_time`` over its whole loop, the last
flush included), the process's CPU (the Rerun SDK's own threads too, which in ``fly`` take the
same two cores as the agents) and the wall time to the file's footer, and the file's size.
Each repeat runs in a process of its own (a fresh interpreter, as the supervisor is);
``--baseline REF`` alternates them with repeats on a git commit's code and prints both, medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import ROOT, at_commit, machine, table

FIGURES = ("thread CPU ms/sample", "process CPU ms/sample", "wall ms/sample", "file MB")


def measure(scenario_path: Path, record_path: Path) -> dict[str, float]:
    """One repeat: the record fed to a fresh recorder; the figures of :data:`FIGURES`."""
    from ndmpc.config import load_scenario
    from ndmpc.output.record import FlightRecord
    from ndmpc.output.rerun_log import Recorder

    sc = load_scenario(scenario_path)
    rec = FlightRecord.load(record_path)
    run = Recorder._run
    spent: list[float] = []

    def timed(self) -> None:  # the thread's CPU over its whole loop
        t0 = time.thread_time()
        try:
            run(self)
        finally:
            spent.append(time.thread_time() - t0)

    Recorder._run = timed
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "flight.rrd"
        p0, t0 = time.process_time(), time.perf_counter()
        recorder = Recorder(sc, rrd, run_id="bench")
        samples = rec.u.shape[0]
        for k in range(samples):
            recorder.sample(k, rec)
        recorder.finish({"bench": True})
        wall, cpu = time.perf_counter() - t0, time.process_time() - p0
        size = rrd.stat().st_size
    if recorder.errors:
        raise RuntimeError(f"the recorder failed {recorder.errors} samples: {recorder.last_error}")
    figures = (spent[0] / samples * 1e3, cpu / samples * 1e3, wall / samples * 1e3, size / 1e6)
    return dict(zip(FIGURES, figures, strict=True))


def one_repeat(scenario_path: Path, record_path: Path, baseline: str | None) -> dict[str, float]:
    """A repeat in a process of its own, on this checkout's code or on ``baseline``'s."""
    argv = ["--one", "--scenario", str(scenario_path), "--record", str(record_path)]
    if baseline:
        out = at_commit(baseline, "benchmarks.recorder", argv)
    else:
        out = subprocess.run(
            [sys.executable, "-m", "benchmarks.recorder", *argv], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "configs" / "paper.yaml")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--baseline", metavar="REF", help="also run a git commit's code, alternated, in the same run")
    ap.add_argument("--record", type=Path, help=argparse.SUPPRESS)  # a repeat's input (internal)
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # one repeat, as JSON (internal)
    args = ap.parse_args()
    if args.one:
        print(json.dumps(measure(args.scenario, args.record)))
        return 0
    from ndmpc.config import load_scenario
    from ndmpc.flight.local import simulate

    with tempfile.TemporaryDirectory() as tmp:
        record_path = Path(tmp) / "trajectories.npz"
        simulate(load_scenario(args.scenario)).save(record_path)
        labels = ["this checkout"] + ([args.baseline] if args.baseline else [])
        runs: dict[str, list[dict]] = {label: [] for label in labels}
        for _ in range(args.repeats):
            runs["this checkout"].append(one_repeat(args.scenario, record_path, None))
            if args.baseline:
                runs[args.baseline].append(one_repeat(args.scenario, record_path, args.baseline))
    m = machine()
    print(
        f"the recording of {args.scenario.name}, medians of {args.repeats} repeats; {m['processor']}, {m['cpus']} CPUs"
    )
    rows = [[f] + [statistics.median(r[f] for r in runs[label]) for label in labels] for f in FIGURES]
    print(table(rows, ["figure", *labels]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
