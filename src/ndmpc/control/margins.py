"""How far a vehicle may be from where its model puts it (SPEC 11): the tube its margins widen by.

A flown agent predicts its own path from its configuration, the velocity its vehicle flies
and the drift it estimates (:mod:`ndmpc.model.vehicle`). The world does not follow that model
exactly: gusts change the wind, the velocity loop is not the one modelled, the localisation is
noisy. The obstacle and vehicle rows of step h are tightened by ``tube[h]`` (constraint
tightening, as tube MPC does: Mayne, Seron and Rakovic 2005; Chisci, Rossiter and Zappa 2001),
the larger of

- **what the scenario declares** (``model.localisation_m``, ``model.motion_mps``): the truth is
  within ``localisation_m`` of what the agent is told, and the motion of each sample within
  ``motion_mps Ts`` of the predicted one, so ``localisation_m + h motion_mps Ts``;
- **what the agent has measured**: at every sample it replays its model from where it started
  each of the last p samples (the configuration it planned from, its loop's state and its
  drift estimate then) with the commands the plant actually applied since, and measures how far
  from what it is told now each replay ended, h = 1..p samples later; ``tube[h]`` is at least
  the largest such error over the last ``model.margin_window`` samples, or their mean plus
  three deviations where that is larger (the window's largest under-reads a tail it has seen
  only a few times). The measurement needs
  no declaration, and is not zero where the world is disturbed: it holds the gusts' changes, the
  loop's mismatch and the localisation noise (twice: at the start and at the end) as the agent
  sees them.

and never less than a tenth (:data:`MODEL_ERROR`) of what the model adds to the command, h times
over: the drift and the loop's departure from the command are known only as well as they have
been measured, and a wind that blew steadily may change. So the tube is zero only where the
world is the paper's model.

The tube is nondecreasing in h. It is the same for obstacles and vehicles (each agent widens its
rows by its own tube).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ndmpc.config import Scenario
from ndmpc.model import step
from ndmpc.model.vehicle import VelocityLoop

MODEL_ERROR = 0.1  #: the tube's floor: this fraction of the motion the model adds to the command, a sample
TAIL_DEVIATIONS = 3.0  #: the measured tube: at least the window's mean miss plus this many deviations


def _tail(errors: deque[float]) -> float:
    """The measured tube of one step from its window of misses [m]: their largest, or their mean
    plus :data:`TAIL_DEVIATIONS` deviations where that is larger. A window of 30 samples holds a
    few gusts of 5 s, and its largest miss under-reads the next one's (seen: a vehicle in a
    corridor under gusts to 0.66 m/s, its tube from the largest miss, 0.36 m from the wall
    where 0.375 m is kept)."""
    if not errors:
        return 0.0
    e = np.fromiter(errors, dtype=float, count=len(errors))
    return float(max(e.max(), e.mean() + TAIL_DEVIATIONS * e.std()))


class PredictionTube:
    """One agent's tube (module docstring), fed once a sample.

    Parameters
    ----------
    scenario : the validated scenario (its ``model`` section and horizon).
    loop : the agents' model of the velocity loop.
    """

    def __init__(self, scenario: Scenario, loop: VelocityLoop) -> None:
        m = scenario.model
        self.horizon = p = scenario.horizon
        self.loop = loop
        self.declared = m.localisation_m + np.arange(1, p + 1) * m.motion_mps * scenario.sample_time_s
        self.errors = [deque(maxlen=m.margin_window) for _ in range(p)]  # h = 1..p
        self._starts: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=p)
        self._applied: dict[int, np.ndarray] = {}  # sample -> the command applied over it

    def observe(self, k: int, told: np.ndarray, u_applied: np.ndarray) -> None:
        """Take in sample k: what the agent is told ``told`` (4,) [earth frame] and the command
        the plant applied over k-1 ``u_applied`` (4,) [normalised; body frame]; measure each
        replay from the last p starts that ends at k."""
        self._applied[k - 1] = np.asarray(u_applied, dtype=float).copy()
        for j in [j for j in self._applied if j < k - self.horizon]:
            del self._applied[j]
        for j, q, v, drift in self._starts:
            h = k - j
            if not 1 <= h <= self.horizon or any(m not in self._applied for m in range(j, k)):
                continue  # a sample not flown by this agent (skipped): no replay across it
            for m in range(j, k):
                v = self.loop.advance(v, self._applied[m])
                q = step(q, v)
                q[:3] += drift
            self.errors[h - 1].append(float(np.hypot(*(np.asarray(told[:2]) - q[:2]))))

    def start(self, k: int, q: np.ndarray, v_prev: np.ndarray, drift: np.ndarray) -> None:
        """Keep where sample k's plan starts: ``q`` (4,) the configuration it plans from [earth
        frame], ``v_prev`` (4,) the velocity flown over k-1 [body frame], ``drift`` (3,) the
        drift it expects [m per sample; earth frame]."""
        start = (
            np.asarray(q, dtype=float).copy(),
            np.asarray(v_prev, dtype=float).copy(),
            np.array(drift, dtype=float),
        )
        self._starts.append((k, *start))

    def margins(self, unknown_m: float = 0.0) -> np.ndarray:
        """(p,) ``tube[h]``, h = 1..p [m] (module docstring); ``unknown_m`` the horizontal motion
        a sample the model adds to the command now (the drift, the loop's lag) [m]."""
        measured = np.array([_tail(e) for e in self.errors])
        floor = MODEL_ERROR * unknown_m * np.arange(1, self.horizon + 1)
        return np.maximum.accumulate(np.maximum(np.maximum(self.declared, measured), floor))


def expected_tube_m(scenario: Scenario) -> float:
    """The tube of the horizon's last step a flight of ``scenario`` is likely to use [m], for
    ``ndmpc check``: the declared bound (``model``) or, where the scenario declares the plant
    but no bound, an estimate from the plant's own declaration (what the agents will measure,
    about: three deviations of the localisation noise at the start and the end, and of the
    gusts' change over each sample), whichever is larger; 0 where the agents keep SPEC 1's model."""
    if not scenario.flown:
        return 0.0
    m, pm, p, ts = scenario.model, scenario.plant, scenario.horizon, scenario.sample_time_s
    declared = m.localisation_m + p * m.motion_mps * ts
    loc = 0.0 if pm.noise is None else 3.0 * pm.noise.position_m + float(np.hypot(*pm.noise.bias_m[:2]))
    gust = 0.0
    if pm.wind is not None and pm.wind.gust_mps > 0:
        phi = np.exp(-ts / pm.wind.gust_time_s)
        gust = 3.0 * pm.wind.gust_mps * float(np.sqrt(2.0 * (1.0 - phi**2))) * ts
    return float(max(declared, 2.0 * loc + p * gust))
