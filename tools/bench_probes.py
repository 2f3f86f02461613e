"""What the benchmark measures inside one process or beside a run: the control step's and the
codec's CPU per call (:func:`control_step_cpu`), one agent's interpreter under cProfile
(:func:`profile_agent`), and the memory of agents started as a robot starts one
(:func:`standalone_agents`)."""

from __future__ import annotations

import json
import shlex
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

PROFILE_TOP = 15
# what the profile summary adds up, per tick: name -> substrings of the function's label
PROFILE_FOCUS = {
    "agent_step": ("step.py", "(step)"),
    "receive (decode, bookkeeping)": ("process.py", "(receive)"),
    "Codec.decode": ("wire.py", "(decode)"),
    "Codec.estimate (encode)": ("wire.py", "(estimate)"),
    "Codec.command (encode)": ("wire.py", "(command)"),
    "Publisher.put": ("'put' of 'builtins.Publisher'",),
    "SimpleQueue.get": ("'get' of '_queue.SimpleQueue'",),
    "numpy.stack": ("shape_base.py", "(stack)"),
}


def _dist_us(samples_ns: list[int]) -> dict:
    a = np.asarray(samples_ns, dtype=float) / 1000.0
    return {
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "mean_us": float(a.mean()),
        "samples": int(a.size),
    }


def control_step_cpu(scenario) -> dict:
    """Thread-CPU time of every ``agent_step`` call of an in-process run of ``scenario``,
    of the world's own work per tick (and of each of its parts: sensing every agent,
    the inputs, the record without a raw log, the integration), and of packing and decoding
    every real message."""
    from zflock.agent.step import create_agent_step, initial_state, outgoing_estimate
    from zflock.agent.wire import Codec
    from zflock.world.model import WorldModel
    from zflock.world.record import Recorder

    clock = time.thread_time_ns
    world = WorldModel(scenario)
    recorder = Recorder(world, None)
    run_id = "r00000000"  # as long as a real run id, so message sizes match
    configs = [scenario.agent_config(i + 1, run_id) for i in range(scenario.n)]
    neighbours = [np.array(c.neighbours) - 1 for c in configs]
    steps = [create_agent_step(c) for c in configs]
    codec = Codec(run_id, configs[0].n_estimates)
    step_ns: list[int] = []
    world_ns: list[int] = []
    parts: dict[str, list[int]] = {"sense_all": [], "inputs_of": [], "record": [], "advance": []}
    encode: dict[str, list[int]] = {"sense": [], "estimate": [], "command": []}
    decode: dict[str, list[int]] = {"sense": [], "estimate": [], "command": []}
    size: dict[str, list[int]] = {"sense": [], "estimate": [], "command": []}

    def codec_cost(kind: str, pack: Callable, message) -> None:
        t0 = clock()
        payload = pack(message)
        t1 = clock()
        codec.decode(payload)
        t2 = clock()
        encode[kind].append(t1 - t0)
        decode[kind].append(t2 - t1)
        size[kind].append(len(payload))

    states = messages = None
    for tick in range(scenario.ticks):
        t0 = clock()
        sensings = world.sense_all(tick)
        world_t = clock() - t0
        parts["sense_all"].append(world_t)
        if states is None:
            states = [initial_state(c, s) for c, s in zip(configs, sensings)]
            messages = [outgoing_estimate(c, st, 0) for c, st in zip(configs, states)]
        results = []
        for i, cfg in enumerate(configs):
            nbr = [messages[j] for j in neighbours[i]]
            estimates = np.stack([m.estimates for m in nbr])
            velocities = np.stack([m.velocity for m in nbr])
            t0 = clock()
            result = steps[i](states[i], sensings[i], estimates, velocities)
            step_ns.append(clock() - t0)
            results.append(result)
        for s, r in zip(sensings, results):
            codec_cost("sense", codec.sense, s)
            codec_cost("estimate", codec.estimate, r.estimate)
            codec_cost("command", codec.command, r.command)
        states = [r.state for r in results]
        messages = [r.estimate for r in results]
        commands = [r.command for r in results]
        t0 = clock()
        inputs = world.inputs_of(commands)
        t1 = clock()
        recorder.record(tick, commands, inputs)
        t2 = clock()
        world.advance(inputs)
        t3 = clock()
        world_ns.append(world_t + t3 - t0)
        for name, ns in (("inputs_of", t1 - t0), ("record", t2 - t1), ("advance", t3 - t2)):
            parts[name].append(ns)
    recorder.close()
    return {
        "agent_step": _dist_us(step_ns),
        "world_tick": _dist_us(world_ns),
        "world_parts": {name: _dist_us(ns) for name, ns in parts.items()},
        "codec": {
            kind: {"encode": _dist_us(encode[kind]), "decode": _dist_us(decode[kind])} for kind in encode
        },
        "message_bytes": {kind: float(np.mean(v)) for kind, v in size.items()},
        "clock": "time.thread_time_ns (CPU time of the calling thread)",
    }


# --------------------------------------------------------------------------------------
# One repetition of each kind


def _interpreter(folder: Path, first: str) -> Path:
    """``folder/python``: a shell script run as the launcher's interpreter that runs the shell
    line ``first`` (which may exec something else) and otherwise this interpreter."""
    folder.mkdir(parents=True, exist_ok=True)
    wrapper = folder / "python"
    wrapper.write_text(f'#!/bin/sh\n{first}\nexec {shlex.quote(sys.executable)} "$@"\n')
    wrapper.chmod(0o755)
    return wrapper


def profile_agent(scenario, source: Path, folder: Path, agent: int | None = None) -> dict:
    """Run ``scenario`` for real with one agent's main loop (``run_agent``) under cProfile
    (thread CPU clock); the functions that dominate it, per tick. ``agent`` defaults to the
    one with the most neighbours."""
    import pstats

    if agent is None:
        agent = 1 + max(range(scenario.n), key=lambda i: (len(scenario.neighbours(i)), -i))

    stats_path = folder / f"agent_{agent}.prof"
    py = shlex.quote(sys.executable)
    wrapper = _interpreter(folder, f'case " $* " in *"/agents/agent_{agent}.json "*) exec {py} -m zflock.tools.cpuprof '
                                   f'{shlex.quote(str(stats_path))} --within zflock.agent.process:run_agent "$@";; esac')
    # the wrapper is one agent's interpreter: that agent is started by it, not forked
    from zflock.tools.bench import real_once  # the bench's real run, with one agent wrapped

    run = real_once(scenario, source, folder / "run", python=str(wrapper), fork_agents=False)
    stats = pstats.Stats(str(stats_path))
    ticks = scenario.ticks
    total = stats.total_tt

    def label(func) -> str:
        path, line, name = func
        if path == "~":
            return name
        parts = Path(path).parts
        short = "/".join(parts[-2:]) if "site-packages" not in parts else "/".join(parts[parts.index("site-packages") + 1 :])
        return f"{short}:{line}({name})"

    rows = [
        {
            "function": label(func),
            "calls": nc,
            "tottime_s": tt,
            "cumtime_s": ct,
            "tottime_us_per_tick": tt / ticks * 1e6,
            "cumtime_us_per_tick": ct / ticks * 1e6,
        }
        for func, (cc, nc, tt, ct, callers) in stats.stats.items()
    ]
    focus = {
        name: sum(r["cumtime_us_per_tick"] for r in rows if all(part in r["function"] for part in parts))
        for name, parts in PROFILE_FOCUS.items()
    }
    return {
        "n": scenario.n,
        "agent": agent,
        "ticks": ticks,
        "clock": "main thread CPU time (time.thread_time); waiting for messages does not count",
        "main_thread_cpu_s": total,
        "main_thread_cpu_us_per_tick": total / ticks * 1e6,
        "run": run,
        "cumtime_us_per_tick": focus,
        "top_tottime": sorted(rows, key=lambda r: -r["tottime_s"])[:PROFILE_TOP],
        "top_cumtime": sorted(rows, key=lambda r: -r["cumtime_s"])[:PROFILE_TOP],
    }


def standalone_agents(scenario, source: Path, folder: Path, realtime=None) -> dict:
    """A real lockstep run of ``scenario`` whose agents are not forked but started as the
    systemd unit of deploy/ starts one, ``zflock agent`` (here ``python -m zflock.tools.cli
    agent``, the same entry point); each agent's peak resident memory, MB, from the summary
    it prints while alive: of the agent's image (``image_peak_rss_mb``, VmHWM), of its
    command line's parse before the exec (``parse_peak_rss_mb``, agent.options), the larger
    of the two (``peak_rss_mb``: the process's), and its PSS; and how many of the agents had
    numpy in their image (``agents_with_numpy``: none, without a fault plan).

    ``realtime``, a ``(scenario, source)`` on the realtime clock, is run the same way (what a
    robot runs) and its figures are the ``realtime`` entry."""
    from zflock.tools.bench import BenchError, real_once
    from zflock.tools.launcher import launch_run

    # the launcher starts `python -m zflock.agent ARGS` when it forks no agents
    py = shlex.quote(sys.executable)
    wrapper = str(_interpreter(folder, f'if [ "$1 $2" = "-m zflock.agent" ]; then shift 2; '
                                       f'exec {py} -m zflock.tools.cli agent "$@"; fi'))
    real_once(scenario, source, folder / "run", python=wrapper, fork_agents=False)
    result = {"n": scenario.n, "command": "zflock agent --config FILE ... (python -m zflock.tools.cli agent)",
              **_standalone_memory(folder / "run", scenario.n)}
    if realtime is not None:
        rt_scenario, rt_source = realtime
        run = launch_run(rt_scenario, str(rt_source), folder / "realtime", python=wrapper, fork_agents=False)
        if not run.ok:
            raise BenchError(f"run {folder / 'realtime'}: {run.failure} (logs: {folder / 'realtime' / 'logs'})")
        result["realtime"] = {"n": rt_scenario.n, **_standalone_memory(folder / "realtime", rt_scenario.n)}
    return result


def _standalone_memory(run: Path, n: int) -> dict:
    """The memory figures of :func:`standalone_agents` from the agents' summaries of ``run``."""
    from zflock.tools.bench import BenchError, _agent_summaries

    usages = [s["usage"] for s in _agent_summaries(run / "logs")]
    if len(usages) != n or not all(u and u.get("vm_hwm_kb") and u.get("parse_vm_hwm_kb") for u in usages):
        raise BenchError(f"run {run}: not every standalone agent reported its image's and its parse's peak")

    def mb(values_kb: list[int]) -> dict:
        values = [v / 1024.0 for v in values_kb]
        return {"median": float(np.median(values)), "max": max(values)}

    return {
        "peak_rss_mb": mb([max(u["vm_hwm_kb"], u["parse_vm_hwm_kb"]) for u in usages]),
        "image_peak_rss_mb": mb([u["vm_hwm_kb"] for u in usages]),
        "parse_peak_rss_mb": mb([u["parse_vm_hwm_kb"] for u in usages]),
        "pss_mb": mb([u["pss_kb"] for u in usages]),
        "agents_with_numpy": sum(bool(u.get("numpy_loaded")) for u in usages),
    }
