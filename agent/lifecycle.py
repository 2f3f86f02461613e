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
    """Ask Linux to SIGTERM this process when its parent dies (no orphans, even after
    kill -9 of the launcher). No-op elsewhere, or when ``parent_pid`` is None.

    ``parent_pid`` (the launcher) is this process's parent, or its parent's parent for a
    process forked by a zygote (:mod:`zflock.agent.zygote`): that one dies with its zygote, which
    dies with the launcher. Exits at once when ``parent_pid`` is no longer either."""
    if parent_pid is None or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    parent = os.getppid()
    if parent_pid not in (parent, _parent_of(parent)):  # it died before prctl took effect
        raise SystemExit(1)


def proc_stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first, then the parent
    pid; utime and stime are ``[11]`` and ``[12]``); None when gone or without procfs."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def cpu_ticks(pid: int) -> int | None:
    """User plus system CPU time of process ``pid`` so far, in clock ticks; None when gone."""
    fields = proc_stat(pid)
    return int(fields[11]) + int(fields[12]) if fields else None


def _parent_of(pid: int) -> int | None:
    """The parent pid of process ``pid`` (from /proc); None when it cannot be read."""
    fields = proc_stat(pid)
    return int(fields[1]) if fields else None


def signal_group(pid: int, sig: int) -> None:
    """Send ``sig`` to the process group led by ``pid`` (a child started in a session of its
    own), if it is still there."""
    try:
        os.killpg(pid, sig)
    except ProcessLookupError:
        pass


def exit_text(rc: int) -> str:
    """How a process ended, from its :attr:`subprocess.Popen.returncode`."""
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


def process_usage() -> dict:
    """This process's resource use so far: peak and current resident memory of its present
    image (kB, from /proc/self/status; an exec starts them afresh), its proportional share
    of resident memory (``pss_kb``: pages shared with other processes, e.g. a zygote's,
    count divided by their sharers; from /proc/self/smaps_rollup), None where there is no
    procfs; and CPU seconds of all its threads (``cpu_s``) and of the calling thread alone
    (``thread_cpu_s``)."""
    memory = _proc_fields("/proc/self/status", {"VmHWM": "vm_hwm_kb", "VmRSS": "vm_rss_kb"})
    memory |= _proc_fields("/proc/self/smaps_rollup", {"Pss": "pss_kb"})
    process, thread = cpu_times()
    return {**memory, "cpu_s": process, "thread_cpu_s": thread}


def peak_rss_kb() -> int | None:
    """The peak resident memory of this process's present image (VmHWM), kB; None without procfs."""
    return _proc_fields("/proc/self/status", {"VmHWM": "vm_hwm_kb"})["vm_hwm_kb"]


def _proc_fields(path: str, fields: dict[str, str]) -> dict:
    """``fields`` (name in the file -> key) of a procfs ``Name: value kB`` file, kB."""
    found = dict.fromkeys(fields.values())
    try:
        with open(path) as lines:
            for line in lines:
                name, _, value = line.partition(":")
                if name in fields:
                    found[fields[name]] = int(value.split()[0])
    except (OSError, ValueError, IndexError):
        pass
    return found


def cpu_times() -> tuple[float, float]:
    """(CPU seconds of all this process's threads, of the calling thread)."""
    return time.process_time(), time.thread_time()


def cpu_since(start: tuple[float, float]) -> dict:
    """CPU used since ``start`` (from :func:`cpu_times` on the same thread), seconds."""
    process, thread = cpu_times()
    return {"process": process - start[0], "main_thread": thread - start[1]}
