"""The house: every import of ``src/ndmpc`` points down its layers (``scripts/import_graph.py``,
whose layers are those of docs/DESIGN.md), no module imports another in a circle, and the
vehicle side imports nothing of the supervisor's or the plant's."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

from .helpers import ROOT

SCRIPT = ROOT / "scripts" / "import_graph.py"


def graph_module():
    spec = importlib.util.spec_from_file_location("import_graph", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_imports_point_down_and_never_in_circles() -> None:
    res = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "circles: 0" in res.stdout and "upward imports: 0" in res.stdout


def test_the_vehicle_side_imports_nothing_of_the_supervisor() -> None:
    g = graph_module()
    mods = g.modules()
    graph = {m: g.imports(m, p, set(mods)) for m, p in mods.items()}

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return seen

    for vehicle_side in ("ndmpc.flight.agent_process", "ndmpc.flight.leader_process", "ndmpc.control.agent"):
        forbidden = {m for m in reach(vehicle_side) if m.startswith(("ndmpc.plant", "ndmpc.flight.supervisor"))}
        assert not forbidden, (vehicle_side, forbidden)


def test_a_circle_and_an_upward_import_are_found(tmp_path) -> None:
    """The check can fail: a graph with a loop, and layers put upside down."""
    g = graph_module()
    assert g.circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    layers = tmp_path / "layers.txt"
    layers.write_text("ndmpc.cli\nndmpc.config ndmpc.errors ndmpc.env ndmpc\n")  # cli lowest: everything points up
    res = subprocess.run(
        [sys.executable, str(SCRIPT), "--layers", str(layers)], capture_output=True, text=True, timeout=60
    )
    assert res.returncode == 1 and "ndmpc.cli (layer 0) -> ndmpc.config (layer 1)" in res.stdout, res.stdout
