"""The record persisted as it is flown: ``DIR/flight.journal``, an append-only file of samples.

The supervisor writes a header (the scenario, the run id, the schema) and then one frame per
sample flown: the configurations at k+1, the inputs and plans of k and every per-agent array's
row k. Each frame goes to the operating system as soon as it is written (a SIGKILL of the
supervisor loses none of them; ``fsync`` every :data:`FSYNC_EVERY` samples and at the end
bounds what a power cut can take). ``ndmpc recover DIR`` (:func:`read_journal`) turns the
frames that made it into a record again: metrics, trajectories, figures and a new recording.

Frames are length-prefixed msgpack maps; a torn last frame (the crash came mid-write) is
ignored, and everything before it is kept.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from ndmpc.config import Scenario, parse_scenario
from ndmpc.errors import UserError
from ndmpc.output.record import AGENT_ARRAYS, FlightRecord

JOURNAL = "flight.journal"
SCHEMA = 1
FSYNC_EVERY = 25  #: samples between the journal's fsyncs
_LEN = struct.Struct("<I")


def _arr(a: np.ndarray) -> list:
    return [str(a.dtype), list(a.shape), a.tobytes()]


def _unarr(x: list) -> np.ndarray:
    dtype, shape, raw = x
    return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()


class Journal:
    """Appends a flight's samples to ``path`` as they are flown (module docstring)."""

    def __init__(self, path: Path, scenario: Scenario, *, run_id: str) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._written = 0
        header = {"schema": SCHEMA, "run_id": run_id, "scenario": scenario.model_dump(by_alias=True)}
        self._frame(header)
        self._file.flush()

    def _frame(self, data: dict[str, Any]) -> None:
        raw = msgpack.packb(data, use_bin_type=True)
        self._file.write(_LEN.pack(len(raw)) + raw)

    def append(self, k: int, record: FlightRecord) -> None:
        """Sample k of ``record``: ``q[k+1]``, ``u[k]``, ``plans[k]``, each agent array's row and
        the world's (what the agents were told, the wind, the moving obstacles)."""
        self._frame(
            {
                "k": k,
                "q0": _arr(record.q[0]) if k == 0 else None,
                "q": _arr(record.q[k + 1]),
                "u": _arr(record.u[k]),
                "plans": _arr(record.plans[k]),
                "agent": {name: _arr(record.agent[name][k]) for name in AGENT_ARRAYS},
                "world": {
                    "q_measured": _arr(record.q_measured[k]),
                    "wind": _arr(record.wind[k]),
                    "obstacle_track": _arr(record.obstacle_track[k + 1]),
                    "obstacle_track0": _arr(record.obstacle_track[0]) if k == 0 else None,
                },
            }
        )
        self._file.flush()  # in the OS's hands: a killed process loses nothing written
        self._written += 1
        if self._written % FSYNC_EVERY == 0:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()


def read_journal(path: Path) -> tuple[Scenario, FlightRecord, dict[str, Any]]:
    """The scenario, the record of every complete frame, and ``{"run_id", "samples",
    "torn_bytes"}`` of a journal; refuse a file that is none, by name."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise UserError(f"{path}: cannot read ({err.strerror})") from None
    frames, pos = [], 0
    while pos + _LEN.size <= len(data):
        (n,) = _LEN.unpack_from(data, pos)
        if pos + _LEN.size + n > len(data):
            break  # torn: the crash came while this frame was written
        try:
            frames.append(msgpack.unpackb(data[pos + _LEN.size : pos + _LEN.size + n], raw=False))
        except Exception:
            break
        pos += _LEN.size + n
    if not frames or not isinstance(frames[0], dict) or frames[0].get("schema") != SCHEMA:
        raise UserError(f"{path}: not a flight journal (ndmpc writes {JOURNAL} while it flies)")
    header, samples = frames[0], frames[1:]
    scenario = parse_scenario(header["scenario"], source=f"{path} (its scenario)")
    rec = FlightRecord.empty(scenario, steps=len(samples))
    for frame in samples:
        k = frame["k"]
        if k >= rec.steps:  # frames are in order; a gap would be a bug, not a crash
            raise UserError(f"{path}: sample {k} out of order")
        if frame["q0"] is not None:
            rec.q[0] = _unarr(frame["q0"])
        rec.q[k + 1], rec.u[k], rec.plans[k] = _unarr(frame["q"]), _unarr(frame["u"]), _unarr(frame["plans"])
        for name, row in frame["agent"].items():
            rec.agent[name][k] = _unarr(row)
        world = frame.get("world")  # absent from journals written before the world (SPEC 9, 10)
        if world:
            rec.q_measured[k], rec.wind[k] = _unarr(world["q_measured"]), _unarr(world["wind"])
            rec.obstacle_track[k + 1] = _unarr(world["obstacle_track"])
            if world["obstacle_track0"] is not None:
                rec.obstacle_track[0] = _unarr(world["obstacle_track0"])
    return scenario, rec, {"run_id": header["run_id"], "samples": len(samples), "torn_bytes": len(data) - pos}
