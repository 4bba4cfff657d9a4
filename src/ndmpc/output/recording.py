"""The Rerun recording of a flight: streamed live and always saved as ``DIR/flight.rrd``.

This is the only module that imports rerun. Logging runs on a background thread fed by a
queue, so it stays out of the lock-step loop (each ``log`` call costs 30-100 us).

Entities (timelines ``step`` = k and ``time`` = k Ts):

- ``world/vehicles`` points and ``world/headings`` arrows of V0..VN, ``world/trails/Vi``,
  ``world/links`` leader-follower segments, ``world/plans/Vi`` each agent's predicted path,
  ``world/reference`` V0's whole reference path (static);
- ``displacement/{x,y,z,psi}/Vi`` and ``.../Vi_desired``: Fig. 4 as time series;
- ``solver/solve_ms/Vi``, ``network/message_age/Vi`` (age of the freshest data from the own
  leader at k [samples]), ``safety/min_separation_m``;
- ``robust/kind/Vi`` (robust formulation: 0 nominal, 1 (25d) relaxed, 2 recovery, 3 last resort,
  -1 process gone) and ``robust/events``, a text log line whenever an agent leaves nominal;
- ``faults/mode/Vi`` (0 nominal, 1 predict, 2 hold, 3 reparent, -1 process gone) and
  ``faults/events``, a text log line at every switch of mode or of the vehicle followed, and
  whenever a process is lost or rejoins.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ndmpc.config import Scenario
from ndmpc.control.diagnostics import SOLVE_KINDS, solve_kind
from ndmpc.control.policy import MODES
from ndmpc.formation.reference import reference_trajectory
from ndmpc.model import displacement, horizontal_separations, rollout, wrap_angle
from ndmpc.output.record import FlightRecord

APPLICATION_ID = "ndmpc"
TRAIL = 80  # samples of trail behind each vehicle
COMPONENTS = ("x", "y", "z", "psi")


def blueprint(ids: list[int]) -> rrb.Blueprint:
    followers = [f"V{v}" for v in ids]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="formation", origin="world"),
            rrb.Vertical(
                rrb.Grid(*[rrb.TimeSeriesView(name=f"d_{c}", origin=f"displacement/{c}") for c in COMPONENTS]),
                rrb.Horizontal(
                    rrb.TimeSeriesView(name="solve time [ms]", origin="solver"),
                    rrb.TimeSeriesView(name="message age [samples]", origin="network"),
                    rrb.TimeSeriesView(name="fault mode", origin="faults/mode"),
                    rrb.TimeSeriesView(name="solve kind", origin="robust/kind"),
                    rrb.TimeSeriesView(name="min separation [m]", origin="safety"),
                ),
                row_shares=[3, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    ) if followers else rrb.Blueprint()


class Recorder:
    """Streams and saves a flight. ``sample`` is cheap (a queue put); ``finish`` flushes."""

    def __init__(self, scenario: Scenario, path: Path, *, run_id: str, connect: str | None = None,
                 spawn: bool = False, enabled: bool = True) -> None:
        self.sc = scenario
        self.path = Path(path)
        self.enabled = enabled
        self._queue: queue.Queue = queue.Queue()
        self._closed = False
        self._drained = False
        self._state: dict[int, tuple[int, int]] = {}  # agent -> (mode shown, vehicle followed)
        self._kind: dict[int, int] = {}  # agent -> robust solve kind shown last
        self.errors = 0  # samples the viewer side failed to log (reported in metrics.json)
        self.last_error = ""
        if not enabled:
            return
        self.stream = rr.RecordingStream(APPLICATION_ID, recording_id=f"{run_id}-{scenario.name}-{scenario.seed}")
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if connect:
            sinks.append(rr.GrpcSink(connect))
        bp = blueprint(scenario.ids)
        if spawn:
            self.stream.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        self.stream.set_sinks(*sinks, default_blueprint=bp)
        self.stream.send_blueprint(bp)
        self._static()
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    def _static(self) -> None:
        s = self.stream
        q0, _ = reference_trajectory(self.sc, self.sc.steps)
        s.log("world/reference", rr.LineStrips3D([q0[:, :3]], colors=[[160, 160, 160]], radii=0.05), static=True)
        for v in self.sc.vehicles:
            for comp in COMPONENTS:
                s.log(f"displacement/{comp}/V{v.id}_desired",
                      rr.SeriesLines(colors=[[0, 0, 0]], names=f"V{v.id} desired", widths=1.0), static=True)
                s.log(f"displacement/{comp}/V{v.id}", rr.SeriesLines(names=f"V{v.id} from V{v.leader}"), static=True)

    # -- producer side (supervisor loop) ---------------------------------------------------
    def sample(self, k: int, record: FlightRecord) -> None:
        if not self.enabled or self._drained:
            return
        lo = max(0, k + 1 - TRAIL)
        kind = solve_kind(record.relaxed[k], record.recovery[k], record.last_resort[k])
        faults = np.stack([record.mode[k], record.followed[k], record.leader_age[k], record.lost[k], kind]).astype(int)
        self._queue.put((k, record.q[lo : k + 2].copy(), record.plans[k].copy(), record.solve_ms[k].copy(), faults))

    # -- consumer side ---------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                self._log(*item)
            except Exception as err:  # a viewer problem must never stop the flight: counted
                self.errors += 1
                self.last_error = repr(err)

    def _log(self, k: int, q_hist: np.ndarray, plans: np.ndarray, solve_ms: np.ndarray, faults: np.ndarray) -> None:
        """``faults`` (5, N): mode, vehicle followed, leader data age, lost, robust solve kind,
        per agent at k."""
        s, sc = self.stream, self.sc
        ids = [0, *sc.ids]
        row = {v: n for n, v in enumerate(ids)}
        leaders = [v.leader for v in sc.vehicles]
        q_k = q_hist[-2]  # configurations at k (q_hist ends at k + 1)
        s.set_time("step", sequence=k)
        s.set_time("time", duration=k * sc.sample_time_s)
        labels = ["V0", *[f"V{v}" for v in sc.ids]]
        s.log("world/vehicles", rr.Points3D(q_k[:, :3], labels=labels, radii=0.6,
                                             class_ids=np.arange(len(ids))))
        heading = np.stack([np.cos(q_k[:, 3]), np.sin(q_k[:, 3]), np.zeros(len(ids))], axis=1) * 3.0
        s.log("world/headings", rr.Arrows3D(origins=q_k[:, :3], vectors=heading, class_ids=np.arange(len(ids))))
        for n, vid in enumerate(ids):
            s.log(f"world/trails/V{vid}", rr.LineStrips3D([q_hist[:-1, n, :3]], class_ids=[n]))
            if vid != 0:
                path = rollout(q_k[n], plans[n])
                s.log(f"world/plans/V{vid}", rr.LineStrips3D([path[:, :3]], class_ids=[n], radii=0.08))
        links = [np.stack([q_k[row[l], :3], q_k[row[v], :3]]) for v, l in zip(sc.ids, leaders, strict=True)]
        s.log("world/links", rr.LineStrips3D(links, colors=[[120, 120, 120]], radii=0.03))
        lead_rows = [row[l] for l in leaders]
        d = displacement(q_k[lead_rows], q_k[1:])
        d[:, 3] = wrap_angle(d[:, 3])
        for n, v in enumerate(sc.vehicles):
            for c, comp in enumerate(COMPONENTS):
                s.log(f"displacement/{comp}/V{v.id}", rr.Scalars(d[n, c]))
                s.log(f"displacement/{comp}/V{v.id}_desired", rr.Scalars(v.offset[c]))
            if np.isfinite(solve_ms[n]):
                s.log(f"solver/solve_ms/V{v.id}", rr.Scalars(solve_ms[n]))
            mode, followed, age, lost, kind = faults[:, n]
            if age >= 0:
                s.log(f"network/message_age/V{v.id}", rr.Scalars(age))
            shown = -1 if lost else mode
            s.log(f"faults/mode/V{v.id}", rr.Scalars(shown))
            before = self._state.get(v.id)
            now = (int(shown), int(followed))
            if before is not None and before != now:
                s.log("faults/events", rr.TextLog(_switch_text(v.id, before, now, age), level="WARN"))
            self._state[v.id] = now
            if sc.robust:
                shown_kind = -1 if lost else int(kind)
                s.log(f"robust/kind/V{v.id}", rr.Scalars(shown_kind))
                if shown_kind != self._kind.get(v.id, 0) and shown_kind > 0:
                    s.log("robust/events", rr.TextLog(f"V{v.id}: {SOLVE_KINDS[shown_kind]}", level="WARN"))
                self._kind[v.id] = shown_kind
        if len(sc.ids) > 1:
            s.log("safety/min_separation_m", rr.Scalars(horizontal_separations(q_k[1:]).min()))

    def drain(self) -> dict[str, Any]:
        """Log every queued sample (the logging thread ends) and report how it went:
        ``{"errors": n, "last_error": text}`` (``metrics.json``: ``recording``)."""
        if self.enabled and not self._drained:
            self._drained = True
            self._queue.put(None)
            self._thread.join(timeout=60)
        return {"enabled": self.enabled, "errors": self.errors, "last_error": self.last_error}

    def finish(self, metrics: dict | None = None) -> None:
        """Drain the queue, log the metrics (if any) and flush: the file gets its footer."""
        if not self.enabled or self._closed:
            return
        self.drain()
        self._closed = True
        if metrics is not None:
            self.stream.log("summary", rr.TextDocument(_summary_markdown(metrics), media_type="text/markdown"),
                            static=True)
        self.stream.flush()
        self.stream.disconnect()

    close = finish


def _switch_text(vid: int, before: tuple[int, int], now: tuple[int, int], age: int) -> str:
    def name(state: tuple[int, int]) -> str:
        return "process gone" if state[0] < 0 else f"{MODES[state[0]]} (following V{state[1]})"

    return f"V{vid}: {name(before)} -> {name(now)}; leader data {age} samples old"


def _summary_markdown(metrics: dict) -> str:
    import json

    return "# Flight metrics\n\n```json\n" + json.dumps(metrics, indent=2) + "\n```\n"
