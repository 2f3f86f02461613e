"""The world model's all-agents-at-once paths against the per-agent functions they stand for."""

import dataclasses
import math

import numpy as np
import pytest

from zflock.agent.messages import Command
from zflock.tools.lattice import lattice_scenario
from zflock.world.model import WorldModel
from zflock.world.sensing import measure


def _world(n: int, seed: int, **changes) -> WorldModel:
    """A lattice world (scenario fields ``changes``) with poses scattered off the lattice and
    headings all round the circle."""
    scenario, _ = lattice_scenario(n, ticks=5)
    world = WorldModel(dataclasses.replace(scenario, **changes))
    rng = np.random.default_rng(seed)
    world.poses = world.poses + rng.normal(scale=0.05, size=world.poses.shape)
    world.poses[:, 2] = rng.uniform(-math.pi, math.pi, size=n)
    return world


@pytest.mark.parametrize("compass", [True, False])
def test_exact_sensing_of_all_agents_equals_measure_of_each_bit_for_bit(compass):
    world = _world(12, 4, compass=compass)
    refs = world.reference(3)
    got = world.sense_all(3)
    assert len(got) == 12 and world.pinned.sum() == 1
    for i, s in enumerate(got):
        want = measure(world.poses, i, world.neighbours[i], 3, world.time(3), compass=compass,
                       references=refs if world.pinned[i] else None)
        assert (s.tick, s.t, s.compass) == (want.tick, want.t, want.compass)
        assert s.rel_positions.tobytes() == want.rel_positions.tobytes()
        assert s.rel_headings.tobytes() == want.rel_headings.tobytes()
        if world.pinned[i]:
            assert s.references.tobytes() == want.references.tobytes()
        else:
            assert s.references is None and s.reference_rate is None


def test_inputs_of_orders_and_clamps_the_commands():
    world = _world(3, 1, v_max=0.5, w_max=2.0)
    commands = [Command(i + 1, 0, v, w, 0.0, np.zeros(2), np.zeros((1, 2)))
                for i, (v, w) in enumerate([(0.1, -0.2), (0.9, 3.0), (-0.7, -2.5)])]
    np.testing.assert_allclose(world.inputs_of(commands), [[0.1, -0.2], [0.5, 2.0], [-0.5, -2.0]])


@pytest.mark.parametrize("compass", [True, False])
def test_estimates_in_world_stack_in_agent_order_in_the_world_frame(compass):
    world = _world(2, 2, compass=compass)
    world.poses[:, 2] = [math.pi / 2, math.pi]  # body frames a quarter and a half turn round
    commands = [Command(i + 1, 0, 0.0, 0.0, 0.0, np.zeros(2), np.array([[1.0, 2.0 * i]])) for i in range(2)]
    # with a compass the estimates are in the world frame already
    want = [[[1.0, 0.0]], [[1.0, 2.0]]] if compass else [[[0.0, 1.0]], [[-1.0, -2.0]]]
    np.testing.assert_allclose(world.estimates_in_world(commands), want, atol=1e-15)
