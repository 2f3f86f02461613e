"""The realtime clock with real processes: convergence, config over Zenoh, the watchdog."""

import json
import os
import select
import signal
import subprocess
import time
from dataclasses import replace

import numpy as np
import pytest

from zflock.agent.body import parse_line
from tests.support import ZFLOCK, project_processes, shortened
from tests.deploy_procs import end_all, log_tail, spawn
from zflock.tools.launcher import free_port
from zflock.tools.report import load_run, write_report
from zflock.world.scenario_file import scenario_to_toml


@pytest.mark.processes
def test_realtime_paper_run_converges_and_records_timing(paper, tmp_path):
    source = tmp_path / "paper5.toml"
    source.write_text(scenario_to_toml(shortened(paper, 5.0)))  # clock = lockstep in the file
    out = tmp_path / "run"
    proc = subprocess.run([ZFLOCK, "run", str(source), "--clock", "realtime", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + log_tail(out / "logs")
    m = json.loads((out / "metrics.json").read_text())
    assert m["clock"] == "realtime" and m["status"] == "ok"
    series = np.load(out / "series.npz")
    errors = np.abs(series["distance_errors"]).max(axis=1)
    assert errors[-1] < 0.3 * errors[0], f"no convergence: {errors[0]:.4f} m -> {errors[-1]:.4f} m"
    rt = m["realtime"]
    assert (rt["control_hz"], rt["world_hz"], rt["watchdog_s"]) == (30.0, 100.0, 0.1)
    assert rt["world"]["steps"] == m["ticks"] == 501
    timing = np.load(out / "realtime.npz")
    for i in range(1, 6):
        a = rt["agents"][str(i)]
        assert a["steps"] > 0 and a["stepped"] > 0 and a["report"]["steps"] == a["steps"]
        assert a["neighbour_age_s"]["max"] is not None and a["command_age_s"]["max"] is not None
        for key in ("step_cpu_us", "process_cpu_per_step_us", "max_rss_mb", "missed_deadlines"):
            assert a["report"][key] >= 0
        ages, ticks = timing[f"agent{i}_neighbour_age_s"], timing[f"agent{i}_sensing_tick"]
        assert ages.shape == (a["steps"], len(paper.neighbours(i - 1))) and (ticks >= 0).sum() == a["stepped"]
    cfg = json.loads((out / "agents" / "agent_1.json").read_text())
    assert cfg["dt"] == 1 / 30  # the realtime agent's own control period
    report = write_report(load_run(out))
    assert out / "realtime.png" in report.written


@pytest.mark.processes
def test_measurements_at_the_control_rate_arrive_every_fifth_world_tick(paper, tmp_path):
    """``realtime.sense_hz = 20`` with the world at 100 Hz: each agent is sent its
    measurement on world ticks 0, 5, 10, ... only, and steps on those."""
    rates = replace(paper.realtime, control_hz=20.0, sense_hz=20.0)
    source = tmp_path / "sensed.toml"
    source.write_text(scenario_to_toml(shortened(paper, 3.0, clock="realtime", realtime=rates)))
    out = tmp_path / "run"
    proc = subprocess.run([ZFLOCK, "run", str(source), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr + log_tail(out / "logs")
    rt = json.loads((out / "metrics.json").read_text())["realtime"]
    assert (rt["world_hz"], rt["sense_hz"], rt["control_hz"]) == (100.0, 20.0, 20.0)
    timing = np.load(out / "realtime.npz")
    for i in range(1, paper.n + 1):
        used = timing[f"agent{i}_sensing_tick"]
        used = used[used >= 0]
        assert used.size > 20 and np.all(used % 5 == 0), used[used % 5 != 0][:5]


@pytest.mark.processes
def test_agents_fetch_their_config_and_the_watchdog_stops_a_robot_while_the_world_is_frozen(paper, tmp_path):
    source = tmp_path / "s.toml"
    source.write_text(scenario_to_toml(shortened(paper, 5.0)))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs, out = tmp_path / "logs", tmp_path / "run"
    master, slave = os.openpty()
    robot = os.ttyname(slave)
    procs = []
    try:
        world = spawn(["-m", "zflock.world", "--scenario", str(source), "--clock", "realtime", "--out", str(out),
                       "--run-id", "rwatch", "--listen", endpoint], logs, "world")
        procs.append(world)
        for i in range(1, 6):
            body = ["--body", "diffdrive", "--serial", robot] if i == 1 else []
            procs.append(spawn(["-m", "zflock.agent", "--id", str(i), "--connect", endpoint,
                                "--listen", "tcp/127.0.0.1:0", *body], logs, f"agent_{i}"))
        lines = _Lines(master)

        def next_line(what):
            line = lines.next(30.0)
            assert line is not None, f"no {what} from the robot's driver: {log_tail(logs)}"
            return line

        while next_line("wheel speeds")[1] in (None, (0.0, 0.0)):
            pass  # until the robot drives
        os.kill(world.pid, signal.SIGSTOP)
        try:
            while next_line("stop")[1] is not None:
                pass  # the last commands before the measurements went stale
        finally:
            os.kill(world.pid, signal.SIGCONT)
        assert next_line("resumed wheel speeds")[1] is not None
        assert world.wait(60) == 0, log_tail(logs)
        assert [p.wait(30) for p in procs[1:]] == [0] * 5, log_tail(logs)
    finally:
        end_all(procs)
        os.close(slave)
        os.close(master)
    m = json.loads((out / "metrics.json").read_text())
    robot_agent = m["realtime"]["agents"]["1"]
    assert robot_agent["halts"] >= 1
    assert m["realtime"]["world"]["missed_deadlines"] >= 1  # frozen: it was late, and caught up
    summary = json.loads((logs / "agent_1.out").read_text())
    assert summary["stop"] == "end of run" and summary["keys_received"] == sorted(
        ["zflock/rwatch/sense/1"] + [f"zflock/rwatch/est/{j}" for j in range(2, 6)]
    )
    # a robot's agent process holds no numpy (most of its memory else): none of the five
    # ever imported it, the one driving a serial body included
    summaries = [json.loads((logs / f"agent_{i}.out").read_text()) for i in range(1, 6)]
    assert [s["usage"]["numpy_loaded"] for s in summaries] == [False] * 5
    assert project_processes() == []


class _Lines:
    """Protocol lines the driver writes to the robot's end of the pty."""

    def __init__(self, fd: int):
        self.fd, self.buffer = fd, b""

    def next(self, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self.buffer:
            ready, _, _ = select.select([self.fd], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                return None
            self.buffer += os.read(self.fd, 4096)
        line, self.buffer = self.buffer.split(b"\n", 1)
        return parse_line(line + b"\n")


@pytest.mark.processes
def test_target_interception_runs_under_the_realtime_clock(tmp_path):
    from zflock.tools.launcher import launch_run
    from zflock.world.scenario_file import load_scenario

    scenario = shortened(load_scenario("paper-target"), 4.0).with_clock("realtime")
    source = tmp_path / "target.toml"
    source.write_text(scenario_to_toml(scenario))
    result = launch_run(scenario, str(source), tmp_path / "run")
    assert result.ok, result.failure + log_tail(tmp_path / "run" / "logs")
    assert result.metrics["rejected_messages"]["total"] == {}  # two observers on every message
    errors = np.abs(np.load(tmp_path / "run" / "series.npz")["distance_errors"]).max(axis=1)
    assert errors[-1] < 0.3 * errors[0], f"no convergence: {errors[0]:.4f} m -> {errors[-1]:.4f} m"


def test_overruns_while_the_last_measurement_is_held_count_after_the_end():
    from zflock.agent.realtime import split_overruns

    overruns = [(40, 1), (295, 2), (300, 3), (300, 1)]  # (tick held, slots skipped)
    assert split_overruns(overruns, 300) == (3, 4)
    assert split_overruns(overruns, None) == (7, 0)  # a run that did not end: all count
    assert split_overruns([], 300) == (0, 0)


def test_the_world_repeats_stop_steadily_to_an_agent_whose_report_is_missing():
    """The agent whose REPORT was lost leaves once STOP_QUIET_S passes without a STOP, so
    the world's STOP must not back off past that quiet: over 0.6 s it is repeated every
    STOP_REPEAT_S (a doubling interval would have sent 6), and not to an agent heard from."""
    import threading
    from types import SimpleNamespace

    from zflock.agent.readiness import STOP_QUIET_S, STOP_REPEAT_S
    from zflock.world.realtime import _collect_reports

    box = SimpleNamespace(changed=threading.Condition(), reports={1: {}}, alive={1, 2})
    sent = []
    started = time.monotonic()
    _collect_reports(box, [1, 2], lambda i: sent.append((i, time.monotonic())), timeout_s=0.6)
    assert time.monotonic() - started >= 0.6
    assert {i for i, _ in sent} == {2}
    assert len(sent) >= 0.5 * 0.6 / STOP_REPEAT_S  # half the steady count: slack for a loaded machine
    assert STOP_QUIET_S >= 10 * STOP_REPEAT_S


@pytest.mark.processes
def test_realtime_agents_filter_their_commands_with_the_barrier(paper, tmp_path):
    """The realtime loop runs the same step, filter included: recorded changes, no collision."""
    from zflock.tools.launcher import launch_run
    from zflock.world.scenario_file import parse_scenario

    source = tmp_path / "safe.toml"
    text = scenario_to_toml(shortened(paper, 4.0).with_seed(9).with_clock("realtime"))
    scenario = parse_scenario(text + "\n[safety]\nrobot_radius = 0.03\nsensing_radius = 0.3\nprojection = 0.002\n"
                                     "gain = 20.0\n", str(source))
    source.write_text(scenario_to_toml(scenario))
    result = launch_run(scenario, str(source), tmp_path / "run")
    assert result.ok, result.failure + log_tail(tmp_path / "run" / "logs")
    safety = result.metrics["safety"]
    assert safety["filter_changed_agent_ticks"] > 0
    # held commands and older measurements widen the O(dt) margin (docs/safety.md): 3 mm
    assert safety["min_pairwise_distance_m"] > 0.06 - 3e-3, safety
