"""The fates of every message of a lockstep run at once: links x ticks as arrays.

:class:`agent.faults.LockstepLink` decides message after message; :func:`fate_table` decides
messages 0..T-1 of many links together from the same inputs, the same draws (the blocks of
:func:`agent.faults.fates.block_draws` keyed by (seed, channel, src, dst, stream)) and the
array forms of the same models, so every decision is the same, bit for bit:

* the rule in force for each field is the last rule that applies to the message's link,
  channel and time, as :meth:`FaultPlan.config` picks it;
* a loss model with memory is a map from the state a message meets to the next state; the
  states every message meets are prefix compositions of those maps (log2 T rounds), and a
  change of loss rule restarts the chain as :class:`LinkFates` does;
* FIFO order holds each copy back to the latest arrival before it: a running maximum.

A link under a rate limit (a queue, whose service depends on every earlier message) and a
run with live changes are decided by :class:`LockstepLink` itself, message by message.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from zflock.agent.faults.fates import BLOCK, DELAY, DUP, DUP_DELAY, LOSS, LOSS2, block_draws
from zflock.agent.faults.lockstep import Faults, late_ticks_array
from zflock.agent.faults.plan import CHANNEL_CODE, FaultPlan

CAUSES = ("loss", "partition", "freeze", "queue")  # cause code k + 1; 0: delivered
_FIELDS = ("loss", "delay", "duplicate", "order", "rate")


@dataclass(frozen=True)
class FateTable:
    """The fates of messages 0..T-1 of ``links`` in lockstep (message ``seq`` is tick ``seq``'s).

    Attributes
    ----------
    links : tuple of (channel, src, dst)
    delays : (L, T, 2)
        Delay of each copy, s, the original first (:attr:`Fate.delays`); NaN: no such copy.
    cause : (L, T) int8
        0 delivered, else ``1 + CAUSES.index(cause)``.
    copies : (L, T) int8
        :attr:`Fate.copies`.
    dt : float
        Tick, s.
    """

    links: tuple[tuple[str, int, int], ...]
    delays: np.ndarray
    cause: np.ndarray
    copies: np.ndarray
    dt: float

    @functools.cached_property
    def due(self) -> np.ndarray:
        """(L, T, 2) int: the tick each copy is delivered at (:meth:`LockstepLink.due`); -1: no copy."""
        present = ~np.isnan(self.delays)
        seq = np.arange(self.delays.shape[1])[None, :, None]
        return np.where(present, seq + late_ticks_array(np.where(present, self.delays, 0.0), self.dt), -1)

    @functools.cached_property
    def held(self) -> np.ndarray:
        """(L, T) int: the newest message delivered by each tick (:class:`HoldLast`); -1: none yet."""
        n_links, ticks = self.cause.shape
        # the newest message delivered by tick k is the last one whose suffix minimum of
        # first deliveries is <= k (those minima do not decrease along the messages)
        first = np.where(self.due >= 0, self.due, 2 * ticks).min(axis=2)
        suffix = np.minimum.accumulate(first[:, ::-1], axis=1)[:, ::-1]
        offset = 3 * ticks * np.arange(n_links)[:, None]  # rows one after another in one sorted array
        found = np.searchsorted((suffix + offset).ravel(), (np.arange(ticks)[None] + offset).ravel(), side="right")
        return found.reshape(n_links, ticks) - np.arange(n_links)[:, None] * ticks - 1


def fate_table(faults: Faults, links: list[tuple[str, int, int]], ticks: int) -> FateTable:
    """The fates of messages 0..ticks-1 of ``links`` under ``faults``, as its links decide them."""
    n_links = len(links)
    delays = np.full((n_links, ticks, 2), np.nan)
    delays[..., 0] = 0.0
    table = FateTable(tuple(links), delays, np.zeros((n_links, ticks), np.int8), np.ones((n_links, ticks), np.int8),
                      faults.dt)
    if len(faults.epochs) > 1:
        one_by_one = list(range(n_links))
    elif faults.epochs.first.empty or ticks == 0:
        return table
    else:
        # a link no rule, partition or freeze touches has every message on time (as made)
        plan = faults.epochs.first
        rows = np.flatnonzero(_impaired(plan, links))
        part = FateTable(tuple(links[r] for r in rows), delays[rows], table.cause[rows], table.copies[rows], faults.dt)
        one_by_one = rows[_decide(part, plan, 0 if faults.seed is None else faults.seed)] if len(rows) else []
        delays[rows], table.cause[rows], table.copies[rows] = part.delays, part.cause, part.copies
    for row in one_by_one:
        link = faults.link(*links[row])
        for seq in range(ticks):
            fate = link.fate(seq)
            delays[row, seq, : len(fate.delays)] = fate.delays
            delays[row, seq, len(fate.delays):] = np.nan
            table.cause[row, seq] = CAUSES.index(fate.cause) + 1 if fate.cause else 0
            table.copies[row, seq] = fate.copies
    return table


def frozen_table(plan: FaultPlan, agents: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(len(agents), len(t)) bool: :meth:`FaultPlan.frozen` of each agent at each time (s)."""
    out = np.zeros((len(agents), len(t)), dtype=bool)
    for f in plan.freezes:
        out |= np.isin(agents, list(f.agents))[:, None] & ((f.start <= t) & (t < f.end))[None]
    return out


def _impaired(plan: FaultPlan, links) -> np.ndarray:
    """(L,) bool: links that a rule, a partition or a freeze of ``plan`` may touch."""
    frozen = set().union(*(f.agents for f in plan.freezes))
    return np.array([
        any(c in r.channels and (r.links is None or (s, d) in r.links) for r in plan.rules)
        or s in frozen or d in frozen
        or (c == "est" and any(p.separates(s, d, p.start) for p in plan.partitions))
        for c, s, d in links
    ], dtype=bool)


class _Draws:
    """The uniform draws of messages 0..T-1 of each link and stream, generated when first asked."""

    def __init__(self, seed: int, links, ticks: int):
        self.keys = [(int(seed), CHANNEL_CODE[c], int(s), int(d)) for c, s, d in links]
        self.ticks = ticks
        self._streams: dict[int, np.ndarray] = {}

    def __call__(self, stream: int, rows: np.ndarray) -> np.ndarray:
        """(L, T) draws of ``stream``, filled (at least) for ``rows`` (bool (L,)), NaN elsewhere."""
        out = self._streams.setdefault(stream, np.full((len(self.keys), self.ticks), np.nan))
        blocks = -(-self.ticks // BLOCK)
        for row in np.flatnonzero(rows & np.isnan(out[:, 0])):
            key = (*self.keys[row], stream)
            out[row] = np.concatenate([block_draws(key, b) for b in range(blocks)])[: self.ticks]
        return out


def _decide(table: FateTable, plan: FaultPlan, seed: int) -> np.ndarray:
    """Fill ``table`` under ``plan``; returns the rows left to decide message by message."""
    links, dt = table.links, table.dt
    n_links, ticks = table.cause.shape
    seq = np.arange(ticks)
    t = seq * dt
    channel = np.array([c for c, _, _ in links])
    src = np.array([s for _, s, _ in links])
    dst = np.array([d for _, _, d in links])
    # the first sensing is never impaired: it does not enter the link
    arriving = seq[None] >= np.where(channel == "sense", 1, 0)[:, None]
    t_sent = np.where((channel == "est")[:, None], (np.maximum(seq - 1, 0) * dt)[None], t[None])

    rule_of = {f: np.full((n_links, ticks), -1) for f in _FIELDS}  # the rule setting each field
    for r, rule in enumerate(plan.rules):
        rows = np.array([c in rule.channels and (rule.links is None or (s, d) in rule.links) for c, s, d in links])
        hit = rows[:, None] & ((rule.start <= t) & (t < rule.end))[None]
        for f in _FIELDS:
            if getattr(rule, f) is not None:
                rule_of[f][hit] = r
    queued = (rule_of["rate"] >= 0).any(axis=1)
    judged = arriving & ~queued[:, None]
    draws = _Draws(seed, links, ticks)

    lost = _losses(plan, rule_of["loss"], judged, seq, t, draws)
    cause = np.zeros((n_links, ticks), np.int8)
    if plan.partitions:
        est = channel == "est"
        for p in plan.partitions:
            apart = est & np.array([p.separates(s, d, p.start) for s, d in zip(src, dst)])
            cause[apart[:, None] & ((p.start <= t) & (t < p.end))[None]] = CAUSES.index("partition") + 1
    if plan.freezes:
        frozen = np.zeros((n_links, ticks), dtype=bool)
        for f in plan.freezes:
            members = list(f.agents)
            frozen |= np.isin(src, members)[:, None] & (f.start <= t_sent) & (t_sent < f.end)
            frozen |= np.isin(dst, members)[:, None] & ((f.start <= t) & (t < f.end))[None]
        cause[frozen] = CAUSES.index("freeze") + 1
    cause[(cause == 0) & lost] = CAUSES.index("loss") + 1
    cause[~judged] = 0
    sent = judged & (cause == 0)

    copies = np.ones((n_links, ticks), np.int8)
    dup_rule = rule_of["duplicate"]
    if (sent & (dup_rule >= 0)).any():
        u = draws(DUP, (sent & (dup_rule >= 0)).any(axis=1))
        for r in np.unique(dup_rule[sent & (dup_rule >= 0)]):
            here = sent & (dup_rule == r)
            copies[here] = np.where(u[here] < plan.rules[r].duplicate.values(np.broadcast_to(t, here.shape)[here]), 2, 1)

    # arrival times of the copies in the order they leave, the original first; -inf: no copy
    arrival = np.full((n_links, ticks, 2), -np.inf)
    t_in = np.broadcast_to(t, (n_links, ticks))
    arrival[..., 0] = np.where(sent, t_in, -np.inf)
    arrival[..., 1] = np.where(sent & (copies == 2), t_in, -np.inf)
    delay_rule = rule_of["delay"]
    for r in np.unique(delay_rule[sent & (delay_rule >= 0)]):
        model = plan.rules[r].delay
        for copy, stream in ((0, DELAY), (1, DUP_DELAY)):
            here = sent & (delay_rule == r) & (copies > copy)
            if here.any():
                u = draws(stream, here.any(axis=1))[here] if model.DRAWS else None
                arrival[..., copy][here] = t_in[here] + model.seconds_many(u, t_in[here])
    order_rule = rule_of["order"]
    reorder = np.zeros((n_links, ticks), dtype=bool)
    for r in np.unique(order_rule[order_rule >= 0]):
        reorder |= (order_rule == r) & (plan.rules[r].order == "reorder")
    present = np.isfinite(arrival)
    latest = np.maximum.accumulate(arrival.reshape(n_links, 2 * ticks), axis=1).reshape(arrival.shape)
    arrival = np.where(reorder[..., None], arrival, latest)
    delays = np.where(present, arrival - t[None, :, None], np.nan)
    delays[~arriving, 0] = 0.0

    rows = ~queued
    table.delays[rows] = delays[rows]
    table.cause[rows] = cause[rows]
    table.copies[rows] = copies[rows]
    return np.flatnonzero(queued)


def _losses(plan: FaultPlan, loss_rule: np.ndarray, judged: np.ndarray, seq: np.ndarray, t: np.ndarray,
            draws: _Draws) -> np.ndarray:
    """(L, T) bool: the loss model's verdict on each judged message (before partitions and freezes)."""
    bearing = judged & (loss_rule >= 0)
    n_links, ticks = bearing.shape
    if not bearing.any():
        return np.zeros((n_links, ticks), dtype=bool)
    rules = np.unique(loss_rule[bearing])
    width = max(plan.rules[r].loss.STATES for r in rules)
    rows = bearing.any(axis=1)
    u1 = draws(LOSS, rows)
    u2 = draws(LOSS2, rows) if any(plan.rules[r].loss.STATES > 1 for r in rules) else u1
    # per message: the next state and the verdict for each state it may meet (identity where
    # no loss model is in force: the chain waits)
    nxt = np.broadcast_to(np.arange(width, dtype=np.int8), (n_links, ticks, width)).copy()
    verdict = np.zeros((n_links, ticks, width), dtype=bool)
    seqs, times = np.broadcast_to(seq, bearing.shape), np.broadcast_to(t, bearing.shape)
    for r in rules:
        here = bearing & (loss_rule == r)
        model = plan.rules[r].loss
        n_here, v_here = model.tables(u1[here], u2[here], seqs[here], times[here])
        nxt[here, : model.STATES], verdict[here, : model.STATES] = n_here, v_here
    if width == 1:
        return verdict[..., 0] & bearing
    # a message under another loss rule than the previous one under a loss rule restarts
    # the chain in state 0
    index = np.where(bearing, np.arange(ticks)[None], -1)
    last = np.maximum.accumulate(index, axis=1)
    before = np.concatenate([np.full((n_links, 1), -1), last[:, :-1]], axis=1)
    previous_rule = np.where(before >= 0, np.take_along_axis(loss_rule, np.maximum(before, 0), axis=1), -1)
    restart = bearing & (loss_rule != previous_rule)
    step = np.where(restart[..., None], nxt[..., :1], nxt)  # restart, then step: what state 0 leads to
    # prefix compositions: after[k] = step[k] o ... o step[0]
    after = step
    shift = 1
    while shift < ticks:
        composed = np.take_along_axis(after[:, shift:], after[:, :-shift].astype(np.intp), axis=2)
        after = np.concatenate([after[:, :shift], composed], axis=1)
        shift *= 2
    met = np.concatenate([np.zeros((n_links, 1), np.intp), after[:, :-1, 0].astype(np.intp)], axis=1)
    met = np.where(restart, 0, met)
    return np.take_along_axis(verdict, met[..., None], axis=2)[..., 0] & bearing
