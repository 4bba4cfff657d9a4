"""Every test here starts real processes (a router, agents, a supervisor, containers): each is
marked ``processes``, so that the fast tier (``scripts/ndmpc test -m "not slow and not
processes"``, README) leaves them out and CI runs them after it."""

from __future__ import annotations

from pathlib import Path

import pytest

HERE = Path(__file__).parent


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HERE in Path(item.fspath).parents:
            item.add_marker(pytest.mark.processes)
