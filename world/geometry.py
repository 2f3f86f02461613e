"""Plane geometry for target interception: convex hulls and how deep a point is inside one."""

from __future__ import annotations

import math

import numpy as np


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``points``, counter-clockwise (Andrew's monotone chain).

    Parameters
    ----------
    points : (m, 2)

    Returns
    -------
    (h, 2)
        Hull vertices without repetition; collinear points on an edge are dropped, so
        h < 3 means the points are collinear (or fewer than three distinct ones).
    """
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        return np.array(pts, dtype=float).reshape(-1, 2)

    def half(seq):
        chain: list[tuple[float, float]] = []
        for p in seq:
            while len(chain) >= 2 and _cross(chain[-2], chain[-1], p) <= 0.0:
                chain.pop()
            chain.append(p)
        return chain

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1], dtype=float)


def _cross(o, a, b) -> float:
    """z of (a - o) x (b - o): > 0 when o -> a -> b turns left."""
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def hull_depth(point: np.ndarray, points: np.ndarray) -> float:
    """How far ``point`` is inside conv(``points``), m.

    Positive: strictly inside, and the value is the distance to the hull's boundary. Zero
    or negative: on the boundary or outside (the value is then only a signed indicator,
    not the distance). ``-inf`` when the hull has no interior (collinear points).

    Parameters
    ----------
    point : (2,)
    points : (m, 2)
    """
    hull = convex_hull(points)
    if hull.shape[0] < 3:
        return -math.inf
    a, b = hull, np.roll(hull, -1, axis=0)
    edge = b - a
    # signed distance of the point to each edge's line, positive on the inner (left) side
    cross = edge[:, 0] * (point[1] - a[:, 1]) - edge[:, 1] * (point[0] - a[:, 0])
    return float(np.min(cross / np.hypot(edge[:, 0], edge[:, 1])))


def strictly_inside(points: np.ndarray, sets: np.ndarray) -> np.ndarray:
    """Whether each point is strictly inside the convex hull of its own set, vectorised.

    A point p is strictly inside conv(S) iff no line through p has all of S on one side,
    i.e. iff the directions from p to the points of S leave no angular gap of pi or more.
    Points of S on top of p are ignored (p = s is interior iff s is not a vertex, and then
    dropping s does not change the hull).

    Parameters
    ----------
    points : (T, 2)
    sets : (T, m, 2)

    Returns
    -------
    (T,) bool
    """
    d = sets - points[:, None, :]
    angles = np.arctan2(d[..., 1], d[..., 0])
    same = (d[..., 0] == 0.0) & (d[..., 1] == 0.0)
    # give a coincident point the angle of another one: it then opens no gap
    other = angles[np.arange(angles.shape[0]), np.argmax(~same, axis=1)]
    angles = np.sort(np.where(same, other[:, None], angles), axis=1)
    gaps = np.concatenate([np.diff(angles, axis=1), (angles[:, :1] + 2.0 * math.pi) - angles[:, -1:]], axis=1)
    return (gaps.max(axis=1) < math.pi) & ~same.all(axis=1)
