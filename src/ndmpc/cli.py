"""The ``ndmpc`` command line: one sub-command per process or task.

``ndmpc simulate CONFIG --out DIR`` flies the whole formation in one process (the reference);
the distributed processes (``agent``, ``leader``, ``supervisor``, ``router``, ``fly``) and
``replay`` are registered by :mod:`ndmpc.distributed_cli`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ndmpc.config import ConfigError, Scenario, load_scenario


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", type=Path, help="scenario YAML file (see configs/)")


def cmd_simulate(args: argparse.Namespace) -> int:
    from ndmpc.outputs import write_artefacts
    from ndmpc.simulate import run_simulation

    scenario = load_scenario(args.config)
    record, wall = run_simulation(scenario, show_progress=sys.stderr.isatty() and not args.quiet)
    metrics = write_artefacts(record, scenario, args.out, wall_s=wall)
    print(summary(metrics, args.out))
    return 0


def summary(metrics: dict, out: Path) -> str:
    """A few lines a person reads after a flight."""
    s = metrics["solver"]
    worst_pos = max(v["position_m"] for v in metrics["final_error"].values())
    worst_yaw = max(v["yaw_rad"] for v in metrics["final_error"].values())
    return (
        f"{metrics['scenario']}: {metrics['steps']} samples, {metrics['vehicles']} vehicles, "
        f"{metrics['wall_s']:.1f} s\n"
        f"  final error (last 100 samples, worst follower): {worst_pos:.3f} m, {worst_yaw:.3f} rad\n"
        f"  min separation {metrics['min_separation_m']:.2f} m; violations box {metrics['violations']['box']}, "
        f"rate {metrics['violations']['rate']}\n"
        f"  solves {s['solves']}, failures {s['failures']}, fallbacks {s['fallbacks']}, "
        f"deadline misses {s['deadline_misses']}, rescued {s['sqp_rescued_by_ipopt']}; "
        f"solve ms p50 {s['solve_ms']['p50']:.3f} p99 {s['solve_ms']['p99']:.3f}\n"
        f"  artefacts in {out}/"
    )


def cmd_check(args: argparse.Namespace) -> int:
    scenario: Scenario = load_scenario(args.config)
    print(f"{args.config}: valid scenario {scenario.name!r}, {len(scenario.vehicles)} vehicles, "
          f"{scenario.steps} samples, collision radius {scenario.collision_radius_m:.3f} m")
    return 0


def cmd_warm(args: argparse.Namespace) -> int:
    """Compile (or find in the cache) the solvers every agent of each config will load."""
    import time

    from ndmpc.control.controller import AgentController
    from ndmpc.control.problem import cache_dir

    for path in args.config:
        scenario = load_scenario(path)
        t0 = time.perf_counter()
        AgentController(scenario, scenario.ids[0])  # every agent of a config has this shape
        print(f"{path}: solvers ready in {time.perf_counter() - t0:.1f} s (cache {cache_dir()})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ndmpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="fly the whole formation in one process (the reference)")
    _add_config(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("warm", help="compile the solvers of scenario files into the cache")
    p.add_argument("config", type=Path, nargs="+")
    p.set_defaults(func=cmd_warm)

    p = sub.add_parser("check", help="validate a scenario file")
    _add_config(p)
    p.set_defaults(func=cmd_check)

    from ndmpc.distributed_cli import register

    register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as err:
        print(f"ndmpc: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ndmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
