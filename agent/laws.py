"""Pure control laws of the paper: formation gradient, heading control, observers.

Every function here is a function of arrays and frozen dataclasses only: no clock, no
session, no hidden state. The module imports no numpy (the agent process holds none): the
array laws take numpy arrays and use only their methods; the scalar ones take floats. All
vectors of one call are expressed in one common frame (the agent's working frame), so the
laws never need to know which frame that is.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    import numpy as np

OBSERVER_KINDS = ("sign", "unit", "boundary")
THETA_D_RATE_MODES = ("paper", "backward")


def wrap_angle(angle: float) -> float:
    """Wrap an angle (rad) into (-pi, pi]."""
    return angle - 2.0 * math.pi * math.ceil((angle - math.pi) / (2.0 * math.pi))


def rotation(angle: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Rotation matrix Rot(angle), (2, 2) as rows."""
    c, s = math.cos(angle), math.sin(angle)
    return (c, -s), (s, c)


def squared_distance_errors(p_ij: np.ndarray, d: np.ndarray) -> np.ndarray:
    """z_ij = ||p_ij||^2 - d_ij^2.

    Parameters
    ----------
    p_ij : (m, 2)
        p_i - p_j for each neighbour j, m.
    d : (m,)
        Desired distances d_ij, m.

    Returns
    -------
    z : (m,)
        m^2.
    """
    return (p_ij * p_ij).sum(axis=1) - d * d


def formation_term(p_ij: np.ndarray, z: np.ndarray, k_a: float) -> np.ndarray:
    """-k_a * sum_j p_ij z_ij, shape (2,), m/s."""
    return -k_a * (z @ p_ij)


def formation_term_rate(
    p_ij: np.ndarray, z: np.ndarray, k_a: float, own_velocity: np.ndarray, neighbour_velocities: np.ndarray
) -> np.ndarray:
    """Time derivative of the formation term.

    -k_a * sum_j (z_ij I + 2 p_ij p_ij^T)(p_i' - p_j'), using p_ij' = p_i' - p_j'.

    Parameters
    ----------
    p_ij : (m, 2)
        m.
    z : (m,)
        m^2.
    own_velocity : (2,)
        p_i', m/s.
    neighbour_velocities : (m, 2)
        p_j', m/s.

    Returns
    -------
    (2,) m/s^2.
    """
    rel_vel = own_velocity[None, :] - neighbour_velocities
    along = (p_ij * rel_vel).sum(axis=1)
    return -k_a * (z @ rel_vel + 2.0 * (along @ p_ij))


def create_observer_direction(kind: str, epsilon: float = 1e-2) -> Callable[[float, float], tuple[float, float]]:
    """Return the discontinuous map sigma of the variable-structure observer.

    The observer is x_hat' = -alpha * sigma(s), s the consensus-plus-pinning sum. The map
    takes the two components of s and returns those of sigma(s), as floats: the per-agent
    step applies it to one estimated signal at a time, where a numpy call would cost more
    than the arithmetic.

    Parameters
    ----------
    kind : {"sign", "unit", "boundary"}
        ``sign``: componentwise sgn, the paper's choice; only correct when every agent works
        in one common frame (compass). ``unit``: s / ||s|| (0 at 0), rotation-equivariant.
        ``boundary``: s / max(||s||, epsilon), the continuous boundary-layer version of
        ``unit``, rotation-equivariant.
    epsilon : float
        Boundary-layer width in the units of s (m/s for velocity observers).
    """
    if kind == "sign":

        def sign(sx: float, sy: float) -> tuple[float, float]:
            return (1.0 if sx > 0.0 else -1.0 if sx < 0.0 else 0.0), (1.0 if sy > 0.0 else -1.0 if sy < 0.0 else 0.0)

        return sign
    if kind == "unit":

        def unit(sx: float, sy: float) -> tuple[float, float]:
            norm = math.hypot(sx, sy)
            return (sx / norm, sy / norm) if norm > 0.0 else (0.0, 0.0)

        return unit
    if kind == "boundary":
        if not epsilon > 0.0:
            raise ValueError(f"boundary observer needs epsilon > 0, got {epsilon}")

        def boundary(sx: float, sy: float) -> tuple[float, float]:
            norm = max(math.hypot(sx, sy), epsilon)
            return sx / norm, sy / norm

        return boundary
    raise ValueError(f"unknown observer kind {kind!r}; expected one of {OBSERVER_KINDS}")


def consensus_sum(own: np.ndarray, neighbours: np.ndarray, reference: np.ndarray | None) -> np.ndarray:
    """sum_j (x_i - x_j) + b_i (x_i - x_ref), b_i = 1 iff a reference is given (PAPER_NOTES 1).

    Parameters
    ----------
    own : (2,)
    neighbours : (m, 2)
    reference : (2,) or None
    """
    # the sum of differences, exactly zero when the estimates agree (sigma is discontinuous at 0)
    s = (own - neighbours).sum(axis=0)
    if reference is not None:
        s = s + (own - reference)
    return s


def heading_error(u: np.ndarray, heading: float) -> float:
    """theta~ = wrap(heading - atan2(u_y, u_x)); 0 when u = 0 (do not turn, PAPER_NOTES 5).

    ``heading`` is the agent's heading in the frame of ``u`` (0 in its own body frame).
    """
    if u[0] == 0.0 and u[1] == 0.0:
        return 0.0
    return wrap_angle(heading - math.atan2(u[1], u[0]))


def theta_d_rate_paper(u: np.ndarray, u_dot: np.ndarray) -> float:
    """d/dt atan2(u_y, u_x) = (u_x u_y' - u_y u_x') / ||u||^2, rad/s; 0 when u = 0."""
    norm_sq = u[0] * u[0] + u[1] * u[1]
    if norm_sq == 0.0:
        return 0.0
    return (u[0] * u_dot[1] - u[1] * u_dot[0]) / norm_sq


def theta_d_rate_backward(theta_tilde: float, prev_theta_tilde: float, prev_w: float, dt: float) -> float:
    """Backward difference of theta_d from the agent's own history (PAPER_NOTES 6), rad/s.

    theta_d = theta - theta~, and theta advanced by prev_w * dt over the last tick.
    """
    return prev_w - wrap_angle(theta_tilde - prev_theta_tilde) / dt


def speed(u: np.ndarray, theta_tilde: float) -> float:
    """v = ||u|| cos theta~, m/s."""
    return math.hypot(u[0], u[1]) * math.cos(theta_tilde)


def turn_rate(theta_tilde: float, theta_d_rate: float, c: float) -> float:
    """w = -c theta~ + theta_d', rad/s."""
    return -c * theta_tilde + theta_d_rate


def clamp(value: float, limit: float | None) -> float:
    """Clamp to [-limit, limit]; no clamp when limit is None."""
    if limit is None:
        return value
    return min(max(value, -limit), limit)
