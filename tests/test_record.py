"""The flight record (:mod:`ndmpc.output.record`): saved and loaded exactly, older records
still load, a file that is no record is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ndmpc.control.diagnostics import Diagnostics
from ndmpc.flight.local import simulate
from ndmpc.output.record import AGENT_ARRAYS, FlightRecord

from .helpers import make_scenario


def test_record_round_trip_and_diagnostics(tmp_path: Path) -> None:
    rec = simulate(make_scenario("paper", steps=4))
    rec.put_diagnostics(2, 1, Diagnostics(solve_ms=1.5, success=False, fallback=True, mode=2, followed=1, leader_age=7))
    rec.save(tmp_path / "r.npz")
    back = FlightRecord.load(tmp_path / "r.npz")
    for name in ("q", "u", "plans", "d_des", *AGENT_ARRAYS):
        np.testing.assert_array_equal(getattr(back, name), getattr(rec, name), err_msg=name)
    assert (back.solve_ms[2, 1], back.success[2, 1], back.fallback[2, 1], back.mode[2, 1]) == (1.5, False, True, 2)
    assert back.leader_age[2, 1] == 7 and back.truncated(2).mode.shape == (2, 5)


def test_records_from_before_the_fault_arrays_still_load(tmp_path: Path) -> None:
    rec = simulate(make_scenario("paper", steps=4))
    rec.save(tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz") as z:
        old = {k: z[k] for k in z.files if k not in ("mode", "followed", "leader_age", "lost")}
    np.savez(tmp_path / "old.npz", **old)
    back = FlightRecord.load(tmp_path / "old.npz")
    np.testing.assert_array_equal(back.q, rec.q)
    assert (back.mode == -1).all() and not back.lost.any() and back.followed[0].tolist() == [0, 1, 2, 3, 4]
    del old["q"]
    np.savez(tmp_path / "bad.npz", **old)
    with pytest.raises(ValueError, match="not a flight record"):
        FlightRecord.load(tmp_path / "bad.npz")
