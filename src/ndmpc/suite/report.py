"""What a suite leaves in its output folder: the table (``suite.csv``, ``suite.json``), the
robustness map (``robustness_map.png``: success over delay x loss, over N, and over wind x
lag) and the errors along the leader tree of its deepest formations (``string_stability.png``)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only
import matplotlib.pyplot as plt
import numpy as np

from ndmpc.output.metrics import strict_json
from ndmpc.suite.perturb import base_name, scenario_verdicts, suite_summary

COLUMNS = (
    "scenario",
    "variant",
    "formulation",
    "N",
    "tau",
    "jitter",
    "loss",
    "burst",
    "obstacles",
    "wind_mps",
    "gust_mps",
    "lag_s",
    "noise_m",
    "min_separation_m",
    "min_obstacle_clearance_m",
    "worst_final_position_m",
    "worst_final_yaw_rad",
    "worst_end_position_m",
    "worst_end_yaw_rad",
    "reform_s",
    "solves",
    "failures",
    "relaxations",
    "recoveries",
    "last_resorts",
    "lost_vehicles",
    "violations",
    "solve_ms_p50",
    "solve_ms_p99",
    "wall_s",
    "passed",
)
SCENARIO_COLUMNS = (
    "scenario",
    "variants",
    "variants_passed",
    "failed_variants",
    "passed",
    "min_separation_m",
    "worst_end_position_m",
    "reform_s",
    "last_resorts_max",
    "lost_vehicles_max",
)
STRING_DEPTH = 5  # formations with a leader chain at least this deep get a string-stability plot


def write_report(rows: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Write the tables (``suite.csv``: a row per flight, each variant its own;
    ``scenarios.csv``: a row per scenario over its variants), the map and the string-stability
    plot; returns the summary: a scenario passed when every variant of it passed
    (:func:`ndmpc.suite.perturb.scenario_verdicts`)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = [{**r, "variant": base_name(r["scenario"])[1]} for r in rows]
    _write_csv(out / "suite.csv", COLUMNS, rows)
    verdicts = scenario_verdicts(rows)
    _write_csv(out / "scenarios.csv", SCENARIO_COLUMNS, verdicts)
    summary = suite_summary(rows, verdicts)
    report = {"summary": summary, "scenarios": verdicts, "rows": rows}
    (out / "suite.json").write_text(json.dumps(strict_json(report), indent=2, allow_nan=False) + "\n")
    robustness_map(rows, out / "robustness_map.png")
    deep = [r for r in rows if max((v["depth"] for v in r["along_the_tree"]), default=0) >= STRING_DEPTH]
    if deep:
        string_stability(deep, out / "string_stability.png")
    return summary


def _write_csv(path: Path, columns: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _cell(row[k]) for k in columns})


def _cell(value: Any) -> Any:
    if isinstance(value, list):
        return " ".join(str(v) for v in value)
    return f"{value:.4g}" if isinstance(value, float) else value


def robustness_map(rows: list[dict[str, Any]], path: Path) -> None:
    """Left: the fraction of flights that passed for each (delay, loss) met; middle: over N;
    right: over the plant's wind and lag (SPEC 10)."""
    fig, (ax_net, ax_n, ax_w) = plt.subplots(1, 3, figsize=(18, 4.8), gridspec_kw={"width_ratios": [4, 3, 3]})
    _disturbance_panel(ax_w, rows)
    taus = sorted({r["tau"] + r["jitter"] for r in rows})
    losses = sorted({r["loss"] for r in rows})
    grid = np.full((len(losses), len(taus)), np.nan)
    counts = np.zeros_like(grid)
    for r in rows:
        i, j = losses.index(r["loss"]), taus.index(r["tau"] + r["jitter"])
        grid[i, j] = (0 if np.isnan(grid[i, j]) else grid[i, j] * counts[i, j]) + r["passed"]
        counts[i, j] += 1
        grid[i, j] /= counts[i, j]
    im = ax_net.imshow(grid, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    for i in range(len(losses)):
        for j in range(len(taus)):
            if counts[i, j]:
                ax_net.text(j, i, f"{grid[i, j]:.0%}\n({int(counts[i, j])})", ha="center", va="center", fontsize=8)
    ax_net.set_xticks(range(len(taus)), [str(t) for t in taus])
    ax_net.set_yticks(range(len(losses)), [f"{x:.0%}" for x in losses])
    ax_net.set_xlabel("worst delay tau + jitter [samples]")
    ax_net.set_ylabel("loss per message and link")
    ax_net.set_title("flights passed, by network")
    fig.colorbar(im, ax=ax_net, label="fraction passed")
    sizes = sorted({r["N"] for r in rows})
    passed = [np.mean([r["passed"] for r in rows if r["N"] == n]) for n in sizes]
    ax_n.bar([str(n) for n in sizes], passed, color=["tab:green" if p == 1 else "tab:red" for p in passed])
    for x, (n, p) in enumerate(zip(sizes, passed, strict=True)):
        ax_n.text(x, p + 0.02, str(sum(r["N"] == n for r in rows)), ha="center", fontsize=7)
    ax_n.set_ylim(0, 1.15)
    ax_n.set_xlabel("vehicles N")
    ax_n.set_ylabel("fraction passed")
    ax_n.set_title("flights passed, by size (the number: flights of that size)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _disturbance_panel(ax, rows: list[dict[str, Any]]) -> None:
    """The fraction of flights passed over the plant's wind (its mean plus its gusts'
    deviation [m/s]) and its velocity loop's lag [s] (SPEC 10; the number: flights there, over
    every localisation noise met): the robustness map of the world, beside the network's."""
    winds = sorted({round(r.get("wind_mps", 0) + r.get("gust_mps", 0), 3) for r in rows})
    lags = sorted({round(r.get("lag_s", 0), 3) for r in rows})
    grid = np.full((len(winds), len(lags)), np.nan)
    counts = np.zeros_like(grid)
    for r in rows:
        i = winds.index(round(r.get("wind_mps", 0) + r.get("gust_mps", 0), 3))
        j = lags.index(round(r.get("lag_s", 0), 3))
        grid[i, j] = (0 if np.isnan(grid[i, j]) else grid[i, j] * counts[i, j]) + r["passed"]
        counts[i, j] += 1
        grid[i, j] /= counts[i, j]
    ax.imshow(grid, origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto")
    for i in range(len(winds)):
        for j in range(len(lags)):
            if counts[i, j]:
                ax.text(j, i, f"{grid[i, j]:.0%}\n({int(counts[i, j])})", ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(lags)), [f"{x:g}" for x in lags])
    ax.set_yticks(range(len(winds)), [f"{x:g}" for x in winds])
    ax.set_xlabel("velocity loop's lag [s] (the largest axis)")
    ax.set_ylabel("wind: mean + gusts' deviation [m/s]")
    ax.set_title("flights passed, by the plant's wind and lag")


def string_stability(rows: list[dict[str, Any]], path: Path) -> None:
    """Per deep formation, each follower's peak transient and final error against its depth."""
    fig, (ax_peak, ax_final) = plt.subplots(1, 2, figsize=(12, 4.5), sharex=True)
    for r in rows:
        depth = [v["depth"] for v in r["along_the_tree"]]
        ax_peak.plot(depth, [v["peak_m"] for v in r["along_the_tree"]], "o-", ms=3, label=r["scenario"])
        ax_final.plot(depth, [v["final_m"] for v in r["along_the_tree"]], "o-", ms=3, label=r["scenario"])
    ax_peak.set_title("peak position error after the start [m]")
    ax_final.set_title("final position error, last 100 samples [m]")
    for ax in (ax_peak, ax_final):
        ax.set_xlabel("depth in the leader tree (1: follows V0)")
        ax.grid(True, alpha=0.3)
    ax_peak.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
