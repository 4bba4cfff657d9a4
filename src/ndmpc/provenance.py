"""What a run was computed with: package versions, CPU, C compiler and its flags.

A flight is a function of its scenario, its seed and its environment. The environment is
locked (``requirements.lock``) but the machine is not: numpy picks SIMD kernels for ``sin``,
``cos`` and ``exp`` by the CPU at run time, so the last bit of a trigonometric function can
differ between two machines with the same packages. :func:`environment` records what a reader
needs to tell two runs' environments apart (``metrics.json``'s ``environment``, the suite's
and the benchmarks' reports); :data:`C_FLAGS` are the generated solvers' compile flags, fixed
so that no host-specific code path enters them.
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
import sys
import sysconfig
from importlib import metadata
from typing import Any

# The generated solvers' flags: the compiler's baseline target (never -march=native), no
# contraction of a*b+c into an FMA (which a target with FMA would otherwise do at -O2 and
# which rounds differently), IEEE semantics (no -ffast-math).
C_FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")  #: the generated solvers' flags
#: the packages whose versions a run records
PACKAGES = ("ndmpc", "numpy", "casadi", "eclipse-zenoh", "rerun-sdk", "msgpack", "pydantic", "pyyaml", "matplotlib")
#: the SIMD flags a run records, where the CPU has them
CPU_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512dq", "avx512vl", "asimd", "sve")


def c_compiler() -> str:
    """The C compiler that builds the generated solvers: ``$CC``, else Python's, else ``cc``
    (its first word: Python's may carry flags of its own)."""
    cc = os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc"
    return cc.split()[0]


@functools.cache
def compiler_version() -> str:
    """The first line of ``<cc> --version``, or why there is none."""
    try:
        out = subprocess.run([c_compiler(), "--version"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError) as err:
        return f"unavailable ({err})"
    return (out.stdout.splitlines() or ["unknown"])[0].strip()


@functools.cache
def cpu() -> dict[str, Any]:
    """The CPU's model and the SIMD flags among :data:`CPU_FLAGS` it has (Linux's
    ``/proc/cpuinfo``; elsewhere what the ``platform`` module knows), and the kernels numpy dispatches to."""
    info: dict[str, Any] = {"machine": platform.machine(), "cores": os.cpu_count()}
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        text = ""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() not in fields:
            fields[key.strip()] = value.strip()
    info["model"] = fields.get("model name") or platform.processor() or "unknown"
    for key, name in (("vendor_id", "vendor"), ("cpu family", "family"), ("model", "model_number")):
        if key in fields:
            info[name] = fields[key]
    have = set((fields.get("flags") or fields.get("Features") or "").split())
    info["simd"] = [f for f in CPU_FLAGS if f in have]
    info["numpy_dispatch"] = _numpy_dispatch()
    return info


def _numpy_dispatch() -> list[str]:
    """The CPU features numpy's run-time dispatch found and uses (its kernels follow them)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2.0's location
        try:
            from numpy.core._multiarray_umath import __cpu_features__ as features
        except ImportError:
            return []
    return sorted(name for name, on in features.items() if on)


def versions() -> dict[str, str]:
    """The installed version of each of :data:`PACKAGES` (``missing`` where not installed)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def environment() -> dict[str, Any]:
    """Everything above in one mapping (``metrics.json``'s ``environment``)."""
    return {
        "python": platform.python_version(),
        "implementation": sys.implementation.name,
        "platform": platform.platform(),
        "packages": versions(),
        "cpu": cpu(),
        "compiler": {"command": c_compiler(), "version": compiler_version(), "flags": list(C_FLAGS)},
    }
