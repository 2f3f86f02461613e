"""One agent process, once its options are checked: its config, its Zenoh sessions, its body
and its loop (lockstep or realtime), its summary line and exit code.

Either ``--config FILE`` (the launcher writes it) or ``--id I``: fetch the agent's own share
of the run from the world over Zenoh, wait for the run, run it and exit when it ends. Entered
from ``python -m zflock.agent`` / ``zflock agent`` (agent.options) or forked (agent.forked).
"""

from __future__ import annotations

import json
import sys
import time

import zenoh

from zflock.agent.body import ROBOTS, DiffDriveBody, DiffDriveDriver, DiffDriveGeometry, SerialLine, SimBody
from zflock.agent.config import AgentConfig, BodyConfig
from zflock.agent.faults import FaultPlanError, Faults, load_fault_plan, parse_fault_text
from zflock.agent.lifecycle import cpu_since, die_with_parent, end_on_signals, process_usage
from zflock.agent.process import AgentError, run_agent
from zflock.agent.remote import FetchError, fetch_plan
from zflock.agent.status import serve_process_status
from zflock.agent.transport import (
    ZenohTransport, unreachable_line, zenoh_config, zenoh_config_from_args, zenoh_error_line,
)


def _body(args, body_config: BodyConfig, agent_id: int, period_s: float, watchdog_s: float):
    if body_config.kind == "sim":
        return SimBody()
    if body_config.kind == "ros2":
        from zflock.agent.ros2.body import open_ros2_body

        return open_ros2_body(body_config, agent_id, period_s, watchdog_s)
    preset = ROBOTS[args.robot]
    geometry = DiffDriveGeometry(
        wheel_radius_m=args.wheel_radius or preset.wheel_radius_m,
        axle_length_m=args.axle_length or preset.axle_length_m,
        max_wheel_rad_s=args.max_wheel or preset.max_wheel_rad_s,
    )
    if body_config.kind == "gpio":
        from zflock.agent.gpio import GpioDriver

        return DiffDriveBody(GpioDriver(body_config.gpio, geometry), watchdog_s)
    return DiffDriveBody(DiffDriveDriver(SerialLine(args.serial, args.baud), geometry), watchdog_s)


def run_process(args) -> int:
    """The agent process of the checked options of :func:`zflock.agent.cli.agent_options`."""
    end_on_signals()
    die_with_parent(args.parent_pid)
    name = f"agent {args.id}" if args.id is not None else "agent"
    cfg, clock, watchdog_s, silence_s = None, args.clock, args.watchdog_s, args.silence_s
    if args.config is not None:
        try:
            cfg = AgentConfig.load(args.config)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"error: agent: {args.config}: cannot load config: {exc}", file=sys.stderr)
            return 2
    fault_plan = None
    if args.faults is not None:
        try:
            fault_plan = load_fault_plan(args.faults)
        except FaultPlanError as exc:
            print(f"error: {name}: {exc}", file=sys.stderr)
            return 2
        if fault_plan.seed is None:
            print(f"error: {name}: {args.faults}: faults.seed: missing (the launcher writes it)", file=sys.stderr)
            return 2
    conf = zenoh_config_from_args(args, connect_wait_s=args.wait)  # for as long as it waits for a world
    body, usage = None, None
    try:
        if cfg is None:
            with zenoh.open(conf) as session:
                plan = fetch_plan(session, args.id, args.run_id, args.wait)
            cfg, clock = plan["agent"], plan["clock"]
            watchdog_s = watchdog_s or plan["watchdog_s"]
            silence_s = silence_s or plan.get("silence_s")
            if fault_plan is None and plan.get("faults"):
                fault_plan = parse_fault_text(plan["faults"], f"the fault plan served to agent {args.id}")
            if "links" in plan and args.mode != "client":
                # a run linked along its graph: the agent's own port and its links to the
                # world and its lower neighbours (higher ones reconnect to that port). A
                # client keeps its one link to the world, which routes for it: a client
                # accepts no sessions, and a listener it cannot use costs Zenoh's acceptor
                # threads a tenth of a core each while neighbours keep dialling it.
                links = plan["links"]
                conf = zenoh_config(args.mode, listen=links["listen"], connect=links["connect"],
                                    config_file=args.zenoh_config, gossip=False, connect_wait_s=args.wait)
        with zenoh.open(conf) as session:
            name = f"agent {cfg.agent_id}"
            faults = None if fault_plan is None else Faults(fault_plan, cfg.dt, fault_plan.seed)
            status = serve_process_status(session, cfg.run_id, name, clock, args.version)
            with ZenohTransport(session, reliable=not args.best_effort) as transport:
                if clock == "lockstep":
                    if args.body_config.kind != "sim":
                        raise ValueError("a robot body runs only under the realtime clock")
                    report = run_agent(cfg, transport, faults=faults, repeats=not args.reliable_links)
                    lockstep_cpu = cpu_since(report.lockstep_cpu_start) if report.lockstep_cpu_start else None
                    summary = {"ticks": report.ticks, "repeated": report.repeated, "lost": report.lost}
                else:
                    # imported here: a lockstep agent (forked from a zygote that imported
                    # this module) does not carry the realtime loop's code in its memory
                    from zflock.agent.realtime import run_realtime_agent
                    from zflock.agent.faults.control import AgentFaults

                    body, lockstep_cpu = _body(args, args.body_config, cfg.agent_id, cfg.dt, watchdog_s or 0.1), None
                    # the plan judges this agent's receivers in wall-clock time (agent.faults.control)
                    with AgentFaults(cfg.agent_id, cfg.neighbours, cfg.run_id, cfg.n_estimates, fault_plan,
                                     transport) as rt_faults:
                        try:
                            report = run_realtime_agent(
                                cfg, rt_faults.transport, body, watchdog_s=watchdog_s or 0.1,
                                silence_s=silence_s or 0.25, max_age_ticks=rt_faults.max_age_ticks,
                            )
                        finally:
                            body.halt()  # at once, also on SIGTERM: before the run's sessions close
                        rt_faults.send_ledger()
                    summary = {"steps": report.steps, "realtime": report.totals}
                usage = process_usage()
            status.undeclare()
    except (AgentError, FetchError) as exc:
        print(str(exc), file=sys.stderr)
        return 1
    except (OSError, ValueError, ImportError) as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        if cfg is not None:
            name = f"agent {cfg.agent_id}"
        if usage is None:
            unreachable = unreachable_line(exc, name, args.connect, args.wait, args.zenoh_config)
            print(unreachable or f"{name}: zenoh: {zenoh_error_line(exc)}", file=sys.stderr)
            return 2 if unreachable else 1
        # the run is over; a link to a frozen (stopped) peer cannot be closed gracefully
        print(f"{name}: zenoh, closing the session after the run: {zenoh_error_line(exc)}", file=sys.stderr)
    finally:
        if body is not None:
            body.close()
    summary = {
        "agent": cfg.agent_id,
        **summary,
        "stop": report.stop_reason,
        "keys_received": sorted(report.keys_received),
        "references_received": report.references_received,
        "rejected": dict(report.rejected),
        "cpu_s": time.process_time(),
        # peak RSS and CPU so far, read while this agent is still alive; and the peak of its
        # command line's parse before the exec (None for a forked agent: it had none), and
        # whether numpy came into this image (a plan's random fates bring it; nothing else)
        "usage": usage and usage | {"parse_vm_hwm_kb": args.parse_peak_kb, "numpy_loaded": "numpy" in sys.modules},
        "lockstep_cpu_s": lockstep_cpu,
    }
    print(json.dumps(summary), flush=True)
    if report.stop_reason != "end of run":
        print(f"agent {cfg.agent_id}: the world stopped the run: {report.stop_reason}", file=sys.stderr)
        return 1
    return 0
