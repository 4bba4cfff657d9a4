"""What the robust formulation knows of the obstacles at sample k (SPEC 9), and the detour rule.

For agent i at sample k:

1. the obstacles in reach: every one (a disc, or a wall's capsule: :mod:`ndmpc.model.obstacles`)
   whose vertical extent meets the vehicle's altitude (give or take its own radius and what it
   can climb over the horizon and the look-ahead) and whose segment is within the obstacle's reach
   (:meth:`ndmpc.config.Scenario.obstacle_reach_m`), nearest surface first; the first
   ``options.obstacle_slots`` fill the problem's obstacle slots, the rest are dropped and
   counted;
2. their paths over k..k+p in i's frame at k: a static obstacle stays where it is; a moving one is
   predicted from its freshest measured state (its position and its velocity of that sample,
   sent by the supervisor over the network like a vehicle's state, SPEC 4's prediction);
3. the radius against each: its own plus ``d_safe`` (a vehicle is a disc of radius
   ``d_safe / 2``: this keeps it that far off the surface, with as much again to spare) plus
   its declared ``uncertainty_m``, and for a moving one what a constant-velocity prediction
   can miss since its measurement: it may stop any time, so it is a capsule from where the
   prediction puts it back along its velocity as far as it could have come since, and each
   turn its path can still make widens it by its size a sample
   (:meth:`~ndmpc.model.obstacles.MovingObstacle.turning_m`: on an arc, with the time since
   squared; a bound, not capped); at rest, it may set off
   (:meth:`~ndmpc.model.obstacles.MovingObstacle.deviation_m`).

The slots sit after the vehicles' (:func:`ndmpc.control.problem.robust_collision_rows`): each
step between samples kept clear (by rows of their own), the look-ahead past the horizon, the
recovery solve's slacks (their own) and the last resort's scoring hold for obstacles as for
vehicles.

**The detour rule** (``options.detour``; docs/DESIGN.md, Obstacles): a horizon of a few samples
sees no way around a wall, and a vehicle pressed against an obstacle with its place straight
behind it is in a local minimum. When the straight way from a vehicle to its place in the
formation has crossed an obstacle in reach (inflated by the radius above) for
:data:`BLOCKED_SAMPLES` samples in a row, the vehicle follows V0 instead, on V0's path (its line
through V0 along the formation's heading): at its place in a column behind V0
(:func:`column_place` times ``detour_trail_m``) or, when that is farther ahead of it,
``detour_trail_m`` ahead of it (a target far ahead presses a vehicle against the obstacle
harder than it pulls it along; V0's path is the scenario's to keep clear, and ``ndmpc check``
warns where it is not),
until its way has been clear for :data:`CLEAR_SAMPLES` samples, clear by a collision radius more
than it takes to block it (a way that is clear by a hair at a gap's edge would let the vehicle
leave the column there and slide along the wall past the gap, back and forth). Passing a pillar
blocks the way for a few samples only, and leaves the formation alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.formation.information import Broadcast, predict_aged_many
from ndmpc.model import rotate_earth_to_body
from ndmpc.model.obstacles import StaticObstacles, moving_obstacles, segment_segment_distance

BLOCKED_SAMPLES = 10  #: a vehicle whose way has been blocked this long joins the column
CLEAR_SAMPLES = 3  #: a detouring vehicle takes its place again after its way is clear this long


@dataclass(frozen=True)
class ObstaclesAhead:
    """The robust problem's view of the obstacles at k (``m`` slots, horizon ``p``).

    Attributes
    ----------
    pos : (m, p+1, 2) each obstacle's point (a disc's centre, a wall's first end) at k..k+p
        [m; own frame at k].
    ext : (m, 2) from that point to the segment's other end (0 for a disc) [m; own frame].
    radius : (m, p) the radius kept from each over step h [m].
    active : (m,) 1 for a slot that holds an obstacle in reach.
    in_reach : how many obstacles were in reach (before the slots' limit).
    dropped : those left out for want of slots.
    """

    pos: np.ndarray
    ext: np.ndarray
    radius: np.ndarray
    active: np.ndarray
    in_reach: int
    dropped: int

    def blocks(self, target: np.ndarray, extra_m: float = 0.0) -> bool:
        """Whether the straight way from the vehicle (the origin) to ``target`` (2,) [m; own
        frame at k] comes within an active obstacle's radius of the first step, widened by
        ``extra_m`` [m]."""
        on = self.active > 0.5
        if not on.any():
            return False
        origin = np.zeros((int(on.sum()), 2))
        gap = segment_segment_distance(origin, origin + target[None, :], self.pos[on, 0], self.ext[on])
        return bool(np.any(gap < self.radius[on, 0] + extra_m))


class ObstacleView:
    """What one agent knows of the scenario's obstacles: the static ones and the moving
    ones' shapes (module docstring); :meth:`ahead` is sample k's view.

    Parameters
    ----------
    slots : the problem's obstacle slots (:attr:`ndmpc.config.Scenario.problem_obstacles`).
    """

    def __init__(self, scenario: Scenario, slots: int) -> None:
        self.scenario = scenario
        self.slots = slots
        sc = scenario
        self.static = StaticObstacles.of(sc)
        self.static_reach = np.array([sc.obstacle_reach_m(int(n)) for n in self.static.source])
        self.moving = {m.sender: m for m in moving_obstacles(sc)}
        self.moving_reach = {
            m.sender: sc.obstacle_reach_m(n) for m, n in zip(self.moving.values(), sc.moving_obstacles, strict=True)
        }
        # an obstacle matters within the vehicle's own radius and its climb over horizon and look-ahead
        self.z_margin = 0.5 * sc.safety.d_safe_m + sc.u_max[2] * (sc.horizon + sc.options.lookahead_samples)
        self.d_safe = sc.safety.d_safe_m

    def ahead(self, k: int, q_own: np.ndarray, news: list[Broadcast], hold_age: int) -> ObstaclesAhead:
        """The obstacles in reach at k (module docstring) from the own configuration ``q_own``
        (4,) [earth frame] and the freshest state of each moving obstacle heard (``news``)."""
        p, slots = self.scenario.horizon, self.slots
        z = float(q_own[2])
        own = np.asarray(q_own[:2], dtype=float)
        st = self.static
        dist = st.distance(own) if len(st) else np.zeros(0)
        near = np.flatnonzero((dist < self.static_reach) & (z >= st.lo - self.z_margin) & (z <= st.hi + self.z_margin))
        # candidates: surface distance, points (p+1, 2) [earth], segments (2,), radii (p,)
        gaps = list(dist[near] - st.r[near])
        paths = [np.broadcast_to(st.xy[n], (p + 1, 2)) for n in near]
        exts = [st.ext[n] for n in near]
        radii = [np.full(p, st.r[n] + self.d_safe + st.uncertainty[n]) for n in near]
        heard = [b for b in news if b.vehicle in self.moving]
        if heard:  # an obstacle does not stop when its news does: no hold, its deviation bound grows instead
            q, future = predict_aged_many(heard, k, p, k + 2)  # every age is at most k + 1
            track = np.concatenate([q[:, None, :3], q[:, None, :3] + np.cumsum(future[:, :, :3], axis=1)], axis=1)
            for b, t in zip(heard, track, strict=True):
                m = self.moving[b.vehicle]
                lo, hi = (t[0, 2] + m.lo, t[0, 2] + m.hi) if m.sphere else (m.lo, m.hi)
                since = (k - b.k) + np.arange(1, p + 1)
                v = np.asarray(b.plan[0, :2], dtype=float)  # its motion over the sample measured
                moving = bool(np.any(v))
                # moving, it may stop any time: it lies on the way back to where it was measured
                # (a capsule back along its path), and turns widen it; at rest, it may set off
                back = -v * since[-1] if moving else np.zeros(2)
                grow = m.turning_m(since) if moving else m.deviation_m(since, moving=False)
                gap = float(np.hypot(*(t[0, :2] - own)))
                reach = self.moving_reach[b.vehicle] + float(np.hypot(*back)) + grow[-1]
                if gap >= reach or not lo - self.z_margin <= z <= hi + self.z_margin:
                    continue
                gaps.append(gap - m.radius_m)
                paths.append(t[:, :2])
                exts.append(back)
                radii.append(m.radius_m + self.d_safe + m.uncertainty_m + grow)
        pos = np.full((slots, p + 1, 2), 1e6)  # empty slots: far away (and inactive)
        ext = np.zeros((slots, 2))
        radius = np.zeros((slots, p))
        active = np.zeros(slots)
        order = np.argsort(np.asarray(gaps), kind="stable")[:slots]
        if order.size:
            taken = np.stack([paths[n] for n in order])  # (m, p+1, 2) [earth]
            rel = np.zeros((*taken.shape[:2], 4))
            rel[..., :2] = taken - own[None, None, :]
            pos[: order.size] = rotate_earth_to_body(np.full(rel.shape[:2], q_own[3]), rel)[..., :2]
            radius[: order.size] = np.stack([radii[n] for n in order])
            seg = np.zeros((order.size, 1, 4))
            seg[:, 0, :2] = np.stack([exts[n] for n in order])
            ext[: order.size] = rotate_earth_to_body(np.full(seg.shape[:2], q_own[3]), seg)[:, 0, :2]
            active[: order.size] = 1.0
        return ObstaclesAhead(pos, ext, radius, active, len(gaps), max(0, len(gaps) - slots))


def column_place(scenario: Scenario, vehicle_id: int) -> int:
    """Where a detouring vehicle flies in the column behind V0, 1 the nearest: its rank in the
    leader tree, breadth first (a leader ahead of its followers), ties by id."""
    children: dict[int, list[int]] = {}
    for v in scenario.vehicles:
        children.setdefault(v.leader, []).append(v.id)
    order, level = [], [VIRTUAL_LEADER_ID]
    while level:
        level = sorted(c for node in level for c in children.get(node, []))
        order += level
    return order.index(vehicle_id) + 1
