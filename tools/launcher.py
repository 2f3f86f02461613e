"""Start a run as separate OS processes (one world, one per agent) and supervise them.

The world is started as ``python -m zflock.world``; the agents are forked, one process each, by a
zygote (:mod:`zflock.agent.zygote`) that has imported the agent once, so that they start in ms
instead of each spending a fraction of a second of CPU on imports. Every child runs in its
own process group (a terminal Ctrl-C reaches only the launcher, which then ends the children
in order) and is told to die with the launcher (Linux PDEATHSIG; a forked agent dies with
the zygote, which dies with the launcher), so no process outlives a run: not at the end, not
on Ctrl-C, not when a child fails, not when the launcher itself is killed.
"""

from __future__ import annotations

import fcntl
import json
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from zflock.agent.faults import plan_to_toml
from zflock.agent.lifecycle import exit_text, signal_group
from zflock.agent.realtime import WORLD_GONE_EXIT_S
from zflock.agent.transport import ZenohTransport, zenoh_config
from zflock.agent.wire import Codec, Keys, Kind, WireError
from zflock.agent.zygote import Forked, Zygote, ZygoteError
from zflock.world.realtime import realtime_agent_config
from zflock.world.runfolder import claim_run_folder, write_json
from zflock.world.scenario import Scenario
from zflock.world.serve import graph_links

POLL_S = 0.05
EXIT_GRACE_S = 10.0
TERM_GRACE_S = 3.0
LOSS_REPORT_S = 3.0  # on_agent_loss = "continue": how long an agent's exit may wait for the world's word
NOTICE_S = 5.0  # after the world failed: how long its agents have to notice and end by themselves
INTERRUPTED = "interrupted (Ctrl-C or SIGTERM): every process of the run was ended"
PORT_CLAIM = Path(tempfile.gettempdir()) / "zflock-ports.lock"


@dataclass
class Child:
    role: str
    popen: subprocess.Popen | Forked
    log: Path

    def last_error_line(self) -> str:
        try:
            lines = [ln for ln in self.log.read_text(errors="replace").splitlines() if ln.strip()]
        except OSError:
            return ""
        return lines[-1] if lines else ""


@dataclass
class RunResult:
    ok: bool
    out: Path
    metrics: dict
    failure: str = ""
    children: list[Child] = field(default_factory=list)


class PortClaim:
    """Serialises the start-up of the local runs of one host.

    A run picks free ports for its world and its agents, and its processes bind them a
    moment later; a run starting at the same time could pick the same ones in between and
    fail to listen. The claim (an exclusive flock on ``path``, which every launch of this
    host opens) is taken before the ports are picked and released once they are bound (the
    run goes) or the run ends; the kernel drops it with the process that held it. Where the
    file cannot be opened (another user's, read-only) or locked, runs start unserialised.
    """

    def __init__(self, path: Path | None = None):
        try:
            self._file = open(path or PORT_CLAIM, "a")
        except OSError:
            self._file = None
            return
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX)
        except OSError:  # a file system without locks
            self.release()

    def release(self) -> None:
        if self._file is not None:
            self._file.close()  # closing the file drops the flock


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now, below the kernel's ephemeral range.

    A port the kernel hands out for ``bind(0)`` could be handed out again to any process
    (e.g. an agent of a concurrent run listening on port 0) before the world binds it; a
    port below the ephemeral range is never handed out that way."""
    low = ephemeral_port_start()
    for _ in range(200):
        port = 10000 + secrets.randbelow(low - 10000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free TCP port on 127.0.0.1 between 10000 and {low}")


def loopback_endpoints(ids, taken: set[int] = frozenset()) -> dict[int, str]:
    """A loopback TCP endpoint of its own for each of ``ids`` (free ports, none in ``taken``)."""
    ports: set[int] = set()
    while len(ports) < len(ids):
        port = free_port()
        if port not in taken:
            ports.add(port)
    return {i: f"tcp/127.0.0.1:{p}" for i, p in zip(ids, sorted(ports))}


def link_args(links: dict) -> list[str]:
    """The ``--listen`` / ``--connect`` arguments of one agent's entry of
    :func:`world.serve.graph_links`."""
    return [*(a for ep in links["listen"] for a in ("--listen", ep)),
            *(a for ep in links["connect"] for a in ("--connect", ep))]


def start_child(role: str, module: str, argv: list[str], logs: Path, parent_pid: str, python: str,
                zygote: Zygote | None = None) -> Child:
    """Start ``module argv --parent-pid parent_pid`` as ``role``, its stdout and stderr in
    ``logs/<role>.out`` and ``.log``: forked by ``zygote`` (which must serve ``module``; an
    agent, ``zflock.agent``, is served as ``zflock.agent.forked``), or else as ``python -m
    module`` in a process group of its own."""
    name = role.replace(" ", "_")
    log, out = logs / f"{name}.log", logs / f"{name}.out"
    argv = [*argv, "--parent-pid", parent_pid]
    if zygote is not None:
        if module == "zflock.agent":
            # parsed and checked here, so that the forked agent needs no parser (agent.forked)
            from zflock.agent.cli import parse_agent_argv
            from zflock.agent.options import options_json

            module, argv = "zflock.agent.forked", [options_json(parse_agent_argv(argv))]
        return Child(role, zygote.spawn(module, argv, out, log, role), log)
    with open(log, "wb") as err, open(out, "wb") as stdout:
        popen = subprocess.Popen([python, "-m", module, *argv], stdout=stdout, stderr=err, start_new_session=True)
    return Child(role, popen, log)


def ephemeral_port_start() -> int:
    """The first port of the kernel's ephemeral range (65535 when it leaves no room below it)."""
    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    # An ephemeral range that starts very low leaves no room below it: fall back to any port.
    return low if low > 20000 else 65535


def new_run_id() -> str:
    return "r" + secrets.token_hex(4)


def launch_run(
    scenario: Scenario,
    scenario_source: str,
    out: Path,
    *,
    run_id: str | None = None,
    on_status: Callable[[dict], None] | None = None,
    port: int | None = None,
    python: str = sys.executable,
    world_listen: tuple[str, ...] = (),
    agent_connect: dict[int, str] | None = None,
    tracker: bool = False,
    ros2_poses: str | None = None,
    fork_agents: bool = True,
) -> RunResult:
    """Run ``scenario`` distributed on loopback; returns when every process has ended.

    ``scenario_source`` is what the world process loads (a built-in name or a path); the
    world applies ``scenario.seed`` and ``scenario.clock`` to it. ``tracker`` runs the world
    in tracker mode, fed by the pose-feed simulator (realtime clock); with ``ros2_poses`` (a
    topic map, world.ros2_poses) the feed publishes ROS 2 PoseStamped topics. ``port`` is the
    world's TCP port on 127.0.0.1 (default: a free one). ``on_status`` gets each STATUS body
    of the world plus ``processes`` (role -> state, see :func:`process_health`).
    ``world_listen`` adds endpoints the world listens on; an agent in ``agent_connect``
    (id -> endpoint) runs as a Zenoh client connected only to that endpoint (e.g. a
    ``zflock proxy`` in front of a world UDP listener), so all its traffic takes that path.
    Without ``agent_connect``, the run is linked along its formation graph only: every
    agent listens on a port of its own and connects to the world and to its neighbours
    j < i (:func:`world.serve.graph_links`), gossip is off in every process, and
    ``connect.json`` lists every agent's endpoint (``agents``); with it, the processes
    form Zenoh's full peer mesh. A lockstep run linked along its graph, without
    ``world_listen``, has only reliable links: its world and agents get ``--reliable-links``
    and repeat nothing while they wait.
    ``python`` runs the world and the zygote that forks the agents; with ``fork_agents``
    False, each agent is a ``python -m zflock.agent`` of its own instead (e.g. under a profiler).
    """
    if tracker:
        scenario = scenario.with_clock("realtime")
    run_id = run_id or new_run_id()
    claim_run_folder(out, out, run_id)  # as the caller claimed it for this run, or a fresh one (RunFolderError)
    (out / "agents").mkdir(exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    graph_only = not agent_connect
    gossip_args = ["--no-gossip"] if graph_only else []
    me = str(os.getpid())
    start = time.perf_counter()
    children: list[Child] = []
    zygote: Zygote | None = None

    def spawn(role: str, args: list[str]) -> Child:
        _, module, *argv = args  # ["-m", module, ...]
        if zygote is not None and module == "zflock.agent":
            child = start_child(role, module, argv, logs, me, python, zygote)
        else:
            child = start_child(role, module, argv, logs, me, python)
        children.append(child)
        return child

    failure = ""
    exits: list[dict] = []  # realtime: agents that exited while the run went on
    statuses: queue.SimpleQueue = queue.SimpleQueue()
    # The plan goes to every process with its seed made explicit (agents do not know the
    # scenario's seed); the world gets it too, so a --faults plan replaces the scenario's.
    fault_args = []
    if scenario.faults is not None:
        plan_path = out / "faults.toml"
        plan_path.write_text(plan_to_toml(scenario.faults.with_seed(scenario.seed)))
        fault_args = ["--faults", str(plan_path)]
    links_args = ["--agent-links", str(out / "connect.json"), *gossip_args] if graph_only else []
    # every link is then loopback TCP from reliable publishers, proven before tick 0: nothing is
    # lost, so lockstep repeats nothing (a UDP listener or a client behind a proxy may lose)
    reliable_args = ["--reliable-links"] if graph_only and not world_listen and scenario.clock == "lockstep" else []
    claim = PortClaim()  # released once the run goes: its processes have bound their ports by then
    try:
        port = port or free_port()
        world_ep = f"tcp/127.0.0.1:{port}"
        agent_eps = loopback_endpoints(range(1, scenario.n + 1), taken={port}) if graph_only else {}
        links = graph_links(scenario, [world_ep], agent_eps) if graph_only else {}
        info = {"run_id": run_id, "connect": [world_ep]} | ({"agents": agent_eps} if graph_only else {})
        (out / "connect.json").write_text(json.dumps(info))
    except BaseException:
        claim.release()
        raise
    try:
        world = spawn(
            "world",
            ["-m", "zflock.world", "--scenario", scenario_source, "--seed", str(scenario.seed), "--out", str(out),
             "--run-id", run_id, "--listen", world_ep, *[a for ep in world_listen for a in ("--listen", ep)],
             "--clock", scenario.clock, *fault_args, *links_args, *reliable_args] + (["--tracker"] if tracker else [])
            + (["--ros2-poses", ros2_poses] if tracker and ros2_poses else []),
        )
        # started while the world starts; it serves the run until the end, like a router
        servers = []
        if fork_agents:
            zygote = Zygote(["zflock.agent.forked"], logs / "zygote.log", python=python)
            children.append(Child("zygote", zygote.popen, zygote.log))
            servers.append(children[-1])
        if tracker:
            # the pose feed hears every agent's commands: a link to each
            feed_links = [a for ep in agent_eps.values() for a in ("--connect", ep)] + gossip_args
            servers.append(spawn("pose feed", ["-m", "zflock.world.tracker", "--scenario", scenario_source, "--seed",
                                               str(scenario.seed), "--run-id", run_id, "--connect", world_ep,
                                               *feed_links, *(["--ros2-poses", ros2_poses] if ros2_poses else [])]))
        realtime = scenario.clock == "realtime"
        rates = scenario.realtime
        clock_args = (
            ["--clock", "realtime", "--watchdog-s", str(rates.watchdog_s), "--silence-s", str(rates.silence_s)]
            if realtime
            else []
        )
        for i in range(1, scenario.n + 1):
            cfg_path = out / "agents" / f"agent_{i}.json"
            (realtime_agent_config(scenario, i, run_id) if realtime else scenario.agent_config(i, run_id)).save(cfg_path)
            if agent_connect and i in agent_connect:
                zargs = ["--mode", "client", "--connect", agent_connect[i], "--best-effort"]
            elif graph_only:
                zargs = [*link_args(links[i]), *gossip_args]
            else:
                zargs = ["--connect", world_ep, "--listen", "tcp/127.0.0.1:0"]
            spawn(f"agent {i}", ["-m", "zflock.agent", "--config", str(cfg_path), *zargs, *fault_args, *clock_args,
                                 *reliable_args])
        status_conf = zenoh_config("peer", listen=[], connect=[world_ep], gossip=not graph_only)
        with zenoh.open(status_conf) as session, ZenohTransport(session) as tr:
            codec = Codec(run_id, scenario.n_estimates)
            tr.subscribe(Keys(run_id).status(), lambda key, payload: statuses.put(payload))
            failure = _supervise(children, world, statuses, codec, on_status, servers, exits if realtime else None,
                                 tolerate_agent_loss=scenario.liveness.on_agent_loss == "continue",
                                 on_going=claim.release)
            if realtime and world.popen.poll() not in (None, 0):
                _let_agents_leave(children, servers, exits)
    except ZygoteError as exc:
        failure = str(exc)
    except KeyboardInterrupt:
        failure = INTERRUPTED
    finally:
        claim.release()
        # the zygote last: it reports how its children ended
        _end_all([c for c in children if zygote is None or c.popen is not zygote.popen])
        if zygote is not None:
            zygote.close()
    wall = time.perf_counter() - start
    usage = {"zygote": zygote.usage["cpu_s"]} if zygote is not None and zygote.usage else {}
    return _finish(out, scenario, children, failure, wall, exits, usage)


def _supervise(children, world: Child, statuses, codec: Codec, on_status, servers=(), exits=None,
               tolerate_agent_loss=False, on_going: Callable[[], None] = lambda: None) -> str:
    """Wait for the world to finish and the agents to exit; '' or what went wrong.

    Agents exit 0 only after the world's STOP, so any non-zero exit is a failure, except:
    with ``exits`` (a list; realtime runs), once the run goes (the world's first STATUS),
    robots keep going without a lost agent (the world holds its robot still), so its exit
    is appended to ``exits`` instead; with ``tolerate_agent_loss`` (lockstep, on_agent_loss
    = "continue"), the exit of an agent the world reports lost (in a STATUS within
    ``LOSS_REPORT_S``, or in its metrics), which is then ended. ``servers`` (a router, a
    pose feed) serve the run until they are ended: any exit of theirs before the run's end
    is a failure, and the run is over without them. When the world of a lockstep run
    fails, its agents get ``NOTICE_S`` to notice and end by themselves (their logs then say
    what they saw)."""
    world_done_at = None
    going = False
    lost: set[str] = set()  # roles the world reported lost
    exited_at: dict[str, float] = {}
    while True:
        try:
            payload = statuses.get(timeout=POLL_S)
            kind, _, _, body = codec.decode(payload)
            if kind is Kind.STATUS:
                if not going:
                    on_going()
                going = True
                newly = {f"agent {i}" for i in body.get("lost_agents", ())} - lost
                lost.update(newly)
                for child in children:
                    # out of the run; a stopped one would block its peers' publishers once
                    # their socket buffers to it fill up (until the Zenoh lease ends)
                    if child.role in newly and child.popen.poll() is None:
                        signal_group(child.popen.pid, signal.SIGKILL)
                if on_status is not None and "t" in body:
                    on_status(body | {"processes": process_health(children)})
        except (queue.Empty, WireError):
            pass
        if world_done_at is None and world.popen.poll() == 0:
            world_done_at = time.monotonic()
            lost.update(_reported_lost(world))
        for child in children:
            rc = child.popen.poll()
            if rc is None or (rc == 0 and child not in servers) or child.role in lost:
                continue
            if exits is not None and going and child is not world and child not in servers:
                if all(e["pid"] != child.popen.pid for e in exits):
                    exits.append(_exit_record(child))
                continue
            if tolerate_agent_loss and child.role.startswith("agent ") and world.popen.poll() is None:
                if time.monotonic() - exited_at.setdefault(child.role, time.monotonic()) < LOSS_REPORT_S:
                    continue  # the world decides whether this is a loss it goes on without
            if child is world and exits is None:
                _let_agents_notice(children, servers)
            detail = child.last_error_line()
            return f"{child.role} (pid {child.popen.pid}) {exit_text(rc)}" + (f": {detail}" if detail else "")
        if world_done_at is not None:
            if all(c.popen.poll() is not None or c.role in lost for c in children if c not in servers):
                return ""
            if time.monotonic() - world_done_at > EXIT_GRACE_S:
                late = [c.role for c in children if c.popen.poll() is None and c not in servers and c.role not in lost]
                return f"run ended but {', '.join(late)} did not exit within {EXIT_GRACE_S:g} s"


def _exit_record(child: Child) -> dict:
    """How an agent left a realtime run that went on: exit code and its last log line."""
    return {
        "role": child.role,
        "pid": child.popen.pid,
        "exit_code": child.popen.returncode,
        "noticed_wall": time.time(),
        "last_line": child.last_error_line(),
    }


def _let_agents_leave(children: list[Child], servers, exits: list[dict]) -> None:
    """After the world of a realtime run died: give the agents the time they take to halt
    their robots and leave by themselves (agent.realtime.WORLD_GONE_EXIT_S, plus a grace),
    recording how each left; whoever is still running then is ended by the caller."""
    deadline = time.monotonic() + WORLD_GONE_EXIT_S + TERM_GRACE_S
    for c in children:
        if not c.role.startswith("agent ") or c in servers:
            continue
        try:
            c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            continue
        if all(e["pid"] != c.popen.pid for e in exits):
            exits.append(_exit_record(c) | {"after_world_loss": True})


def _reported_lost(world: Child) -> set[str]:
    """The agents the world's metrics.json (next to its log folder) records as lost."""
    try:
        metrics = json.loads((world.log.parent.parent / "metrics.json").read_text())
    except (OSError, ValueError):
        return set()
    return {f"agent {loss['agent']}" for loss in metrics.get("lost_agents", ())}


def _let_agents_notice(children: list[Child], servers) -> None:
    """Wait up to NOTICE_S for the running agents (not stopped ones) to end by themselves."""
    deadline = time.monotonic() + NOTICE_S
    while time.monotonic() < deadline:
        running = [c for c in children if c not in servers and c.popen.poll() is None and not _stopped(c.popen.pid)]
        if not running:
            return
        time.sleep(POLL_S)


def _stopped(pid: int) -> bool:
    """Whether process ``pid`` is stopped (SIGSTOP); False where there is no procfs."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (OSError, IndexError):
        return False


def process_health(children: list[Child]) -> dict[str, str]:
    """Role -> ``running`` or ``exited N`` for every child of the run."""
    return {c.role: "running" if c.popen.poll() is None else f"exited {c.popen.returncode}" for c in children}


def _end_all(children: list[Child]) -> None:
    """SIGTERM every live child, then SIGKILL what is left after a grace period."""
    live = [c for c in children if c.popen.poll() is None]
    for c in live:
        signal_group(c.popen.pid, signal.SIGTERM)
        signal_group(c.popen.pid, signal.SIGCONT)  # a stopped child handles SIGTERM only once continued
    deadline = time.monotonic() + TERM_GRACE_S
    for c in live:
        try:
            c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            signal_group(c.popen.pid, signal.SIGKILL)
            c.popen.wait()


def _finish(
    out: Path, scenario: Scenario, children: list[Child], failure: str, wall: float, exits: list[dict] = (),
    cpu_s: dict[str, float] | None = None,
) -> RunResult:
    """Complete metrics.json; ``cpu_s`` adds CPU seconds of roles that print no summary."""
    path = out / "metrics.json"
    metrics = json.loads(path.read_text()) if path.exists() else {"scenario": scenario.name}
    cpu = {p["role"]: p["cpu_s"] for p in metrics.get("processes", []) if "cpu_s" in p} | (cpu_s or {})
    summaries = _agent_summaries(out, children)
    cpu.update({role: s["cpu_s"] for role, s in summaries.items()})
    rejected = {"world": metrics.get("rejected_messages", {})} | {role: s["rejected"] for role, s in summaries.items()}
    total: dict[str, int] = {}
    for counts in rejected.values():
        for reason, count in counts.items():
            total[reason] = total.get(reason, 0) + count
    metrics["rejected_messages"] = rejected | {"total": total}
    cpu["launcher"] = time.process_time()
    metrics["processes"] = [{"role": "launcher", "pid": os.getpid(), "exit_code": 1 if failure else 0}] + [
        {"role": c.role, "pid": c.popen.pid, "exit_code": c.popen.returncode}
        | ({"last_error": c.last_error_line()} if c.popen.returncode else {})
        for c in children
    ]
    for p in metrics["processes"]:
        if p["role"] in cpu:
            p["cpu_s"] = cpu[p["role"]]
            p["cpu_share_of_wall"] = cpu[p["role"]] / wall
    metrics["wall_s"] = wall
    metrics["speedup_over_realtime"] = scenario.duration / wall
    metrics["clock"] = scenario.clock
    if exits:
        metrics["agent_exits"] = list(exits)
    if failure:
        metrics["status"] = "interrupted" if failure == INTERRUPTED else "failed"
        metrics["failure"] = failure
    elif metrics.get("status") == "running":  # the world ended well but wrote nothing
        metrics["status"] = "failed"
        metrics["failure"] = "the world wrote no metrics"
    write_json(path, metrics)
    return RunResult(ok=not failure, out=out, metrics=metrics, failure=failure, children=children)


def _agent_summaries(out: Path, children: list[Child]) -> dict[str, dict]:
    """The final summary line of every agent that finished (CPU time, rejected messages)."""
    found = {}
    for c in children:
        if c.role.startswith("agent "):
            try:
                found[c.role] = json.loads((out / "logs" / f"{c.role.replace(' ', '_')}.out").read_text())
            except (OSError, ValueError):
                continue
    return found
