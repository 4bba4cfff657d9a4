"""Plane geometry the scenario, the obstacles and the world generators share: one home for the
distance from a point to a segment (a vehicle to a wall's capsule, a generated pillar to V0's
path)."""

from __future__ import annotations

import numpy as np


def point_segment_distance(w: np.ndarray, ext: np.ndarray) -> np.ndarray:
    """Distance from points to segments [m]: ``w`` (..., 2) each point less its segment's first
    end, ``ext`` (..., 2) the segment (0: a point)."""
    length2 = np.einsum("...c,...c->...", ext, ext)
    t = np.clip(np.einsum("...c,...c->...", w, ext) / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)
    return np.linalg.norm(w - t[..., None] * ext, axis=-1)


def distance_to_segment(p: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
    """Distance from the point ``p`` to the segment ``a b`` [m] (one point: :func:`point_segment_distance`)."""
    return float(point_segment_distance(np.subtract(p, a, dtype=float), np.subtract(b, a, dtype=float)))
