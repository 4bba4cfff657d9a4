"""Verdicts that hold under perturbation: each scenario flown as written and as K variants.

An encounter of vehicles is chaotic: the last bit of a sine (which numpy computes with SIMD
kernels picked by the CPU at run time) can decide how long a vehicle brakes, so one flight's
verdict can differ between two machines with the same packages. A verdict that means something
holds for every nearby flight: :func:`perturbed_jobs` gives, for each job, the job itself
(variant 0) and ``count`` variants (1..K), each with

- every vehicle's start moved horizontally and vertically by a seeded random vector whose
  length is log-uniform between :data:`START_SCALE_M` (a few micrometres to a centimetre), and
  its heading by a tenth of that in radians per metre (micro- to milliradians);
- where the network is random (losses, jitter, bursts, duplicates, reorders), another seed;
- where the plant is (gusts, localisation noise: SPEC 10), another plant seed.

V0's start and reference are the task, not a perturbation: they stay. A scenario passes when
every one of its variants passes (:func:`scenario_verdicts`).
"""

from __future__ import annotations

import copy
import zlib
from typing import Any

import numpy as np

from ndmpc.suite.runner import Job

START_SCALE_M = (1e-6, 1e-2)  #: the range of a start's displacement [m], log-uniform
YAW_PER_M = 0.1  # a start's heading moved by this many rad per metre of its displacement
VARIANT_SEP = "~"  # a variant's name: <scenario>~<variant>


def random_network(network: dict[str, Any]) -> bool:
    """Whether a scenario's network (its mapping) draws random numbers, so that its seed matters."""
    return bool(
        network.get("jitter")
        or network.get("loss")
        or network.get("burst_enter")
        or network.get("duplicate")
        or network.get("reorder")
    )


def perturb(scenario: dict[str, Any], variant: int, *, seed: int = 0) -> dict[str, Any]:
    """Variant ``variant`` (>= 1) of a scenario mapping (module docstring); a new mapping, the
    given one untouched. The draw is a function of the scenario's name, ``variant`` and ``seed``."""
    if variant < 1:
        raise ValueError(f"variant {variant}: variants are numbered from 1 (0 is the scenario itself)")
    data = copy.deepcopy(scenario)
    name = str(data.get("name", ""))
    rng = np.random.default_rng([seed, variant, zlib.crc32(name.encode())])
    lo, hi = np.log10(START_SCALE_M[0]), np.log10(START_SCALE_M[1])
    for vehicle in data["vehicles"]:
        direction = rng.normal(size=3)
        length = 10.0 ** rng.uniform(lo, hi)
        move = direction / np.linalg.norm(direction) * length
        yaw = rng.choice([-1.0, 1.0]) * YAW_PER_M * 10.0 ** rng.uniform(lo, hi)
        start = [float(x) for x in vehicle["start"]]
        vehicle["start"] = [
            start[0] + float(move[0]),
            start[1] + float(move[1]),
            start[2] + float(move[2]),
            start[3] + float(yaw),
        ]
    if random_network(data.get("network") or {}):
        data["seed"] = int(data.get("seed", 0)) + 7919 * variant  # a prime stride: no variant reuses another's
    plant = data.get("plant") or {}
    if random_plant(plant):  # the gusts' and the noise's draws too (SPEC 10)
        base = plant.get("seed") if plant.get("seed") is not None else int(data.get("seed", 0))
        data["plant"] = {**plant, "seed": int(base) + 7919 * variant}
    return data


def random_plant(plant: dict[str, Any]) -> bool:
    """Whether a scenario's ``plant`` (its mapping) draws random numbers: gusts or noise."""
    wind, noise = plant.get("wind") or {}, plant.get("noise") or {}
    return bool(wind.get("gust_mps") or noise.get("position_m") or noise.get("yaw_rad"))


def perturbed_jobs(jobs: list[Job], count: int, *, seed: int = 0) -> list[Job]:
    """Each job (variant 0) followed by its ``count`` variants, named ``<name>~<i>``."""
    if count < 0:
        raise ValueError(f"--perturb {count}: the number of variants cannot be negative")
    out = []
    for job in jobs:
        out.append(job)
        out += [Job(f"{job.name}{VARIANT_SEP}{i}", perturb(job.scenario, i, seed=seed)) for i in range(1, count + 1)]
    return out


def base_name(row_name: str) -> tuple[str, int]:
    """A row's scenario and variant: ``headon8~3`` -> ``("headon8", 3)``, ``headon8`` -> ``("headon8", 0)``."""
    base, sep, variant = row_name.rpartition(VARIANT_SEP)
    if sep and variant.isdigit():
        return base, int(variant)
    return row_name, 0


def scenario_verdicts(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One verdict per scenario over its variants' rows, in the order scenarios first appear:
    passed only when every variant passed; the worst figures over the variants beside it."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault(base_name(row["scenario"])[0], []).append(row)
    out = []
    for name, group in groups.items():
        reform = [r["reform_s"] for r in group]
        out.append(
            {
                "scenario": name,
                "variants": len(group),
                "variants_passed": sum(bool(r["passed"]) for r in group),
                "failed_variants": [base_name(r["scenario"])[1] for r in group if not r["passed"]],
                "passed": all(bool(r["passed"]) for r in group),
                "min_separation_m": min(r["min_separation_m"] for r in group),
                "worst_end_position_m": max(r["worst_end_position_m"] for r in group),
                "reform_s": None if any(v is None for v in reform) else max(reform),
                "last_resorts_max": max(r["last_resorts"] for r in group),
                "lost_vehicles_max": max(r["lost_vehicles"] for r in group),
            }
        )
    return out


def suite_summary(rows: list[dict[str, Any]], verdicts: list[dict[str, Any]]) -> dict[str, Any]:
    """The suite's summary from its flights' ``rows`` and its :func:`scenario_verdicts`:
    scenarios, passed (every variant), failed (their names), flights, flights_passed."""
    return {
        "scenarios": len(verdicts),
        "passed": sum(v["passed"] for v in verdicts),
        "failed": [v["scenario"] for v in verdicts if not v["passed"]],
        "flights": len(rows),
        "flights_passed": sum(bool(r["passed"]) for r in rows),
    }
