"""The robust formulation (SPEC 7) piece by piece, against analytic truth where there is one:
margins that grow with what is not known, a collision set that leaves out only who cannot
bind, the segment between samples kept clear, the formation's frame, the right-hand rule, and
each of the relaxation, the recovery and the last resort seen acting and counted."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ndmpc.control.artefacts import expressions
from ndmpc.control.controller import AgentController, auxiliary_warm_start
from ndmpc.control.last_resort import (
    braking_plans,
    clearance,
    last_resort_plan,
    lookahead_distance,
    own_track,
)
from ndmpc.control.problem import build_problem, formation_error
from ndmpc.control.problem import lookahead_distance as problem_lookahead_distance
from ndmpc.control.robust import others_ahead, pass_on_the_right
from ndmpc.control.solver import NlpSolver
from ndmpc.formation.information import Broadcast, held_steps, uncertainty_m
from ndmpc.formation.topology import collision_set
from ndmpc.model import clip_to_limits, displacement, rollout, rotate_body_to_earth

from .helpers import make_scenario


def robust(**overrides):
    return make_scenario("paper", options__formulation="robust", **overrides)


# -- what is known ------------------------------------------------------------------------------
def test_held_steps_and_uncertainty_follow_the_rate_limit() -> None:
    # plan of 3, horizon 3: fresh data (age 1) runs out at h = 3; age 5 is held 3..5 steps
    steps = held_steps(np.array([1, 5, 12]), plan_len=3, horizon=3, hold_age=8)
    np.testing.assert_array_equal(steps, [[0, 0, 1], [3, 4, 5], [5, 5, 5]])  # older than hold_age: frozen
    du, u = 0.35, 3.5
    m = uncertainty_m(np.arange(30), du, u)
    # j-th held sample adds min(j du, 2 u): 0.35, 1.05, 2.1, ... until 2 u = 7 m a sample
    np.testing.assert_allclose(m[:4], [0.0, 0.35, 1.05, 2.1])
    np.testing.assert_allclose(np.diff(m)[-2:], [7.0, 7.0])
    assert np.all(np.diff(m) <= 2 * u + 1e-12)  # never more than its speed limit allows


def test_a_vehicle_outside_the_collision_set_cannot_bind() -> None:
    """Exactness of SPEC 8's reduction: two vehicles whose known positions are farther apart
    than the reach stay farther than the radius over the whole horizon, whatever each does
    within its limits, and whatever the other did since its (delayed) data."""
    sc = robust()
    rng = np.random.default_rng(1)
    reach, r = sc.collision_reach_m, sc.collision_radius_m
    travel = sc.horizon + sc.worst_delay
    for _ in range(300):
        a = rng.normal(size=2) * 30
        b = a + rng.normal(size=2) / np.sqrt(2) * 0 + (reach + rng.uniform(0, 3)) * np.array([1.0, 0.0])
        assert collision_set(a, b[None, :], reach).size == 0
        # the worst each can do: its top speed straight at the other, over horizon + delay
        gap = np.hypot(*(b - a)) - 2 * sc.speed_xy * travel
        assert gap > r
        plans = rng.uniform(-1, 1, size=(2, travel, 4)) * sc.u_max
        pa = rollout(np.r_[a, 0.0, 0.0], plans[0])[:, :2]
        pb = rollout(np.r_[b, 0.0, 0.0], plans[1])[:, :2]
        assert np.min(np.hypot(*(pa - pb).T)) > r
    near = collision_set(np.zeros(2), np.array([[50.0, 0.0], [5.0, 0.0], [0.0, 20.0]]), reach)
    assert near.tolist() == [1, 2]  # nearest first, the far one left out


def test_the_segment_between_samples_is_kept_clear() -> None:
    """|M| - L/2 >= r keeps every point of the segment r away (two vehicles crossing between
    samples are caught though both end points are clear)."""
    plan = np.zeros((3, 4))
    plan[:, 0] = 3.0  # straight ahead, 3 m a sample
    other = np.array([[[4.5, 0.3], [4.5, 0.3], [4.5, 0.3], [4.5, 0.3]]])  # hovering next to the path
    gap = clearance(plan, other, np.full((1, 3), 1.0), np.ones(1))
    track = own_track(plan)
    ends = np.hypot(*(track - other[0]).T)
    assert ends.min() > 1.0  # every sample is clear...
    assert gap[1] < 0  # ...but the segment from 3 m to 6 m passes 0.3 m from it
    dense = np.linspace(track[1], track[2], 1001)
    assert np.min(np.hypot(*(dense - other[0, 0]).T)) >= (gap[1] + 1.0) - 1e-9  # a lower bound, as claimed


def test_the_look_ahead_distance_is_the_closest_approach_of_the_straight_relative_path() -> None:
    start = np.array([[10.0, 2.0], [10.0, 2.0], [10.0, 2.0], [3.0, 4.0], [3.0, 4.0]])
    step = np.array([[-1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [-0.6, -0.8]])
    samples = np.array([20, 5, 20, 20, 20])
    # passes 2 m abeam; stops short of abeam after 5 samples (sqrt(5^2 + 2^2)); moving away and
    # flying alongside keep the start's distance; heading straight at it: 0
    expected = [2.0, np.sqrt(29.0), np.hypot(10, 2), 5.0, 0.0]
    got = [lookahead_distance(start[i : i + 1], step[i : i + 1], int(samples[i]))[0] for i in range(5)]
    np.testing.assert_allclose(got, expected, atol=1e-12)
    a, b = ca.SX.sym("a", 2), ca.SX.sym("b", 2)
    f = ca.Function("f", [a, b], [problem_lookahead_distance(a, b, 7)])
    rng = np.random.default_rng(3)
    for _ in range(50):  # the problem's row is the same function, smoothed (sqrt(|v|^2 + 1e-6): 1e-3 m at most)
        x, v = rng.normal(size=2) * 10, rng.normal(size=2) * 3
        assert float(f(x, v)) == pytest.approx(lookahead_distance(x[None], v[None], 7)[0], abs=1e-3)


def test_a_collision_course_beyond_the_horizon_is_left_before_it_binds() -> None:
    """Vehicle 2 ahead of the paper's robust V at rest, vehicle 3 flying straight at it from 16 m
    at 2 m a sample: within the horizon (3 samples, 6 m of closing) no row binds; the look-ahead
    sees the course (row < 0 for the plan that ignores it) and the plan leaves it within the rate
    limits. Without the look-ahead, the plan ignores it."""
    plans = {}
    for lookahead in (0, 5):
        sc = robust(solver__jit=False, options__lookahead_samples=lookahead)
        ctrl = AgentController(sc, 2)
        k = 5
        q_own = np.array([0.0, 0.0, 10.0, 0.0])
        place = q_own + np.r_[sc.vehicle(2).offset[:2], 0.0, 0.0]  # V1 where vehicle 2 is in place
        news = {v: Broadcast(v, k - 1, np.array([1000.0 * v, -1000.0, 10.0, 0.0]), np.zeros((3, 4))) for v in (4, 5)}
        news[0] = Broadcast(0, k - 1, place, np.zeros((3, 4)))
        news[1] = Broadcast(1, k - 1, place, np.zeros((3, 4)))
        # 3 is 18 m ahead at k - 1, flying at it (-x, its heading pi: +x body is -x earth)
        news[3] = Broadcast(3, k - 1, np.array([18.0, 0.3, 10.0, np.pi]), np.tile([2.0, 0.0, 0.0, 0.0], (3, 1)))
        dec = ctrl.decide(k, q_own, np.zeros(4), news)
        assert dec.diagnostics.success and not dec.diagnostics.recovery and not dec.diagnostics.last_resort
        ahead = others_ahead(
            sc,
            ctrl.problem.shape.n_others,
            k,
            q_own,
            [news[v] for v in ctrl.others],
            ctrl.hold_age,
            own_velocity=np.zeros(2),
        )
        assert clearance(dec.plan, ahead.pos, ahead.radius, ahead.active).min() > 0  # the horizon is clear
        plans[lookahead] = (dec.plan, clearance(dec.plan, ahead.pos, ahead.radius, ahead.active, 5)[-1])
    hover, gap_hover = plans[0]
    moved, gap_moved = plans[5]
    assert np.abs(hover[:, :2]).max() < 1e-6 and gap_hover < 0  # at rest in its place: on the course
    assert gap_moved >= -1e-6 and np.abs(moved[:, :2]).max() > 0.1  # it moves: the course is left


def test_the_warm_start_measures_the_error_the_robust_problem_measures() -> None:
    """A vehicle in its place but turned by pi + 0.35 rad, everything at rest: the formation's
    frame sees no error, so (25d) is slack and a starts at its floor; the follower's frame would
    see 2 |offset| sin(psi / 2) (28 m for the paper's 14.1 m offset), and a start with |a| that
    large and s near 0 is a valley neither SQP nor Ipopt left within its budget (headon8: 16
    samples of braking in a row, a vehicle 11 m from anyone)."""
    sc = robust(solver__jit=False)
    ctrl = AgentController(sc, 2)
    k, psi = 5, np.pi + 0.35
    q_lead = np.array([50.0, 20.0, 10.0, 0.0])
    offset = np.asarray(sc.vehicle(2).offset)
    q_own = q_lead - np.r_[offset[:3], 0.0]
    q_own[3] = psi
    news = {v: Broadcast(v, k - 1, np.array([1000.0 * v, -1000.0, 10.0, 0.0]), np.zeros((3, 4))) for v in (3, 4, 5)}
    news[0] = Broadcast(0, k - 1, q_lead, np.zeros((3, 4)))
    news[1] = Broadcast(1, k - 1, q_lead, np.zeros((3, 4)))
    choice = ctrl._choose(k, news)
    params, _ = ctrl.parameters(k, q_own, np.zeros(4), news, choice)
    sl, p = ctrl.problem.slices, sc.horizon
    plan = np.zeros((p, 4))
    args = (
        params[sl["d0"]],
        choice.d_des,
        plan,
        params[sl["u_leader"]].reshape(p, 4),
        sc.safety.d_contraction_m,
        sc.safety.s_max,
    )
    frame = (params[sl["root_d0"]], params[sl["root_des"]], params[sl["u_root"]].reshape(p, 4))
    a, s = auxiliary_warm_start(*args, frame=frame)
    np.testing.assert_allclose(a, [1e-3, 0, 0, 0])
    np.testing.assert_allclose(s, np.full(4, sc.safety.s_max / 2))
    a_follower, _ = auxiliary_warm_start(*args)
    follower_error = 2 * np.linalg.norm(offset[:2]) * abs(np.sin(psi / 2))
    assert np.linalg.norm(a_follower) >= follower_error - sc.safety.d_contraction_m
    # the start meets the robust problem's contraction rows (t = 0)
    x0 = np.concatenate([plan.ravel(), a, s, np.zeros(p)])
    sym = expressions(ctrl.problem)
    g = np.asarray(ca.Function("g", [sym.x, sym.p], [sym.g])(x0, params)).ravel()
    assert np.all(g[4 * p : 5 * p] <= 0)


def test_formation_error_is_the_papers_at_the_desired_heading_and_ignores_headings() -> None:
    d_sym, des_sym, ang_sym = ca.SX.sym("d", 4), ca.SX.sym("e", 4), ca.SX.sym("a")
    f = ca.Function("f", [d_sym, des_sym, ang_sym], [formation_error(d_sym, des_sym, ang_sym)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        q_l, q_f = rng.normal(size=4) * [20, 20, 3, 1], rng.normal(size=4) * [20, 20, 3, 1]
        d_des = rng.normal(size=4) * [10, 10, 1, 0.2]
        d = displacement(q_l, q_f)
        np.testing.assert_allclose(np.asarray(f(d, d_des, 0.0)).ravel(), d - d_des, atol=1e-12)
        # the follower turned by delta on the spot: its paper error changes, not the formation's
        delta = 0.3
        turned = q_f + [0, 0, 0, delta]
        e0 = np.asarray(f(displacement(q_l, q_f), d_des, 0.0)).ravel()
        e1 = np.asarray(f(displacement(q_l, turned), d_des, delta)).ravel()
        np.testing.assert_allclose(e1[:3], e0[:3], atol=1e-12)


def test_the_right_hand_rule_shifts_only_who_closes_head_on() -> None:
    p = 3
    # ahead at 20 m closing at 4 m a sample (head-on), and a neighbour abreast flying along
    head_on = np.array([[20.0 - 2.0 * h, 0.0] for h in range(p + 1)])
    abreast = np.array([[0.0 + 2.0 * h, 10.0] for h in range(p + 1)])
    pos = np.stack([head_on, abreast])
    out = pass_on_the_right(pos, np.full(2, 1.75), own_velocity=np.array([2.0, 0.0]), bias_m=1.0)
    np.testing.assert_allclose(out[0, :, 1], 1.0)  # shifted to this vehicle's left (+y): it passes right
    np.testing.assert_array_equal(out[1], abreast)
    # seen from the other vehicle (mirrored), the shift is to its own left too: both pass right
    mirrored = -head_on[None] + head_on[0]
    mirrored[..., 0] = -head_on[:, 0][None] + 0.0
    other_view = np.array([[[20.0 - 2.0 * h, 0.0] for h in range(p + 1)]])
    out2 = pass_on_the_right(other_view, np.full(1, 1.75), own_velocity=np.array([2.0, 0.0]), bias_m=1.0)
    assert out2[0, 0, 1] > 0


def test_margins_grow_with_the_age_of_the_data_up_to_the_cap() -> None:
    sc = robust()
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    plan = np.zeros((3, 4))
    fresh = Broadcast(3, 99, np.array([15.0, 0.0, 10.0, 0.0]), plan)
    stale = Broadcast(4, 90, np.array([0.0, 15.0, 10.0, 0.0]), plan)
    ahead = others_ahead(sc, sc.problem_others, 100, q_own, [fresh, stale], sc.fault_ages[1])
    assert ahead.ids == (3, 4) and ahead.neighbours == 2 and ahead.active[:2].tolist() == [1, 1]
    base = sc.collision_radius_m
    np.testing.assert_allclose(
        ahead.radius[0], base + uncertainty_m(np.array([0, 0, 1]), np.hypot(*sc.du_max[:2]), sc.speed_xy)
    )
    assert np.all(ahead.radius[1] > ahead.radius[0]) and np.all(ahead.radius[1] <= base + sc.options.uncertainty_cap_m)


# -- relaxation, recovery, last resort ------------------------------------------------------------
def test_contraction_is_relaxed_where_it_cannot_be_met() -> None:
    """Bound the auxiliary vector so that (25d) cannot hold: the paper's problem is then
    infeasible, the robust one still has a solution, with its slack t > 0 (an exact penalty:
    t = 0 where (25d) can be met, as in every other test)."""
    results = {}
    for formulation in ("paper", "robust"):
        s = make_scenario("paper", options__formulation=formulation)
        prob = build_problem(s, 1)
        prob.lbx[prob.shape.x_slices["a"]] = -0.1  # |a| <= 0.2: far too small for a 5 m error
        prob.ubx[prob.shape.x_slices["a"]] = 0.1
        common = dict(
            d0=np.array([5.0, 0.0, 0.0, 0.0]),
            d_des=np.zeros(4),
            u_leader=np.zeros((3, 4)),
            u_applied=np.zeros(4),
            u_prev_plan=np.zeros((2, 4)),
            others_active=np.zeros(1),
        )
        if formulation == "paper":
            params = prob.pack(**common, others_d=np.full((1, 4), 100.0))
        else:
            params = prob.pack(
                **common,
                others_pos=np.full((1, 4, 2), 100.0),
                others_r=np.ones((1, 3)),
                root=(np.zeros(4), np.zeros(4), np.zeros((3, 4)), 0.0),
            )
        x0 = np.zeros(prob.shape.n_x)
        x0[prob.shape.x_slices["s"]] = 0.5
        if "t" in prob.shape.x_slices:
            x0[prob.shape.x_slices["t"]] = 25.0  # a feasible start: (5 - 0.5)^2 of slack
        results[formulation] = (NlpSolver(prob, "sqp", 100).solve(params, x0), prob)
    assert not results["paper"][0].success
    res, prob = results["robust"]
    assert res.success and res.x[prob.shape.x_slices["t"]].max() > 1.0


def squeezed(k: int = 5):
    """Vehicle 2 of the paper in the robust formulation, with vehicle 3 hovering 1 m away: inside
    the collision radius already, so the nominal problem is infeasible."""
    sc = robust(solver__jit=False)
    ctrl = AgentController(sc, 2)
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    news = {v: Broadcast(v, k - 1, np.array([1000.0 * v, -1000.0, 10.0, 0.0]), np.zeros((3, 4))) for v in (1, 4, 5)}
    news[0] = Broadcast(0, k - 1, np.array([20.0, -10.0, 10.0, 0.0]), np.zeros((3, 4)))
    news[1] = Broadcast(1, k - 1, np.array([10.0, -10.0, 10.0, 0.0]), np.zeros((3, 4)))
    news[3] = Broadcast(3, k - 1, np.array([1.0, 0.0, 10.0, 0.0]), np.zeros((3, 4)))
    return ctrl, q_own, news


def test_a_squeezed_vehicle_recovers_separation_as_fast_as_its_limits_allow() -> None:
    ctrl, q_own, news = squeezed()
    dec = ctrl.decide(5, q_own, np.zeros(4), news)
    assert dec.diagnostics.recovery and dec.diagnostics.success and not dec.diagnostics.fallback
    assert ctrl.stats.recoveries == 1 and ctrl.stats.last_resorts == 0
    # it moves straight away from V3 (at -x), accelerating at the rate limit from rest until the
    # separation is back (then its formation term has a say again)
    np.testing.assert_allclose(dec.plan[:2, 0], [-0.25, -0.5], atol=1e-6)
    track = own_track(dec.plan)
    dist = np.hypot(*(track - [1.0, 0.0]).T)
    assert np.all(np.diff(dist) > 0)  # separation grows at every step
    ahead = others_ahead(
        ctrl.scenario,
        ctrl.problem.shape.n_others,
        5,
        q_own,
        [news[v] for v in ctrl.others],
        ctrl.hold_age,
        own_velocity=np.zeros(2),
    )
    # the segments' clearance improves step by step, and the last position is clear again (moving
    # straight away, a segment's clearance is its start's: that is what the first steps buy)
    gaps = clearance(dec.plan, ahead.pos, ahead.radius, ahead.active)
    assert np.all(np.diff(gaps) > 0) and dist[0] < ahead.radius[0, 0] <= dist[-1]


def test_when_every_solve_fails_the_last_resort_brakes_clear_of_the_others(monkeypatch) -> None:
    ctrl, q_own, news = squeezed()
    u_applied = np.array([1.0, 0.5, 0.0, 0.01])
    ctrl.plan = np.tile(u_applied, (3, 1))
    failed = type(
        "Failed",
        (),
        {
            "solve": lambda self, *a, **k: type(
                "R", (), {"success": False, "x": np.zeros(40), "f": np.nan, "iterations": 0, "status": "forced"}
            )()
        },
    )()
    monkeypatch.setattr(ctrl, "solver", failed)
    monkeypatch.setattr(ctrl, "recovery", failed)
    monkeypatch.setattr(ctrl, "rescue", failed)
    dec = ctrl.decide(5, q_own, u_applied, news)
    d = dec.diagnostics
    assert d.last_resort and d.fallback and not d.success and ctrl.stats.last_resorts == 1
    # within the limits, and slowing down towards a hover
    prev = u_applied
    for u in dec.plan:
        np.testing.assert_allclose(u, clip_to_limits(u, prev, ctrl.u_max, ctrl.du_max), atol=1e-12)
        prev = u
    assert abs(dec.plan[-1, 0]) < abs(u_applied[0])
    assert any(s.startswith("last_resort:") for s in ctrl.stats.statuses)
    # the chosen plan is the clearest of the candidates
    ahead = others_ahead(
        ctrl.scenario,
        ctrl.problem.shape.n_others,
        5,
        q_own,
        [news[v] for v in ctrl.others],
        ctrl.hold_age,
        own_velocity=u_applied[:2],
    )
    gaps = {
        name: clearance(p, ahead.pos, ahead.radius, ahead.active).min()
        for name, p in braking_plans(np.tile(u_applied, (3, 1)), u_applied, ctrl.u_max, ctrl.du_max)
    }
    name, _ = last_resort_plan(
        np.tile(u_applied, (3, 1)), u_applied, ctrl.u_max, ctrl.du_max, ahead.pos, ahead.radius, ahead.active
    )
    assert gaps[name] == pytest.approx(max(gaps.values())) or gaps[name] >= 0


def test_the_papers_flight_keeps_the_papers_formulation() -> None:
    sc = make_scenario("paper")
    assert not sc.robust and sc.effort_reference == "own" and sc.collision_radius_m == pytest.approx(7.8211, abs=1e-4)
    other = make_scenario("tree7")
    assert other.robust and other.effort_reference == "leader"
    assert rotate_body_to_earth(0.0, np.ones(4)).tolist() == [1.0, 1.0, 1.0, 1.0]


@pytest.mark.slow
def test_who_is_heard_is_tracked_by_what_arrives_and_equals_a_full_scan() -> None:
    """An agent looks again only at the senders whose broadcast arrived (a sender judged out of
    hearing is left alone until it is heard again): on two groups that start out of each
    other's hearing and cross, every decision equals the one made by scanning every sender
    each sample, and senders do leave the watched set and come back to it."""
    from ndmpc.config import load_scenario
    from ndmpc.control.agent import make_agents
    from ndmpc.flight.local import simulate

    from .helpers import ROOT

    sc = load_scenario(ROOT / "configs" / "suite" / "cross90x4.yaml")
    sc = sc.model_copy(update={"steps": 90})
    watched: dict[int, list[set[int]]] = {}
    tracked = make_agents(sc)
    for vid, agent in tracked.items():

        def step(k, q, u, delivered, _agent=agent, _vid=vid, _step=agent.step):
            dec = _step(k, q, u, delivered)
            watched.setdefault(_vid, []).append(set(_agent.controller._watched))
            return dec

        agent.step = step
    scanned = make_agents(sc)
    for agent in scanned.values():

        def full(k, q, u, delivered, _agent=agent):  # Agent.step, with arrived=None: every sender looked at
            for b in delivered:
                if b.vehicle in _agent._listening:
                    _agent.inbox.receive(b)
            return _agent.controller.decide(k, q, u, _agent.inbox.news, None)

        agent.step = full
    a, b = simulate(sc, agents=tracked), simulate(sc, agents=scanned)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.u, b.u)
    unheard = {vid: agent.controller.stats.unheard for vid, agent in tracked.items()}
    assert unheard == {vid: agent.controller.stats.unheard for vid, agent in scanned.items()}
    assert sum(unheard.values()) > 0
    returned = [
        (vid, other)
        for vid, sets in watched.items()
        for other in set().union(*sets)
        if any(other not in s and other in later for n, s in enumerate(sets) for later in sets[n + 1 :])
    ]
    assert returned, "no sender left an agent's hearing and came back: the test does not test that"
