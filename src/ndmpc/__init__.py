"""ndmpc: formation flight by nonlinear decentralized model predictive control.

Freddi, Longhi, Monteriu, "Nonlinear Decentralized Model Predictive Control for Unmanned
Vehicles Moving in Formation", as real software. See ``docs/SPEC.md`` for where it departs from
the paper.

The library (:mod:`ndmpc.api`), importable at no cost (each name loads its part on first use)::

    import ndmpc
    result = ndmpc.simulate("paper")        # ndmpc.load, ndmpc.fly, ndmpc.fly_suite, ndmpc.sweep
    print(result.final_error)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"
__all__ = [
    "Comparison",
    "FlightResult",
    "Sample",
    "Scenario",
    "SuiteResult",
    "__version__",
    "compare",
    "fly",
    "fly_suite",
    "load",
    "simulate",
    "sweep",
]

if TYPE_CHECKING:  # pragma: no cover
    from ndmpc.api import Comparison, FlightResult, Sample, SuiteResult, compare, fly, fly_suite, load, simulate, sweep
    from ndmpc.config import Scenario


def __getattr__(name: str) -> Any:
    """The public names, imported on first use (``import ndmpc`` stays cheap for the processes
    that need only a part of it)."""
    if name == "Scenario":
        from ndmpc.config import Scenario

        return Scenario
    if name in __all__:
        from ndmpc import api

        return getattr(api, name)
    raise AttributeError(f"module 'ndmpc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
