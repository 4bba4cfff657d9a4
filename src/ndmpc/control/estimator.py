"""An agent's estimate of its own configuration, of the velocity its vehicle flies and of the
drift its model does not know (SPEC 11: the flown prediction).

The plant may tell an agent its configuration with noise, lag its commands (the velocity
loop) and move it by more than the velocity it flies (wind). The filter predicts with the
agent's model of its vehicle (:class:`~ndmpc.model.vehicle.VelocityLoop`: the velocity flown
for the command applied) and the drift estimated so far, and corrects with what it is told:

    v   = v + alpha (u[k-1] - v)                  (the loop's state: the velocity flown over k-1)
    q-  = step(q^, v) + [b^, 0]                   r = z - q-   (yaw wrapped)
    q^  = q- + k_q r                              b^ = b^ + k_b r_xyz

(a steady-state observer of a position moved by the velocity it flies and a drift ``b`` [m per
sample; earth frame], a random walk that follows the gusts). Its error obeys ``[e, e_b]+ =
[[1-k_q, 1-k_q], [-k_b, 1-k_b]] [e, e_b]``, stable for ``0 < k_q < 1`` and ``0 < k_b < k_q``
(the eigenvalues' product is ``1 - k_q``); a constant drift is estimated exactly, so the plan
can cancel it (offset-free), and white noise of deviation ``s`` leaves about ``s sqrt(k_q /
(2 - k_q))`` in the position. Because the model holds the velocity loop, the lag's transients
are not taken for drift (a filter that took the command for the velocity did, and fed them
back into the plan).
"""

from __future__ import annotations

import numpy as np

from ndmpc.model import rotate_earth_to_body, step, wrap_angle
from ndmpc.model.vehicle import VelocityLoop


class LocalisationFilter:
    """The filter of one agent (module docstring).

    Parameters
    ----------
    start : (4,) the configuration the scenario starts the vehicle at [m, rad; earth frame].
    gains : ``(k_q, k_b)``.
    loop : the agents' model of the velocity loop (None: the vehicle flies its command).
    """

    def __init__(self, start: np.ndarray, gains: tuple[float, float], loop: VelocityLoop | None = None) -> None:
        self.q = np.asarray(start, dtype=float).copy()
        self.drift = np.zeros(3)  # [m per sample; earth frame]
        self.k_q, self.k_b = gains
        self.loop = loop
        self.v = np.zeros(4)  # the velocity flown over the last sample [normalised; body frame]; at rest
        self._started = False

    def update(self, told: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """The estimate at k from what the agent is told ``told`` (4,) and the command applied
        over k-1 ``u_applied`` (4,) [normalised; body frame]; returns (4,) [earth frame]."""
        told = np.asarray(told, dtype=float)
        self.v = self.loop.advance(self.v, u_applied) if self.loop is not None else np.asarray(u_applied, dtype=float)
        if not self._started:  # the first measurement is the best there is
            self._started = True
            self.q = told.copy()
            return self.q.copy()
        pred = step(self.q, self.v)
        pred[:3] += self.drift
        r = told - pred
        r[3] = wrap_angle(r[3])
        self.q = pred + self.k_q * r
        self.drift = self.drift + self.k_b * r[:3]
        return self.q.copy()

    def drift_body(self, psi: float | None = None) -> np.ndarray:
        """(4,) the drift in the vehicle's frame at heading ``psi`` (default: its estimated
        heading) [m per sample; body frame] (yaw 0)."""
        d = np.zeros(4)
        d[:3] = self.drift
        return rotate_earth_to_body(self.q[3] if psi is None else psi, d)
