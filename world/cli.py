"""``zflock world`` and ``zflock posefeed`` (``python -m zflock.world``, ``python -m
zflock.world.tracker``): the command lines of the world's processes.

Light at import (typer only); each command imports its process's modules when it runs.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Annotated, Literal, Optional

import typer

from zflock.agent.config import CLOCKS
from zflock.agent.transport import CLIENT_CONNECT_S
from zflock.agent.wire import POSE_FEED_KEY
from zflock.tools.cliargs import (
    ArgError, ConnectOpt, ListenOpt, NoGossipOpt, ParentPidOpt, PeerClientModeOpt, ReliableLinksOpt, ZenohConfigOpt,
    check_positive, check_readable_file, check_seed, new_app,
)

world_app = new_app()
CONNECT_TIMEOUT_S = 30.0

ScenarioOpt = Annotated[Optional[str], typer.Option(
    "--scenario", metavar="SCENARIO", help="built-in scenario name or TOML file")]
SeedOpt = Annotated[Optional[int], typer.Option(
    "--seed", callback=check_seed, help="override the scenario's seed (a non-negative integer)")]


@world_app.command("world")
def world_command(
    source: Annotated[Optional[str], typer.Argument(
        metavar="SCENARIO", help="built-in scenario name or TOML file (or --scenario)", show_default=False)] = None,
    scenario: ScenarioOpt = None,
    seed: SeedOpt = None,
    faults: Annotated[Optional[str], typer.Option(
        "--faults", metavar="FILE", callback=check_readable_file, help="fault plan TOML (replaces the scenario's own)")] = None,
    out: Annotated[Optional[str], typer.Option(
        "--out", metavar="DIR", help="run folder (default runs/<name>-<run id>); refused if it holds files")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="empty an existing --out folder first")] = False,
    run_id: Annotated[Optional[str], typer.Option("--run-id", metavar="ID", help="the run's id (default: a new one)")] = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    mode: Annotated[Optional[Literal["peer", "client", "router"]], typer.Option(
        "--mode", help="Zenoh mode (default: the config file's, else peer)")] = None,
    zenoh_config: ZenohConfigOpt = None,
    no_gossip: NoGossipOpt = False,
    clock: Annotated[Optional[Literal[CLOCKS]], typer.Option("--clock", help="override the scenario's clock")] = None,
    tracker: Annotated[bool, typer.Option("--tracker", help="tracker mode (realtime): poses from a pose feed")] = False,
    tracker_key: Annotated[str, typer.Option("--tracker-key", metavar="KEY", help="with --tracker: the pose feed's key")]
    = POSE_FEED_KEY,
    parent_pid: ParentPidOpt = None,
    wait: Annotated[float, typer.Option(
        "--wait", callback=check_positive, help="seconds to try the --connect endpoints")] = CONNECT_TIMEOUT_S,
    agent_links: Annotated[Optional[str], typer.Option(
        "--agent-links", metavar="CONNECT_JSON", callback=check_readable_file,
        help="a run linked along its graph: the run's connect.json, whose agent endpoints the world serves "
             "each agent with its plan")] = None,
    ros2_poses: Annotated[Optional[str], typer.Option(
        "--ros2-poses", metavar="TOPICS_TOML", callback=check_readable_file,
        help="tracker mode: also poses from ROS 2 PoseStamped topics mapped to agents in this file (zflock[ros2])")] = None,
    reliable_links: ReliableLinksOpt = False,
) -> int:
    """The world of a run: integrates the robots, serves the agents their plans, records the run."""
    if (source is None) == (scenario is None):
        raise ArgError("world: give the scenario once (SCENARIO or --scenario SCENARIO)")
    from zflock.world.__main__ import run_process

    return run_process(SimpleNamespace(
        scenario=source or scenario, seed=seed, faults=faults, out=out, overwrite=overwrite, run_id=run_id,
        listen=listen or [], connect=connect or None, mode=mode, zenoh_config=zenoh_config, gossip=not no_gossip,
        clock=clock, tracker=tracker_key if tracker else None, parent_pid=parent_pid, wait=wait, agent_links=agent_links,
        ros2_poses=ros2_poses, reliable_links=reliable_links,
    ))


@world_app.command("posefeed")
def posefeed_command(
    scenario: Annotated[str, typer.Option(
        "--scenario", metavar="SCENARIO", help="built-in name or TOML file (robots, initial poses)")],
    run_id: Annotated[str, typer.Option("--run-id", metavar="ID", help="the run whose commands drive the robots")],
    seed: SeedOpt = None,
    key: Annotated[str, typer.Option("--key", help="pose feed key expression")] = POSE_FEED_KEY,
    rate: Annotated[float, typer.Option("--rate", callback=check_positive, help="integration and publishing rate, Hz")] = 120.0,
    noise: Annotated[tuple[float, float], typer.Option(
        "--noise", metavar="POS_M HEADING_RAD", help="Gaussian tracking noise of the published poses")] = (0.0, 0.0),
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    mode: PeerClientModeOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    no_gossip: NoGossipOpt = False,
    parent_pid: ParentPidOpt = None,
    wait: Annotated[float, typer.Option(
        "--wait", callback=check_positive, help="client: seconds to try --connect")] = CLIENT_CONNECT_S,
    ros2_poses: Annotated[Optional[str], typer.Option(
        "--ros2-poses", metavar="TOPICS_TOML", callback=check_readable_file,
        help="publish ROS 2 PoseStamped on the topics of this map instead (zflock[ros2])")] = None,
) -> int:
    """The pose-feed simulator of tracker mode: robots that follow the run's commands, their poses
    published on a pose-feed key (as a motion-capture bridge would)."""
    if min(noise) < 0:
        raise ArgError(f"--noise {noise[0]:g} {noise[1]:g}: standard deviations are not negative")
    from zflock.world.tracker import run_feed_process

    return run_feed_process(SimpleNamespace(
        scenario=scenario, run_id=run_id, seed=seed, key=key, rate=rate, noise=noise, connect=connect or [],
        listen=listen or None, mode=mode, zenoh_config=zenoh_config, gossip=not no_gossip, parent_pid=parent_pid,
        wait=wait, ros2_poses=ros2_poses,
    ))
