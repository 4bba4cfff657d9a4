"""The world that is not the model (SPEC 11): the flown prediction against the plant, the tube
the margins widen by, the geometry they are kept with (the whole wall ahead, a moving obstacle's
arc, the exact clearance), what the flight and ``ndmpc check`` say by name, and the paper's
claim under a disturbed plant shown both ways (SPEC 1's agents inside a pillar, the flown ones
clear of it)."""

from __future__ import annotations

import copy
import math

import casadi as ca
import numpy as np
import pytest

from ndmpc.config import ConfigError, parse_scenario
from ndmpc.control.advice import narrow_gaps, warnings
from ndmpc.control.last_resort import lookahead_distance, obstacle_lookahead
from ndmpc.control.margins import MODEL_ERROR, TAIL_DEVIATIONS, PredictionTube
from ndmpc.control.problem import obstacle_lookahead as symbolic_lookahead
from ndmpc.flight.local import simulate
from ndmpc.model import rollout, rotate_earth_to_body
from ndmpc.model.obstacles import clearances, moving_obstacles, path_positions
from ndmpc.model.symbolic import flown_motion
from ndmpc.model.vehicle import VelocityLoop
from ndmpc.output.metrics import compute_metrics, in_place_band, summary
from ndmpc.plant.disturbance import Disturbances
from ndmpc.plant.world import World
from ndmpc.scenarios import DISTURBANCES, obstacle_worlds, with_crossers, with_wall_gap
from ndmpc.scenarios.worlds import _v_world

BASES = obstacle_worlds()
# the world family's lag: flights here share their compiled problems with the family's
LAG = DISTURBANCES["lag"]["velocity_lag_s"]


def _world(name: str, **sections) -> dict:
    data = copy.deepcopy(BASES[name])
    data.update(copy.deepcopy(sections))
    return data


# ---- the flown model against the plant -------------------------------------------------------
def test_the_flown_model_is_the_plant_where_it_knows_the_plant() -> None:
    """The plant's lag and a steady wind (SPEC 10) against the agents' model of them
    (``VelocityLoop.motion``, rolled out by (14)): the same path to round-off, for commands that
    turn; and the CasADi motion is the numpy one."""
    sc = parse_scenario(
        _world("pillars", plant={"velocity_lag_s": [1.5, 0.8, 0.0, 2.0], "wind": {"mean_mps": [0.3, -0.2, 0.1]}})
    )
    dist, world = Disturbances(sc), World(sc)
    rng = np.random.default_rng(4)
    commands = rng.uniform(-1, 1, (12, 4)) * sc.u_max * [1, 1, 1, 1]
    start = world.q[1].copy()
    for u in commands:
        full = np.zeros_like(world.q)
        full[1] = u
        w = dist.wind(0)
        world.apply(dist.flown_velocity(full), dist.drift(w, len(full)))
    loop = VelocityLoop(sc.velocity_alpha)
    drift = rotate_earth_to_body(start[3], np.array([*(sc.sample_time_s * np.array([0.3, -0.2, 0.1])), 0.0]))
    moves = loop.motion(commands, np.zeros(4), drift)
    np.testing.assert_allclose(rollout(start, moves)[-1], world.q[1], rtol=0, atol=1e-9)
    U = ca.SX.sym("U", 4, len(commands))
    v, d = ca.SX.sym("v", 4), ca.SX.sym("d", 4)
    f = ca.Function("m", [U, v, d], [flown_motion(U, v, d, sc.velocity_alpha)])
    v0 = rng.uniform(-1, 1, 4)
    np.testing.assert_allclose(np.array(f(commands.T, v0, drift)).T, loop.motion(commands, v0, drift), atol=1e-12)


def test_the_agents_keep_the_papers_model_in_the_papers_world_and_refuse_what_cannot_be() -> None:
    calm = parse_scenario(_world("pillars"))
    assert not calm.flown and calm.velocity_alpha.tolist() == [1.0] * 4
    assert parse_scenario(_world("pillars", plant={"velocity_lag_s": [1, 1, 1, 1]})).flown
    assert parse_scenario(_world("pillars", model={"localisation_m": 0.2})).flown  # a bound declared
    declared = parse_scenario(
        _world("pillars", plant={"velocity_lag_s": [2, 2, 2, 2]}, model={"velocity_lag_s": [1, 0, 0, 0]})
    )
    assert declared.velocity_alpha[0] == pytest.approx(1 - math.exp(-1.0)) and declared.velocity_alpha[1] == 1.0
    assert not parse_scenario(
        _world("pillars", plant={"velocity_lag_s": [1] * 4}, model={"prediction": "commanded"})
    ).flown
    with pytest.raises(ConfigError, match=r"localisation: filtered needs the flown prediction"):
        parse_scenario(_world("pillars", options={"localisation": "filtered"}, model={"prediction": "commanded"}))
    paper = _world("pillars", model={"prediction": "flown"}, options={"formulation": "paper"}, obstacles=[])
    with pytest.raises(ConfigError, match=r"flown needs options\.formulation: robust"):
        parse_scenario(paper)
    with pytest.raises(ConfigError, match=r"margin_window"):
        parse_scenario(_world("pillars", model={"margin_window": 0}))
    # a round trip keeps the answer (what is declared is a value, not a key)
    again = parse_scenario(calm.model_dump(by_alias=True))
    assert not again.flown


# ---- the tube --------------------------------------------------------------------------------
def test_the_tube_holds_what_the_agent_measured_what_is_declared_and_its_floor() -> None:
    """A vehicle at rest (its model exact) is told it moved by 0.2 m at sample 5: each replay
    that crosses sample 5 ends 0.2 m off, so the tube holds at least 0.2 m at every step while
    the error is within the window (the window's mean plus three deviations), then falls back
    to the declared bound; never below a tenth of what the model adds a sample (the floor)."""
    sc = parse_scenario(_world("pillars", model={"localisation_m": 0.05, "motion_mps": 0.01, "margin_window": 6}))
    tube = PredictionTube(sc, VelocityLoop(sc.velocity_alpha))
    q = np.zeros(4)
    seen = []
    for k in range(16):
        told = q + (np.array([0.2, 0.0, 0.0, 0.0]) if k >= 5 else 0.0)  # a step the model did not see
        tube.observe(k, told, np.zeros(4))
        tube.start(k, told, np.zeros(4), np.zeros(3))
        seen.append(tube.margins())
    declared = 0.05 + 0.01 * np.arange(1, 4)
    np.testing.assert_allclose(seen[3], declared)  # nothing measured yet but the bound
    # every replay over sample 5 ended 0.2 m off: the windows of misses at sample 7, h = 1, 2, 3
    windows = [[0, 0, 0, 0.2, 0, 0], [0, 0, 0, 0.2, 0.2, 0], [0, 0, 0.2, 0.2, 0.2]]
    tails = [max(max(w), np.mean(w) + TAIL_DEVIATIONS * np.std(w)) for w in windows]
    np.testing.assert_allclose(seen[7], np.maximum.accumulate(tails))
    assert seen[7][0] > 0.2  # one miss in six: the mean and three deviations read more than it
    np.testing.assert_allclose(seen[15], declared)  # the window has forgotten it
    np.testing.assert_allclose(tube.margins(unknown_m=1.0), np.maximum(declared, MODEL_ERROR * np.arange(1, 4)))


@pytest.mark.slow  # a whole flight
def test_a_flight_reports_its_margins_per_agent_and_the_papers_world_has_none() -> None:
    sc = parse_scenario(_world("pillars", steps=40, plant={"velocity_lag_s": LAG, "noise": {"position_m": 0.1}}))
    rec = simulate(sc)
    m = compute_metrics(rec, sc, wall_s=0.0)["plant"]["margins"]
    assert m["prediction"] == "flown" and m["margin_m"]["max"] > 0.1 and set(m["agents"]) == {"1", "2", "3", "4", "5"}
    assert np.all(rec.margin_m[5:] > 0)  # what the noise makes the agents measure
    calm = parse_scenario(_world("pillars", steps=10))
    m = compute_metrics(simulate(calm), calm, wall_s=0.0)["plant"]["margins"]
    assert m["prediction"] == "commanded" and m["margin_m"]["max"] == 0.0


# ---- geometry --------------------------------------------------------------------------------
def test_the_lookahead_asks_whether_the_vehicle_can_still_brake_before_the_whole_wall() -> None:
    """Issue 32's case: 6 m off a wall, flying at it at 45 degrees and 2 m a sample, the straight
    path crosses the wall within 5 samples, while the nearest point of the wall to the horizon's
    end, carried along the relative path, stays 4.24 m away. The row against the whole wall
    measures the room left once the approach (1.41 m a sample) is braked at the rate limit
    (0.25): 6 - 1.25 - 4 = 0.75 m without a lag, and none with the loop lagging 1.5 samples
    (1.5 x 1.41 more). It falls as the approach speeds up (a relaxed solve gains nothing by
    speeding), a vehicle flying along the wall loses nothing, and CasADi's row is numpy's."""
    r = 0.5 + 0.75
    step = 2.0 * np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    first_end, wall = np.array([6.0, -50.0]), np.array([0.0, 100.0])  # the wall x = 6, seen from the vehicle
    assert lookahead_distance(np.array([[6.0, 0.0]]), -step[None], 5)[0] == pytest.approx(6.0 * math.sin(math.pi / 4))

    def row(approach: np.ndarray, lag: float = 0.0) -> float:
        return obstacle_lookahead(first_end[None], approach[None], wall[None], np.array([r]), (0.25, lag))[0]

    assert row(step) == pytest.approx(6.0 - r - 2.0 / (2 * 0.25))
    assert row(step, lag=1.5) == pytest.approx(6.0 - r - 4.0 - 1.5 * math.sqrt(2.0)) and row(step, 1.5) < 0
    assert row(1.5 * step) < row(step) < row(0.5 * step)  # faster is never better
    assert row(np.array([0.0, 2.5])) == pytest.approx(6.0 - r)  # along the wall
    s, d, e = ca.SX.sym("s", 2), ca.SX.sym("d", 2), ca.SX.sym("e", 2)
    f = ca.Function("la", [s, d, e], [symbolic_lookahead(s, d, e, r, (0.25, 1.5))])
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b, c = rng.uniform(-20, 20, 2), rng.uniform(-3, 3, 2), rng.uniform(-30, 30, 2)
        numpy_row = obstacle_lookahead(a[None], b[None], c[None], np.array([r]), (0.25, 1.5))[0]
        assert float(f(a, b, c)) == pytest.approx(numpy_row, abs=1e-2)  # both smoothed at 0 differently


def test_a_moving_obstacle_on_an_arc_stays_within_its_deviation_bound() -> None:
    """A crosser on a quarter circle (eight straight pieces): from every measured sample, its
    constant-velocity prediction is off by at most the bound, over 12 samples; the old margin
    (one corner's worth a sample, capped at 2 m) is exceeded."""
    data = with_crossers(_v_world("arc", steps=200, seed=0), 4, seed=3, speed_mps=(2.0, 2.5))
    sc = parse_scenario(data)
    arc = next(j for j, n in enumerate(sc.moving_obstacles) if len(sc.obstacles[n].path) > 2)
    ob, m = sc.obstacles[sc.moving_obstacles[arc]], moving_obstacles(sc)[arc]
    track = path_positions(ob, np.arange(260))[:, :2]
    worst_old = 0.0
    for b in range(0, 240):
        v = track[b + 1] - track[b]
        for n in range(1, 13):
            if b + n >= len(track):
                break
            off = float(np.linalg.norm(track[b + n] - (track[b] + n * v)))
            assert off <= m.deviation_m(np.array(n), moving=bool(np.any(v))) + 1e-9, (b, n, off)
            worst_old = max(worst_old, off - min(max(m.turn_m, m.start_m, m.stop_m) * n, 2.0))
    assert worst_old > 0.1


def test_a_moving_obstacle_is_a_capsule_back_to_where_it_could_have_stopped() -> None:
    """The agents' view of ``crossing_obstacle``'s sphere, measured 3 samples ago moving at v: at
    step h it is where the prediction puts it or anywhere back along its path to where it was
    measured (a capsule from there back by 3 + p samples of v, the longest), its radius not
    widened (a straight path has no corner ahead)."""
    from ndmpc.control.obstacles import ObstacleView
    from ndmpc.formation.information import Broadcast

    sc = parse_scenario(_world("crossing_obstacle", network={"tau": 3}))
    view = ObstacleView(sc, sc.problem_obstacles)
    sender = next(iter(view.moving))
    v = np.array([0.0, 140.0 / 140.0, 0.0, 0.0])  # 1 m a sample along +y
    news = [Broadcast(sender, 57, np.array([86.0, -40.0, 10.0, 0.0]), np.tile(v, (sc.horizon, 1)))]
    ahead = view.ahead(60, np.array([80.0, -30.0, 10.0, 0.0]), news, sc.fault_ages[1])
    assert ahead.active[0] == 1.0
    np.testing.assert_allclose(ahead.ext[0], -v[:2] * (3 + sc.horizon))  # own heading 0: the earth's axes
    np.testing.assert_allclose(ahead.pos[0, 0], [86.0 - 80.0, -40.0 + 3 * v[1] + 30.0])  # the prediction at k
    np.testing.assert_allclose(ahead.radius[0], 1.0 + sc.safety.d_safe_m)


def test_a_moving_obstacle_silent_for_longer_than_a_loss_explains_has_left_hearing() -> None:
    """An obstacle never falls silent on its own. Over a 10 % lossy network at tau 2, six losses
    in a row have probability 1e-6: silent for more than 3 + 6 samples it is beyond the listen
    radius, wherever it was last heard, while the agent hears its leader; with its own links
    silent (its leader's news old too), what is known stands. Near the radius's edge at its
    stamp (its top speed and the vehicle's a sample), it has left after the worst delay and a
    sample, as a vehicle does."""
    from ndmpc.control.controller import AgentController
    from ndmpc.formation.information import Broadcast

    sc = parse_scenario(_world("crossing_obstacle", network={"tau": 2, "loss": 0.1, "listen_radius_m": 40.0}))
    assert sc.obstacle_silence_samples == 3 + 6
    burst = parse_scenario(_world("crossing_obstacle", network={"burst_enter": 0.01, "burst_leave": 0.5}))
    assert burst.obstacle_silence_samples == 2 + 20  # 0.5 ** 20 < 1e-6 <= 0.5 ** 19
    assert parse_scenario(_world("crossing_obstacle")).obstacle_silence_samples == 2
    ctrl = AgentController(sc, 1)
    sender, m = next(iter(ctrl.obstacle_view.moving.items()))
    own = np.array(sc.vehicle(1).start, float)
    ctrl._own_q[5] = own
    at = lambda d: Broadcast(sender, 5, own + [d, 0.0, 0.0, 0.0], np.zeros((sc.horizon, 4)))  # noqa: E731
    deep, edge = 10.0, 40.0 - sc.speed_xy - m.speed
    assert not ctrl._obstacle_gone(5 + 9, at(deep), hearing=True)  # six losses in a row: a loss
    assert ctrl._obstacle_gone(5 + 10, at(deep), hearing=True)
    assert not ctrl._obstacle_gone(5 + 100, at(deep), hearing=False)  # the agent's own links are down
    assert ctrl._obstacle_gone(5 + 4, at(edge + 0.01), hearing=False)
    assert not ctrl._obstacle_gone(5 + 4, at(edge - 0.01), hearing=True)
    assert not ctrl._obstacle_gone(5 + 3, at(edge + 0.01), hearing=True)  # not silent long enough


def test_the_clearance_is_exact_over_a_cylinders_edge_and_a_floating_walls_underside() -> None:
    """Issue 32's step from (0.5, 0, 11) to (3, 0, 9) past a cylinder of radius 1 whose top is
    at 10 comes within 0.4685 m of its edge (brute force over the segment), not 1.0 m; under a
    wall floating from 12 m to 20 m a vehicle flying level at 10 m is 2 m clear, and one inside
    a solid is negative."""
    data = _world("pillars")
    data["obstacles"] = [
        {"kind": "cylinder", "center": [0.0, 0.0], "radius_m": 1.0, "z_m": [0.0, 10.0]},
        {"kind": "wall", "ends": [[50.0, -5.0], [50.0, 5.0]], "thickness_m": 1.0, "z_m": [12.0, 20.0]},
    ]
    data["vehicles"] = data["vehicles"][:1]
    data["vehicles"][0]["start"] = [-50.0, 0.0, 10.0, 0.0]
    sc = parse_scenario(data)
    q = np.zeros((2, 1, 4))
    q[:, 0, :3] = [[0.5, 0.0, 11.0], [3.0, 0.0, 9.0]]
    t = np.linspace(0, 1, 400001)
    truth = np.min(np.hypot(np.maximum(0.5 + 2.5 * t - 1, 0), np.maximum(11 - 2 * t - 10, 0)))
    assert clearances(sc, q)[0, 0] == pytest.approx(truth, abs=1e-9) and truth == pytest.approx(0.4685, abs=1e-4)
    q[:, 0, :3] = [[48.0, -8.0, 10.0], [52.0, 8.0, 10.0]]  # under the floating wall, across it
    assert clearances(sc, q)[0, 0] == pytest.approx(2.0, abs=1e-9)
    q[:, 0, :3] = [[0.2, 0.0, 9.0], [0.2, 0.0, 9.0]]  # inside the cylinder, 0.8 m from its side, 1 m below its top
    assert clearances(sc, q)[0, 0] == pytest.approx(-0.8)


def test_obstacles_dropped_for_want_of_slots_are_counted_in_the_metrics() -> None:
    sc = parse_scenario(_world("forest", steps=120, options={"obstacle_slots": 1}))  # crossing_obstacle's shape
    rec = simulate(sc)
    ob = compute_metrics(rec, sc, wall_s=0.0)["obstacles"]
    assert ob["dropped"] == int(rec.obstacles_dropped.sum()) > 0
    assert sum(ob["dropped_by_agent"].values()) == ob["dropped"]


# ---- what is said by name ---------------------------------------------------------------------
@pytest.mark.slow  # a whole flight
def test_check_and_the_flight_say_when_the_tightened_formation_cannot_pass_a_gap() -> None:
    """A 5 m gap (4 m between the caps' surfaces) under a declared localisation error of 1.5 m:
    the vehicles need 2 x (0.75 + 1.5) = 4.5 m; ``ndmpc check`` says so before, the flight after
    (``plant.margins.too_narrow``, TOO NARROW in its summary); without the bound, neither."""
    data = with_wall_gap(_v_world("gap", steps=110, seed=0), at=0.3, gap_m=5.0)
    bounded = parse_scenario({**data, "model": {"localisation_m": 1.5}, "plant": {"velocity_lag_s": LAG}})
    said = [w for w in warnings(bounded) if "narrower than" in w]
    assert len(said) == 1 and "obstacles.0 and obstacles.1" in said[0]
    assert not [w for w in warnings(parse_scenario(data)) if "narrower than" in w]
    assert narrow_gaps(parse_scenario(data), 0.0) == []
    m = compute_metrics(simulate(bounded), bounded, wall_s=0.0)
    assert m["plant"]["margins"]["too_narrow"] and "TOO NARROW" in summary(m, out=".")


def test_check_says_when_the_declared_wind_is_beyond_the_vehicles_authority() -> None:
    """2.0 m/s of wind against vehicles of 2.5 m/s behind a V0 of 1 m/s: said, from the model's
    bound or from the plant's mean and gusts; 0.5 m/s: not."""
    said = [w for w in warnings(parse_scenario(_world("pillars", model={"wind_mps": 2.0}))) if "beyond what" in w]
    assert len(said) == 1 and said[0].startswith("model.wind_mps: 2.00 m/s")
    gusty = _world("pillars", plant={"wind": {"mean_mps": [1.0, 0.0, 0.0], "gust_mps": 0.2}})
    assert any(
        w.startswith("plant.wind (mean + 3 gusts' deviations): 1.60 m/s") for w in warnings(parse_scenario(gusty))
    )
    assert not [w for w in warnings(parse_scenario(_world("pillars", model={"wind_mps": 0.5}))) if "beyond what" in w]


def test_the_in_place_band_widens_for_gusts_and_noise_only() -> None:
    calm = parse_scenario(_world("pillars"))
    assert in_place_band(calm) == (0.5, 0.3)
    steady = parse_scenario(_world("pillars", plant={"velocity_lag_s": [2] * 4, "wind": {"mean_mps": [1, 0, 0]}}))
    assert in_place_band(steady) == (0.5, 0.3)
    gusty = parse_scenario(_world("pillars", plant={"wind": {"gust_mps": 0.3, "gust_time_s": 5.0}}))
    change = 0.3 * math.sqrt(1 - math.exp(-2 / 5))
    assert in_place_band(gusty)[0] == pytest.approx(0.5 + 4 * math.sqrt(2) * change * (2 + 0.3 / 0.25))  # tau 1
    noisy = parse_scenario(_world("pillars", plant={"noise": {"position_m": 0.1, "yaw_rad": 0.01}}))
    assert in_place_band(noisy) == pytest.approx((0.5 + 2 * math.sqrt(2) * 0.1, 0.32))


# ---- the paper's claim under a disturbed plant, both ways ------------------------------------
@pytest.mark.slow  # a whole flight
def test_a_crosswind_and_a_lagging_loop_put_the_papers_vehicles_inside_a_pillar_not_the_flown_ones() -> None:
    """Issue 32's first world: pillars, a 0.3 m/s crosswind, a lagging loop, tau 2 (the issue's
    lag was [0.8, 0.8, 0.5, 1] s; the world family's, longer, is used here so that the flight
    shares its compiled problem). Agents that take their command for their velocity (SPEC 1)
    brake late and slide into a pillar; agents that predict what they fly (SPEC 11) keep every
    centre clear of every surface by d_safe / 2, and are all in place at the end."""
    world = {"plant": {"velocity_lag_s": LAG, "wind": {"mean_mps": [0.0, 0.3, 0.0]}}}
    data = _world("pillars", network={"tau": 2}, **world)
    papers = parse_scenario({**data, "model": {"prediction": "commanded"}})
    flown = parse_scenario(data)
    m_paper = compute_metrics(simulate(papers), papers, wall_s=0.0)
    m_flown = compute_metrics(simulate(flown), flown, wall_s=0.0)
    assert m_paper["min_obstacle_clearance_m"] < 0.5 * papers.safety.d_safe_m
    assert m_flown["min_obstacle_clearance_m"] >= 0.5 * flown.safety.d_safe_m
    assert max(e["end_position_m"] for e in m_flown["final_error"].values()) < 0.5
