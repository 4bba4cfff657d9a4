"""The whole formation in one process, lock-step: the reference the distributed flight matches.

Information pattern (SPEC section 4), sample by sample:

1. the emulated network delivers to each agent what its links carry at k (every broadcast
   stamped ``k - tau`` with the paper's network; :class:`ndmpc.plant.network.Network`);
2. every agent decides from its own configuration at k (no delay), the input applied at k-1,
   and the freshest broadcasts it holds (:class:`ndmpc.control.agent.Agent`);
3. every vehicle, V0 included, broadcasts its configuration at k and its plan;
4. the plant closes the sample (:meth:`ndmpc.plant.sample.Plant.close`, the rule the
   distributed flight's supervisor applies too): all inputs of k applied together.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.agent import Agent, make_agents
from ndmpc.errors import UserError
from ndmpc.formation.information import Broadcast
from ndmpc.formation.reference import VirtualLeader
from ndmpc.output.record import FlightRecord
from ndmpc.plant.sample import Plant


def simulate(
    scenario: Scenario,
    *,
    progress: Callable[[int], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    network: dict | None = None,
    agents: dict[int, Agent] | None = None,
    on_sample: Callable[[int, Plant], bool | None] | None = None,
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
    on_sample : called with k and the plant once sample k is closed (its ``q`` holds the
        configurations at k + 1); a true answer ends the flight there, the record keeping
        samples 0..k.
    """
    if scenario.network.mode == "real":
        raise UserError(
            f"scenario {scenario.name!r}: network mode 'real' uses whatever the real network "
            "delivers; fly it with ndmpc fly (simulate emulates the network: mode 'emulated')"
        )
    K = scenario.steps
    agents = agents if agents is not None else make_agents(scenario)  # dead agents' are never asked
    plant = Plant(scenario)
    leader = VirtualLeader(scenario)
    dead = set(scenario.faults.dead_agents)
    ran = K
    for k in range(K):
        if should_stop is not None and should_stop():
            ran = k
            break
        due = plant.network.due(k)
        q = plant.q
        told = plant.measured  # each agent's configuration as it is told (the truth, but for the plant's noise)
        states = {VIRTUAL_LEADER_ID: Broadcast(VIRTUAL_LEADER_ID, k, q[0].copy(), leader.plan(k))}
        diagnostics = {}
        for n, vid in enumerate(scenario.ids, start=1):
            if vid in dead:  # no agent: the plant flies its vehicle on (out the last plan, then a hover)
                plant.network.stats.undeliverable += len(due.get(vid, ()))
                continue
            dec = agents[vid].step(k, told[n], plant.u_applied[n], due.get(vid, ()))
            states[vid] = Broadcast(vid, k, dec.q.copy(), dec.plan.copy(), dec.drift)
            diagnostics[vid] = dec.diagnostics
        plant.close(k, states, diagnostics, gone=dead)
        if progress is not None:
            progress(k)
        if on_sample is not None and on_sample(k, plant):
            ran = k + 1
            break
    if network is not None:
        network.update(plant.network.report())
    return plant.record if ran == K else plant.record.truncated(ran)


def run_simulation(
    scenario: Scenario,
    *,
    show_progress: bool = False,
    on_sample: Callable[[int, Plant], bool | None] | None = None,
) -> tuple[FlightRecord, float, dict]:
    """:func:`simulate` with an optional tqdm bar (and ``on_sample``, as there); returns the
    record, wall time [s] and the network's report (:meth:`~ndmpc.plant.network.Network.report`)."""
    bar = None
    if show_progress:
        from tqdm import tqdm

        bar = tqdm(total=scenario.steps, unit="sample", desc=f"simulate {scenario.name}")
    t0 = time.perf_counter()
    network: dict = {}
    try:
        rec = simulate(
            scenario, progress=(lambda k: bar.update(1)) if bar else None, network=network, on_sample=on_sample
        )
    finally:
        if bar is not None:
            bar.close()
    return rec, time.perf_counter() - t0, network
