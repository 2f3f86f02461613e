"""``zflock agent`` / ``python -m zflock.agent``: the agent process's command line.

Kept apart from :mod:`zflock.agent.runner`, which the zygote imports before it forks the
agents: typer is loaded only by a process that parses a command line, and that process
replaces itself by the agent once the options are checked (:mod:`zflock.agent.options`).
"""

from __future__ import annotations

import sys
from types import SimpleNamespace
from typing import Annotated, Literal, Optional

import typer

from zflock.agent.body import BAUD_RATES, BODIES, ROBOTS
from zflock.agent.config import CLOCKS, BodyConfig, BodyConfigError, load_body_table, parse_body_table
from zflock.agent.ros2.keys import FORMATS as ROS2_FORMATS
from zflock.agent.status import zflock_version
from zflock.tools.cliargs import (
    ArgError, ConnectOpt, ListenOpt, NoGossipOpt, ParentPidOpt, PeerClientModeOpt, ReliableLinksOpt, ZenohConfigOpt,
    check_agent_id, check_positive, check_readable_file, check_serial, new_app,
)

agent_app = new_app()


@agent_app.command("agent")
def agent_command(
    config: Annotated[Optional[str], typer.Option(
        "--config", metavar="FILE", callback=check_readable_file, help="agent config JSON (its own part of the scenario)")] = None,
    agent_id: Annotated[Optional[int], typer.Option(
        "--id", metavar="I", callback=check_agent_id, help="agent id (1..n): fetch its config from the world over Zenoh")] = None,
    run_id: Annotated[Optional[str], typer.Option(
        "--run-id", metavar="ID", help="with --id: the run to join (default: the only one served)")] = None,
    wait: Annotated[float, typer.Option(
        "--wait", callback=check_positive, help="with --id: seconds to wait for a world")] = 120.0,
    clock: Annotated[Literal[CLOCKS], typer.Option("--clock", help="with --config: the run's clock")] = "lockstep",
    watchdog_s: Annotated[Optional[float], typer.Option(
        "--watchdog-s", callback=check_positive, help="measurement/command age bound, s (default 0.1)")] = None,
    silence_s: Annotated[Optional[float], typer.Option(
        "--silence-s", callback=check_positive, help="realtime: silence that means frozen, s (default 0.25)")] = None,
    body: Annotated[Optional[Literal[BODIES]], typer.Option("--body", help="where (v, w) go (realtime; default sim)")] = None,
    body_config: Annotated[Optional[str], typer.Option(
        "--body-config", metavar="FILE", help="TOML file with a [body] table (the options below override it)")] = None,
    ros2_format: Annotated[Optional[Literal[ROS2_FORMATS]], typer.Option("--ros2-format", help="ros2: key format")] = None,
    namespace: Annotated[Optional[str], typer.Option("--namespace", help="ros2: the robot's namespace, e.g. /robot3")] = None,
    topic: Annotated[Optional[str], typer.Option("--topic", help="ros2: velocity topic (default cmd_vel)")] = None,
    domain_id: Annotated[Optional[int], typer.Option("--domain-id", help="ros2: ROS_DOMAIN_ID (default 0)")] = None,
    ros2_connect: Annotated[Optional[list[str]], typer.Option(
        "--ros2-connect", metavar="ENDPOINT", help="ros2: the robot's Zenoh router (default tcp/127.0.0.1:7447); repeatable")] = None,
    serial: Annotated[Optional[str], typer.Option(
        "--serial", metavar="DEVICE", callback=check_serial, help="diffdrive: serial device of the motor board")] = None,
    baud: Annotated[int, typer.Option("--baud", help="diffdrive: serial line speed")] = 115200,
    robot: Annotated[Literal[tuple(sorted(ROBOTS))], typer.Option("--robot", help="diffdrive: geometry preset")] = "gritsbot",
    wheel_radius: Annotated[Optional[float], typer.Option(
        "--wheel-radius", callback=check_positive, help="diffdrive: m (overrides the preset)")] = None,
    axle_length: Annotated[Optional[float], typer.Option(
        "--axle-length", callback=check_positive, help="diffdrive: m (overrides the preset)")] = None,
    max_wheel: Annotated[Optional[float], typer.Option(
        "--max-wheel", callback=check_positive, help="diffdrive: rad/s (overrides the preset)")] = None,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: PeerClientModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    no_gossip: NoGossipOpt = False,
    parent_pid: ParentPidOpt = None,
    faults: Annotated[Optional[str], typer.Option(
        "--faults", metavar="FILE", callback=check_readable_file, help="the run's fault plan TOML (with its seed)")] = None,
    best_effort: Annotated[bool, typer.Option("--best-effort", help="best-effort publishers (lossy UDP links)")] = False,
    reliable_links: ReliableLinksOpt = False,
) -> None:
    """One agent: --config FILE (what zflock run starts), or --id I to fetch its share of the run
    from the world over Zenoh; runs the run and exits when it ends. Once the options are
    checked, the process starts over (same PID) without a command-line parser in memory."""
    options = agent_options(**locals())
    from zflock.agent.options import exec_checked

    try:
        exec_checked(options)
    except OSError as exc:
        raise ArgError(f"agent: cannot start {sys.executable}: {exc.strerror}") from None


def body_options(agent_id, body_config, **flags) -> BodyConfig:
    """The [body] table of --body-config with the command line's body options over it,
    checked as the table is (ArgError naming file, field and value)."""
    name = f"agent {agent_id}" if agent_id is not None else "agent"
    try:
        table = load_body_table(body_config) if body_config else {}
        # an option not given is None, a repeatable one an empty tuple
        table |= {k: list(v) if isinstance(v, tuple) else v for k, v in flags.items() if v not in (None, ())}
        config = parse_body_table(table, body_config or "the command line")
        if config.kind == "ros2":
            from zflock.agent.ros2.messages import typestore

            typestore()  # the extra zflock[ros2] is there, before any wait for a world
    except (BodyConfigError, ImportError) as exc:
        raise ArgError(f"{name}: {exc}") from None
    return config


def agent_options(*, config, agent_id, run_id, wait, clock, watchdog_s, silence_s, body, body_config, ros2_format,
                  namespace, topic, domain_id, ros2_connect, serial, baud, robot, wheel_radius, axle_length,
                  max_wheel, connect, listen, mode, zenoh_config, no_gossip, parent_pid, faults,
                  best_effort, reliable_links) -> SimpleNamespace:
    """The options of one agent process, checked (ArgError), as :func:`zflock.agent.runner.run_process` takes them."""
    if (config is None) == (agent_id is None):
        raise ArgError("agent: give exactly one of --config FILE and --id I")
    body_config = body_options(agent_id, body_config, kind=body, key_format=ros2_format, namespace=namespace,
                               topic=topic, domain_id=domain_id, connect=ros2_connect)
    if body_config.kind == "diffdrive" and serial is None:
        raise ArgError("--body diffdrive needs --serial DEVICE")
    if reliable_links and best_effort:
        raise ArgError("agent: --reliable-links and --best-effort exclude each other (best-effort publishers may lose messages)")
    if baud not in BAUD_RATES:
        raise ArgError(f"--baud {baud}: one of {', '.join(map(str, BAUD_RATES))}")
    return SimpleNamespace(
        config=config, id=agent_id, run_id=run_id, wait=wait, clock=clock, watchdog_s=watchdog_s, silence_s=silence_s,
        body=body_config.kind, body_config=body_config, serial=serial, baud=baud, robot=robot, wheel_radius=wheel_radius, axle_length=axle_length,
        max_wheel=max_wheel, connect=connect or [], listen=listen or None, mode=mode, zenoh_config=zenoh_config,
        gossip=not no_gossip, parent_pid=parent_pid, faults=faults, best_effort=best_effort,
        reliable_links=reliable_links,
        parse_peak_kb=None,  # the parse's own peak memory, once it hands the options over (agent.options)
        version=zflock_version(),  # looked up here: the agent's process need not import importlib.metadata
    )


def parse_agent_argv(argv: list[str]) -> SimpleNamespace:
    """The checked options of ``python -m zflock.agent ARGV``, parsed here (the launcher
    parses them for the agents the zygote forks, which then need no parser of their own)."""
    command = typer.main.get_command(agent_app)
    with command.make_context("agent", list(argv)) as ctx:
        return agent_options(**ctx.params)
