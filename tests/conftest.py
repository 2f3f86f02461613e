"""Shared fixtures. The session ends by proving that no process of the project is left."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from world.scenario import Scenario, _replace, load_scenario


def project_processes(parent: int | None = None) -> list[str]:
    """``"pid: command line"`` of live processes started with ``--parent-pid parent``
    (default: this test session), i.e. the children of a launcher that is still counted."""
    wanted = [str(os.getpid() if parent is None else parent)]
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args if a]
        if "--parent-pid" in words and words[words.index("--parent-pid") + 1 :][:1] == wanted:
            found.append(f"{entry.name}: {' '.join(words)}")
    return found


def children_of(parent: int) -> list[int]:
    """Pids of the live processes a launcher with pid ``parent`` started."""
    return [int(line.split(":", 1)[0]) for line in project_processes(parent)]


@pytest.fixture(scope="session", autouse=True)
def no_orphans():
    yield
    left = project_processes()
    assert not left, f"processes left behind: {left}"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load_scenario("paper-flocking")


def shortened(scenario: Scenario, duration: float, **changes) -> Scenario:
    return _replace(scenario, duration=duration, **changes)
