"""The library: load a scenario, fly it (in one process or distributed), look at the result.

Everything a script or a notebook needs, exported from :mod:`ndmpc`::

    import ndmpc

    sc = ndmpc.load("paper")                                  # a bundled scenario, a file or a mapping
    stiff = ndmpc.load("paper", weights={"rho": [40, 40, 40, 200]})  # sections merged over it
    a, b = ndmpc.simulate(sc), ndmpc.simulate(stiff)          # one process, lock-step: the reference
    print(a.final_error, b.min_separation_m)
    a.plot()                                                  # the paper's fig. 3, as a matplotlib figure
    df = a.to_pandas()                                        # one row per sample and vehicle
    d = ndmpc.fly(sc, out="runs/paper")                       # every role its own OS process, over Zenoh
    s = ndmpc.fly_suite(["headon8", "tau4"], perturb=5)           # many flights, judged

The command line (:mod:`ndmpc.cli`) is a thin layer over these functions.
"""

from __future__ import annotations

import copy
import json
import tempfile
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ndmpc.config import Scenario, load_scenario, parse_scenario
from ndmpc.errors import UserError
from ndmpc.output.record import FlightRecord

# the suite's entry point is fly_suite: ``ndmpc.suite`` is the subpackage that holds the suite
__all__ = [
    "Comparison",
    "FlightResult",
    "Sample",
    "SuiteResult",
    "compare",
    "fly",
    "fly_suite",
    "load",
    "simulate",
    "sweep",
]

ScenarioLike = Scenario | str | Path | Mapping[str, Any]


def load(source: ScenarioLike, **sections: Any) -> Scenario:
    """A validated scenario from a bundled name (``"paper"``), a YAML file, a mapping (what YAML
    gives) or a :class:`~ndmpc.config.Scenario`, with ``sections`` merged over it key by key
    (``weights={"mu": 1.0}`` changes one weight and keeps the others).

    Raises :class:`~ndmpc.config.ConfigError` naming the key, for a bad value anywhere.
    """
    if isinstance(source, Scenario):
        data = source.model_dump(by_alias=True)
        name = source.name
    elif isinstance(source, Mapping):
        data = copy.deepcopy(dict(source))
        name = str(data.get("name", "scenario"))
    else:
        if not sections:
            return load_scenario(source)
        data = load_scenario(source).model_dump(by_alias=True)
        name = str(data["name"])
    for key, value in sections.items():
        data[key] = _merged(data.get(key), value)
    return parse_scenario(data, source=name)


def _merged(base: Any, over: Any) -> Any:
    if isinstance(base, Mapping) and isinstance(over, Mapping):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merged(base.get(k), v)
        return out
    return copy.deepcopy(over)


@dataclass
class FlightResult:
    """A flight's outcome: its record, its metrics and where its artefacts are.

    Attributes
    ----------
    scenario : what was flown.
    record : the trajectories, inputs, plans and per-agent diagnostics
        (:class:`~ndmpc.output.record.FlightRecord`; shapes, units and frames in its docstring).
    metrics : what ``metrics.json`` holds (README, "What a flight reports").
    out : the folder of its artefacts, or None (a flight kept in memory).
    exit_code : the distributed flight's exit code (0: it finished); 0 for :func:`simulate`.
    """

    scenario: Scenario
    record: FlightRecord
    metrics: dict[str, Any]
    out: Path | None = None
    exit_code: int = 0

    # -- named views ------------------------------------------------------------------------
    @property
    def ids(self) -> list[int]:
        """The vehicles' ids, V0 (0) first: the order of the second axis of :attr:`q` and :attr:`u`."""
        return [int(v) for v in self.record.ids]

    @property
    def t(self) -> np.ndarray:
        """(K + 1,) the time of each sample [s]."""
        return np.arange(self.record.steps + 1) * self.record.sample_time_s

    @property
    def q(self) -> np.ndarray:
        """(K + 1, N + 1, 4) configurations [m, m, m, rad; earth frame], V0 first."""
        return self.record.q

    @property
    def u(self) -> np.ndarray:
        """(K, N + 1, 4) the inputs applied [normalised: m, m, m, rad per sample; body frames]."""
        return self.record.u

    @property
    def errors(self) -> np.ndarray:
        """(K + 1, N, 4) each follower's displacement error ``d - d~`` [m, m, m, rad; its frame]."""
        e = self.record.d - self.record.d_des[None]
        e[..., 3] = (e[..., 3] + np.pi) % (2 * np.pi) - np.pi
        return e

    @property
    def final_error(self) -> dict[int, dict[str, Any]]:
        """Per follower: ``position_m``, ``yaw_rad`` (the last 100 samples), ``end_position_m``,
        ``end_yaw_rad`` (the last 10), ``reform_s`` (from when it stayed in place; None: never)."""
        return {int(v): e for v, e in self.metrics["final_error"].items()}

    @property
    def min_separation_m(self) -> float:
        """The smallest horizontal distance between two vehicles over the flight [m]."""
        return float(self.metrics["min_separation_m"])

    @property
    def verdict(self) -> dict[str, Any]:
        """The suite's criteria applied to this flight (:func:`ndmpc.suite.criteria.judge`):
        ``safe``, ``no_vehicle_lost``, ``within_limits``, ``rarely_desperate``, ``lost_vehicles``
        and ``passed``."""
        from ndmpc.suite.criteria import judge

        return judge(self.metrics, self.scenario)

    @property
    def passed(self) -> bool:
        """Whether the flight passes the suite's criteria (:attr:`verdict`) and, flown
        distributed, finished clean (exit code 0)."""
        return bool(self.verdict["passed"]) and self.exit_code == 0

    @property
    def diagnostics(self) -> dict[str, np.ndarray]:
        """Per agent and sample (K, N): solve time, success, fallbacks, robust solve kinds,
        fault modes (:data:`ndmpc.output.record.AGENT_ARRAYS`)."""
        return dict(self.record.agent)

    # -- other forms ------------------------------------------------------------------------
    def to_pandas(self, run: str | None = None):
        """One row per sample and vehicle (V0 included): ``sample``, ``time_s``, ``vehicle``,
        ``x``, ``y``, ``z``, ``psi`` and, for followers, ``error_x`` ... ``error_psi`` (NaN for V0);
        with ``run``, a first column ``run`` of that name (frames of several runs concatenate:
        :func:`compare`). Needs pandas (``pip install pandas``)."""
        try:
            import pandas as pd
        except ImportError:
            raise UserError("FlightResult.to_pandas needs pandas: pip install pandas") from None
        steps, n = self.q.shape[:2]
        err = np.full((steps, n, 4), np.nan)
        err[:, 1:] = self.errors
        frame = {
            "sample": np.repeat(np.arange(steps), n),
            "time_s": np.repeat(self.t, n),
            "vehicle": np.tile(self.ids, steps),
        }
        for i, name in enumerate(("x", "y", "z", "psi")):
            frame[name] = self.q[:, :, i].ravel()
        for i, name in enumerate(("error_x", "error_y", "error_z", "error_psi")):
            frame[name] = err[:, :, i].ravel()
        if run is not None:
            frame = {"run": np.full(steps * n, run, dtype=object), **frame}
        return pd.DataFrame(frame)

    def plot(self, kind: str = "trajectories"):
        """The paper's figures as a matplotlib figure: ``trajectories`` (fig. 3) or
        ``displacements`` (fig. 4; bands beyond a handful of vehicles)."""
        from ndmpc.output.plots import figure3, figure4

        if kind == "trajectories":
            return figure3(self.record, scenario=self.scenario)
        if kind == "displacements":
            return figure4(self.record)
        raise UserError(f"plot {kind!r}: choose trajectories or displacements")

    def save(self, out: str | Path) -> Path:
        """Write the artefacts (``metrics.json``, ``trajectories.npz``, the figures) into ``out``."""
        from ndmpc.output.artefacts import write_artefacts

        out = Path(out)
        extra = {k: v for k, v in self.metrics.items() if k in ("network", "distributed", "recording")}
        self.metrics = write_artefacts(self.record, self.scenario, out, wall_s=self.metrics["wall_s"], extra=extra)
        self.out = out
        return out

    @classmethod
    def from_folder(cls, out: str | Path, scenario: Scenario | None = None) -> FlightResult:
        """A finished flight's artefacts read back (its scenario from ``scenario.yaml`` there, or given)."""
        out = Path(out)
        metrics = json.loads((out / "metrics.json").read_text())
        if scenario is None:
            scenario = load_scenario(out / "scenario.yaml")
        return cls(scenario, FlightRecord.load(out / "trajectories.npz"), metrics, out)

    def __repr__(self) -> str:
        worst = max((e["end_position_m"] for e in self.metrics["final_error"].values()), default=0.0)
        return (
            f"FlightResult({self.scenario.name!r}, {self.record.steps} samples, {len(self.ids) - 1} vehicles, "
            f"min separation {self.min_separation_m:.2f} m, worst error at the end {worst:.3f} m)"
        )


@dataclass(frozen=True)
class Sample:
    """What :func:`simulate`'s ``on_sample`` is shown once sample ``k`` is closed (copies: the
    callback may keep them).

    Attributes
    ----------
    k : the sample just closed.
    t_s : the time it ends at, ``(k + 1) * sample_time_s`` [s].
    ids : the vehicles' ids, V0 (0) first: the rows of ``q`` and ``u``.
    q : (N + 1, 4) configurations at k + 1 [m, m, m, rad; earth frame].
    u : (N + 1, 4) the inputs applied over sample k [normalised; body frames].
    """

    k: int
    t_s: float
    ids: tuple[int, ...]
    q: np.ndarray
    u: np.ndarray


@dataclass
class Comparison:
    """Flights side by side (:func:`compare`).

    Attributes
    ----------
    results : the flights by run name, in the order given.
    """

    results: dict[str, FlightResult]

    def table(self):
        """One row per run (pandas): ``run``, ``scenario``, ``samples``, ``vehicles``,
        ``worst_end_error_m`` (the largest follower's ``end_position_m``), ``min_separation_m``,
        ``min_obstacle_clearance_m`` (NaN without obstacles), ``solver_failures``,
        ``deadline_misses``, ``exit_code``, ``passed``."""
        try:
            import pandas as pd
        except ImportError:
            raise UserError("Comparison.table needs pandas: pip install pandas") from None
        rows = []
        for run, r in self.results.items():
            m = r.metrics
            rows.append(
                {
                    "run": run,
                    "scenario": r.scenario.name,
                    "samples": r.record.steps,
                    "vehicles": len(r.ids) - 1,
                    "worst_end_error_m": max((e["end_position_m"] for e in r.final_error.values()), default=0.0),
                    "min_separation_m": m["min_separation_m"],
                    "min_obstacle_clearance_m": m.get("min_obstacle_clearance_m", float("nan")),
                    "solver_failures": m["solver"]["failures"],
                    "deadline_misses": m["solver"]["deadline_misses"],
                    "exit_code": r.exit_code,
                    "passed": r.passed,
                }
            )
        return pd.DataFrame(rows)

    def samples(self):
        """Every run's :meth:`FlightResult.to_pandas`, with its ``run`` column, one frame."""
        import pandas as pd

        return pd.concat([r.to_pandas(run=run) for run, r in self.results.items()], ignore_index=True)

    def plot(self):
        """A matplotlib figure: per run, the worst follower's position error over time [m]."""
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.5))
        for run, r in self.results.items():
            worst = np.linalg.norm(r.errors[..., :3], axis=-1).max(axis=1) if r.errors.size else np.zeros(len(r.t))
            ax.plot(r.t, worst, label=run)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("worst follower's error [m]")
        ax.set_yscale("symlog", linthresh=0.1)
        ax.legend()
        fig.tight_layout()
        return fig


def compare(results: Mapping[str, FlightResult] | Iterable[FlightResult]) -> Comparison:
    """Flights side by side: a mapping of run names to results, or results named after their
    scenarios (a repeated name gets ``#2``, ``#3``...). ``.table()`` tabulates them,
    ``.samples()`` concatenates their samples with a ``run`` column, ``.plot()`` draws their
    errors over time on one axis."""
    if isinstance(results, Mapping):
        named = dict(results)
    else:
        named = {}
        for r in results:
            name, n = r.scenario.name, 1
            while name in named:
                n += 1
                name = f"{r.scenario.name}#{n}"
            named[name] = r
    for run, r in named.items():
        if not isinstance(r, FlightResult):
            raise UserError(f"compare: {run!r} is a {type(r).__name__}, not a FlightResult (simulate, fly)")
    if not named:
        raise UserError("compare: no flights given")
    return Comparison(named)


def simulate(
    scenario: ScenarioLike,
    *,
    out: str | Path | None = None,
    progress: bool = False,
    force: bool = False,
    on_sample: Callable[[Sample], bool | None] | None = None,
) -> FlightResult:
    """Fly ``scenario`` with every agent in this process, lock-step (the reference the
    distributed flight equals to 1e-9); with ``out``, also write its artefacts there
    (refused where a flight is already, unless ``force``: nothing recorded is overwritten).
    ``on_sample`` is called after every sample with its :class:`Sample`; a true answer ends the
    flight there (the result holds samples 0..k, as a shorter flight's would)."""
    from ndmpc.flight.local import run_simulation
    from ndmpc.output.metrics import compute_metrics

    sc = load(scenario)
    if out is not None:
        _claim(out, force=force)
    hook = None
    if on_sample is not None:
        ids = (0, *sc.ids)

        def hook(k: int, plant) -> bool:
            view = Sample(k, (k + 1) * sc.sample_time_s, ids, plant.q.copy(), plant.u_applied.copy())
            return bool(on_sample(view))

    record, wall, network = run_simulation(sc, show_progress=progress, on_sample=hook)
    result = FlightResult(sc, record, {**compute_metrics(record, sc, wall_s=wall), "network": network})
    if out is not None:
        result.save(out)
        _write_scenario(sc, Path(out))
    return result


def fly(
    scenario: ScenarioLike,
    *,
    out: str | Path | None = None,
    pace_ms: float = 0.0,
    record: bool = True,
    run_id: str | None = None,
    progress: bool = False,
    force: bool = False,
    rerun_connect: str | None = None,
    spawn_viewer: bool = False,
) -> FlightResult:
    """Fly ``scenario`` distributed, as ``ndmpc fly`` does (a Zenoh router, V0, one process per
    agent and a supervisor, all on this machine), and return when it ends. ``out`` keeps the
    artefacts (default: a temporary folder, removed after they are read); ``pace_ms`` makes each
    sample last at least that long; ``record`` writes ``flight.rrd``; ``rerun_connect`` (a
    viewer's URL, ``rerun+http://127.0.0.1:9876/proxy``) also streams the scene to a running
    viewer, ``spawn_viewer`` starts one (``ndmpc fly``'s ``--rerun-connect`` and ``--spawn``)."""
    from ndmpc.flight.launcher import FlyOptions
    from ndmpc.flight.launcher import fly as launch

    sc = load(scenario)
    keep = out is not None
    folder = Path(out) if keep else Path(tempfile.mkdtemp(prefix="ndmpc-fly-"))
    _claim(folder, force=force)
    config = _write_scenario(sc, folder)
    try:
        code = launch(
            sc,
            config,
            folder,
            FlyOptions(
                run_id=run_id,
                rerun_connect=rerun_connect,
                spawn_viewer=spawn_viewer,
                pace_ms=pace_ms,
                record=record,
                bar=progress,
                progress_every=10**9 if not progress else 50,
            ),
        )
        if not (folder / "metrics.json").exists():
            raise UserError(f"fly {sc.name}: the flight wrote no metrics (exit code {code}); its logs: {folder}/logs")
        result = FlightResult.from_folder(folder, sc)
        result.exit_code = code
    finally:
        if not keep:
            import shutil

            shutil.rmtree(folder, ignore_errors=True)
    if not keep:
        result.out = None
    return result


def _claim(out: str | Path, *, force: bool = False) -> Path:
    from ndmpc.flight.supervisor_process import claim_output_folder

    return claim_output_folder(Path(out), force=force)


def _write_scenario(sc: Scenario, out: Path) -> Path:
    """``out/scenario.yaml``: the scenario flown, as a file every process (and a later reader) loads."""
    path = out / "scenario.yaml"
    path.write_text(yaml.safe_dump(sc.model_dump(by_alias=True), sort_keys=False, default_flow_style=None))
    return path


@dataclass
class SuiteResult:
    """Many flights judged: a row per flight, a verdict per scenario over its variants.

    Attributes
    ----------
    rows : per flight, the suite table's columns (``suite.csv``) and its checks.
    scenarios : per scenario, over its variants (``scenarios.csv``).
    summary : scenarios, passed, failed (names), flights, flights_passed.
    out : the report's folder, or None.
    """

    rows: list[dict[str, Any]]
    scenarios: list[dict[str, Any]]
    summary: dict[str, Any]
    out: Path | None = None

    @property
    def passed(self) -> bool:
        """Whether every scenario passed every variant."""
        return not self.summary["failed"]

    def to_pandas(self):
        """The per-flight table as a pandas DataFrame (needs pandas)."""
        try:
            import pandas as pd
        except ImportError:
            raise UserError("SuiteResult.to_pandas needs pandas: pip install pandas") from None
        return pd.DataFrame([{k: v for k, v in r.items() if k not in ("checks", "along_the_tree")} for r in self.rows])


def fly_suite(
    scenarios: Iterable[ScenarioLike] = (),
    *,
    perturb: int = 0,
    perturb_seed: int = 0,
    jobs: int | None = None,
    engine: str = "local",
    scheduler: str | None = None,
    out: str | Path | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> SuiteResult:
    """Fly every scenario (default: the shipped suite, ``configs/suite/``), each as written and
    as ``perturb`` variants (:mod:`ndmpc.suite.perturb`), on ``jobs`` worker processes (or a
    Dask cluster: ``engine="dask"``), and judge them (:mod:`ndmpc.suite.criteria`); with ``out``
    the report is written there (tables, robustness map, string stability)."""
    from ndmpc.suite.runner import unique_names
    from ndmpc.suite.sources import scenario_jobs

    given = list(scenarios)
    paths = [s for s in given if isinstance(s, str | Path)]
    if not given:
        jobs_list = scenario_jobs([])
    elif len(paths) == len(given):
        jobs_list = scenario_jobs(paths)
    else:
        named = []
        for s in given:
            sc = load(s)
            named.append((sc.name, sc.model_dump(by_alias=True)))
        jobs_list = unique_names(named)
    return run_suite(
        jobs_list,
        perturb=perturb,
        perturb_seed=perturb_seed,
        jobs=jobs,
        engine=engine,
        scheduler=scheduler,
        out=out,
        on_row=on_row,
    )


def sweep(scenario: ScenarioLike, params: Mapping[str, Iterable[Any]], **options: Any) -> SuiteResult:
    """:func:`fly_suite` over every combination of ``params`` (dotted keys into the scenario:
    ``{"network.tau": [1, 2, 3], "network.loss": [0, 0.1]}``; ``N``: the generated grid of N)
    applied to ``scenario`` (a file or bundled name, whose stem names the variants, or a
    :class:`~ndmpc.config.Scenario` or mapping, named by its ``name``)."""
    from ndmpc.suite.sources import sweep_jobs, sweep_variants

    values = {k: list(v) for k, v in params.items()}
    if isinstance(scenario, str | Path):
        return run_suite(sweep_jobs(scenario, values), **options)
    sc = load(scenario)
    return run_suite(sweep_variants(sc.name, sc.model_dump(by_alias=True), values), **options)


def run_suite(
    flights: list,
    *,
    perturb: int = 0,
    perturb_seed: int = 0,
    jobs: int | None = None,
    engine: str = "local",
    scheduler: str | None = None,
    out: str | Path | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> SuiteResult:
    """Fly the suite's jobs ``flights`` (:class:`~ndmpc.suite.runner.Job`) with their variants;
    the report written to ``out`` or kept in memory (what :func:`fly_suite` and :func:`sweep` do)."""
    from ndmpc.suite.perturb import perturbed_jobs, scenario_verdicts, suite_summary
    from ndmpc.suite.report import write_report
    from ndmpc.suite.runner import run_jobs

    if perturb < 0:
        raise UserError(f"--perturb {perturb}: the number of variants cannot be negative")
    rows = run_jobs(
        perturbed_jobs(flights, perturb, seed=perturb_seed),
        engine=engine,
        workers=jobs,
        scheduler=scheduler,
        on_row=on_row,
    )
    if out is not None:
        summary = write_report(rows, Path(out))
        report = json.loads((Path(out) / "suite.json").read_text())
        return SuiteResult(report["rows"], report["scenarios"], summary, Path(out))
    verdicts = scenario_verdicts(rows)
    summary = suite_summary(rows, verdicts)
    return SuiteResult(rows, verdicts, summary)
