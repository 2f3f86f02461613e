"""The world of one run: ground-truth poses, reference signals, sensing, integration.

Used unchanged by the world process and by the in-process reference, which is what makes a
distributed lockstep run equal the reference bit for bit.
"""

from __future__ import annotations

import numpy as np

from agent.wire import Command, Sensing
from world.kinematics import clamp_inputs, unicycle_step
from world.scenario import Scenario
from world.sensing import measure


class WorldModel:
    """Ground truth of one run, advanced one lockstep tick at a time."""

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.poses = scenario.resolved_initial_poses().copy()
        self.noise_rng = np.random.default_rng([scenario.seed, 1])
        self.neighbours = [scenario.neighbours(i) for i in range(scenario.n)]
        self.pinned = np.array([i + 1 in scenario.pinned for i in range(scenario.n)])

    def time(self, tick: int) -> float:
        return tick * self.scenario.dt

    def reference(self, tick: int) -> np.ndarray:
        """World-frame reference signals (K, 2) of this tick: flocking [v0]."""
        return self.scenario.v0.velocity(self.time(tick))[None, :]

    def sense_all(self, tick: int) -> list[Sensing]:
        """Every agent's measurements at ``tick`` (taken at the current poses)."""
        s, t = self.scenario, self.time(tick)
        refs = self.reference(tick)
        return [
            measure(
                self.poses,
                i,
                self.neighbours[i],
                tick,
                t,
                compass=s.compass,
                references=refs if self.pinned[i] else None,
                noise=s.noise,
                rng=self.noise_rng,
            )
            for i in range(s.n)
        ]

    def inputs_of(self, commands: list[Command]) -> np.ndarray:
        """(N, 2) [v, w] of commands ordered by agent, after the actuator limits."""
        raw = np.array([[c.v, c.w] for c in commands])
        return clamp_inputs(raw, self.scenario.v_max, self.scenario.w_max)

    def advance(self, inputs: np.ndarray) -> None:
        self.poses = unicycle_step(self.poses, inputs, self.scenario.dt)

    def estimates_in_world(self, commands: list[Command]) -> np.ndarray:
        """Agents' observer states (N, K, 2) of this tick, turned into the world frame."""
        est = np.stack([c.estimates for c in commands])
        if self.scenario.compass:
            return est
        c, s = np.cos(self.poses[:, 2])[:, None], np.sin(self.poses[:, 2])[:, None]
        x, y = est[..., 0], est[..., 1]
        return np.stack([c * x - s * y, s * x + c * y], axis=-1)
