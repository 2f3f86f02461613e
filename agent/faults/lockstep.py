"""Faults in lockstep: message ``seq`` of a link is the one for tick ``seq``, its time is that
tick's time, and a message late by ``d`` seconds misses ``ceil(d / dt)`` ticks.

:class:`Faults` holds the run's epochs and one :class:`LockstepLink` per link; every process
of a run (the world, each agent, the in-process reference) builds the same one from the same
plan and seed, so all of them agree on every message's fate without talking about it.
"""

from __future__ import annotations

import heapq
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

from zflock.agent.faults.epochs import Epochs, adopt_seed
from zflock.agent.faults.fates import ON_TIME, Fate, LinkFates
from zflock.agent.faults.plan import NO_FAULTS, TICK_EPS, FaultPlan


class LockstepLink:
    """The fates of one link in lockstep: message ``seq`` is the one for tick ``seq``, its
    time is ``seq * dt``; a copy delayed ``d`` seconds is delivered ``ceil(d / dt)`` ticks
    late. The first sensing (tick 0) is never impaired: a run starts from a measured state."""

    def __init__(self, faults: "Faults", channel: str, src: int, dst: int):
        self.faults = faults
        self.fates = LinkFates(0 if faults.seed is None else faults.seed, channel, src, dst)
        self._known: dict[int, Fate] = {}
        self._next = 0
        if channel == "sense":
            self._known[0] = ON_TIME
            self._next = 1

    @property
    def horizon(self) -> int:
        """The highest sequence number that has entered the link."""
        return self._next - 1

    def fate(self, seq: int) -> Fate:
        known = self._known
        if seq in known:
            return known[seq]
        dt, fates = self.faults.dt, self.fates
        while seq not in known:
            m = self._next
            plan = self.faults.plan_at(m)
            self._next += 1
            if plan.empty and fates.idle(m * dt):
                fates.last_seq = m
                known[m] = ON_TIME
                continue
            t_sent = max(m - 1, 0) * dt if fates.channel == "est" else m * dt
            fates.arrive(m, m * dt, plan, t_sent)
            known.update(fates.take_resolved())
        return known[seq]

    def due(self, seq: int) -> tuple[int, ...]:
        """Ticks at which the copies of message ``seq`` are delivered; () if dropped."""
        dt = self.faults.dt
        return tuple(seq + late_ticks(d, dt) for d in self.fate(seq).delays)


def late_ticks(delay: float, dt: float) -> int:
    """Whole ticks a message ``delay`` seconds late misses."""
    return max(0, math.ceil(delay / dt - TICK_EPS))


def late_ticks_array(delays: np.ndarray, dt: float) -> np.ndarray:
    """:func:`late_ticks` of every delay (s) of ``delays`` (finite), as int64."""
    import numpy as np  # here: the fate tables' form; an agent process holds no numpy

    return np.maximum(0.0, np.ceil(delays / dt - TICK_EPS)).astype(np.int64)


class Faults:
    """The faults of one lockstep run: the plan in force from tick 0 and every live change
    (a plan in force from a later tick), with one :class:`LockstepLink` per link."""

    def __init__(self, plan: FaultPlan | None, dt: float, seed: int | None):
        plan = plan or NO_FAULTS
        self.dt = dt
        # None: not known yet (an agent started without a plan); the first live change brings it
        self.seed = plan.seed if plan.seed is not None else None if seed is None else int(seed)
        self.epochs = Epochs(plan)
        self._links: dict[tuple[str, int, int], LockstepLink] = {}
        self.active = self.epochs.active

    def plan_at(self, tick: int) -> FaultPlan:
        return self.epochs.at(tick)

    def change(self, tick: int, plan: FaultPlan | None) -> None:
        """Put ``plan`` (None: no faults) in force from ``tick`` on. Raises ValueError when
        a message of that tick or later has already been judged under the old plan."""
        last = self.epochs[-1].from_tick
        if tick <= last:
            raise ValueError(f"a change must come after tick {last}, got {tick}")
        judged = max((link.horizon for link in self._links.values()), default=-1)
        if judged >= tick:
            raise ValueError(f"messages up to tick {judged} are already judged; cannot change from tick {tick}")
        seed = adopt_seed(self.seed, plan)
        if seed != self.seed:
            self.seed = seed
            for link in self._links.values():
                link.fates.reseed(seed)
        self.epochs.add(tick, plan)
        self.active = self.epochs.active

    def link(self, channel: str, src: int, dst: int) -> LockstepLink:
        key = (channel, src, dst)
        if key not in self._links:
            self._links[key] = LockstepLink(self, channel, src, dst)
        return self._links[key]

    def frozen(self, agent: int, tick: int) -> bool:
        return self.plan_at(tick).frozen(agent, tick * self.dt)

    def max_age_ticks(self, tick: int) -> int | None:
        """The oldest usable neighbour estimate at ``tick`` (ticks), or None when every one is held."""
        return self.plan_at(tick).max_age_ticks(self.dt)


class HoldLast:
    """The newest message delivered so far on one lockstep link (by sequence number: a
    late copy of an older message never replaces a newer one). Ask in tick order."""

    def __init__(self, link: LockstepLink):
        self.link = link
        self._due: list[tuple[int, int]] = []
        self._next = 0
        self.newest: int | None = None

    def at(self, tick: int) -> int | None:
        while self._next <= tick:
            for due in self.link.due(self._next):
                heapq.heappush(self._due, (due, self._next))
            self._next += 1
        while self._due and self._due[0][0] <= tick:
            _, seq = heapq.heappop(self._due)
            self.newest = seq if self.newest is None else max(self.newest, seq)
        return self.newest
