"""The in-process probes of the benchmark (no processes)."""

import numpy as np

from zflock.tools.bench_probes import control_step_cpu
from zflock.tools.lattice import lattice_scenario


def test_the_world_tick_is_the_sum_of_its_parts_and_every_message_is_timed():
    scenario, _ = lattice_scenario(6, ticks=12)
    cpu = control_step_cpu(scenario)
    parts = cpu["world_parts"]
    assert set(parts) == {"sense_all", "inputs_of", "record", "advance"}
    for dist in (cpu["world_tick"], cpu["agent_step"], *parts.values()):
        assert dist["median_us"] > 0 and dist["p99_us"] >= dist["median_us"]
    assert all(p["samples"] == 12 for p in parts.values()) and cpu["agent_step"]["samples"] == 6 * 12
    # each tick's world time is read off the same clock readings as its parts: the means add up
    np.testing.assert_allclose(sum(p["mean_us"] for p in parts.values()), cpu["world_tick"]["mean_us"], rtol=1e-9)
    for kind in ("sense", "estimate", "command"):
        assert cpu["codec"][kind]["encode"]["samples"] == 6 * 12 and cpu["message_bytes"][kind] > 0
