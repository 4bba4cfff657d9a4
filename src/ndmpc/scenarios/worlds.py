"""Generated worlds (SPEC 9, 11): obstacles laid along V0's path, the plant's disturbances, and
the suite's world family (``ndmpc make-scenario --world``, ``configs/suite/``).

Every generator takes a scenario mapping (any formation, any V0 reference) and lays its
obstacles relative to V0's reference path (:func:`leader_path`), never on it: V0's path is the
scenario's to keep clear (SPEC 9), and the vehicles' places around it are where the formation
must find its way:

- :func:`with_forest`: pillars scattered over the band the formation sweeps;
- :func:`with_wall_gap`: a wall across the path with one gap, narrower than the formation;
- :func:`with_corridor`: the same wall, its gap continued as a corridor along the path (the
  formation must enter it in a column);
- :func:`with_crossers`: moving obstacles crossing the path at several angles, head-on, on an
  arc, some faster than the vehicles.

:data:`DISTURBANCES` are the plant sections of the world family (a lagging velocity loop, a
steady wind, gusts, localisation noise, all of them together, and all of them over a delayed,
lossy network), which :func:`world_family` crosses with every obstacle world of the suite.
"""

from __future__ import annotations

import copy
import itertools
import math
from typing import Any

import numpy as np

from ndmpc.geometry import distance_to_segment
from ndmpc.scenarios.formations import _base, _perturbed, _vehicles_at, checked, grid_scenario, network_scenario

V_TARGETS = {1: (0.0, 0.0), 2: (-10.0, 10.0), 3: (-10.0, -10.0), 4: (-20.0, 20.0), 5: (-20.0, -20.0)}
V_LEADERS = {1: 0, 2: 1, 3: 1, 4: 2, 5: 3}


def _v_world(name: str, *, steps: int, seed: int, **sections: Any) -> dict[str, Any]:
    """The paper's V (a tree of depth 2) on a straight reference at 1 m/s along +x, starting
    near its places, with the given world (``obstacles``, ``plant``...)."""
    rng = np.random.default_rng(seed)
    starts = {i: _perturbed(rng, V_TARGETS[i][0] - 3.0, V_TARGETS[i][1]) for i in V_TARGETS}
    reference = [{"until_step": steps, "speed_mps": 1.0, "yaw_rate_rps": 0.0}]
    return _base(
        name,
        steps=steps,
        seed=seed,
        reference=reference,
        vehicles=_vehicles_at(V_TARGETS, V_LEADERS, starts),
        **sections,
    )


def pillar_field(
    rng: np.random.Generator,
    count: int,
    *,
    x_m: tuple[float, float],
    y_m: tuple[float, float],
    radius_m: tuple[float, float] = (1.0, 2.0),
    spacing_m: float = 9.0,
    clear: list[tuple[tuple[float, float], tuple[float, float], float]] = (),
) -> list[dict[str, Any]]:
    """``count`` vertical cylinders scattered uniformly over the box ``x_m`` x ``y_m`` [m],
    radii uniform in ``radius_m``, their surfaces at least ``spacing_m`` apart (room for a
    vehicle between any two) and clear of each segment ``(a, b, width)`` in ``clear`` (a
    corridor kept for V0's path: no surface within ``width`` of it). Draws until ``count`` fit
    or 100 x ``count`` tries; returns those that fit."""
    out: list[tuple[float, float, float]] = []
    for _ in range(100 * count):
        if len(out) == count:
            break
        x, y = rng.uniform(*x_m), rng.uniform(*y_m)
        r = float(rng.uniform(*radius_m))
        if any(np.hypot(x - ox, y - oy) - r - orad < spacing_m for ox, oy, orad in out):
            continue
        if any(distance_to_segment((x, y), a, b) - r < width for a, b, width in clear):
            continue
        out.append((float(x), float(y), r))
    return [{"kind": "cylinder", "center": [round(x, 3), round(y, 3)], "radius_m": round(r, 3)} for x, y, r in out]


def leader_path(data: dict[str, Any]) -> np.ndarray:
    """(steps + 1, 3) V0's reference path ``[x, y, psi]`` [m, rad; earth frame] from a scenario
    mapping's segments, at their speeds (V0's ramp left out: where to scatter, not where to fly)."""
    x, y, _, psi = (float(c) for c in data["leader"]["start"])
    ts = float(data["sample_time_s"])
    out = [(x, y, psi)]
    seg = iter(data["leader"]["reference"])
    current = next(seg)
    for k in range(int(data["steps"])):
        while k >= current["until_step"]:
            current = next(seg)
        x += ts * current["speed_mps"] * math.cos(psi)
        y += ts * current["speed_mps"] * math.sin(psi)
        psi += ts * current.get("yaw_rate_rps", 0.0)
        out.append((x, y, psi))
    return np.array(out)


def with_forest(
    data: dict[str, Any],
    count: int,
    *,
    seed: int = 0,
    radius_m: tuple[float, float] = (1.0, 2.0),
    spacing_m: float = 9.0,
    corridor_m: float = 3.0,
) -> dict[str, Any]:
    """``data`` with ``count`` pillars scattered over the band its formation sweeps (from a
    fifth to four fifths of V0's path, as wide as the formation and 10 m more each side),
    their surfaces ``spacing_m`` apart, none within ``corridor_m`` of V0's path nor of a
    vehicle's start (SPEC 9: V0's path is the scenario's to keep clear). Draws until ``count``
    fit or 200 x ``count`` tries; the pillars that fit are kept."""
    rng = np.random.default_rng(seed)
    path = leader_path(data)
    starts = np.array([v["start"][:2] for v in data["vehicles"]])
    half = float(np.max(np.abs(starts[:, 1] - data["leader"]["start"][1]))) + 10.0
    lo, hi = len(path) // 5, max(len(path) // 5 + 1, 4 * len(path) // 5)
    placed: list[tuple[float, float, float]] = []
    for _ in range(200 * count):
        if len(placed) == count:
            break
        k = int(rng.integers(lo, hi))
        lateral = float(rng.uniform(-half, half))
        r = float(rng.uniform(*radius_m))
        px, py, psi = (float(c) for c in path[k])
        x, y = px - lateral * math.sin(psi), py + lateral * math.cos(psi)
        if np.min(np.hypot(path[:, 0] - x, path[:, 1] - y)) - r < corridor_m:
            continue
        if np.min(np.hypot(starts[:, 0] - x, starts[:, 1] - y)) - r < corridor_m:
            continue
        if any(math.hypot(x - ox, y - oy) - r - orad < spacing_m for ox, oy, orad in placed):
            continue
        placed.append((x, y, r))
    pillars = [
        {"kind": "cylinder", "center": [round(x, 3), round(y, 3)], "radius_m": round(r, 3)} for x, y, r in placed
    ]
    return {**data, "obstacles": [*data.get("obstacles", []), *pillars]}


def _across(data: dict[str, Any], at: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Where a wall across V0's path goes: V0's reference point at the fraction ``at`` of its
    path (2,), its heading's unit vector and the one to its left (2,) each [earth frame], and the
    half-width a wall must span to close the formation's band: the farthest start from V0's
    path and 20 m more [m]."""
    path = leader_path(data)
    k = int(np.clip(round(at * (len(path) - 1)), 1, len(path) - 1))
    x, y, psi = path[k]
    ahead = np.array([math.cos(psi), math.sin(psi)])
    left = np.array([-ahead[1], ahead[0]])
    starts = np.array([v["start"][:2] for v in data["vehicles"]])
    lead = np.asarray(data["leader"]["start"][:2], dtype=float)
    half = float(np.max(np.abs((starts - lead) @ np.array([-math.sin(path[0][2]), math.cos(path[0][2])])))) + 20.0
    return np.array([x, y]), ahead, left, half


def _wall(a: np.ndarray, b: np.ndarray, thickness_m: float, z_m: tuple[float, float]) -> dict[str, Any]:
    return {
        "kind": "wall",
        "ends": [[round(float(c), 3) for c in a], [round(float(c), 3) for c in b]],
        "thickness_m": thickness_m,
        "z_m": list(z_m),
    }


def with_wall_gap(
    data: dict[str, Any],
    *,
    at: float = 0.3,
    gap_m: float = 8.0,
    thickness_m: float = 1.0,
    z_m: tuple[float, float] = (0.0, 30.0),
) -> dict[str, Any]:
    """``data`` with a wall across V0's path at the fraction ``at`` of it, wide enough to close
    the formation's band, and one gap ``gap_m`` wide between its segments' ends (the round caps
    take ``thickness_m`` of it) centred on V0's path."""
    centre, _, left, half = _across(data, at)
    g = 0.5 * gap_m
    walls = [
        _wall(centre - half * left, centre - g * left, thickness_m, z_m),
        _wall(centre + g * left, centre + half * left, thickness_m, z_m),
    ]
    return {**data, "obstacles": [*data.get("obstacles", []), *walls]}


CORRIDOR_PIECE_M = 10.0  #: the length of each of a corridor's walls [m] (it follows V0's path piece by piece)


def with_corridor(
    data: dict[str, Any],
    *,
    at: float = 0.3,
    length_m: float = 60.0,
    width_m: float = 10.0,
    thickness_m: float = 1.0,
    z_m: tuple[float, float] = (0.0, 30.0),
) -> dict[str, Any]:
    """``data`` with :func:`with_wall_gap`'s wall (its gap ``width_m``) and the gap continued
    along V0's path for ``length_m`` by walls ``width_m / 2`` to each side of it, in pieces of
    :data:`CORRIDOR_PIECE_M` (where V0 turns, the corridor turns with it): a corridor the
    formation must enter in a column."""
    path = leader_path(data)
    out = with_wall_gap(data, at=at, gap_m=width_m, thickness_m=thickness_m, z_m=z_m)
    k0 = int(np.clip(round(at * (len(path) - 1)), 1, len(path) - 1))
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path[k0:, :2], axis=0).T))])
    marks = np.arange(0.0, min(length_m, float(along[-1])) + 1e-9, CORRIDOR_PIECE_M)
    points = np.stack([np.interp(marks, along, path[k0:, c]) for c in range(2)], axis=1)
    psi = np.interp(marks, along, path[k0:, 2])
    left = np.stack([-np.sin(psi), np.cos(psi)], axis=1)
    g = 0.5 * width_m
    sides = []
    for s in (-1, 1):
        line = points + s * g * left
        cuts = [0] + [n for n in range(1, len(line) - 1) if abs(psi[n + 1] - psi[n - 1]) > 1e-9] + [len(line) - 1]
        sides += [_wall(line[a], line[b], thickness_m, z_m) for a, b in itertools.pairwise(cuts)]  # straight: one
    return {**out, "obstacles": [*out["obstacles"], *sides]}


def with_crossers(
    data: dict[str, Any],
    count: int = 4,
    *,
    seed: int = 0,
    within: tuple[float, float] = (0.2, 0.55),
    speed_mps: tuple[float, float] = (0.8, 3.0),
    radius_m: tuple[float, float] = (1.0, 2.0),
) -> dict[str, Any]:
    """``data`` with ``count`` moving obstacles, each reaching V0's path where V0 is at a sample
    drawn within its own part of the fractions ``within`` of the flight (one after another: a
    crosser each, not all at once): in turn crossing it square, head-on (coming down the path),
    at a slant, and on an arc (a quarter turn in eight straight pieces), spheres and cylinders
    alternately, radii and speeds drawn from the ranges (the fastest faster than the vehicles'
    2.5 m/s when the range allows). Each starts and ends 60 m from the path."""
    rng = np.random.default_rng(seed)
    path = leader_path(data)
    z = float(data["leader"]["start"][2])
    kinds = ("square", "head-on", "slant", "arc")
    lo, hi = within[0] * (len(path) - 1), within[1] * (len(path) - 1)
    out = []
    for j in range(count):
        part = (lo + (hi - lo) * j / count, lo + (hi - lo) * (j + 1) / count)
        k = int(rng.integers(int(part[0]), max(int(part[0]) + 1, int(part[1]))))
        x, y, psi = path[k]
        speed = float(rng.uniform(*speed_mps))
        r = round(float(rng.uniform(*radius_m)), 3)
        kind = kinds[j % len(kinds)]
        angle = {"square": math.pi / 2, "head-on": 0.0, "slant": math.pi / 4, "arc": math.pi / 2}[kind]
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        heading = psi + side * angle  # where it comes from, seen from the crossing point
        reach = 60.0
        if kind == "arc":  # a quarter circle through the crossing point, entered from the side
            radius = reach / (math.pi / 2)
            centre = np.array([x, y]) + radius * np.array([math.cos(heading), math.sin(heading)])
            pts = []
            for n in range(9):
                a = heading + math.pi + side * (n - 4) * (math.pi / 2) / 8
                pts.append(centre + radius * np.array([math.cos(a), math.sin(a)]))
        else:
            direction = np.array([math.cos(heading), math.sin(heading)])
            pts = [np.array([x, y]) + reach * direction, np.array([x, y]) - reach * direction]
        samples = float(np.linalg.norm(pts[1] - pts[0])) / speed  # a piece's samples
        steps = [round(k - samples * (len(pts) - 1) / 2 + n * samples) for n in range(len(pts))]
        if steps[0] < 0:
            steps = [s - steps[0] for s in steps]
        sphere = j % 2 == 0
        path_pts = [
            {"step": s, "at": [round(float(p[0]), 3), round(float(p[1]), 3)] + ([z] if sphere else [])}
            for s, p in zip(steps, pts, strict=True)
        ]
        out.append({"kind": "sphere" if sphere else "cylinder", "radius_m": r, "path": path_pts})
    return {**data, "obstacles": [*data.get("obstacles", []), *out]}


#: the plant sections of the world family (SPEC 10): each disturbance alone, then all together
DISTURBANCES: dict[str, dict[str, Any]] = {
    "lag": {"velocity_lag_s": [1.5, 1.5, 1.0, 2.0]},
    "wind": {"wind": {"mean_mps": [0.25, 0.25, 0.0]}},
    "gust": {"wind": {"mean_mps": [0.0, 0.0, 0.0], "gust_mps": 0.2, "gust_time_s": 5.0}},
    "noise": {"noise": {"position_m": 0.1, "yaw_rad": 0.005}},
    "all": {
        "velocity_lag_s": [1.5, 1.5, 1.0, 2.0],
        "wind": {"mean_mps": [0.25, 0.25, 0.0], "gust_mps": 0.15, "gust_time_s": 5.0},
        "noise": {"position_m": 0.1, "yaw_rad": 0.005},
    },
}
#: the world family's networks beyond the paper's: all the disturbances over each of these
NETWORKS: dict[str, dict[str, Any]] = {"tau2-loss10": {"tau": 2, "loss": 0.1}, "tau3": {"tau": 3}}


#: samples a disturbed world flies beyond its base: a formation thrown apart by an obstacle
#: re-forms more slowly through a lagging loop, gusts and a delay (measured: `crossing_obstacle`
#: with every disturbance over tau 3 re-formed 150 to 250 samples after the crossing)
DISTURBED_EXTRA_STEPS = 150


def lengthened(data: dict[str, Any], extra_steps: int) -> dict[str, Any]:
    """A copy of ``data`` flown ``extra_steps`` samples longer, V0's last reference segment held
    on (what lies along its path stays where it was laid)."""
    out = copy.deepcopy(data)
    out["steps"] = data["steps"] + extra_steps
    last = out["leader"]["reference"][-1]
    last["until_step"] = max(last["until_step"], out["steps"])
    return out


def disturbed(data: dict[str, Any], kind: str, network: str | None = None) -> dict[str, Any]:
    """``data`` in the world :data:`DISTURBANCES` ``[kind]`` (over :data:`NETWORKS` ``[network]``),
    named ``<name>-<kind>[-<network>]``, :data:`DISTURBED_EXTRA_STEPS` samples longer (V0's last
    reference segment held on)."""
    out = lengthened(data, DISTURBED_EXTRA_STEPS)
    out["plant"] = copy.deepcopy(DISTURBANCES[kind])
    out["name"] = f"{data['name']}-{kind}"
    if network is not None:
        out["network"] = {**out.get("network", {}), **NETWORKS[network]}
        out["name"] += f"-{network}"
    return checked(out)


def obstacle_worlds() -> dict[str, dict[str, Any]]:
    """The suite's obstacle worlds, the paper's V through each (the world family's bases): a
    field of pillars, a wall with one gap narrower than the formation, a vehicle-sized obstacle
    across the path, a random forest, a corridor and four crossers."""
    out: dict[str, dict[str, Any]] = {}
    steps = 300
    path = [((-10.0, 0.0), (float(steps), 0.0), 3.0)]  # V0's corridor (and V1's, on it)
    out["pillars"] = _v_world(
        "pillars",
        steps=steps,
        seed=0,
        obstacles=pillar_field(np.random.default_rng(7), 14, x_m=(50.0, 200.0), y_m=(-30.0, 30.0), clear=path),
    )
    wall = {"kind": "wall", "thickness_m": 1.0, "z_m": [0.0, 30.0]}
    out["wall_gap"] = _v_world(
        "wall_gap",
        steps=360,  # the V queues through the gap one by one, then takes 150 s to re-form
        seed=0,
        obstacles=[{**wall, "ends": [[100.0, -40.0], [100.0, -4.0]]}, {**wall, "ends": [[100.0, 4.0], [100.0, 40.0]]}],
    )
    out["crossing_obstacle"] = _v_world(
        "crossing_obstacle",
        steps=250,
        seed=0,
        obstacles=[
            {
                "kind": "sphere",
                "radius_m": 1.0,
                # crosses V0's path (y = 0) at sample 90, when V1 is there; V3 and V5 meet it first
                "path": [{"step": 20, "at": [86.0, -70.0, 10.0]}, {"step": 160, "at": [86.0, 70.0, 10.0]}],
            }
        ],
    )
    out["forest"] = with_forest(_v_world("forest", steps=360, seed=0), 40, seed=11, spacing_m=8.0)
    out["corridor"] = with_corridor(_v_world("corridor", steps=420, seed=0), at=0.25, length_m=60.0, width_m=10.0)
    # laid over 300 samples, flown 150 longer: the SPEC 1 agents' headings, turned by the last
    # crossing, settle over more than a hundred samples (V5 5.6 m off at 300)
    out["crossers"] = lengthened(with_crossers(_v_world("crossers", steps=300, seed=0), 4, seed=3), 150)
    for data in out.values():
        checked(data)
    return out


def world_scenarios() -> dict[str, dict[str, Any]]:
    """The world of the suite (SPEC 9, 10): the obstacle worlds (:func:`obstacle_worlds`) and
    the paper's V in wind with a lagging velocity loop and a noisy localisation (``windy``);
    the world family is :func:`world_family`'s."""
    out = obstacle_worlds()
    plant = {
        "velocity_lag_s": [1.5, 1.5, 1.0, 2.0],
        "wind": {"mean_mps": [0.3, -0.2, 0.0], "gust_mps": 0.05, "gust_time_s": 5.0},
        "noise": {"position_m": 0.1, "yaw_rad": 0.005},
    }
    out["windy"] = checked(
        network_scenario("windy", {"tau": 1}) | {"plant": plant, "options": {"localisation": "filtered"}}
    )
    return out


def world_family(bases: dict[str, dict[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """Every base world (default: :func:`obstacle_worlds`) in every disturbance of
    :data:`DISTURBANCES`, and in all of them over each network of :data:`NETWORKS`:
    ``<base>-<kind>[-<network>]`` -> scenario (``configs/suite/world/``)."""
    bases = obstacle_worlds() if bases is None else bases
    out = {}
    for data in bases.values():
        for kind in DISTURBANCES:
            d = disturbed(data, kind)
            out[d["name"]] = d
        for network in NETWORKS:
            d = disturbed(data, "all", network)
            out[d["name"]] = d
    return out


WORLDS = ("forest", "wall", "corridor", "crossers")  #: the kinds :func:`generated` lays out
FORMATIONS = ("grid", "v")  #: the formations :func:`generated` flies: a grid of N, the paper's V (N = 5)


def generated(
    n: int,
    *,
    formation: str = "grid",
    steps: int = 150,
    seed: int = 0,
    world: str | None = None,
    obstacles: int = 0,
    gap_m: float | None = None,
    length_m: float = 60.0,
    plant: str | None = None,
) -> dict[str, Any]:
    """A generated scenario (``ndmpc make-scenario``): ``n`` vehicles in a ``formation`` of
    :data:`FORMATIONS`, in a ``world`` of :data:`WORLDS` (``forest``: ``obstacles`` pillars, 30
    by default; ``wall``: a gap of ``gap_m``, 8 m by default; ``corridor``: ``gap_m`` wide, 10 m by
    default, ``length_m`` long; ``crossers``: ``obstacles`` of them, 4 by default), and ``plant``
    one of :data:`DISTURBANCES` (none by default). ``obstacles`` without a world scatters a
    forest of that many pillars."""
    if formation not in FORMATIONS:
        raise ValueError(f"formation {formation!r}: one of {', '.join(FORMATIONS)}")
    if formation == "v" and n != 5:
        raise ValueError(f"the paper's V has 5 vehicles, not {n}")
    if world is not None and world not in WORLDS:
        raise ValueError(f"world {world!r}: one of {', '.join(WORLDS)}")
    if plant is not None and plant not in DISTURBANCES:
        raise ValueError(f"plant {plant!r}: one of {', '.join(DISTURBANCES)}")
    data = _v_world("v", steps=steps, seed=seed) if formation == "v" else grid_scenario(n, steps=steps, seed=seed)
    if world is None and obstacles:
        world = "forest"
    if world == "forest":
        data = with_forest(data, obstacles or 30, seed=seed)
    elif world == "wall":
        data = with_wall_gap(data, gap_m=8.0 if gap_m is None else gap_m)
    elif world == "corridor":
        data = with_corridor(data, width_m=10.0 if gap_m is None else gap_m, length_m=length_m)
    elif world == "crossers":
        data = with_crossers(data, obstacles or 4, seed=seed)
    data["name"] = "-".join(str(part) for part in (f"{formation}{n}", world, plant) if part)
    if plant is not None:
        data["plant"] = copy.deepcopy(DISTURBANCES[plant])
    return checked(data)
