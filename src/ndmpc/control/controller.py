"""One agent's controller: from what it knows at sample k to the input it applies.

:class:`AgentController` is the whole per-agent decision logic, shared by the single-process
simulation and the agent process, so both compute bit-identical inputs from identical data.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.artefacts import problem_layout
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.control.estimator import LocalisationFilter
from ndmpc.control.last_resort import ObstacleRows, clearance, last_resort_plan
from ndmpc.control.layout import ProblemLayout, braking, step_change_m
from ndmpc.control.margins import PredictionTube
from ndmpc.control.obstacles import BLOCKED_SAMPLES, CLEAR_SAMPLES, ObstaclesAhead, ObstacleView, column_place
from ndmpc.control.policy import MODES, FaultPolicy, LeaderChoice
from ndmpc.control.robust import OthersAhead, others_ahead
from ndmpc.control.solver import LocalSolver, NlpSolver, SolveResult
from ndmpc.formation.information import Broadcast, predict_aged, predict_aged_many
from ndmpc.model import (
    clip_to_limits,
    displacement,
    fallback_plan,
    formation_update,
    rotate_body_to_earth,
)
from ndmpc.model.vehicle import VelocityLoop

SLACK_TOL = 1e-6  # a relaxation slack above this counts as active
SLACK_START = 1e-3  # the recovery solve starts this far inside its relaxed collision rows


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
    diagnostics : what the record and the wire keep of it (:class:`~ndmpc.control.diagnostics.Diagnostics`).
    q : (4,) the configuration it decided from and publishes [earth frame]: what it was told,
        or its filter's estimate (:attr:`~ndmpc.config.Scenario.localisation`: filtered).
    drift : (4,) flown (SPEC 11): how its motion over the sample differs from its command,
        ``u = plan[0] - drift`` (``plan`` is how it will move,
        :class:`~ndmpc.formation.information.Broadcast`); None with SPEC 1's model.
    """

    u: np.ndarray
    plan: np.ndarray
    cost: float
    status: str
    choice: LeaderChoice
    diagnostics: Diagnostics
    q: np.ndarray | None = None
    drift: np.ndarray | None = None


@dataclass(frozen=True)
class SolveOutcome:
    """What the solve sequence of one sample gave (:meth:`AgentController.decide`).

    Attributes
    ----------
    result : the solve whose iterate is used (the last one tried).
    rescued : a retry (Ipopt, or robust: the recovery problem) succeeded and kept every
        separation: a numerical failure of the first solve, mended.
    recovery : robust: the recovery problem succeeded only by giving up separation for now.
    """

    result: SolveResult
    rescued: bool = False
    recovery: bool = False


@dataclass(frozen=True)
class Motion:
    """What a flown agent (SPEC 11) knows of its own motion at sample k.

    Attributes
    ----------
    q : (4,) the configuration it plans from: what it was told, or its filter's estimate
        (:attr:`~ndmpc.config.Scenario.localisation`: filtered) [m, rad; earth frame].
    v_prev : (4,) the velocity flown over k-1, as its model of the loop has it [normalised; body frame].
    drift : (4,) the drift its filter estimates [m per sample; own frame at k, yaw 0].
    tube : (p,) how far the vehicle may be from its predicted path h = 1..p samples ahead [m]
        (:mod:`ndmpc.control.margins`).
    """

    q: np.ndarray
    v_prev: np.ndarray
    drift: np.ndarray
    tube: np.ndarray

    @property
    def velocity(self) -> np.ndarray:
        """(4,) how the vehicle moved over k-1: the velocity flown plus the drift [own frame]."""
        return self.v_prev + self.drift


@dataclass
class ControllerStats:
    solves: int = 0
    failures: int = 0
    fallbacks: int = 0
    solve_ms: list[float] = field(default_factory=list)
    rescues: int = 0
    clipped: int = 0
    relaxations: int = 0  # robust: (25d) relaxed
    recoveries: int = 0  # robust: separation restored by the recovery solve
    last_resorts: int = 0  # robust: every solve failed, the vehicle braked
    dropped: int = 0  # robust: collision-set members left out for want of slots, summed over samples
    unheard: int = 0  # robust: others left out as beyond hearing (silent since they left it), over samples
    obstacles_dropped: int = 0  # robust: obstacles in reach left out for want of slots, over samples
    detours: int = 0  # robust: samples flown after V0 on its path, the way to the place blocked
    statuses: dict[str, int] = field(default_factory=dict)
    modes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(MODES, 0))  # samples in each
    switches: int = 0  # changes of fault mode or of the vehicle followed

    def status(self, text: str) -> None:
        self.statuses[text] = self.statuses.get(text, 0) + 1


@dataclass(frozen=True)
class LocalProblems:
    """The problems one agent solves: the nominal one and, in the robust formulation, the
    recovery one (agents of one flight share them: one shape). Their layouts
    (:class:`~ndmpc.control.layout.ProblemLayout`) are all a controller needs; the expressions
    are built only where a solver must be generated."""

    nominal: ProblemLayout
    recovery: ProblemLayout | None = None


def build_problems(scenario: Scenario) -> LocalProblems:
    """The scenario's local problems (:func:`~ndmpc.control.problem.build_problem`, or their
    layouts from the cache: :func:`~ndmpc.control.artefacts.problem_layout`), with room for
    :attr:`~ndmpc.config.Scenario.problem_others` other vehicles and, after them,
    :attr:`~ndmpc.config.Scenario.problem_obstacles` obstacles."""
    n, m = scenario.problem_others, scenario.problem_obstacles
    recovery = problem_layout(scenario, n, stage="recovery", n_obstacles=m) if scenario.robust else None
    return LocalProblems(problem_layout(scenario, n, n_obstacles=m), recovery)


def prepare_solvers(scenario: Scenario) -> None:
    """Compile (or find in the cache) the solvers every agent of ``scenario`` loads, and write
    their problems' layouts (:mod:`ndmpc.control.artefacts`): after it, an agent process of
    the scenario builds no expressions and imports no CasADi (until an Ipopt rescue). Every
    agent of a scenario has one shape, so one controller's solvers are all of them."""
    AgentController(scenario, scenario.ids[0])


def make_solver(problem: ProblemLayout) -> LocalSolver:
    """The configured solver for ``problem``: the compiled fast path (``sqp`` with ``jit``), or
    CasADi's own."""
    cfg = problem.scenario.solver
    if cfg.method == "sqp" and cfg.jit:
        return CompiledSqp(problem, cfg.max_iter)
    return NlpSolver(problem, cfg.method, cfg.max_iter, jit=cfg.jit)


def auxiliary_warm_start(
    d0: np.ndarray,
    d_des: np.ndarray,
    plan: np.ndarray,
    u_leader: np.ndarray,
    d_contraction: float,
    s_max: float,
    frame: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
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
    canonical start they agree (``tests/test_compiled_sqp.py``).

    The error is the one the problem constrains: ``d - d~`` in the paper's formulation, the
    formation's frame (:func:`ndmpc.control.problem.formation_error`) in the robust one, given
    ``frame``. They part when the vehicle's heading is far from the formation's: a vehicle in its
    place but turned by pi sees ``|d - d~|`` of twice its offset's length, and a start with
    ``|a|`` that large (and ``s`` near 0) is a valley neither SQP nor Ipopt leaves within its
    iteration budget.

    Parameters
    ----------
    d0, d_des : (4,) displacement at k and its desired value [follower frame].
    plan, u_leader : (p, 4) the warm-start plan and the leader's inputs.
    frame : robust: ``(root_d0 (4,), root_des (4,), u_root (p, 4))``, V0's displacement at k,
        its composed offset and V0's inputs, which give the formation's frame at each step
        (:func:`ndmpc.control.problem.formation_angles`); None: the follower's frame.

    Returns
    -------
    a : (4,), s : (4,)
    """
    d = np.asarray(d0, dtype=float)
    d_des = np.asarray(d_des, dtype=float)
    root = None if frame is None else np.asarray(frame[0], dtype=float)
    need = np.empty(plan.shape[0])
    for h in range(plan.shape[0]):
        d = formation_update(d, plan[h], u_leader[h])
        err = d - d_des
        if frame is not None:
            root = formation_update(root, plan[h], frame[2][h])
            angle = frame[1][3] - root[3]
            c, s = math.cos(angle), math.sin(angle)
            err[:2] = (c * d[0] - s * d[1] - d_des[0], s * d[0] + c * d[1] - d_des[1])
        need[h] = np.linalg.norm(err[:3]) - d_contraction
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
    """The ND-MPC agent of vehicle ``vehicle_id``, in the scenario's formulation.

    Paper (SPEC 3): one solve, retried once with Ipopt where SQP fails, SPEC 3's fallback where
    both fail. Robust (SPEC 7): the nominal solve (collision hard over the horizon, (25d) relaxed
    by an exact penalty); where it fails, the recovery solve (collision relaxed too: restores
    separation as fast as the limits allow; it also rescues a nominal solve that failed
    numerically, when it keeps every separation), retried with Ipopt where SQP fails; where all
    fail, the last resort (:mod:`ndmpc.control.last_resort`). Every kind is counted.

    Parameters
    ----------
    scenario : the validated scenario.
    vehicle_id : this vehicle.
    problems : prebuilt problems (:func:`build_problems`; agents of one shape may share them).
    """

    def __init__(self, scenario: Scenario, vehicle_id: int, *, problems: LocalProblems | None = None) -> None:
        self.scenario = scenario
        self.id = vehicle_id
        self.robust = scenario.robust
        self.policy = FaultPolicy(scenario, vehicle_id)
        self.hold_age = scenario.fault_ages[1]
        self._last_choice: tuple[int, int] | None = None
        self.others = [v for v in scenario.ids if v != vehicle_id]
        self.horizon = scenario.horizon
        self.problems = problems or build_problems(scenario)
        self.problem = self.problems.nominal
        self.solver = make_solver(self.problem)
        cfg = scenario.solver
        self.recovery = make_solver(self.problems.recovery) if self.problems.recovery is not None else None
        # SQP is not globally robust on this problem (its iteration limit, where the optimum
        # sits on the kink of (25d)'s max(0, |e| - d)^2; how often: docs/DESIGN.md, Solvers):
        # a failed SQP solve is retried once with Ipopt from the same warm start before falling
        # back (robust: the recovery solve, which is always feasible, is the one retried); both
        # counted. It is built at its first use, which most flights never reach, unless a first
        # rescue's CasADi import would eat a tight deadline (``solver.preloads_rescue``).
        retried = self.problems.recovery if self.robust else self.problem
        self.rescue = (
            NlpSolver(retried, "ipopt", 200, jit=cfg.jit, lazy=not cfg.preloads_rescue) if cfg.method == "sqp" else None
        )
        self.u_max = scenario.u_max
        self.du_max = scenario.du_max
        self.plan = np.zeros((self.horizon, 4))  # u[k-1..k+p-2|k-1]; at rest before k = 0
        self._x = np.zeros(self.problem.shape.n_x)
        self._x[self.problem.shape.x_slices["s"]] = scenario.safety.s_max  # s: slowest contraction
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self.stats = ControllerStats()
        self.vehicle_slots = scenario.problem_others
        self.step_change_m = step_change_m(scenario)  # the obstacle rows' delta
        self.obstacle_view = ObstacleView(scenario, scenario.problem_obstacles) if scenario.problem_obstacles else None
        self._obstacle_senders = sorted(self.obstacle_view.moving) if self.obstacle_view else []
        # SPEC 11: predict what the vehicle flies (its loop, the drift its filter estimates) and
        # widen the margins by how far it may be from that (the tube); SPEC 1 without
        self.flown = scenario.flown
        self.loop = VelocityLoop(scenario.velocity_alpha) if self.flown else None
        self.filter = (
            LocalisationFilter(scenario.vehicle(vehicle_id).start, tuple(scenario.options.filter_gains), self.loop)
            if self.flown
            else None
        )
        self.tube = PredictionTube(scenario, self.loop) if self.flown else None
        self.margin = np.zeros(self.horizon)  # the tube of the last sample [m]
        self.detour = False  # in the column behind V0 (module docstring of ndmpc.control.obstacles)
        self._blocked_samples = self._clear_samples = 0
        self._column_m = column_place(scenario, vehicle_id) * scenario.detour_trail_m
        # own configuration by sample (the prior's stamp, -1: the start), to judge who left its hearing
        self._own_q: dict[int, np.ndarray] = {-1: np.asarray(scenario.vehicle(vehicle_id).start, dtype=float)}
        # _out_of_hearing's figures: silent for longer than this [samples], a vehicle at least
        # this far at its last stamp [m] is beyond the listen radius
        self._silent_after = scenario.worst_delay + 1
        self._hearing_bounded = math.isfinite(scenario.listen_radius_m)
        self._beyond_m = scenario.listen_radius_m - 2.0 * scenario.speed_xy
        self._obstacle_silence = scenario.obstacle_silence_samples
        self._obstacle_beyond_m = {
            s: scenario.listen_radius_m - scenario.speed_xy - m.speed
            for s, m in (self.obstacle_view.moving.items() if self.obstacle_view else ())
        }
        self._rank = {vid: n for n, vid in enumerate(self.others)}  # the others in the scenario's order
        self._held: set[int] = set()  # the others news has held (it never drops one)
        self._watched: set[int] = set()  # those of them not judged out of hearing (_heard)
        self._order: list[int] | None = []  # _watched in the scenario's order (None: to sort)
        self._scanned = False  # whether _heard has looked at every sender once

    def _heard(self, k: int, news: dict[int, Broadcast], arrived: Iterable[int] | None) -> list[Broadcast]:
        """The others' broadcasts in ``news`` not out of hearing at k (:meth:`_out_of_hearing`),
        in the scenario's order.

        Work bounded by the hearing, not the formation: a sender judged out of hearing leaves
        the watched set until a new broadcast of it arrives (``arrived``: the senders whose
        broadcast in ``news`` changed since the last call; the verdict on a broadcast never
        changes once given). ``arrived`` None, and at the first call (the priors): every sender
        in ``news`` is looked at."""
        fresh = k - self._silent_after  # stamped at least this: heard, no verdict needed
        scan = arrived is None or not self._scanned
        self._scanned = True
        for vid in news if scan else arrived:
            if vid in self._rank and vid not in self._watched:
                self._watched.add(vid)
                self._held.add(vid)
                self._order = None
        gone = [vid for vid in self._watched if news[vid].k < fresh and self._out_of_hearing(k, news[vid])]
        if gone:
            self._watched.difference_update(gone)
            self._order = None
        if self._order is None:
            self._order = sorted(self._watched, key=self._rank.__getitem__)
        return [news[vid] for vid in self._order]

    def _out_of_hearing(self, k: int, b: Broadcast) -> bool:
        """Whether vehicle ``b.vehicle``, silent since ``b``, fell silent because it is beyond
        this vehicle's hearing (SPEC 8: the listen radius R), and so cannot be near now.

        Without losses, a vehicle within R at a sample is heard within the worst delay; silent
        for more than the worst delay and a sample, it was beyond R at every sample since, and
        is now beyond R less what both close over the worst delay and a sample: beyond the
        collision reach (the radius's definition). It can have been beyond R by the sample
        after ``b`` only if it was within two samples' travel of R's edge at ``b``'s stamp
        (from this vehicle's own configuration then); otherwise its silence is a loss, and
        what is known of it stands. Without this, the last known place of a vehicle no longer
        heard (or its start, never heard) stays an obstacle the formation runs into."""
        if k - b.k <= self._silent_after or not self._hearing_bounded:
            return False
        own = self._own_q.get(b.k)
        return own is not None and float(np.hypot(*(own[:2] - b.q[:2]))) >= self._beyond_m

    def _obstacle_gone(self, k: int, b: Broadcast, hearing: bool) -> bool:
        """Whether moving obstacle ``b.vehicle``, silent since ``b``, is beyond this vehicle's
        hearing: as a vehicle's silence (:meth:`_out_of_hearing`), its two samples' travel its
        own top speed and this vehicle's; or, while this vehicle hears its leader or anyone
        (``hearing``: its own links deliver), silent for longer than a loss explains
        (:attr:`ndmpc.config.Scenario.obstacle_silence_samples`: an obstacle never falls silent
        on its own). Without the second, an obstacle last heard
        deeper inside the radius before a loss stayed with a deviation bound growing without end,
        and the vehicle fled it at top speed (a crossers world over a 10 % lossy network: 300 m
        from its place)."""
        silent = k - b.k
        if silent <= self._silent_after or not self._hearing_bounded:
            return False
        own = self._own_q.get(b.k)
        if own is not None and float(np.hypot(*(own[:2] - b.q[:2]))) >= self._obstacle_beyond_m[b.vehicle]:
            return True
        return hearing and silent > self._obstacle_silence

    def parameters(
        self,
        k: int,
        q_own: np.ndarray,
        u_applied: np.ndarray,
        news: dict[int, Broadcast],
        choice: LeaderChoice,
        arrived: Iterable[int] | None = None,
        motion: Motion | None = None,
    ) -> tuple[np.ndarray, OthersAhead | None]:
        """The NLP parameters of sample k from this agent's information, and (robust) the view
        of the others they were built from.

        Parameters
        ----------
        q_own : (4,) own configuration at k, measured without delay [earth frame].
        u_applied : (4,) the input actually applied at k-1.
        news : the freshest broadcast of each vehicle this agent listens to (its leader and
            ancestors must be there; a missing other vehicle drops its collision constraint).
        choice : the vehicle to follow and at which displacement (:class:`~ndmpc.control.policy.FaultPolicy`).
        arrived : the senders whose broadcast in ``news`` changed since the last sample (None:
            any may have: every sender is looked at).
        motion : flown (SPEC 11): the loop's state, the drift and the tube of sample k.
        """
        p = self.horizon
        q_lead, u_lead = predict_aged(news[choice.leader], k, p, self.hold_age)
        common = dict(
            d0=displacement(q_lead, q_own),
            d_des=choice.d_des,
            u_leader=u_lead,
            u_applied=u_applied,
            u_prev_plan=self.plan[1:],
        )
        if self.robust:
            self._own_q[k] = q_own.copy()
            known = self._heard(k, news, arrived)
            self.stats.unheard += len(self._held) - len(known)
            ahead = others_ahead(
                self.scenario,
                self.vehicle_slots,
                k,
                q_own,
                known,
                self.hold_age,
                own_velocity=u_applied[:2] if motion is None else motion.velocity[:2],
            )
            root = self._root(k, q_own, news, choice)
            if self.obstacle_view is not None:
                # the own links deliver (its leader's news, or anyone's, is fresh): a silence is the sender's
                hearing = choice.age <= self._silent_after or any(k - b.k <= self._silent_after for b in known)
                senders = [s for s in self._obstacle_senders if s in news]
                heard = [news[s] for s in senders if not self._obstacle_gone(k, news[s], hearing)]
                obstacles = self.obstacle_view.ahead(k, q_own, heard, self.hold_age)
                self.stats.obstacles_dropped += obstacles.dropped
                ahead = ahead.with_obstacles(obstacles)
                root = self._detour(common, root, obstacles)
            if motion is not None:  # every row tightened by the tube (SPEC 11)
                ahead = replace(ahead, radius=ahead.radius + motion.tube[None, :])
                common.update(v_prev=motion.v_prev, drift=motion.drift)
            return self.problem.pack(
                **common,
                others_pos=ahead.pos,
                others_r=ahead.radius,
                others_active=ahead.active,
                root=root,
                obstacles_ext=ahead.ext[self.vehicle_slots :] if ahead.ext is not None else None,
            ), ahead
        others_d = np.zeros((len(self.others), 4))
        others_u = np.zeros((len(self.others), p, 4))
        active = np.zeros(len(self.others))
        known = [(n, news[vid]) for n, vid in enumerate(self.others) if vid in news]
        if known:
            slots = [n for n, _ in known]
            q_l, others_u[slots] = predict_aged_many([m for _, m in known], k, p, self.hold_age)
            others_d[slots] = displacement(q_l, q_own)
            active[slots] = 1.0
        return self.problem.pack(**common, others_d=others_d, others_active=active, others_u=others_u), None

    def _root(
        self, k: int, q_own: np.ndarray, news: dict[int, Broadcast], choice: LeaderChoice
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The robust cost's term against V0 (``root_*`` parameters): V0's predicted displacement
        and inputs, the composed offset, and whether the term is on (not when V0 is the vehicle
        followed: that term is the leader's already)."""
        q_root, u_root = predict_aged(news[VIRTUAL_LEADER_ID], k, self.horizon, self.hold_age)
        on = 0.0 if choice.leader == VIRTUAL_LEADER_ID else 1.0
        return displacement(q_root, q_own), self.policy.root_offset, u_root, on

    def _detour(
        self,
        common: dict[str, np.ndarray],
        root: tuple[np.ndarray, np.ndarray, np.ndarray, float],
        obstacles: ObstaclesAhead,
    ) -> tuple[np.ndarray, ...]:
        """The detour rule (:mod:`ndmpc.control.obstacles`) applied to sample k's parameters:
        ``common`` (``d0``, ``d_des``, ``u_leader``) and ``root`` as they are for the place, or,
        once the straight way to the place has been blocked for
        :data:`~ndmpc.control.obstacles.BLOCKED_SAMPLES` samples (and until it has been clear for
        :data:`~ndmpc.control.obstacles.CLEAR_SAMPLES`), V0 followed on its path, at this
        vehicle's place in the column behind it or, when that is farther ahead, ``detour_trail_m``
        ahead of the vehicle (a target far ahead pulls it against the obstacle more than along
        it), the root term off.

        The place, in the own frame at k: the leader's predicted position ``d0`` less the
        desired displacement turned from the formation's frame (``formation_error`` is zero
        there)."""
        if not self.scenario.options.detour:
            return root
        angle = root[1][3] - root[0][3]  # own heading less the formation's (formation_angles)
        place = common["d0"][:2] - rotate_body_to_earth(-angle, common["d_des"])[:2]
        # leaving the column asks for a way clear by a collision radius more (hysteresis)
        if obstacles.blocks(place, self.scenario.collision_radius_m if self.detour else 0.0):
            self._blocked_samples += 1
            self._clear_samples = 0
            self.detour = self.detour or self._blocked_samples >= BLOCKED_SAMPLES
        else:
            self._blocked_samples = 0
            self._clear_samples += 1
            self.detour = self.detour and self._clear_samples < CLEAR_SAMPLES
        if not self.detour:
            return root
        self.stats.detours += 1
        root_d0, root_des, u_root, _ = root
        # V0 in the formation's frame: how far ahead of this vehicle along its path (x)
        along = rotate_body_to_earth(angle, root_d0)[0]
        behind = max(self._column_m, along - self.scenario.detour_trail_m)
        common["d0"], common["u_leader"] = root_d0, u_root
        common["d_des"] = np.array([behind, 0.0, root_des[2], root_des[3]])
        return root_d0, root_des, u_root, 0.0

    def decide(
        self,
        k: int,
        q_own: np.ndarray,
        u_applied: np.ndarray,
        news: dict[int, Broadcast],
        arrived: Iterable[int] | None = None,
    ) -> Decision:
        """Solve the local problem(s) of sample k and return the input to apply (never raises on
        a failed solve: it falls back, and counts it). ``news`` and ``arrived`` as
        :meth:`parameters` takes them."""
        u_applied = np.asarray(u_applied, dtype=float)
        q_own = np.asarray(q_own, dtype=float)
        motion = self._observe(k, q_own, u_applied) if self.flown else None
        if motion is not None:
            q_own = motion.q
        choice = self._choose(k, news)
        params, ahead = self.parameters(k, q_own, u_applied, news, choice, arrived, motion)
        x0 = self._warm_start(params, choice, motion)
        t0 = time.perf_counter()
        outcome = self._solve_robust(params, x0, ahead, motion) if self.robust else self._solve(params, x0)
        res, rescued, recovery = outcome.result, outcome.rescued, outcome.recovery
        solve_ms = (time.perf_counter() - t0) * 1e3
        self.stats.solves += 1
        self.stats.solve_ms.append(solve_ms)
        relaxed = False
        if res.success:
            # the recovery problem's multipliers do not fit the nominal one's (Ipopt's do: kept)
            plan = self._accept(res, u_applied, warm=not (self.robust and (rescued or recovery)))
            relaxed = self.robust and float(np.max(res.x[self.problem.shape.x_slices["t"]])) > SLACK_TOL
        elif self.robust:
            plan = self._last_resort(u_applied, ahead, motion)
        else:
            plan = self._fall_back(u_applied)
        self.plan = plan
        self.stats.relaxations += int(relaxed)
        self.stats.recoveries += int(recovery)
        diag = Diagnostics(
            solve_ms=solve_ms,
            success=res.success,
            rescued=rescued,
            fallback=not res.success,
            relaxed=relaxed,
            recovery=recovery,
            last_resort=self.robust and not res.success,
            neighbours=ahead.neighbours if ahead else 0,
            obstacles=ahead.obstacles if ahead else 0,
            detour=self.detour,
            dropped=ahead.dropped if ahead else 0,
            obstacles_dropped=ahead.obstacles_dropped if ahead else 0,
            margin_m=float(motion.tube[-1]) if motion is not None else 0.0,
            iterations=res.iterations,
            mode=choice.mode,
            followed=choice.leader,
            leader_age=choice.age,
        )
        if ahead is not None:
            self.stats.dropped += ahead.dropped
        if motion is None:
            return Decision(plan[0].copy(), plan, res.f, res.status, choice, diag, q_own)
        # it publishes how it will move (SPEC 4, 11); the plant applies plan[0] - drift, its command
        moves = self._motion(plan, motion)
        return Decision(plan[0].copy(), moves, res.f, res.status, choice, diag, q_own, moves[0] - plan[0])

    def _observe(self, k: int, told: np.ndarray, u_applied: np.ndarray) -> Motion:
        """A flown agent's sample k (SPEC 11): its filter and its tube take in what it is told
        ``told`` (4,) [earth frame] and the command applied over k-1 ``u_applied`` (4,); returns
        the loop's state, the drift in the own frame and the tube the plan of k uses."""
        self.filter.update(told, u_applied)
        self.tube.observe(k, told, u_applied)
        start = self.filter.q.copy() if self.scenario.localisation == "filtered" else told.copy()
        self.tube.start(k, start, self.filter.v, self.filter.drift)
        added = float(np.hypot(*self.filter.drift[:2]) + np.hypot(*(self.filter.v - u_applied)[:2]))
        self.margin = self.tube.margins(added)
        return Motion(start, self.filter.v.copy(), self.filter.drift_body(start[3]), self.margin.copy())

    def _motion(self, plan: np.ndarray, motion: Motion | None) -> np.ndarray:
        """(p, 4) how the vehicle moves for the commands ``plan`` (p, 4): the commands themselves
        (SPEC 1), or what it flies for them (SPEC 11, :meth:`~ndmpc.model.vehicle.VelocityLoop.motion`)."""
        return plan if motion is None else self.loop.motion(plan, motion.v_prev, motion.drift)

    def _choose(self, k: int, news: dict[int, Broadcast]) -> LeaderChoice:
        """The fault policy's choice of sample k, counted (mode, and switches of mode or leader)."""
        choice = self.policy.choose(k, news)
        self.stats.modes[MODES[choice.mode]] += 1
        if self._last_choice is not None and self._last_choice != (choice.mode, choice.leader):
            self.stats.switches += 1
        self._last_choice = (choice.mode, choice.leader)
        return choice

    def _warm_start(self, params: np.ndarray, choice: LeaderChoice, motion: Motion | None = None) -> np.ndarray:
        """The previous solution shifted by one sample, with (a, s) re-initialised for it (and
        the robust slack t at zero); flown, (a, s) fit the motion the shifted commands give."""
        p = self.horizon
        xs = self.problem.shape.x_slices
        x0 = self._x.copy()
        plan0 = x0[xs["U"]].reshape(p, 4)
        plan0 = np.vstack([plan0[1:], plan0[-1:]])
        x0[xs["U"]] = plan0.ravel()
        sl = self.problem.slices
        x0[xs["a"]], x0[xs["s"]] = auxiliary_warm_start(
            params[sl["d0"]],
            choice.d_des,
            self._motion(plan0, motion),
            params[sl["u_leader"]].reshape(p, 4),
            self.scenario.safety.d_contraction_m,
            self.scenario.safety.s_max,
            frame=(params[sl["root_d0"]], params[sl["root_des"]], params[sl["u_root"]].reshape(p, 4))
            if self.robust
            else None,
        )
        if "t" in xs:
            x0[xs["t"]] = 0.0
        return x0

    def _solve(self, params: np.ndarray, x0: np.ndarray) -> SolveOutcome:
        """The paper's solve, and the Ipopt retry where the SQP solve failed (statuses counted
        by text)."""
        res = self.solver.solve(params, x0, self._lam_x, self._lam_g)
        self.stats.status(res.status)
        if res.success or self.rescue is None:
            return SolveOutcome(res)
        res = self.rescue.solve(params, x0)
        self.stats.rescues += int(res.success)
        self.stats.status(f"rescue:{res.status}")
        return SolveOutcome(res, rescued=res.success)

    def _solve_robust(
        self, params: np.ndarray, x0: np.ndarray, ahead: OthersAhead, motion: Motion | None = None
    ) -> SolveOutcome:
        """The robust sequence (class docstring)."""
        res = self.solver.solve(params, x0, self._lam_x, self._lam_g)
        self.stats.status(res.status)
        if res.success:
            return SolveOutcome(res)
        p = self.horizon
        # the recovery problem's start: the nominal start, sigma just large enough for it
        groups = [slice(0, self.vehicle_slots)]  # the recovery's slacks: vehicles', then obstacles'
        if self.problems.recovery.shape.n_obstacles:
            groups.append(slice(self.vehicle_slots, None))
        sigma0 = []
        moves = self._motion(x0[: 4 * p].reshape(p, 4), motion)
        lookahead = self.scenario.options.lookahead_samples
        for n, group in enumerate(groups):
            active = np.zeros_like(ahead.active)
            active[group] = ahead.active[group]
            rows = self._obstacle_rows(ahead)
            gap = clearance(moves, ahead.pos, ahead.radius, active, 0 if n else lookahead, rows)
            if n:  # the obstacles' look-ahead has a slack of its own, after their steps'
                ahead_gap = clearance(moves, ahead.pos, ahead.radius, active, lookahead, rows)[-1:]
                gap = np.concatenate([gap, ahead_gap if lookahead else np.full(1, np.inf)])
            sigma0.append(np.where(np.isfinite(gap), np.maximum(0.0, -gap), 0.0) + SLACK_START)
        xr = np.concatenate([x0, *sigma0])
        res = self.recovery.solve(params, xr)
        self.stats.status(f"recovery:{res.status}")
        ipopt = False
        if not res.success and self.rescue is not None:
            res = self.rescue.solve(params, xr)
            ipopt = res.success
            self.stats.status(f"rescue:{res.status}")
        if not res.success:
            return SolveOutcome(res)
        self.stats.rescues += int(ipopt)
        recovery = float(np.max(res.x[self.problems.recovery.shape.x_slices["sigma"]])) > SLACK_TOL
        return SolveOutcome(res, rescued=not recovery, recovery=recovery)

    def _accept(self, res: SolveResult, u_applied: np.ndarray, *, warm: bool = True) -> np.ndarray:
        """A successful solve's plan, clipped to the limits, kept as the next warm start (its
        multipliers too when ``warm``: they belong to the nominal problem).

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
        self._x = res.x[: self.problem.shape.n_x].copy()
        self._lam_x, self._lam_g = (res.lam_x, res.lam_g) if warm else (None, None)
        return plan

    def _fall_back(self, u_applied: np.ndarray) -> np.ndarray:
        """SPEC 3's fallback after a failed solve (:func:`ndmpc.model.fallback_plan`), counted."""
        self.stats.failures += 1
        self.stats.fallbacks += 1
        return self._replan(fallback_plan(self.plan, u_applied, self.u_max, self.du_max))

    def _last_resort(self, u_applied: np.ndarray, ahead: OthersAhead, motion: Motion | None = None) -> np.ndarray:
        """The robust last resort (:func:`~ndmpc.control.last_resort.last_resort_plan`), counted;
        flown, each braking plan scored by what the vehicle flies for it."""
        self.stats.failures += 1
        self.stats.fallbacks += 1
        self.stats.last_resorts += 1
        name, plan = last_resort_plan(
            self.plan,
            u_applied,
            self.u_max,
            self.du_max,
            ahead.pos,
            ahead.radius,
            ahead.active,
            self.scenario.options.lookahead_samples,
            self._obstacle_rows(ahead),
            motion=None if motion is None else (lambda plan: self._motion(plan, motion)),
        )
        self.stats.status(f"last_resort:{name}")
        return self._replan(plan)

    def _obstacle_rows(self, ahead: OthersAhead) -> ObstacleRows | None:
        """How ``ahead``'s obstacle slots are scored in numpy, as the problem's rows form them."""
        if ahead.ext is None:
            return None
        return ObstacleRows(ahead.ext, self.vehicle_slots, self.step_change_m, braking(self.scenario))

    def _replan(self, plan: np.ndarray) -> np.ndarray:
        """A plan no solve produced becomes the next warm start; the multipliers of a failed
        solve mislead, so they are dropped."""
        p = self.horizon
        self._x = np.concatenate([plan.ravel(), self._x[4 * p :]])
        self._lam_x = self._lam_g = None
        return plan
