"""``python -m zflock.world``: the world process of a run (what ``zflock run`` starts)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import zenoh

from zflock.agent.faults import FaultPlanError, load_fault_plan
from zflock.agent.lifecycle import die_with_parent, end_on_signals
from zflock.agent.status import serve_process_status
from zflock.agent.transport import unreachable_line, zenoh_config_from_args, zenoh_error_line
from zflock.world.process import WorldError
from zflock.world.runfolder import RunFolderError, claim_run_folder, set_status
from zflock.world.scenario import ScenarioError
from zflock.world.scenario_file import load_scenario
from zflock.tools.launcher import new_run_id
from zflock.world.serve import graph_links, serve_world


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (``zflock world --help`` lists the options) and run; the exit code."""
    from zflock.tools.cliargs import run_app
    from zflock.world.cli import world_app

    return run_app(world_app, argv, "python -m zflock.world", "world")


def run_process(args) -> int:
    """The world process of the checked options of :func:`zflock.world.cli.world_command`."""
    end_on_signals()
    die_with_parent(args.parent_pid)
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.seed is not None:
        scenario = scenario.with_seed(args.seed)
    if args.faults is not None:
        try:
            scenario = scenario.with_faults(load_fault_plan(args.faults, scenario.n))
        except FaultPlanError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    pose_map = None
    if args.ros2_poses is not None:
        from zflock.world.ros2_poses import load_pose_map

        try:
            pose_map = load_pose_map(args.ros2_poses, scenario.n)
        except (ValueError, ImportError) as exc:  # ImportError: the extra zflock[ros2] is missing
            print(f"error: world: {exc}", file=sys.stderr)
            return 2
        args.tracker = args.tracker or POSE_FEED_KEY
    clock = "realtime" if args.tracker is not None else args.clock
    if clock is not None:
        scenario = scenario.with_clock(clock)
    links = None
    if args.agent_links is not None:
        try:
            info = json.loads(Path(args.agent_links).read_text())
            agents = {int(i): str(ep) for i, ep in info["agents"].items()}
            links = graph_links(scenario, [str(ep) for ep in info["connect"]], agents)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            print(f"error: world: {args.agent_links}: not a connect.json with every agent's endpoint "
                  f"({type(exc).__name__}: {exc})", file=sys.stderr)
            return 2
    run_id = args.run_id or new_run_id()
    out = None if args.out is None else Path(args.out)
    default = Path(f"runs/{scenario.name}-{run_id}")
    try:
        claim_run_folder(out, default, run_id, overwrite=args.overwrite, check_only=True)
    except RunFolderError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    conf = zenoh_config_from_args(args, connect_wait_s=args.wait)  # a router may start after the world
    metrics = folder = None
    try:
        with zenoh.open(conf) as session:
            # claimed once the links are up: a world that reaches nobody leaves no folder
            folder = claim_run_folder(out, default, run_id, overwrite=args.overwrite)
            print(f"world: run {run_id} ({scenario.clock}), {scenario.n} agents, folder {folder}", flush=True)
            status = serve_process_status(session, run_id, "world", scenario.clock)
            metrics = serve_world(scenario, session, run_id, folder, tracker_key=args.tracker, links=links,
                                  pose_map=pose_map, repeats=not args.reliable_links)
            status.undeclare()
    except RunFolderError as exc:  # taken between the check and the claim
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except WorldError as exc:
        set_status(folder, "failed", failure=str(exc))
        print(f"world: {exc}", file=sys.stderr)
        return 1
    except SystemExit:  # SIGTERM or SIGINT (end_on_signals)
        if metrics is None and folder is not None:
            set_status(folder, "interrupted")
        raise
    except zenoh.ZError as exc:
        if metrics is not None:
            # the run is over; a link to a frozen (stopped) agent cannot be closed gracefully
            print(f"world: zenoh, closing the session after the run: {zenoh_error_line(exc)}", file=sys.stderr)
            return 0
        unreachable = unreachable_line(exc, "world", args.connect, args.wait, args.zenoh_config)
        print(unreachable or f"world: zenoh: {zenoh_error_line(exc)}", file=sys.stderr)
        return 2 if unreachable else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
