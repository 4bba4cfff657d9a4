"""The record of a flight: trajectories, inputs, plans and each agent's diagnostics per sample.

Saved as ``trajectories.npz`` (``numpy.load`` reads it; every array below, plus ``ids`` and
``leaders``). Row 0 of the vehicle axis is the virtual leader V0, row n the vehicle
``ids[n]``; K is the number of samples flown, p the horizon.

=================  ================  ===================================================================
array              shape             meaning
=================  ================  ===================================================================
ids                (N + 1,)          vehicle ids, 0 first (V0)
leaders            (N + 1,)          each vehicle's leader id (V0's is -1)
q                  (K + 1, N+1, 4)   configurations [m, m, m, rad; earth frame], yaw unwrapped
u                  (K, N + 1, 4)     applied inputs [normalised, Ts * (m/s, rad/s); body frame]
plans              (K, N + 1, p, 4)  published plans ``u[k..k+p-1|k]`` [normalised; body frame]
d                  (K + 1, N, 4)     true displacement (16) of each vehicle's leader, follower's
                                     frame [m, m, m, rad], yaw wrapped to (-pi, pi]
d_des              (N, 4)            desired displacements d~
solve_ms           (K, N)            wall time of each local solve [ms]
success            (K, N)            the solver reported success
rescued            (K, N)            the fast SQP solve failed and the Ipopt retry succeeded
fallback           (K, N)            no solve gave a usable plan (SPEC 3's fallback; robust: the last resort)
relaxed            (K, N)            robust: (25d) was relaxed
recovery           (K, N)            robust: the recovery solve restored separation
last_resort        (K, N)            robust: every solve failed, the vehicle braked
neighbours         (K, N)            robust: the size of the agent's collision set
dropped            (K, N)            robust: collision-set members left out for want of slots
deadline_miss      (K, N)            distributed flight: the agent missed the sample's deadline
iterations         (K, N)            solver iterations
mode               (K, N)            fault mode of each agent (0 nominal, 1 predict, 2 hold, 3 reparent;
                                     :mod:`ndmpc.control.policy`); -1 where the agent was gone
followed           (K, N)            the vehicle each agent followed (its leader unless re-parented)
leader_age         (K, N)            age of the agent's freshest data from its own leader [samples]
lost               (K, N)            distributed flight: the agent's process was gone (its vehicle
                                     flew the rest of its last plan, then hovered)
clipped            (K, N)            distributed flight: the input received was beyond the vehicle's box
                                     or rate limits, and clipped to them
q_measured         (K, N + 1, 4)     the configuration each agent was told at k (the truth with the
                                     plant's localisation noise and bias, SPEC 10) [m, rad; earth frame]
wind               (K, 3)            the wind applied over each sample [m/s; earth frame]
obstacle_track     (K + 1, M, 3)     the moving obstacles' positions [m; earth frame] (SPEC 9)
sample_time_s      ()                Ts [s]
=================  ================  ===================================================================

The per-agent arrays from ``solve_ms`` to ``leader_age`` are the fields of
:class:`ndmpc.control.diagnostics.Diagnostics`, one array per field (its dtype and its
"unknown" value come from there); ``deadline_miss`` and ``lost`` are the supervisor's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control import diagnostics
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.model import displacement, wrap_angle

# per (sample, agent): a solve's diagnostics, then what the supervisor knows of each agent
SUPERVISOR_ARRAYS = ("deadline_miss", "lost", "clipped")
AGENT_ARRAYS = (*diagnostics.FIELDS, *SUPERVISOR_ARRAYS)  #: the (K, N) arrays of a record, per sample and agent
WORLD_ARRAYS = ("q_measured", "wind", "obstacle_track")  #: what the plant did beyond the model (absent: nothing)
ARRAYS = ("ids", "leaders", "q", "u", "plans", "d", "d_des", *AGENT_ARRAYS, *WORLD_ARRAYS, "sample_time_s")
# absent from records made before them (loaded as unknown)
FAULT_ARRAYS = (
    "mode",
    "followed",
    "leader_age",
    "lost",
    "clipped",
    "relaxed",
    "recovery",
    "last_resort",
    "neighbours",
    "dropped",
    "obstacles",
    "detour",
)


class FlightRecord:
    """Arrays of a flight (see the module docstring for shapes and units). The per-agent arrays
    are attributes too (``record.success``), held in ``agent``."""

    def __init__(
        self,
        *,
        ids: np.ndarray,
        leaders: np.ndarray,
        q: np.ndarray,
        u: np.ndarray,
        plans: np.ndarray,
        d_des: np.ndarray,
        sample_time_s: float,
        q_measured: np.ndarray | None = None,
        wind: np.ndarray | None = None,
        obstacle_track: np.ndarray | None = None,
        **agent: np.ndarray,
    ) -> None:
        unknown = set(agent) - set(AGENT_ARRAYS)
        missing = set(AGENT_ARRAYS) - set(agent)
        if unknown or missing:
            raise TypeError(f"FlightRecord: unknown arrays {sorted(unknown)}, missing {sorted(missing)}")
        self.ids, self.leaders, self.q, self.u, self.plans = ids, leaders, q, u, plans
        self.d_des, self.sample_time_s = d_des, sample_time_s
        K = u.shape[0]
        self.q_measured = q[:K].copy() if q_measured is None else q_measured
        self.wind = np.zeros((K, 3)) if wind is None else wind
        self.obstacle_track = np.zeros((K + 1, 0, 3)) if obstacle_track is None else obstacle_track
        self.agent: dict[str, np.ndarray] = {name: agent[name] for name in AGENT_ARRAYS}

    def __getattr__(self, name: str) -> np.ndarray:
        agent = self.__dict__.get("agent", {})
        if name in agent:
            return agent[name]
        raise AttributeError(name)

    @classmethod
    def empty(cls, scenario: Scenario, steps: int | None = None) -> FlightRecord:
        """A record of ``steps`` samples (default: the scenario's) where nothing is known yet."""
        K = scenario.steps if steps is None else steps
        m = len(scenario.moving_obstacles)
        n = len(scenario.vehicles)
        p = scenario.horizon
        leaders = np.array([-1, *[v.leader for v in scenario.vehicles]])
        return cls(
            ids=np.array([0, *scenario.ids]),
            leaders=leaders,
            q=np.full((K + 1, n + 1, 4), np.nan),
            u=np.full((K, n + 1, 4), np.nan),
            plans=np.full((K, n + 1, p, 4), np.nan),
            d_des=np.array([v.offset for v in scenario.vehicles], dtype=float),
            sample_time_s=scenario.sample_time_s,
            q_measured=np.full((K, n + 1, 4), np.nan),
            wind=np.zeros((K, 3)),
            obstacle_track=np.full((K + 1, m, 3), np.nan),
            **unknown_agent_arrays(leaders, K),
        )

    @property
    def steps(self) -> int:
        return self.u.shape[0]

    def put_diagnostics(self, k: int, i: int, diag: Diagnostics) -> None:
        """Keep agent ``i``'s (index among the vehicles, V0 excluded) diagnostics of sample k."""
        for name in diagnostics.FIELDS:
            self.agent[name][k, i] = getattr(diag, name)

    def truncated(self, steps: int) -> FlightRecord:
        """The first ``steps`` samples (an interrupted flight keeps what ran)."""
        return FlightRecord(
            ids=self.ids,
            leaders=self.leaders,
            q=self.q[: steps + 1],
            u=self.u[:steps],
            plans=self.plans[:steps],
            d_des=self.d_des,
            sample_time_s=self.sample_time_s,
            q_measured=self.q_measured[:steps],
            wind=self.wind[:steps],
            obstacle_track=self.obstacle_track[: steps + 1],
            **{name: a[:steps] for name, a in self.agent.items()},
        )

    @property
    def d(self) -> np.ndarray:
        """(K + 1, N, 4) true displacement of each vehicle's leader, yaw wrapped."""
        row = {int(v): n for n, v in enumerate(self.ids)}
        lead_rows = [row[int(l)] for l in self.leaders[1:]]
        d = displacement(self.q[:, lead_rows, :], self.q[:, 1:, :])
        d[..., 3] = wrap_angle(d[..., 3])
        return d

    def save(self, path: str | Path) -> None:
        arrays = {name: getattr(self, name) for name in ARRAYS}
        np.savez_compressed(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> FlightRecord:
        with np.load(path) as z:
            kwargs: dict[str, Any] = {name: z[name] for name in ARRAYS if name != "d" and name in z}
        missing = [name for name in ARRAYS if name != "d" and name not in kwargs and name not in WORLD_ARRAYS]
        if set(missing) - set(FAULT_ARRAYS):
            raise ValueError(f"{path}: not a flight record (no {', '.join(missing)})")
        if missing:  # a record from before the fault arrays: nothing known about them
            empty = unknown_agent_arrays(kwargs["leaders"], kwargs["solve_ms"].shape[0])
            kwargs.update({name: empty[name] for name in missing})
        kwargs["sample_time_s"] = float(kwargs["sample_time_s"])
        return cls(**kwargs)


def unknown_agent_arrays(leaders: np.ndarray, steps: int) -> dict[str, np.ndarray]:
    """The per-agent arrays of ``steps`` samples before anything is known: each diagnostic's
    "unknown" value (every agent following its own leader: ``leaders`` (N + 1,), V0's first),
    no deadline missed, no agent lost."""
    shape = (steps, len(leaders) - 1)
    out = {
        name: np.full(shape, diagnostics.UNKNOWN[name], diagnostics.DTYPES[name])
        for name in diagnostics.FIELDS
        if name != "followed"
    }
    out["followed"] = np.tile(leaders[1:].astype(np.int32), (steps, 1))
    out.update({name: np.zeros(shape, bool) for name in SUPERVISOR_ARRAYS})
    return out
