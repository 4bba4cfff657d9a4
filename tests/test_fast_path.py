"""The fast path (the whole SQP solver generated as C, called through ctypes) against the
in-process CasADi solver and the reference Ipopt, on problems recorded from a real flight."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ndmpc.simulate as simulate_module
from ndmpc.control.solver import CompiledSqp, NlpSolver

from .conftest import make_scenario


@pytest.fixture(scope="module")
def recorded():
    """Every local problem (parameters, warm start) the agents met in 40 paper samples, plus
    problems where the collision constraint binds (an obstacle put 0.15 m inside the radius
    of where vehicle 2's warm start would take it, ahead along its motion)."""
    sc = make_scenario(steps=40)
    problems = []
    holder = {}
    original = simulate_module.make_controllers

    def make(s):
        ctrls = original(s)
        for c in ctrls.values():
            solve = c.solver.solve

            def wrapped(params, x0, lam_x0=None, lam_g0=None, _solve=solve):
                problems.append((params.copy(), x0.copy(), lam_x0, lam_g0))
                return _solve(params, x0, lam_x0, lam_g0)

            c.solver.solve = wrapped
        holder.update(ctrls)
        return ctrls

    simulate_module.make_controllers = make
    try:
        simulate_module.simulate(sc)
    finally:
        simulate_module.make_controllers = original
    problem = holder[2].problem
    sl = problem.slices
    r = sc.collision_radius_m
    for params, x0, lx, lg in list(problems[-25:]):
        p = params.copy()
        others = p[sl["others_d"]].reshape(-1, 4)
        step = x0[:2]
        direction = step / np.linalg.norm(step) if np.linalg.norm(step) > 1e-3 else np.array([1.0, 0.0])
        others[0, :2] = step + (r - 0.15) * direction
        p[sl["others_d"]] = others.ravel()
        problems.append((p, x0.copy(), lx, lg))
    return sc, problem, problems


def active(problem, x: np.ndarray, params: np.ndarray, tol: float = 1e-6) -> set[int]:
    g = np.asarray(ca.Function("g", [problem.x, problem.p], [problem.g])(x, params)).ravel()
    return {i for i in range(g.size) if abs(g[i] - problem.lbg[i]) < tol or abs(g[i] - problem.ubg[i]) < tol}


def test_compiled_solver_equals_in_process_solver(recorded) -> None:
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter)
    slow = NlpSolver(problem, "sqp", sc.solver.max_iter, jit=False)
    for params, x0, lx, lg in problems:
        a, b = fast.solve(params, x0, lx, lg), slow.solve(params, x0, lx, lg)
        assert a.success == b.success
        if a.success:
            np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)


def test_fast_path_against_the_reference_optimum(recorded) -> None:
    """Where both converge, the fast path reaches Ipopt's optimum (cost within 1e-6, relative)
    on most problems, including ones where (25d) and (21) bind.

    Known gap (issue 5): the problem is non-convex in (a, s), and SQP started from a
    component-symmetric (a, s) keeps the symmetry; Ipopt breaks it and sometimes finds a lower
    cost (by up to 0.2 %, with plans a few mm/sample apart). The share asserted here is the
    share seen (about 92 %), so a regression shows.
    """
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter)
    ref = NlpSolver(problem, "ipopt", 500, options={"ipopt": {"tol": 1e-10, "acceptable_tol": 1e-10}})
    same = compared = binding_collision = binding_contraction = 0
    n_rate = 4 * sc.horizon
    for params, x0, lx, lg in problems:
        a = fast.solve(params, x0, lx, lg)
        b = ref.solve(params, x0)
        assert a.success <= b.success  # never a solution where the reference finds none
        if not (a.success and b.success):
            continue  # infeasible (some moved obstacles make (21) so), or the Ipopt retry's case
        compared += 1
        if abs(a.f - b.f) <= 1e-6 * max(1.0, abs(b.f)):
            same += 1
            act = active(problem, a.x, params)
            assert act <= active(problem, b.x, params, tol=1e-5)
            binding_contraction += any(n_rate <= i < n_rate + sc.horizon for i in act)
            binding_collision += any(i >= n_rate + sc.horizon for i in act)
    assert compared >= 0.8 * len(problems)
    assert same >= 0.9 * compared, (same, compared)
    assert binding_contraction >= 10 and binding_collision >= 10
