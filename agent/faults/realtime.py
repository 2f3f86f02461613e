"""The fault plan in realtime runs: the same fates, judged and delivered in wall-clock time.

Every receiver of a data channel (an agent's sensing and neighbour-estimate subscriptions,
the world's command subscriptions) is wrapped at the :class:`zflock.agent.seam.Transport`
seam, so the control loops of :mod:`zflock.agent.realtime` and :mod:`zflock.world.realtime` do not know
about it. A message of a link enters :class:`zflock.agent.faults.fates.LinkFates` in arrival order:

* its **sequence number** is its number on the link (0, 1, 2, ... over the run's SENSE,
  ESTIMATE or COMMAND messages of that link; a reliable Zenoh publisher delivers in order,
  so it is the sender's count), and its **time** is its arrival, in seconds since the
  world's start (the run clock, :class:`RunClock`). Every decision is the pure function of
  (seed, channel, src, dst, sequence number) of :mod:`zflock.agent.faults.fates`;
* a dropped message is never handed over; a delivered copy is handed to the receiver's own
  callback after its delay in seconds, by a :class:`Scheduler` thread that sleeps until
  the earliest delivery is due (nothing spins, so Zenoh's callbacks keep the GIL); copies
  without delay are handed over at once on the receiving thread. A rate limit's queue is
  served on the same thread at its service times;
* timeline phases, partitions and freezes are judged by that run time. A frozen agent gets
  nothing and nothing it sends is delivered: its measurement goes stale, so its loop halts
  (keeping its state) once it is older than the watchdog bound, and the world's robot
  watchdog stops its robot;
* the first sensing of each agent is never impaired (a run starts from a measured state);
  everything else on these keys (HELLO, PROBE, READY, STOP, TIMING, REPORT, ...) passes
  untouched.

Live changes (``zflock fault set|clear``) are applied by the world when their time comes
(at once by default) and sent to every agent, which applies them on receipt and
acknowledges; each receiver judges the messages arriving from then on under the new plan.
Each agent sends the counts of its receivers to the world after the run (FAULT_LEDGER), and
the world puts every link's counts into ``metrics.json`` ``faults``
(:mod:`zflock.agent.faults.control`).
"""

from __future__ import annotations

import heapq
import itertools
import sys
import threading
import time
import traceback
from typing import Callable

from zflock.agent.faults.epochs import Epochs
from zflock.agent.faults.fates import LinkFates
from zflock.agent.faults.ledger import LinkRecord
from zflock.agent.faults.plan import FaultPlan
from zflock.agent.seam import Callback, LivelinessCallback, Transport
from zflock.agent.wire import Codec, Kind

DATA_KIND = {"sense": Kind.SENSE, "est": Kind.ESTIMATE, "cmd": Kind.COMMAND}


class RunClock:
    """Seconds since the world's start on this host's monotonic clock (0 until it is known)."""

    def __init__(self):
        self.origin: float | None = None

    def start(self, origin: float) -> None:
        if self.origin is None:
            self.origin = origin

    def now(self) -> float:
        return 0.0 if self.origin is None else max(0.0, time.monotonic() - self.origin)

    def monotonic(self, t: float) -> float:
        """The monotonic instant of run time ``t`` (once the clock has started)."""
        return self.origin + t


class Scheduler:
    """Tasks at monotonic instants, run in order on one thread of its own that sleeps on a
    condition until the earliest is due."""

    def __init__(self, name: str):
        self._heap: list = []
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def at(self, when: float, task: Callable, *args) -> None:
        with self._cond:
            if self._closed:
                return
            order = next(self._order)
            heapq.heappush(self._heap, (when, order, task, args))
            if self._heap[0][1] == order:  # the earliest now: the sleeping thread must wake sooner
                self._cond.notify()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed:
                    now = time.monotonic()
                    if self._heap and self._heap[0][0] <= now:
                        break
                    self._cond.wait(None if not self._heap else self._heap[0][0] - now)
                if self._closed:
                    return
                _, _, task, args = heapq.heappop(self._heap)
            try:
                task(*args)
            except Exception:  # a failing receiver must not stop every other delivery
                traceback.print_exc(file=sys.stderr)


class RealtimeLink:
    """One directed link and channel: judges each arriving message and hands its copies to
    the receiver's callback when they are due."""

    def __init__(self, layer: "RealtimeFaults", channel: str, src: int, dst: int, callback: Callback):
        self.layer, self.callback = layer, callback
        self.channel, self.src, self.dst = channel, src, dst
        self.fates: LinkFates | None = None  # made at the first message judged under a plan
        self.record = LinkRecord(channel, src, dst)
        self._lock = threading.Lock()
        self._held: dict[int, tuple[str, bytes, float]] = {}  # seq -> (key, payload, arrival s)
        self._next = 0
        self._service_at: float | None = None

    def receive(self, key: str, payload: bytes) -> None:
        layer = self.layer
        t = layer.clock.now()
        plan = layer.plan
        with self._lock:
            seq = self._next
            self._next += 1
            self.record.sent += 1
            fates = self.fates
            if (seq == 0 and self.channel == "sense") or (plan.empty and (fates is None or fates.idle(t))):
                if fates is not None:
                    fates.last_seq = seq
                self.record.delivered += 1
                self.record.delays.append(0.0)
                now = [(key, payload)]
            else:
                if fates is None:
                    self.fates = LinkFates(layer.seed, self.channel, self.src, self.dst)
                    self.fates.last_seq = seq - 1
                self._held[seq] = (key, payload, t)
                self.fates.arrive(seq, t, plan)
                now = self._settle(t)
        for k, p in now:
            self.callback(k, p)

    def _settle(self, t_now: float) -> list[tuple[str, bytes]]:
        """Book the newly known fates (under the lock); returns the copies due now and
        schedules the later ones and the queue's next service."""
        record, clock, due_now = self.record, self.layer.clock, []
        for seq, fate in self.fates.take_resolved():
            key, payload, t_in = self._held.pop(seq)
            if not fate.delivered:
                record.dropped[fate.cause] += 1
                continue
            record.delivered += 1
            record.duplicated += fate.copies > 1
            record.delays.append(fate.delays[0])
            record.delay_sum += fate.delays[0]
            for delay in fate.delays:
                # before the run clock is known (an estimate overtaking this agent's first
                # measurement by a few ms) there is no instant to wait for: hand it over now
                if t_in + delay <= t_now or clock.origin is None:
                    due_now.append((key, payload))
                else:
                    record.in_flight += 1
                    self.layer.scheduler.at(clock.monotonic(t_in + delay), self._hand_over, key, payload)
        service = self.fates.next_service()
        if service is not None and self._service_at != service:
            self._service_at = service
            known = clock.origin is not None
            when = clock.monotonic(service) if known else time.monotonic() + max(0.0, service - t_now)
            self.layer.scheduler.at(when, self._serve)
        return due_now

    def _hand_over(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.record.in_flight -= 1
        self.callback(key, payload)

    def _serve(self) -> None:
        t = self.layer.clock.now()
        with self._lock:
            self._service_at = None
            self.fates.serve_until(t)
            now = self._settle(t)
        for k, p in now:
            self.callback(k, p)


class _FaultyTransport(Transport):
    """A transport whose data subscriptions go through a :class:`RealtimeFaults` layer."""

    def __init__(self, inner: Transport, layer: "RealtimeFaults"):
        self.inner, self.layer = inner, layer

    def publisher(self, key: str) -> Callable[[bytes], None]:
        return self.inner.publisher(key)

    def subscribe(self, key: str, callback: Callback) -> None:
        self.inner.subscribe(key, self.layer.receiver(key, callback))

    def channel(self, key: str):
        raise TypeError("realtime faults act in the transport's callbacks: subscribe, not channel")

    def declare_token(self, key: str) -> None:
        self.inner.declare_token(key)

    def watch_tokens(self, key: str, callback: LivelinessCallback) -> None:
        self.inner.watch_tokens(key, callback)

    def close(self) -> None:
        self.inner.close()


class RealtimeFaults:
    """The fault plan as one process of a realtime run receives it.

    Parameters
    ----------
    plan : FaultPlan or None
        The plan in force from the start (None: no faults until a live change).
    seed : int or None
        The seed when the plan has none (an agent learns it from the first live change).
    routes : dict
        Key -> (channel, src, dst) of every data subscription this process makes.
    """

    def __init__(self, plan: FaultPlan | None, seed: int | None, routes: dict[str, tuple[str, int, int]], name: str):
        self.epochs = Epochs(plan, from_s=0.0)
        self.seed = plan.seed if plan is not None and plan.seed is not None else seed
        self.routes = routes
        self.clock = RunClock()
        self.scheduler = Scheduler(name)
        self.links: list[RealtimeLink] = []
        self.lock = threading.RLock()

    @property
    def plan(self) -> FaultPlan:
        """The plan in force now (the last one put in force)."""
        return self.epochs.current

    @property
    def active(self) -> bool:
        """True when any plan of the run impairs anything."""
        return self.epochs.active

    def wrap(self, transport: Transport) -> Transport:
        """``transport`` with every data subscription of ``routes`` through this layer."""
        return _FaultyTransport(transport, self)

    def receiver(self, key: str, callback: Callback) -> Callback:
        if key not in self.routes:
            return callback
        channel, src, dst = self.routes[key]
        link = RealtimeLink(self, channel, src, dst, callback)
        self.links.append(link)
        data_kind = DATA_KIND[channel]

        def on_payload(k: str, payload: bytes) -> None:
            kind = Codec.peek_kind(payload)
            if kind == data_kind:
                self.on_data(channel, payload)
                link.receive(k, payload)
            elif not self.on_control(kind, payload):
                callback(k, payload)  # not data: passes untouched (invalid ones are the receiver's to count)

        return on_payload

    def on_data(self, channel: str, payload: bytes) -> None:
        """Seen before a data message is judged (the agent anchors its run clock here)."""

    def on_control(self, kind: int | None, payload: bytes) -> bool:
        """True when the layer consumed a non-data message of a data key itself."""
        return False

    def rows(self) -> list[dict]:
        rows = []
        for link in list(self.links):
            with link._lock:
                rows.append(link.record.row())
        return rows

    def close(self) -> None:
        self.scheduler.close()

    def __enter__(self) -> "RealtimeFaults":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
