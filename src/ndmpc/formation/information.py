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

from ndmpc.config import OBSTACLE_ID_BASE, VIRTUAL_LEADER_ID, Scenario
from ndmpc.model import rollout_many, step


@dataclass(frozen=True)
class Broadcast:
    """One vehicle's message of sample ``k``.

    Attributes
    ----------
    vehicle : sender id (0 is V0).
    k : the sample the content belongs to.
    q : (4,) [m, m, m, rad; earth frame] configuration at k.
    plan : (p, 4) [normalised; sender's body frame] ``u[k..k+p-1|k]``: how it will move.
    drift : (4,) [normalised; sender's body frame] how its motion over sample k differs from
        its command (its velocity loop's lag and the world's drift, SPEC 11): its command is
        ``plan[0] - drift``; None: nothing (the paper's model, the plan is the commands).
    """

    vehicle: int
    k: int
    q: np.ndarray
    plan: np.ndarray
    drift: np.ndarray | None = None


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
    future = message.plan[np.minimum(age + np.arange(horizon), message.plan.shape[0] - 1)]  # the last one held
    return q, future


def prior_broadcast(vehicle: int, q0: np.ndarray, horizon: int) -> Broadcast:
    """What everyone knows before any message has arrived: the vehicle at rest at its start.

    Vehicles start at rest at the configurations of the scenario, which every agent reads;
    with a zero plan it predicts exactly ``q0`` at every k. It is stamped -1, the sample before
    the flight: older than any real message, and only as old at k as the first message
    could be (so its age does not make the fault policy act before anything could arrive).
    """
    return Broadcast(vehicle, -1, np.asarray(q0, dtype=float), np.zeros((horizon, 4)))


def priors(scenario: Scenario, sources: list[int]) -> dict[int, Broadcast]:
    """:func:`prior_broadcast` of each source: everyone at rest at its start (a moving obstacle
    at the first point of its path: the scenario says where it starts, the network how it moves)."""
    starts = {VIRTUAL_LEADER_ID: scenario.leader.start, **{v.id: v.start for v in scenario.vehicles}}
    for j, n in enumerate(scenario.moving_obstacles):
        at = list(scenario.obstacles[n].path[0].at)
        starts[OBSTACLE_ID_BASE + j] = (at + [0.0] * (3 - len(at)))[:3] + [0.0]
    return {s: prior_broadcast(s, np.asarray(starts[s]), scenario.horizon) for s in sources}


def predict_aged(message: Broadcast, k: int, horizon: int, hold_age: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict`, except that data older than ``hold_age`` is taken to describe a vehicle
    that stopped at ``stamp + hold_age`` (the fault policy's *hold*, :mod:`ndmpc.control.policy`).

    Returns
    -------
    q : (4,) [earth frame], future : (horizon, 4) [sender's body frame]
    """
    if k - message.k <= hold_age:
        return predict(message, k, horizon)
    q, _ = predict(message, message.k + hold_age, horizon)
    return q, np.zeros((horizon, 4))


def predict_aged_many(messages: list[Broadcast], k: int, horizon: int, hold_age: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`predict_aged` of several vehicles at once (their plans of one length), in array
    operations: an agent predicts every other vehicle each sample, so this is the part of its
    work that grows with N.

    Returns
    -------
    q : (n, 4) [earth frame], future : (n, horizon, 4) [each sender's body frame]
    """
    n = len(messages)
    plans = np.array([m.plan for m in messages], dtype=float)  # (n, P, 4)
    q = np.array([m.q for m in messages], dtype=float)
    ages = k - np.array([m.k for m in messages])
    if np.any(ages < 0):
        late = messages[int(np.argmin(ages))]
        raise ValueError(f"message of vehicle {late.vehicle} is stamped {late.k}, after k = {k}")
    last = plans.shape[1] - 1
    held = ages > hold_age
    rolled = np.where(held, hold_age, ages)  # samples each configuration is rolled forward
    most = int(rolled.max(initial=0))
    if most:  # all rolled as far as the oldest, each taken where its own roll ends
        q = rollout_many(q, plans[:, np.minimum(np.arange(most), last)])[np.arange(n), rolled]
    index = np.minimum(ages[:, None] + np.arange(horizon)[None, :], last)  # (n, horizon)
    future = plans[np.arange(n)[:, None], index]
    future[held] = 0.0
    return q, future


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


def held_steps(ages: np.ndarray, plan_len: int, horizon: int, hold_age: int) -> np.ndarray:
    """How many of the samples rolled to reach k+h (h = 1..p) lie past the end of each
    sender's published plan, where its last element is only held (SPEC 4) and its true motion
    unknown: ``max(0, age + h - P)``; for data older than ``hold_age`` (a vehicle taken to have
    stopped, :func:`predict_aged`) frozen at ``max(0, hold_age - P)``.

    Parameters
    ----------
    ages : (n,) ``k - stamp`` of each sender's freshest data [samples].

    Returns
    -------
    (n, horizon) integers.
    """
    ages = np.asarray(ages)[:, None]
    h = np.arange(1, horizon + 1)[None, :]
    moving = np.maximum(0, ages + h - plan_len)
    held = np.full_like(moving, max(0, hold_age - plan_len))
    return np.where(ages > hold_age, held, moving)


def uncertainty_m(steps: np.ndarray, du_xy: float, u_xy: float) -> np.ndarray:
    """How far a vehicle can be from where its held plan puts it after ``steps`` samples past
    the plan's end [m]: its velocity drifts from the held one by at most its rate limit a
    sample (``du_xy = |Ts^2 a_max_xy|``) and never by more than twice its top speed (``u_xy``),
    so the distance grows by ``min(j du_xy, 2 u_xy)`` in the j-th such sample: at most its speed
    limit per sample (SPEC 7), and much less at first.

    ``steps`` any shape of integers; returns the same shape.
    """
    steps = np.asarray(steps)
    top = int(steps.max(initial=0))
    j = np.arange(1, top + 1)
    cumulative = np.concatenate([[0.0], np.cumsum(np.minimum(j * du_xy, 2.0 * u_xy))])
    return cumulative[steps]
