"""The publish/subscribe seam between the processes and the network, and its in-memory twin.

Control code sees only :class:`Transport`: ``publisher(key)`` returns a function that sends
bytes, ``subscribe(key, callback)`` delivers bytes on a transport thread, ``channel(key)``
queues them for the loop's own thread (:class:`Channel`: no Python runs per sample until the
loop takes it, which is what the lockstep hot paths use), and liveliness tokens announce
presence.
:class:`zflock.agent.transport.ZenohTransport` is the real one; :class:`MemoryTransport` is
its in-memory twin for unit tests (synchronous delivery on a shared :class:`MemoryBus`). This
module imports no zenoh, so the twin and everything written against the seam load without
it. Fault injection wraps this seam, so the control code never knows about it.
"""

from __future__ import annotations

import queue
import threading
from abc import ABC, abstractmethod
from typing import Callable

Callback = Callable[[str, bytes], None]
LivelinessCallback = Callable[[str, bool], None]


class Transport(ABC):
    @abstractmethod
    def publisher(self, key: str) -> Callable[[bytes], None]:
        """Declare a publisher once; the returned function sends one payload."""

    @abstractmethod
    def subscribe(self, key: str, callback: Callback) -> None:
        """Deliver every payload on ``key`` as ``callback(key, payload)`` (on any thread)."""

    @abstractmethod
    def channel(self, key: str) -> "Channel":
        """Queue every payload on ``key`` (a key expression) for :meth:`Channel.recv`."""

    @abstractmethod
    def declare_token(self, key: str) -> None:
        """Announce this process's presence under ``key`` until close."""

    @abstractmethod
    def watch_tokens(self, key: str, callback: LivelinessCallback) -> None:
        """Report ``callback(token_key, alive)`` for tokens matching ``key``, existing ones too."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Channel(ABC):
    """The samples of one key expression in arrival order, taken on the caller's thread.

    A loop that must also keep deadlines blocks in :meth:`recv` and has another thread call
    :meth:`wake` when the deadline passes (see :class:`zflock.agent.heartbeat.Alarm`)."""

    @abstractmethod
    def recv(self) -> tuple[str, bytes] | None:
        """The next ``(key, payload)``, blocking until there is one; None when woken."""

    @abstractmethod
    def try_recv(self) -> tuple[str, bytes] | None:
        """The next ``(key, payload)`` if one is queued, else None (wakes are skipped)."""

    @abstractmethod
    def wake(self) -> None:
        """Make a :meth:`recv` blocked now (or the next one) return None; any thread may call it."""


def wake_key(key: str) -> str:
    """A key that ``key`` (a key expression) matches, for a channel's wake: its wildcard
    chunks spelled ``wake``."""
    return "/".join("wake" if chunk in ("*", "**") else chunk for chunk in key.split("/"))


def key_matches(pattern: str, key: str) -> bool:
    """Key-expression match for ``*`` (one chunk) and ``**`` (any number of chunks)."""
    return _chunks_match(pattern.split("/"), key.split("/"))


def _chunks_match(pattern: list[str], key: list[str]) -> bool:
    if not pattern:
        return not key
    if pattern[0] == "**":
        return any(_chunks_match(pattern[1:], key[i:]) for i in range(len(key) + 1))
    return bool(key) and pattern[0] in ("*", key[0]) and _chunks_match(pattern[1:], key[1:])


class MemoryBus:
    """An in-process broker: synchronous delivery to every matching subscription."""

    def __init__(self):
        self._lock = threading.Lock()
        self._subs: list[tuple[str, Callback]] = []
        self._tokens: set[str] = set()
        self._watchers: list[tuple[str, LivelinessCallback]] = []
        self.published: list[tuple[str, int]] = []

    def deliver(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.published.append((key, len(payload)))
            targets = [cb for pattern, cb in self._subs if key_matches(pattern, key)]
        for cb in targets:
            cb(key, payload)

    def add_subscription(self, key: str, callback: Callback) -> None:
        with self._lock:
            self._subs.append((key, callback))

    def remove_subscription(self, callback: Callback) -> None:
        with self._lock:
            self._subs = [(k, cb) for k, cb in self._subs if cb is not callback]

    def set_token(self, key: str, alive: bool) -> None:
        with self._lock:
            (self._tokens.add if alive else self._tokens.discard)(key)
            targets = [cb for pattern, cb in self._watchers if key_matches(pattern, key)]
        for cb in targets:
            cb(key, alive)

    def add_watcher(self, key: str, callback: LivelinessCallback) -> None:
        with self._lock:
            self._watchers.append((key, callback))
            existing = [t for t in self._tokens if key_matches(key, t)]
        for t in existing:
            callback(t, True)


class MemoryChannel(Channel):
    """:class:`Channel` of the in-memory twin: a queue the bus fills synchronously."""

    _WAKE = None

    def __init__(self):
        self._queue: queue.SimpleQueue = queue.SimpleQueue()

    def put(self, key: str, payload: bytes) -> None:
        self._queue.put((key, payload))

    def recv(self) -> tuple[str, bytes] | None:
        return self._queue.get()

    def try_recv(self) -> tuple[str, bytes] | None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return None
            if item is not self._WAKE:
                return item

    def wake(self) -> None:
        self._queue.put(self._WAKE)


class MemoryTransport(Transport):
    """The in-memory twin of :class:`ZenohTransport`, one per simulated process."""

    def __init__(self, bus: MemoryBus):
        self.bus = bus
        self._subs: list[Callback] = []
        self._tokens: list[str] = []

    def publisher(self, key: str) -> Callable[[bytes], None]:
        return lambda payload: self.bus.deliver(key, payload)

    def subscribe(self, key: str, callback: Callback) -> None:
        self._subs.append(callback)
        self.bus.add_subscription(key, callback)

    def channel(self, key: str) -> MemoryChannel:
        channel = MemoryChannel()
        self.subscribe(key, channel.put)
        return channel

    def declare_token(self, key: str) -> None:
        self._tokens.append(key)
        self.bus.set_token(key, True)

    def watch_tokens(self, key: str, callback: LivelinessCallback) -> None:
        self.bus.add_watcher(key, callback)

    def close(self) -> None:
        for cb in self._subs:
            self.bus.remove_subscription(cb)
        for key in self._tokens:
            self.bus.set_token(key, False)
        self._subs.clear()
        self._tokens.clear()
