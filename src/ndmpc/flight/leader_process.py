"""The virtual leader V0's process (``ndmpc leader``): publishes its configuration and its
exact future inputs (its plan) once per sample."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from ndmpc.bus.auth import Keys
from ndmpc.bus.dataplane import Hearing
from ndmpc.bus.endpoint import Step, serve
from ndmpc.bus.messages import StateMessage
from ndmpc.bus.session import SessionOptions, open_session
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.defaults import RECONNECT_TIMEOUT_S
from ndmpc.formation.information import Broadcast
from ndmpc.formation.reference import VirtualLeader


def leader_step(scenario: Scenario) -> Step:
    """V0's per-sample function for :func:`ndmpc.bus.endpoint.serve`: its configuration at k
    (measured by the supervisor) and its exact inputs ``u0[k..k+p-1]`` as its plan."""
    leader = VirtualLeader(scenario)

    def step(k: int, q: np.ndarray, _u_applied: np.ndarray, _delivered: list[Broadcast]) -> StateMessage:
        return StateMessage(Broadcast(VIRTUAL_LEADER_ID, k, q, leader.plan(k)))

    return step


def run(
    scenario: Scenario, session: SessionOptions, *, run_id: str, auth: Keys, reconnect_s: float = RECONNECT_TIMEOUT_S
) -> int:
    cpu0 = time.process_time()
    with open_session(session) as zs:
        stats = serve(
            zs,
            run=run_id,
            vid=VIRTUAL_LEADER_ID,
            role="leader",
            hearing=Hearing.of(scenario, VIRTUAL_LEADER_ID),
            step=leader_step(scenario),
            auth=auth,
            reconnect_s=reconnect_s,
        )
    print(
        json.dumps(
            {
                "leader": 0,
                "stop_reason": stats.stop_reason,
                "samples": stats.samples,
                "bad_messages": stats.bad_messages,
                "bad_reasons": stats.bad_reasons,
                "stale_ticks": stats.stale_ticks,
                "unproven_tokens": stats.unproven_tokens,
                "challenges": stats.challenges,
                "cpu_s_flight": time.process_time() - cpu0,
                "cpu_s_flying": stats.cpu_s_flying,
                "cpu_s_main": stats.cpu_s_main,
                "cpu_s_parts": stats.cpu_s_parts,
            }
        ),
        file=sys.stderr,
    )
    return 0
