"""Sub-commands of the distributed flight: agent, leader, supervisor, router, fly, replay."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

from ndmpc.bus.session import add_zenoh_args, run_id_arg
from ndmpc.config import load_scenario


def _config(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, help="scenario YAML file (env NDMPC_CONFIG)")


def cmd_agent(args: argparse.Namespace) -> int:
    from ndmpc.agent.process import run

    return run(load_scenario(args.config), args.id, args)


def cmd_leader(args: argparse.Namespace) -> int:
    from ndmpc.leader.process import run

    return run(load_scenario(args.config), args)


def cmd_supervisor(args: argparse.Namespace) -> int:
    from ndmpc.supervisor.process import run

    return run(load_scenario(args.config), args)


def cmd_router(args: argparse.Namespace) -> int:
    from ndmpc.bus.router import run

    return run(args)


def cmd_fly(args: argparse.Namespace) -> int:
    from ndmpc.launcher import fly

    scenario = load_scenario(args.config)
    return fly(scenario, args.config, args.out, run_id=args.run_id, rerun_connect=args.rerun_connect,
               spawn_viewer=args.spawn, no_rerun=args.no_rerun, pace_ms=args.pace_ms)


def cmd_secure_config(args: argparse.Namespace) -> int:
    from ndmpc.bus.secure import write_secure_configs

    written = write_secure_configs(load_scenario(args.config), args.out, run_id=args.run_id,
                                   router_host=args.router_host, port=args.port, hosts=args.host or None,
                                   install_dir=args.install_dir)
    print(f"ndmpc secure-config: {len(written)} files in {args.out}/ for run {args.run_id!r}\n"
          f"  router:  ndmpc router --zenoh-config {args.out}/router.json5 --run-id {args.run_id}\n"
          f"  agent i: ndmpc agent --config CONFIG --id i --zenoh-config {args.out}/agent<i>.json5 --run-id {args.run_id}\n"
          f"  (and leader.json5, supervisor.json5 likewise; users.txt and ca.key stay secret)")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Open a recording in the viewer (``rerun`` CLI from the rerun-sdk wheel)."""
    if not args.recording.exists():
        print(f"ndmpc replay: {args.recording} does not exist", file=sys.stderr)
        return 2
    cmd = [sys.executable, "-m", "rerun", str(args.recording)]
    if args.web:
        cmd += ["--web-viewer", "--web-viewer-port", str(args.port)]
    return subprocess.call(cmd)


def _rerun_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rerun-connect", metavar="URL", default=os.environ.get("NDMPC_RERUN_CONNECT") or None,
                   help="also stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy "
                   "(env NDMPC_RERUN_CONNECT)")
    p.add_argument("--spawn", action="store_true", help="spawn a Rerun viewer and stream to it")
    p.add_argument("--no-rerun", action="store_true", help="write no flight.rrd (benchmarks)")
    p.add_argument("--pace-ms", type=float, default=float(os.environ.get("NDMPC_PACE_MS", "0")),
                   help="each sample lasts at least this many milliseconds of wall time, e.g. 1000 for "
                   "the paper's Ts in real time (env NDMPC_PACE_MS; default 0: as fast as the agents)")


def register(sub: argparse._SubParsersAction) -> None:
    def config_default(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", type=Path, default=os.environ.get("NDMPC_CONFIG"),
                       required=os.environ.get("NDMPC_CONFIG") is None, help="scenario YAML (env NDMPC_CONFIG)")

    p = sub.add_parser("agent", help="one vehicle's agent process")
    config_default(p)
    p.add_argument("--id", type=int, default=int(os.environ["NDMPC_ID"]) if os.environ.get("NDMPC_ID") else None,
                   required=os.environ.get("NDMPC_ID") is None, help="vehicle id (env NDMPC_ID)")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("leader", help="the virtual leader V0's process")
    config_default(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_leader)

    p = sub.add_parser("supervisor", help="ground truth, clock, network emulation and recording")
    config_default(p)
    p.add_argument("--out", type=Path, default=os.environ.get("NDMPC_OUT"), required=os.environ.get("NDMPC_OUT") is None,
                   help="output folder (env NDMPC_OUT)")
    p.add_argument("--startup-timeout", type=float, default=float(os.environ.get("NDMPC_STARTUP_TIMEOUT", "60")),
                   help="seconds to wait for every agent and the leader to appear")
    _rerun_args(p)
    add_zenoh_args(p)
    p.set_defaults(func=cmd_supervisor)

    p = sub.add_parser("router", help="a Zenoh router (pure Python)")
    p.add_argument("--exit-with-supervisor", action="store_true",
                   default=os.environ.get("NDMPC_ROUTER_EXIT_WITH_SUPERVISOR", "") not in ("", "0"),
                   help="exit when the run's supervisor leaves (one flight per router, as in compose)")
    add_zenoh_args(p)
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("fly", help="the distributed flight: every role its own OS process")
    p.add_argument("config", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--run-id", type=run_id_arg, help="default: <scenario name>-<random>")
    _rerun_args(p)
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("secure-config", help="TLS, passwords and access control for a flight across hosts")
    p.add_argument("config", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for certificates and zenoh configs")
    p.add_argument("--run-id", type=run_id_arg, required=True, help="the run the access rules are for")
    p.add_argument("--router-host", default="localhost", help="name or address the processes connect to")
    p.add_argument("--host", action="append", help="more names/addresses for the router certificate (repeatable)")
    p.add_argument("--port", type=int, default=7447)
    p.add_argument("--install-dir", type=Path, help="where the folder will be on the hosts (default: --out)")
    p.set_defaults(func=cmd_secure_config)

    p = sub.add_parser("replay", help="open a flight.rrd in the Rerun viewer")
    p.add_argument("recording", type=Path)
    p.add_argument("--web", action="store_true", help="serve the web viewer instead of the native one")
    p.add_argument("--port", type=int, default=9090, help="web viewer port")
    p.set_defaults(func=cmd_replay)
