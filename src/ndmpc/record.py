"""The record of a flight: trajectories, inputs, plans and solver outcomes, and its metrics.

Saved as ``trajectories.npz`` (``numpy.load`` reads it; every array below, plus ``ids`` and
``leaders``). Row 0 of the vehicle axis is the virtual leader V0, row n the vehicle
``ids[n]``; K is the number of samples flown, p the horizon.

=================  ==============  ===================================================================
array              shape           meaning
=================  ==============  ===================================================================
ids                (N + 1,)        vehicle ids, 0 first (V0)
leaders            (N + 1,)        each vehicle's leader id (V0's is -1)
q                  (K + 1, N+1, 4) configurations [m, m, m, rad; earth frame], yaw unwrapped
u                  (K, N + 1, 4)   applied inputs [normalised, Ts * (m/s, rad/s); body frame]
plans              (K, N + 1, p, 4) published plans ``u[k..k+p-1|k]`` [normalised; body frame]
d                  (K + 1, N, 4)   true displacement (16) of each vehicle's leader, follower's
                                   frame [m, m, m, rad], yaw wrapped to (-pi, pi]
d_des              (N, 4)          desired displacements d~
solve_ms           (K, N)          wall time of each local solve [ms]
success            (K, N)          the solver reported success
rescued            (K, N)          the fast SQP solve failed and the Ipopt retry succeeded
fallback           (K, N)          the applied input came from the previous plan
deadline_miss      (K, N)          distributed flight: the agent missed the sample's deadline
iterations         (K, N)          solver iterations
mode               (K, N)          fault mode of each agent (0 nominal, 1 predict, 2 hold, 3 reparent;
                                   :mod:`ndmpc.control.policy`); -1 where the agent was gone
followed           (K, N)          the vehicle each agent followed (its leader unless re-parented)
leader_age         (K, N)          age of the agent's freshest data from its own leader [samples]
lost               (K, N)          distributed flight: the agent's process was gone (its vehicle
                                   flew the rest of its last plan, then hovered)
sample_time_s      ()              Ts [s]
=================  ==============  ===================================================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ndmpc.config import Scenario
from ndmpc.model import displacement, horizontal_separations, wrap_angle

ARRAYS = ("ids", "leaders", "q", "u", "plans", "d", "d_des", "solve_ms", "success", "rescued", "fallback",
          "deadline_miss", "iterations", "mode", "followed", "leader_age", "lost", "sample_time_s")
FAULT_ARRAYS = ("mode", "followed", "leader_age", "lost")  # absent from records made before them
PER_AGENT = ("solve_ms", "success", "rescued", "fallback", "deadline_miss", "iterations", "mode", "followed",
             "leader_age", "lost")
FINAL_WINDOW = 100  # samples over which final errors are taken
VIOLATION_TOL = 1e-9


@dataclass
class FlightRecord:
    """Arrays of a flight (see the module docstring for shapes and units)."""

    ids: np.ndarray
    leaders: np.ndarray
    q: np.ndarray
    u: np.ndarray
    plans: np.ndarray
    d_des: np.ndarray
    solve_ms: np.ndarray
    success: np.ndarray
    rescued: np.ndarray
    fallback: np.ndarray
    deadline_miss: np.ndarray
    iterations: np.ndarray
    mode: np.ndarray
    followed: np.ndarray
    leader_age: np.ndarray
    lost: np.ndarray
    sample_time_s: float

    @classmethod
    def empty(cls, scenario: Scenario, steps: int | None = None) -> FlightRecord:
        K = scenario.steps if steps is None else steps
        n = len(scenario.vehicles)
        p = scenario.horizon
        ids = np.array([0, *scenario.ids])
        leaders = np.array([-1, *[v.leader for v in scenario.vehicles]])
        q = np.full((K + 1, n + 1, 4), np.nan)
        return cls(
            ids=ids,
            leaders=leaders,
            q=q,
            u=np.full((K, n + 1, 4), np.nan),
            plans=np.full((K, n + 1, p, 4), np.nan),
            d_des=np.array([v.offset for v in scenario.vehicles], dtype=float),
            solve_ms=np.full((K, n), np.nan),
            success=np.zeros((K, n), bool),
            rescued=np.zeros((K, n), bool),
            fallback=np.zeros((K, n), bool),
            deadline_miss=np.zeros((K, n), bool),
            iterations=np.zeros((K, n), np.int32),
            **_unknown_faults(leaders, K),
            sample_time_s=scenario.sample_time_s,
        )

    @property
    def steps(self) -> int:
        return self.u.shape[0]

    def truncated(self, steps: int) -> FlightRecord:
        """The first ``steps`` samples (an interrupted flight keeps what ran)."""
        return FlightRecord(
            ids=self.ids, leaders=self.leaders, q=self.q[: steps + 1], u=self.u[:steps],
            plans=self.plans[:steps], d_des=self.d_des, sample_time_s=self.sample_time_s,
            **{name: getattr(self, name)[:steps] for name in PER_AGENT},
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
            kwargs = {name: z[name] for name in ARRAYS if name != "d" and name in z}
        missing = [name for name in ARRAYS if name != "d" and name not in kwargs]
        if set(missing) - set(FAULT_ARRAYS):
            raise ValueError(f"{path}: not a flight record (no {', '.join(missing)})")
        if missing:  # a record from before the fault arrays: nothing known about them
            empty = _unknown_faults(kwargs["leaders"], kwargs["solve_ms"].shape[0])
            kwargs.update({name: empty[name] for name in missing})
        kwargs["sample_time_s"] = float(kwargs["sample_time_s"])
        return cls(**kwargs)


def percentiles(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def count_violations(u: np.ndarray, u_max: np.ndarray, du_max: np.ndarray) -> dict[str, int]:
    """Box and rate violations above 1e-9 in applied inputs ``u`` (K, N, 4) (counted per
    component; the rate of sample 0 is taken against rest)."""
    box = int(np.sum(np.abs(u) > u_max + VIOLATION_TOL))
    prev = np.concatenate([np.zeros_like(u[:1]), u[:-1]])
    rate = int(np.sum(np.abs(u - prev) > du_max + VIOLATION_TOL))
    return {"box": box, "rate": rate}


def compute_metrics(record: FlightRecord, scenario: Scenario, *, wall_s: float) -> dict[str, Any]:
    """The figures of ``metrics.json`` (see the README for each key)."""
    K = record.steps
    q = record.q[: K + 1]
    sep = np.array([horizontal_separations(q[k, 1:]).min() for k in range(K + 1)]) if q.shape[1] > 2 else np.full(K + 1, np.inf)
    d = record.d
    e = d - record.d_des[None]
    e[..., 3] = wrap_angle(e[..., 3])
    window = slice(max(0, K + 1 - FINAL_WINDOW), K + 1)
    e0 = np.linalg.norm(e[0, :, :3], axis=-1)
    final = {}
    for n, vid in enumerate(record.ids[1:]):
        final[str(int(vid))] = {
            "leader": int(record.leaders[n + 1]),
            "position_m": float(np.max(np.linalg.norm(e[window, n, :3], axis=-1))),
            "yaw_rad": float(np.max(np.abs(e[window, n, 3]))),
            "initial_position_m": float(e0[n]),
        }
    u_veh = record.u[:, 1:, :]
    psi0 = q[:, 0, 3]
    return {
        "scenario": scenario.name,
        "steps": int(K),
        "vehicles": int(len(record.ids) - 1),
        "min_separation_m": float(np.min(sep)) if sep.size else float("inf"),
        "min_separation_step": int(np.argmin(sep)) if sep.size else -1,
        "final_error": final,
        "violations": count_violations(u_veh, scenario.u_max, scenario.du_max),
        "solver": {
            "method": scenario.solver.method,
            "solves": int(np.isfinite(record.solve_ms).sum()),
            "failures": int((~record.success & np.isfinite(record.solve_ms)).sum()),
            "sqp_rescued_by_ipopt": int(record.rescued.sum()),
            "fallbacks": int(record.fallback.sum()),
            "deadline_misses": int(record.deadline_miss.sum()),
            "solve_ms": percentiles(record.solve_ms),
        },
        "faults": fault_metrics(record),
        "leader_heading_change_deg": float(np.degrees(psi0[-1] - psi0[0])),
        "wall_s": float(wall_s),
    }


def _unknown_faults(leaders: np.ndarray, steps: int) -> dict[str, np.ndarray]:
    """The :data:`FAULT_ARRAYS` of ``steps`` samples before anything is known: no mode (-1),
    every agent following its own leader (``leaders`` (N + 1,), V0's first), no age, not lost."""
    shape = (steps, len(leaders) - 1)
    return {"mode": np.full(shape, -1, np.int8), "followed": np.tile(leaders[1:].astype(np.int32), (steps, 1)),
            "leader_age": np.full(shape, -1, np.int32), "lost": np.zeros(shape, bool)}


def fault_metrics(record: FlightRecord) -> dict[str, Any]:
    """Fault modes and switches per agent, re-parented and lost samples (``metrics.json``:
    ``faults``). A switch is a change of mode or of the vehicle followed between two samples
    the agent flew."""
    from ndmpc.control.policy import MODES

    out: dict[str, Any] = {"switches": 0, "samples_in_mode": dict.fromkeys(MODES, 0), "lost_samples": 0,
                           "rejoins": 0, "agents": {}}
    for n, vid in enumerate(record.ids[1:]):
        mode, followed, lost = record.mode[:, n], record.followed[:, n], record.lost[:, n]
        flown = mode >= 0
        key = np.stack([mode, followed], axis=1)[flown]
        switches = int(np.sum(np.any(key[1:] != key[:-1], axis=1))) if key.shape[0] > 1 else 0
        rejoins = int(np.sum(lost[:-1] & ~lost[1:]))
        agent = {"switches": switches, "lost_samples": int(lost.sum()), "rejoins": rejoins,
                 "max_leader_age": int(record.leader_age[:, n].max(initial=-1)),
                 "followed": sorted({int(f) for f in followed[flown]}),
                 "samples_in_mode": {m: int(np.sum(mode == c)) for c, m in enumerate(MODES)}}
        out["agents"][str(int(vid))] = agent
        out["switches"] += switches
        out["lost_samples"] += agent["lost_samples"]
        out["rejoins"] += rejoins
        for m in MODES:
            out["samples_in_mode"][m] += agent["samples_in_mode"][m]
    return out


def write_metrics(metrics: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(json.dumps(metrics, indent=2, sort_keys=False) + "\n")
