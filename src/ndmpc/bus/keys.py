"""Key expressions of a flight. Everything lives under ``ndmpc/<run_id>/`` so that two flights
on one network never mix; the schema version travels in the payload, not in the key.

================================================  =======================================
key                                               content (msgpack, see :mod:`.messages`)
================================================  =======================================
``ndmpc/<run>/vehicle/<id>/state/c<x>_<y>``       a vehicle's broadcast of sample k
                                                  (configuration and plan), under the key of
                                                  the spatial cell (x, y) it is in (SPEC 8,
                                                  :mod:`ndmpc.formation.neighbourhood`): the
                                                  agents near it and its followers subscribe
                                                  to it, and the supervisor
``ndmpc/<run>/vehicle/<id>/history``              a queryable: ``?by=<asker>`` with a
                                                  member's sealed ask as the query's payload
                                                  answers that vehicle's broadcast of the
                                                  sample asked, while it holds it (a
                                                  receiver's catch-up)
``ndmpc/<run>/supervisor/tick/<id>``              sample k begins: vehicle id's measured
                                                  configuration, the input applied at k-1 and
                                                  which (sender, sample) its links deliver at k
``ndmpc/<run>/supervisor/stop/<id>``              the flight is over (or aborted), for
                                                  vehicle id's process
``ndmpc/<run>/hello/<id>``                        a queryable of vehicle id's process: the
                                                  supervisor's sealed challenge as the
                                                  query's payload is answered, sealed with
                                                  the role's key (a token's session proven)
``ndmpc/<run>/beat/<id>``                         vehicle id's process is alive: a sealed
                                                  beat every 0.1 s, from its session
``ndmpc/<run>/supervisor/beat/<id>``              the supervisor is alive, to vehicle id's
                                                  process: a beat sealed for it
``ndmpc/<run>/alive/<role>/<id>/<session>``       liveliness tokens (role: agent, leader,
                                                  supervisor; session: the process's random
                                                  session id, :mod:`.auth`)
================================================  =======================================
"""

from __future__ import annotations

import re

PREFIX = "ndmpc"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_SESSION = re.compile(r"^[0-9a-f]{32}$")  # :func:`ndmpc.bus.auth.new_session_id`'s form


def check_run_id(run_id: str) -> str:
    """A run id is a single key chunk: letters, digits, ``_ . -``; refuse anything else."""
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r}: use 1-64 letters, digits, '_', '.' or '-'")
    return run_id


def cell_chunk(cell: tuple[int, int] | str) -> str:
    """A spatial cell as one key chunk (``c3_-2``); ``"*"`` stays the wildcard."""
    return cell if isinstance(cell, str) else f"c{int(cell[0])}_{int(cell[1])}"


def state(run: str, vid: int | str, cell: tuple[int, int] | str) -> str:
    """Vehicle ``vid``'s state key in ``cell``; ``"*"`` for either: every vehicle, every cell."""
    return f"{PREFIX}/{run}/vehicle/{vid}/state/{cell_chunk(cell)}"


def history(run: str, vid: int | str) -> str:
    return f"{PREFIX}/{run}/vehicle/{vid}/history"


def tick(run: str, vid: int | str) -> str:
    return f"{PREFIX}/{run}/supervisor/tick/{vid}"


def stop(run: str, vid: int | str) -> str:
    return f"{PREFIX}/{run}/supervisor/stop/{vid}"


def hello(run: str, vid: int | str) -> str:
    return f"{PREFIX}/{run}/hello/{vid}"


def beat(run: str, vid: int | str) -> str:
    """Vehicle ``vid``'s beat key (``"*"``: every vehicle's)."""
    return f"{PREFIX}/{run}/beat/{vid}"


def supervisor_beat(run: str, vid: int | str) -> str:
    """The supervisor's beat key to vehicle ``vid``'s process."""
    return f"{PREFIX}/{run}/supervisor/beat/{vid}"


def parse_beat_key(key: str) -> int | None:
    """The vehicle id of a ``.../beat/<id>`` key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) == 4 and parts[2] == "beat" and parts[3].isdigit():
        return int(parts[3])
    return None


def alive(run: str, role: str, vid: int | str = 0, session: str = "*") -> str:
    """A process's liveliness token (``session="*"``: every session of that role and id)."""
    return f"{PREFIX}/{run}/alive/{role}/{vid}/{session}"


def parse_alive_key(key: str) -> tuple[str, int, str] | None:
    """``(role, id, session)`` of a liveliness token's key, or None if it is not one (a session
    id is 32 hex digits: no token makes a process hold more of a stranger's text)."""
    parts = key.split("/")
    if len(parts) == 6 and parts[2] == "alive" and parts[4].isdigit() and _SESSION.match(parts[5]):
        return parts[3], int(parts[4]), parts[5]
    return None


def parse_state_key(key: str) -> int | None:
    """The vehicle id of a ``.../vehicle/<id>/state/<cell>`` key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) == 6 and parts[2] == "vehicle" and parts[4] == "state" and parts[3].isdigit():
        return int(parts[3])
    return None
