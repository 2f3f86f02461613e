"""``python -m zflock.tools.keeper``: the remote side of a run started over SSH (tools/ssh.py).

``keep`` runs one process of the run (``python -m MODULE ...``) in a process group of its
own, told to die with the keeper (PDEATHSIG); the process's stdout and stderr are the
keeper's, i.e. the SSH channel. The keeper ends the group (SIGTERM, SIGKILL after a grace)
when its stdin closes (the launcher closed it, or the connection is gone), on SIGTERM,
SIGHUP or SIGINT, and when sshd, its parent, dies; it exits with the process's exit code.
It records the group in a pid file (pid and kernel start time), so ``reap``, run by the
launcher over a fresh connection at the end, ends whatever a lost connection left.
``probe`` prints this host's zflock and wire versions and which of the given files it lacks.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from zflock.agent.lifecycle import die_with_parent, exit_text, proc_stat, signal_group
from zflock.agent.status import zflock_version
from zflock.agent.wire import WIRE_VERSION

KEEP_GRACE_S = 3.0
PID_DIR = Path(tempfile.gettempdir()) / "zflock-keep"


def probe_line(files: list[str]) -> str:
    """This host's versions and which of ``files`` it lacks, as one JSON line."""
    return json.dumps({"version": zflock_version(), "wire": WIRE_VERSION,
                       "missing": [f for f in files if not os.path.isfile(f)]})


def _start_time(pid: int) -> str | None:
    """The kernel's start time of ``pid``: tells a reused pid apart."""
    fields = proc_stat(pid)
    return fields[19] if fields else None


def _pid_file(run_id: str, host: str, role: str) -> Path:
    return PID_DIR / run_id / host / f"{role.replace(' ', '_')}.pid"


def _end_group(pid: int, ended) -> None:
    """SIGTERM the group led by ``pid``, SIGKILL after KEEP_GRACE_S; ``ended(timeout)`` is True once it ended."""
    signal_group(pid, signal.SIGTERM)
    signal_group(pid, signal.SIGCONT)  # a stopped process handles SIGTERM only once continued
    if not ended(KEEP_GRACE_S):
        signal_group(pid, signal.SIGKILL)
        ended(KEEP_GRACE_S)


def keep(run_id: str, host: str, role: str, args: list[str]) -> int:
    """Run ``python args --parent-pid <keeper>`` until it exits or the launcher is gone; its exit code."""
    hangup = []
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGINT):
        signal.signal(sig, lambda signum, _frame: hangup.append(signum))
    die_with_parent(os.getppid())  # sshd's session process: its end is the connection's end
    child = subprocess.Popen([sys.executable, *args, "--parent-pid", str(os.getpid())], stdin=subprocess.DEVNULL,
                             start_new_session=True)
    pid_file = _pid_file(run_id, host, role)
    pid_file.parent.mkdir(parents=True, exist_ok=True)
    pid_file.write_text(f"{child.pid} {_start_time(child.pid)}\n")

    def ended(timeout: float) -> bool:
        try:
            child.wait(timeout)
            return True
        except subprocess.TimeoutExpired:
            return False

    try:
        while child.poll() is None and not hangup:
            readable, _, _ = select.select([sys.stdin], [], [], 0.2)
            if readable and not os.read(sys.stdin.fileno(), 4096):
                print(f"zflock keeper on {host}: the launcher is gone: ending {role}", file=sys.stderr, flush=True)
                break
        if child.poll() is None:
            _end_group(child.pid, ended)
        signal_group(child.pid, signal.SIGKILL)  # whatever the process left in its group
    finally:
        pid_file.unlink(missing_ok=True)
        _remove_empty(pid_file.parent)
    rc = child.returncode
    if rc < 0:
        print(f"zflock keeper on {host}: {role} (pid {child.pid}) {exit_text(rc)}", file=sys.stderr, flush=True)
    return 128 - rc if rc < 0 else rc


def _gone_within(pid: int, timeout: float) -> bool:
    """Whether ``pid`` (not our child) is gone or a zombie within ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        fields = proc_stat(pid)
        if fields is None or fields[0] == "Z":
            return True
        time.sleep(0.05)
    return False


def reap_run(run_id: str, host: str) -> list[str]:
    """End the process groups the keepers of ``run_id`` on ``host`` recorded and left; what was ended."""
    found = []
    folder = PID_DIR / run_id / host
    for pid_file in sorted(folder.glob("*.pid")) if folder.is_dir() else []:
        pid, started = pid_file.read_text().split()
        if _start_time(int(pid)) == started:
            _end_group(int(pid), lambda timeout, pid=int(pid): _gone_within(pid, timeout))
            found.append(f"ended {pid_file.stem.replace('_', ' ')} (pid {pid}), left by its keeper")
        pid_file.unlink(missing_ok=True)
    _remove_empty(folder)
    return found


def _remove_empty(host_folder: Path) -> None:
    """Remove a run's pid folder of one host, and the run's, once they are empty."""
    for folder in (host_folder, host_folder.parent):
        try:
            folder.rmdir()
        except OSError:  # not empty (another host, another process of the run) or gone
            return


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m zflock.tools.keeper", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    probe = commands.add_parser("probe", help="print this host's versions and the missing FILES (JSON)")
    probe.add_argument("files", nargs="*")
    for name in ("keep", "reap"):
        sub = commands.add_parser(name)
        sub.add_argument("--run-id", required=True)
        sub.add_argument("--host", required=True)
        if name == "keep":
            sub.add_argument("--role", required=True)
            sub.add_argument("args", nargs=argparse.REMAINDER, help="-- -m MODULE ARGS...")
    args = parser.parse_args(argv)
    if args.command == "probe":
        print(probe_line(args.files))
        return 0
    if args.command == "reap":
        for line in reap_run(args.run_id, args.host):
            print(line)
        return 0
    return keep(args.run_id, args.host, args.role, args.args[1:] if args.args[:1] == ["--"] else args.args)


if __name__ == "__main__":
    sys.exit(main())
