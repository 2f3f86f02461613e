"""Zenoh behind the publish/subscribe seam (:class:`zflock.agent.seam.Transport`).

:class:`ZenohTransport` is the real transport; :func:`zenoh_config` is the one place a Zenoh
config is built, with the command-line options every process takes and the one-line
messages for Zenoh's errors.
"""

from __future__ import annotations

import json
import os
import re
from typing import Callable

import zenoh

from zflock.agent.seam import Callback, Channel, LivelinessCallback, Transport, wake_key

CLIENT_CONNECT_S = 30
CHANNEL_CAPACITY = 4096  # samples a channel holds before Zenoh's receiving thread waits for the loop
WAKE_TOKEN_BYTES = 16  # a channel's wake payload: random, so no message from the network is taken for one
UDP_HANDSHAKE_MS = 1000
# Zenoh's receive, accept and network tasks on its one app worker thread; transmission keeps
# its own. A process of a run has a few links and a few messages a tick: handing each from
# thread to thread costs more wake-ups than the work (benchmark-notes.md, "Zenoh's runtime").
RUNTIME = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"


def zenoh_config(
    mode: str | None = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | None = None,
    gossip: bool = True,
    connect_wait_s: float | None = None,
    runtime: str | None = RUNTIME,
) -> zenoh.Config:
    """The one place a Zenoh config is built, and this process's Zenoh runtime chosen.

    Multicast scouting is off (reproducible runs that never leave the given endpoints), and
    ``open`` does not wait for scouted peers (it returns in milliseconds; readiness is proven
    by the run's own handshake instead). A client keeps trying its endpoints for up to
    ``CLIENT_CONNECT_S`` (Zenoh's default fails at once), so a client started before the
    process it connects to is listening, or through a proxy, still joins. ``mode=None`` keeps the
    file's mode (a TLS client preset must stay a client), or peer without a file.
    ``gossip=False`` turns gossip scouting off: the session links only to its own
    ``connect`` endpoints and to those that connect to it (a run linked along its graph).
    ``connect_wait_s`` makes the process keep trying its endpoints that long, whatever its
    mode (a robot may boot before its router, a TLS handshake on a loaded host can fail once).
    ``runtime`` is the Zenoh runtime of the sessions this process opens (``ZENOH_RUNTIME``,
    which Zenoh reads when the process's first session opens; a value the user set is kept);
    None: Zenoh's own default, or the user's (a router, the bench's bare pattern).
    """
    if runtime is not None:
        os.environ.setdefault("ZENOH_RUNTIME", runtime)
    elif os.environ.get("ZENOH_RUNTIME") == RUNTIME:
        del os.environ["ZENOH_RUNTIME"]  # inherited from a process of the project, not the user's
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is not None or not config_file:
        conf.insert_json5("mode", json.dumps(mode or "peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("open/return_conditions/connect_scouted", "false")
    if not gossip:
        conf.insert_json5("scouting/gossip/enabled", "false")
    timeout = {"router": -1, "peer": -1, "client": CLIENT_CONNECT_S * 1000} if connect_wait_s is None \
        else int(connect_wait_s * 1000)
    conf.insert_json5("connect/timeout_ms", json.dumps(timeout))
    conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    if any(ep.startswith("udp/") for ep in (listen or []) + (connect or [])):
        # a lost handshake datagram costs this long before Zenoh tries again (default 10 s)
        conf.insert_json5("transport/unicast/open_timeout", json.dumps(UDP_HANDSHAKE_MS))
        conf.insert_json5("transport/unicast/accept_timeout", json.dumps(UDP_HANDSHAKE_MS))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def zenoh_config_from_args(args, connect_wait_s: float | None = None) -> zenoh.Config:
    """The config of a process's Zenoh options (zflock.tools.cliargs: ``mode``, ``listen``,
    ``connect``, ``zenoh_config``, ``gossip``)."""
    return zenoh_config(args.mode, listen=args.listen, connect=args.connect, config_file=args.zenoh_config,
                        gossip=args.gossip, connect_wait_s=connect_wait_s)


def unreachable_line(exc: Exception, name: str, connect: list[str] | None, wait_s: float,
                     config_file: str | None = None) -> str | None:
    """The one line for a Zenoh client that could reach none of its endpoints (bad
    input: the caller exits 2), or None when ``exc`` is another error. Over TLS, a refused
    handshake is named (:mod:`zflock.agent.tlscheck`) instead of "cannot reach"."""
    if "Unable to connect" not in str(exc):
        return None
    if config_file and any(e.startswith("tls/") for e in connect or []):
        from zflock.agent.tlscheck import tls_problem

        problem = tls_problem(config_file, connect)
        if problem is not None:
            return f"{name}: {problem}"
    where = ", ".join(connect or []) or "the configured endpoints"
    return f"{name}: cannot reach {where} within {wait_s:g} s (is the router or world running there?)"


def zenoh_error_line(exc: Exception) -> str:
    """A Zenoh error as one readable line: without the Rust source locations it carries."""
    text = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc))
    return " ".join(text.replace("[", "").replace("]", "").split())


class ZenohTransport(Transport):
    """Zenoh behind the seam. Publishers block on congestion, so lockstep messages are never
    dropped by a full queue; they are reliable unless ``reliable=False`` (best effort: what
    a lossy UDP link loses stays lost, and lockstep repeats it)."""

    def __init__(self, session: zenoh.Session, reliable: bool = True):
        self.session = session
        self.reliability = zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT
        self._entities = []

    def publisher(self, key: str) -> Callable[[bytes], None]:
        pub = self.session.declare_publisher(
            key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=self.reliability
        )
        self._entities.append(pub)
        return pub.put

    def subscribe(self, key: str, callback: Callback) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def channel(self, key: str) -> "ZenohChannel":
        channel = ZenohChannel(self.session, key)
        self._entities.append(channel.subscriber)
        return channel

    def declare_token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def watch_tokens(self, key: str, callback: LivelinessCallback) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._entities.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def close(self) -> None:
        """Undeclare everything, each one even when another fails: a callback subscriber left
        declared with its session open keeps the process from exiting. The first failure is raised."""
        failure = None
        for entity in reversed(self._entities):
            try:
                entity.undeclare()
            except Exception as exc:  # e.g. RuntimeError("Already borrowed") from zenoh
                failure = failure or exc
        self._entities.clear()
        if failure is not None:
            raise failure


class ZenohChannel(Channel):
    """A subscriber with a FifoChannel handler: Zenoh queues samples without taking the GIL.
    A wake is a put of the channel's own random token to a key its expression matches,
    allowed only to this session's own subscribers (it never leaves the process); every
    other payload, an empty one too, is data (receivers count what does not decode)."""

    def __init__(self, session: zenoh.Session, key: str):
        self.subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        self._session = session
        self._wake_key = wake_key(key)
        self._wake = os.urandom(WAKE_TOKEN_BYTES)

    def recv(self) -> tuple[str, bytes] | None:
        sample = self.subscriber.recv()
        payload = sample.payload.to_bytes()
        return None if payload == self._wake else (str(sample.key_expr), payload)

    def try_recv(self) -> tuple[str, bytes] | None:
        while (sample := self.subscriber.try_recv()) is not None:
            payload = sample.payload.to_bytes()
            if payload != self._wake:
                return str(sample.key_expr), payload
        return None

    def wake(self) -> None:
        self._session.put(self._wake_key, self._wake, allowed_destination=zenoh.Locality.SESSION_LOCAL)
