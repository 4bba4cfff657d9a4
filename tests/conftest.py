"""Shared fixtures: scenarios built from the repository's configs, with overrides."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from ndmpc.config import Scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def scenario_dict(name: str = "paper") -> dict[str, Any]:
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


@pytest.fixture
def paper() -> Scenario:
    return make_scenario("paper")
