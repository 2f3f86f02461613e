"""The record of what a fault plan did: per link and channel, in both clocks.

In lockstep the ledger is computed after the run from the plan alone (:func:`fault_ledger`:
every fate is a pure function of the seed); in realtime each receiver counts as it judges
(:class:`LinkRecord`). Both become the ``faults`` section of ``metrics.json`` through
:func:`ledger_section`.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from typing import TYPE_CHECKING

from zflock.agent.faults.epochs import Epochs
from zflock.agent.faults.lockstep import Faults
from zflock.agent.faults.plan import WORLD

if TYPE_CHECKING:
    import numpy as np

    from zflock.agent.faults.fate_tables import FateTable

AGE_BINS = 20  # ledger: ages of held messages are counted one by one up to this many ticks
HIST_MS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)  # delay histogram bin edges, ms
DELAY_SAMPLES = 100_000  # first-copy delays kept per realtime link for the quantiles


def ledger_section(seed: int | None, dt: float | None, epochs: Epochs, changes: list[dict], rows: list[dict],
                   extra: dict | None = None) -> dict:
    """The ``faults`` section: the run's seed, tick, first plan's staleness rule, the live
    ``changes``, anything ``extra``, the totals per channel and the ``rows`` per link."""
    first = epochs.first
    return {
        "seed": seed,
        "dt": dt,
        "staleness": first.staleness,
        "max_age_s": first.max_age,
        "changes": changes,
        **(extra or {}),
        "totals": ledger_totals(rows),
        "links": rows,
    }


def ledger_totals(rows: list[dict]) -> dict[str, dict]:
    """Per channel: messages sent, delivered, dropped (any cause) and duplicated."""
    totals: dict[str, dict] = {}
    for row in rows:
        tot = totals.setdefault(row["channel"], {"sent": 0, "delivered": 0, "dropped": 0, "duplicated": 0})
        tot["sent"] += row["sent"]
        tot["delivered"] += row["delivered"]
        tot["dropped"] += sum(row["dropped"].values())
        tot["duplicated"] += row["duplicated"]
    return totals


def run_links(n: int, edges: np.ndarray) -> list[tuple[str, int, int]]:
    """Every (channel, src, dst) of a run: estimate links both ways along each 0-based edge,
    then sensing and command links of each agent; ids are 1-based, the world is 0."""
    out = []
    for i, j in edges:
        out += [("est", int(i) + 1, int(j) + 1), ("est", int(j) + 1, int(i) + 1)]
    out += [("sense", WORLD, i) for i in range(1, n + 1)]
    out += [("cmd", i, WORLD) for i in range(1, n + 1)]
    return out


def fault_ledger(faults: Faults, links: list[tuple[str, int, int]], ticks: int,
                 table: FateTable | None = None) -> dict:
    """What the plan did to every message of ticks 0..ticks-1, per link and channel.

    Per link: ``sent``; ``delivered``; ``dropped`` by cause; ``duplicated`` (a second copy
    was made); ``delay_ticks`` histogram of the first delivered copy's lateness and its
    ``mean_delay_ticks`` / ``mean_delay_s``; ``loss_rate``; and ``age_ticks``, the histogram
    of the age of what the receiver held at each tick (``never`` before its first delivery),
    with its ``max_age_ticks``. ``table`` is :func:`fate_table` of these links and ticks,
    when the caller has it already.
    """
    # here: the lockstep ledger is the world's; a realtime agent counts with LinkRecord only
    import numpy as np

    from zflock.agent.faults.fate_tables import CAUSES, fate_table

    table = table or fate_table(faults, links, ticks)
    due, held = table.due, table.held
    seq = np.arange(ticks)
    rows = []
    for row, (channel, src, dst) in enumerate(links):
        cause = table.cause[row]
        delivered_at = due[row][cause == 0]
        late = np.where(delivered_at >= 0, delivered_at, np.iinfo(np.int64).max).min(axis=1) - seq[cause == 0]
        codes, first = np.unique(cause[cause > 0], return_index=True)
        counts = np.bincount(cause, minlength=len(CAUSES) + 1)
        dropped = {CAUSES[codes[k] - 1]: int(counts[codes[k]]) for k in np.argsort(first)}
        delays = _counts(late)
        newest = held[row]
        ages = _counts(seq[newest >= 0] - newest[newest >= 0])
        delivered = len(late)
        mean = int(late.sum()) / delivered if delivered else None
        rows.append({
            "channel": channel, "from": src, "to": dst, "sent": ticks, "delivered": delivered,
            "dropped": dropped, "duplicated": int((table.copies[row] > 1).sum()),
            "delay_ticks": {str(k): delays[k] for k in sorted(delays)},
            "mean_delay_ticks": mean, "mean_delay_s": None if mean is None else mean * faults.dt,
            "loss_rate": 1.0 - delivered / ticks if ticks else 0.0,
            "age_ticks": _histogram(ages, int((newest < 0).sum())),
            "max_age_ticks": max(ages, default=None),
        })
    return ledger_section(faults.seed, faults.dt, faults.epochs, faults.epochs.ledger_changes(), rows)


def _counts(values: np.ndarray) -> dict[int, int]:
    """{value: count} of non-negative ints, ascending."""
    import numpy as np

    counts = np.bincount(values)
    keys = np.flatnonzero(counts)
    return dict(zip(keys.tolist(), counts[keys].tolist()))


def _histogram(counts: dict[int, int], never: int) -> dict[str, int]:
    """Counts of ages 0..AGE_BINS-1, then one bin for older, then ``never``."""
    out = {str(k): counts[k] for k in sorted(counts) if k < AGE_BINS}
    older = sum(v for k, v in counts.items() if k >= AGE_BINS)
    if older:
        out[f">={AGE_BINS}"] = older
    if never:
        out["never"] = never
    return out


def delay_histogram(sorted_delays: list[float]) -> dict[str, int]:
    """Counts of wall-clock delays (s, ascending) per bin of ``HIST_MS`` (empty bins left
    out): ``{"<1ms": 3, "<20ms": 7, ">=1000ms": 1}``."""
    hist, edges = {}, (0.0, *HIST_MS, math.inf)
    for lo, hi in zip(edges, edges[1:]):
        count = sum(lo <= d * 1e3 < hi for d in sorted_delays)
        if count:
            hist[f"<{hi:g}ms" if hi != math.inf else f">={lo:g}ms"] = count
    return hist


class LinkRecord:
    """What the plan did to the messages of one link (the ledger row)."""

    def __init__(self, channel: str, src: int, dst: int):
        self.channel, self.src, self.dst = channel, src, dst
        self.sent = self.delivered = self.duplicated = self.in_flight = 0
        self.dropped: Counter = Counter()
        self.delays: deque = deque(maxlen=DELAY_SAMPLES)
        self.delay_sum = 0.0

    def row(self) -> dict:
        delays = sorted(self.delays)
        judged = self.delivered + sum(self.dropped.values())
        return {
            "channel": self.channel, "from": self.src, "to": self.dst,
            "sent": self.sent, "delivered": self.delivered, "dropped": dict(self.dropped),
            "duplicated": self.duplicated,
            "in_flight_at_end": self.in_flight + self.sent - judged,
            "loss_rate": sum(self.dropped.values()) / judged if judged else 0.0,
            "mean_delay_s": self.delay_sum / self.delivered if self.delivered else None,
            "p95_delay_s": delays[min(len(delays) - 1, int(0.95 * len(delays)))] if delays else None,
            "max_delay_s": delays[-1] if delays else None,
            "delay_ms": delay_histogram(delays),
        }
