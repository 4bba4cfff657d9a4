"""The whole formation in one process, lock-step: the reference the distributed flight matches.

Information pattern (SPEC section 4), sample by sample:

1. the emulated network delivers to each agent what its links carry at k (every broadcast
   stamped ``k - tau`` with the paper's network; :class:`ndmpc.plant.network.Network`);
2. every agent decides from its own configuration at k (no delay), the input applied at k-1,
   and the freshest broadcasts it holds (:class:`ndmpc.control.agent.Agent`);
3. every vehicle, V0 included, broadcasts its configuration at k and its plan;
4. all inputs of k are applied together (:class:`ndmpc.plant.world.World`).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ndmpc.config import Scenario
from ndmpc.control.agent import Agent, make_agents
from ndmpc.errors import UserError
from ndmpc.formation.information import Broadcast
from ndmpc.formation.reference import VirtualLeader
from ndmpc.model import fallback_plan
from ndmpc.output.record import FlightRecord
from ndmpc.plant.network import Network
from ndmpc.plant.world import World


def simulate(
    scenario: Scenario,
    *,
    progress: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    network: dict | None = None,
    agents: dict[int, Agent] | None = None,
) -> FlightRecord:
    """Fly the scenario in one process and return its record.

    Parameters
    ----------
    progress : called with k after each sample (a progress bar).
    should_stop : polled each sample; a true answer ends the flight early, and the record
        keeps every sample that ran.
    network : when given, filled with the network's report (what it lost, cut, duplicated).
    agents : the agents to fly (default :func:`~ndmpc.control.agent.make_agents`; benchmarks
        pass their own to watch the solvers).
    """
    if scenario.network.mode == "real":
        raise UserError(f"scenario {scenario.name!r}: network mode 'real' uses whatever the real network "
                        "delivers; fly it with ndmpc fly (simulate emulates the network: mode 'emulated')")
    K = scenario.steps
    agents = agents if agents is not None else make_agents(scenario)  # dead agents' are never asked
    world = World(scenario)
    net = Network(scenario)
    leader = VirtualLeader(scenario)
    rec = FlightRecord.empty(scenario)
    rec.q[0] = world.q
    u_applied = np.zeros_like(world.q)
    dead = set(scenario.faults.dead_agents)
    last_plan = np.zeros((len(world.ids), scenario.horizon, 4))
    ran = K
    for k in range(K):
        if should_stop is not None and should_stop():
            ran = k
            break
        due = net.due(k)
        u = np.zeros_like(world.q)
        rec.plans[k, 0] = leader.plan(k)
        u[0] = rec.plans[k, 0, 0]
        for n, vid in enumerate(scenario.ids, start=1):
            if vid in dead:  # no agent: the inner loop flies out the last plan and hovers
                net.stats.undeliverable += len(due.get(vid, ()))
                rec.plans[k, n] = fallback_plan(last_plan[n], u_applied[n], scenario.u_max, scenario.du_max)
                rec.lost[k, n - 1] = rec.fallback[k, n - 1] = True
            else:
                dec = agents[vid].step(k, world.q[n], u_applied[n], due.get(vid, ()))
                rec.plans[k, n] = dec.plan
                rec.put_diagnostics(k, n - 1, dec.diagnostics)
            u[n] = rec.plans[k, n, 0]
        last_plan = rec.plans[k].copy()
        net.send(k, [Broadcast(vid, k, world.q[n].copy(), rec.plans[k, n].copy()) for n, vid in enumerate(world.ids)
                     if vid not in dead], world.q)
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
