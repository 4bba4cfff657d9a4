"""What a vehicle flies for its commands, as the agents model it (SPEC 11): its velocity loop's
lag and the world's drift, in numpy (:mod:`ndmpc.model.symbolic` has the same in CasADi).

SPEC 1's model flies the command: ``q[k+1] = q[k] + Tinv(psi[k]) u[k]``. The flown model keeps
the low-level loop's state, the velocity ``v`` it flies [normalised; body frame], and a drift
``D`` the world adds over each sample [m per sample; earth frame, a constant over the horizon]:

    v[k] = v[k-1] + alpha (u[k] - v[k-1])        (per body axis; alpha = 1: no lag)
    q[k+1] = q[k] + Tinv(psi[k]) v[k] + [D, 0]

which is the plant's lag and wind (:mod:`ndmpc.plant.disturbance`) exactly, when ``alpha``
and ``D`` are the plant's. The *motion* of a sample, ``m[k] = v[k] + T(psi[k]) [D, 0]``, is
what (14) integrates to the same configuration: ``q[k+1] = q[k] + Tinv(psi[k]) m[k]``. A flown
agent plans commands and publishes motions (its plan is how it will move, SPEC 4), so every
receiver's prediction stays (14).
"""

from __future__ import annotations

import numpy as np

from ndmpc.model.kinematics import rotate_earth_to_body


class VelocityLoop:
    """The agents' model of the low-level velocity loop (module docstring).

    Parameters
    ----------
    alpha : (4,) the fraction of a command's difference the flown velocity moves by in a
        sample, per body axis (:attr:`ndmpc.config.Scenario.velocity_alpha`).
    """

    def __init__(self, alpha: np.ndarray) -> None:
        self.alpha = np.asarray(alpha, dtype=float).copy()
        self.lagged = bool(np.any(self.alpha < 1.0))

    def advance(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(4,) the velocity flown over a sample commanded ``u`` (4,), after ``v`` (4,) over the
        sample before [normalised; body frame]."""
        u = np.asarray(u, dtype=float)
        if not self.lagged:
            return u.copy()
        return np.where(self.alpha < 1.0, v + self.alpha * (u - v), u)  # an unlagged axis flies its command

    def flown(self, commands: np.ndarray, v_prev: np.ndarray) -> np.ndarray:
        """(p, 4) the velocities flown for ``commands`` (p, 4) from ``v_prev`` (4,), the one flown
        over the sample before [normalised; body frames]."""
        out = np.empty_like(np.asarray(commands, dtype=float))
        v = np.asarray(v_prev, dtype=float)
        for h in range(out.shape[0]):
            v = out[h] = self.advance(v, commands[h])
        return out

    def motion(self, commands: np.ndarray, v_prev: np.ndarray, drift: np.ndarray) -> np.ndarray:
        """(p, 4) the motion of each sample for ``commands`` (p, 4) [normalised; body frame at
        each step]: the flown velocity plus the drift ``drift`` (4,) [m per sample; the vehicle's
        frame at the first step, yaw 0] turned into the frame of each step."""
        v = self.flown(commands, v_prev)
        if not np.any(drift):
            return v
        turned = np.concatenate([[0.0], np.cumsum(v[:-1, 3])])  # the heading at each step less the first's
        return v + rotate_earth_to_body(turned, np.broadcast_to(np.asarray(drift, dtype=float), v.shape))
