"""``docker compose up`` for real: build the image, fly the paper's 5 agents in 8 containers,
check the metrics and the recording, and that ``down`` leaves nothing behind.

Needs a Docker engine (``scripts/docker-prepare`` installs and starts one, and builds an offline
base image and wheels). Deselect with ``-m "not docker"``; with ``NDMPC_REQUIRE_DOCKER=1``
(set by ``.ci/run``) a missing engine is a failure, not a skip.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ndmpc.flight.local import simulate
from ndmpc.output.record import FlightRecord

from ..helpers import ROOT, make_scenario
from .procs import rrd_verify

pytestmark = pytest.mark.docker

# what differs between two runs of one flight: timings, whether a recording was made, and the
# machine it ran on (the container has its own Python build: metrics.json says which)
RUN_KEYS = {"wall_s", "solve_ms", "distributed", "recording", "environment"}


def compose_command() -> list[str]:
    if subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return []


def prepare() -> str:
    if os.geteuid() != 0 and os.environ.get("NDMPC_REQUIRE_DOCKER") != "1":
        pytest.skip("installing and starting a Docker engine needs root")
    res = subprocess.run(
        [str(ROOT / "scripts" / "docker-prepare")],
        capture_output=True,
        text=True,
        timeout=1800,
        env=dict(os.environ, NDMPC_PYTHON=sys.executable),
    )
    if res.returncode != 0:
        if os.environ.get("NDMPC_REQUIRE_DOCKER") == "1":
            pytest.fail(f"docker-prepare failed:\n{res.stderr[-3000:]}")
        pytest.skip(f"no Docker engine here: {res.stderr.strip().splitlines()[-1:]}")
    return res.stdout.strip().splitlines()[-1]


def strip_timing(metrics: dict) -> dict:
    out = {k: v for k, v in metrics.items() if k not in RUN_KEYS}
    out["solver"] = {k: v for k, v in metrics["solver"].items() if k != "solve_ms"}
    return out


@pytest.mark.slow
def test_compose_up_flies_the_paper(tmp_path: Path) -> None:
    base = prepare()
    compose = compose_command()
    assert compose, "no docker compose (v2) or docker-compose (v1)"
    project = f"ndmpct{os.getpid()}"
    run = f"compose-{os.getpid()}"
    # the containers run as a user of their own (not root), writing into a folder that user owns
    uid = 4242
    runs = tmp_path / "runs"
    runs.mkdir()
    os.chown(runs, uid, uid)
    env = dict(
        os.environ,
        NDMPC_BASE_IMAGE=base,
        NDMPC_RUN_ID=run,
        NDMPC_IMAGE=f"ndmpc:{project}",
        NDMPC_UID=str(uid),
        NDMPC_GID=str(uid),
        NDMPC_RUNS_DIR=str(runs),
    )
    files = ["-f", str(ROOT / "docker-compose.yml"), "-f", str(ROOT / "tests" / "docker" / "internal.yml")]
    cmd = [*compose, *files, "-p", project]
    out = runs / run
    try:
        t0 = time.monotonic()
        build = subprocess.run([*cmd, "build"], env=env, capture_output=True, text=True, timeout=1800, cwd=ROOT)
        assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
        t_build = time.monotonic() - t0
        up = subprocess.run(
            [*cmd, "up", "--exit-code-from", "supervisor"],
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
            cwd=ROOT,
        )
        t_up = time.monotonic() - t0 - t_build
        assert up.returncode == 0, up.stdout[-5000:] + up.stderr[-3000:]
        size = subprocess.run(
            ["docker", "image", "inspect", "-f", "{{.Size}}", f"ndmpc:{project}"], capture_output=True, text=True
        ).stdout.strip()
        print(f"compose: build {t_build:.0f} s, up {t_up:.0f} s, image {int(size) / 2**20:.0f} MiB")
        assert {p.stat().st_uid for p in [out, *out.rglob("*")]} == {uid}  # every file is the user's
        config = subprocess.run([*cmd, "config"], env=env, capture_output=True, text=True, cwd=ROOT).stdout
        assert "condition: service_healthy" in config and "restart: on-failure" in config
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["distributed"]["samples_flown"] == 350 and metrics["distributed"]["stop_reason"] == "done"
        check = rrd_verify(out / "flight.rrd")
        assert check.returncode == 0, check.stdout + check.stderr
        # the same flight as `ndmpc fly` on this host
        fly_out = tmp_path / "fly"
        fly = subprocess.run(
            [
                sys.executable,
                "-m",
                "ndmpc",
                "fly",
                str(ROOT / "configs" / "paper.yaml"),
                "--out",
                str(fly_out),
                "--no-rerun",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert fly.returncode == 0, fly.stdout + fly.stderr
        fly_metrics = json.loads((fly_out / "metrics.json").read_text())
        assert strip_timing(metrics) == strip_timing(fly_metrics)
        rec = FlightRecord.load(out / "trajectories.npz")
        np.testing.assert_allclose(rec.q, simulate(make_scenario("paper")).q, rtol=0, atol=1e-9)
    finally:
        down = subprocess.run(
            [*cmd, "down", "--rmi", "all", "--remove-orphans", "--volumes"],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            cwd=ROOT,
        )
    assert down.returncode == 0, down.stderr
    left = subprocess.run(
        ["docker", "ps", "-a", "--filter", f"label=com.docker.compose.project={project}", "-q"],
        capture_output=True,
        text=True,
    )
    assert left.stdout.strip() == ""
    volumes = subprocess.run(
        ["docker", "volume", "ls", "--filter", f"label=com.docker.compose.project={project}", "-q"],
        capture_output=True,
        text=True,
    )
    assert volumes.stdout.strip() == ""
