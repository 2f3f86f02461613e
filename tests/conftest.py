"""Shared fixtures. The session ends by proving that no process of the project is left, and a
test that starts a process or opens a Zenoh session must say so with the ``processes``
marker (so that ``pytest -m "not processes"`` is the core it claims to be)."""

from __future__ import annotations

import multiprocessing.util
import os
import signal
import subprocess
import sys
import threading

import pytest
import zenoh

from tests.support import project_processes
from zflock.world.scenario import Scenario
from zflock.world.scenario_file import load_scenario

REFUSED_ON_THREADS = pytest.StashKey[list]()


def pytest_configure(config):
    """Ctrl-C reaches the processes the tests start, as from a terminal: a shell that starts
    the suite in the background (``cmd &``) ignores SIGINT, every child would inherit that, and
    the tests that end a process with SIGINT would wait for it in vain."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def project_program(args) -> bool:
    """Whether Popen ``args`` start a process of the project: a Python interpreter or the
    zflock command (a shell string by its first word). Helper tools a library calls on the
    way (fc-list for matplotlib's font cache, uname, git) are not."""
    argv = [args] if isinstance(args, (str, bytes, os.PathLike)) else list(args)
    first = os.fsdecode(argv[0]).split()[0] if argv and os.fsdecode(argv[0]).strip() else ""
    return first == sys.executable or os.path.basename(first).startswith("python") or os.path.basename(first) == "zflock"


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Around a test without the ``processes`` marker (its fixtures' set-up and teardown
    included, whatever their scope), fail every way the tests start a process of the project
    (a Python or zflock subprocess, a fork, multiprocessing's spawn) or open a Zenoh session.
    pytest.fail is no Exception, so ``except Exception`` in the code under test cannot
    swallow it; an attempt on another thread, whose failure would die with that thread, is
    kept for the test's teardown (:func:`no_refused_attempt_on_a_thread`)."""
    if item.get_closest_marker("processes") is not None:
        yield
        return
    on_threads = item.stash.setdefault(REFUSED_ON_THREADS, [])

    def refuse(what: str) -> None:
        if threading.current_thread() is not threading.main_thread():
            on_threads.append(what)
        pytest.fail(f"{item.nodeid} {what}: mark it with @pytest.mark.processes", pytrace=False)

    def refused(what: str):
        return lambda *args, **kwargs: refuse(what)

    popen_init = subprocess.Popen.__init__

    def popen(self, args, *more, **kwargs):
        if project_program(args):
            refuse(f"starts a process ({os.fsdecode(args if isinstance(args, (str, bytes)) else args[0])})")
        popen_init(self, args, *more, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(subprocess.Popen, "__init__", popen)
        mp.setattr(os, "fork", refused("forks a process"))
        mp.setattr(multiprocessing.util, "spawnv_passfds", refused("spawns a process (multiprocessing)"))
        mp.setattr(zenoh, "open", refused("opens a Zenoh session"))
        yield


@pytest.fixture(autouse=True)
def no_refused_attempt_on_a_thread(request):
    yield
    refused = request.node.stash.get(REFUSED_ON_THREADS, [])
    assert not refused, f"{request.node.nodeid} {refused[0]} on a thread without the 'processes' marker"


@pytest.fixture(scope="session", autouse=True)
def no_orphans():
    yield
    left = project_processes()
    assert not left, f"processes left behind: {left}"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper-flocking")
