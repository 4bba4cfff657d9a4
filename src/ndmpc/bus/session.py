"""Zenoh session set-up shared by every process: the usual connection flags, and the
environment variables containers use (``NDMPC_ZENOH_CONNECT`` ...).

This is the only module family that imports zenoh.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import time
from collections.abc import Callable

import zenoh

from ndmpc.bus.keys import check_run_id


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """``--mode``, ``--connect``, ``--listen``, ``--zenoh-config``, ``--no-multicast-scouting``,
    ``--run-id``; each defaults from its ``NDMPC_*`` environment variable."""
    env = os.environ.get
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["peer", "client", "router"], default=env("NDMPC_ZENOH_MODE", "client"),
                   help="zenoh mode (env NDMPC_ZENOH_MODE; default client)")
    g.add_argument("--connect", action="append", default=_env_list("NDMPC_ZENOH_CONNECT"),
                   help="endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable; env NDMPC_ZENOH_CONNECT, comma-separated)")
    g.add_argument("--listen", action="append", default=_env_list("NDMPC_ZENOH_LISTEN"),
                   help="endpoint to listen on (repeatable; env NDMPC_ZENOH_LISTEN)")
    g.add_argument("--zenoh-config", default=env("NDMPC_ZENOH_CONFIG"),
                   help="a JSON5 zenoh config file, applied first (env NDMPC_ZENOH_CONFIG)")
    g.add_argument("--no-multicast-scouting", action="store_true",
                   default=env("NDMPC_NO_MULTICAST", "") not in ("", "0"),
                   help="disable multicast discovery (env NDMPC_NO_MULTICAST=1)")
    g.add_argument("--run-id", type=run_id_arg, default=env("NDMPC_RUN_ID", "default"),
                   help="flights with different run ids never mix (env NDMPC_RUN_ID)")
    g.add_argument("--connect-timeout", type=float, default=float(env("NDMPC_CONNECT_TIMEOUT", "30")),
                   help="seconds to keep retrying to reach a router")


def run_id_arg(text: str) -> str:
    """argparse type for a run id."""
    try:
        return check_run_id(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _env_list(name: str) -> list[str]:
    raw = os.environ.get(name, "")
    return [s.strip() for s in raw.split(",") if s.strip()]


def make_config(args: argparse.Namespace) -> zenoh.Config:
    config = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
    config.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        config.insert_json5("connect/endpoints", json.dumps(list(args.connect)))
    if args.listen:
        config.insert_json5("listen/endpoints", json.dumps(list(args.listen)))
    if args.no_multicast_scouting:
        config.insert_json5("scouting/multicast/enabled", "false")
    return config


def open_session(args: argparse.Namespace) -> zenoh.Session:
    """Open a session, retrying while no router answers (client mode fails at open)."""
    deadline = time.monotonic() + args.connect_timeout
    while True:
        try:
            return zenoh.open(make_config(args))
        except zenoh.ZError as err:
            if time.monotonic() >= deadline:
                where = ", ".join(args.connect) or "(scouting)"
                raise ConnectionError(f"no zenoh router reachable at {where} after {args.connect_timeout:.0f} s: {err}") from None
            time.sleep(0.2)


def publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A publisher for lock-step traffic: sent at once (``express``, no batching delay) and
    never dropped under congestion (``BLOCK``): a lost tick or state would stall a sample."""
    return session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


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


def alive_ids(session: zenoh.Session, key_prefix: str, timeout: float = 1.0) -> set[str]:
    """The last key chunks of the liveliness tokens under ``key_prefix/*`` now alive."""
    out = set()
    for reply in session.liveliness().get(f"{key_prefix}/*", timeout=timeout):
        if reply.ok is not None:
            out.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
    return out
