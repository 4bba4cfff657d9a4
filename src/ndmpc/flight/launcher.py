"""``ndmpc fly``: the distributed flight on this machine, one OS process per role.

Starts a router, V0's leader process, one agent per vehicle and the supervisor, each a
separate ``ndmpc`` process connected to the router over TCP on loopback; streams the
supervisor's progress (a bar on a terminal, a line every ``progress_every`` samples
otherwise) and its messages while it flies; waits for the supervisor to finish and for
everyone to exit. SIGINT/SIGTERM stops the supervisor first (it finalises the recording and
metrics), then the rest. No process outlives ``fly``.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from ndmpc.bus.auth import Keys, hand_over
from ndmpc.bus.router import READY
from ndmpc.config import Scenario
from ndmpc.control.controller import prepare_solvers
from ndmpc.defaults import PROGRESS_EVERY, RECONNECT_TIMEOUT_S, STARTUP_TIMEOUT_S
from ndmpc.errors import UserError
from ndmpc.flight.supervisor import PROGRESS
from ndmpc.flight.supervisor_process import SupervisorOptions
from ndmpc.output.metrics import write_metrics

GRACE_S = 20.0


@dataclass(frozen=True)
class FlyOptions:
    """What ``ndmpc fly`` is told besides the scenario and where to write.

    Attributes
    ----------
    run_id : the run's id (default ``<scenario name>-<random>``).
    rerun_connect, spawn_viewer, record : as the supervisor's
        (:class:`~ndmpc.flight.supervisor_process.SupervisorOptions`).
    startup_timeout_s : how long the supervisor waits for its peers [s].
    pace_ms : each sample lasts at least this long [ms].
    progress_every : samples between progress lines when stdout is not a terminal.
    bar : draw a progress bar (default: when stderr is a terminal).
    reconnect_s : how long the processes wait for a lost router to come back [s].
    """

    run_id: str | None = None
    rerun_connect: str | None = None
    spawn_viewer: bool = False
    record: bool = True
    startup_timeout_s: float = STARTUP_TIMEOUT_S
    pace_ms: float = 0.0
    progress_every: int = PROGRESS_EVERY
    bar: bool | None = None
    reconnect_s: float = RECONNECT_TIMEOUT_S


def _spawn(argv: list[str], log: Path, *, pipe: bool = False, keys: Keys | None = None) -> subprocess.Popen:
    """``ndmpc ARGV`` in its own process group (stopped as a whole), output to ``log`` (or to
    a pipe, read by this process); ``keys``, its own keys, handed over on an inherited pipe
    (``--key-fd``, :func:`~ndmpc.bus.auth.hand_over`): on no disk, in no environment, in no
    other process's descriptors."""
    fds = () if keys is None else (hand_over(keys),)
    try:
        with open(log, "wb") as sink:
            return subprocess.Popen(
                [sys.executable, "-m", "ndmpc", *argv, *(("--key-fd", str(fds[0])) if fds else ())],
                stdout=subprocess.PIPE if pipe else sink,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                pass_fds=fds,
            )
    finally:
        for fd in fds:
            os.close(fd)


def _drain(pipe: IO[bytes], log: Path) -> None:
    """Copy what the router still prints into its log, so its pipe never fills up."""
    with open(log, "ab") as sink:
        for line in pipe:
            sink.write(line)


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = GRACE_S) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=5)
    except ProcessLookupError:
        pass


class _Progress:
    """The supervisor's output, read line by line: progress lines (one a sample) drive a bar
    or every ``every``-th of them is printed; every other line is printed at once; all but
    the in-between progress lines go to the supervisor's log."""

    def __init__(self, pipe: IO[bytes], log: Path, *, steps: int, every: int, bar: bool) -> None:
        self.steps, self.every = steps, max(1, every)
        self._bar = None
        if bar:
            from tqdm import tqdm

            self._bar = tqdm(total=steps, unit="sample", desc="fly", file=sys.stderr)
        self._thread = threading.Thread(target=self._read, args=(pipe, log), daemon=True)
        self._thread.start()

    def _read(self, pipe: IO[bytes], log: Path) -> None:
        with open(log, "ab") as sink:
            for raw in pipe:
                line = raw.decode(errors="replace").rstrip("\n")
                done = _progress_of(line)
                if done is not None:
                    if self._bar is not None:
                        self._bar.n = done
                        self._bar.refresh()
                    if done % self.every and done != self.steps:
                        continue
                    if self._bar is None:
                        print(line, flush=True)
                elif self._bar is not None:
                    self._bar.write(line)
                else:
                    print(line, flush=True)
                sink.write(raw)
                sink.flush()

    def close(self) -> None:
        self._thread.join(timeout=10)
        if self._bar is not None:
            self._bar.close()


def _progress_of(line: str) -> int | None:
    """The samples flown, from a supervisor progress line; None for any other line."""
    if not line.startswith(PROGRESS):
        return None
    try:
        return int(line[len(PROGRESS) :].split("/", 1)[0])
    except ValueError:
        return None


def _start_router(logs: Path) -> tuple[subprocess.Popen, str]:
    """A router on a free loopback port; returns it and its endpoint (from its ready line)."""
    router = _spawn(
        ["router", "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"], logs / "router.log", pipe=True
    )
    line = router.stdout.readline().decode()
    if READY not in line:
        _stop(router)
        raise RuntimeError(f"the router did not start: {line!r}")
    (logs / "router.log").write_text(line)
    threading.Thread(target=_drain, args=(router.stdout, logs / "router.log"), daemon=True).start()
    return router, line.split(READY, 1)[1].split()[0]


def _wait_for_supervisor(supervisor: subprocess.Popen, stopping: dict) -> int:
    """Wait for the supervisor; on a signal to ``fly``, stop it first (it finalises the record)
    and kill it if it does not stop within :data:`GRACE_S`."""
    forwarded = None
    while supervisor.poll() is None:
        if stopping["sig"] is not None and forwarded is None:
            os.killpg(supervisor.pid, signal.SIGTERM)
            forwarded = time.monotonic()
        if forwarded is not None and time.monotonic() - forwarded > GRACE_S:
            print(f"ndmpc fly: the supervisor did not stop within {GRACE_S:.0f} s; killed", file=sys.stderr)
            os.killpg(supervisor.pid, signal.SIGKILL)
            forwarded = float("inf")
        time.sleep(0.05)
    return supervisor.returncode


def _add_launch_figures(out: Path, t_launch: float, processes: int) -> None:
    """``distributed.launch_to_first_sample_s`` and ``processes`` in the flight's metrics."""
    metrics_path = out / "metrics.json"
    if metrics_path.exists():
        m = json.loads(metrics_path.read_text())
        dist = m.get("distributed", {})
        first = dist.get("first_tick_unix")
        dist["launch_to_first_sample_s"] = None if first is None else first - t_launch
        dist["processes"] = processes
        m["distributed"] = dist
        write_metrics(m, metrics_path)


def flight_keys(scenario: Scenario) -> tuple[str, dict[str, Keys]]:
    """Every process's keys of a new flight, in memory, by role name (``supervisor``,
    ``leader``, ``agent3``), and their scheme. Role keys (the master the supervisor's only)
    where the ticks name every state the agents believe; per-process Ed25519 signatures with a
    real network, where nothing names them (:mod:`ndmpc.bus.auth`), when the ``cryptography``
    package is there (said otherwise: then a member could speak for another vehicle to its
    neighbours)."""
    roles = ["leader", *(f"agent{vid}" for vid in scenario.ids if vid not in scenario.faults.dead_agents)]
    if scenario.network.mode == "real":
        try:
            from ndmpc.bus.secure import signing_key_set

            return "ed25519", signing_key_set(["supervisor", *roles])
        except UserError as err:
            print(f"ndmpc fly: role keys, not per-process signatures, with a real network ({err})", file=sys.stderr)
    master = Keys.new_flight()
    return "roles", {role: master.for_role(role) for role in ["supervisor", *roles]}


def fly(scenario: Scenario, config: Path, out: Path, options: FlyOptions = FlyOptions()) -> int:
    """Fly ``config`` with every role its own process; returns the supervisor's exit code
    (130 when ``fly`` itself was stopped by SIGINT/SIGTERM)."""
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    run = options.run_id or f"{scenario.name}-{secrets.token_hex(4)}"
    # the flight's own keys, each handed to its own process only (an inherited pipe), never on disk
    scheme, keys = flight_keys(scenario)
    t_launch = time.time()
    procs: list[subprocess.Popen] = []
    stopping = {"sig": None}
    progress = None

    def on_signal(signum, _frame) -> None:
        stopping["sig"] = signum

    # kept for the rest of the process: a signal that comes after the flight (while the summary
    # prints) must not kill ``fly`` with a signal's exit code when the flight itself is complete
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, on_signal)
    try:
        router, endpoint = _start_router(logs)
        procs.append(router)
        # the solvers and their layouts into the cache (compiled here on a miss, once, where
        # the agents would each wait for one of them to compile): no agent imports CasADi
        prepare_solvers(scenario)
        dead = len(scenario.faults.dead_agents)
        agents = f"{len(scenario.vehicles) - dead} agents" + (f" ({dead} dead: not started)" if dead else "")
        keyed = "role keys" if scheme == "roles" else "Ed25519 keys per process (network: real)"
        print(
            f"ndmpc fly: run {run}, router {endpoint}, {agents}, V0 and the supervisor, {keyed}; logs in {logs}/",
            flush=True,
        )
        common = [
            "--mode",
            "client",
            "--connect",
            endpoint,
            "--no-multicast-scouting",
            "--run-id",
            run,
            "--reconnect-timeout",
            str(options.reconnect_s),
        ]
        cfg = str(config)

        procs.append(_spawn(["leader", "--config", cfg, *common], logs / "leader.log", keys=keys.pop("leader")))
        for vid in scenario.ids:
            if vid not in scenario.faults.dead_agents:
                argv = ["agent", "--config", cfg, "--id", str(vid), *common]
                procs.append(_spawn(argv, logs / f"agent_{vid}.log", keys=keys.pop(f"agent{vid}")))
        # a progress line every sample: fly draws its own bar or lines from them
        sup = SupervisorOptions(
            out=out,
            run_id=run,
            startup_timeout_s=options.startup_timeout_s,
            rerun_connect=options.rerun_connect,
            spawn_viewer=options.spawn_viewer,
            record=options.record,
            pace_ms=options.pace_ms,
            progress_every=1,
            reconnect_s=options.reconnect_s,
        )
        argv = ["supervisor", "--config", cfg, *common, *sup.argv()]
        supervisor = _spawn(argv, logs / "supervisor.log", pipe=True, keys=keys.pop("supervisor"))
        procs.append(supervisor)
        bar = sys.stderr.isatty() if options.bar is None else options.bar
        progress = _Progress(
            supervisor.stdout, logs / "supervisor.log", steps=scenario.steps, every=options.progress_every, bar=bar
        )
        rc = _wait_for_supervisor(supervisor, stopping)
        # leader and agents leave on the supervisor's stop message; one that died before it
        # could send one (killed during start-up) leaves them waiting: then do not wait long
        grace = GRACE_S if rc >= 0 and stopping["sig"] is None else 2.0
        deadline = time.monotonic() + grace
        for p in procs[1:-1]:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _stop(p)
    finally:
        for p in reversed(procs):
            _stop(p)
        if progress is not None:
            progress.close()
    _add_launch_figures(out, t_launch, len(procs))
    if stopping["sig"] is not None and rc <= 0:  # a clean stop, or killed before it could handle the signal
        return 130
    return 128 - rc if rc < 0 else rc  # killed by a signal: shell style
