"""The agent of one vehicle, as both flights run it: what it hears, and what it decides.

:class:`Agent` keeps the freshest broadcast of every vehicle it listens to
(:func:`ndmpc.formation.topology.listens_to`) and decides each sample with its
:class:`~ndmpc.control.controller.AgentController`. The single-process flight
(:mod:`ndmpc.flight.local`) and the agent process (:mod:`ndmpc.flight.agent_process`) drive the very
same object, so they compute bit-identical inputs from identical deliveries.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.controller import (
    AgentController,
    Decision,
    LocalProblems,
    build_problems,
)
from ndmpc.formation.information import Broadcast, Inbox, priors
from ndmpc.formation.topology import listens_to


class Agent:
    """Vehicle ``vehicle_id``'s agent: an inbox of what it heard and its controller.

    Parameters
    ----------
    problems : prebuilt local problems (the agents of one flight share one shape).
    """

    def __init__(self, scenario: Scenario, vehicle_id: int, *, problems: LocalProblems | None = None) -> None:
        self.id = vehicle_id
        self.controller = AgentController(scenario, vehicle_id, problems=problems)  # builds / loads the solvers
        self.sources = listens_to(scenario, vehicle_id)
        self._listening = set(self.sources)
        self.inbox = Inbox(priors(scenario, self.sources))

    def step(self, k: int, q: np.ndarray, u_applied: np.ndarray, delivered: Iterable[Broadcast]) -> Decision:
        """Take in what the links deliver at k (a sender it does not listen to is ignored), then
        decide from its own configuration ``q`` (4,) [earth frame] and the input applied at k-1
        ``u_applied`` (4,) [normalised; body frame]."""
        arrived = {b.vehicle for b in delivered if b.vehicle in self._listening and self.inbox.receive(b)}
        return self.controller.decide(k, q, u_applied, self.inbox.news, arrived)


def make_agents(scenario: Scenario) -> dict[int, Agent]:
    """One agent per vehicle, sharing the built problems (they have the same shape)."""
    problems = build_problems(scenario)
    return {vid: Agent(scenario, vid, problems=problems) for vid in scenario.ids}
