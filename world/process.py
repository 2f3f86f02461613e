"""The world process: owns simulated time in lockstep, senses, integrates, records.

Tick k+1 starts only after every agent's command of tick k has arrived. Before tick 0 the
world PROBEs every agent's sensing key until that agent answers READY (which it does only
once it has heard the world and all its neighbours): when all are READY, every route of the
run is proven to exist.

Liveness (agent/heartbeat.py, judged by agent/liveness.py): every agent beats from a thread;
an agent whose token dropped and whose heartbeat stopped has crashed, one whose heartbeat
stopped is frozen. The
scenario's ``[liveness]`` policy then ends the run (``abort``) or goes on without the agent
(``continue``): the world chooses the tick L it is absent from (the tick whose commands it
is collecting), holds that robot still from L on, announces L to every agent (they leave it
out of their sums from L + 1, see :func:`agent.inbox.without_lost`) and records the loss.
"""

from __future__ import annotations

import os
import queue
import time
from collections import Counter
from pathlib import Path

import numpy as np

from zflock.agent.faults import Faults, fault_ledger, run_links
from zflock.agent.heartbeat import CHECK_EVERY_S, GONE_AFTER_S, Heartbeat, running_here
from zflock.agent.inbox import CommandInbox, accept, applied_commands, still_command
from zflock.agent.lifecycle import cpu_since, cpu_times
from zflock.agent.liveness import LivenessEvent, PeerWatch
from zflock.agent.readiness import Backoff, probe_until_ready, resend_until
from zflock.agent.transport import Transport
from zflock.agent.wire import Codec, Keys, Kind
from zflock.world.model import WorldModel
from zflock.world.live_faults import LiveFaults
from zflock.world.record import Recorder, edge_distance_errors, prepare_run_folder, write_results
from zflock.world.scenario import Scenario

TOKEN = "token"
CONTROL = "control"


class WorldError(RuntimeError):
    """The run cannot go on; the message says why in one line."""


class _Silence(Exception):
    pass


class _Lost(Exception):
    def __init__(self, events: list[LivenessEvent]):
        super().__init__(", ".join(e.line(f"agent {e.peer}") for e in events))
        self.events = events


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
    repeats: bool = True,
) -> dict:
    """Run the world of ``scenario``; returns the metrics (also written to ``out``).

    While it waits for commands it sends the tick's sensing again ``repeat_s`` (or twice its
    usual wait for a tick's commands, if longer) after sending it to the agents it has not
    heard (then at doubling intervals up to
    ``RETRY_CAP_S`` (agent.readiness), as the PROBE of the handshake), and it repeats STOP until the agents have left: over a lossy
    link a lost message is repeated, not waited for forever (receivers key by tick).
    ``repeats=False`` sends a tick's sensing once: for a run whose every link is reliable
    (TCP or TLS, reliable publishers, proven by the handshake before tick 0), where a repeat
    only costs the agents CPU. (The handshake, fault changes and STOP are sent again either way.)"""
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
    rejected: Counter = Counter()
    agent_ids = range(1, n + 1)
    send_beat = transport.publisher(keys.world_beat())
    beat = codec.heartbeat(0)
    heartbeat = Heartbeat(lambda: send_beat(beat))
    # commands wait in one channel for the loop's thread; the rare inputs (tokens, fault
    # requests) come by callback and wake it (heartbeat.alarm also keeps its deadlines)
    commands_in = transport.channel(keys.commands())
    sender_of = {keys.command(i): i for i in agent_ids}
    rare: queue.SimpleQueue = queue.SimpleQueue()

    def rare_input(item) -> None:
        rare.put(item)
        heartbeat.alarm.interrupt()

    def rare_waiting() -> bool:
        return not rare.empty()

    transport.watch_tokens(keys.alive_agents(), lambda key, alive: rare_input((TOKEN, (key, alive))))
    transport.subscribe(keys.fault_requests(), lambda key, payload: rare_input((CONTROL, payload)))
    ready: dict[int, int] = {}  # agent -> its pid (READY)
    # an agent process on this host that is not stopped is slow, not frozen
    liveness = PeerWatch(agent_ids, crash_after_s=GONE_AFTER_S, frozen_after_s=scenario.liveness.frozen_after_s,
                         corroborate=True, vouch=lambda agent: running_here(ready.get(agent)),
                         check_every_s=CHECK_EVERY_S)
    lost: dict[int, int] = {}  # agent -> the first tick it is absent from (policy "continue")

    # a heartbeat is one constant message per agent: compared, not decoded (it is frequent)
    beats = {keys.agent_beat(i): (i, codec.heartbeat(i)) for i in agent_ids}

    def on_beat(key: str, payload: bytes) -> None:
        agent, expected = beats.get(key, (None, None))
        if payload == expected and agent not in lost:
            liveness.heard(agent, time.monotonic())

    transport.subscribe(keys.agent_beats(), on_beat)
    send_sense = {i: transport.publisher(keys.sense(i)) for i in agent_ids}
    send_status = transport.publisher(keys.status())
    send_change = transport.publisher(keys.fault_changes())
    send_reply = transport.publisher(keys.fault_replies())
    heartbeat.start()
    # stopped on every way out (SIGTERM arrives as SystemExit anywhere, also while the agents
    # leave): the thread must not beat on while the transport closes its publishers under it
    try:
        transport.declare_token(keys.alive_world())

        alive: set[int] = set()
        losses: list[dict] = []  # what metrics.json records of each loss

        def check_liveness() -> None:
            events = liveness.check(time.monotonic())
            if events:
                for e in events:
                    liveness.forget(e.peer)
                raise _Lost(events)

        def next_input(timeout: float):
            """``(source, payload)``: a rare input first, else a command (source: its agent, None
            for a key of no agent) within ``timeout`` s, shortened for the liveness judge's next
            look (asked only when nothing is queued: it looks at every agent); None when nothing came."""
            if not rare.empty():
                return rare.get()
            got = commands_in.try_recv() or heartbeat.alarm.receive(
                commands_in, liveness.wait_limit(timeout, time.monotonic()), rare_waiting)
            if got is not None:
                return sender_of.get(got[0]), got[1]
            return rare.get() if not rare.empty() else None

        def receive(timeout: float):
            check_liveness()
            got = next_input(timeout)
            if got is None:
                check_liveness()
                raise _Silence
            source, payload = got
            if source is None:
                rejected["key"] += 1  # a put on a command key of no agent of the run
                return None
            if source == TOKEN:
                key, is_alive = payload
                agent = Keys.agent_of(key)
                if agent in lost:
                    return None
                if is_alive:
                    alive.add(agent)
                    liveness.token(agent, True, time.monotonic())
                elif agent in alive:
                    alive.discard(agent)
                    liveness.token(agent, False, time.monotonic())
                return None
            msg = accept(codec, payload, None if source == CONTROL else source, rejected)
            if msg is None:
                return None
            kind, sender, tick, body = msg
            if source == CONTROL:
                if kind is Kind.FAULT_REQUEST:
                    done = live.answered(body[0])
                    if done is not None:  # a repeated request whose reply was lost
                        send_reply(codec.fault_reply(body[0], done))
                    else:
                        live.request(body)
                return None
            if sender in lost:
                return None
            liveness.heard(sender, time.monotonic())  # its data are beats too (it beats only when quiet)
            return msg

        def record_loss(events: list[LivenessEvent], tick: int) -> str:
            """Record the losses of agents found at ``tick``; returns the report line."""
            # silent_s bounds the detection latency: the agent died after its last heartbeat
            losses.extend({"agent": e.peer, "tick": tick, **e.to_dict()} for e in events)
            return "; ".join(f"{e.line(f'agent {e.peer}')}: lost at tick {tick}" for e in events)

        announcements: list[bytes] = []  # every AGENT_LOST sent, repeated with the sensing

        def go_on_without(events: list[LivenessEvent], tick: int) -> None:
            """Policy "continue": the agents of ``events`` are absent from ``tick`` on. Raises
            WorldError under "abort", or when no agent would be left."""
            line = record_loss(events, tick)
            if scenario.liveness.on_agent_loss != "continue" or len(lost) + len(events) >= n:
                raise WorldError(line)
            for e in events:
                j, why = e.peer, e.line(f"agent {e.peer}")
                lost[j] = tick
                alive.discard(j)
                last_estimates[j] = previous[j - 1].estimates if previous else np.zeros((scenario.n_estimates, 2))
                announcements.append(codec.agent_lost(j, tick, why))
                for i in agent_ids:
                    if i not in lost:
                        send_sense[i](announcements[-1])
                send_sense[j](codec.stop(tick, f"dropped from the run at tick {tick}: {why}"))
                print(f"world: {why}: lost at tick {tick}: going on without it (held still from tick {tick})", flush=True)
            send_status(codec.status(tick, {"tick": tick, "ticks": scenario.ticks, "lost_agents": sorted(lost)}))

        last_estimates: dict[int, np.ndarray] = {}
        previous: list | None = None  # the commands of the last tick done

        start = time.perf_counter()
        failure = None
        tick = -1
        try:
            # --- readiness ------------------------------------------------------------
            probe = codec.probe()

            def take_ready(timeout: float) -> None:
                try:
                    msg = receive(timeout)
                except _Silence:
                    return
                if msg is not None and msg[0] is Kind.READY:
                    ready[msg[1]] = msg[3]

            missing = probe_until_ready(agent_ids, ready, lambda i: send_sense[i](probe), take_ready, Backoff(retry_s),
                                        time.monotonic() + ready_timeout_s)
            if missing:
                raise WorldError(f"not ready after {ready_timeout_s:g} s: agents {missing} never reported READY")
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

                def take_ack(timeout: float) -> None:
                    try:
                        msg = receive(timeout)
                    except _Lost as exc:
                        go_on_without(exc.events, tick)
                        return
                    except _Silence:
                        return
                    if msg is not None and msg[0] is Kind.FAULT_ACK and msg[2] == from_tick:
                        acked.add(msg[1])

                if not resend_until(lambda: len(acked | set(lost)) >= n, lambda: send_change(change), take_ack,
                                    Backoff(repeat_s), time.monotonic() + silence_timeout_s):
                    raise WorldError(f"tick {from_tick}: agents {sorted(set(agent_ids) - acked - set(lost))} "
                                     f"did not acknowledge a fault change within {silence_timeout_s:g} s")

            def waiting_for(tick: int) -> int:
                """How many agents still in the run have not sent their command of ``tick``."""
                return sum(tick not in commands[i - 1] for i in agent_ids if i not in lost)

            typical_wait = 0.0  # smoothed wall time from a tick's sensing to its last command, s
            liveness.start(time.monotonic())
            for tick in range(scenario.ticks):
                for request in live.due(tick):
                    reply, change = live.decide(request, tick)
                    if change is not None:
                        distribute(*change)
                    send_reply(codec.fault_reply(request[0], reply))
                sent = {i: codec.sense(sensing) for i, sensing in zip(agent_ids, world.sense_all(tick)) if i not in lost}
                for i, payload in sent.items():
                    send_sense[i](payload)
                heartbeat.mark()  # every agent still in the run was just sent its sensing
                now = now_sent = time.monotonic()
                for i in sent:
                    liveness.expect(i, now)
                silent_until = time.monotonic() + silence_timeout_s
                waiting = waiting_for(tick)
                repeat = Backoff(repeat_s) if repeats else None
                if repeat is not None:
                    # by the clock (traffic must not defer it), and no sooner than twice the usual
                    # wait: a repeat the agents are merely slow to answer costs each of them CPU
                    repeat.restart(time.monotonic(), max(repeat_s, 2.0 * typical_wait))
                while waiting:
                    now = time.monotonic()
                    if repeat is not None and repeat.due(now):
                        for i in agent_ids:
                            if tick not in commands[i - 1] and i not in lost:
                                for payload in announcements:
                                    send_sense[i](payload)
                                send_sense[i](sent[i])
                        repeat.sent(now)
                    try:
                        msg = receive(silent_until - now if repeat is None else repeat.wait(now, silent_until))
                    except _Lost as exc:
                        go_on_without(exc.events, tick)
                        waiting = waiting_for(tick)
                        continue
                    except _Silence:
                        if time.monotonic() >= silent_until:
                            missing = [i for i in agent_ids if tick not in commands[i - 1] and i not in lost]
                            raise WorldError(f"tick {tick}: no command from agents {missing} "
                                             f"within {silence_timeout_s:g} s")
                        continue
                    if msg is None:
                        continue
                    kind, sender, msg_tick, body = msg
                    if (kind is Kind.COMMAND and msg_tick == tick and tick not in commands[sender - 1]
                            and sender not in lost):
                        commands[sender - 1][tick] = body
                        liveness.rest(sender)
                        waiting -= 1
                        silent_until = time.monotonic() + silence_timeout_s
                    elif kind is Kind.COMMAND:
                        repeated += 1  # agents repeat their last command while they wait
                typical_wait += 0.1 * ((time.monotonic() - now_sent) - typical_wait)
                ordered = [still_command(i, tick, last_estimates[i]) if i in lost else commands[i - 1][tick]
                           for i in agent_ids]
                use = [None if i in lost else seq for i, seq in zip(agent_ids, command_inbox.at(tick))]
                inputs = world.inputs_of(applied_commands(ordered, use, commands))
                previous = ordered
                for i, seq in enumerate(use):
                    commands[i] = {t: c for t, c in commands[i].items() if seq is None or t >= seq}
                recorder.record(tick, ordered, inputs)
                world.advance(inputs)
                now = time.perf_counter()
                if now - last_status >= status_every_s:
                    status = status_of(recorder, tick, scenario.ticks, (tick + 1) / (now - loop_start))
                    send_status(codec.status(tick, status | ({"lost_agents": sorted(lost)} if lost else {})))
                    last_status = now
            loop_s = time.perf_counter() - loop_start
            loop_cpu = cpu_since(loop_cpu_start)
        except _Lost as exc:  # before the run ticks, or while the last change is distributed
            failure = record_loss(exc.events, tick)
        except WorldError as exc:
            failure = str(exc)
        finally:
            reason = failure or "end of run"
            stop = codec.stop(tick, reason)
            for i in agent_ids:
                send_sense[i](stop)
            for request in live.pending:
                why = f"the run ended at tick {tick} before tick {request[3]}"
                send_reply(codec.fault_reply(request[0], {"error": why}))
            recorder.close()

        # a lost agent (a frozen one keeps its token for the Zenoh lease) is not waited for
        alive.difference_update(loss["agent"] for loss in losses)
        _await_departures(rare, alive, departure_timeout_s, repeat_s, lambda i: send_sense[i](stop))
    finally:
        heartbeat.stop()

    if failure is not None:
        if recorder.count > 0:
            write_results(out, scenario, recorder, {"status": "failed", "failure": failure, "lost_agents": losses})
        raise WorldError(failure)
    extra = metrics_header(scenario.clock, run_id, ready_s, loop_s, scenario, rejected, ready) | {
        "ready_at_unix_s": ready_at,
        "loop_cpu_s": loop_cpu,
        "repeated_messages": repeated,
        "lockstep_repeats": repeats,  # False: the run's links were reliable, nothing was repeated
        "on_agent_loss": scenario.liveness.on_agent_loss,
        "lost_agents": losses,
    }
    if faults.active:
        extra["faults"] = fault_ledger(faults, run_links(n, scenario.edges), scenario.ticks)
    return write_results(out, scenario, recorder, extra)


def _await_departures(rare: queue.SimpleQueue, alive: set[int], timeout_s: float, repeat_s: float, resend) -> None:
    """Return once every agent that announced itself has left (its liveliness token is
    gone; agents leave on STOP), or after ``timeout_s``; STOP goes again (``resend(i)``) to
    the agents still there, backing off from ``repeat_s``, since on a lossy link it can be lost.

    The world leaves last: an agent that sees the world's token drop treats it as the world
    dying, and over Zenoh that drop can overtake the STOP sent just before it."""
    def take(timeout: float) -> None:
        try:
            source, payload = rare.get(timeout=timeout)
        except queue.Empty:
            return
        if source == TOKEN:
            key, is_alive = payload
            (alive.add if is_alive else alive.discard)(Keys.agent_of(key))

    def stop_again() -> None:
        for i in list(alive):
            resend(i)

    backoff = Backoff(repeat_s)
    backoff.sent(time.monotonic())  # STOP was just sent to all
    resend_until(lambda: not alive, stop_again, take, backoff, time.monotonic() + timeout_s)


def metrics_header(clock: str, run_id: str, ready_s: float, loop_s: float, scenario: Scenario, rejected: Counter,
                   pids: dict[int, int]) -> dict:
    """The fields that metrics.json of a run of either clock begins with: ``ready_s`` and
    ``loop_s`` are the handshake's and the loop's wall time, s; ``pids`` agent -> pid."""
    return {
        "status": "ok",
        "clock": clock,
        "run_id": run_id,
        "ready_s": ready_s,
        "loop_wall_s": loop_s,
        "ticks_per_s": scenario.ticks / loop_s,
        "speedup_over_realtime": scenario.duration / loop_s,
        "rejected_messages": dict(rejected),
        "processes": [{"role": "world", "pid": os.getpid(), "cpu_s": time.process_time()}]
        + [{"role": f"agent {i}", "pid": pid} for i, pid in sorted(pids.items())],
    }


def status_of(recorder: Recorder, tick: int, ticks: int, rate: float) -> dict:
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
