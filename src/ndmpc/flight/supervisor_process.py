"""``ndmpc supervisor``: the supervisor as a process (:class:`~ndmpc.flight.supervisor.Supervisor`),
its options, what it writes, and its exit codes.

It persists the record as it flies (``flight.journal``, :mod:`ndmpc.output.journal`), writes
the artefacts and finalises the recording at the end, and only then tells the other
processes that the flight is over. A folder that holds a finished flight is refused (``--force``
replaces it): nothing recorded is overwritten by accident.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ndmpc.bus.auth import Keys
from ndmpc.bus.session import SessionOptions, open_session
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.defaults import PROGRESS_EVERY, RECONNECT_TIMEOUT_S, STARTUP_TIMEOUT_S
from ndmpc.errors import UserError
from ndmpc.flight.supervisor import StartupError, Supervisor
from ndmpc.output.artefacts import write_artefacts
from ndmpc.output.journal import JOURNAL, Journal
from ndmpc.output.metrics import summary
from ndmpc.output.record import FlightRecord


@dataclass(frozen=True)
class SupervisorOptions:
    """What ``ndmpc supervisor`` is told besides the scenario and the session.

    Attributes
    ----------
    out : the output folder (metrics, trajectories, figures, ``flight.rrd``, ``logs/``).
    run_id : the run's id (its keys are ``ndmpc/<run_id>/...``).
    startup_timeout_s : how long to wait for every agent and the leader [s].
    rerun_connect : also stream to a viewer at this URL.
    spawn_viewer : spawn a native viewer and stream to it.
    record : write ``flight.rrd`` (off for benchmarks).
    pace_ms : each sample lasts at least this long [ms] (0: as fast as the agents).
    progress_every : samples between progress lines on stdout.
    reconnect_s : how long the clock waits when every peer is lost at once (the router) [s].
    force : replace a finished flight already in ``out`` (otherwise refused).
    """

    out: Path
    run_id: str
    startup_timeout_s: float = STARTUP_TIMEOUT_S
    rerun_connect: str | None = None
    spawn_viewer: bool = False
    record: bool = True
    pace_ms: float = 0.0
    progress_every: int = PROGRESS_EVERY
    reconnect_s: float = RECONNECT_TIMEOUT_S
    force: bool = False

    def argv(self) -> list[str]:
        """The ``ndmpc supervisor`` arguments that give these options, less the session's
        (``--run-id`` and ``--reconnect-timeout`` travel with the other session arguments,
        :class:`~ndmpc.bus.session.SessionOptions`): what ``ndmpc fly`` spawns it with."""
        argv = [
            "--out",
            str(self.out),
            "--startup-timeout",
            str(self.startup_timeout_s),
            "--progress-every",
            str(self.progress_every),
        ]
        if self.rerun_connect:
            argv += ["--rerun-connect", self.rerun_connect]
        if self.spawn_viewer:
            argv.append("--spawn")
        if not self.record:
            argv.append("--no-rerun")
        if self.pace_ms > 0:
            argv += ["--pace-ms", str(self.pace_ms)]
        if self.force:
            argv.append("--force")
        return argv


def run(scenario: Scenario, session: SessionOptions, options: SupervisorOptions, auth: Keys) -> int:
    """``ndmpc supervisor``: fly, write the artefacts and finalise the recording, and only then
    tell the other processes that the flight is over (so nothing that stops with them, a
    ``docker compose`` abort say, can cut the record short).

    SIGTERM and SIGINT are handled from the start: one that comes before the recording exists
    leaves nothing behind; one that comes later, in start-up or in flight, leaves a finalised
    recording and metrics covering every sample flown (none, in start-up)."""
    from ndmpc.output.rerun_log import Recorder

    stop = threading.Event()
    signalled: list[str] = []

    def on_signal(signum, _frame) -> None:
        signalled.append(signal.Signals(signum).name)
        stop.set()

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, on_signal)
    out = claim_output_folder(Path(options.out), force=options.force)
    with open_session(session) as zs:
        if stop.is_set():
            return exit_code(signalled[0])
        recorder = Recorder(
            scenario,
            out / "flight.rrd",
            run_id=options.run_id,
            connect=options.rerun_connect,
            spawn=options.spawn_viewer,
            enabled=options.record,
        )
        journal = Journal(out / JOURNAL, scenario, run_id=options.run_id)
        sup = Supervisor(
            scenario,
            zs,
            options.run_id,
            auth=auth,
            recorder=recorder,
            journal=journal,
            pace_s=options.pace_ms / 1e3,
            stop=stop,
            progress_every=options.progress_every,
            reconnect_s=options.reconnect_s,
        )
        reason = "aborted"
        try:
            t0 = time.monotonic()
            flown, fly_s, reason = _start_and_fly(sup, options, stop)
            if reason is None:
                return 3  # start-up failed (said on stderr); nothing was recorded
            reason = reason or sup.stop_reason or (signalled[0] if signalled else "")
            reason = reason or ("done" if flown == scenario.steps else "aborted")
            metrics = _write_outputs(sup, recorder, out, flown, fly_s, reason, wall_s=time.monotonic() - t0)
            harm = metrics["distributed"]["verdict"]
        finally:
            journal.close()
            recorder.finish()  # no-op when already finished
            try:
                sup.close(reason if reason is not None else "startup failed")
            except Exception as err:  # the record is safe already; say why the goodbye failed
                print(f"ndmpc supervisor: could not announce the end: {err!r}", file=sys.stderr)
    print(summary(metrics, out))
    if harm["worst"] is not None and reason == "done":
        print(f"ndmpc supervisor: the flight is done but not clean: {harm['says']} (exit {harm['exit_code']})")
    return harm["exit_code"]


def _start_and_fly(sup: Supervisor, options: SupervisorOptions, stop: threading.Event) -> tuple[int, float, str | None]:
    """Wait for the peers, then fly; returns the samples flown, the flight's wall time [s] and
    a stop reason of its own: ``None`` when start-up failed, ``error: ...`` when the flight
    aborted on an exception (the samples before it are kept), ``""`` otherwise."""
    try:
        sup.open(options.startup_timeout_s)
    except StartupError as err:
        if stop.is_set():
            return 0, 0.0, ""
        print(f"ndmpc supervisor: {err}", file=sys.stderr)
        return 0, 0.0, None
    if stop.is_set():
        return 0, 0.0, ""
    sc = sup.sc
    print(
        f"ndmpc supervisor: run {options.run_id!r}: {len(sc.vehicles) - len(sup.dead)} agents and the leader are up "
        f"after {sup.stats.startup_s:.2f} s; flying {sc.steps} samples",
        flush=True,
    )
    t_fly, cpu_fly = time.monotonic(), time.process_time()
    try:
        flown, reason = sup.fly(), ""
    except Exception as err:  # a bug must not lose the samples already flown
        flown, reason = sup.k, f"error: {err!r}"
        print(f"ndmpc supervisor: flight aborted at sample {sup.k}: {err!r}", file=sys.stderr)
    sup.stats.cpu_s = time.process_time() - cpu_fly
    return flown, time.monotonic() - t_fly, reason


def _write_outputs(
    sup: Supervisor, recorder, out: Path, flown: int, fly_s: float, reason: str, *, wall_s: float
) -> dict:
    """Metrics, trajectories and figures of the samples flown, then the finished recording."""
    sc = sup.sc
    rec = sup.record if flown == sc.steps else sup.record.truncated(flown)
    extra = {
        "network": network_metrics(sup),
        "recording": recorder.drain(),
        "distributed": distributed_metrics(sup, sc, rec, flown, fly_s, reason, sup.run),
    }
    metrics = write_artefacts(rec, sc, out, wall_s=wall_s, extra=extra)
    recorder.finish(metrics)
    if metrics["recording"]["errors"]:
        print(
            f"ndmpc supervisor: the recording lost {metrics['recording']['errors']} samples "
            f"({metrics['recording']['last_error']})",
            file=sys.stderr,
        )
    return metrics


def network_metrics(sup: Supervisor) -> dict:
    """The ``network`` block: the emulated network's report (:meth:`~ndmpc.plant.network.Network.report`), its mode,
    and what the real one lost beneath it as the agents counted it (SPEC 8): named broadcasts
    that never arrived (``real_losses``), those fetched from their sender's history instead,
    and the ages of the leader's data the agents actually used (``leader_age``: with a real
    network, what it delivered; emulated, what the emulation named)."""
    agents = {vid: r for vid, r in sup.received.items() if vid != VIRTUAL_LEADER_ID}
    ages = sup.record.leader_age[sup.record.leader_age >= 0]  # -1: no data, or not flown
    values, counts = np.unique(ages, return_counts=True)
    return sup.net.report() | {
        "mode": sup.sc.network.mode,
        "real_losses": sum(r.real_losses for r in agents.values()),
        "fetched": sum(r.fetched for r in agents.values()),
        "real_losses_by_agent": {str(v): r.real_losses for v, r in sorted(agents.items()) if r.real_losses},
        "leader_age": {
            "p50": float(np.median(ages)) if ages.size else None,
            "max": int(ages.max()) if ages.size else None,
            "samples_by_age": {str(int(a)): int(c) for a, c in zip(values, counts, strict=True)},
        },
    }


#: what harms a finished flight, worst first: its name in ``distributed.verdict``, the exit code
#: it ends ``ndmpc supervisor`` (and ``fly``) with, and what it means
HARMS = (
    ("forged", 8, "a member forged or contradicted another process's messages"),
    ("lost", 7, "a vehicle flew samples without its agent (its process gone)"),
    ("deadline", 6, "an agent's state missed the deadline: its vehicle flew its last plan"),
)


def verdict(sup: Supervisor, rec: FlightRecord, flown: int, reason: str) -> dict:
    """``distributed.verdict``: what harmed the flight, by :data:`HARMS` (``forged``: states and
    hellos whose members' tag verified and role tag did not, second different states of one
    vehicle and sample, second proven sessions of one vehicle; ``lost``: samples flown without
    an agent or V0, agents declared dead in ``faults.dead_agents`` excepted; ``deadline``: states
    that missed it), the worst of them, and the exit code: a stop's own (:func:`exit_code`) when
    the flight did not finish, else the worst harm's, 0 when clean. What strangers sent and
    was refused (``not a member``, ``malformed``...) harms nothing by itself and is in
    ``bad_reasons``; where a flight was harmed, ``says`` adds how much was refused meanwhile,
    and its commonest reason (a flood that cost deadlines is named with them)."""
    refusals = sup.stats.refusals
    alive = [n for n, vid in enumerate(rec.ids[1:]) if int(vid) not in sup.dead]
    found = {
        "forged": refusals.of("forged")
        + refusals.of("conflict")
        + sum(1 for e in sup.events if e["event"] == "conflict"),
        "lost": int(rec.lost[:flown][:, alive].sum()) + int(sup.plant.leader_lost_samples),
        "deadline": int(rec.deadline_miss[:flown].sum()),
    }
    said = judge(found, reason)
    counts = refusals.counts()
    if counts and not said["clean"]:
        commonest = max(counts, key=counts.__getitem__)
        said["says"] += f"; meanwhile {refusals.total} messages refused, most as {commonest!r} ({counts[commonest]})"
    return said | {"replays": refusals.of("replay"), "refused": refusals.total}


def judge(found: dict[str, int], reason: str) -> dict:
    """The verdict of a flight that stopped for ``reason`` and met ``found`` (a count for each
    name of :data:`HARMS`): ``clean``, ``worst`` (the first harm of :data:`HARMS` found, or
    None), ``exit_code`` and ``says`` (each harm found, in words)."""
    worst = next((h for h in HARMS if found.get(h[0], 0) > 0), None)
    code = exit_code(reason) if reason != "done" else (worst[1] if worst else 0)
    says = "; ".join(f"{found[name]} x {what}" for name, _, what in HARMS if found.get(name, 0))
    return {
        "clean": worst is None,
        "worst": None if worst is None else worst[0],
        "exit_code": code,
        "findings": {name: int(found.get(name, 0)) for name, _, _ in HARMS},
        "says": says or "clean",
    }


def exit_code(reason: str) -> int:
    """The exit code of a stop reason: 0 for a finished flight (:func:`verdict` says what harmed
    it), 130 when stopped by a signal, 4 when a peer left, 5 when the router (or every peer) was
    lost for good, 1 on error."""
    if reason == "done":
        return 0
    if reason in ("SIGTERM", "SIGINT"):
        return 130
    if reason.endswith(" left"):
        return 4
    if reason.startswith(("router lost", "every peer lost")):
        return 5
    return 1


FLIGHT_FILES = ("metrics.json", "trajectories.npz", "fig3.png", "fig4.png", "flight.rrd", JOURNAL)


def claim_output_folder(out: Path, *, force: bool) -> Path:
    """``out`` made ready for a new flight: refused when a flight is already there (its
    metrics, recording or journal), unless ``force``, which removes that flight's files first."""
    found = [name for name in FLIGHT_FILES if (out / name).exists()]
    if found and not force:
        raise UserError(
            f"--out {out}: holds a flight already ({', '.join(found)}); choose another folder, or --force to replace it"
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(f"--out {out}: cannot make the folder ({err.strerror}); choose a writable path") from None
    for name in found:
        (out / name).unlink()
    return out


def distributed_metrics(
    sup: Supervisor, scenario: Scenario, rec: FlightRecord, flown: int, fly_s: float, reason: str, run_id: str
) -> dict:
    """The ``distributed`` block of ``metrics.json``."""
    wait = np.asarray(sup.stats.wait_s[:flown])
    agents = [vid for vid in scenario.ids if vid not in sup.dead]
    n_agents = max(1, len(agents))
    received_bytes = sum(sup.received[vid].bytes_in for vid in agents if vid in sup.received)
    compute = np.asarray(sup.stats.compute_s[:flown])
    n_veh = len(scenario.vehicles) + 1
    return {
        "run_id": run_id,
        "stop_reason": reason,
        "samples_flown": flown,
        "startup_s": sup.stats.startup_s,
        "first_tick_unix": sup.stats.first_tick_unix,
        "fly_s": fly_s,
        # CPU time of the supervisor process over the flight (all its threads: Rerun included)
        "supervisor_cpu_s": sup.stats.cpu_s,
        "sample_ms_p50": float(np.median(wait) * 1e3) if flown else float("nan"),
        "sample_ms_max": float(wait.max() * 1e3) if flown else float("nan"),
        # the wait for the last state of a sample, less the longest time any process spent
        # from its tick to its state (decoding, prediction, solve, encoding): what the
        # messages and the synchronisation cost
        "messaging_ms_per_sample_p50": float(np.median(wait - compute) * 1e3) if flown else float("nan"),
        "compute_ms_per_sample_p50": float(np.median(compute) * 1e3) if flown else float("nan"),
        "verdict": verdict(sup, rec, flown, reason),
        "bad_messages": sup.stats.bad_messages,
        "bad_reasons": sup.stats.bad_reasons,
        "bad_examples": sup.stats.refusals.examples(),
        "conflicting_states": sup.stats.conflicting_states,
        "unproven_tokens": sup.peers.unproven(),
        # the longest each vehicle's process was silent (no beat, no state) while pinned [s]
        "silence_max_s": {str(v): s for v, s in sorted(sup.stats.silence_max_s.items())},
        "late_messages": sup.stats.late_messages,
        "peer_events": sup.events,
        "leader_lost_samples": sup.plant.leader_lost_samples,
        # what one vehicle sends a sample (its state: configuration, plan, diagnostics)
        "bytes_sent_per_vehicle_sample": sup.stats.bytes_in / max(1, flown * n_veh),
        # what one agent receives a sample (its tick, the states of the cells and ancestors it
        # listens to, what it fetched), as the agents count it (SPEC 8: bounded by density)
        "bytes_received_per_agent_sample": received_bytes / max(1, flown * n_agents),
        # of which its tick (names only: no broadcast travels in a supervisor's message)
        "tick_bytes_per_vehicle_sample": sup.stats.bytes_ticks / max(1, flown * n_veh),
        "payload_bytes_per_broadcast": 8 * (4 + 4 * scenario.horizon),
    }
