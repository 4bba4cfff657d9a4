"""The local problem (25): every cost term and constraint, against an independent numpy
transcription of SPEC section 3 (``tests/test_controller.py`` sees each act where it binds)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ndmpc.control.problem import S_REGULARISATION, build_problem
from ndmpc.model import formation_update, rotate_body_to_earth

from .helpers import make_scenario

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
        expected = (
            spec_cost(
                sc, x, par["d0"], par["d_des"], par["u_leader"], par["u_applied"], par["u_prev_plan"], effort_reference
            )
            + reg
        )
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
