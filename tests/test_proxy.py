"""``zflock proxy``: UDP and TCP through the fault models, and a flocking run through it."""

import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from zflock.agent.faults import LinkFates
from tests.support import shortened, with_ctrl_c
from zflock.tools.launcher import launch_run
from zflock.tools.proxy import (
    Endpoint,
    LinkProxy,
    ProxyError,
    ProxyThread,
    parse_bandwidth,
    parse_endpoint,
    parse_fraction,
    parse_seconds,
    proxy_plan,
)
from zflock.tools.reference import run_reference
from zflock.world.scenario_file import scenario_to_toml

LOOPBACK = "127.0.0.1"


def udp_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((LOOPBACK, 0))
    return s


def free_udp_port() -> int:
    with udp_socket() as s:
        return s.getsockname()[1]


def predicted(plan, seed, n, src=1, dst=2):
    """The fates the pure model gives packets 0..n-1 of the first client's ``up`` line."""
    fates = LinkFates(seed, "net", src, dst)
    for seq in range(n):
        fates.arrive(seq, 0.001 * seq, plan)
    fates.serve_until(math.inf)
    return dict(fates.take_resolved())


def test_option_parsing():
    assert parse_seconds("20ms") == pytest.approx(0.02) and parse_seconds("0.5") == 0.5
    assert parse_fraction("10%") == pytest.approx(0.1) and parse_fraction("0.25") == 0.25
    assert parse_endpoint("udp/127.0.0.1:7447") == Endpoint("udp", LOOPBACK, 7447)
    for bad in ("udp:127.0.0.1:1", "quic/127.0.0.1:1"):
        with pytest.raises(ValueError):
            parse_endpoint(bad)
    assert parse_bandwidth("8mbit") == pytest.approx(1e6) and parse_bandwidth("64kB/s") == pytest.approx(64e3)
    assert parse_bandwidth("500kbit") == pytest.approx(62.5e3) and parse_bandwidth("1200") == 1200.0
    for bad in ("fast", "0", "-1MB", "8 mbps"):
        with pytest.raises(ProxyError, match="expected a bandwidth"):
            parse_bandwidth(bad)


def test_what_a_stream_cannot_have_is_refused_in_one_line():
    tcp, udp = Endpoint("tcp", LOOPBACK, 0), Endpoint("udp", LOOPBACK, 0)
    with pytest.raises(ProxyError, match="^--duplicate: a TCP stream has no duplicates"):
        LinkProxy(tcp, tcp, proxy_plan(duplicate=0.1))
    with pytest.raises(ProxyError, match="^--reorder: a TCP stream has no reordering"):
        LinkProxy(tcp, tcp, proxy_plan(0.01, 0.005, reorder=True))
    with pytest.raises(ProxyError, match="^--rate: a TCP stream has no packet rate limit"):
        LinkProxy(tcp, tcp, proxy_plan(rate_per_s=100.0))
    with pytest.raises(ProxyError, match="^--bandwidth: for TCP streams only"):
        LinkProxy(udp, udp, proxy_plan(), bandwidth=1e6)


def test_udp_loss_and_delay_measured_at_the_receiver_match_the_plan():
    """600 numbered, time-stamped datagrams through delay 20 ms +- 5 ms and 10 % loss: the
    receiver misses exactly the packets the model drops, and each arrives no earlier than
    planned and only a little later (scheduling)."""
    n, seed = 600, 3
    plan = proxy_plan(0.020, 0.005, 0.10, reorder=True)
    receiver = udp_socket()
    receiver.settimeout(1.0)
    arrivals = {}

    def receive():
        try:
            while True:
                data = receiver.recv(64)
                seq, sent = struct.unpack("!Id", data)
                arrivals[seq] = time.monotonic() - sent
        except socket.timeout:
            pass

    reader = threading.Thread(target=receive)
    reader.start()
    to = Endpoint("udp", LOOPBACK, receiver.getsockname()[1])
    try:
        with ProxyThread(LinkProxy(Endpoint("udp", LOOPBACK, 0), to, plan, seed)) as proxy:
            front = proxy.start()
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
                for seq in range(n):
                    sender.sendto(struct.pack("!Id", seq, time.monotonic()), (front.host, front.port))
                    time.sleep(0.001)  # pacing of the traffic under test, not synchronisation
                reader.join()
                stats = proxy.snapshot()["up"]
    finally:
        receiver.close()
    fates = predicted(plan, seed, n)
    assert set(arrivals) == {seq for seq, f in fates.items() if f.delivered}
    loss = 1 - len(arrivals) / n
    assert abs(loss - 0.10) < 4.5 * math.sqrt(0.09 / n)
    assert stats["dropped"] == {"loss": n - len(arrivals)}
    planned = [fates[seq].delays[0] for seq in arrivals]
    assert abs(sum(planned) / len(planned) - 0.020) < 4.5 * 0.01 / math.sqrt(12 * len(planned))
    assert min(arrivals[s] - fates[s].delays[0] for s in arrivals) > -0.001
    assert sum(arrivals.values()) / len(arrivals) - sum(planned) / len(planned) < 0.015


def test_tcp_turns_loss_into_delay_and_keeps_the_stream():
    """Over TCP nothing is lost: a lost segment arrives one RTO late, everything behind it
    waits, and the bytes arrive complete and in order."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind((LOOPBACK, 0))
    server.listen(1)
    server.settimeout(10)
    received = bytearray()

    def serve():
        conn, _ = server.accept()
        with conn:
            while data := conn.recv(65536):
                received.extend(data)

    thread = threading.Thread(target=serve)
    thread.start()
    payload = bytes(range(256)) * 40
    plan = proxy_plan(0.002, 0.0, 0.3)
    try:
        proxy = LinkProxy(Endpoint("tcp", LOOPBACK, 0), Endpoint("tcp", LOOPBACK, server.getsockname()[1]), plan, 1,
                          rto_s=0.05)
        with ProxyThread(proxy) as pt:
            front = pt.start()
            with socket.create_connection((front.host, front.port)) as client:
                for k in range(0, len(payload), 256):
                    client.sendall(payload[k : k + 256])
                    time.sleep(0.002)  # separate segments, so that some are "lost"
            thread.join(timeout=20)
            stats = pt.snapshot()["up"]
    finally:
        server.close()
    assert bytes(received) == payload
    assert stats["dropped"] == {} and stats["retransmitted"] > 0
    assert stats["retransmitted"] == sum(not f.delivered for f in predicted(plan, 1, stats["packets"]).values())
    assert stats["max_delay_s"] >= 0.05


def test_tcp_bandwidth_serialises_the_stream_and_pushes_back_without_loss():
    """200 kB through a 1 MB/s link with a 16 kB waiting room: every byte arrives in order,
    no earlier than the link could carry it, and the proxy never holds much more than its
    waiting room (it stops reading, so the sender's window closes instead)."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind((LOOPBACK, 0))
    server.listen(1)
    server.settimeout(10)
    received = bytearray()
    done = []

    def serve():
        conn, _ = server.accept()
        with conn:
            while data := conn.recv(65536):
                received.extend(data)
        done.append(time.monotonic())

    thread = threading.Thread(target=serve)
    thread.start()
    payload = bytes(range(256)) * 800
    buffer = 16384
    try:
        proxy = LinkProxy(Endpoint("tcp", LOOPBACK, 0), Endpoint("tcp", LOOPBACK, server.getsockname()[1]), proxy_plan(),
                          bandwidth=1e6, buffer_bytes=buffer)
        with ProxyThread(proxy) as pt:
            front = pt.start()
            with socket.create_connection((front.host, front.port)) as client:
                start = time.monotonic()
                client.sendall(payload)
            thread.join(timeout=20)
            stats = pt.snapshot()["up"]
    finally:
        server.close()
    assert bytes(received) == payload
    assert done[0] - start >= len(payload) / 1e6 - 0.02
    assert stats["dropped"] == {} and stats["bytes"] == len(payload)
    assert buffer < stats["max_queued_bytes"] <= buffer + 65535


def run_with_agent_5_behind_udp_proxy(scenario, tmp_path: Path, loss: float, seed: int, out: Path):
    """``scenario`` with agent 5 a Zenoh client whose every message crosses a UDP proxy
    (2 +- 1 ms of delay) that loses ``loss`` of the datagrams from the run's first STATUS on
    (Zenoh does not repeat route declarations: readiness has proved every route by then).
    Checks that the proxy lost its share; returns (the run's result, the proxy's statistics
    of the lossy part)."""
    source = tmp_path / "scenario.toml"
    source.write_text(scenario_to_toml(scenario))
    world_udp = f"udp/{LOOPBACK}:{free_udp_port()}"
    link = LinkProxy(Endpoint("udp", LOOPBACK, 0), parse_endpoint(world_udp), proxy_plan(0.002, 0.001), seed=seed)
    with ProxyThread(link) as proxy:
        front = proxy.start()
        lossy = []

        def on_status(status):
            if not lossy:
                lossy.append(status["tick"])
                link.set_plan(proxy_plan(0.002, 0.001, loss))
                proxy.reset_stats()

        result = launch_run(scenario, str(source), out, world_listen=(world_udp,), agent_connect={5: str(front)},
                            on_status=on_status)
        stats = proxy.snapshot()
    assert lossy, "the run ended before it reported a tick"
    packets = stats["up"]["packets"] + stats["down"]["packets"]
    dropped = sum(stats["up"]["dropped"].values()) + sum(stats["down"]["dropped"].values())
    assert packets > 150 and stats["up"]["dropped"] and stats["down"]["dropped"]
    assert abs(dropped / packets - loss) < 4.5 * math.sqrt(loss * (1 - loss) / packets)
    return result, stats


@pytest.mark.processes
def test_paper_flocking_with_an_agent_behind_a_lossy_udp_proxy(paper, tmp_path):
    """Agent 5 is a Zenoh client whose every message (sensing, commands, its and its
    neighbours' estimates) crosses a UDP proxy losing 10 % of the datagrams once the run
    is under way. Lockstep waits, so lost messages are repeated by the waiting processes:
    the run completes and still equals the reference bit for bit; the proxy's realised
    loss matches its plan."""
    scenario = shortened(paper, 1.5)
    result, stats = run_with_agent_5_behind_udp_proxy(scenario, tmp_path, 0.10, 5, tmp_path / "dist")
    assert result.ok, result.failure
    assert result.metrics["lockstep_repeats"] is True  # a lossy link in the run: lost messages are repeated
    run_reference(scenario, tmp_path / "ref")
    assert (tmp_path / "dist" / "series.npz").read_bytes() == (tmp_path / "ref" / "series.npz").read_bytes()
    assert stats["up"]["mean_delay_s"] == pytest.approx(0.002, abs=0.001)


@pytest.mark.processes
def test_proxy_command_line_reports_and_stops_on_ctrl_c():
    zflock = Path(sys.executable).with_name("zflock")
    receiver = udp_socket()
    proc = subprocess.Popen(
        with_ctrl_c([str(zflock), "proxy", "--listen", f"udp/{LOOPBACK}:0", "--to",
                     f"udp/{LOOPBACK}:{receiver.getsockname()[1]}", "--loss", "50%", "--delay", "1ms", "--stats-every", "0.2s"]),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        first = proc.stdout.readline()
        assert first.startswith("proxy udp/127.0.0.1:"), first + proc.stderr.read()
        port = int(first.split()[1].rsplit(":", 1)[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
            for k in range(40):
                sender.sendto(b"x%d" % k, (LOOPBACK, port))
        # the proxy prints its statistics every 0.2 s: stop it once they show every datagram
        deadline = time.monotonic() + 20
        for line in proc.stdout:
            if " up: 40 in" in line or time.monotonic() > deadline:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        receiver.close()
    assert proc.returncode == 0, err
    last = [ln for ln in out.splitlines() if " up: " in ln][-1]
    assert "40 in" in last


@pytest.mark.processes
def test_realtime_with_an_agent_behind_a_lossy_udp_proxy(paper, tmp_path):
    """Realtime does not wait: what the proxy loses (30 % of the datagrams once the run
    goes) is stale data. The world applies agent 5's commands older than the others'. STOP
    and REPORT, which such a link loses too, are repeated until heard: agent 5 stops with
    the others and its REPORT is in metrics.json."""
    scenario = shortened(paper, 3.0).with_clock("realtime")
    result, _ = run_with_agent_5_behind_udp_proxy(scenario, tmp_path, 0.30, 7, tmp_path / "run")
    assert result.ok, result.failure
    agents = result.metrics["realtime"]["agents"]
    assert all(agents[str(i)]["report"] is not None for i in range(1, 6))
    others = [agents[str(i)] for i in range(1, 5)]
    assert agents["5"]["command_age_s"]["mean"] > max(a["command_age_s"]["mean"] for a in others) + 0.01
    # it stopped with the run: not a STOP missed and a loop halted on until the world was gone
    assert agents["5"]["report"]["steps"] <= 1.1 * max(a["report"]["steps"] for a in others) + 3
