"""``ndmpc router``: a Zenoh router in Python, so nothing else needs installing."""

from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading

import zenoh

from ndmpc.bus import keys
from ndmpc.bus.session import SessionOptions, free_tcp_port, open_session

READY = "ndmpc router listening on"  #: the router's first line on stdout, then its endpoint
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"  #: where a router listens unless told


def resolve_listeners(options: SessionOptions) -> list[str]:
    """The endpoints to listen on: the options', else the config file's own listeners (``ndmpc
    secure-config``), else :data:`DEFAULT_LISTEN`; a ``tcp``/``tls`` port 0 is replaced by a free
    port, since zenoh 1.10 does not report the port it picks for ``:0``."""
    endpoints = list(options.listen)
    if not endpoints and options.config_file:
        endpoints = json.loads(zenoh.Config.from_file(options.config_file).get_json("listen/endpoints") or "[]")
    resolved = []
    for ep in endpoints or [DEFAULT_LISTEN]:
        proto, _, address = ep.partition("/")
        if proto in ("tcp", "tls") and address.endswith(":0"):
            host = address.rsplit(":", 1)[0]
            ep = f"{proto}/{host}:{free_tcp_port(host if host != '0.0.0.0' else '127.0.0.1')}"
        resolved.append(ep)
    return resolved


def run(options: SessionOptions, *, run_id: str, exit_with_supervisor: bool = False) -> int:
    """Route until SIGTERM/SIGINT (or, with ``exit_with_supervisor``, until the run's supervisor
    came and went: one flight per router, as in compose). Prints :data:`READY` and the
    endpoints once listening."""
    listen = resolve_listeners(options)
    options = dataclasses.replace(options, mode="router", listen=tuple(listen))
    done = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: done.set())
    with open_session(options) as session:
        watch = None
        if exit_with_supervisor:
            up: set[str] = set()  # the router holds no key: it cannot tell whose token is whose

            def on_supervisor(sample: zenoh.Sample) -> None:
                key = str(sample.key_expr)
                if sample.kind != zenoh.SampleKind.DELETE:
                    up.add(key)
                elif key in up:
                    up.discard(key)
                    if not up:  # the last supervisor token went: a squatter's alone cannot end it
                        done.set()

            watch = session.liveliness().declare_subscriber(
                keys.alive(run_id, "supervisor", 0), on_supervisor, history=True
            )
        print(f"{READY} {' '.join(listen)} (zid {session.zid()})", flush=True)
        done.wait()
        if watch is not None:
            watch.undeclare()
    print("ndmpc router: stopped", file=sys.stderr)
    return 0
