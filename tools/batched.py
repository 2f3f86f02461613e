"""The batched engine: many runs of one scenario as one set of array operations.

A batch is B runs of one scenario that differ in their seed (initial poses, sensing noise,
fault draws), their fault plan and their observer kind (``sign``, ``unit``, ``boundary``
side by side; the compass, gains and graph are shared). Every array carries the batch as
its leading axis: poses (B, N, 3), observer states (B, N, K, 2); the neighbours of agent i
are the padded row ``nbr[i]`` of an (N, M) index array, M the largest degree, and a padding
slot contributes an exact zero to every sum.

The mathematics is that of :func:`agent.step.agent_step`, term by term and summed over the
neighbours in the same order, and the world is that of :class:`world.model.WorldModel`
(sensing of :func:`world.sensing.measure`, exact unicycle integration), so each run of a
batch equals the per-agent reference (:func:`tools.reference.run_reference`) of that run to
rounding.

Faults. What each process uses at each tick (the tick of its held sensing, of each
neighbour's held estimate, whether that estimate is fresh enough for the observer sum,
whether the agent is frozen, the tick of the command the world applies) does not depend on
the motion: it is a function of (seed, link, channel, sequence) and the plan. It is worked
out before the run into a :class:`Schedule` from the fates of every link and tick decided at
once as arrays (:func:`agent.faults.fate_tables.fate_table`, the same decisions as the
per-agent reference's :class:`agent.faults.LockstepLink`), held as its receivers
(:class:`agent.inbox.AgentInbox`, :class:`agent.inbox.CommandInbox`) hold them, and the
batch then gathers the held messages from ring buffers of past ticks. Sensing noise is drawn from the world's own
generator in the world's order (agent by agent: ranges, bearings, headings).

Not modelled (refused with :class:`BatchError`, one line): the replay of lost agents and
live fault changes (the ``lost`` and ``faults`` arguments of ``run_reference``), and runs
whose history of held messages would exceed ``memory_budget`` bytes (a link silent for most
of a long run keeps its last message for the whole run).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from zflock.agent.faults import WORLD, Faults, fault_ledger, run_links
from zflock.agent.faults.fate_tables import fate_table, frozen_table
from zflock.world.kinematics import clamp_inputs, unicycle_step, wrap_angles
from zflock.world.model import WorldModel
from zflock.world.record import Recorder, write_results
from zflock.world.scenario import Scenario
from zflock.world.scenario_file import scenario_to_toml

MEMORY_BUDGET = 1 << 30  # bytes of held-message history one batch may keep


class BatchError(ValueError):
    """Runs the batched engine cannot run together (or at all); the message is one line."""


@dataclass(frozen=True)
class Topology:
    """The padded neighbour table of a scenario.

    Attributes
    ----------
    nbr : (N, M) int
        0-based neighbour indices in each agent's neighbour order; padding repeats the
        agent itself.
    mask : (N, M) bool
        True for real neighbours.
    d_sq : (N, M)
        Desired squared distances d_ij^2, m^2 (0 in padding).
    degree : (N,) int
        Neighbour counts m_i.
    """

    nbr: np.ndarray
    mask: np.ndarray
    d_sq: np.ndarray
    degree: np.ndarray


def topology(scenario: Scenario) -> Topology:
    n = scenario.n
    configs = [scenario.agent_config(i + 1, "batched") for i in range(n)]
    width = max(len(c.neighbours) for c in configs)
    nbr = np.tile(np.arange(n)[:, None], (1, width))
    mask = np.zeros((n, width), dtype=bool)
    d = np.zeros((n, width))
    for i, c in enumerate(configs):
        m = len(c.neighbours)
        nbr[i, :m] = np.array(c.neighbours) - 1
        mask[i, :m] = True
        d[i, :m] = c.distances
    return Topology(nbr, mask, d * d, mask.sum(axis=1))


@dataclass(frozen=True)
class Schedule:
    """What every process of one run uses at every tick (the fault plan as received).

    Attributes
    ----------
    sense : (T, N) int
        Tick of the sensing agent i computes with.
    est : (T, N, M) int
        Tick of the neighbour estimate held (-1: nothing delivered yet, and padding).
    observed : (T, N, M) bool
        Neighbours in the observer sum (delivered and, under ``max_age``, fresh).
    frozen : (T, N) bool
    cmd : (T, N) int
        Tick of the command the world applies (-1: none delivered yet, (v, w) = (0, 0)).
    ledger : dict or None
        :func:`agent.faults.fault_ledger` of the run (None without faults).
    """

    sense: np.ndarray
    est: np.ndarray
    observed: np.ndarray
    frozen: np.ndarray
    cmd: np.ndarray
    ledger: dict | None

    def lags(self) -> tuple[int, int, int]:
        """The oldest held sensing, estimate and command, in ticks behind the current tick."""
        ticks = np.arange(self.sense.shape[0])
        est = np.where(self.est >= 0, ticks[:, None, None] - self.est, 0)
        cmd = np.where(self.cmd >= 0, ticks[:, None] - self.cmd, 0)
        return int((ticks[:, None] - self.sense).max()), int(est.max()), int(cmd.max())


def run_schedule(scenario: Scenario, top: Topology | None = None) -> Schedule:
    """The :class:`Schedule` of ``scenario`` (its fault plan with its seed): the fates of all
    its links and ticks at once (:func:`agent.faults.fate_tables.fate_table`), held as the
    receivers of the per-agent reference hold them (:class:`agent.inbox.AgentInbox`,
    :class:`agent.inbox.CommandInbox`)."""
    top = top or topology(scenario)
    t, (n, m), nbr = scenario.ticks, top.nbr.shape, top.nbr
    faults = Faults(scenario.faults, scenario.dt, scenario.seed)
    ticks = np.arange(t)
    if not faults.active:  # everything on time: the messages of this tick
        est = np.where(top.mask[None], ticks[:, None, None], -1)
        return Schedule(np.repeat(ticks[:, None], n, 1), est, np.broadcast_to(top.mask, (t, n, m)).copy(),
                        np.zeros((t, n), dtype=bool), np.repeat(ticks[:, None], n, 1), None)
    links = run_links(n, scenario.edges)
    table = fate_table(faults, links, t)
    held = table.held.T  # (T, L): the newest message of each link delivered by each tick
    row = {link: k for k, link in enumerate(links)}
    agents = range(1, n + 1)
    est_rows = np.array([[row["est", int(j) + 1, i] if real else 0 for j, real in zip(nbr[i - 1], top.mask[i - 1])]
                         for i in agents])
    est = np.where(top.mask[None], held[:, est_rows], -1)
    fresh = (est >= 0) & top.mask[None]
    plan = faults.epochs.first
    max_age = plan.max_age_ticks(scenario.dt)
    if max_age is not None:
        fresh &= ticks[:, None, None] - est <= max_age
    frozen = frozen_table(plan, np.arange(1, n + 1), ticks * scenario.dt).T
    sense = held[:, [row["sense", WORLD, i] for i in agents]]
    cmd = held[:, [row["cmd", i, WORLD] for i in agents]]
    return Schedule(sense, est, fresh, frozen, cmd, fault_ledger(faults, links, t, table))


def batch_key(scenario: Scenario) -> str:
    """Runs with equal keys can share a batch: all but seed, fault plan and observer kind equal."""
    return scenario_to_toml(replace(scenario, seed=0, faults=None, observer="sign", observer_epsilon=1.0))


def _rotate(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rot(angle) [x, y] with c = cos(angle), s = sin(angle); all broadcast."""
    return c * x - s * y, s * x + c * y


def _to_body(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame [x, y] in the body frame of heading (c, s) = (cos, sin), as :func:`world.sensing.to_body`."""
    return c * x + s * y, -s * x + c * y


class _Ring:
    """The last ``length`` ticks of an array (B, ...): slot tick % length."""

    def __init__(self, length: int, shape: tuple[int, ...]):
        self.length = length
        self.data = np.zeros((length, *shape))

    def put(self, tick: int, value: np.ndarray) -> None:
        self.data[tick % self.length] = value

    def take(self, ticks: np.ndarray, *index: np.ndarray) -> np.ndarray:
        """``data[ticks % length, *index]``; ``ticks`` and ``index`` broadcast together."""
        return self.data[(ticks % self.length, *index)]


class _World:
    """The ground truth of B runs: poses (B, N, 3) and the reference signals."""

    def __init__(self, scenarios: list[Scenario]):
        s = self.scenario = scenarios[0]
        self.poses = np.stack([x.resolved_initial_poses() for x in scenarios]).astype(float)
        self.targets = None if s.target is None else [s.target.start(p, s.dt) for p in self.poses]
        self.noise_rngs = [np.random.default_rng([x.seed, 1]) for x in scenarios]

    def reference(self, tick: int) -> np.ndarray:
        """World-frame reference signals (B, K, 2) of this tick, as :meth:`WorldModel.reference`."""
        s = self.scenario
        if self.targets is None:
            return np.broadcast_to(s.v0.velocity(tick * s.dt)[None, None, :], (self.poses.shape[0], 1, 2))
        leader = self.poses[:, s.leader - 1, :2]
        return np.stack([np.stack([tg.velocity for tg in self.targets]),
                         np.stack([tg.position for tg in self.targets]) - leader], axis=1)

    def reference_rate(self) -> np.ndarray | None:
        """The targets' accelerations (B, 2), m/s^2; None in flocking."""
        return None if self.targets is None else np.stack([tg.acceleration for tg in self.targets])

    def advance(self, inputs: np.ndarray) -> None:
        s = self.scenario
        b, n, _ = self.poses.shape
        self.poses = unicycle_step(self.poses.reshape(b * n, 3), inputs.reshape(b * n, 2), s.dt).reshape(b, n, 3)
        if self.targets is not None:
            self.targets = [s.target.advance(tg, p, s.dt) for tg, p in zip(self.targets, self.poses)]


class _Noise:
    """Each run's sensing noise, drawn from the world's generator in the world's order and
    handed out tick by tick as (B, N, M) arrays of range, bearing and heading draws."""

    BLOCK = 256  # ticks drawn at once

    def __init__(self, world: _World, top: Topology):
        s = world.scenario
        self.std = (s.noise.range_std, s.noise.bearing_std, s.noise.heading_std)
        deg = top.degree
        self.per_tick = 3 * int(deg.sum())
        start = np.concatenate([[0], np.cumsum(3 * deg)[:-1]])
        slot = np.minimum(np.arange(top.nbr.shape[1])[None, :], np.maximum(deg[:, None] - 1, 0))
        # within a tick's draws: agent i's ranges, then its bearings, then its headings
        self.index = [start[:, None] + q * deg[:, None] + slot for q in range(3)]
        self.rngs = world.noise_rngs
        self.block = None
        self.first = 0

    def at(self, tick: int) -> list[np.ndarray]:
        if self.block is None or tick >= self.first + self.BLOCK:
            self.first = tick
            self.block = np.stack([rng.standard_normal(self.BLOCK * self.per_tick) for rng in self.rngs])
            self.block = self.block.reshape(len(self.rngs), self.BLOCK, self.per_tick)
        row = self.block[:, tick - self.first]
        return [std * row[:, idx] for std, idx in zip(self.std, self.index)]


def _sigma(kinds: np.ndarray, epsilon: np.ndarray, sx: np.ndarray, sy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The observer direction of :func:`agent.laws.create_observer_direction`, per run:
    ``kinds`` (B,) str, ``epsilon`` (B,); sx, sy (B, N)."""
    if (kinds == "sign").all():
        return np.sign(sx), np.sign(sy)
    norm = np.hypot(sx, sy)
    safe = np.where(norm > 0.0, norm, 1.0)
    unit = np.where(norm > 0.0, sx / safe, 0.0), np.where(norm > 0.0, sy / safe, 0.0)
    wide = np.maximum(norm, epsilon[:, None])
    boundary = sx / wide, sy / wide
    sign = np.sign(sx), np.sign(sy)
    k = kinds[:, None]
    return tuple(np.where(k == "sign", a, np.where(k == "unit", b, c)) for a, b, c in zip(sign, unit, boundary))


def _feedthrough(flocking: bool, k_t: float, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How estimates (or their rates) with components x, y (B, N, K) enter u: flocking v^;
    target v^_T + k_T e^_T."""
    if flocking:
        return x[..., 0], y[..., 0]
    return x[..., 0] + k_t * x[..., 1], y[..., 0] + k_t * y[..., 1]


def check_batch(scenarios: list[Scenario], memory_budget: int = MEMORY_BUDGET,
                schedules: list[Schedule] | None = None) -> None:
    """Raises BatchError (one line) when ``scenarios`` cannot run as one batch."""
    if not scenarios:
        raise BatchError("an empty batch")
    if scenarios[0].safety is not None:
        raise BatchError(f"{scenarios[0].source}: safety: the batched engine has no safety filter")
    key = batch_key(scenarios[0])
    for s in scenarios[1:]:
        if batch_key(s) != key:
            raise BatchError(f"{s.source}: a batch shares everything but seed, faults and observer kind")
    if schedules is not None:
        need = _history_bytes(scenarios[0], topology(scenarios[0]), schedules)
        if need > memory_budget:
            raise BatchError(f"{scenarios[0].source}: the held-message history needs {need / 2**20:.0f} MB, "
                             f"over the budget of {memory_budget / 2**20:.0f} MB")


def _history_bytes(s: Scenario, top: Topology, schedules: list[Schedule]) -> int:
    lag_s, lag_e, lag_c = (max(x) + 1 for x in zip(*(sc.lags() for sc in schedules)))
    b, (n, m), k = len(schedules), top.nbr.shape, s.n_estimates
    per_run = lag_s * n * (3 * m + 1 + 2 * k + 2) + lag_e * n * (2 * k + 2) + lag_c * n * 2
    return 8 * b * per_run


def batch_recorders(scenarios: list[Scenario], schedules: list[Schedule] | None = None, *,
                    clock: str = "reference-batched", memory_budget: int = MEMORY_BUDGET,
                    progress=None) -> list[tuple[Recorder, dict]]:
    """Run ``scenarios`` as one batch; per run its recorder and the ``extra`` metrics
    (clock, wall time per run, the fault ledger) that :func:`world.record.write_results` adds.

    ``schedules`` (one per scenario, from :func:`run_schedule`) may be worked out
    beforehand, e.g. in other processes. Raises BatchError (see :func:`check_batch`).
    """
    start = time.perf_counter()
    top = topology(scenarios[0])
    schedules = schedules or [run_schedule(x, top) for x in scenarios]
    check_batch(scenarios, memory_budget, schedules)
    recorded = _simulate(scenarios, schedules, top, progress)
    wall = (time.perf_counter() - start) / len(scenarios)
    out = []
    for b, (scenario, schedule) in enumerate(zip(scenarios, schedules)):
        recorder = Recorder(WorldModel(scenario), None)
        recorder.t[:] = np.arange(scenario.ticks) * scenario.dt
        for name, values in recorded.items():
            getattr(recorder, name)[:] = values[:, b]
        recorder.count = scenario.ticks
        extra = {"clock": clock, "wall_s": wall, "speedup_over_realtime": scenario.duration / wall,
                 "batch": len(scenarios)}
        if schedule.ledger is not None:
            extra["faults"] = schedule.ledger
        out.append((recorder, extra))
    return out


def run_batch(scenarios: list[Scenario], schedules: list[Schedule] | None = None, **options) -> list[tuple[dict, Recorder]]:
    """Per run (metrics, recorder) as :func:`tools.reference.run_reference` returns them
    (no run folder); ``options`` as for :func:`batch_recorders`."""
    return [(write_results(None, s, rec, extra), rec)
            for s, (rec, extra) in zip(scenarios, batch_recorders(scenarios, schedules, **options))]


def _simulate(scenarios: list[Scenario], schedules: list[Schedule], top: Topology, progress) -> dict:
    """The lockstep loop of the batch; the recorded arrays (T, B, ...) by Recorder attribute."""
    s = scenarios[0]
    g, dt, compass = s.gains, s.dt, s.compass
    nb, (n, m), k, ticks = len(scenarios), top.nbr.shape, s.n_estimates, s.ticks
    world = _World(scenarios)
    noise = _Noise(world, top) if s.noise.active else None
    kinds = np.array([x.observer for x in scenarios])
    epsilon = np.array([x.observer_epsilon for x in scenarios])
    alpha = np.asarray(g.alpha, dtype=float)
    nbr, mask = top.nbr, top.mask
    d_sq = top.d_sq[None]
    pinned = np.array([i + 1 in s.pinned for i in range(n)])
    leader = s.leader - 1 if s.law == "target" else None
    measured_leader = leader is not None and s.leader_estimates == "measured"
    flocking = s.law == "flocking"
    sched = {name: np.stack([getattr(x, name) for x in schedules], axis=1)
             for name in ("sense", "est", "observed", "frozen", "cmd")}  # (T, B, ...)
    lag_s, lag_e, lag_c = (max(x) + 1 for x in zip(*(sc.lags() for sc in schedules)))
    on_time = all(sc.ledger is None for sc in schedules)  # no run has a fault plan
    freezes = bool(sched["frozen"].any())
    runs = np.arange(nb)[:, None]
    agents = np.arange(n)[None, :]
    rel_ring = _Ring(lag_s, (nb, n, m, 3))  # body-frame x, y and relative heading
    head_ring = _Ring(lag_s, (nb, n))
    refs_ring = _Ring(lag_s, (nb, n, k, 2))
    rate_ring = _Ring(lag_s, (nb, n, 2))
    est_ring = _Ring(lag_e, (nb, n, k, 2))
    vel_ring = _Ring(lag_e, (nb, n, 2))
    cmd_ring = _Ring(lag_c, (nb, n, 2))

    rec = {"poses": np.zeros((ticks, nb, n, 3)), "inputs": np.zeros((ticks, nb, n, 2)),
           "heading_errors": np.zeros((ticks, nb, n)), "estimates": np.zeros((ticks, nb, n, k, 2)),
           "references": np.zeros((ticks, nb, k, 2))}
    if world.targets is not None:
        rec["target"] = np.zeros((ticks, nb, 2))

    est = np.broadcast_to(np.asarray(s.initial_estimates, dtype=float), (nb, n, k, 2)).copy()
    vel = np.zeros((nb, n, 2))
    prev_tt, prev_w, history = np.zeros((nb, n)), np.zeros((nb, n)), np.zeros((nb, n), dtype=bool)
    last_cmd = {"v": np.zeros((nb, n)), "w": np.zeros((nb, n)), "tt": np.zeros((nb, n)),
                "est": np.zeros((nb, n, k, 2)), "some": np.zeros((nb, n), dtype=bool)}
    mask_b = mask[None]

    for tick in range(ticks):
        # the world senses: measure() for every agent of every run
        poses = world.poses
        theta = poses[..., 2]
        c, sn = np.cos(theta), np.sin(theta)
        offsets = poses[:, nbr, :2] - poses[:, :, None, :2]
        bx, by = _to_body(offsets[..., 0], offsets[..., 1], c[..., None], sn[..., None])
        rel_heading = wrap_angles(theta[:, nbr] - theta[..., None])
        if noise is not None:
            n_range, n_bearing, n_heading = noise.at(tick)
            rng_range = np.hypot(bx, by) + n_range
            bearing = np.arctan2(by, bx) + n_bearing
            bx, by = rng_range * np.cos(bearing), rng_range * np.sin(bearing)
            rel_heading = wrap_angles(rel_heading + n_heading)
        refs_w = world.reference(tick)
        rx, ry = _to_body(refs_w[:, None, :, 0], refs_w[:, None, :, 1], c[..., None], sn[..., None])
        rel_ring.put(tick, np.stack([bx, by, rel_heading], axis=-1) * mask_b[..., None])
        head_ring.put(tick, theta)
        refs_ring.put(tick, np.stack([rx, ry], axis=-1))
        rate_w = world.reference_rate()
        if rate_w is not None:
            rate_ring.put(tick, np.stack(_to_body(rate_w[:, None, 0], rate_w[:, None, 1], c, sn), axis=-1))
        if tick == 0:
            if leader is not None:  # the leader starts from its measurements (initial_state)
                lx, ly = refs_ring.data[0][:, leader, :, 0], refs_ring.data[0][:, leader, :, 1]
                if compass:
                    lx, ly = _rotate(lx, ly, c[:, leader, None], sn[:, leader, None])
                measured = np.stack([lx, ly], axis=-1)
                if measured_leader:
                    est[:, leader] = measured
                else:
                    est[:, leader, 0] = measured[:, 0]
            est_ring.put(0, est)
            vel_ring.put(0, vel)

        # what each agent uses this tick
        at = sched["sense"][tick]
        observed = sched["observed"][tick]
        if on_time:  # no faults in the batch: this tick's sensing and the neighbours' newest estimates
            rel = rel_ring.data[tick % lag_s]
            hd, refs_b = theta, refs_ring.data[tick % lag_s]
            nbr_est = est[:, nbr] * mask_b[..., None, None]
            nbr_vel = vel[:, nbr] * mask_b[..., None]
        else:
            rel = rel_ring.take(at, runs, agents)  # (B, N, M, 3)
            hd = head_ring.take(at, runs, agents)
            refs_b = refs_ring.take(at, runs, agents)
            seq = sched["est"][tick]  # (B, N, M)
            have = seq >= 0
            held = np.where(have, seq, 0)
            nbr_est = np.where(have[..., None, None], est_ring.take(held, runs[:, :, None], nbr[None]), 0.0)
            nbr_vel = np.where(have[..., None], vel_ring.take(held, runs[:, :, None], nbr[None]), 0.0)

        # agent_step for every agent of every run
        ox, oy = est[..., 0], est[..., 1]  # (B, N, K)
        if compass:
            ch, sh = np.cos(hd), np.sin(hd)
            px, py = _rotate(rel[..., 0], rel[..., 1], ch[..., None], sh[..., None])
            px, py = -px, -py
            fx, fy = _rotate(refs_b[..., 0], refs_b[..., 1], ch[..., None], sh[..., None])
            nex, ney = nbr_est[..., 0], nbr_est[..., 1]
            nvx, nvy = nbr_vel[..., 0], nbr_vel[..., 1]
            heading = hd
        else:
            px, py = -rel[..., 0], -rel[..., 1]
            fx, fy = refs_b[..., 0], refs_b[..., 1]
            tc, ts = np.cos(rel[..., 2]), np.sin(rel[..., 2])
            nex, ney = _rotate(nbr_est[..., 0], nbr_est[..., 1], tc[..., None], ts[..., None])
            nvx, nvy = _rotate(nbr_vel[..., 0], nbr_vel[..., 1], tc, ts)
            heading = np.zeros((nb, n))
        z = np.where(mask_b, px * px + py * py - d_sq, 0.0)

        # the consensus sum of differences; numpy adds along the neighbour axis in order, as
        # the per-agent step does (left out: exact zeros)
        use = observed[..., None]
        sx = np.where(use, ox[:, :, None] - nex, 0.0).sum(axis=2)
        sy = np.where(use, oy[:, :, None] - ney, 0.0).sum(axis=2)
        sx = np.where(pinned[None, :, None], sx + (ox - fx), sx)
        sy = np.where(pinned[None, :, None], sy + (oy - fy), sy)
        rate_x, rate_y = np.empty_like(sx), np.empty_like(sy)
        for r in range(k):
            dx, dy = _sigma(kinds, epsilon, sx[..., r], sy[..., r])
            rate_x[..., r], rate_y[..., r] = -alpha[r] * dx, -alpha[r] * dy

        formation_x, formation_y = (z * px).sum(axis=-1), (z * py).sum(axis=-1)
        gx, gy = _feedthrough(flocking, g.k_t, ox, oy)
        ux, uy = -g.k_a * formation_x + gx, -g.k_a * formation_y + gy
        if leader is not None:
            ux[:, leader] = g.k_t * fx[:, leader, 1] + fx[:, leader, 0]
            uy[:, leader] = g.k_t * fy[:, leader, 1] + fy[:, leader, 0]

        zero_u = (ux == 0.0) & (uy == 0.0)
        tt = np.where(zero_u, 0.0, wrap_angles(heading - np.arctan2(uy, ux)))
        v = np.hypot(ux, uy) * np.cos(tt)
        if s.v_max is not None:
            v = np.clip(v, -s.v_max, s.v_max)
        vx, vy = v * np.cos(heading), v * np.sin(heading)
        if leader is not None:
            rate_b = rate_ring.take(at[:, leader], np.arange(nb), leader)  # (B, 2)
            ax, ay = rate_b[:, 0], rate_b[:, 1]
            if compass:
                ax, ay = _rotate(ax, ay, ch[:, leader], sh[:, leader])
            lead_rates = ((ax, ay), (fx[:, leader, 0] - vx[:, leader], fy[:, leader, 0] - vy[:, leader]))

        if s.theta_d_rate == "paper":
            qx, qy = vx[..., None] - nvx, vy[..., None] - nvy
            along = 2.0 * (px * qx + py * qy)
            ax_sum, ay_sum = (z * qx + along * px).sum(axis=-1), (z * qy + along * py).sum(axis=-1)
            hx, hy = _feedthrough(flocking, g.k_t, rate_x, rate_y)
            dux, duy = -g.k_a * ax_sum + hx, -g.k_a * ay_sum + hy
            if leader is not None:
                (a0x, a0y), (a1x, a1y) = lead_rates
                dux[:, leader], duy[:, leader] = a0x + g.k_t * a1x, a0y + g.k_t * a1y
            norm_sq = ux * ux + uy * uy
            theta_d_rate = np.where(norm_sq == 0.0, 0.0, (ux * duy - uy * dux) / np.where(norm_sq == 0.0, 1.0, norm_sq))
        else:
            backward = prev_w - wrap_angles(tt - prev_tt) / dt
            theta_d_rate = np.where(history, backward, 0.0)

        w = -g.c * tt + theta_d_rate
        if s.w_max is not None:
            w = np.clip(w, -s.w_max, s.w_max)
        nx, ny = ox + dt * rate_x, oy + dt * rate_y
        if measured_leader:
            (a0x, a0y), (a1x, a1y) = lead_rates
            nx[:, leader] = fx[:, leader] + dt * np.stack([a0x, a1x], axis=-1)
            ny[:, leader] = fy[:, leader] + dt * np.stack([a0y, a1y], axis=-1)
        if not compass:
            # carry frame-attached vectors into the next tick's body frame: Rot(-w dt)
            cw, sw = np.cos(w * dt), np.sin(w * dt)
            nx, ny = cw[..., None] * nx + sw[..., None] * ny, cw[..., None] * ny - sw[..., None] * nx
            vx, vy = cw * vx + sw * vy, cw * vy - sw * vx

        if freezes:
            # frozen agents keep their state and send their last command again (still if none)
            live = ~sched["frozen"][tick]
            cmd_v = np.where(live, v, np.where(last_cmd["some"], last_cmd["v"], 0.0))
            cmd_w = np.where(live, w, np.where(last_cmd["some"], last_cmd["w"], 0.0))
            cmd_tt = np.where(live, tt, np.where(last_cmd["some"], last_cmd["tt"], 0.0))
            cmd_est = np.where((live | ~last_cmd["some"])[..., None, None], est, last_cmd["est"])
            for key, value in (("v", v), ("w", w), ("tt", tt)):
                last_cmd[key] = np.where(live, value, last_cmd[key])
            last_cmd["est"] = np.where(live[..., None, None], est, last_cmd["est"])
            last_cmd["some"] = last_cmd["some"] | live
            next_est = np.where(live[..., None, None], np.stack([nx, ny], axis=-1), est)
            next_vel = np.where(live[..., None], np.stack([vx, vy], axis=-1), vel)
            prev_tt, prev_w = np.where(live, tt, prev_tt), np.where(live, w, prev_w)
            history = history | live
        else:
            cmd_v, cmd_w, cmd_tt, cmd_est = v, w, tt, est
            next_est, next_vel = np.stack([nx, ny], axis=-1), np.stack([vx, vy], axis=-1)
            prev_tt, prev_w, history = tt, w, np.ones((nb, n), dtype=bool)

        if on_time:  # the world applies this tick's commands
            inputs = clamp_inputs(np.stack([cmd_v, cmd_w], axis=-1).reshape(nb * n, 2), s.v_max, s.w_max).reshape(nb, n, 2)
        else:
            est_ring.put(tick + 1, next_est)
            vel_ring.put(tick + 1, next_vel)
            cmd_ring.put(tick, np.stack([cmd_v, cmd_w], axis=-1))
            # the world applies each agent's newest delivered command, (0, 0) before the first
            seq_c = sched["cmd"][tick]
            applied = cmd_ring.take(np.where(seq_c >= 0, seq_c, 0), runs, agents)
            applied = np.where((seq_c >= 0)[..., None], applied, 0.0)
            inputs = clamp_inputs(applied.reshape(nb * n, 2), s.v_max, s.w_max).reshape(nb, n, 2)

        rec["poses"][tick] = poses
        rec["inputs"][tick] = inputs
        rec["heading_errors"][tick] = cmd_tt
        if compass:
            rec["estimates"][tick] = cmd_est
        else:
            cc, ss = c[..., None], sn[..., None]
            rec["estimates"][tick] = np.stack(_rotate(cmd_est[..., 0], cmd_est[..., 1], cc, ss), axis=-1)
        rec["references"][tick] = refs_w
        if world.targets is not None:
            rec["target"][tick] = np.stack([tg.position for tg in world.targets])
        est, vel = next_est, next_vel
        world.advance(inputs)
        if progress is not None and tick % 100 == 0:
            progress(tick, ticks)
    return rec
