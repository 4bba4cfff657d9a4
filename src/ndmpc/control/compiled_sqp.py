"""The agents' fast path: the whole SQP solver generated as C, called through ctypes."""

from __future__ import annotations

import ctypes
import importlib.util
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ndmpc.control.artefacts import expressions
from ndmpc.control.codegen import (
    SCHUR_PATCH,
    SchurPatchMismatch,
    compile_cached,
    load_generated,
    options_digest,
    patch_symm_schur,
)
from ndmpc.control.layout import ProblemLayout
from ndmpc.control.solver import SolveResult, solver_options

if TYPE_CHECKING:
    import casadi as ca

    from ndmpc.control.problem import LocalProblem


class CompiledSqp:
    """The whole SQP solver (``sqpmethod`` with DAQP, as :func:`~ndmpc.control.solver.solver_options` sets it)
    generated as C by CasADi, compiled once and called through ctypes with preallocated
    buffers: no Python-side argument conversion, no stats dictionary.

    With ``patch_schur`` (the default) the eigen-decomposition inside is corrected
    (:data:`~ndmpc.control.codegen.SCHUR_PATCH`): the same algorithm converging where CasADi's stalls, so its
    Hessians, and hence its iterates, agree with the in-process solver's only to the
    convergence tolerance. Without it, it computes what the in-process solver computes,
    operation for operation (a test holds both facts).

    Success is sqpmethod's convergence test applied to the returned point (the generated code
    does not report why it stopped); iteration counts are not reported (``iterations`` is -1).
    """

    def __init__(self, problem: ProblemLayout, max_iter: int = 50, *, patch_schur: bool = True) -> None:
        name, opts = solver_options("sqp", max_iter)
        self.tol_pr, self.tol_du, self.tol_comp = opts["tol_pr"], opts["tol_du"], 1e-7
        self.resolves = 0  # solves that needed a second call (see solve)
        library, self.patched = _build(problem, name, opts, patch_schur)
        self._lib, self._mem = load_generated(library)
        self._library = library
        self._bind_solver(problem)
        self._bind_kkt()

    def _bind_solver(self, problem: ProblemLayout) -> None:
        """Preallocated work and argument buffers of the generated solver ``local``."""
        sizes = [ctypes.c_longlong() for _ in range(4)]
        self._lib.local_work(*[ctypes.byref(v) for v in sizes])
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        self._iw, self._w = _scratch(self._library, "local", n_iw, n_w)
        nx, ng, npar = problem.n_x, problem.n_g, problem.n_p
        # inputs x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0; outputs x, f, g, lam_x, lam_g, lam_p
        self._in = [
            np.zeros(nx),
            np.zeros(npar),
            problem.lbx.astype(float),
            problem.ubx.astype(float),
            problem.lbg.astype(float),
            problem.ubg.astype(float),
            np.zeros(nx),
            np.zeros(ng),
        ]
        self._out = [np.zeros(nx), np.zeros(1), np.zeros(ng), np.zeros(nx), np.zeros(ng), np.zeros(npar)]
        self._arg = (_PTR * n_arg)(*[b.ctypes.data_as(_PTR) for b in self._in])
        self._res = (_PTR * n_res)(*[b.ctypes.data_as(_PTR) for b in self._out])

    def _bind_kkt(self) -> None:
        """kkt(x, p, lam_x, lam_g) -> (pr_inf, du_inf, comp_inf, scale), reading the solver's
        outputs in place (see :func:`kkt_function`)."""
        self._kkt_out = np.zeros(4)
        for fn in ("kkt", "kkt_work"):
            getattr(self._lib, fn).restype = ctypes.c_int
        ksz = [ctypes.c_longlong() for _ in range(4)]
        self._lib.kkt_work(*[ctypes.byref(v) for v in ksz])
        self._kkt_iw, self._kkt_w = _scratch(self._library, "kkt", max(1, ksz[2].value), max(1, ksz[3].value))
        kin = [self._out[0], self._in[1], self._out[3], self._out[4]]
        self._kkt_arg = (_PTR * max(4, ksz[0].value))(*[b.ctypes.data_as(_PTR) for b in kin])
        self._kkt_res = (_PTR * max(1, ksz[1].value))(self._kkt_out.ctypes.data_as(_PTR))

    def _run(self, x0: np.ndarray, lam_x0: np.ndarray | None, lam_g0: np.ndarray | None) -> tuple[int, bool, bool]:
        """One call of the generated solver (the parameters already in place); returns its flag,
        sqpmethod's convergence test on the output and whether complementarity holds."""
        self._in[0][:] = x0
        self._in[6][:] = 0.0 if lam_x0 is None else lam_x0
        self._in[7][:] = 0.0 if lam_g0 is None else lam_g0
        flag = self._lib.local(self._arg, self._res, self._iw, self._w, self._mem)
        # kkt's maxima are C's fmax, which passes over NaN: a point whose x or g is not finite
        # (g is NaN where a dropped vehicle's row is 0 x inf) is judged here, and fails
        if flag != 0 or not (np.isfinite(self._out[0]).all() and np.isfinite(self._out[2]).all()):
            return flag, False, False
        self._lib.kkt(self._kkt_arg, self._kkt_res, self._kkt_iw, self._kkt_w, 0)
        pr_inf, du_inf, comp_inf, scale = self._kkt_out
        return flag, bool(pr_inf < self.tol_pr and du_inf < self.tol_du * scale), bool(comp_inf < self.tol_comp * scale)

    def solve(
        self,
        params: np.ndarray,
        x0: np.ndarray,
        lam_x0: np.ndarray | None = None,
        lam_g0: np.ndarray | None = None,
    ) -> SolveResult:
        """As :meth:`~ndmpc.control.solver.NlpSolver.solve`."""
        self._in[1][:] = params
        flag, success, complementary = self._run(x0, lam_x0, lam_g0)
        status = "Solve_Succeeded"
        if success and not complementary:
            # sqpmethod's test has no complementarity: it can stop where a multiplier still
            # holds a constraint that the last step left slack (seen with s, whose curvature is
            # only the 1e-3 regularisation). Started again from that point with cold
            # multipliers, its first QP finds the active set again. Counted in the status.
            self.resolves += 1
            status = "Solve_Succeeded_on_second_call"
            flag, success, complementary = self._run(self._out[0].copy(), None, None)
        success = success and complementary
        if not success:
            status = f"failed (generated solver returned {flag}{'' if flag else ', not converged'})"
        return SolveResult(
            x=self._out[0].copy(),
            lam_x=self._out[3].copy(),
            lam_g=self._out[4].copy(),
            f=float(self._out[1][0]),
            success=success,
            iterations=-1,
            status=status,
        )


_PTR = ctypes.POINTER(ctypes.c_double)
_SCRATCH: dict[tuple[Path, str], tuple[ctypes.Array, ctypes.Array]] = {}


def _scratch(library: Path, function: str, n_iw: int, n_w: int) -> tuple[ctypes.Array, ctypes.Array]:
    """The integer and real work arrays of a generated function, one pair per process and
    library (as its memory slot, :func:`~ndmpc.control.codegen.load_generated`): a call's
    scratch, never read before it is written, so the agents of one process share it, one call
    at a time (one pair per solver would cost megabytes an agent: docs/DESIGN.md, Solvers)."""
    key = (library, function)
    if key not in _SCRATCH:
        _SCRATCH[key] = ((ctypes.c_longlong * n_iw)(), (ctypes.c_double * n_w)())
    return _SCRATCH[key]


KKT_VERSION = "k2"  # in the artefact's name: the version of kkt_function's outputs


def kkt_function(problem: LocalProblem) -> ca.Function:
    """``kkt(x, p, lam_x, lam_g)``: four measures of a returned point, for :meth:`CompiledSqp.solve`.

    The generated solver returns 0 also when it stops on its iteration or step-size limit (the
    in-process one reports those as failures), so this second generated function measures the
    point and the solve is judged on it. Its outputs:

    - pr_inf and du_inf, sqpmethod's own test (pr_inf < tol_pr, du_inf < tol_du), the dual part
      relative to the largest multiplier: where the yaw-rate limit binds its multiplier is about
      1e4, and the generated solver's multipliers (the last QP's) are then 1e-7 off in relative
      terms, which read as du_inf ~ 1e-4 at a point equal to the in-process solver's to 5e-12
      (it judges with its own multipliers);
    - comp_inf, max ``|multiplier|`` x distance to its bound, which sqpmethod does not test (see
      :meth:`CompiledSqp.solve`), against tol_comp, also relative (an active bound met to
      tol_pr = 1e-9 gives 1e-9 ``|multiplier|``);
    - the largest ``|multiplier|``, the scale of both.

    All in C, because the same test in numpy cost more than the solve's median.
    """
    import casadi as ca

    nx = problem.x.shape[0]
    lam_x, lam_g = ca.SX.sym("lam_x", nx), ca.SX.sym("lam_g", problem.g.shape[0])
    grad_lag = ca.gradient(problem.f, problem.x) + ca.mtimes(ca.jacobian(problem.g, problem.x).T, lam_g) + lam_x
    z, lam = ca.vertcat(problem.x, problem.g), ca.vertcat(lam_x, lam_g)
    lbz, ubz = np.concatenate([problem.lbx, problem.lbg]), np.concatenate([problem.ubx, problem.ubg])
    pr = [ca.fmax(float(lo) - z[i], z[i] - float(hi)) for i, (lo, hi) in enumerate(zip(lbz, ubz, strict=True))]
    # a positive multiplier holds the upper bound, a negative one the lower (CasADi's sign)
    comp = [
        ca.fabs(lam[i]) * ca.if_else(lam[i] > 0, float(hi) - z[i], ca.if_else(lam[i] < 0, z[i] - float(lo), 0))
        for i, (lo, hi) in enumerate(zip(lbz, ubz, strict=True))
    ]
    measures = ca.vertcat(
        ca.mmax(ca.vertcat(0, *pr)), ca.norm_inf(grad_lag), ca.mmax(ca.vertcat(0, *comp)), ca.fmax(1, ca.norm_inf(lam))
    )
    return ca.Function("kkt", [problem.x, problem.p, lam_x, lam_g], [measures])


def _build(problem: ProblemLayout, name: str, opts: dict, patch_schur: bool) -> tuple[Path, bool]:
    """The compiled library of the solver and :func:`kkt_function` (from the cache when there:
    then neither CasADi nor the problem's expressions are needed), and whether its
    eigen-decomposition is the corrected one."""
    stem = f"sqp_{problem.digest}_{options_digest(name, opts)}_{KKT_VERSION}"

    def generator(patch: bool) -> Callable[[str], None]:
        def generate(c_file: str) -> None:
            import casadi as ca

            sym = expressions(problem)
            nlp = {"x": sym.x, "p": sym.p, "f": sym.f, "g": sym.g}
            cg = ca.CodeGenerator(c_file, {"with_header": True})
            cg.add(ca.nlpsol("local", name, nlp, opts))
            cg.add(kkt_function(sym))
            cg.generate()
            if patch:
                source = Path(c_file)
                source.write_text(patch_symm_schur(source.read_text()))

        return generate

    # CasADi's headers and DAQP, found without importing CasADi (only a miss compiles)
    spec = importlib.util.find_spec("casadi")
    if spec is None or spec.origin is None:
        raise RuntimeError("the compiled solver needs the casadi package (its headers and DAQP); install it")
    casadi_dir = Path(spec.origin).parent
    link = [f"-I{casadi_dir / 'include'}", str(casadi_dir / "libdaqpstat.a")]
    if patch_schur:
        try:
            return compile_cached(f"{stem}_{SCHUR_PATCH}", generator(True), link), True
        except SchurPatchMismatch as err:
            # another CasADi: its own code is correct, only slower in the tail; say so
            warnings.warn(f"{err}; the fast path uses CasADi's own eigen-decomposition", RuntimeWarning, stacklevel=3)
    return compile_cached(stem, generator(False), link), False
