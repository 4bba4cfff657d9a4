"""The examples run as a user runs them: the script from the command line, the notebook's code
cells in order in a fresh interpreter (what a kernel would execute; no Jupyter needed)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.slow
def test_the_tuning_script_compares_two_flights(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, str(EXAMPLES / "tune_weight.py"), str(tmp_path)], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr[-3000:]
    lines = [line for line in res.stdout.splitlines() if "worst final position error" in line]
    assert len(lines) == 2 and lines[0].startswith("rho as in the paper") and lines[1].startswith("rho x 4")
    assert (tmp_path / "tune_weight.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_notebook_runs_top_to_bottom(tmp_path: Path) -> None:
    nb = json.loads((EXAMPLES / "compare_weights.ipynb").read_text())
    code = "\n\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
    assert all(not c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code")  # shipped without outputs
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "paper {" in res.stdout and "stiff {" in res.stdout
    for name in ("compare_weights.png", "compare_weights_fig3.png"):
        assert (tmp_path / name).stat().st_size > 5_000
