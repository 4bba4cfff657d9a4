"""The supervisor's options are one object that writes its own command line: what ``ndmpc
fly`` spawns the supervisor with is read back by the CLI as the very same options."""

from __future__ import annotations

from pathlib import Path

import pytest

from ndmpc.cli import build_parser, supervisor_options
from ndmpc.defaults import PROGRESS_EVERY, RECONNECT_TIMEOUT_S, STARTUP_TIMEOUT_S
from ndmpc.flight.supervisor_process import SupervisorOptions


@pytest.mark.parametrize(
    "options",
    [
        SupervisorOptions(out=Path("runs/a"), run_id="r1"),
        SupervisorOptions(
            out=Path("/tmp/b"),
            run_id="flight42",
            startup_timeout_s=12.5,
            rerun_connect="rerun+http://127.0.0.1:9876/proxy",
            spawn_viewer=True,
            record=False,
            pace_ms=50.0,
            progress_every=1,
            reconnect_s=7.0,
            force=True,
        ),
    ],
)
def test_argv_round_trips_through_the_cli(options: SupervisorOptions) -> None:
    session = ["--run-id", options.run_id, "--reconnect-timeout", str(options.reconnect_s)]
    args = build_parser().parse_args(["supervisor", "--config", "paper", *session, *options.argv()])
    assert supervisor_options(args) == options


def test_the_defaults_are_declared_once() -> None:
    plain = SupervisorOptions(out=Path("x"), run_id="r")
    assert (plain.startup_timeout_s, plain.reconnect_s, plain.progress_every) == (
        STARTUP_TIMEOUT_S,
        RECONNECT_TIMEOUT_S,
        PROGRESS_EVERY,
    )
    args = build_parser().parse_args(["supervisor", "--config", "paper", "--out", "x", "--run-id", "r"])
    assert supervisor_options(args) == plain
