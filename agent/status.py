"""What a running process tells ``zflock ps``: its identity, on its status queryable.

Every world and agent process declares ``zflock/<run_id>/ps/<role>`` (agent.wire.Keys) and
answers a query with a STATUS message whose body says who and where it is: role, host,
pid, zflock and wire versions, clock. Its state comes from its liveliness token, the run's
tick from the world's STATUS stream, so the query costs the process nothing while it runs.
"""

from __future__ import annotations

import functools
import os
import time

import zenoh

from zflock.agent.wire import WIRE_VERSION, Codec, Keys


def zflock_version() -> str:
    """The installed zflock distribution's version ('unknown' when it is not installed)."""
    try:
        from importlib.metadata import version  # here: it imports pathlib, email, zipfile...

        return version("zflock")
    except ImportError:
        return "unknown"


def process_identity(run_id: str, role: str, clock: str, started_wall: float) -> dict:
    """The body of a process's status reply."""
    # uname's node name is what gethostname(2) returns, without importing socket
    return {"run_id": run_id, "role": role, "host": os.uname().nodename, "pid": os.getpid(),
            "version": zflock_version(), "wire": WIRE_VERSION, "clock": clock, "started_wall": started_wall}


def serve_process_status(session: zenoh.Session, run_id: str, role: str, clock: str) -> zenoh.Queryable:
    """Declare this process's status queryable; undeclare it before the session closes. The
    reply is made at the first query: looking up the version imports importlib.metadata
    (about 2 MB resident with what it imports), which only a process that is asked pays."""
    key = Keys(run_id).process_status(role)
    started = time.time()

    @functools.cache
    def reply() -> bytes:
        return Codec(run_id, 1).status(-1, process_identity(run_id, role, clock, started))

    return session.declare_queryable(key, lambda query: query.reply(key, reply()))
