"""The bare ceiling: a run's processes and lockstep message pattern with no control law.

One world process and one process per agent, started and connected exactly as
:func:`tools.launcher.launch_run` does (peer Zenoh on loopback without gossip, the world
listening, each agent listening on its own port and connecting to the world and to its
neighbours j < i: links along the formation graph only), exchange per tick the messages of a
real run with the same keys and sizes: SENSE world -> agent, ESTIMATE agent -> each graph
neighbour, COMMAND agent -> world, tick k+1 only after every command of tick k. Messages are
packed by :class:`agent.wire.Codec` (same envelope, same body shapes) and sent through
:class:`agent.transport.ZenohTransport`, taken from its channels on the loop's thread as a
real run takes them (the world's commands from one ``cmd/*`` channel), with deadlines kept
by a heartbeat thread that beats nothing (the ceiling has no heartbeats); receivers read the
envelope (msgpack) and nothing else. There is no world model, no recording, no body validation and no control step, so the
tick rate it reaches is what the message pattern alone allows on this machine. Readiness is
proven with the same HELLO / PROBE / READY handshake as a real run; agents announce
themselves with liveliness tokens and the world leaves last, as in a real run.

``python -m zflock.tools.ceiling world|agent ...`` are the two processes; :func:`run_ceiling`
starts and supervises them (every process ends, also on failure). As in a real run, the
agents are forked by a zygote (:mod:`zflock.agent.zygote`) that has imported this module once.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from zflock.agent.config import AgentConfig
from zflock.agent.heartbeat import RESTING_BEAT_S, Heartbeat
from zflock.agent.lifecycle import (
    cpu_since, cpu_ticks, cpu_times, die_with_parent, end_on_signals, process_usage,
)
from zflock.agent.readiness import Backoff, probe_until_ready, resend_until
from zflock.agent.transport import RUNTIME, ZenohTransport, zenoh_config
from zflock.agent.wire import WIRE_VERSION, WORLD_ID, Codec, Command, Estimate, Keys, Kind, Sensing
from zflock.agent.zygote import Zygote, ZygoteError
from zflock.world.scenario_file import load_scenario

RETRY_S = 0.02
READY_TIMEOUT_S = 60.0
SILENCE_TIMEOUT_S = 30.0
POLL_S = 0.05
EXIT_GRACE_S = 10.0
TOKEN = "token"


class CeilingError(RuntimeError):
    """A ceiling run failed; the message says which process and why, in one line."""


def _header(payload: bytes, run_id: str) -> tuple[int, int, int] | None:
    """(kind, sender, tick) of a message of this run; None for anything else."""
    try:
        msg = msgpack.unpackb(payload)
    except Exception:
        return None
    if type(msg) is not list or len(msg) != 6 or msg[0] != WIRE_VERSION or msg[1] != run_id:
        return None
    return msg[2], msg[3], msg[4]


def _sensing_template(scenario, agent: int) -> Sensing:
    """A sensing message of agent ``agent`` (0-based) with the shapes of a real one."""
    m = len(scenario.neighbours(agent))
    rng = np.random.default_rng(agent)
    return Sensing(
        tick=0,
        t=0.0,
        rel_positions=rng.standard_normal((m, 2)),
        rel_headings=rng.standard_normal(m),
        compass=0.5 if scenario.compass else None,
        references=rng.standard_normal((1, 2)) if agent + 1 in scenario.pinned else None,
        reference_rate=None,
    )


# --------------------------------------------------------------------------------------
# The two processes


def _deadline_keeper() -> Heartbeat:
    """A heartbeat thread that beats nothing: it only keeps the receive deadlines (its
    :attr:`Heartbeat.alarm`), looking every ``RESTING_BEAT_S`` at most."""
    return Heartbeat(lambda: None, period_s=RESTING_BEAT_S)


def ceiling_world(scenario, transport, run_id: str) -> dict:
    """Drive ``scenario.ticks`` lockstep rounds; returns the measurements."""
    keys = Keys(run_id)
    k = scenario.initial_estimates.shape[1]
    codec = Codec(run_id, k)
    n = scenario.n
    ids = range(1, n + 1)
    keeper = _deadline_keeper()
    commands = transport.channel(keys.commands())
    sender_of = {keys.command(i): i for i in ids}
    tokens: queue.SimpleQueue = queue.SimpleQueue()

    def on_token(key: str, alive: bool) -> None:
        tokens.put((TOKEN, (key, alive)))
        keeper.alarm.interrupt()

    def tokens_waiting() -> bool:
        return not tokens.empty()

    transport.watch_tokens(keys.alive_agents(), on_token)
    send = {i: transport.publisher(keys.sense(i)) for i in ids}
    alive: set[int] = set()

    def take(source, payload):
        """The header of a message from agent ``source``; None for tokens and strays."""
        if source == TOKEN:
            key, is_alive = payload
            (alive.add if is_alive else alive.discard)(Keys.agent_of(key))
            return None
        head = _header(payload, run_id)
        return None if head is None or head[1] != source else head
    templates = {i: _sensing_template(scenario, i - 1) for i in ids}

    def next_input(timeout: float):
        """(source, payload): a token change first, else a command within ``timeout`` s; None."""
        if not tokens.empty():
            return tokens.get()
        got = keeper.alarm.receive(commands, timeout, tokens_waiting)
        if got is not None:
            return sender_of.get(got[0]), got[1]
        return tokens.get() if not tokens.empty() else None

    def receive(timeout: float):
        got = next_input(timeout)
        return None if got is None else take(*got)

    keeper.start()
    try:
        return _drive(scenario, codec, send, templates, next_input, take, receive, alive)
    finally:
        keeper.stop()


def _drive(scenario, codec, send, templates, next_input, take, receive, alive) -> dict:
    """The readiness and the lockstep loop of :func:`ceiling_world`."""
    n = scenario.n
    ids = range(1, n + 1)
    start = time.perf_counter()
    ready: set[int] = set()
    probe = codec.probe()

    def take_ready(timeout: float) -> None:
        head = receive(timeout)
        if head is not None and head[0] == Kind.READY:
            ready.add(head[1])

    # as a real run's handshake
    missing = probe_until_ready(ids, ready, lambda i: send[i](probe), take_ready, Backoff(RETRY_S),
                                time.monotonic() + READY_TIMEOUT_S)
    if missing:
        raise CeilingError(f"not ready after {READY_TIMEOUT_S:g} s: agents {missing}")
    ready_s = time.perf_counter() - start
    ready_at = time.time()

    sense_bytes = command_bytes = 0
    loop_start = time.perf_counter()
    loop_cpu_start = cpu_times()
    tick = -1
    try:
        for tick in range(scenario.ticks):
            t = tick * scenario.dt
            for i in ids:
                s = templates[i]
                payload = codec.sense(Sensing(tick, t, s.rel_positions, s.rel_headings, s.compass, s.references))
                sense_bytes += len(payload)
                send[i](payload)
            answered: set[int] = set()
            silent_until = time.monotonic() + SILENCE_TIMEOUT_S
            while len(answered) < n:
                got = next_input(silent_until - time.monotonic())
                if got is None:
                    if time.monotonic() >= silent_until:
                        raise CeilingError(f"tick {tick}: no command from agents {sorted(set(ids) - answered)}")
                    continue
                source, payload = got
                head = take(source, payload)
                if head is not None and head[0] == Kind.COMMAND and head[2] == tick:
                    answered.add(source)
                    command_bytes += len(payload)
        loop_s = time.perf_counter() - loop_start
        loop_cpu = cpu_since(loop_cpu_start)
    finally:
        stop = codec.stop(tick, "end of run")
        for i in ids:
            send[i](stop)
    # leave last, as the real world does: agents leave on STOP and their tokens go
    deadline = time.monotonic() + EXIT_GRACE_S
    while alive and time.monotonic() < deadline:
        receive(deadline - time.monotonic())
    return {
        "ticks": scenario.ticks,
        "ready_s": ready_s,
        "ready_at_unix_s": ready_at,
        "loop_wall_s": loop_s,
        "ticks_per_s": scenario.ticks / loop_s,
        "loop_cpu_s": loop_cpu,
        "sense_bytes_per_tick": sense_bytes / scenario.ticks,
        "command_bytes_per_tick": command_bytes / scenario.ticks,
    }


def ceiling_agent(cfg, transport) -> dict:
    """Answer every tick the world drives, with a real-sized estimate and command."""
    keys = Keys(cfg.run_id)
    codec = Codec(cfg.run_id, cfg.n_estimates)
    me, neighbours = cfg.agent_id, set(cfg.neighbours)
    channels = {WORLD_ID: transport.channel(keys.sense(me))} | {j: transport.channel(keys.estimate(j)) for j in neighbours}
    polled = list(channels.items())
    keeper = _deadline_keeper()
    send_estimate = transport.publisher(keys.estimate(me))
    send_command = transport.publisher(keys.command(me))
    transport.declare_token(keys.alive_agent(me))
    zeros = np.zeros((cfg.n_estimates, 2))
    velocity = np.zeros(2)
    u = np.zeros(2)
    heard: dict[int, set[int]] = {}  # tick -> neighbours whose estimate for it arrived
    senses: set[int] = set()
    stopped = False

    def next_input(timeout: float, focus: int):
        """(source, payload): any queued sample, else the first on ``focus``'s channel within
        ``timeout`` s; None."""
        for source, channel in polled:
            got = channel.try_recv()
            if got is not None:
                return source, got[1]
        got = keeper.alarm.receive(channels[focus], timeout)
        return None if got is None else (focus, got[1])

    def receive(timeout: float, focus: int = WORLD_ID) -> bool:
        """Take one message; False when none came (the timeout passed, or the wait was cut short)."""
        nonlocal stopped
        got = next_input(timeout, focus)
        if got is None:
            return False
        source, payload = got
        head = _header(payload, cfg.run_id)
        if head is None or head[1] != source:
            return True
        kind, _, tick = head
        if source == WORLD_ID:
            if kind == Kind.SENSE:
                senses.add(tick)
            elif kind == Kind.PROBE:
                senses.add(-1)
            elif kind == Kind.STOP:
                stopped = True
        elif kind in (Kind.HELLO, Kind.ESTIMATE):
            heard.setdefault(tick, set()).add(source)  # HELLO carries tick -1
        return True

    # readiness: HELLO until tick 0 arrives; READY once the world and every neighbour were heard
    hello, ready = codec.hello(me), codec.ready(me, os.getpid())

    def announce() -> None:
        send_estimate(hello)
        if -1 in senses and neighbours <= set().union(*heard.values()):
            send_command(ready)

    with keeper:
        if not resend_until(lambda: 0 in senses or stopped, announce, receive, Backoff(RETRY_S),
                            time.monotonic() + READY_TIMEOUT_S):
            raise CeilingError(f"ceiling agent {me}: not ready after {READY_TIMEOUT_S:g} s")
        estimate_bytes = 0
        ticks = 0
        lockstep_cpu_start = cpu_times()
        if not stopped:
            send_estimate(codec.estimate(Estimate(me, 0, zeros, velocity)))
        while not stopped:
            tick = ticks
            silent_until = time.monotonic() + SILENCE_TIMEOUT_S
            while not stopped and not (tick in senses and (missing := neighbours - heard.get(tick, set())) == set()):
                focus = min(missing) if tick in senses else WORLD_ID
                if not receive(silent_until - time.monotonic(), focus) and time.monotonic() >= silent_until:
                    raise CeilingError(f"ceiling agent {me}: nothing for tick {tick} within {SILENCE_TIMEOUT_S:g} s")
            if stopped:
                break
            heard.pop(tick, None)
            senses.discard(tick)
            payload = codec.estimate(Estimate(me, tick + 1, zeros, velocity))
            estimate_bytes += len(payload)
            # in the real agent's order (agent.process): the command the world waits for first
            send_command(codec.command(Command(me, tick, 0.0, 0.0, 0.0, u, zeros)))
            send_estimate(payload)
            ticks += 1
    return {
        "agent": me,
        "ticks": ticks,
        "estimate_bytes_per_tick": estimate_bytes / max(1, ticks),
        "lockstep_cpu_s": cpu_since(lockstep_cpu_start),
    }


def pattern_parser(module: str, description: str) -> argparse.ArgumentParser:
    """The arguments :func:`run_pattern` gives the two processes of ``module``."""
    parser = argparse.ArgumentParser(prog=f"python -m {module}", description=description)
    parser.add_argument("role", choices=["world", "agent"])
    parser.add_argument("--scenario", help="world: scenario file")
    parser.add_argument("--run-id", help="world: run id")
    parser.add_argument("--config", help="agent: agent config JSON")
    parser.add_argument("--out", help="world: where to write the measurements (JSON)")
    parser.add_argument("--listen", action="append", default=None)
    parser.add_argument("--connect", action="append", default=None)
    parser.add_argument("--no-gossip", dest="gossip", action="store_false")
    parser.add_argument("--parent-pid", type=int, default=None)
    return parser


def pattern_process(args, runtime: str | None = RUNTIME) -> zenoh.Config:
    """Set up a process of :func:`pattern_parser`'s ``args``: it ends on signals and with its
    parent; returns its Zenoh config (with ``runtime``, as :func:`agent.transport.zenoh_config`)."""
    end_on_signals()
    die_with_parent(args.parent_pid)
    return zenoh_config("peer", listen=args.listen, connect=args.connect, gossip=args.gossip, runtime=runtime)


def main(argv: list[str] | None = None) -> int:
    args = pattern_parser("zflock.tools.ceiling", "one process of a bare-ceiling run").parse_args(argv)
    conf = pattern_process(args)
    try:
        if args.role == "world":
            scenario = load_scenario(args.scenario)
            with zenoh.open(conf) as session, ZenohTransport(session) as transport:
                result = ceiling_world(scenario, transport, args.run_id)
                result["usage"] = process_usage()
            Path(args.out).write_text(json.dumps(result, indent=1))
        else:
            cfg = AgentConfig.load(args.config)
            with zenoh.open(conf) as session, ZenohTransport(session) as transport:
                result = ceiling_agent(cfg, transport)
                result["usage"] = process_usage()
            print(json.dumps(result), flush=True)
    except CeilingError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------------------
# Starting and supervising a ceiling run


def run_ceiling(scenario, scenario_source: str, out: Path, *, python: str = sys.executable) -> dict:
    """Run the bare ceiling of ``scenario`` (loaded by the world from ``scenario_source``).

    Returns the world's measurements plus ``agents`` (each agent's summary) and ``wall_s``.
    Raises CeilingError when a process fails; every process of the run has ended by then.
    """
    return run_pattern("zflock.tools.ceiling", scenario, scenario_source, out, python=python)


def run_pattern(module: str, scenario, scenario_source: str, out: Path, *, world_args: tuple[str, ...] = (),
                agent_args: tuple[str, ...] = (), graph: bool = True, zygote: bool = True,
                python: str = sys.executable) -> dict:
    """Start and supervise a lockstep pattern without control law: ``python -m module world``
    and one ``module agent`` per agent (each given its agent config), as :func:`run_ceiling`
    describes. ``graph``: links along the formation graph without gossip (as a real run);
    else every agent connects to the world only and gossip links the rest (a full mesh).
    ``zygote``: agents forked by a zygote that imported ``module``; else each its own
    interpreter. ``world_args`` and ``agent_args`` are passed on to the processes.
    """
    from zflock.tools.launcher import (
        Child, PortClaim, _end_all, free_port, link_args, loopback_endpoints, new_run_id, start_child,
    )
    from zflock.world.serve import graph_links

    run_id = new_run_id()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    me = str(os.getpid())
    children: list[Child] = []
    forker: Zygote | None = None
    gossip = ["--no-gossip"] if graph else []

    def spawn(role: str, args: list[str]) -> Child:
        children.append(start_child(role, module, args, logs, me, python, forker))
        return children[-1]

    start = time.perf_counter()
    claim = PortClaim()  # held for the whole run (see tools.launcher.PortClaim): it reports nothing until its end
    try:
        world_port = free_port()
        world_ep = f"tcp/127.0.0.1:{world_port}"
        agent_eps = loopback_endpoints(range(1, scenario.n + 1), taken={world_port})
        links = graph_links(scenario, [world_ep], agent_eps) if graph else {
            i: {"listen": [ep], "connect": [world_ep]} for i, ep in agent_eps.items()
        }
        world = spawn(
            "world",
            ["world", "--scenario", scenario_source, "--run-id", run_id, "--out", str(out / "metrics.json"),
             "--listen", world_ep, *gossip, *world_args],
        )
        if zygote:
            forker = Zygote([module], logs / "zygote.log", python=python)
        for i in range(1, scenario.n + 1):
            cfg_path = out / f"agent_{i}.json"
            scenario.agent_config(i, run_id).save(cfg_path)
            spawn(f"agent {i}", ["agent", "--config", str(cfg_path), *link_args(links[i]), *gossip, *agent_args])
        failure = _supervise(children, world)
    except ZygoteError as exc:
        failure = str(exc)
    except KeyboardInterrupt:
        failure = "interrupted"
    finally:
        claim.release()
        _end_all(children)
        if forker is not None:
            forker.close()
    if failure:
        raise CeilingError(f"ceiling run {out}: {failure}")
    result = json.loads((out / "metrics.json").read_text())
    result["agents"] = [json.loads(c.log.with_suffix(".out").read_text()) for c in children[1:]]
    result["wall_s"] = time.perf_counter() - start
    return result


def _supervise(children, world) -> str:
    """'' once the world and every agent have exited 0, else what went wrong. A world that
    used no CPU for ``SILENCE_TIMEOUT_S`` is stuck (the bare pattern waits with no deadline:
    a message that never comes would hold the run forever)."""
    world_done_at = None
    world_cpu, busy_at = None, time.monotonic()
    while True:
        cpu = cpu_ticks(world.popen.pid)
        if cpu != world_cpu:
            world_cpu, busy_at = cpu, time.monotonic()
        elif world.popen.poll() is None and time.monotonic() - busy_at > SILENCE_TIMEOUT_S:
            return f"world (pid {world.popen.pid}) used no CPU for {SILENCE_TIMEOUT_S:g} s: the run is stuck"
        for child in children:
            rc = child.popen.poll()
            if rc is not None and rc != 0:
                detail = child.last_error_line()
                return f"{child.role} (pid {child.popen.pid}) exited with code {rc}" + (f": {detail}" if detail else "")
        if world.popen.poll() == 0:
            world_done_at = world_done_at or time.monotonic()
            if all(c.popen.poll() is not None for c in children):
                return ""
            if time.monotonic() - world_done_at > EXIT_GRACE_S:
                return f"agents {[c.role for c in children if c.popen.poll() is None]} did not exit"
        try:
            world.popen.wait(timeout=POLL_S)
        except subprocess.TimeoutExpired:
            pass


if __name__ == "__main__":
    sys.exit(main())
