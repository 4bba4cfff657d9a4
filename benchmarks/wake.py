"""What a call costs its thread right after the thread slept: the machine's price of a wake.

    python -m benchmarks.wake [--calls 300]

A process of ``ndmpc fly`` sleeps between its messages, each sample; the first work after each
wake finds its caches and address translations cold where other processes ran meanwhile (and,
in a virtual machine, wherever its host ran others). This prints, for three calls an agent
makes every sample, the CPU its thread spends on one call (``time.thread_time``, median over
``--calls``) back to back and after sleeping 0.1, 1 and 10 ms (a paper sample is about 10 ms in
``fly``): a hash of a state's size, a tick decoded and authenticated, and a pure-Python loop of
about 50 us. Where the 10 ms column is many times the first, a flight's cost is the number of
wakes, not the work done per message (benchmarks/README.md, ``benchmarks.flight``).
"""

from __future__ import annotations

import argparse
import hashlib
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.common import ROOT, machine, table, write_json
from ndmpc.bus.auth import Keys
from ndmpc.bus.messages import decode_tick, encode_tick

GAPS_S = (0.0, 1e-4, 1e-3, 1e-2)


def _calls() -> dict[str, object]:
    supervisor = Keys.new_flight()
    agent = supervisor.for_role("agent3")
    q = np.array([1.0, 2.0, 3.0, 0.1])
    named = [(j, 9, bytes(16)) for j in range(5)]
    tick = encode_tick("run", 3, 10, q, q, named, keys=supervisor, sid="s" * 32, to="a" * 32)
    body = bytes(330)

    def loop() -> int:
        total = 0
        for i in range(1500):
            total += i
        return total

    return {
        "sha256 of 330 B": lambda: hashlib.sha256(body).digest(),
        "decode_tick (authenticated, 5 named)": lambda: decode_tick(
            tick, run="run", vid=3, keys=agent, steps=350, session="a" * 32
        ),
        "pure-Python loop": loop,
    }


def cost_us(call, gap_s: float, calls: int) -> float:
    """Median CPU of ``call`` on this thread [us], each call after sleeping ``gap_s``."""
    call()
    out = []
    for _ in range(calls):
        if gap_s:
            time.sleep(gap_s)
        t0 = time.thread_time()
        call()
        out.append((time.thread_time() - t0) * 1e6)
    return statistics.median(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "wake.json")
    args = ap.parse_args()
    rows, data = [], {}
    for name, call in _calls().items():
        us = [cost_us(call, gap, args.calls) for gap in GAPS_S]
        data[name] = dict(zip([f"{g * 1e3:g} ms" for g in GAPS_S], us, strict=True))
        rows.append([name, *us, us[-1] / us[0]])
    header = ["call [us of its thread's CPU]", *(f"after {g * 1e3:g} ms" for g in GAPS_S), "10 ms / back to back"]
    header[1] = "back to back"
    print(table(rows, header))
    write_json(args.out, {"machine": machine(), "calls": args.calls, "us": data})
    return 0


if __name__ == "__main__":
    sys.exit(main())
