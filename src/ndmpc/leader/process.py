"""The virtual leader V0's process (``ndmpc leader``): publishes its configuration and its
exact future inputs (its plan) once per sample."""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from ndmpc.bus.endpoint import serve
from ndmpc.bus.messages import StateMessage
from ndmpc.bus.session import open_session
from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.information import Broadcast
from ndmpc.leader.reference import reference_inputs
from ndmpc.simulate import leader_plan


def leader_step(scenario: Scenario):
    """V0's per-sample function for :func:`ndmpc.bus.endpoint.serve`: its configuration at k
    (measured by the supervisor) and its exact inputs ``u0[k..k+p-1]`` as its plan."""
    p = scenario.horizon
    u0 = reference_inputs(scenario, scenario.steps + p)

    def step(k: int, q: np.ndarray, _u_applied: np.ndarray, _delivered: list[Broadcast]) -> StateMessage:
        return StateMessage(Broadcast(VIRTUAL_LEADER_ID, k, q, leader_plan(u0, min(k, scenario.steps - 1), p)))

    return step


def run(scenario: Scenario, args: argparse.Namespace) -> int:
    cpu0 = time.process_time()
    with open_session(args) as session:
        stats = serve(session, run=args.run_id, vid=VIRTUAL_LEADER_ID, role="leader", horizon=scenario.horizon,
                      step=leader_step(scenario), steps=scenario.steps)
    print(json.dumps({"leader": 0, "stop_reason": stats.stop_reason, "samples": stats.samples,
                      "bad_messages": stats.bad_messages, "bad_reasons": stats.bad_reasons,
                      "cpu_s_flight": time.process_time() - cpu0}), file=sys.stderr)
    return 0
