"""The obstacles of a scenario in arrays (SPEC 9): where they are, and how far a vehicle is from
them.

Every obstacle is seen horizontally, as the vehicles see each other: the points within a radius
of a segment (:func:`ndmpc.config.obstacle_segment`: a disc for a cylinder or a sphere's widest
section, a capsule for a wall), which matters to a vehicle whose altitude is within its vertical
extent. The clearance the
flight reports (:func:`clearances`) is the true distance to the surface: horizontal inside a
cylinder's or a wall's extent, three-dimensional to a sphere and beyond an extent's ends.

Moving obstacles follow their ``path`` (linear between timed points, the last one held), so
between two samples each moves on a straight segment, as a vehicle does.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ndmpc.config import OBSTACLE_ID_BASE, Obstacle, Scenario, obstacle_extent, obstacle_segment


@dataclass(frozen=True)
class StaticObstacles:
    """The static obstacles, one row each, as segments with a radius.

    Attributes
    ----------
    xy : (m, 2) each segment's first end [m; earth frame].
    ext : (m, 2) from the first end to the second (0 for a disc) [m].
    r : (m,) radii [m].
    lo, hi : (m,) vertical extent [m] (+-inf: unbounded).
    uncertainty : (m,) the obstacle's declared ``uncertainty_m`` [m].
    source : (m,) index of the obstacle in ``scenario.obstacles``.
    """

    xy: np.ndarray
    ext: np.ndarray
    r: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    uncertainty: np.ndarray
    source: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario) -> StaticObstacles:
        rows = []
        for n, ob in enumerate(scenario.obstacles):
            if ob.moving:
                continue
            lo, hi = obstacle_extent(ob)
            ax, ay, bx, by, r = obstacle_segment(ob)
            rows.append((ax, ay, bx - ax, by - ay, r, lo, hi, ob.uncertainty_m, n))
        a = np.array(rows, dtype=float).reshape(-1, 9)
        return cls(
            a[:, :2].copy(),
            a[:, 2:4].copy(),
            a[:, 4].copy(),
            a[:, 5].copy(),
            a[:, 6].copy(),
            a[:, 7].copy(),
            a[:, 8].astype(int),
        )

    def distance(self, xy: np.ndarray) -> np.ndarray:
        """(m,) horizontal distance from ``xy`` (2,) to each segment [m]."""
        return point_segment_distance(np.asarray(xy, dtype=float)[None, :] - self.xy, self.ext)

    def __len__(self) -> int:
        return int(self.r.size)


def point_segment_distance(w: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Distance from points to segments [m]: ``w`` (..., 2) each point less its segment's first
    end, ``ext`` (..., 2) the segment (0: a point)."""
    length2 = np.einsum("...c,...c->...", ext, ext)
    t = np.clip(np.einsum("...c,...c->...", w, ext) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.linalg.norm(w - t[..., None] * ext, axis=-1)


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, a: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Least distance between the segments ``p0 p1`` and ``a (a + ext)`` (all (..., 2)) [m]:
    0 where they cross, else the least of the four end-to-segment distances."""
    d = np.minimum.reduce(
        [
            point_segment_distance(p0 - a, ext),
            point_segment_distance(p1 - a, ext),
            point_segment_distance(a - p0, p1 - p0),
            point_segment_distance(a + ext - p0, p1 - p0),
        ]
    )

    def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    b = a + ext
    s1, s2 = cross(p1 - p0, a - p0), cross(p1 - p0, b - p0)
    s3, s4 = cross(ext, p0 - a), cross(ext, p1 - a)
    crossing = (s1 * s2 < 0) & (s3 * s4 < 0)
    return np.where(crossing, 0.0, d)


@dataclass(frozen=True)
class MovingObstacle:
    """One moving obstacle as the agents know it from the scenario: its shape, not its path
    (its state comes over the network).

    Attributes
    ----------
    sender : its sender id on the network (:data:`ndmpc.config.OBSTACLE_ID_BASE` + j).
    radius_m : its disc's radius [m].
    sphere : a sphere (its extent follows its centre's z) or a cylinder.
    lo, hi : a cylinder's vertical extent, a sphere's relative to its centre [m].
    uncertainty_m : its declared ``uncertainty_m`` [m].
    turn_m : the largest change of its velocity at a point of its path [m per sample], which
        bounds how far a constant-velocity prediction can be off per sample after it.
    """

    sender: int
    radius_m: float
    sphere: bool
    lo: float
    hi: float
    uncertainty_m: float
    turn_m: float


def moving_obstacles(scenario: Scenario) -> list[MovingObstacle]:
    """The scenario's moving obstacles, in order (:attr:`ndmpc.config.Scenario.moving_obstacles`)."""
    out = []
    for j, n in enumerate(scenario.moving_obstacles):
        ob = scenario.obstacles[n]
        velocities = [np.zeros(len(ob.path[0].at))]
        for a, b in zip(ob.path, ob.path[1:], strict=False):
            velocities.append((np.asarray(b.at) - np.asarray(a.at))[:2] / (b.step - a.step))
        velocities.append(np.zeros(2))
        turn = max(float(np.linalg.norm(v1[:2] - v0[:2])) for v0, v1 in itertools.pairwise(velocities))
        if ob.kind == "sphere":
            lo, hi = -float(ob.radius_m), float(ob.radius_m)
        else:
            lo, hi = obstacle_extent(ob)
        out.append(
            MovingObstacle(
                OBSTACLE_ID_BASE + j, float(ob.radius_m), ob.kind == "sphere", lo, hi, ob.uncertainty_m, turn
            )
        )
    return out


def path_positions(ob: Obstacle, steps: np.ndarray) -> np.ndarray:
    """(len(steps), 3) a moving obstacle's positions at ``steps`` [m; earth frame] (a
    cylinder's z is 0: its extent is ``z_m``)."""
    t = np.array([pt.step for pt in ob.path], dtype=float)
    at = np.array([list(pt.at) + [0.0] * (3 - len(pt.at)) for pt in ob.path], dtype=float)
    steps = np.asarray(steps, dtype=float)
    return np.stack([np.interp(steps, t, at[:, c]) for c in range(3)], axis=-1)


class ObstacleWorld:
    """The ground truth of the obstacles: every moving one's position at each sample.

    Attributes
    ----------
    ids : the moving obstacles' sender ids.
    track : (K + 1, M, 3) their positions at samples 0..K [m; earth frame].
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        moving = [scenario.obstacles[n] for n in scenario.moving_obstacles]
        self.ids = [OBSTACLE_ID_BASE + j for j in range(len(moving))]
        steps = np.arange(scenario.steps + 2)
        self.track = (
            np.stack([path_positions(ob, steps) for ob in moving], axis=1) if moving else np.zeros((steps.size, 0, 3))
        )
        self.static = StaticObstacles.of(scenario)

    def state(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(q, v)``: (M, 4) the moving obstacles' configurations at k (heading 0) and (M, 4)
        their motion over sample k [m per sample; earth frame = their body frame]."""
        q = np.zeros((len(self.ids), 4))
        q[:, :3] = self.track[k]
        v = np.zeros_like(q)
        v[:, :3] = self.track[k + 1] - self.track[k]
        return q, v


def clearances(scenario: Scenario, q: np.ndarray) -> np.ndarray:
    """(K + 1, N) each vehicle's least clearance to any obstacle's surface at each sample, and
    over the segment to the next sample folded into the earlier one, ``q`` (K + 1, N, 4) the
    vehicles' configurations [m; earth frame] (+inf without obstacles; negative: inside one).

    Between samples both the vehicle and a moving obstacle move on straight segments. For a
    disc the horizontal distance is least at the closest point of the relative segment, where
    the vertical part is taken too (exact for a sphere, and for a cylinder whose extent the
    vehicle is within); for a wall, the least distance between the vehicle's segment and the
    wall's, at the lower of the vehicle's two heights."""
    K1, N = q.shape[:2]
    out = np.full((K1, N), np.inf)
    if not scenario.obstacles:
        return out
    world = ObstacleWorld(scenario)
    for n, ob in enumerate(scenario.obstacles):
        if ob.kind == "wall":
            ax, ay, bx, by, r = obstacle_segment(ob)
            a, ext = np.array([ax, ay]), np.array([bx - ax, by - ay])
            horizontal = point_segment_distance(q[..., :2] - a, ext) - r
            out = np.minimum(out, _with_height(ob, horizontal, q[..., 2]))
            if K1 > 1:
                between = segment_segment_distance(q[:-1, :, :2], q[1:, :, :2], a, ext) - r
                out[:-1] = np.minimum(out[:-1], _with_height(ob, between, np.minimum(q[:-1, :, 2], q[1:, :, 2])))
            continue
        if ob.moving:
            j = scenario.moving_obstacles.index(n)
            centre = np.broadcast_to(world.track[:K1, j][:, None, :], (K1, N, 3))
        else:
            z = ob.center[2] if ob.kind == "sphere" else 0.0
            centre = np.broadcast_to(np.array([ob.center[0], ob.center[1], z]), (K1, N, 3))
        r = float(ob.radius_m)
        rel = q[..., :3] - centre  # (K1, N, 3)
        out = np.minimum(out, _gap(ob, rel, r))
        if K1 > 1:
            a, chord = rel[:-1], rel[1:] - rel[:-1]
            dims = slice(None) if ob.kind == "sphere" else slice(0, 2)
            w = np.clip(
                -np.einsum("knc,knc->kn", a[..., dims], chord[..., dims])
                / np.maximum(np.einsum("knc,knc->kn", chord[..., dims], chord[..., dims]), 1e-300),
                0,
                1,
            )
            out[:-1] = np.minimum(out[:-1], _gap(ob, a + w[..., None] * chord, r))
    return out


def surface_gap(ob: Obstacle, points: np.ndarray) -> np.ndarray:
    """Distance from ``points`` (..., 3) [m; earth frame] to a static obstacle's surface at its
    first point (negative inside), as :func:`clearances` measures it at a sample."""
    points = np.asarray(points, dtype=float)
    if ob.kind == "wall":
        ax, ay, bx, by, r = obstacle_segment(ob)
        horizontal = point_segment_distance(points[..., :2] - np.array([ax, ay]), np.array([bx - ax, by - ay])) - r
        return _with_height(ob, horizontal, points[..., 2])
    at = ob.center if ob.center is not None else ob.path[0].at
    centre = np.array([at[0], at[1], at[2] if ob.kind == "sphere" else 0.0])
    return _gap(ob, points - centre, float(ob.radius_m))


def _with_height(ob: Obstacle, horizontal: np.ndarray, z: np.ndarray) -> np.ndarray:
    """A cylinder's or a wall's clearance from its horizontal part and the vehicle's height."""
    lo, hi = obstacle_extent(ob)
    dz = np.maximum(np.maximum(lo - z, 0.0), z - hi)
    return np.where(dz > 0, np.hypot(np.maximum(horizontal, 0.0), dz), horizontal)


def _gap(ob: Obstacle, rel: np.ndarray, r: float) -> np.ndarray:
    """Distance to the surface of a disc obstacle at relative positions ``rel`` (..., 3)
    (vehicle less the centre; a cylinder's z relative to 0)."""
    if ob.kind == "sphere":
        return np.linalg.norm(rel, axis=-1) - r
    return _with_height(ob, np.linalg.norm(rel[..., :2], axis=-1) - r, rel[..., 2])
