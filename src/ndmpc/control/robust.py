"""What the robust formulation knows of the others at sample k (SPEC 7, 8): who is near, where
each of them will be over the horizon, and how far from there it could be.

For agent i at sample k, from the freshest broadcast of every other vehicle:

1. the collision set: the vehicles whose last known horizontal position is within
   :attr:`~ndmpc.config.Scenario.collision_reach_m` (:func:`ndmpc.formation.topology.collision_set`),
   nearest first; the first ``options.collision_slots`` fill the problem's slots, the rest are
   dropped and counted (with the reach's margin they are also the farthest);
2. their predicted paths over k..k+p (SPEC 4's prediction, a vehicle whose data is older than
   ``hold_age`` taken to have stopped), in i's frame at k;
3. the radius against each at each step: ``d_safe + horizon_margin_m`` plus the uncertainty of
   its position, which grows with every sample its held plan is extrapolated past its end
   (:func:`ndmpc.formation.information.uncertainty_m`), up to ``options.uncertainty_cap_m``;
4. the right-hand rule: two vehicles closing on each other head-on (their straight-line
   closest approach within the radius plus ``options.passing_bias_m``) would, being alike,
   both swerve the same way or neither; each shifts the other's predicted path by
   ``passing_bias_m`` to its own left, so both pass on the right.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ndmpc.config import Scenario
from ndmpc.formation.information import (
    Broadcast,
    held_steps,
    predict_aged_many,
    uncertainty_m,
)
from ndmpc.formation.topology import collision_set
from ndmpc.model import rollout_many, rotate_earth_to_body


@dataclass(frozen=True)
class OthersAhead:
    """The robust problem's view of the others at k (shapes: ``n`` slots, horizon ``p``).

    Attributes
    ----------
    pos : (n, p+1, 2) predicted horizontal positions at k..k+p [m; own frame at k].
    radius : (n, p) collision radius against each over step h [m].
    active : (n,) 1 for a slot that holds a vehicle of the collision set.
    ids : the vehicles in the slots, nearest first.
    neighbours : the size of the collision set (before the slots' limit).
    dropped : members left out for want of slots.
    obstacles : robust with obstacles: how many were in reach (SPEC 9).
    ext : (n, 2) each slot's segment (0 for a vehicle or a disc) [m; own frame]; None without obstacles.
    obstacles_dropped : obstacles in reach left out for want of slots.
    """

    pos: np.ndarray
    radius: np.ndarray
    active: np.ndarray
    ids: tuple[int, ...]
    neighbours: int
    dropped: int
    obstacles: int = 0
    ext: np.ndarray | None = None
    obstacles_dropped: int = 0

    def with_obstacles(self, view) -> OthersAhead:
        """These vehicles' slots followed by the obstacle slots of ``view``
        (:class:`ndmpc.control.obstacles.ObstaclesAhead`): the problem's rows treat both alike;
        ``obstacles`` counts those in reach and ``obstacles_dropped`` those left out for want of
        slots, ``ext`` (n, 2) holds each slot's segment (0 for a vehicle or a disc;
        :func:`ndmpc.control.problem.robust_collision_rows`)."""
        return OthersAhead(
            np.concatenate([self.pos, view.pos]),
            np.concatenate([self.radius, view.radius]),
            np.concatenate([self.active, view.active]),
            self.ids,
            self.neighbours,
            self.dropped,
            view.in_reach,
            np.concatenate([np.zeros((self.pos.shape[0], 2)), view.ext]),
            view.dropped,
        )


CLOSING_MIN = 0.5  #: closing speed above which the right-hand rule applies [m per sample]


def others_ahead(
    scenario: Scenario,
    slots: int,
    k: int,
    q_own: np.ndarray,
    others: list[Broadcast],
    hold_age: int,
    own_velocity: np.ndarray | None = None,
) -> OthersAhead:
    """The collision set of sample k and what the problem needs of it (module docstring).

    Parameters
    ----------
    slots : the problem's room for others.
    q_own : (4,) own configuration at k [earth frame].
    others : the freshest broadcast of every other vehicle known (V0 excluded).
    own_velocity : (2,) own horizontal velocity [m per sample; own frame] (the input applied at
        k-1), for the right-hand rule; None: no rule.
    """
    p = scenario.horizon
    pos = np.full((slots, p + 1, 2), 1e6)  # empty slots: far away (and inactive)
    radius = np.zeros((slots, p))
    active = np.zeros(slots)
    near = collision_set(q_own[:2], np.array([m.q[:2] for m in others]).reshape(-1, 2), scenario.collision_reach_m)
    taken = [others[n] for n in near[:slots]]
    if taken:
        q, future = predict_aged_many(taken, k, p, hold_age)
        rel = rollout_many(q, future) - q_own[None, None, :]
        rel[..., 3] = 0.0
        pos[: len(taken)] = rotate_earth_to_body(np.full(rel.shape[:2], q_own[3]), rel)[..., :2]
        ages = k - np.array([m.k for m in taken])
        plan_len = taken[0].plan.shape[0]
        unknown = uncertainty_m(held_steps(ages, plan_len, p, hold_age), scenario.rate_xy, scenario.speed_xy)
        radius[: len(taken)] = scenario.collision_radius_m + np.minimum(unknown, scenario.options.uncertainty_cap_m)
        active[: len(taken)] = 1.0
        if own_velocity is not None and scenario.options.passing_bias_m > 0:
            pos[: len(taken)] = pass_on_the_right(
                pos[: len(taken)], radius[: len(taken), 0], own_velocity, scenario.options.passing_bias_m
            )
    return OthersAhead(
        pos, radius, active, tuple(m.vehicle for m in taken), int(near.size), int(max(0, near.size - slots))
    )


def pass_on_the_right(pos: np.ndarray, radius: np.ndarray, own_velocity: np.ndarray, bias_m: float) -> np.ndarray:
    """The others' paths ``pos`` (n, p+1, 2) [own frame], those closing head-on shifted by
    ``bias_m`` to this vehicle's left (module docstring, item 4).

    A vehicle is closing head-on when its distance shrinks by more than :data:`CLOSING_MIN` a
    sample and the straight-line closest approach of the two (own velocity ``own_velocity``
    (2,), the other's its mean predicted velocity) lies within ``radius`` (n,) plus ``bias_m``.
    """
    p = pos.shape[1] - 1
    rel0 = pos[:, 0]  # the other, seen from here
    v_rel = (pos[:, -1] - pos[:, 0]) / p - np.asarray(own_velocity, dtype=float)[None, :]
    dist = np.linalg.norm(rel0, axis=1)
    speed = np.linalg.norm(v_rel, axis=1)
    closing = -np.einsum("ij,ij->i", rel0, v_rel) / np.maximum(dist, 1e-9)
    miss = np.abs(rel0[:, 0] * v_rel[:, 1] - rel0[:, 1] * v_rel[:, 0]) / np.maximum(speed, 1e-9)
    head_on = (closing > CLOSING_MIN) & (miss < radius + bias_m)
    if not head_on.any():
        return pos
    u = -v_rel[head_on] / speed[head_on, None]  # this vehicle's motion relative to the other
    left = np.stack([-u[:, 1], u[:, 0]], axis=1)
    out = pos.copy()
    out[head_on] += bias_m * left[:, None, :]
    return out
