"""Kinematics (14), displacement (16) and the exact formation vector model (17)-(18)."""

from ndmpc.model.kinematics import (
    displacement,
    formation_update,
    horizontal_separations,
    rollout,
    rotate_body_to_earth,
    rotate_earth_to_body,
    step,
    wrap_angle,
)

__all__ = [
    "displacement",
    "formation_update",
    "horizontal_separations",
    "rollout",
    "rotate_body_to_earth",
    "rotate_earth_to_body",
    "step",
    "wrap_angle",
]
