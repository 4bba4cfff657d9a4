"""Wire messages: msgpack maps with a schema version, run id, vehicle id, sample k and the
sender's session, followed by their tag or signature (:mod:`ndmpc.bus.auth`).

Arrays travel as raw little-endian float64 bytes (exact, compact): a configuration is
32 bytes, a p x 4 plan 32 p bytes. Decoding checks the tag first, then validates everything,
and raises :class:`BadMessage` naming the problem; a receiver counts and drops such messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from ndmpc.bus.auth import Keys, NotAuthentic
from ndmpc.control import diagnostics
from ndmpc.control.diagnostics import Diagnostics
from ndmpc.control.policy import MODES
from ndmpc.formation.information import Broadcast

SCHEMA = 4  # 4: authenticated, with the sender's session; 3: the robust diagnostics; 2: one tick per vehicle
MAX_ABS = 1e7  # no configuration or input in a flight comes near this [m, rad]


class BadMessage(ValueError):
    """A message that must not be used; the text says why."""


def _f64(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _array(raw: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    if not isinstance(raw, bytes | bytearray):
        raise BadMessage(f"{name}: expected float64 bytes")
    n = math.prod(shape)
    if len(raw) != 8 * n:
        raise BadMessage(f"{name}: {len(raw)} bytes, expected {8 * n} for shape {shape}")
    a = np.frombuffer(raw, dtype="<f8").reshape(shape).astype(float)
    if not (np.abs(a) <= MAX_ABS).all():  # one pass; NaN fails the comparison too
        if not np.isfinite(a).all():
            raise BadMessage(f"{name}: NaN or infinite values")
        raise BadMessage(f"{name}: absurd magnitude (> {MAX_ABS:g})")
    return a


def _arrays(raws: list[Any], shape: tuple[int, ...], name: str) -> np.ndarray:
    """:func:`_array` of many fields of one shape at once: (len(raws), *shape). A tick carries
    a broadcast of every vehicle its agent hears, so this is what grows with N; the checks and
    their messages are :func:`_array`'s."""
    n = math.prod(shape)
    for raw in raws:
        if not isinstance(raw, bytes | bytearray):
            raise BadMessage(f"{name}: expected float64 bytes")
        if len(raw) != 8 * n:
            raise BadMessage(f"{name}: {len(raw)} bytes, expected {8 * n} for shape {shape}")
    return _array(b"".join(raws), (len(raws), *shape), name)


def _sample(k: int, steps: int | None) -> int:
    """A sample index of this flight: 0 <= k < steps (a wild k would evict the real ones)."""
    if k < 0 or (steps is not None and k >= steps):
        raise BadMessage(f"k: sample {k} outside the flight (0..{'' if steps is None else steps - 1})")
    return k


def _sealed(keys: Keys, body: dict) -> bytes:
    return keys.seal(msgpack.packb(body))


def _opened(keys: Keys, payload: bytes, sender: str) -> Any:
    """The decoded body of an authentic payload (``sender``: the role name it must be from)."""
    try:
        body = keys.open(payload, sender)
    except NotAuthentic as err:
        raise BadMessage(f"not authenticated: {err}") from None
    return _unpack(body)


def _header(data: Any, run: str, kind: str) -> dict:
    if not isinstance(data, dict):
        raise BadMessage("not a msgpack map")
    if data.get("v") != SCHEMA:
        raise BadMessage(f"schema version {data.get('v')!r}, expected {SCHEMA}")
    if data.get("t") != kind:
        raise BadMessage(f"message type {data.get('t')!r}, expected {kind!r}")
    if data.get("run") != run:
        raise BadMessage(f"run id {data.get('run')!r}, expected {run!r}")
    for name in ("id", "k"):
        if not isinstance(data.get(name), int) or isinstance(data.get(name), bool):
            raise BadMessage(f"{name}: expected an integer")
    if not isinstance(data.get("sid"), str):
        raise BadMessage("sid: expected the sender's session id")
    return data


def sender_role(vid: int) -> str:
    """The role name a vehicle's state comes from: ``leader`` for V0, ``agent<id>`` else."""
    return "leader" if vid == 0 else f"agent{vid}"


def _unpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several types for garbage
        raise BadMessage(f"not msgpack ({type(err).__name__})") from None


@dataclass(frozen=True)
class StateMessage:
    """A vehicle's broadcast of sample k with its solver's diagnostics (for the supervisor's
    record; only ``broadcast`` is delivered to other vehicles), ``step_ms``, the process's
    time from its tick to this message [ms], and ``sid``, the session that sent it (set on
    decoding)."""

    broadcast: Broadcast
    diagnostics: Diagnostics = Diagnostics()
    step_ms: float = float("nan")
    sid: str = ""


def _typed(kind: type, value: Any) -> bool:
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, float | int) and not isinstance(value, bool)


def encode_state(run: str, msg: StateMessage, *, keys: Keys, sid: str) -> bytes:
    """The ``diag`` array holds the :class:`Diagnostics` fields in order, then ``step_ms``
    (compact: no key names)."""
    b, d = msg.broadcast, msg.diagnostics
    diag = [diagnostics.TYPES[name](getattr(d, name)) for name in diagnostics.FIELDS] + [float(msg.step_ms)]
    return _sealed(keys, {
        "v": SCHEMA, "t": "state", "run": run, "id": int(b.vehicle), "k": int(b.k), "sid": sid,
        "q": _f64(b.q), "plan": _f64(b.plan), "diag": diag,
    })


def decode_state(payload: bytes, *, run: str, horizon: int, keys: Keys, sender: int,
                 steps: int | None = None) -> StateMessage:
    """Authenticate as vehicle ``sender``'s (from the key), decode and validate; the id inside
    must be ``sender``."""
    d = _header(_opened(keys, payload, sender_role(sender)), run, "state")
    if d["id"] != sender:
        raise BadMessage(f"sender id {d['id']} does not match the key's vehicle {sender}")
    k = _sample(d["k"], steps)
    q = _array(d.get("q"), (4,), "q")
    plan = _array(d.get("plan"), (horizon, 4), "plan")
    diag = d.get("diag")
    names = (*diagnostics.FIELDS, "step_ms")
    if not isinstance(diag, list) or len(diag) != len(names):
        raise BadMessage(f"diagnostics: expected a list of {len(names)} ({', '.join(names)})")
    for name, value in zip(names, diag, strict=True):
        kind = diagnostics.TYPES.get(name, float)
        if not _typed(kind, value):
            raise BadMessage(f"diagnostics: {name} is not a {kind.__name__}")
    values = dict(zip(diagnostics.FIELDS, diag, strict=False))
    if not 0 <= values["mode"] < len(MODES):
        raise BadMessage(f"diagnostics: fault mode {values['mode']} unknown")
    return StateMessage(Broadcast(d["id"], k, q, plan), Diagnostics(**values), step_ms=diag[-1], sid=d["sid"])


def broadcast_entry(b: Broadcast) -> list:
    """A broadcast as a tick carries it: ``[id, k, q bytes, plan bytes]`` (encode once, send to
    every receiver)."""
    return [int(b.vehicle), int(b.k), _f64(b.q), _f64(b.plan)]


@dataclass(frozen=True)
class Tick:
    """Sample k begins for one vehicle: what it measures and what its network links deliver.

    Attributes
    ----------
    k : the sample.
    q : (4,) measured configuration at k [earth frame].
    u_applied : (4,) the input applied at k-1 [normalised; body frame].
    delivered : the broadcasts that reach this vehicle at k (stamped k - tau or older).
    """

    k: int
    q: np.ndarray
    u_applied: np.ndarray
    delivered: list[Broadcast]
    sid: str = ""  # the supervisor session that sent it


def encode_tick(run: str, vid: int, k: int, q: np.ndarray, u_applied: np.ndarray, entries: list[list] = (), *,
                keys: Keys, sid: str) -> bytes:
    """``entries`` are :func:`broadcast_entry` items."""
    return _sealed(keys, {"v": SCHEMA, "t": "tick", "run": run, "id": int(vid), "k": int(k), "sid": sid,
                          "q": _f64(q), "u": _f64(u_applied), "msgs": list(entries)})


def decode_tick(payload: bytes, *, run: str, vid: int, horizon: int, keys: Keys, steps: int | None = None) -> Tick:
    """Authenticate as the supervisor's, decode and validate (it must be for vehicle ``vid``)."""
    d = _header(_opened(keys, payload, "supervisor"), run, "tick")
    if d["id"] != vid:
        raise BadMessage(f"tick for vehicle {d['id']}, expected {vid}")
    k = _sample(d["k"], steps)
    q, u = _array(d.get("q"), (4,), "q"), _array(d.get("u"), (4,), "u")
    msgs = d.get("msgs")
    if not isinstance(msgs, list):
        raise BadMessage("msgs: expected a list")
    for m in msgs:
        if not (isinstance(m, list) and len(m) == 4 and all(isinstance(x, int) and not isinstance(x, bool) for x in m[:2])):
            raise BadMessage("msgs: each entry is [id, k, q, plan]")
        if m[1] > k:
            raise BadMessage(f"msgs: a broadcast stamped {m[1]} delivered at sample {k}")
    qs = _arrays([m[2] for m in msgs], (4,), "msgs q")
    plans = _arrays([m[3] for m in msgs], (horizon, 4), "msgs plan")
    return Tick(k, q, u, [Broadcast(m[0], m[1], qs[n], plans[n]) for n, m in enumerate(msgs)], sid=d["sid"])


def encode_stop(run: str, reason: str, *, keys: Keys, sid: str) -> bytes:
    return _sealed(keys, {"v": SCHEMA, "t": "stop", "run": run, "id": 0, "k": 0, "sid": sid, "reason": reason})


def decode_stop(payload: bytes, *, run: str, keys: Keys) -> tuple[str, str]:
    """``(reason, supervisor session)`` of an authentic stop message of this run."""
    d = _header(_opened(keys, payload, "supervisor"), run, "stop")
    if not isinstance(d.get("reason"), str):
        raise BadMessage("reason: expected a text")
    return d["reason"], d["sid"]
