"""The robust formulation's geometry in numpy, and its last resort (SPEC 7).

When every solve of a sample fails, the vehicle brakes towards hovering within its rate limits,
on the braking plan that keeps it clearest of the others' predicted paths: straight braking,
or braking while side-stepping left or right of its heading, and SPEC 3's fallback (the
previous plan's next element), whichever leaves the most clearance (straight braking when
several keep every segment clear). Clearance is measured as the robust collision rows measure it
(:func:`ndmpc.control.problem.robust_collision_rows`): the straight segment between two samples
must stay ``r`` away from the other's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ndmpc.model import clip_to_limits, fallback_plan


def own_track(plan: np.ndarray) -> np.ndarray:
    """(p+1, 2) horizontal positions at k..k+p along ``plan`` (p, 4) [normalised; body frame],
    in the vehicle's frame at k (the first is the origin): the kinematics (14) rolled out."""
    psi = np.concatenate([[0.0], np.cumsum(plan[:, 3])])[:-1]
    c, s = np.cos(psi), np.sin(psi)
    steps = np.stack([c * plan[:, 0] - s * plan[:, 1], s * plan[:, 0] + c * plan[:, 1]], axis=1)
    return np.vstack([np.zeros(2), np.cumsum(steps, axis=0)])


@dataclass(frozen=True)
class ObstacleRows:
    """How the obstacle slots' rows are formed (:func:`ndmpc.control.problem.robust_collision_rows`).

    Attributes
    ----------
    ext : (n, 2) each slot's segment from its point (0 for a vehicle or a disc) [m; own frame].
    first : the first obstacle slot (the vehicles' before it).
    step_change : the rows' ``delta`` (:func:`ndmpc.control.layout.step_change_m`) [m].
    brake : the look-ahead's ``(du, lag)`` (:func:`ndmpc.control.layout.braking`).
    """

    ext: np.ndarray
    first: int
    step_change: float
    brake: tuple[float, float]


def clearance(
    plan: np.ndarray,
    others_pos: np.ndarray,
    others_r: np.ndarray,
    active: np.ndarray,
    lookahead: int = 0,
    obstacles: ObstacleRows | None = None,
) -> np.ndarray:
    """Per step h = 1..p, the least ``|M| - L/2 - r`` over the active others (module docstring;
    ``>= 0``: the segment is clear); +inf where there is no active other. With ``lookahead``
    samples, the last step's entry also holds the look-ahead row's clearance
    (:func:`ndmpc.control.problem.lookahead_distance`), whichever is less.

    Parameters
    ----------
    plan : (p, 4) own plan.
    others_pos : (n, p+1, 2) the others' predicted positions [m; own frame at k].
    others_r : (n, p) radii [m].
    active : (n,) 1 for a vehicle of the collision set.
    lookahead : ``options.lookahead_samples`` (0: no look-ahead).
    obstacles : the obstacle slots' rows (SPEC 9); None: every slot is a vehicle's.
    """
    p = plan.shape[0]
    on = np.asarray(active) > 0.5
    if not on.any():
        return np.full(p, np.inf)
    rel = others_pos[on] - own_track(plan)[None]  # (n, p+1, 2)
    mid = 0.5 * (rel[:, 1:] + rel[:, :-1])
    chord = rel[:, 1:] - rel[:, :-1]
    gap = np.linalg.norm(mid, axis=-1) - 0.5 * np.linalg.norm(chord, axis=-1) - others_r[on]
    e = np.zeros((int(on.sum()), 1, 2)) if obstacles is None else np.asarray(obstacles.ext, dtype=float)[on][:, None, :]
    if obstacles is not None:  # obstacles: the step's end at sqrt(r^2 + (L + delta)^2/4)
        ob = np.flatnonzero(on) >= obstacles.first
        length = np.linalg.norm(chord, axis=-1)
        reach = np.sqrt(others_r[on] ** 2 + 0.25 * (length + obstacles.step_change) ** 2)
        end = rel[:, 1:]
        ob_gap = np.linalg.norm(end + _segment_t(-end, e)[..., None] * e, axis=-1) - reach
        now = rel[:, 0]  # and where it is now, for the first step
        ob_gap[:, 0] = np.minimum(
            ob_gap[:, 0],
            np.linalg.norm(now + _segment_t(-now, e[:, 0])[:, None] * e[:, 0], axis=-1)
            - np.sqrt(others_r[on][:, 0] ** 2 + 0.25 * length[:, 0] ** 2),
        )
        gap = np.where(ob[:, None], ob_gap, gap)
    gap = gap.min(axis=0)
    if lookahead:
        start = rel[:, -1] + _segment_t(-rel[:, -1], e[:, 0])[:, None] * e[:, 0]
        ahead = lookahead_distance(start, chord[:, -1], lookahead) - others_r[on][:, -1]
        if obstacles is not None:  # an obstacle's: and whether the vehicle can still brake before it
            own = own_track(plan)
            step = np.broadcast_to(own[-1] - own[-2], rel[:, -1].shape)
            braked = obstacle_lookahead(rel[:, -1], step, e[:, 0], others_r[on][:, -1], obstacles.brake)
            ahead = np.where(ob, np.minimum(ahead, braked), ahead)
        gap[-1] = min(gap[-1], float(ahead.min()))
    return gap


def obstacle_lookahead(
    start: np.ndarray, step: np.ndarray, e: np.ndarray, r: np.ndarray, brake: tuple[float, float]
) -> np.ndarray:
    """:func:`ndmpc.control.problem.obstacle_lookahead` in numpy, for ``start``, ``step`` (the
    vehicle's own last step), ``e`` (n, 2) and ``r`` (n,): (n,) the room left once the approach
    is braked [m] (without its smoothing)."""
    du, lag = brake
    near = start + _segment_t(-start, e)[..., None] * e
    d = np.linalg.norm(near, axis=-1)
    v = np.maximum(0.0, np.einsum("ij,ij->i", step, near) / np.maximum(d, 1e-12))
    return d - r - v**2 / (2.0 * du) - lag * v


def _segment_t(w: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Where along segments ``e`` (..., 2) points ``w`` (..., 2) are nearest, in 0..1."""
    length2 = np.einsum("...c,...c->...", e, e)
    dot = np.einsum("...c,...c->...", w, np.broadcast_to(e, w.shape))
    return np.clip(dot / np.where(length2 > 0, length2, 1.0), 0.0, 1.0)


def lookahead_distance(start: np.ndarray, step: np.ndarray, samples: int) -> np.ndarray:
    """:func:`ndmpc.control.problem.lookahead_distance` in numpy, for ``start``, ``step``
    (n, 2): (n,) least distances [m] (without its smoothing)."""
    chord = samples * np.asarray(step, dtype=float)
    t = np.clip(-np.einsum("ij,ij->i", start, chord) / np.maximum(np.einsum("ij,ij->i", chord, chord), 1e-300), 0, 1)
    return np.linalg.norm(start + t[:, None] * chord, axis=-1)


def braking_plans(
    previous_plan: np.ndarray, u_applied: np.ndarray, u_max: np.ndarray, du_max: np.ndarray
) -> list[tuple[str, np.ndarray]]:
    """The candidates of the last resort, each (p, 4) within box and rate limits: braking
    straight to a hover, braking while side-stepping left and right (the body y input ramped
    towards its limit), and SPEC 3's fallback."""
    p = previous_plan.shape[0]
    out = []
    for name, lateral in (("brake", 0.0), ("brake-left", 1.0), ("brake-right", -1.0)):
        plan = np.empty((p, 4))
        prev = np.asarray(u_applied, dtype=float)
        for h in range(p):
            target = np.zeros(4)
            target[1] = lateral * u_max[1]
            prev = plan[h] = clip_to_limits(target, prev, u_max, du_max)
        out.append((name, plan))
    out.append(("fallback", fallback_plan(previous_plan, u_applied, u_max, du_max)))
    return out


def last_resort_plan(
    previous_plan: np.ndarray,
    u_applied: np.ndarray,
    u_max: np.ndarray,
    du_max: np.ndarray,
    others_pos: np.ndarray,
    others_r: np.ndarray,
    active: np.ndarray,
    lookahead: int = 0,
    obstacles: ObstacleRows | None = None,
    motion: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[str, np.ndarray]:
    """The braking plan that stays clearest of the others (the first of :func:`braking_plans`
    whose every segment, and look-ahead (:func:`clearance`), is clear, else the one with the
    largest least clearance). ``motion`` maps a plan of commands (p, 4) to how the vehicle moves
    for it (SPEC 11: its velocity loop lags them); None: it flies its commands."""
    moved = (lambda plan: plan) if motion is None else motion
    scored = [
        (name, plan, float(clearance(moved(plan), others_pos, others_r, active, lookahead, obstacles).min()))
        for name, plan in braking_plans(previous_plan, u_applied, u_max, du_max)
    ]
    clear = [(name, plan) for name, plan, gap in scored if gap >= 0]
    if clear:
        return clear[0]
    name, plan, _ = max(scored, key=lambda c: c[2])
    return name, plan
