"""The agent process: a thin lockstep loop around :func:`agent.step.agent_step`.

It subscribes to its own sensing key, its neighbours' estimate keys (both through channels
it takes from on its own thread, :meth:`agent.seam.Transport.channel`) and the run's
fault-change key only, and publishes only its own estimate and command keys. Readiness is proven before tick 0: the agent sends
HELLO on its estimate key until the run starts, and reports READY to the world once it has
heard the world's PROBE and a HELLO (or an estimate) from every neighbour.

Liveness (agent/heartbeat.py, judged by agent/liveness.py): the agent beats from a thread and
judges the world by its token and heartbeat; when the world has crashed or is frozen it
commands (v, w) = (0, 0) and ends. When the
world announces a neighbour lost (AGENT_LOST, absent from tick L), the agent stops waiting
for its estimates and leaves it out of its sums from tick L + 1.
"""

from __future__ import annotations

import os
import queue
import sys
import time
from collections import deque
from dataclasses import dataclass, field

from zflock.agent.config import AgentConfig
from zflock.agent.faults import FaultPlanError, Faults, apply_change
from zflock.agent.heartbeat import CHECK_EVERY_S, GONE_AFTER_S, Heartbeat
from zflock.agent.inbox import (
    AgentInbox, Received, accept, frozen_beat, neighbour_arrays, sensing_for, still_command, without_lost,
)
from zflock.agent.lifecycle import cpu_times
from zflock.agent.liveness import PeerWatch
from zflock.agent.readiness import Backoff, resend_until
from zflock.agent.step import create_agent_step, initial_state, outgoing_estimate
from zflock.agent.transport import Transport
from zflock.agent.wire import WORLD_ID, Codec, Keys, Kind

SENSE = "sense"
WORLD_TOKEN = "world-token"
CHANGE = "fault-change"
# A world that beats no more is frozen after this long: the agent commands (v, w) = (0, 0)
# and ends (a crashed world, token dropped and heartbeat silent, is found in GONE_AFTER_S).
WORLD_FROZEN_S = 2.0


class AgentError(RuntimeError):
    """The agent cannot go on; the message says why in one line."""


class _Silence(Exception):
    """Nothing arrived within the timeout."""


@dataclass
class AgentReport(Received):
    """What the lockstep agent saw and did."""

    ticks: int = 0
    repeated: int = 0  # copies of messages already held or used (lockstep repeats them)
    lockstep_cpu_start: tuple[float, float] | None = None  # cpu_times() when tick 0 began
    lost: list[dict] = field(default_factory=list)  # agents the world announced lost, as heard


def run_agent(
    cfg: AgentConfig,
    transport: Transport,
    *,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
    silence_timeout_s: float = 30.0,
    repeat_s: float = 0.02,
    repeats: bool = True,
    faults: Faults | None = None,
    world_frozen_s: float = WORLD_FROZEN_S,
) -> AgentReport:
    """Run one agent until the world says STOP. Raises AgentError on failure.

    ``faults`` is the run's fault plan (default none): it decides which of the received
    messages the agent uses (:mod:`zflock.agent.inbox`); the agent still waits for exactly the
    messages it uses, so the run stays deterministic. While it waits, it sends its last two
    estimates and its last command again ``repeat_s`` after sending them (or twice its usual
    tick time, if longer), then at doubling intervals up to ``RETRY_CAP_S`` (agent.readiness; so do the
    handshake's HELLO and READY): over a lossy link (Zenoh over
    UDP) a lost lockstep message is repeated instead of waited for forever; receivers key
    messages by tick, so a repeat changes nothing. (Under a fault plan that delays
    estimates by D ticks a receiver may need an older one than these: combine such plans
    with a lossless transport.) ``repeats=False`` repeats nothing: for a run whose every link
    is reliable (TCP or TLS, reliable publishers, proven by the handshake before tick 0), where
    nothing is lost and a repeat only costs its receivers CPU."""
    keys = Keys(cfg.run_id)
    codec = Codec(cfg.run_id, cfg.n_estimates)
    report = AgentReport(cfg.agent_id)
    me = cfg.agent_id
    neighbours = cfg.neighbours
    send_estimate = transport.publisher(keys.estimate(me))
    send_beat = transport.publisher(keys.agent_beat(me))
    beat = codec.heartbeat(me)
    heartbeat = Heartbeat(lambda: send_beat(beat))
    # the hot inputs wait in channels for this thread; the rare ones come by callback and
    # wake it (heartbeat.alarm also keeps its deadlines)
    channels = {SENSE: transport.channel(keys.sense(me))} | {j: transport.channel(keys.estimate(j)) for j in neighbours}
    rare: queue.SimpleQueue = queue.SimpleQueue()

    def rare_input(source, key, payload) -> None:
        rare.put((source, key, payload))
        heartbeat.alarm.interrupt()

    transport.subscribe(keys.fault_changes(), lambda key, payload: rare_input(CHANGE, key, payload))
    transport.watch_tokens(keys.alive_world(), lambda key, alive: rare_input(WORLD_TOKEN, key, alive))
    liveness = PeerWatch([WORLD_ID], crash_after_s=GONE_AFTER_S, frozen_after_s=world_frozen_s,
                         check_every_s=CHECK_EVERY_S)

    world_beat = codec.heartbeat(WORLD_ID)  # constant: compared, not decoded

    def on_world_beat(key: str, payload: bytes) -> None:
        if payload == world_beat:
            liveness.heard(WORLD_ID, time.monotonic())

    transport.subscribe(keys.world_beat(), on_world_beat)
    # the world is the only one that judges this agent, and it hears every command
    send_command = heartbeat.counting(transport.publisher(keys.command(me)))
    inputs = _Inputs(channels, rare, heartbeat.alarm)
    with heartbeat:
        transport.declare_token(keys.alive_agent(me))
        return _lockstep(cfg, codec, report, inputs, liveness, heartbeat, send_estimate, send_command, faults,
                         retry_s, ready_timeout_s, silence_timeout_s, repeat_s if repeats else None)


class _Inputs:
    """What the agent receives: the channels of its hot inputs (``source`` -> channel) and
    the queue its rare ones arrive in by callback."""

    def __init__(self, channels: dict, rare: queue.SimpleQueue, alarm):
        self.channels, self.rare, self.alarm = channels, rare, alarm
        self._polled = list(channels.items())
        self._rare_waiting = lambda: not rare.empty()
        self._taken: deque = deque()  # (source, key, payload) drained from the channels, in order

    def next(self, timeout, focus):
        """``(source, key, payload)``: a rare input first, then any queued sample (every
        channel is drained in one pass, so a tick's inputs cost one look at each channel, not
        one per message), else the first to arrive on the channel of ``focus`` (the input the
        loop waits for) within ``timeout()`` s (asked only then); None when nothing came (or
        the wait was cut short: look again)."""
        if not self.rare.empty():
            return self.rare.get()
        taken = self._taken
        if not taken:
            for source, channel in self._polled:
                while (item := channel.try_recv()) is not None:
                    taken.append((source, *item))
        if taken:
            return taken.popleft()
        item = self.alarm.receive(self.channels[focus], timeout(), self._rare_waiting)
        if item is not None:
            return focus, *item
        return self.rare.get() if not self.rare.empty() else None


def _lockstep(cfg, codec, report, inputs, liveness, heartbeat, send_estimate, send_command, faults,
              retry_s, ready_timeout_s, silence_timeout_s, repeat_s) -> AgentReport:
    """Readiness and the lockstep loop of :func:`run_agent`, its heartbeat running."""
    me = cfg.agent_id
    neighbours = cfg.neighbours

    faults = faults or Faults(None, cfg.dt, None)
    # estimates[j][tick] -> Estimate; only ticks from the one last used on are kept
    estimates: dict[int, dict] = {j: {} for j in neighbours}
    oldest_useful = {j: 0 for j in neighbours}
    newest_sense = [-1]  # the newest tick whose sensing arrived
    world_seen = False
    absent: dict[int, int] = {}  # agent -> the first tick it is absent from (AGENT_LOST)
    tick = -1
    last_estimates = list(cfg.initial_estimates)

    def check_world() -> None:
        events = liveness.check(time.monotonic())
        if events:
            # what a robot would do: stop (nobody may hear it; a robot body would)
            send_command(codec.command(still_command(me, max(tick, 0), last_estimates)))
            raise AgentError(
                f"agent {me}: the world is lost at tick {tick} ({events[0].line('the world')}): "
                "commanded (v, w) = (0, 0) and ended"
            )

    def receive(timeout: float, focus=SENSE):
        """One decoded message (source, kind, tick, body), waiting on ``focus``'s channel; None
        when it was consumed here (an estimate, a token change) or rejected. Raises _Silence
        when nothing came within the timeout (or the wait was cut short)."""
        nonlocal world_seen
        check_world()
        got = inputs.next(lambda: liveness.wait_limit(timeout, time.monotonic()), focus)
        if got is None:
            check_world()
            raise _Silence
        source, key, payload = got
        if source == WORLD_TOKEN:
            if payload:
                world_seen = True
                liveness.token(WORLD_ID, True, time.monotonic())
            elif world_seen:
                liveness.token(WORLD_ID, False, time.monotonic())
            return None
        report.keys_received.add(key)
        msg = accept(codec, payload, WORLD_ID if source in (SENSE, CHANGE) else source, report.rejected)
        if msg is None:
            return None
        kind, sender, tick, body = msg
        if source == CHANGE:
            if kind is Kind.FAULT_CHANGE:
                try:
                    apply_change(faults, tick, body)
                except (ValueError, FaultPlanError) as exc:
                    raise AgentError(f"agent {me}: cannot apply the fault change from tick {tick}: {exc}") from None
                send_command(codec.fault_ack(me, tick))
            return None
        if source == SENSE:
            liveness.heard(WORLD_ID, time.monotonic())  # the world's data are beats too
        if source != SENSE and source in absent:
            return None  # a lost neighbour come back: it is out of the run
        if kind is Kind.AGENT_LOST:
            agent, why = body
            if agent != me and agent not in absent:
                absent[agent] = tick
                report.lost.append({"agent": agent, "absent_from_tick": tick, "heard_unix_s": time.time()})
                if agent in neighbours:
                    print(f"agent {me}: neighbour {agent} lost ({why}): held still from tick {tick}, "
                          f"left out of the sums from tick {tick + 1}", file=sys.stderr, flush=True)
            return None
        if kind is Kind.ESTIMATE:
            if tick < oldest_useful[source] or tick in estimates[source]:
                report.repeated += 1  # a repeat (or a copy) of a tick already held or used
            else:
                estimates[source][tick] = body
            return None
        if kind is Kind.STOP:
            report.stop_reason = body
        elif kind is Kind.SENSE:
            if tick <= newest_sense[0]:
                report.repeated += 1  # the world repeats a tick's sensing while it waits
                return None
            newest_sense[0] = tick
            if body.references is not None or body.reference_rate is not None:
                report.references_received += 1
        return source, kind, tick, body

    last_sent: list[tuple] = []  # (publisher, payload): previous and newest estimate, newest command
    # the next repeat of ``last_sent`` (None: no repeats): it starts again with each tick's messages
    repeat = None if repeat_s is None else Backoff(repeat_s)

    def receive_repeating(deadline: float, focus=SENSE):
        """receive(focus), sending ``last_sent`` again when its repeat is due (if any); raises _Silence at
        ``deadline`` (monotonic s). The schedule is by the clock, not by silence: others'
        repeats must not keep an agent from repeating what they may be waiting for."""
        while True:
            now = time.monotonic()
            if repeat is None:
                wait = deadline - now
            else:
                if repeat.due(now):
                    for send, payload in last_sent:
                        send(payload)
                    repeat.sent(now)
                wait = repeat.wait(now, deadline)
            try:
                return receive(wait, focus)
            except _Silence:
                if time.monotonic() >= deadline:
                    raise

    # --- readiness ------------------------------------------------------------------
    heard: set[int] = set()
    heard_world = False
    first = None
    hello = codec.hello(me)
    ready = codec.ready(me, os.getpid())

    def announce() -> None:
        send_estimate(hello)
        if heard_world and len(heard) == len(neighbours):
            send_command(ready)

    def take(timeout: float) -> None:
        nonlocal heard_world, first
        try:
            msg = receive(timeout)
        except _Silence:
            return
        if msg is None:
            return
        source, kind, tick, body = msg
        if kind is Kind.HELLO:
            heard.add(source)
        elif kind is Kind.PROBE:
            heard_world = True
        elif kind is Kind.SENSE and tick == 0:
            first = body
        else:
            return
        heard.update(j for j in neighbours if estimates[j])
        if heard_world and len(heard) == len(neighbours):
            send_command(ready)

    def started() -> bool:
        return first is not None or bool(report.stop_reason)

    if not resend_until(started, announce, take, Backoff(retry_s), time.monotonic() + ready_timeout_s):
        missing = sorted(set(neighbours) - heard - {j for j in neighbours if estimates[j]})
        raise AgentError(
            f"agent {me}: not ready after {ready_timeout_s:g} s "
            f"(world heard: {heard_world}, neighbours not heard: {missing})"
        )
    if first is None:  # STOP before the run started
        return report

    # --- lockstep -------------------------------------------------------------------
    liveness.start(time.monotonic())
    inbox_view = AgentInbox(cfg, faults)
    step = create_agent_step(cfg)
    report.lockstep_cpu_start = cpu_times()
    state = initial_state(cfg, first)
    estimate = outgoing_estimate(cfg, state, 0)
    command = None
    last_sent[:] = [(send_estimate, codec.estimate(estimate))]
    send_estimate(last_sent[0][1])
    if repeat is not None:
        repeat.restart(time.monotonic())
    sensings = {0: first}  # tick -> Sensing, from the one last used on
    tick = 0
    # A tick usually takes what the slowest process needs; a repeat sooner than twice that
    # only costs every receiver CPU. Smoothed tick wall time, s:
    typical_tick, tick_started = 0.0, time.monotonic()
    while True:
        use = inbox_view.at(tick)
        if absent:
            use = without_lost(use, neighbours, absent, tick)
        needed = {j: seq for j, seq in zip(neighbours, use.estimates) if seq is not None}
        deadline = time.monotonic() + silence_timeout_s
        while missing := [j for j, seq in needed.items() if seq not in estimates[j]]:
            try:
                receive_repeating(deadline, missing[0])
            except _Silence:
                raise AgentError(f"agent {me}: no estimate for tick {tick} from neighbours {missing}") from None
            if report.stop_reason:
                return report
        if use.frozen:
            estimate, command = frozen_beat(cfg, estimate, command, tick)
        else:
            held = [estimates[j][seq] if seq is not None else None for j, seq in zip(neighbours, use.estimates)]
            sensing = sensing_for(sensings[use.sense], tick, cfg.dt)
            result = step(state, sensing, *neighbour_arrays(cfg, held), observed=use.observed, present=use.present)
            state, estimate, command = result.state, result.estimate, result.command
        last_estimates = command.estimates
        # repeats cover the previous estimate too: a neighbour one tick behind still needs it
        previous = last_sent[-2] if len(last_sent) > 1 else last_sent[0]
        last_sent[:] = [previous, (send_estimate, codec.estimate(estimate)), (send_command, codec.command(command))]
        # the command first: the world waits for it now, a neighbour for the estimate only once
        # the world's next sensing has come (a put earlier on the lockstep's critical path)
        for send, payload in (last_sent[2], last_sent[1]):
            send(payload)
        heartbeat.rest()  # the world has its command: nobody waits for this agent now
        now = time.monotonic()
        typical_tick += 0.1 * ((now - tick_started) - typical_tick)
        tick_started = now
        if repeat is not None:
            repeat.restart(now, max(repeat_s, 2.0 * typical_tick))
        report.ticks = tick + 1
        for j, seq in needed.items():
            oldest_useful[j] = seq
            estimates[j] = {t: m for t, m in estimates[j].items() if t >= seq}
        sensings = {t: m for t, m in sensings.items() if t >= use.sense}
        deadline = time.monotonic() + silence_timeout_s
        while tick + 1 not in sensings:
            try:
                msg = receive_repeating(deadline)
            except _Silence:
                raise AgentError(f"agent {me}: no sensing for tick {tick + 1} within {silence_timeout_s:g} s") from None
            if report.stop_reason:
                return report
            if msg is None:
                continue
            _, kind, msg_tick, body = msg
            if kind is Kind.SENSE and msg_tick > tick:
                sensings[msg_tick] = body
        heartbeat.wake()  # the world waits for its next command
        tick += 1
