"""Sending again until heard: the one back-off of the readiness handshake and its repeats.

Every loop of a run repeats what may have been lost or sent before its receiver listened (a
put before the subscriber's route exists is lost): the world PROBEs each agent until it is
READY, agents send HELLO (and READY once they have heard the world and every neighbour)
until the run starts, lockstep repeats a tick's messages while it waits, and the end of a
run repeats STOP until every agent has answered or left. All of them send again at
intervals that double from a first value up to ``RETRY_CAP_S`` (:class:`Backoff`), but for
the STOP of a realtime run (``STOP_REPEAT_S``); the
handshake and the ends of runs drive it with :func:`resend_until`; every world side of the
handshake (lockstep, realtime, ceiling) is :func:`probe_until_ready`.

Used by the lockstep processes (world/process.py, agent/process.py), the realtime loops
(world/realtime.py, agent/realtime.py) and the bare ceiling (tools/ceiling.py).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Container, Iterable

# A repeat is for a loss or a late starter, both rare, and with tens of processes on a few
# cores a fixed 20 ms beat would cost more CPU than the run itself: intervals double up to
# this, s.
RETRY_CAP_S = 0.2

# The end of a realtime run is the one repeat that does not back off: the world repeats
# STOP every STOP_REPEAT_S to each agent whose REPORT it lacks, and an agent that has sent
# its REPORT leaves once no STOP came for STOP_QUIET_S. A doubling interval would outgrow
# that quiet after four repeats and the agent would leave with its REPORT lost. Twelve
# repeats lost in a row (at 30 % loss: 5e-7) are needed to make it leave too early, s.
STOP_REPEAT_S = 0.02
STOP_QUIET_S = 12 * STOP_REPEAT_S


class Backoff:
    """When to send again: due at once, then ``first_s`` after each sending, the interval
    doubling per sending up to ``cap_s`` (s, on the caller's clock)."""

    def __init__(self, first_s: float, cap_s: float = RETRY_CAP_S):
        self.first_s = first_s
        self.cap_s = cap_s
        self.interval_s = min(first_s, cap_s)
        self.next_at = -math.inf

    def due(self, now: float) -> bool:
        return now >= self.next_at

    def sent(self, now: float) -> None:
        """It was sent at ``now``: the next sending is one interval later, the one after
        twice as long."""
        self.next_at = now + self.interval_s
        self.interval_s = min(2.0 * self.interval_s, self.cap_s)

    def restart(self, now: float, first_s: float | None = None) -> None:
        """Fresh messages were sent at ``now``: repeat them ``first_s`` (default: the first
        interval) later, then doubling again."""
        self.interval_s = min(self.first_s if first_s is None else first_s, self.cap_s)
        self.sent(now)

    def wait(self, now: float, deadline: float = math.inf) -> float:
        """Seconds from ``now`` until the next sending or ``deadline``, whichever is first."""
        return max(0.0, min(self.next_at, deadline) - now)


def resend_until(
    done: Callable[[], bool],
    resend: Callable[[], None],
    wait: Callable[[float], None],
    backoff: Backoff,
    deadline: float,
    clock: Callable[[], float] = time.monotonic,
) -> bool:
    """Call ``resend()`` whenever ``backoff`` is due and ``wait(timeout_s)`` (receive, or
    wait for a callback's news) in between, until ``done()``: True, or False once the
    clock reaches ``deadline`` first. ``done`` may raise to end the loop on a failure."""
    while not done():
        now = clock()
        if now >= deadline:
            return False
        if backoff.due(now):
            resend()
            backoff.sent(now)
        wait(backoff.wait(clock(), deadline))
    return True


def probe_until_ready(
    agents: Iterable[int],
    ready: Container[int],
    probe: Callable[[int], None],
    take: Callable[[float], None],
    backoff: Backoff,
    deadline: float,
    clock: Callable[[], float] = time.monotonic,
) -> list[int]:
    """The world's side of the handshake: ``probe(i)`` every agent not in ``ready`` yet
    whenever ``backoff`` is due, ``take(timeout_s)`` (which fills ``ready`` with the agents
    that reported READY, and may raise on a failure) in between; returns the agents still
    not ready at ``deadline`` ([] once all are)."""
    agents = list(agents)

    def waiting() -> list[int]:
        return [i for i in agents if i not in ready]

    def probe_waiting() -> None:
        for i in waiting():
            probe(i)

    resend_until(lambda: not waiting(), probe_waiting, take, backoff, deadline, clock)
    return waiting()
