"""The in-process reference: the very same agent and world functions, no Zenoh.

It follows the lockstep contract of DESIGN.md exactly: at tick k every agent uses its
neighbours' estimate messages for tick k (sent at tick k - 1, or the initial round at
tick 0), so a distributed lockstep run must equal it bit for bit.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from agent.step import agent_step, initial_state, outgoing_estimate
from world.model import WorldModel
from world.record import Recorder, prepare_run_folder, write_results
from world.scenario import Scenario


def run_reference(scenario: Scenario, out: Path | None, run_id: str = "reference", progress=None) -> tuple[dict, Recorder]:
    """Run ``scenario`` in this process; write the run folder when ``out`` is given.

    ``progress`` is called as ``progress(tick, ticks)`` now and then, if given.
    """
    start = time.perf_counter()
    if out is not None:
        scenario = prepare_run_folder(out, scenario, run_id, "reference")
    world = WorldModel(scenario)
    recorder = Recorder(world, out)
    configs = [scenario.agent_config(i + 1, run_id) for i in range(scenario.n)]
    neighbours = [np.array(c.neighbours) - 1 for c in configs]
    states = None
    messages = None
    try:
        for tick in range(scenario.ticks):
            sensings = world.sense_all(tick)
            if states is None:
                states = [initial_state(c, s) for c, s in zip(configs, sensings)]
                messages = [outgoing_estimate(c, st, 0) for c, st in zip(configs, states)]
            # every agent's message once, then each agent's neighbours by index
            estimates = np.stack([m.estimates for m in messages])
            velocities = np.stack([m.velocity for m in messages])
            results = [
                agent_step(cfg, states[i], sensings[i], estimates[neighbours[i]], velocities[neighbours[i]])
                for i, cfg in enumerate(configs)
            ]
            states = [r.state for r in results]
            messages = [r.estimate for r in results]
            commands = [r.command for r in results]
            inputs = world.inputs_of(commands)
            recorder.record(tick, commands, inputs)
            world.advance(inputs)
            if progress is not None and tick % 100 == 0:
                progress(tick, scenario.ticks)
    finally:
        recorder.close()
    wall = time.perf_counter() - start
    extra = {
        "clock": "reference",
        "wall_s": wall,
        "speedup_over_realtime": scenario.duration / wall,
        "processes": [{"role": "reference", "pid": os.getpid(), "exit_code": 0}],
    }
    return write_results(out, scenario, recorder, extra), recorder
