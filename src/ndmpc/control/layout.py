"""The local problem without its expressions: its shape, bounds and parameter layout.

What an agent needs of its problem at run time is a vector to pack and a compiled solver to
call; the CasADi expressions (:mod:`ndmpc.control.problem`) are needed only to generate that
solver once. :class:`ProblemLayout` is the first part, and it is all an agent process holds
when its solvers are in the cache: :func:`ndmpc.control.artefacts.problem_layout` reads it
from there, and the expressions are built (importing CasADi) only on a miss or where a solver
that needs them asks (:func:`ndmpc.control.artefacts.expressions`).

This module imports neither CasADi nor anything that does.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from ndmpc.config import Scenario

STAGES = ("nominal", "recovery")


@dataclass(frozen=True)
class ProblemShape:
    """What the NLP's structure depends on (the compiled artefact is cached by this).

    ``collision`` is ``one_step`` or ``horizon`` (paper) or ``robust``; ``stage`` is
    ``nominal`` or ``recovery`` (robust only); ``n_obstacles`` obstacle slots follow the
    ``n_others`` vehicle slots (robust only, SPEC 9); ``flown``: the plan is commands, and the
    own motion is what the vehicle flies for them (SPEC 11: the parameters ``v_prev``, ``drift``).
    """

    horizon: int
    n_others: int
    effort_reference: str
    collision: str
    stage: str = "nominal"
    n_obstacles: int = 0
    flown: bool = False

    @property
    def robust(self) -> bool:
        return self.collision == "robust"

    @property
    def n_sigma(self) -> int:
        """The recovery stage's slacks: one a step for the vehicles' rows and, with obstacles,
        one a step for theirs (a slack shared with a vehicle's conflict would let a vehicle cut
        through a wall for free) and one for their look-ahead rows (an early warning relaxed
        would otherwise relax the last step's rows with it)."""
        if self.stage != "recovery":
            return 0
        return self.horizon * (2 if self.n_obstacles else 1) + (1 if self.n_obstacles else 0)

    @property
    def n_x(self) -> int:
        extra = (self.horizon if self.robust else 0) + self.n_sigma
        return 4 * self.horizon + 8 + extra

    @property
    def x_slices(self) -> dict[str, slice]:
        """Where ``U``, ``a``, ``s`` (and ``t``, ``sigma``) sit in the decision vector."""
        p = self.horizon
        out = {"U": slice(0, 4 * p), "a": slice(4 * p, 4 * p + 4), "s": slice(4 * p + 4, 4 * p + 8)}
        if self.robust:
            out["t"] = slice(4 * p + 8, 5 * p + 8)
        if self.stage == "recovery":
            out["sigma"] = slice(5 * p + 8, 5 * p + 8 + self.n_sigma)
        return out


def problem_shape(scenario: Scenario, n_others: int, *, stage: str = "nominal", n_obstacles: int = 0) -> ProblemShape:
    """The shape of ``scenario``'s local problem with ``n_others`` vehicle slots (and, robust,
    ``n_obstacles`` obstacle slots) at ``stage``; refuses a stage the formulation has not."""
    if stage not in STAGES or (stage == "recovery" and not scenario.robust):
        raise ValueError(f"stage {stage!r}: the {scenario.options.formulation} formulation has no such stage")
    collision = "robust" if scenario.robust else scenario.options.collision
    return ProblemShape(
        scenario.horizon,
        n_others,
        scenario.effort_reference,
        collision,
        stage,
        n_obstacles if scenario.robust else 0,
        scenario.flown,
    )


def parameter_slices(shape: ProblemShape) -> dict[str, slice]:
    """Where each parameter of :mod:`ndmpc.control.problem`'s tables sits in the parameter vector."""
    p_h, n = shape.horizon, shape.n_others
    names_sizes = [("d0", 4), ("d_des", 4), ("u_leader", 4 * p_h), ("u_applied", 4), ("u_prev_plan", 4 * (p_h - 1))]
    if shape.robust:
        slots = n + shape.n_obstacles
        names_sizes += [
            ("root_d0", 4),
            ("root_des", 4),
            ("u_root", 4 * p_h),
            ("root_on", 1),
            ("others_pos", 2 * (p_h + 1) * slots),
            ("others_r", p_h * slots),
            ("others_active", slots),
        ]
        if shape.n_obstacles:
            names_sizes.append(("obstacles_ext", 2 * shape.n_obstacles))
        if shape.flown:
            names_sizes += [("v_prev", 4), ("drift", 4)]
    else:
        names_sizes += [("others_d", 4 * n), ("others_active", n)]
        if shape.collision == "horizon":
            names_sizes.append(("others_u", 4 * p_h * n))
    slices: dict[str, slice] = {}
    offset = 0
    for name, size in names_sizes:
        slices[name] = slice(offset, offset + size)
        offset += size
    return slices


def braking(scenario: Scenario) -> tuple[float, float]:
    """``(du, lag)``: the rate limit a vehicle brakes at (its lower horizontal axis) [m per
    sample, per sample] and its loop's lag [samples], for the obstacles' look-ahead row
    (:func:`ndmpc.control.problem.obstacle_lookahead`)."""
    return float(min(scenario.du_max[:2])), scenario.brake_lag_samples


def step_change_m(scenario: Scenario) -> float:
    """The most a vehicle's horizontal step can be longer than its step before [m]: the rate
    limit's ``|Ts^2 a_max_xy|`` plus the turn of a step at top speed by the largest yaw step,
    ``|u_max_xy| u_max_psi``."""
    return float(scenario.rate_xy + scenario.speed_xy * scenario.u_max[3])


@dataclass
class ProblemLayout:
    """The parametric NLP of (25) less its expressions: shape, bounds, parameter layout.

    Attributes
    ----------
    scenario : the scenario the problem was built from (weights and limits are in its
        expressions, hence in ``digest``).
    shape : its :class:`ProblemShape`.
    lbx, ubx : (n_x,) bounds of the decision vector.
    lbg, ubg : (n_g,) bounds of the constraints.
    digest : the expressions' digest (:func:`ndmpc.control.problem.expressions_digest`), which
        names the compiled artefacts; never empty (one name for every such problem).
    """

    scenario: Scenario
    shape: ProblemShape
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    digest: str

    def __post_init__(self) -> None:
        if not isinstance(self.digest, str) or not self.digest:
            raise ValueError("a local problem without its expressions' digest names no compiled artefact")

    @functools.cached_property
    def slices(self) -> dict[str, slice]:
        """Each parameter's place (:func:`parameter_slices` of the shape)."""
        return parameter_slices(self.shape)

    @property
    def n_x(self) -> int:
        return int(self.lbx.shape[0])

    @property
    def n_g(self) -> int:
        return int(self.lbg.shape[0])

    @property
    def n_p(self) -> int:
        return max((sl.stop for sl in self.slices.values()), default=0)

    def pack(
        self,
        *,
        d0: np.ndarray,
        d_des: np.ndarray,
        u_leader: np.ndarray,
        u_applied: np.ndarray,
        u_prev_plan: np.ndarray,
        others_active: np.ndarray,
        others_d: np.ndarray | None = None,
        others_u: np.ndarray | None = None,
        others_pos: np.ndarray | None = None,
        others_r: np.ndarray | None = None,
        root: tuple[np.ndarray, np.ndarray, np.ndarray, float] | None = None,
        obstacles_ext: np.ndarray | None = None,
        v_prev: np.ndarray | None = None,
        drift: np.ndarray | None = None,
    ) -> np.ndarray:
        """Pack the information of sample k into the parameter vector (shapes as the tables of
        :mod:`ndmpc.control.problem`; ``root`` is ``(root_d0, root_des, u_root, root_on)``)."""
        given = {
            "others_d": others_d,
            "others_u": others_u,
            "others_pos": others_pos,
            "others_r": others_r,
            "obstacles_ext": obstacles_ext,
            "v_prev": v_prev,
            "drift": drift,
        }
        if root is not None:
            given.update(zip(("root_d0", "root_des", "u_root", "root_on"), root, strict=True))
        parts = {
            "d0": d0,
            "d_des": d_des,
            "u_leader": u_leader,
            "u_applied": u_applied,
            "u_prev_plan": u_prev_plan,
            "others_active": others_active,
            **given,
        }
        names = list(self.slices)
        missing = [n for n in names if parts.get(n) is None]
        if missing:
            raise ValueError(f"{self.shape.collision} collision needs {', '.join(missing)}")
        return np.concatenate([np.asarray(parts[n], dtype=float).ravel() for n in names])
