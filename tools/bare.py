"""The bare-Zenoh lockstep: the run's message pattern with nothing of the project's stack.

Per tick k the world puts SENSE(k) to every agent; an agent waits for it and for every graph
neighbour's ESTIMATE(k - 1), then puts ESTIMATE(k) (read by its neighbours) and COMMAND(k)
(read by the world); the world waits for all N commands of tick k before tick k + 1. One OS
process per agent, each with its own Zenoh session, msgpack payloads, no control law. Before
tick 0 each agent says HELLO on its estimate key until every neighbour has been heard, then
declares its liveliness token; the world starts once every token is there.

:class:`Stack` switches on, one by one, what the project's ceiling (:mod:`zflock.tools.ceiling`)
and a real run add to that pattern, so that the bench can measure the cost of each
(:data:`ABLATION`, :func:`ablation_steps`). With every switch off it is the bare pattern:
samples taken with ``FifoChannel`` + ``recv()`` on the loop's own thread, small msgpack maps,
Zenoh's default runtime and publishers, agents connecting to the world only and gossip linking the rest
(a full mesh), every agent its own interpreter, no heartbeats.

``python -m zflock.tools.bare world|agent ...`` are the two processes (started and supervised
by :func:`zflock.tools.ceiling.run_pattern`); :func:`run_bare` runs one.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from zflock.agent.config import AgentConfig
from zflock.agent.heartbeat import Heartbeat
from zflock.agent.lifecycle import cpu_since, cpu_times
from zflock.agent.readiness import Backoff
from zflock.agent.transport import RUNTIME, ZenohTransport
from zflock.agent.wire import WORLD_ID, Codec, Command, Estimate, Keys, Kind, Sensing
from zflock.tools.ceiling import (
    EXIT_GRACE_S, READY_TIMEOUT_S, RETRY_S, CeilingError, _header, _sensing_template, pattern_parser, pattern_process,
    run_pattern,
)
from zflock.world.scenario_file import load_scenario

POLL_S = 0.005  # HELLO and the look for tick 0 or for tokens: before the measured loop only
REPEAT_S = 0.02  # the deadline of every receive with ``deadlines`` (a run's repeat_s)
QUEUE_CAP = 4096  # FifoChannel capacity: far more than one tick's messages on a key


@dataclass(frozen=True)
class Stack:
    """What is added to the bare pattern; every switch off is bare Zenoh."""

    runtime: bool = False
    """The project's Zenoh runtime (:data:`agent.transport.RUNTIME`), not Zenoh's default."""
    envelope: bool = False
    """The project's envelope (:class:`agent.wire.Codec`) with real-sized bodies, not small maps."""
    transport: bool = False
    """:class:`agent.transport.ZenohTransport`: publishers that block on congestion, samples
    taken from its channels (:meth:`~agent.transport.ZenohTransport.channel`) as (str key,
    bytes), empty ones skipped as wakes."""
    graph: bool = False
    """Links along the formation graph without gossip, not a gossip mesh through the world."""
    zygote: bool = False
    """Agents forked by a zygote that imported this module, not each its own interpreter."""
    heartbeats: bool = False
    """Heartbeat threads (agent/heartbeat.py) and their subscribers, as in a real run (the
    ceiling has none)."""
    deadlines: bool = False
    """Every receive with a deadline, as the real loops wait: armed on the heartbeat's
    :class:`agent.heartbeat.Alarm` (``REPEAT_S``, a run's first repeat), which wakes the
    channel when it passes (needs ``transport`` and ``heartbeats``)."""

    def __post_init__(self):
        if self.deadlines and not (self.transport and self.heartbeats):
            raise ValueError("Stack: deadlines wake a transport channel from the heartbeat thread, "
                             "so they need transport and heartbeats")

    @classmethod
    def of(cls, names: list[str]) -> "Stack":
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(names) - set(known))
        if unknown:
            raise ValueError(f"Stack: unknown switch(es) {unknown}; known: {known}")
        return cls(**{name: True for name in names})

    def names(self) -> list[str]:
        return [f.name for f in fields(self) if getattr(self, f.name)]

    def args(self) -> tuple[str, ...]:
        return tuple(a for name in self.names() for a in ("--with", name))


# in the order the ablation adds them: the Zenoh runtime (a setting, not code), the ceiling's
# messaging, then how processes are linked and started, then what only a real run has
ABLATION = ("runtime", "envelope", "transport", "graph", "zygote", "heartbeats", "deadlines")


def ablation_steps() -> list[tuple[str, Stack]]:
    """``[("bare", Stack()), ("+ envelope", ...), ...]``: each step adds one switch to the last."""
    steps = [("bare", Stack())]
    for name in ABLATION:
        steps.append((f"+ {name}", replace(steps[-1][1], **{name: True})))
    return steps


# the rows of the ablation table: each step and the step it is compared with; the ceiling
# is "+ zygote" plus its own handshake and the dispatch of its receive loops, a real run is
# the last step plus liveness judgement, repeats, the control law, the world model and
# recording
ABLATION_CHAIN = (
    *((label, previous) for (label, _), (previous, _) in zip(ablation_steps()[1:], ablation_steps())),
    ("ceiling", "+ zygote"),
    ("real", ablation_steps()[-1][0]),
)


def paired_ratios(runs: dict[str, list[dict]], kind: str, against: str) -> list[float]:
    """ticks/s of ``kind`` over ``against``, one ratio per repetition (the two ran back to back)."""
    return [x["ticks_per_s"] / y["ticks_per_s"] for x, y in zip(runs[kind], runs[against])]


def ablation_summary(runs_by_n: dict[int, dict[str, list[dict]]]) -> dict:
    """The ablation of the bench's runs (``runs_by_n[n][kind]``: one dict with ``ticks_per_s``
    per repetition, for ``bare``, every step label, ``ceiling`` and ``real``): per step and N
    the median ticks/s and the medians of the per-repetition ratios to bare and to the step
    it adds to."""
    rows = [("bare", None), *ABLATION_CHAIN]
    steps = []
    for label, against in rows:
        by_n = {}
        for n, runs in runs_by_n.items():
            by_n[str(n)] = {
                "ticks_per_s": float(np.median([r["ticks_per_s"] for r in runs[label]])),
                "over_bare": float(np.median(paired_ratios(runs, label, "bare"))),
                "over_against": None if against is None else float(np.median(paired_ratios(runs, label, against))),
                "over_against_per_repeat": None if against is None else paired_ratios(runs, label, against),
            }
        steps.append({"step": label, "against": against, "by_n": by_n})
    return {"ns": list(runs_by_n), "switches": list(ABLATION), "steps": steps}


# --------------------------------------------------------------------------------------
# Messages and receivers


class Messages:
    """The payloads of one process and how to read a tick from one: small msgpack maps
    (bare), or the project's envelope with real-sized bodies. A tick of -1 is a HELLO (on an
    estimate key) or the end of the run (on a sense key)."""

    def __init__(self, stack: Stack, run_id: str, n_estimates: int, me: int):
        self.envelope, self.run_id, self.me = stack.envelope, run_id, me
        self.codec = Codec(run_id, n_estimates)
        self.zeros = np.zeros((n_estimates, 2))

    def _small(self, body: dict) -> bytes:
        return msgpack.packb(body)

    def hello(self) -> bytes:
        return self.codec.hello(self.me) if self.envelope else self._small({"k": -1})

    def stop(self, tick: int) -> bytes:
        return self.codec.stop(tick, "end of run") if self.envelope else self._small({"k": -1})

    def sense(self, template, tick: int, t: float) -> bytes:
        if not self.envelope:
            return self._small({"k": tick, "r": [[0.1, 0.2, 0.0]] * 3})
        s = template
        return self.codec.sense(Sensing(tick, t, s.rel_positions, s.rel_headings, s.compass, s.references))

    def estimate(self, tick: int) -> bytes:
        if not self.envelope:
            return self._small({"k": tick, "x": [0.1, 0.2], "u": [0.3, 0.4], "tt": 0.01})
        return self.codec.estimate(Estimate(self.me, tick, self.zeros, np.zeros(2)))

    def command(self, tick: int) -> bytes:
        if not self.envelope:
            return self._small({"k": tick, "v": 0.1, "w": 0.2})
        return self.codec.command(Command(self.me, tick, 0.0, 0.0, 0.0, np.zeros(2), self.zeros))

    def tick_of(self, payload: bytes) -> int:
        if not self.envelope:
            return msgpack.unpackb(payload)["k"]
        head = _header(payload, self.run_id)
        if head is None:
            raise CeilingError(f"bare {self.me}: a message of another run or format")
        kind, _, tick = head
        return -1 if kind in (Kind.HELLO, Kind.STOP) else tick


class Receiver:
    """The payloads of one key, in order: ``recv()`` blocks, ``poll()`` returns None when
    there is none. A FifoChannel subscriber, or a ZenohTransport channel (``transport``),
    waited on with a deadline on ``alarm`` (``deadlines``)."""

    def __init__(self, session: zenoh.Session, transport: ZenohTransport, stack: Stack, key: str, alarm=None):
        if stack.transport:
            self.channel = transport.channel(key)
        else:
            self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(QUEUE_CAP))
        self.transport = stack.transport
        self.alarm = alarm if stack.deadlines else None

    def recv(self) -> bytes:
        if not self.transport:
            return self.sub.recv().payload.to_bytes()
        while True:
            item = self.channel.recv() if self.alarm is None else self.alarm.receive(self.channel, REPEAT_S)
            if item is not None:
                return item[1]

    def poll(self) -> bytes | None:
        if not self.transport:
            sample = self.sub.try_recv()
            return None if sample is None else sample.payload.to_bytes()
        item = self.channel.try_recv()
        return None if item is None else item[1]


def _publisher(session: zenoh.Session, transport: ZenohTransport, stack: Stack, key: str):
    return transport.publisher(key) if stack.transport else session.declare_publisher(key).put


def _heartbeat(session, transport, stack: Stack, messages: Messages, own_key: str, peers_key: str):
    """(a heartbeat, not started, beating on ``own_key``, the subscription hearing ``peers_key``), or
    (None, None) without ``heartbeats``."""
    if not stack.heartbeats:
        return None, None
    beat = messages.codec.heartbeat(messages.me)
    send = _publisher(session, transport, stack, own_key)
    # a heard beat is compared with a constant, not decoded, as in a real run
    if stack.transport:
        heard = transport.subscribe(peers_key, lambda _key, payload: payload == beat)
    else:
        heard = session.declare_subscriber(peers_key, lambda sample: sample.payload.to_bytes() == beat)
    return Heartbeat(lambda: send(beat)), heard


# --------------------------------------------------------------------------------------
# The two processes


def bare_world(scenario, session, transport, stack: Stack, run_id: str) -> dict:
    """Drive ``scenario.ticks`` lockstep rounds once every agent's token is there."""
    keys = Keys(run_id)
    n = scenario.n
    ids = range(1, n + 1)
    messages = Messages(stack, run_id, scenario.initial_estimates.shape[1], WORLD_ID)
    alive = session.liveliness().declare_subscriber(keys.alive_agents(), zenoh.handlers.FifoChannel(QUEUE_CAP),
                                                   history=True)
    send = {i: _publisher(session, transport, stack, keys.sense(i)) for i in ids}
    heartbeat, _heard = _heartbeat(session, transport, stack, messages, keys.world_beat(), keys.agent_beats())
    alarm = heartbeat.alarm if heartbeat is not None else None
    commands = {i: Receiver(session, transport, stack, keys.command(i), alarm) for i in ids}
    templates = {i: _sensing_template(scenario, i - 1) for i in ids}
    if heartbeat is not None:
        heartbeat.start()
    try:
        return _drive(scenario, session, stack, messages, alive, send, commands, templates, heartbeat)
    finally:
        if heartbeat is not None:
            heartbeat.stop()


def _drive(scenario, session, stack, messages, alive, send, commands, templates, heartbeat) -> dict:
    """The readiness and the lockstep loop of :func:`bare_world`."""
    n, ids = scenario.n, range(1, scenario.n + 1)
    start = time.perf_counter()
    up: set[str] = set()
    deadline = time.monotonic() + READY_TIMEOUT_S
    while len(up) < n:
        if time.monotonic() >= deadline:
            raise CeilingError(f"bare world: {n - len(up)} of {n} agents' tokens missing after {READY_TIMEOUT_S:g} s")
        sample = alive.try_recv()
        if sample is None:
            time.sleep(POLL_S)
        elif sample.kind == zenoh.SampleKind.PUT:
            up.add(str(sample.key_expr))
    ready_s = time.perf_counter() - start

    loop_start, loop_cpu_start = time.perf_counter(), cpu_times()
    tick = -1
    try:
        for tick in range(scenario.ticks):
            t = tick * scenario.dt
            for i in ids:
                send[i](messages.sense(templates[i], tick, t))
            if heartbeat is not None:
                heartbeat.mark()
            for i in ids:
                while messages.tick_of(commands[i].recv()) != tick:
                    pass  # a late duplicate or a READY-time message: only tick's command counts
        loop_s, loop_cpu = time.perf_counter() - loop_start, cpu_since(loop_cpu_start)
    finally:
        for i in ids:
            send[i](messages.stop(tick))
    # leave last: the agents end on the stop and their tokens go
    deadline = time.monotonic() + EXIT_GRACE_S
    while up and time.monotonic() < deadline:
        sample = alive.try_recv()
        if sample is None:
            time.sleep(POLL_S)
        elif sample.kind == zenoh.SampleKind.DELETE:
            up.discard(str(sample.key_expr))
    return {
        "stack": stack.names(),
        "ticks": scenario.ticks,
        "ready_s": ready_s,
        "loop_wall_s": loop_s,
        "ticks_per_s": scenario.ticks / loop_s,
        "loop_cpu_s": loop_cpu,
    }


def bare_agent(cfg, session, transport, stack: Stack) -> dict:
    """Answer every tick the world drives; returns how many it answered."""
    keys = Keys(cfg.run_id)
    me, neighbours = cfg.agent_id, sorted(cfg.neighbours)
    messages = Messages(stack, cfg.run_id, cfg.n_estimates, me)
    send_estimate = _publisher(session, transport, stack, keys.estimate(me))
    send_command = _publisher(session, transport, stack, keys.command(me))
    heartbeat, _heard = _heartbeat(session, transport, stack, messages, keys.agent_beat(me), keys.world_beat())
    alarm = heartbeat.alarm if heartbeat is not None else None
    sense = Receiver(session, transport, stack, keys.sense(me), alarm)
    estimates = {j: Receiver(session, transport, stack, keys.estimate(j), alarm) for j in neighbours}
    if heartbeat is not None:
        heartbeat.start()
        send_estimate, send_command = heartbeat.counting(send_estimate), heartbeat.counting(send_command)

    try:
        return _answer(cfg, session, messages, sense, estimates, send_estimate, send_command, heartbeat)
    finally:
        if heartbeat is not None:
            heartbeat.stop()


def _answer(cfg, session, messages, sense, estimates, send_estimate, send_command, heartbeat) -> dict:
    """The readiness and the lockstep loop of :func:`bare_agent`."""
    me, neighbours, keys = cfg.agent_id, sorted(cfg.neighbours), Keys(cfg.run_id)
    # HELLO until tick 0 comes, so slower neighbours hear it too, backing off as a real run's
    # handshake does (N agents saying hello must not starve the machine); the token once all
    # were heard; tick 0 is looked for every POLL_S
    heard: set[int] = set()
    token = None
    hello = messages.hello()
    deadline = time.monotonic() + READY_TIMEOUT_S
    backoff = Backoff(RETRY_S)
    while (first := sense.poll()) is None:
        now = time.monotonic()
        if now >= deadline:
            raise CeilingError(f"bare agent {me}: not ready after {READY_TIMEOUT_S:g} s")
        if backoff.due(now):
            send_estimate(hello)
            backoff.sent(now)
        heard |= {j for j, r in estimates.items() if r.poll() is not None}
        while any(r.poll() is not None for r in estimates.values()):
            pass  # more HELLOs: already counted
        if token is None and len(heard) == len(neighbours):
            token = session.liveliness().declare_token(keys.alive_agent(me))
        time.sleep(POLL_S)

    latest = dict.fromkeys(neighbours, -1)
    ticks = 0
    cpu_start = cpu_times()
    payload = first
    while (tick := messages.tick_of(payload)) >= 0:
        if heartbeat is not None:
            heartbeat.wake()
        if tick > 0:
            for j in neighbours:
                while latest[j] < tick - 1:
                    latest[j] = messages.tick_of(estimates[j].recv())
        send_estimate(messages.estimate(tick))
        send_command(messages.command(tick))
        if heartbeat is not None:
            heartbeat.rest()  # the world has its command: nobody waits for this agent now
        ticks += 1
        payload = sense.recv()
    if token is not None:
        token.undeclare()
    return {"agent": me, "ticks": ticks, "lockstep_cpu_s": cpu_since(cpu_start)}


def main(argv: list[str] | None = None) -> int:
    parser = pattern_parser("zflock.tools.bare", "one process of a bare-Zenoh run")
    parser.add_argument("--with", dest="switches", action="append", default=[], choices=ABLATION)
    args = parser.parse_args(argv)
    stack = Stack.of(args.switches)
    conf = pattern_process(args, runtime=RUNTIME if stack.runtime else None)
    try:
        with zenoh.open(conf) as session, ZenohTransport(session) as transport:
            if args.role == "world":
                result = bare_world(load_scenario(args.scenario), session, transport, stack, args.run_id)
                Path(args.out).write_text(json.dumps(result, indent=1))
            else:
                print(json.dumps(bare_agent(AgentConfig.load(args.config), session, transport, stack)), flush=True)
    except CeilingError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    return 0


def run_bare(scenario, scenario_source: str, out: Path, stack: Stack = Stack(), *,
             python: str = sys.executable) -> dict:
    """Run the bare pattern of ``scenario`` with ``stack`` switched on; the world's
    measurements plus ``agents`` and ``wall_s``. Raises CeilingError when a process fails;
    every process of the run has ended by then."""
    return run_pattern("zflock.tools.bare", scenario, scenario_source, out, world_args=stack.args(),
                       agent_args=stack.args(), graph=stack.graph, zygote=stack.zygote, python=python)


if __name__ == "__main__":
    sys.exit(main())
