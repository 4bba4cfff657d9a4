"""``ndmpc recover DIR``: a crashed flight's record from its journal (``DIR/flight.journal``):
metrics, trajectories, figures and a verified recording, covering every sample flown.

A supervisor killed by SIGKILL leaves a ``flight.rrd`` without its footer (``rerun rrd verify``
fails); it is kept beside as ``flight.rrd.partial`` and a new recording is written from the
record.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

from ndmpc.errors import UserError
from ndmpc.output.artefacts import write_artefacts
from ndmpc.output.journal import JOURNAL, read_journal


def recover(folder: Path, *, recording: bool = True) -> dict[str, Any]:
    """Rebuild ``folder``'s artefacts from its journal; returns the metrics."""
    journal = folder / JOURNAL
    if not journal.exists():
        raise UserError(f"recover: {folder} holds no {JOURNAL} (the supervisor writes it while it flies)")
    scenario, rec, meta = read_journal(journal)
    extra = {
        "recovered": {
            "from": JOURNAL,
            "samples": meta["samples"],
            "run_id": meta["run_id"],
            "torn_bytes": meta["torn_bytes"],
        }
    }
    metrics = write_artefacts(rec, scenario, folder, wall_s=float("nan"), extra=extra)
    if recording:
        rrd = folder / "flight.rrd"
        if rrd.exists() and not _verified(rrd):
            rrd.replace(folder / "flight.rrd.partial")
        if not rrd.exists():
            from ndmpc.output.rerun_log import Recorder

            recorder = Recorder(scenario, rrd, run_id=f"{meta['run_id']}-recovered")
            for k in range(rec.steps):
                recorder.sample(k, rec)
            recorder.finish(metrics)
    return metrics


def _verified(rrd: Path) -> bool:
    from ndmpc.output.viewer import _rerun

    res = subprocess.run([*_rerun(), "rrd", "verify", str(rrd)], capture_output=True, timeout=300)
    if res.returncode != 0:
        print(f"ndmpc recover: {rrd} does not verify; kept as flight.rrd.partial", file=sys.stderr)
    return res.returncode == 0
