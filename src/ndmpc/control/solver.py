"""Numerical solvers for the local problem: built once, solved warm, status checked.

Two methods share one interface (:class:`NlpSolver`):

- ``sqp``: CasADi ``sqpmethod`` with the DAQP active-set QP solver and the exact Hessian,
  regularised where indefinite (a Gauss-Newton Hessian stalls while collision binds).
- ``ipopt``: the reference interior-point solver with tight tolerances.

With ``jit`` the NLP's derivative functions are generated as C and compiled once into a shared
library (:mod:`ndmpc.control.codegen`). :class:`ndmpc.control.compiled_sqp.CompiledSqp` goes
further: the whole SQP solver as C, called through ctypes (the agents' fast path).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ndmpc.control.artefacts import expressions
from ndmpc.control.codegen import compiled_nlp
from ndmpc.control.layout import ProblemLayout

if TYPE_CHECKING:
    import casadi as ca


@dataclass
class SolveResult:
    """One solve: primal ``x`` (n_x,), multipliers, success flag, iterations and status text."""

    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    f: float
    success: bool
    iterations: int
    status: str


class LocalSolver(Protocol):
    """What the controller asks of a solver (:class:`NlpSolver`, or the compiled fast path
    :class:`ndmpc.control.compiled_sqp.CompiledSqp`)."""

    def solve(
        self, params: np.ndarray, x0: np.ndarray, lam_x0: np.ndarray | None = None, lam_g0: np.ndarray | None = None
    ) -> SolveResult:
        """Solve from the warm start ``x0`` (n_x,) with parameters ``params`` (n_p,) and, when
        given, warm multipliers; never raises on a failed solve (``success`` says)."""
        ...


def solver_options(method: str, max_iter: int, *, ipopt_defaults: bool = False) -> tuple[str, dict[str, Any]]:
    """CasADi plugin name and options for ``method`` (``sqp`` or ``ipopt``)."""
    if method == "sqp":
        return "sqpmethod", {
            "qpsol": "daqp",
            "qpsol_options": {"error_on_fail": False},
            "hessian_approximation": "exact",
            "convexify_strategy": "eigen-reflect",
            # the default 50 gives up on this Hessian and aborts the solve: CasADi's own symmetric
            # QR (the in-process solver's) can need thousands of iterations where eigenvalues
            # cluster (see codegen.SCHUR_PATCH, which the compiled fast path uses instead)
            "max_iter_eig": 10000,
            "max_iter": max_iter,
            "tol_pr": 1e-9,
            "tol_du": 1e-6,
            "min_step_size": 1e-10,
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "error_on_fail": False,
        }
    if method == "ipopt":
        ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes"}
        if not ipopt_defaults:
            ipopt |= {"tol": 1e-8, "acceptable_tol": 1e-8, "max_iter": max(max_iter, 200)}
        return "ipopt", {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
    raise ValueError(f"unknown solver method {method!r}")


class NlpSolver:
    """A CasADi ``nlpsol`` for one local problem, with warm starts.

    Parameters
    ----------
    problem : the parametric NLP (a :class:`~ndmpc.control.layout.ProblemLayout` will do with
        ``jit`` and its library cached: CasADi is then imported at the first solve, not before).
    method : ``sqp`` or ``ipopt``.
    max_iter : iteration budget per solve.
    jit : compile the NLP functions to C (cached by problem hash).
    options : extra CasADi options merged over the defaults (benchmarks use it).
    plugin : another CasADi nlpsol plugin with ``options`` (benchmarks).
    ipopt_defaults : with ``ipopt``, Ipopt's own default tolerances (the benchmark baseline).
    lazy : build CasADi's solver at the first solve, not now (its library is compiled now).
    """

    def __init__(
        self,
        problem: ProblemLayout,
        method: str = "sqp",
        max_iter: int = 50,
        *,
        jit: bool = False,
        options: dict[str, Any] | None = None,
        plugin: str | None = None,
        ipopt_defaults: bool = False,
        lazy: bool = False,
    ) -> None:
        self.problem = problem
        name, opts = solver_options(method, max_iter, ipopt_defaults=ipopt_defaults)
        if plugin is not None:
            name = plugin
        if options:
            opts = merge_options(opts, options)
        self._name, self._opts = name, opts
        # with jit the library is compiled (or found in the cache) now, never mid-flight
        self._library = str(compiled_nlp(problem, name, opts)) if jit else None
        self.lazy = lazy
        self._built: ca.Function | None = None if lazy else self._make()
        self._args = {"lbx": problem.lbx, "ubx": problem.ubx, "lbg": problem.lbg, "ubg": problem.ubg}

    def _make(self) -> ca.Function:
        import casadi as ca  # here, not at import: an agent process that never needs it never loads it

        if self._library is not None:
            return ca.nlpsol("local", self._name, self._library, self._opts)
        sym = expressions(self.problem)
        return ca.nlpsol("local", self._name, {"x": sym.x, "p": sym.p, "f": sym.f, "g": sym.g}, self._opts)

    @property
    def built(self) -> bool:
        """Whether CasADi's solver exists yet (with ``lazy``: whether it was ever asked)."""
        return self._built is not None

    @property
    def _solver(self) -> ca.Function:
        """The CasADi solver; with ``lazy``, built at the first solve (a rescue solver most
        flights never call costs no memory then)."""
        if self._built is None:
            self._built = self._make()
        return self._built

    def solve(
        self,
        params: np.ndarray,
        x0: np.ndarray,
        lam_x0: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
    ) -> SolveResult:
        """Solve from the warm start ``x0`` (and multipliers); never raises on solver failure."""
        args = dict(self._args, p=params, x0=x0)
        if lam_x0 is not None:
            args["lam_x0"] = lam_x0
        if lam_g0 is not None:
            args["lam_g0"] = lam_g0
        sol = self._solver(**args)
        try:
            stats = self._solver.stats()
        except RuntimeError:
            # CasADi 3.8's sqpmethod cannot report some exits (a null status string when
            # the convexification's eigen-decomposition gives up): count it as a failure.
            stats = {"success": False, "return_status": "status_unavailable"}
        x = np.asarray(sol["x"]).ravel()
        success = bool(stats.get("success", False)) and bool(np.all(np.isfinite(x)))
        status = str(stats.get("return_status", ""))
        if not success and status == "Solve_Succeeded":
            # sqpmethod can exit through a failed QP with a stale return_status
            status = str(stats.get("unified_return_status", "failed"))
        return SolveResult(
            x=x,
            lam_x=np.asarray(sol["lam_x"]).ravel(),
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            f=float(sol["f"]),
            success=success,
            iterations=int(stats.get("iter_count", -1)),
            status=status,
        )


def merge_options(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge_options(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
