"""Kinematics (14), displacement (16), the exact formation vector model (17)-(18), and the
vehicles' limits."""

from ndmpc.model.kinematics import (
    displacement,
    formation_update,
    horizontal_separations,
    rollout,
    rollout_many,
    rotate_body_to_earth,
    rotate_earth_to_body,
    step,
    wrap_angle,
)
from ndmpc.model.limits import clip_to_limits, fallback_plan

__all__ = [
    "clip_to_limits",
    "displacement",
    "fallback_plan",
    "formation_update",
    "horizontal_separations",
    "rollout",
    "rollout_many",
    "rotate_body_to_earth",
    "rotate_earth_to_body",
    "step",
    "wrap_angle",
]
