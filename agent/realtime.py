"""The agent's own fixed-rate control loop (the ``realtime`` clock).

Nobody waits for anybody: every period (``cfg.dt``, 1/30 s by default) the loop takes the
newest measurement its body holds and the newest estimate of each neighbour, as they are,
runs the same pure step as lockstep (:func:`agent.step.create_agent_step`), publishes its estimate and
hands the command to the body. When the newest measurement is older than the watchdog bound
the loop does not step and halts the body instead; it resumes on fresh data.

Readiness is proven exactly as in lockstep (HELLO on the estimate key until the run starts,
READY once the world's PROBE and every neighbour have been heard); the run starts with the
first measurement. Each step's timing goes to the world (TIMING on the command key: period,
lateness, compute time, the world tick of the measurement used and the age of every
neighbour message used, in batches of about 0.5 s); after STOP the agent sends its totals
(REPORT: the control step's CPU time, the whole process's CPU time per step, peak RSS,
missed deadlines, halts). A missed deadline is a control slot that went by without a step of
its own while the run went on; slots missed while the agent held the world's last
measurement (the world had ended, or was within one measurement period of its end) are
reported apart, as ``missed_after_end``.

Ages are counted in world ticks, the one clock every host shares in a run: the age of
neighbour j's message is the tick of the measurement this step used minus the tick of the
measurement j's message was computed from (messages for tick k+1 are computed from
measurement k).
"""

from __future__ import annotations

import math
import os
import resource
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable

from zflock.agent.body import Body
from zflock.agent.config import AgentConfig
from zflock.agent.estop import EmergencyStop
from zflock.agent.inbox import Received, accept, neighbour_arrays
from zflock.agent.liveness import CRASH_SILENCE_PERIODS, PeerWatch
from zflock.agent.process import AgentError
from zflock.agent.readiness import STOP_QUIET_S, Backoff, resend_until
from zflock.agent.step import create_agent_step, initial_state, outgoing_estimate, rejoined_state
from zflock.agent.transport import Transport
from zflock.agent.wire import WORLD_ID, Codec, Estimate, Keys, Kind, Timing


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
            list(steps),
            list(period),
            list(late),
            list(compute),
            list(ticks),
            list(ages),
        )


@dataclass
class RealtimeReport(Received):
    """What one realtime agent did; ``totals`` is also sent to the world as REPORT."""

    steps: int = 0
    totals: dict = field(default_factory=dict)


WORLD_GONE_EXIT_S = 3.0  # the agent leaves when the world's token is gone and it is this long silent
REPORT_LINGER_S = 2.0  # after its REPORT, an agent leaves at the latest after this long
REJOIN_WAIT_S = 1.0  # a replacement waits at most this long for its neighbours' estimates


class _Mailbox:
    """What arrived, newest first: filled by Zenoh callbacks, read by the loop under a lock."""

    def __init__(
        self, cfg: AgentConfig, codec: Codec, keys: Keys, body: Body, report: RealtimeReport,
        watchdog_s: float, silence_s: float,
    ):
        self.cfg, self.codec, self.body, self.report = cfg, codec, body, report
        self.sense_key = keys.sense(cfg.agent_id)
        self.changed = threading.Condition()
        self.probed = False
        self.started = False
        self.stops = 0  # STOPs heard: the world repeats STOP until it has this agent's REPORT
        self.heard: set[int] = set()
        self.estimates: dict[int, Estimate] = {}
        self.world_alive = False
        # The world is lost (robot halted) after the watchdog bound; neighbours after silence_s.
        crash_after_s = CRASH_SILENCE_PERIODS * cfg.dt
        self.world = PeerWatch([WORLD_ID], crash_after_s=crash_after_s, frozen_after_s=watchdog_s)
        self.neighbours = PeerWatch(cfg.neighbours, crash_after_s=crash_after_s, frozen_after_s=silence_s)
        self._told = [0, 0]
        self.estop: EmergencyStop | None = None  # set by run_realtime_agent

    @property
    def failure(self) -> str:
        """Why the agent must stop, or "": the world's token dropped and it stayed silent."""
        with self.changed:
            silent = self.world.silent_without_token(WORLD_ID, time.monotonic())
        if silent < WORLD_GONE_EXIT_S:
            return ""
        return (
            f"agent {self.cfg.agent_id}: the world is gone (liveliness token dropped, silent for "
            f"{WORLD_GONE_EXIT_S:g} s): robot halted, leaving"
        )

    def liveness(self, now: float) -> None:
        """Check both watches and log their new events (caller holds the lock)."""
        self.world.check(now)
        self.neighbours.check(now)
        for n, (watch, name) in enumerate(((self.world, "the world"), (self.neighbours, "neighbour"))):
            for e in watch.events[self._told[n]:]:
                who = name if e.peer == WORLD_ID else f"{name} {e.peer}"
                print(f"agent {self.cfg.agent_id}: {e.line(who)}", file=sys.stderr, flush=True)
            self._told[n] = len(watch.events)

    def next_check(self, now: float) -> float:
        return min(self.world.next_check(now), self.neighbours.next_check(now))

    def on_sense(self, key: str, payload: bytes) -> None:
        msg = self._decode(key, payload, 0)
        if msg is None:
            return
        kind, tick, body = msg
        if kind is Kind.ESTOP:  # relayed by the world
            self.estop.apply(*body)
            return
        with self.changed:
            self.world.heard(WORLD_ID, time.monotonic())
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
                self.stops += 1
                self.changed.notify_all()

    def on_estimate(self, j: int):
        def deliver(key: str, payload: bytes) -> None:
            msg = self._decode(key, payload, j)
            if msg is None:
                return
            kind, tick, body = msg
            with self.changed:
                if kind is Kind.ESTIMATE:
                    # Only estimates prove a neighbour's loop runs (HELLO is sent before it does).
                    self.neighbours.heard(j, time.monotonic())
                if kind is Kind.ESTIMATE and (j not in self.estimates or tick >= self.estimates[j].tick):
                    self.estimates[j] = body
                if kind in (Kind.HELLO, Kind.ESTIMATE) and j not in self.heard:
                    self.heard.add(j)
                    self.changed.notify_all()

        return deliver

    def on_world_token(self, key: str, alive: bool) -> None:
        with self.changed:
            if alive:
                # A token appearing is a sign of life too (it may come before any message).
                self.world_alive = True
                self.world.token(WORLD_ID, True, time.monotonic())
                self.world.heard(WORLD_ID, time.monotonic())
            elif self.world_alive:
                self.world.token(WORLD_ID, False, time.monotonic())
            self.changed.notify_all()

    def on_agent_token(self, key: str, alive: bool) -> None:
        with self.changed:
            self.neighbours.token(Keys.agent_of(key), alive, time.monotonic())
            self.changed.notify_all()  # the loop re-plans its next liveness check

    def _decode(self, key: str, payload: bytes, expected_sender: int):
        with self.changed:
            self.report.keys_received.add(key)
        msg = accept(self.codec, payload, expected_sender, self.report.rejected, self.changed)
        return None if msg is None else (msg[0], msg[2], msg[3])


def run_realtime_agent(
    cfg: AgentConfig,
    transport: Transport,
    body: Body,
    *,
    watchdog_s: float = 0.1,
    silence_s: float = 0.25,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
    max_age_ticks: Callable[[float], int | None] = lambda dt: None,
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
    silence_s : float
        A neighbour not heard for longer is frozen: left out of the sums until heard again, s.
    max_age_ticks : callable
        ``max_age_ticks(world_dt)``: the fault plan's age bound in force (``staleness =
        "max_age"``) in world ticks, or None (hold-last), asked at every step: a neighbour
        whose newest estimate was computed from a measurement more ticks older than the one
        the step uses is left out of the observer sum (its velocity still enters the
        theta_d rate), as in lockstep (:mod:`zflock.agent.inbox`). Counted per neighbour in the
        REPORT (``left_out_stale``).

    A neighbour whose token drops and that is silent for 1.2 control periods has crashed
    (see agent.liveness) and is left out the same way. A world that crashed halts the
    robot at once; the agent leaves (AgentError) ``WORLD_GONE_EXIT_S`` after its last
    message. An agent that starts while the run is going (no PROBE: a replacement of one
    that crashed) joins it, its observer started from its neighbours' estimates.

    Raises AgentError when the run cannot start or the world disappears.
    """
    keys = Keys(cfg.run_id)
    codec = Codec(cfg.run_id, cfg.n_estimates)
    me, neighbours = cfg.agent_id, cfg.neighbours
    report = RealtimeReport(me)
    box = _Mailbox(cfg, codec, keys, body, report, watchdog_s, silence_s)
    transport.subscribe(keys.sense(me), box.on_sense)
    for j in neighbours:
        transport.subscribe(keys.estimate(j), box.on_estimate(j))
    transport.watch_tokens(keys.alive_world(), box.on_world_token)
    transport.watch_tokens(keys.alive_agents(), box.on_agent_token)
    send_estimate = transport.publisher(keys.estimate(me))
    send_command = transport.publisher(keys.command(me))
    body.attach(lambda command: send_command(codec.command(command)))

    def wake() -> None:
        with box.changed:
            box.changed.notify_all()

    estop = box.estop = EmergencyStop(codec, on_change=wake)
    transport.subscribe(keys.estop(), estop.on_sample)
    transport.declare_token(keys.alive_agent(me))

    # --- readiness: as lockstep, but the run starts with the first measurement ------------
    hello, ready = codec.hello(me), codec.ready(me, os.getpid())
    told = [False]  # READY was sent since the world and every neighbour were heard

    def heard_all() -> bool:
        return box.probed and box.heard.issuperset(neighbours)

    def started() -> bool:
        with box.changed:
            if box.failure:
                raise AgentError(box.failure)
            return box.started or bool(report.stop_reason)

    def announce() -> None:
        with box.changed:
            told[0] = heard_all()
        # Sent without the lock: a blocking put must not hold up the receiving callbacks.
        send_estimate(hello)
        if told[0]:
            send_command(ready)

    def wait(timeout: float) -> None:
        with box.changed:
            box.changed.wait_for(
                lambda: box.started or report.stop_reason or box.failure or (heard_all() and not told[0]), timeout
            )
            tell = heard_all() and not told[0] and not box.started
        if tell:  # at once, not at the next repeat: the world waits for it
            told[0] = True
            send_command(ready)

    if not resend_until(started, announce, wait, Backoff(retry_s), time.monotonic() + ready_timeout_s):
        with box.changed:
            missing = sorted(set(neighbours) - box.heard)
        raise AgentError(
            f"agent {me}: not ready after {ready_timeout_s:g} s "
            f"(world heard: {box.probed}, neighbours not heard: {missing})"
        )
    if not box.started:  # STOP before the run started
        return report

    control_step = create_agent_step(cfg)
    if box.probed:
        first, _ = body.newest()
        state = initial_state(cfg, first)
    else:
        first, state = _join_running(cfg, box, body, os.getpid())
        send_command(ready)  # the world learns the replacement's pid
    with box.changed:
        box.world.start(time.monotonic())
        box.neighbours.start(time.monotonic())
    # The initial estimate counts as computed from the first measurement (tick + 1 convention).
    last_estimate = codec.estimate(outgoing_estimate(cfg, state, first.tick + 1))
    send_estimate(last_estimate)

    # --- the loop ---------------------------------------------------------------------
    period = cfg.dt
    batch = _TimingBatch(me, len(neighbours), max(1, round(TIMING_BATCH_S / period)))
    halts = 0
    # (tick of the newest measurement held, slots skipped) of every overrun: the ones while
    # the agent held the run's last measurement come after the world's end (see below)
    overruns: list[tuple[int, int]] = []
    step_cpu = 0.0
    left_out_stale: Counter = Counter()  # neighbour -> steps its estimate was too old to use
    cpu_start = time.process_time()
    next_deadline = time.monotonic()
    previous_start = None
    step = 0
    answered = 0  # stop-key samples answered (ESTOP_ACK)
    estopped_steps = 0
    estop_acted: list[dict] = []  # when this agent acted on each change of the stop
    while True:
        with box.changed:
            while not (report.stop_reason or box.failure):
                now = time.monotonic()
                box.liveness(now)
                remaining = next_deadline - now
                if remaining <= 0 or estop.samples != answered:
                    break
                box.changed.wait(min(remaining, box.next_check(now) - now + 1e-4))
            if box.failure:
                body.halt()
                raise AgentError(box.failure)
            if report.stop_reason:
                break
            present = [not box.neighbours.lost(j) for j in neighbours]
            received = [box.estimates.get(j) for j in neighbours]
            world_lost = box.world.lost(WORLD_ID)
        engaged, samples = estop.state()
        if samples != answered:  # a stop halts at once, not at the next period
            answered = samples
            if engaged:
                body.halt()
            if not estop_acted or estop_acted[-1]["engaged"] != engaged:
                estop_acted.append({"engaged": engaged, "wall": time.time()})
            send_command(codec.estop_ack(me, engaged))
            if time.monotonic() < next_deadline:
                continue
        start = time.monotonic()
        sensing, arrival = body.newest()
        if engaged:
            # latched: halted every period, the observer held, the last estimate repeated so
            # that neighbours do not take this agent for frozen
            body.halt()
            estopped_steps += 1
            send_estimate(last_estimate)
            send_command(codec.estop_ack(me, True))
            compute, sensing_tick, ages = 0.0, -1, [0] * len(neighbours)
        elif world_lost or start - arrival > watchdog_s or any(e is None for e, p in zip(received, present) if p):
            # A stale measurement (or a world gone) halts the robot; so does a neighbour not
            # heard yet (only possible in the first periods): nothing sound to compute from.
            body.halt()
            halts += 1
            compute, sensing_tick, ages = 0.0, -1, [0] * len(neighbours)
        else:
            t0, c0 = time.perf_counter(), time.thread_time()
            # world ticks between the measurement each estimate was computed from and this one
            ages = [sensing.tick - (e.tick - 1) if e is not None else -1 for e in received]
            observed = present
            # a measurement's time is its tick times the world's period
            bound = max_age_ticks(sensing.t / sensing.tick) if sensing.tick > 0 else None
            if bound is not None:
                fresh = [e is not None and age <= bound for e, age in zip(received, ages)]
                observed = [p and f for p, f in zip(present, fresh)]
                left_out_stale.update(j for j, p, f in zip(neighbours, present, fresh) if p and not f)
            nbr_est, nbr_vel = neighbour_arrays(cfg, received)
            result = control_step(state, sensing, nbr_est, nbr_vel, observed=None if all(observed) else observed,
                                  present=None if all(present) else present)
            compute = time.perf_counter() - t0
            step_cpu += time.thread_time() - c0
            last_estimate = codec.estimate(result.estimate)
            send_estimate(last_estimate)
            body.drive(result.command)
            state = result.state
            sensing_tick = sensing.tick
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
            held, _ = body.newest()
            overruns.append((-1 if held is None else held.tick, skipped))
            next_deadline += skipped * period

    cpu = time.process_time() - cpu_start
    body.halt()
    final, _ = body.newest()
    missed, missed_after_end = split_overruns(overruns, final.tick if report.stop_reason and final else None)
    if batch.rows:
        send_command(codec.timing(batch.flush()))
    report.steps = step
    report.totals = {
        "steps": step,
        "halts": halts,
        "estopped_steps": estopped_steps,
        "estop": estop_acted,
        "missed_deadlines": missed,
        "missed_after_end": missed_after_end,
        "rate_hz": 1.0 / period,
        "process_cpu_per_step_us": 1e6 * cpu / max(step, 1),
        "step_cpu_us": 1e6 * step_cpu / max(step - halts, 1),
        "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "rejected": dict(report.rejected),
        "liveness": [e.to_dict() for e in box.neighbours.events],
        "left_out_stale": {str(j): n for j, n in sorted(left_out_stale.items())},
    }
    _report_until_heard(box, lambda: send_command(codec.report(me, report.totals)))
    return report


def _report_until_heard(box: _Mailbox, send_report: Callable[[], None]) -> None:
    """Send the REPORT, and again at each STOP the world repeats: it repeats STOP to an
    agent whose REPORT it has not got (a lossy link loses either). Returns once no STOP came
    for ``STOP_QUIET_S`` (the world has it, or is gone), at most after ``REPORT_LINGER_S``."""
    deadline = time.monotonic() + REPORT_LINGER_S
    while True:
        with box.changed:
            heard = box.stops
        send_report()  # without the lock: a blocking put must not hold up the callbacks
        with box.changed:
            quiet = min(STOP_QUIET_S, deadline - time.monotonic())
            if quiet <= 0 or not box.changed.wait_for(lambda: box.stops > heard, quiet):
                return


def split_overruns(overruns: list[tuple[int, int]], last_tick: int | None) -> tuple[int, int]:
    """``(missed during the run, missed after its end)`` of a loop's overruns.

    ``overruns`` holds, per overrun, the world tick of the newest measurement the agent held
    and the control slots skipped; ``last_tick`` is the tick of the run's last measurement
    (None when the run did not end normally: then every slot counts). Slots skipped while the
    agent held the last measurement are not control deadlines of the run: the world had
    stopped, or was within one measurement period of it, and the end of every process of
    the run (on a few cores) is what delayed those wake-ups.
    """
    total = sum(n for _, n in overruns)
    after = 0 if last_tick is None else sum(n for tick, n in overruns if tick >= last_tick)
    return total - after, after


def _join_running(cfg: AgentConfig, box: _Mailbox, body: Body, pid: int):
    """(first measurement, state) of an agent joining a run already going.

    Waits up to ``REJOIN_WAIT_S`` for an estimate of every neighbour (they send one each
    period) and starts the observer from those that came (agent.step.rejoined_state)."""
    deadline = time.monotonic() + REJOIN_WAIT_S
    with box.changed:
        # Polled: a neighbour's estimates after its first do not wake the waiting loop.
        while not all(j in box.estimates for j in cfg.neighbours) and time.monotonic() < deadline:
            box.changed.wait(cfg.dt / 4)
        received = [box.estimates.get(j) for j in cfg.neighbours]
    first, _ = body.newest()
    heard = [e is not None for e in received]
    state = rejoined_state(cfg, first, neighbour_arrays(cfg, received)[0], heard)
    from_whom = [j for j, h in zip(cfg.neighbours, heard) if h]
    print(
        f"agent {cfg.agent_id}: joined the running run at world tick {first.tick} (pid {pid}); "
        f"observer started from neighbours {from_whom}",
        file=sys.stderr,
        flush=True,
    )
    return first, state
