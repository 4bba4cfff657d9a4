"""The recording in a real browser: Rerun's web viewer served by ``ndmpc replay --web``, opened
in Debian's headless Chromium (SwiftShader WebGL), the screen checked for what a person must
see: every vehicle, in its own colour, in the 3D view. ``NDMPC_UPDATE_SCREENSHOT=1`` also
writes the replayed flight's screenshot to ``docs/viewer.png`` (the README's picture)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from ndmpc.bus.session import free_tcp_port
from ndmpc.config import load_scenario
from ndmpc.output.rerun_log import colour

from ..browser import chromium, colour_pixels, wait_for_screen
from ..helpers import CONFIGS, ROOT
from .procs import fly, processes, wait_for_line

WIDTH, HEIGHT = 1600, 900
# the 3D view: the left three fifths of the window, below the viewer's top bar, above the event log
SCENE = (0, 40, int(WIDTH * 0.6), int(HEIGHT * 0.7))
MIN_PIXELS = 10  # of each vehicle's colour in the scene (its trail, plan, point and heading; the camera
# fits the whole reference path: at the end of the paper's flight the nearest vehicle shows 17)
PLOTS = (int(WIDTH * 0.62), 40, WIDTH, int(HEIGHT * 0.6))  # the displacement plots' region


def _every_vehicle_seen(ids: list[int]):
    def ready(img) -> bool:
        return (
            all(colour_pixels(img, colour(v), SCENE) >= MIN_PIXELS for v in ids)
            and sum(colour_pixels(img, colour(v), PLOTS) for v in ids) > 500
        )

    return ready


def _check(img, ids: list[int]) -> None:
    found = {v: colour_pixels(img, colour(v), SCENE) for v in ids}
    assert all(n >= MIN_PIXELS for n in found.values()), f"pixels of each vehicle's colour in the 3D view: {found}"
    # and the plots are drawn: the vehicles' colours in the right-hand column too
    assert sum(colour_pixels(img, colour(v), PLOTS) for v in ids) > 500, "the displacement plots are blank"


def _replay(procs, rrd: Path | None, name: str) -> tuple[int, int]:
    port, grpc = free_tcp_port(), free_tcp_port()
    args = [str(rrd)] if rrd is not None else ["--live"]
    procs.spawn(name, "replay", *args, "--web", "--port", str(port), "--grpc-port", str(grpc), "--no-browser")
    wait_for_line(procs.logdir / f"{name}.log", "ndmpc replay:", timeout=60)
    return port, grpc


@pytest.mark.slow
def test_a_replayed_flight_is_drawn_in_a_browser(tmp_path: Path) -> None:
    out = tmp_path / "fly"
    fly(CONFIGS / "paper.yaml", out)
    ids = load_scenario(CONFIGS / "paper.yaml").ids
    with processes(tmp_path) as procs:
        port, _ = _replay(procs, out / "flight.rrd", "replay")
        with chromium(WIDTH, HEIGHT) as page:
            page.goto(f"http://127.0.0.1:{port}/")
            shot = wait_for_screen(page, _every_vehicle_seen(ids), timeout_s=120)
    shot.save(tmp_path / "viewer.png")
    _check(shot, ids)
    if os.environ.get("NDMPC_UPDATE_SCREENSHOT") == "1":
        shutil.copy(tmp_path / "viewer.png", ROOT / "docs" / "viewer.png")


@pytest.mark.slow
def test_a_live_flight_is_drawn_in_a_browser(tmp_path: Path) -> None:
    """``fly --rerun-connect`` to a viewer started first (``replay --web --live``): the
    browser shows the flight while it flies."""
    ids = load_scenario(CONFIGS / "paper.yaml").ids
    with processes(tmp_path) as procs:
        port, grpc = _replay(procs, None, "viewer")
        with chromium(WIDTH, HEIGHT) as page:
            page.goto(f"http://127.0.0.1:{port}/")
            fly = procs.spawn(
                "fly",
                "fly",
                str(CONFIGS / "paper.yaml"),
                "--out",
                str(tmp_path / "fly"),
                "--rerun-connect",
                f"rerun+http://127.0.0.1:{grpc}/proxy",
                "--pace-ms",
                "100",
            )
            shot = wait_for_screen(page, _every_vehicle_seen(ids), timeout_s=120)
            still_flying = fly.poll() is None
        assert procs.wait("fly", 120) == 0, procs.log("fly")[-3000:]
    shot.save(tmp_path / "viewer-live.png")
    _check(shot, ids)
    assert still_flying, "the flight ended before the browser showed it: not a live view"
