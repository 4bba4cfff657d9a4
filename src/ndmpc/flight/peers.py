"""Who holds each vehicle: liveliness tokens as claims, the supervisor's challenge as their
proof, and the membership changes the clock applies.

A liveliness token only claims a vehicle for a session; the :class:`Challenger` sends the
claiming sessions a fresh nonce sealed for the vehicle's process (its hello queryable) and
checks every answer (:func:`~ndmpc.bus.messages.decode_hello`); :class:`Peers` pins the first
proven session whose token is up. What that means for the flight is a :class:`PeerEvent`; the
supervisor's clock applies it at its next sample as a :class:`Change`.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Callable, Iterable
from enum import Enum
from typing import NamedTuple

import zenoh

from ndmpc.bus import keys
from ndmpc.bus.auth import Keys
from ndmpc.bus.messages import NONCE_BYTES, BadMessage, decode_hello, encode_challenge
from ndmpc.bus.refusals import CountsRefusals
from ndmpc.bus.session import alive_tokens, ask_everyone
from ndmpc.config import VIRTUAL_LEADER_ID

# a claimed session is challenged this often while its vehicle has no proven session, and this
# often while it has one (a second proven session is a conflict to report); an answer is
# waited for this long
CHALLENGE_RETRY_S = 0.1
CHALLENGE_RECHECK_S = 1.0
CHALLENGE_TIMEOUT_S = 0.5

#: the tokens held per vehicle (unproven ones are a stranger's to make without end); one more
#: is counted, not held, and a proven session beyond them is looked up (:meth:`Peers.crowded_out`)
MAX_CLAIMS = 64
MAX_COUNTED = 4096  #: the crowded-out tokens' sessions kept to count them once each


class PeerEvent(Enum):
    """What a liveliness token's change means for the flight (:meth:`Peers.token`)."""

    JOINED = "joined"  # the vehicle's first session (or, after a loss, its next one) pinned
    LOST = "lost"  # the pinned session's token went
    CONFLICT = "conflict"  # a second session claims a vehicle whose pinned one is up


class Peers:
    """Which session holds each vehicle (the one whose messages are believed).

    A liveliness token only claims a vehicle for a session; the claim is believed once that
    session has proven it holds the vehicle's key (:meth:`proven`: it answered the supervisor's
    challenge). The first proven session with its token up is pinned; while it is up, a second
    proven one is a conflict (reported once per session, its messages refused); when the pinned
    token goes, the vehicle is lost, and the next proven session pins (a restarted agent
    rejoins). Tokens never proven are counted (:meth:`unproven`), never pinned.
    """

    def __init__(self) -> None:
        self.pinned: dict[int, str] = {}
        self.conflicts: dict[int, set[str]] = {}
        self._claims: dict[int, set[str]] = {}  # sessions whose token is up, by vehicle
        self._proofs: set[tuple[int, str]] = set()
        self._seen: set[tuple[int, str]] = set()
        self._crowded: dict[int, set[str]] = {}  # tokens not held, since MAX_CLAIMS were, by vehicle
        self._uncounted = 0  # crowded tokens met once the sets hold MAX_COUNTED (possibly again)
        self._lock = threading.Lock()  # zenoh's callback thread, the challenger's and the clock's

    def token(self, vid: int, sid: str, present: bool, *, proven_up: bool = False) -> PeerEvent | None:
        """Take in a token's change; returns what it means, or None (nothing that the flight
        must act on). Of one vehicle's tokens at most :data:`MAX_CLAIMS` are held; one more is
        counted, not held (``proven_up``: a session proven since, whose token was found up,
        takes the place of an unproven one: squatters cannot crowd out the genuine process)."""
        with self._lock:
            if present:
                claims = self._claims.setdefault(vid, set())
                if sid not in claims and len(claims) >= MAX_CLAIMS:
                    unproven = [s for s in claims if (vid, s) not in self._proofs]
                    crowded = self._crowded.setdefault(vid, set())
                    if not (proven_up and unproven):
                        if sum(map(len, self._crowded.values())) < MAX_COUNTED:
                            crowded.add(sid)
                        elif sid not in crowded:
                            self._uncounted += 1
                        return None
                    claims.discard(unproven[0])
                    crowded.discard(sid)  # held now
                claims.add(sid)
                self._seen.add((vid, sid))
                return self._pin(vid, sid) if (vid, sid) in self._proofs else None
            self._claims.get(vid, set()).discard(sid)
            if self.pinned.get(vid) == sid:
                del self.pinned[vid]
                return PeerEvent.LOST
            return None

    def proven(self, vid: int, sid: str) -> PeerEvent | None:
        """Session ``sid`` answered a challenge as vehicle ``vid``'s; pins it if its token is up."""
        with self._lock:
            self._proofs.add((vid, sid))
            return self._pin(vid, sid) if sid in self._claims.get(vid, ()) else None

    def crowded_out(self, vid: int, sid: str) -> bool:
        """Whether proven session ``sid``'s token may be up but not held (vehicle ``vid`` met
        more than :data:`MAX_CLAIMS` tokens): then ask zenoh for it, and :meth:`token` it
        with ``proven_up``."""
        with self._lock:
            return vid in self._crowded and sid not in self._claims.get(vid, ())

    def _pin(self, vid: int, sid: str) -> PeerEvent | None:
        held = self.pinned.get(vid)
        if held is None:
            self.pinned[vid] = sid
            return PeerEvent.JOINED
        if held != sid and sid not in self.conflicts.setdefault(vid, set()):
            self.conflicts[vid].add(sid)
            return PeerEvent.CONFLICT
        return None

    def to_challenge(self) -> dict[int, bool]:
        """The vehicles with a claimed session not proven yet, and whether each has a pinned one."""
        with self._lock:
            return {
                vid: vid in self.pinned
                for vid, sids in self._claims.items()
                if any((vid, sid) not in self._proofs for sid in sids)
            }

    def unproven(self) -> int:
        """How many (vehicle, session) tokens were seen that never proved their key (beyond
        :data:`MAX_COUNTED` not held, each counted as it came: at least that many)."""
        with self._lock:
            crowded = {(vid, sid) for vid, sids in self._crowded.items() for sid in sids}
            return len((self._seen | crowded) - self._proofs) + self._uncounted

    def believes(self, vid: int, sid: str) -> bool:
        with self._lock:
            return self.pinned.get(vid) == sid

    def silence(self, vid: int) -> PeerEvent | None:
        """Vehicle ``vid``'s pinned session has been silent too long (its token may be a
        stranger's copy): unpinned, LOST; it pins again when it speaks (:meth:`spoke`)."""
        with self._lock:
            if self.pinned.pop(vid, None) is None:
                return None
            return PeerEvent.LOST

    def spoke(self, vid: int, sid: str) -> PeerEvent | None:
        """Session ``sid`` spoke authentically for vehicle ``vid``: pins it again (JOINED) if it
        is proven, its token up, and no other session holds the vehicle."""
        with self._lock:
            if vid in self.pinned or (vid, sid) not in self._proofs or sid not in self._claims.get(vid, ()):
                return None
            return self._pin(vid, sid)


class Membership(Enum):
    """How a vehicle's membership changed, for the clock (:class:`Change`)."""

    LOST = "lost"  # its pinned session's token went
    SILENT = "silent"  # its pinned session stopped speaking (its token may be a copy)
    BACK = "back"  # a proven session pinned it again


class Change(NamedTuple):
    """A membership change the clock applies at its next sample."""

    what: Membership
    vid: int


def role_of(vid: int) -> str:
    """The role of vehicle ``vid``'s process: ``leader`` for V0, else ``agent``."""
    return "leader" if vid == VIRTUAL_LEADER_ID else "agent"


class Challenger:
    """Challenges every claimed session not proven yet, in a thread of its own: a fresh nonce
    to its vehicle's hello queryable, every answer checked (a squatter's queryable may answer
    too, or never: the queries run side by side, each bounded); a proven session is handed to
    :meth:`Peers.proven`, and what that means to ``on_change(role, vid, event)``."""

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        *,
        auth: Keys,
        sid: str,
        peers: Peers,
        skip: Iterable[int],
        stats: CountsRefusals,
        on_change: Callable[[str, int, PeerEvent | None], None],
    ) -> None:
        self.session, self.run, self.auth, self.sid = session, run, auth, sid
        self.peers, self.skip, self.stats, self.on_change = peers, set(skip), stats, on_change
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="challenger", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=2 * CHALLENGE_TIMEOUT_S + 1)

    def _run(self) -> None:
        last: dict[int, float] = {}
        while not self._closing.is_set():
            now, asked = time.monotonic(), []
            for vid, has_pin in self.peers.to_challenge().items():
                every = CHALLENGE_RECHECK_S if has_pin else CHALLENGE_RETRY_S
                if vid not in self.skip and now - last.get(vid, -1e9) >= every:
                    last[vid] = now
                    nonce = secrets.token_bytes(NONCE_BYTES)
                    sealed = encode_challenge(self.run, vid, nonce, keys=self.auth, sid=self.sid)
                    try:
                        replies = ask_everyone(self.session, keys.hello(self.run, vid), CHALLENGE_TIMEOUT_S, sealed)
                        asked.append((vid, nonce, replies))
                    except zenoh.ZError:
                        continue
            for vid, nonce, replies in asked:
                for reply in replies:
                    if reply.ok is not None:
                        self._answered(vid, nonce, reply.ok.payload.to_bytes())
            self._closing.wait(0.02)

    def _answered(self, vid: int, nonce: bytes, payload: bytes) -> None:
        """An answer to the challenge ``nonce`` sent to vehicle ``vid``'s hello queryable."""
        try:
            sid = decode_hello(payload, run=self.run, vid=vid, nonce=nonce, keys=self.auth)
        except BadMessage as err:
            self.stats.bad("hello", err)
            return
        role = role_of(vid)
        what = self.peers.proven(vid, sid)
        if what is None and self.peers.crowded_out(vid, sid):
            up = alive_tokens(self.session, keys.alive(self.run, role, vid, sid), CHALLENGE_TIMEOUT_S)
            if (role, vid, sid) in up:
                what = self.peers.token(vid, sid, True, proven_up=True)
        self.on_change(role, vid, what)
