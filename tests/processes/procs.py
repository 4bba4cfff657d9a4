"""Helpers for tests that run real processes: spawn ``ndmpc`` commands in their own process
groups, a real in-test Zenoh router, bounded waits, and no orphans."""

from __future__ import annotations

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

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys, write_flight_keys
from ndmpc.bus.session import SessionOptions, free_tcp_port

from ..helpers import CONFIGS

# the flight keys of the processes every test starts by hand (fly makes its own): the master
# (what the supervisor holds, and a test that plays the supervisor or every role) and a folder
# with every role's file, from which each process takes its own (--key-file DIR)
TEST_KEYS = Keys("roles", role="supervisor", master=bytes(range(32)))
TEST_KEY_FILE = write_flight_keys(
    Path(tempfile.mkdtemp(prefix="ndmpc-test-key-")), TEST_KEYS, ["leader", *(f"agent{i}" for i in range(1, 41))]
)


def token_session(session: zenoh.Session, run: str, role: str, vid: int = 0) -> str:
    """The session id in the live liveliness token of ``role`` ``vid`` (public: the token's key)."""
    replies = session.liveliness().get(keys.alive(run, role, vid))
    return next(keys.parse_alive_key(str(r.ok.key_expr))[2] for r in replies if r.ok)


def role_keys(role: str) -> Keys:
    """What one member process holds (``agent2``, ``leader``): its own key and the members'."""
    return TEST_KEYS.for_role(role)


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
    # configured as `ndmpc router` configures its own (SessionOptions)
    cfg = SessionOptions(mode="router", listen=(endpoint,), multicast_scouting=False).zenoh_config()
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
        if time.monotonic() >= deadline:
            tail = log.read_text(errors="replace")[-3000:] if log.exists() else "(no log)"
            raise AssertionError(f"{text!r} never appeared in {log} within {timeout:g} s:\n{tail}")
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
