"""Who listens to whom: the leader tree and the broadcasts each agent receives (SPEC 4, 6)."""

from __future__ import annotations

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
    """The vehicles whose broadcasts agent ``vehicle_id`` receives: every ancestor up to V0 (its
    leader, and whom it may re-parent to) and every other vehicle (for the collision
    constraint (21), l = 1..N, l != i)."""
    others = [v for v in scenario.ids if v != vehicle_id]
    return sorted({*ancestors(scenario, vehicle_id), *others})
