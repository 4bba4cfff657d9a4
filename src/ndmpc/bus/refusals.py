"""What a process counts of the messages it refused: names from a fixed vocabulary, never from
what the sender wrote.

A refusal is counted under ``<where>: <why>``, ``where`` one of :data:`WHERE` (the kind of key
it came on) and ``why`` one of :data:`WHY` (the check it failed): whatever a stranger sends, a
process holds at most ``len(WHERE) * len(WHY)`` counters, and ``metrics.json`` and an agent's
last log line stay small. The text of the first message refused under each name, cut to
:data:`DETAIL_CHARS`, is kept beside it for a person to read (it may quote the sender).

What a queryable answers is bounded too: a :class:`Rate` of answers, and the nonces it has
:class:`Seen` (a challenge or an ask met again is a replay, answered no more).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ndmpc.bus.messages import BadMessage

#: the keys a refused message can come on
WHERE = ("state", "tick", "stop", "hello", "challenge", "history", "ask", "beat")

#: why a message is refused, and what each means
WHY = {
    "not a member": "its members' tag (or the flight key's tag) does not verify: a stranger's, or altered",
    "forged": "the members' tag verifies, the role tag does not: a member spoke for another process",
    "bad signature": "its Ed25519 signature does not verify as its sender's",
    "no key": "no public key for the role it claims",
    "malformed": "not msgpack, not a map, or a field of the wrong type, shape or magnitude",
    "other schema": "another schema version",
    "other run": "another run id",
    "wrong type": "another message type than its key's",
    "unknown sender": "its key names no vehicle of this flight",
    "wrong vehicle": "the vehicle inside does not match its key or its receiver",
    "outside the flight": "a sample outside 0..steps-1",
    "ahead of the clock": "a sample the supervisor's clock has not reached",
    "replay": "addressed to another session (an earlier flight's), a challenge or ask seen before, an old beat",
    "wrong answer": "a hello that does not answer this challenge",
    "not pinned": "authentic, but from a session not believed for its role",
    "conflict": "a second, different state of one vehicle and sample",
    "rate limited": "authentic, but more than its queryable answers a second",
}

#: the characters of a refused message's text kept under its name
DETAIL_CHARS = 200


class Refusals:
    """Counters of refused messages by ``<where>: <why>`` (thread-safe: Zenoh's callback threads
    count while the main thread reads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._total = 0
        self._counts: dict[str, int] = {}
        self._examples: dict[str, str] = {}

    def count(self, where: str, why: str, detail: str = "") -> None:
        """Count one message refused on a ``where`` key because of ``why``; ``detail`` (its
        text) is kept, cut, for the first of each name. Raises ``ValueError`` for a name outside
        the vocabulary (a bug here, never the sender's doing)."""
        if where not in WHERE or why not in WHY:
            raise ValueError(f"refusal {where!r}: {why!r} is not in the vocabulary (ndmpc.bus.refusals)")
        name = f"{where}: {why}"
        with self._lock:
            self._total += 1
            self._counts[name] = self._counts.get(name, 0) + 1
            if name not in self._examples:
                self._examples[name] = detail[:DETAIL_CHARS]

    @property
    def total(self) -> int:
        return self._total

    def counts(self) -> dict[str, int]:
        """A copy of the counters by name."""
        with self._lock:
            return dict(self._counts)

    def examples(self) -> dict[str, str]:
        """A copy of the first detail of each name."""
        with self._lock:
            return dict(self._examples)

    def of(self, why: str) -> int:
        """How many were refused because of ``why``, wherever they came."""
        with self._lock:
            return sum(n for name, n in self._counts.items() if name.split(": ", 1)[1] == why)


class CountsRefusals:
    """A process's counters that hold its :class:`Refusals` (``refusals``): how it counts one
    refused message and what it reports of them (the endpoint's and the supervisor's stats)."""

    refusals: Refusals

    def bad(self, where: str, err: BadMessage | str, detail: str = "") -> None:
        """Count a refused message that came on a ``where`` key (:data:`WHERE`), under its
        :class:`~ndmpc.bus.messages.BadMessage`'s ``why`` (its text the detail) or the ``why``
        given; called from zenoh's threads too."""
        if isinstance(err, str):
            self.refusals.count(where, err, detail)
        else:
            self.refusals.count(where, err.why, str(err))

    @property
    def bad_messages(self) -> int:
        """How many messages were refused."""
        return self.refusals.total

    @property
    def bad_reasons(self) -> dict[str, int]:
        """A copy of the refusals by ``<where>: <why>`` (zenoh's threads may count meanwhile)."""
        return self.refusals.counts()


class Rate:
    """At most ``per_s`` events a second on average and ``burst`` at once (a token bucket): what
    a queryable answers, so that no sender makes a process seal or send without bound."""

    def __init__(self, per_s: float, burst: int) -> None:
        self.per_s, self.burst = per_s, burst
        self._tokens, self._at = float(burst), time.monotonic()
        self._lock = threading.Lock()

    def allow(self) -> bool:
        """Whether one more event is allowed now (taking it)."""
        with self._lock:
            now = time.monotonic()
            self._tokens = min(float(self.burst), self._tokens + (now - self._at) * self.per_s)
            self._at = now
            if self._tokens < 1.0:
                return False
            self._tokens -= 1.0
            return True


class Seen:
    """The last ``size`` nonces met (a bounded memory): one met again is a replay."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._order: collections.deque[bytes] = collections.deque()
        self._set: set[bytes] = set()
        self._lock = threading.Lock()

    def first(self, nonce: bytes) -> bool:
        """Whether ``nonce`` is new (it is remembered from now on)."""
        with self._lock:
            if nonce in self._set:
                return False
            self._order.append(nonce)
            self._set.add(nonce)
            if len(self._order) > self.size:
                self._set.discard(self._order.popleft())
            return True
