"""The agent process of one vehicle (``ndmpc agent``): bus in, :class:`~ndmpc.control.agent.Agent`
decides, bus out."""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

from ndmpc.bus.auth import Keys
from ndmpc.bus.dataplane import Hearing
from ndmpc.bus.endpoint import EndpointStats, serve
from ndmpc.bus.messages import StateMessage
from ndmpc.bus.session import SessionOptions, open_session
from ndmpc.config import Scenario
from ndmpc.control.agent import Agent
from ndmpc.defaults import RECONNECT_TIMEOUT_S
from ndmpc.errors import UserError
from ndmpc.formation.information import Broadcast


def check_vehicle(scenario: Scenario, vid: int) -> None:
    """Refuse, by name, an id that is not one of the scenario's vehicles."""
    if vid not in scenario.ids:
        raise UserError(
            f"--id {vid}: scenario {scenario.name!r} has no vehicle {vid} "
            f"(its vehicles: {', '.join(map(str, scenario.ids))})"
        )


def run(
    scenario: Scenario,
    vid: int,
    session: SessionOptions,
    *,
    run_id: str,
    auth: Keys,
    reconnect_s: float = RECONNECT_TIMEOUT_S,
) -> int:
    """Fly vehicle ``vid``'s agent until the flight ends; prints its statistics as one JSON line
    on stderr (the tests and benchmarks read it)."""
    check_vehicle(scenario, vid)  # before any network or compile work
    agent = Agent(scenario, vid)

    def step(k: int, q: np.ndarray, u_applied: np.ndarray, delivered: list[Broadcast]) -> StateMessage:
        dec = agent.step(k, q, u_applied, delivered)
        return StateMessage(Broadcast(vid, k, dec.q, dec.plan, dec.drift), dec.diagnostics)

    cpu0 = time.process_time()
    with open_session(session) as zs:
        stats = serve(
            zs,
            run=run_id,
            vid=vid,
            role="agent",
            hearing=Hearing.of(scenario, vid),
            step=step,
            auth=auth,
            reconnect_s=reconnect_s,
        )
    print(json.dumps(agent_report(agent, stats, time.process_time() - cpu0)), file=sys.stderr)
    return 0


def agent_report(agent: Agent, stats: EndpointStats, cpu_s: float) -> dict:
    """The agent's last log line: its solver's and its endpoint's counts."""
    c = agent.controller.stats
    return {
        "agent": agent.id,
        "stop_reason": stats.stop_reason,
        "samples": stats.samples,
        "solves": c.solves,
        "failures": c.failures,
        "fallbacks": c.fallbacks,
        "rescues": c.rescues,
        "clipped": c.clipped,
        "solver_statuses": c.statuses,
        "bad_messages": stats.bad_messages,
        "bad_reasons": stats.bad_reasons,
        "bad_examples": stats.refusals.examples(),
        "modes": c.modes,
        "switches": c.switches,
        "unheard": c.unheard,
        "stale_ticks": stats.stale_ticks,
        "skipped_ticks": stats.skipped_ticks,
        "bytes_out": stats.bytes_out,
        "bytes_in": stats.bytes_in,
        "supervisor_absences": stats.supervisor_absences,
        "real_losses": stats.real_losses,
        "fetched": stats.fetched,
        "subscription_changes": stats.subscription_changes,
        "cells_max": stats.cells_max,
        "states_dropped": stats.states_dropped,
        "unproven_tokens": stats.unproven_tokens,
        "challenges": stats.challenges,
        "solve_ms_total": float(sum(c.solve_ms)),
        "cpu_s_flight": cpu_s,
        "cpu_s_flying": stats.cpu_s_flying,
        "cpu_s_main": stats.cpu_s_main,
        "cpu_s_parts": stats.cpu_s_parts,
        "peak_rss_mib": peak_resident_mib(),
        "pss_mib": proportional_set_mib(),
        # the Ipopt rescue (CasADi's) at its first use; with its solvers cached an agent needs none else
        "casadi_loaded": "casadi" in sys.modules,
        "rescue_preloaded": agent.controller.rescue is not None and not agent.controller.rescue.lazy,
    }


def peak_resident_mib() -> float:
    """This process's peak resident set [MiB], its own: the kernel's high-water mark of its
    address space (``VmHWM``). ``getrusage``'s ``ru_maxrss`` is not that on Linux: it keeps the
    high-water mark of the address space an ``exec`` replaced, so a process started by
    ``subprocess`` reports at least its parent's size at the fork (every agent of ``fly``
    reported the launcher's). ``ru_maxrss`` only where ``/proc`` does not say."""
    peak = proc_mib("/proc/self/status", "VmHWM:")
    return peak if peak is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def proportional_set_mib() -> float | None:
    """This process's proportional set size [MiB]: its private pages plus its share of the
    pages it shares with other processes (the libraries every agent maps), which the resident
    set counts whole in each; what N agents need is N times this. None where the kernel does
    not say (not Linux)."""
    return proc_mib("/proc/self/smaps_rollup", "Pss:")


def proc_mib(path: str | Path, field: str) -> float | None:
    """The ``field`` line of a ``/proc`` file (in kB there) [MiB]; None where it is not (no
    such file or process, not Linux)."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(field):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None
