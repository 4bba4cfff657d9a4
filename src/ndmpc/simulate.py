"""The whole formation in one process, lock-step: the reference the distributed flight matches.

Information pattern (SPEC section 4), sample by sample:

1. the emulated network delivers to each agent what its links carry at k (every broadcast
   stamped ``k - tau`` with the paper's network; :class:`ndmpc.supervisor.network.Network`);
2. every agent decides from its own configuration at k (no delay), the input applied at k-1,
   and the freshest broadcasts it holds (:class:`ndmpc.control.AgentController`);
3. every vehicle, V0 included, broadcasts its configuration at k and its plan;
4. all inputs of k are applied together (:class:`ndmpc.supervisor.world.World`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.controller import AgentController
from ndmpc.control.information import Broadcast, Inbox, prior_broadcast
from ndmpc.control.problem import build_problem
from ndmpc.leader.reference import reference_inputs
from ndmpc.record import FlightRecord
from ndmpc.supervisor.network import Network, listens_to
from ndmpc.supervisor.world import World


def priors(scenario: Scenario, sources: list[int]) -> dict[int, Broadcast]:
    """:func:`prior_broadcast` of each source: everyone at rest at its start."""
    starts = {VIRTUAL_LEADER_ID: scenario.leader.start, **{v.id: v.start for v in scenario.vehicles}}
    return {s: prior_broadcast(s, np.asarray(starts[s]), scenario.horizon) for s in sources}


def leader_plan(u0: np.ndarray, k: int, horizon: int) -> np.ndarray:
    """V0's exact plan at k: its inputs ``u0[k..k+p-1]`` (p, 4)."""
    return u0[k : k + horizon].copy()


def make_controllers(scenario: Scenario) -> dict[int, AgentController]:
    """One controller per vehicle; all share one built problem (they have the same shape)."""
    problem = build_problem(scenario, len(scenario.vehicles) - 1)
    return {vid: AgentController(scenario, vid, problem=problem) for vid in scenario.ids}


def simulate(
    scenario: Scenario,
    *,
    progress: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    network: dict | None = None,
) -> FlightRecord:
    """Fly the scenario in one process and return its record.

    Parameters
    ----------
    progress : called with k after each sample (a progress bar).
    should_stop : polled each sample; a true answer ends the flight early, and the record
        keeps every sample that ran.
    network : when given, filled with the network's report (what it lost, cut, duplicated).
    """
    K, p = scenario.steps, scenario.horizon
    controllers = make_controllers(scenario)
    inboxes = {vid: Inbox(priors(scenario, listens_to(scenario, vid))) for vid in scenario.ids}
    world = World(scenario)
    net = Network(scenario)
    u0 = reference_inputs(scenario, K + p)
    rec = FlightRecord.empty(scenario)
    rec.q[0] = world.q
    u_applied = np.zeros_like(world.q)
    ran = K
    for k in range(K):
        if should_stop is not None and should_stop():
            ran = k
            break
        for receiver, msgs in net.due(k).items():
            for msg in msgs:
                inboxes[receiver].receive(msg)
        u = np.zeros_like(world.q)
        u[0] = u0[k]
        rec.plans[k, 0] = leader_plan(u0, k, p)
        for n, vid in enumerate(scenario.ids, start=1):
            dec = controllers[vid].decide(k, world.q[n], u_applied[n], inboxes[vid].news)
            u[n] = dec.u
            rec.plans[k, n] = dec.plan
            rec.solve_ms[k, n - 1] = dec.solve_ms
            rec.success[k, n - 1] = dec.success
            rec.rescued[k, n - 1] = dec.rescued
            rec.fallback[k, n - 1] = dec.fallback
            rec.iterations[k, n - 1] = dec.iterations
            rec.mode[k, n - 1] = dec.choice.mode
            rec.followed[k, n - 1] = dec.choice.leader
            rec.leader_age[k, n - 1] = dec.choice.age
        net.send(k, [Broadcast(vid, k, world.q[n].copy(), rec.plans[k, n].copy()) for n, vid in enumerate(world.ids)])
        rec.u[k] = u
        world.apply(u)
        rec.q[k + 1] = world.q
        u_applied = u
        if progress is not None:
            progress(k)
    if network is not None:
        network.update(net.report())
    return rec if ran == K else rec.truncated(ran)


def run_simulation(scenario: Scenario, *, show_progress: bool = False) -> tuple[FlightRecord, float, dict]:
    """:func:`simulate` with an optional tqdm bar; returns the record, wall time [s] and the
    network's report (:meth:`Network.report`)."""
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=scenario.steps, unit="sample", desc=f"simulate {scenario.name}")
    t0 = time.perf_counter()
    network: dict = {}
    try:
        rec = simulate(scenario, progress=(lambda k: bar.update(1)) if bar else None, network=network)
    finally:
        if bar is not None:
            bar.close()
    return rec, time.perf_counter() - t0, network
