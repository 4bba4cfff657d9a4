"""Helpers shared by the tests (plain functions; ``conftest.py`` holds only fixtures)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SYSTEM_PACKAGES = ROOT / "scripts" / "system-packages.txt"


def system_packages() -> dict[str, str]:
    """Program -> the Debian package that provides it, from ``scripts/system-packages.txt``."""
    out = {}
    for line in SYSTEM_PACKAGES.read_text().splitlines():
        fields = line.split()
        if len(fields) >= 3 and not fields[0].startswith("#") and fields[2] != "-":
            for program in fields[2].split(","):
                out[program] = fields[0]
    return out


def require_program(program: str) -> str:
    """The path of ``program``; a test that needs it fails (never skips or passes) when it is
    missing, naming the package that the project's own install step would have installed."""
    path = shutil.which(program)
    if path is None:
        package = system_packages().get(program)
        if package is None:
            pytest.fail(f"{program} is missing and not declared in {SYSTEM_PACKAGES.relative_to(ROOT)}")
        group = next(line.split()[1] for line in SYSTEM_PACKAGES.read_text().splitlines()
                     if line.split()[:1] == [package])
        pytest.fail(f"{program} is missing: its package {package} is installed by "
                    f"`scripts/install-system-packages {group}` (.ci/run does it)")
    return path
