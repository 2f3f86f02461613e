"""The agent process: a thin lockstep loop around :func:`agent.step.agent_step`.

It subscribes to its own sensing key and its neighbours' estimate keys only, and publishes
only its own estimate and command keys. Readiness is proven before tick 0: the agent sends
HELLO on its estimate key until the run starts, and reports READY to the world once it has
heard the world's PROBE and a HELLO (or an estimate) from every neighbour.
"""

from __future__ import annotations

import os
import queue
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from agent.config import AgentConfig
from agent.lifecycle import cpu_times
from agent.step import agent_step, initial_state, outgoing_estimate
from agent.transport import Transport
from agent.wire import Codec, Keys, Kind, WireError

SENSE = "sense"
WORLD_TOKEN = "world-token"


class AgentError(RuntimeError):
    """The agent cannot go on; the message says why in one line."""


class _Silence(Exception):
    """Nothing arrived within the timeout."""


@dataclass
class AgentReport:
    """What the agent saw; ``references_received`` counts sensing messages that carried
    reference signals (v0, or the target's), which only pinned agents may get."""

    agent_id: int
    ticks: int = 0
    stop_reason: str = ""
    keys_received: set[str] = field(default_factory=set)
    references_received: int = 0
    rejected: Counter = field(default_factory=Counter)
    lockstep_cpu_start: tuple[float, float] | None = None  # cpu_times() when tick 0 began


def run_agent(
    cfg: AgentConfig,
    transport: Transport,
    *,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
    silence_timeout_s: float = 30.0,
) -> AgentReport:
    """Run one agent until the world says STOP. Raises AgentError on failure."""
    keys = Keys(cfg.run_id)
    codec = Codec(cfg.run_id, cfg.n_estimates)
    report = AgentReport(cfg.agent_id)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    me = cfg.agent_id
    neighbours = cfg.neighbours

    def deliver(source):
        def on_payload(key: str, payload: bytes) -> None:
            inbox.put((source, key, payload))

        return on_payload

    transport.subscribe(keys.sense(me), deliver(SENSE))
    for j in neighbours:
        transport.subscribe(keys.estimate(j), deliver(j))
    transport.watch_tokens(keys.alive_world(), lambda key, alive: inbox.put((WORLD_TOKEN, key, alive)))
    send_estimate = transport.publisher(keys.estimate(me))
    send_command = transport.publisher(keys.command(me))
    transport.declare_token(keys.alive_agent(me))

    # estimates[j][tick] -> Estimate; only ticks not yet used are kept
    estimates: dict[int, dict] = {j: {} for j in neighbours}
    world_seen = False

    def receive(timeout: float):
        """One decoded message (source, kind, tick, body); None when it was consumed here
        (an estimate, a token change) or rejected. Raises _Silence on timeout."""
        nonlocal world_seen
        try:
            source, key, payload = inbox.get(timeout=timeout)
        except queue.Empty:
            raise _Silence from None
        if source == WORLD_TOKEN:
            if payload:
                world_seen = True
            elif world_seen:
                raise AgentError(f"agent {me}: the world process disappeared (liveliness token dropped)")
            return None
        report.keys_received.add(key)
        try:
            kind, sender, tick, body = codec.decode(payload)
        except WireError as exc:
            report.rejected[exc.reason] += 1
            return None
        expected_sender = 0 if source == SENSE else source
        if sender != expected_sender:
            report.rejected["sender"] += 1
            return None
        if kind is Kind.ESTIMATE:
            if tick < report.ticks:
                report.rejected["stale"] += 1
            elif tick in estimates[source]:
                report.rejected["duplicate"] += 1  # the first copy of a tick wins
            else:
                estimates[source][tick] = body
            return None
        if kind is Kind.STOP:
            report.stop_reason = body
        elif kind is Kind.SENSE and (body.references is not None or body.reference_rate is not None):
            report.references_received += 1
        return source, kind, tick, body

    # --- readiness ------------------------------------------------------------------
    heard: set[int] = set()
    heard_world = False
    first = None
    deadline = time.monotonic() + ready_timeout_s
    next_send = 0.0
    hello = codec.hello(me)
    ready = codec.ready(me, os.getpid())
    while first is None:
        now = time.monotonic()
        if now >= deadline:
            missing = sorted(set(neighbours) - heard - {j for j in neighbours if estimates[j]})
            raise AgentError(
                f"agent {me}: not ready after {ready_timeout_s:g} s "
                f"(world heard: {heard_world}, neighbours not heard: {missing})"
            )
        if now >= next_send:
            send_estimate(hello)
            if heard_world and len(heard) == len(neighbours):
                send_command(ready)
            next_send = now + retry_s
        try:
            msg = receive(max(0.0, next_send - now))
        except _Silence:
            continue
        if msg is None:
            continue
        source, kind, tick, body = msg
        if kind is Kind.STOP:
            return report
        if kind is Kind.HELLO:
            heard.add(source)
        elif kind is Kind.PROBE:
            heard_world = True
        elif kind is Kind.SENSE and tick == 0:
            first = body
        else:
            continue
        heard.update(j for j in neighbours if estimates[j])
        if heard_world and len(heard) == len(neighbours):
            send_command(ready)

    # --- lockstep -------------------------------------------------------------------
    report.lockstep_cpu_start = cpu_times()
    state = initial_state(cfg, first)
    send_estimate(codec.estimate(outgoing_estimate(cfg, state, 0)))
    sensing = first
    while True:
        tick = sensing.tick
        while not all(tick in estimates[j] for j in neighbours):
            try:
                receive(silence_timeout_s)
            except _Silence:
                waiting = [j for j in neighbours if tick not in estimates[j]]
                raise AgentError(f"agent {me}: no estimate for tick {tick} from neighbours {waiting}") from None
            if report.stop_reason:
                return report
        msgs = [estimates[j].pop(tick) for j in neighbours]
        result = agent_step(
            cfg,
            state,
            sensing,
            np.stack([m.estimates for m in msgs]),
            np.stack([m.velocity for m in msgs]),
        )
        send_estimate(codec.estimate(result.estimate))
        send_command(codec.command(result.command))
        state = result.state
        report.ticks = tick + 1
        sensing = None
        while sensing is None:
            try:
                msg = receive(silence_timeout_s)
            except _Silence:
                raise AgentError(f"agent {me}: no sensing for tick {tick + 1} within {silence_timeout_s:g} s") from None
            if report.stop_reason:
                return report
            if msg is None:
                continue
            _, kind, msg_tick, body = msg
            if kind is Kind.SENSE and msg_tick == tick + 1:
                sensing = body

