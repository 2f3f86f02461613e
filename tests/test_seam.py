import subprocess
import sys

import pytest

from zflock.agent.seam import MemoryBus, MemoryTransport, key_matches


def test_key_matching():
    assert key_matches("a/b/c", "a/b/c")
    assert not key_matches("a/b/c", "a/b/d")
    assert key_matches("a/*/c", "a/x/c")
    assert not key_matches("a/*", "a/x/c")
    assert key_matches("a/**", "a/x/c")
    assert key_matches("a/**", "a")
    assert key_matches("zflock/r/alive/agent/*", "zflock/r/alive/agent/3")


def test_memory_transport_delivers_to_matching_subscribers_only():
    bus = MemoryBus()
    a, b = MemoryTransport(bus), MemoryTransport(bus)
    got = []
    b.subscribe("k/1", lambda key, payload: got.append((key, payload)))
    send1, send2 = a.publisher("k/1"), a.publisher("k/2")
    send1(b"x")
    send2(b"y")
    assert got == [("k/1", b"x")]
    b.close()
    send1(b"z")
    assert got == [("k/1", b"x")]


def test_memory_liveliness_reports_existing_and_dropped_tokens():
    bus = MemoryBus()
    a, b = MemoryTransport(bus), MemoryTransport(bus)
    a.declare_token("alive/agent/1")
    seen = []
    b.watch_tokens("alive/agent/*", lambda key, alive: seen.append((key, alive)))
    a.close()
    assert seen == [("alive/agent/1", True), ("alive/agent/1", False)]



@pytest.mark.processes
def test_the_seam_and_its_memory_twin_import_no_zenoh():
    # a fresh interpreter: this test process has zenoh loaded already
    probe = "import sys, zflock.agent.seam; print('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_a_memory_channel_queues_matching_payloads_in_order_and_wakes():
    from zflock.agent.seam import wake_key

    bus = MemoryBus()
    a, b = MemoryTransport(bus), MemoryTransport(bus)
    channel = b.channel("run/cmd/*")
    assert channel.try_recv() is None
    a.publisher("run/cmd/2")(b"x")
    a.publisher("run/sense/2")(b"not for it")
    a.publisher("run/cmd/1")(b"y")
    channel.wake()
    assert channel.recv() == ("run/cmd/2", b"x")
    assert channel.recv() == ("run/cmd/1", b"y")
    assert channel.recv() is None  # the wake
    channel.wake()
    a.publisher("run/cmd/3")(b"z")
    assert channel.try_recv() == ("run/cmd/3", b"z")  # try_recv skips wakes
    assert channel.try_recv() is None
    assert wake_key("run/cmd/*") == "run/cmd/wake" and wake_key("run/**") == "run/wake"
    assert key_matches("run/cmd/*", wake_key("run/cmd/*"))
    b.close()
    a.publisher("run/cmd/1")(b"after close")
    assert channel.try_recv() is None
