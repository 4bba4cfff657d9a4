"""Wire messages: exact round trips, and every kind of bad input rejected with a reason."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from ndmpc.bus import keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    decode_net,
    decode_state,
    decode_tick,
    encode_net,
    encode_state,
    encode_tick,
)
from ndmpc.control.information import Broadcast

RUN = "r1"


def state(q=None, plan=None, vid=3, k=7) -> StateMessage:
    q = np.array([1.0, -2.0, 3.5, 0.1]) if q is None else q
    plan = np.arange(12.0).reshape(3, 4) / 7 if plan is None else plan
    return StateMessage(Broadcast(vid, k, q, plan), solve_ms=0.4, success=True, iterations=3)


def test_state_round_trip_is_exact_and_small() -> None:
    msg = state()
    raw = encode_state(RUN, msg)
    back = decode_state(raw, run=RUN, horizon=3, sender=3)
    np.testing.assert_array_equal(back.broadcast.q, msg.broadcast.q)
    np.testing.assert_array_equal(back.broadcast.plan, msg.broadcast.plan)
    assert (back.broadcast.vehicle, back.broadcast.k, back.iterations) == (3, 7, 3)
    assert len(raw) < 2 * 8 * (4 + 12)  # near the payload: a configuration and a 3 x 4 plan


def test_net_and_tick_round_trip() -> None:
    b = [state(vid=v).broadcast for v in (0, 1, 2)]
    k, got = decode_net(encode_net(RUN, 9, b), run=RUN, horizon=3)
    assert k == 9 and [g.vehicle for g in got] == [0, 1, 2]
    k, q, u = decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4)), run=RUN, vid=2)
    assert k == 5 and q.tolist() == [1, 1, 1, 1] and u.tolist() == [0, 0, 0, 0]


def tamper(**fields) -> bytes:
    d = msgpack.unpackb(encode_state(RUN, state()))
    d.update(fields)
    return msgpack.packb(d)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "not a msgpack map"),
    (tamper(v=2), "schema version"),
    (tamper(run="other"), "run id"),
    (tamper(t="tick"), "message type"),
    (tamper(k="7"), "k: expected an integer"),
    (tamper(q=np.array([np.nan, 0, 0, 0]).tobytes()), "NaN or infinite"),
    (tamper(q=np.array([np.inf, 0, 0, 0]).tobytes()), "NaN or infinite"),
    (tamper(plan=np.zeros(8).tobytes()), "expected 96 for shape"),
    (tamper(q=np.array([1e9, 0, 0, 0]).tobytes()), "absurd magnitude"),
    (tamper(q=[1.0, 2.0, 3.0, 4.0]), "expected float64 bytes"),
])
def test_bad_state_rejected(payload: bytes, reason: str) -> None:
    with pytest.raises(BadMessage, match=reason):
        decode_state(payload, run=RUN, horizon=3)


def test_sender_must_match_key() -> None:
    with pytest.raises(BadMessage, match="does not match the key"):
        decode_state(encode_state(RUN, state(vid=3)), run=RUN, horizon=3, sender=4)
    assert keys.parse_state_key(keys.state(RUN, 4)) == 4
    assert keys.parse_state_key("ndmpc/r1/vehicle/x/state") is None


def test_run_id_is_one_key_chunk() -> None:
    assert keys.check_run_id("paper-1a2b") == "paper-1a2b"
    for bad in ("a/b", "*", "", "x" * 65):
        with pytest.raises(ValueError):
            keys.check_run_id(bad)
