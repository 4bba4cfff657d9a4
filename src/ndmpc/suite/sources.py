"""Where a suite's flights come from: scenario files and folders (``ndmpc suite``), or the
variants of one scenario over a grid of parameters (``ndmpc sweep``)."""

from __future__ import annotations

import copy
import itertools
import math
from pathlib import Path
from typing import Any

import yaml

from ndmpc.config import (
    BUNDLED,
    ConfigError,
    load_scenario,
    parse_scenario,
    resolve_config,
)
from ndmpc.errors import UserError
from ndmpc.scenarios import grid_scenario
from ndmpc.suite.runner import Job, unique_names

SUITE = BUNDLED / "suite"  # the shipped suite: `ndmpc suite` without arguments


def scenario_jobs(sources: list[str | Path]) -> list[Job]:
    """A job per scenario file: each source is a file, a folder (its ``*.yaml``, recursively,
    in name order) or a bundled scenario's name; every file is validated first, and any that
    is not a valid scenario is refused by name before anything flies."""
    files: list[Path] = []
    for src in sources or [SUITE]:
        path = Path(src)
        if path.is_dir():
            found = sorted(path.rglob("*.yaml"))
            if not found:
                raise UserError(f"suite: {path} holds no .yaml scenario")
            files += found
        else:
            files.append(resolve_config(path))
    named = []
    for f in files:
        sc = load_scenario(f)  # a ConfigError names the file
        named.append((f.stem, sc.model_dump(by_alias=True, exclude_unset=False)))
    return unique_names(named)


def parse_params(specs: list[str]) -> dict[str, list[Any]]:
    """``KEY=V1,V2,...`` (dotted keys into the scenario: ``network.tau=1,2,3``; ``N=10,25``
    replaces the vehicles by the generated grid of N) into ``{key: [values]}``, each value read
    as YAML (``0.1``, ``true``, ``[1, 2]``)."""
    params: dict[str, list[Any]] = {}
    for spec in specs:
        key, sep, values = spec.partition("=")
        if not sep or not key or not values:
            raise UserError(f"--param {spec!r}: write KEY=V1,V2 (e.g. network.tau=1,2,3)")
        params[key.strip()] = [yaml.safe_load(v) for v in values.split(",")]
    return params


def sweep_jobs(config: str | Path, params: dict[str, list[Any]]) -> list[Job]:
    """Every combination of ``params`` applied to ``config``'s scenario, one job each, named
    ``<stem>-<key><value>-...``; each variant is validated (a refused one names its values)."""
    path = resolve_config(config)
    return sweep_variants(path.stem, load_scenario(path).model_dump(by_alias=True), params)


def sweep_variants(stem: str, base: dict[str, Any], params: dict[str, list[Any]]) -> list[Job]:
    """:func:`sweep_jobs` of a scenario given as its mapping ``base``, the jobs named after ``stem``."""
    keys = list(params)
    named = []
    for values in itertools.product(*(params[k] for k in keys)):
        data = copy.deepcopy(base)
        for key, value in zip(keys, values, strict=True):
            data = _set(data, key, value)
        name = "-".join([stem, *(f"{k.rsplit('.', 1)[-1]}{v}" for k, v in zip(keys, values, strict=True))])
        try:
            parse_scenario(data, source=name)
        except ConfigError as err:
            raise UserError(f"sweep: the variant {name} is not flyable: {err}") from None
        named.append((name, data))
    return unique_names(named)


#: short keys of the plant's disturbances (SPEC 10): ``wind`` a crosswind of that speed [m/s]
#: (to V0's left at its start), ``gust`` the gusts' deviation [m/s], ``lag`` the velocity loop's
#: time constant on every axis [s], ``noise`` the localisation's deviation per axis [m]
PLANT_KEYS = ("wind", "gust", "lag", "noise")
OPTIONAL_SECTIONS = ("plant", "wind", "noise")  # sections a key may create where the scenario has none


def _set(data: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    if key == "N":  # another formation size: the generated grid, the rest of the scenario kept
        grid = grid_scenario(int(value), steps=data["steps"], seed=data["seed"])
        return {**data, "vehicles": grid["vehicles"], "leader": grid["leader"], "name": f"{data['name']}-N{value}"}
    if key in PLANT_KEYS:
        return _set_plant(data, key, float(value))
    node = data
    parts = key.split(".")
    created = False
    for part in parts[:-1]:
        if node.get(part) is None and part in OPTIONAL_SECTIONS:
            node[part], created = {}, True
        if not isinstance(node.get(part), dict):
            raise UserError(f"--param {key}: {part!r} is not a section of the scenario")
        node = node[part]
    if parts[-1] not in node and not created:
        raise UserError(f"--param {key}: the scenario has no key {parts[-1]!r} there")
    node[parts[-1]] = value
    return data


def _set_plant(data: dict[str, Any], key: str, value: float) -> dict[str, Any]:
    """:data:`PLANT_KEYS` into the scenario's ``plant`` section (created where absent)."""
    plant = dict(data.get("plant") or {})
    if key == "lag":
        plant["velocity_lag_s"] = [value] * 4
    elif key == "noise":
        plant["noise"] = {**(plant.get("noise") or {}), "position_m": value}
    else:
        wind = dict(plant.get("wind") or {})
        if key == "gust":
            wind["gust_mps"] = value
        else:
            psi = float(data["leader"]["start"][3])
            wind["mean_mps"] = [-value * math.sin(psi), value * math.cos(psi), 0.0]
        plant["wind"] = wind
    return {**data, "plant": plant}
