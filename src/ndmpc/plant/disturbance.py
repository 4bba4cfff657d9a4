"""The world where it is not the agents' model (SPEC 10): the scenario's ``plant`` section.

The agents plan with the paper's kinematics (14): the commanded velocity is the velocity. The
ground truth may differ in three ways, each seeded and each off unless the scenario asks:

- **the low-level velocity loop lags**: per body axis a first-order lag of time constant
  ``T``; over sample k the vehicle flies ``v[k] = v[k-1] + alpha (u[k] - v[k-1])``,
  ``alpha = 1 - exp(-Ts / T)`` (the velocity the loop reaches by the end of the sample, held
  over it: (14)'s step with ``v`` for ``u``); ``T = 0`` is no lag;
- **wind**: a uniform field, its mean plus a gust per earth axis (Ornstein-Uhlenbeck, exact in
  discrete time: ``g[k+1] = phi g[k] + sigma sqrt(1 - phi^2) n``, ``phi = exp(-Ts / T_g)``,
  started from its stationary law), added to every vehicle's velocity; V0, the virtual leader,
  feels none;
- **localisation**: what an agent is told of its own configuration (its tick) is the truth
  plus a constant bias plus Gaussian noise, independent per vehicle, sample and axis.

The draws of sample k come from a generator seeded by ``(seed, stream, k)``: the same in both
flights, whatever happened before.
"""

from __future__ import annotations

import numpy as np

from ndmpc.config import Scenario

_WIND = 0x77696E64  # "wind": keeps these draws apart from any other use of the seed
_NOISE = 0x6E6F6973  # "nois"


class Disturbances:
    """Lag, wind and noise of one flight (module docstring), for the rows of the
    :class:`~ndmpc.plant.world.World` (row 0, V0, untouched)."""

    def __init__(self, scenario: Scenario) -> None:
        pm = scenario.plant
        self.ts = scenario.sample_time_s
        self.seed = scenario.seed if pm.seed is None else pm.seed
        self.active = pm.active
        n = len(scenario.vehicles) + 1
        lag = np.zeros(4) if pm.velocity_lag_s is None else np.asarray(pm.velocity_lag_s, dtype=float)
        with np.errstate(divide="ignore"):
            self.alpha = np.where(lag > 0, 1.0 - np.exp(-self.ts / np.where(lag > 0, lag, 1.0)), 1.0)
        self.lagged = bool(np.any(self.alpha < 1.0))
        self.flown = np.zeros((n, 4))  # the velocity each vehicle flies [normalised; body frame]
        wind = pm.wind
        self.wind_mean = np.zeros(3) if wind is None else np.asarray(wind.mean_mps, dtype=float)
        self.gust_sd = 0.0 if wind is None else float(wind.gust_mps)
        self.phi = 0.0 if wind is None else float(np.exp(-self.ts / wind.gust_time_s))
        self.gust = (
            np.random.default_rng([self.seed, _WIND]).normal(0.0, self.gust_sd, 3) if self.gust_sd > 0 else np.zeros(3)
        )
        noise = pm.noise
        self.noise_sd = np.zeros(4) if noise is None else np.array([noise.position_m] * 3 + [noise.yaw_rad])
        self.bias = np.zeros(4) if noise is None else np.array([*noise.bias_m, noise.yaw_bias_rad], dtype=float)
        self.noisy = bool(np.any(self.noise_sd > 0) or np.any(self.bias != 0))

    def measured(self, k: int, q: np.ndarray) -> np.ndarray:
        """(N + 1, 4) what each agent is told at k of its configuration, ``q`` (N + 1, 4) the
        truth [m, rad; earth frame] (V0's row exact)."""
        if not self.noisy:
            return q.copy()
        n = np.random.default_rng([self.seed, _NOISE, k]).standard_normal(q.shape) * self.noise_sd[None, :]
        err = n + self.bias[None, :]
        err[0] = 0.0
        return q + err

    def wind(self, k: int) -> np.ndarray:
        """(3,) the wind over sample k [m/s; earth frame]; advances the gusts."""
        w = self.wind_mean + self.gust
        if self.gust_sd > 0:
            n = np.random.default_rng([self.seed, _WIND, k]).standard_normal(3)
            self.gust = self.phi * self.gust + self.gust_sd * np.sqrt(1.0 - self.phi**2) * n
        return w

    def flown_velocity(self, u: np.ndarray) -> np.ndarray:
        """(N + 1, 4) the velocity flown over the sample for the commands ``u`` (N + 1, 4)
        [normalised; body frames] (V0 flies its command)."""
        if not self.lagged:
            return u
        v = self.flown + self.alpha[None, :] * (u - self.flown)
        v[0] = u[0]
        self.flown = v
        return v

    def drift(self, w: np.ndarray, rows: int) -> np.ndarray:
        """(rows, 3) the wind ``w`` (3,) [m/s]'s displacement of each row over a sample [m;
        earth frame] (V0: 0)."""
        out = np.zeros((rows, 3))
        out[1:] = self.ts * w[None, :]
        return out
