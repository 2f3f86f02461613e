"""Crashed, frozen and back: the one judge of both clocks (agent/liveness.py), then real
processes of realtime runs (lockstep ones are in test_heartbeat.py).

The integration tests kill -9 / SIGSTOP real agent and world processes of a ``zflock run
--clock realtime`` and print the detection latencies they measure (kill to detection, both
on this host's wall clock).
"""

import json
import math
import os
import re
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from zflock.agent.liveness import SLOW_FACTOR, PeerWatch
from zflock.agent.step import agent_step, initial_state, rejoined_state
from zflock.agent.wire import Sensing
from tests.support import pid_of, project_processes, shortened, tcp_sockets
from tests.deploy_procs import end_all, log_tail, spawn
from zflock.tools.cli_runs import console, liveness_summary
from zflock.tools.launcher import launch_run
from zflock.world.record import settle_time
from zflock.world.scenario import ScenarioError
from zflock.world.scenario_file import load_scenario, scenario_to_toml

def test_a_dropped_token_is_a_crash_only_once_the_peer_is_also_silent():
    w = PeerWatch([1], crash_after_s=0.125, frozen_after_s=0.5, wall=lambda t: t + 1000.0)
    w.start(0.875)
    w.heard(1, 1.0)
    w.token(1, False, 1.0625)
    assert w.check(1.0625) == [] and not w.lost(1)  # token gone, but it spoke 62.5 ms ago
    # due: the crash at 1.0 + 0.125 (before the freeze at 1.5 and the next look at 1.1875)
    assert w.next_check(1.0625) == 1.125
    w.heard(1, 1.125)  # still talking: the drop was a flap
    assert w.check(1.1875) == [] and not w.lost(1)
    (e,) = w.check(1.25)  # silent for 0.125 s with its token still gone
    assert (e.peer, e.event, e.at, e.wall, e.silent_s, e.token_s) == (1, "crashed", 1.25, 1001.25, 0.125, 0.1875)
    assert e.line("neighbour 1") == "neighbour 1 crashed (silent 125 ms, token dropped 188 ms before)"
    assert w.lost(1) and w.check(1.375) == []  # reported once
    w.token(1, True, 1.5)  # a replacement declares its token, then speaks
    back = w.heard(1, 1.5)
    assert (back.event, back.silent_s, back.token_s) == ("back", 0.375, None) and not w.lost(1)
    assert back.line("agent 1") == "agent 1 back (away 375 ms)"
    assert [e.event for e in w.events] == ["crashed", "back"]


def test_before_the_start_only_a_crash_counts_and_it_waits_the_start_grace():
    w = PeerWatch([1, 2], crash_after_s=0.0625, frozen_after_s=0.25, start_grace_s=1.0)
    w.heard(1, 0.0)
    w.heard(2, 2.0)
    assert w.next_check(2.0) == math.inf  # nothing can fall due: no busy waiting
    w.token(2, False, 2.25)
    t = 0.0
    while t < 2.875:
        t += 0.0625
        assert w.check(t) == [], t  # 1 is silent for ever: no freeze before the start
    (e,) = w.check(3.0)
    assert (e.peer, e.event, e.silent_s, e.token_s) == (2, "crashed", 1.0, 0.75)
    w.start(3.0)  # from now on 1 is judged from 3.0, with the short crash silence
    w.token(1, False, 3.0)
    assert w.check(3.0) == [] and w.next_check(3.0) == 3.0625
    assert [(e.peer, e.event, e.silent_s) for e in w.check(3.0625)] == [(1, "crashed", 0.0625)]


def test_silence_alone_is_a_freeze_and_being_heard_again_is_back():
    w = PeerWatch([1, 2], crash_after_s=0.125, frozen_after_s=0.5)
    w.start(0.0)  # peer 1 is never heard after that
    w.heard(2, 0.25)
    for t in (0.125, 0.25, 0.375):
        assert w.check(t) == []
    assert w.next_check(0.375) == 0.5
    assert [(e.peer, e.event, e.silent_s, e.token_s) for e in w.check(0.5)] == [(1, "frozen", 0.5, None)]
    assert w.check(0.625) == [] and w.next_check(0.625) == 0.75
    assert [(e.peer, e.event) for e in w.check(0.75)] == [(2, "frozen")]
    assert w.check(0.875) == []  # reported once
    back = w.heard(2, 1.0)
    assert (back.event, back.silent_s) == ("back", 0.75) and not w.lost(2) and w.lost(1)
    w.token(1, False, 1.0)  # a frozen peer whose token then drops: crashed
    assert [(e.peer, e.event, e.silent_s, e.token_s) for e in w.check(1.0)] == [(1, "crashed", 1.0, 0.0)]
    assert [e.event for e in w.events] == ["frozen", "frozen", "back", "crashed"]


def test_a_listener_that_did_not_look_for_half_the_deadline_restarts_every_clock():
    w = PeerWatch([1, 2], crash_after_s=0.125, frozen_after_s=0.5)
    w.start(0.0)
    w.heard(1, 0.125)
    w.heard(2, 0.125)
    assert w.check(0.25) == []
    assert w.next_check(0.25) == 0.375  # a listener that looks every quarter deadline is never stalled
    assert w.check(0.8125) == [] and not w.lost(1)  # nobody heard for 0.6875 s, but nobody looked for 0.5625 s
    assert w.check(1.0625) == [] and w.check(1.25) == []  # 0.4375 s since the restart
    assert [(e.peer, e.event, e.silent_s) for e in w.check(1.3125)] == [(1, "frozen", 0.5), (2, "frozen", 0.5)]


def test_corroborated_freezes_need_another_peer_heard():
    w = PeerWatch([1, 2, 3], crash_after_s=0.125, frozen_after_s=0.5, corroborate=True)
    w.start(0.0)
    for t in (0.125, 0.25, 0.375, 0.5, 0.625, 0.75):
        assert w.check(t) == []
    assert not any(w.lost(p) for p in (1, 2, 3))  # all silent together: the listener's stall
    assert w.next_check(0.75) == 0.875  # those held off are looked at again within a quarter deadline
    w.heard(3, 0.8125)
    assert [(e.peer, e.event) for e in w.check(0.875)] == [(1, "frozen"), (2, "frozen")]  # 3 speaks, 1 and 2 do not


def test_a_peer_vouched_for_as_running_is_frozen_only_much_later():
    running = {2: True}
    w = PeerWatch([2, 4], crash_after_s=0.03, frozen_after_s=0.25, corroborate=True, vouch=lambda peer: running[peer])
    w.start(0.0)
    t = 0.0
    while t < 0.25 * SLOW_FACTOR - 0.125:
        t += 0.0625
        w.heard(4, t)
        assert w.check(t) == [], t
    running[2] = False  # e.g. now stopped
    assert [(e.peer, e.event) for e in w.check(t)] == [(2, "frozen")]


def test_a_resting_peer_has_no_freeze_clock_and_a_vouched_one_no_crash():
    running = {2: True}
    w = PeerWatch([2], crash_after_s=0.03, frozen_after_s=0.5, vouch=lambda peer: running[peer])
    w.start(0.0)
    w.heard(2, 0.0)
    w.rest(2)  # it answered: it owes nothing
    w.token(2, False, 0.0)
    for t in (0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0):
        assert w.check(t) == [], t  # resting and running: a token's hiccup, and nobody waits
    w.token(2, True, 1.0)
    w.expect(2, 1.0)  # it owes an answer from now on
    running[2] = False  # e.g. now stopped
    for t in (1.125, 1.25, 1.375):
        assert w.check(t) == [], t
    assert [(e.event, e.silent_s) for e in w.check(1.5)] == [("frozen", 0.5)]


def test_a_full_look_comes_at_most_every_check_interval_but_a_dropped_token_at_once():
    w = PeerWatch([2, 3], crash_after_s=0.03125, frozen_after_s=0.5, check_every_s=0.0078125)
    w.start(0.0)
    w.heard(3, 0.0625)
    w.token(3, False, 0.0625)
    assert w.check(0.0625) == []
    assert w.next_check(0.0625) == 0.09375  # 3's crash falls due after the next allowed look
    assert w.wait_limit(1.0, 0.0625) == pytest.approx(0.03135)
    assert [(e.peer, e.event) for e in w.check(0.09375)] == [(3, "crashed")]
    assert w.check(0.09375 + 0.00390625) == []  # too soon for a full look
    w.token(2, False, 0.09375 + 0.00390625)  # a dropped token is looked at at once
    assert [(e.peer, e.event) for e in w.check(0.09375 + 0.00390625)] == [(2, "crashed")]


def test_a_forgotten_peer_is_judged_no_more():
    w = PeerWatch([1, 2], crash_after_s=0.03, frozen_after_s=0.5)
    w.start(0.0)
    w.forget(1)
    w.heard(1, 0.125)
    w.token(1, False, 0.125)
    w.heard(2, 0.25)
    assert w.check(0.25) == [] and w.lost(1)
    w.forget(2)
    assert w.check(0.375) == [] and w.next_check(0.375) == math.inf and w.events == []


def test_the_silence_of_a_peer_without_its_token():
    w = PeerWatch([0], crash_after_s=0.04, frozen_after_s=0.1)
    assert w.silent_without_token(0, 5.0) == 0.0
    w.token(0, False, 1.0)  # never heard: from the drop
    assert w.silent_without_token(0, 1.5) == 0.5
    w.heard(0, 2.0)
    assert w.silent_without_token(0, 5.0) == 3.0
    w.token(0, True, 5.0)
    assert w.silent_without_token(0, 9.0) == 0.0


def test_silence_bound_must_exceed_two_control_periods(tmp_path):
    source = tmp_path / "s.toml"
    source.write_text(scenario_to_toml(load_scenario("paper-flocking")) + "\n[realtime]\nsilence_s = 0.05\n")
    with pytest.raises(ScenarioError, match=r"s.toml: realtime.silence_s: 0.05 s is not more than two control periods"):
        load_scenario(str(source))


def _sensing(rel_headings, rel_positions=None):
    m = len(rel_headings)
    positions = np.full((m, 2), 0.1) if rel_positions is None else np.array(rel_positions, dtype=float)
    return Sensing(tick=7, t=0.07, rel_positions=positions, rel_headings=np.array(rel_headings, dtype=float), compass=0.0)


def test_a_replacement_starts_its_observer_from_its_neighbours_estimates_in_its_own_frame(paper):
    cfg = paper.agent_config(3, "r")  # no reference, neighbours 1, 2, 4
    frameless = replace(cfg, compass=False)
    v0 = np.array([0.03, 0.04])
    # Each neighbour sends v0 in its own working frame, rotated by -(theta_j - theta_i).
    rel = [0.5, -1.0, 2.0]
    sent = np.stack([[v0 @ np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])] for a in rel])
    heard = np.array([True, True, False])
    sent[2] = 99.0  # not heard: ignored
    state = rejoined_state(frameless, _sensing(rel), sent, heard)
    np.testing.assert_allclose(state.estimates, [v0], atol=1e-12)
    with_compass = rejoined_state(cfg, _sensing(rel), np.array([[[0.1, 0.0]], [[0.3, 0.2]], [[9.0, 9.0]]]), heard)
    np.testing.assert_allclose(with_compass.estimates, [[0.2, 0.1]])
    nobody = rejoined_state(cfg, _sensing(rel), sent, np.zeros(3, dtype=bool))
    np.testing.assert_allclose(nobody.estimates, initial_state(cfg, _sensing(rel)).estimates)


def test_a_lost_neighbour_is_left_out_of_the_formation_and_observer_sums(paper):
    cfg = paper.agent_config(3, "r")
    s = _sensing([0.0, 0.0, 0.0], [[0.1, 0.0], [0.0, 0.2], [-5.0, 3.0]])
    est = np.array([[[0.01, 0.0]], [[0.02, 0.0]], [[7.0, 7.0]]])
    vel = np.array([[0.0, 0.0], [0.0, 0.0], [4.0, 4.0]])
    state = initial_state(cfg, s)
    keep = np.array([True, True, False])
    dropped = agent_step(cfg, state, s, est, vel, observed=keep, present=keep)
    # The same as an agent that has only the two neighbours left.
    two = replace(cfg, neighbours=cfg.neighbours[:2], distances=cfg.distances[:2])
    s2 = replace(s, rel_positions=s.rel_positions[:2], rel_headings=s.rel_headings[:2])
    alone = agent_step(two, state, s2, est[:2], vel[:2])
    np.testing.assert_allclose([dropped.command.v, dropped.command.w], [alone.command.v, alone.command.w])
    np.testing.assert_allclose(dropped.estimate.estimates, alone.estimate.estimates)


# --- real processes ---------------------------------------------------------------------


class _Run:
    """``launch_run`` of a realtime scenario in a thread; the test watches and injures it."""

    def __init__(self, scenario, tmp_path: Path):
        self.source = tmp_path / "s.toml"
        self.source.write_text(scenario_to_toml(scenario))
        self.out = tmp_path / "run"
        self.statuses = []
        self.going = threading.Event()
        self.result = None

        def status(body):
            self.statuses.append(body)
            self.going.set()

        def run():
            self.result = launch_run(scenario, str(self.source), self.out, on_status=status)

        self.thread = threading.Thread(target=run)
        self.thread.start()

    def pid(self, role: str) -> int:
        """The pid of the run's ``world`` or ``agent I`` (the launcher's children carry
        --parent-pid of this process)."""
        assert self.going.wait(60), "the run never started: " + log_tail(self.out / "logs")
        return pid_of(role)

    def wait_until(self, t: float, timeout_s: float = 60.0) -> None:
        """Until the world's STATUS says run time ``t`` s was reached."""
        deadline = time.monotonic() + timeout_s
        while not self.statuses or self.statuses[-1]["t"] < t:
            assert time.monotonic() < deadline and self.thread.is_alive(), "run time not reached"
            time.sleep(0.05)  # STATUS arrives every 0.25 s in the launcher's thread

    def log(self, role: str) -> str:
        return (self.out / "logs" / f"{role.replace(' ', '_')}.log").read_text(errors="replace")

    def wait_for_log(self, role: str, text: str, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.log(role):
            assert time.monotonic() < deadline, f"{role} never logged {text!r}: {self.log(role)[-500:]}"
            time.sleep(0.02)  # polling a log file: there is no event to wait on

    def finish(self, timeout_s: float = 120.0):
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "the run did not end"
        return self.result


@pytest.fixture
def settled(paper):
    """The paper's flocking scenario started in formation (headings along v0), realtime.

    Tolerance 1 cm: on this loaded 2-core machine the sign observer's chatter at 30 Hz
    keeps realtime edges a few mm off after a disturbance (the run prints the numbers). 18 s:
    agent 3, killed at 3 s, was back at 3.6-4.6 s and its formation under 1 cm from 4.3-11.4 s
    on here (the later it is back, the further the others have moved)."""
    poses = np.column_stack([paper.desired, np.full(paper.n, np.pi / 2)])
    return shortened(paper, 18.0, tolerance=0.01).with_poses(poses).with_clock("realtime")


def _about(events, peer, since):
    """The events about ``peer`` detected after wall time ``since`` (a loaded machine may
    see a slow peer as frozen, and back, before)."""
    return [e for e in events if e["peer"] == peer and e["wall"] >= since]


@pytest.mark.processes
@pytest.mark.parametrize("mode", ["peer", "client"])
def test_a_killed_agent_is_seen_at_once_held_still_and_its_replacement_rejoins_the_formation(settled, tmp_path, mode):
    """A peer replacement takes agent 3's port and links to the world and its neighbours; a
    client (a robot's default) keeps its one link to the world, which routes for it."""
    run = _Run(settled, tmp_path)
    replacement = None
    try:
        run.wait_until(3.0)
        victim = run.pid("agent 3")
        killed = time.time()
        os.kill(victim, signal.SIGKILL)
        run.wait_for_log("world", "agent 3 crashed")
        for j in (1, 2, 4):  # its neighbours
            run.wait_for_log(f"agent {j}", "neighbour 3 crashed")
        endpoint = json.loads((run.out / "connect.json").read_text())["connect"][0]
        zenoh_args = ["--listen", "tcp/127.0.0.1:0"] if mode == "peer" else ["--mode", "client"]
        replacement = spawn(["-m", "zflock.agent", "--id", "3", "--connect", endpoint, *zenoh_args],
                            tmp_path / "replacement", "agent_3")
        run.wait_for_log("world", "agent 3 back", 60.0)  # its start-up: imports, a Zenoh session
        sockets = tcp_sockets(replacement.pid)
        result = run.finish()
        assert replacement.wait(30) == 0, log_tail(tmp_path / "replacement")
    finally:
        if replacement is not None:
            end_all([replacement])
        run.thread.join(120)
    assert result.ok, result.failure + log_tail(run.out / "logs")
    m = result.metrics
    assert m["status"] == "ok"
    (exit_,) = m["agent_exits"]
    assert (exit_["role"], exit_["pid"], exit_["exit_code"]) == ("agent 3", victim, -9)
    live = m["liveness"]
    crash, *later = _about(live["world"], 3, killed)
    # The fast rule (token + 1.2 periods of silence) saw it, not the 0.25 s freeze rule.
    assert crash["event"] == "crashed" and crash["token_s"] is not None and crash["silent_s"] < live["silence_s"]
    with console.capture() as printed:
        liveness_summary(m)  # what zflock run prints after the summary
    said = printed.get()
    assert f"agent 3 crashed (silent {1e3 * crash['silent_s']:.0f} ms, token gone)" in said
    assert f"agent 3 rejoined (pid {replacement.pid})" in said
    assert f"agent 3 (pid {victim}) was killed by SIGKILL; the run went on without it" in said
    latencies = {"world": crash["wall"] - killed}
    for j in (1, 2, 4):
        seen = _about(live["neighbours"][str(j)], 3, killed)[0]
        assert seen["event"] == "crashed" and seen["token_s"] is not None
        latencies[f"agent {j}"] = seen["wall"] - killed
    print("kill -9 agent 3 -> detected after", {k: f"{1e3 * v:.1f} ms" for k, v in latencies.items()})
    assert [j["agent"] for j in live["joined"]] == [3] and live["joined"][0]["pid"] == replacement.pid
    for j in (1, 2, 4):  # linked to its neighbours again: 1 and 2 by the replacement, 4 by itself
        assert "back" in [e["event"] for e in _about(live["neighbours"][str(j)], 3, killed)], j
    back = [e for e in later if e["event"] == "back"]
    assert back
    report = m["realtime"]["agents"]["3"]["report"]
    assert report is not None and report["steps"] > 0  # the replacement's REPORT
    assert "observer started from neighbours [1, 2, 4]" in (tmp_path / "replacement" / "agent_3.log").read_text()
    info = json.loads((run.out / "connect.json").read_text())
    world_port, own_port = (int(ep.rsplit(":", 1)[1]) for ep in (endpoint, info["agents"]["3"]))
    if mode == "peer":
        assert sockets["listen"] == {own_port}
        assert world_port in {remote for _, remote in sockets["established"]}
    else:
        assert sockets["listen"] == set() and {remote for _, remote in sockets["established"]} == {world_port}

    series = np.load(run.out / "series.npz")
    t = series["t"]
    gone, rejoined = crash["t_s"], back[0]["t_s"]
    still = (t > gone + 0.02) & (t < rejoined - 0.02)
    held = series["poses"][still, 2]
    np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape), atol=1e-12)  # agent 3 held still
    errors = np.abs(series["distance_errors"]).max(axis=1)
    before, after = errors[(t > gone - 1.0) & (t < gone)].max(), errors[t > t[-1] - 1.0].max()
    settled_at = settle_time(t, series["distance_errors"], settled.tolerance)
    print(f"max distance error: {1e3 * before:.2f} mm before the kill, {1e3 * errors[still].max():.2f} mm while "
          f"agent 3 was gone, {1e3 * after:.2f} mm in the last second; rejoined at t = {rejoined:.2f} s, "
          f"under {1e3 * settled.tolerance:g} mm from t = {settled_at} s on")
    assert after < settled.tolerance, f"formation not re-acquired: {1e3 * after:.2f} mm"


@pytest.mark.processes
def test_a_frozen_agent_is_held_and_dropped_within_the_silence_bound_and_taken_back_when_it_resumes(settled, tmp_path):
    run = _Run(shortened(settled, 8.0), tmp_path)
    try:
        run.wait_until(2.0)
        victim = run.pid("agent 2")
        stopped = time.time()
        os.kill(victim, signal.SIGSTOP)
        try:
            run.wait_for_log("world", "agent 2 frozen")
            for j in (1, 3):  # its neighbours
                run.wait_for_log(f"agent {j}", "neighbour 2 frozen")
            run.wait_until(run.statuses[-1]["t"] + 0.5)  # stays frozen a while: held meanwhile
        finally:
            os.kill(victim, signal.SIGCONT)
        resumed = time.time()
        run.wait_for_log("world", "agent 2 back")
        result = run.finish()
    finally:
        run.thread.join(120)
    assert result.ok, result.failure + log_tail(run.out / "logs")
    m = result.metrics
    assert m["status"] == "ok" and "agent_exits" not in m and m["liveness"]["joined"] == []
    live = m["liveness"]
    frozen, back = _about(live["world"], 2, stopped)[:2]
    assert (frozen["event"], frozen["token_s"], back["event"]) == ("frozen", None, "back")
    assert frozen["silent_s"] >= live["silence_s"]
    latencies = {"world": frozen["wall"] - stopped}
    for j in (1, 3):
        seen = _about(live["neighbours"][str(j)], 2, stopped)
        assert [e["event"] for e in seen[:2]] == ["frozen", "back"]
        latencies[f"agent {j}"] = seen[0]["wall"] - stopped
    print("SIGSTOP agent 2 -> frozen after", {k: f"{1e3 * v:.0f} ms" for k, v in latencies.items()},
          f"(silence_s = {live['silence_s']} s); back {1e3 * (back['wall'] - resumed):.0f} ms after SIGCONT")
    series = np.load(run.out / "series.npz")
    t = series["t"]
    still = (t > frozen["t_s"] + 0.02) & (t < back["t_s"] - 0.02)
    held = series["poses"][still, 1]
    assert held.shape[0] > 0
    np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape), atol=1e-12)  # agent 2 held still
    assert m["realtime"]["agents"]["2"]["report"]["steps"] > 0  # the resumed process finished the run


@pytest.mark.processes
def test_when_the_world_is_killed_the_agents_halt_at_once_and_leave_by_themselves(settled, tmp_path):
    run = _Run(shortened(settled, 8.0), tmp_path)
    try:
        run.wait_until(2.0)
        world = run.pid("world")
        killed = time.time()
        os.kill(world, signal.SIGKILL)
        result = run.finish()
    finally:
        run.thread.join(120)
    assert not result.ok
    m = json.loads((run.out / "metrics.json").read_text())
    assert m["status"] == "failed" and m["failure"].startswith(f"world (pid {world}) was killed by SIGKILL")
    exits = sorted(m["agent_exits"], key=lambda e: e["role"])
    # Every agent left by itself (exit 1, its own last line) before the launcher would end it.
    assert [(e["role"], e["exit_code"], e["after_world_loss"]) for e in exits] == [
        (f"agent {i}", 1, True) for i in range(1, 6)
    ]
    gone, silent = {}, {}
    for e in exits:
        assert e["last_line"].endswith("the world is gone (liveliness token dropped, silent for 3 s): robot halted, leaving")
        # The world sends every 10 ms: a kill comes at most that long after its last message.
        (ms,) = re.findall(r"the world crashed \(silent (\d+) ms, token dropped", run.log(e["role"]))
        silent[e["role"]] = f"{ms} ms"
        gone[e["role"]] = f"{e['noticed_wall'] - killed:.2f} s"
    print("kill -9 world -> agents saw it after a silence of", silent, "and were gone after", gone)
    assert project_processes() == []
