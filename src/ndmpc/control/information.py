"""What an agent knows at sample k, and how it predicts the present from delayed data (SPEC 4).

Every vehicle (V0 included) broadcasts, once per sample, its absolute configuration and its
predicted control sequence, stamped with the sample k they belong to. A message stamped k_m
that arrives at k is ``age = k - k_m`` samples old: the receiver rolls the configuration
forward with the first ``age`` plan elements and uses the remaining elements as the sender's
future inputs, holding the last element beyond the end of the plan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ndmpc.model import step


@dataclass(frozen=True)
class Broadcast:
    """One vehicle's message of sample ``k``.

    Attributes
    ----------
    vehicle : sender id (0 is V0).
    k : the sample the content belongs to.
    q : (4,) [m, m, m, rad; earth frame] configuration at k.
    plan : (p, 4) [normalised; sender's body frame] ``u[k..k+p-1|k]``.
    """

    vehicle: int
    k: int
    q: np.ndarray
    plan: np.ndarray


def plan_element(plan: np.ndarray, index: int) -> np.ndarray:
    """``plan[index]``, holding the last element beyond the end of the plan."""
    return plan[min(index, plan.shape[0] - 1)]


def predict(message: Broadcast, k: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Predict the sender's configuration at ``k`` and its inputs over ``k..k+horizon-1``.

    Returns
    -------
    q : (4,) [earth frame]
    future : (horizon, 4) [sender's body frame]
    """
    age = k - message.k
    if age < 0:
        raise ValueError(f"message of vehicle {message.vehicle} is stamped {message.k}, after k = {k}")
    q = np.asarray(message.q, dtype=float)
    for m in range(age):
        q = step(q, plan_element(message.plan, m))
    future = np.stack([plan_element(message.plan, age + h) for h in range(horizon)])
    return q, future


def prior_broadcast(vehicle: int, q0: np.ndarray, horizon: int) -> Broadcast:
    """What everyone knows before any message has arrived: the vehicle at rest at its start.

    Vehicles start at rest at the configurations of the scenario, which every agent reads;
    with a zero plan it predicts exactly ``q0`` at every k. It is stamped -1, the sample before
    the flight: older than any real message, and only as old at k as the first message
    could be (so its age does not make the fault policy act before anything could arrive).
    """
    return Broadcast(vehicle, -1, np.asarray(q0, dtype=float), np.zeros((horizon, 4)))


class Inbox:
    """The freshest broadcast received from each vehicle an agent listens to.

    Starts with :func:`prior_broadcast` of each, so an agent always has something to predict
    from; a message older than what it holds is ignored.
    """

    def __init__(self, priors: dict[int, Broadcast]) -> None:
        self.news: dict[int, Broadcast] = dict(priors)

    def receive(self, message: Broadcast) -> bool:
        """Keep ``message`` if it is fresher than what is held; return whether it was kept."""
        held = self.news.get(message.vehicle)
        if held is not None and held.k >= message.k:
            return False
        self.news[message.vehicle] = message
        return True
