"""Ground truth, shared by the single-process and distributed flights: the kinematics (14)
integrated for V0 and every vehicle (with the velocities the plant flies and the wind's drift,
:mod:`ndmpc.plant.disturbance`)."""

from __future__ import annotations

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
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

    def apply(self, u: np.ndarray, drift: np.ndarray | None = None) -> None:
        """Apply all inputs of the current sample together: ``u`` (N + 1, 4) [body frames], the
        velocities flown; ``drift`` (N + 1, 3) [m; earth frame] what the wind adds."""
        self.q = step(self.q, u)
        if drift is not None:
            self.q[:, :3] += drift
        self.k += 1
