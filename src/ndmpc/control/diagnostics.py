"""What one local solve reports: the one type that travels from the controller, over the wire
(:mod:`ndmpc.bus.messages`), into the flight record (:mod:`ndmpc.output.record`).

Each field carries, as metadata, its numpy dtype in the record and the value the record holds
where nothing is known (a sample an agent did not fly); the wire encodes the fields in this
order, typed by their Python annotations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


def _diag(default: Any, dtype: str, unknown: Any) -> Any:
    return field(default=default, metadata={"dtype": dtype, "unknown": unknown})


@dataclass(frozen=True)
class Diagnostics:
    """One agent's outcome of sample k (the defaults are V0's: it solves nothing).

    Attributes
    ----------
    solve_ms : wall time of the local solve(s) [ms].
    success : the solver reported success.
    rescued : the first solve failed and a retry succeeded (Ipopt; robust: also the elastic
        recovery problem where it kept every separation).
    fallback : no solve gave a usable plan: SPEC 3's fallback (paper), the last resort (robust).
    relaxed : robust: (25d) was relaxed (its exact-penalty slack is active).
    recovery : robust: collision avoidance could not be kept; the recovery solve restored
        separation as fast as the limits allow.
    last_resort : robust: every solve failed; the vehicle brakes on the clearest braking plan.
    neighbours : robust: the vehicles in the collision set (SPEC 8) at k.
    obstacles : robust: the obstacle discs in reach at k (SPEC 9).
    detour : robust: the way to its place was blocked; it trailed its leader (SPEC 9).
    dropped : robust: collision-set members left out, beyond ``options.collision_slots``.
    obstacles_dropped : robust: obstacles in reach left out, beyond ``options.obstacle_slots``.
    margin_m : flown (SPEC 11): the tube the rows of the horizon's last step were widened by [m].
    iterations : solver iterations (-1 where the solver does not report them).
    mode : fault mode (:data:`ndmpc.control.policy.MODES` index; -1 in the record: not flown).
    followed : the vehicle followed at k (its leader unless re-parented; -1 for V0).
    leader_age : age of the freshest data from the own leader [samples] (-1: none).
    """

    solve_ms: float = _diag(math.nan, "f8", math.nan)
    success: bool = _diag(True, "?", False)
    rescued: bool = _diag(False, "?", False)
    fallback: bool = _diag(False, "?", False)
    relaxed: bool = _diag(False, "?", False)
    recovery: bool = _diag(False, "?", False)
    last_resort: bool = _diag(False, "?", False)
    neighbours: int = _diag(0, "i4", -1)
    obstacles: int = _diag(0, "i4", -1)
    detour: bool = _diag(False, "?", False)
    dropped: int = _diag(0, "i4", 0)
    obstacles_dropped: int = _diag(0, "i4", 0)
    margin_m: float = _diag(0.0, "f8", math.nan)
    iterations: int = _diag(0, "i4", 0)
    mode: int = _diag(0, "i1", -1)
    followed: int = _diag(-1, "i4", None)  # unknown: the vehicle's own leader (set by the record)
    leader_age: int = _diag(-1, "i4", -1)


FIELDS = tuple(f.name for f in fields(Diagnostics))
TYPES: dict[str, type] = {f.name: {"float": float, "bool": bool, "int": int}[str(f.type)] for f in fields(Diagnostics)}
DTYPES: dict[str, str] = {f.name: f.metadata["dtype"] for f in fields(Diagnostics)}
UNKNOWN: dict[str, Any] = {f.name: f.metadata["unknown"] for f in fields(Diagnostics)}


SOLVE_KINDS = ("nominal", "relaxed", "recovery", "last_resort")  #: the robust solve kinds, by code


def solve_kind(relaxed: Any, recovery: Any, last_resort: Any) -> np.ndarray:
    """The robust timeline's code of a solve (arrays or scalars): 0 nominal, 1 relaxed (25d),
    2 recovery, 3 last resort (:data:`SOLVE_KINDS`)."""
    return np.where(last_resort, 3, np.where(recovery, 2, np.where(relaxed, 1, 0)))
