"""Helpers for tests that run real processes: spawn ``ndmpc`` commands in their own process
groups, a real in-test Zenoh router, bounded waits, and no orphans."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import yaml
import zenoh

from ndmpc.bus.auth import Keys, write_key_file
from ndmpc.bus.session import SessionOptions, free_tcp_port

from ..helpers import CONFIGS

# one flight key for the processes every test starts by hand (fly makes its own)
TEST_KEYS = Keys("hmac", shared=bytes(range(32)))
_KEY_DIR = Path(tempfile.mkdtemp(prefix="ndmpc-test-key-"))
TEST_KEY_FILE = write_key_file(_KEY_DIR / "flight.key", TEST_KEYS)


def session_options(endpoint: str, mode: str = "client") -> SessionOptions:
    """A test's own session on the flight's router."""
    return SessionOptions(mode=mode, connect=(endpoint,), multicast_scouting=False, connect_timeout_s=20.0)


def common_flags(endpoint: str, run_id: str) -> list[str]:
    return [
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--no-multicast-scouting",
        "--run-id",
        run_id,
        "--key-file",
        str(TEST_KEY_FILE),
    ]


@contextmanager
def router() -> Iterator[str]:
    """A real zenoh router in this process, on a free loopback port; yields its endpoint."""
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)
    try:
        yield endpoint
    finally:
        session.close()


class Procs:
    """Spawned ``ndmpc`` processes, each in its own session; all stopped at exit."""

    def __init__(self, logdir: Path) -> None:
        self.logdir = logdir
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def spawn(self, name: str, *argv: str, prefix: list[str] | None = None) -> subprocess.Popen:
        log = open(self.logdir / f"{name}.log", "wb")  # noqa: SIM115 (the child writes to it; closed with it)
        cmd = [*(prefix or []), sys.executable, "-m", "ndmpc", *argv]
        p = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self.procs.append((name, p))
        return p

    def log(self, name: str) -> str:
        return (self.logdir / f"{name}.log").read_text(errors="replace")

    def wait(self, name: str, timeout: float) -> int:
        proc = dict(self.procs)[name]
        try:
            return proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still running after {timeout} s:\n{self.log(name)[-3000:]}") from None

    def stop_all(self) -> None:
        for _, p in self.procs:
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(timeout=5)
                except ProcessLookupError:
                    pass


@contextmanager
def processes(logdir: Path) -> Iterator[Procs]:
    procs = Procs(logdir)
    try:
        yield procs
    finally:
        procs.stop_all()


def leftover(marker: str) -> list[str]:
    """Command lines of live processes that mention ``marker`` (a run id), read from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            args = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:  # gone meanwhile
            continue
        if marker in args:
            out.append(f"{entry.name} {args}")
    return out


def rrd_verify(path: Path) -> subprocess.CompletedProcess:
    rerun = Path(sys.executable).with_name("rerun")
    return subprocess.run([str(rerun), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)


def wait_for_line(log: Path, text: str, *, timeout: float = 120, proc: subprocess.Popen | None = None) -> None:
    """Wait (bounded) until ``text`` appears in the log file ``log``."""
    deadline = time.monotonic() + timeout
    while not (log.exists() and text in log.read_text(errors="replace")):
        if proc is not None and proc.poll() is not None:
            tail = log.read_text(errors="replace")[-3000:] if log.exists() else ""
            raise AssertionError(f"exited ({proc.returncode}) before {text!r} appeared:\n{tail}")
        assert time.monotonic() < deadline, f"{text!r} never appeared in {log}"
        time.sleep(0.02)


def fly(cfg: str | Path, out: Path, *flags: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """``ndmpc fly CFG --out OUT FLAGS`` to its end, which must be a success (the tail of its
    output otherwise)."""
    res = subprocess.run(
        [sys.executable, "-m", "ndmpc", "fly", str(cfg), "--out", str(out), *flags],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def pair_config(tmp_path: Path, steps: int, **sections: dict) -> str:
    """``configs/pair.yaml`` lengthened to ``steps`` samples, with sections replaced
    (``solver={"deadline_ms": 100}``)."""
    data = yaml.safe_load((CONFIGS / "pair.yaml").read_text())
    data["steps"] = steps
    data["leader"]["reference"][-1]["until_step"] = steps
    data.update(sections)
    cfg = tmp_path / f"pair_{steps}.yaml"
    cfg.write_text(yaml.safe_dump(data))
    return str(cfg)


def spawn_pair_flight(procs, endpoint: str, run: str, cfg: str, out: Path, *supervisor_args: str) -> subprocess.Popen:
    """Leader, agents 1 and 2 and the supervisor (with ``supervisor_args`` added) as processes;
    returns agent 2's process."""
    procs.spawn("leader", "leader", "--config", cfg, *common_flags(endpoint, run))
    procs.spawn("agent1", "agent", "--config", cfg, "--id", "1", *common_flags(endpoint, run))
    agent2 = procs.spawn("agent2", "agent", "--config", cfg, "--id", "2", *common_flags(endpoint, run))
    procs.spawn(
        "supervisor", "supervisor", "--config", cfg, "--out", str(out), *common_flags(endpoint, run), *supervisor_args
    )
    return agent2
