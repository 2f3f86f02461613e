"""One control tick of one agent, as a pure function of its config, state and inputs.

Frames. The agent computes in its *working frame*: the common compass frame when the
scenario gives it a compass, otherwise its own body frame at the current tick. Observer
states are kept in the working frame; without a compass they are carried into the next
tick's body frame by the agent's own rotation w * dt (exact: the world holds w over the
tick). Vectors received from neighbour j are in j's working frame and are turned into ours
by the measured relative heading theta_j - theta_i (no compass) or not at all (compass).

The target leader (Theorem 2) has no formation term: u_n = k_T e_T + v_T from its own
measurements. What it sends as its estimates [v^_Tn, e^_Tn] is ``cfg.leader_estimates``:
``observer`` runs the pinned observer as printed (b_n = 1, v^_Tn(0) = v_T(0));
``measured`` sends the measured [v_T, e_T] themselves, predicted one tick ahead by forward
Euler with [a_T, v_T - p_n']. The proof of Theorem 2 uses v^_Tn(t) = v_T(t) for all t and
e^_Tn -> e_T; ``measured`` makes both hold at every tick, up to the O(dt^2) of the
prediction. With ``observer`` at a finite dt the neighbours' one-step sgn moves outvote
the leader's single pinning term (four neighbours against b_n = 1) and the network locks
into a limit cycle offset from the truth: on paper-target the estimate errors stay near
14 alpha1 dt and 10 alpha2 dt and the edges about 1.8 cm off, against 3.5 alpha1 dt,
1.4-2.8 alpha2 dt and 1 mm with ``measured``. The followers' observers are the same in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from zflock.agent import laws
from zflock.agent.config import AgentConfig
from zflock.agent.messages import Array, Command, Estimate, Sensing, as_list
from zflock.agent.safety import create_safety_filter


@dataclass(frozen=True)
class AgentState:
    """What an agent carries from one tick to the next.

    Attributes
    ----------
    estimates : (K, 2)
        Observer states for the current tick, working frame (a list of row tuples).
    velocity : (2,)
        Own velocity of the previous tick in the current working frame, m/s (a tuple).
    prev_theta_tilde, prev_w : float
        Last tick's heading error (rad) and applied turn rate (rad/s); used by the
        backward-difference theta_d rate. ``has_history`` is False before the first tick.
    """

    estimates: list[tuple[float, float]]
    velocity: tuple[float, float]
    prev_theta_tilde: float = 0.0
    prev_w: float = 0.0
    has_history: bool = False


@dataclass(frozen=True)
class StepResult:
    state: AgentState
    command: Command
    estimate: Estimate
    """The message for the neighbours, for the next tick."""


def initial_state(cfg: AgentConfig, first: Sensing) -> AgentState:
    """State at tick 0.

    A target leader starts its v_T estimate at v_T(0) (Theorem 2), and with
    ``leader_estimates = "measured"`` its e_T estimate at e_T(0) too.
    """
    estimates = [(float(x), float(y)) for x, y in cfg.initial_estimates]
    if cfg.is_target_leader:
        measured = _working_vectors(cfg, first, first.references)
        if cfg.leader_estimates == "measured":
            estimates = measured
        else:
            estimates[0] = measured[0]
    return AgentState(estimates=estimates, velocity=(0.0, 0.0))


def rejoined_state(cfg: AgentConfig, sensing: Sensing, neighbour_estimates: Array, heard: list[bool]) -> AgentState:
    """State of an agent that joins a run already going (a replacement process).

    Its observer starts at the mean of its neighbours' estimates, each turned from its
    sender's working frame into this agent's (as in :func:`agent_step`). Every estimated
    quantity is one vector shared by the whole network (v0; v_T and e_T = p_T - p_n, the
    leader's), so rotating is all it takes: no estimate is relative to its estimator's
    position. A target leader measures its references and starts as at tick 0.

    Parameters
    ----------
    sensing : Sensing
        The measurement the agent starts from.
    neighbour_estimates : (m, K, 2)
        The neighbours' newest estimates, senders' frames.
    heard : (m,) bool
        Neighbours whose row holds an estimate (the others' rows are ignored); with none
        heard the agent starts from its configured initial estimates.
    """
    if cfg.is_target_leader or not any(heard):
        return initial_state(cfg, sensing)
    rows = [r for r, h in zip(_from_neighbours(cfg, sensing, as_list(neighbour_estimates)), heard) if h]
    # the mean as numpy's: the sum in order, then one division
    mine = []
    for k in range(cfg.n_estimates):
        sx = sy = 0.0
        for r in rows:
            sx += r[k][0]
            sy += r[k][1]
        mine.append((sx / len(rows), sy / len(rows)))
    return AgentState(estimates=mine, velocity=(0.0, 0.0))


def outgoing_estimate(cfg: AgentConfig, state: AgentState, tick: int) -> Estimate:
    """The estimate message of ``state`` for ``tick`` (used for the initial round)."""
    return Estimate(sender=cfg.agent_id, tick=tick, estimates=state.estimates, velocity=state.velocity)


def _rotated(c: float, s: float, rows) -> list[tuple[float, float]]:
    """Vectors (k, 2) turned by the angle whose cos and sin are ``c``, ``s``: Rot r."""
    return [(c * x - s * y, s * x + c * y) for x, y in rows]


def _turns(sensing: Sensing) -> list[tuple[float, float]]:
    """cos and sin of theta_j - theta_i for each neighbour: what turns j's frame into ours."""
    return [(math.cos(a), math.sin(a)) for a in as_list(sensing.rel_headings)]


def _working_vectors(cfg: AgentConfig, sensing: Sensing, body_vectors: Array) -> list[tuple[float, float]]:
    """Body-frame vectors (k, 2) expressed in the working frame: Rot(compass) r."""
    rows = [(x, y) for x, y in as_list(body_vectors)]
    if not cfg.compass:
        return rows
    return _rotated(math.cos(sensing.compass), math.sin(sensing.compass), rows)


def _from_neighbours(cfg: AgentConfig, sensing: Sensing, vectors: list) -> list[list[tuple[float, float]]]:
    """Neighbour vectors (m, K, 2) in their senders' frames -> our working frame."""
    if cfg.compass:
        return [[(x, y) for x, y in rows] for rows in vectors]
    return [_rotated(c, s, rows) for (c, s), rows in zip(_turns(sensing), vectors)]


def agent_step(
    cfg: AgentConfig,
    state: AgentState,
    sensing: Sensing,
    neighbour_estimates: Array,
    neighbour_velocities: Array,
    observed: list[bool] | None = None,
    present: list[bool] | None = None,
) -> StepResult:
    """Compute one tick: ``create_agent_step(cfg)(state, sensing, ...)``.

    Parameters
    ----------
    cfg : AgentConfig
    state : AgentState
        State for ``sensing.tick``.
    sensing : Sensing
        This tick's measurements.
    neighbour_estimates : (m, K, 2)
        Neighbours' observer states for this tick, each in its sender's frame.
    neighbour_velocities : (m, 2)
        Neighbours' velocities of the previous tick, each in its sender's frame, m/s.
    observed : (m,) bool, optional
        Neighbours whose estimates enter the observer sum (default: all); the others'
        rows of ``neighbour_estimates`` are ignored (nothing fresh was delivered).
    present : (m,) bool, optional
        Neighbours kept in the formation sums (default: all); the others (crashed or frozen
        robots, held still by the world) are left out of the formation term and its rate.

    Returns
    -------
    StepResult
        New state for the next tick, the command of this tick, and the message to the
        neighbours for the next tick.
    """
    return create_agent_step(cfg)(state, sensing, neighbour_estimates, neighbour_velocities, observed, present)


def create_agent_step(cfg: AgentConfig) -> Callable[..., StepResult]:
    """The control step of agent ``cfg``, with everything that depends on ``cfg`` alone
    worked out once; called as ``step(state, sensing, neighbour_estimates,
    neighbour_velocities, observed=None, present=None)`` with the arguments of :func:`agent_step`.

    It computes what composing the laws of :mod:`zflock.agent.laws` computes, on Python floats:
    an agent has a handful of neighbours, and a numpy call on a 2-vector costs more than
    the arithmetic it does (tested against the laws in ``tests/test_step.py``).
    """
    g = cfg.gains
    me, dt, compass = cfg.agent_id, cfg.dt, cfg.compass
    k_a, k_t, c_gain = g.k_a, g.k_t, g.c
    d_sq = [d * d for d in cfg.distances]
    neg_alpha = [-a for a in g.alpha]
    sigma = laws.create_observer_direction(cfg.observer, cfg.observer_epsilon)
    leader = cfg.is_target_leader
    observes = not (leader and cfg.leader_estimates == "measured")
    flocking = cfg.law == "flocking"
    paper_rate = cfg.theta_d_rate == "paper"
    v_max, w_max = cfg.v_max, cfg.w_max
    safe = None if cfg.safety is None else create_safety_filter(cfg.safety, v_max, w_max)
    wrap, atan2, hypot, cos, sin = laws.wrap_angle, math.atan2, math.hypot, math.cos, math.sin

    def step(
        state: AgentState,
        sensing: Sensing,
        neighbour_estimates: Array,
        neighbour_velocities: Array,
        observed: list[bool] | None = None,
        present: list[bool] | None = None,
    ) -> StepResult:
        est = state.estimates
        own = as_list(est)  # K rows (x, y), working frame
        nbr_est, nbr_vel = as_list(neighbour_estimates), as_list(neighbour_velocities)
        refs = None if sensing.references is None else as_list(sensing.references)
        if compass:
            heading = sensing.compass
            # the world's cos and sin (math's, world.sensing.to_body): the round trip body ->
            # compass frame of a reference then cancels exactly where it should (the sign
            # observer sees zeros)
            ch, sh = cos(heading), sin(heading)
            # body-frame vectors turned into the compass frame: Rot(heading) r
            p_ij = [(-(ch * x - sh * y), -(sh * x + ch * y)) for x, y in as_list(sensing.rel_positions)]
            if refs is not None:
                refs = _rotated(ch, sh, refs)
        else:
            heading = 0.0
            p_ij = [(-x, -y) for x, y in as_list(sensing.rel_positions)]
            # neighbour j's vectors turned from its frame into ours by theta_j - theta_i
            turns = _turns(sensing)
            nbr_est = [_rotated(c, s, rows) for (c, s), rows in zip(turns, nbr_est)]
            nbr_vel = [(c * x - s * y, s * x + c * y) for (c, s), (x, y) in zip(turns, nbr_vel)]
        z = [px * px + py * py - dd for (px, py), dd in zip(p_ij, d_sq)]
        if present is not None:
            keep = present
            p_ij = [p for p, k in zip(p_ij, keep) if k]
            z = [e for e, k in zip(z, keep) if k]
            nbr_vel = [v for v, k in zip(nbr_vel, keep) if k]
        if observed is not None:
            nbr_est = [rows for rows, k in zip(nbr_est, observed) if k]

        if observes:
            # the consensus sum and the observer direction of every estimated signal; a sum
            # of differences is exactly zero when the estimates agree (count * own - sum is
            # off by a few ulps, which sigma would turn into a full step)
            # (loops, not sum() of generators: the same additions in the same order, cheaper)
            est_rate = []
            for r, (ox, oy) in enumerate(own):
                sx = sy = 0.0
                for rows in nbr_est:
                    nx, ny = rows[r]
                    sx += ox - nx
                    sy += oy - ny
                if refs is not None:
                    sx, sy = sx + (ox - refs[r][0]), sy + (oy - refs[r][1])
                dx, dy = sigma(sx, sy)
                est_rate.append((neg_alpha[r] * dx, neg_alpha[r] * dy))

        if leader:
            (vtx, vty), (etx, ety) = refs
            ux, uy = k_t * etx + vtx, k_t * ety + vty
        else:
            fx, fy = own[0] if flocking else (own[0][0] + k_t * own[1][0], own[0][1] + k_t * own[1][1])
            sx = sy = 0.0
            for e, (px, py) in zip(z, p_ij):
                sx += e * px
                sy += e * py
            ux, uy = -k_a * sx + fx, -k_a * sy + fy

        theta_tilde = 0.0 if ux == 0.0 and uy == 0.0 else wrap(heading - atan2(uy, ux))
        v = hypot(ux, uy) * cos(theta_tilde)
        if v_max is not None:
            v = min(max(v, -v_max), v_max)
        vx, vy = v * cos(heading), v * sin(heading)
        if leader:
            # d/dt [v_T, e_T] = [a_T, v_T - p_n']
            ax, ay = as_list(sensing.reference_rate)
            if compass:
                ax, ay = ch * ax - sh * ay, sh * ax + ch * ay
            ref_rates = [(ax, ay), (vtx - vx, vty - vy)]

        if paper_rate:
            if leader:
                dx, dy = ref_rates[0][0] + k_t * ref_rates[1][0], ref_rates[0][1] + k_t * ref_rates[1][1]
            else:
                # d/dt of the formation term: -k_a sum_j (z_ij I + 2 p_ij p_ij^T)(p_i' - p_j')
                sx = sy = 0.0
                for e, (px, py), (nx, ny) in zip(z, p_ij, nbr_vel):
                    rx, ry = vx - nx, vy - ny
                    along = 2.0 * (px * rx + py * ry)
                    sx += e * rx + along * px
                    sy += e * ry + along * py
                (gx, gy) = est_rate[0] if flocking else (est_rate[0][0] + k_t * est_rate[1][0],
                                                         est_rate[0][1] + k_t * est_rate[1][1])
                dx, dy = -k_a * sx + gx, -k_a * sy + gy
            norm_sq = ux * ux + uy * uy
            theta_d_rate = 0.0 if norm_sq == 0.0 else (ux * dy - uy * dx) / norm_sq
        elif state.has_history:
            theta_d_rate = laws.theta_d_rate_backward(theta_tilde, state.prev_theta_tilde, state.prev_w, dt)
        else:
            theta_d_rate = 0.0

        w = -c_gain * theta_tilde + theta_d_rate
        if w_max is not None:
            w = min(max(w, -w_max), w_max)
        nominal = None
        if safe is not None:
            # the barrier filter, before anything uses the applied (v, w): docs/safety.md
            nominal = (v, w)
            filtered = safe(v, w, sensing.proximity, sensing.walls)
            v, w = filtered.v, filtered.w
            vx, vy = v * cos(heading), v * sin(heading)
            if leader:
                ref_rates[1] = (vtx - vx, vty - vy)
        if observes:
            next_est = [(ox + dt * rx, oy + dt * ry) for (ox, oy), (rx, ry) in zip(own, est_rate)]
        else:
            next_est = [(x + dt * rx, y + dt * ry) for (x, y), (rx, ry) in zip(refs, ref_rates)]
        if not compass:
            # Carry frame-attached vectors into the next tick's body frame: Rot(-w dt).
            c, s = cos(w * dt), sin(w * dt)
            next_est = [(c * x + s * y, c * y - s * x) for x, y in next_est]
            vx, vy = c * vx + s * vy, c * vy - s * vx

        own_velocity = (vx, vy)
        new_state = AgentState(next_est, own_velocity, theta_tilde, w, True)
        tick = sensing.tick
        command = Command(me, tick, v, w, theta_tilde, (ux, uy), est, nominal)
        return StepResult(new_state, command, Estimate(me, tick + 1, next_est, own_velocity))

    return step
