"""Short real run folders for the tests (the paper's flocking, cut short)."""

from __future__ import annotations

from pathlib import Path

from tools.reference import run_reference
from world.scenario import _replace, load_scenario, scenario_to_toml


def short_scenario(duration: float = 3.0, seed: int = 5):
    """paper-flocking, ``duration`` s long, with seed ``seed``."""
    return _replace(load_scenario("paper-flocking"), duration=duration, name="paper-flocking-short").with_seed(seed)


def short_reference_run(folder: Path, duration: float = 3.0, seed: int = 5) -> Path:
    """Write a reference run folder of the short scenario into ``folder``."""
    run_reference(short_scenario(duration, seed), folder)
    return folder


def short_scenario_file(path: Path, duration: float = 1.5, seed: int = 5) -> Path:
    """The short scenario as a TOML file (what ``zflock run`` loads)."""
    path.write_text(scenario_to_toml(short_scenario(duration, seed)))
    return path
