"""``python -m zflock.agent.zygote MODULE... --parent-pid PID``: a fork server for local launches.

A fresh ``python -m zflock.agent`` spends about 0.3 s of CPU importing numpy, zenoh and the agent
before it does anything; twenty of them on two cores take seconds just to start. The zygote
imports the entry-point modules once, opens no Zenoh session (a session's threads would not
survive a fork), and then forks one child per request, in a few ms each. A child runs in its
own session (``setsid``, as ``start_new_session=True`` does) with its stdout and stderr in
its log files and calls ``MODULE.main(argv)`` as ``python -m MODULE argv`` would, exiting
with its return code.

Protocol (one JSON object per line): the parent writes requests on the zygote's stdin,
``{"module", "argv", "stdout", "stderr", "name"}``; the zygote answers each on its stdout,
``{"pid": P}`` or ``{"error": "one line"}``, and reports every child's end as
``{"exit": P, "code": C}`` (C as :attr:`subprocess.Popen.returncode`: the exit code, or
-signal). Its first line is ``{"ready": pid}`` and its last ``{"usage": ...}``.

No orphans: the zygote dies with its parent (PDEATHSIG) and every child dies with the zygote.
When its stdin closes or it gets SIGTERM, the zygote ends its children (SIGTERM, SIGKILL after
``TERM_GRACE_S``), reports them, and exits. :class:`Zygote` is the parent's side.
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import importlib
import json
import os
import select
import signal
import sys
import threading
import time
import traceback
from collections import deque

from zflock.agent.lifecycle import die_with_parent, end_on_signals, exit_text, process_usage, signal_group

TERM_GRACE_S = 3.0
SPAWN_TIMEOUT_S = 60.0  # the first answer waits for the zygote's imports, on a loaded host
PR_SET_NAME = 15
FIELDS = ("module", "argv", "stdout", "stderr", "name")


class SpawnError(ValueError):
    """A spawn request the zygote cannot serve; the message is one line."""


class ZygoteError(RuntimeError):
    """The zygote refused a request or is gone; the message says why, in one line."""


# --------------------------------------------------------------------------------------
# The zygote process


def parse_request(line: bytes, entries: dict) -> dict:
    """The checked request of one line; raises SpawnError naming the bad field."""
    try:
        request = json.loads(line)
    except ValueError as exc:
        raise SpawnError(f"spawn request: not JSON: {exc}") from None
    if not isinstance(request, dict):
        raise SpawnError(f"spawn request: expected an object with {', '.join(FIELDS)}, got {line[:60]!r}")
    missing = [f for f in FIELDS if f not in request]
    if missing:
        raise SpawnError(f"spawn request: {missing[0]}: missing")
    argv = request["argv"]
    if not isinstance(argv, list) or not all(isinstance(a, str) for a in argv):
        raise SpawnError(f"spawn request: argv: expected a list of strings, got {argv!r}")
    for name in ("module", "stdout", "stderr", "name"):
        if not isinstance(request[name], str):
            raise SpawnError(f"spawn request: {name}: expected a string, got {request[name]!r}")
    if request["module"] not in entries:
        served = ", ".join(sorted(entries)) or "none"
        raise SpawnError(f"spawn request: module: {request['module']!r} is not served here (served: {served})")
    return request


def _open_log(request: dict, which: str) -> int:
    try:
        return os.open(request[which], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except OSError as exc:
        raise SpawnError(f"spawn request: {which}: cannot open {request[which]}: {exc.strerror}") from None


def _exit_code(value) -> int:
    """The process exit code of ``main``'s return value or SystemExit code, as Python's."""
    if value is None:
        return 0
    if isinstance(value, int):
        return value & 0xFF
    print(value, file=sys.stderr)
    return 1


def _run_child(request: dict, main, out_fd: int, err_fd: int, zygote_pid: int, inherited: tuple[int, ...]) -> None:
    """The forked child: detach, redirect, run ``main(argv)``, exit. Never returns."""
    code = 1
    try:
        os.setsid()
        # the signal dispositions of a fresh interpreter, so that the child ends as a
        # ``python -m MODULE`` would (e.g. killed by SIGTERM before main installs handlers)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        die_with_parent(zygote_pid)
        for fd in inherited:
            os.close(fd)
        null = os.open(os.devnull, os.O_RDONLY)
        for source, target in ((null, 0), (out_fd, 1), (err_fd, 2)):
            os.dup2(source, target)
            os.close(source)
        _set_name(request["name"])
        module = sys.modules[request["module"]]
        sys.argv = [getattr(module, "__file__", request["module"]), *request["argv"]]
        code = _exit_code(main(request["argv"]))
    except SystemExit as exc:
        code = _exit_code(exc.code)
    except BaseException:
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def _set_name(name: str) -> None:
    """Name the process as top and ps -o comm show it (Linux: 15 bytes)."""
    if name and sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
        except (OSError, AttributeError):
            pass


class _Server:
    """The zygote's state: its pipes, its live children, the SIGCHLD wake-up pipe."""

    def __init__(self, entries: dict, requests: int, replies: int):
        self.entries, self.requests, self.replies = entries, requests, replies
        self.live: set[int] = set()
        self.parent_gone = False
        self.wake_r, self.wake_w = os.pipe()
        for fd in (self.wake_r, self.wake_w):
            os.set_blocking(fd, False)
        signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that the wake-up fd is written
        signal.set_wakeup_fd(self.wake_w)

    def reply(self, message: dict) -> None:
        """Send ``message`` to the parent; once the parent is gone, nothing more is sent."""
        data = (json.dumps(message) + "\n").encode()
        try:
            while data and not self.parent_gone:
                data = data[os.write(self.replies, data):]
        except BrokenPipeError:
            self.parent_gone = True

    def spawn(self, line: bytes) -> None:
        try:
            request = parse_request(line, self.entries)
            out_fd = _open_log(request, "stdout")
            try:
                err_fd = _open_log(request, "stderr")
            except SpawnError:
                os.close(out_fd)
                raise
        except SpawnError as exc:
            self.reply({"error": str(exc)})
            return
        main = self.entries[request["module"]]
        zygote_pid = os.getpid()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _run_child(request, main, out_fd, err_fd, zygote_pid,
                       (self.requests, self.replies, self.wake_r, self.wake_w))
        os.close(out_fd)
        os.close(err_fd)
        self.live.add(pid)
        self.reply({"pid": pid})

    def reap(self) -> None:
        """Report every child that has ended (non-blocking)."""
        try:
            while os.read(self.wake_r, 512):
                pass
        except BlockingIOError:
            pass
        while self.live:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            self.live.discard(pid)
            self.reply({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    def serve(self) -> None:
        """Answer requests until the parent closes the request pipe."""
        buffer = b""
        self.reply({"ready": os.getpid()})
        while not self.parent_gone:
            readable, _, _ = select.select([self.requests, self.wake_r], [], [])
            if self.wake_r in readable:
                self.reap()
            if self.requests in readable:
                chunk = os.read(self.requests, 1 << 16)
                if not chunk:
                    return
                buffer += chunk
                *lines, buffer = buffer.split(b"\n")
                for line in lines:
                    if line.strip():
                        self.spawn(line)

    def end_children(self) -> None:
        """SIGTERM (and SIGCONT, for a stopped one) every live child, SIGKILL what is left
        after TERM_GRACE_S; report each end."""
        for sig in (signal.SIGTERM, signal.SIGCONT):
            for pid in self.live:
                _signal_child(pid, sig)
        deadline = time.monotonic() + TERM_GRACE_S
        while self.live and time.monotonic() < deadline:
            select.select([self.wake_r], [], [], max(0.0, deadline - time.monotonic()))
            self.reap()
        for pid in list(self.live):
            _signal_child(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
            self.live.discard(pid)
            self.reply({"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def _signal_child(pid: int, sig: int) -> None:
    """Signal the group of a live child of this process, and the child itself: one forked a
    moment ago may not lead its group yet (it calls setsid first), and a pid not reaped yet
    cannot belong to another process."""
    signal_group(pid, sig)
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def _return_free_memory() -> None:
    """Give the heap pages the imports freed back to the kernel (glibc's malloc_trim): every
    forked child would carry them in its resident memory. No-op without glibc."""
    gc.collect()
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        pass


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m zflock.agent.zygote", description=__doc__.split("\n\n")[0])
    parser.add_argument("modules", nargs="+", help="modules to import; requests may name those with a main(argv)")
    parser.add_argument("--parent-pid", type=int, default=None, help="exit (ending every child) when this process dies")
    args = parser.parse_args(argv)
    end_on_signals()
    die_with_parent(args.parent_pid)
    # before the entry modules import numpy: a BLAS thread pool would not survive a fork
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    entries = {}
    for name in args.modules:
        try:
            module = importlib.import_module(name)
        except Exception as exc:  # any import failure is this zygote's one error line
            print(f"zygote: {name}: cannot import: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        if callable(getattr(module, "main", None)):
            entries[name] = module.main
    _return_free_memory()
    # the pipes to the parent move off fds 0 and 1, which children and stray prints reuse
    requests, replies = os.dup(0), os.dup(1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    os.dup2(2, 1)
    server = _Server(entries, requests, replies)
    try:
        server.serve()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)  # bounded: end_children ends within TERM_GRACE_S
        server.end_children()
        server.reply({"usage": process_usage()})
    return 0


# --------------------------------------------------------------------------------------
# The parent's side


class Forked:
    """A child forked by a :class:`Zygote`, supervised as a :class:`subprocess.Popen` is:
    ``pid``, ``returncode`` (exit code, or -signal), ``poll()``, ``wait(timeout)``. It leads
    its own process group, so ``os.killpg(pid, sig)`` signals it."""

    def __init__(self, zygote: Zygote, pid: int, args: list[str]):
        self.pid, self.args, self.returncode = pid, args, None
        self._zygote = zygote

    def poll(self) -> int | None:
        if self.returncode is None:
            self.returncode = self._zygote._exit_code(self.pid, 0.0)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        import subprocess  # the parent's side only: every forked child inherits the zygote's imports

        if self.returncode is None:
            self.returncode = self._zygote._exit_code(self.pid, timeout)
            if self.returncode is None:
                raise subprocess.TimeoutExpired(self.args, timeout)
        return self.returncode


class Zygote:
    """Start ``python -m zflock.agent.zygote MODULES --parent-pid <this process>`` and fork children
    through it. ``popen`` is the zygote itself, ``log`` its stderr. A child whose end the
    zygote could not report (the zygote died) is killed here and counts as killed by SIGKILL.
    """

    def __init__(self, modules: list[str], log: str | os.PathLike, *, python: str = sys.executable):
        import subprocess

        with open(log, "wb") as err:
            self.popen = subprocess.Popen(
                [python, "-m", "zflock.agent.zygote", *modules, "--parent-pid", str(os.getpid())],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, start_new_session=True,
            )
        self.log = log
        self.usage: dict | None = None
        self._changed = threading.Condition()
        self._answers: deque[dict] = deque()
        self._exits: dict[int, int] = {}
        self._forked: set[int] = set()
        self._ended = False
        self._broken = ""  # why the replies stopped making sense, if they did
        os.set_blocking(self.popen.stdin.fileno(), False)  # requests are written with a deadline (_send)
        self._requesting = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="zygote replies", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        try:
            self._take_replies()
        finally:
            self._wind_up()

    def _take_replies(self) -> None:
        for line in self.popen.stdout:
            try:
                message = json.loads(line)
            except ValueError:
                message = None
            if not isinstance(message, dict):
                self._broken = f"zygote (pid {self.popen.pid}): not a reply of the protocol: {line[:60]!r}"
                return
            with self._changed:
                if "exit" in message:
                    self._exits[message["exit"]] = message["code"]
                elif "usage" in message:
                    self.usage = message["usage"]
                elif "pid" in message or "error" in message:
                    self._forked.update([message["pid"]] if "pid" in message else [])
                    self._answers.append(message)
                self._changed.notify_all()

    def _wind_up(self) -> None:
        """The replies ended (the zygote is gone, or broke the protocol: it is ended here):
        every child whose end it did not report is killed and counts as killed."""
        import subprocess

        if self._broken:
            signal_group(self.popen.pid, signal.SIGKILL)
        try:
            self.popen.wait(timeout=TERM_GRACE_S + 2.0)
        except subprocess.TimeoutExpired:
            signal_group(self.popen.pid, signal.SIGKILL)
            self.popen.wait()
        with self._changed:
            for pid in self._forked - self._exits.keys():
                signal_group(pid, signal.SIGKILL)  # already ending by PDEATHSIG, unless stopped
                self._exits[pid] = -signal.SIGKILL
            self._ended = True
            self._changed.notify_all()

    def _exit_code(self, pid: int, timeout: float | None) -> int | None:
        with self._changed:
            self._changed.wait_for(lambda: pid in self._exits, timeout)
            return self._exits.get(pid)

    def gone_text(self) -> str:
        """What ended the zygote, with the last line of its log (called once it has ended)."""
        if self._broken:
            return self._broken
        rc = self.popen.wait()
        try:
            lines = [ln for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            lines = []
        return f"zygote (pid {self.popen.pid}) {exit_text(rc)}" + (f": {lines[-1]}" if lines else "")

    def spawn(self, module: str, argv: list[str], stdout: str | os.PathLike, stderr: str | os.PathLike, name: str = "") -> Forked:
        """Fork ``python -m module argv`` with its output in ``stdout`` and ``stderr``;
        raises ZygoteError (one line) when the zygote refuses or is gone."""
        request = {"module": module, "argv": argv, "stdout": str(stdout), "stderr": str(stderr), "name": name}
        with self._requesting:
            try:
                self._send((json.dumps(request) + "\n").encode())
            except (BrokenPipeError, ValueError):
                self._reader.join(timeout=2 * TERM_GRACE_S + 2.0)
                if self._reader.is_alive():
                    raise ZygoteError(f"zygote (pid {self.popen.pid}): takes no request and does not end") from None
                raise ZygoteError(self.gone_text()) from None
            with self._changed:
                self._changed.wait_for(lambda: self._answers or self._ended, SPAWN_TIMEOUT_S)
                answer = self._answers.popleft() if self._answers else None
        if answer is None:
            if self._ended:
                raise ZygoteError(self.gone_text())
            raise ZygoteError(f"zygote (pid {self.popen.pid}): no answer within {SPAWN_TIMEOUT_S:g} s")
        if "error" in answer:
            raise ZygoteError(f"zygote (pid {self.popen.pid}): {answer['error']}")
        return Forked(self, answer["pid"], [module, *argv])

    def _send(self, data: bytes) -> None:
        """Write ``data`` on the request pipe within ``SPAWN_TIMEOUT_S`` (a zygote that reads
        no more must not hold the launcher forever); ZygoteError if it cannot."""
        fd = self.popen.stdin.fileno()
        deadline = time.monotonic() + SPAWN_TIMEOUT_S
        while data:
            _, writable, _ = select.select([], [fd], [], max(0.0, deadline - time.monotonic()))
            if not writable:
                raise ZygoteError(f"zygote (pid {self.popen.pid}): took no request within {SPAWN_TIMEOUT_S:g} s")
            try:
                data = data[os.write(fd, data):]
            except BlockingIOError:
                continue

    def close(self) -> None:
        """End the zygote (it ends the children it still has first) and wait for it."""
        import subprocess

        try:
            self.popen.stdin.close()
        except OSError:
            pass
        try:
            self.popen.wait(timeout=TERM_GRACE_S + 2.0)
        except subprocess.TimeoutExpired:
            signal_group(self.popen.pid, signal.SIGKILL)
            self.popen.wait()
        self._reader.join()
        self.popen.stdout.close()


if __name__ == "__main__":
    sys.exit(main())
