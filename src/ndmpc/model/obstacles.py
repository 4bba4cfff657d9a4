"""The obstacles of a scenario in arrays (SPEC 9): where they are, and how far a vehicle is from
them.

Every obstacle is seen horizontally, as the vehicles see each other: the points within a radius
of a segment (:func:`ndmpc.config.obstacle_segment`: a disc for a cylinder or a sphere's widest
section, a capsule for a wall), which matters to a vehicle whose altitude is within its vertical
extent. The clearance the
flight reports (:func:`clearances`) is the true distance to the solid, in three dimensions, at
the samples and between them.

Moving obstacles follow their ``path`` (linear between timed points, the last one held), so
between two samples each moves on a straight segment, as a vehicle does.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ndmpc.config import OBSTACLE_ID_BASE, Obstacle, Scenario, obstacle_extent, obstacle_segment
from ndmpc.geometry import point_segment_distance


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
    """One moving obstacle as the agents know it from the scenario: its shape and how its path
    turns, not where on it it is (its state comes over the network).

    Attributes
    ----------
    sender : its sender id on the network (:data:`ndmpc.config.OBSTACLE_ID_BASE` + j).
    radius_m : its disc's radius [m].
    sphere : a sphere (its extent follows its centre's z) or a cylinder.
    lo, hi : a cylinder's vertical extent, a sphere's relative to its centre [m].
    uncertainty_m : its declared ``uncertainty_m`` [m].
    turn_m : the largest change of its velocity at an inner point of its path [m per sample]
        (0 on a straight path).
    start_m, stop_m : its speed along its first and its last piece [m per sample]: the change
        of velocity when it sets off, and when it stops at its path's end.
    every : the fewest samples between two points of its path (its velocity changes at most
        this often).
    speed : its top horizontal speed [m per sample].
    """

    sender: int
    radius_m: float
    sphere: bool
    lo: float
    hi: float
    uncertainty_m: float
    turn_m: float
    start_m: float = 0.0
    stop_m: float = 0.0
    every: int = 1
    speed: float = 0.0

    def deviation_m(self, since: np.ndarray, *, moving: bool = True) -> np.ndarray:
        """How far from a constant-velocity prediction made ``since`` samples ago (any shape of
        integers >= 0) the obstacle can be [m], measured ``moving`` (else at rest: before it
        sets off). Each change of velocity adds its size a sample from then on: setting off or
        stopping at most once (``start_m`` at rest, ``stop_m`` moving), turning at most
        ``turn_m`` every ``every`` samples, so on an arc the error grows with ``since`` squared
        (its corners passed one after another); never more than twice its top speed a sample."""
        n = np.asarray(since, dtype=float)
        ends = (self.stop_m if moving else self.start_m) * n
        return np.minimum(self._turns(n) + ends, 2.0 * self.speed * n)

    def turning_m(self, since: np.ndarray) -> np.ndarray:
        """:meth:`deviation_m`'s part that its turns make (not setting off or stopping: an agent
        takes a stop as a capsule back along the velocity instead, :mod:`ndmpc.control.obstacles`)."""
        n = np.asarray(since, dtype=float)
        return np.minimum(self._turns(n), 2.0 * self.speed * n)

    def _turns(self, n: np.ndarray) -> np.ndarray:
        corners = np.ceil(n / self.every)  # inner corners passed, the first at once
        return self.turn_m * (corners * n - self.every * corners * (corners - 1) / 2)


def moving_obstacles(scenario: Scenario) -> list[MovingObstacle]:
    """The scenario's moving obstacles, in order (:attr:`ndmpc.config.Scenario.moving_obstacles`)."""
    out = []
    for j, n in enumerate(scenario.moving_obstacles):
        ob = scenario.obstacles[n]
        pieces = [(np.asarray(b.at) - np.asarray(a.at))[:2] / (b.step - a.step) for a, b in itertools.pairwise(ob.path)]
        turn = max((float(np.linalg.norm(v1 - v0)) for v0, v1 in itertools.pairwise(pieces)), default=0.0)
        speeds = [float(np.linalg.norm(v)) for v in pieces] or [0.0]
        every = min((b.step - a.step for a, b in itertools.pairwise(ob.path)), default=1)
        if ob.kind == "sphere":
            lo, hi = -float(ob.radius_m), float(ob.radius_m)
        else:
            lo, hi = obstacle_extent(ob)
        out.append(
            MovingObstacle(
                OBSTACLE_ID_BASE + j,
                float(ob.radius_m),
                ob.kind == "sphere",
                lo,
                hi,
                ob.uncertainty_m,
                turn,
                speeds[0],
                speeds[-1],
                int(every),
                max(speeds),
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
        self.ids = scenario.obstacle_ids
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

    Exact in three dimensions for every kind (:func:`solid_distance`: a sphere, a finite
    cylinder, a wall's capsule between its bottom and top), at the samples and between them:
    between two samples the vehicle and a moving obstacle move on straight segments, and the
    signed distance to a convex solid is convex along a segment, so its least value there is
    found by a golden-section search (:func:`segment_least`), run only where the segment could
    come closer than what is already known (the distance is 1-Lipschitz)."""
    K1, N = q.shape[:2]
    out = np.full((K1, N), np.inf)
    if not scenario.obstacles:
        return out
    world = ObstacleWorld(scenario)
    for n, ob in enumerate(scenario.obstacles):
        if ob.moving:
            j = scenario.moving_obstacles.index(n)
            anchor = world.track[:K1, j][:, None, :]
        else:
            ax, ay = obstacle_segment(ob)[:2]
            anchor = np.array([ax, ay, ob.center[2] if ob.kind == "sphere" else 0.0])[None, None, :]
        rel = q[..., :3] - anchor  # (K1, N, 3): the vehicle seen from the obstacle's anchor

        def gap(points: np.ndarray, ob: Obstacle = ob) -> np.ndarray:
            return solid_distance(ob, points)

        at = gap(rel)
        out = np.minimum(out, at)
        if K1 > 1:
            out[:-1] = np.minimum(out[:-1], segment_least(gap, rel[:-1], rel[1:], at[:-1], at[1:], out[:-1]))
    return out


def solid_distance(ob: Obstacle, rel: np.ndarray) -> np.ndarray:
    """Signed distance [m] from points ``rel`` (..., 3) to obstacle ``ob``'s solid (negative
    inside), the points relative to its anchor: a sphere's or a cylinder's centre (a cylinder's
    z from 0, its extent ``z_m`` absolute), a wall's first end (z from 0)."""
    r = float(obstacle_segment(ob)[4])
    if ob.kind == "sphere":
        return np.linalg.norm(rel, axis=-1) - r
    if ob.kind == "wall":
        ax, ay, bx, by, _ = obstacle_segment(ob)
        horizontal = point_segment_distance(rel[..., :2], np.array([bx - ax, by - ay])) - r
    else:
        horizontal = np.linalg.norm(rel[..., :2], axis=-1) - r
    lo, hi = obstacle_extent(ob)
    dz = np.maximum(lo - rel[..., 2], rel[..., 2] - hi)  # negative within the extent
    outside = np.hypot(np.maximum(horizontal, 0.0), np.maximum(dz, 0.0))
    return np.where((horizontal <= 0) & (dz <= 0), np.maximum(horizontal, dz), outside)


GOLDEN_STEPS = 60  #: golden-section steps of :func:`segment_least`: the interval shrinks by 0.618^60, 3e-13


def segment_least(f, a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The least of a convex ``f`` (points (..., 3) -> values (...)) over each segment from
    ``a`` to ``b`` (..., 3), given its ends' values ``fa``, ``fb``; where even a 1-Lipschitz
    function could not come below ``known`` on the segment, the ends' least is returned without
    searching (``known`` (...) what is already known to be lower)."""
    least = np.minimum(fa, fb)
    chord = b - a
    length = np.linalg.norm(chord, axis=-1)
    search = (0.5 * (fa + fb - length) < np.minimum(least, known)) & (length > 0)
    if not search.any():
        return least
    a, chord = a[search], chord[search]
    lo, hi = np.zeros(a.shape[0]), np.ones(a.shape[0])
    g = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = hi - g, lo + g
    fc, fd = f(a + c[:, None] * chord), f(a + d[:, None] * chord)
    for _ in range(GOLDEN_STEPS):
        left = fc < fd  # the least lies in [lo, d]
        hi, lo = np.where(left, d, hi), np.where(left, lo, c)
        d_new, c_new = np.where(left, c, lo + g * (hi - lo)), np.where(left, hi - g * (hi - lo), d)
        f_keep = np.where(left, fc, fd)
        moved = np.where(left, c_new, d_new)
        f_moved = f(a + moved[:, None] * chord)
        fc, fd = np.where(left, f_moved, f_keep), np.where(left, f_keep, f_moved)
        c, d = c_new, d_new
    out = least.copy()
    out[search] = np.minimum(least[search], np.minimum(fc, fd))
    return out


def surface_gap(ob: Obstacle, points: np.ndarray) -> np.ndarray:
    """Distance from ``points`` (..., 3) [m; earth frame] to a static obstacle's surface at its
    first point (negative inside), as :func:`clearances` measures it at a sample."""
    points = np.asarray(points, dtype=float)
    at = ob.center if ob.center is not None else (ob.path[0].at if ob.path else None)
    if ob.kind == "wall":
        ax, ay = obstacle_segment(ob)[:2]
        anchor = np.array([ax, ay, 0.0])
    else:
        anchor = np.array([at[0], at[1], at[2] if ob.kind == "sphere" else 0.0])
    return solid_distance(ob, points - anchor)
