"""Network fault plans and the fate of every message, as pure functions of data.

A :class:`FaultPlan` says, per directed link and channel and on a timeline in simulated
seconds, how messages are delayed, lost, duplicated and rate limited, which links a
partition cuts and which agents are frozen. :class:`LinkFates` turns a plan into the fate of
each message of one link: dropped, or delivered after a delay (one entry per copy).

Every random decision is a uniform number drawn from a counter-based generator (Philox keyed
by a SeedSequence of ``(seed, channel, src, dst, stream, block)``) at position ``seq``: it
depends on nothing but those integers, so the same seed gives the same fates whatever the
process scheduling, and two controllers run with the same seed see the same loss pattern.
Models with memory (Gilbert-Elliott, netem's 4-state chain, FIFO ordering, a finite queue)
are fed these draws in sequence order, which keeps them pure functions of the same integers.

Channels are named as in the wire keys: ``est`` (agent j -> neighbour i), ``sense`` (world,
id 0, -> agent i) and ``cmd`` (agent i -> world). In lockstep the sequence number of a
message is the tick it is for, and its time is that tick's time (see :class:`Faults`).
"""

from __future__ import annotations

import functools
import heapq
import math
import os
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

CHANNELS = ("est", "sense", "cmd")
# The wire's message kinds (agent.wire.Kind) of each channel, and "net" for a link of
# tools.proxy (packets, not messages): part of the random key.
CHANNEL_CODE = {"sense": 3, "est": 4, "cmd": 5, "net": 100}
WORLD = 0
STALENESS = ("hold", "max_age")
ORDERS = ("fifo", "reorder")
QUEUE_DROPS = ("newest", "oldest")
BLOCK = 256  # draws generated per generator call
AGE_BINS = 20  # ledger: ages of held messages are counted one by one up to this many ticks
TICK_EPS = 1e-9  # a delay of exactly D ticks (up to rounding) costs D ticks, not D + 1

# Independent random streams of one link.
_LOSS, _LOSS2, _DELAY, _DUP, _DUP_DELAY = range(1, 6)


class FaultPlanError(ValueError):
    """An invalid fault plan; the message is one line: ``file: field: problem``."""


# --------------------------------------------------------------------------------------
# Timeline values


@dataclass(frozen=True)
class Ramp:
    """A number on the timeline: piecewise linear through ``points`` ((t s, value), ...),
    held constant before the first and after the last point. One point is a constant."""

    points: tuple[tuple[float, float], ...]

    @classmethod
    def constant(cls, value: float) -> "Ramp":
        return cls(((0.0, float(value)),))

    def at(self, t: float) -> float:
        pts = self.points
        if len(pts) == 1 or t <= pts[0][0]:
            return pts[0][1]
        for (t0, v0), (t1, v1) in zip(pts, pts[1:]):
            if t < t1:
                return v0 + (v1 - v0) * (t - t0) / (t1 - t0)
        return pts[-1][1]

    @property
    def peak(self) -> float:
        return max(v for _, v in self.points)


# --------------------------------------------------------------------------------------
# Loss models: step(state, draws, seq, t) -> (lost, new state)


@dataclass(frozen=True)
class Bernoulli:
    """Each message is lost independently with probability ``p``."""

    p: Ramp

    def initial(self):
        return None

    def step(self, state, u1: float, u2: float, seq: int, t: float):
        return u1 < self.p.at(t), state


@dataclass(frozen=True)
class GilbertElliott:
    """netem's ``loss gemodel p r 1-h 1-k``: Good -> Bad with ``p``, Bad -> Good with ``r``;
    a message is lost with ``1-k`` in Good and ``1-h`` in Bad (the state it meets, before
    the transition, as netem does). Starts in Good."""

    p: Ramp
    r: Ramp
    one_minus_h: Ramp
    one_minus_k: Ramp

    def initial(self):
        return "good"

    def step(self, state, u1: float, u2: float, seq: int, t: float):
        if state == "good":
            lost = u2 < self.one_minus_k.at(t)
            return lost, "bad" if u1 < self.p.at(t) else "good"
        lost = u2 < self.one_minus_h.at(t)
        return lost, "good" if u1 < self.r.at(t) else "bad"


@dataclass(frozen=True)
class FourState:
    """netem's ``loss state p13 p31 p32 p23 p14`` (Salsano et al.): 1 = received in a gap,
    2 = received in a burst, 3 = lost in a burst, 4 = isolated loss; the state entered
    decides the message. Starts in state 1."""

    p13: Ramp
    p31: Ramp
    p32: Ramp
    p23: Ramp
    p14: Ramp

    def initial(self):
        return 1

    def step(self, state, u1: float, u2: float, seq: int, t: float):
        if state == 1:
            p14 = self.p14.at(t)
            if u1 < p14:
                return True, 4
            if u1 < p14 + self.p13.at(t):
                return True, 3
            return False, 1
        if state == 2:
            return (True, 3) if u1 < self.p23.at(t) else (False, 2)
        if state == 3:
            p32 = self.p32.at(t)
            if u1 < p32:
                return False, 2
            if u1 < p32 + self.p31.at(t):
                return False, 1
            return True, 3
        return False, 1


@dataclass(frozen=True)
class Pattern:
    """Deterministic loss: every ``every``-th message (``seq % every == offset``) and every
    message whose time falls in one of ``windows`` ((t1, t2) s, t1 <= t < t2)."""

    every: int = 0
    offset: int = 0
    windows: tuple[tuple[float, float], ...] = ()

    def initial(self):
        return None

    def step(self, state, u1: float, u2: float, seq: int, t: float):
        lost = (self.every > 0 and seq % self.every == self.offset) or any(a <= t < b for a, b in self.windows)
        return lost, state


# --------------------------------------------------------------------------------------
# Delay models: seconds(u, t) -> delay in s (>= 0)


@dataclass(frozen=True)
class Constant:
    value: Ramp

    def seconds(self, u: float, t: float) -> float:
        return max(0.0, self.value.at(t))


@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high] s (netem's ``delay d j`` is low = d - j, high = d + j)."""

    low: Ramp
    high: Ramp

    def seconds(self, u: float, t: float) -> float:
        lo, hi = self.low.at(t), self.high.at(t)
        return max(0.0, lo + u * (hi - lo))


@functools.cache
def _std_normal():
    # imported on first use: statistics brings decimal, fractions and random (0.7 MB in
    # every agent process), and only this delay model needs it
    from statistics import NormalDist

    return NormalDist()


@dataclass(frozen=True)
class TruncatedNormal:
    """Normal(mean, std) conditioned on [low, high] s, drawn by inverting the CDF."""

    mean: Ramp
    std: Ramp
    low: Ramp
    high: Ramp

    def seconds(self, u: float, t: float) -> float:
        mu, sd, lo, hi = self.mean.at(t), self.std.at(t), self.low.at(t), self.high.at(t)
        if sd <= 0.0:
            return min(max(mu, lo), hi)
        normal = _std_normal()
        a, b = normal.cdf((lo - mu) / sd), normal.cdf((hi - mu) / sd)
        q = min(max(a + u * (b - a), 1e-15), 1.0 - 1e-15)
        return max(0.0, min(max(mu + sd * normal.inv_cdf(q), lo), hi))


@dataclass(frozen=True)
class BoundedPareto:
    """Pareto with ``shape`` on [low, high] s (low > 0): heavy-tailed, bounded."""

    shape: Ramp
    low: Ramp
    high: Ramp

    def seconds(self, u: float, t: float) -> float:
        k, lo, hi = self.shape.at(t), self.low.at(t), self.high.at(t)
        return lo / (1.0 - u * (1.0 - (lo / hi) ** k)) ** (1.0 / k)


@dataclass(frozen=True)
class Empirical:
    """Delays drawn uniformly from a measured trace (``path``: one delay in seconds per line)."""

    path: str
    samples: tuple[float, ...]

    def seconds(self, u: float, t: float) -> float:
        return self.samples[min(int(u * len(self.samples)), len(self.samples) - 1)]


@dataclass(frozen=True)
class Rate:
    """A link serving ``per_s`` messages per second with a waiting room of ``queue``
    messages; when it is full the arriving (``drop = newest``) or the longest-waiting
    (``drop = oldest``) message is dropped."""

    per_s: Ramp
    queue: int
    drop: str


# --------------------------------------------------------------------------------------
# The plan


@dataclass(frozen=True)
class LinkRule:
    """One impairment phase: on ``channels`` and ``links`` (None: every link), for messages
    whose time is in [start, end), the fields that are not None replace earlier rules'."""

    channels: frozenset[str]
    links: frozenset[tuple[int, int]] | None
    start: float
    end: float
    loss: object = None
    delay: object = None
    duplicate: Ramp | None = None
    order: str | None = None
    rate: Rate | None = None

    def applies(self, channel: str, src: int, dst: int, t: float) -> bool:
        return (
            channel in self.channels
            and (self.links is None or (src, dst) in self.links)
            and self.start <= t < self.end
        )


@dataclass(frozen=True)
class Partition:
    """Cuts estimate links from ``start`` to ``end`` s: between ``groups`` (agents in no
    group form one more group) and the directed ``cut`` links."""

    groups: tuple[frozenset[int], ...]
    cut: frozenset[tuple[int, int]]
    start: float
    end: float

    def separates(self, src: int, dst: int, t: float) -> bool:
        if not self.start <= t < self.end:
            return False
        if (src, dst) in self.cut:
            return True
        if not self.groups:
            return False
        return self._group(src) != self._group(dst)

    def _group(self, agent: int) -> int:
        return next((g for g, members in enumerate(self.groups) if agent in members), -1)


@dataclass(frozen=True)
class Freeze:
    """``agents`` stop computing, sending and receiving from ``start`` to ``end`` s."""

    agents: frozenset[int]
    start: float
    end: float

    def holds(self, agent: int, t: float) -> bool:
        return agent in self.agents and self.start <= t < self.end


@dataclass(frozen=True)
class LinkConfig:
    """What the plan says about one message; ``loss_rule`` identifies the rule whose loss
    model is in force (a stateful model restarts when it changes)."""

    loss: object = None
    loss_rule: int = -1
    delay: object = None
    duplicate: Ramp | None = None
    order: str = "fifo"
    rate: Rate | None = None


@dataclass(frozen=True)
class FaultPlan:
    """A validated fault plan.

    Attributes
    ----------
    seed : int or None
        Seed of every random decision; None means the scenario's seed.
    staleness : {"hold", "max_age"}
        Receiver policy for neighbour estimates: use the newest delivered one forever, or
        leave a neighbour out of the observer sum when its newest one is older than
        ``max_age`` seconds.
    table : dict
        The plan as TOML-shaped data (what :func:`plan_to_toml` writes).
    """

    seed: int | None = None
    staleness: str = "hold"
    max_age: float | None = None
    rules: tuple[LinkRule, ...] = ()
    partitions: tuple[Partition, ...] = ()
    freezes: tuple[Freeze, ...] = ()
    table: dict = field(default_factory=dict, compare=False)

    @property
    def empty(self) -> bool:
        return not (self.rules or self.partitions or self.freezes)

    def max_age_ticks(self, dt: float) -> int | None:
        """The age of the oldest usable neighbour estimate in ticks of ``dt`` s (a delay of
        exactly D ticks, up to rounding, is D ticks old), or None when every one is held."""
        if self.staleness != "max_age":
            return None
        return int(math.floor(self.max_age / dt + TICK_EPS))

    def with_seed(self, seed: int) -> "FaultPlan":
        return FaultPlan(self.seed if self.seed is not None else int(seed), self.staleness, self.max_age,
                         self.rules, self.partitions, self.freezes,
                         {**self.table, "seed": self.seed if self.seed is not None else int(seed)})

    def with_run_seed(self, seed: int) -> "FaultPlan":
        """The plan with the run's seed, whatever its own: a live change keeps the run's seed."""
        return replace(self, seed=int(seed), table={**self.table, "seed": int(seed)})

    def frozen(self, agent: int, t: float) -> bool:
        return any(f.holds(agent, t) for f in self.freezes)

    def blocked(self, channel: str, src: int, dst: int, t: float, t_sent: float) -> str:
        """'' or why a message is cut: 'freeze' (an end is frozen: the sender when it sent,
        the receiver when it is due) or 'partition'."""
        if self.freezes and (self.frozen(src, t_sent) or self.frozen(dst, t)):
            return "freeze"
        if channel == "est" and any(p.separates(src, dst, t) for p in self.partitions):
            return "partition"
        return ""

    def config(self, channel: str, src: int, dst: int, t: float) -> LinkConfig:
        if not self.rules:
            return _NO_IMPAIRMENT
        loss, loss_rule, delay, dup, order, rate = None, -1, None, None, "fifo", None
        for index, rule in enumerate(self.rules):
            if not rule.applies(channel, src, dst, t):
                continue
            if rule.loss is not None:
                loss, loss_rule = rule.loss, index
            delay = rule.delay if rule.delay is not None else delay
            dup = rule.duplicate if rule.duplicate is not None else dup
            order = rule.order if rule.order is not None else order
            rate = rule.rate if rule.rate is not None else rate
        return LinkConfig(loss, loss_rule, delay, dup, order, rate)


NO_FAULTS = FaultPlan()
_NO_IMPAIRMENT = LinkConfig()


# --------------------------------------------------------------------------------------
# The fates of one link


@dataclass(frozen=True)
class Fate:
    """The fate of one message: ``delays`` (s) of its delivered copies, the original first;
    empty when it is dropped, with ``cause`` one of loss, partition, freeze, queue."""

    delays: tuple[float, ...]
    cause: str = ""
    copies: int = 1

    @property
    def delivered(self) -> bool:
        return bool(self.delays)


ON_TIME = Fate((0.0,))


class _Draws:
    """Uniform draws in [0, 1) of one (seed, channel, src, dst, stream), by sequence number."""

    def __init__(self, key: tuple[int, ...]):
        self.key = key
        self._blocks: dict[int, np.ndarray] = {}

    def __call__(self, seq: int) -> float:
        block, offset = divmod(seq, BLOCK)
        values = self._blocks.get(block)
        if values is None:
            gen = np.random.Philox(np.random.SeedSequence([*self.key, block]))
            # 53 high bits -> a double in [0, 1), independent of numpy's Generator methods
            values = (gen.random_raw(BLOCK) >> np.uint64(11)).astype(np.float64) * 2.0**-53
            self._blocks[block] = values
            if len(self._blocks) > 64:  # a long realtime link: forget the oldest blocks
                del self._blocks[min(self._blocks)]
        return float(values[offset])


class LinkFates:
    """The fates of the messages of one directed link and channel.

    Messages enter with :meth:`arrive` in sequence order; a message's fate is known once it
    leaves the link's queue (at once without a rate limit), and :meth:`take_resolved` hands
    out the newly known ones. Lockstep callers drive the queue with the arrival times of
    later messages; a realtime caller also calls :meth:`serve_until` with the wall clock.
    """

    def __init__(self, seed: int, channel: str, src: int, dst: int):
        self.channel, self.src, self.dst = channel, src, dst
        key = (int(seed), CHANNEL_CODE[channel], int(src), int(dst))
        self._u = {s: _Draws((*key, s)) for s in (_LOSS, _LOSS2, _DELAY, _DUP, _DUP_DELAY)}
        self._loss_rule = -1
        self._loss_state = None
        self._key = key
        self._last_arrival = -math.inf  # FIFO: no copy arrives before the previous one
        self._waiting: deque = deque()  # (seq, copy, t_in, cfg) in the rate limiter's room
        self._busy_until = -math.inf
        self._open: dict[int, dict] = {}  # seq -> {"copies", "delays", "cause"} not yet resolved
        self._resolved: list[tuple[int, Fate]] = []
        self.last_seq = -1

    def reseed(self, seed: int) -> None:
        """Judge from now on with ``seed``; only before any random decision was drawn."""
        if any(d._blocks for d in self._u.values()):
            raise ValueError(f"{self.channel} {self.src}->{self.dst}: decisions already drawn with seed {self._key[0]}")
        self._key = (int(seed), *self._key[1:])
        self._u = {s: _Draws((*self._key, s)) for s in self._u}

    def arrive(self, seq: int, t: float, plan: FaultPlan, t_sent: float | None = None) -> None:
        """Message ``seq`` enters the link at ``t`` (s); ``t_sent`` is when its sender sent
        it (default ``t``), which decides whether a frozen sender could send it."""
        if seq <= self.last_seq:
            raise ValueError(f"{self.channel} {self.src}->{self.dst}: message {seq} after {self.last_seq}")
        self.last_seq = seq
        self.serve_until(t)
        cfg = plan.config(self.channel, self.src, self.dst, t)
        lost = False
        if cfg.loss is not None:
            if cfg.loss_rule != self._loss_rule:
                self._loss_rule, self._loss_state = cfg.loss_rule, cfg.loss.initial()
            lost, self._loss_state = cfg.loss.step(self._loss_state, self._u[_LOSS](seq), self._u[_LOSS2](seq), seq, t)
        cause = plan.blocked(self.channel, self.src, self.dst, t, t if t_sent is None else t_sent) or (
            "loss" if lost else ""
        )
        if cause:
            self._resolved.append((seq, Fate((), cause)))
            return
        copies = 2 if cfg.duplicate is not None and self._u[_DUP](seq) < cfg.duplicate.at(t) else 1
        if cfg.rate is None and not self._waiting:
            # no queue: the copies leave at once, in order
            delays = tuple(self._arrival(seq, copy, t, t, cfg) - t for copy in range(copies))
            self._resolved.append((seq, Fate(delays, "", copies)))
            return
        self._open[seq] = {"copies": copies, "delays": [], "cause": ""}
        for copy in range(copies):
            self._enqueue(seq, copy, t, cfg)

    def serve_until(self, t: float) -> None:
        """Start service for every waiting message whose turn comes at or before ``t``."""
        while self._waiting:
            seq, copy, t_in, cfg = self._waiting[0]
            start = max(self._busy_until, t_in)
            if start > t:
                break
            self._waiting.popleft()
            if cfg.rate is not None:
                self._busy_until = start + 1.0 / cfg.rate.per_s.at(start)
            self._depart(seq, copy, t_in, max(self._busy_until, start), cfg)

    def idle(self, t: float) -> bool:
        """True when nothing waits and nothing earlier can hold back a message sent at ``t``."""
        return not self._waiting and not self._open and self._last_arrival <= t

    def next_service(self) -> float | None:
        """When the next waiting message starts service (None: nothing waits)."""
        if not self._waiting:
            return None
        return max(self._busy_until, self._waiting[0][2])

    def take_resolved(self) -> list[tuple[int, Fate]]:
        out, self._resolved = self._resolved, []
        return out

    def _enqueue(self, seq: int, copy: int, t: float, cfg: LinkConfig) -> None:
        rate = cfg.rate
        if rate is None:  # the rate limit ended while messages still wait: queue behind them
            self._waiting.append((seq, copy, t, cfg))
            return
        if self._busy_until <= t and not self._waiting:
            self._busy_until = t + 1.0 / rate.per_s.at(t)
            self._depart(seq, copy, t, self._busy_until, cfg)
            return
        if len(self._waiting) >= rate.queue:
            if rate.drop == "newest" or not self._waiting:
                self._lose_copy(seq, "queue")
                return
            old_seq, *_ = self._waiting.popleft()
            self._lose_copy(old_seq, "queue")
        self._waiting.append((seq, copy, t, cfg))

    def _arrival(self, seq: int, copy: int, t_in: float, t_out: float, cfg: LinkConfig) -> float:
        """When a copy that left the queue at ``t_out`` reaches the receiver."""
        arrival = t_out
        if cfg.delay is not None:
            arrival += cfg.delay.seconds(self._u[_DELAY if copy == 0 else _DUP_DELAY](seq), t_in)
        if cfg.order == "fifo" and arrival < self._last_arrival:
            arrival = self._last_arrival
        elif arrival > self._last_arrival:
            self._last_arrival = arrival
        return arrival

    def _depart(self, seq: int, copy: int, t_in: float, t_out: float, cfg: LinkConfig) -> None:
        self._open[seq]["delays"].append(self._arrival(seq, copy, t_in, t_out, cfg) - t_in)
        self._close_copy(seq)

    def _lose_copy(self, seq: int, cause: str) -> None:
        self._open[seq]["cause"] = self._open[seq]["cause"] or cause
        self._close_copy(seq)

    def _close_copy(self, seq: int) -> None:
        entry = self._open[seq]
        entry["copies"] -= 1
        if entry["copies"] == 0:
            del self._open[seq]
            delays = tuple(entry["delays"])
            copies = 2 if len(delays) == 2 or (len(delays) == 1 and entry["cause"]) else 1
            self._resolved.append((seq, Fate(delays, "" if delays else entry["cause"], copies)))


HIST_MS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)  # delay histogram bin edges, ms


def delay_histogram(sorted_delays: list[float]) -> dict[str, int]:
    """Counts of wall-clock delays (s, ascending) per bin of ``HIST_MS`` (empty bins left
    out): ``{"<1ms": 3, "<20ms": 7, ">=1000ms": 1}``."""
    hist, edges = {}, (0.0, *HIST_MS, math.inf)
    for lo, hi in zip(edges, edges[1:]):
        count = sum(lo <= d * 1e3 < hi for d in sorted_delays)
        if count:
            hist[f"<{hi:g}ms" if hi != math.inf else f">={lo:g}ms"] = count
    return hist


# --------------------------------------------------------------------------------------
# Lockstep: ticks, live changes, links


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


class Faults:
    """The faults of one lockstep run: the plan in force from tick 0 and every live change
    (a plan in force from a later tick), with one :class:`LockstepLink` per link."""

    def __init__(self, plan: FaultPlan | None, dt: float, seed: int | None):
        plan = plan or NO_FAULTS
        self.dt = dt
        # None: not known yet (an agent started without a plan); the first live change brings it
        self.seed = plan.seed if plan.seed is not None else None if seed is None else int(seed)
        self.epochs: list[tuple[int, FaultPlan]] = [(0, plan)]
        self._links: dict[tuple[str, int, int], LockstepLink] = {}
        self._update_active()

    @property
    def active(self) -> bool:
        """True if any plan of the run impairs anything."""
        return self._active

    def _update_active(self) -> None:
        self._active = any(not p.empty for _, p in self.epochs)

    def plan_at(self, tick: int) -> FaultPlan:
        if len(self.epochs) == 1:
            return self.epochs[0][1]
        plan = self.epochs[0][1]
        for start, p in self.epochs:
            if start <= tick:
                plan = p
        return plan

    def change(self, tick: int, plan: FaultPlan | None) -> None:
        """Put ``plan`` (None: no faults) in force from ``tick`` on. Raises ValueError when
        a message of that tick or later has already been judged under the old plan."""
        if tick <= self.epochs[-1][0]:
            raise ValueError(f"a change must come after tick {self.epochs[-1][0]}, got {tick}")
        judged = max((link.horizon for link in self._links.values()), default=-1)
        if judged >= tick:
            raise ValueError(f"messages up to tick {judged} are already judged; cannot change from tick {tick}")
        if plan is not None and plan.seed is not None and plan.seed != self.seed:
            if self.seed is not None:
                raise ValueError(f"the change's seed {plan.seed} is not the run's seed {self.seed}")
            self.seed = plan.seed
            for link in self._links.values():
                link.fates.reseed(plan.seed)
        self.epochs.append((tick, plan or NO_FAULTS))
        self._update_active()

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


# --------------------------------------------------------------------------------------
# The record of what was injected


def run_links(n: int, edges: np.ndarray) -> list[tuple[str, int, int]]:
    """Every (channel, src, dst) of a run: estimate links both ways along each 0-based edge,
    then sensing and command links of each agent; ids are 1-based, the world is 0."""
    out = []
    for i, j in edges:
        out += [("est", int(i) + 1, int(j) + 1), ("est", int(j) + 1, int(i) + 1)]
    out += [("sense", WORLD, i) for i in range(1, n + 1)]
    out += [("cmd", i, WORLD) for i in range(1, n + 1)]
    return out


def fault_ledger(faults: Faults, links: list[tuple[str, int, int]], ticks: int) -> dict:
    """What the plan did to every message of ticks 0..ticks-1, per link and channel.

    Per link: ``sent``; ``delivered``; ``dropped`` by cause; ``duplicated`` (a second copy
    was made); ``delay_ticks`` histogram of the first delivered copy's lateness and its
    ``mean_delay_ticks`` / ``mean_delay_s``; ``loss_rate``; and ``age_ticks``, the histogram
    of the age of what the receiver held at each tick (``never`` before its first delivery),
    with its ``max_age_ticks``.
    """
    rows = []
    totals: dict[str, dict] = {}
    for channel, src, dst in links:
        link = faults.link(channel, src, dst)
        fresh = HoldLast(link)
        dropped: dict[str, int] = {}
        delays: dict[int, int] = {}
        ages: dict[int, int] = {}
        duplicated = never = 0
        for seq in range(ticks):
            fate = link.fate(seq)
            duplicated += fate.copies > 1
            if fate.delivered:
                late = min(link.due(seq)) - seq
                delays[late] = delays.get(late, 0) + 1
            else:
                dropped[fate.cause] = dropped.get(fate.cause, 0) + 1
            newest = fresh.at(seq)
            if newest is None:
                never += 1
            else:
                ages[seq - newest] = ages.get(seq - newest, 0) + 1
        delivered = sum(delays.values())
        mean = sum(k * v for k, v in delays.items()) / delivered if delivered else None
        rows.append({
            "channel": channel, "from": src, "to": dst, "sent": ticks, "delivered": delivered,
            "dropped": dropped, "duplicated": duplicated,
            "delay_ticks": {str(k): delays[k] for k in sorted(delays)},
            "mean_delay_ticks": mean, "mean_delay_s": None if mean is None else mean * faults.dt,
            "loss_rate": 1.0 - delivered / ticks if ticks else 0.0,
            "age_ticks": _histogram(ages, never),
            "max_age_ticks": max(ages, default=None),
        })
        tot = totals.setdefault(channel, {"sent": 0, "delivered": 0, "dropped": 0, "duplicated": 0})
        tot["sent"] += ticks
        tot["delivered"] += delivered
        tot["dropped"] += ticks - delivered
        tot["duplicated"] += duplicated
    return {
        "seed": faults.seed,
        "dt": faults.dt,
        "staleness": faults.plan_at(0).staleness,
        "max_age_s": faults.plan_at(0).max_age,
        "changes": [{"from_tick": start, "plan": plan.table} for start, plan in faults.epochs[1:]],
        "totals": totals,
        "links": rows,
    }


def _histogram(counts: dict[int, int], never: int) -> dict[str, int]:
    """Counts of ages 0..AGE_BINS-1, then one bin for older, then ``never``."""
    out = {str(k): counts[k] for k in sorted(counts) if k < AGE_BINS}
    older = sum(v for k, v in counts.items() if k >= AGE_BINS)
    if older:
        out[f">={AGE_BINS}"] = older
    if never:
        out["never"] = never
    return out


# --------------------------------------------------------------------------------------
# Reading and writing


def checked_number(value: object, fail: Callable[[str], Exception], low: float | None = None,
                   high: float | None = None, positive: bool = False) -> float:
    """``value`` (a TOML number) as a finite float within the bounds; otherwise the
    exception ``fail(problem)`` is raised, the problem said as ``must be > 0, got -1``.
    Shared by every TOML reader (fault plans here, scenarios in world.scenario)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise fail(f"must be finite, got {value}")
    if positive and not value > 0:
        raise fail(f"must be > 0, got {value:g}")
    if low is not None and value < low:
        raise fail(f"must be >= {low:g}, got {value:g}")
    if high is not None and value > high:
        raise fail(f"must be <= {high:g}, got {value:g}")
    return value


class _Reader:
    """Typed access to one table of a plan, for one-line errors ``file: field: problem``."""

    def __init__(self, data: dict, where: str, source: str):
        self.data, self.where, self.source = data, where, source
        self.used: set[str] = set()

    def fail(self, key: str | None, problem: str) -> FaultPlanError:
        name = f"{self.where}.{key}" if key else self.where
        return FaultPlanError(f"{self.source}: {name}: {problem}")

    def get(self, key: str, default=None):
        self.used.add(key)
        return self.data.get(key, default)

    def has(self, key: str) -> bool:
        return key in self.data

    def number(self, key: str, default: float | None = None, *, low: float | None = None,
               high: float | None = None, positive: bool = False) -> float:
        value = self.get(key)
        if value is None:
            if default is None:
                raise self.fail(key, "missing")
            return default
        return self._check_number(key, value, low, high, positive)

    def _check_number(self, key, value, low, high, positive) -> float:
        return checked_number(value, lambda problem: self.fail(key, problem), low, high, positive)

    def ramp(self, key: str, default: float | None = None, *, low: float | None = None,
             high: float | None = None, positive: bool = False) -> Ramp:
        """A number, or a timeline [[t s, value], ...] with increasing times."""
        value = self.get(key)
        if value is None:
            if default is None:
                raise self.fail(key, "missing")
            return Ramp.constant(default)
        if not isinstance(value, list):
            return Ramp.constant(self._check_number(key, value, low, high, positive))
        if not value:
            raise self.fail(key, "expected a number or [[t, value], ...]")
        points = []
        for r, point in enumerate(value):
            if not (isinstance(point, list) and len(point) == 2):
                raise self.fail(f"{key}[{r}]", f"expected [t, value], got {point!r}")
            t = self._check_number(f"{key}[{r}]", point[0], 0.0, None, False)
            v = self._check_number(f"{key}[{r}]", point[1], low, high, positive)
            if points and t <= points[-1][0]:
                raise self.fail(f"{key}[{r}]", f"times must increase, got {t:g} after {points[-1][0]:g}")
            points.append((t, v))
        return Ramp(tuple(points))

    def integer(self, key: str, default: int | None = None, low: int = 0) -> int:
        value = self.get(key)
        if value is None:
            if default is None:
                raise self.fail(key, "missing")
            return default
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(key, f"expected an integer, got {value!r}")
        if value < low:
            raise self.fail(key, f"must be >= {low}, got {value}")
        return value

    def string(self, key: str, default: str, choices: tuple[str, ...]) -> str:
        value = self.get(key, default)
        if value not in choices:
            raise self.fail(key, f"{value!r} is not one of {', '.join(choices)}")
        return value

    def table(self, key: str) -> "_Reader | None":
        value = self.get(key)
        if value is None:
            return None
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a table such as {{ model = ... }}, got {value!r}")
        return _Reader(value, f"{self.where}.{key}", self.source)

    def tables(self, key: str) -> list["_Reader"]:
        value = self.get(key, [])
        if not isinstance(value, list) or any(not isinstance(v, dict) for v in value):
            raise self.fail(key, f"expected [[{self.where}.{key}]] tables")
        return [_Reader(v, f"{self.where}.{key}[{i}]", self.source) for i, v in enumerate(value)]

    def window(self) -> tuple[float, float]:
        start = self.number("from", 0.0, low=0.0)
        end = self.number("until", math.inf) if self.has("until") else math.inf
        if not end > start:
            raise self.fail("until", f"must be after from = {start:g}, got {end:g}")
        return start, end

    def ids(self, key: str, n: int | None, allow_world: bool = False) -> list[int]:
        value = self.get(key)
        if not isinstance(value, list) or any(isinstance(x, bool) or not isinstance(x, int) for x in value):
            raise self.fail(key, f"expected a list of agent ids, got {value!r}")
        low = 0 if allow_world else 1
        for x in value:
            if x < low or (n is not None and x > n):
                raise self.fail(key, f"agent id {x} out of range {low}..{n if n is not None else 'n'}")
        return value

    def pairs(self, key: str, n: int | None, allow_world: bool = False) -> list[tuple[int, int]]:
        value = self.get(key)
        if not isinstance(value, list):
            raise self.fail(key, f"expected a list of [from, to] pairs, got {value!r}")
        out = []
        for r, pair in enumerate(value):
            if not (isinstance(pair, list) and len(pair) == 2):
                raise self.fail(f"{key}[{r}]", f"expected [from, to], got {pair!r}")
            sub = _Reader({"ids": pair}, self.where, self.source)
            try:
                a, b = sub.ids("ids", n, allow_world)
            except FaultPlanError:
                raise self.fail(f"{key}[{r}]", f"expected two agent ids in range, got {pair!r}") from None
            if a == b:
                raise self.fail(f"{key}[{r}]", f"a link needs two ends, got {pair!r}")
            out.append((a, b))
        return out

    def reject_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.fail(unknown[0], "unknown key")


def _loss_model(r: _Reader):
    kind = r.string("model", "bernoulli", ("bernoulli", "gilbert", "4state", "pattern"))
    prob = dict(low=0.0, high=1.0)
    if kind == "bernoulli":
        model = Bernoulli(r.ramp("p", **prob))
    elif kind == "gilbert":
        p = r.ramp("p", **prob)
        # netem's defaults: r = 1 - p, 1-h = 1 (a Bad state loses everything), 1-k = 0
        model = GilbertElliott(p, r.ramp("r", 1.0 - p.points[0][1], **prob),
                               r.ramp("1-h", 1.0, **prob), r.ramp("1-k", 0.0, **prob))
    elif kind == "4state":
        p13 = r.ramp("p13", **prob)
        # netem's defaults: p31 = 1 - p13, p32 = 0, p23 = 1, p14 = 0
        model = FourState(p13, r.ramp("p31", 1.0 - p13.points[0][1], **prob), r.ramp("p32", 0.0, **prob),
                          r.ramp("p23", 1.0, **prob), r.ramp("p14", 0.0, **prob))
    else:
        every = r.integer("every", 0)
        offset = r.integer("offset", 0)
        if every and offset >= every:
            raise r.fail("offset", f"must be < every = {every}, got {offset}")
        windows = []
        for w, pair in enumerate(r.get("windows", [])):
            if not (isinstance(pair, list) and len(pair) == 2) or any(
                isinstance(x, bool) or not isinstance(x, (int, float)) for x in pair
            ) or not pair[0] < pair[1]:
                raise r.fail(f"windows[{w}]", f"expected [t1, t2] s with t1 < t2, got {pair!r}")
            windows.append((float(pair[0]), float(pair[1])))
        if not every and not windows:
            raise r.fail("every", "a pattern needs every = n or windows = [[t1, t2], ...]")
        model = Pattern(every, offset, tuple(windows))
    if kind == "4state" and any(
        model.p13.at(t) + model.p14.at(t) > 1 or model.p31.at(t) + model.p32.at(t) > 1
        for t in {pt for ramp in (model.p13, model.p14, model.p31, model.p32) for pt, _ in ramp.points}
    ):
        raise r.fail("p13", "p13 + p14 and p31 + p32 must each be <= 1")
    r.reject_unknown()
    return model


def _delay_model(r: _Reader, base: str | os.PathLike | None):
    kind = r.string("model", "constant", ("constant", "uniform", "normal", "pareto", "trace"))
    secs = dict(low=0.0)
    if kind == "constant":
        model = Constant(r.ramp("value", **secs))
    elif kind == "uniform":
        low, high = r.ramp("low", 0.0, **secs), r.ramp("high", **secs)
        if any(high.at(t) < low.at(t) for t, _ in low.points + high.points):
            raise r.fail("high", "must be >= low")
        model = Uniform(low, high)
    elif kind == "normal":
        mean, std = r.ramp("mean", **secs), r.ramp("std", **secs)
        low = r.ramp("low", 0.0, **secs)
        high = r.ramp("high", mean.peak + 10 * std.peak, **secs)
        model = TruncatedNormal(mean, std, low, high)
    elif kind == "pareto":
        shape, low, high = r.ramp("shape", positive=True), r.ramp("low", positive=True), r.ramp("high", positive=True)
        if any(high.at(t) <= low.at(t) for t, _ in low.points + high.points):
            raise r.fail("high", "must be > low")
        model = BoundedPareto(shape, low, high)
    else:
        path = r.get("path")
        if not isinstance(path, str):
            raise r.fail("path", f"expected a file name, got {path!r}")
        file = path if base is None else os.path.join(base, path)  # join keeps an absolute path
        try:
            with open(file) as trace:
                lines = (line.split("#", 1)[0].strip() for line in trace.read().splitlines())
            samples = [float(x) for x in lines if x]
        except (OSError, ValueError) as exc:
            raise r.fail("path", f"cannot read delays (one number of seconds per line): {exc}") from None
        if not samples or any(not math.isfinite(x) or x < 0 for x in samples):
            raise r.fail("path", "needs at least one finite delay >= 0 s")
        # the plan as written (e.g. into a run folder) must find the trace from anywhere
        path = r.data["path"] = os.path.realpath(file)
        model = Empirical(path, tuple(samples))
    r.reject_unknown()
    return model


def _rule(r: _Reader, n: int | None, base: str | os.PathLike | None) -> LinkRule:
    channels = r.get("channels", ["est"])
    if not isinstance(channels, list) or not channels or any(c not in CHANNELS for c in channels):
        raise r.fail("channels", f"expected a list of {', '.join(CHANNELS)}, got {channels!r}")
    links = None
    if r.has("links"):
        links = frozenset(r.pairs("links", n, allow_world=True))
        for a, b in links:
            world_end = WORLD in (a, b)
            if world_end and not ({"sense", "cmd"} & set(channels)):
                raise r.fail("links", f"[{a}, {b}]: id 0 (the world) is an end of sense and cmd links only")
    start, end = r.window()
    loss = _loss_model(t) if (t := r.table("loss")) else None
    delay = _delay_model(t, base) if (t := r.table("delay")) else None
    dup = r.ramp("duplicate", low=0.0, high=1.0) if r.has("duplicate") else None
    order = r.string("order", "fifo", ORDERS) if r.has("order") else None
    rate = None
    if rt := r.table("rate"):
        rate = Rate(rt.ramp("per_s", positive=True), rt.integer("queue", 0), rt.string("drop", "newest", QUEUE_DROPS))
        rt.reject_unknown()
    r.reject_unknown()
    return LinkRule(frozenset(channels), links, start, end, loss, delay, dup, order, rate)


def parse_fault_table(data: dict, source: str, n: int | None = None, base: str | os.PathLike | None = None,
                      where: str = "faults") -> FaultPlan:
    """The plan of a ``[faults]`` table; ``n`` (when known) bounds agent ids, ``base`` is
    where relative trace files are. Raises FaultPlanError."""
    r = _Reader(data, where, source)
    seed = r.integer("seed") if r.has("seed") else None
    staleness = r.string("staleness", "hold", STALENESS)
    max_age = r.number("max_age", positive=True) if staleness == "max_age" else None
    if staleness != "max_age" and r.has("max_age"):
        raise r.fail("max_age", 'only with staleness = "max_age"')
    rules = tuple(_rule(t, n, base) for t in r.tables("link"))
    partitions = []
    for t in r.tables("partition"):
        raw_groups = t.get("groups", [])
        if not isinstance(raw_groups, list):
            raise t.fail("groups", f"expected a list of lists of agent ids, got {raw_groups!r}")
        groups = [frozenset(_Reader({f"groups[{g}]": v}, t.where, t.source).ids(f"groups[{g}]", n))
                  for g, v in enumerate(raw_groups)]
        both_ways = t.get("both_ways", True)
        if not isinstance(both_ways, bool):
            raise t.fail("both_ways", f"expected true or false, got {both_ways!r}")
        cut = set()
        if t.has("cut"):
            for a, b in t.pairs("cut", n):
                cut |= {(a, b), (b, a)} if both_ways else {(a, b)}
        if not groups and not cut:
            raise t.fail("groups", "a partition needs groups = [[...], ...] or cut = [[i, j], ...]")
        seen = [a for g in groups for a in g]
        if len(seen) != len(set(seen)):
            raise t.fail("groups", "an agent is in two groups")
        start, end = t.window()
        t.reject_unknown()
        partitions.append(Partition(tuple(groups), frozenset(cut), start, end))
    freezes = []
    for t in r.tables("freeze"):
        agents = t.ids("agents", n)
        start, end = t.window()
        t.reject_unknown()
        freezes.append(Freeze(frozenset(agents), start, end))
    r.reject_unknown()
    return FaultPlan(seed, staleness, max_age, rules, tuple(partitions), tuple(freezes), dict(data))


def parse_fault_text(text: str, source: str, n: int | None = None, base: str | os.PathLike | None = None) -> FaultPlan:
    """A plan file: a TOML document with one ``[faults]`` table."""
    import tomllib  # here: an agent without a plan file never parses TOML

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FaultPlanError(f"{source}: TOML syntax error: {exc}") from None
    unknown = sorted(set(data) - {"faults"})
    if unknown:
        raise FaultPlanError(f"{source}: {unknown[0]}: unknown key (a plan file has one [faults] table)")
    if not isinstance(data.get("faults"), dict):
        raise FaultPlanError(f"{source}: faults: missing table")
    return parse_fault_table(data["faults"], source, n, base)


def load_fault_plan(path: str | os.PathLike, n: int | None = None) -> FaultPlan:
    path = os.fspath(path)
    try:
        with open(path) as file:
            text = file.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise FaultPlanError(f"{path}: cannot read: {exc}") from None
    return parse_fault_text(text, path, n, os.path.dirname(path))


def plan_warnings(plan: FaultPlan, edges: set[tuple[int, int]], source: str) -> list[str]:
    """Soft problems of a plan for a graph with undirected 1-based ``edges``: estimate links
    that are no edge (they carry nothing, so the phase never applies there)."""
    out = []
    for r, rule in enumerate(plan.rules):
        if "est" in rule.channels and rule.links is not None:
            stray = sorted((a, b) for a, b in rule.links if WORLD not in (a, b) and (min(a, b), max(a, b)) not in edges)
            if stray:
                out.append(f"{source}: faults.link[{r}].links: {stray[0]} is not an edge of the formation: "
                           "no estimate travels on it")
    for p, part in enumerate(plan.partitions):
        stray = sorted((a, b) for a, b in part.cut if (min(a, b), max(a, b)) not in edges)
        if stray:
            out.append(f"{source}: faults.partition[{p}].cut: {stray[0]} is not an edge of the formation")
    return out


def apply_change(faults: Faults, from_tick: int, plan_toml: str) -> bool:
    """Put a live change (a plan TOML, "" for none) in force from ``from_tick``, once: a
    repeated change is a no-op. Returns True if it was new; raises ValueError (or
    FaultPlanError) when it cannot be applied."""
    if any(start == from_tick for start, _ in faults.epochs[1:]):
        return False
    faults.change(from_tick, parse_fault_text(plan_toml, "fault change") if plan_toml else None)
    return True


def plan_to_toml(plan: FaultPlan) -> str:
    """The plan as a ``[faults]`` TOML document (readable by :func:`parse_fault_text`)."""
    scalars = {k: v for k, v in plan.table.items() if not _is_table_list(v)}
    lines = ["[faults]"] + [f"{k} = {_toml(v)}" for k, v in scalars.items()]
    for key, value in plan.table.items():
        if _is_table_list(value):
            for entry in value:
                lines.append(f"\n[[faults.{key}]]")
                lines.extend(f"{k} = {_toml(v)}" for k, v in entry.items())
    return "\n".join(lines) + "\n"


def _is_table_list(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(v, dict) for v in value)


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "inf" if v == math.inf else repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {v!r} as TOML")


def _toml_key(k: str) -> str:
    return k if k.replace("_", "").isalnum() else _toml(k)
