"""Starting and ending the real processes of the deployment tests."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path


def spawn(args: list[str], logs: Path, name: str, prefix: list[str] = (), stdout=None) -> subprocess.Popen:
    """``python ARGS --parent-pid <this test process>`` in its own process group."""
    logs.mkdir(parents=True, exist_ok=True)
    with open(logs / f"{name}.log", "wb") as err, open(logs / f"{name}.out", "wb") as out:
        return subprocess.Popen(
            [*prefix, sys.executable, *args, "--parent-pid", str(os.getpid())],
            stdout=stdout or out, stderr=err, start_new_session=True,
        )


def end_all(procs: list[subprocess.Popen], grace_s: float = 5.0) -> None:
    """Continue (a test may have stopped one), SIGTERM, then SIGKILL every process group."""
    for p in procs:
        if p.poll() is None:
            for sig in (signal.SIGCONT, signal.SIGTERM):
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        if p.stdout is not None:
            p.stdout.close()


def read_line(pipe, timeout_s: float) -> bytes:
    """One line from a process's stdout pipe, or b'' when none comes within the bound."""
    deadline = time.monotonic() + timeout_s
    line = b""
    while not line.endswith(b"\n") and time.monotonic() < deadline:
        ready, _, _ = select.select([pipe], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        chunk = os.read(pipe.fileno(), 1)
        if not chunk:
            break
        line += chunk
    return line


def log_tail(logs: Path) -> str:
    """The last line of every log, for a failing assertion's message."""
    out = []
    for f in sorted(logs.glob("*.log")):
        lines = [ln for ln in f.read_text(errors="replace").splitlines() if ln.strip()]
        if lines:
            out.append(f"{f.name}: {lines[-1]}")
    return "; ".join(out)
