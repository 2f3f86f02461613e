"""The agent's own fixed-rate control loop (the ``realtime`` clock).

Nobody waits for anybody: every period (``cfg.dt``, 1/30 s by default) the loop takes the
newest measurement its body holds and the newest estimate of each neighbour, as they are,
runs the same pure :func:`agent.step.agent_step` as lockstep, publishes its estimate and
hands the command to the body. When the newest measurement is older than the watchdog bound
the loop does not step and halts the body instead; it resumes on fresh data.

Readiness is proven exactly as in lockstep (HELLO on the estimate key until the run starts,
READY once the world's PROBE and every neighbour have been heard); the run starts with the
first measurement. Each step's timing goes to the world (TIMING on the command key: period,
lateness, compute time, the world tick of the measurement used and the age of every
neighbour message used, in batches of about 0.5 s); after STOP the agent sends its totals
(REPORT: the control step's CPU time, the whole process's CPU time per step, peak RSS,
missed deadlines, halts).

Ages are counted in world ticks, the one clock every host shares in a run: the age of
neighbour j's message is the tick of the measurement this step used minus the tick of the
measurement j's message was computed from (messages for tick k+1 are computed from
measurement k).
"""

from __future__ import annotations

import math
import os
import resource
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from agent.body import Body
from agent.config import AgentConfig
from agent.lifecycle import Presence
from agent.process import AgentError
from agent.step import create_agent_step, initial_state, outgoing_estimate
from agent.transport import Transport
from agent.wire import WORLD_ID, Codec, Estimate, Keys, Kind, Timing, WireError


TIMING_BATCH_S = 0.5  # steps are reported in batches of about this long: fewer messages


class _TimingBatch:
    """Consecutive steps' timing, sent as one TIMING message."""

    def __init__(self, sender: int, m: int, size: int):
        self.sender, self.m, self.size = sender, m, size
        self.rows: list[tuple] = []

    def add(self, step: int, period: float, late: float, compute: float, sensing_tick: int, ages: list[int]) -> bool:
        """Append one step; True when the batch is full."""
        self.rows.append((step, period, late, compute, sensing_tick, ages))
        return len(self.rows) >= self.size

    def flush(self) -> Timing:
        steps, period, late, compute, ticks, ages = zip(*self.rows)
        self.rows = []
        return Timing(
            self.sender,
            np.array(steps),
            np.array(period),
            np.array(late),
            np.array(compute),
            np.array(ticks),
            np.array(ages, dtype=int).reshape(len(steps), self.m),
        )


@dataclass
class RealtimeReport:
    """What one realtime agent did; ``totals`` is also sent to the world as REPORT."""

    agent_id: int
    steps: int = 0
    stop_reason: str = ""
    keys_received: set[str] = field(default_factory=set)
    references_received: int = 0  # measurements that carried reference signals (v0, target)
    rejected: Counter = field(default_factory=Counter)
    totals: dict = field(default_factory=dict)


TOKEN_GRACE_S = 1.0  # see agent.lifecycle.Presence: tokens of live peers flap under load


class _Mailbox:
    """What arrived, newest first: filled by Zenoh callbacks, read by the loop under a lock."""

    def __init__(self, cfg: AgentConfig, codec: Codec, keys: Keys, body: Body, report: RealtimeReport):
        self.cfg, self.codec, self.body, self.report = cfg, codec, body, report
        self.sense_key = keys.sense(cfg.agent_id)
        self.changed = threading.Condition()
        self.probed = False
        self.started = False
        self.heard: set[int] = set()
        self.estimates: dict[int, Estimate] = {}
        self.world_alive = False
        self.presence = Presence(TOKEN_GRACE_S)

    @property
    def failure(self) -> str:
        """Why the agent must stop, or "": the world's token dropped and it stayed silent."""
        with self.changed:
            gone = self.presence.gone(time.monotonic())
        if gone is None:
            return ""
        return (
            f"agent {self.cfg.agent_id}: the world process disappeared "
            f"(liveliness token dropped, silent for {TOKEN_GRACE_S:g} s)"
        )

    def on_sense(self, key: str, payload: bytes) -> None:
        msg = self._decode(key, payload, 0)
        if msg is None:
            return
        kind, tick, body = msg
        with self.changed:
            self.presence.heard(WORLD_ID)
            # Only what the waiting loop acts on wakes it: not every measurement of the run.
            if kind is Kind.SENSE:
                self.body.sensed(body, time.monotonic())
                self.report.references_received += body.references is not None
                if not self.started:
                    self.started = True
                    self.changed.notify_all()
            elif kind is Kind.PROBE:
                self.probed = True
                self.changed.notify_all()
            elif kind is Kind.STOP:
                self.report.stop_reason = body
                self.changed.notify_all()

    def on_estimate(self, j: int):
        def deliver(key: str, payload: bytes) -> None:
            msg = self._decode(key, payload, j)
            if msg is None:
                return
            kind, tick, body = msg
            with self.changed:
                if kind is Kind.ESTIMATE and (j not in self.estimates or tick >= self.estimates[j].tick):
                    self.estimates[j] = body
                if kind in (Kind.HELLO, Kind.ESTIMATE) and j not in self.heard:
                    self.heard.add(j)
                    self.changed.notify_all()

        return deliver

    def on_world_token(self, key: str, alive: bool) -> None:
        with self.changed:
            if alive:
                self.world_alive = True
                self.presence.heard(WORLD_ID)
            elif self.world_alive:
                self.presence.dropped(WORLD_ID, time.monotonic())
            self.changed.notify_all()

    def _decode(self, key: str, payload: bytes, expected_sender: int):
        with self.changed:
            self.report.keys_received.add(key)
        try:
            kind, sender, tick, body = self.codec.decode(payload)
        except WireError as exc:
            with self.changed:
                self.report.rejected[exc.reason] += 1
            return None
        if sender != expected_sender:
            with self.changed:
                self.report.rejected["sender"] += 1
            return None
        return kind, tick, body


def run_realtime_agent(
    cfg: AgentConfig,
    transport: Transport,
    body: Body,
    *,
    watchdog_s: float = 0.1,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
) -> RealtimeReport:
    """Run one agent at its own rate 1/cfg.dt until the world says STOP.

    Parameters
    ----------
    cfg : AgentConfig
        ``cfg.dt`` is the control period, s.
    body : Body
        Where measurements come from and commands go (attached here to the command key).
    watchdog_s : float
        The loop halts the body instead of stepping when its newest measurement is older, s.

    Raises AgentError when the run cannot start or the world disappears.
    """
    keys = Keys(cfg.run_id)
    codec = Codec(cfg.run_id, cfg.n_estimates)
    me, neighbours = cfg.agent_id, cfg.neighbours
    report = RealtimeReport(me)
    box = _Mailbox(cfg, codec, keys, body, report)
    transport.subscribe(keys.sense(me), box.on_sense)
    for j in neighbours:
        transport.subscribe(keys.estimate(j), box.on_estimate(j))
    transport.watch_tokens(keys.alive_world(), box.on_world_token)
    send_estimate = transport.publisher(keys.estimate(me))
    send_command = transport.publisher(keys.command(me))
    body.attach(lambda command: send_command(codec.command(command)))
    transport.declare_token(keys.alive_agent(me))

    # --- readiness: as lockstep, but the run starts with the first measurement ------------
    hello, ready = codec.hello(me), codec.ready(me, os.getpid())
    deadline = time.monotonic() + ready_timeout_s
    while True:
        with box.changed:
            if box.started:
                break
            if report.stop_reason:
                return report
            if box.failure:
                raise AgentError(box.failure)
            if time.monotonic() >= deadline:
                missing = sorted(set(neighbours) - box.heard)
                raise AgentError(
                    f"agent {me}: not ready after {ready_timeout_s:g} s "
                    f"(world heard: {box.probed}, neighbours not heard: {missing})"
                )
            heard_all = box.probed and box.heard.issuperset(neighbours)
        # Sent without the lock: a blocking put must not hold up the receiving callbacks.
        send_estimate(hello)
        if heard_all:
            send_command(ready)
        with box.changed:
            if not (box.started or report.stop_reason or box.failure):
                box.changed.wait(retry_s)

    control_step = create_agent_step(cfg)
    first, _ = body.newest()
    state = initial_state(cfg, first)
    # The initial estimate counts as computed from the first measurement (tick + 1 convention).
    send_estimate(codec.estimate(outgoing_estimate(cfg, state, first.tick + 1)))

    # --- the loop ---------------------------------------------------------------------
    period = cfg.dt
    batch = _TimingBatch(me, len(neighbours), max(1, round(TIMING_BATCH_S / period)))
    missed = halts = 0
    step_cpu = 0.0
    cpu_start = time.process_time()
    next_deadline = time.monotonic()
    previous_start = None
    step = 0
    while True:
        with box.changed:
            while not (report.stop_reason or box.failure):
                remaining = next_deadline - time.monotonic()
                if remaining <= 0:
                    break
                box.changed.wait(remaining)
            if box.failure:
                body.halt()
                raise AgentError(box.failure)
            if report.stop_reason:
                break
            received = [box.estimates.get(j) for j in neighbours]
        start = time.monotonic()
        sensing, arrival = body.newest()
        if start - arrival > watchdog_s or any(e is None for e in received):
            # A stale measurement halts the robot; so does a neighbour not heard yet (only
            # possible in the first periods): there is nothing sound to compute from.
            body.halt()
            halts += 1
            compute, sensing_tick, ages = 0.0, -1, [0] * len(neighbours)
        else:
            t0, c0 = time.perf_counter(), time.thread_time()
            result = control_step(
                state,
                sensing,
                np.stack([e.estimates for e in received]),
                np.stack([e.velocity for e in received]),
            )
            compute = time.perf_counter() - t0
            step_cpu += time.thread_time() - c0
            send_estimate(codec.estimate(result.estimate))
            body.drive(result.command)
            state = result.state
            sensing_tick = sensing.tick
            ages = [sensing.tick - (e.tick - 1) for e in received]
        period_s = 0.0 if previous_start is None else start - previous_start
        if batch.add(step, period_s, start - next_deadline, compute, sensing_tick, ages):
            send_command(codec.timing(batch.flush()))
        previous_start = start
        step += 1
        next_deadline += period
        behind = time.monotonic() - next_deadline
        if behind > 0:
            # Overran: skip the slots already gone instead of bursting to catch up, as a
            # robot's loop does; each skipped slot is a missed deadline.
            skipped = math.floor(behind / period) + 1
            missed += skipped
            next_deadline += skipped * period

    cpu = time.process_time() - cpu_start
    body.halt()
    if batch.rows:
        send_command(codec.timing(batch.flush()))
    report.steps = step
    report.totals = {
        "steps": step,
        "halts": halts,
        "missed_deadlines": missed,
        "rate_hz": 1.0 / period,
        "process_cpu_per_step_us": 1e6 * cpu / max(step, 1),
        "step_cpu_us": 1e6 * step_cpu / max(step - halts, 1),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "rejected": dict(report.rejected),
    }
    send_command(codec.report(me, report.totals))
    return report
