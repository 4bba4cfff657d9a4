"""The rule that closes a sample, once for both flights (SPEC 4, step 4).

When sample k ends, each vehicle (V0 included) either has a state of k, its plan, or not:

- one with a state applies its plan's first input (less the drift it states, where its agent
  predicts what the vehicle flies: its plan is motions, SPEC 11), clipped to what the vehicle
  can do (its box and rate limits; a clip above :data:`CLIP_TOL` is counted against its agent:
  a well-behaved agent's plans are within the limits already, so a clip means it sent what no
  vehicle can do);
- one without (no agent: dead, or its process gone; or its state missed the deadline) flies the
  next element of its last plan, a hover beyond it (SPEC 3's fallback), recorded as lost or as
  a deadline miss;
- all inputs are applied together (:class:`~ndmpc.plant.world.World`), through the plant's
  lag and wind (:mod:`ndmpc.plant.disturbance`; off by default), the record takes the plans,
  the diagnostics, the inputs, the configurations of k + 1 and what the agents were told, and
  the states that reached the plant, with every moving obstacle's measured state of k (SPEC 9),
  are offered to the emulated network (not with ``network.mode: real``, where the network
  itself carries them);
- the configurations each agent is told at k + 1 are drawn (``Plant.measured``: the truth
  with the localisation noise).

:func:`ndmpc.flight.local.simulate` and :class:`ndmpc.flight.supervisor.Supervisor` both call
:meth:`Plant.close`; nothing else moves a vehicle.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping

import numpy as np

from ndmpc.config import VIRTUAL_LEADER_ID, Scenario
from ndmpc.control.advice import refuse_unreachable
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.formation.information import Broadcast
from ndmpc.model import clip_to_limits, fallback_plan
from ndmpc.model.obstacles import ObstacleWorld
from ndmpc.output.record import FlightRecord
from ndmpc.plant.disturbance import Disturbances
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
    measured : (N + 1, 4) what each agent is told of its configuration at the current sample.
    obstacle_states : the moving obstacles' measured states of the last closed sample.
    """

    def __init__(self, scenario: Scenario) -> None:
        refuse_unreachable(scenario)  # a place inside an obstacle all flight long: refused by name
        self.scenario = scenario
        self.world = World(scenario)
        self.network = Network(scenario)
        self.record = FlightRecord.empty(scenario)
        self.record.q[0] = self.world.q
        self.u_applied = np.zeros_like(self.world.q)
        self.last_plan = np.zeros((len(self.world.ids), scenario.horizon, 4))
        self.leader_lost_samples = 0
        self.last_drift = np.zeros_like(self.world.q)  # each vehicle's last stated drift (plan - command)
        self.disturbances = Disturbances(scenario)
        self.obstacles = ObstacleWorld(scenario)
        self.record.obstacle_track[0] = self.obstacles.track[0]
        self.measured = self.disturbances.measured(0, self.world.q)
        self.obstacle_states: list[Broadcast] = []

    @property
    def q(self) -> np.ndarray:
        """(N + 1, 4) the configurations at the current sample [m, m, m, rad; earth frame]."""
        return self.world.q

    @property
    def positions(self) -> np.ndarray:
        """(N + 1 + M, 4) V0's, the vehicles' and the M moving obstacles' true configurations
        at the current sample [m, rad; earth frame] (the network's rows)."""
        if not self.obstacles.ids:
            return self.world.q
        return np.vstack([self.world.q, self.obstacles.state(self.world.k)[0]])

    def obstacle_broadcasts(self, k: int) -> list[Broadcast]:
        """Every moving obstacle's measured state of sample k, as a vehicle's broadcast: its
        position (heading 0) and, as its plan, its motion over sample k held over the horizon."""
        q, v = self.obstacles.state(k)
        p = self.scenario.horizon
        return [Broadcast(oid, k, q[j], np.tile(v[j], (p, 1))) for j, oid in enumerate(self.obstacles.ids)]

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
        command = np.empty(4)
        for n, vid in enumerate(self.world.ids):
            state = states.get(vid)
            if state is None:  # the inner loop flies on
                flown = self.u_applied[n] + self.last_drift[n] if self.last_drift[n].any() else self.u_applied[n]
                plan = fallback_plan(self.last_plan[n], flown, sc.u_max, sc.du_max)
                lost = vid in gone
                if vid == VIRTUAL_LEADER_ID:
                    self.leader_lost_samples += int(lost)
                else:
                    rec.lost[k, n - 1] = lost
                    rec.deadline_miss[k, n - 1] = not lost
                    rec.fallback[k, n - 1] = True
            else:
                plan = state.plan
                self.last_drift[n] = 0.0 if state.drift is None else state.drift
                arrived.append(state)
                if vid in diagnostics:
                    rec.put_diagnostics(k, n - 1, diagnostics[vid])
            command[:] = plan[0] - self.last_drift[n]  # what the vehicle is told to fly
            u[n] = clip_to_limits(command, self.u_applied[n], sc.u_max, sc.du_max)
            if vid != VIRTUAL_LEADER_ID and np.max(np.abs(u[n] - command)) > CLIP_TOL:
                rec.clipped[k, n - 1] = True
            rec.plans[k, n] = plan
            self.last_plan[n] = plan
        self.obstacle_states = self.obstacle_broadcasts(k)
        if sc.network.mode != "real":
            self.network.send(k, arrived + self.obstacle_states, self.positions)
        rec.u[k] = u
        rec.q_measured[k] = self.measured
        dist = self.disturbances
        if dist.active:
            wind = dist.wind(k)
            rec.wind[k] = wind
            self.world.apply(dist.flown_velocity(u), dist.drift(wind, len(u)))
        else:
            self.world.apply(u)
        rec.q[k + 1] = self.world.q
        rec.obstacle_track[k + 1] = self.obstacles.track[k + 1]
        self.measured = dist.measured(k + 1, self.world.q)
        self.u_applied = u
