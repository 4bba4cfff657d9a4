"""Wire messages: msgpack maps with a schema version, run id, vehicle id, sample k and the
sender's session, followed by their tag or signature (:mod:`ndmpc.bus.auth`).

Arrays travel as raw little-endian float64 bytes (exact, compact): a configuration is
32 bytes, a p x 4 plan 32 p bytes. Decoding checks the tag first, then validates everything,
and raises :class:`BadMessage` naming the problem; a receiver counts and drops such messages.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from ndmpc.bus.auth import Keys, NotAuthentic
from ndmpc.config import MAX_ID, MAX_OBSTACLES, OBSTACLE_ID_BASE
from ndmpc.control import diagnostics
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.control.policy import MODES
from ndmpc.formation.information import Broadcast

# 9: a sealed beat from every vehicle's process (alive while it speaks), the supervisor's challenge
# sealed (no hello answers anyone else's), a history query a member's sealed ask; 8: the flown
# prediction's diagnostics (the tube, the obstacles dropped; SPEC 11); 7: role keys (two tags),
# ticks name a state by the SHA-256 of its bytes, per-vehicle stops, the hello; 6: the obstacle
# diagnostics, moving obstacles' states (SPEC 9); 5: ticks name what the links deliver, states
# carry what their agent received; 4: authenticated, with the sender's session; 3: the robust
# diagnostics; 2: one tick per vehicle
SCHEMA = 9
MAX_ABS = 1e7  # no configuration or input in a flight comes near this [m, rad]
#: bytes of a state's SHA-256 that the ticks delivering it name
DIGEST_BYTES = 16
NONCE_BYTES = 16  # of the supervisor's challenge to a session that claims a role


class BadMessage(ValueError):
    """A message that must not be used: ``why``, the check it failed (one of
    :data:`ndmpc.bus.refusals.WHY`, what it is counted under), and the text, which says more
    (and may quote the sender: never a counter's name)."""

    def __init__(self, why: str, detail: str) -> None:
        super().__init__(detail)
        self.why = why


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _array(raw: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    if not isinstance(raw, bytes | bytearray):
        raise BadMessage("malformed", f"{name}: expected float64 bytes")
    n = math.prod(shape)
    if len(raw) != 8 * n:
        raise BadMessage("malformed", f"{name}: {len(raw)} bytes, expected {8 * n} for shape {shape}")
    a = np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)
    if not (np.abs(a) <= MAX_ABS).all():  # one pass; NaN fails the comparison too
        if not np.isfinite(a).all():
            raise BadMessage("malformed", f"{name}: NaN or infinite values")
        raise BadMessage("malformed", f"{name}: absurd magnitude (> {MAX_ABS:g})")
    return a


def _sample(k: int, steps: int | None) -> int:
    """A sample index of this flight: 0 <= k < steps (a wild k would evict the real ones)."""
    if k < 0 or (steps is not None and k >= steps):
        last = "" if steps is None else steps - 1
        raise BadMessage("outside the flight", f"k: sample {k} outside the flight (0..{last})")
    return k


def _sealed(keys: Keys, body: dict, party: str | None = None) -> bytes:
    return keys.seal(msgpack.packb(body), party)


def _opened(keys: Keys, payload: bytes, sender: str, party: str | None = None) -> Any:
    """The decoded body of an authentic payload (``sender``: the role name it must be from;
    ``party``: whose role key tags it, :meth:`~ndmpc.bus.auth.Keys.open`)."""
    try:
        body = keys.open(payload, sender, party)
    except NotAuthentic as err:
        raise BadMessage(err.why, f"not authenticated: {err}") from None
    return _unpack(body)


def _header(data: Any, run: str, kind: str) -> dict:
    if not isinstance(data, dict):
        raise BadMessage("malformed", "not a msgpack map")
    if data.get("v") != SCHEMA:
        raise BadMessage("other schema", f"schema version {data.get('v')!r}, expected {SCHEMA}")
    if data.get("t") != kind:
        raise BadMessage("wrong type", f"message type {data.get('t')!r}, expected {kind!r}")
    if data.get("run") != run:
        raise BadMessage("other run", f"run id {data.get('run')!r}, expected {run!r}")
    for name in ("id", "k"):
        if not isinstance(data.get(name), int) or isinstance(data.get(name), bool):
            raise BadMessage("malformed", f"{name}: expected an integer")
    if not isinstance(data.get("sid"), str):
        raise BadMessage("malformed", "sid: expected the sender's session id")
    return data


def sender_role(vid: int) -> str:
    """The role name a state comes from: ``leader`` for V0, ``supervisor`` for a moving
    obstacle's (:data:`~ndmpc.config.OBSTACLE_ID_BASE` and above: the world measures it),
    ``agent<id>`` else."""
    if vid >= OBSTACLE_ID_BASE:
        return "supervisor"
    return "leader" if vid == 0 else f"agent{vid}"


def _unpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several types for garbage
        raise BadMessage("malformed", f"not msgpack ({type(err).__name__})") from None


@dataclass(frozen=True)
class Received:
    """What the sending process received so far, summed from its start (SPEC 8): the
    messages its tick named that never arrived by their deadline (``real_losses``: the real
    network's, apart from the emulated ones), those it fetched from their sender's history
    instead (``fetched``), and every byte that reached it (``bytes_in``: ticks, states)."""

    real_losses: int = 0
    fetched: int = 0
    bytes_in: int = 0


@dataclass(frozen=True)
class StateMessage:
    """A vehicle's broadcast of sample k with its solver's diagnostics (for the supervisor's
    record; the other vehicles use only ``broadcast``), ``step_ms``, the process's time from
    its tick to this message [ms], ``sid``, the session that sent it (set on decoding), and
    what the process received (:class:`Received`), and its ``digest``
    (:func:`state_digest`), which the supervisor names in the ticks that deliver it, so that a
    receiver takes exactly the message the supervisor accepted, which a receiver that cannot
    check the sender's role tag computes itself (an insider's forgery of the same sample has
    another digest: a second preimage of SHA-256 truncated to 128 bits)."""

    broadcast: Broadcast
    diagnostics: Diagnostics = field(default_factory=Diagnostics)
    step_ms: float = float("nan")
    sid: str = ""
    received: Received = field(default_factory=Received)
    digest: bytes = b""  # set on decoding: state_digest of its bytes (what a tick names)


def _typed(kind: type, value: Any) -> bool:
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, float | int) and not isinstance(value, bool)


def encode_state(run: str, msg: StateMessage, *, keys: Keys, sid: str) -> bytes:
    """Sealed as its vehicle's (role keys: with that vehicle's key, so only its own process,
    or the supervisor for a moving obstacle, can make it). The ``diag`` array holds the
    :class:`~ndmpc.control.diagnostics.Diagnostics` fields in order, then ``step_ms`` (compact:
    no key names)."""
    b, d = msg.broadcast, msg.diagnostics
    diag = [diagnostics.TYPES[name](getattr(d, name)) for name in diagnostics.FIELDS] + [float(msg.step_ms)]
    r = msg.received
    return _sealed(
        keys,
        {
            "v": SCHEMA,
            "t": "state",
            "run": run,
            "id": int(b.vehicle),
            "k": int(b.k),
            "sid": sid,
            "q": _f64(b.q),
            "plan": _f64(b.plan),
            **({} if b.drift is None else {"drift": _f64(b.drift)}),
            "diag": diag,
            "rx": [int(r.real_losses), int(r.fetched), int(r.bytes_in)],
        },
        sender_role(int(b.vehicle)),
    )


def state_digest(payload: bytes) -> bytes:
    """What a tick names of a state: the first :data:`DIGEST_BYTES` of the SHA-256 of its
    bytes (tags included), which any receiver computes without the sender's key."""
    return hashlib.sha256(payload).digest()[:DIGEST_BYTES]


def _state_body(
    payload: bytes, run: str, horizon: int, keys: Keys, sender: int, steps: int | None
) -> tuple[dict, Broadcast]:
    """Authenticate as vehicle ``sender``'s (from the key), check the header, the sender and
    the broadcast (what every receiver needs)."""
    d = _header(_opened(keys, payload, sender_role(sender)), run, "state")
    if d["id"] != sender:
        raise BadMessage("wrong vehicle", f"sender id {d['id']} does not match the key's vehicle {sender}")
    k = _sample(d["k"], steps)
    q = _array(d.get("q"), (4,), "q")
    plan = _array(d.get("plan"), (horizon, 4), "plan")
    drift = _array(d["drift"], (4,), "drift") if "drift" in d else None
    return d, Broadcast(d["id"], k, q, plan, drift)


def decode_broadcast(
    payload: bytes, *, run: str, horizon: int, keys: Keys, sender: int, steps: int | None = None
) -> tuple[Broadcast, bytes]:
    """What another vehicle takes of a state (SPEC 8): its broadcast, authenticated and
    validated, and its digest; the diagnostics, which only the supervisor records, are not
    examined (an agent hears every neighbour every sample: this is its cost per message)."""
    _, b = _state_body(payload, run, horizon, keys, sender, steps)
    return b, state_digest(payload)


def decode_state(
    payload: bytes, *, run: str, horizon: int, keys: Keys, sender: int, steps: int | None = None
) -> StateMessage:
    """Authenticate as vehicle ``sender``'s (from the key), decode and validate everything
    (the supervisor's view); the id inside must be ``sender``."""
    d, b = _state_body(payload, run, horizon, keys, sender, steps)
    diag = d.get("diag")
    names = (*diagnostics.FIELDS, "step_ms")
    if not isinstance(diag, list) or len(diag) != len(names):
        raise BadMessage("malformed", f"diagnostics: expected a list of {len(names)} ({', '.join(names)})")
    for name, value in zip(names, diag, strict=True):
        kind = diagnostics.TYPES.get(name, float)
        if not _typed(kind, value):
            raise BadMessage("malformed", f"diagnostics: {name} is not a {kind.__name__}")
    values = dict(zip(diagnostics.FIELDS, diag, strict=False))
    if not 0 <= values["mode"] < len(MODES):
        raise BadMessage("malformed", f"diagnostics: fault mode {values['mode']} unknown")
    rx = d.get("rx")
    if not (isinstance(rx, list) and len(rx) == 3 and all(_typed(int, x) and 0 <= x < 2**62 for x in rx)):
        raise BadMessage("malformed", "rx: expected [real_losses, fetched, bytes_in], counts")
    return StateMessage(
        b, Diagnostics(**values), step_ms=diag[-1], sid=d["sid"], received=Received(*rx), digest=state_digest(payload)
    )


Named = tuple[int, int, bytes]  # (sender, sample, digest) of a broadcast a tick delivers


@dataclass(frozen=True)
class Tick:
    """Sample k begins for one vehicle: what it measures and what its network links deliver.

    Attributes
    ----------
    k : the sample.
    q : (4,) measured configuration at k [earth frame].
    u_applied : (4,) the input applied at k-1 [normalised; body frame].
    named : ``(sender, sample, digest)`` of each broadcast its links deliver at k, in the order
        they were sent (the emulated network, SPEC 8: the agent takes them from what it heard
        itself, the one whose tag ends in ``digest``: :attr:`StateMessage.digest`); ``None``
        with a real network (``network.mode: real``): whatever has arrived.
    """

    k: int
    q: np.ndarray
    u_applied: np.ndarray
    named: list[Named] | None
    sid: str = ""  # the supervisor session that sent it


def encode_tick(
    run: str,
    vid: int,
    k: int,
    q: np.ndarray,
    u_applied: np.ndarray,
    named: list[Named] | None = (),
    *,
    keys: Keys,
    sid: str,
    to: str = "",
) -> bytes:
    """``named``: :attr:`Tick.named` (a flat list on the wire); sealed for vehicle ``vid``'s
    process (with role keys, its key: no other member can make or alter it) and addressed to
    its session ``to`` (a tick recorded in an earlier flight with the same keys is another
    session's)."""
    flat = None if named is None else [x for s, stamp, digest in named for x in (int(s), int(stamp), bytes(digest))]
    return _sealed(
        keys,
        {
            "v": SCHEMA,
            "t": "tick",
            "run": run,
            "id": int(vid),
            "k": int(k),
            "sid": sid,
            "q": _f64(q),
            "u": _f64(u_applied),
            "named": flat,
            "to": to,
        },
        sender_role(vid),
    )


def _addressed(d: dict, session: str | None) -> None:
    if session is not None and d.get("to") != session:
        raise BadMessage("replay", "addressed to another session (one of an earlier flight: a replay)")


def decode_tick(
    payload: bytes, *, run: str, vid: int, keys: Keys, steps: int | None = None, session: str | None = None
) -> Tick:
    """Authenticate as the supervisor's, decode and validate (it must be for vehicle ``vid``,
    and, unless ``session`` is None, addressed to that session: the receiver's own)."""
    d = _header(_opened(keys, payload, "supervisor", sender_role(vid)), run, "tick")
    if d["id"] != vid:
        raise BadMessage("wrong vehicle", f"tick for vehicle {d['id']}, expected {vid}")
    k = _sample(d["k"], steps)
    q, u = _array(d.get("q"), (4,), "q"), _array(d.get("u"), (4,), "u")
    flat = d.get("named", ())
    if flat is None:
        _addressed(d, session)
        return Tick(k, q, u, None, sid=d["sid"])
    if not (
        isinstance(flat, list)
        and len(flat) % 3 == 0
        and all(_typed(int, x) for x in flat[0::3] + flat[1::3])
        and all(isinstance(x, bytes) and len(x) == DIGEST_BYTES for x in flat[2::3])
    ):
        raise BadMessage("malformed", "named: expected a flat list of (sender, sample, digest)")
    named = list(zip(flat[0::3], flat[1::3], flat[2::3], strict=True))
    for sender, stamp, _ in named:
        if not (0 <= sender <= MAX_ID or OBSTACLE_ID_BASE <= sender < OBSTACLE_ID_BASE + MAX_OBSTACLES) or not (
            0 <= stamp < k
        ):
            raise BadMessage("malformed", f"named: broadcast ({sender}, {stamp}) cannot be delivered at sample {k}")
    _addressed(d, session)  # last: a well-formed tick of another session is a replay, named so
    return Tick(k, q, u, named, sid=d["sid"])


def encode_stop(run: str, vid: int, reason: str, *, keys: Keys, sid: str, to: str = "") -> bytes:
    """The supervisor's stop for vehicle ``vid``'s process (sealed for it and addressed to its
    session ``to``, like its ticks)."""
    body = {"v": SCHEMA, "t": "stop", "run": run, "id": int(vid), "k": 0, "sid": sid, "reason": reason, "to": to}
    return _sealed(keys, body, sender_role(vid))


def decode_stop(payload: bytes, *, run: str, vid: int, keys: Keys, session: str | None = None) -> tuple[str, str]:
    """``(reason, supervisor session)`` of an authentic stop message of this run for ``vid``
    (addressed to ``session``, unless it is None)."""
    d = _header(_opened(keys, payload, "supervisor", sender_role(vid)), run, "stop")
    if d["id"] != vid:
        raise BadMessage("wrong vehicle", f"stop for vehicle {d['id']}, expected {vid}")
    _addressed(d, session)
    if not isinstance(d.get("reason"), str):
        raise BadMessage("malformed", "reason: expected a text")
    return d["reason"], d["sid"]


def encode_beat(run: str, vid: int, n: int, *, keys: Keys, sid: str, clock: int | None = None) -> bytes:
    """A process is alive (what a copied liveliness token cannot fake): vehicle ``vid``'s
    process's ``n``-th beat, sealed as its own (as its states are), or, with ``clock`` (the
    sample the supervisor's clock is at), the supervisor's ``n``-th beat to that process,
    sealed for it (as its ticks are); from session ``sid``. ``n`` grows: a beat recorded and
    sent again is a replay."""
    supervisor = clock is not None
    body = {"v": SCHEMA, "t": "pulse" if supervisor else "beat", "run": run, "id": int(vid), "sid": sid}
    body |= {"k": int(clock or 0), "n": int(n)}
    return _sealed(keys, body, sender_role(vid))


def decode_beat(payload: bytes, *, run: str, vid: int, keys: Keys, supervisor: bool = False) -> tuple[str, int, int]:
    """``(session, n, clock)`` of an authentic beat of vehicle ``vid``'s process (clock 0), or
    with ``supervisor`` of the supervisor's to that process (:func:`encode_beat`)."""
    sender = "supervisor" if supervisor else sender_role(vid)
    d = _header(_opened(keys, payload, sender, sender_role(vid)), run, "pulse" if supervisor else "beat")
    if d["id"] != vid:
        raise BadMessage("wrong vehicle", f"beat for vehicle {d['id']}, expected {vid}")
    n = d.get("n")
    if not _typed(int, n) or n < 0:
        raise BadMessage("malformed", "n: expected a count")
    return d["sid"], n, d["k"]


def encode_challenge(run: str, vid: int, nonce: bytes, *, keys: Keys, sid: str) -> bytes:
    """The supervisor's challenge ``nonce`` to vehicle ``vid``'s process, sealed for it (with
    role keys, its key: only the supervisor makes one that process answers; no hello is an
    oracle sealing whatever a stranger sends)."""
    body = {"v": SCHEMA, "t": "challenge", "run": run, "id": int(vid), "k": 0, "sid": sid, "nonce": bytes(nonce)}
    return _sealed(keys, body, sender_role(vid))


def decode_challenge(payload: bytes, *, run: str, vid: int, keys: Keys) -> bytes:
    """The nonce of an authentic challenge of the supervisor's to vehicle ``vid``'s process."""
    d = _header(_opened(keys, payload, "supervisor", sender_role(vid)), run, "challenge")
    if d["id"] != vid:
        raise BadMessage("wrong vehicle", f"challenge for vehicle {d['id']}, expected {vid}")
    nonce = d.get("nonce")
    if not (isinstance(nonce, bytes) and len(nonce) == NONCE_BYTES):
        raise BadMessage("malformed", f"nonce: expected {NONCE_BYTES} bytes")
    return nonce


def encode_ask(run: str, asker: int, sender: int, k: int, nonce: bytes, *, keys: Keys, sid: str) -> bytes:
    """Process ``asker``'s (a vehicle id; the supervisor's planes ask nothing) request for
    vehicle ``sender``'s broadcast of sample ``k``, sealed as its own (a member's: history
    answers no stranger), ``nonce`` making each ask one of a kind (a copy is a replay)."""
    body = {"v": SCHEMA, "t": "ask", "run": run, "id": int(asker), "k": int(k), "sid": sid}
    body |= {"of": int(sender), "nonce": bytes(nonce)}
    return _sealed(keys, body, sender_role(asker))


def decode_ask(
    payload: bytes, *, run: str, asker: int, sender: int, keys: Keys, steps: int | None
) -> tuple[int, bytes]:
    """``(sample, nonce)`` of a member's authentic ask for vehicle ``sender``'s broadcast,
    from the process of vehicle ``asker`` (the id its query names: whose signature to check)."""
    d = _header(_opened(keys, payload, sender_role(asker)), run, "ask")
    if d["id"] != asker or d.get("of") != sender:
        raise BadMessage("wrong vehicle", f"an ask of {d['id']} for {d.get('of')!r}, expected {asker} for {sender}")
    nonce = d.get("nonce")
    if not (isinstance(nonce, bytes) and len(nonce) == NONCE_BYTES):
        raise BadMessage("malformed", f"nonce: expected {NONCE_BYTES} bytes")
    return _sample(d["k"], steps), nonce


def encode_hello(run: str, vid: int, nonce: bytes, *, keys: Keys, sid: str) -> bytes:
    """Vehicle ``vid``'s process answers the supervisor's challenge ``nonce``: its session
    ``sid`` holds the role's key (what a liveliness token cannot show)."""
    body = {"v": SCHEMA, "t": "hello", "run": run, "id": int(vid), "k": 0, "sid": sid, "nonce": bytes(nonce)}
    return _sealed(keys, body, sender_role(vid))


def decode_hello(payload: bytes, *, run: str, vid: int, nonce: bytes, keys: Keys) -> str:
    """The session a hello proves for vehicle ``vid``: authentic as its role's, for this
    challenge (a recorded answer to another one proves nothing)."""
    d = _header(_opened(keys, payload, sender_role(vid)), run, "hello")
    if d["id"] != vid:
        raise BadMessage("wrong vehicle", f"hello from vehicle {d['id']}, expected {vid}")
    if d.get("nonce") != nonce:
        raise BadMessage("wrong answer", "hello: not an answer to this challenge")
    return d["sid"]
