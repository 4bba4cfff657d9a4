"""Generated scenarios of any size, for scaling studies (``ndmpc make-scenario``).

A grid formation five vehicles wide, 20 m apart, flying behind V1: row 0 is
``V(col 0) V(col 1) V1 V(col 3) V(col 4)`` with the outer ones following their inner
neighbour, and every further vehicle following the head of its column in row 0 (a leader tree
of depth at most 4 below V0). Long chains are avoided on purpose: with the paper's formulation, the
transients grow from follower to follower, and in a 50-vehicle grid of 10-deep chains they
brought neighbours inside the collision radius, after which (21) is infeasible and the
fallback, which ignores collisions, let vehicles collide (seen with 14 m and 20 m spacing). Starts are the target positions perturbed by a seeded draw of at most
2 m horizontally (so every pair starts outside the 7.82 m collision radius), 3 m vertically
and 0.2 rad in yaw. V0 flies straight, turns by 0.005 rad/s for the middle third, and flies
straight again.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ndmpc.config import parse_scenario

SPACING_M = 20.0
WIDTH = 5
CENTRE = WIDTH // 2


def _grid(n: int) -> list[tuple[int, int]]:
    """(row, col) of vehicles 1..n: V1 at the centre of row 0, then filling outwards."""
    order = [CENTRE] + [c for d in range(1, CENTRE + 1) for c in (CENTRE - d, CENTRE + d)]
    cells = [(r, c) for r in range((n + WIDTH - 1) // WIDTH + 1) for c in order]
    return cells[:n]


def grid_scenario(n: int, *, steps: int = 150, seed: int = 0, name: str | None = None) -> dict[str, Any]:
    """The scenario mapping (as YAML would give it) for ``n`` vehicles."""
    if n < 1:
        raise ValueError("n must be at least 1")
    rng = np.random.default_rng(seed)
    cells = _grid(n)
    vid_at = {cell: i + 1 for i, cell in enumerate(cells)}
    pos = {i + 1: np.array([-SPACING_M * r, SPACING_M * (c - CENTRE)]) for i, (r, c) in enumerate(cells)}
    vehicles = []
    for vid, (r, c) in zip(range(1, n + 1), cells, strict=True):
        if vid == 1:
            leader = 0
        elif r == 0:
            leader = vid_at[(0, c + 1 if c < CENTRE else c - 1)]
        else:  # the column's head in row 0: a shallow tree (depth <= 4), no long chains
            leader = vid_at[(0, c)]
        offset = [0.0, 0.0, 0.0, 0.0] if leader == 0 else [*(pos[leader] - pos[vid]).tolist(), 0.0, 0.0]
        jitter = rng.uniform(-1, 1, 4) * [2.0 / np.sqrt(2), 2.0 / np.sqrt(2), 3.0, 0.2]
        start = [float(pos[vid][0] + jitter[0] - 3.0), float(pos[vid][1] + jitter[1]), float(10.0 + jitter[2]),
                 float(jitter[3])]
        vehicles.append({"id": vid, "leader": leader, "offset": [float(x) for x in offset], "start": start})
    third = max(1, steps // 3)
    data = {
        "name": name or f"grid{n}",
        "sample_time_s": 1.0,
        "steps": steps,
        "horizon": 3,
        "seed": seed,
        "limits": {"v_max": [2.5, 2.5, 2.5, 0.075], "a_max": [0.25, 0.25, 0.25, 0.005]},
        "weights": {"rho": [10, 10, 10, 200], "nu": 0.5, "mu": 0.5, "sigma": 1.0, "lambda": 0.4},
        "safety": {"d_safe_m": 0.75, "d_contraction_m": 0.5},
        "leader": {
            "start": [0.0, 0.0, 10.0, 0.0],
            "reference": [
                {"until_step": third, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
                {"until_step": 2 * third, "speed_mps": 1.0, "yaw_rate_rps": 0.005},
                {"until_step": steps, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
            ],
        },
        "vehicles": vehicles,
    }
    parse_scenario(data, source=data["name"])  # refuse here rather than at flight time
    return data
