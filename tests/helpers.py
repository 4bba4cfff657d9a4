"""Helpers shared by the tests (plain functions; ``conftest.py`` holds only fixtures)."""

from __future__ import annotations

import copy
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from ndmpc.config import Scenario, parse_scenario
from ndmpc.output.record import FlightRecord

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SYSTEM_PACKAGES = ROOT / "scripts" / "system-packages.txt"


def scenario_dict(name: str = "paper") -> dict[str, Any]:
    """``configs/NAME.yaml`` as a mapping."""
    return yaml.safe_load((CONFIGS / f"{name}.yaml").read_text())


def make_scenario(name: str = "paper", **overrides: Any) -> Scenario:
    """A scenario from ``configs/NAME.yaml`` with dotted-key overrides (``solver__jit=False``)."""
    data = copy.deepcopy(scenario_dict(name))
    for key, value in overrides.items():
        node = data
        parts = key.split("__")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return parse_scenario(data)


def assert_same_flight(rec: FlightRecord, ref: FlightRecord) -> None:
    """Two records of one scenario: the same trajectories, inputs and plans to 1e-9, and no
    deadline missed (what every distributed flight must give against the single-process one)."""
    np.testing.assert_allclose(rec.q, ref.q, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.u, ref.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.plans, ref.plans, rtol=0, atol=1e-9)
    assert not rec.deadline_miss.any()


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
        group = next(
            line.split()[1] for line in SYSTEM_PACKAGES.read_text().splitlines() if line.split()[:1] == [package]
        )
        pytest.fail(
            f"{program} is missing: its package {package} is installed by "
            f"`scripts/install-system-packages {group}` (.ci/run does it)"
        )
    return path
