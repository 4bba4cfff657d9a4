"""Generated C for the local problem, compiled once and cached on disk.

A flight compiles at most once per problem shape: artefacts live in :func:`cache_dir`, named by
a hash of the problem and the solver options, built under a file lock (concurrent agents of
one flight compile once between them) and appearing atomically. Also here: the correction of
CasADi's generated symmetric QR (:func:`patch_symm_schur`) and the loading of a generated
solver (:func:`load_generated`).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ndmpc import env
from ndmpc.control.artefacts import expressions
from ndmpc.control.layout import ProblemLayout
from ndmpc.provenance import C_FLAGS, c_compiler

FLAGS_TAG = hashlib.sha256(" ".join(C_FLAGS).encode()).hexdigest()[:8]  # in every artefact's name


def cache_dir() -> Path:
    """Where compiled solvers are kept (``$NDMPC_CACHE`` or ``~/.cache/ndmpc``), created."""
    path = env.cache_root()
    path.mkdir(parents=True, exist_ok=True)
    return path


def options_digest(plugin: str, opts: dict[str, Any]) -> str:
    return hashlib.sha256((plugin + repr(sorted(opts.items()))).encode()).hexdigest()[:12]


def compile_cached(stem: str, generate: Callable[[str], None], link: list[str]) -> Path:
    """Build ``<cache>/<stem>.so`` once: ``generate(c_file_name)`` writes the C source into
    the cache folder (the working directory while it runs), then the C compiler links it.

    The stem carries a hash of the problem and the options, so an artefact is reused only for
    the very same problem. A file lock makes concurrent agents (separate processes of one
    flight) compile it once between them, and the library appears atomically.
    """
    root = cache_dir()
    stem = f"{stem}_{FLAGS_TAG}"  # a library built with other flags is another artefact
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
        cmd = [c_compiler(), *C_FLAGS, str(source), "-o", str(tmp), *link, "-lm"]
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


def compiled_nlp(problem: ProblemLayout, plugin: str, opts: dict[str, Any]) -> Path:
    """The NLP's functions (cost, constraints and their derivatives) as a compiled library,
    which ``nlpsol`` loads instead of evaluating the expressions (built, with CasADi, only
    where the library is not cached yet)."""

    def generate(c_file: str) -> None:
        import casadi as ca

        sym = expressions(problem)
        nlp = {"x": sym.x, "p": sym.p, "f": sym.f, "g": sym.g}
        ca.nlpsol("local", plugin, nlp, opts).generate_dependencies(c_file)

    return compile_cached(f"nlp_{problem.digest}_{options_digest(plugin, opts)}", generate, [])


# CasADi 3.8's symmetric QR (casadi_cvx_symm_schur, behind the eigen-* convexification) picks
# its active block as "after the leading zeros of the off-diagonal, before the trailing ones".
# When a zero sits inside (a Hessian block that is numerically, not structurally, reducible:
# here the z-inputs decouple from x, y, psi whenever (25d) is slack), the implicit QR step runs
# over the whole span, its Givens chase stops at the zero, and the part above converges only
# linearly under a shift taken from the part below: tens of thousands of iterations where the
# eigenvalues cluster (x and z share their weights). That was the whole p99 tail of the fast
# path. The patch is Golub & Van Loan's Alg. 8.3.3 as written: the active block is the
# bottom-most unreduced one. The trace format (block size, start, offset) is unchanged.
SCHUR_PATCH = "gvl833"  #: the patch's name, in the artefacts it built (the comment above)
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
        import casadi as ca  # the generator has imported it already

        raise SchurPatchMismatch(
            f"generated solver: expected one casadi_cvx_symm_schur block selection, found {count} "
            f"(casadi {ca.__version__}); the patch in ndmpc.control.solver needs updating"
        )
    return source.replace(_SCHUR_BLOCK_CASADI, _SCHUR_BLOCK_GVL)


_LOADED: dict[Path, tuple[ctypes.CDLL, int]] = {}


def load_generated(library: Path) -> tuple[ctypes.CDLL, int]:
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
