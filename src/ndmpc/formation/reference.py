"""The virtual leader V0: its reference, which moves by the vehicles' own model (14).

V0 tracks the piecewise-constant set points of ``leader.reference`` (forward speed and yaw
rate), ramping towards each at ``accel_fraction`` of the vehicles' rate limits, so that V1,
with the same limits, can follow it. It starts at rest. The whole input sequence is a pure
function of the scenario, so V0 can publish its exact future inputs as its "plan".
"""

from __future__ import annotations

import numpy as np

from ndmpc.config import Scenario
from ndmpc.model import rollout


def reference_inputs(scenario: Scenario, n: int) -> np.ndarray:
    """V0's normalised inputs ``u0[0..n-1]``.

    Parameters
    ----------
    scenario : the validated scenario.
    n : number of samples; beyond the last segment the last set point holds.

    Returns
    -------
    (n, 4) [m, m, m, rad per sample; V0's body frame].
    """
    ts = scenario.sample_time_s
    step_limit = scenario.leader.accel_fraction * scenario.du_max
    segments = scenario.leader.reference
    out = np.zeros((n, 4))
    prev = np.zeros(4)
    seg = 0
    for k in range(n):
        while seg < len(segments) - 1 and k >= segments[seg].until_step:
            seg += 1
        target = ts * np.array([segments[seg].speed_mps, 0.0, 0.0, segments[seg].yaw_rate_rps])
        prev = prev + np.clip(target - prev, -step_limit, step_limit)
        out[k] = prev
    return out


def reference_trajectory(scenario: Scenario, n: int) -> tuple[np.ndarray, np.ndarray]:
    """V0's configurations and inputs over ``n`` samples.

    Returns
    -------
    q : (n + 1, 4) [earth frame]
    u : (n, 4) [V0 body frame]
    """
    u = reference_inputs(scenario, n)
    return rollout(np.asarray(scenario.leader.start, dtype=float), u), u


def leader_plan(u0: np.ndarray, k: int, horizon: int) -> np.ndarray:
    """V0's exact plan at k: its inputs ``u0[k..k+p-1]`` (p, 4), ``u0`` from :func:`reference_inputs`."""
    return u0[k : k + horizon].copy()


class VirtualLeader:
    """V0 as both flights run it: its plan at each sample (its exact future inputs).

    Attributes
    ----------
    u0 : (K + p, 4) [normalised; V0's body frame] its whole input sequence.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.steps, self.horizon = scenario.steps, scenario.horizon
        self.u0 = reference_inputs(scenario, scenario.steps + scenario.horizon)

    def plan(self, k: int) -> np.ndarray:
        """(p, 4) ``u0[k..k+p-1]``; past the flight's end, the last sample's plan."""
        return leader_plan(self.u0, min(k, self.steps - 1), self.horizon)
