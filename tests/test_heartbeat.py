"""Liveness in lockstep: the heartbeat thread, then failures injected on real processes (the
judgement itself is tested with agent/liveness.py, in test_liveness.py)."""

from __future__ import annotations

import io
import json
import os
import re
import signal
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from zflock.agent.heartbeat import WAKE_SEEN_S, Heartbeat, running_here
from zflock.agent.inbox import TickInputs, without_lost
from tests.support import EXACT, pid_of, project_processes, run_in_memory, shortened
from zflock.tools.launcher import launch_run
from zflock.tools.reference import run_reference
from zflock.world.scenario import LivenessPolicy
from zflock.world.scenario_file import scenario_to_toml


@pytest.mark.processes
def test_running_here_tells_a_stopped_process_from_a_running_one():
    import subprocess
    import sys

    assert running_here(os.getpid()) and not running_here(None)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert running_here(child.pid)
        os.kill(child.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 10
        while running_here(child.pid):
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        child.kill()
        child.wait()
    assert not running_here(child.pid)


def test_the_heartbeat_thread_beats_until_stopped():
    beats = []
    heartbeat = Heartbeat(lambda: beats.append(time.monotonic()), period_s=0.005)
    before = set(threading.enumerate())
    with heartbeat:
        (thread,) = set(threading.enumerate()) - before  # its own thread
        deadline = time.monotonic() + 10
        while len(beats) < 5:
            assert time.monotonic() < deadline
            time.sleep(0.005)
    assert not thread.is_alive()  # stopped means joined: no beat can follow


def test_the_heartbeat_beats_only_when_quiet_and_seldom_at_rest():
    now = [10.0]
    beats = []
    heartbeat = Heartbeat(lambda: beats.append(now[0]), period_s=0.02, resting_s=0.2, clock=lambda: now[0])
    send = heartbeat.counting(lambda payload: None)
    assert heartbeat.tend() == pytest.approx(0.02) and beats == [10.0]  # nothing sent yet: beat
    now[0] = 10.015
    send(b"data")  # a receiver takes data as a beat
    now[0] = 10.03
    assert heartbeat.tend() == pytest.approx(0.005) and beats == [10.0]
    now[0] = 10.036
    assert heartbeat.tend() == pytest.approx(0.02) and beats == [10.0, 10.036]
    heartbeat.rest()
    now[0] = 10.2
    assert heartbeat.tend() == pytest.approx(0.036) and len(beats) == 2  # quiet 0.164 s of 0.2 s
    now[0] = 10.24
    assert heartbeat.tend() == pytest.approx(WAKE_SEEN_S) and beats[-1] == 10.24  # a wake is seen in time
    heartbeat.wake()
    now[0] = 10.261
    heartbeat.tend()
    assert beats[-1] == 10.261


def test_a_busy_agent_is_not_frozen(monkeypatch):
    """An agent whose loop is busy for twice the freeze deadline (its heartbeat thread
    still runs) is not lost: the run ends normally under the strict policy."""
    import zflock.agent.process as agent_process
    from zflock.agent.seam import MemoryBus
    from zflock.tools.lattice import lattice_scenario
    import zflock.world.process as world_process

    scenario, _ = lattice_scenario(5, ticks=40)
    scenario = scenario.with_changes(liveness=LivenessPolicy("abort", 0.3))
    real_create = agent_process.create_agent_step
    busy = []

    def create_slow_step(cfg):
        real_step = real_create(cfg)

        def slow_step(state, sensing, *args, **kwargs):
            if cfg.agent_id == 2 and sensing.tick == 20:
                end = time.monotonic() + 0.6
                while time.monotonic() < end:  # holds the CPU (and the GIL, in turns)
                    pass
                busy.append(sensing.tick)
            return real_step(state, sensing, *args, **kwargs)

        return slow_step

    monkeypatch.setattr(agent_process, "create_agent_step", create_slow_step)
    # every agent is this very process: judge by heartbeats alone
    monkeypatch.setattr(world_process, "running_here", lambda pid: False)
    metrics, _, errors = run_in_memory(scenario, "rbusy", MemoryBus())
    assert busy == [20] and not errors
    assert metrics["status"] == "ok" and metrics["lost_agents"] == []


def test_a_lost_neighbour_leaves_every_sum_from_the_tick_after_its_loss():
    use = TickInputs(10, (10, 10, 10), np.zeros(3, dtype=int), None, False)
    assert without_lost(use, (1, 2, 3), {2: 10}, 10) is use  # its estimate of tick L still counts
    after = without_lost(use, (1, 2, 3), {2: 10}, 11)
    assert after.estimates == (10, None, 10)
    np.testing.assert_array_equal(after.observed, [True, False, True])
    np.testing.assert_array_equal(after.present, [True, False, True])
    np.testing.assert_array_equal(after.ages, [0, -1, 0])


# --- real processes ------------------------------------------------------------------


def _signal_agent(i: int, sig: int) -> float:
    """Send ``sig`` to agent i of the running launch; returns the Unix time just before."""
    victim = pid_of(f"agent {i}")
    at = time.time()
    os.kill(victim, sig)
    return at


def _launch(scenario, tmp_path, on_status):
    source = tmp_path / "s.toml"
    source.write_text(scenario_to_toml(scenario))
    result = launch_run(scenario, str(source), tmp_path / "run", on_status=on_status)
    return result, json.loads((tmp_path / "run" / "metrics.json").read_text())


def _summaries(run_dir, agents):
    return {i: json.loads((run_dir / "logs" / f"agent_{i}.out").read_text()) for i in agents}


@pytest.mark.processes
def test_continue_without_a_killed_and_a_frozen_agent(paper, tmp_path):
    """kill -9 of agent 3, later SIGSTOP of agent 5: the run completes without them, every
    process agrees on the tick each is absent from, and the series equals the in-process
    reference replaying the same losses."""
    scenario = shortened(paper, 20.0, liveness=LivenessPolicy("continue"))
    sent = {}

    def on_status(status):
        if status["tick"] > 50 and 3 not in sent:
            sent[3] = _signal_agent(3, signal.SIGKILL)
        elif 3 in status.get("lost_agents", ()) and 5 not in sent:
            sent[5] = _signal_agent(5, signal.SIGSTOP)

    result, m = _launch(scenario, tmp_path, on_status)
    assert sent.keys() == {3, 5}, "the run ended before both failures were injected"
    assert result.ok, result.failure
    assert m["status"] == "ok" and m["ticks"] == scenario.ticks
    lost = {loss["agent"]: loss for loss in m["lost_agents"]}
    assert lost.keys() == {3, 5}
    assert lost[3]["event"] == "crashed" and lost[3]["token_s"] is not None
    assert lost[5]["event"] == "frozen" and lost[5]["silent_s"] >= 0.4
    ticks = {i: loss["tick"] for i, loss in lost.items()}
    assert 50 < ticks[3] < ticks[5]
    print(f"world found agent 3 crashed {1e3 * (lost[3]['wall'] - sent[3]):.0f} ms after kill -9 "
          f"and agent 5 frozen {lost[5]['wall'] - sent[5]:.2f} s after SIGSTOP")

    run_dir = tmp_path / "run"
    for i, summary in _summaries(run_dir, (1, 2, 4)).items():
        heard = {h["agent"]: h for h in summary["lost"]}
        assert {j: h["absent_from_tick"] for j, h in heard.items()} == ticks
        # well inside the old 1 s grace and the Zenoh lease of ~8 s (README: measured)
        assert heard[3]["heard_unix_s"] - sent[3] < 1.0
        assert 0.35 <= heard[5]["heard_unix_s"] - sent[5] < 1.5
        log = (run_dir / "logs" / f"agent_{i}.log").read_text()
        for j in (3, 5):
            said = f"neighbour {j} lost" in log
            assert said == (j - 1 in paper.neighbours(i - 1)), (i, j, log)
    series = np.load(run_dir / "series.npz")
    for i, tick in ticks.items():
        assert np.all(series["inputs"][tick:, i - 1] == 0.0) and np.any(series["inputs"][tick - 1, i - 1] != 0.0)
    run_reference(scenario, tmp_path / "ref", lost=ticks)
    ref = np.load(tmp_path / "ref" / "series.npz")
    for key in EXACT:
        assert np.array_equal(series[key], ref[key]), f"{key} differs"
    assert project_processes() == []


@pytest.mark.processes
def test_a_frozen_agent_aborts_the_run_by_name(paper, tmp_path):
    scenario = shortened(paper, 30.0)
    assert scenario.liveness.on_agent_loss == "abort"
    sent = {}

    def on_status(status):
        if status["tick"] > 50 and not sent:
            sent[3] = _signal_agent(3, signal.SIGSTOP)

    result, m = _launch(scenario, tmp_path, on_status)
    assert sent, "the run ended before the test could stop an agent"
    assert not result.ok
    assert re.search(r"agent 3 frozen \(silent 4\d\d ms\): lost at tick \d+", result.failure), result.failure
    assert m["status"] == "failed" and "agent 3 frozen" in m["failure"]
    (loss,) = m["lost_agents"]
    assert loss["agent"] == 3 and loss["event"] == "frozen"
    assert 0.35 <= loss["wall"] - sent[3] < 1.5
    assert project_processes() == []


@pytest.mark.processes
def test_a_killed_world_is_noticed_by_its_agents_and_the_log_keeps_all_but_the_last_second(paper, tmp_path):
    scenario = shortened(paper, 300.0)
    marks = {}

    def on_status(status):
        now = time.monotonic()
        if "first" not in marks:
            marks["first"] = (now, status["tick"])
        elif now - marks["first"][0] > 1.2 and "kill" not in marks:
            world = next(p for p in project_processes() if " -m zflock.world " in p)
            os.kill(int(world.split(":")[0]), signal.SIGKILL)
            marks["kill"] = now

    result, m = _launch(scenario, tmp_path, on_status)
    assert "kill" in marks, "the run ended before the test could kill the world"
    assert not result.ok and result.failure.startswith("world (pid") and "killed by SIGKILL" in result.failure
    assert m["status"] == "failed"
    agents = [p for p in m["processes"] if p["role"].startswith("agent ")]
    assert len(agents) == scenario.n
    for p in agents:  # each noticed by itself, stopped its robot and ended
        assert p["exit_code"] == 1, p
        assert "the world is lost at tick" in p["last_error"] and "commanded (v, w) = (0, 0)" in p["last_error"]
    print("agents found the world crashed after", [p["last_error"].split("(silent ")[-1].split(",")[0]
                                                   for p in agents], "of silence")
    assert project_processes() == []
    # every tick recorded more than a second before the kill is in the raw log
    with open(tmp_path / "run" / "log.msgpack", "rb") as f:
        ticks = [r["tick"] for r in msgpack.Unpacker(f)]
    assert ticks == list(range(len(ticks))) and len(ticks) > marks["first"][1]


@pytest.mark.processes
def test_a_killed_launcher_leaves_the_log_flushed(tmp_path):
    """kill -9 of ``zflock run``: its children end (PDEATHSIG) and the world closes the log."""
    import subprocess

    from tests.support import SHORT, ZFLOCK, children_of

    long_run = tmp_path / "long.toml"
    long_run.write_text(SHORT.read_text().replace("duration = 2.0", "duration = 600.0"))
    log = tmp_path / "run" / "log.msgpack"
    proc = subprocess.Popen([ZFLOCK, "run", str(long_run), "--out", str(tmp_path / "run")],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not log.exists() or log.stat().st_size == 0:
            assert time.monotonic() < deadline, "the run never started ticking"
            assert proc.poll() is None
            time.sleep(0.05)
        kids = children_of(proc.pid)
        proc.kill()
        proc.wait()
        while survivors := [k for k in kids if os.path.exists(f"/proc/{k}") and _not_zombie(k)]:
            assert time.monotonic() < deadline + 30, f"children outlived the launcher: {_described(survivors, tmp_path)}"
            time.sleep(0.05)
        size_after_exit = log.stat().st_size
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with open(log, "rb") as f:
        data = f.read()
    records = list(msgpack.Unpacker(io.BytesIO(data)))
    assert [r["tick"] for r in records] == list(range(len(records)))
    # the world closed the file on its way out: it ends on a whole record, nothing pending
    assert sum(len(msgpack.packb(r)) for r in records) == len(data) == size_after_exit


def _described(pids: list[int], folder) -> str:
    """Each pid's role, state, where its threads wait, and the tail of its log (for a failure)."""
    from tests.deploy_procs import log_tail
    from tests.support import role_of

    lines = []
    for pid in pids:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
            waits = sorted({Path(t, "wchan").read_text() for t in Path(f"/proc/{pid}/task").iterdir()})
        except OSError:
            state, waits = "gone", []
        lines.append(f"pid {pid} ({role_of(pid)}), state {state}, threads waiting in {waits}")
    return "; ".join(lines) + "\n" + log_tail(folder / "run" / "logs")


def _not_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_the_alarm_ends_a_blocked_receive_at_its_deadline_on_an_interrupt_or_a_pending_input():
    from zflock.agent.seam import MemoryBus, MemoryTransport

    bus = MemoryBus()
    transport = MemoryTransport(bus)
    channel = transport.channel("k")
    send = transport.publisher("k")
    with Heartbeat(lambda: None, period_s=0.01) as heartbeat:
        alarm = heartbeat.alarm
        send(b"queued")
        assert alarm.receive(channel, 5.0) == ("k", b"queued")
        started = time.monotonic()
        assert alarm.receive(channel, 0.05) is None  # nothing came: the deadline woke it
        assert time.monotonic() - started >= 0.05
        assert alarm.receive(channel, 0.0) is None  # no wait: a look
        assert alarm.receive(channel, 60.0, pending=lambda: True) is None  # a rare input waits: no block
        threading.Timer(0.05, alarm.interrupt).start()
        started = time.monotonic()
        assert alarm.receive(channel, 60.0) is None  # interrupted long before its deadline
        assert time.monotonic() - started < 60.0


def test_an_alarm_earlier_than_the_threads_next_look_cuts_its_sleep_short():
    from zflock.agent.heartbeat import Alarm
    from zflock.agent.seam import MemoryChannel

    alarm, channel, stop = Alarm(), MemoryChannel(), threading.Event()

    def keeper():  # a thread that would otherwise look again only in 60 s
        while not stop.is_set():
            alarm.sleep(60.0)

    thread = threading.Thread(target=keeper)
    thread.start()
    try:
        # armed before the keeper plans its sleep (it sees the deadline), then while it sleeps
        # (the deadline pokes it): either way woken at 0.05 s, not after 60
        assert alarm.receive(channel, 0.05) is None
        time.sleep(0.2)
        assert alarm.receive(channel, 0.05) is None
    finally:
        stop.set()
        alarm.stop()
        thread.join()
