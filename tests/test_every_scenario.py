"""Every shipped scenario through every command: each bundled name (``configs/`` and the
suite's files) is checked as shipped, then flown cut to three samples through ``simulate``
(summarised and judged), all of them in one ``suite``, and each file of ``configs/`` through the
``simulate`` and ``sweep`` commands themselves (one variant), so that an edge of the scenario
space (one vehicle, no obstacle, no plant, a dead agent, a hundred vehicles) cannot crash a
command again (``ndmpc suite configs/solo.yaml`` once died printing its table)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

import ndmpc
from ndmpc.cli import main
from ndmpc.config import bundled_scenarios
from ndmpc.output.metrics import summary

pytestmark = pytest.mark.slow

STEPS = 3
NAMES = bundled_scenarios()


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Every bundled scenario cut to :data:`STEPS` samples, one file each, by bundled name; its
    solver not compiled to C (``solver.jit: false``: a fresh machine would otherwise compile a
    solver for each of the scenarios' problem shapes first, over ten minutes, for three samples)."""
    folder = tmp_path_factory.mktemp("short")
    out = {}
    for name in NAMES:
        data = ndmpc.load(name, steps=STEPS, solver={"jit": False}).model_dump(by_alias=True)
        path = folder / f"{name.replace('/', '__')}.yaml"
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        out[name] = path
    return out


def test_the_bundled_scenarios_span_the_edges() -> None:
    assert {"paper", "pair", "solo", "faults", "tree7", "suite/grid100", "suite/world/forest-all"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_a_bundled_scenario_is_checked_and_simulated(name: str, short: dict[str, Path], tmp_path: Path) -> None:
    """``check`` as shipped; the short flight simulated, summarised as ``simulate`` prints it,
    and judged as the suite judges it."""
    assert main(["check", name]) == 0
    result = ndmpc.simulate(short[name])
    assert result.record.steps == STEPS
    assert f"{STEPS} samples" in summary(result.metrics, tmp_path)
    assert isinstance(result.verdict["passed"], bool)


@pytest.mark.parametrize("name", [n for n in NAMES if "/" not in n])  # configs/*.yaml
def test_a_shipped_config_goes_through_the_simulate_and_sweep_commands(
    name: str, short: dict[str, Path], tmp_path: Path, capsys
) -> None:
    """The commands themselves, artefacts and figures included, for each file of ``configs/``
    (exit 0 or 1 for the sweep: three samples need not pass the suite's criteria; what must not
    happen is a crash)."""
    path = short[name]
    assert main(["simulate", str(path), "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    assert json.loads((tmp_path / "sim" / "metrics.json").read_text())["steps"] == STEPS
    code = main(["sweep", str(path), "--param", "seed=5", "--out", str(tmp_path / "sweep"), "--jobs", "1"])
    assert code in (0, 1) and (tmp_path / "sweep" / "suite.csv").stat().st_size > 0
    assert "Traceback" not in capsys.readouterr().err


def test_every_bundled_scenario_flies_in_one_suite(short: dict[str, Path], tmp_path: Path, capsys) -> None:
    folder = next(iter(short.values())).parent
    code = main(["suite", str(folder), "--out", str(tmp_path / "suite"), "--jobs", "2"])
    assert code in (0, 1), code
    report = json.loads((tmp_path / "suite" / "suite.json").read_text())
    rows = report["rows"] if isinstance(report, dict) else report
    assert len(rows) == len(short)
    assert "Traceback" not in capsys.readouterr().err
