"""The figures of a flight (``metrics.json``) and the few lines a person reads after it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.advice import narrow_gaps
from ndmpc.control.policy import MODES
from ndmpc.model import horizontal_separations, wrap_angle
from ndmpc.model.obstacles import clearances
from ndmpc.output.record import FlightRecord
from ndmpc.provenance import environment

FINAL_WINDOW = 100  # samples over which final errors are taken (the paper's figures' "final")
END_WINDOW = 10  #: samples that make "the end of the flight": a vehicle in place there is settled
IN_PLACE_POSITION_M = 0.5  #: a follower this close to its place (and IN_PLACE_YAW_RAD) is in place
IN_PLACE_YAW_RAD = 0.3  #: the heading error below which (and IN_PLACE_POSITION_M) a follower is in place [rad]
#: deviations of the gusts' change a follower in gusts may be from its place at the end (in_place_band):
#: four, for a Rayleigh tail of exp(-8) a sample; two called a buffeted but kept V1 lost
GUST_DEVIATIONS = 4.0
VIOLATION_TOL = 1e-9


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


def in_place_band(scenario: Scenario) -> tuple[float, float]:
    """How close to its place a follower must be to be in place, ``(position [m], heading
    [rad])``: :data:`IN_PLACE_POSITION_M` and :data:`IN_PLACE_YAW_RAD`, widened where the plant
    moves a vehicle by what no controller within its limits can cancel at once (SPEC 11):

    - gusts (``plant.wind.gust_mps`` = g): each sample the wind changes by ``g sqrt(1 - phi^2)``
      per axis, seen by a vehicle a sample late and by its followers as its leader's motion the
      worst delay later, and answered through the loop's lag and the rate limit, so
      :data:`GUST_DEVIATIONS` deviations of it (horizontally, times ``sqrt 2``) times the time
      to answer one, ``(1 + worst delay) Ts + T_xy + g / a_max`` (``T_xy`` the plant's larger
      horizontal lag): the end window's largest error is a tail, not a typical one;
    - localisation noise (``plant.noise``): two deviations of it (the vehicle goes where it is
      told it is), ``2 sqrt 2 s`` and ``2 s_yaw``.

    A mean wind, a bias and a lag add nothing: they can be estimated and cancelled (the flown
    prediction, SPEC 11, does). Measured: 0.3 m/s gusts of 5 s keep V1 0.5-1.7 m from the
    wind-free V0 (benchmarks/README.md), where 0.5 m would call it lost; 0.2 m/s gusts in a
    corridor, V1 0.2-1.5 m (0.81 m rms) while V2-V5 keep 0.03 m from their places, where two
    deviations (1.41 m) called it lost at the end of one perturbed flight."""
    pm, ts = scenario.plant, scenario.sample_time_s
    position, yaw = IN_PLACE_POSITION_M, IN_PLACE_YAW_RAD
    if pm.wind is not None and pm.wind.gust_mps > 0:
        g = pm.wind.gust_mps
        change = g * math.sqrt(1.0 - math.exp(-2.0 * ts / pm.wind.gust_time_s))
        lag = 0.0 if pm.velocity_lag_s is None else max(pm.velocity_lag_s[:2])
        seen = (1 + scenario.worst_delay) * ts
        position += GUST_DEVIATIONS * math.sqrt(2.0) * change * (seen + lag + g / min(scenario.limits.a_max[:2]))
    if pm.noise is not None:
        position += 2.0 * math.sqrt(2.0) * pm.noise.position_m
        yaw += 2.0 * pm.noise.yaw_rad
    return position, yaw


def reform_step(
    position_m: np.ndarray, yaw_rad: np.ndarray, band: tuple[float, float] = (IN_PLACE_POSITION_M, IN_PLACE_YAW_RAD)
) -> int | None:
    """The first sample from which a follower stays in place (within ``band``, by default
    :data:`IN_PLACE_POSITION_M`, :data:`IN_PLACE_YAW_RAD`: :func:`in_place_band`) to the end of
    the flight, from its errors (K+1,) [m], [rad]; None when it is not in place at the end."""
    inside = (np.asarray(position_m) < band[0]) & (np.asarray(yaw_rad) < band[1])
    if inside.size == 0 or not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    return 0 if outside.size == 0 else int(outside[-1] + 1)


def compute_metrics(record: FlightRecord, scenario: Scenario, *, wall_s: float) -> dict[str, Any]:
    """The figures of ``metrics.json`` (see the README for each key)."""
    K = record.steps
    q = record.q[: K + 1]
    sep = (
        np.array([horizontal_separations(q[k, 1:]).min() for k in range(K + 1)])
        if q.shape[1] > 2
        else np.full(K + 1, np.inf)
    )
    d = record.d
    e = d - record.d_des[None]
    e[..., 3] = wrap_angle(e[..., 3])
    window = slice(max(0, K + 1 - FINAL_WINDOW), K + 1)
    end = slice(max(0, K + 1 - END_WINDOW), K + 1)
    e_pos = np.linalg.norm(e[..., :3], axis=-1)  # (K+1, N)
    e_yaw = np.abs(e[..., 3])
    final = {}
    band = in_place_band(scenario)
    for n, vid in enumerate(record.ids[1:]):
        step = reform_step(e_pos[:, n], e_yaw[:, n], band)
        final[str(int(vid))] = {
            "leader": int(record.leaders[n + 1]),
            "position_m": float(np.max(e_pos[window, n])),
            "yaw_rad": float(np.max(e_yaw[window, n])),
            "end_position_m": float(np.max(e_pos[end, n])),
            "end_yaw_rad": float(np.max(e_yaw[end, n])),
            "initial_position_m": float(e_pos[0, n]),
            "reform_step": step,
            "reform_s": None if step is None else float(step * record.sample_time_s),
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
        "robust": robust_metrics(record, scenario),
        **obstacle_metrics(record, scenario),
        "plant": {
            "clipped_inputs": int(record.clipped.sum()),
            "agents": {
                str(int(v)): int(record.clipped[:, n].sum())
                for n, v in enumerate(record.ids[1:])
                if record.clipped[:, n].any()
            },
            **disturbance_metrics(record, scenario),
        },
        "leader_heading_change_deg": float(np.degrees(psi0[-1] - psi0[0])),
        "wall_s": float(wall_s),
        "environment": environment(),
    }


def obstacle_metrics(record: FlightRecord, scenario: Scenario) -> dict[str, Any]:
    """The obstacles' figures (SPEC 9): ``min_obstacle_clearance_m``, the least distance from a
    vehicle's centre to an obstacle's surface over the flight, its samples and the segments
    between them (:func:`ndmpc.model.obstacles.clearances`; a vehicle is safe while it is at
    least ``d_safe / 2``, its own radius), its sample, the same per vehicle, and the samples
    each agent flew detouring (the column behind V0), the vehicles still detouring over the
    last 10 samples (``blocked_at_the_end``: stuck behind an obstacle, a dead end or V0's own path
    through one; ``ndmpc check`` warns of the latter), and the obstacles in reach left out of the
    problems for want of slots (``dropped``, summed over samples, and by agent)."""
    K = record.steps
    c = clearances(scenario, record.q[: K + 1, 1:])
    worst = float(c.min()) if c.size else float("inf")
    end = record.detour[max(0, K - END_WINDOW) : K]
    stuck = [int(v) for n, v in enumerate(record.ids[1:]) if end.size and end[:, n].all()]
    return {
        "min_obstacle_clearance_m": worst,
        "min_obstacle_clearance_step": int(np.unravel_index(np.argmin(c), c.shape)[0]) if np.isfinite(worst) else -1,
        "obstacles": {
            "count": len(scenario.obstacles),
            "moving": len(scenario.moving_obstacles),
            "clearance_m": {str(int(v)): float(c[:, n].min()) for n, v in enumerate(record.ids[1:])},
            "detour_samples": {str(int(v)): int(record.detour[:, n].sum()) for n, v in enumerate(record.ids[1:])},
            "blocked_at_the_end": stuck,
            "dropped": int(record.obstacles_dropped.sum()),
            "dropped_by_agent": {
                str(int(v)): int(record.obstacles_dropped[:, n].sum())
                for n, v in enumerate(record.ids[1:])
                if record.obstacles_dropped[:, n].any()
            },
        },
    }


def disturbance_metrics(record: FlightRecord, scenario: Scenario) -> dict[str, Any]:
    """What the plant applied beyond the model (SPEC 10): the wind's mean and largest speed
    [m/s], the localisation error's RMS and largest norm [m] (the configurations the agents
    were told less the truth), and the declared lags [s]."""
    K = record.steps
    wind = np.linalg.norm(record.wind[:K], axis=1) if K else np.zeros(0)
    told = record.q_measured[:K, 1:, :3] - record.q[:K, 1:, :3]
    err = np.linalg.norm(told, axis=-1)
    err = err[np.isfinite(err)]
    lag = scenario.plant.velocity_lag_s
    return {
        "disturbed": scenario.plant.active,
        "wind_mean_mps": float(wind.mean()) if wind.size else 0.0,
        "wind_max_mps": float(wind.max()) if wind.size else 0.0,
        "localisation_rms_m": float(np.sqrt(np.mean(err**2))) if err.size else 0.0,
        "localisation_max_m": float(err.max()) if err.size else 0.0,
        "velocity_lag_s": list(lag) if lag is not None else None,
        "margins": margin_metrics(record, scenario),
    }


def margin_metrics(record: FlightRecord, scenario: Scenario) -> dict[str, Any]:
    """What the agents predicted and how far their margins were widened (SPEC 11): the
    prediction (``flown`` or ``commanded``), the velocity loop they modelled [s], the tube of
    the horizon's last step (``margin_m``: median and largest over the flight, and per agent)
    [m; 0 where the agents keep SPEC 1's model]; and what the formation could not answer: the
    passages on V0's path too narrow for the widest tube used (``too_narrow``,
    :func:`ndmpc.control.advice.narrow_gaps`) and the samples whose wind was at least the
    vehicles' speed less V0's (``wind_beyond_authority_samples``)."""
    flown = np.isfinite(record.solve_ms)
    m = np.where(flown, record.margin_m, np.nan)

    def figures(values: np.ndarray) -> dict[str, float]:
        v = values[np.isfinite(values)]
        return {"median": float(np.median(v)) if v.size else 0.0, "max": float(v.max()) if v.size else 0.0}

    widest = figures(m)["max"]
    wind = np.linalg.norm(record.wind[: record.steps, :2], axis=1)
    authority = float(min(scenario.limits.v_max[:2])) - max(abs(s.speed_mps) for s in scenario.leader.reference)
    return {
        "prediction": "flown" if scenario.flown else "commanded",
        "modelled_lag_s": scenario.modelled_lag_s if scenario.flown else None,
        "margin_m": figures(m),
        "agents": {str(int(v)): figures(m[:, n]) for n, v in enumerate(record.ids[1:])},
        # what the world did that the formation cannot answer, by name (SPEC 11)
        "too_narrow": narrow_gaps(scenario, widest) if scenario.obstacles else [],
        "wind_beyond_authority_samples": int(np.sum(wind >= authority)) if wind.size else 0,
    }


def fault_metrics(record: FlightRecord) -> dict[str, Any]:
    """Fault modes and switches per agent, re-parented and lost samples (``metrics.json``:
    ``faults``). A switch is a change of mode or of the vehicle followed between two samples
    the agent flew."""
    out: dict[str, Any] = {
        "switches": 0,
        "samples_in_mode": dict.fromkeys(MODES, 0),
        "lost_samples": 0,
        "rejoins": 0,
        "agents": {},
    }
    for n, vid in enumerate(record.ids[1:]):
        mode, followed, lost = record.mode[:, n], record.followed[:, n], record.lost[:, n]
        flown = mode >= 0
        key = np.stack([mode, followed], axis=1)[flown]
        switches = int(np.sum(np.any(key[1:] != key[:-1], axis=1))) if key.shape[0] > 1 else 0
        rejoins = int(np.sum(lost[:-1] & ~lost[1:]))
        agent = {
            "switches": switches,
            "lost_samples": int(lost.sum()),
            "rejoins": rejoins,
            "max_leader_age": int(record.leader_age[:, n].max(initial=-1)),
            "followed": sorted({int(f) for f in followed[flown]}),
            "samples_in_mode": {m: int(np.sum(mode == c)) for c, m in enumerate(MODES)},
        }
        out["agents"][str(int(vid))] = agent
        out["switches"] += switches
        out["lost_samples"] += agent["lost_samples"]
        out["rejoins"] += rejoins
        for m in MODES:
            out["samples_in_mode"][m] += agent["samples_in_mode"][m]
    return out


def robust_metrics(record: FlightRecord, scenario: Scenario) -> dict[str, Any]:
    """What the robust formulation had to do (``metrics.json``: ``robust``), in total and per
    agent: solves with (25d) relaxed, recovery solves (separation could not be kept), last
    resorts (every solve failed), and the collision sets' sizes (largest, median) and the
    members dropped for want of slots."""
    flown = np.isfinite(record.solve_ms)
    out: dict[str, Any] = {
        "formulation": scenario.options.formulation,
        "relaxations": int(record.relaxed.sum()),
        "recoveries": int(record.recovery.sum()),
        "last_resorts": int(record.last_resort.sum()),
        "last_resort_fraction": float(record.last_resort.sum() / max(1, flown.sum())),
        "collision_set": {
            "max": int(record.neighbours[flown].max(initial=0)),
            "median": float(np.median(record.neighbours[flown])) if flown.any() else 0.0,
            "dropped": int(record.dropped.sum()),
        },
        "agents": {},
    }
    for n, vid in enumerate(record.ids[1:]):
        out["agents"][str(int(vid))] = {
            "relaxations": int(record.relaxed[:, n].sum()),
            "recoveries": int(record.recovery[:, n].sum()),
            "last_resorts": int(record.last_resort[:, n].sum()),
        }
    return out


def strict_json(value: Any) -> Any:
    """``value`` with every float that is not finite (NaN where nothing was measured, an
    infinite separation of a lone vehicle) as None: ``metrics.json`` is strict JSON."""
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_metrics(metrics: dict[str, Any], path: str | Path) -> None:
    """Write ``metrics.json``: strict JSON (no NaN or Infinity: null where not finite)."""
    Path(path).write_text(json.dumps(strict_json(metrics), indent=2, sort_keys=False, allow_nan=False) + "\n")


def summary(metrics: dict, out: Path) -> str:
    """A few lines a person reads after a flight."""
    s = metrics["solver"]
    worst_pos = max(v["position_m"] for v in metrics["final_error"].values())
    worst_yaw = max(v["yaw_rad"] for v in metrics["final_error"].values())
    end_pos = max(v["end_position_m"] for v in metrics["final_error"].values())
    end_yaw = max(v["end_yaw_rad"] for v in metrics["final_error"].values())
    reform = [v["reform_s"] for v in metrics["final_error"].values()]
    reformed = (
        f"every follower in place from {max(reform):.0f} s on"
        if None not in reform
        else f"{reform.count(None)} follower(s) not in place at the end"
    )
    return (
        f"{metrics['scenario']}: {metrics['steps']} samples, {metrics['vehicles']} vehicles, "
        f"{metrics['wall_s']:.1f} s\n"
        f"  final error (last 100 samples, worst follower): {worst_pos:.3f} m, {worst_yaw:.3f} rad\n"
        f"  at the end (last {END_WINDOW} samples): {end_pos:.3f} m, {end_yaw:.3f} rad; {reformed}\n"
        f"  min separation {metrics['min_separation_m']:.2f} m; violations box {metrics['violations']['box']}, "
        f"rate {metrics['violations']['rate']}\n"
        + _obstacle_line(metrics)
        + f"  solves {s['solves']}, failures {s['failures']}, fallbacks {s['fallbacks']}, "
        f"deadline misses {s['deadline_misses']}, rescued {s['sqp_rescued_by_ipopt']}; "
        f"solve ms p50 {s['solve_ms']['p50']:.3f} p99 {s['solve_ms']['p99']:.3f}\n"
        + _faults_line(metrics)
        + _robust_line(metrics)
        + _margin_line(metrics)
        + f"  artefacts in {out}/"
    )


def _margin_line(metrics: dict) -> str:
    """The flown prediction's line of :func:`summary` (SPEC 11; empty with SPEC 1's model), with
    what the world did that the formation could not answer, by name."""
    m = metrics.get("plant", {}).get("margins", {})
    if m.get("prediction") != "flown":
        return ""
    widened = m["margin_m"]
    out = f"  flown prediction: margins widened by {widened['median']:.2f} m (median), {widened['max']:.2f} m at most\n"
    for sentence in m.get("too_narrow", []):
        out += f"  TOO NARROW: {sentence}\n"
    if m.get("wind_beyond_authority_samples"):
        out += (
            f"  WIND BEYOND AUTHORITY: for {m['wind_beyond_authority_samples']} samples the wind was at least what a "
            f"vehicle flies less V0's speed\n"
        )
    return out


def _obstacle_line(metrics: dict) -> str:
    """The obstacles' line of :func:`summary` (empty without obstacles)."""
    ob = metrics.get("obstacles", {})
    if not ob.get("count"):
        return ""
    detours = sum(ob["detour_samples"].values())
    stuck = ob.get("blocked_at_the_end", [])
    blocked = (
        f"  STUCK: {', '.join(f'V{v}' for v in stuck)} still blocked by an obstacle at the end (a dead end, "
        f"or V0's path through one: ndmpc check says)\n"
        if stuck
        else ""
    )
    return (
        f"  {ob['count']} obstacle(s) ({ob['moving']} moving): min clearance "
        f"{metrics['min_obstacle_clearance_m']:.2f} m at sample {metrics['min_obstacle_clearance_step']}; "
        f"{detours} detour sample(s)\n" + blocked
    )


def _faults_line(metrics: dict) -> str:
    """One line on the network's faults and the agents' fault modes, when there were any."""
    f, net = metrics.get("faults", {}), metrics.get("network", {})
    modes = f.get("samples_in_mode", {})
    if not (f.get("switches") or f.get("lost_samples") or net.get("lost") or net.get("cut")):
        return ""
    return (
        f"  faults: {f['switches']} mode switches (agent-samples in predict {modes['predict']}, hold "
        f"{modes['hold']}, reparent {modes['reparent']}), {f['lost_samples']} agent-samples lost, "
        f"{f['rejoins']} rejoins; network lost {net.get('lost', 0)}, cut {net.get('cut', 0)} of "
        f"{net.get('sent', 0)} messages\n"
    )


def _robust_line(metrics: dict) -> str:
    """One line on what the robust formulation did, when it is the one flown."""
    r = metrics.get("robust", {})
    if r.get("formulation") != "robust":
        return ""
    cs = r["collision_set"]
    return (
        f"  robust: {r['relaxations']} relaxed, {r['recoveries']} recoveries, {r['last_resorts']} last resorts; "
        f"collision sets up to {cs['max']} (median {cs['median']:g}), {cs['dropped']} dropped\n"
    )
