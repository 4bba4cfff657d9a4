"""ndmpc: formation flight by nonlinear decentralized model predictive control.

Freddi, Longhi, Monteriu, "Nonlinear Decentralized Model Predictive Control for Unmanned
Vehicles Moving in Formation", as real software. See ``SPEC.md`` for where it departs from
the paper.
"""

__version__ = "0.1.0"
