"""The messages of a run as plain dataclasses: what each process computes and receives.

The pure control step, the bodies and the world's model work with these; they import
neither the codec (msgpack) nor the transport (zenoh). :mod:`zflock.agent.wire` turns them
into bytes and back.

Vectors and matrices are *array fields*: numpy arrays where the world computed them, and
lists (rows as tuples) where an agent did or where :mod:`zflock.agent.wire` decoded them.
An agent process holds no numpy, which would be most of a standalone agent's memory
(docs/benchmark-notes.md, "Memory"); :func:`as_list` reads either form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

Array = Sequence[Any]  # a numpy array, or a list of floats or of rows of floats


def as_list(values: Array) -> list:
    """An array field as Python floats: a numpy array's ``tolist()``, a list as it is (a
    tuple as a list). Rows stay rows."""
    return values if type(values) is list else (list(values) if type(values) is tuple else values.tolist())


@dataclass(frozen=True)
class Sensing:
    """What the world measures for one agent at one tick, in the agent's body frame.

    Attributes
    ----------
    rel_positions : (m, 2)
        p_j - p_i for each neighbour j (in the agent's neighbour order), body frame, m.
    rel_headings : (m,)
        theta_j - theta_i wrapped to (-pi, pi], rad.
    compass : float or None
        The agent's own heading theta_i, rad, when the scenario gives it a compass.
    references : (K, 2) or None
        The signals the agent is pinned to, body frame: flocking ``[v0]`` (m/s); target
        leader ``[v_T, e_T]`` (m/s, m). None for agents without that right.
    reference_rate : (2,) or None
        Target leader only: the target's acceleration, body frame, m/s^2.
    proximity : (P, 3) or None
        With a safety filter: every robot within the sensing radius, neighbour or not,
        [x m, y m, theta_j - theta_i rad], body frame, in robot order.
    walls : (W, 3) or None
        With a safety filter and an arena: every wall within the sensing radius, [n_x, n_y,
        d], its inward unit normal in the body frame and the robot's signed distance to it, m.
    """

    tick: int
    t: float
    rel_positions: Array
    rel_headings: Array
    compass: float | None = None
    references: Array | None = None
    reference_rate: Array | None = None
    proximity: Array | None = None
    walls: Array | None = None


@dataclass(frozen=True)
class Estimate:
    """What agent ``sender`` tells its neighbours for tick ``tick``.

    Vectors are in the sender's working frame at ``tick`` (its body frame then, or the
    common compass frame).

    Attributes
    ----------
    estimates : (K, 2)
        Observer states x^_j(tick).
    velocity : (2,)
        The sender's own velocity p_j' of tick - 1, m/s (zero at tick 0).
    """

    sender: int
    tick: int
    estimates: Array
    velocity: Array


@dataclass(frozen=True)
class Command:
    """Agent -> world for one tick: the inputs, plus what the recorder logs.

    Attributes
    ----------
    v, w : float
        m/s, rad/s (after the agent's own actuator limits).
    theta_tilde : float
        rad.
    u : (2,)
        Desired velocity, agent's working frame, m/s.
    estimates : (K, 2)
        Observer states of this tick, agent's working frame.
    nominal : (2,) or None
        With a safety filter: the law's [v, w] before it (m/s, rad/s).
    """

    sender: int
    tick: int
    v: float
    w: float
    theta_tilde: float
    u: Array
    estimates: Array
    nominal: Array | None = None


@dataclass(frozen=True)
class Timing:
    """A batch of consecutive realtime control steps of agent ``sender``, for the record.

    Attributes
    ----------
    steps : (S,) ints
        The agent's own loop counts (0, 1, ...).
    period_s : (S,)
        Wall time since the previous step started, s (0 for step 0).
    late_s : (S,)
        How far after its deadline each step started, s.
    compute_s : (S,)
        Wall time of each step's control computation, s.
    sensing_tick : (S,) ints
        World tick of the measurement used (-1: the step halted instead).
    neighbour_age_ticks : (S, m) ints
        Per neighbour (agent's order): world ticks between the measurement the neighbour's
        message was computed from and the one the step used (negative: the neighbour's is
        newer). Rows of halted steps are zero.
    """

    sender: int
    steps: Array
    period_s: Array
    late_s: Array
    compute_s: Array
    sensing_tick: Array
    neighbour_age_ticks: Array


@dataclass(frozen=True)
class PoseFrame:
    """One frame of the pose feed: what a motion-capture or camera bridge publishes.

    Attributes
    ----------
    seq : int
        Frame counter of the feed, increasing.
    t : float
        Feed time stamp, s (the feed's own clock; receivers use arrival time for ages).
    ids : (N,) ints
        Robot (agent) ids of the rows of ``poses``; a frame may hold any subset.
    poses : (N, 3)
        [x m, y m, theta rad] in the tracker's world frame.
    """

    seq: int
    t: float
    ids: tuple[int, ...]
    poses: Array
