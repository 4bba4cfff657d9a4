"""What an agent knows (:mod:`ndmpc.formation.information`): predictions from delayed
broadcasts, stale data taken as a stopped vehicle, many vehicles at once."""

from __future__ import annotations

import numpy as np
import pytest

from ndmpc.formation.information import Broadcast, predict_aged, predict_aged_many
from ndmpc.model import step


def test_stale_data_means_a_stopped_vehicle() -> None:
    plan = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    msg = Broadcast(1, 10, np.zeros(4), plan)
    q, future = predict_aged(msg, 13, 3, hold_age=4)  # within hold_age: SPEC 4's prediction
    np.testing.assert_allclose(q[:2], [3.0, 0.0])
    np.testing.assert_allclose(future, plan)
    q, future = predict_aged(msg, 30, 3, hold_age=4)  # stopped where it was at stamp + 4
    np.testing.assert_allclose(q, step(step(step(step(np.zeros(4), plan[0]), plan[1]), plan[2]), plan[2]))
    assert not future.any()


def test_predictions_of_many_vehicles_at_once_equal_one_by_one() -> None:
    rng = np.random.default_rng(3)
    msgs = [
        Broadcast(v, int(rng.integers(0, 12)), rng.normal(size=4), rng.normal(size=(3, 4)) * 0.3) for v in range(1, 9)
    ]
    for k, hold_age in ((12, 4), (15, 2), (11, 20)):
        q, future = predict_aged_many(msgs, k, 4, hold_age)
        for n, msg in enumerate(msgs):
            q1, future1 = predict_aged(msg, k, 4, hold_age)
            np.testing.assert_allclose(q[n], q1, rtol=0, atol=1e-12)
            np.testing.assert_array_equal(future[n], future1)
    with pytest.raises(ValueError, match="stamped 11, after k = 10"):
        predict_aged_many(msgs, 10, 3, 4)
