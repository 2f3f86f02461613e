"""Exact unicycle integration over one tick with (v, w) held."""

from __future__ import annotations

import numpy as np

_EPS = float(np.finfo(float).eps)  # what np.sinc puts in place of 0

def clamp_inputs(inputs: np.ndarray, v_max: float | None, w_max: float | None) -> np.ndarray:
    """Actuator limits |v| <= v_max (m/s), |w| <= w_max (rad/s); None means no limit.

    Parameters
    ----------
    inputs : (N, 2)
        [v m/s, w rad/s] per agent.
    """
    out = np.array(inputs, dtype=float)
    if v_max is not None:
        out[:, 0] = np.clip(out[:, 0], -v_max, v_max)
    if w_max is not None:
        out[:, 1] = np.clip(out[:, 1], -w_max, w_max)
    return out


def unicycle_step(poses: np.ndarray, inputs: np.ndarray, dt: float) -> np.ndarray:
    """Integrate x' = v cos(theta), y' = v sin(theta), theta' = w exactly over dt.

    The path is a circular arc (a straight line when w = 0). The chord is written as
    v dt sinc(w dt / 2) at the mid-heading, which is exact and has no 0/0 at w = 0.

    Parameters
    ----------
    poses : (N, 3)
        [x m, y m, theta rad].
    inputs : (N, 2)
        [v m/s, w rad/s], held over the tick.
    dt : float
        s.

    Returns
    -------
    (N, 3)
        Poses after dt, headings wrapped to (-pi, pi].
    """
    theta = poses[:, 2]
    v, w = inputs[:, 0], inputs[:, 1]
    half_turn = 0.5 * w * dt
    # np.sinc(half_turn / pi) written out as numpy computes it (the same operations, so the
    # same bits), without its per-call dtype and finfo look-ups
    x = np.pi * (half_turn / np.pi)
    x = np.where(x, x, _EPS)
    chord = v * dt * (np.sin(x) / x)
    mid = theta + half_turn
    out = np.empty_like(poses)
    out[:, 0] = poses[:, 0] + chord * np.cos(mid)
    out[:, 1] = poses[:, 1] + chord * np.sin(mid)
    out[:, 2] = wrap_angles(theta + 2.0 * half_turn)
    return out


def wrap_angles(angles: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) into (-pi, pi]."""
    return angles - 2.0 * np.pi * np.ceil((angles - np.pi) / (2.0 * np.pi))
