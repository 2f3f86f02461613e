"""The world of one run: ground-truth poses, reference signals, sensing, integration.

Used unchanged by the world process and by the in-process reference, which is what makes a
distributed lockstep run equal the reference bit for bit.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from zflock.agent.messages import Command, Sensing
from zflock.world.kinematics import clamp_inputs, unicycle_step, wrap_angles
from zflock.world.scenario import Scenario
from zflock.world.sensing import heading_turns, measure, proximity, to_body, walls


class WorldModel:
    """Ground truth of one run, advanced one lockstep tick at a time.

    Attributes
    ----------
    poses : (N, 3)
        [x m, y m, theta rad] of the current tick.
    target : TargetState or None
        The target at the current tick (target law only). It is advanced with the poses,
        so an evading target reacts to where the agents are.
    """

    def __init__(self, scenario: Scenario):
        self.scenario = scenario
        self.poses = scenario.resolved_initial_poses().copy()
        self.noise_rng = np.random.default_rng([scenario.seed, 1])
        self.neighbours = [scenario.neighbours(i) for i in range(scenario.n)]
        # every agent's neighbour list back to back: arc e runs from _src[e] to _dst[e]
        self._dst = np.concatenate(self.neighbours).astype(int)
        self._src = np.repeat(np.arange(scenario.n), [len(nb) for nb in self.neighbours])
        ends = np.cumsum([len(nb) for nb in self.neighbours]).tolist()
        self._arcs = [slice(a, b) for a, b in zip([0] + ends[:-1], ends)]  # agent i's arcs
        self.pinned = np.array([i + 1 in scenario.pinned for i in range(scenario.n)])
        self._pinned_ids = np.flatnonzero(self.pinned).tolist()
        self.target = None if scenario.target is None else scenario.target.start(self.poses, scenario.dt)

    def time(self, tick: int) -> float:
        return tick * self.scenario.dt

    def _target_at(self, tick: int):
        # The target is a state, not a function of time: only the current tick exists.
        if tick != self.target.tick:
            raise ValueError(f"the world is at tick {self.target.tick}, not {tick}")
        return self.target

    def reference(self, tick: int) -> np.ndarray:
        """World-frame reference signals (K, 2) of this tick.

        Flocking ``[v0]`` (m/s); target ``[v_T, e_T]`` (m/s, m) with e_T = p_T - p_leader.
        """
        if self.target is None:
            return self.scenario.v0.velocity(self.time(tick))[None, :]
        target = self._target_at(tick)
        return np.stack([target.velocity, target.position - self.poses[self.scenario.leader - 1, :2]])

    def reference_rate(self, tick: int) -> np.ndarray | None:
        """The target's acceleration (2,) at this tick, world frame, m/s^2; None in flocking."""
        return None if self.target is None else self._target_at(tick).acceleration

    def sense_all(self, tick: int) -> list[Sensing]:
        """Every agent's measurements at ``tick`` (taken at the current poses).

        Only pinned agents get the reference signals (and, for the target leader, the
        target's acceleration); everybody else gets None for both. With a safety filter
        every agent also gets its proximity (and wall) measurements.
        """
        s, t = self.scenario, self.time(tick)
        refs, rate = self.reference(tick), self.reference_rate(tick)
        if not s.noise.active:
            return self._with_proximity(self._sense_exact(tick, t, refs, rate))
        return self._with_proximity([
            measure(
                self.poses,
                i,
                self.neighbours[i],
                tick,
                t,
                compass=s.compass,
                references=refs if self.pinned[i] else None,
                reference_rate=rate if self.pinned[i] else None,
                noise=s.noise,
                rng=self.noise_rng,
            )
            for i in range(s.n)
        ])

    def _with_proximity(self, sensings: list[Sensing]) -> list[Sensing]:
        """``sensings`` with every agent's proximity and wall measurements (safety filter only)."""
        safety = self.scenario.safety
        if safety is None:
            return sensings
        noise = self.scenario.noise
        seen = proximity(self.poses, safety.sensing_radius, noise, self.noise_rng if noise.active else None)
        near = [None] * len(sensings) if safety.arena is None else walls(self.poses, safety.arena, safety.sensing_radius)
        # positional, as in _sense_exact: a replace() per agent and tick costs more than the rest
        return [Sensing(x.tick, x.t, x.rel_positions, x.rel_headings, x.compass, x.references, x.reference_rate, p, w)
                for x, p, w in zip(sensings, seen, near)]

    def _sense_exact(self, tick: int, t: float, refs: np.ndarray, rate: np.ndarray | None) -> list[Sensing]:
        """:func:`world.sensing.measure` without noise for every agent at once: the same
        operations on the arcs of all agents together, so the same numbers."""
        poses, src, dst = self.poses, self._src, self._dst
        theta = poses[:, 2]
        c, s = heading_turns(theta)
        c, s = c[src], s[src]
        offsets = poses[dst] - poses[src]
        x, y = offsets[:, 0], offsets[:, 1]
        rel_body = np.empty((src.size, 2))
        rel_body[:, 0] = c * x + s * y
        rel_body[:, 1] = -s * x + c * y
        rel_heading = wrap_angles(theta[dst] - theta[src])
        compass = self.scenario.compass
        headings = theta.tolist() if compass else [None] * len(self._arcs)
        # positional: a frozen dataclass is built much faster so (one per agent and tick)
        out = [Sensing(tick, t, rel_body[arcs], rel_heading[arcs], heading) for arcs, heading in zip(self._arcs, headings)]
        for i in self._pinned_ids:
            out[i] = dataclasses.replace(out[i], references=to_body(refs, theta[i]),
                                         reference_rate=None if rate is None else to_body(rate, theta[i]))
        return out

    def inputs_of(self, commands: list[Command]) -> np.ndarray:
        """(N, 2) [v, w] of commands ordered by agent, after the actuator limits."""
        # a flat list converts faster than a list of pairs
        raw = np.array([x for c in commands for x in (c.v, c.w)]).reshape(-1, 2)
        return clamp_inputs(raw, self.scenario.v_max, self.scenario.w_max)

    def advance(self, inputs: np.ndarray) -> None:
        """Integrate every agent over one tick with ``inputs`` (N, 2), then the target."""
        self.poses = unicycle_step(self.poses, inputs, self.scenario.dt)
        if self.target is not None:
            self.target = self.scenario.target.advance(self.target, self.poses, self.scenario.dt)

    def estimates_in_world(self, commands: list[Command]) -> np.ndarray:
        """Agents' observer states (N, K, 2) of this tick, turned into the world frame."""
        # np.array of equal-shaped arrays stacks them as np.stack does, at half the cost
        return self.estimates_to_world(np.array([c.estimates for c in commands], dtype=float))

    def estimates_to_world(self, est: np.ndarray) -> np.ndarray:
        """Observer states (N, K, 2) in the agents' working frames -> world frame."""
        if self.scenario.compass:
            return est
        c, s = np.cos(self.poses[:, 2])[:, None], np.sin(self.poses[:, 2])[:, None]
        x, y = est[..., 0], est[..., 1]
        return np.stack([c * x - s * y, s * x + c * y], axis=-1)
