"""What a process holds for a sender it does not know is bounded (issue 34), in one process:
refusals counted by a fixed vocabulary whatever the sender wrote, a member's forgery named as
such, and a flight's verdict and exit code from what harmed it."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from ndmpc.bus.auth import Keys
from ndmpc.bus.messages import (
    SCHEMA,
    BadMessage,
    StateMessage,
    decode_ask,
    decode_beat,
    decode_challenge,
    decode_state,
    decode_tick,
    encode_ask,
    encode_beat,
    encode_challenge,
    encode_state,
    encode_tick,
)
from ndmpc.bus.refusals import DETAIL_CHARS, WHERE, WHY, Rate, Refusals, Seen
from ndmpc.flight.supervisor_process import HARMS, judge
from ndmpc.formation.information import Broadcast

RUN = "r1"
MASTER = Keys("roles", role="supervisor", master=bytes(range(32)))
A1, A2 = MASTER.for_role("agent1"), MASTER.for_role("agent2")


def junk(rng: random.Random, n: int) -> bytes:
    """A stranger's message ``n``: its fields full of text no receiver has seen before."""
    body = {
        "v": rng.choice([SCHEMA, f"v{n}", n]),
        "t": rng.choice(["state", f"t{n}"]),
        "run": rng.choice([RUN, f"run-{n}"]),
        "id": rng.choice([1, n, f"id{n}"]),
        "k": rng.choice([n, -n, f"k{n}"]),
        "sid": f"{n:032x}",
    }
    raw = msgpack.packb(body)
    return raw + bytes(rng.randrange(256) for _ in range(rng.choice([0, 10, 64, 70])))


def test_ten_thousand_different_messages_are_counted_under_a_few_names() -> None:
    """Every refusal's name is ``where: why`` from the vocabulary, and the text kept is the
    first of each name, cut: 10,000 distinct junk messages, through the decoder a receiver
    uses, from strangers and from a member (agent 2 sealing as itself a state on vehicle 1's
    key), make at most len(WHY) names."""
    rng, counts = random.Random(3), Refusals()
    for n in range(10_000):
        for payload in (junk(rng, n), A2.seal(msgpack.packb({"n": "x" * (n % 500)}))):
            try:  # as agent 1's process reads a state of its own vehicle's id
                decode_state(payload, run=RUN, horizon=3, keys=A1, sender=1, steps=100)
            except BadMessage as err:
                counts.count("state", err.why, str(err))
    names = counts.counts()
    assert counts.total == 20_000 and sum(names.values()) == 20_000
    assert len(names) <= len(WHY) and all(name.split(": ", 1)[1] in WHY for name in names), names
    assert names["state: forged"] == 10_000  # a member's tag over another vehicle's state
    assert all(len(text) <= DETAIL_CHARS for text in counts.examples().values())
    assert set(counts.examples()) == set(names)


def test_a_name_outside_the_vocabulary_is_a_bug_not_a_counter() -> None:
    counts = Refusals()
    with pytest.raises(ValueError, match="not in the vocabulary"):
        counts.count("state", "key ndmpc/r1/vehicle/777/state/c0_0")
    with pytest.raises(ValueError, match="not in the vocabulary"):
        counts.count("alive", "malformed")
    assert counts.total == 0 and counts.counts() == {}
    assert set(WHERE) == {"state", "tick", "stop", "hello", "challenge", "history", "ask", "beat"}


def test_a_stranger_a_member_and_a_replay_are_told_apart() -> None:
    """The same tick for agent 1: from a stranger (other keys), from agent 2 (the members' tag
    and its own role tag), addressed to an earlier session: three reasons, each its own."""
    stranger = Keys.new_flight()
    tick = dict(k=5, q=np.zeros(4), u_applied=np.zeros(4), named=[], sid="s")
    whys = []
    for payload, session in (
        (encode_tick(RUN, 1, keys=stranger, **tick), "me"),
        (A2.seal(msgpack.packb({"v": SCHEMA, "t": "tick", "run": RUN, "id": 1, "k": 5, "sid": "s"})), "me"),
        (encode_tick(RUN, 1, keys=MASTER, to="earlier", **tick), "me"),
    ):
        with pytest.raises(BadMessage) as err:
            decode_tick(payload, run=RUN, vid=1, keys=A1, steps=10, session=session)
        whys.append(err.value.why)
    assert whys == ["not a member", "forged", "replay"]
    genuine = encode_state(RUN, StateMessage(Broadcast(1, 4, np.zeros(4), np.ones((3, 4)))), keys=A1, sid="s")
    assert decode_state(genuine, run=RUN, horizon=3, keys=MASTER, sender=1).broadcast.k == 4


@pytest.mark.parametrize(
    ("found", "reason", "worst", "code"),
    [
        ({}, "done", None, 0),
        ({"deadline": 3}, "done", "deadline", 6),
        ({"deadline": 3, "lost": 40}, "done", "lost", 7),
        ({"deadline": 3, "lost": 40, "forged": 1}, "done", "forged", 8),
        ({"forged": 1}, "SIGTERM", "forged", 130),  # a stop's own code stands; the verdict still names it
        ({}, "router lost for 60 s", None, 5),
        ({"lost": 2}, "agent 3 left", "lost", 4),
    ],
)
def test_the_verdict_names_the_worst_harm_and_its_exit_code(found, reason, worst, code) -> None:
    v = judge(found, reason)
    assert v["worst"] == worst and v["exit_code"] == code and v["clean"] == (worst is None)
    assert set(v["findings"]) == {name for name, _, _ in HARMS}
    assert (v["says"] == "clean") == (worst is None)
    assert [c for _, c, _ in HARMS] == [8, 7, 6]  # worst first


def test_only_the_supervisors_sealed_challenge_is_answered() -> None:
    """A challenge for agent 1 made by the supervisor opens under agent 1's keys; one a member
    (agent 2) makes is forged, a stranger's not a member's, one for agent 2 is the wrong vehicle."""
    nonce = bytes(range(16))
    sealed = encode_challenge(RUN, 1, nonce, keys=MASTER, sid="s")
    assert decode_challenge(sealed, run=RUN, vid=1, keys=A1) == nonce
    whys = []
    for payload in (
        A2.seal(sealed[: -A2.tag_bytes]),  # the supervisor's body, sealed by a member
        encode_challenge(RUN, 1, nonce, keys=Keys.new_flight(), sid="s"),
        encode_challenge(RUN, 2, nonce, keys=MASTER, sid="s"),
    ):
        with pytest.raises(BadMessage) as err:
            decode_challenge(payload, run=RUN, vid=1, keys=A1)
        whys.append(err.value.why)
    assert whys == ["forged", "not a member", "forged"]  # (a challenge for 2 is sealed with 2's key)


def test_a_history_answers_a_members_ask_only() -> None:
    """Agent 1 asks for vehicle 2's sample 7: agent 2's process (members' tag only) and the
    supervisor (agent 1's role tag too) take it; a stranger's ask is not a member's, agent 2's
    ask signed as agent 1's is forged where the role tag can be checked, and a sample outside the
    flight is refused."""
    nonce = bytes(16)
    ask = encode_ask(RUN, 1, 2, 7, nonce, keys=A1, sid="")
    assert decode_ask(ask, run=RUN, asker=1, sender=2, keys=A2, steps=10) == (7, nonce)
    assert decode_ask(ask, run=RUN, asker=1, sender=2, keys=MASTER, steps=10) == (7, nonce)
    body = ask[: -A1.tag_bytes]
    strangers = encode_ask(RUN, 1, 2, 7, nonce, keys=Keys.new_flight(), sid="")
    with pytest.raises(BadMessage) as err:
        decode_ask(strangers, run=RUN, asker=1, sender=2, keys=A2, steps=10)
    assert err.value.why == "not a member"
    with pytest.raises(BadMessage) as err:
        decode_ask(A2.seal(body), run=RUN, asker=1, sender=2, keys=MASTER, steps=10)
    assert err.value.why == "forged"
    with pytest.raises(BadMessage) as err:
        decode_ask(ask, run=RUN, asker=1, sender=2, keys=A2, steps=5)
    assert err.value.why == "outside the flight"
    with pytest.raises(BadMessage) as err:
        decode_ask(ask, run=RUN, asker=1, sender=3, keys=A2, steps=10)
    assert err.value.why == "wrong vehicle"


def test_a_rate_and_the_nonces_seen_bound_what_is_answered() -> None:
    rate = Rate(per_s=1e-9, burst=5)  # no refill within the test
    assert [rate.allow() for _ in range(8)] == [True] * 5 + [False] * 3
    seen = Seen(size=3)
    assert [seen.first(n) for n in (b"a", b"b", b"a", b"c", b"d", b"a")] == [True, True, False, True, True, True]
    assert len(seen._set) == 3  # bounded: "a" was forgotten after three more


def test_a_beat_is_its_senders_and_the_supervisors_is_sealed_for_its_receiver() -> None:
    """Agent 1's beat opens at the supervisor as agent 1's (agent 2 cannot make one); the
    supervisor's beat to agent 1 carries its clock and opens under agent 1's keys only."""
    beat = encode_beat(RUN, 1, 7, keys=A1, sid="s1")
    assert decode_beat(beat, run=RUN, vid=1, keys=MASTER) == ("s1", 7, 0)
    with pytest.raises(BadMessage) as err:
        decode_beat(A2.seal(beat[: -A1.tag_bytes]), run=RUN, vid=1, keys=MASTER)
    assert err.value.why == "forged"
    pulse = encode_beat(RUN, 1, 3, keys=MASTER, sid="sup", clock=120)
    assert decode_beat(pulse, run=RUN, vid=1, keys=A1, supervisor=True) == ("sup", 3, 120)
    for keys, vid in ((A2, 2), (A1, 1)):
        with pytest.raises(BadMessage):  # another's pulse; a vehicle's beat taken for the supervisor's
            decode_beat(pulse if vid == 2 else beat, run=RUN, vid=vid, keys=keys, supervisor=True)
