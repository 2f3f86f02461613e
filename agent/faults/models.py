"""The fault models: numbers on the timeline, loss models and delay models.

A :class:`Ramp` is a number that may change along the run (simulated or run seconds). Loss
models decide whether one message is lost from two uniform draws, its sequence number and
its time; models with memory (Gilbert-Elliott, netem's 4-state chain) carry a state the
caller threads through. Delay models turn one uniform draw into a delay in seconds.

Every model also has an array form for many messages at once (:meth:`Ramp.values`, the loss
models' ``tables``, the delay models' ``seconds_many``), used by
:mod:`agent.faults.fate_tables`; it computes the same floats by the same operations. The
array forms import numpy where they run: an agent process uses the scalar forms only, and
without numpy (docs/limitations.md).
A loss model's ``tables`` gives, per message and per state the message may meet (states
coded 0..STATES-1, 0 the initial one), the next state and whether the message is lost.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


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

    def values(self, t: np.ndarray) -> np.ndarray:
        """:meth:`at` of every time of ``t`` (s), by the same operations."""
        import numpy as np

        pts = self.points
        t = np.asarray(t, dtype=float)
        out = np.full(t.shape, pts[-1][1])
        done = t <= pts[0][0]
        out[done] = pts[0][1]
        for (t0, v0), (t1, v1) in zip(pts, pts[1:]):
            here = ~done & (t < t1)
            out[here] = v0 + (v1 - v0) * (t[here] - t0) / (t1 - t0)
            done |= here
        return out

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

    STATES = 1

    def tables(self, u1: np.ndarray, u2: np.ndarray, seq: np.ndarray, t: np.ndarray):
        import numpy as np

        lost = u1 < self.p.values(t)
        return np.zeros((len(t), 1), dtype=np.int8), lost[:, None]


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

    STATES = 2  # 0 good, 1 bad

    def tables(self, u1: np.ndarray, u2: np.ndarray, seq: np.ndarray, t: np.ndarray):
        import numpy as np

        good_next = np.where(u1 < self.p.values(t), 1, 0)
        bad_next = np.where(u1 < self.r.values(t), 0, 1)
        lost = np.stack([u2 < self.one_minus_k.values(t), u2 < self.one_minus_h.values(t)], axis=1)
        return np.stack([good_next, bad_next], axis=1).astype(np.int8), lost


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

    STATES = 4  # state k + 1 of the chain

    def tables(self, u1: np.ndarray, u2: np.ndarray, seq: np.ndarray, t: np.ndarray):
        import numpy as np

        p13, p14, p23, p31, p32 = (r.values(t) for r in (self.p13, self.p14, self.p23, self.p31, self.p32))
        n = len(t)
        nxt = np.zeros((n, 4), dtype=np.int8)
        lost = np.zeros((n, 4), dtype=bool)
        isolated, burst = u1 < p14, u1 < p14 + p13
        nxt[:, 0] = np.where(isolated, 3, np.where(burst, 2, 0))
        lost[:, 0] = burst | isolated
        enter = u1 < p23
        nxt[:, 1], lost[:, 1] = np.where(enter, 2, 1), enter
        to_2, to_1 = u1 < p32, u1 < p32 + p31
        nxt[:, 2] = np.where(to_2, 1, np.where(to_1, 0, 2))
        lost[:, 2] = ~(to_2 | to_1)
        return nxt, lost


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

    STATES = 1

    def tables(self, u1: np.ndarray, u2: np.ndarray, seq: np.ndarray, t: np.ndarray):
        import numpy as np

        lost = (seq % self.every == self.offset) if self.every > 0 else np.zeros(len(t), dtype=bool)
        for a, b in self.windows:
            lost = lost | ((a <= t) & (t < b))
        return np.zeros((len(t), 1), dtype=np.int8), lost[:, None]


# --------------------------------------------------------------------------------------
# Delay models: seconds(u, t) -> delay in s (>= 0); DRAWS: whether u matters


@dataclass(frozen=True)
class Constant:
    value: Ramp

    def seconds(self, u: float, t: float) -> float:
        return max(0.0, self.value.at(t))

    DRAWS = False  # u is not used

    def seconds_many(self, u: np.ndarray | None, t: np.ndarray) -> np.ndarray:
        import numpy as np

        return np.maximum(0.0, self.value.values(t))


@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high] s (netem's ``delay d j`` is low = d - j, high = d + j)."""

    low: Ramp
    high: Ramp

    DRAWS = True

    def seconds(self, u: float, t: float) -> float:
        lo, hi = self.low.at(t), self.high.at(t)
        return max(0.0, lo + u * (hi - lo))

    def seconds_many(self, u: np.ndarray, t: np.ndarray) -> np.ndarray:
        import numpy as np

        lo, hi = self.low.values(t), self.high.values(t)
        return np.maximum(0.0, lo + u * (hi - lo))


def _each(seconds, u: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The scalar model message by message: its quantile and power come from Python's libm,
    whose last bit numpy's vector functions need not reproduce."""
    import numpy as np

    return np.array([seconds(a, b) for a, b in zip(u.tolist(), t.tolist())], dtype=float)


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

    DRAWS = True

    def seconds(self, u: float, t: float) -> float:
        mu, sd, lo, hi = self.mean.at(t), self.std.at(t), self.low.at(t), self.high.at(t)
        if sd <= 0.0:
            return min(max(mu, lo), hi)
        normal = _std_normal()
        a, b = normal.cdf((lo - mu) / sd), normal.cdf((hi - mu) / sd)
        q = min(max(a + u * (b - a), 1e-15), 1.0 - 1e-15)
        return max(0.0, min(max(mu + sd * normal.inv_cdf(q), lo), hi))

    def seconds_many(self, u: np.ndarray, t: np.ndarray) -> np.ndarray:
        import numpy as np

        return _each(self.seconds, u, t)


@dataclass(frozen=True)
class BoundedPareto:
    """Pareto with ``shape`` on [low, high] s (low > 0): heavy-tailed, bounded."""

    shape: Ramp
    low: Ramp
    high: Ramp

    DRAWS = True

    def seconds(self, u: float, t: float) -> float:
        k, lo, hi = self.shape.at(t), self.low.at(t), self.high.at(t)
        return lo / (1.0 - u * (1.0 - (lo / hi) ** k)) ** (1.0 / k)

    def seconds_many(self, u: np.ndarray, t: np.ndarray) -> np.ndarray:
        import numpy as np

        return _each(self.seconds, u, t)


@dataclass(frozen=True)
class Empirical:
    """Delays drawn uniformly from a measured trace (``path``: one delay in seconds per line)."""

    path: str
    samples: tuple[float, ...]

    DRAWS = True

    def seconds(self, u: float, t: float) -> float:
        return self.samples[min(int(u * len(self.samples)), len(self.samples) - 1)]

    def seconds_many(self, u: np.ndarray, t: np.ndarray) -> np.ndarray:
        import numpy as np

        n = len(self.samples)
        return np.asarray(self.samples, dtype=float)[np.minimum((u * n).astype(np.int64), n - 1)]


@dataclass(frozen=True)
class Rate:
    """A link serving ``per_s`` messages per second with a waiting room of ``queue``
    messages; when it is full the arriving (``drop = newest``) or the longest-waiting
    (``drop = oldest``) message is dropped."""

    per_s: Ramp
    queue: int
    drop: str
