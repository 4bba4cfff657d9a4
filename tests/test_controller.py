"""The agent's controller: each term and constraint of (25) seen to act where it binds, the
fallback of SPEC 3 on an infeasible problem, and the Ipopt retry of a failed SQP solve."""

from __future__ import annotations

import numpy as np
import pytest

from ndmpc.control.controller import AgentController
from ndmpc.formation.information import Broadcast
from ndmpc.model import clip_to_limits, displacement, fallback_plan, formation_update

from .helpers import make_scenario

P = 3


def solo_controller(**overrides) -> AgentController:
    """Vehicle 2 of the paper, solving with Ipopt-rescued SQP, no JIT (quick to build)."""
    sc = make_scenario(solver__jit=False, **overrides)
    return AgentController(sc, 2)


def news_for(ctrl: AgentController, q_leader, others: dict[int, np.ndarray], k: int = 0) -> dict[int, Broadcast]:
    p = ctrl.horizon
    news = {ctrl.policy.leader: Broadcast(ctrl.policy.leader, k - 1, np.asarray(q_leader, float), np.zeros((p, 4)))}
    for vid, q in others.items():
        news[vid] = Broadcast(vid, k - 1, np.asarray(q, float), np.zeros((p, 4)))
    return news


FAR = {
    1: [1000.0, 1000.0, 10, 0],
    3: [-1000.0, 1000.0, 10, 0],
    4: [1000.0, -1000.0, 10, 0],
    5: [-1000.0, -1000.0, 10, 0],
}


def test_rate_and_box_bind_far_from_target() -> None:
    ctrl = solo_controller()
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    leader = [60.0, -10.0, 30.0, 0.0]  # desired offset (10, -10): 50 m too far in x and 20 m low
    others = {k: v for k, v in FAR.items() if k != 1}
    u_applied = np.array([2.4, 0.0, 2.4, 0.0])
    dec = ctrl.decide(0, q_own, u_applied, news_for(ctrl, leader, others))
    assert dec.diagnostics.success
    # box: forward and up saturate at Ts * v_max; rate: at most Ts^2 * a_max from u_applied
    assert dec.plan[:, 0].max() == pytest.approx(2.5, abs=1e-6)
    assert dec.u[2] == pytest.approx(2.5, abs=1e-6)
    assert np.all(np.abs(dec.plan) <= ctrl.u_max + 1e-9)
    ctrl2 = solo_controller()
    dec2 = ctrl2.decide(0, q_own, np.zeros(4), news_for(ctrl2, leader, others))
    assert dec2.u[0] == pytest.approx(0.25, abs=1e-6)  # rate-limited from rest
    steps = np.diff(np.vstack([np.zeros(4), dec2.plan]), axis=0)
    assert np.all(np.abs(steps) <= ctrl2.du_max + 1e-9)
    assert np.any(np.isclose(np.abs(steps), ctrl2.du_max, atol=1e-6))


def test_collision_constraint_binds() -> None:
    """An obstacle vehicle sits just outside the radius in the direction of the target."""
    ctrl = solo_controller()
    r = ctrl.scenario.collision_radius_m
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    leader = [40.0, -10.0, 10.0, 0.0]  # target straight ahead (+x), 30 m away
    obstacle = [r + 0.1, 0.0, 10.0, 0.0]
    others = {3: obstacle, 4: FAR[4], 5: FAR[5]}
    u_applied = np.zeros(4)  # from rest: forward is limited to 0.25 m, and wanted
    dec = ctrl.decide(0, q_own, u_applied, news_for(ctrl, leader, others))
    assert dec.diagnostics.success
    dist = np.hypot(obstacle[0] - dec.u[0], obstacle[1] - dec.u[1])
    assert dist >= r - 1e-6
    assert dist == pytest.approx(r, abs=1e-4)  # active: it would go straight through otherwise
    # without the obstacle the same vehicle moves further forward
    free = solo_controller()
    dec_free = free.decide(0, q_own, u_applied, news_for(free, leader, {3: FAR[3], 4: FAR[4], 5: FAR[5]}))
    assert dec_free.u[0] == pytest.approx(0.25, abs=1e-6)
    assert dec.u[0] < 0.15


def test_contraction_constraint_binds() -> None:
    """With the error far above d_contraction the auxiliary vector is exactly as large as needed."""
    ctrl = solo_controller()
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    leader = [30.0, -10.0, 10.0, 0.0]
    others = {k: v for k, v in FAR.items() if k != 1}
    dec = ctrl.decide(0, q_own, np.zeros(4), news_for(ctrl, leader, others))
    assert dec.diagnostics.success
    x = ctrl._x
    a, s = x[12:16], x[16:]
    d = displacement(np.asarray(leader), q_own)
    slack = []
    for h in range(P):
        d = formation_update(d, dec.plan[h], np.zeros(4))
        e = np.linalg.norm((d - ctrl.policy.d_des)[:3])
        bound = np.linalg.norm(s**h * a) + ctrl.scenario.safety.d_contraction_m
        assert e <= bound + 1e-6
        slack.append(bound - e)
    assert min(slack) == pytest.approx(0.0, abs=1e-5)  # nu |a|^2 pushes a down onto the bound


@pytest.mark.parametrize(
    "weight, measure",
    [
        ("mu", lambda plan, prev: np.abs(plan[:, :3]).sum()),
        ("lambda", lambda plan, prev: np.abs(plan[:-1] - prev[1:]).sum()),
        ("sigma", lambda plan, prev: np.abs(np.diff(plan, axis=0)).sum()),
    ],
)
def test_weights_act(weight: str, measure) -> None:
    """Raising mu shrinks the inputs, lambda pulls the plan to the previous one, sigma smooths it."""
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    leader = [13.0, -12.0, 10.5, 0.02]  # close to the target: nothing saturates
    others = {k: v for k, v in FAR.items() if k != 1}
    prev_plan = np.array([[0.1, 0.1, 0.0, 0.0], [-0.1, 0.1, 0.0, 0.0], [0.1, -0.1, 0.0, 0.0]])
    values = []
    for scale in (1.0, 50.0):
        base = make_scenario().weights
        w = {"mu": base.mu, "lambda": base.lambda_, "sigma": base.sigma}
        w[weight] *= scale
        ctrl = solo_controller(weights__mu=w["mu"], weights__lambda=w["lambda"], weights__sigma=w["sigma"])
        ctrl.plan = prev_plan.copy()
        dec = ctrl.decide(0, q_own, prev_plan[0], news_for(ctrl, leader, others))
        assert dec.diagnostics.success
        values.append(measure(dec.plan, prev_plan))
    assert values[1] < values[0] - 1e-3


def test_fallback_on_infeasible_problem() -> None:
    """Another vehicle on top of this one makes (21) infeasible: the agent applies the next
    element of its previous plan, clipped to box and rate, and counts the fallback."""
    ctrl = solo_controller()
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    prev_plan = np.array([[0.5, 0.0, 0.0, 0.0], [2.0, 0.3, 0.0, 0.01], [0.6, 0.0, 0.0, 0.0]])
    ctrl.plan = prev_plan.copy()
    u_applied = prev_plan[0]
    news = news_for(ctrl, [10.0, -10.0, 10.0, 0.0], {3: [0.5, 0.0, 10.0, 0.0], 4: FAR[4], 5: FAR[5]})
    dec = ctrl.decide(0, q_own, u_applied, news)
    assert not dec.diagnostics.success and dec.diagnostics.fallback
    assert ctrl.stats.failures == 1 and ctrl.stats.fallbacks == 1
    expected = clip_to_limits(prev_plan[1], u_applied, ctrl.u_max, ctrl.du_max)
    np.testing.assert_allclose(dec.u, expected)
    np.testing.assert_allclose(dec.u, [0.75, 0.25, 0.0, 0.005])
    np.testing.assert_allclose(dec.plan, fallback_plan(prev_plan, u_applied, ctrl.u_max, ctrl.du_max))


def test_failed_sqp_is_rescued_by_ipopt_and_counted() -> None:
    """One SQP iteration cannot converge from rest on this problem: the Ipopt retry solves it,
    the decision says so, and the counters show it (no failure, no fallback)."""
    ctrl = solo_controller(solver__max_iter=1)
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    others = {k: v for k, v in FAR.items() if k != 1}
    dec = ctrl.decide(0, q_own, np.zeros(4), news_for(ctrl, [30.0, -10.0, 10.0, 0.0], others))
    assert dec.diagnostics.rescued and dec.diagnostics.success and not dec.diagnostics.fallback
    assert ctrl.stats.rescues == 1 and ctrl.stats.failures == 0 and ctrl.stats.fallbacks == 0
    assert ctrl.stats.statuses.get("rescue:Solve_Succeeded") == 1
    assert np.all(np.abs(dec.plan) <= ctrl.u_max + 1e-12)  # clipped to the box, if it had to be


def test_a_vehicle_silent_since_it_left_hearing_is_no_obstacle() -> None:
    """SPEC 8 without losses: a vehicle within two samples' travel of the listen radius's edge
    at its last stamp, silent for more than the worst delay and a sample, is beyond the
    collision reach now (left out, counted); one deep inside, or silent for less, stands."""
    sc = make_scenario("pair", network={"listen_radius_m": 30.0})
    ctrl = AgentController(sc, 1)
    own = np.array(sc.vehicle(1).start, float)
    ctrl._own_q[5] = own
    edge = 30.0 - 2.0 * sc.speed_xy
    at = lambda d: Broadcast(2, 5, own + [d, 0.0, 0.0, 0.0], np.zeros((sc.horizon, 4)))  # noqa: E731
    late = 5 + sc.worst_delay + 2
    assert ctrl._out_of_hearing(late, at(edge + 0.01))
    assert not ctrl._out_of_hearing(late, at(edge - 0.01))  # its silence is a loss: it stands
    assert not ctrl._out_of_hearing(late - 1, at(edge + 0.01))  # not silent long enough to tell
    never = Broadcast(2, -1, np.array(sc.vehicle(2).start, float), np.zeros((sc.horizon, 4)))  # the prior
    far_start = np.hypot(*(np.array(sc.vehicle(2).start)[:2] - own[:2])) >= edge
    assert ctrl._out_of_hearing(late, never) == far_start
    everyone = AgentController(make_scenario("paper"), 1)  # the paper's formulation: R infinite
    everyone._own_q[5] = own
    assert not everyone._out_of_hearing(late, at(1e4))
