"""Ground truth and the emulated network, shared by the single-process and distributed flights."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.information import Broadcast
from ndmpc.model import step


class World:
    """The configurations of V0 and every vehicle, integrated by (14).

    Row 0 is V0, row n the n-th vehicle of the scenario (``scenario.ids[n - 1]``).

    Attributes
    ----------
    q : (N + 1, 4) [m, m, m, rad; earth frame] configurations at the current sample.
    k : the current sample.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.ids = [VIRTUAL_LEADER_ID, *scenario.ids]
        self.row = {vid: n for n, vid in enumerate(self.ids)}
        self.q = np.array([scenario.leader.start] + [v.start for v in scenario.vehicles], dtype=float)
        self.k = 0

    def apply(self, u: np.ndarray) -> None:
        """Apply all inputs of the current sample together: ``u`` (N + 1, 4) [body frames]."""
        self.q = step(self.q, u)
        self.k += 1


class DelayLine:
    """Delivers every broadcast ``tau`` samples after the sample it is stamped with."""

    def __init__(self, tau: int) -> None:
        if tau < 1:
            raise ValueError("tau must be >= 1 sample in a lock-step flight")
        self.tau = tau
        self._pending: dict[int, list[Broadcast]] = defaultdict(list)

    def send(self, message: Broadcast) -> None:
        self._pending[message.k + self.tau].append(message)

    def due(self, k: int) -> list[Broadcast]:
        """The messages delivered at sample k, in the order they were sent."""
        return self._pending.pop(k, [])
