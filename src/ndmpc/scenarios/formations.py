"""Generated formations of any size (``ndmpc make-scenario``) and the suite's encounters.

A grid formation five vehicles wide, 20 m apart, flying behind V1: row 0 is
``V(col 0) V(col 1) V1 V(col 3) V(col 4)`` with the outer ones following their inner
neighbour, and every further vehicle following the head of its column in row 0 (a leader tree
of depth at most 4 below V0). Long chains are avoided on purpose: with the paper's formulation, the
transients grow from follower to follower, and in a 50-vehicle grid of 10-deep chains they
brought neighbours inside the collision radius, after which (21) is infeasible and the
fallback, which ignores collisions, let vehicles collide (seen with 14 m and 20 m spacing).
Starts are the target positions perturbed by a seeded draw of at most 2 m horizontally (so
every pair starts outside the 7.82 m collision radius), 3 m vertically and 0.2 rad in yaw.
V0 flies straight, turns by 0.005 rad/s for the middle third, and flies straight again,
ramping its speed and yaw rate at a tenth of the vehicles' limits.

Also here: long chains, a binary tree, vehicles that must cross, the encounters
(:func:`encounter_scenarios`: head-on groups of 2 to 10 a side, crossings at several angles,
swaps of places), a dead agent in the path, and the paper's V over delays, jitter and losses.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ndmpc.config import parse_scenario

SPACING_M = 20.0
WIDTH = 5
CENTRE = WIDTH // 2


# the paper's vehicles, weights and safety distances (configs/paper.yaml), shared by every
# generated scenario
PAPER_LIMITS = {"v_max": [2.5, 2.5, 2.5, 0.075], "a_max": [0.25, 0.25, 0.25, 0.005]}
PAPER_WEIGHTS = {"rho": [10, 10, 10, 200], "nu": 0.5, "mu": 0.5, "sigma": 1.0, "lambda": 0.4}
PAPER_SAFETY = {"d_safe_m": 0.75, "d_contraction_m": 0.5}
# V0 cruises, turns left by 0.01 rad/s for 200 s (115 degrees), cruises again (the paper's)
PAPER_REFERENCE = [
    {"until_step": 60, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
    {"until_step": 260, "speed_mps": 1.0, "yaw_rate_rps": 0.01},
    {"until_step": 1000, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
]


def _base(
    name: str, *, steps: int, seed: int, reference: list[dict], vehicles: list[dict], **sections: Any
) -> dict[str, Any]:
    """A scenario mapping with the paper's vehicles (limits, weights, safety, Ts = 1 s, p = 3)."""
    return {
        "name": name,
        "sample_time_s": 1.0,
        "steps": steps,
        "horizon": 3,
        "seed": seed,
        "limits": PAPER_LIMITS,
        "weights": PAPER_WEIGHTS,
        "safety": PAPER_SAFETY,
        **sections,
        "leader": {"start": [0.0, 0.0, 10.0, 0.0], "reference": reference},
        "vehicles": vehicles,
    }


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
        start = [
            float(pos[vid][0] + jitter[0] - 3.0),
            float(pos[vid][1] + jitter[1]),
            float(10.0 + jitter[2]),
            float(jitter[3]),
        ]
        vehicles.append({"id": vid, "leader": leader, "offset": [float(x) for x in offset], "start": start})
    third = max(1, steps // 3)
    reference = [
        {"until_step": third, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
        {"until_step": 2 * third, "speed_mps": 1.0, "yaw_rate_rps": 0.005},
        {"until_step": steps, "speed_mps": 1.0, "yaw_rate_rps": 0.0},
    ]
    data = _base(name or f"grid{n}", steps=steps, seed=seed, reference=reference, vehicles=vehicles)
    # the formation turns rigidly about V0: its last row, 20 m a row behind, accelerates sideways
    # that many times V0's yaw acceleration; V0 ramps at a tenth of its limits so that 20 rows
    # (N = 100) stay within a_max (the paper's ramp, half the limits, would ask 0.95 m/s^2)
    data["leader"]["accel_fraction"] = 0.1
    parse_scenario(data, source=data["name"])  # refuse here rather than at flight time
    return data


def _vehicles_at(
    targets: dict[int, tuple[float, float]],
    leaders: dict[int, int],
    starts: dict[int, list[float]],
    heights: dict[int, float] | None = None,
) -> list[dict[str, Any]]:
    """Vehicles from their target places in V0's frame (x ahead, y left [m]) and their leaders:
    each offset is the leader's place seen from the follower (followers fly with V0's heading),
    V1's is zero. ``heights`` (m above V0) default to 0."""
    heights = heights or {}
    out = []
    for vid in sorted(targets):
        lead = leaders[vid]
        if lead == 0:
            offset = [0.0, 0.0, 0.0, 0.0]
        else:
            dx = targets[lead][0] - targets[vid][0]
            dy = targets[lead][1] - targets[vid][1]
            offset = [float(dx), float(dy), float(heights.get(lead, 0.0) - heights.get(vid, 0.0)), 0.0]
        out.append({"id": vid, "leader": lead, "offset": offset, "start": [float(v) for v in starts[vid]]})
    return out


def _perturbed(rng: np.random.Generator, x: float, y: float, z: float = 10.0, size: float = 1.0) -> list[float]:
    """A start near (x, y, z): at most ``size`` m off horizontally, 2 m vertically, 0.15 rad in yaw."""
    j = rng.uniform(-1, 1, 4) * [size / np.sqrt(2), size / np.sqrt(2), 2.0, 0.15]
    return [x + j[0], y + j[1], z + j[2], j[3]]


def chain_scenario(n: int, *, spacing_m: float = 10.0, steps: int = 400, seed: int = 0) -> dict[str, Any]:
    """A column of ``n``: V1 follows V0, Vi follows V(i-1) ``spacing_m`` behind it (a leader
    chain as deep as the formation), on the paper's reference; starts a metre or two off."""
    rng = np.random.default_rng(seed)
    targets = {i: (-spacing_m * (i - 1), 0.0) for i in range(1, n + 1)}
    starts = {i: _perturbed(rng, targets[i][0] - 3.0, targets[i][1], size=2.0) for i in targets}
    vehicles = _vehicles_at(targets, {i: i - 1 for i in targets}, starts)
    data = _base(f"chain{n}", steps=steps, seed=seed, reference=PAPER_REFERENCE, vehicles=vehicles)
    # a rigid column turns about V0: its tail, spacing_m (n - 1) behind, accelerates sideways
    # that many times V0's yaw acceleration; the paper's ramp (half the yaw rate limit a second)
    # would ask 0.47 m/s^2 of a 20-vehicle tail, beyond a_max: V0 ramps at a tenth instead
    data["leader"]["accel_fraction"] = 0.1
    return checked(data)


def tree_scenario(depth: int = 3, *, spacing_m: float = 12.0, steps: int = 300, seed: int = 0) -> dict[str, Any]:
    """A binary leader tree ``depth`` levels below V1 (2^(depth+1) - 1 vehicles) in an arrowhead:
    each vehicle follows its parent, its children flying ``spacing_m`` behind, spread left and
    right so that each level is ``spacing_m`` apart."""
    rng = np.random.default_rng(seed)
    targets, leaders = {1: (0.0, 0.0)}, {1: 0}
    level = [1]
    for d in range(1, depth + 1):
        nxt = []
        for j, parent in enumerate(level):
            for side in (0, 1):
                vid = len(targets) + 1
                index = 2 * j + side  # 0 .. 2^d - 1 across the level
                targets[vid] = (-spacing_m * d, spacing_m * (index - (2**d - 1) / 2))
                leaders[vid] = parent
                nxt.append(vid)
        level = nxt
    starts = {i: _perturbed(rng, targets[i][0] - 4.0, targets[i][1], size=2.0) for i in targets}
    n = len(targets)
    return checked(
        _base(
            f"tree{n}",
            steps=steps,
            seed=seed,
            reference=PAPER_REFERENCE,
            vehicles=_vehicles_at(targets, leaders, starts),
        )
    )


def crossing_scenario(n: int = 6, *, width_m: float = 60.0, steps: int = 250, seed: int = 0) -> dict[str, Any]:
    """``n`` vehicles abreast, each starting on the side where another must end: the targets
    are the starts mirrored left to right, so every vehicle crosses the formation's centre
    line (V1 in the middle of the row, the others following it)."""
    rng = np.random.default_rng(seed)
    ys = np.linspace(-width_m / 2, width_m / 2, n)
    targets = {i + 1: (-10.0, float(ys[i])) for i in range(n)}
    starts = {i + 1: _perturbed(rng, -10.0, float(-ys[i]), size=1.0) for i in range(n)}
    leaders = {1: 0, **dict.fromkeys(range(2, n + 1), 1)}
    reference = [{"until_step": steps, "speed_mps": 0.5, "yaw_rate_rps": 0.0}]
    return checked(
        _base(
            f"crossing{n}", steps=steps, seed=seed, reference=reference, vehicles=_vehicles_at(targets, leaders, starts)
        )
    )


def _led_by_v1(
    name: str,
    rng: np.random.Generator,
    places: list[tuple[int, tuple[float, float], tuple[float, float]]],
    *,
    steps: int,
    seed: int,
) -> dict[str, Any]:
    """An encounter scenario: V1 at V0's place (its start a draw near it, first), and each
    ``(id, target, start)`` of ``places`` following V1, its start a draw near the given one (in
    that order: the draws are the scenario's); V0 cruises at 0.5 m/s."""
    targets, starts, leaders = {1: (0.0, 0.0)}, {1: _perturbed(rng, -2.0, 0.0)}, {1: 0}
    for vid, target, start in places:
        targets[vid] = (float(target[0]), float(target[1]))
        starts[vid] = _perturbed(rng, float(start[0]), float(start[1]))
        leaders[vid] = 1
    reference = [{"until_step": steps, "speed_mps": 0.5, "yaw_rate_rps": 0.0}]
    vehicles = _vehicles_at(targets, leaders, starts)
    return checked(_base(name, steps=steps, seed=seed, reference=reference, vehicles=vehicles))


def head_on_scenario(per_group: int = 4, *, gap_m: float = 80.0, steps: int = 250, seed: int = 0) -> dict[str, Any]:
    """Two groups that must pass through each other head-on: group A starts ``gap_m / 2`` ahead
    of V0 and belongs ``gap_m / 2`` behind it, group B the other way round, in one lane (each a
    line abreast, 12 m apart; V1 leads both from V0's place)."""
    rng = np.random.default_rng(seed)
    half = gap_m / 2
    ys = 12.0 * (np.arange(per_group) - (per_group - 1) / 2)
    places = [
        (2 + group * per_group + j, (target_x, y), (start_x, y))
        for group, (start_x, target_x) in enumerate(((half, -half), (-half, half)))
        for j, y in enumerate(ys)
    ]
    return _led_by_v1(f"headon{2 * per_group}", rng, places, steps=steps, seed=seed)


def crossing_angle_scenario(
    angle_deg: float, per_group: int = 3, *, half_m: float = 40.0, steps: int = 250, seed: int = 0
) -> dict[str, Any]:
    """Two groups whose paths cross at ``angle_deg`` (180: head-on, 90: at right angles): group
    A flies from ``half_m`` ahead of the crossing point to ``half_m`` behind it (in V0's frame),
    group B along A's direction turned by the angle; each a line abreast, 12 m apart, centred on
    the crossing point, which is V1's place (V1 leads both from V0's). At small angles the two
    lines would start on top of each other: ``half_m`` grows until they start 12 m apart."""
    if not 0 < angle_deg <= 180:
        raise ValueError(f"angle_deg {angle_deg}: a crossing's angle is in (0, 180] degrees")
    rng = np.random.default_rng(seed)
    lanes = 12.0 * (np.arange(per_group) - (per_group - 1) / 2)
    half_m = max(half_m, (lanes[-1] + 12.0) / np.sin(np.radians(angle_deg) / 2))
    places = []
    for group, turn in enumerate((0.0, np.radians(angle_deg))):
        heading = np.array([-np.cos(turn), -np.sin(turn)])  # the direction of travel
        side = np.array([-heading[1], heading[0]])
        for j, lane in enumerate(lanes):
            places.append((2 + group * per_group + j, half_m * heading + lane * side, -half_m * heading + lane * side))
    return _led_by_v1(f"cross{round(angle_deg)}x{per_group}", rng, places, steps=steps, seed=seed)


SWAPS = ("pairs", "rotate", "reverse")


def swap_scenario(kind: str, n: int = 6, *, spacing_m: float = 14.0, steps: int = 250, seed: int = 0) -> dict[str, Any]:
    """A line abreast of ``n`` followers behind V1 whose vehicles start in each other's places:
    ``pairs`` (neighbours swap: head-on encounters 14 m apart), ``rotate`` (each starts in the
    next one's place, the last in the first's: one long crossing against many short ones),
    ``reverse`` (the line mirrored: every vehicle crosses the centre)."""
    if kind not in SWAPS:
        raise ValueError(f"swap {kind!r}: one of {', '.join(SWAPS)}")
    rng = np.random.default_rng(seed)
    ys = spacing_m * (np.arange(n) - (n - 1) / 2)
    places = list(range(n))
    if kind == "pairs":
        start_of = [j ^ 1 if (j ^ 1) < n else j for j in places]
    elif kind == "rotate":
        start_of = [(j + 1) % n for j in places]
    else:
        start_of = places[::-1]
    line = [(j + 2, (-15.0, ys[j]), (-15.0, ys[start_of[j]])) for j in places]
    return _led_by_v1(f"swap_{kind}{n}", rng, line, steps=steps, seed=seed)


def encounter_scenarios() -> dict[str, dict[str, Any]]:
    """The encounters of the suite, each kind over its sizes and angles: head-on groups of 2 to
    10 a side, crossings at 45, 90 and 135 degrees, swaps of places in a line abreast."""
    out: dict[str, dict[str, Any]] = {}
    for per_group in range(2, 11):
        sc = head_on_scenario(per_group)
        out[sc["name"]] = sc
    for angle in (45, 90, 135):
        for per_group in (2, 4):
            sc = crossing_angle_scenario(angle, per_group)
            out[sc["name"]] = sc
    for kind in SWAPS:
        sc = swap_scenario(kind)
        out[sc["name"]] = sc
    return out


def dead_agent_scenario(*, steps: int = 300, seed: int = 0) -> dict[str, Any]:
    """The paper's V, and a sixth vehicle whose agent is dead (``faults.dead_agents``): it hovers
    80 m ahead of V0 in the formation's path, sends nothing, and the V must pass it by."""
    rng = np.random.default_rng(seed)
    targets = {1: (0.0, 0.0), 2: (-10.0, 10.0), 3: (-10.0, -10.0), 4: (-20.0, 20.0), 5: (-20.0, -20.0), 6: (-30.0, 0.0)}
    leaders = {1: 0, 2: 1, 3: 1, 4: 2, 5: 3, 6: 1}
    starts = {i: _perturbed(rng, targets[i][0] - 3.0, targets[i][1]) for i in targets if i != 6}
    starts[6] = [80.0, -4.0, 10.0, 0.0]  # hovering across the path of V1 and V3
    reference = [{"until_step": steps, "speed_mps": 1.0, "yaw_rate_rps": 0.0}]
    return checked(
        _base(
            "dead_agent",
            steps=steps,
            seed=seed,
            reference=reference,
            vehicles=_vehicles_at(targets, leaders, starts),
            faults={"dead_agents": [6]},
        )
    )


def network_scenario(name: str, network: dict[str, Any], *, steps: int = 450, seed: int = 0) -> dict[str, Any]:
    """The paper's V (V1 leading, a tree of depth 2) flown over the given emulated network, on
    the paper's reference, 190 samples past the end of its turn: after a maneuver of V0's a
    follower hears of it a delay later, and the transient lasts about that long."""
    rng = np.random.default_rng(seed)
    targets = {1: (0.0, 0.0), 2: (-10.0, 10.0), 3: (-10.0, -10.0), 4: (-20.0, 20.0), 5: (-20.0, -20.0)}
    leaders = {1: 0, 2: 1, 3: 1, 4: 2, 5: 3}
    starts = {i: _perturbed(rng, targets[i][0] - 4.0, targets[i][1], size=3.0) for i in targets}
    return checked(
        _base(
            name,
            steps=steps,
            seed=seed,
            reference=PAPER_REFERENCE,
            vehicles=_vehicles_at(targets, leaders, starts),
            network=network,
        )
    )


def checked(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` once it parses as a scenario (refused here rather than at flight time)."""
    parse_scenario(data, source=data["name"])  # refuse here rather than at flight time
    return data
