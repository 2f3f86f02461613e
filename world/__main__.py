"""``python -m world``: the world process of a run (what ``zflock run`` starts)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import zenoh

from agent.faults import FaultPlanError, load_fault_plan
from agent.lifecycle import die_with_parent, end_on_signals
from agent.transport import ZenohTransport, zenoh_config
from world.process import WorldError, run_world
from world.scenario import ScenarioError, load_scenario


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m world", description=__doc__)
    parser.add_argument("--scenario", required=True, help="built-in name or TOML file")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--faults", default=None, help="fault plan TOML (replaces the scenario's own)")
    parser.add_argument("--out", required=True, help="run folder")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    parser.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to")
    parser.add_argument("--mode", default="peer", choices=["peer", "client", "router"])
    parser.add_argument("--zenoh-config", default=None)
    parser.add_argument("--parent-pid", type=int, default=None, help="exit when this process dies")
    args = parser.parse_args(argv)
    end_on_signals()
    die_with_parent(args.parent_pid)
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(str(exc), file=sys.stderr)
        return 2
    if args.seed is not None:
        scenario = scenario.with_seed(args.seed)
    if args.faults is not None:
        try:
            scenario = scenario.with_faults(load_fault_plan(args.faults, scenario.n))
        except FaultPlanError as exc:
            print(str(exc), file=sys.stderr)
            return 2
    conf = zenoh_config(args.mode, listen=args.listen, connect=args.connect, config_file=args.zenoh_config)
    try:
        with zenoh.open(conf) as session, ZenohTransport(session) as transport:
            run_world(scenario, transport, args.run_id, Path(args.out))
    except WorldError as exc:
        print(f"world: {exc}", file=sys.stderr)
        return 1
    except zenoh.ZError as exc:
        print(f"world: zenoh: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
