"""Reference signals the world produces: flocking velocity profiles v0(t).

A profile is a frozen dataclass with ``velocity(t)``, ``acceleration(t)`` and
``acceleration_bound()`` (gamma0 = sup ||dv0/dt||, m/s^2, as Theorem 1 needs it). To add a
profile, write the dataclass and register it in ``VELOCITY_PROFILES``; the scenario reader
takes its fields from the TOML table by name.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ConstantVelocity:
    """v0(t) = [vx, vy], m/s."""

    vx: float = 0.0
    vy: float = 0.0

    def velocity(self, t: float) -> np.ndarray:
        return np.array([self.vx, self.vy])

    def acceleration(self, t: float) -> np.ndarray:
        return np.zeros(2)

    def acceleration_bound(self) -> float:
        return 0.0


@dataclass(frozen=True)
class CircleVelocity:
    """v0(t) = r w [-sin(w t + phase), cos(w t + phase)]: a circle of radius r (m) at w (rad/s).

    ||v0|| = r |w| and ||dv0/dt|| = r w^2 (PAPER_NOTES 2).
    """

    radius: float
    omega: float
    phase: float = 0.0

    def velocity(self, t: float) -> np.ndarray:
        a = self.omega * t + self.phase
        return self.radius * self.omega * np.array([-math.sin(a), math.cos(a)])

    def acceleration(self, t: float) -> np.ndarray:
        a = self.omega * t + self.phase
        return self.radius * self.omega**2 * np.array([-math.cos(a), -math.sin(a)])

    def acceleration_bound(self) -> float:
        return abs(self.radius) * self.omega**2


VELOCITY_PROFILES = {"constant": ConstantVelocity, "circle": CircleVelocity}
