"""One agent's controller: from what it knows at sample k to the input it applies.

:class:`AgentController` is the whole per-agent decision logic, shared by the single-process
simulation and the agent process, so both compute bit-identical inputs from identical data.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.control.policy import MODES, FaultPolicy, LeaderChoice
from ndmpc.control.problem import LocalProblem, build_problem
from ndmpc.control.solver import LocalSolver, NlpSolver, SolveResult
from ndmpc.formation.information import Broadcast, predict_aged, predict_aged_many
from ndmpc.model import clip_to_limits, displacement, fallback_plan, formation_update


@dataclass(frozen=True)
class Decision:
    """The outcome of sample k for one agent.

    Attributes
    ----------
    u : (4,) input to apply over sample k [normalised; body frame].
    plan : (p, 4) the plan it publishes, ``plan[0] == u``.
    cost : objective value of the returned iterate.
    status : the solver's status text.
    choice : whom the agent followed and in which fault mode (:mod:`ndmpc.control.policy`).
    diagnostics : what the record and the wire keep of it (:class:`Diagnostics`).
    """

    u: np.ndarray
    plan: np.ndarray
    cost: float
    status: str
    choice: LeaderChoice
    diagnostics: Diagnostics


@dataclass
class ControllerStats:
    solves: int = 0
    failures: int = 0
    fallbacks: int = 0
    solve_ms: list[float] = field(default_factory=list)
    rescues: int = 0
    clipped: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    modes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MODES, 0))  # samples in each
    switches: int = 0  # changes of fault mode or of the vehicle followed


def auxiliary_warm_start(
    d0: np.ndarray,
    d_des: np.ndarray,
    plan: np.ndarray,
    u_leader: np.ndarray,
    d_contraction: float,
    s_max: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A feasible, near-optimal start for the auxiliary vector ``a`` and the diagonal ``s``.

    For a fixed plan, (25b)-(25d) with one geometric sequence reduce to: minimise
    ``|a|^2 sum_h s^(2h)`` subject to ``s^h |a| >= r_h = |e_xyz[h+1]| - d_contraction``.
    Solving that on a grid of ``s`` gives a start that meets the contraction constraint.
    Without it, the solver meets two traps: the constraint's gradient in ``a`` vanishes at
    ``a = 0``, and a previous optimum with ``s -> 0`` would need an enormous ``a``.

    The start is canonical: the whole of ``a`` in its first component, the other components
    zero with ``s`` at the regularisation's centre ``s_max / 2``. Only ``|S^h a|`` enters the
    problem, so this is the same start as spreading ``a`` evenly (what this function did
    before), less the regularisation of three idle components. A spread start is a saddle of
    the regularised problem that SQP keeps (its iterates stay symmetric) and Ipopt leaves, so
    the two solvers reached costs 1e-6 to 1e-3 apart on 1 % of the paper's problems; from the
    canonical start they agree (``tests/test_fast_path.py``).

    Parameters
    ----------
    d0, d_des : (4,) displacement at k and its desired value [follower frame].
    plan, u_leader : (p, 4) the warm-start plan and the leader's inputs.

    Returns
    -------
    a : (4,), s : (4,)
    """
    d = np.asarray(d0, dtype=float)
    need = np.empty(plan.shape[0])
    for h in range(plan.shape[0]):
        d = formation_update(d, plan[h], u_leader[h])
        need[h] = np.linalg.norm((d - d_des)[:3]) - d_contraction
    floor = 1e-3  # keep |a| off zero, where the constraint's gradient in a vanishes
    a, s = np.zeros(4), np.full(4, 0.5 * s_max)
    if np.all(need <= 0):
        a[0] = floor
        return a, s
    grid = np.linspace(0.05, 1.0, 20) * s_max
    powers = grid[:, None] ** np.arange(plan.shape[0])[None, :]  # (grid, p)
    norm_a = np.max(np.maximum(need, 0)[None, :] / powers, axis=1) * 1.01 + floor
    best = int(np.argmin(norm_a**2 * np.sum(powers**2, axis=1)))
    a[0], s[0] = norm_a[best], grid[best]
    return a, s


class AgentController:
    """The ND-MPC agent of vehicle ``vehicle_id``.

    Parameters
    ----------
    scenario : the validated scenario.
    vehicle_id : this vehicle.
    problem : a prebuilt :class:`LocalProblem` (agents of one shape may share it).
    """

    def __init__(self, scenario: Scenario, vehicle_id: int, *, problem: LocalProblem | None = None) -> None:
        self.scenario = scenario
        self.id = vehicle_id
        self.policy = FaultPolicy(scenario, vehicle_id)
        self.hold_age = scenario.fault_ages[1]
        self._last_choice: tuple[int, int] | None = None
        self.others = [v for v in scenario.ids if v != vehicle_id]
        self.horizon = scenario.horizon
        self.problem = problem or build_problem(scenario, len(self.others))
        cfg = scenario.solver
        if cfg.method == "sqp" and cfg.jit:  # the fast path: the whole solver compiled
            self.solver: LocalSolver = CompiledSqp(self.problem, cfg.max_iter)
        else:
            self.solver = NlpSolver(self.problem, cfg.method, cfg.max_iter, jit=cfg.jit)
        # SQP is not globally robust on this problem: the fast path fails on 2 of the paper
        # flight's 1750 problems (its iteration limit, where the optimum sits on the kink of
        # (25d)'s max(0, |e| - d)^2), 4 of tree7's 2100, 15 of faults.yaml's. A failed SQP solve
        # is retried once with Ipopt from the same warm start before falling back; both counted.
        self.rescue = NlpSolver(self.problem, "ipopt", 200, jit=cfg.jit) if cfg.method == "sqp" else None
        self.u_max = scenario.u_max
        self.du_max = scenario.du_max
        self.plan = np.zeros((self.horizon, 4))  # u[k-1..k+p-2|k-1]; at rest before k = 0
        self._x = np.zeros(self.problem.shape.n_x)
        self._x[4 * self.horizon + 4 :] = scenario.safety.s_max  # s: slowest contraction
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self.stats = ControllerStats()

    def parameters(
        self, k: int, q_own: np.ndarray, u_applied: np.ndarray, news: dict[int, Broadcast], choice: LeaderChoice
    ) -> np.ndarray:
        """The NLP parameters of sample k from this agent's information.

        Parameters
        ----------
        q_own : (4,) own configuration at k, measured without delay [earth frame].
        u_applied : (4,) the input actually applied at k-1.
        news : the freshest broadcast of each vehicle this agent listens to (its leader and
            ancestors must be there; a missing other vehicle drops its collision constraint).
        choice : the vehicle to follow and at which displacement (:class:`FaultPolicy`).
        """
        p = self.horizon
        q_lead, u_lead = predict_aged(news[choice.leader], k, p, self.hold_age)
        others_d = np.zeros((len(self.others), 4))
        others_u = np.zeros((len(self.others), p, 4))
        active = np.zeros(len(self.others))
        known = [(n, news[vid]) for n, vid in enumerate(self.others) if vid in news]
        if known:
            slots = [n for n, _ in known]
            q_l, others_u[slots] = predict_aged_many([m for _, m in known], k, p, self.hold_age)
            others_d[slots] = displacement(q_l, q_own)
            active[slots] = 1.0
        return self.problem.pack(
            d0=displacement(q_lead, q_own),
            d_des=choice.d_des,
            u_leader=u_lead,
            u_applied=u_applied,
            u_prev_plan=self.plan[1:],
            others_d=others_d,
            others_active=active,
            others_u=others_u,
        )

    def decide(self, k: int, q_own: np.ndarray, u_applied: np.ndarray, news: dict[int, Broadcast]) -> Decision:
        """Solve the local problem of sample k and return the input to apply (never raises on
        a failed solve: it falls back to the previous plan, and counts it)."""
        u_applied = np.asarray(u_applied, dtype=float)
        choice = self._choose(k, news)
        params = self.parameters(k, np.asarray(q_own, dtype=float), u_applied, news, choice)
        x0 = self._warm_start(params, choice)
        t0 = time.perf_counter()
        res, rescued = self._solve(params, x0)
        solve_ms = (time.perf_counter() - t0) * 1e3
        self.stats.solves += 1
        self.stats.solve_ms.append(solve_ms)
        plan = self._accept(res, u_applied) if res.success else self._fall_back(u_applied)
        self.plan = plan
        diag = Diagnostics(solve_ms=solve_ms, success=res.success, rescued=rescued, fallback=not res.success,
                           iterations=res.iterations, mode=choice.mode, followed=choice.leader, leader_age=choice.age)
        return Decision(plan[0].copy(), plan, res.f, res.status, choice, diag)

    def _choose(self, k: int, news: dict[int, Broadcast]) -> LeaderChoice:
        """The fault policy's choice of sample k, counted (mode, and switches of mode or leader)."""
        choice = self.policy.choose(k, news)
        self.stats.modes[MODES[choice.mode]] += 1
        if self._last_choice is not None and self._last_choice != (choice.mode, choice.leader):
            self.stats.switches += 1
        self._last_choice = (choice.mode, choice.leader)
        return choice

    def _warm_start(self, params: np.ndarray, choice: LeaderChoice) -> np.ndarray:
        """The previous solution shifted by one sample, with (a, s) re-initialised for it."""
        p = self.horizon
        x0 = self._x.copy()
        plan0 = x0[: 4 * p].reshape(p, 4)
        plan0 = np.vstack([plan0[1:], plan0[-1:]])
        x0[: 4 * p] = plan0.ravel()
        sl = self.problem.slices
        x0[4 * p : 4 * p + 4], x0[4 * p + 4 :] = auxiliary_warm_start(
            params[sl["d0"]],
            choice.d_des,
            plan0,
            params[sl["u_leader"]].reshape(p, 4),
            self.scenario.safety.d_contraction_m,
            self.scenario.safety.s_max,
        )
        return x0

    def _solve(self, params: np.ndarray, x0: np.ndarray) -> tuple[SolveResult, bool]:
        """The solve, and the Ipopt retry where the SQP solve failed; returns the result and
        whether the retry rescued it (statuses counted by text)."""
        res = self.solver.solve(params, x0, self._lam_x, self._lam_g)
        self.stats.statuses[res.status] = self.stats.statuses.get(res.status, 0) + 1
        if res.success or self.rescue is None:
            return res, False
        res = self.rescue.solve(params, x0)
        self.stats.rescues += int(res.success)
        key = f"rescue:{res.status}"
        self.stats.statuses[key] = self.stats.statuses.get(key, 0) + 1
        return res, res.success

    def _accept(self, res: SolveResult, u_applied: np.ndarray) -> np.ndarray:
        """A successful solve's plan, clipped to the limits, kept as the next warm start.

        Numerical clean-up: a successful SQP solve meets the limits to 1e-9 (its primal test), an
        Ipopt retry to its own tolerance; clipping makes the applied inputs exact, and a clip
        larger than 1e-9 is counted (``stats.clipped``).
        """
        p = self.horizon
        plan = res.x[: 4 * p].reshape(p, 4).copy()
        prev = u_applied
        raw = plan.copy()
        for h in range(p):
            prev = plan[h] = clip_to_limits(plan[h], prev, self.u_max, self.du_max)
        self.stats.clipped += int(np.max(np.abs(plan - raw)) > 1e-9)
        self._x, self._lam_x, self._lam_g = res.x, res.lam_x, res.lam_g
        return plan

    def _fall_back(self, u_applied: np.ndarray) -> np.ndarray:
        """SPEC 3's fallback after a failed solve (:func:`ndmpc.model.fallback_plan`), counted."""
        p = self.horizon
        self.stats.failures += 1
        self.stats.fallbacks += 1
        plan = fallback_plan(self.plan, u_applied, self.u_max, self.du_max)
        self._x = np.concatenate([plan.ravel(), self._x[4 * p :]])
        self._lam_x = self._lam_g = None  # the multipliers of a failed solve mislead
        return plan
