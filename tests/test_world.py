"""The world beyond the model (SPEC 9, 10): obstacles in the scenario, their geometry, the
plant's lag, wind and noise, the agents' filter, and flights through the shipped world
scenarios (also perturbed: the verdicts hold for starts a hair away)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from ndmpc.config import ConfigError, parse_scenario
from ndmpc.control.estimator import LocalisationFilter
from ndmpc.flight.local import simulate
from ndmpc.model.obstacles import clearances, point_segment_distance, segment_segment_distance
from ndmpc.output.metrics import compute_metrics
from ndmpc.plant.disturbance import Disturbances
from ndmpc.scenarios import world_family, world_scenarios
from ndmpc.suite.criteria import judge
from ndmpc.suite.perturb import perturb

WORLD = {**world_scenarios(), **world_family()}


def _with(name: str, **changes) -> dict:
    data = copy.deepcopy(WORLD[name])
    data.update(changes)
    return data


# ---- the file format: refused by name -------------------------------------------------------
@pytest.mark.parametrize(
    ("obstacle", "says"),
    [
        ({"kind": "cylinder", "center": [40.0, 5.0], "radius_m": -1.0}, "obstacles.0.radius_m"),
        ({"kind": "cylinder", "center": [40.0, 5.0, 1.0, 2.0], "radius_m": 1.0}, "obstacles.0.center"),
        ({"kind": "sphere", "center": [40.0, 5.0], "radius_m": 1.0}, "placed by 3 coordinates"),
        ({"kind": "cylinder", "radius_m": 1.0}, "either center (static) or path (moving)"),
        (
            {"kind": "sphere", "radius_m": 1.0, "path": [{"step": 5, "at": [0, 9, 9]}, {"step": 5, "at": [1, 9, 9]}]},
            "steps must increase",
        ),
        ({"kind": "wall", "ends": [[1.0, 2.0], [1.0, 2.0]], "thickness_m": 1.0}, "two ends must differ"),
        ({"kind": "wall", "ends": [[1.0, 2.0], [3.0, 2.0]], "thickness_m": 1.0, "radius_m": 1.0}, "radius_m"),
        ({"kind": "cylinder", "center": [40.0, float("nan")], "radius_m": 1.0}, "obstacles.0.center"),
        ({"kind": "cylinder", "center": [40.0, 5.0], "radius_m": 1.0, "z_m": [5.0, 1.0]}, "top must be above"),
        ({"kind": "cube", "center": [40.0, 5.0], "radius_m": 1.0}, "obstacles.0.kind"),
    ],
)
def test_a_bad_obstacle_is_refused_by_name(obstacle: dict, says: str) -> None:
    with pytest.raises(ConfigError, match=says.replace("(", r"\(").replace(")", r"\)")):
        parse_scenario(_with("pillars", obstacles=[obstacle]), source="t")


def test_an_obstacle_over_a_vehicle_start_and_the_paper_formulation_are_refused() -> None:
    start = WORLD["pillars"]["vehicles"][2]["start"]
    over = {"kind": "cylinder", "center": start[:2], "radius_m": 0.5}
    with pytest.raises(ConfigError, match=r"obstacles.0: vehicle 3 starts .* closer than its own radius"):
        parse_scenario(_with("pillars", obstacles=[over]))
    high = {"kind": "cylinder", "center": start[:2], "radius_m": 0.5, "z_m": [50.0, 60.0]}
    assert parse_scenario(_with("pillars", obstacles=[high])).problem_obstacles == 1  # above it: fine
    with pytest.raises(ConfigError, match="paper formulation has no obstacle constraints"):
        parse_scenario(_with("pillars", options={"formulation": "paper"}))
    with pytest.raises(ConfigError, match="plant: velocity_lag_s: every time constant"):
        parse_scenario(_with("windy", plant={"velocity_lag_s": [1.0, -1.0, 0.0, 0.0]}))
    with pytest.raises(ConfigError, match=r"plant\.noise\.position_m"):
        parse_scenario(_with("windy", plant={"noise": {"position_m": -0.1}}))


# ---- geometry against closed forms ----------------------------------------------------------
def test_distances_to_segments_match_closed_forms() -> None:
    assert point_segment_distance(np.array([3.0, 4.0]), np.zeros(2)) == pytest.approx(5.0)
    assert point_segment_distance(np.array([1.0, 2.0]), np.array([4.0, 0.0])) == pytest.approx(2.0)
    assert point_segment_distance(np.array([-3.0, 4.0]), np.array([4.0, 0.0])) == pytest.approx(5.0)
    p0, p1 = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    assert segment_segment_distance(p0, p1, np.array([1.0, -1.0]), np.array([0.0, 2.0])) == 0.0  # crossing
    assert segment_segment_distance(p0, p1, np.array([1.0, 0.5]), np.array([0.0, 2.0])) == pytest.approx(0.5)
    assert segment_segment_distance(p0, p1, np.array([3.0, 1.0]), np.zeros(2)) == pytest.approx(math.sqrt(2))


def test_the_flight_clearance_sees_between_samples() -> None:
    """A vehicle flying past a pillar of radius 1 at the origin from (-1, 2) to (1, 2) in one
    sample: 1.236 m at the samples, 1.0 m at the closest point in between; above a cylinder's
    top the distance is three-dimensional; to a sphere it is too; to a wall, from its capsule."""
    data = _with(
        "pillars",
        obstacles=[
            {"kind": "cylinder", "center": [0.0, 0.0], "radius_m": 1.0, "z_m": [0.0, 10.0]},
            {"kind": "sphere", "center": [100.0, 0.0, 10.0], "radius_m": 2.0},
            {"kind": "wall", "ends": [[200.0, -5.0], [200.0, 5.0]], "thickness_m": 1.0},
        ],
    )
    data["vehicles"] = data["vehicles"][:1]
    for v in data["vehicles"]:
        v["start"] = [-50.0, 0.0, 10.0, 0.0]
    sc = parse_scenario(data)
    q = np.zeros((2, 1, 4))
    q[:, 0, :3] = [[-1.0, 2.0, 5.0], [1.0, 2.0, 5.0]]
    c = clearances(sc, q)
    assert c[1, 0] == pytest.approx(math.sqrt(5) - 1)
    assert c[0, 0] == pytest.approx(1.0)  # the segment to the next sample
    q[:, 0, :3] = [[0.0, 4.0, 13.0], [0.0, 4.0, 13.0]]  # 3 m above the top, 3 m out from the side
    assert clearances(sc, q)[1, 0] == pytest.approx(math.hypot(3.0, 3.0))
    q[:, 0, :3] = [[100.0, 0.0, 15.0], [100.0, 0.0, 15.0]]  # 5 m above the sphere's centre
    assert clearances(sc, q)[1, 0] == pytest.approx(3.0)
    q[:, 0, :3] = [[197.0, 7.0, 10.0], [197.0, 7.0, 10.0]]  # past the wall's end: the round cap
    assert clearances(sc, q)[1, 0] == pytest.approx(math.hypot(3.0, 2.0) - 0.5)


# ---- the plant and the filter against analytic truth ----------------------------------------
def test_the_velocity_lag_is_a_first_order_step_response() -> None:
    sc = parse_scenario(_with("windy", plant={"velocity_lag_s": [2.0, 0.0, 1.0, 4.0]}))
    dist = Disturbances(sc)
    u = np.tile([0.5, 0.4, 0.3, 0.02], (len(sc.vehicles) + 1, 1))
    n = 5
    for _ in range(n):
        flown = dist.flown_velocity(u)
    alpha = 1 - np.exp(-sc.sample_time_s / np.array([2.0, 1.0, 1.0, 4.0]))
    alpha[1] = 1.0  # no lag on that axis
    np.testing.assert_allclose(flown[1], u[1] * (1 - (1 - alpha) ** n), rtol=1e-12)
    np.testing.assert_array_equal(flown[0], u[0])  # V0 is no vehicle


def test_the_wind_is_its_mean_plus_stationary_gusts_and_the_noise_is_as_declared() -> None:
    sc = parse_scenario(
        _with(
            "windy",
            plant={
                "wind": {"mean_mps": [0.3, -0.2, 0.1], "gust_mps": 0.5, "gust_time_s": 4.0},
                "noise": {"position_m": 0.2, "yaw_rad": 0.01, "bias_m": [0.1, 0.0, 0.0]},
            },
        )
    )
    dist = Disturbances(sc)
    w = np.array([dist.wind(k) for k in range(40000)])
    np.testing.assert_allclose(w.mean(axis=0), [0.3, -0.2, 0.1], atol=0.05)
    np.testing.assert_allclose(w.std(axis=0), 0.5, rtol=0.08)
    lag1 = np.mean((w[1:, 0] - 0.3) * (w[:-1, 0] - 0.3)) / np.var(w[:, 0])
    assert lag1 == pytest.approx(math.exp(-1 / 4.0), abs=0.03)  # the gusts' correlation time
    q = np.zeros((len(sc.vehicles) + 1, 4))
    told = np.array([dist.measured(k, q) for k in range(4000)])
    np.testing.assert_array_equal(told[:, 0], 0.0)  # V0's row exact
    np.testing.assert_allclose(told[:, 1:, 0].mean(), 0.1, atol=0.01)
    np.testing.assert_allclose(told[:, 1:, 1].std(), 0.2, rtol=0.03)
    np.testing.assert_allclose(told[:, 1:, 3].std(), 0.01, rtol=0.03)
    np.testing.assert_array_equal(Disturbances(sc).measured(17, q), dist.measured(17, q))  # seeded per sample


def test_the_filter_learns_a_constant_drift_exactly() -> None:
    f = LocalisationFilter(np.zeros(4), (0.3, 0.05))
    q, drift, u = np.zeros(4), np.array([0.2, -0.1, 0.05]), np.array([1.0, 0.0, 0.0, 0.01])
    from ndmpc.model import step

    for _ in range(300):
        est = f.update(q, u)
        q = step(q, u)
        q[:3] += drift
    np.testing.assert_allclose(f.drift, drift, atol=1e-9)
    prev = q.copy()
    est = f.update(q, u)  # and the configuration, to the same digits
    np.testing.assert_allclose(est, prev, atol=1e-9)


# ---- flights through the shipped world ------------------------------------------------------
@pytest.mark.slow  # a whole flight
@pytest.mark.parametrize("name", ["pillars", "wall_gap", "crossing_obstacle", "windy"])
@pytest.mark.parametrize("variant", [0, 1])
def test_the_shipped_world_is_flown_safely_and_the_formation_reforms(name: str, variant: int) -> None:
    """Variant 0 as written, 1 every start moved by a seeded hair (suite.perturb): no vehicle
    within d_safe of another, none within d_safe/2 of an obstacle's surface (at or between
    samples), every follower within 0.5 m and 0.3 rad over the last 10 samples, under 1 % of
    the solves a last resort (the suite's criteria)."""
    data = WORLD[name] if variant == 0 else perturb(WORLD[name], variant)
    sc = parse_scenario(data)
    rec = simulate(sc)
    m = compute_metrics(rec, sc, wall_s=0.0)
    verdict = judge(m, sc)
    assert verdict["passed"], (verdict, m["min_obstacle_clearance_m"], m["final_error"])
    assert m["min_obstacle_clearance_m"] >= 0.5 * sc.safety.d_safe_m
    for e in m["final_error"].values():
        assert e["end_position_m"] <= 0.5 and e["end_yaw_rad"] <= 0.3  # in place, even in windy's gusts
    assert rec.last_resort.sum() < 0.01 * rec.last_resort.size
    if name == "wall_gap":  # the gap is narrower than the V: some must have queued through it
        assert sum(m["obstacles"]["detour_samples"].values()) > 0
    if name == "windy":
        assert m["plant"]["disturbed"] and m["plant"]["localisation_rms_m"] > 0.1


@pytest.mark.slow  # a whole flight
def test_agents_that_take_their_command_for_their_velocity_miss_their_places_in_the_wind() -> None:
    """What happens when the paper's assumption does not hold: the same world, the agents
    taking what they are told for the truth and their command for their velocity (SPEC 1's
    model); the flown prediction, even without the filter's estimate of the position (``raw``),
    cancels the wind and puts them back in their places (SPEC 11)."""
    papers = parse_scenario(_with("windy", options={}, model={"prediction": "commanded"}))
    m = compute_metrics(simulate(papers), papers, wall_s=0.0)
    assert max(e["end_position_m"] for e in m["final_error"].values()) > 0.5
    flown = parse_scenario(_with("windy", options={"localisation": "raw"}))
    m = compute_metrics(simulate(flown), flown, wall_s=0.0)
    assert flown.flown and max(e["end_position_m"] for e in m["final_error"].values()) < 0.5


#: a few of the world family (SPEC 11), each a different hazard: pillars in every disturbance at
#: once, the wall's gap over a delayed lossy network, the crossers (an arc, head-on, faster than
#: the vehicles) with the loop's lag and the noise, the corridor entered in a column with a lag
FAMILY = ["pillars-all", "wall_gap-all-tau2-loss10", "crossers-all", "corridor-lag"]


@pytest.mark.slow  # a whole flight
@pytest.mark.parametrize("name", FAMILY)
@pytest.mark.parametrize("variant", [0, 1])
def test_the_world_family_is_flown_safely_and_the_formation_reforms(name: str, variant: int) -> None:
    """The suite's verdict (:func:`ndmpc.suite.criteria.judge`) on a few of the world family,
    as written and with every start moved by a seeded hair: no centre within d_safe / 2 of an
    obstacle at or between samples, no pair within d_safe, every follower back in its place
    (within the band the world's gusts and noise allow), rarely a last resort."""
    data = WORLD[name] if variant == 0 else perturb(WORLD[name], variant)
    sc = parse_scenario(data)
    rec = simulate(sc)
    m = compute_metrics(rec, sc, wall_s=0.0)
    verdict = judge(m, sc)
    assert verdict["passed"], (verdict, m["min_obstacle_clearance_m"], m["min_separation_m"], m["final_error"])
    assert sc.flown and m["plant"]["margins"]["margin_m"]["max"] > 0


def test_a_place_inside_an_obstacle_all_flight_long_is_refused_by_name() -> None:
    """V2's place runs along y = 30 (its offset asks for it) beside a wall laid on that line for
    the whole path: it can never be reached; both flights and ``ndmpc check`` refuse it."""
    data = _with("pillars", obstacles=[{"kind": "wall", "ends": [[-60.0, 30.0], [400.0, 30.0]], "thickness_m": 2.0}])
    data["vehicles"][1]["offset"] = [10.0, -30.0, 0.0, 0.0]  # V2 (leader V1 at y = 0): its place at y = 30
    sc = parse_scenario(data)
    with pytest.raises(ConfigError, match=r"obstacles\.0: V2's place in the formation lies inside it at every sample"):
        simulate(sc)


def test_a_forest_is_scattered_off_v0s_path_and_sweeps_vary_the_plant() -> None:
    from ndmpc.scenarios import grid_scenario, leader_path, with_forest
    from ndmpc.suite.sources import _set

    data = with_forest(grid_scenario(25, steps=200), 30, seed=3)
    sc = parse_scenario(data)
    assert len(sc.obstacles) >= 20
    path = leader_path(data)
    for ob in sc.obstacles:
        assert np.min(np.hypot(path[:, 0] - ob.center[0], path[:, 1] - ob.center[1])) - ob.radius_m >= 3.0
    windy = parse_scenario(_set(_set(_set(copy.deepcopy(WORLD["pillars"]), "wind", 0.5), "lag", 1.0), "noise", 0.2))
    assert windy.plant.wind.mean_mps == pytest.approx([0.0, 0.5, 0.0])  # V0 starts heading +x: a crosswind
    assert windy.plant.velocity_lag_s == [1.0] * 4 and windy.plant.noise.position_m == 0.2
    gusty = parse_scenario(_set(copy.deepcopy(WORLD["pillars"]), "plant.wind.gust_mps", 0.3))
    assert gusty.plant.wind.gust_mps == 0.3


def test_fig3_draws_the_obstacles() -> None:
    from ndmpc.output.plots import figure3

    sc = parse_scenario(_with("wall_gap", steps=5))
    fig = figure3(simulate(sc), scenario=sc)
    ax_yx, ax_xz = fig.axes[:2]
    assert len(ax_yx.patches) == 2 and len(ax_xz.patches) == 2  # the two walls, in both projections
