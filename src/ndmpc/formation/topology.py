"""Who listens to whom: the leader tree and the broadcasts each agent receives (SPEC 4, 6)."""

from __future__ import annotations

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario


def ancestors(scenario: Scenario, vehicle_id: int) -> list[int]:
    """The leaders above ``vehicle_id``, its own leader first and V0 last."""
    leader_of = {v.id: v.leader for v in scenario.vehicles}
    out = []
    node = leader_of[vehicle_id]
    while True:
        out.append(node)
        if node == VIRTUAL_LEADER_ID:
            return out
        node = leader_of[node]


def listens_to(scenario: Scenario, vehicle_id: int) -> list[int]:
    """The senders whose broadcasts agent ``vehicle_id`` receives: every ancestor up to V0 (its
    leader, and whom it may re-parent to), every other vehicle (for the collision
    constraint (21), l = 1..N, l != i) and every moving obstacle (its measured state, sent by
    the supervisor as :data:`~ndmpc.config.OBSTACLE_ID_BASE` + j; SPEC 9)."""
    others = [v for v in scenario.ids if v != vehicle_id]
    return sorted({*ancestors(scenario, vehicle_id), *others}) + scenario.obstacle_ids


def collision_set(own_xy: np.ndarray, known_xy: np.ndarray, reach_m: float) -> np.ndarray:
    """Who is near (SPEC 8): the indices of the vehicles whose last known horizontal position
    ``known_xy`` (n, 2) [m; earth frame] is within ``reach_m`` of ``own_xy`` (2,), nearest first.

    With ``reach_m`` the collision radius plus what both can travel within the horizon and the
    worst delay (:attr:`ndmpc.config.Scenario.collision_reach_m`), a vehicle outside the set
    cannot come within the radius during the horizon: leaving it out is exact.
    """
    dist = (
        np.hypot(*(np.asarray(known_xy, dtype=float) - np.asarray(own_xy, dtype=float)[None, :]).T)
        if len(known_xy)
        else np.zeros(0)
    )
    near = np.flatnonzero(dist < reach_m)
    return near[np.argsort(dist[near], kind="stable")]
