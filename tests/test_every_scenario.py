"""Every shipped scenario through every command: each bundled name (``configs/`` and the
suite's files) is checked as shipped, then flown cut to three samples through ``simulate``,
``suite`` (all of them in one) and ``sweep`` (one variant each), so that an edge of the
scenario space (one vehicle, no obstacle, no plant, a dead agent, a hundred vehicles) cannot
crash a command again (``ndmpc suite configs/solo.yaml`` once died printing its table)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

import ndmpc
from ndmpc.cli import main
from ndmpc.config import bundled_scenarios

pytestmark = pytest.mark.slow

STEPS = 3


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Every bundled scenario cut to :data:`STEPS` samples, one file each, by bundled name."""
    folder = tmp_path_factory.mktemp("short")
    out = {}
    for name in bundled_scenarios():
        data = ndmpc.load(name, steps=STEPS).model_dump(by_alias=True)
        path = folder / f"{name.replace('/', '__')}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        out[name] = path
    return out


def test_every_bundled_scenario_is_checked_and_simulated(short: dict[str, Path], tmp_path: Path, capsys) -> None:
    assert {"paper", "pair", "solo", "faults", "tree7", "suite/grid100", "suite/world/forest-all"} <= set(short)
    for name, path in short.items():
        assert main(["check", name]) == 0, name
        assert main(["simulate", str(path), "--out", str(tmp_path / path.stem), "--quiet"]) == 0, name
        metrics = json.loads((tmp_path / path.stem / "metrics.json").read_text())
        assert metrics["steps"] == STEPS, name
    assert "Traceback" not in capsys.readouterr().err


def test_every_bundled_scenario_flies_in_a_suite_and_a_sweep(short: dict[str, Path], tmp_path: Path, capsys) -> None:
    """The suite's exit code says whether its scenarios passed (three samples do not converge:
    most fail); what matters is that every one was flown, judged and printed."""
    folder = next(iter(short.values())).parent
    code = main(["suite", str(folder), "--out", str(tmp_path / "suite"), "--jobs", "2"])
    assert code in (0, 1), code
    rows = json.loads((tmp_path / "suite" / "suite.json").read_text())
    flown = rows["rows"] if isinstance(rows, dict) else rows
    assert len(flown) == len(short)
    for name, path in short.items():
        out = tmp_path / "sweep" / path.stem
        assert main(["sweep", str(path), "--param", "seed=5", "--out", str(out), "--jobs", "1"]) in (0, 1), name
        assert (out / "suite.csv").stat().st_size > 0, name
    assert "Traceback" not in capsys.readouterr().err
