"""Local problems' layouts, cached beside their compiled solvers, so that an agent loads its
solvers without building the problem's expressions or importing CasADi.

A compiled solver is named by a digest of its problem's expressions
(:func:`ndmpc.control.problem.expressions_digest`), which only the expressions give. The first process to
build a scenario's problem (``ndmpc fly`` does before it starts the agents; ``simulate`` and
any agent on a miss) writes its :class:`~ndmpc.control.layout.ProblemLayout` (bounds, shape,
digest) to ``<cache>/layouts/<key>.json``; the key is a digest of everything the problem is
built from: the whole scenario, the slots, the stage, CasADi's version and the source of the
``ndmpc`` package itself (a change to any module is another key, never a stale layout). The
next process with that key reads the layout, and its solvers find their libraries by its
digest. A layout file that cannot be read is reported (a warning naming it) and replaced; a
cache that cannot be written is reported too, and each process then builds the expressions.

Importing this module imports neither CasADi nor anything that does.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import warnings
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.layout import ProblemLayout, ProblemShape, problem_shape
from ndmpc.env import cache_root

if TYPE_CHECKING:
    from ndmpc.control.problem import LocalProblem

LAYOUT_VERSION = "l1"  #: in every key: the version of the file's format


def layouts_dir() -> Path:
    """Where the layouts are kept (``<cache>/layouts``; created when one is written)."""
    return cache_root() / "layouts"


@functools.cache
def source_digest() -> str:
    """A digest of every module of the installed ``ndmpc`` package (its paths and bytes)."""
    root = Path(__file__).resolve().parent.parent  # the ndmpc package
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def layout_key(scenario: Scenario, n_others: int, *, stage: str, n_obstacles: int) -> str:
    """The key of a problem's layout: a digest of all it is built from (module docstring)."""
    text = json.dumps(
        {
            "scenario": scenario.model_dump(mode="json"),
            "n_others": n_others,
            "stage": stage,
            "n_obstacles": n_obstacles,
            "casadi": metadata.version("casadi"),
            "ndmpc": source_digest(),
            "format": LAYOUT_VERSION,
        },
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def problem_layout(scenario: Scenario, n_others: int, *, stage: str = "nominal", n_obstacles: int = 0) -> ProblemLayout:
    """The layout of ``scenario``'s local problem (arguments as
    :func:`ndmpc.control.problem.build_problem`): read from the cache, or, on a miss, the
    problem built (with its expressions, importing CasADi) and its layout written there."""
    shape = problem_shape(scenario, n_others, stage=stage, n_obstacles=n_obstacles)
    path = layouts_dir() / f"{layout_key(scenario, n_others, stage=stage, n_obstacles=n_obstacles)}.json"
    if path.exists():
        try:
            return _read(path, scenario, shape)
        except (OSError, ValueError, KeyError, TypeError) as err:
            warnings.warn(f"{path}: unreadable problem layout ({err}); building the problem again", stacklevel=2)
    from ndmpc.control.problem import build_problem  # CasADi: only on a miss

    problem = build_problem(scenario, n_others, stage=stage, n_obstacles=n_obstacles)
    try:
        _write(path, problem)
    except OSError as err:  # a read-only cache: its solvers still load, by the digest just built
        warnings.warn(f"{path}: the problem's layout could not be written ({err})", stacklevel=2)
    return problem


def expressions(problem: ProblemLayout) -> LocalProblem:
    """``problem`` with its CasADi expressions (itself when it has them; else built from its
    scenario at the first call, importing CasADi, and kept): what generating a solver, or
    CasADi's own solver, needs. Refuses one whose rebuilt expressions are not the layout's."""
    from ndmpc.control.problem import LocalProblem, build_problem  # CasADi: only here

    if isinstance(problem, LocalProblem):
        return problem
    built = problem.__dict__.get("_expressions")
    if built is None:
        shape = problem.shape
        built = build_problem(problem.scenario, shape.n_others, stage=shape.stage, n_obstacles=shape.n_obstacles)
        if built.digest != problem.digest:
            raise RuntimeError(
                f"the local problem rebuilt from its scenario has digest {built.digest}, its cached layout "
                f"{problem.digest}: a stale layout (delete {layouts_dir()})"
            )
        problem.__dict__["_expressions"] = built
    return built


def _read(path: Path, scenario: Scenario, shape: ProblemShape) -> ProblemLayout:
    """A layout file, checked against the shape it must have (ValueError where it does not)."""
    data = json.loads(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"a {type(data).__name__}, not an object")
    if data.get("format") != LAYOUT_VERSION:
        raise ValueError(f"format {data.get('format')!r}, expected {LAYOUT_VERSION!r}")
    bounds = {name: np.asarray(data[name], dtype=float) for name in ("lbx", "ubx", "lbg", "ubg")}
    layout = ProblemLayout(scenario, shape, digest=data["digest"], **bounds)  # ValueError: no digest
    if bounds["lbx"].shape != (shape.n_x,) or bounds["ubx"].shape != (shape.n_x,):
        raise ValueError(f"{bounds['lbx'].size} variable bounds, the shape has {shape.n_x} variables")
    if bounds["lbg"].shape != bounds["ubg"].shape or bounds["lbg"].ndim != 1:
        raise ValueError("constraint bounds of different lengths")
    if data["n_p"] != layout.n_p:
        raise ValueError(f"{data['n_p']} parameters, the shape has {layout.n_p}")
    return layout


def _write(path: Path, problem: ProblemLayout) -> None:
    """Write ``problem``'s layout atomically (concurrent agents may write the same file)."""
    data = {
        "format": LAYOUT_VERSION,
        "digest": problem.digest,
        "n_p": problem.n_p,
        # json writes a float's shortest repr, which reads back to the same bits (inf included)
        **{name: getattr(problem, name).tolist() for name in ("lbx", "ubx", "lbg", "ubg")},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}_{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(data))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # a write that failed half-way leaves nothing behind
