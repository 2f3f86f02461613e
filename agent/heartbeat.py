"""Liveness in lockstep: heartbeats from a thread, and the judgement of a peer's silence.

Every lockstep process publishes a heartbeat from its own thread whenever it has sent
nothing else for ``HEARTBEAT_S`` (a receiver takes the sender's data as beats too, so a
run that ticks fast costs no heartbeat traffic). A
process stopped by SIGSTOP (or by a debugger) stops all its threads, so its heartbeat
stops; a process that is merely slow (a long step, a loaded machine) still beats, because
its heartbeat thread needs only a few microseconds of CPU per beat. The receivers judge:

* *gone*: the peer's liveliness token dropped and no heartbeat came for ``gone_after_s``
  (a transient token drop, as Zenoh makes when routes change under load, comes with
  heartbeats that keep arriving, so it is not a death);
* *frozen*: no heartbeat for ``frozen_after_s``, token or not.

The receiver guards against its own stalls: if it could not look for longer than
``frozen_after_s / 2`` (it was itself stopped or starved), the silences it measured are its
own, and every peer's clock restarts. With ``corroborate`` (a receiver of many peers) a
peer is frozen only while another peer was heard within ``frozen_after_s / 2``: when all
go silent at once, the stall is more likely on the receiving side (its network thread
starved on a loaded machine) than in every peer together. A ``vouch(peer)`` that knows
the peer is running (its process is on this host and not stopped, see
:func:`running_here`) holds a freeze off until ``SLOW_FACTOR`` times the deadline: a
heartbeat held up in a loaded network stack is then not a freeze, a SIGSTOP still is.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable

HEARTBEAT_S = 0.02
RESTING_BEAT_S = 0.2  # a lockstep agent that owes the world nothing beats this seldom
WAKE_SEEN_S = 0.1  # a resting heartbeat thread sees a wake within this (well inside any freeze deadline)
GONE_AFTER_S = 0.03  # token dropped and nothing heard for one and a half heartbeat periods
SLOW_FACTOR = 10.0  # a peer known to be running is frozen only after this many deadlines
CHECK_EVERY_S = 0.005  # a full look at every peer at most this often (a receiver of N peers looks per message)


class Heartbeat:
    """A daemon thread calling ``send()`` whenever nothing was sent for ``period_s`` (see
    :meth:`counting`), until :meth:`stop`; between :meth:`rest` and :meth:`wake` only
    every ``resting_s`` (nobody waits for this process then: N agents waiting for the
    world need not flood it)."""

    def __init__(self, send: Callable[[], None], period_s: float = HEARTBEAT_S, resting_s: float = RESTING_BEAT_S,
                 clock: Callable[[], float] = time.monotonic):
        self._send = send
        self._period = self._awake = period_s
        self._resting = resting_s
        self._clock = clock
        self._last = -float("inf")  # when the process last sent anything (clock s)
        self._stop = threading.Event()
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
            self._stop.wait(wait)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()

    def __enter__(self) -> "Heartbeat":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@dataclass(frozen=True)
class Verdict:
    """A peer judged lost: ``how`` is ``"gone"`` or ``"frozen"``; times are monotonic s."""

    peer: int
    how: str
    detected_at: float
    last_heard_at: float
    token_dropped_at: float | None

    def describe(self) -> str:
        silent = self.detected_at - self.last_heard_at
        if self.how == "gone":
            return f"liveliness token dropped and no heartbeat for {silent * 1000:.0f} ms"
        return f"frozen: no heartbeat for {silent:.2f} s"


class Liveness:
    """Heartbeats and token changes of a set of peers, and the verdicts they call for.

    ``beat`` may be called from any thread (one assignment per call). Peers are judged
    only once they have beaten or shown a token, and frozen only after
    :meth:`judge_freezes` (a run that starts N processes on a few cores starves some of
    them for longer than any sound deadline; readiness has its own timeout). A look at
    every peer costs O(peers), so :meth:`verdict` looks at most every ``check_every_s``
    (a dropped token is looked at at once)."""

    def __init__(
        self,
        frozen_after_s: float,
        gone_after_s: float = GONE_AFTER_S,
        corroborate: bool = False,
        vouch: Callable[[int], bool] | None = None,
        check_every_s: float = CHECK_EVERY_S,
    ):
        self.frozen_after_s = frozen_after_s
        self.gone_after_s = gone_after_s
        self.corroborate = corroborate
        self.vouch = vouch
        self.check_every_s = check_every_s
        self._beats: dict[int, float] = {}
        self._dropped: dict[int, float] = {}
        self._looked = None
        self._freezes = False
        self._next_look = -float("inf")
        self._due: float | None = None  # the earliest time a verdict can fall due (None: none)
        self._resting: set[int] = set()  # peers nobody waits for: no freeze clock runs

    def judge_freezes(self, now: float) -> None:
        """From ``now`` on, silence longer than ``frozen_after_s`` is a freeze."""
        self._freezes = True
        self._looked = now
        for peer in self._beats:
            self._beats[peer] = now
        self._next_look = now

    def beat(self, peer: int, now: float) -> None:
        self._beats[peer] = now

    def expect(self, peer: int, now: float) -> None:
        """``peer`` owes an answer from ``now`` on: its freeze clock starts."""
        self._resting.discard(peer)
        if peer in self._beats:
            self._beats[peer] = max(self._beats[peer], now)
            if self._due is None or now + self.frozen_after_s < self._due:
                self._due = now + self.frozen_after_s

    def rest(self, peer: int) -> None:
        """``peer`` answered: it owes nothing until the next :meth:`expect`."""
        self._resting.add(peer)

    def token(self, peer: int, alive: bool, now: float) -> None:
        if alive:
            self._dropped.pop(peer, None)
            self._beats.setdefault(peer, now)
        else:
            self._dropped.setdefault(peer, now)
            self._next_look = now
            due = self._beats.get(peer, now) + self.gone_after_s
            self._due = due if self._due is None else min(self._due, due)

    def forget(self, peer: int) -> None:
        """Judge ``peer`` no more (it was declared lost, or it left)."""
        self._beats.pop(peer, None)
        self._dropped.pop(peer, None)
        self._resting.discard(peer)

    def verdict(self, now: float) -> Verdict | None:
        """The first peer found lost at ``now``, or None."""
        if now < self._next_look:
            return None
        if self._looked is not None and now - self._looked > self.frozen_after_s / 2:
            for peer in list(self._beats):
                self._beats[peer] = now
        self._looked = now
        for peer, dropped in list(self._dropped.items()):
            last = self._beats.get(peer, dropped)
            if now - last >= self.gone_after_s:
                if peer in self._resting and self.vouch is not None and self.vouch(peer):
                    continue  # it beats seldom now, and its process runs here: a token's hiccup
                return Verdict(peer, "gone", now, last, dropped)
        beats = list(self._beats.items()) if self._freezes else []
        for peer, last in beats:
            if peer in self._resting:
                continue
            silent = now - last
            if silent >= self.frozen_after_s and self._others_heard(peer, beats, now):
                if silent < SLOW_FACTOR * self.frozen_after_s and self.vouch is not None and self.vouch(peer):
                    continue
                return Verdict(peer, "frozen", now, last, self._dropped.get(peer))
        self._next_look = now + self.check_every_s
        self._due = self._earliest_due(now)
        return None

    def _others_heard(self, peer: int, beats: list[tuple[int, float]], now: float) -> bool:
        return not self.corroborate or any(q != peer and now - t < self.frozen_after_s / 2 for q, t in beats)

    def wait_limit(self, timeout: float, now: float) -> float:
        """``timeout`` shortened so that the next possible verdict is looked for in time
        (beats since the last look only make it later, so a wake-up is never late)."""
        if self._due is None:
            return timeout
        return max(0.0, min(timeout, max(self._due, self._next_look) - now + 1e-4))

    def _earliest_due(self, now: float) -> float | None:
        due = [self._beats.get(p, t) + self.gone_after_s for p, t in self._dropped.items()]
        if self._freezes:
            due += [t + self.frozen_after_s for p, t in self._beats.items() if p not in self._resting]
        due = [d for d in due if d > now]  # those past were looked at (not corroborated)
        return min(due) if due else None


def running_here(pid: int | None) -> bool:
    """Whether ``pid`` is a process on this host that is not stopped (SIGSTOP), a zombie or
    dead; False where there is no procfs, or for None."""
    if pid is None:
        return False
    try:
        with open(f"/proc/{pid}/stat") as stat:
            state = stat.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ("T", "t", "Z", "X")


def wall_of(monotonic_s: float) -> float:
    """A monotonic time as Unix time (s), for records read by people and other hosts."""
    return time.time() - (time.monotonic() - monotonic_s)
