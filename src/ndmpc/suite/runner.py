"""Many single-process flights in parallel worker processes: the robustness suite and sweeps.

A :class:`Job` is a named scenario mapping (what YAML gives: it crosses process boundaries as
plain data); :func:`run_job` flies it with :func:`ndmpc.flight.local.simulate` in whatever
process runs it and returns one row of the suite's table. Engines hand the jobs out: a local
pool of worker processes (one per core by default), or an existing Dask cluster (``pip
install 'ndmpc[dask]'``) for suites that outgrow one machine. Rows come back in the order the
jobs finish; a flight is a function of its scenario, so the rows do not depend on the engine.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ndmpc.config import parse_scenario
from ndmpc.errors import UserError
from ndmpc.flight.local import simulate
from ndmpc.output.metrics import compute_metrics
from ndmpc.suite.criteria import along_the_tree, faulty_network, judge, reform_s

ENGINES = ("local", "dask")


@dataclass(frozen=True)
class Job:
    """One flight of a suite: its name (the table's ``scenario``) and its scenario mapping."""

    name: str
    scenario: dict[str, Any]


def plant_columns(sc) -> dict[str, float]:
    """The suite table's disturbance columns (SPEC 10): the mean wind's and the gusts' speeds
    [m/s], the largest lag [s], the localisation's deviation [m]."""
    pm = sc.plant
    return {
        "wind_mps": float(np.linalg.norm(pm.wind.mean_mps)) if pm.wind else 0.0,
        "gust_mps": pm.wind.gust_mps if pm.wind else 0.0,
        "lag_s": max(pm.velocity_lag_s) if pm.velocity_lag_s else 0.0,
        "noise_m": pm.noise.position_m if pm.noise else 0.0,
    }


def run_job(job: Job) -> dict[str, Any]:
    """Fly ``job`` in this process; returns its row (the table's columns, its verdict by
    :func:`ndmpc.suite.criteria.judge`, and the errors along its leader tree)."""
    sc = parse_scenario(job.scenario, source=job.name)
    t0 = time.perf_counter()
    network: dict = {}
    rec = simulate(sc, network=network)
    wall = time.perf_counter() - t0
    m = compute_metrics(rec, sc, wall_s=wall)
    verdict = judge(m, sc)
    r, s = m["robust"], m["solver"]
    followers = {vid: e for vid, e in m["final_error"].items() if int(vid) not in sc.faults.dead_agents}
    return {
        "scenario": job.name,
        "formulation": sc.options.formulation,
        "N": len(sc.vehicles),
        "tau": sc.network.tau,
        "jitter": sc.network.jitter,
        "loss": sc.network.loss,
        "burst": sc.network.burst_enter > 0,
        "obstacles": len(sc.obstacles),
        **plant_columns(sc),
        "min_obstacle_clearance_m": m["min_obstacle_clearance_m"],
        "faulty_network": faulty_network(sc),
        "min_separation_m": m["min_separation_m"],
        "worst_final_position_m": max((e["position_m"] for e in followers.values()), default=0.0),
        "worst_final_yaw_rad": max((e["yaw_rad"] for e in followers.values()), default=0.0),
        "worst_end_position_m": max((e["end_position_m"] for e in followers.values()), default=0.0),
        "worst_end_yaw_rad": max((e["end_yaw_rad"] for e in followers.values()), default=0.0),
        "reform_s": reform_s(m, sc),
        "solves": s["solves"],
        "failures": s["failures"],
        "relaxations": r["relaxations"],
        "recoveries": r["recoveries"],
        "last_resorts": r["last_resorts"],
        "lost_vehicles": len(verdict["lost_vehicles"]),
        "violations": m["violations"]["box"] + m["violations"]["rate"],
        "solve_ms_p50": s["solve_ms"]["p50"],
        "solve_ms_p99": s["solve_ms"]["p99"],
        "wall_s": wall,
        "passed": verdict["passed"],
        "checks": {k: v for k, v in verdict.items() if k != "passed"},
        "along_the_tree": along_the_tree(rec),
    }


def run_jobs(
    jobs: list[Job],
    *,
    engine: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every job on ``engine``; ``on_row`` is called as each finishes (a progress bar).
    Returns the rows in the jobs' order."""
    workers = workers or os.cpu_count() or 1
    if engine == "local":
        rows = _local(jobs, workers)
    elif engine == "dask":
        rows = _dask(jobs, workers, scheduler)
    else:
        raise UserError(f"--engine {engine!r}: choose one of {', '.join(ENGINES)}")
    done: dict[str, dict[str, Any]] = {}
    for row in rows:
        done[row["scenario"]] = row
        if on_row is not None:
            on_row(row)
    return [done[j.name] for j in jobs]


def _local(jobs: list[Job], workers: int) -> Iterator[dict[str, Any]]:
    """A pool of fresh worker processes (spawned: nothing of this process's state is shared)."""
    if workers == 1:
        yield from (run_job(j) for j in jobs)
        return
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_job, j) for j in jobs]
        for f in concurrent.futures.as_completed(futures):
            yield f.result()


def _dask(jobs: list[Job], workers: int, scheduler: str | None) -> Iterator[dict[str, Any]]:
    """An existing Dask cluster at ``scheduler``, or a local one of ``workers`` processes."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise UserError("--engine dask needs Dask: pip install 'ndmpc[dask]'") from None
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(scheduler or cluster)
    try:
        futures = [client.submit(run_job, j, pure=False, key=f"ndmpc-{j.name}") for j in jobs]
        for f in as_completed(futures):
            yield f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def unique_names(named: Iterable[tuple[str, dict[str, Any]]]) -> list[Job]:
    """Jobs from (name, scenario) pairs; a repeated name gets a numeric suffix (names key rows)."""
    jobs, seen = [], {}
    for name, scenario in named:
        seen[name] = seen.get(name, 0) + 1
        jobs.append(Job(name if seen[name] == 1 else f"{name}-{seen[name]}", scenario))
    return jobs
