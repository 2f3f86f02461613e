"""The world and agent loops in one process over the in-memory transport."""

from __future__ import annotations

import re
import threading
import time
from collections import Counter

import pytest

from tests.support import run_in_memory

from zflock.agent.heartbeat import Heartbeat
from zflock.agent.process import AgentError, run_agent
from zflock.agent.seam import MemoryBus, MemoryTransport
from zflock.agent.wire import Codec, Keys, Kind
from zflock.tools.lattice import lattice_scenario
from zflock.world.process import WorldError, run_world


def test_the_world_leaves_only_after_every_agent_has_left():
    """An agent that sees the world's liveliness token drop before the STOP takes it for a
    crash, and over Zenoh the drop can overtake the STOP; so the world must leave last."""
    scenario, _ = lattice_scenario(5, ticks=5)
    run_id = "rshutdown"
    bus = MemoryBus()
    events: list[str] = []
    reports = {}
    errors = []

    def agent(i: int) -> None:
        transport = MemoryTransport(bus)
        try:
            reports[i] = run_agent(scenario.agent_config(i, run_id), transport, silence_timeout_s=10.0)
        except Exception as exc:  # reported below
            errors.append(exc)
        finally:
            transport.close()
            events.append(f"agent {i} left")

    threads = [threading.Thread(target=agent, args=(i,), daemon=True) for i in range(1, scenario.n + 1)]
    for t in threads:
        t.start()
    world = MemoryTransport(bus)
    try:
        metrics = run_world(scenario, world, run_id, None, departure_timeout_s=10.0)
        events.append("world returned")
    finally:
        world.close()
        for t in threads:
            t.join(timeout=10.0)
    assert not errors, errors
    assert metrics["status"] == "ok" and metrics["ticks"] == scenario.ticks
    assert all(r.stop_reason == "end of run" and r.ticks == scenario.ticks for r in reports.values())
    assert events[-1] == "world returned"
    assert sorted(events[:-1]) == sorted(f"agent {i} left" for i in range(1, scenario.n + 1))


class _LossyBus(MemoryBus):
    """A bus that loses the first copy of each (key, kind, tick) in ``lose`` and counts
    what it delivers (``delivered[(key, kind, tick)]``)."""

    def __init__(self, codec: Codec, lose: set = frozenset()):
        super().__init__()
        self.codec, self.lose, self.lost = codec, set(lose), []
        self.delivered: Counter = Counter()

    def deliver(self, key: str, payload: bytes) -> None:
        kind, _, tick, _ = self.codec.decode(payload)
        if (key, kind, tick) in self.lose:
            self.lose.discard((key, kind, tick))
            self.lost.append((key, kind, tick))
            return
        self.delivered[(key, kind, tick)] += 1
        super().deliver(key, payload)


@pytest.mark.parametrize("repeats", [True, False])
def test_a_slow_agent_is_repeated_to_only_when_links_may_lose(repeats):
    """Agent 3 takes 0.1 s (five first repeat intervals) to put its commands of ticks 2 and 4.
    With repeats, the world sends the waiting tick's sensing to it again and the agents
    waiting for the next sensing repeat their command; over reliable links (repeats=False)
    nothing is sent twice, and the run is the same."""
    scenario, _ = lattice_scenario(5, ticks=6)
    run_id = "rslow"
    codec = Codec(run_id, scenario.n_estimates)
    bus = _LossyBus(codec)

    def delay(agent: int, payload: bytes) -> None:
        kind, _, tick, _ = codec.decode(payload)
        if agent == 3 and kind is Kind.COMMAND and tick in (2, 4):
            time.sleep(0.1)  # the slowness under test, not a wait for another thread

    metrics, reports, errors = run_in_memory(scenario, run_id, bus, repeats=repeats, delay_command=delay)
    assert not errors, errors
    assert metrics["status"] == "ok" and metrics["ticks"] == scenario.ticks
    assert metrics["lockstep_repeats"] is repeats
    assert all(r.ticks == scenario.ticks and r.stop_reason == "end of run" for r in reports.values())
    world_repeats = metrics["repeated_messages"]
    agent_repeats = sum(r.repeated for r in reports.values())
    if repeats:
        assert world_repeats > 0 and reports[3].repeated > 0
    else:
        assert world_repeats == 0 and agent_repeats == 0
        lockstep = {k: c for k, c in bus.delivered.items() if k[1] in (Kind.SENSE, Kind.ESTIMATE, Kind.COMMAND)}
        # a sensing to every agent, an estimate and a command from every agent per tick (and
        # the estimate of the tick after the last), each sent once
        assert len(lockstep) == 3 * scenario.n * scenario.ticks + scenario.n
        assert set(lockstep.values()) == {1}


def test_repeats_recover_lost_lockstep_messages():
    """A link that loses a sensing, an estimate and a command once: the waiting processes
    repeat them and the run completes, every tick done."""
    scenario, _ = lattice_scenario(5, ticks=8)
    run_id = "rlossy"
    keys = Keys(run_id)
    codec = Codec(run_id, scenario.n_estimates)
    j = scenario.agent_config(2, run_id).neighbours[0]
    lose = {(keys.sense(2), Kind.SENSE, 3), (keys.estimate(j), Kind.ESTIMATE, 4), (keys.command(4), Kind.COMMAND, 5)}
    bus = _LossyBus(codec, lose)
    metrics, reports, errors = run_in_memory(scenario, run_id, bus, repeats=True)
    assert sorted(bus.lost) == sorted(lose)
    assert not errors, errors
    assert metrics["status"] == "ok" and metrics["ticks"] == scenario.ticks
    assert all(r.ticks == scenario.ticks for r in reports.values())


def test_without_repeats_a_lost_message_is_waited_for_until_the_silence_timeout():
    """Why a lossy link needs repeats: without them a lost sensing stalls the run until the
    silence timeout, which then names the agent whose command never came."""
    scenario, _ = lattice_scenario(5, ticks=8)
    run_id = "rstall"
    keys = Keys(run_id)
    bus = _LossyBus(Codec(run_id, scenario.n_estimates), {(keys.sense(2), Kind.SENSE, 3)})
    result, _, _ = run_in_memory(scenario, run_id, bus, repeats=False, silence_s=1.0)
    assert isinstance(result, WorldError)
    assert re.search(r"tick 3: no command from agents \[2\] within 1 s", str(result))


@pytest.mark.parametrize("at", ["readiness", "tick 3", "departures"])
def test_an_exception_through_the_world_stops_its_heartbeat_before_the_transport_closes(at, monkeypatch):
    """SIGTERM arrives as SystemExit anywhere, also while the agents leave: the heartbeat
    thread must be stopped before the transport undeclares the publisher it beats on (a beat
    racing the undeclare failed it, the close stopped there, and what stayed declared kept
    the process from exiting)."""
    scenario, _ = lattice_scenario(3, ticks=10)
    run_id = "rinterrupted"
    bus = MemoryBus()
    keys = Keys(run_id)
    codec = Codec(run_id, scenario.n_estimates)
    agents = []
    if at != "readiness":
        for i in range(1, scenario.n + 1):
            t = threading.Thread(target=_agent_until_stopped, args=(scenario, run_id, bus, i), daemon=True)
            t.start()
            agents.append(t)
    world = MemoryTransport(bus)
    publisher = world.publisher

    def interrupting_publisher(key: str):
        put = publisher(key)
        if key != keys.sense(1):
            return put

        def sense(payload: bytes) -> None:
            kind, _, tick, _ = codec.decode(payload)
            if (at == "readiness" and kind is Kind.PROBE) or (at == "tick 3" and kind is Kind.SENSE and tick == 3):
                raise SystemExit(143)
            put(payload)

        return sense

    world.publisher = interrupting_publisher
    beats: list[Heartbeat] = []

    class WorldHeartbeat(Heartbeat):
        def start(self):
            beats.append(self)
            return super().start()

    monkeypatch.setattr("zflock.world.process.Heartbeat", WorldHeartbeat)
    if at == "departures":
        def interrupted(*args) -> None:
            raise SystemExit(143)  # while the world waits for its agents to leave

        monkeypatch.setattr("zflock.world.process._await_departures", interrupted)
    try:
        with pytest.raises(SystemExit):
            run_world(scenario, world, run_id, None, departure_timeout_s=1.0, silence_timeout_s=5.0)
        assert len(beats) == 1 and not beats[0].running
    finally:
        world.close()
        for t in agents:
            t.join(timeout=20.0)


def _agent_until_stopped(scenario, run_id: str, bus: MemoryBus, i: int) -> None:
    transport = MemoryTransport(bus)
    try:
        run_agent(scenario.agent_config(i, run_id), transport, silence_timeout_s=2.0, world_frozen_s=2.0)
    except AgentError:
        pass  # the world went silent: expected here
    finally:
        transport.close()
