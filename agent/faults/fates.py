"""The fate of every message of one link: dropped, or delivered after a delay per copy.

Every random decision is a uniform number drawn from a counter-based generator (Philox keyed
by a SeedSequence of ``(seed, channel, src, dst, stream, block)``) at position ``seq``: it
depends on nothing but those integers, so the same seed gives the same fates whatever the
process scheduling, and two controllers run with the same seed see the same loss pattern.
Models with memory (Gilbert-Elliott, netem's 4-state chain, FIFO ordering, a finite queue)
are fed these draws in sequence order, which keeps them pure functions of the same integers.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

from zflock.agent.faults.plan import CHANNEL_CODE, FaultPlan, LinkConfig

if TYPE_CHECKING:
    import numpy as np

BLOCK = 256  # draws generated per generator call

# Independent random streams of one link.
LOSS, LOSS2, DELAY, DUP, DUP_DELAY = STREAMS = range(1, 6)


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


def block_draws(key: tuple[int, ...], block: int) -> np.ndarray:
    """Draws ``block * BLOCK`` to ``(block + 1) * BLOCK - 1`` of the stream ``key`` =
    (seed, channel code, src, dst, stream): (BLOCK,) uniform in [0, 1)."""
    import numpy as np  # here, not above: an agent without a fault plan draws nothing and holds no numpy

    gen = np.random.Philox(np.random.SeedSequence([*key, block]))
    # 53 high bits -> a double in [0, 1), independent of numpy's Generator methods
    return (gen.random_raw(BLOCK) >> np.uint64(11)).astype(np.float64) * 2.0**-53


class _Draws:
    """Uniform draws in [0, 1) of one (seed, channel, src, dst, stream), by sequence number."""

    def __init__(self, key: tuple[int, ...]):
        self.key = key
        self._blocks: dict[int, np.ndarray] = {}

    def __call__(self, seq: int) -> float:
        block, offset = divmod(seq, BLOCK)
        values = self._blocks.get(block)
        if values is None:
            values = self._blocks[block] = block_draws(self.key, block)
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
        self._u = {s: _Draws((*key, s)) for s in STREAMS}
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
            lost, self._loss_state = cfg.loss.step(self._loss_state, self._u[LOSS](seq), self._u[LOSS2](seq), seq, t)
        cause = plan.blocked(self.channel, self.src, self.dst, t, t if t_sent is None else t_sent) or (
            "loss" if lost else ""
        )
        if cause:
            self._resolved.append((seq, Fate((), cause)))
            return
        copies = 2 if cfg.duplicate is not None and self._u[DUP](seq) < cfg.duplicate.at(t) else 1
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
            arrival += cfg.delay.seconds(self._u[DELAY if copy == 0 else DUP_DELAY](seq), t_in)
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
