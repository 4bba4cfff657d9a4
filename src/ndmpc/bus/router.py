"""``ndmpc router``: a Zenoh router in Python, so nothing else needs installing."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh

from ndmpc.bus import keys
from ndmpc.bus.session import free_tcp_port, open_session

READY = "ndmpc router listening on"


def run(args: argparse.Namespace) -> int:
    args.mode = "router"
    endpoints = list(args.listen)
    if not endpoints and args.zenoh_config:  # a config file's own listeners (ndmpc secure-config)
        endpoints = json.loads(zenoh.Config.from_file(args.zenoh_config).get_json("listen/endpoints") or "[]")
    endpoints = endpoints or ["tcp/0.0.0.0:7447"]
    resolved = []
    for ep in endpoints:
        # zenoh 1.10 does not report the port it picked for :0, so pick one here
        proto, _, address = ep.partition("/")
        if proto in ("tcp", "tls") and address.endswith(":0"):
            host = address.rsplit(":", 1)[0]
            ep = f"{proto}/{host}:{free_tcp_port(host if host != '0.0.0.0' else '127.0.0.1')}"
        resolved.append(ep)
    args.listen = resolved
    done = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: done.set())
    with open_session(args) as session:
        watch = None
        if args.exit_with_supervisor:
            # one flight per router (compose): leave once the run's supervisor came and went
            def on_supervisor(sample: zenoh.Sample) -> None:
                if sample.kind == zenoh.SampleKind.DELETE:
                    done.set()

            watch = session.liveliness().declare_subscriber(keys.alive(args.run_id, "supervisor", 0), on_supervisor)
        print(f"{READY} {' '.join(resolved)} (zid {session.zid()})", flush=True)
        done.wait()
        if watch is not None:
            watch.undeclare()
    print("ndmpc router: stopped", file=sys.stderr)
    return 0
