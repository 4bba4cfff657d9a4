"""Who hears whom (SPEC 8): listening by distance, and the spatial cells that carry it.

A vehicle's broadcast reaches the vehicles within the listen radius R
(:attr:`ndmpc.config.Scenario.listen_radius_m`) of it, and those it is an ancestor of, at any
distance (a follower must hear its leaders). Both flights' emulated network applies this rule
(:class:`ndmpc.plant.network.Network`), on the true positions at the sample a message is sent.

On the bus the same rule is carried by key expressions: the horizontal plane is cut into square
cells of side ``R / 2``; a vehicle publishes its state under the key of the cell it is in, and an
agent subscribes to every cell that meets the disc of radius R around itself (and around where
it will be a sample later), so it receives every broadcast the rule lets it hear, and a bounded
number more: the work and the bytes of an agent grow with how dense the formation is around
it, not with N. With an infinite R (the paper's formulation: its problem has room for every
vehicle) an agent subscribes to every vehicle's key instead.
"""

from __future__ import annotations

import math

import numpy as np

Cell = tuple[int, int]

CELLS_PER_RADIUS = 2  # cell side R / 2: the cells that meet a disc cover about 2.2 times its area


def cell_size_m(listen_radius_m: float) -> float:
    """The side of a cell [m] for a listen radius [m]."""
    return listen_radius_m / CELLS_PER_RADIUS


def cell_of(xy: np.ndarray, size_m: float) -> Cell:
    """The cell holding the horizontal position ``xy`` (2,) [m; earth frame]."""
    return math.floor(float(xy[0]) / size_m), math.floor(float(xy[1]) / size_m)


def cells_meeting_disc(xy: np.ndarray, radius_m: float, size_m: float) -> set[Cell]:
    """Every cell that has a point within ``radius_m`` of ``xy`` (2,) [m]: the cells a vehicle
    at ``xy`` must listen to so that it hears every vehicle nearer than ``radius_m``."""
    x, y = float(xy[0]), float(xy[1])
    out = set()
    for cx in range(math.floor((x - radius_m) / size_m), math.floor((x + radius_m) / size_m) + 1):
        # the nearest point of the column's x-range to x
        dx = max(cx * size_m - x, 0.0, x - (cx + 1) * size_m)
        if dx > radius_m:
            continue
        half = math.sqrt(max(radius_m**2 - dx**2, 0.0))
        for cy in range(math.floor((y - half) / size_m), math.floor((y + half) / size_m) + 1):
            out.add((cx, cy))
    return out


def within_listen_radius(
    positions: np.ndarray, senders: np.ndarray, receivers: np.ndarray, radius_m: float
) -> np.ndarray:
    """For each link ``senders[j] -> receivers[j]`` (row indices into ``positions`` (n, >=2)
    [m; earth frame]), whether the two are horizontally nearer than ``radius_m``."""
    if math.isinf(radius_m):
        return np.ones(len(senders), bool)
    d = positions[senders, :2] - positions[receivers, :2]
    return np.einsum("ij,ij->i", d, d) < radius_m**2
