"""Where a valid scenario is likely to fail (``ndmpc check``): warnings, not refusals.

- the horizon is shorter than the worst delivery delay (the leaders' plans are used up before
  they arrive);
- two vehicles' places in the formation are closer than the collision radius (they can never
  both reach them; starts inside it are refused, SPEC 6);
- V0's turns ask a vehicle far from it for more than its limits: a formation turns rigidly
  about V0, so a vehicle ``r`` away moves sideways at ``r`` times V0's yaw rate and accelerates
  at ``r`` times V0's yaw acceleration;
- a dead agent has followers (they can only re-parent);
- V0's path passes an obstacle closer than a vehicle's margin (V1's place is V0's, and the
  detour column follows V0's path, SPEC 9), a vehicle's place lies inside an obstacle for a
  stretch of the flight (the formation deforms there), the wind is stronger than a vehicle can
  fly against (SPEC 10);
- V0's path goes through a passage between two obstacles narrower than the vehicles need with
  their margins widened for the world's disturbance (SPEC 11: :func:`narrow_gaps`).

:func:`unreachable_places` is a refusal: a place inside a static obstacle at every sample of
the flight can never be reached (``ndmpc check`` and both flights refuse it).
"""

from __future__ import annotations

import math

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, ConfigError, Scenario, obstacle_segment
from ndmpc.control.margins import expected_tube_m
from ndmpc.control.policy import FaultPolicy
from ndmpc.formation.reference import reference_trajectory
from ndmpc.model import rotate_body_to_earth
from ndmpc.model.obstacles import surface_gap


def formation_places(scenario: Scenario) -> dict[int, np.ndarray]:
    """Each vehicle's place in V0's frame, ``[x, y, z, psi]`` [m, rad], from the offsets
    composed up the leader tree (V0 at the origin, heading 0)."""
    places = {}
    for v in scenario.vehicles:
        d = FaultPolicy(scenario, v.id).root_offset  # V0 seen from v, in v's frame
        psi = -d[3]  # v's heading in V0's frame
        xyz = -rotate_body_to_earth(psi, d)[:3]
        places[v.id] = np.array([*xyz, psi])
    return places


def warnings(scenario: Scenario) -> list[str]:
    """Every warning of the module docstring that applies, one sentence each."""
    return [
        *_horizon(scenario),
        *_spacing(scenario),
        *_turns(scenario),
        *_dead(scenario),
        *_obstacles(scenario),
        *_gaps(scenario),
        *_wind(scenario),
    ]


def place_tracks(scenario: Scenario) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """V0's positions and each vehicle's place over the flight, ``(K + 1, 3)`` each [m; earth
    frame]: the formation carried rigidly along V0's reference."""
    q0, _ = reference_trajectory(scenario, scenario.steps)
    tracks = {}
    for vid, place in formation_places(scenario).items():
        xy = rotate_body_to_earth(q0[:, 3], np.tile(np.array([place[0], place[1], 0.0, 0.0]), (len(q0), 1)))
        tracks[vid] = np.column_stack([q0[:, 0] + xy[:, 0], q0[:, 1] + xy[:, 1], q0[:, 2] + place[2]])
    return q0[:, :3], tracks


def unreachable_places(scenario: Scenario) -> list[str]:
    """The places inside a static obstacle (within ``d_safe / 2`` of its surface) at every
    sample of the flight, one sentence each."""
    if not scenario.obstacles:
        return []
    _, tracks = place_tracks(scenario)
    half = 0.5 * scenario.safety.d_safe_m
    out = []
    for j, ob in enumerate(scenario.obstacles):
        if ob.moving:
            continue
        for vid, track in tracks.items():
            if vid in scenario.faults.dead_agents:
                continue
            if np.all(surface_gap(ob, track) < half):
                out.append(f"obstacles.{j}: V{vid}'s place in the formation lies inside it at every sample")
    return out


def refuse_unreachable(scenario: Scenario) -> None:
    """Raise :class:`~ndmpc.config.ConfigError` naming the places :func:`unreachable_places` finds."""
    problems = unreachable_places(scenario)
    if problems:
        raise ConfigError(f"{scenario.name}: cannot be flown: {'; '.join(problems)}")


def _obstacles(sc: Scenario) -> list[str]:
    if not sc.obstacles:
        return []
    v0, tracks = place_tracks(sc)
    out = []
    for j, ob in enumerate(sc.obstacles):
        if ob.moving:
            continue
        gap = surface_gap(ob, v0)
        if np.any(gap < sc.safety.d_safe_m):
            k = int(np.argmin(gap))
            out.append(
                f"V0's path passes {gap[k]:.2f} m from obstacles.{j} at sample {k}, inside a vehicle's margin "
                f"d_safe: the vehicle in V0's place and the detour column (which follows V0's path) cannot "
                f"pass there; route V0 clear of it"
            )
        for vid, track in tracks.items():
            inside = surface_gap(ob, track) < 0.5 * sc.safety.d_safe_m
            if inside.any() and not inside.all():
                out.append(
                    f"V{vid}'s place lies inside obstacles.{j} for {int(inside.sum())} samples (from sample "
                    f"{int(np.argmax(inside))}): the formation deforms there"
                )
    return out


def strongest_wind_mps(sc: Scenario) -> tuple[float, str]:
    """The strongest wind the scenario declares [m/s] and where it says so: ``model.wind_mps``,
    or the plant's mean plus three gusts' deviations (0 without wind)."""
    wind = sc.plant.wind
    plant = 0.0 if wind is None else float(np.linalg.norm(wind.mean_mps[:2])) + 3.0 * wind.gust_mps
    declared = sc.model.wind_mps or 0.0
    if declared >= plant:
        return declared, "model.wind_mps"
    return plant, "plant.wind (mean + 3 gusts' deviations)"


def _wind(sc: Scenario) -> list[str]:
    strong, where = strongest_wind_mps(sc)
    if strong == 0:
        return []
    top = float(min(sc.limits.v_max[:2]))
    if strong < top - max(abs(s.speed_mps) for s in sc.leader.reference):
        return []
    return [
        f"{where}: {strong:.2f} m/s with V0's speed is beyond what a vehicle flies ({top:g} m/s): it will "
        f"be blown off its place"
    ]


def narrow_gaps(sc: Scenario, tube_m: float) -> list[str]:
    """The passages between two static obstacles that V0's path goes through and that the
    vehicles cannot pass with their margins widened by ``tube_m`` [m] (SPEC 11): each keeps
    ``d_safe + tube_m`` from an obstacle's surface, so a passage narrower than twice that is
    closed to all of them (the detour column follows V0's path); one sentence each.

    V0 passes between obstacles i and j at a sample where the nearest points of the two lie on
    opposite sides of it; the passage's width there is at most the sum of its two distances."""
    statics = [(j, ob) for j, ob in enumerate(sc.obstacles) if not ob.moving]
    if len(statics) < 2:
        return []
    v0, _ = place_tracks(sc)
    need = 2.0 * (sc.safety.d_safe_m + tube_m)
    gaps = np.stack([surface_gap(ob, v0) for _, ob in statics])  # (m, K+1)
    toward = np.stack([_toward(ob, v0) for _, ob in statics])  # (m, K+1, 2) unit vectors
    out = []
    near = [n for n in range(len(statics)) if np.any(gaps[n] < need)]
    for a in near:
        for b in near:
            if b <= a:
                continue
            width = gaps[a] + gaps[b]
            between = np.einsum("kc,kc->k", toward[a], toward[b]) < 0
            tight = between & (width < need)
            if tight.any():
                k = int(np.flatnonzero(tight)[np.argmin(width[tight])])
                out.append(
                    f"V0's path passes between obstacles.{statics[a][0]} and obstacles.{statics[b][0]} at "
                    f"sample {k} through {width[k]:.2f} m, narrower than the {need:.2f} m its vehicles need "
                    f"(2 x (d_safe + a margin of {tube_m:.2f} m for the world's disturbance, SPEC 11)): the "
                    f"formation cannot pass there"
                )
    return out


def _toward(ob, points: np.ndarray) -> np.ndarray:
    """(K, 2) the horizontal unit vector from each point (K, 3) to obstacle ``ob``'s segment."""
    ax, ay, bx, by, _ = obstacle_segment(ob)
    a, ext = np.array([ax, ay]), np.array([bx - ax, by - ay])
    w = points[:, :2] - a
    length2 = float(ext @ ext)
    t = np.clip(w @ ext / length2, 0.0, 1.0) if length2 > 0 else np.zeros(len(w))
    v = a + t[:, None] * ext - points[:, :2]
    return v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None]


def _gaps(sc: Scenario) -> list[str]:
    return narrow_gaps(sc, expected_tube_m(sc))


def _horizon(sc: Scenario) -> list[str]:
    delay = sc.worst_delay
    if sc.horizon >= delay:
        return []
    handled = (
        f"the robust formulation widens its collision margins for it (up to "
        f"{sc.options.uncertainty_cap_m:g} m, options.uncertainty_cap_m)"
        if sc.robust
        else "the paper's formulation does not cover it: its one-step constraint may turn infeasible (see "
        "configs/faults.yaml)"
    )
    return [
        f"horizon {sc.horizon} is shorter than the worst delivery delay {delay} (tau + jitter): the leaders' "
        f"plans are used up before they arrive, and after a leader's maneuver a follower errs for about "
        f"{delay} samples; {handled}; horizon: {delay + 1} covers it"
    ]


def _spacing(sc: Scenario) -> list[str]:
    out = []
    places = formation_places(sc)
    radius = sc.collision_radius_m
    ids = sc.ids
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            i, j = ids[a], ids[b]
            if i in sc.faults.dead_agents or j in sc.faults.dead_agents:
                continue
            dist = float(np.hypot(*(places[i][:2] - places[j][:2])))
            if dist < radius:
                out.append(
                    f"V{i} and V{j} are {dist:.2f} m apart in the formation, inside the collision radius "
                    f"{radius:.2f} m of the {sc.options.formulation} formulation: they cannot both reach "
                    f"their places"
                )
    return out


def _turns(sc: Scenario) -> list[str]:
    yaw_rate = max(abs(s.yaw_rate_rps) for s in sc.leader.reference)  # [rad/s]
    speed = max(abs(s.speed_mps) for s in sc.leader.reference)  # [m/s]
    yaw_accel = sc.leader.accel_fraction * sc.limits.a_max[3]  # V0's ramp [rad/s^2]
    v_max, a_max = sc.limits.v_max[1], sc.limits.a_max[1]  # sideways limits [m/s, m/s^2]
    out = []
    for vid, place in formation_places(sc).items():
        r = float(np.hypot(*place[:2]))
        if r == 0 or yaw_rate == 0:
            continue
        side_speed, side_accel = r * yaw_rate, r * yaw_accel + r * yaw_rate**2
        if side_accel > a_max or math.hypot(side_speed, speed) > math.hypot(v_max, sc.limits.v_max[0]):
            out.append(
                f"V{vid} flies {r:.0f} m from V0: V0's turns ({yaw_rate:g} rad/s, ramped at {yaw_accel:g} "
                f"rad/s^2) ask it {side_speed:.2f} m/s and {side_accel:.2f} m/s^2 sideways, beyond its limits "
                f"({v_max:g} m/s, {a_max:g} m/s^2): it will lag through them (a smaller leader.accel_fraction "
                f"or yaw rate helps)"
            )
    return out


def _dead(sc: Scenario) -> list[str]:
    dead = set(sc.faults.dead_agents)
    return [
        f"V{v.id} follows V{v.leader}, whose agent is dead: it can only re-parent"
        for v in sc.vehicles
        if v.leader in dead and v.leader != VIRTUAL_LEADER_ID
    ]
