"""Zenoh sessions for every process: what to connect to (:class:`SessionOptions`), opening with
retries, the lock-step publishers, and liveliness queries.

With :mod:`ndmpc.bus.router` this is the only module family that imports zenoh. The command
line fills :class:`SessionOptions` from its flags (``--mode``, ``--connect``...); nothing here
reads argparse or the environment.
"""

from __future__ import annotations

import contextlib
import json
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import zenoh

from ndmpc.bus import keys
from ndmpc.errors import UserError

# how long a router waits for room in a link's queue before it closes that link, for messages
# sent with CongestionControl.BLOCK (the lock-step traffic): a subscriber that stops reading (a
# hung or stopped process) holds up the router's forwarding of such messages for this long, then
# its link is closed. Zenoh's default, 5 s, is above the default deadline (1 s): a hung stranger
# would cost the flight deadline misses (measured: DESIGN, "Integrity"). 0.2 s still lets a live
# link drain its queue (2 batches) at 640 KiB/s, and its TCP buffers absorb slower links' bursts.
ROUTER_BLOCK_CLOSE_US = 200_000
_ZENOH_BLOCK_CLOSE_US = 5_000_000  # zenoh's own default: a config file that sets another value wins
_BLOCK_CLOSE = "transport/link/tx/queue/congestion_control/block/wait_before_close"

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|serial)/.+")


class RouterUnreachable(UserError, ConnectionError):
    """No zenoh router answered within the connect timeout."""


def check_endpoint(endpoint: str) -> str:
    """A zenoh endpoint names its protocol (``tcp/10.0.0.1:7447``); refuse anything else."""
    if not _ENDPOINT.match(endpoint):
        hint = f"tcp/{endpoint}" if "/" not in endpoint else "tcp/HOST:PORT"
        raise UserError(f"endpoint {endpoint!r} needs a protocol, e.g. {hint}")
    return endpoint


@dataclass(frozen=True)
class SessionOptions:
    """How a process reaches the flight's Zenoh network.

    Attributes
    ----------
    mode : ``client`` (through a router), ``peer`` or ``router``.
    connect, listen : endpoints such as ``tcp/10.0.0.1:7447`` (each names its protocol).
    config_file : a JSON5 zenoh config applied first (TLS, credentials: ``ndmpc secure-config``).
    multicast_scouting : discover peers by multicast (off for flights across hosts and in tests).
    connect_timeout_s : how long to keep retrying while no router answers [s].
    """

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = True
    connect_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        for ep in (*self.connect, *self.listen):
            check_endpoint(ep)

    def zenoh_config(self) -> zenoh.Config:
        config = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if not self.multicast_scouting:
            config.insert_json5("scouting/multicast/enabled", "false")
        if self.mode == "router" and json.loads(config.get_json(_BLOCK_CLOSE)) == _ZENOH_BLOCK_CLOSE_US:
            config.insert_json5(_BLOCK_CLOSE, str(ROUTER_BLOCK_CLOSE_US))
        return config


def open_session(options: SessionOptions) -> zenoh.Session:
    """Open a session, retrying while no router answers (client mode fails at open)."""
    deadline = time.monotonic() + options.connect_timeout_s
    while True:
        try:
            return zenoh.open(options.zenoh_config())
        except zenoh.ZError as err:
            if time.monotonic() >= deadline:
                where = ", ".join(options.connect) or "(scouting)"
                raise RouterUnreachable(
                    f"no zenoh router reachable at {where} after {options.connect_timeout_s:.0f} s ({err}); "
                    f"start one (ndmpc router) or pass its endpoint with --connect"
                ) from None
            time.sleep(0.2)


def publisher(session: zenoh.Session, key: str, *, express: bool = True) -> zenoh.Publisher:
    """A publisher for lock-step traffic, never dropped under congestion (``BLOCK``): a lost
    tick or state would stall a sample. ``express``: each message in a batch of its own, sent
    at once; otherwise sent at once too while its link is idle, and batched with the messages
    queued behind it while the link is busy (zenoh's adaptive batching, at most 1 ms by
    default): where many messages cross one link together, the receiver reads them at once."""
    return session.declare_publisher(
        key, express=express, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )


def beat_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for beats (a process is alive): the highest priority, so that no flood queued
    on the same link delays them, and dropped rather than blocking under congestion (a late beat
    is worth nothing; the next one follows within a beat period)."""
    return session.declare_publisher(
        key, express=True, priority=zenoh.Priority.REAL_TIME, congestion_control=zenoh.CongestionControl.DROP
    )


class Beater:
    """A thread that calls ``beat(n)`` (n = 0, 1, ...) every ``every_s`` seconds until closed:
    what proves a process alive while it flies, independent of its main thread (which may be
    in a long solve: the compiled solvers and CasADi free the GIL meanwhile)."""

    def __init__(self, beat: Callable[[int], None], every_s: float, name: str) -> None:
        self._beat, self._every = beat, every_s
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        n = 0
        while True:
            with contextlib.suppress(zenoh.ZError):  # a session closing under it: the next one tries again
                self._beat(n)
            n += 1
            if self._closing.wait(self._every):
                return

    def close(self) -> None:
        self._closing.set()
        self._thread.join(timeout=2.0)


#: the replies one query keeps (a stranger's queryables and tokens may answer without end)
MAX_REPLIES = 4096


class Replies:
    """The replies to one query, gathered by a callback as they come (never in zenoh's bounded
    channel: a consumer reading one query's replies while another query's filled a channel of
    256 stalled zenoh's thread, and with it every query of the session), at most
    :data:`MAX_REPLIES` (more are counted in ``dropped``). Iterating waits for the query to end
    (its last reply, or its timeout), so that queries sent one after another run side by side."""

    def __init__(self, timeout: float) -> None:
        self._timeout = timeout
        self._done = threading.Event()
        self._replies: list[zenoh.Reply] = []
        self.dropped = 0
        self.handler = zenoh.handlers.Callback(self._on_reply, self._done.set)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if len(self._replies) < MAX_REPLIES:
            self._replies.append(reply)
        else:
            self.dropped += 1

    def __iter__(self) -> Iterator[zenoh.Reply]:
        self._done.wait(self._timeout + 1.0)  # zenoh ends it by its timeout; the second is a margin
        return iter(list(self._replies))


def ask_everyone(session: zenoh.Session, selector: str, timeout: float, payload: bytes | None = None) -> Replies:
    """Every answer to a query (with ``payload``: a sealed challenge or ask), from every
    queryable that matches it (:class:`Replies`).

    zenoh's defaults (target ``BEST_MATCHING``, consolidation ``AUTO``) keep one reply per key:
    a stranger's queryable answering on the same key would mask the genuine answer at random, so
    a challenge or a history fetch asks all and reads every reply (each is authenticated)."""
    replies = Replies(timeout)
    session.get(
        selector,
        replies.handler,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
        payload=payload,
    )
    return replies


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port on ``host`` (zenoh 1.10 does not report a port-0 listener)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], bool], timeout: float, *, interval: float = 0.002) -> bool:
    """Poll ``predicate`` until true or ``timeout`` seconds pass; returns the last value."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= deadline:
            return predicate()
        time.sleep(interval)
    return True


def alive_tokens(session: zenoh.Session, key_prefix: str, timeout: float = 1.0) -> list[tuple[str, int, str]]:
    """``(role, id, session)`` of every liveliness token under ``key_prefix/**`` now alive."""
    out = []
    replies = Replies(timeout)
    session.liveliness().get(f"{key_prefix}/**", replies.handler, timeout=timeout)
    for reply in replies:
        if reply.ok is not None:
            parsed = keys.parse_alive_key(str(reply.ok.key_expr))
            if parsed is not None:
                out.append(parsed)
    return out
