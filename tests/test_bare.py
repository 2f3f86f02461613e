"""The bare-Zenoh lockstep (tools/bare.py): its switches, the ablation's steps and their
aggregation over fixed runs, and real runs of the pattern (real processes, real Zenoh on
loopback) bare and with every switch on. No speed is asserted: only that every tick was
driven and answered, and that no process outlives a run."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest
from typer.testing import CliRunner

import zflock.tools.bench as bench
from tests.support import fixed_bench_runs, project_processes
from zflock.tools.bare import ABLATION, Stack, ablation_steps, run_bare
from zflock.tools.benchpage import bench_markdown
from zflock.tools.ceiling import CeilingError
from zflock.tools.cli import app
from zflock.tools.lattice import lattice_scenario


def test_every_switch_is_an_ablation_step_and_each_step_adds_one():
    assert sorted(ABLATION) == sorted(f.name for f in fields(Stack))
    steps = ablation_steps()
    assert steps[0] == ("bare", Stack())
    assert [label for label, _ in steps[1:]] == [f"+ {name}" for name in ABLATION]
    for (_, before), (_, after), name in zip(steps, steps[1:], ABLATION):
        assert after.names() == [*before.names(), name]
    assert steps[-1][1].names() == list(ABLATION)


def test_a_stack_is_read_from_its_names_and_refuses_what_cannot_be():
    stack = Stack.of(["envelope", "transport"])
    assert stack == Stack(envelope=True, transport=True)
    assert stack.args() == ("--with", "envelope", "--with", "transport")
    with pytest.raises(ValueError, match=r"unknown switch\(es\) \['fast'\]"):
        Stack.of(["fast"])
    with pytest.raises(ValueError, match="deadlines wake a transport channel from the heartbeat thread"):
        Stack(transport=True, deadlines=True)


def test_the_ablation_pairs_each_step_with_the_one_it_adds_to(monkeypatch):
    """bare 400, 500, 600, every step 250, ceiling 100, 200, 300, real 50, 60, 240 ticks/s."""
    fixed_bench_runs(monkeypatch)
    result = bench.run_bench((5,), repeat=3, ticks=5, realtime_ns=(), large_n=None, ablation_ns=(5,))
    ablation = result["ablation"]
    assert ablation["ns"] == [5] and ablation["switches"] == list(ABLATION)
    steps = {s["step"]: s for s in ablation["steps"]}
    assert list(steps) == ["bare", *(f"+ {name}" for name in ABLATION), "ceiling", "real"]
    assert steps["bare"]["against"] is None and steps["bare"]["by_n"]["5"]["over_bare"] == 1.0
    first = steps["+ runtime"]["by_n"]["5"]
    assert steps["+ runtime"]["against"] == "bare"
    assert first["ticks_per_s"] == 250.0
    np.testing.assert_allclose(first["over_against_per_repeat"], [250 / 400, 250 / 500, 250 / 600])
    assert first["over_bare"] == pytest.approx(0.5) and first["over_against"] == pytest.approx(0.5)
    assert steps["+ envelope"]["against"] == "+ runtime"
    assert steps["+ transport"]["by_n"]["5"]["over_against"] == 1.0
    assert steps["+ deadlines"]["against"] == "+ heartbeats"
    assert steps["ceiling"]["against"] == "+ zygote"
    np.testing.assert_allclose(steps["ceiling"]["by_n"]["5"]["over_against_per_repeat"], [0.4, 0.8, 1.2])
    assert steps["real"]["against"] == "+ deadlines"
    assert steps["real"]["by_n"]["5"]["over_against"] == pytest.approx(0.24)  # 50, 60, 240 over 250
    assert steps["real"]["by_n"]["5"]["over_bare"] == pytest.approx(0.125)
    page = bench_markdown(result)
    assert "## Ablation: from bare Zenoh to a real run" in page
    assert "| step | against | N = 5 |" in page
    assert "| + runtime | bare | 250 (x0.50, x0.50) |" in page
    assert "| + envelope | + runtime | 250 (x0.50, x1.00) |" in page
    assert "| ceiling | + zygote | 200 (x0.40, x0.80) |" in page
    assert "| real | + deadlines | 60 (x0.12, x0.24) |" in page


def test_an_ablation_outside_the_bench_s_n_is_refused_before_the_bench(monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("the bench ran")

    monkeypatch.setattr(bench, "run_bench", never)
    done = CliRunner().invoke(app, ["bench", "--n", "5", "--ablation", "20"])
    assert done.exit_code == 2
    assert done.output.strip() == "error: --ablation: every N must be one of --n (5)"


@pytest.mark.processes
def test_an_ablation_outside_the_bench_s_n_is_refused_by_the_command():
    done = subprocess.run([sys.executable, "-m", "zflock.tools.cli", "bench", "--quick", "--ablation", "7"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == "error: --ablation: every N must be one of --n (5)"


@pytest.mark.processes
@pytest.mark.parametrize("stack", [Stack(), Stack.of(list(ABLATION))], ids=["bare", "every switch"])
def test_the_bare_pattern_drives_and_answers_every_tick(stack, tmp_path):
    scenario, text = lattice_scenario(5, ticks=25)
    source = tmp_path / "lattice.toml"
    source.write_text(text)
    r = run_bare(scenario, str(source), tmp_path / "run", stack)
    assert project_processes() == []
    assert r["stack"] == stack.names()
    assert r["ticks"] == 25 and r["ticks_per_s"] > 0 and r["loop_wall_s"] > 0
    assert r["ticks_per_s"] == pytest.approx(25 / r["loop_wall_s"])
    assert sorted(a["agent"] for a in r["agents"]) == [1, 2, 3, 4, 5]
    assert all(a["ticks"] == 25 for a in r["agents"])
    logs = tmp_path / "run" / "logs"
    assert (logs / "zygote.log").exists() == stack.zygote


@pytest.mark.processes
def test_a_failing_bare_run_ends_every_process(tmp_path):
    scenario, _ = lattice_scenario(5, ticks=10)
    with pytest.raises(CeilingError, match="world"):
        run_bare(scenario, str(tmp_path / "missing.toml"), tmp_path / "run", Stack(zygote=True))
    assert project_processes() == []


@pytest.mark.processes
def test_a_stuck_bare_run_is_ended_within_its_bound(tmp_path, monkeypatch):
    """The bare pattern waits with no deadline: a world that uses no CPU (here: stopped) for
    SILENCE_TIMEOUT_S fails the run, and every process ends."""
    import os
    import signal
    import threading
    import time

    import zflock.tools.ceiling as ceiling
    from tests.support import pid_of

    monkeypatch.setattr(ceiling, "SILENCE_TIMEOUT_S", 1.0)
    scenario, text = lattice_scenario(5, ticks=1_000_000)
    source = tmp_path / "lattice.toml"
    source.write_text(text)

    def stop_the_world():
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                os.kill(pid_of("world"), signal.SIGSTOP)
                return
            except AssertionError:  # not started yet
                time.sleep(0.01)

    stopper = threading.Thread(target=stop_the_world)
    stopper.start()
    try:
        with pytest.raises(CeilingError, match=r"world \(pid \d+\) used no CPU for 1 s: the run is stuck"):
            run_bare(scenario, str(source), tmp_path / "run", Stack())
    finally:
        stopper.join()
    assert project_processes() == []
