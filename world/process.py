"""The world process: owns simulated time in lockstep, senses, integrates, records.

Tick k+1 starts only after every agent's command of tick k has arrived. Before tick 0 the
world PROBEs every agent's sensing key until that agent answers READY (which it does only
once it has heard the world and all its neighbours): when all are READY, every route of the
run is proven to exist.
"""

from __future__ import annotations

import os
import queue
import time
from collections import Counter
from pathlib import Path

import numpy as np

from agent.faults import Faults, fault_ledger, run_links
from agent.inbox import CommandInbox, applied_commands
from agent.lifecycle import RETRY_CAP_S, cpu_since, cpu_times
from agent.lifecycle import Presence
from agent.transport import Transport
from agent.wire import Codec, Keys, Kind, WireError
from world.model import WorldModel
from world.live_faults import LiveFaults
from world.record import Recorder, edge_distance_errors, prepare_run_folder, write_results
from world.scenario import Scenario

TOKEN = "token"
CONTROL = "control"


class WorldError(RuntimeError):
    """The run cannot go on; the message says why in one line."""


class _Silence(Exception):
    pass


def run_world(
    scenario: Scenario,
    transport: Transport,
    run_id: str,
    out: Path | None,
    *,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
    silence_timeout_s: float = 30.0,
    status_every_s: float = 0.25,
    departure_timeout_s: float = 10.0,
    repeat_s: float = 0.02,
    token_grace_s: float = 1.0,
) -> dict:
    """Run the world of ``scenario``; returns the metrics (also written to ``out``).

    While it waits for commands it sends the tick's sensing again ``repeat_s`` after
    sending it to the agents it has not heard (then at doubling intervals up to
    ``RETRY_CAP_S``, as the PROBE of the handshake), and it repeats STOP until the agents have left: over a lossy
    link a lost message is repeated, not waited for forever (receivers key by tick)."""
    keys = Keys(run_id)
    codec = Codec(run_id, scenario.n_estimates)
    n = scenario.n
    if out is not None:
        scenario = prepare_run_folder(out, scenario, run_id, scenario.clock)
    world = WorldModel(scenario)
    recorder = Recorder(world, out)
    faults = Faults(scenario.faults, scenario.dt, scenario.seed)
    command_inbox = CommandInbox(n, faults)
    live = LiveFaults(faults, n)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    rejected: Counter = Counter()
    agent_ids = range(1, n + 1)

    for i in agent_ids:
        transport.subscribe(keys.command(i), lambda key, payload, i=i: inbox.put((i, payload)))
    transport.watch_tokens(keys.alive_agents(), lambda key, alive: inbox.put((TOKEN, (key, alive))))
    transport.subscribe(keys.fault_requests(), lambda key, payload: inbox.put((CONTROL, payload)))
    send_sense = {i: transport.publisher(keys.sense(i)) for i in agent_ids}
    send_status = transport.publisher(keys.status())
    send_change = transport.publisher(keys.fault_changes())
    send_reply = transport.publisher(keys.fault_replies())
    transport.declare_token(keys.alive_world())

    alive: set[int] = set()
    presence = Presence(token_grace_s)
    ready: dict[int, int] = {}

    def check_presence() -> None:
        gone = presence.gone(time.monotonic())
        if gone is not None:
            raise WorldError(f"agent {gone} disappeared (liveliness token dropped, silent for {token_grace_s:g} s)")

    def receive(timeout: float):
        check_presence()
        try:
            source, payload = inbox.get(timeout=presence.wait_limit(timeout, time.monotonic()))
        except queue.Empty:
            check_presence()
            raise _Silence from None
        if source == TOKEN:
            key, is_alive = payload
            agent = int(key.rsplit("/", 1)[1])
            if is_alive:
                alive.add(agent)
                presence.heard(agent)
            elif agent in alive:
                alive.discard(agent)
                presence.dropped(agent, time.monotonic())
            return None
        try:
            kind, sender, tick, body = codec.decode(payload)
        except WireError as exc:
            rejected[exc.reason] += 1
            return None
        if source == CONTROL:
            if kind is Kind.FAULT_REQUEST:
                done = live.answered(body[0])
                if done is not None:  # a repeated request whose reply was lost
                    send_reply(codec.fault_reply(body[0], done))
                else:
                    live.request(body)
            return None
        if sender != source:
            rejected["sender"] += 1
            return None
        presence.heard(sender)
        return kind, sender, tick, body

    start = time.perf_counter()
    failure = None
    tick = -1
    try:
        # --- readiness ------------------------------------------------------------
        probe = codec.probe()
        deadline = time.monotonic() + ready_timeout_s
        next_send = 0.0
        retry = retry_s
        while len(ready) < n:
            now = time.monotonic()
            if now >= deadline:
                missing = [i for i in agent_ids if i not in ready]
                raise WorldError(f"not ready after {ready_timeout_s:g} s: agents {missing} never reported READY")
            if now >= next_send:
                for i in agent_ids:
                    if i not in ready:
                        send_sense[i](probe)
                next_send = now + retry
                retry = min(2.0 * retry, RETRY_CAP_S)
            try:
                msg = receive(max(0.0, next_send - now))
            except _Silence:
                continue
            if msg is not None and msg[0] is Kind.READY:
                ready[msg[1]] = msg[3]
        ready_s = time.perf_counter() - start
        ready_at = time.time()  # wall clock: a launcher can tell its own start-up to readiness

        # --- lockstep -------------------------------------------------------------
        loop_start = time.perf_counter()
        loop_cpu_start = cpu_times()
        last_status = loop_start
        # commands[i - 1][tick]: agent i's commands from the one applied last on
        commands: list[dict[int, object]] = [{} for _ in agent_ids]
        repeated = 0  # copies of commands already received

        def distribute(from_tick: int, plan_toml: str) -> None:
            """Send a change to every agent until each has acknowledged it."""
            change = codec.fault_change(from_tick, plan_toml)
            acked: set[int] = set()
            silent_until = time.monotonic() + silence_timeout_s
            while len(acked) < n:
                send_change(change)
                try:
                    msg = receive(repeat_s)
                except _Silence:
                    if time.monotonic() >= silent_until:
                        raise WorldError(f"tick {from_tick}: agents {sorted(set(agent_ids) - acked)} "
                                         f"did not acknowledge a fault change within {silence_timeout_s:g} s")
                    continue
                if msg is not None and msg[0] is Kind.FAULT_ACK and msg[2] == from_tick:
                    acked.add(msg[1])

        for tick in range(scenario.ticks):
            for request in live.due(tick):
                reply, change = live.decide(request, tick)
                if change is not None:
                    distribute(*change)
                send_reply(codec.fault_reply(request[0], reply))
            sent = {i: codec.sense(sensing) for i, sensing in zip(agent_ids, world.sense_all(tick))}
            for i, payload in sent.items():
                send_sense[i](payload)
            silent_until = time.monotonic() + silence_timeout_s
            waiting = sum(tick not in c for c in commands)
            repeat_after = repeat_s
            next_repeat = time.monotonic() + repeat_after  # by the clock: traffic must not defer it
            while waiting:
                now = time.monotonic()
                if now >= next_repeat:
                    for i in agent_ids:
                        if tick not in commands[i - 1]:
                            send_sense[i](sent[i])
                    repeat_after = min(2.0 * repeat_after, RETRY_CAP_S)
                    next_repeat = now + repeat_after
                try:
                    msg = receive(max(0.0, min(next_repeat, silent_until) - now))
                except _Silence:
                    if time.monotonic() >= silent_until:
                        missing = [i for i in agent_ids if tick not in commands[i - 1]]
                        raise WorldError(f"tick {tick}: no command from agents {missing} within {silence_timeout_s:g} s")
                    continue
                if msg is None:
                    continue
                kind, sender, msg_tick, body = msg
                if kind is Kind.COMMAND and msg_tick == tick and tick not in commands[sender - 1]:
                    commands[sender - 1][tick] = body
                    waiting -= 1
                    silent_until = time.monotonic() + silence_timeout_s
                elif kind is Kind.COMMAND:
                    repeated += 1  # agents repeat their last command while they wait
            ordered = [c[tick] for c in commands]
            use = command_inbox.at(tick)
            inputs = world.inputs_of(applied_commands(ordered, use, commands))
            for i, seq in enumerate(use):
                commands[i] = {t: c for t, c in commands[i].items() if seq is None or t >= seq}
            recorder.record(tick, ordered, inputs)
            world.advance(inputs)
            now = time.perf_counter()
            if now - last_status >= status_every_s:
                send_status(codec.status(tick, _status(recorder, tick, scenario.ticks, (tick + 1) / (now - loop_start))))
                last_status = now
        loop_s = time.perf_counter() - loop_start
        loop_cpu = cpu_since(loop_cpu_start)
    except WorldError as exc:
        failure = str(exc)
    finally:
        reason = failure or "end of run"
        stop = codec.stop(tick, reason)
        for i in agent_ids:
            send_sense[i](stop)
        for request in live.pending:
            send_reply(codec.fault_reply(request[0], {"error": f"the run ended at tick {tick} before tick {request[3]}"}))
        recorder.close()

    _await_departures(inbox, alive, departure_timeout_s, repeat_s, lambda i: send_sense[i](stop))

    if failure is not None:
        if recorder.count > 0:
            write_results(out, scenario, recorder, {"status": "failed", "failure": failure})
        raise WorldError(failure)
    extra = {
        "status": "ok",
        "clock": scenario.clock,
        "run_id": run_id,
        "ready_s": ready_s,
        "ready_at_unix_s": ready_at,
        "loop_wall_s": loop_s,
        "ticks_per_s": scenario.ticks / loop_s,
        "loop_cpu_s": loop_cpu,
        "speedup_over_realtime": scenario.duration / loop_s,
        "rejected_messages": dict(rejected),
        "repeated_messages": repeated,
        "processes": [{"role": "world", "pid": os.getpid(), "cpu_s": time.process_time()}]
        + [{"role": f"agent {i}", "pid": ready[i]} for i in agent_ids],
    }
    if faults.active:
        extra["faults"] = fault_ledger(faults, run_links(n, scenario.edges), scenario.ticks)
    return write_results(out, scenario, recorder, extra)


def _await_departures(inbox: queue.SimpleQueue, alive: set[int], timeout_s: float, repeat_s: float, resend) -> None:
    """Return once every agent that announced itself has left (its liveliness token is
    gone; agents leave on STOP), or after ``timeout_s``; STOP goes again (``resend(i)``) to
    the agents still there every ``repeat_s``, since on a lossy link it can be lost.

    The world leaves last: an agent that sees the world's token drop treats it as the world
    dying, and over Zenoh that drop can overtake the STOP sent just before it."""
    deadline = time.monotonic() + timeout_s
    while alive:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        try:
            source, payload = inbox.get(timeout=min(repeat_s, remaining))
        except queue.Empty:
            for i in alive:
                resend(i)
            continue
        if source == TOKEN:
            key, is_alive = payload
            (alive.add if is_alive else alive.discard)(int(key.rsplit("/", 1)[1]))


def _status(recorder: Recorder, tick: int, ticks: int, rate: float) -> dict:
    d = edge_distance_errors(recorder.world.scenario, recorder.poses[tick])
    # observer 0 is a velocity in both laws (v0, v_T)
    obs = recorder.estimate_errors(slice(tick, tick + 1))[0, :, 0, :]
    status = {
        "tick": tick,
        "ticks": ticks,
        "t": float(recorder.t[tick]),
        "ticks_per_s": rate,
        "max_distance_error_m": float(np.abs(d).max()),
        "max_heading_error_rad": float(np.abs(recorder.heading_errors[tick]).max()),
        "max_observer_error_mps": float(np.linalg.norm(obs, axis=-1).max()),
    }
    if recorder.target is not None:
        status["target_error_m"] = float(np.hypot(*recorder.references[tick, 1]))
    return status
