"""``python -m agent``: one agent process (what ``zflock run`` starts, once per agent)."""

from __future__ import annotations

import argparse
import json
import sys
import time

import zenoh

from agent.config import AgentConfig
from agent.faults import FaultPlanError, Faults, load_fault_plan
from agent.lifecycle import cpu_since, die_with_parent, end_on_signals, process_usage
from agent.process import AgentError, run_agent
from agent.transport import ZenohTransport, zenoh_config


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m agent", description=__doc__)
    parser.add_argument("--config", required=True, help="agent config JSON (its own part of the scenario)")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    parser.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on")
    parser.add_argument("--mode", default="peer", choices=["peer", "client"])
    parser.add_argument("--zenoh-config", default=None, help="Zenoh json5 config file to start from")
    parser.add_argument("--parent-pid", type=int, default=None, help="exit when this process dies")
    parser.add_argument("--faults", default=None, help="the run's fault plan TOML (with its seed)")
    parser.add_argument("--best-effort", action="store_true", help="best-effort publishers (lossy UDP links)")
    args = parser.parse_args(argv)
    end_on_signals()
    die_with_parent(args.parent_pid)
    try:
        cfg = AgentConfig.load(args.config)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"agent: {args.config}: cannot load config: {exc}", file=sys.stderr)
        return 2
    faults = None
    if args.faults is not None:
        try:
            plan = load_fault_plan(args.faults)
        except FaultPlanError as exc:
            print(f"agent {cfg.agent_id}: {exc}", file=sys.stderr)
            return 2
        if plan.seed is None:
            print(f"agent {cfg.agent_id}: {args.faults}: faults.seed: missing (the launcher writes it)", file=sys.stderr)
            return 2
        faults = Faults(plan, cfg.dt, plan.seed)
    conf = zenoh_config(args.mode, listen=args.listen, connect=args.connect, config_file=args.zenoh_config)
    try:
        with zenoh.open(conf) as session, ZenohTransport(session, reliable=not args.best_effort) as transport:
            report = run_agent(cfg, transport, faults=faults)
            lockstep_cpu = cpu_since(report.lockstep_cpu_start) if report.lockstep_cpu_start else None
            usage = process_usage()
    except AgentError as exc:
        print(str(exc), file=sys.stderr)
        return 1
    except zenoh.ZError as exc:
        print(f"agent {cfg.agent_id}: zenoh: {exc}", file=sys.stderr)
        return 1
    summary = {
        "agent": cfg.agent_id,
        "ticks": report.ticks,
        "stop": report.stop_reason,
        "keys_received": sorted(report.keys_received),
        "references_received": report.references_received,
        "rejected": dict(report.rejected),
        "repeated": report.repeated,
        "cpu_s": time.process_time(),
        "usage": usage,  # peak RSS and CPU so far, read while this agent is still alive
        "lockstep_cpu_s": lockstep_cpu,
    }
    print(json.dumps(summary), flush=True)
    return 0 if report.stop_reason == "end of run" else 1


if __name__ == "__main__":
    sys.exit(main())
