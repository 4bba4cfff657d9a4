"""The spatial cells that carry who hears whom (SPEC 8), against the geometry they stand for."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ndmpc.formation.neighbourhood import (
    cell_of,
    cell_size_m,
    cells_meeting_disc,
    within_listen_radius,
)


def _distance_to_cell(xy: np.ndarray, cell: tuple[int, int], size: float) -> float:
    """The exact distance from ``xy`` to the closed square ``cell``."""
    lo = np.array(cell, float) * size
    d = np.maximum(np.maximum(lo - xy, 0.0), xy - (lo + size))
    return float(np.hypot(*d))


@pytest.mark.parametrize("radius", [10.0, 44.3, 7.0])
def test_cells_are_exactly_those_meeting_the_disc(radius: float) -> None:
    rng = np.random.default_rng(7)
    size = cell_size_m(radius)
    for _ in range(200):
        xy = rng.uniform(-500.0, 500.0, 2)
        got = cells_meeting_disc(xy, radius, size)
        # every cell in a box around the disc, classified by its exact distance
        c0 = cell_of(xy, size)
        box = {(c0[0] + i, c0[1] + j) for i in range(-4, 5) for j in range(-4, 5)}
        want = {c for c in box if _distance_to_cell(xy, c, size) <= radius}
        assert got == want, xy


def test_every_vehicle_within_the_radius_is_in_a_cell_listened_to() -> None:
    rng = np.random.default_rng(3)
    radius = 30.0
    size = cell_size_m(radius)
    for _ in range(2000):
        me = rng.uniform(-200.0, 200.0, 2)
        other = me + rng.uniform(0.0, radius) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
        assert cell_of(other, size) in cells_meeting_disc(me, radius, size)


def test_cells_are_bounded_by_the_disc_not_the_world() -> None:
    # side R/2: the cells meeting a disc of radius R fit in a 6 x 6 block (at most 32 of them)
    radius = 40.0
    counts = {
        len(cells_meeting_disc(np.array([x, y]), radius, cell_size_m(radius)))
        for x in np.linspace(-1e4, 1e4, 37)
        for y in np.linspace(-1e4, 1e4, 37)
    }
    assert max(counts) <= 32 and min(counts) >= 16


def test_cell_of_floors_negative_coordinates() -> None:
    assert cell_of(np.array([-0.1, 0.0]), 10.0) == (-1, 0)
    assert cell_of(np.array([19.99, -20.0]), 10.0) == (1, -2)


def test_within_listen_radius_is_the_horizontal_distance() -> None:
    positions = np.array([[0.0, 0.0, 0.0, 0.0], [3.0, 4.0, 100.0, 1.0], [6.0, 8.0, 0.0, 0.0]])
    senders, receivers = np.array([0, 0, 1]), np.array([1, 2, 2])
    assert within_listen_radius(positions, senders, receivers, 5.01).tolist() == [True, False, True]
    assert within_listen_radius(positions, senders, receivers, 5.0).tolist() == [False, False, False]
    assert within_listen_radius(positions, senders, receivers, math.inf).all()
