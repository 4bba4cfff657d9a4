"""Wire messages: msgpack maps with a schema version, run id, vehicle id and sample k.

Arrays travel as raw little-endian float64 bytes (exact, compact): a configuration is
32 bytes, a p x 4 plan 32 p bytes. Decoding validates everything and raises
:class:`BadMessage` naming the problem; a receiver counts and drops such messages.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from ndmpc.control.information import Broadcast

SCHEMA = 2  # 2: one tick per vehicle carrying its deliveries; diagnostics as an array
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
    return data


def _unpack(payload: bytes) -> Any:
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # msgpack raises several types for garbage
        raise BadMessage(f"not msgpack ({type(err).__name__})") from None


@dataclass(frozen=True)
class StateMessage:
    """A vehicle's broadcast of sample k with its solver outcome (for the supervisor's record).

    ``solve_ms`` etc. are diagnostics; only ``broadcast`` is delivered to other vehicles.
    """

    broadcast: Broadcast
    solve_ms: float = float("nan")
    success: bool = True
    rescued: bool = False
    fallback: bool = False
    iterations: int = 0
    mode: int = 0  # fault mode (ndmpc.control.policy.MODES)
    followed: int = -1  # the vehicle followed at k (-1: V0's own message)
    leader_age: int = -1  # age of the freshest data from the own leader [samples]
    step_ms: float = float("nan")  # the process's time from its tick to this message [ms]


# the diagnostics of a state message, in the order of its "diag" array (compact: no key names)
DIAGNOSTICS = ("solve_ms", "success", "rescued", "fallback", "iterations", "mode", "followed", "leader_age",
               "step_ms")
_DIAG_TYPES = (float, bool, bool, bool, int, int, int, int, float)


def encode_state(run: str, msg: StateMessage) -> bytes:
    b = msg.broadcast
    return msgpack.packb({
        "v": SCHEMA, "t": "state", "run": run, "id": int(b.vehicle), "k": int(b.k),
        "q": _f64(b.q), "plan": _f64(b.plan),
        "diag": [kind(getattr(msg, name)) for name, kind in zip(DIAGNOSTICS, _DIAG_TYPES, strict=True)],
    })


def decode_state(payload: bytes, *, run: str, horizon: int, sender: int | None = None,
                 steps: int | None = None) -> StateMessage:
    """Decode and validate; ``sender`` (from the key) must match the id inside."""
    d = _header(_unpack(payload), run, "state")
    if sender is not None and d["id"] != sender:
        raise BadMessage(f"sender id {d['id']} does not match the key's vehicle {sender}")
    k = _sample(d["k"], steps)
    q = _array(d.get("q"), (4,), "q")
    plan = _array(d.get("plan"), (horizon, 4), "plan")
    diag = d.get("diag")
    if not isinstance(diag, list) or len(diag) != len(DIAGNOSTICS):
        raise BadMessage(f"diagnostics: expected a list of {len(DIAGNOSTICS)} ({', '.join(DIAGNOSTICS)})")
    for name, kind, value in zip(DIAGNOSTICS, _DIAG_TYPES, diag, strict=True):
        ok = isinstance(value, bool) if kind is bool else (
            isinstance(value, int) and not isinstance(value, bool) if kind is int else
            isinstance(value, float | int) and not isinstance(value, bool))
        if not ok:
            raise BadMessage(f"diagnostics: {name} is not a {kind.__name__}")
    diagnostics = dict(zip(DIAGNOSTICS, diag, strict=True))
    if not 0 <= diagnostics["mode"] < 4:
        raise BadMessage(f"diagnostics: fault mode {diagnostics['mode']} unknown")
    return StateMessage(Broadcast(d["id"], k, q, plan), **diagnostics)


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


def encode_tick(run: str, vid: int, k: int, q: np.ndarray, u_applied: np.ndarray, entries: list[list] = ()) -> bytes:
    """``entries`` are :func:`broadcast_entry` items."""
    return msgpack.packb({"v": SCHEMA, "t": "tick", "run": run, "id": int(vid), "k": int(k),
                          "q": _f64(q), "u": _f64(u_applied), "msgs": list(entries)})


def decode_tick(payload: bytes, *, run: str, vid: int, horizon: int, steps: int | None = None) -> Tick:
    d = _header(_unpack(payload), run, "tick")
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
    return Tick(k, q, u, [Broadcast(m[0], m[1], qs[n], plans[n]) for n, m in enumerate(msgs)])


def encode_stop(run: str, reason: str) -> bytes:
    return msgpack.packb({"v": SCHEMA, "t": "stop", "run": run, "id": 0, "k": 0, "reason": reason})
