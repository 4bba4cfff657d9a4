"""The local problem (25): every cost term and constraint, against an independent numpy
transcription of SPEC section 3, and each seen to act where it binds."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ndmpc.control.controller import AgentController, clip_to_limits, fallback_plan
from ndmpc.control.information import Broadcast
from ndmpc.control.problem import S_REGULARISATION, build_problem
from ndmpc.model import displacement, formation_update, rotate_body_to_earth

from .conftest import make_scenario

P = 3


def spec_cost(sc, x, d0, d_des, u_lead, u_applied, u_prev_plan, effort_reference="own"):
    """Cost (24) written straight from SPEC section 3, in numpy."""
    w = sc.weights
    rho = np.asarray(w.rho)
    U, a, s = x[: 4 * P].reshape(P, 4), x[4 * P : 4 * P + 4], x[4 * P + 4 :]
    J, d = 0.0, d0
    for h in range(1, P + 1):
        u = U[h - 1]
        effort = u - rotate_body_to_earth(d[3], u_lead[h - 1]) if effort_reference == "leader" else u
        d = formation_update(d, u, u_lead[h - 1])
        e = d - d_des
        J += rho[0] * e[0] ** 2 + rho[1] * e[1] ** 2 + rho[2] * e[2] ** 2 + rho[3] * np.sin(e[3] / 2) ** 2
        J += w.nu * np.sum((s ** (h - 1) * a) ** 2) + w.mu * np.sum(effort**2)
        prev = u_applied if h == 1 else U[h - 2]
        J += w.sigma * np.sum((u - prev) ** 2)
        if h <= P - 1:
            J += w.lambda_ * np.sum((u - u_prev_plan[h - 1]) ** 2)
    return J


def random_params(rng, n_others):
    return dict(
        d0=rng.normal(scale=[10, 10, 3, 0.5]),
        d_des=rng.normal(scale=[10, 10, 1, 0.1]),
        u_leader=rng.normal(scale=[1, 1, 0.5, 0.05], size=(P, 4)),
        u_applied=rng.normal(scale=[1, 1, 0.5, 0.05]),
        u_prev_plan=rng.normal(scale=[1, 1, 0.5, 0.05], size=(P - 1, 4)),
        others_d=rng.normal(scale=15, size=(n_others, 4)),
        others_active=np.ones(n_others),
        others_u=rng.normal(size=(n_others, P, 4)),
    )


@pytest.mark.parametrize("effort_reference", ["own", "leader"])
def test_cost_matches_spec(effort_reference: str) -> None:
    sc = make_scenario(options__effort_reference=effort_reference)
    prob = build_problem(sc, 4)
    F = ca.Function("F", [prob.x, prob.p], [prob.f, prob.g])
    rng = np.random.default_rng(2)
    for _ in range(10):
        par = random_params(rng, 4)
        x = np.concatenate([rng.normal(size=4 * P), rng.normal(size=4), rng.uniform(0, 0.99, 4)])
        f, _ = F(x, prob.pack(**par))
        reg = S_REGULARISATION * np.sum((x[-4:] - sc.safety.s_max / 2) ** 2)
        expected = spec_cost(sc, x, par["d0"], par["d_des"], par["u_leader"], par["u_applied"],
                             par["u_prev_plan"], effort_reference) + reg
        assert float(f) == pytest.approx(expected, rel=1e-12, abs=1e-9)


def test_constraints_match_spec() -> None:
    """Rate (25g), contraction (25d) and the one-step collision (21) of SPEC section 3."""
    sc = make_scenario()
    prob = build_problem(sc, 4)
    F = ca.Function("F", [prob.x, prob.p], [prob.g])
    rng = np.random.default_rng(3)
    par = random_params(rng, 4)
    x = np.concatenate([rng.normal(size=4 * P), rng.normal(size=4), rng.uniform(0, 0.99, 4)])
    g = np.asarray(F(x, prob.pack(**par))).ravel()
    U, a, s = x[:12].reshape(P, 4), x[12:16], x[16:]
    rate = np.concatenate([U[0] - par["u_applied"], U[1] - U[0], U[2] - U[1]])
    np.testing.assert_allclose(g[:12], rate, atol=1e-12)
    d = par["d0"]
    for h in range(P):
        d = formation_update(d, U[h], par["u_leader"][h])
        e = np.linalg.norm((d - par["d_des"])[:3])
        excess = max(0.0, e - sc.safety.d_contraction_m)
        # g <= 0  <=>  |e| <= |S^h a| + d_contraction
        assert g[12 + h] == pytest.approx(excess**2 - np.sum((s**h * a) ** 2), rel=1e-9, abs=1e-9)
        assert (g[12 + h] <= 0) == (e <= np.linalg.norm(s**h * a) + sc.safety.d_contraction_m)
    r = sc.collision_radius_m
    for l in range(4):
        rel = par["others_d"][l, :2] - U[0, :2]
        assert g[15 + l] == pytest.approx(rel @ rel - r**2, rel=1e-12)
    assert r == pytest.approx(0.75 + np.sqrt(2) * 5.0)
    # bounds: box (25f) and 0 <= s <= s_max (25c)
    np.testing.assert_allclose(prob.ubx[:12], np.tile([2.5, 2.5, 2.5, 0.075], 3))
    np.testing.assert_allclose(prob.ubx[16:], 0.99)
    np.testing.assert_allclose(prob.lbx[16:], 0.0)
    np.testing.assert_allclose(prob.ubg[:12], np.tile([0.25, 0.25, 0.25, 0.005], 3))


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


FAR = {1: [1000.0, 1000.0, 10, 0], 3: [-1000.0, 1000.0, 10, 0], 4: [1000.0, -1000.0, 10, 0], 5: [-1000.0, -1000.0, 10, 0]}


def test_rate_and_box_bind_far_from_target() -> None:
    ctrl = solo_controller()
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    leader = [60.0, -10.0, 30.0, 0.0]  # desired offset (10, -10): 50 m too far in x and 20 m low
    others = {k: v for k, v in FAR.items() if k != 1}
    u_applied = np.array([2.4, 0.0, 2.4, 0.0])
    dec = ctrl.decide(0, q_own, u_applied, news_for(ctrl, leader, others))
    assert dec.success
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
    assert dec.success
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
    assert dec.success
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


@pytest.mark.parametrize("weight, measure", [
    ("mu", lambda plan, prev: np.abs(plan[:, :3]).sum()),
    ("lambda", lambda plan, prev: np.abs(plan[:-1] - prev[1:]).sum()),
    ("sigma", lambda plan, prev: np.abs(np.diff(plan, axis=0)).sum()),
])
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
        assert dec.success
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
    assert not dec.success and dec.fallback
    assert ctrl.stats.failures == 1 and ctrl.stats.fallbacks == 1
    expected = clip_to_limits(prev_plan[1], u_applied, ctrl.u_max, ctrl.du_max)
    np.testing.assert_allclose(dec.u, expected)
    np.testing.assert_allclose(dec.u, [0.75, 0.25, 0.0, 0.005])
    np.testing.assert_allclose(dec.plan, fallback_plan(prev_plan, u_applied, ctrl.u_max, ctrl.du_max))


def test_horizon_collision_option_builds_constraints_per_step() -> None:
    sc = make_scenario(options__collision="horizon")
    prob = build_problem(sc, 4)
    assert prob.g.shape[0] == 12 + 3 + 4 * 3
    F = ca.Function("F", [prob.x, prob.p], [prob.g])
    rng = np.random.default_rng(5)
    par = random_params(rng, 4)
    par["others_u"] = np.zeros((4, P, 4))
    x = np.concatenate([np.zeros(12), np.ones(4), np.full(4, 0.5)])
    g = np.asarray(F(x, prob.pack(**par))).ravel()
    r = sc.safety.d_safe_m + sc.options.horizon_margin_m
    # nobody moves: every step's constraint is the current distance
    for l in range(4):
        dist2 = np.sum(par["others_d"][l, :2] ** 2)
        np.testing.assert_allclose(g[15 + 3 * l : 18 + 3 * l], dist2 - r**2, rtol=1e-12)


def test_failed_sqp_is_rescued_by_ipopt_and_counted() -> None:
    """One SQP iteration cannot converge from rest on this problem: the Ipopt retry solves it,
    the decision says so, and the counters show it (no failure, no fallback)."""
    ctrl = solo_controller(solver__max_iter=1)
    q_own = np.array([0.0, 0.0, 10.0, 0.0])
    others = {k: v for k, v in FAR.items() if k != 1}
    dec = ctrl.decide(0, q_own, np.zeros(4), news_for(ctrl, [30.0, -10.0, 10.0, 0.0], others))
    assert dec.rescued and dec.success and not dec.fallback
    assert ctrl.stats.rescues == 1 and ctrl.stats.failures == 0 and ctrl.stats.fallbacks == 0
    assert ctrl.stats.statuses.get("rescue:Solve_Succeeded") == 1
    assert np.all(np.abs(dec.plan) <= ctrl.u_max + 1e-12)  # clipped to the box, if it had to be
