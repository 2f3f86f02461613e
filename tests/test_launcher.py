"""Real processes, real Zenoh sessions on loopback."""

import fcntl
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tests.support import EXACT, pid_of, project_processes, shortened, tcp_sockets
from zflock.tools.launcher import PortClaim, ephemeral_port_start, free_port, launch_run
from zflock.tools.reference import run_reference
from zflock.world.scenario_file import parse_scenario, scenario_to_toml


def assert_same_series(a_dir, b_dir):
    a, b = np.load(a_dir / "series.npz"), np.load(b_dir / "series.npz")
    for key in EXACT:
        assert np.array_equal(a[key], b[key]), f"{key} differs"


def run_both(scenario, tmp_path, source=None, on_status=None):
    if source is None:
        source = tmp_path / "scenario_in.toml"
        source.write_text(scenario_to_toml(scenario))
    dist = launch_run(scenario, str(source), tmp_path / "dist", on_status=on_status)
    assert dist.ok, dist.failure
    run_reference(scenario, tmp_path / "ref")
    return dist


def test_free_port_is_bindable_and_below_the_ephemeral_range():
    """The kernel never gives a port below its ephemeral range to a bind(0) elsewhere."""
    import socket

    ports = {free_port() for _ in range(20)}
    assert all(10000 <= p < ephemeral_port_start() for p in ports)
    with socket.socket() as s:
        s.bind(("127.0.0.1", ports.pop()))


@pytest.mark.processes
def test_paper_run_equals_reference_bit_for_bit_and_is_local(paper, tmp_path):
    run_both(paper, tmp_path, source="paper-flocking")
    assert_same_series(tmp_path / "dist", tmp_path / "ref")
    m = json.loads((tmp_path / "dist" / "metrics.json").read_text())
    assert m["ticks"] == paper.ticks and m["status"] == "ok"
    # linked by the launcher over loopback TCP only: nothing is lost, nothing repeated
    assert m["lockstep_repeats"] is False and m["repeated_messages"] == 0
    roles = {p["role"] for p in m["processes"]}
    assert roles == {"launcher", "world", "zygote"} | {f"agent {i}" for i in range(1, 6)}
    assert len({p["pid"] for p in m["processes"]}) == 8  # the agents are forked, each its own process
    assert all(p["exit_code"] == 0 for p in m["processes"])
    assert next(p for p in m["processes"] if p["role"] == "zygote")["cpu_s"] > 0
    # locality: each agent received exactly its own sensing key and its neighbours' estimates
    prefix = f"zflock/{m['run_id']}"
    for i in range(1, paper.n + 1):
        summary = json.loads((tmp_path / "dist" / "logs" / f"agent_{i}.out").read_text())
        wanted = {f"{prefix}/sense/{i}"} | {f"{prefix}/est/{j + 1}" for j in paper.neighbours(i - 1)}
        assert set(summary["keys_received"]) == wanted
        assert summary["ticks"] == paper.ticks and summary["rejected"] == {} and summary["repeated"] == 0
    for name in ("scenario.toml", "run.json", "log.msgpack", "series.npz", "metrics.json"):
        assert (tmp_path / "dist" / name).stat().st_size > 0


EIGHT = """
name = "eight"
dt = 0.01
duration = 8.0
seed = 4
[formation]
positions = [[0.0, 0.0], [0.3, 0.0], [0.15, 0.25], [0.45, 0.25], [0.0, 0.45], [0.3, 0.5], [0.6, 0.05], [0.55, 0.55]]
edges = [[1, 2], [1, 3], [2, 3], [2, 4], [3, 4], [3, 5], [1, 5], [4, 6], [5, 6], [2, 7], [4, 7], [6, 8], [4, 8]]
[gains]
c = 10.0
k_a = 6.0
alpha = 0.05
[observer]
kind = "unit"
compass = false
theta_d_rate = "backward"
[v0]
profile = "constant"
vx = 0.02
vy = -0.01
known_by = [2, 7]
[initial]
box = [[-0.5, 1.0], [-0.5, 1.0]]
"""


@pytest.mark.processes
def test_eight_agents_two_v0_agents_equal_reference_linked_along_their_graph_only(tmp_path):
    scenario = parse_scenario(EIGHT, "eight.toml")
    assert (scenario.n, scenario.a, scenario.pinned) == (8, 13, (2, 7))
    linked: dict[str, list[str]] = {}  # role -> the other end of each of its connections

    def on_status(status):
        if status["tick"] > 50 and not linked:
            roles = ["world"] + [f"agent {i}" for i in range(1, scenario.n + 1)]
            pids = {role: pid_of(role) for role in roles} | {"launcher": os.getpid()}
            ends = {conn: role for role, pid in pids.items() for conn in tcp_sockets(pid)["established"]}
            # the other end of a connection (a, b) is the process holding (b, a)
            for conn, role in ends.items():
                linked.setdefault(role, []).append(ends.get(conn[::-1], f"port {conn[1]}"))

    run_both(scenario, tmp_path, on_status=on_status)
    assert_same_series(tmp_path / "dist", tmp_path / "ref")
    assert linked, "the run ended before the test could look at its links"
    agents = [f"agent {i}" for i in range(1, scenario.n + 1)]
    assert sorted(linked["world"]) == sorted(agents + ["launcher"])
    assert linked["launcher"] == ["world"]
    for i in range(1, scenario.n + 1):  # one connection per graph edge, one to the world
        assert sorted(linked[f"agent {i}"]) == sorted(["world"] + [f"agent {j + 1}" for j in scenario.neighbours(i - 1)])
    info = json.loads((tmp_path / "dist" / "connect.json").read_text())
    assert sorted(info["agents"]) == sorted(str(i) for i in range(1, scenario.n + 1))
    assert len(set(info["agents"].values()) | set(info["connect"])) == scenario.n + 1


@pytest.mark.processes
def test_a_killed_agent_fails_the_run_and_nothing_is_left(paper, tmp_path):
    scenario = shortened(paper, 30.0)
    killed = []

    def on_status(status):
        if status["tick"] > 50 and not killed:
            pid = pid_of("agent 3")
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    source = tmp_path / "s.toml"
    source.write_text(scenario_to_toml(scenario))
    result = launch_run(scenario, str(source), tmp_path / "run", on_status=on_status)
    assert killed, "the run ended before the test could kill an agent"
    assert not result.ok
    assert "agent 3" in result.failure
    assert project_processes() == []
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["status"] == "failed" and "agent 3" in m["failure"]


@pytest.mark.processes
def test_bad_agent_config_is_reported(paper, tmp_path, monkeypatch):
    """A child that cannot start is named, with its own error line."""
    from zflock.agent.config import AgentConfig

    real_save = AgentConfig.save

    def save(self, path):
        real_save(self, path)
        if self.agent_id == 2:
            path.write_text("{not json")

    monkeypatch.setattr(AgentConfig, "save", save)
    result = launch_run(shortened(paper, 1.0), "paper-flocking", tmp_path / "run")
    assert not result.ok
    assert result.failure.startswith("agent 2 (pid")
    assert "cannot load config" in result.failure
    assert project_processes() == []


@pytest.mark.processes
def test_two_concurrent_runs_do_not_hear_each_other(paper, tmp_path):
    """Two runs at once (different run ids, one machine) equal each run alone."""
    import threading

    scenarios = {name: shortened(paper, 6.0).with_seed(seed) for name, seed in (("a", 11), ("b", 12))}
    results = {}

    def go(name):
        source = tmp_path / f"{name}.toml"
        source.write_text(scenario_to_toml(scenarios[name]))
        results[name] = launch_run(scenarios[name], str(source), tmp_path / name)

    threads = [threading.Thread(target=go, args=(name,)) for name in scenarios]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for name, scenario in scenarios.items():
        assert results[name].ok, results[name].failure
        assert results[name].metrics["rejected_messages"]["total"] == {}
        run_reference(scenario, tmp_path / f"{name}-alone")
        assert_same_series(tmp_path / name, tmp_path / f"{name}-alone")
    assert results["a"].metrics["run_id"] != results["b"].metrics["run_id"]


@pytest.mark.processes
def test_sigterm_to_the_launcher_leaves_nothing(tmp_path):
    import subprocess
    import time

    from tests.support import SHORT, ZFLOCK, children_of

    long_run = tmp_path / "long.toml"
    long_run.write_text(SHORT.read_text().replace("duration = 2.0", "duration = 600.0"))
    proc = subprocess.Popen([ZFLOCK, "run", str(long_run), "--out", str(tmp_path / "run")], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while not (tmp_path / "run" / "log.msgpack").exists() or (tmp_path / "run" / "log.msgpack").stat().st_size == 0:
            assert time.monotonic() < deadline, "the run never started ticking"
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.05)
        kids = children_of(proc.pid)
        assert len(kids) == 7  # the world, the zygote and the five agents it forked
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 1 and "interrupted" in err
    assert project_processes() == []
    # the raw log is readable up to what was flushed (about once a second)
    import msgpack

    with open(tmp_path / "run" / "log.msgpack", "rb") as f:
        records = list(msgpack.Unpacker(f))
    assert records and [r["tick"] for r in records] == list(range(len(records)))


def claim_is_free(path: Path) -> bool:
    """Whether nobody holds the port claim at ``path`` (tried without waiting)."""
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        fcntl.flock(f, fcntl.LOCK_UN)
        return True


def test_a_port_claim_waits_for_the_one_before_it(tmp_path):
    path = tmp_path / "ports.lock"
    first = PortClaim(path)
    taken = threading.Event()

    def second():
        PortClaim(path).release()
        taken.set()

    thread = threading.Thread(target=second)
    thread.start()
    try:
        assert not taken.wait(0.3)  # blocked while the first is held
        assert not claim_is_free(path)
    finally:
        first.release()
    assert taken.wait(10.0)
    thread.join()
    assert claim_is_free(path)


@pytest.mark.processes
def test_a_run_picks_its_ports_under_the_claim_and_frees_it_once_it_goes(paper, tmp_path, monkeypatch):
    """Two runs starting at once could pick the same free ports before either binds them;
    each launch picks under the host's port claim and frees it once its processes run."""
    path = tmp_path / "ports.lock"
    monkeypatch.setattr("tools.launcher.PORT_CLAIM", path)
    out = tmp_path / "run"
    free_while_going = []

    def on_status(status):
        if not free_while_going:
            free_while_going.append(claim_is_free(path))

    held = PortClaim()
    results = []
    thread = threading.Thread(target=lambda: results.append(
        launch_run(shortened(paper, 2.0), "paper-flocking", out, on_status=on_status)))
    thread.start()
    try:
        deadline = time.monotonic() + 30.0
        while not (out / "agents").is_dir() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert (out / "agents").is_dir()
        thread.join(0.3)
        assert thread.is_alive()
        assert not (out / "connect.json").exists()  # no ports picked while another start-up holds the claim
    finally:
        held.release()
        thread.join()  # the run ends (and its processes) whatever the test found
    assert results[0].ok, results[0].failure
    assert free_while_going == [True]
    assert claim_is_free(path)


@pytest.mark.processes
def test_safety_filtered_run_equals_reference_bit_for_bit(paper, tmp_path):
    """Proximity in SENSE, the filter in each agent's step, its changes in COMMAND: all exact."""
    source = tmp_path / "safe.toml"
    scenario = parse_scenario(scenario_to_toml(shortened(paper, 4.0).with_seed(9)) + (
        "\n[safety]\nrobot_radius = 0.03\nsensing_radius = 0.3\nprojection = 0.005\n"), str(source))
    source.write_text(scenario_to_toml(scenario))
    run_both(scenario, tmp_path, source=str(source))
    assert_same_series(tmp_path / "dist", tmp_path / "ref")
    a, b = np.load(tmp_path / "dist" / "series.npz"), np.load(tmp_path / "ref" / "series.npz")
    assert np.array_equal(a["safety_change"], b["safety_change"]) and np.any(a["safety_change"] != 0.0)
    dist, ref = (json.loads((tmp_path / x / "metrics.json").read_text())["safety"] for x in ("dist", "ref"))
    assert dist == ref and dist["filter_changed_ticks"] > 0
