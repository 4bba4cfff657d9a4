"""The emulated network (:mod:`ndmpc.plant.network`): per-link delay, jitter, loss, bursts,
duplicates, reordering and cuts, seeded, and the errors of its config."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from ndmpc.config import ConfigError, parse_scenario
from ndmpc.formation.information import Broadcast
from ndmpc.plant.network import Network

from .helpers import make_scenario, scenario_dict


def bcast(vid: int, k: int) -> Broadcast:
    return Broadcast(vid, k, np.zeros(4), np.zeros((3, 4)))


def deliveries(
    net: Network, steps: int, senders: list[int], positions=lambda k: np.zeros((6, 4))
) -> dict[tuple[int, int], list[tuple[int, int]]]:
    """(sender, receiver) -> (stamp, delay) of every copy delivered, each sender sending one
    broadcast a sample for ``steps`` samples, the vehicles at ``positions(k)`` (all in one
    place by default: every link within hearing)."""
    got: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for k in range(steps + 60):
        if k < steps:
            net.send(k, [bcast(v, k) for v in senders], positions(k))
        for r, msgs in net.due(k).items():
            for m in msgs:
                got.setdefault((m.vehicle, r), []).append((m.k, k - m.k))
    return got


def test_network_delays_jitter_and_loss_per_link_are_seeded() -> None:
    faulty = {"tau": 3, "jitter": 2, "loss": 0.2}
    a = deliveries(Network(make_scenario("paper", network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    assert a == deliveries(Network(make_scenario("paper", network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    assert a != deliveries(Network(make_scenario("paper", seed=1, network=faulty)), 2000, [0, 1, 2, 3, 4, 5])
    for link, got in a.items():
        assert {d for _, d in got} == {3, 4, 5}, link
        # 2000 Bernoulli(0.8) deliveries: 1600 within 4.5 sigma
        assert abs(len(got) - 1600) < 4.5 * np.sqrt(2000 * 0.2 * 0.8), (link, len(got))
    assert a[(1, 2)] != a[(1, 3)]  # links are independent


def test_paper_network_is_exactly_tau() -> None:
    got = deliveries(Network(make_scenario("paper", network={"tau": 2})), 50, [0, 1, 2, 3, 4, 5])
    assert all(g == [(k, 2) for k in range(50)] for g in got.values())
    # every agent hears its ancestors up to V0 and every other vehicle; V0 hears no one
    assert {r for (_, r) in got} == {1, 2, 3, 4, 5} and (0, 5) in got and (5, 1) in got


def test_cuts_overrides_duplicates_reorder_and_bursts() -> None:
    sc = make_scenario(
        "paper",
        network={
            "tau": 1,
            "links": [
                {"sender": 1, "receiver": 2, "duplicate": 1.0},
                {"sender": 2, "receiver": "*", "reorder": 1.0},
                {"sender": 4, "receiver": 5, "burst_enter": 0.1, "burst_leave": 0.2},
            ],
            "cuts": [{"from_step": 10, "to_step": 30, "vehicles": [3]}],
        },
    )
    net = Network(sc)
    got = deliveries(net, 400, [1, 2, 3, 4])
    every = list(range(400))
    assert [s for s, _ in got[(1, 2)]] == sorted(every * 2)  # every message twice
    uncut = [k for k in every if not 10 <= k < 30]
    assert [s for s, _ in got[(1, 3)]] == uncut and [s for s, _ in got[(3, 1)]] == uncut  # 3 cut off both ways
    assert got[(1, 4)] == [(k, 1) for k in every]  # other links untouched
    for r in (1, 4, 5):  # from 2 every message is held jitter + 2 more samples: it keeps tau = 1
        assert got[(2, r)] == [(k, 3) for k in every]
    # burst losses come in runs (mean length 1 / burst_leave = 5), unlike Bernoulli losses
    delivered = {s for s, _ in got[(4, 5)]}
    lost = [k for k in every if k not in delivered]
    runs = [len(list(g)) for _, g in itertools.groupby(enumerate(lost), key=lambda t: t[1] - t[0])]
    assert 60 < len(lost) < 220 and np.mean(runs) > 2.5, (len(lost), runs)
    # 20 samples without 3's 4 out-links and the 3 in-links that carry traffic here
    assert net.report()["cut"] == 20 * (4 + 3)
    # the array form of the cut schedule is its definition, link by link (a link cut too)
    net.cuts.append((50, 60, set(), {(2, 4)}))
    for k in (5, 10, 29, 30, 55):
        for sender, links in net.by_sender.items():
            expected = [net.is_cut(k, *net.links[n]) for n in links]
            assert net._cut_mask(k, sender, links).tolist() == expected


def test_a_link_carries_only_within_hearing_or_from_an_ancestor() -> None:
    """SPEC 8: the paper's chain (V1 follows V0, V(i+1) follows Vi) with a listen radius of 50 m
    and the two ends apart: V5 flies away along x from sample 100 at 1 m a sample, the rest
    stay. Its messages reach V1..V4 while the distance is under 50 m, and not after (it is no
    one's ancestor); theirs reach V5 at any distance (they are its ancestors); the messages not
    offered are counted apart from losses. The draws are the same as without the radius: what
    is heard is delivered exactly as before."""
    sc = make_scenario(
        "paper", network={"tau": 1, "loss": 0.1, "listen_radius_m": 50.0}, options={"formulation": "robust"}
    )

    def away(k: int) -> np.ndarray:
        q = np.zeros((6, 4))
        q[5, 0] = max(0, k - 100)  # V5 at x = k - 100 beyond sample 100
        return q

    net = Network(sc)
    got = deliveries(net, 300, [0, 1, 2, 3, 4, 5], away)
    heard_until = 149  # |x| < 50 while k - 100 < 50
    for other in (1, 2, 3, 4):
        assert 140 < max(s for s, _ in got[(5, other)]) <= heard_until  # (10 % loss)
    for ancestor in (0, 1, 2, 3, 4):  # heard at any distance
        assert max(s for s, _ in got[(ancestor, 5)]) > 250
    everywhere = deliveries(
        Network(make_scenario("paper", network={"tau": 1, "loss": 0.1}, options={"formulation": "robust"})),
        300,
        [0, 1, 2, 3, 4, 5],
    )
    for link, msgs in everywhere.items():  # the same fate for every message that was heard
        heard = [m for m in msgs if link[0] != 5 or m[0] <= heard_until]
        assert got.get(link, []) == heard, link
    assert net.report()["out_of_range"] == 150 * 4
    # the paper's formulation hears every vehicle: its problem has room for all of them
    assert make_scenario("paper").listen_radius_m == float("inf")


def test_network_config_errors_name_the_key() -> None:
    for bad, text in [
        ({"loss": 1.0}, "loss must be < 1"),
        ({"links": [{"sender": 9, "receiver": 1}]}, "network.links.0.sender: no vehicle 9"),
        ({"cuts": [{"from_step": 5, "to_step": 5, "vehicles": [1]}]}, "to_step must be after"),
        ({"cuts": [{"from_step": 5, "to_step": 9}]}, "name the vehicles or the links"),
        ({"jitter": -1}, "network.jitter"),
    ]:
        data = scenario_dict("paper")
        data["network"] = {"tau": 1, **bad}
        with pytest.raises(ConfigError, match=text):
            parse_scenario(data)
    data = scenario_dict("paper")
    data["faults"] = {"fresh_age": 5, "hold_age": 3}
    with pytest.raises(ConfigError, match="fresh_age <= hold_age"):
        parse_scenario(data)
