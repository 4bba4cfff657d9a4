"""Numerical solvers for the local problem: built once, solved warm, status checked.

Two methods share one interface (:class:`NlpSolver`):

- ``sqp``: CasADi ``sqpmethod`` with the DAQP active-set QP solver and the exact Hessian,
  regularised where indefinite (a Gauss-Newton Hessian stalls while collision binds).
- ``ipopt``: the reference interior-point solver with tight tolerances.

With ``jit`` the NLP's derivative functions are generated as C and compiled once into a shared
library, cached on disk by a hash of the problem and the options, so that a flight compiles
at most once per problem shape (agents of one shape share the artefact). :class:`CompiledSqp`
goes further: the whole SQP solver as C, called through ctypes (the agents' fast path).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import subprocess
import sysconfig
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ndmpc.control.problem import LocalProblem, cache_dir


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


def solver_options(method: str, max_iter: int, *, ipopt_defaults: bool = False) -> tuple[str, dict[str, Any]]:
    """CasADi plugin name and options for ``method`` (``sqp`` or ``ipopt``)."""
    if method == "sqp":
        return "sqpmethod", {
            "qpsol": "daqp",
            "qpsol_options": {"error_on_fail": False},
            "hessian_approximation": "exact",
            "convexify_strategy": "eigen-reflect",
            # the default 50 gives up on this Hessian and aborts the solve; the cost of a solve grows
            # with this bound, and 1e4 is where the paper flight stops needing the Ipopt rescue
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
    """A CasADi ``nlpsol`` for one :class:`LocalProblem`, with warm starts.

    Parameters
    ----------
    problem : the parametric NLP.
    method : ``sqp`` or ``ipopt``.
    max_iter : iteration budget per solve.
    jit : compile the NLP functions to C (cached by problem hash).
    options : extra CasADi options merged over the defaults (benchmarks use it).
    plugin : another CasADi nlpsol plugin with ``options`` (benchmarks).
    ipopt_defaults : with ``ipopt``, Ipopt's own default tolerances (the benchmark baseline).
    """

    def __init__(
        self,
        problem: LocalProblem,
        method: str = "sqp",
        max_iter: int = 50,
        *,
        jit: bool = False,
        options: dict[str, Any] | None = None,
        plugin: str | None = None,
        ipopt_defaults: bool = False,
    ) -> None:
        self.problem = problem
        name, opts = solver_options(method, max_iter, ipopt_defaults=ipopt_defaults)
        if plugin is not None:
            name = plugin
        if options:
            opts = _merge(opts, options)
        nlp = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
        if jit:
            library = compiled_nlp(problem, name, opts)
            self._solver = ca.nlpsol("local", name, str(library), opts)
        else:
            self._solver = ca.nlpsol("local", name, nlp, opts)
        self._args = {"lbx": problem.lbx, "ubx": problem.ubx, "lbg": problem.lbg, "ubg": problem.ubg}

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


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _options_digest(plugin: str, opts: dict[str, Any]) -> str:
    return hashlib.sha256((plugin + repr(sorted(opts.items()))).encode()).hexdigest()[:12]


def _compile_cached(stem: str, generate: Callable[[str], None], link: list[str]) -> Path:
    """Build ``<cache>/<stem>.so`` once: ``generate(c_file_name)`` writes the C source into
    the cache folder (the working directory while it runs), then the C compiler links it.

    The stem carries a hash of the problem and the options, so an artefact is reused only for
    the very same problem. A file lock makes concurrent agents (separate processes of one
    flight) compile it once between them, and the library appears atomically.
    """
    root = cache_dir()
    library = root / f"{stem}.so"
    if library.exists():
        return library
    with open(root / f"{stem}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if library.exists():
            return library
        source = root / f"{stem}_{os.getpid()}.c"
        cwd = os.getcwd()
        try:
            os.chdir(root)
            generate(source.name)
        except BaseException:
            source.unlink(missing_ok=True)  # a generator that failed leaves nothing behind
            root.joinpath(source.stem + ".h").unlink(missing_ok=True)
            raise
        finally:
            os.chdir(cwd)
        tmp = root / f"{stem}_{os.getpid()}.so"
        cc = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
        cmd = [cc.split()[0], "-O2", "-fPIC", "-shared", str(source), "-o", str(tmp), *link, "-lm"]
        try:
            subprocess.run(cmd, check=True, capture_output=True, text=True)
        except (OSError, subprocess.CalledProcessError) as err:
            detail = getattr(err, "stderr", "") or str(err)
            raise RuntimeError(f"compiling the local problem failed ({' '.join(cmd)}): {detail}") from None
        finally:
            source.unlink(missing_ok=True)
            root.joinpath(source.stem + ".h").unlink(missing_ok=True)
        os.replace(tmp, library)  # atomic: a reader never sees a half-written library
    return library


def compiled_nlp(problem: LocalProblem, plugin: str, opts: dict[str, Any]) -> Path:
    """The NLP's functions (cost, constraints and their derivatives) as a compiled library,
    which ``nlpsol`` loads instead of evaluating the expressions."""
    nlp = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
    solver = ca.nlpsol("local", plugin, nlp, opts)
    return _compile_cached(f"nlp_{problem.hash()}_{_options_digest(plugin, opts)}",
                           solver.generate_dependencies, [])


# CasADi 3.8's symmetric QR (casadi_cvx_symm_schur, behind the eigen-* convexification) picks
# its active block as "after the leading zeros of the off-diagonal, before the trailing ones".
# When a zero sits inside (a Hessian block that is numerically, not structurally, reducible:
# here the z-inputs decouple from x, y, psi whenever (25d) is slack), the implicit QR step runs
# over the whole span, its Givens chase stops at the zero, and the part above converges only
# linearly under a shift taken from the part below: tens of thousands of iterations where the
# eigenvalues cluster (x and z share their weights). That was the whole p99 tail of the fast
# path. The patch is Golub & Van Loan's Alg. 8.3.3 as written: the active block is the
# bottom-most unreduced one. The trace format (block size, start, offset) is unchanged.
SCHUR_PATCH = "gvl833"
_SCHUR_BLOCK_CASADI = """    p = 0;
    q = 0;
    sp = 0;
    sq = 0;
    for (i=0;i<n-1;++i) {
      if (t_off[n-i-2]==0 && sq==0) {
        q++;
      } else {
        sq = 1;
      }
      if (t_off[i]==0 && sp==0) {
        p++;
      } else {
        sp = 1;
      }
      if (q==n-1) {
        q = n;
        p = 0;
      }
    }
"""
_SCHUR_BLOCK_GVL = """    (void) sp; (void) sq;
    q = 0;
    while (q<n-1 && t_off[n-q-2]==0) q++;
    if (q==n-1) q = n;
    p = 0;
    if (q<n) {
      p = n-q-2;
      while (p>0 && t_off[p-1]!=0) p--;
    }
"""


class SchurPatchMismatch(RuntimeError):
    """The generated code's symmetric QR is not the one :func:`patch_symm_schur` knows."""


def patch_symm_schur(source: str) -> str:
    """Replace CasADi's block selection in the generated symmetric QR by Alg. 8.3.3 (see
    :data:`SCHUR_PATCH`). Refuses a source it does not recognise rather than guessing."""
    count = source.count(_SCHUR_BLOCK_CASADI)
    if count != 1:
        raise SchurPatchMismatch(f"generated solver: expected one casadi_cvx_symm_schur block selection, found {count} "
                                 f"(casadi {ca.__version__}); the patch in ndmpc.control.solver needs updating")
    return source.replace(_SCHUR_BLOCK_CASADI, _SCHUR_BLOCK_GVL)


_LOADED: dict[Path, tuple[ctypes.CDLL, int]] = {}


def _load_generated(library: Path) -> tuple[ctypes.CDLL, int]:
    """Load a generated solver once per process and check out its memory once.

    The generated code keeps a fixed number of memory slots (one); a solve is a pure function
    of its inputs (warm start included), so the agents of one process share the slot, one
    solve at a time (the lock-step loop is single-threaded).
    """
    if library not in _LOADED:
        lib = ctypes.CDLL(str(library))
        lib.local_checkout.restype = ctypes.c_int
        lib.local.restype = ctypes.c_int
        mem = lib.local_checkout()
        if mem < 0:
            raise RuntimeError(f"{library}: the generated solver has no free memory slot")
        _LOADED[library] = (lib, mem)
    return _LOADED[library]


class CompiledSqp:
    """The whole SQP solver (``sqpmethod`` with DAQP, as :func:`solver_options` sets it)
    generated as C by CasADi, compiled once and called through ctypes with preallocated
    buffers: no Python-side argument conversion, no stats dictionary.

    With ``patch_schur`` (the default) the eigen-decomposition inside is corrected
    (:data:`SCHUR_PATCH`): the same algorithm converging where CasADi's stalls, so its
    Hessians, and hence its iterates, agree with the in-process solver's only to the
    convergence tolerance. Without it, it computes what the in-process solver computes,
    operation for operation (a test holds both facts).

    Success is sqpmethod's convergence test applied to the returned point (the generated code
    does not report why it stopped); iteration counts are not reported (``iterations`` is -1).
    """

    def __init__(self, problem: LocalProblem, max_iter: int = 50, *, patch_schur: bool = True) -> None:
        name, opts = solver_options("sqp", max_iter)
        opts = dict(opts)
        nlp = {"x": problem.x, "p": problem.p, "f": problem.f, "g": problem.g}
        casadi_dir = Path(ca.__file__).parent
        stem = f"sqp_{problem.hash()}_{_options_digest(name, opts)}_k2"  # k2: the version of kkt below

        # The generated solver returns 0 also when it stops on its iteration or step-size limit
        # (the in-process one reports those as failures): a second generated function, kkt,
        # measures the returned point and :meth:`solve` judges it. Its outputs:
        # - pr_inf and du_inf, sqpmethod's own test (pr_inf < tol_pr, du_inf < tol_du), the
        #   dual part relative to the largest multiplier: where the yaw-rate limit binds its
        #   multiplier is about 1e4, and the generated solver's multipliers (the last QP's) are
        #   then 1e-7 off in relative terms, which read as du_inf ~ 1e-4 at a point equal to
        #   the in-process solver's to 5e-12 (it judges with its own multipliers);
        # - comp_inf, max |multiplier| x distance to its bound, which sqpmethod does not test
        #   (see solve), against tol_comp, also relative (an active bound met to tol_pr = 1e-9
        #   gives 1e-9 |multiplier|);
        # - the largest |multiplier|, the scale of both.
        # All in C, because the same test in numpy cost more than the solve's median.
        nx = problem.x.shape[0]
        lam_x, lam_g = ca.SX.sym("lam_x", nx), ca.SX.sym("lam_g", problem.g.shape[0])
        grad_lag = ca.gradient(problem.f, problem.x) + ca.mtimes(ca.jacobian(problem.g, problem.x).T, lam_g) + lam_x
        z, lam = ca.vertcat(problem.x, problem.g), ca.vertcat(lam_x, lam_g)
        lbz, ubz = np.concatenate([problem.lbx, problem.lbg]), np.concatenate([problem.ubx, problem.ubg])
        pr = [ca.fmax(float(lo) - z[i], z[i] - float(hi)) for i, (lo, hi) in enumerate(zip(lbz, ubz, strict=True))]
        # a positive multiplier holds the upper bound, a negative one the lower (CasADi's sign)
        comp = [ca.fabs(lam[i]) * ca.if_else(lam[i] > 0, float(hi) - z[i], ca.if_else(lam[i] < 0, z[i] - float(lo), 0))
                for i, (lo, hi) in enumerate(zip(lbz, ubz, strict=True))]
        measures = ca.vertcat(ca.mmax(ca.vertcat(0, *pr)), ca.norm_inf(grad_lag), ca.mmax(ca.vertcat(0, *comp)),
                              ca.fmax(1, ca.norm_inf(lam)))
        kkt = ca.Function("kkt", [problem.x, problem.p, lam_x, lam_g], [measures])
        self.tol_pr, self.tol_du, self.tol_comp = opts["tol_pr"], opts["tol_du"], 1e-7
        self.resolves = 0  # solves that needed a second call (see solve)

        def generator(patch: bool) -> Callable[[str], None]:
            def generate(c_file: str) -> None:
                cg = ca.CodeGenerator(c_file, {"with_header": True})
                cg.add(ca.nlpsol("local", name, nlp, opts))
                cg.add(kkt)
                cg.generate()
                if patch:
                    source = Path(c_file)
                    source.write_text(patch_symm_schur(source.read_text()))
            return generate

        link = [f"-I{casadi_dir / 'include'}", str(casadi_dir / "libdaqpstat.a")]
        library = None
        if patch_schur:
            try:
                library = _compile_cached(f"{stem}_{SCHUR_PATCH}", generator(True), link)
            except SchurPatchMismatch as err:
                # another CasADi: its own code is correct, only slower in the tail; say so
                warnings.warn(f"{err}; the fast path uses CasADi's own eigen-decomposition", RuntimeWarning,
                              stacklevel=2)
        self.patched = library is not None  # whether the eigen-decomposition is the corrected one
        if library is None:
            library = _compile_cached(stem, generator(False), link)
        self._lib, self._mem = _load_generated(library)
        sizes = [ctypes.c_longlong() for _ in range(4)]
        self._lib.local_work(*[ctypes.byref(v) for v in sizes])
        n_arg, n_res, n_iw, n_w = (v.value for v in sizes)
        self._iw = (ctypes.c_longlong * n_iw)()
        self._w = (ctypes.c_double * n_w)()
        nx, ng, npar = problem.x.shape[0], problem.g.shape[0], problem.p.shape[0]
        # inputs x0, p, lbx, ubx, lbg, ubg, lam_x0, lam_g0; outputs x, f, g, lam_x, lam_g, lam_p
        self._in = [np.zeros(nx), np.zeros(npar), problem.lbx.astype(float), problem.ubx.astype(float),
                    problem.lbg.astype(float), problem.ubg.astype(float), np.zeros(nx), np.zeros(ng)]
        self._out = [np.zeros(nx), np.zeros(1), np.zeros(ng), np.zeros(nx), np.zeros(ng), np.zeros(npar)]
        ptr = ctypes.POINTER(ctypes.c_double)
        self._arg = (ptr * n_arg)(*[b.ctypes.data_as(ptr) for b in self._in])
        self._res = (ptr * n_res)(*[b.ctypes.data_as(ptr) for b in self._out])
        # kkt(x, p, lam_x, lam_g) -> (pr_inf, du_inf, comp_inf, scale), reading the solver's outputs in place
        self._kkt_out = np.zeros(4)
        for fn in ("kkt", "kkt_work"):
            getattr(self._lib, fn).restype = ctypes.c_int
        ksz = [ctypes.c_longlong() for _ in range(4)]
        self._lib.kkt_work(*[ctypes.byref(v) for v in ksz])
        self._kkt_iw = (ctypes.c_longlong * max(1, ksz[2].value))()
        self._kkt_w = (ctypes.c_double * max(1, ksz[3].value))()
        kin = [self._out[0], self._in[1], self._out[3], self._out[4]]
        self._kkt_arg = (ptr * max(4, ksz[0].value))(*[b.ctypes.data_as(ptr) for b in kin])
        self._kkt_res = (ptr * max(1, ksz[1].value))(self._kkt_out.ctypes.data_as(ptr))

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
        """As :meth:`NlpSolver.solve`."""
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
        return SolveResult(x=self._out[0].copy(), lam_x=self._out[3].copy(), lam_g=self._out[4].copy(),
                           f=float(self._out[1][0]), success=success, iterations=-1, status=status)
