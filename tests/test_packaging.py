"""Packaging as the ecosystem expects: an SPDX license and its file, classifiers, the Python
range, the bundled scenarios inside the wheel, and no warning while building it."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

from .helpers import ROOT


def test_the_wheel_carries_scenarios_license_and_metadata(tmp_path: Path) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", str(ROOT), "-w", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 0, res.stdout + res.stderr
    # this machine's pip configuration names index folders that do not exist: pip's own notice,
    # not the project's; anything else that warns is the project's
    output = [line for line in (res.stdout + res.stderr).splitlines() if not line.startswith("WARNING: Location")]
    assert not [line for line in output if "warning" in line.lower() or "deprecat" in line.lower()], output
    wheel = next(tmp_path.glob("ndmpc-*.whl"))
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    for scenario in ("paper", "pair", "solo", "tree7", "faults"):
        assert f"ndmpc/configs/{scenario}.yaml" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names) and "ndmpc/py.typed" in names
    assert "License-Expression: MIT" in meta and "Requires-Python: <3.14,>=3.11" in meta
    for classifier in (
        "Programming Language :: Python :: 3.11",
        "Programming Language :: Python :: 3.13",
        "Operating System :: POSIX :: Linux",
    ):
        assert f"Classifier: {classifier}" in meta
