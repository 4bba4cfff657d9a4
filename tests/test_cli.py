"""The command line (:mod:`ndmpc.cli`): every error a user can cause ends in one line naming the
cause and the fix, with exit code 2 and no traceback (a test per kind); help on every argument;
``--version``; bundled scenarios by name; no warning on a plain run."""

from __future__ import annotations

import argparse
import builtins
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ndmpc import __version__
from ndmpc.bus.session import free_tcp_port
from ndmpc.cli import build_parser, main

from .helpers import CONFIGS


def ndmpc(*argv: str, timeout: float = 120, key: bool = True) -> subprocess.CompletedProcess:
    """``ndmpc ARGV`` as a user runs it: its own process, output captured (with a flight key
    in NDMPC_FLIGHT_KEY unless ``key`` is false)."""
    env = {k: v for k, v in os.environ.items() if k not in ("NDMPC_FLIGHT_KEY", "NDMPC_KEY_FILE")}
    if key:
        env["NDMPC_FLIGHT_KEY"] = "ab" * 32
    return subprocess.run(
        [sys.executable, "-m", "ndmpc", *argv], capture_output=True, text=True, timeout=timeout, env=env
    )


def assert_user_error(res: subprocess.CompletedProcess, *fragments: str) -> None:
    """Exit code 2, one line on stderr starting ``ndmpc:``, naming every fragment, no traceback."""
    err = res.stderr.strip()
    assert res.returncode == 2, (res.returncode, res.stdout, res.stderr)
    assert len(err.splitlines()) == 1 and err.startswith("ndmpc: "), err
    assert "Traceback" not in res.stderr
    for frag in fragments:
        assert frag in err, (frag, err)


def test_a_config_error_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nsteps: 3\nhorizon: [1]\n")
    assert_user_error(
        ndmpc("check", str(bad)),
        "not a valid scenario",
        "sample_time_s: Field required",
        "horizon: Input should be a valid integer",
    )


def test_a_missing_config_names_the_bundled_ones() -> None:
    assert_user_error(ndmpc("simulate", "no-such-scenario", "--out", "/tmp/x"), "no such file", "bundled: ", "paper")


def test_an_unknown_vehicle_id() -> None:
    assert_user_error(
        ndmpc("agent", "--config", "paper", "--id", "9", "--connect", "tcp/127.0.0.1:1"),
        "--id 9",
        "no vehicle 9",
        "its vehicles: 1, 2, 3, 4, 5",
    )


def test_an_endpoint_without_a_protocol() -> None:
    assert_user_error(
        ndmpc("leader", "--config", "paper", "--connect", "127.0.0.1:7447"), "needs a protocol", "tcp/127.0.0.1:7447"
    )


def test_an_unreachable_router() -> None:
    port = free_tcp_port()
    assert_user_error(
        ndmpc(
            "leader",
            "--config",
            "paper",
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--no-multicast-scouting",
            "--connect-timeout",
            "1",
        ),
        "no zenoh router reachable",
        f"tcp/127.0.0.1:{port}",
        "ndmpc router",
    )


def test_a_process_without_a_flight_key() -> None:
    assert_user_error(
        ndmpc("leader", "--config", "paper", "--connect", "tcp/127.0.0.1:1", key=False),
        "no flight key",
        "--key-file",
        "ndmpc make-key",
    )


def test_make_key_writes_one_owner_only_file_per_role_and_a_process_refuses_anothers(tmp_path: Path) -> None:
    res = ndmpc("make-key", "--out", str(tmp_path / "keys"), "--agents", "2")
    assert res.returncode == 0, res.stderr
    files = sorted(p.name for p in (tmp_path / "keys").iterdir())
    assert files == ["agent1.key", "agent2.key", "leader.key", "supervisor.key"]
    assert all((tmp_path / "keys" / f).stat().st_mode & 0o077 == 0 for f in files)
    assert "master" not in (tmp_path / "keys" / "agent1.key").read_text()
    assert_user_error(
        ndmpc("agent", "--config", "pair", "--id", "1", "--key-file", str(tmp_path / "keys" / "agent2.key"), key=False),
        "agent2's keys, not agent1's",
    )
    assert_user_error(
        ndmpc("agent", "--config", "paper", "--id", "5", "--key-file", str(tmp_path / "keys"), key=False),
        "no agent5.key",
    )


def test_a_folder_that_holds_a_flight_already(tmp_path: Path) -> None:
    assert ndmpc("simulate", "solo", "--out", str(tmp_path), "--quiet").returncode == 0
    before = (tmp_path / "metrics.json").read_text()
    assert_user_error(ndmpc("simulate", "solo", "--out", str(tmp_path), "--quiet"), "holds a flight already", "--force")
    assert (tmp_path / "metrics.json").read_text() == before  # nothing recorded was touched
    assert ndmpc("simulate", "solo", "--out", str(tmp_path), "--quiet", "--force").returncode == 0


def test_an_output_folder_that_cannot_be_made(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert_user_error(ndmpc("simulate", "solo", "--out", str(blocker / "out")), "--out", "cannot make the folder")


def test_a_recording_that_does_not_exist(tmp_path: Path) -> None:
    assert_user_error(ndmpc("replay", str(tmp_path / "none.rrd")), "does not exist")
    assert_user_error(ndmpc("replay"), "name a recording")


def test_a_missing_optional_package(tmp_path: Path, monkeypatch, capsys) -> None:
    """secure-config without the 'cryptography' package names the extra to install."""
    real_import = builtins.__import__

    def no_cryptography(name, *args, **kwargs):
        if name.startswith("cryptography"):
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_cryptography)
    assert main(["secure-config", str(CONFIGS / "pair.yaml"), "--out", str(tmp_path / "s"), "--run-id", "r"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "pip install 'ndmpc[secure]'" in err, err


def test_a_bad_run_id_is_an_argument_error() -> None:
    res = ndmpc("router", "--run-id", "a/b")
    assert res.returncode == 2 and "run id 'a/b'" in res.stderr and "Traceback" not in res.stderr


def test_every_argument_has_help_and_version() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [
        f"{name} {action.dest}"
        for name, p in sub.choices.items()
        for action in p._actions
        if not isinstance(action, argparse._HelpAction) and not action.help
    ]
    assert missing == []
    assert "(default: 50)" in sub.choices["fly"].format_help()  # defaults are shown
    res = ndmpc("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"ndmpc {__version__}"


def test_a_bundled_scenario_by_name_and_no_warning(tmp_path: Path) -> None:
    """``ndmpc simulate solo`` flies the scenario shipped with the package, and prints nothing
    on stderr (no warning of CasADi's, numpy's or ours)."""
    res = ndmpc("simulate", "solo", "--out", str(tmp_path), "--quiet")
    assert res.returncode == 0, res.stderr
    assert res.stderr == "" and "solo: 60 samples" in res.stdout
    assert (tmp_path / "metrics.json").exists()


@pytest.mark.parametrize("name", ["paper", "paper.yaml"])
def test_check_finds_bundled_scenarios(name: str) -> None:
    res = ndmpc("check", name)
    assert res.returncode == 0 and "valid scenario 'paper'" in res.stdout


def test_a_suite_of_one_vehicle_prints_its_table(tmp_path: Path, capsys) -> None:
    """A lone vehicle has no separation (None in its row): the suite prints ``none`` and exits 0
    (it flew every variant, then died formatting None as a float: exit 1)."""
    assert main(["suite", str(CONFIGS / "solo.yaml"), "--out", str(tmp_path / "suite"), "--perturb", "1"]) == 0
    out = capsys.readouterr().out
    assert "min sep    none m" in out and "1 of 1 passed" in out, out
