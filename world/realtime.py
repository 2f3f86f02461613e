"""The world of the ``realtime`` clock: fixed wall-clock integration, nobody waits.

Every 1/world_hz seconds (100 Hz by default, on absolute deadlines) the world publishes each
agent's measurement of the current poses (every ``sense_every`` world ticks when the scenario
sets ``realtime.sense_hz``), records, and integrates every unicycle exactly over
the period with that robot's newest command held. A command older than the watchdog bound
(0.1 s by default) is not applied: the simulated robot stops by itself, as a GRITSbot's
firmware does. When the world falls behind it integrates the missed periods back to back
(the robots kept moving meanwhile) and publishes only the newest measurement.

In tracker mode (:class:`world.tracker.PoseTracker`) the poses come from a pose feed instead
of integration; the measurements are the same function of the poses. A robot whose tracked
pose is older than the watchdog bound gets no measurement, so its agent halts it.

Readiness is proven as in lockstep (PROBE until every agent is READY). Agents send the
timing of every control step (TIMING, in batches) and a REPORT after STOP; metrics.json gets
a ``realtime`` section and the run folder a ``realtime.npz`` with every step's timing. The
world leaves last (after the agents' REPORTs and departures).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Callable

import numpy as np

from zflock.agent.estop import EmergencyStop
from zflock.agent.faults import run_links
from zflock.agent.faults.control import WorldFaults
from zflock.agent.inbox import accept
from zflock.agent.liveness import CRASH_SILENCE_PERIODS, PeerWatch
from zflock.agent.readiness import STOP_REPEAT_S, Backoff, probe_until_ready, resend_until
from zflock.agent.transport import Transport
from zflock.agent.wire import Codec, Command, Keys, Kind, Timing
from zflock.world.kinematics import clamp_inputs
from zflock.world.model import WorldModel
from zflock.world.process import WorldError, metrics_header, status_of
from zflock.world.record import Recorder, prepare_run_folder, write_results
from zflock.world.scenario import Scenario


class CommandHold:
    """Each robot's newest command, held until a newer one arrives or it grows too old.

    Thread-safe: ``update`` runs on Zenoh's threads, ``snapshot`` on the world's loop.

    Parameters
    ----------
    placeholders : list of Command
        What is recorded for a robot that has not been commanded yet (v = w = 0).
    watchdog_s : float
        A command older than this (wall clock, s) is not applied.
    """

    def __init__(self, placeholders: list[Command], watchdog_s: float):
        self._lock = threading.Lock()
        self.commands = list(placeholders)
        self.arrivals = np.full(len(placeholders), -math.inf)
        self.watchdog_s = watchdog_s
        self.stops = np.zeros(len(placeholders), dtype=int)
        self._applied = np.zeros(len(placeholders), dtype=bool)

    def update(self, index: int, command: Command, arrival: float) -> None:
        """Hold ``command`` for robot ``index`` (0-based) unless a newer tick is held."""
        with self._lock:
            if command.tick >= self.commands[index].tick:
                self.commands[index] = command
                self.arrivals[index] = arrival

    def snapshot(self, now: float) -> tuple[list[Command], np.ndarray, np.ndarray]:
        """(held commands, inputs (N, 2) [v m/s, w rad/s] zero where stale, fresh mask (N,))."""
        with self._lock:
            commands = list(self.commands)
            fresh = now - self.arrivals <= self.watchdog_s
            self.stops += self._applied & ~fresh
            self._applied = fresh
        inputs = np.array([[c.v, c.w] for c in commands]) * fresh[:, None]
        return commands, inputs, fresh


def placeholder_commands(scenario: Scenario) -> list[Command]:
    """Uncommanded robots: v = w = 0, theta~ unknown (NaN), the initial estimates."""
    return [
        Command(
            sender=i + 1,
            tick=-1,
            v=0.0,
            w=0.0,
            theta_tilde=math.nan,
            u=np.zeros(2),
            estimates=np.array(scenario.initial_estimates[i], dtype=float),
        )
        for i in range(scenario.n)
    ]


def realtime_agent_config(scenario: Scenario, agent_id: int, run_id: str):
    """Agent ``agent_id``'s own config for the realtime clock: its control period is dt."""
    return dataclasses.replace(scenario.agent_config(agent_id, run_id), dt=1.0 / scenario.realtime.control_hz)


# Before the run starts, an agent whose token dropped is taken for crashed only after this
# long silent: while processes start on a few cores tokens of live peers flap, and READY
# is repeated at backed-off intervals (agent.readiness), s.
TOKEN_GRACE_S = 1.0


class _Inbox:
    """What agents sent the world, filled by Zenoh callbacks."""

    def __init__(self, n: int, codec: Codec, hold: CommandHold, watch: PeerWatch):
        self.codec, self.hold, self.watch = codec, hold, watch
        self.joined: list[dict] = []  # READY after the start: a replacement process joined
        self.event_ticks: list[int] = []  # the world tick at which each liveness event took effect
        self.changed = threading.Condition()
        self.ready: dict[int, int] = {}
        self.timings: dict[int, list[Timing]] = {i: [] for i in range(1, n + 1)}
        self.reports: dict[int, dict] = {}
        self.rejected: Counter = Counter()
        self.alive: set[int] = set()
        self.over = False  # after STOP, agents leaving is the end of the run, not a failure
        self.estop_acted: dict[int, bool] = {}  # agent -> the stop state it last said it acted on

    @property
    def failure(self) -> str:
        """Why the run must stop, or "": before the start, an agent that crashed (once the
        run goes, a lost agent is held still, see :meth:`lost`)."""
        with self.changed:
            if self.over or self.watch.watching:
                return ""
            crashed = self.watch.check(time.monotonic())
        return "; ".join(e.line(f"agent {e.peer}") + " before the run started" for e in crashed)

    def on_command(self, agent: int):
        def deliver(key: str, payload: bytes) -> None:
            now = time.monotonic()
            msg = accept(self.codec, payload, agent, self.rejected, self.changed)
            if msg is None:
                return
            kind, _, tick, body = msg
            with self.changed:
                self.watch.heard(agent, now)
            if kind is Kind.COMMAND:
                self.hold.update(agent - 1, body, now)
                return
            with self.changed:
                if kind is Kind.TIMING:
                    self.timings[agent].append(body)
                elif kind is Kind.READY:
                    if self.watch.watching and self.ready.get(agent) != body:  # not a late repeat
                        self.joined.append({"agent": agent, "pid": body, "wall": time.time()})
                    self.ready[agent] = body
                    self.changed.notify_all()
                elif kind is Kind.REPORT:
                    self.reports[agent] = body
                    self.changed.notify_all()
                elif kind is Kind.ESTOP_ACK:
                    self.estop_acted[agent] = body

        return deliver

    def on_token(self, key: str, alive: bool) -> None:
        agent = Keys.agent_of(key)
        with self.changed:
            if alive:
                self.alive.add(agent)
                self.watch.token(agent, True, time.monotonic())
            elif agent in self.alive:
                self.alive.discard(agent)
                self.watch.token(agent, False, time.monotonic())
                self.changed.notify_all()

    def lost(self, now: float, tick: int) -> np.ndarray:
        """(N,) bool: agents crashed or frozen at ``now`` (held still from ``tick`` on); logs
        the new events and notes the tick each one took effect. Caller holds the lock."""
        self.watch.check(now)
        for e in self.watch.events[len(self.event_ticks):]:
            print(f"world: {e.line(f'agent {e.peer}')}", file=sys.stderr, flush=True)
            self.event_ticks.append(tick)
        return np.array([self.watch.lost(i) for i in sorted(self.watch.state)], dtype=bool)

    def await_departures(self, timeout_s: float) -> None:
        """Return once every agent that announced itself has left, or after ``timeout_s``.

        The world leaves last: an agent that sees the world's token drop takes it for the
        world dying, and over Zenoh that drop can overtake the STOP sent just before it."""
        with self.changed:
            self.changed.wait_for(lambda: not self.alive, timeout_s)


def _collect_reports(box: _Inbox, agent_ids, send_stop: Callable[[int], None], timeout_s: float) -> None:
    """Wait for every agent's REPORT, up to ``timeout_s``, sending STOP again every
    ``STOP_REPEAT_S``, steadily, to each agent still present whose REPORT has not come: over
    a lossy link (best effort, e.g. behind ``zflock proxy``) either can be lost, an agent
    that missed STOP would otherwise run on, halted, until it took the world for gone, and
    one whose REPORT was lost waits for the next STOP only ``STOP_QUIET_S``."""
    def missing() -> list[int]:
        with box.changed:
            return [i for i in agent_ids if i not in box.reports and i in box.alive]

    def stop_again() -> None:
        for i in missing():  # without the lock: a blocking put must not hold up the callbacks
            send_stop(i)

    def wait(timeout: float) -> None:
        with box.changed:
            box.changed.wait_for(lambda: len(box.reports) == len(agent_ids), timeout)

    backoff = Backoff(STOP_REPEAT_S, cap_s=STOP_REPEAT_S)
    backoff.sent(time.monotonic())  # STOP was just sent to all
    resend_until(lambda: not missing(), stop_again, wait, backoff, time.monotonic() + timeout_s)


def run_realtime_world(
    scenario: Scenario,
    transport: Transport,
    run_id: str,
    out: Path | None,
    *,
    tracker=None,
    retry_s: float = 0.02,
    ready_timeout_s: float = 60.0,
    report_timeout_s: float = 3.0,
    departure_timeout_s: float = 10.0,
    status_every_s: float = 0.25,
) -> dict:
    """Run the realtime world of ``scenario`` for ``scenario.duration`` wall seconds.

    Parameters
    ----------
    tracker : world.tracker.PoseTracker or None
        Take the poses from this pose feed instead of integrating them (tracker mode).

    Returns the metrics (also written to ``out``); raises WorldError on failure.
    """
    rates = scenario.realtime
    keys = Keys(run_id)
    codec = Codec(run_id, scenario.n_estimates)
    n = scenario.n
    agent_ids = range(1, n + 1)
    if tracker is not None:
        scenario = scenario.with_poses(tracker.wait_for_all(ready_timeout_s))
    if out is not None:
        scenario = prepare_run_folder(out, scenario, run_id, "tracker" if tracker is not None else "realtime")
    # The world's tick is its own period; agents keep theirs (1/control_hz).
    world_scenario = dataclasses.replace(scenario, dt=1.0 / rates.world_hz)
    dt = world_scenario.dt
    world = WorldModel(world_scenario)
    recorder = Recorder(world, out)
    hold = CommandHold(placeholder_commands(scenario), rates.watchdog_s)
    watch = PeerWatch(agent_ids, crash_after_s=CRASH_SILENCE_PERIODS / rates.control_hz, frozen_after_s=rates.silence_s,
                      start_grace_s=TOKEN_GRACE_S, corroborate=True)
    box = _Inbox(n, codec, hold, watch)
    # The fault plan judges the command receivers in wall-clock time (agent.faults.control).
    faults = WorldFaults(scenario.faults, scenario.seed, run_id, n, scenario.n_estimates, transport)
    transport = faults.transport
    for i in agent_ids:
        transport.subscribe(keys.command(i), box.on_command(i))
    transport.watch_tokens(keys.alive_agents(), box.on_token)
    send_sense = {i: transport.publisher(keys.sense(i)) for i in agent_ids}
    send_status = transport.publisher(keys.status())
    estop = EmergencyStop(codec)
    transport.subscribe(keys.estop(), estop.on_sample)
    send_estop_state = transport.publisher(keys.estop_state())
    estop_log: list[dict] = []  # the stop's changes, with the world tick each took effect at
    told_estop = None  # the (engaged, acted) last published
    relayed = 0  # stop-key samples relayed to the agents
    transport.declare_token(keys.alive_world())

    ticks = world_scenario.ticks
    world_period = np.zeros(ticks)
    world_late = np.zeros(ticks)
    command_age = np.full((ticks, n), -1, dtype=int)
    tracked_fresh = np.ones((ticks, n), dtype=bool)
    start = time.perf_counter()
    failure = None
    tick = -1
    try:
        probe = codec.probe()

        def wait(timeout: float) -> None:
            with box.changed:
                box.changed.wait_for(lambda: len(box.ready) == n, watch.wait_limit(timeout, time.monotonic()))
            failure = box.failure
            if failure:
                raise WorldError(failure)

        # probes go without the lock: a blocking put must not hold up the callbacks
        missing = probe_until_ready(agent_ids, box.ready, lambda i: send_sense[i](probe), wait, Backoff(retry_s),
                                    time.monotonic() + ready_timeout_s)
        if missing:
            raise WorldError(f"not ready after {ready_timeout_s:g} s: agents {missing} never reported READY")
        ready_s = time.perf_counter() - start

        loop_start = time.monotonic()
        faults.start(loop_start, dt)
        last_status = previous = loop_start
        with box.changed:
            box.watch.start(loop_start)
        next_sense = 0  # the first world tick of the next measurement (every rates.sense_every)
        for tick in range(ticks):
            due = loop_start + tick * dt
            with box.changed:
                while not box.failure and time.monotonic() < due:
                    box.changed.wait(due - time.monotonic())
                if box.failure:
                    raise WorldError(box.failure)
                lost = box.lost(time.monotonic(), tick)
            now = time.monotonic()
            world_period[tick], world_late[tick] = now - previous, now - due
            previous = now
            if tracker is not None:
                world.poses, fresh_pose = tracker.poses(now, rates.watchdog_s)
                tracked_fresh[tick] = fresh_pose
            else:
                fresh_pose = np.ones(n, dtype=bool)
            # Behind by more than a period: this measurement is superseded at once, skip it.
            if tick >= next_sense and now < due + dt:
                for i, sensing in zip(agent_ids, world.sense_all(tick)):
                    if fresh_pose[i - 1]:
                        send_sense[i](codec.sense(sensing))
                next_sense = tick + rates.sense_every
            commands, raw, fresh = hold.snapshot(now)
            engaged, samples = estop.state()
            if samples != relayed or (engaged and now - last_status >= status_every_s):
                # every agent hears it from the world too: a sample put at the world does not
                # reach agents that link to the world and their neighbours only
                relay = codec.estop(engaged, estop.events[-1]["by"] if estop.events else "")
                for i in agent_ids:
                    send_sense[i](relay)
                relayed = samples
            for event in estop.events[len(estop_log):]:
                estop_log.append(event | {"tick": tick})
                print(f"world: emergency stop {'engaged' if event['engaged'] else 'released'} by {event['by']}",
                      file=sys.stderr, flush=True)
            if engaged:
                raw = np.zeros_like(raw)  # every robot held still, whatever commands arrive
            # A crashed or frozen agent's robot is held still at once, not after the watchdog.
            inputs = clamp_inputs(raw * ~lost[:, None], world_scenario.v_max, world_scenario.w_max)
            command_age[tick] = [tick - c.tick if c.tick >= 0 else -1 for c in commands]
            recorder.record(tick, commands, inputs)
            # In tracker mode the integrated poses are only a prediction, replaced by the
            # next tracked ones; advancing still moves a simulated target as in simulation.
            world.advance(inputs)
            with box.changed:
                acted = sorted(i for i, state in box.estop_acted.items() if state == engaged)
            if (engaged, acted) != told_estop or now - last_status >= status_every_s:
                send_estop_state(codec.estop_state(engaged, acted))
                told_estop = (engaged, acted)
            if now - last_status >= status_every_s:
                send_status(codec.status(tick, status_of(recorder, tick, ticks, (tick + 1) / (now - loop_start + dt))))
                last_status = now
        loop_s = time.monotonic() - loop_start
    except WorldError as exc:
        failure = str(exc)
    finally:
        reason = failure or "end of run"
        with box.changed:
            box.over = True
        faults.end()
        stop = codec.stop(tick, reason)
        for i in agent_ids:
            send_sense[i](stop)
        recorder.close()

    if failure is not None:
        faults.close()
        box.await_departures(departure_timeout_s)
        if recorder.count > 0:
            write_results(out, world_scenario, recorder, {"status": "failed", "failure": failure, "clock": "realtime"})
        raise WorldError(failure)

    _collect_reports(box, agent_ids, lambda i: send_sense[i](stop), report_timeout_s)
    fault_section = faults.ledger(run_links(n, scenario.edges), report_timeout_s) if faults.active else None
    faults.close()
    box.await_departures(departure_timeout_s)
    with box.changed:
        timings = {i: list(box.timings[i]) for i in agent_ids}
        reports = dict(box.reports)
        rejected = dict(box.rejected)
    section, arrays = realtime_section(
        scenario, dt, world_period, world_late, command_age, hold.stops, timings, reports
    )
    if tracker is not None:
        section["tracker"] = tracker.summary() | {"stale_steps": (~tracked_fresh).sum(axis=0).tolist()}
    if out is not None:
        np.savez_compressed(out / "realtime.npz", **arrays)
    extra = metrics_header("realtime", run_id, ready_s, loop_s, world_scenario, rejected, box.ready) | {
        "observer_chatter_floor_mps": scenario.gains.alpha[0] / rates.control_hz,
        "realtime": section,
        "liveness": liveness_section(rates, dt, box, reports),
        "estop": {"events": estop_log, "engaged_at_end": estop.engaged},
        **({"faults": fault_section} if fault_section is not None else {}),
    }
    return write_results(out, world_scenario, recorder, extra)


def liveness_section(rates, world_dt: float, box: _Inbox, reports: dict[int, dict]) -> dict:
    """The ``liveness`` section of metrics.json: who was lost or back, when, how fast seen.

    ``world`` holds the world's events (``peer``: the agent; ``wall``: time.time() of the
    detection; ``silent_s``: the agent's silence then; ``token_s``: since its token dropped;
    ``t_s``: the run time, s, from which the world acted on it); ``neighbours`` each agent's
    events about its neighbours, from its REPORT (a crashed agent sends none); ``joined``
    the replacement processes (agent, pid)."""
    with box.changed:
        events = [e.to_dict() | {"t_s": k * world_dt} for e, k in zip(box.watch.events, box.event_ticks)]
        joined = list(box.joined)
    return {
        "silence_s": rates.silence_s,
        "crash_silence_s": box.watch.crash_after_s,
        "world": events,
        "neighbours": {str(i): r.get("liveness", []) for i, r in sorted(reports.items())},
        "joined": joined,
    }


def _stats(values: np.ndarray) -> dict:
    """mean / p95 / max (and min) of a sample; None each when it is empty."""
    if values.size == 0:
        return {"mean": None, "p95": None, "max": None, "min": None}
    return {
        "mean": float(values.mean()),
        "p95": float(np.percentile(values, 95)),
        "max": float(values.max()),
        "min": float(values.min()),
    }


_TIMING_ARRAYS = ("steps", "period_s", "late_s", "compute_s", "sensing_tick", "neighbour_age_ticks")


def realtime_section(
    scenario: Scenario,
    world_dt: float,
    world_period: np.ndarray,
    world_late: np.ndarray,
    command_age: np.ndarray,
    watchdog_stops: np.ndarray,
    timings: dict[int, list[Timing]],
    reports: dict[int, dict],
) -> tuple[dict, dict[str, np.ndarray]]:
    """The ``realtime`` section of metrics.json, and the per-step arrays of realtime.npz.

    Parameters
    ----------
    world_period, world_late : (T,)
        Wall time between the starts of consecutive world steps, and how late each started, s.
    command_age : (T, N)
        World ticks between a step and the measurement its held command was computed from
        (-1: no command yet).
    timings : per agent id, its TIMING batches in arrival order.
    reports : per agent id, its REPORT (missing when it never arrived).
    """
    rates = scenario.realtime
    control_dt = 1.0 / rates.control_hz
    periods = world_period[1:]
    section = {
        "world_hz": rates.world_hz,
        "control_hz": rates.control_hz,
        "sense_hz": rates.world_hz / rates.sense_every,
        "watchdog_s": rates.watchdog_s,
        "world": {
            "steps": int(world_period.size),
            "period_mean_s": float(periods.mean()) if periods.size else None,
            "period_jitter_s": float(periods.std()) if periods.size else None,
            "period_max_s": float(periods.max()) if periods.size else None,
            "missed_deadlines": int((world_late > world_dt).sum()),
            "max_late_s": float(world_late.max()),
        },
        "agents": {},
    }
    arrays = {"world_period_s": world_period, "world_late_s": world_late, "command_age_s": command_age * world_dt}
    for i, batches in timings.items():
        m = len(scenario.neighbours(i - 1))
        if batches:
            order = np.argsort(np.concatenate([b.steps for b in batches]), kind="stable")
            cat = {f: np.concatenate([getattr(b, f) for b in batches])[order] for f in _TIMING_ARRAYS}
        else:
            cat = {f: np.zeros((0, m) if f == "neighbour_age_ticks" else 0) for f in _TIMING_ARRAYS}
        used = cat["sensing_tick"] >= 0
        period = cat["period_s"][1:]
        ages = cat["neighbour_age_ticks"][used] * world_dt
        age_cmd = command_age[:, i - 1]
        report = reports.get(i)
        section["agents"][str(i)] = {
            "steps": int(cat["steps"].size),
            "stepped": int(used.sum()),
            "halts": int((~used).sum()),
            "period_mean_s": float(period.mean()) if period.size else None,
            "period_jitter_s": float(period.std()) if period.size else None,
            "period_max_s": float(period.max()) if period.size else None,
            # The agent's own count when its REPORT arrived (it also counts skipped slots).
            "missed_deadlines": report["missed_deadlines"] if report else int((cat["late_s"] > control_dt).sum()),
            "missed_after_end": report.get("missed_after_end", 0) if report else 0,
            "neighbour_age_s": _stats(ages.ravel()),
            "command_age_s": _stats(age_cmd[age_cmd >= 0] * world_dt),
            "watchdog_stops": int(watchdog_stops[i - 1]),
            "report": report,
        }
        for f in _TIMING_ARRAYS:
            name = "neighbour_age_s" if f == "neighbour_age_ticks" else f
            arrays[f"agent{i}_{name}"] = cat[f] * world_dt if f == "neighbour_age_ticks" else cat[f]
    return section, arrays
