"""The rule that closes a sample, once for both flights (SPEC 4, step 4).

When sample k ends, each vehicle (V0 included) either has a state of k, its plan, or not:

- one with a state applies its plan's first input, clipped to what the vehicle can do (its box
  and rate limits; a clip above :data:`CLIP_TOL` is counted against its agent: a well-behaved
  agent's plans are within the limits already, so a clip means it sent what no vehicle can do);
- one without (no agent: dead, or its process gone; or its state missed the deadline) flies the
  next element of its last plan, a hover beyond it (SPEC 3's fallback), recorded as lost or as
  a deadline miss;
- all inputs are applied together (:class:`~ndmpc.plant.world.World`), the record takes the
  plans, the diagnostics, the inputs and the configurations of k + 1, and the states that
  reached the plant are offered to the emulated network (not with ``network.mode: real``,
  where the network itself carries them).

:func:`ndmpc.flight.local.simulate` and :class:`ndmpc.flight.supervisor.Supervisor` both call
:meth:`Plant.close`; nothing else moves a vehicle.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.formation.information import Broadcast
from ndmpc.model import clip_to_limits, fallback_plan
from ndmpc.output.record import FlightRecord
from ndmpc.plant.network import Network
from ndmpc.plant.world import World

CLIP_TOL = 1e-9  #: an input clipped by more than this is counted


class Plant:
    """Ground truth, the emulated network and the record of one flight, and the rule that
    closes each of its samples (module docstring).

    Attributes
    ----------
    world : the configurations, row 0 V0 (:class:`~ndmpc.plant.world.World`).
    network : the emulated network (:class:`~ndmpc.plant.network.Network`).
    record : the flight's record, filled sample by sample.
    u_applied : (N + 1, 4) the inputs applied over the last closed sample [normalised; body frames].
    last_plan : (N + 1, p, 4) each vehicle's plan of the last closed sample.
    leader_lost_samples : samples V0 flew without its process (its state missing and V0 gone).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.world = World(scenario)
        self.network = Network(scenario)
        self.record = FlightRecord.empty(scenario)
        self.record.q[0] = self.world.q
        self.u_applied = np.zeros_like(self.world.q)
        self.last_plan = np.zeros((len(self.world.ids), scenario.horizon, 4))
        self.leader_lost_samples = 0

    @property
    def q(self) -> np.ndarray:
        """(N + 1, 4) the configurations at the current sample [m, m, m, rad; earth frame]."""
        return self.world.q

    def close(
        self, k: int, states: Mapping[int, Broadcast], diagnostics: Mapping[int, Diagnostics], gone: Collection[int]
    ) -> None:
        """Close sample k (module docstring).

        Parameters
        ----------
        states : vehicle id -> its state of k (configuration and plan, as it was sent).
        diagnostics : vehicle id -> its agent's diagnostics of k (V0 has none).
        gone : vehicles whose agent is not there (dead or its process lost): a missing state is
            a loss for them, a deadline miss for the others.
        """
        sc, rec = self.scenario, self.record
        u = np.empty_like(self.world.q)
        arrived = []
        for n, vid in enumerate(self.world.ids):
            state = states.get(vid)
            if state is None:  # the inner loop flies on
                plan = fallback_plan(self.last_plan[n], self.u_applied[n], sc.u_max, sc.du_max)
                lost = vid in gone
                if vid == VIRTUAL_LEADER_ID:
                    self.leader_lost_samples += int(lost)
                else:
                    rec.lost[k, n - 1] = lost
                    rec.deadline_miss[k, n - 1] = not lost
                    rec.fallback[k, n - 1] = True
            else:
                plan = state.plan
                arrived.append(state)
                if vid in diagnostics:
                    rec.put_diagnostics(k, n - 1, diagnostics[vid])
            u[n] = clip_to_limits(plan[0], self.u_applied[n], sc.u_max, sc.du_max)
            if vid != VIRTUAL_LEADER_ID and np.max(np.abs(u[n] - plan[0])) > CLIP_TOL:
                rec.clipped[k, n - 1] = True
            rec.plans[k, n] = plan
            self.last_plan[n] = plan
        if sc.network.mode != "real":
            self.network.send(k, arrived, self.world.q)
        rec.u[k] = u
        self.world.apply(u)
        rec.q[k + 1] = self.world.q
        self.u_applied = u
