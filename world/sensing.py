"""Body-frame measurements of each agent, from ground-truth poses."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from zflock.agent.messages import Sensing
from zflock.world.kinematics import wrap_angles


@dataclass(frozen=True)
class NoiseModel:
    """Gaussian measurement noise (standard deviations); all zero means exact sensing.

    Attributes
    ----------
    range_std : m.  bearing_std : rad.  heading_std : rad (relative heading).
    """

    range_std: float = 0.0
    bearing_std: float = 0.0
    heading_std: float = 0.0

    @property
    def active(self) -> bool:
        return self.range_std > 0 or self.bearing_std > 0 or self.heading_std > 0


def heading_turns(headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin (N,) of every heading (N,) rad, by math's functions: the ones the agents'
    step turns back with (numpy's vector functions need not agree with them in the last bit
    on every machine)."""
    values = headings.tolist()
    return np.array([math.cos(h) for h in values]), np.array([math.sin(h) for h in values])


def to_body(vectors: np.ndarray, heading: float) -> np.ndarray:
    """World-frame vectors (..., 2) in the body frame of an agent with ``heading`` (rad)."""
    c, s = math.cos(heading), math.sin(heading)  # as heading_turns
    return np.stack([c * vectors[..., 0] + s * vectors[..., 1], -s * vectors[..., 0] + c * vectors[..., 1]], axis=-1)


def measure(
    poses: np.ndarray,
    agent: int,
    neighbours: np.ndarray,
    tick: int,
    t: float,
    *,
    compass: bool,
    references: np.ndarray | None = None,
    reference_rate: np.ndarray | None = None,
    noise: NoiseModel = NoiseModel(),
    rng: np.random.Generator | None = None,
) -> Sensing:
    """What agent ``agent`` (0-based) senses at ``tick``.

    Parameters
    ----------
    poses : (N, 3)
        Ground truth [x m, y m, theta rad].
    neighbours : (m,)
        0-based neighbour indices, in the agent's neighbour order.
    references : (K, 2) or None
        World-frame reference signals the agent is entitled to.
    reference_rate : (2,) or None
        World-frame reference rate (target acceleration), leader only.
    rng : numpy Generator
        Required when ``noise.active``.
    """
    heading = poses[agent, 2]
    rel_world = poses[neighbours, :2] - poses[agent, :2]
    rel_body = to_body(rel_world, heading)
    rel_heading = wrap_angles(poses[neighbours, 2] - heading)
    if noise.active:
        rel_body, rel_heading = _noisy(rel_body, rel_heading, noise, rng)
    return Sensing(
        tick=tick,
        t=t,
        rel_positions=rel_body,
        rel_headings=rel_heading,
        compass=float(heading) if compass else None,
        references=None if references is None else to_body(references, heading),
        reference_rate=None if reference_rate is None else to_body(reference_rate, heading),
    )


def _noisy(rel_body: np.ndarray, rel_heading: np.ndarray, noise: NoiseModel, rng: np.random.Generator):
    """Range, bearing and relative-heading noise on body-frame measurements (m, 2), (m,)."""
    m = len(rel_heading)
    rng_range = np.hypot(rel_body[:, 0], rel_body[:, 1]) + noise.range_std * rng.standard_normal(m)
    bearing = np.arctan2(rel_body[:, 1], rel_body[:, 0]) + noise.bearing_std * rng.standard_normal(m)
    rel_body = np.stack([rng_range * np.cos(bearing), rng_range * np.sin(bearing)], axis=-1)
    return rel_body, wrap_angles(rel_heading + noise.heading_std * rng.standard_normal(m))


def proximity(
    poses: np.ndarray, radius: float, noise: NoiseModel = NoiseModel(), rng: np.random.Generator | None = None
) -> list[np.ndarray]:
    """What every agent's range sensor sees: each robot within ``radius``, neighbour or not.

    Parameters
    ----------
    poses : (N, 3)
        Ground truth [x m, y m, theta rad].
    radius : float
        Sensing radius, m (a robot exactly at it is seen).
    rng : numpy Generator
        Required when ``noise.active`` (the same model as the neighbour measurements).

    Returns
    -------
    list of N arrays (P_i, 3)
        Agent i's [x m, y m, theta_j - theta_i rad] of every robot j != i in range, in its
        body frame, in robot order. Distances are symmetric, so j sees i when i sees j.
    """
    n = poses.shape[0]
    diff = poses[None, :, :2] - poses[:, None, :2]  # [i, j]: p_j - p_i, world frame
    seen = (np.hypot(diff[..., 0], diff[..., 1]) <= radius) & ~np.eye(n, dtype=bool)
    # every pair at once, element by element the same arithmetic as to_body per agent
    heading = poses[:, 2, None]
    c, s = np.cos(heading), np.sin(heading)
    every = np.stack([c * diff[..., 0] + s * diff[..., 1], -s * diff[..., 0] + c * diff[..., 1],
                      wrap_angles(poses[None, :, 2] - heading)], axis=-1)  # [i, j]: what i sees of j
    if not noise.active:
        return [every[i, seen[i]] for i in range(n)]
    out = []
    for i in range(n):  # the draws agent by agent, in robot order
        rel_body, rel_heading = _noisy(every[i, seen[i], :2], every[i, seen[i], 2], noise, rng)
        out.append(np.column_stack([rel_body, rel_heading]))
    return out


# inward unit normals of the walls x = xmin, x = xmax, y = ymin, y = ymax
_WALL_NORMALS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def walls(poses: np.ndarray, arena: tuple[tuple[float, float], tuple[float, float]], radius: float) -> list[np.ndarray]:
    """What every agent senses of the arena walls within ``radius`` (exact).

    Parameters
    ----------
    poses : (N, 3)
    arena : ((xmin, xmax), (ymin, ymax)), m.

    Returns
    -------
    list of N arrays (W_i, 3)
        [n_x, n_y, d] per wall with d <= radius: the wall's inward unit normal in the
        agent's body frame and the signed distance of the agent to the wall, m (positive
        inside the arena).
    """
    (x0, x1), (y0, y1) = arena
    x, y = poses[:, 0], poses[:, 1]
    distance = np.stack([x - x0, x1 - x, y - y0, y1 - y], axis=-1)  # (N, 4)
    out = []
    for i in range(poses.shape[0]):
        near = distance[i] <= radius
        normals = to_body(_WALL_NORMALS[near], poses[i, 2])
        out.append(np.column_stack([normals, distance[i, near]]))
    return out
