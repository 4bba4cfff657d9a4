"""Writing a finished (or interrupted) flight's artefacts into its output folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ndmpc.config import Scenario
from ndmpc.output.metrics import compute_metrics, write_metrics
from ndmpc.output.plots import figure3, figure4
from ndmpc.output.record import FlightRecord


def write_artefacts(
    record: FlightRecord, scenario: Scenario, out: str | Path, *, wall_s: float, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Write ``metrics.json``, ``trajectories.npz``, ``fig3.png`` and ``fig4.png`` into ``out``.

    The trajectories and metrics are written first, so an error in plotting loses no data.
    Returns the metrics.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = compute_metrics(record, scenario, wall_s=wall_s)
    if extra:
        metrics.update(extra)
    record.save(out / "trajectories.npz")
    write_metrics(metrics, out / "metrics.json")
    if record.steps >= 1:
        figure3(record, out / "fig3.png", scenario)
        figure4(record, out / "fig4.png")
    return metrics
