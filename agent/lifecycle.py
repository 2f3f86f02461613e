"""Process lifecycle helpers shared by the agent and world processes."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import time

PR_SET_PDEATHSIG = 1


def end_on_signals() -> None:
    """Turn SIGTERM and SIGINT into SystemExit, so ``with`` blocks close Zenoh sessions."""

    def stop(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)


def die_with_parent(parent_pid: int | None) -> None:
    """Ask Linux to SIGTERM this process when its launcher dies (no orphans, even after
    kill -9 of the launcher). No-op elsewhere, or when ``parent_pid`` is None."""
    if parent_pid is None or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the launcher died before prctl took effect
        raise SystemExit(1)


def process_usage() -> dict:
    """This process's resource use so far: peak and current resident memory (kB, from
    /proc/self/status; None where there is no procfs) and CPU seconds (all threads, and the
    calling thread alone)."""
    fields = {"VmHWM": "vm_hwm_kb", "VmRSS": "vm_rss_kb"}
    memory = dict.fromkeys(fields.values())
    try:
        with open("/proc/self/status") as status:
            for line in status:
                name, _, value = line.partition(":")
                if name in fields:
                    memory[fields[name]] = int(value.split()[0])
    except (OSError, ValueError):
        pass
    times = os.times()
    return {**memory, "cpu_user_s": times.user, "cpu_system_s": times.system, "thread_cpu_s": time.thread_time()}
