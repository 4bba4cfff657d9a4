"""The validated scenario: one YAML file carries the whole case study.

Everything a flight depends on lives here, so that a run is a function of its config and seed.
Loading refuses, with a message naming the key and the problem: unknown or missing keys, wrong
types, a leader cycle, a missing leader, a duplicate id, and starting positions that violate the
collision radius of (21)-(22).

Units: the file gives limits in physical units (m/s, m/s^2, rad/s, rad/s^2) and the sample time
in seconds. The solver works in normalised units (SPEC section 1); the properties
:attr:`Scenario.u_max` and :attr:`Scenario.du_max` do the conversion in one place.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import numpy as np
import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from ndmpc.errors import UserError
from ndmpc.geometry import distance_to_segment

# Every number of a scenario is finite, and no integer is a boolean (strict, below); a
# coordinate (a start, an offset) is within a thousand kilometres, an id within a million, a
# horizon within MAX_HORIZON: a config past these is a typo or an attack, not a flight.
MAX_COORDINATE_M = 1e6
MAX_ID = 1_000_000
MAX_HORIZON = 20
MAX_STEPS = 1_000_000
Coordinate = Annotated[float, Field(ge=-MAX_COORDINATE_M, le=MAX_COORDINATE_M)]
Vec2 = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
Vec4 = Annotated[list[Coordinate], Field(min_length=4, max_length=4)]
MAX_OBSTACLES = 10_000
MAX_OBSTACLE_RADIUS_M = 1e4
#: moving obstacle j of the scenario (its index among the moving ones) sends its measured state
#: as sender ``OBSTACLE_ID_BASE + j``: above every vehicle id, so networks and wire keys carry it
OBSTACLE_ID_BASE = 2_000_000
VehicleId = Annotated[int, Field(ge=1, le=MAX_ID)]
VIRTUAL_LEADER_ID = 0
#: how unlikely a run of losses may be that an agent still takes for a loss, not a silence
#: (:attr:`Scenario.obstacle_silence_samples`)
LOSS_RUN_PROBABILITY = 1e-6


class ConfigError(UserError, ValueError):
    """A scenario file that cannot be flown; the message names the key and the problem."""


class _Strict(BaseModel):
    # strict: an integer field takes no boolean or float, a float no boolean (an int is fine);
    # allow_inf_nan: False refuses NaN and infinities everywhere
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True, strict=True, allow_inf_nan=False)

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Self:
        """pydantic's copy, without the derived figures cached on this instance
        (``functools.cached_property``: a frozen model computes each once, and pydantic's copy
        would carry them over to a copy whose ``update`` changes what they derive from)."""
        copied = super().model_copy(update=update, deep=deep)
        for name in _cached_names(type(copied)):
            copied.__dict__.pop(name, None)
        return copied


@functools.cache
def _cached_names(cls: type) -> tuple[str, ...]:
    """The ``functools.cached_property`` attributes of a class and its bases."""
    return tuple(n for klass in cls.__mro__ for n, v in vars(klass).items() if isinstance(v, functools.cached_property))


class Limits(_Strict):
    """Physical limits, the same for every vehicle (10)-(13)."""

    v_max: Vec4 = Field(description="|vx|, |vy|, |vz| [m/s], |wr| [rad/s]")
    a_max: Vec4 = Field(description="rate limits [m/s^2, m/s^2, m/s^2, rad/s^2]")

    @model_validator(mode="after")
    def _positive(self) -> Limits:
        for name in ("v_max", "a_max"):
            if any(v <= 0 for v in getattr(self, name)):
                raise ValueError(f"{name}: every component must be > 0")
        return self


class Weights(_Strict):
    """Cost weights of (24)."""

    rho: Vec4 = Field(description="rho_x, rho_y, rho_z, rho_psi")
    nu: float = Field(ge=0)
    mu: float = Field(ge=0)
    sigma: float = Field(ge=0)
    lambda_: float = Field(alias="lambda", ge=0)


class Safety(_Strict):
    d_safe_m: float = Field(gt=0, description="collision distance of (21)")
    d_contraction_m: float = Field(ge=0, description="slack of the contraction constraint (25d)")
    s_max: float = Field(0.99, ge=0, lt=1, description="upper bound of the eigenvalues of S (25c)")


Probability = Annotated[float, Field(ge=0, le=1)]


class LinkFaults(_Strict):
    """How one directed link (sender -> receiver) treats each broadcast; defaults are ideal.

    Delays are whole samples (the flight is lock-step). A broadcast stamped k is delivered at
    ``k + tau + j`` with ``j`` uniform in ``0..jitter``, unless it is lost; a reordered one is
    held ``jitter + 2`` samples more, so it arrives after its successor; a duplicated one is
    delivered a second time with its own delay.
    """

    tau: int | None = Field(None, ge=1, description="delay [samples]; None: network.tau")
    jitter: int = Field(0, ge=0, le=50, description="extra delay, uniform in 0..jitter [samples]")
    loss: Probability = Field(0.0, description="Bernoulli loss probability of each message")
    burst_enter: Probability = Field(
        0.0,
        description="burst loss (Gilbert-Elliott): probability per sample that the link enters "
        "its bad state, where every message is lost",
    )
    burst_leave: Probability = Field(0.5, description="probability per sample of leaving the bad state")
    duplicate: Probability = Field(0.0, description="probability that a message is delivered twice")
    reorder: Probability = Field(0.0, description="probability that a message is overtaken by its successor")

    @model_validator(mode="after")
    def _leaves(self) -> LinkFaults:
        if self.burst_enter > 0 and self.burst_leave <= 0:
            raise ValueError("burst_leave must be > 0 when burst_enter > 0 (the link would never recover)")
        if self.loss >= 1:
            raise ValueError("loss must be < 1 (a link that loses everything is a cut: use network.cuts)")
        return self


class LinkOverride(LinkFaults):
    """Faults of the links from ``sender`` to ``receiver`` (either may be ``"*"``: every vehicle)."""

    sender: int | Literal["*"]
    receiver: int | Literal["*"]


class Cut(_Strict):
    """Links that deliver nothing over samples ``from_step <= k < to_step`` (by send sample)."""

    from_step: int = Field(ge=0)
    to_step: int = Field(ge=1)
    vehicles: list[int] = Field(default_factory=list, description="every link to and from these vehicles")
    links: list[Annotated[list[int], Field(min_length=2, max_length=2)]] = Field(
        default_factory=list, description="[sender, receiver] pairs"
    )

    @model_validator(mode="after")
    def _span(self) -> Cut:
        if self.to_step <= self.from_step:
            raise ValueError("to_step must be after from_step")
        if not self.vehicles and not self.links:
            raise ValueError("name the vehicles or the links that are cut")
        return self


class Network(LinkFaults):
    """The emulated network between vehicles: the defaults of every link, per-link overrides
    (applied in order) and scheduled cuts. With only ``tau`` set it is the paper's: every
    broadcast arrives exactly ``tau`` samples after its stamp."""

    tau: int = Field(1, ge=1, description="delivery delay of every inter-vehicle message [samples]")
    links: list[LinkOverride] = Field(default_factory=list)
    cuts: list[Cut] = Field(default_factory=list)
    mode: Literal["emulated", "real"] = Field(
        "emulated",
        description="emulated: the supervisor names what each link delivers (the faults above); "
        "real: no emulation, each agent uses the freshest message that arrived by its tick (ndmpc fly only; "
        "tau and jitter then only size the agents' fault policy)",
    )
    listen_radius_m: float | None = Field(
        None,
        gt=0,
        le=1e5,
        description="a vehicle hears another within this horizontal distance (and its "
        "ancestors always); None: the collision reach plus the closing of two vehicles over the worst delay "
        "and a sample (robust), every vehicle (paper formulation)",
    )


class Faults(_Strict):
    """The agents' fault-tolerant policy, by the age of their leader's freshest data
    (``age = k - stamp`` [samples]); ``None`` derives the value as documented.

    - ``age <= fresh_age``: nominal (SPEC 4's prediction);
    - ``fresh_age < age <= hold_age``: *predict*, the leader keeps its last predicted motion;
    - ``age > hold_age``: *hold*, the leader is taken to stop where that prediction put it at
      ``hold_age`` (default ``fresh_age + p``; ``fresh_age + 3 p`` with the robust formulation,
      whose collision margins grow with the age instead: a lost message or two must not make a
      follower brake);
    - ``age > reparent_age``: *reparent*, follow the nearest ancestor whose data is fresh, at the
      composed offset; back to the own leader as soon as its data is fresh again.
    """

    fresh_age: int | None = Field(None, ge=1, description="None: the largest tau + jitter of the network")
    hold_age: int | None = Field(None, ge=1, description="None: fresh_age + horizon (robust: + 3 horizon)")
    reparent_age: int | None = Field(None, ge=1, description="None: hold_age + horizon")
    reparent: bool = True
    on_agent_loss: Literal["continue", "end"] = Field(
        "continue",
        description="distributed flight: when an agent or V0's process disappears, fly on "
        "(its vehicle finishes its last plan and hovers) or end the flight",
    )
    dead_agents: list[int] = Field(
        default_factory=list,
        description="vehicles whose agent never runs (both flights): they hover "
        "where they start, send nothing, and the others must keep clear of them",
    )


class Options(_Strict):
    """How the local problem is formulated (SPEC 3, 7).

    ``formulation: robust`` (the default) is SPEC 7's: collision avoidance over the whole horizon
    against the others' published plans, with a margin that grows with the age of what is known,
    (25d) relaxed by an exact penalty, a recovery solve that restores separation when even that
    is infeasible, and a braking last resort checked against the others. ``paper`` is the
    paper's (25) as SPEC 3 writes it, with its one-step radius (``collision: one_step``, or the
    horizon-long option ``collision: horizon``) and SPEC 3's fallback; ``configs/paper.yaml``
    asks for it.
    """

    formulation: Literal["paper", "robust"] = "robust"
    effort_reference: Literal["own", "leader"] | None = Field(
        None,
        description="penalise u_i (own, the paper's) or u_i - Tinv(d_psi) u_j (leader: no lag "
        "behind a moving leader); None: own with the paper's formulation, leader with the robust one",
    )
    collision: Literal["one_step", "horizon"] = Field(
        "one_step", description="the paper formulation's collision constraint (robust: always the horizon's)"
    )
    horizon_margin_m: float = Field(
        1.0, ge=0, description="extra radius over d_safe for the horizon-long collision constraints"
    )
    collision_slots: int = Field(
        12,
        ge=1,
        le=64,
        description="robust: the most vehicles an agent's local problem avoids at once "
        "(the nearest of its collision set; more are dropped and counted)",
    )
    root_weight: float = Field(
        0.5,
        ge=0,
        description="robust: weight of the formation term against V0 (the offsets composed up "
        "the tree), relative to the one against the leader: keeps transients from growing down a chain",
    )
    passing_bias_m: float = Field(
        1.0,
        ge=0,
        description="robust: vehicles closing on each other head-on shift the other's predicted "
        "path this far to their left, so both pass on the right (no symmetric deadlock)",
    )
    lookahead_samples: int = Field(
        5,
        ge=0,
        le=50,
        description="robust: beyond the horizon, each other vehicle and this one are "
        "extrapolated at their last predicted velocities for this many samples, and that straight "
        "relative path is kept clear too: a short horizon sees a collision course before it can no "
        "longer be left within the rate limits (0: off)",
    )
    obstacle_slots: int = Field(
        8,
        ge=1,
        le=64,
        description="robust: the most obstacles an agent's local problem avoids at once (the "
        "nearest within reach; more are dropped and counted); a scenario without obstacles has none",
    )
    detour: bool = Field(
        True,
        description="robust: a vehicle whose way to its place is blocked by an obstacle trails its "
        "leader (the leader's way is clear) until the way is clear again (docs/DESIGN.md, Obstacles)",
    )
    detour_trail_m: float | None = Field(
        None,
        gt=0,
        le=1e4,
        description="how far behind its leader a detouring vehicle flies [m]; None: 3 x the collision radius",
    )
    localisation: Literal["raw", "filtered"] | None = Field(
        None,
        description="what an agent plans from as its own configuration: what it is told (raw, the "
        "paper's), or the estimate of the flown prediction's filter (filtered; ndmpc.control.estimator); "
        "None: filtered with the flown prediction (SPEC 11), raw with SPEC 1's",
    )
    filter_gains: Annotated[list[Annotated[float, Field(gt=0, lt=1)]], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [0.3, 0.05], description="the filter's (k_q, k_b): k_b < k_q"
    )
    uncertainty_cap_m: float = Field(
        2.0,
        ge=0,
        description="robust: the most the collision margin grows for what is not known (a "
        "plan held past its end) [m]; the worst case grows faster than a formation's spacing can absorb "
        "when the delay far exceeds the horizon (ndmpc check says when the cap binds)",
    )


#: [ms] below this deadline an agent builds its Ipopt rescue before the flight: a first rescue
#: built on the spot imports CasADi and loads its solver within the sample (what that costs:
#: docs/DESIGN.md, "Solvers")
PRELOAD_RESCUE_BELOW_MS = 500.0


class Solver(_Strict):
    method: Literal["sqp", "ipopt"] = "sqp"
    max_iter: int = Field(50, ge=1, description="iteration budget per solve (deterministic)")
    jit: bool = Field(True, description="compile the problem's functions to C (cached on disk)")
    deadline_ms: float = Field(
        1000.0,
        gt=0,
        description="distributed flight: an agent whose state arrives later than this after the "
        "tick misses its sample (wall time; the paper's Ts = 1 s by default)",
    )
    preload_rescue: bool | None = Field(
        None,
        description="build the Ipopt rescue (importing CasADi) with the agent's other solvers, not "
        "at its first use; None: when deadline_ms is under PRELOAD_RESCUE_BELOW_MS",
    )

    @property
    def preloads_rescue(self) -> bool:
        """Whether an agent builds its Ipopt rescue before the flight (``preload_rescue``,
        or by default a deadline under :data:`PRELOAD_RESCUE_BELOW_MS`): a first rescue built on
        the spot imports CasADi within its sample."""
        if self.preload_rescue is not None:
            return self.preload_rescue
        return self.deadline_ms < PRELOAD_RESCUE_BELOW_MS


class ReferenceSegment(_Strict):
    until_step: int = Field(ge=1, description="the segment applies to samples k < until_step")
    speed_mps: float = Field(description="forward speed of V0 [m/s]")
    yaw_rate_rps: float = Field(0.0, description="yaw rate of V0 [rad/s]")


class Leader(_Strict):
    """The virtual leader V0: it moves by the vehicles' own model (Assumptions Set 1)."""

    start: Vec4 = Field(description="[x, y, z, psi] at k = 0 [m, m, m, rad; earth frame]")
    reference: list[ReferenceSegment] = Field(min_length=1)
    accel_fraction: float = Field(0.5, gt=0, le=1, description="V0 ramps its velocity at this fraction of a_max")

    @model_validator(mode="after")
    def _increasing(self) -> Leader:
        ends = [s.until_step for s in self.reference]
        if ends != sorted(set(ends)):
            raise ValueError("reference: until_step must increase strictly from segment to segment")
        return self


class PathPoint(_Strict):
    """Where a moving obstacle is at sample ``step`` (linear in between, the last one held)."""

    step: int = Field(ge=0, le=MAX_STEPS)
    at: list[Coordinate] = Field(min_length=2, max_length=3, description="[x, y] or [x, y, z] [m; earth frame]")


class Obstacle(_Strict):
    """One obstacle of the world (SPEC 9): a vertical cylinder, a sphere or a wall.

    - ``cylinder``: ``center`` [x, y] (or a ``path`` of [x, y]), ``radius_m``, optional
      ``z_m`` [bottom, top] (default: from the ground to the sky);
    - ``sphere``: ``center`` [x, y, z] (or a ``path`` of [x, y, z]), ``radius_m``;
    - ``wall``: a straight wall from ``ends[0]`` to ``ends[1]`` ([x, y] each), ``thickness_m``
      thick (with round ends: a capsule), optional ``z_m``; static only.

    ``uncertainty_m`` widens the margin every vehicle keeps from it (a position known only
    that well).
    """

    kind: Literal["cylinder", "sphere", "wall"]
    center: list[Coordinate] | None = Field(None, min_length=2, max_length=3)
    radius_m: float | None = Field(None, gt=0, le=MAX_OBSTACLE_RADIUS_M)
    z_m: list[Coordinate] | None = Field(None, min_length=2, max_length=2, description="[bottom, top] [m]")
    path: list[PathPoint] | None = Field(None, min_length=1)
    ends: list[Vec2] | None = Field(None, min_length=2, max_length=2)
    thickness_m: float | None = Field(None, gt=0, le=MAX_OBSTACLE_RADIUS_M)
    uncertainty_m: float = Field(0.0, ge=0, le=MAX_OBSTACLE_RADIUS_M)

    @model_validator(mode="after")
    def _shape(self) -> Obstacle:
        dims = 3 if self.kind == "sphere" else 2
        if self.kind == "wall":
            if self.ends is None or self.thickness_m is None:
                raise ValueError("a wall needs ends ([[x, y], [x, y]]) and thickness_m")
            for name in ("center", "radius_m", "path"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: a wall has ends and thickness_m, not {name} (walls are static)")
            if self.ends[0] == self.ends[1]:
                raise ValueError("ends: a wall's two ends must differ (a pillar is a cylinder)")
        else:
            for name in ("ends", "thickness_m"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: only a wall has {name}")
            if self.radius_m is None:
                raise ValueError(f"a {self.kind} needs radius_m")
            if (self.center is None) == (self.path is None):
                raise ValueError(f"a {self.kind} needs either center (static) or path (moving), not both")
            points = [self.center] if self.center is not None else [pt.at for pt in self.path]
            for n, at in enumerate(points):
                if len(at) != dims:
                    where = "center" if self.center is not None else f"path.{n}.at"
                    raise ValueError(f"{where}: a {self.kind} is placed by {dims} coordinates, got {len(at)}")
            if self.path is not None:
                steps = [pt.step for pt in self.path]
                if steps != sorted(set(steps)):
                    raise ValueError("path: the steps must increase strictly from point to point")
        if self.z_m is not None:
            if self.kind == "sphere":
                raise ValueError("z_m: a sphere's height is its center's z")
            if self.z_m[1] <= self.z_m[0]:
                raise ValueError("z_m: the top must be above the bottom")
        return self

    @property
    def moving(self) -> bool:
        return self.path is not None


class Wind(_Strict):
    """A uniform wind over the flight: a mean plus gusts (each earth axis an independent
    Ornstein-Uhlenbeck process of standard deviation ``gust_mps`` and correlation time
    ``gust_time_s``), added to every vehicle's velocity."""

    mean_mps: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="[m/s; earth frame]")
    gust_mps: float = Field(0.0, ge=0, le=100.0, description="standard deviation of each gust component [m/s]")
    gust_time_s: float = Field(5.0, gt=0, le=1e5, description="the gusts' correlation time [s]")


class Noise(_Strict):
    """Localisation error: what each agent is told of its own configuration is the truth plus a
    bias plus seeded Gaussian noise (independent per vehicle, sample and axis)."""

    position_m: float = Field(0.0, ge=0, le=100.0, description="standard deviation per axis [m]")
    yaw_rad: float = Field(0.0, ge=0, le=1.0, description="standard deviation of the heading [rad]")
    bias_m: Vec3 = Field(default_factory=lambda: [0.0, 0.0, 0.0], description="constant position bias [m; earth]")
    yaw_bias_rad: float = Field(0.0, ge=-1.0, le=1.0)


class PlantModel(_Strict):
    """The world's ground truth where it is not the agents' model (SPEC 10); every key
    optional, everything off by default (the paper's kinematics (14) exactly)."""

    velocity_lag_s: Vec4 | None = Field(
        None,
        description="time constant of the low-level velocity loop per body axis (vx, vy, vz, wr) [s]; "
        "0: that axis follows its command at once",
    )
    wind: Wind | None = None
    noise: Noise | None = None
    seed: int | None = Field(None, description="the disturbances' seed; None: the scenario's")

    @model_validator(mode="after")
    def _lags(self) -> PlantModel:
        if self.velocity_lag_s is not None and any(t < 0 or t > 1e4 for t in self.velocity_lag_s):
            raise ValueError("velocity_lag_s: every time constant must be in 0..1e4 s")
        return self

    @property
    def active(self) -> bool:
        """Whether anything differs from the agents' model."""
        lag = self.velocity_lag_s is not None and any(t > 0 for t in self.velocity_lag_s)
        wind = self.wind is not None and (any(self.wind.mean_mps) or self.wind.gust_mps > 0)
        noise = self.noise is not None and (
            self.noise.position_m > 0 or self.noise.yaw_rad > 0 or any(self.noise.bias_m) or self.noise.yaw_bias_rad
        )
        return bool(lag or wind or noise)


class AgentModel(_Strict):
    """What the agents know of their vehicle and of the world beyond the paper's model (SPEC 11).

    ``prediction: commanded`` is SPEC 1's model: a vehicle flies its command. ``flown`` predicts
    what the vehicle will do: its velocity loop's lag (``velocity_lag_s``, by default the
    plant's), the drift its filter estimates, from the velocity it flies; and the margins kept
    from obstacles and vehicles widen by how far the vehicle may be from that prediction: the
    bounds declared here, and at least what the agent has measured of its own prediction errors
    over the last ``margin_window`` samples. ``None``: ``flown`` where the plant differs from the
    model (``plant`` active) or this section declares anything, with the robust formulation.
    """

    prediction: Literal["commanded", "flown"] | None = Field(
        None, description="commanded (SPEC 1, the paper's) or flown (SPEC 11); None: flown where the world is disturbed"
    )
    velocity_lag_s: Vec4 | None = Field(
        None,
        description="the velocity loop's time constant per body axis the agents model (vx, vy, vz, wr) [s]; "
        "None: the plant's (0 where the plant declares none)",
    )
    localisation_m: float = Field(
        0.0, ge=0, le=100.0, description="the largest horizontal error of what an agent is told of its position [m]"
    )
    motion_mps: float = Field(
        0.0,
        ge=0,
        le=100.0,
        description="the largest error of the predicted horizontal velocity over a sample (the wind's "
        "change, the velocity loop's mismatch) [m/s]",
    )
    wind_mps: float | None = Field(
        None, ge=0, le=100.0, description="the largest wind speed [m/s] (ndmpc check: against the vehicles' authority)"
    )
    margin_window: int = Field(
        30, ge=1, le=10_000, description="samples over which an agent keeps its measured prediction errors"
    )

    @model_validator(mode="after")
    def _lags(self) -> AgentModel:
        if self.velocity_lag_s is not None and any(t < 0 or t > 1e4 for t in self.velocity_lag_s):
            raise ValueError("velocity_lag_s: every time constant must be in 0..1e4 s")
        return self

    @property
    def declared(self) -> bool:
        """Whether the section declares anything beyond the prediction: a value other than its
        default (a round trip through a file or a mapping keeps the answer)."""
        mine = self.model_dump(exclude={"prediction"})
        return mine != AgentModel().model_dump(exclude={"prediction"})


class Vehicle(_Strict):
    id: VehicleId = Field(description="vehicle id (1 .. 1e6); 0 is the virtual leader V0")
    leader: int = Field(ge=0, le=MAX_ID, description="id of the vehicle this one follows (0 = V0)")
    offset: Vec4 = Field(description="desired displacement d~ of the leader, follower's frame")
    start: Vec4 = Field(description="[x, y, z, psi] at k = 0 [earth frame]")


class Scenario(_Strict):
    """A whole flight: timing, limits, weights, network, solver, V0 and the vehicles."""

    name: str = "scenario"
    sample_time_s: float = Field(gt=0)
    steps: int = Field(ge=1, le=MAX_STEPS)
    horizon: int = Field(ge=1, description=f"prediction horizon p [samples], at most {MAX_HORIZON}")
    seed: int = 0
    limits: Limits
    weights: Weights
    safety: Safety
    network: Network = Network()
    faults: Faults = Faults()
    options: Options = Options()
    solver: Solver = Solver()
    leader: Leader
    vehicles: list[Vehicle] = Field(min_length=1)
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=MAX_OBSTACLES)
    plant: PlantModel = PlantModel()
    model: AgentModel = AgentModel()

    @field_validator("horizon")
    @classmethod
    def _sane_horizon(cls, p: int) -> int:
        if p > MAX_HORIZON:
            raise ValueError(
                f"at most {MAX_HORIZON}: the generated solver grows with p (p = 50 wrote a 17 MB C file "
                f"and compiled for minutes) and the paper's p = 3 already looks 3 s ahead"
            )
        return p

    # Each rule is a validator of its own, run in this order (the first broken rule is reported).
    @model_validator(mode="after")
    def _unique_ids(self) -> Scenario:
        seen: set[int] = set()
        for v in self.vehicles:
            if v.id in seen:
                raise ValueError(f"vehicles: duplicate id {v.id}")
            seen.add(v.id)
        return self

    @model_validator(mode="after")
    def _leaders_exist(self) -> Scenario:
        ids = set(self.ids)
        for v in self.vehicles:
            if v.leader == v.id:
                raise ValueError(f"vehicles: vehicle {v.id} follows itself")
            if v.leader != VIRTUAL_LEADER_ID and v.leader not in ids:
                raise ValueError(f"vehicles: vehicle {v.id} follows {v.leader}, which does not exist")
        return self

    @model_validator(mode="after")
    def _leader_tree(self) -> Scenario:
        leader_of = {v.id: v.leader for v in self.vehicles}
        for v in self.vehicles:
            path = [v.id]
            node = v.leader
            while node != VIRTUAL_LEADER_ID:
                if node in path:
                    cycle = " -> ".join(str(n) for n in path[path.index(node) :] + [node])
                    raise ValueError(f"vehicles: leader cycle {cycle} (the graph must be a tree rooted at V0)")
                path.append(node)
                node = leader_of[node]
        return self

    @model_validator(mode="after")
    def _starts_apart(self) -> Scenario:
        radius = self.collision_radius_m
        for a in range(len(self.vehicles)):
            for b in range(a + 1, len(self.vehicles)):
                va, vb = self.vehicles[a], self.vehicles[b]
                dist = math.hypot(va.start[0] - vb.start[0], va.start[1] - vb.start[1])
                if dist <= radius:
                    raise ValueError(
                        f"vehicles: start of {va.id} and {vb.id} are {dist:.3f} m apart horizontally, "
                        f"inside the collision radius {radius:.3f} m of the {self.options.formulation} formulation"
                    )
        return self

    @model_validator(mode="after")
    def _obstacles_flyable(self) -> Scenario:
        if self.obstacles and not self.robust:
            raise ValueError(
                "obstacles: the paper formulation has no obstacle constraints (its one-step radius (21) "
                "is for vehicles); fly obstacles with options.formulation: robust"
            )
        half = 0.5 * self.safety.d_safe_m
        for j, ob in enumerate(self.obstacles):
            for v in self.vehicles:
                gap = obstacle_gap(ob, v.start[:3], step=0)
                if gap < half:
                    raise ValueError(
                        f"obstacles.{j}: vehicle {v.id} starts {gap:.3f} m from its surface, closer than "
                        f"its own radius d_safe/2 = {half:.3f} m"
                    )
        return self

    @model_validator(mode="after")
    def _network_names_vehicles(self) -> Scenario:
        known = {VIRTUAL_LEADER_ID, *self.ids}
        for n, o in enumerate(self.network.links):
            for end in ("sender", "receiver"):
                if getattr(o, end) != "*" and getattr(o, end) not in known:
                    raise ValueError(f"network.links.{n}.{end}: no vehicle {getattr(o, end)}")
        for n, c in enumerate(self.network.cuts):
            for v in [*c.vehicles, *(x for link in c.links for x in link)]:
                if v not in known:
                    raise ValueError(f"network.cuts.{n}: no vehicle {v}")
        return self

    @model_validator(mode="after")
    def _dead_agents_exist(self) -> Scenario:
        for vid in self.faults.dead_agents:
            if vid not in self.ids:
                raise ValueError(f"faults.dead_agents: no vehicle {vid}")
        return self

    @model_validator(mode="after")
    def _flown_is_robust(self) -> Scenario:
        if self.model.prediction == "flown" and not self.robust:
            raise ValueError(
                "model.prediction: flown needs options.formulation: robust (the paper's formulation "
                "keeps SPEC 1's model: a vehicle flies its command)"
            )
        if self.options.localisation == "filtered" and not self.flown:
            raise ValueError(
                "options.localisation: filtered needs the flown prediction (model.prediction: flown, "
                "the robust formulation's default where the plant is disturbed): the filter is its model"
            )
        return self

    @model_validator(mode="after")
    def _fault_ages_ordered(self) -> Scenario:
        ages = self.fault_ages
        if not ages[0] <= ages[1] <= ages[2]:
            raise ValueError(f"faults: need fresh_age <= hold_age <= reparent_age, got {ages}")
        return self

    @model_validator(mode="after")
    def _reference_flyable(self) -> Scenario:
        if self.leader.reference[-1].until_step < self.steps:
            raise ValueError(
                f"leader.reference: the last segment ends at {self.leader.reference[-1].until_step}, "
                f"before steps = {self.steps}"
            )
        for n, seg in enumerate(self.leader.reference):
            if abs(seg.speed_mps) > self.limits.v_max[0] or abs(seg.yaw_rate_rps) > self.limits.v_max[3]:
                raise ValueError(f"leader.reference.{n}: speed or yaw rate beyond limits.v_max")
        return self

    # ---- derived quantities, normalised units (SPEC section 1) ----
    @property
    def ids(self) -> list[int]:
        """Vehicle ids in the order of the config (V0 excluded)."""
        return [v.id for v in self.vehicles]

    @property
    def u_max(self) -> np.ndarray:
        """(4,) box limit on normalised inputs, ``Ts * v_max``."""
        return self.sample_time_s * np.asarray(self.limits.v_max)

    @property
    def du_max(self) -> np.ndarray:
        """(4,) rate limit on normalised inputs per sample, ``Ts^2 * a_max``."""
        return self.sample_time_s**2 * np.asarray(self.limits.a_max)

    @functools.cached_property
    def v_bar(self) -> float:
        """(22) in normalised units [m per sample]."""
        return float(self.sample_time_s * (self.limits.v_max[0] + self.limits.v_max[1]))

    @functools.cached_property
    def collision_radius_m(self) -> float:
        """The collision radius of the formulation [m]: the paper's (21), ``d_safe + sqrt(2) *
        v_bar``; the robust one's, ``d_safe + horizon_margin_m`` (its margins for what is not
        known come on top, sample by sample)."""
        if self.robust:
            return self.safety.d_safe_m + self.options.horizon_margin_m
        return self.safety.d_safe_m + math.sqrt(2.0) * self.v_bar

    @functools.cached_property
    def collision_reach_m(self) -> float:
        """Who is near (SPEC 8): vehicle l is in an agent's collision set while their last known
        horizontal distance is under this [m]: the collision radius plus what both can travel
        within the horizon and the worst delay at their top speed."""
        return self.collision_radius_m + 2.0 * self.speed_xy * (self.horizon + self.worst_delay)

    @functools.cached_property
    def listen_radius_m(self) -> float:
        """Who hears whom (SPEC 8) [m]: the emulated network carries a vehicle's broadcast to
        the vehicles within this horizontal distance of it (and to those it is an ancestor of,
        at any distance); agents subscribe to the cells that cover it. ``network.listen_radius_m``,
        else the collision reach plus what two vehicles close over the worst delay and one
        sample more (so a vehicle is heard before it can enter the collision set), else, with
        the paper's formulation (whose problem has room for every vehicle), infinite."""
        if self.network.listen_radius_m is not None:
            return float(self.network.listen_radius_m)
        if not self.robust:
            return math.inf
        radius = self.collision_reach_m + 2.0 * self.speed_xy * (self.worst_delay + 1)
        for n in self.moving_obstacles:  # heard before it can come within its reach
            speed = obstacle_speed(self.obstacles[n])
            radius = max(radius, self.obstacle_reach_m(n) + (self.speed_xy + speed) * (self.worst_delay + 1))
        return radius

    def obstacle_reach_m(self, n: int) -> float:
        """Obstacle ``n`` enters an agent's problem while its horizontal distance from the
        obstacle's segment (:func:`obstacle_segment`) is under this [m] (SPEC 9): its radius and
        margin plus what the vehicle can travel over the horizon and its look-ahead
        (:meth:`obstacle_lookahead_m` at top speed), and, for a moving one, what the obstacle
        travels over both and what both travel over the worst delay."""
        ob = self.obstacles[n]
        radius = obstacle_segment(ob)[4]
        margin = self.safety.d_safe_m + ob.uncertainty_m
        ahead = self.speed_xy * self.horizon + self.obstacle_lookahead_m(self.speed_xy)
        if not ob.moving:
            return radius + margin + ahead
        travel = ahead + obstacle_speed(ob) * (self.horizon + self.options.lookahead_samples)
        travel += (self.speed_xy + obstacle_speed(ob)) * (self.worst_delay + 1)
        return radius + margin + self.options.uncertainty_cap_m + travel

    @property
    def brake_lag_samples(self) -> float:
        """The agents' model of the horizontal velocity loop's lag in samples (its larger axis;
        0 with SPEC 1's model): what braking waits on before the flown velocity follows."""
        return max(self.modelled_lag_s[:2]) / self.sample_time_s if self.flown else 0.0

    def obstacle_lookahead_m(self, step_m: float) -> float:
        """How far past the horizon an obstacle matters to a vehicle moving ``step_m`` a sample
        [m]: its ``options.lookahead_samples`` at that speed, or, if longer, the distance it
        needs to brake to a hover (the obstacles' look-ahead row,
        :func:`ndmpc.control.problem.obstacle_lookahead`): ``step^2 / (2 du)`` at the rate limit
        (its lower horizontal axis) plus ``step`` for every sample of its loop's lag
        (:attr:`brake_lag_samples`). 0 without a look-ahead."""
        samples = self.options.lookahead_samples
        if not samples:
            return 0.0
        du = float(min(self.du_max[:2]))
        return max(samples * step_m, step_m**2 / (2.0 * du) + step_m * self.brake_lag_samples)

    @functools.cached_property
    def speed_xy(self) -> float:
        """Top horizontal speed [m per sample]: ``|u_max_xy|``."""
        return float(np.hypot(*self.u_max[:2]))

    @functools.cached_property
    def rate_xy(self) -> float:
        """Top horizontal change of velocity in a sample [m per sample, per sample]: ``|du_max_xy|``."""
        return float(np.hypot(*self.du_max[:2]))

    @property
    def robust(self) -> bool:
        """The robust formulation of SPEC 7 (``options.formulation: robust``)."""
        return self.options.formulation == "robust"

    @property
    def effort_reference(self) -> str:
        """``options.effort_reference`` resolved: ``own`` for the paper's formulation, ``leader``
        for the robust one, unless the config says."""
        if self.options.effort_reference is not None:
            return self.options.effort_reference
        return "leader" if self.robust else "own"

    @property
    def problem_obstacles(self) -> int:
        """How many obstacle slots one local problem has: none without obstacles, else
        ``options.obstacle_slots`` or fewer if the scenario has fewer obstacles."""
        return min(len(self.obstacles), self.options.obstacle_slots)

    @functools.cached_property
    def moving_obstacles(self) -> tuple[int, ...]:
        """Indices (in ``obstacles``) of the moving obstacles, in order: the j-th of them sends
        as :data:`OBSTACLE_ID_BASE` + j."""
        return tuple(n for n, ob in enumerate(self.obstacles) if ob.moving)

    @property
    def obstacle_ids(self) -> list[int]:
        """The moving obstacles' sender ids, in order: :data:`OBSTACLE_ID_BASE` + j."""
        return [OBSTACLE_ID_BASE + j for j in range(len(self.moving_obstacles))]

    @property
    def senders(self) -> list[int]:
        """Every id that sends a state in this flight, in order: V0, the vehicles (as
        :attr:`ids`), the moving obstacles (:attr:`obstacle_ids`)."""
        return [VIRTUAL_LEADER_ID, *self.ids, *self.obstacle_ids]

    @property
    def detour_trail_m(self) -> float:
        """``options.detour_trail_m`` resolved [m]."""
        trail = self.options.detour_trail_m
        return float(trail) if trail is not None else 3.0 * self.collision_radius_m

    @property
    def flown(self) -> bool:
        """Whether the agents predict what their vehicles fly (SPEC 11; ``model.prediction``
        resolved): explicitly, or where the plant is disturbed, ``model`` declares anything or
        the localisation is filtered, with the robust formulation."""
        if self.model.prediction is not None:
            return self.model.prediction == "flown"
        filtered = self.options.localisation == "filtered"
        return self.robust and (self.plant.active or self.model.declared or filtered)

    @property
    def modelled_lag_s(self) -> list[float]:
        """The velocity loop's time constants the agents model per body axis [s] (0: no lag):
        ``model.velocity_lag_s``, else the plant's, else none."""
        lag = self.model.velocity_lag_s if self.model.velocity_lag_s is not None else self.plant.velocity_lag_s
        return [0.0] * 4 if lag is None else [float(t) for t in lag]

    @property
    def localisation(self) -> str:
        """``options.localisation`` resolved: ``filtered`` with the flown prediction (planning
        from a noisy measurement through a modelled lag turns the noise into commands twice its
        size, and a delayed chain passes them on: `-all-tau3` worlds' followers 2.4 m off against
        0.2 m filtered, docs/DESIGN.md), ``raw`` with SPEC 1's, unless the config says."""
        if self.options.localisation is not None:
            return self.options.localisation
        return "filtered" if self.flown else "raw"

    @functools.cached_property
    def velocity_alpha(self) -> np.ndarray:
        """(4,) the agents' model of the velocity loop per body axis: over a sample the flown
        velocity moves by this fraction of its command's difference, ``1 - exp(-Ts / T)`` (1: no
        lag; SPEC 10's lag), ``T`` from :attr:`modelled_lag_s`."""
        t = np.asarray(self.modelled_lag_s)
        out = np.ones(4)
        out[t > 0] = 1.0 - np.exp(-self.sample_time_s / t[t > 0])
        return out

    @property
    def problem_others(self) -> int:
        """How many other vehicles one local problem has room for: all of them with the paper's
        formulation, at most ``options.collision_slots`` with the robust one."""
        n = len(self.vehicles) - 1
        return min(n, self.options.collision_slots) if self.robust else n

    @functools.cached_property
    def worst_delay(self) -> int:
        """The largest nominal delay of any link, ``tau + jitter`` [samples]."""
        net = self.network
        delays = [net.tau + net.jitter]
        for o in net.links:
            delays.append((o.tau or net.tau) + o.jitter)
        return max(delays)

    @property
    def obstacle_silence_samples(self) -> int:
        """How many samples of silence take a moving obstacle out of an agent's hearing wherever
        it was last heard, while the agent hears its leader or anyone (SPEC 9): the worst delay and a
        sample, plus the longest run of losses the network's worst link makes with probability
        above :data:`LOSS_RUN_PROBABILITY` (``ceil(ln P / ln loss)``, and a burst's
        ``ceil(ln P / ln (1 - burst_leave))``). An obstacle is measured by the world and never
        falls silent on its own: a longer silence means it is beyond the listen radius, and its
        growing deviation bound (:meth:`ndmpc.model.obstacles.MovingObstacle.deviation_m`) no
        longer stands for it."""
        net = self.network
        extra = 0
        for link in [net, *net.links]:
            run = 0
            if link.loss > 0:
                run += math.ceil(math.log(LOSS_RUN_PROBABILITY) / math.log(link.loss))
            if link.burst_enter > 0 and link.burst_leave < 1:
                run += math.ceil(math.log(LOSS_RUN_PROBABILITY) / math.log(1.0 - link.burst_leave))
            extra = max(extra, run)
        return self.worst_delay + 1 + extra

    @property
    def fault_ages(self) -> tuple[int, int, int]:
        """``(fresh_age, hold_age, reparent_age)`` [samples], defaults resolved (see Faults)."""
        f = self.faults
        fresh = f.fresh_age if f.fresh_age is not None else self.worst_delay
        hold = f.hold_age if f.hold_age is not None else fresh + (3 if self.robust else 1) * self.horizon
        reparent = f.reparent_age if f.reparent_age is not None else hold + self.horizon
        return fresh, hold, reparent

    def vehicle(self, vid: int) -> Vehicle:
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(f"no vehicle with id {vid}")


def obstacle_segment(ob: Obstacle) -> tuple[float, float, float, float, float]:
    """``(ax, ay, bx, by, r)``: what the agents avoid of an obstacle, horizontally, at its first
    point: the points within ``r`` of the segment from ``(ax, ay)`` to ``(bx, by)`` [m; earth
    frame]. A cylinder or a sphere (its widest section) is a disc (``a == b``), a wall a
    capsule: its rectangle, ``thickness_m`` wide, with round ends."""
    if ob.kind != "wall":
        at = ob.center if ob.center is not None else ob.path[0].at
        return float(at[0]), float(at[1]), float(at[0]), float(at[1]), float(ob.radius_m)
    (x0, y0), (x1, y1) = ob.ends
    return float(x0), float(y0), float(x1), float(y1), 0.5 * float(ob.thickness_m)


def obstacle_extent(ob: Obstacle) -> tuple[float, float]:
    """``(bottom, top)`` of an obstacle [m] at its first point (a sphere's: its center's z +- r)."""
    if ob.kind == "sphere":
        z = (ob.center if ob.center is not None else ob.path[0].at)[2]
        return float(z - ob.radius_m), float(z + ob.radius_m)
    if ob.z_m is not None:
        return float(ob.z_m[0]), float(ob.z_m[1])
    return -math.inf, math.inf


def obstacle_gap(ob: Obstacle, point: list[float], *, step: int = 0) -> float:
    """Distance from ``point`` [x, y, z] to an obstacle's surface at sample ``step`` [m]
    (negative inside), as the flight's clearance measures it (:mod:`ndmpc.model.obstacles`)."""
    x, y, z = (float(c) for c in point[:3])
    if ob.kind == "sphere":
        c = ob.center if ob.center is not None else path_position(ob, step)
        return math.dist((x, y, z), c) - float(ob.radius_m)
    if ob.kind == "wall":
        seg = obstacle_segment(ob)
        horizontal = distance_to_segment((x, y), seg[:2], seg[2:4]) - seg[4]
    else:
        c = ob.center if ob.center is not None else path_position(ob, step)
        horizontal = math.hypot(x - c[0], y - c[1]) - float(ob.radius_m)
    lo, hi = obstacle_extent(ob)
    dz = max(lo - z, 0.0, z - hi)
    return horizontal if dz == 0 else math.hypot(max(horizontal, 0.0), dz)


def obstacle_speed(ob: Obstacle) -> float:
    """A moving obstacle's top horizontal speed along its path [m per sample] (0: static)."""
    if not ob.moving:
        return 0.0
    return max(
        (
            math.hypot(b.at[0] - a.at[0], b.at[1] - a.at[1]) / (b.step - a.step)
            for a, b in zip(ob.path, ob.path[1:], strict=False)
        ),
        default=0.0,
    )


def path_position(ob: Obstacle, step: float) -> list[float]:
    """A moving obstacle's position at sample ``step`` (linear between its path's points, the
    first held before it, the last after it)."""
    pts = ob.path
    if step <= pts[0].step:
        return list(pts[0].at)
    for a, b in itertools.pairwise(pts):
        if step <= b.step:
            w = (step - a.step) / (b.step - a.step)
            return [pa + w * (pb - pa) for pa, pb in zip(a.at, b.at, strict=True)]
    return list(pts[-1].at)


def _format_errors(err: ValidationError) -> str:
    """Every problem of a validation, ``key: problem``, on one line (``; `` between them)."""
    problems = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "extra_forbidden":
            msg = "unknown key (typo?)"
        problems.append(f"{loc}: {msg}")
    return "; ".join(problems)


def parse_scenario(data: object, *, source: str = "config") -> Scenario:
    """Validate a mapping (parsed YAML) into a :class:`Scenario`; raise :class:`ConfigError`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of keys, got {type(data).__name__}")
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source} is not a valid scenario: {_format_errors(err)}") from None


BUNDLED = Path(__file__).resolve().parent / "configs"  # shipped with the package


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package (``paper``, ``suite/chain10``...)."""
    return sorted(str(p.relative_to(BUNDLED).with_suffix("")) for p in BUNDLED.rglob("*.yaml"))


def resolve_config(path: str | Path) -> Path:
    """A scenario file: ``path`` itself when it exists, else the bundled scenario of that name
    (``paper`` or ``paper.yaml`` is ``ndmpc/configs/paper.yaml``); refuse anything else by name."""
    path = Path(path)
    if path.exists() or path.is_absolute():
        return path
    for candidate in (BUNDLED / path, BUNDLED / path.with_suffix(".yaml")):
        if candidate.is_file():
            return candidate
    raise ConfigError(
        f"{path}: no such file, and no bundled scenario of that name (bundled: {', '.join(bundled_scenarios())})"
    )


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a key given twice in one mapping (YAML keeps the last,
    silently)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise ConfigError(f"line {key_node.start_mark.line + 1}: the key {key!r} is given twice")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a YAML scenario file (or a bundled scenario by name,
    :func:`resolve_config`); raise :class:`ConfigError` naming the problem."""
    path = resolve_config(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (a scenario is UTF-8 YAML)") from None
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from None
    return parse_scenario(data, source=str(path))
