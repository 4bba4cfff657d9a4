"""Role keys and proven sessions (issue 23), in one process: what each member can and cannot
make, against the analytic truth where there is one (RFC 5869's HKDF as `cryptography` computes
it)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from ndmpc.bus.auth import Keys, derive_key, load_keys, write_flight_keys
from ndmpc.bus.messages import (
    BadMessage,
    StateMessage,
    decode_broadcast,
    decode_hello,
    decode_state,
    decode_stop,
    decode_tick,
    encode_hello,
    encode_state,
    encode_stop,
    encode_tick,
    state_digest,
)
from ndmpc.errors import UserError
from ndmpc.flight.peers import PeerEvent, Peers
from ndmpc.formation.information import Broadcast

RUN, SID = "r1", "ab" * 16
MASTER = Keys("roles", role="supervisor", master=bytes(range(32)))
A1, A2 = MASTER.for_role("agent1"), MASTER.for_role("agent2")


def state(vid: int = 1, k: int = 4) -> StateMessage:
    return StateMessage(Broadcast(vid, k, np.arange(4.0), np.ones((3, 4))))


def test_role_keys_are_rfc5869_hkdf_of_the_master() -> None:
    pytest.importorskip("cryptography")
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.kdf.hkdf import HKDF

    for label in ("agent1", "leader", "members", "agent100"):
        ref = HKDF(algorithm=hashes.SHA256(), length=32, salt=b"ndmpc role keys v1", info=label.encode())
        assert derive_key(MASTER.master, label) == ref.derive(MASTER.master)
    assert A1.own != A2.own and A1.shared == A2.shared == MASTER.shared and not A1.master
    assert MASTER.master.hex() not in repr(MASTER) and A1.own.hex() not in repr(A1)  # no secret in a traceback


def test_the_supervisor_believes_a_state_only_from_its_own_vehicle() -> None:
    raw = encode_state(RUN, state(1), keys=A1, sid=SID)
    assert decode_state(raw, run=RUN, horizon=3, keys=MASTER, sender=1).broadcast.k == 4
    with pytest.raises(UserError, match="agent2 holds no key of agent1"):
        encode_state(RUN, state(1), keys=A2, sid=SID)  # a member cannot seal as another
    body = msgpack.unpackb(raw[:-64])
    forged = A2.seal(msgpack.packb(body))  # vehicle 1's state, sealed by agent 2
    with pytest.raises(BadMessage, match="role tag does not verify as agent1's"):
        decode_state(forged, run=RUN, horizon=3, keys=MASTER, sender=1)
    # a neighbour cannot check the role tag: it takes the state by the digest its tick names
    _, digest = decode_broadcast(forged, run=RUN, horizon=3, keys=MASTER.for_role("agent3"), sender=1)
    assert digest == state_digest(forged) != state_digest(raw)
    stranger = Keys.new_flight().for_role("agent1")
    with pytest.raises(BadMessage, match="members' tag does not verify"):
        decode_broadcast(encode_state(RUN, state(1), keys=stranger, sid=SID), run=RUN, horizon=3, keys=A2, sender=1)


def test_ticks_and_stops_are_the_supervisors_for_their_receiver_only() -> None:
    tick = encode_tick(RUN, 1, 5, np.ones(4), np.zeros(4), [(0, 4, bytes(16))], keys=MASTER, sid=SID)
    assert decode_tick(tick, run=RUN, vid=1, keys=A1).k == 5
    with pytest.raises(BadMessage, match="not authenticated"):
        decode_tick(tick, run=RUN, vid=2, keys=A2)  # agent 1's tick, for agent 2
    body = msgpack.unpackb(tick[:-64])
    with pytest.raises(BadMessage, match="role tag does not verify as agent1's"):
        decode_tick(A2.seal(msgpack.packb(body | {"k": 25})), run=RUN, vid=1, keys=A1)
    stop = encode_stop(RUN, 1, "done", keys=MASTER, sid=SID)
    assert decode_stop(stop, run=RUN, vid=1, keys=A1) == ("done", SID)
    with pytest.raises(BadMessage):
        decode_stop(stop, run=RUN, vid=2, keys=A2)
    forged = A2.seal(msgpack.packb(msgpack.unpackb(stop[:-64])))
    with pytest.raises(BadMessage, match="role tag"):
        decode_stop(forged, run=RUN, vid=1, keys=A1)


def test_a_hello_proves_a_session_for_one_challenge_and_one_role() -> None:
    nonce = bytes(range(16))
    hello = encode_hello(RUN, 1, nonce, keys=A1, sid=SID)
    assert decode_hello(hello, run=RUN, vid=1, nonce=nonce, keys=MASTER) == SID
    with pytest.raises(BadMessage, match="not an answer to this challenge"):
        decode_hello(hello, run=RUN, vid=1, nonce=bytes(16), keys=MASTER)
    with pytest.raises(BadMessage, match="not authenticated"):
        decode_hello(encode_hello(RUN, 2, nonce, keys=A2, sid=SID), run=RUN, vid=1, nonce=nonce, keys=MASTER)
    other = Keys.new_flight()
    with pytest.raises(BadMessage, match="not authenticated"):
        decode_hello(
            encode_hello(RUN, 1, nonce, keys=other.for_role("agent1"), sid=SID),
            run=RUN,
            vid=1,
            nonce=nonce,
            keys=MASTER,
        )


def test_key_folders_give_each_process_its_own(tmp_path) -> None:
    flat = write_flight_keys(tmp_path / "flat", MASTER, ["leader", "agent1", "agent2"])
    split = write_flight_keys(tmp_path / "split", MASTER, ["leader", "agent1"], split=True)
    for folder in (flat, split):
        assert load_keys(folder, role="agent1").own == A1.own
        assert load_keys(folder, role="supervisor").master == MASTER.master
        with pytest.raises(UserError, match=r"no agent9\.key"):
            load_keys(folder, role="agent9")
    assert (split / "agent1" / "agent1.key").stat().st_mode & 0o077 == 0
    with pytest.raises(UserError, match="agent1's keys, not agent2's"):
        load_keys(flat / "agent1.key", role="agent2")
    assert load_keys(flat / "supervisor.key", role="agent2").own == A2.own  # the master derives any
    assert load_keys(shared_hex=MASTER.master.hex(), role="leader").own == MASTER.for_role("leader").own


def test_peers_pin_only_proven_sessions() -> None:
    peers = Peers()
    assert peers.token(1, "squatter", True) is None and peers.token(1, "real", True) is None
    assert peers.to_challenge() == {1: False}
    assert peers.proven(1, "real") is PeerEvent.JOINED and peers.believes(1, "real")
    assert not peers.believes(1, "squatter") and peers.to_challenge() == {1: True}
    assert peers.proven(2, "early") is None  # proven before its token: pinned when it comes
    assert peers.token(2, "early", True) is PeerEvent.JOINED
    assert peers.token(1, "twin", True) is None and peers.proven(1, "twin") is PeerEvent.CONFLICT
    assert peers.token(1, "squatter", False) is None and peers.token(1, "real", False) is PeerEvent.LOST
    assert peers.unproven() == 1  # the squatter's token, never proven


def test_squatters_tokens_are_bounded_and_cannot_crowd_out_the_genuine_session() -> None:
    """A stranger may declare tokens for a vehicle without end: the first MAX_CLAIMS are held,
    the rest counted; the genuine session, coming after them, is proven, found up (the caller
    asks zenoh: :meth:`Peers.crowded_out`) and takes an unproven one's place."""
    from ndmpc.flight.peers import MAX_CLAIMS

    peers = Peers()
    squatters = [f"{n:032x}" for n in range(3 * MAX_CLAIMS)]
    assert all(peers.token(1, s, True) is None for s in squatters)
    assert len(peers._claims[1]) == MAX_CLAIMS and peers.unproven() == 3 * MAX_CLAIMS
    real = "f" * 32
    assert peers.token(1, real, True) is None  # crowded out: not held
    assert peers.proven(1, real) is None and peers.crowded_out(1, real)
    assert peers.token(1, real, True, proven_up=True) is PeerEvent.JOINED and peers.believes(1, real)
    assert len(peers._claims[1]) == MAX_CLAIMS and not peers.crowded_out(1, real)
    assert peers.unproven() == 3 * MAX_CLAIMS  # every squatter's, held or counted; not the real one
    assert all(peers.token(1, s, True) is None for s in squatters)  # seen again (the startup's polls)
    assert peers.unproven() == 3 * MAX_CLAIMS  # the one that gave way too: each counted once
    # a proven squatter cannot push the genuine one out: only unproven claims give way
    assert peers.token(1, "e" * 32, True, proven_up=True) is None or peers.believes(1, real)
    assert peers.believes(1, real)


def test_a_tick_or_stop_of_an_earlier_flight_with_the_same_keys_is_another_sessions() -> None:
    """Keys made once (make-key) serve many flights with one run id: a tick or stop recorded in
    one, replayed into the next before its supervisor's first tick, would pin a session that
    no longer exists; each is addressed to its receiver's session, so it is refused."""
    tick = encode_tick(RUN, 1, 3, np.ones(4), np.zeros(4), [], keys=MASTER, sid=SID, to="old-agent-session")
    assert decode_tick(tick, run=RUN, vid=1, keys=A1, session="old-agent-session").k == 3
    with pytest.raises(BadMessage, match="addressed to another session"):
        decode_tick(tick, run=RUN, vid=1, keys=A1, session="new-agent-session")
    stop = encode_stop(RUN, 1, "done", keys=MASTER, sid=SID, to="old-agent-session")
    with pytest.raises(BadMessage, match="addressed to another session"):
        decode_stop(stop, run=RUN, vid=1, keys=A1, session="new-agent-session")
