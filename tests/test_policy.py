"""The fault policy (:mod:`ndmpc.control.policy`): modes by the age of the leader's data,
re-parenting at exactly composed offsets."""

from __future__ import annotations

import numpy as np

from ndmpc.control.policy import (
    HOLD,
    NOMINAL,
    PREDICT,
    REPARENT,
    FaultPolicy,
    compose_offsets,
)
from ndmpc.formation.information import Broadcast
from ndmpc.model import displacement, rotate_body_to_earth

from .helpers import make_scenario


def bcast(vid: int, k: int) -> Broadcast:
    return Broadcast(vid, k, np.zeros(4), np.zeros((3, 4)))


def test_composed_offsets_are_exact() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q_l = rng.normal(size=4) * [20, 20, 5, 2]
        d_lj, d_ji = rng.normal(size=4) * [15, 15, 3, 1], rng.normal(size=4) * [15, 15, 3, 1]
        # place j at d_lj behind l, then i at d_ji behind j, by (16)
        psi_j = q_l[3] - d_lj[3]
        q_j = np.r_[q_l[:3] - rotate_body_to_earth(psi_j, d_lj)[:3], psi_j]
        psi_i = psi_j - d_ji[3]
        q_i = np.r_[q_j[:3] - rotate_body_to_earth(psi_i, d_ji)[:3], psi_i]
        np.testing.assert_allclose(displacement(q_j, q_i), d_ji, atol=1e-9)
        np.testing.assert_allclose(displacement(q_l, q_i), compose_offsets(d_ji, d_lj), atol=1e-9)


def test_policy_modes_by_age_and_reparenting() -> None:
    sc = make_scenario("paper")  # tau 1: fresh 1, hold 4, reparent 7
    assert sc.fault_ages == (1, 4, 7)
    pol = FaultPolicy(sc, 4)  # V4 follows V3 follows V2 follows V1 follows V0
    news = {v: bcast(v, 99) for v in (0, 1, 2, 3, 5)}
    assert pol.choose(100, news).mode == NOMINAL
    news[3] = bcast(3, 97)
    assert pol.choose(100, news).mode == PREDICT
    news[3] = bcast(3, 94)
    assert pol.choose(100, news).mode == HOLD
    news[3] = bcast(3, 92)
    c = pol.choose(100, news)
    assert (c.mode, c.leader, c.age) == (REPARENT, 2, 8)
    np.testing.assert_allclose(c.d_des, compose_offsets(sc.vehicle(4).offset, sc.vehicle(3).offset))
    news[2] = bcast(2, 80)  # V2 stale too: the next ancestor with fresh data
    assert pol.choose(100, news).leader == 1
    news[3] = bcast(3, 99)  # fresh again: back at once
    assert (pol.choose(100, news).mode, pol.choose(100, news).leader) == (NOMINAL, 3)
    assert FaultPolicy(sc, 1).choose(100, {0: bcast(0, 50)}).mode == HOLD  # no one above V0
    no_reparent = FaultPolicy(make_scenario("paper", faults={"reparent": False}), 4)
    assert no_reparent.choose(100, {**news, 3: bcast(3, 50)}).mode == HOLD
