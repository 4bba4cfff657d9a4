"""The Rerun recording of a flight: streamed live and always saved as ``DIR/flight.rrd``.

This is the only module that imports rerun. Logging runs on a background thread fed by a
queue, so it stays out of the lock-step loop (each ``log`` call costs 30-100 us), and the
scalar series, most of a sample's calls, are sent a batch of samples at a time (:class:`ScalarSeries`).

Entities (timelines ``step`` = k and ``time`` = k Ts):

- ``world`` (static): Z up (``ViewCoordinates``, the earth frame of SPEC 1) and the
  ``AnnotationContext`` that gives each vehicle its label and its colour (:func:`colour`),
  the same in the 3D scene and in every plot;
- ``world/vehicles`` points and ``world/headings`` arrows of V0..VN, ``world/trails/Vi``,
  ``world/links`` leader-follower segments, ``world/plans/Vi`` each agent's predicted path,
  ``world/reference`` V0's whole reference path (static);
- ``displacement/{x,y,z,psi}/Vi`` (a line) and ``.../Vi_desired`` (dots every
  :data:`DESIRED_EVERY` samples in the same colour: Rerun 0.41 draws no dashed lines): Fig. 4
  as time series;
- ``solver/solve_ms/Vi``, ``network/message_age/Vi`` (age of the freshest data from the own
  leader at k [samples]), ``safety/min_separation_m``;
- ``modes/fault/Vi``: the fault mode as a state timeline (``StateChange`` at each switch:
  nominal, predict, hold, reparent, gone) and, with the robust formulation, ``modes/solve/Vi``
  (nominal, relaxed, recovery, last resort, gone);
- ``events``: one text log, a line at every switch of mode or of the vehicle followed, when a
  process is lost or rejoins, when a robust solve leaves nominal, and when a vehicle starts or
  ends a detour around an obstacle;
- ``summary``: the flight's metrics as a text document, at the end;
- with obstacles (SPEC 9): ``world/obstacles/static`` (cylinders, spheres, walls: static),
  ``world/obstacles/moving`` (moving ones, at each sample) and ``safety/obstacle_clearance/Vi``
  (each vehicle's distance to the nearest obstacle's surface at k and on to k + 1);
- with the plant's disturbances (SPEC 10): ``plant/wind/{x,y,z}`` [m/s] and ``world/wind`` (an
  arrow at V0, 10 x the wind), and ``world/measured`` (what each agent was told of its
  position, with its error ``plant/localisation_m/Vi``);
- beyond :data:`~ndmpc.output.plots.PANELS_UP_TO` followers, also ``errors/position/*`` and
  ``errors/yaw/*`` (the worst, median, 10 % and 90 % of the followers' errors ``|d - d~|``
  at k) and ``errors/depth/d<n>`` (the median position error of depth n of the leader tree).

One blueprint (:func:`blueprint`), sent once as the recording's default: the 3D scene with the
event log and the summary beside it, the four displacement plots (beyond a handful of
followers: the error bands and the errors by depth instead, what a person can read), the solver, age and
separation plots, the state timelines; every plot shows the whole flight; legends are hidden
(each vehicle's colour is its label's in the 3D scene). Rows are batched into chunks of up to
:data:`CHUNK_ROWS` rows or one second (``ChunkBatcherConfig``), so a flight's recording holds
a few chunks per entity instead of one per sample; the scalar series go out as columns of up to
:data:`SERIES_EVERY` samples or :data:`SERIES_WAIT_S` of waiting, which holds the same rows.
"""

from __future__ import annotations

import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ndmpc.config import Obstacle, Scenario, obstacle_extent
from ndmpc.control.diagnostics import SOLVE_KINDS, solve_kind
from ndmpc.control.policy import MODES
from ndmpc.formation.reference import reference_trajectory
from ndmpc.formation.topology import ancestors
from ndmpc.model import displacement, horizontal_separations, rollout_many, wrap_angle
from ndmpc.model.obstacles import clearances
from ndmpc.output.plots import PANELS_UP_TO
from ndmpc.output.record import FlightRecord

APPLICATION_ID = "ndmpc"
TRAIL = 80  # samples of trail behind each vehicle
COMPONENTS = ("x", "y", "z", "psi")
UNITS = {"x": "m", "y": "m", "z": "m", "psi": "rad"}
DESIRED_EVERY = 4  #: samples between two dots of a desired value
CHUNK_ROWS = 512  #: rows per chunk at most (a chunk is also closed after a second)
SERIES_EVERY = 64  #: samples of the scalar series sent in one call at most
SERIES_WAIT_S = 1.0  #: wall time the oldest buffered scalar waits at most [s]
V0_COLOUR = (235, 235, 235)  # the virtual leader: white on the viewer's dark background
# one colour per vehicle V1, V2, ... (matplotlib's tab10 without its grey), repeated beyond 9
PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
FAULT_STATES = {
    "nominal": (44, 160, 44),
    "predict": (255, 200, 40),
    "hold": (255, 127, 14),
    "reparent": (148, 103, 189),
    "gone": (214, 39, 40),
}
SOLVE_STATES = {
    "nominal": (44, 160, 44),
    "relaxed (25d)": (255, 200, 40),
    "recovery": (255, 127, 14),
    "last resort": (214, 39, 40),
    "gone": (110, 110, 110),
}


def colour(vid: int) -> tuple[int, int, int]:
    """The colour of vehicle ``vid`` (RGB, 0-255) everywhere in the recording."""
    return V0_COLOUR if vid == 0 else PALETTE[(vid - 1) % len(PALETTE)]


def _whole_flight() -> list[rrb.VisibleTimeRange]:
    """Both timelines (``step``, ``time``) shown from the first sample to the last."""
    every = rrb.TimeRangeBoundary.infinite()
    return [rrb.VisibleTimeRange(t, start=every, end=every) for t in ("step", "time")]


def _plot(name: str, origin: str) -> rrb.TimeSeriesView:
    # the data of the whole flight, and an X axis over all of it (not a window at the cursor)
    every = rrb.TimeRangeBoundary.infinite()
    axis = rrb.archetypes.TimeAxis(
        view_range=rrb.TimeRange(start=every, end=every), link=rrb.components.LinkAxis.Independent
    )
    return rrb.TimeSeriesView(
        name=name, origin=origin, plot_legend=rrb.PlotLegend(visible=False), time_ranges=_whole_flight(), axis_x=axis
    )


BANDS = ("worst", "p90", "median", "p10")  # the summary series of errors/position and errors/yaw


def blueprint(ids: list[int], *, robust: bool = False, obstacles: bool = False, plant: bool = False) -> rrb.Blueprint:
    """The layout of a flight of vehicles ``ids`` (its followers; no view without one), with the
    obstacles' clearance plot and the plant's plots where the flight has them."""
    if not ids:
        return rrb.Blueprint()
    if len(ids) > PANELS_UP_TO:
        errors = rrb.Grid(
            _plot("position error |e_xyz| [m]: worst, 90 %, median, 10 %", "errors/position"),
            _plot("heading error |e_psi| [rad]: worst, 90 %, median, 10 %", "errors/yaw"),
            _plot("median position error by depth [m]", "errors/depth"),
        )
    else:
        errors = rrb.Grid(*[_plot(f"d_{c} [{UNITS[c]}] (dots: desired)", f"displacement/{c}") for c in COMPONENTS])
    timelines = [rrb.StateTimelineView(name="fault mode", origin="modes/fault", time_ranges=_whole_flight())]
    if robust:
        timelines.append(rrb.StateTimelineView(name="robust solve", origin="modes/solve", time_ranges=_whole_flight()))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="formation (Z up; colours as in every plot)", origin="world"),
                rrb.Tabs(
                    rrb.TextLogView(name="events", origin="events"),
                    rrb.TextDocumentView(name="summary", origin="summary"),
                ),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                errors,
                rrb.Horizontal(
                    _plot("solve [ms]", "solver"),
                    _plot("data age [k]", "network"),
                    _plot("min sep. [m]", "safety/min_separation_m"),
                    *([_plot("obstacle clearance [m]", "safety/obstacle_clearance")] if obstacles else []),
                    *(
                        [_plot("wind [m/s]", "plant/wind"), _plot("localisation error [m]", "plant/localisation_m")]
                        if plant
                        else []
                    ),
                ),
                rrb.Horizontal(*timelines),
                row_shares=[4, 2, 2],
            ),
            column_shares=[3, 2],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


class SeriesRefused(RuntimeError):
    """Rerun refused some of a batch's series: ``samples`` samples lost rows (the cause chained)."""

    def __init__(self, samples: int, refused: int, cause: Exception) -> None:
        super().__init__(f"{refused} scalar series of {samples} samples refused: {cause!r}")
        self.samples = samples


class ScalarSeries:
    """The scalar series of the recording, buffered and sent as columns.

    A ``log`` call costs the recorder's thread Rerun's fixed work per call whatever it
    carries, and the scalars are most of a sample's calls (four displacement components, the
    solve time and the data age of every follower); one ``send_columns`` per series per batch
    of up to :data:`SERIES_EVERY` samples carries the same rows on the same timelines. A batch
    goes out when it is full or when its oldest row has waited :data:`SERIES_WAIT_S` (a live
    viewer lags by that much more at most; the chunk batcher already holds rows up to a
    second), and whatever is left at :meth:`flush` from ``drain``.
    """

    def __init__(self, stream: rr.RecordingStream, sample_time_s: float) -> None:
        self.stream = stream
        self.sample_time_s = sample_time_s
        self._rows: dict[str, tuple[list[int], list[float]]] = {}  # entity -> (steps, values)
        self._samples = 0
        self._since = 0.0  # monotonic time of the batch's first sample

    def add(self, entity: str, k: int, value: float) -> None:
        """One value of the series ``entity`` at sample k (``rr.Scalars(value)`` at step k)."""
        steps, values = self._rows.setdefault(entity, ([], []))
        steps.append(k)
        values.append(float(value))

    def sampled(self) -> None:
        """A sample's values are all added: send the batch if it is full or old enough."""
        now = time.monotonic()
        if self._samples == 0:
            self._since = now
        self._samples += 1
        if self._samples >= SERIES_EVERY or now - self._since >= SERIES_WAIT_S:
            self.flush()

    def flush(self) -> None:
        """Send every buffered row, each series in one call; raise :class:`SeriesRefused` after
        trying them all if Rerun refused any (the buffer is emptied either way: the next batch
        starts clean)."""
        rows, samples, self._rows, self._samples = self._rows, self._samples, {}, 0
        refused, cause = 0, None
        for entity, (steps, values) in rows.items():
            # the nanoseconds set_time(duration=k Ts) gives: round(1e9 * seconds)
            ns = np.array([round(1e9 * (k * self.sample_time_s)) for k in steps], dtype="timedelta64[ns]")
            try:
                self.stream.send_columns(
                    entity,
                    indexes=[rr.TimeColumn("step", sequence=steps), rr.TimeColumn("time", duration=ns)],
                    columns=rr.Scalars.columns(scalars=values),
                )
            except Exception as err:  # the other series still go out
                refused, cause = refused + 1, err
        if cause is not None:
            raise SeriesRefused(max(samples, 1), refused, cause) from cause


class Recorder:
    """Streams and saves a flight. ``sample`` is cheap (a queue put); ``finish`` flushes."""

    def __init__(
        self,
        scenario: Scenario,
        path: Path,
        *,
        run_id: str,
        connect: str | None = None,
        spawn: bool = False,
        enabled: bool = True,
    ) -> None:
        self.sc = scenario
        self.path = Path(path)
        self.enabled = enabled
        self._queue: queue.Queue = queue.Queue()
        self._closed = False
        self._drained = False
        self._state: dict[int, tuple[int, int]] = {}  # agent -> (mode shown, vehicle followed)
        self._kind: dict[int, int] = {}  # agent -> robust solve kind shown last
        self._detour: dict[int, bool] = {}  # agent -> detouring (SPEC 9) shown last
        self.errors = 0  # samples the viewer side failed to log, whole or in part (metrics.json)
        self.last_error = ""
        if not enabled:
            return
        batching = rr.ChunkBatcherConfig(flush_tick=1.0, flush_num_rows=CHUNK_ROWS)
        self.stream = rr.RecordingStream(
            APPLICATION_ID, recording_id=f"{run_id}-{scenario.name}-{scenario.seed}", batcher_config=batching
        )
        sinks: list[Any] = [rr.FileSink(str(self.path))]
        if connect:
            sinks.append(rr.GrpcSink(connect))
        bp = blueprint(
            scenario.ids, robust=scenario.robust, obstacles=bool(scenario.obstacles), plant=scenario.plant.active
        )
        if spawn:
            self.stream.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        self.stream.set_sinks(*sinks, default_blueprint=bp)  # the only blueprint sent
        self._series = ScalarSeries(self.stream, scenario.sample_time_s)
        self._static()
        self._thread = threading.Thread(target=self._run, name="rerun-recorder", daemon=True)
        self._thread.start()

    def _static(self) -> None:
        s = self.stream
        ids = [0, *self.sc.ids]
        s.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        s.log(
            "world",
            rr.AnnotationContext([rr.AnnotationInfo(id=n, label=f"V{v}", color=colour(v)) for n, v in enumerate(ids)]),
            static=True,
        )
        q0, _ = reference_trajectory(self.sc, self.sc.steps)
        s.log("world/reference", rr.LineStrips3D([q0[:, :3]], colors=[[160, 160, 160]], radii=0.05), static=True)
        for v in self.sc.vehicles:
            c = colour(v.id)
            for comp in COMPONENTS:
                s.log(
                    f"displacement/{comp}/V{v.id}_desired",
                    rr.SeriesPoints(colors=[c], names=f"V{v.id} desired", markers="circle", marker_sizes=1.5),
                    static=True,
                )
                s.log(
                    f"displacement/{comp}/V{v.id}",
                    rr.SeriesLines(colors=[c], names=f"V{v.id} from V{v.leader}", widths=1.5),
                    static=True,
                )
            s.log(f"solver/solve_ms/V{v.id}", rr.SeriesLines(colors=[c], names=f"V{v.id}"), static=True)
            s.log(f"network/message_age/V{v.id}", rr.SeriesLines(colors=[c], names=f"V{v.id}"), static=True)
            s.log(
                f"modes/fault/V{v.id}",
                rr.StateConfiguration(
                    values=list(FAULT_STATES), labels=list(FAULT_STATES), colors=list(FAULT_STATES.values())
                ),
                static=True,
            )
            if self.sc.robust:
                s.log(
                    f"modes/solve/V{v.id}",
                    rr.StateConfiguration(
                        values=list(SOLVE_STATES), labels=list(SOLVE_STATES), colors=list(SOLVE_STATES.values())
                    ),
                    static=True,
                )
        s.log("safety/min_separation_m", rr.SeriesLines(colors=[V0_COLOUR], names="min separation"), static=True)
        self._static_world()
        self._depth = np.array([len(ancestors(self.sc, v)) for v in self.sc.ids])
        if len(self.sc.ids) > PANELS_UP_TO:
            shades = {"worst": (230, 80, 60), "p90": (120, 160, 230), "median": (40, 110, 220), "p10": (120, 160, 230)}
            for what in ("position", "yaw"):
                for band in BANDS:
                    s.log(f"errors/{what}/{band}", rr.SeriesLines(colors=[shades[band]], names=band), static=True)
            for d in range(1, int(self._depth.max()) + 1):
                shade = int(60 + 170 * (d - 1) / max(1, int(self._depth.max()) - 1))
                s.log(
                    f"errors/depth/d{d}",
                    rr.SeriesLines(colors=[(shade, 200, 255 - shade)], names=f"depth {d}"),
                    static=True,
                )

    def _static_world(self) -> None:
        """The static obstacles, and the series styles of the obstacles' and the plant's plots."""
        s, sc = self.stream, self.sc
        static = [ob for ob in sc.obstacles if not ob.moving]
        top = float(max([sc.leader.start[2], *(v.start[2] for v in sc.vehicles)])) + 20.0
        for kind, archetype in _obstacle_archetypes(static, top).items():
            s.log(f"world/obstacles/static/{kind}", archetype, static=True)
        for v in sc.vehicles:
            c = colour(v.id)
            if sc.obstacles:
                s.log(f"safety/obstacle_clearance/V{v.id}", rr.SeriesLines(colors=[c], names=f"V{v.id}"), static=True)
            if sc.plant.active:
                s.log(f"plant/localisation_m/V{v.id}", rr.SeriesLines(colors=[c], names=f"V{v.id}"), static=True)
        if sc.plant.active:
            for comp, c in zip("xyz", ((230, 80, 60), (60, 200, 90), (80, 140, 230)), strict=True):
                s.log(f"plant/wind/{comp}", rr.SeriesLines(colors=[c], names=f"wind {comp}"), static=True)

    # -- producer side (supervisor loop) ---------------------------------------------------
    def sample(self, k: int, record: FlightRecord) -> None:
        if not self.enabled or self._drained:
            return
        lo = max(0, k + 1 - TRAIL)
        kind = solve_kind(record.relaxed[k], record.recovery[k], record.last_resort[k])
        faults = np.stack(
            [record.mode[k], record.followed[k], record.leader_age[k], record.lost[k], kind, record.detour[k]]
        ).astype(int)
        world = (record.obstacle_track[k].copy(), record.q_measured[k].copy(), record.wind[k].copy())
        self._queue.put(
            (k, record.q[lo : k + 2].copy(), record.plans[k].copy(), record.solve_ms[k].copy(), faults, world)
        )

    # -- consumer side ---------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    self._series.flush()
                else:
                    self._log(*item)
            except SeriesRefused as err:  # a batch's samples lost rows: each counted
                self.errors += err.samples
                self.last_error = str(err)
            except Exception as err:  # a viewer problem must never stop the flight: counted
                self.errors += 1
                self.last_error = repr(err)
            if item is None:
                return

    def _log(
        self,
        k: int,
        q_hist: np.ndarray,
        plans: np.ndarray,
        solve_ms: np.ndarray,
        faults: np.ndarray,
        world: tuple[np.ndarray, np.ndarray, np.ndarray],
    ) -> None:
        """``faults`` (6, N): mode, vehicle followed, leader data age, lost, robust solve kind,
        detour, per agent at k; ``world``: the moving obstacles' positions (M, 3), what the agents were
        told (N + 1, 4) and the wind (3,) at k."""
        s, sc = self.stream, self.sc
        ids = [0, *sc.ids]
        row = {v: n for n, v in enumerate(ids)}
        leaders = [v.leader for v in sc.vehicles]
        q_k = q_hist[-2]  # configurations at k (q_hist ends at k + 1)
        s.set_time("step", sequence=k)
        s.set_time("time", duration=k * sc.sample_time_s)
        labels = ["V0", *[f"V{v}" for v in sc.ids]]
        s.log("world/vehicles", rr.Points3D(q_k[:, :3], labels=labels, radii=0.6, class_ids=np.arange(len(ids))))
        heading = np.stack([np.cos(q_k[:, 3]), np.sin(q_k[:, 3]), np.zeros(len(ids))], axis=1) * 3.0
        s.log("world/headings", rr.Arrows3D(origins=q_k[:, :3], vectors=heading, class_ids=np.arange(len(ids))))
        paths = rollout_many(q_k, plans)  # each agent's plan from where it is (V0's row unused)
        for n, vid in enumerate(ids):
            s.log(f"world/trails/V{vid}", rr.LineStrips3D([q_hist[:-1, n, :3]], class_ids=[n]))
            if vid != 0:
                s.log(f"world/plans/V{vid}", rr.LineStrips3D([paths[n, :, :3]], class_ids=[n], radii=0.08))
        links = [np.stack([q_k[row[l], :3], q_k[row[v], :3]]) for v, l in zip(sc.ids, leaders, strict=True)]
        s.log("world/links", rr.LineStrips3D(links, colors=[[120, 120, 120]], radii=0.03))
        lead_rows = [row[l] for l in leaders]
        d = displacement(q_k[lead_rows], q_k[1:])
        d[:, 3] = wrap_angle(d[:, 3])
        for n, v in enumerate(sc.vehicles):
            for c, comp in enumerate(COMPONENTS):
                self._series.add(f"displacement/{comp}/V{v.id}", k, d[n, c])
                if k % DESIRED_EVERY == 0:
                    self._series.add(f"displacement/{comp}/V{v.id}_desired", k, v.offset[c])
            if np.isfinite(solve_ms[n]):
                self._series.add(f"solver/solve_ms/V{v.id}", k, solve_ms[n])
            mode, followed, age, lost, kind, detour = faults[:, n]
            if bool(detour) != self._detour.get(v.id, False):
                say = "its way blocked: detour on V0's path" if detour else "its way clear: back to its place"
                s.log("events", rr.TextLog(f"V{v.id}: {say}", level="WARN" if detour else "INFO"))
                self._detour[v.id] = bool(detour)
            if age >= 0:
                self._series.add(f"network/message_age/V{v.id}", k, age)
            shown = -1 if lost else int(mode)
            before = self._state.get(v.id)
            now = (shown, int(followed))
            if before is None or before[0] != shown:  # a state timeline holds changes only
                s.log(f"modes/fault/V{v.id}", rr.StateChange(state="gone" if shown < 0 else MODES[shown]))
            if before is not None and before != now:
                s.log("events", rr.TextLog(_switch_text(v.id, before, now, age), level="WARN"))
            self._state[v.id] = now
            if sc.robust:
                shown_kind = -1 if lost else int(kind)
                if self._kind.get(v.id) != shown_kind:
                    s.log(f"modes/solve/V{v.id}", rr.StateChange(state=list(SOLVE_STATES)[shown_kind]))
                    if shown_kind > 0:
                        s.log("events", rr.TextLog(f"V{v.id}: {SOLVE_KINDS[shown_kind]}", level="WARN"))
                self._kind[v.id] = shown_kind
        if len(sc.ids) > 1:
            self._series.add("safety/min_separation_m", k, horizontal_separations(q_k[1:]).min())
        if len(sc.ids) > PANELS_UP_TO:
            self._log_error_bands(k, d)
        self._log_world(k, q_hist[-2:], *world)
        self._series.sampled()

    def _log_world(self, k: int, q_pair: np.ndarray, obstacles: np.ndarray, told: np.ndarray, wind: np.ndarray) -> None:
        """The obstacles and the plant at k (module docstring); ``q_pair`` (2, N + 1, 4) the
        configurations at k and k + 1."""
        s, sc = self.stream, self.sc
        if sc.moving_obstacles:
            moving = [sc.obstacles[n] for n in sc.moving_obstacles]
            top = float(q_pair[0, :, 2].max()) + 20.0
            placed = [
                ob.model_copy(update={"path": None, "center": list(at[: 3 if ob.kind == "sphere" else 2])})
                for ob, at in zip(moving, obstacles, strict=True)
            ]
            for kind, archetype in _obstacle_archetypes(placed, top).items():
                s.log(f"world/obstacles/moving/{kind}", archetype)
        if sc.obstacles:
            gap = clearances(sc, q_pair[:, 1:])[0]
            for n, vid in enumerate(sc.ids):
                self._series.add(f"safety/obstacle_clearance/V{vid}", k, gap[n])
        if sc.plant.active:
            for c, comp in enumerate("xyz"):
                self._series.add(f"plant/wind/{comp}", k, wind[c])
            s.log("world/wind", rr.Arrows3D(origins=[q_pair[0, 0, :3]], vectors=[10.0 * wind], colors=[[90, 200, 255]]))
            err = np.linalg.norm(told[1:, :3] - q_pair[0, 1:, :3], axis=1)
            for n, vid in enumerate(sc.ids):
                self._series.add(f"plant/localisation_m/V{vid}", k, err[n])
            s.log("world/measured", rr.Points3D(told[1:, :3], radii=0.25, colors=[[255, 255, 255, 120]]))

    def _log_error_bands(self, k: int, d: np.ndarray) -> None:
        """The followers' errors at k in a few series (module docstring), from their
        displacements ``d`` (N, 4) [follower frames]."""
        e = d - np.array([v.offset for v in self.sc.vehicles])
        pos, yaw = np.linalg.norm(e[:, :3], axis=1), np.abs(wrap_angle(e[:, 3]))
        for what, err in (("position", pos), ("yaw", yaw)):
            p10, median, p90 = np.percentile(err, [10, 50, 90])
            for band, value in zip(BANDS, (err.max(), p90, median, p10), strict=True):
                self._series.add(f"errors/{what}/{band}", k, value)
        for depth in np.unique(self._depth):
            self._series.add(f"errors/depth/d{depth}", k, np.median(pos[self._depth == depth]))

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
            self.stream.log(
                "summary", rr.TextDocument(_summary_markdown(metrics), media_type="text/markdown"), static=True
            )
        self.stream.flush()
        self.stream.disconnect()

    close = finish


OBSTACLE_COLOUR = (170, 120, 90, 160)  # obstacles: translucent brown


def _obstacle_archetypes(obstacles: list[Obstacle], top: float) -> dict[str, Any]:
    """Rerun archetypes for placed obstacles (``center`` set), by kind: cylinders (an unbounded
    extent drawn from 0 to ``top`` [m]), spheres as ellipsoids, walls as boxes (their round
    ends left out)."""
    out: dict[str, Any] = {}
    cyl = [ob for ob in obstacles if ob.kind == "cylinder"]
    if cyl:
        ext = [obstacle_extent(ob) for ob in cyl]
        lo = [max(0.0, a) if np.isinf(a) else a for a, _ in ext]
        hi = [top if np.isinf(b) else b for _, b in ext]
        out["cylinders"] = rr.Cylinders3D(
            lengths=[h - l for l, h in zip(lo, hi, strict=True)],
            radii=[ob.radius_m for ob in cyl],
            centers=[[ob.center[0], ob.center[1], 0.5 * (l + h)] for ob, l, h in zip(cyl, lo, hi, strict=True)],
            colors=[OBSTACLE_COLOUR],
        )
    sph = [ob for ob in obstacles if ob.kind == "sphere"]
    if sph:
        out["spheres"] = rr.Ellipsoids3D(
            centers=[ob.center for ob in sph], half_sizes=[[ob.radius_m] * 3 for ob in sph], colors=[OBSTACLE_COLOUR]
        )
    walls = [ob for ob in obstacles if ob.kind == "wall"]
    if walls:
        centres, halves, angles = [], [], []
        for ob in walls:
            (x0, y0), (x1, y1) = ob.ends
            lo, hi = obstacle_extent(ob)
            lo, hi = (0.0 if np.isinf(lo) else lo), (top if np.isinf(hi) else hi)
            centres.append([0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (lo + hi)])
            halves.append([0.5 * float(np.hypot(x1 - x0, y1 - y0)), 0.5 * ob.thickness_m, 0.5 * (hi - lo)])
            angles.append(rr.RotationAxisAngle(axis=[0, 0, 1], radians=float(np.arctan2(y1 - y0, x1 - x0))))
        out["walls"] = rr.Boxes3D(
            centers=centres, half_sizes=halves, rotation_axis_angles=angles, colors=[OBSTACLE_COLOUR]
        )
    return out


def _switch_text(vid: int, before: tuple[int, int], now: tuple[int, int], age: int) -> str:
    def name(state: tuple[int, int]) -> str:
        return "process gone" if state[0] < 0 else f"{MODES[state[0]]} (following V{state[1]})"

    return f"V{vid}: {name(before)} -> {name(now)}; leader data {age} samples old"


def _summary_markdown(metrics: dict) -> str:
    import json

    return "# Flight metrics\n\n```json\n" + json.dumps(metrics, indent=2) + "\n```\n"
