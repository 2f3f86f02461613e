"""Shared fixtures. The session ends by proving that no process of the project is left."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from world.scenario import Scenario, _replace, load_scenario


def project_processes() -> list[str]:
    """Command lines of live agent/world processes started by this test session."""
    me = str(os.getpid())
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            args = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args if a]
        if "--parent-pid" in words and words[words.index("--parent-pid") + 1 :][:1] == [me]:
            found.append(f"{entry.name}: {' '.join(words)}")
    return found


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
