"""Generated scenarios: formations of any size (:mod:`ndmpc.scenarios.formations`: grids,
chains, trees, the encounters, the paper's V over faulty networks) and worlds
(:mod:`ndmpc.scenarios.worlds`: obstacles along V0's path, the plant's disturbances, the world
family); :func:`suite_scenarios` is the robustness suite shipped in ``configs/suite/``."""

from __future__ import annotations

from typing import Any

from ndmpc.scenarios.formations import (
    PAPER_LIMITS,
    PAPER_REFERENCE,
    PAPER_SAFETY,
    PAPER_WEIGHTS,
    chain_scenario,
    crossing_angle_scenario,
    crossing_scenario,
    dead_agent_scenario,
    encounter_scenarios,
    grid_scenario,
    head_on_scenario,
    network_scenario,
    swap_scenario,
    tree_scenario,
)
from ndmpc.scenarios.worlds import (
    DISTURBANCES,
    FORMATIONS,
    NETWORKS,
    WORLDS,
    disturbed,
    generated,
    leader_path,
    obstacle_worlds,
    pillar_field,
    with_corridor,
    with_crossers,
    with_forest,
    with_wall_gap,
    world_family,
    world_scenarios,
)

__all__ = [
    "DISTURBANCES",
    "FORMATIONS",
    "NETWORKS",
    "PAPER_LIMITS",
    "PAPER_REFERENCE",
    "PAPER_SAFETY",
    "PAPER_WEIGHTS",
    "WORLDS",
    "chain_scenario",
    "crossing_angle_scenario",
    "crossing_scenario",
    "dead_agent_scenario",
    "disturbed",
    "encounter_scenarios",
    "generated",
    "grid_scenario",
    "head_on_scenario",
    "leader_path",
    "network_scenario",
    "obstacle_worlds",
    "pillar_field",
    "suite_scenarios",
    "swap_scenario",
    "tree_scenario",
    "with_corridor",
    "with_crossers",
    "with_forest",
    "with_wall_gap",
    "world_family",
    "world_scenarios",
]


def suite_scenarios() -> dict[str, dict[str, Any]]:
    """The robustness suite (``configs/suite/``, ``ndmpc suite``): the file's path in the suite's
    folder, without ``.yaml`` (the world family in ``world/``) -> scenario."""
    out: dict[str, dict[str, Any]] = {}
    for n in (10, 20):
        out[f"chain{n}"] = chain_scenario(n)
    out["tree15"] = tree_scenario(3)
    for n in (25, 50, 100):
        out[f"grid{n}"] = grid_scenario(n, steps=360)  # the last 100 samples well after the turn (120-240)
    out["crossing6"] = crossing_scenario(6)
    out.update(encounter_scenarios())  # headon8 among them
    out["dead_agent"] = dead_agent_scenario()
    for tau in range(1, 6):
        out[f"tau{tau}"] = network_scenario(f"tau{tau}", {"tau": tau, "jitter": 1 if tau < 3 else 2})
    for loss in (10, 20, 30):
        out[f"loss{loss}"] = network_scenario(f"loss{loss}", {"tau": 1, "loss": loss / 100})
    out["burst"] = network_scenario(
        "burst", {"tau": 2, "jitter": 1, "loss": 0.05, "burst_enter": 0.05, "burst_leave": 0.3}
    )
    out.update(world_scenarios())
    out.update({f"world/{name}": data for name, data in world_family().items()})  # a folder of their own
    return out
