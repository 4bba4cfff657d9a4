"""The agent process of one vehicle: bus in, solve, bus out (``ndmpc agent``)."""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time

import numpy as np

from ndmpc.bus.endpoint import serve
from ndmpc.bus.messages import StateMessage
from ndmpc.bus.session import open_session
from ndmpc.config import Scenario
from ndmpc.control.controller import AgentController
from ndmpc.control.information import Broadcast, Inbox
from ndmpc.simulate import priors
from ndmpc.supervisor.network import listens_to


class AgentNode:
    """The decision side of the agent process; exactly the single-process flight's agent."""

    def __init__(self, scenario: Scenario, vid: int) -> None:
        self.controller = AgentController(scenario, vid)  # builds / loads the compiled solver
        self.sources = set(listens_to(scenario, vid))
        self.inbox = Inbox(priors(scenario, sorted(self.sources)))
        self.vid = vid

    def step(self, k: int, q: np.ndarray, u_applied: np.ndarray, delivered: list[Broadcast]) -> StateMessage:
        for b in delivered:
            if b.vehicle in self.sources:
                self.inbox.receive(b)
        dec = self.controller.decide(k, q, u_applied, self.inbox.news)
        return StateMessage(Broadcast(self.vid, k, q, dec.plan), solve_ms=dec.solve_ms, success=dec.success,
                            rescued=dec.rescued, fallback=dec.fallback, iterations=dec.iterations,
                            mode=dec.choice.mode, followed=dec.choice.leader, leader_age=dec.choice.age)


def run(scenario: Scenario, vid: int, args: argparse.Namespace) -> int:
    scenario.vehicle(vid)  # a clear KeyError before any network work
    node = AgentNode(scenario, vid)
    cpu0 = time.process_time()
    with open_session(args) as session:
        stats = serve(session, run=args.run_id, vid=vid, role="agent", horizon=scenario.horizon, step=node.step,
                      steps=scenario.steps)
    c = node.controller.stats
    print(json.dumps({"agent": vid, "stop_reason": stats.stop_reason, "samples": stats.samples, "solves": c.solves, "failures": c.failures,
                      "fallbacks": c.fallbacks, "rescues": c.rescues,
                      "clipped": c.clipped, "solver_statuses": c.statuses, "bad_messages": stats.bad_messages,
                      "bad_reasons": stats.bad_reasons, "modes": c.modes, "switches": c.switches,
                      "stale_ticks": stats.stale_ticks, "skipped_ticks": stats.skipped_ticks,
                      "bytes_out": stats.bytes_out, "bytes_in": stats.bytes_in,
                      "solve_ms_total": float(sum(c.solve_ms)),
                      "cpu_s_flight": time.process_time() - cpu0,
                      "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}), file=sys.stderr)
    return 0
