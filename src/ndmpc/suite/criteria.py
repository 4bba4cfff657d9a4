"""What a flight of the robustness suite must show (SPEC 7, the robust-flight issue), judged
from its metrics and record: one function per question, and :func:`judge` for all of them.

- **safe**: the minimum horizontal separation over the flight is at least ``d_safe``, and no
  vehicle came closer than ``d_safe / 2`` (its own radius) to an obstacle's surface, at a
  sample or between two (``min_obstacle_clearance_m``, SPEC 9);
- **no vehicle lost**: every follower (a dead agent's vehicle excepted: it hovers by design)
  is back in its place by the end of the flight: within 0.5 m and 0.3 rad over its last 10
  samples (:data:`ndmpc.output.metrics.END_WINDOW`), widened in a world of gusts and noise by
  what it moves a vehicle before it can answer (:func:`ndmpc.output.metrics.in_place_band`), or,
  over a faulty network, within a tenth of its initial position error. How long it took is a
  figure of its own (``reform_s``: from when every follower stayed in place), reported, not
  judged: a vehicle that re-forms late but re-forms is not lost, and a verdict on the edge of
  a window would flip on round-off;
- **within limits**: no box or rate violation in the applied inputs;
- **rarely desperate**: under 1 % of the solves end in the last resort.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ndmpc.config import Scenario
from ndmpc.output.metrics import IN_PLACE_POSITION_M, IN_PLACE_YAW_RAD, in_place_band
from ndmpc.output.record import FlightRecord

FINAL_POSITION_M = IN_PLACE_POSITION_M
FINAL_YAW_RAD = IN_PLACE_YAW_RAD
FAULTY_FRACTION = 0.1  # of the initial error, over a faulty network
LAST_RESORT_FRACTION = 0.01


def faulty_network(scenario: Scenario) -> bool:
    """Whether the scenario's network is anything but the paper's (a plain delay of one sample)."""
    net = scenario.network
    return bool(
        net.tau > 1
        or net.jitter
        or net.loss
        or net.burst_enter
        or net.duplicate
        or net.reorder
        or net.links
        or net.cuts
    )


def lost_vehicles(metrics: dict[str, Any], scenario: Scenario) -> list[int]:
    """The followers that did not reach their place (module docstring), dead agents excepted."""
    faulty = faulty_network(scenario)
    position, yaw = in_place_band(scenario)
    lost = []
    for vid, e in metrics["final_error"].items():
        if int(vid) in scenario.faults.dead_agents:
            continue
        pos = e["end_position_m"]
        near = pos < position or (faulty and pos < FAULTY_FRACTION * e["initial_position_m"])
        if not (near and e["end_yaw_rad"] < yaw):
            lost.append(int(vid))
    return lost


def judge(metrics: dict[str, Any], scenario: Scenario) -> dict[str, Any]:
    """Every criterion of the module docstring, and ``passed`` when all hold."""
    lost = lost_vehicles(metrics, scenario)
    checks = {
        "safe": metrics["min_separation_m"] >= scenario.safety.d_safe_m
        and metrics.get("min_obstacle_clearance_m", float("inf")) >= 0.5 * scenario.safety.d_safe_m,
        "no_vehicle_lost": not lost,
        "within_limits": metrics["violations"] == {"box": 0, "rate": 0},
        "rarely_desperate": metrics["robust"]["last_resort_fraction"] < LAST_RESORT_FRACTION,
    }
    return {**checks, "lost_vehicles": lost, "passed": all(checks.values())}


def reform_s(metrics: dict[str, Any], scenario: Scenario) -> float | None:
    """When the formation re-formed for good: the latest ``reform_s`` over the followers (dead
    agents excepted) [s]; None when one is not in place at the end."""
    times = [e["reform_s"] for vid, e in metrics["final_error"].items() if int(vid) not in scenario.faults.dead_agents]
    return None if None in times else max(times, default=0.0)


def along_the_tree(record: FlightRecord) -> list[dict[str, Any]]:
    """Per follower, in order of depth in the leader tree: its depth, its peak position error
    after the start (the transient it went through, samples 5 on) and its final error (the
    last 100 samples) [m]: a chain is string stable when these do not grow with depth."""
    e = record.d - record.d_des[None]
    pos = np.linalg.norm(e[..., :3], axis=-1)
    leader_of = {int(v): int(l) for v, l in zip(record.ids[1:], record.leaders[1:], strict=True)}

    def depth(vid: int) -> int:
        d = 0
        while vid != 0:
            vid, d = leader_of[vid], d + 1
        return d

    rows = []
    for n, vid in enumerate(record.ids[1:]):
        rows.append(
            {
                "vehicle": int(vid),
                "depth": depth(int(vid)),
                "peak_m": float(pos[5:, n].max(initial=0.0)),
                "final_m": float(pos[-100:, n].max()),
            }
        )
    return sorted(rows, key=lambda r: (r["depth"], r["vehicle"]))
