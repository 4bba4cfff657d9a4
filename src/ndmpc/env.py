"""Every ``NDMPC_*`` environment variable, read in this one module.

Containers and scripts configure the processes through these; the command line
(:mod:`ndmpc.cli`) takes its defaults from here, and the solver cache from :func:`cache_root`.

======================================  ==================================================================
variable                                stands for
======================================  ==================================================================
``NDMPC_CONFIG``                        ``--config`` of agent, leader and supervisor
``NDMPC_ID``                            ``--id`` of an agent
``NDMPC_OUT``                           ``--out`` of the supervisor
``NDMPC_RUN_ID``                        ``--run-id``
``NDMPC_ZENOH_MODE``                    ``--mode`` (peer, client, router)
``NDMPC_ZENOH_CONNECT``                 ``--connect`` (comma-separated endpoints)
``NDMPC_ZENOH_LISTEN``                  ``--listen`` (comma-separated endpoints)
``NDMPC_ZENOH_CONFIG``                  ``--zenoh-config``
``NDMPC_NO_MULTICAST``                  ``--no-multicast-scouting`` (any value but empty or 0)
``NDMPC_CONNECT_TIMEOUT``               ``--connect-timeout`` [s]
``NDMPC_RERUN_CONNECT``                 ``--rerun-connect``
``NDMPC_PACE_MS``                       ``--pace-ms``
``NDMPC_STARTUP_TIMEOUT``               ``--startup-timeout`` of the supervisor [s]
``NDMPC_ROUTER_EXIT_WITH_SUPERVISOR``    ``--exit-with-supervisor`` of the router
``NDMPC_KEY_FILE``                      ``--key-file``: this process's key file, or the folder of the flight's
``NDMPC_FLIGHT_KEY``                    a flight's master key in hex (a trusted host: each process derives its own)
``NDMPC_RECONNECT_TIMEOUT``             ``--reconnect-timeout`` [s]
``NDMPC_CACHE``                         where compiled solvers are kept (default ``~/.cache/ndmpc``)
======================================  ==================================================================
"""

from __future__ import annotations

import os
from pathlib import Path


def text(name: str, default: str | None = None) -> str | None:
    """``NDMPC_<name>``, or ``default`` when unset or empty."""
    return os.environ.get(f"NDMPC_{name}") or default


def flag(name: str) -> bool:
    """``NDMPC_<name>`` set to anything but empty or ``0``."""
    return os.environ.get(f"NDMPC_{name}", "") not in ("", "0")


def listing(name: str) -> list[str]:
    """``NDMPC_<name>`` as a comma-separated list (empty when unset)."""
    return [s.strip() for s in os.environ.get(f"NDMPC_{name}", "").split(",") if s.strip()]


def cache_root() -> Path:
    """Where compiled solvers are kept: ``$NDMPC_CACHE`` or ``~/.cache/ndmpc``."""
    return Path(text("CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "ndmpc"))
