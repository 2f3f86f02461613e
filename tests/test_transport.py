import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from zflock.agent.transport import RUNTIME, zenoh_config
from zflock.tools.launcher import free_port


def test_zenoh_config_has_no_multicast_and_the_endpoints():
    conf = zenoh_config("peer", listen=["tcp/127.0.0.1:7447"], connect=[])
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(conf.get_json("mode")) == "peer"


def test_zenoh_errors_become_one_readable_line():
    from zflock.agent.transport import zenoh_error_line

    raw = (
        "Can not create a new TCP listener bound to tcp/127.0.0.1:17555: [127.0.0.1:17555: Address already "
        "in use (os error 98) at /root/.cargo/git/checkouts/zenoh-9c5/cc8/io/zenoh-link-commons/src/tcp.rs:61.] "
        "at /root/.cargo/git/checkouts/zenoh-9c5/cc8/io/zenoh-links/zenoh-link-tcp/src/unicast.rs:338."
    )
    assert zenoh_error_line(RuntimeError(raw)) == (
        "Can not create a new TCP listener bound to tcp/127.0.0.1:17555: 127.0.0.1:17555: Address already in use (os error 98)"
    )


@pytest.mark.processes
def test_port_in_use_is_one_line_from_the_world(tmp_path):
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "zflock.world", "--scenario", "paper-flocking", "--out", str(tmp_path / "w"),
             "--listen", f"tcp/127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60,
        )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert lines == [f"world: zenoh: Can not create a new TCP listener bound to tcp/127.0.0.1:{port}: 127.0.0.1:{port}: Address already in use (os error 98)"]


@pytest.mark.processes
@pytest.mark.parametrize("command", ["agent --config", "agent --id", "world", "pose feed"])
def test_an_unreachable_router_is_one_line_exit_2(tmp_path, command):
    """A client whose endpoint has nothing listening: one line, exit 2, nothing left."""
    import socket

    from tests.support import project_processes
    from zflock.world.scenario_file import load_scenario

    with socket.socket() as s:  # a port that was free a moment ago, and nothing listens on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    client = ["--mode", "client", "--connect", endpoint]
    if command == "agent --config":
        cfg = tmp_path / "agent.json"
        load_scenario("paper-flocking").agent_config(1, "runreach").save(cfg)
        argv, name = ["-m", "zflock.agent", "--config", str(cfg), *client, "--wait", "1"], "agent 1"
    elif command == "agent --id":
        argv, name = ["-m", "zflock.agent", "--id", "2", *client, "--wait", "1"], "agent 2"
    elif command == "world":
        argv, name = ["-m", "zflock.world", "--scenario", "paper-flocking", "--out", str(tmp_path / "w"), *client,
                      "--wait", "1"], "world"
    else:
        argv, name = ["-m", "zflock.world.tracker", "--scenario", "paper-flocking", "--run-id", "runreach", *client,
                      "--wait", "1"], "pose feed"
    proc = subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=90)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"{name}: cannot reach {endpoint} within 1 s (is the router or world running there?)"
    ]
    assert not (tmp_path / "w").exists()
    assert project_processes() == []


def _session(listen=(), connect=()):
    return zenoh.open(zenoh_config("peer", listen=list(listen), connect=list(connect)))


@pytest.mark.processes
def test_a_zenoh_channel_receives_on_the_callers_thread_and_its_wake_stays_in_the_session():
    import threading

    from zflock.agent.transport import ZenohTransport

    ep = f"tcp/127.0.0.1:{free_port()}"
    with _session(listen=[ep]) as s1, _session(connect=[ep]) as s2, \
            ZenohTransport(s1) as here, ZenohTransport(s2) as there:
        mine = here.channel("t/cmd/*")
        theirs = there.channel("t/cmd/*")  # another session subscribed to the very key of the wake
        send = there.publisher("t/cmd/1")
        seen_there = here.publisher("t/cmd/2")
        for channel, put in ((mine, send), (theirs, seen_there)):
            deadline = time.monotonic() + 10
            while channel.try_recv() is None:  # the route is proven, not assumed
                assert time.monotonic() < deadline
                put(b"hello")
                time.sleep(0.01)
        while mine.try_recv() is not None or theirs.try_recv() is not None:
            pass  # drop the surplus hellos (each side may still get some)

        got = []
        blocked = threading.Thread(target=lambda: got.append(mine.recv()))
        blocked.start()
        mine.wake()
        blocked.join(timeout=10)
        assert not blocked.is_alive() and got == [None]  # a blocked recv() returns for the wake

        mine.wake()
        seen_there(b"after the wake")  # reliable and in order: a wake sent out would come first
        assert theirs.recv() == ("t/cmd/2", b"after the wake")
        assert theirs.try_recv() is None
        mine.wake()
        send(b"data")
        items, deadline = [], time.monotonic() + 10
        while len(items) < 2:
            assert time.monotonic() < deadline
            item = mine.try_recv()
            items += [item] if item is not None else []
        # the session's own put reached it too; the two queued wakes were skipped
        assert items == [("t/cmd/2", b"after the wake"), ("t/cmd/1", b"data")]


@pytest.mark.processes
def test_an_empty_payload_is_data_not_a_wake():
    from zflock.agent.transport import ZenohTransport

    with _session() as s, ZenohTransport(s) as transport:
        channel = transport.channel("t/sense/1")
        transport.publisher("t/sense/1")(b"")  # the session's own subscribers get it at once
        channel.wake()
        assert channel.recv() == ("t/sense/1", b"")  # counted by the receiver as undecodable
        assert channel.recv() is None


def test_zenoh_config_chooses_the_runtime_unless_the_user_did(monkeypatch):
    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    zenoh_config("peer")
    assert os.environ["ZENOH_RUNTIME"] == RUNTIME
    monkeypatch.setenv("ZENOH_RUNTIME", "(app: (worker_threads: 2))")
    zenoh_config("peer")
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 2))"
    zenoh_config("peer", runtime=None)  # Zenoh's default, or the user's: kept
    assert os.environ["ZENOH_RUNTIME"] == "(app: (worker_threads: 2))"
    monkeypatch.setenv("ZENOH_RUNTIME", RUNTIME)  # inherited from a process of the project
    zenoh_config("peer", runtime=None)
    assert "ZENOH_RUNTIME" not in os.environ


ZENOH_THREADS = ("acc", "app", "net", "rx", "tx")


def _zenoh_threads(pid: int) -> str:
    """The kinds of Zenoh runtime thread process ``pid`` runs ("rx" for rx-0, rx-1, ...)."""
    names = {Path(t, "comm").read_text().strip().rsplit("-", 1)[0] for t in Path(f"/proc/{pid}/task").iterdir()}
    return " ".join(sorted(names & set(ZENOH_THREADS)))


# Two linked sessions in one fresh interpreter exchange a sample, say so, and stay open until
# their standard input closes (while the test reads their threads).
_LINKED_PROCESS = """
import sys, time, zenoh
from zflock.agent.transport import RUNTIME, zenoh_config
runtime = None if sys.argv[1] == "zenoh" else RUNTIME
listen = [f"tcp/127.0.0.1:{sys.argv[2]}"]
a = zenoh.open(zenoh_config("peer", listen=listen, gossip=False, runtime=runtime))
b = zenoh.open(zenoh_config("peer", connect=listen, gossip=False, runtime=runtime))
sub = a.declare_subscriber("zflock/test/runtime", zenoh.handlers.FifoChannel(16))
pub = b.declare_publisher("zflock/test/runtime")
while sub.try_recv() is None:  # until the link is up (the test's timeout bounds it)
    pub.put(b"x")
    time.sleep(0.01)
print("linked", flush=True)
sys.stdin.read()
sub.undeclare(); pub.undeclare(); b.close(); a.close()
"""


@pytest.mark.processes
@pytest.mark.parametrize("runtime, threads", [("project", "app tx"), ("zenoh", "acc app net rx tx")])
def test_a_process_receives_on_zenoh_s_app_thread_and_sends_on_its_own(runtime, threads):
    """Zenoh's receive, accept and network tasks run on its app worker (RUNTIME); with
    Zenoh's defaults (runtime=None, the bench's bare pattern) each has threads of its own."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    with subprocess.Popen([sys.executable, "-c", _LINKED_PROCESS, runtime, str(free_port())], env=env, text=True,
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as linked:
        try:
            assert linked.stdout.readline() == "linked\n", linked.stderr.read()
            assert _zenoh_threads(linked.pid) == threads
        finally:
            linked.stdin.close()
            assert linked.wait(timeout=30) == 0, linked.stderr.read()


@pytest.mark.processes
def test_a_router_keeps_zenoh_s_own_runtime_when_a_process_of_the_project_starts_it():
    """A router forwards for every link of a run: started with the runtime a parent of the
    project set (inherited ZENOH_RUNTIME), it still receives on Zenoh's own rx threads."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "zflock.tools.cli", "router", "--listen", endpoint],
                              env={**os.environ, "ZENOH_RUNTIME": RUNTIME}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    try:
        with zenoh.open(zenoh_config("client", connect=[endpoint])) as session:
            session.put("zflock/test/router", b"x")
            # the router's rx threads start with its first link, which the client's open awaits
            deadline = time.monotonic() + 30
            while "rx" not in _zenoh_threads(router.pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert _zenoh_threads(router.pid) == "acc app net rx tx"
    finally:
        router.terminate()
        assert router.wait(timeout=30) == 0, router.stderr.read()
