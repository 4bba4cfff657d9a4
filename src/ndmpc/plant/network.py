"""The emulated inter-vehicle network: one directed link per (sender, receiver) pair, each
with its own delay, jitter, loss, burst loss, duplication, reordering and scheduled cuts
(``network`` in the scenario, :class:`ndmpc.config.Network`). A link carries a message only
while its two vehicles are within the listen radius of each other at the sample it is sent,
or the sender is an ancestor of the receiver (:mod:`ndmpc.formation.neighbourhood`).

Determinism: the fate of every message on every link is drawn from a generator seeded by
``(scenario.seed, k)`` for the sample ``k`` it was sent, the same number of draws for every
link whether or not its sender sent anything. So a flight is a function of its config, and the
single-process and distributed flights see the same network even when a vehicle misses a
deadline or disappears.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from ndmpc.config import LinkFaults, Scenario
from ndmpc.formation.information import Broadcast
from ndmpc.formation.neighbourhood import within_listen_radius
from ndmpc.formation.topology import ancestors, listens_to

_STREAM = 0x6E6574  # "net": keeps these draws apart from any other use of the seed
_DRAWS = 6  # per link and sample: burst, loss, jitter, reorder, duplicate, the copy's jitter


@dataclass
class NetworkStats:
    """What the network did, summed over links (``metrics.json``: ``network``)."""

    sent: int = 0  # messages offered to a link (its two vehicles within hearing)
    out_of_range: int = 0  # messages not offered: the receiver was beyond the listen radius
    delivered: int = 0
    lost: int = 0  # Bernoulli and burst losses
    cut: int = 0
    duplicated: int = 0
    reordered: int = 0
    undeliverable: int = 0  # due at a receiver whose process was gone (the supervisor counts these)
    by_link: dict[str, dict[str, int]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "by_link"} | {"by_link": self.by_link}


def _matching(scenario: Scenario, sender: int, receiver: int) -> tuple[int, ...]:
    """The indices of the overrides (``network.links``) that match the link, in order."""
    links = scenario.network.links
    return tuple(n for n, o in enumerate(links) if o.sender in ("*", sender) and o.receiver in ("*", receiver))


def _link_params(scenario: Scenario, matching: tuple[int, ...]) -> LinkFaults:
    """The network's defaults with the overrides ``matching`` (:func:`_matching`) applied in
    order (an override changes only the keys it sets)."""
    net = scenario.network
    values = {name: getattr(net, name) for name in LinkFaults.model_fields}
    for n in matching:
        o = net.links[n]
        for name in o.model_fields_set & set(LinkFaults.model_fields):
            values[name] = getattr(o, name)
    if values["tau"] is None:
        values["tau"] = net.tau
    return LinkFaults(**values)


def _links_params(scenario: Scenario, links: list[tuple[int, int]]) -> list[LinkFaults]:
    """:func:`_link_params` of every ``(sender, receiver)`` link, built once per set of matching
    overrides (a formation of N vehicles has N^2 links and, mostly, no override)."""
    built: dict[tuple[int, ...], LinkFaults] = {}
    out = []
    for s, r in links:
        key = _matching(scenario, s, r)
        if key not in built:
            built[key] = _link_params(scenario, key)
        out.append(built[key])
    return out


class Network:
    """Delivers each broadcast to each receiver that listens to its sender, per link.

    ``send(k, broadcasts, positions)`` once per sample with every broadcast of k that reached
    the network (a vehicle that missed its deadline sent none) and every vehicle's true
    configuration at k; ``due(k)`` the messages each receiver gets at k. Receivers are the
    agents (V0 listens to no one).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.seed = scenario.seed
        self.links: list[tuple[int, int]] = [(s, r) for r in scenario.ids for s in listens_to(scenario, r)]
        self.listen_radius_m = scenario.listen_radius_m
        # the rows of send()'s positions: the World's (V0, then the vehicles), then the moving obstacles
        row = {vid: n for n, vid in enumerate(scenario.senders)}
        self.sender_row = np.array([row[s] for s, _ in self.links], dtype=int)
        self.receiver_row = np.array([row[r] for _, r in self.links], dtype=int)
        lineage = {r: set(ancestors(scenario, r)) for r in scenario.ids}
        self.always = np.array([s in lineage[r] for s, r in self.links], dtype=bool)  # leaders: at any distance
        params = _links_params(scenario, self.links)
        self.tau = np.array([p.tau for p in params])
        self.jitter = np.array([p.jitter for p in params])
        self.loss = np.array([p.loss for p in params])
        self.burst_enter = np.array([p.burst_enter for p in params])
        self.burst_leave = np.array([p.burst_leave for p in params])
        self.duplicate = np.array([p.duplicate for p in params])
        self.reorder = np.array([p.reorder for p in params])
        self.random = bool(
            np.any(self.jitter)
            or np.any(self.loss)
            or np.any(self.burst_enter)
            or np.any(self.duplicate)
            or np.any(self.reorder)
        )
        self.bad = np.zeros(len(self.links), bool)  # burst state of each link
        self.receiver = np.array([r for _, r in self.links], dtype=int)
        by_sender: dict[int, list[int]] = defaultdict(list)
        for n, (s, _) in enumerate(self.links):
            by_sender[s].append(n)
        self.by_sender = {s: np.array(ns, dtype=int) for s, ns in by_sender.items()}
        self.cuts = [
            (c.from_step, c.to_step, set(c.vehicles), {tuple(x) for x in c.links}) for c in scenario.network.cuts
        ]
        self._pending: dict[int, dict[int, list[Broadcast]]] = defaultdict(lambda: defaultdict(list))
        self.stats = NetworkStats()
        # per link: sent, lost, cut (arrays: the supervisor offers N^2 messages a sample)
        self._link_counts = np.zeros((len(self.links), 3), dtype=np.int64)

    def is_cut(self, k: int, sender: int, receiver: int) -> bool:
        """Whether the link sender -> receiver delivers nothing sent at sample k."""
        return any(
            a <= k < b and (sender in vs or receiver in vs or (sender, receiver) in ls) for a, b, vs, ls in self.cuts
        )

    def _cut_mask(self, k: int, sender: int, links: np.ndarray) -> np.ndarray:
        """:meth:`is_cut` for the given links of one sender, as a mask."""
        mask = np.zeros(links.size, bool)
        for a, b, vs, ls in self.cuts:
            if not a <= k < b:
                continue
            if sender in vs:
                mask[:] = True
                break
            receivers = self.receiver[links]
            mask |= np.isin(receivers, list(vs)) | np.isin(receivers, [r for s, r in ls if s == sender])
        return mask

    def _draws(self, k: int) -> np.ndarray:
        """(links, _DRAWS) uniforms of sample k; advances every link's burst state."""
        if not self.random:
            return np.full((len(self.links), _DRAWS), 0.5)
        u = np.random.default_rng([self.seed, _STREAM, k]).random((len(self.links), _DRAWS))
        enter = ~self.bad & (u[:, 0] < self.burst_enter)
        leave = self.bad & (u[:, 0] < self.burst_leave)
        self.bad = (self.bad | enter) & ~leave
        return u

    def send(self, k: int, broadcasts: list[Broadcast], positions: np.ndarray) -> None:
        """Offer every broadcast of sample k to the links of its sender that are within hearing
        (all links of all senders in one array pass).

        ``positions`` : (N + 1 + M, 4) every vehicle's true configuration at k, in the World's
        rows (V0 first, then the scenario's vehicles), then the M moving obstacles' [m, rad;
        earth frame] (:attr:`ndmpc.plant.sample.Plant.positions`).
        """
        u = self._draws(k)  # every link's draws, heard or not: the network stays a function of the config
        sending = [b for b in broadcasts if b.vehicle in self.by_sender]
        if not sending:
            return
        per_sender = [self.by_sender[b.vehicle] for b in sending]
        links = np.concatenate(per_sender)
        heard = self._heard(links, positions)
        self.stats.out_of_range += int(links.size - heard.sum())
        owner = np.repeat(np.arange(len(sending)), [ls.size for ls in per_sender])
        if any(a <= k < b for a, b, _, _ in self.cuts):
            cut = np.concatenate([self._cut_mask(k, b.vehicle, ls) for b, ls in zip(sending, per_sender, strict=True)])
        else:
            cut = np.zeros(links.size, bool)
        links, owner, cut = links[heard], owner[heard], cut[heard]
        ul = u[links]
        lost = ~cut & (self.bad[links] | (ul[:, 1] < self.loss[links]))
        sent = ~cut & ~lost
        jitter = self.jitter[links]
        delay = self.tau[links] + (ul[:, 2] * (jitter + 1)).astype(int)
        reordered = sent & (ul[:, 3] < self.reorder[links])
        delay[reordered] += jitter[reordered] + 2
        duplicated = sent & (ul[:, 4] < self.duplicate[links])
        copy_delay = self.tau[links] + (ul[:, 5] * (jitter + 1)).astype(int)
        st = self.stats
        st.sent += links.size
        st.cut += int(cut.sum())
        st.lost += int(lost.sum())
        st.reordered += int(reordered.sum())
        st.duplicated += int(duplicated.sum())
        np.add.at(self._link_counts, links, np.stack([np.ones(links.size, np.int64), lost, cut], axis=1))
        pending = self._pending
        # Python lists: element access in this loop over N^2 links is what it costs
        receivers, delay, owner = self.receiver[links].tolist(), (k + delay).tolist(), owner.tolist()
        copies = set(np.flatnonzero(duplicated).tolist())
        copy_at = (k + copy_delay).tolist()
        for j in np.flatnonzero(sent).tolist():  # in sending order, a copy right after its original
            b = sending[owner[j]]
            pending[delay[j]][receivers[j]].append(b)
            if j in copies:
                pending[copy_at[j]][receivers[j]].append(b)

    def _heard(self, links: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Whether each of ``links`` carries a message sent with the vehicles at ``positions``
        (:meth:`send`'s): its sender is an ancestor of its receiver, or within the radius."""
        return self.always[links] | within_listen_radius(
            np.asarray(positions), self.sender_row[links], self.receiver_row[links], self.listen_radius_m
        )

    def audible(self, receiver: int, positions: np.ndarray) -> list[int]:
        """The senders ``receiver`` hears with the vehicles at ``positions`` (:meth:`send`'s)."""
        links = np.flatnonzero(self.receiver == receiver)
        return [self.links[n][0] for n in links[self._heard(links, positions)]]

    def due(self, k: int) -> dict[int, list[Broadcast]]:
        """Receiver id -> the messages it gets at sample k, in the order they were sent."""
        out = self._pending.pop(k, {})
        self.stats.delivered += sum(len(msgs) for msgs in out.values())
        return dict(out)

    def report(self) -> dict:
        """The ``network`` block of ``metrics.json``: totals and per-link counts."""
        self.stats.by_link = {
            f"{s}->{r}": {"sent": int(c[0]), "lost": int(c[1]), "cut": int(c[2])}
            for (s, r), c in zip(self.links, self._link_counts, strict=True)
            if c[1] or c[2]
        }
        return self.stats.as_dict()
