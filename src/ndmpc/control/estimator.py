"""An agent's estimate of its own configuration and of the drift the model does not know
(``options.localisation: filtered``; SPEC 10).

The plant may tell an agent its configuration with noise, and move it by more than its
command (wind, a lagging velocity loop). The filter predicts with the agent's own model, its
last command and the drift estimated so far, and corrects with what it is told:

    q-  = step(q^, u[k-1]) + [b^, 0]        r = z - q-   (yaw wrapped)
    q^  = q- + k_q r                        b^ = b^ + k_b r_xyz

(a steady-state observer of a position moved by its command and a constant drift ``b`` [m
per sample; earth frame]). Its error obeys ``[e, e_b]+ = [[1-k_q, 1-k_q], [-k_b, 1-k_b]] [e,
e_b]``, stable for ``0 < k_q < 1`` and ``0 < k_b < k_q`` small (the eigenvalues' product is
``1 - k_q``); a constant drift is estimated exactly, so the plan can cancel it (offset-free),
and white noise of deviation ``s`` leaves about ``s sqrt(k_q / (2 - k_q))`` in the position.
"""

from __future__ import annotations

import numpy as np

from ndmpc.model import rotate_earth_to_body, step, wrap_angle


class LocalisationFilter:
    """The filter of one agent (module docstring).

    Parameters
    ----------
    start : (4,) the configuration the scenario starts the vehicle at [m, rad; earth frame].
    gains : ``(k_q, k_b)``.
    """

    def __init__(self, start: np.ndarray, gains: tuple[float, float]) -> None:
        self.q = np.asarray(start, dtype=float).copy()
        self.drift = np.zeros(3)  # [m per sample; earth frame]
        self.k_q, self.k_b = gains
        self._started = False

    def update(self, told: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """The estimate at k from what the agent is told ``told`` (4,) and the command applied
        over k-1 ``u_applied`` (4,) [normalised; body frame]; returns (4,) [earth frame]."""
        told = np.asarray(told, dtype=float)
        if not self._started:  # the first measurement is the best there is
            self._started = True
            self.q = told.copy()
            return self.q.copy()
        pred = step(self.q, u_applied)
        pred[:3] += self.drift
        r = told - pred
        r[3] = wrap_angle(r[3])
        self.q = pred + self.k_q * r
        self.drift = self.drift + self.k_b * r[:3]
        return self.q.copy()

    def drift_body(self) -> np.ndarray:
        """(4,) the drift in the vehicle's frame at its estimated heading, as an input
        [normalised; body frame] (yaw 0)."""
        d = np.zeros(4)
        d[:3] = self.drift
        return rotate_earth_to_body(self.q[3], d)
