"""The fault-tolerant policy: what an agent does when its leader's data grows old.

Every broadcast carries the sample it belongs to, so at sample k an agent knows the age
``k - stamp`` of the freshest data it holds from each vehicle. By the age of its leader's
data (thresholds ``Scenario.fault_ages``, see :class:`ndmpc.config.Faults`) it is in one of

==========  =====  ==========================================================================
mode        code   the leader's motion it assumes
==========  =====  ==========================================================================
nominal     0      SPEC 4: the freshest data rolled forward by its age along the leader's plan,
                   the last element held beyond the plan
predict     1      the same prediction, over data older than the network's worst delay
hold        2      the leader stopped where that prediction put it at ``hold_age``
reparent    3      the nearest ancestor with fresh data is followed, at the composed offset
==========  =====  ==========================================================================

It returns to nominal as soon as its own leader's data is fresh again. The same stopping rule
applies to the other vehicles' data in the collision constraint: past ``hold_age`` a vehicle
is taken to have stopped, which is what a vehicle whose agent died does (its inner loop
finishes its last plan and hovers).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ndmpc.config import Scenario
from ndmpc.formation.information import Broadcast
from ndmpc.formation.topology import ancestors
from ndmpc.model import rotate_body_to_earth

MODES = ("nominal", "predict", "hold", "reparent")  #: the fault modes, by code (module docstring)
NOMINAL, PREDICT, HOLD, REPARENT = range(4)


def compose_offsets(d_ji: np.ndarray, d_lj: np.ndarray) -> np.ndarray:
    """The displacement of l seen from i, given j's seen from i and l's seen from j.

    With (16), ``d_li = T(psi_i)(q_l - q_i)``; ``q_l - q_i = (q_j - q_i) + (q_l - q_j)`` and
    ``T(psi_i) Tinv(psi_j) = Tinv(d_ji_psi)``, so ``d_li = d_ji + Tinv(d_ji_psi) d_lj`` (the yaw
    components add). Exact for configurations at their desired displacements.

    Parameters
    ----------
    d_ji, d_lj : (4,) [m, m, m, rad; follower frames]

    Returns
    -------
    (4,) [m, m, m, rad; i's frame]
    """
    d_ji = np.asarray(d_ji, dtype=float)
    return d_ji + rotate_body_to_earth(d_ji[3], np.asarray(d_lj, dtype=float))


@dataclass(frozen=True)
class LeaderChoice:
    """Whom agent i follows at sample k, and how.

    Attributes
    ----------
    mode : one of :data:`MODES` (its index).
    leader : the vehicle followed (the own leader unless re-parented).
    d_des : (4,) desired displacement of that vehicle [m, m, m, rad; i's frame].
    age : age of the own leader's freshest data [samples].
    """

    mode: int
    leader: int
    d_des: np.ndarray
    age: int


class FaultPolicy:
    """Chooses, sample by sample, the leader agent ``vehicle_id`` follows (pure: a function of
    k and the data held, so the single-process and distributed flights agree)."""

    def __init__(self, scenario: Scenario, vehicle_id: int) -> None:
        self.fresh_age, self.hold_age, self.reparent_age = scenario.fault_ages
        self.reparent = scenario.faults.reparent
        spec = {v.id: v for v in scenario.vehicles}
        me = spec[vehicle_id]
        self.leader = me.leader
        self.d_des = np.asarray(me.offset, dtype=float)
        # the ancestors above the leader, nearest first, with the offset each would have
        self.ancestors: list[tuple[int, np.ndarray]] = []
        chain = ancestors(scenario, vehicle_id)  # leader first, V0 last
        offset = self.d_des
        for below, node in itertools.pairwise(chain):
            offset = compose_offsets(offset, spec[below].offset)
            self.ancestors.append((node, offset))
        # V0's place seen from this vehicle in the whole formation: the offsets composed up the tree
        self.root_offset: np.ndarray = self.ancestors[-1][1] if self.ancestors else self.d_des

    def choose(self, k: int, news: dict[int, Broadcast]) -> LeaderChoice:
        age = k - news[self.leader].k
        if age <= self.fresh_age:
            return LeaderChoice(NOMINAL, self.leader, self.d_des, age)
        if age <= self.hold_age:
            return LeaderChoice(PREDICT, self.leader, self.d_des, age)
        if self.reparent and age > self.reparent_age:
            for vid, offset in self.ancestors:
                held = news.get(vid)
                if held is not None and k - held.k <= self.fresh_age:
                    return LeaderChoice(REPARENT, vid, offset, age)
        return LeaderChoice(HOLD, self.leader, self.d_des, age)
