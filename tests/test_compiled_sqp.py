"""The fast path (the whole SQP solver generated as C, called through ctypes) against the
in-process CasADi solver and the reference Ipopt, on problems recorded from a real flight."""

from __future__ import annotations

import subprocess

import casadi as ca
import numpy as np
import pytest

import ndmpc.control.codegen as codegen
from ndmpc.control.agent import make_agents
from ndmpc.control.artefacts import expressions
from ndmpc.control.codegen import SchurPatchMismatch, cache_dir, patch_symm_schur
from ndmpc.control.compiled_sqp import CompiledSqp
from ndmpc.control.solver import NlpSolver
from ndmpc.flight.local import simulate

from .helpers import make_scenario


@pytest.fixture(scope="module")
def recorded():
    """Every local problem (parameters, warm start) the agents met in 40 paper samples, plus
    problems where the collision constraint binds (an obstacle put 0.15 m inside the radius
    of where vehicle 2's warm start would take it, ahead along its motion)."""
    sc = make_scenario(steps=40)
    problems = []
    agents = make_agents(sc)
    for agent in agents.values():
        solver = agent.controller.solver
        solve = solver.solve

        def wrapped(params, x0, lam_x0=None, lam_g0=None, _solve=solve):
            problems.append((params.copy(), x0.copy(), lam_x0, lam_g0))
            return _solve(params, x0, lam_x0, lam_g0)

        solver.solve = wrapped
    simulate(sc, agents=agents)
    problem = agents[2].controller.problem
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
    sym = expressions(problem)
    g = np.asarray(ca.Function("g", [sym.x, sym.p], [sym.g])(x, params)).ravel()
    return {i for i in range(g.size) if abs(g[i] - problem.lbg[i]) < tol or abs(g[i] - problem.ubg[i]) < tol}


def test_compiled_solver_equals_in_process_solver(recorded) -> None:
    """Unpatched, the generated solver is the in-process one, operation for operation; where
    sqpmethod stopped short of complementarity, the second call goes on to a lower cost."""
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter, patch_schur=False)
    slow = NlpSolver(problem, "sqp", sc.solver.max_iter, jit=False)
    second = 0
    for params, x0, lx, lg in problems:
        a, b = fast.solve(params, x0, lx, lg), slow.solve(params, x0, lx, lg)
        if a.status == "Solve_Succeeded_on_second_call":
            second += 1
            assert b.success and a.f < b.f
            continue
        assert a.success == b.success
        if a.success:
            np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    # the second call acts on this problem set (2 of 225 when written), and stays rare
    assert 1 <= second == fast.resolves <= 0.05 * len(problems)


def test_patched_solver_reaches_the_in_process_optimum(recorded) -> None:
    """With the eigen-decomposition corrected, the iterates differ within the tolerances and
    the optimum does not: the same cost to 1e-6 (relative) wherever both succeed, or a lower
    one where the in-process solver stopped short of complementarity."""
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter)
    slow = NlpSolver(problem, "sqp", sc.solver.max_iter, jit=False)
    both = fast_only = slow_only = 0
    for params, x0, lx, lg in problems:
        a, b = fast.solve(params, x0, lx, lg), slow.solve(params, x0, lx, lg)
        fast_only += a.success and not b.success
        slow_only += b.success and not a.success
        if a.success and b.success:
            both += 1
            if a.status == "Solve_Succeeded_on_second_call":  # went on where b stopped short
                assert a.f <= b.f + 1e-9 * max(1.0, abs(b.f))
                continue
            assert abs(a.f - b.f) <= 1e-6 * max(1.0, abs(b.f))
            np.testing.assert_allclose(a.x[: 4 * sc.horizon], b.x[: 4 * sc.horizon], rtol=0, atol=1e-4)
    # some moved obstacles make (21) infeasible: neither solves those
    assert both >= 0.9 * len(problems) and slow_only <= fast_only, (both, fast_only, slow_only)


def test_a_constraint_value_that_is_not_finite_fails_the_solve(recorded) -> None:
    """A dropped vehicle (active 0) at an absurd distance makes its row of (21) 0 x inf = NaN;
    the generated test's maxima would pass over it, so the solve must still report failure."""
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter)
    params, x0, lx, lg = problems[0]
    assert fast.solve(params, x0, lx, lg).success
    sl = problem.slices
    bad = params.copy()
    bad[sl["others_d"].start] = 1e200  # vehicle l = 0's x displacement
    bad[sl["others_active"].start] = 0.0
    res = fast.solve(bad, x0, lx, lg)
    assert not res.success and np.isfinite(res.x).all()


def test_schur_patch_decomposes_a_numerically_reducible_hessian(tmp_path) -> None:
    """A Hessian block that is structurally dense but numerically block-diagonal (as when the
    z-inputs decouple) with clustered eigenvalues: CasADi's symmetric QR gives up within 50
    iterations; the patched one returns the eigen-reflected matrix (Q |D| Q^T, from numpy)."""
    rng = np.random.default_rng(0)

    def similar(eigs):
        q, _ = np.linalg.qr(rng.normal(size=(len(eigs), len(eigs))))
        m = q @ np.diag(eigs) @ q.T
        return (m + m.T) / 2

    H = np.zeros((6, 6))
    H[:3, :3] = similar([13.0268, 13.0368, -2.0])
    H[3:, 3:] = similar([13.03, 17.6, 1.0])
    sym = ca.MX.sym("H", ca.Sparsity.dense(6, 6))
    fn = ca.Function("cvx", [sym], [ca.convexify(sym, {"strategy": "eigen-reflect", "max_iter_eig": 50})])
    w, V = np.linalg.eigh(H)
    expected = V @ np.diag(np.maximum(np.abs(w), 1e-7)) @ V.T
    for patched in (False, True):
        cg = ca.CodeGenerator(f"cvx_{patched}.c")
        cg.add(fn)
        cg.generate(str(tmp_path) + "/")
        source = tmp_path / f"cvx_{patched}.c"
        if patched:
            source.write_text(patch_symm_schur(source.read_text()))
        library = tmp_path / f"cvx_{patched}.so"
        subprocess.run(["cc", "-O2", "-fPIC", "-shared", str(source), "-o", str(library), "-lm"], check=True)
        compiled = ca.external("cvx", str(library))
        if patched:
            np.testing.assert_allclose(np.asarray(compiled(H)), expected, rtol=0, atol=1e-9)
        else:
            with pytest.raises(RuntimeError, match="Evaluation failed"):
                compiled(H)
    with pytest.raises(SchurPatchMismatch, match="expected one casadi_cvx_symm_schur"):
        patch_symm_schur("int main() { return 0; }")


def test_generated_code_the_patch_does_not_know_falls_back_loudly(recorded, monkeypatch) -> None:
    """Another CasADi's generated QR: the fast path warns and uses CasADi's own code (the
    unpatched solver, operation for operation the in-process one) instead of failing."""
    sc, problem, problems = recorded
    import ndmpc.control.compiled_sqp as compiled_sqp

    monkeypatch.setattr(compiled_sqp, "SCHUR_PATCH", "testunknown")  # a fresh cache entry
    monkeypatch.setattr(codegen, "_SCHUR_BLOCK_CASADI", "no such code")
    with pytest.warns(RuntimeWarning, match="uses CasADi's own eigen-decomposition"):
        fast = CompiledSqp(problem, sc.solver.max_iter)
    assert not fast.patched
    assert not list(cache_dir().glob("*testunknown*.[ch]"))  # the failed generation left nothing
    plain = CompiledSqp(problem, sc.solver.max_iter, patch_schur=False)
    params, x0, lx, lg = problems[0]
    np.testing.assert_array_equal(fast.solve(params, x0, lx, lg).x, plain.solve(params, x0, lx, lg).x)


def test_fast_path_against_the_reference_optimum(recorded) -> None:
    """Where both converge, the fast path reaches Ipopt's optimum (cost within 1e-6, relative,
    the same active constraints), including problems where (25d) and (21) bind.

    Both are local solvers of a problem that is non-convex in (a, s): from the canonical start
    (``auxiliary_warm_start``) both keep ``a`` in one component. Where Ipopt, at its tight
    tolerance, runs out of iterations, the fast path's point must cost no more than Ipopt's.
    """
    sc, problem, problems = recorded
    fast = CompiledSqp(problem, sc.solver.max_iter)
    # bound_relax_factor 0: by default Ipopt relaxes every bound by 1e-8, which, with
    # multipliers of order 100, lowers its cost by 1e-6 relative below the exact problem's
    ref = NlpSolver(
        problem, "ipopt", 500, options={"ipopt": {"tol": 1e-10, "acceptable_tol": 1e-10, "bound_relax_factor": 0.0}}
    )
    same = compared = binding_collision = binding_contraction = ref_stuck = 0
    n_rate = 4 * sc.horizon
    for params, x0, lx, lg in problems:
        a = fast.solve(params, x0, lx, lg)
        b = ref.solve(params, x0)
        if a.success and not b.success:
            assert b.status == "Maximum_Iterations_Exceeded", b.status
            assert a.f <= b.f + 1e-6 * max(1.0, abs(b.f))
            ref_stuck += 1
            continue
        if not (a.success and b.success):
            continue  # infeasible (some moved obstacles make (21) so), or the Ipopt retry's case
        compared += 1
        if abs(a.f - b.f) <= 1e-6 * max(1.0, abs(b.f)):
            same += 1
            act = active(problem, a.x, params)
            assert act <= active(problem, b.x, params, tol=1e-5)
            binding_contraction += any(n_rate <= i < n_rate + sc.horizon for i in act)
            binding_collision += any(i >= n_rate + sc.horizon for i in act)
    print(f"same {same} of {compared}, reference out of iterations {ref_stuck}")
    assert compared >= 0.8 * len(problems) and ref_stuck <= 0.02 * len(problems)
    assert same == compared, (same, compared)
    assert binding_contraction >= 10 and binding_collision >= 10


def test_solvers_of_one_library_share_their_scratch_and_solve_as_alone(recorded) -> None:
    """The agents of one process share the generated solver's work arrays (one pair per
    library): solves interleaved between two solvers, each with its own problems, equal to the
    bit what each computes alone, in order (the scratch carries nothing from call to call)."""
    sc, problem, problems = recorded
    a, b = CompiledSqp(problem, sc.solver.max_iter), CompiledSqp(problem, sc.solver.max_iter)
    assert a._w is b._w and a._iw is b._iw
    alone = [a.solve(*pr) for pr in problems]
    mine, theirs = problems[::2], problems[1::2][::-1]  # b works in another order in between
    interleaved = []
    for n, pr in enumerate(mine):
        interleaved.append(a.solve(*pr))
        if n < len(theirs):
            b.solve(*theirs[n])
    for got, want in zip(interleaved, alone[::2], strict=True):
        assert got.success == want.success and got.status == want.status
        assert np.array_equal(got.x, want.x, equal_nan=True) and np.array_equal(got.lam_g, want.lam_g, equal_nan=True)
