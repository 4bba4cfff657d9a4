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


def _diag(default: Any, dtype: str, unknown: Any) -> Any:
    return field(default=default, metadata={"dtype": dtype, "unknown": unknown})


@dataclass(frozen=True)
class Diagnostics:
    """One agent's outcome of sample k (the defaults are V0's: it solves nothing).

    Attributes
    ----------
    solve_ms : wall time of the local solve(s) [ms].
    success : the solver reported success.
    rescued : the fast SQP solve failed and the Ipopt retry succeeded.
    fallback : the input is the previous plan's next element (every solve failed).
    iterations : solver iterations (-1 where the solver does not report them).
    mode : fault mode (:data:`ndmpc.control.policy.MODES` index; -1 in the record: not flown).
    followed : the vehicle followed at k (its leader unless re-parented; -1 for V0).
    leader_age : age of the freshest data from the own leader [samples] (-1: none).
    """

    solve_ms: float = _diag(math.nan, "f8", math.nan)
    success: bool = _diag(True, "?", False)
    rescued: bool = _diag(False, "?", False)
    fallback: bool = _diag(False, "?", False)
    iterations: int = _diag(0, "i4", 0)
    mode: int = _diag(0, "i1", -1)
    followed: int = _diag(-1, "i4", None)  # unknown: the vehicle's own leader (set by the record)
    leader_age: int = _diag(-1, "i4", -1)


FIELDS = tuple(f.name for f in fields(Diagnostics))
TYPES: dict[str, type] = {f.name: {"float": float, "bool": bool, "int": int}[str(f.type)] for f in fields(Diagnostics)}
DTYPES: dict[str, str] = {f.name: f.metadata["dtype"] for f in fields(Diagnostics)}
UNKNOWN: dict[str, Any] = {f.name: f.metadata["unknown"] for f in fields(Diagnostics)}
