"""What a running process tells ``zflock ps``: its identity, on its status queryable.

Every world and agent process declares ``zflock/<run_id>/ps/<role>`` (agent.wire.Keys) and
answers a query with a STATUS message whose body says who and where it is: role, host,
pid, zflock and wire versions, clock. Its state comes from its liveliness token, the run's
tick from the world's STATUS stream, so the query costs the process nothing while it runs.
"""

from __future__ import annotations

import os
import time
from typing import TYPE_CHECKING

from zflock.agent.wire import WIRE_VERSION, Codec, Keys

if TYPE_CHECKING:  # the annotations only: the parse of an agent's command line imports this module
    import zenoh


def zflock_version() -> str:
    """The installed zflock distribution's version ('unknown' when it is not installed)."""
    try:
        from importlib.metadata import version  # here: it imports pathlib, email, zipfile...

        return version("zflock")
    except ImportError:
        return "unknown"


def process_identity(run_id: str, role: str, clock: str, version: str) -> dict:
    """The body of a process's status reply."""
    # uname's node name is what gethostname(2) returns, without importing socket
    return {"run_id": run_id, "role": role, "host": os.uname().nodename, "pid": os.getpid(),
            "version": version, "wire": WIRE_VERSION, "clock": clock, "started_wall": time.time()}


def serve_process_status(session: zenoh.Session, run_id: str, role: str, clock: str,
                         version: str | None = None) -> zenoh.Queryable:
    """Declare this process's status queryable; undeclare it before the session closes.
    ``version``: :func:`zflock_version` as whoever parsed this process's command line looked
    it up (an agent's, agent.cli), so that the process itself need not import
    importlib.metadata (about 2 MB resident with what it imports); else looked up here."""
    key = Keys(run_id).process_status(role)
    reply = Codec(run_id, 1).status(-1, process_identity(run_id, role, clock, version or zflock_version()))
    return session.declare_queryable(key, lambda query: query.reply(key, reply))
