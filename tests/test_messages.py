"""Wire messages: exact round trips, authenticated (a shared flight key, or a key pair per
process), and every kind of bad input rejected with a reason."""

from __future__ import annotations

import hashlib
import time

import msgpack
import numpy as np
import pytest

from ndmpc.bus import keys
from ndmpc.bus.auth import (
    Keys,
    NotAuthentic,
    load_keys,
    make_shared_key,
    write_key_file,
)
from ndmpc.bus.messages import (
    BadMessage,
    Received,
    StateMessage,
    decode_state,
    decode_stop,
    decode_tick,
    encode_state,
    encode_stop,
    encode_tick,
)
from ndmpc.control.diagnostics import FIELDS, Diagnostics
from ndmpc.errors import UserError
from ndmpc.formation.information import Broadcast

RUN = "r1"
K = Keys("hmac", shared=bytes(32))
SID = "0123456789abcdef0123456789abcdef"


def state(q=None, plan=None, vid=3, k=7) -> StateMessage:
    q = np.array([1.0, -2.0, 3.5, 0.1]) if q is None else q
    plan = np.arange(12.0).reshape(3, 4) / 7 if plan is None else plan
    return StateMessage(Broadcast(vid, k, q, plan), Diagnostics(solve_ms=0.4, success=True, iterations=3))


def test_state_round_trip_is_exact_and_small() -> None:
    msg = state()
    raw = encode_state(RUN, msg, keys=K, sid=SID)
    back = decode_state(raw, run=RUN, horizon=3, keys=K, sender=3)
    np.testing.assert_array_equal(back.broadcast.q, msg.broadcast.q)
    np.testing.assert_array_equal(back.broadcast.plan, msg.broadcast.plan)
    assert (back.broadcast.vehicle, back.broadcast.k, back.diagnostics.iterations, back.sid) == (3, 7, 3, SID)
    assert len(raw) < 2 * 8 * (4 + 12) + 100  # near the payload: a configuration, a 3 x 4 plan, the tag


def test_tick_round_trip_names_what_the_links_deliver() -> None:
    """SPEC 8: a tick names (sender, sample) pairs, carries no broadcast; a real network's
    tick names nothing (None)."""
    named = [(0, 4, b"abcdefghabcdefgh"), (1, 4, bytes(16)), (2, 3, b"\xff" * 16)]
    raw = encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), named, keys=K, sid=SID)
    tick = decode_tick(raw, run=RUN, vid=2, keys=K)
    assert tick.k == 5 and tick.q.tolist() == [1, 1, 1, 1] and tick.u_applied.tolist() == [0, 0, 0, 0]
    assert tick.named == named and tick.sid == SID
    # two configurations, the names (a 16-byte digest and two small integers each), the header, the tag
    assert len(raw) < 2 * 8 * 4 + 3 * 20 + 120
    real = decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), None, keys=K, sid=SID), run=RUN, vid=2, keys=K)
    assert real.named is None
    reason, sid = decode_stop(encode_stop(RUN, 2, "done", keys=K, sid=SID), run=RUN, vid=2, keys=K)
    assert (reason, sid) == ("done", SID)


def test_tick_refuses_names_from_the_future_and_bad_names() -> None:
    with pytest.raises(BadMessage, match=r"\(1, 5\) cannot be delivered at sample 5"):
        decode_tick(
            encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), [(1, 5, bytes(16))], keys=K, sid=SID),
            run=RUN,
            vid=2,
            keys=K,
        )
    body = msgpack.unpackb(
        K.open(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), [(1, 4, bytes(16))], keys=K, sid=SID), "supervisor")
    )
    for bad in ([1, 4], [1, True, bytes(16)], [1, 2.5, bytes(16)], [1, 4, bytes(15)], [1, 4, 7], "1,4"):
        with pytest.raises(BadMessage, match="named: expected a flat list"):
            decode_tick(K.seal(msgpack.packb(body | {"named": bad})), run=RUN, vid=2, keys=K)


def test_a_state_says_what_its_agent_received() -> None:
    msg = StateMessage(state().broadcast, Diagnostics(), received=Received(2, 5, 12345))
    raw = encode_state(RUN, msg, keys=K, sid=SID)
    back = decode_state(raw, run=RUN, horizon=3, keys=K, sender=3)
    assert back.received == Received(2, 5, 12345) and back.digest == hashlib.sha256(raw).digest()[:16]
    body = msgpack.unpackb(K.open(encode_state(RUN, msg, keys=K, sid=SID), "agent3"))
    for bad in ([1, 2], [1, 2, -3], [1, 2, True], None):
        with pytest.raises(BadMessage, match="rx: expected"):
            decode_state(K.seal(msgpack.packb(body | {"rx": bad})), run=RUN, horizon=3, keys=K, sender=3)


def test_only_the_flight_key_speaks() -> None:
    """A message sealed with another key, altered after sealing, or not sealed at all (plain
    msgpack, garbage, the stop message that ended every agent) is not authenticated."""
    raw = encode_state(RUN, state(), keys=K, sid=SID)
    other = Keys("hmac", shared=make_shared_key())
    altered = bytearray(raw)
    altered[40] ^= 1
    for payload in (
        encode_state(RUN, state(), keys=other, sid=SID),
        bytes(altered),
        raw[:-32],
        msgpack.packb({"v": 4, "t": "stop"}),
        bytes(10),
    ):
        with pytest.raises(BadMessage, match="not authenticated"):
            decode_state(payload, run=RUN, horizon=3, keys=K, sender=3)
    with pytest.raises(BadMessage, match="not authenticated"):
        decode_stop(bytes(10), run=RUN, vid=2, keys=K)


def test_per_process_keys_keep_each_process_to_its_own_voice(tmp_path) -> None:
    """With a key pair per process, agent 2 can sign its own state but not agent 3's, nor a
    tick (the supervisor's)."""
    pytest.importorskip("cryptography")
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    raw = serialization.Encoding.Raw
    private = {r: Ed25519PrivateKey.generate() for r in ("supervisor", "agent2", "agent3")}
    public = {r: k.public_key().public_bytes(raw, serialization.PublicFormat.Raw) for r, k in private.items()}

    def keys_of(role: str) -> Keys:
        priv = private[role].private_bytes(raw, serialization.PrivateFormat.Raw, serialization.NoEncryption())
        return load_keys(write_key_file(tmp_path / f"{role}.key", Keys("ed25519", private=priv, public=public)))

    agent2, sup = keys_of("agent2"), keys_of("supervisor")
    own = encode_state(RUN, state(vid=2), keys=agent2, sid=SID)
    assert decode_state(own, run=RUN, horizon=3, keys=sup, sender=2).broadcast.vehicle == 2
    with pytest.raises(BadMessage, match="signature does not verify as agent3's"):
        decode_state(encode_state(RUN, state(vid=3), keys=agent2, sid=SID), run=RUN, horizon=3, keys=sup, sender=3)
    with pytest.raises(BadMessage, match="as supervisor's"):
        decode_tick(encode_tick(RUN, 2, 5, np.ones(4), np.zeros(4), keys=agent2, sid=SID), run=RUN, vid=2, keys=sup)
    with pytest.raises(NotAuthentic):
        sup.open(own, "agent3")


def test_key_files_and_their_errors(tmp_path) -> None:
    path = write_key_file(tmp_path / "f.key", Keys("hmac", shared=make_shared_key()))
    assert oct(path.stat().st_mode)[-3:] == "600"
    assert load_keys(path).scheme == "hmac"
    for bad, text in [(None, "no flight key"), (tmp_path / "none.key", "cannot read")]:
        with pytest.raises(UserError, match=text):
            load_keys(bad)
    (tmp_path / "junk.key").write_text("{}")
    with pytest.raises(UserError, match="not a flight key file"):
        load_keys(tmp_path / "junk.key")
    with pytest.raises(UserError, match="too short"):
        Keys("hmac", shared=b"x")


def test_the_cost_of_authentication_is_microseconds() -> None:
    """Not a timing target (benchmarks/auth.py measures): a sanity bound that sealing and
    opening a state is far below a sample's budget."""
    raw = encode_state(RUN, state(), keys=K, sid=SID)
    t0 = time.perf_counter()
    for _ in range(1000):
        decode_state(raw, run=RUN, horizon=3, keys=K, sender=3)
    assert (time.perf_counter() - t0) / 1000 < 5e-3


def test_state_carries_the_fault_mode() -> None:
    msg = StateMessage(state().broadcast, Diagnostics(mode=3, followed=1, leader_age=9))
    back = decode_state(encode_state(RUN, msg, keys=K, sid=SID), run=RUN, horizon=3, keys=K, sender=3).diagnostics
    assert (back.mode, back.followed, back.leader_age) == (3, 1, 9)
    diag = msgpack.unpackb(K.open(encode_state(RUN, msg, keys=K, sid=SID), "agent3"))["diag"]
    mode, iterations = FIELDS.index("mode"), FIELDS.index("iterations")
    with pytest.raises(BadMessage, match="fault mode"):
        decode_state(tamper(diag=[*diag[:mode], 7, *diag[mode + 1 :]]), run=RUN, horizon=3, keys=K, sender=3)
    with pytest.raises(BadMessage, match="iterations is not a int"):
        decode_state(
            tamper(diag=[*diag[:iterations], 2.5, *diag[iterations + 1 :]]), run=RUN, horizon=3, keys=K, sender=3
        )
    with pytest.raises(BadMessage, match=f"expected a list of {len(FIELDS) + 1}"):
        decode_state(tamper(diag=diag[:3]), run=RUN, horizon=3, keys=K, sender=3)


def tamper(**fields) -> bytes:
    """An authentic state whose body was changed before sealing (a flight member's bad message)."""
    d = msgpack.unpackb(K.open(encode_state(RUN, state(), keys=K, sid=SID), "agent3"))
    d.update(fields)
    return K.seal(msgpack.packb(d))


@pytest.mark.parametrize(
    "payload, reason",
    [
        (K.seal(b"\xc1\xff garbage"), "not msgpack"),
        (K.seal(msgpack.packb([1, 2, 3])), "not a msgpack map"),
        (tamper(v=99), "schema version"),
        (tamper(run="other"), "run id"),
        (tamper(t="tick"), "message type"),
        (tamper(k="7"), "k: expected an integer"),
        (tamper(sid=7), "sid: expected"),
        (tamper(q=np.array([np.nan, 0, 0, 0]).tobytes()), "NaN or infinite"),
        (tamper(q=np.array([np.inf, 0, 0, 0]).tobytes()), "NaN or infinite"),
        (tamper(plan=np.zeros(8).tobytes()), "expected 96 for shape"),
        (tamper(q=np.array([1e9, 0, 0, 0]).tobytes()), "absurd magnitude"),
        (tamper(q=[1.0, 2.0, 3.0, 4.0]), "expected float64 bytes"),
    ],
)
def test_bad_state_rejected(payload: bytes, reason: str) -> None:
    with pytest.raises(BadMessage, match=reason):
        decode_state(payload, run=RUN, horizon=3, keys=K, sender=3)


def test_sender_must_match_key() -> None:
    with pytest.raises(BadMessage, match="does not match the key"):
        decode_state(tamper(id=4), run=RUN, horizon=3, keys=K, sender=3)
    assert keys.parse_state_key(keys.state(RUN, 4, (3, -2))) == 4 and keys.state(RUN, 4, (3, -2)).endswith("/c3_-2")
    assert keys.parse_state_key("ndmpc/r1/vehicle/x/state/c0_0") is None
    assert keys.parse_state_key("ndmpc/r1/vehicle/4/state") is None
    assert keys.parse_alive_key(keys.alive(RUN, "agent", 3, SID)) == ("agent", 3, SID)
    assert keys.parse_alive_key("ndmpc/r1/alive/agent/3") is None
    # a session id has its one form: a stranger's text in a token's key is no token of a flight
    for junk in ("x" * 5000, SID.upper(), SID[:-1], SID + "0"):
        assert keys.parse_alive_key(keys.alive(RUN, "agent", 3, junk)) is None, junk


def test_run_id_is_one_key_chunk() -> None:
    assert keys.check_run_id("paper-1a2b") == "paper-1a2b"
    for bad in ("a/b", "*", "", "x" * 65):
        with pytest.raises(ValueError):
            keys.check_run_id(bad)
