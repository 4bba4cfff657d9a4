"""The Rerun recording's scalar series (``ndmpc.output.rerun_log``): sent in batches of columns,
they must hold exactly what one ``log`` a sample held: every sample once, at its step and its
time, with the value the flight's record implies, the last partial batch included."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from ndmpc.flight.local import simulate
from ndmpc.model import displacement, horizontal_separations, wrap_angle
from ndmpc.output import rerun_log
from ndmpc.output.rerun_log import COMPONENTS, SERIES_EVERY, Recorder

from .helpers import make_scenario

STEPS = SERIES_EVERY + 13  # two batches at least, the last one partial (flushed at the end only)


@pytest.fixture(scope="module")
def flight():
    """The pair flown in-process, Ts = 0.1 s (whose multiples are not exact in binary)."""
    sc = make_scenario("pair", steps=STEPS, sample_time_s=0.1)
    return sc, simulate(sc)


def series(rrd: Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Every scalar series of a recording: entity -> (steps, time [ns], values), by step."""
    rows: dict[str, list[tuple[int, int, float]]] = defaultdict(list)
    for chunk in RrdReader(str(rrd)).store().stream():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        steps = batch.column("step").to_pylist()
        times = batch.column("time").cast("int64").to_pylist()
        for k, t, v in zip(steps, times, batch.column("Scalars:scalars").to_pylist(), strict=True):
            rows[chunk.entity_path].append((k, t, *v))
    out = {}
    for entity, got in rows.items():
        got.sort()
        k, t, v = (np.array(col) for col in zip(*got, strict=True))
        out[entity] = (k, t, v)
    return out


def test_scalar_series_hold_every_sample_at_its_time_with_the_records_value(flight, tmp_path: Path) -> None:
    sc, rec = flight
    recorder = Recorder(sc, tmp_path / "flight.rrd", run_id="series")
    for k in range(STEPS):
        recorder.sample(k, rec)
    recorder.finish({"ok": True})
    assert recorder.errors == 0, recorder.last_error
    got = series(tmp_path / "flight.rrd")
    steps = np.arange(STEPS)
    q = rec.q[:STEPS]
    ids = [0, *sc.ids]
    leaders = [ids.index(v.leader) for v in sc.vehicles]
    for n, v in enumerate(sc.vehicles):
        d = displacement(q[:, leaders[n]], q[:, n + 1])
        d[:, 3] = wrap_angle(d[:, 3])
        for c, comp in enumerate(COMPONENTS):
            k, t, value = got[f"/displacement/{comp}/V{v.id}"]
            np.testing.assert_array_equal(k, steps)  # each sample once: none lost, none twice
            assert t.tolist() == [round(1e9 * (j * sc.sample_time_s)) for j in steps]  # as set_time
            np.testing.assert_array_equal(value, d[:, c])
            k, _, value = got[f"/displacement/{comp}/V{v.id}_desired"]
            np.testing.assert_array_equal(k, steps[steps % rerun_log.DESIRED_EVERY == 0])
            np.testing.assert_array_equal(value, np.full(k.size, v.offset[c]))
        k, _, value = got[f"/solver/solve_ms/V{v.id}"]
        np.testing.assert_array_equal(k, steps)
        np.testing.assert_array_equal(value, rec.solve_ms[:STEPS, n])
    k, _, value = got["/safety/min_separation_m"]
    np.testing.assert_array_equal(value, [horizontal_separations(q[j, 1:]).min() for j in steps])


def test_refused_series_count_every_sample_they_cost_and_the_recorder_ends(flight, tmp_path: Path, monkeypatch) -> None:
    sc, rec = flight

    def refuse(*args, **kwargs):
        raise RuntimeError("viewer gone")

    recorder = Recorder(sc, tmp_path / "flight.rrd", run_id="refused")
    monkeypatch.setattr(recorder.stream, "send_columns", refuse)
    for k in range(STEPS):
        recorder.sample(k, rec)
    report = recorder.drain()  # returns: the thread ended though its last flush failed too
    assert report["errors"] == STEPS  # every sample lost its scalars: the full batch and the tail
    assert "viewer gone" in report["last_error"]
    recorder.finish()
