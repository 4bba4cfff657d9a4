"""Wire messages: exact round trips, and every kind of bad input rejected with a reason."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from ndmpc.bus import keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    broadcast_entry,
    decode_state,
    decode_tick,
    encode_state,
    encode_tick,
)
from ndmpc.control.diagnostics import FIELDS, Diagnostics
from ndmpc.formation.information import Broadcast

RUN = "r1"


def state(q=None, plan=None, vid=3, k=7) -> StateMessage:
    q = np.array([1.0, -2.0, 3.5, 0.1]) if q is None else q
    plan = np.arange(12.0).reshape(3, 4) / 7 if plan is None else plan
    return StateMessage(Broadcast(vid, k, q, plan), Diagnostics(solve_ms=0.4, success=True, iterations=3))


def test_state_round_trip_is_exact_and_small() -> None:
    msg = state()
    raw = encode_state(RUN, msg)
    back = decode_state(raw, run=RUN, horizon=3, sender=3)
    np.testing.assert_array_equal(back.broadcast.q, msg.broadcast.q)
    np.testing.assert_array_equal(back.broadcast.plan, msg.broadcast.plan)
    assert (back.broadcast.vehicle, back.broadcast.k, back.diagnostics.iterations) == (3, 7, 3)
    assert len(raw) < 2 * 8 * (4 + 12)  # near the payload: a configuration and a 3 x 4 plan


def test_tick_round_trip_carries_the_delivered_broadcasts() -> None:
    b = [state(vid=v, k=4).broadcast for v in (0, 1, 2)]
    tick = decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), [broadcast_entry(x) for x in b]),
                       run=RUN, vid=2, horizon=3)
    assert tick.k == 5 and tick.q.tolist() == [1, 1, 1, 1] and tick.u_applied.tolist() == [0, 0, 0, 0]
    assert [(g.vehicle, g.k) for g in tick.delivered] == [(0, 4), (1, 4), (2, 4)]
    np.testing.assert_array_equal(tick.delivered[1].plan, b[1].plan)


def test_tick_refuses_broadcasts_from_the_future_and_bad_entries() -> None:
    future = [broadcast_entry(state(vid=1, k=6).broadcast)]
    with pytest.raises(BadMessage, match="stamped 6 delivered at sample 5"):
        decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), future), run=RUN, vid=2, horizon=3)
    with pytest.raises(BadMessage, match="each entry"):
        decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), [[1, True, b"", b""]]), run=RUN, vid=2, horizon=3)


def test_state_carries_the_fault_mode() -> None:
    msg = StateMessage(state().broadcast, Diagnostics(mode=3, followed=1, leader_age=9))
    back = decode_state(encode_state(RUN, msg), run=RUN, horizon=3).diagnostics
    assert (back.mode, back.followed, back.leader_age) == (3, 1, 9)
    diag = msgpack.unpackb(encode_state(RUN, msg))["diag"]
    mode, iterations = FIELDS.index("mode"), FIELDS.index("iterations")
    with pytest.raises(BadMessage, match="fault mode"):
        decode_state(tamper(diag=[*diag[:mode], 7, *diag[mode + 1:]]), run=RUN, horizon=3)
    with pytest.raises(BadMessage, match="iterations is not a int"):
        decode_state(tamper(diag=[*diag[:iterations], 2.5, *diag[iterations + 1:]]), run=RUN, horizon=3)
    with pytest.raises(BadMessage, match=f"expected a list of {len(FIELDS) + 1}"):
        decode_state(tamper(diag=diag[:3]), run=RUN, horizon=3)


def tamper(**fields) -> bytes:
    d = msgpack.unpackb(encode_state(RUN, state()))
    d.update(fields)
    return msgpack.packb(d)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xff garbage", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "not a msgpack map"),
    (tamper(v=99), "schema version"),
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
