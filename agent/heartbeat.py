"""Liveness in lockstep: heartbeats from a thread, so that silence means stopped, not slow.

Every lockstep process publishes a heartbeat from its own thread whenever it has sent
nothing else for ``HEARTBEAT_S`` (a receiver takes the sender's data as beats too, so a
run that ticks fast costs no heartbeat traffic). A process stopped by SIGSTOP (or by a
debugger) stops all its threads, so its heartbeat stops; a process that is merely slow (a
long step, a loaded machine) still beats, because its heartbeat thread needs only a few
microseconds of CPU per beat. The receivers judge what they hear with the one liveness
judge, :class:`agent.liveness.PeerWatch` (crashed after ``GONE_AFTER_S`` with the token
dropped, frozen after the scenario's ``frozen_after_s``); :func:`running_here` vouches for a
peer whose process runs on this host.

The same thread keeps the deadlines of a loop that blocks in :meth:`agent.seam.Channel.recv`
(which has no timeout): :class:`Alarm` wakes the channel when the deadline has passed, and
rare inputs that arrive by callback wake it at once (:meth:`Alarm.interrupt`).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from typing import Callable

from zflock.agent.lifecycle import proc_stat
from zflock.agent.seam import Channel

HEARTBEAT_S = 0.02
RESTING_BEAT_S = 0.2  # a lockstep agent that owes the world nothing beats this seldom
WAKE_SEEN_S = 0.1  # a resting heartbeat thread sees a wake within this (well inside any freeze deadline)
GONE_AFTER_S = 0.03  # token dropped and nothing heard for one and a half heartbeat periods: crashed
CHECK_EVERY_S = 0.005  # a full look at every peer at most this often (a receiver of N peers looks per message)


class Alarm:
    """The deadline of a loop blocked in :meth:`Channel.recv`, kept by the heartbeat thread.

    The loop calls :meth:`receive` (the channel and its deadline are two attribute writes;
    the thread is poked only when the deadline comes before its next look); the thread calls
    :meth:`sleep` between its beats and wakes the channel once the deadline has passed. A
    wake that comes after the loop has already returned costs it one empty :meth:`receive`."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._channel: Channel | None = None  # the channel the loop is blocked on
        self._at = math.inf  # its deadline (clock s)
        self._fired = math.nan  # the deadline last woken for (each is woken for once)
        self._planned = -math.inf  # when the thread looks next
        self._poke = threading.Event()

    def receive(self, channel: Channel, timeout: float, pending: Callable[[], bool] | None = None):
        """``channel.recv()``, or None once ``timeout`` s have passed, :meth:`interrupt` was
        called or ``pending()`` is true (checked after arming, so an interrupt is never missed)."""
        if timeout <= 0.0:
            return channel.try_recv()
        at = self._clock() + timeout
        self._channel, self._at = channel, at
        if at < self._planned:
            self._poke.set()
        try:
            return channel.try_recv() if pending is not None and pending() else channel.recv()
        finally:
            self._channel, self._at = None, math.inf

    def interrupt(self) -> None:
        """A rare input has arrived (any thread): the blocked :meth:`receive` returns."""
        channel = self._channel
        if channel is not None:
            channel.wake()

    def sleep(self, wait: float) -> None:
        """The thread's wait of ``wait`` s, cut short for the loop's deadline, which it
        serves. (``_planned`` is written before the deadline is read, and the loop writes the
        deadline before it reads ``_planned``: one of the two always sees the other.)"""
        now = self._clock()
        self._planned = now + wait
        channel, at = self._channel, self._at
        if channel is not None:
            if at <= now:
                if at != self._fired:
                    self._fired = at
                    channel.wake()
            else:
                wait = min(wait, at - now)
        self._planned = now + wait
        self._poke.wait(wait)
        self._poke.clear()

    def stop(self) -> None:
        """End the thread's current :meth:`sleep` at once."""
        self._poke.set()


class Heartbeat:
    """A daemon thread calling ``send()`` whenever nothing was sent for ``period_s`` (see
    :meth:`counting`), until :meth:`stop`; between :meth:`rest` and :meth:`wake` only
    every ``resting_s`` (nobody waits for this process then: N agents waiting for the
    world need not flood it). Its :attr:`alarm` keeps the loop's receive deadlines."""

    def __init__(self, send: Callable[[], None], period_s: float = HEARTBEAT_S, resting_s: float = RESTING_BEAT_S,
                 clock: Callable[[], float] = time.monotonic):
        self._send = send
        self._period = self._awake = period_s
        self._resting = resting_s
        self._clock = clock
        self._last = -float("inf")  # when the process last sent anything (clock s)
        self._stop = threading.Event()
        self.alarm = Alarm(clock)
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)

    def start(self) -> "Heartbeat":
        self._thread.start()
        return self

    def rest(self) -> None:
        self._period = self._resting

    def wake(self) -> None:
        self._period = self._awake

    def mark(self) -> None:
        """Every judging receiver has just been sent data (it takes that as a beat)."""
        self._last = self._clock()

    def counting(self, send: Callable[[bytes], None]) -> Callable[[bytes], None]:
        """``send`` whose every call is a :meth:`mark` (data to the only judging receiver)."""
        def sent(payload: bytes) -> None:
            send(payload)
            self.mark()

        return sent

    def tend(self) -> float:
        """Beat if the process has been quiet for its period; the seconds until it must
        look again (what the thread waits)."""
        quiet = self._clock() - self._last
        if quiet >= self._period:
            self._send()
            self.mark()
            quiet = 0.0
        return min(self._period - quiet, WAKE_SEEN_S)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                wait = self.tend()
            except Exception as exc:  # e.g. the transport closed under it as the process ends
                print(f"heartbeat stopped: {exc!r}", file=sys.stderr, flush=True)
                return
            self.alarm.sleep(wait)

    def stop(self) -> None:
        self._stop.set()
        self.alarm.stop()
        if self._thread.is_alive():
            self._thread.join()

    @property
    def running(self) -> bool:
        """Whether the thread is beating (started and not stopped)."""
        return self._thread.is_alive()

    def __enter__(self) -> "Heartbeat":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def running_here(pid: int | None) -> bool:
    """Whether ``pid`` is a process on this host that is not stopped (SIGSTOP), a zombie or
    dead; False where there is no procfs, or for None."""
    if pid is None:
        return False
    fields = proc_stat(pid)
    return fields is not None and fields[0] not in ("T", "t", "Z", "X")
