"""The barrier-certificate safety filter: a minimum change of (v, w) that keeps robots apart.

Each agent filters its own command from its own body-frame measurements only (derivation
and the O(dt) margin of the discrete-time implementation in docs/safety.md):

* the point ahead p~ = p + l [cos theta, sin theta] moves with p~' = Rot(theta) [v, l w],
  so in the body frame its velocity is x = [v, l w] (the near-identity map, inverted by
  v = x_0, w = x_1 / l);
* for every robot j in sensing range, with q = p~_i - p~_j (body frame, from the measured
  p_j - p_i and theta_j - theta_i) and h_ij = ||q||^2 - D_b^2, agent i takes half of the
  barrier condition h_ij' >= -gamma h_ij:  -2 q^T x <= gamma h_ij / 2;
* for every arena wall in range, with inward normal n and signed distance d of the robot's
  centre (body frame), h_w = d + l n_x - D_b / 2 and  -n^T x <= gamma h_w;
* the actuator limits |v| <= v_max, |l w| <= l w_max;

and x is the point of that polygon nearest to the law's [v, l w] (:func:`nearest_feasible`,
exact). D_b = D_s + 2 l keeps the robots' centres D_s apart: ||p_i - p_j|| >= ||q|| - 2 l.
When the polygon is empty (robots already inside each other's barrier with no way out
inside the limits) the filter stops the robot: v = w = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from zflock.agent.messages import Array, as_list

FREE, FILTERED, STOPPED = 0, 1, 2  # what the filter did to a command


@dataclass(frozen=True)
class Barrier:
    """An agent's safety filter parameters.

    Attributes
    ----------
    distance : D_s, the distance the robots' centres must keep (two robot radii), m.
    projection : l, how far ahead of the centre the filtered point is, m.
    gain : gamma, the barrier gain, 1/s (gamma dt < 1).
    """

    distance: float
    projection: float
    gain: float

    @property
    def point_distance(self) -> float:
        """D_b = D_s + 2 l, the distance the points ahead keep, m."""
        return self.distance + 2.0 * self.projection


@dataclass(frozen=True)
class Filtered:
    """A filtered command.

    Attributes
    ----------
    v, w : m/s, rad/s.
    status : ``FREE`` (unchanged), ``FILTERED`` (moved to the feasible polygon) or
        ``STOPPED`` (no feasible command: the documented fallback v = w = 0).
    """

    v: float
    w: float
    status: int


def barrier_rows(
    barrier: Barrier, proximity: Array, walls: Array | None
) -> tuple[list[tuple[float, float]], list[float]]:
    """The barrier constraints A x <= b on the point velocity x = [v, l w], body frame.

    On Python floats: a robot has a handful of others in range, and numpy calls on such
    sizes cost more than the arithmetic (the filter runs every control period, on a Pi too).

    Parameters
    ----------
    proximity : (P, 3)
        Every robot in sensing range: [x m, y m, theta_j - theta_i rad], body frame.
    walls : (W, 3) or None
        Every arena wall in range: [n_x, n_y, d], the inward unit normal (body frame) and
        the signed distance of the robot's centre to the wall, m (positive inside).

    Returns
    -------
    a : P + W rows (a_x, a_y)
        m (robot rows) or 1 (wall rows).
    b : P + W floats
        m^2/s (robot rows) or m/s (wall rows).
    """
    l, gamma, d_b = barrier.projection, barrier.gain, barrier.point_distance
    d_b_sq, cos, sin = d_b * d_b, math.cos, math.sin
    a, b = [], []
    for x, y, phi in as_list(proximity):
        # q = p~_i - p~_j = l e1 - (p_j - p_i) - l [cos phi, sin phi]
        qx, qy = l - x - l * cos(phi), -y - l * sin(phi)
        a.append((-2.0 * qx, -2.0 * qy))
        b.append(0.5 * gamma * (qx * qx + qy * qy - d_b_sq))
    if walls is not None:
        for nx, ny, d in as_list(walls):
            a.append((-nx, -ny))
            b.append(gamma * (d + l * nx - 0.5 * d_b))
    return a, b


def nearest_feasible(
    target: tuple[float, float], a: list[tuple[float, float]], b: list[float], tol: float = 1e-12
) -> tuple[float, float] | None:
    """argmin ||x - target||^2 subject to a x <= b, exactly; None when infeasible.

    The minimiser of a projection onto a polygon is ``target`` itself, the projection of
    ``target`` onto one constraint line, or a vertex where two lines cross (the KKT point
    has an active set of rank 0, 1 or 2), so the feasible candidate nearest to ``target``
    among those is the solution. On Python floats, as :func:`barrier_rows`.

    Parameters
    ----------
    target : (2,)
    a : (m, 2)
    b : (m,)
    tol : float
        Feasibility slack, relative to each row's scale ||a_k|| (1 + ||x||) + |b_k|.
    """
    rows = []  # (a_x, a_y, b, ||a||^2, ||a||) of the rows that constrain anything
    for (ax, ay), bk in zip(a, b):
        norm_sq = ax * ax + ay * ay
        if norm_sq == 0.0:
            if bk < 0.0:
                return None  # 0 <= b_k < 0: no x satisfies the row
            continue
        rows.append((ax, ay, bk, norm_sq, math.sqrt(norm_sq)))

    def feasible(x: float, y: float) -> bool:
        big = 1.0 + max(abs(x), abs(y))
        return all(x * ax + y * ay - bk <= tol * (scale * big + abs(bk)) for ax, ay, bk, _, scale in rows)

    tx, ty = target
    if feasible(tx, ty):
        return tx, ty
    candidates = []
    for ax, ay, bk, norm_sq, _ in rows:
        step = (tx * ax + ty * ay - bk) / norm_sq
        candidates.append((tx - step * ax, ty - step * ay))
    for i, (aix, aiy, bi, _, si) in enumerate(rows):
        for ajx, ajy, bj, _, sj in rows[i + 1:]:
            det = aix * ajy - aiy * ajx
            if abs(det) > 1e-12 * si * sj:
                # Cramer's rule for a_i x = b_i, a_j x = b_j
                candidates.append(((bi * ajy - bj * aiy) / det, (aix * bj - ajx * bi) / det))
    best, best_sq = None, math.inf
    for x, y in candidates:
        if feasible(x, y):
            dx, dy = x - tx, y - ty
            if dx * dx + dy * dy < best_sq:  # strict: the first of equally near ones
                best, best_sq = (x, y), dx * dx + dy * dy
    return best


def create_safety_filter(
    barrier: Barrier, v_max: float | None, w_max: float | None
) -> Callable[[float, float, Array | None, Array | None], Filtered]:
    """The safety filter of one agent, called as ``filter(v, w, proximity, walls)``.

    ``v`` (m/s) and ``w`` (rad/s) are the law's command after its own actuator limits;
    ``proximity`` and ``walls`` are the agent's measurements (see :func:`barrier_rows`);
    a measurement without proximity stops the robot.
    """
    l = barrier.projection
    box_a, box_b = [], []
    if v_max is not None:
        box_a += [(1.0, 0.0), (-1.0, 0.0)]
        box_b += [v_max, v_max]
    if w_max is not None:
        box_a += [(0.0, 1.0), (0.0, -1.0)]
        box_b += [l * w_max, l * w_max]

    def safety_filter(v: float, w: float, proximity: Array | None, walls: Array | None) -> Filtered:
        if proximity is None:
            return Filtered(0.0, 0.0, STOPPED)  # a measurement without proximity: not safe to move
        if len(proximity) == 0 and (walls is None or len(walls) == 0):
            return Filtered(v, w, FREE)  # nothing in range
        a, b = barrier_rows(barrier, proximity, walls)
        lw = l * w
        if all(ax * v + ay * lw <= bk for (ax, ay), bk in zip(a, b)):
            return Filtered(v, w, FREE)  # the common case (the law's command is inside its own limits)
        x = nearest_feasible((v, lw), a + box_a, b + box_b)
        if x is None:
            return Filtered(0.0, 0.0, STOPPED)
        if x == (v, lw):
            return Filtered(v, w, FREE)  # (v, w) themselves: x_1 / l need not round back to w
        return Filtered(x[0], x[1] / l, FILTERED)

    return safety_filter
