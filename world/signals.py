"""Reference signals the world produces: flocking velocity profiles v0(t), target motions.

A velocity profile is a frozen dataclass with ``velocity(t)``, ``acceleration(t)`` and
``acceleration_bound()`` (gamma0 = sup ||dv0/dt||, m/s^2, as Theorem 1 needs it).

A target model is a frozen dataclass with ``start(poses, dt)`` and
``advance(state, poses, dt)`` returning a :class:`TargetState`, ``acceleration_bound()``
(gamma_T1 >= sup ||p_T''||, m/s^2, Theorem 2) and ``speed_bound()`` (sup ||v_T||, m/s). Both
are pure functions of their arguments: the world keeps the state and passes the agents'
poses, which only the evading model looks at.

To add a profile or a model, write the dataclass and register it in ``VELOCITY_PROFILES`` or
``TARGET_MODELS``; the scenario reader takes its fields from the TOML table by name, and a
ValueError from its ``__post_init__`` becomes a scenario error.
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


# --------------------------------------------------------------------------------------
# Target motion models (target interception, Theorem 2)


@dataclass(frozen=True)
class TargetState:
    """The target at tick ``tick`` (t = tick * dt).

    Attributes
    ----------
    position : (2,)
        p_T, world frame, m.
    velocity : (2,)
        v_T = p_T', world frame, m/s.
    acceleration : (2,)
        p_T'', world frame, m/s^2: the instantaneous value for the closed-form models, the
        value held over [t, t + dt) for the evading model.
    """

    tick: int
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


class _ClosedForm:
    """A target whose motion is a function of time only: the agents' poses are ignored.

    Subclasses define ``position(t)``, ``velocity(t)`` and ``acceleration(t)`` (world frame).
    """

    def start(self, poses: np.ndarray, dt: float) -> TargetState:
        return self._at(0, dt)

    def advance(self, state: TargetState, poses: np.ndarray, dt: float) -> TargetState:
        return self._at(state.tick + 1, dt)

    def _at(self, tick: int, dt: float) -> TargetState:
        # t = tick * dt, like every other signal of the world, so no rounding accumulates
        t = tick * dt
        return TargetState(tick, self.position(t), self.velocity(t), self.acceleration(t))


@dataclass(frozen=True)
class SinusoidTarget(_ClosedForm):
    """p_T(t) = [x0, y0] + speed t d + amplitude sin(omega t) n, d = [cos h, sin h], n = d turned by +90 deg.

    With h = heading = 0 this is the authors' p_T(t) = p_T(0) + [0.05 t, 0.05 sin t] for
    speed = amplitude = 0.05 m/s resp. m and omega = 1 rad/s. ||p_T''|| <= |amplitude| omega^2.

    Attributes
    ----------
    x0, y0 : m.  speed : m/s.  amplitude : m.  omega : rad/s.  heading : rad.
    """

    speed: float
    amplitude: float
    omega: float
    x0: float = 0.0
    y0: float = 0.0
    heading: float = 0.0

    def _axes(self) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([c, s]), np.array([-s, c])

    def position(self, t: float) -> np.ndarray:
        d, n = self._axes()
        return np.array([self.x0, self.y0]) + self.speed * t * d + self.amplitude * math.sin(self.omega * t) * n

    def velocity(self, t: float) -> np.ndarray:
        d, n = self._axes()
        return self.speed * d + self.amplitude * self.omega * math.cos(self.omega * t) * n

    def acceleration(self, t: float) -> np.ndarray:
        _, n = self._axes()
        return -self.amplitude * self.omega**2 * math.sin(self.omega * t) * n

    def acceleration_bound(self) -> float:
        return abs(self.amplitude) * self.omega**2

    def speed_bound(self) -> float:
        # d and n are orthogonal: the speed peaks where cos(omega t) = +-1
        return math.hypot(self.speed, self.amplitude * self.omega)


@dataclass(frozen=True)
class LineTarget(_ClosedForm):
    """p_T(t) = [x0, y0] + [vx, vy] t: constant velocity, no acceleration (gamma_T1 = 0).

    Attributes
    ----------
    x0, y0 : m.  vx, vy : m/s.
    """

    x0: float = 0.0
    y0: float = 0.0
    vx: float = 0.0
    vy: float = 0.0

    def position(self, t: float) -> np.ndarray:
        return np.array([self.x0 + self.vx * t, self.y0 + self.vy * t])

    def velocity(self, t: float) -> np.ndarray:
        return np.array([self.vx, self.vy])

    def acceleration(self, t: float) -> np.ndarray:
        return np.zeros(2)

    def acceleration_bound(self) -> float:
        return 0.0

    def speed_bound(self) -> float:
        return math.hypot(self.vx, self.vy)


@dataclass(frozen=True)
class CircleTarget(_ClosedForm):
    """p_T(t) = [cx, cy] + radius [cos(omega t + phase), sin(omega t + phase)].

    ||v_T|| = |radius omega| and ||p_T''|| = |radius| omega^2.

    Attributes
    ----------
    radius : m.  omega : rad/s.  cx, cy : m.  phase : rad.
    """

    radius: float
    omega: float
    cx: float = 0.0
    cy: float = 0.0
    phase: float = 0.0

    def position(self, t: float) -> np.ndarray:
        a = self.omega * t + self.phase
        return np.array([self.cx + self.radius * math.cos(a), self.cy + self.radius * math.sin(a)])

    def velocity(self, t: float) -> np.ndarray:
        a = self.omega * t + self.phase
        return self.radius * self.omega * np.array([-math.sin(a), math.cos(a)])

    def acceleration(self, t: float) -> np.ndarray:
        a = self.omega * t + self.phase
        return -self.radius * self.omega**2 * np.array([math.cos(a), math.sin(a)])

    def acceleration_bound(self) -> float:
        return abs(self.radius) * self.omega**2

    def speed_bound(self) -> float:
        return abs(self.radius * self.omega)


@dataclass(frozen=True)
class EvadingTarget:
    """A target that runs away from the nearest agent, ||v_T|| <= speed, ||p_T''|| <= accel.

    Each tick it wants to move at full ``speed`` straight away from the nearest agent and
    accelerates towards that velocity with at most ``accel``; the acceleration is held over
    the tick, and position and velocity are integrated exactly for it. The new velocity is a
    convex combination of the old one and the wanted one, so the speed bound holds at
    every tick without clipping (clipping would make the true acceleration differ from the
    one the leader measures). With an agent exactly on the target the direction is
    undefined and the target keeps its velocity.

    Attributes
    ----------
    speed : m/s, > 0.  accel : m/s^2, > 0.  x0, y0 : m.  vx, vy : initial velocity, m/s,
    with ||[vx, vy]|| <= speed.
    """

    speed: float
    accel: float
    x0: float = 0.0
    y0: float = 0.0
    vx: float = 0.0
    vy: float = 0.0

    def __post_init__(self) -> None:
        if not self.speed > 0.0:
            raise ValueError(f"speed must be > 0, got {self.speed:g}")
        if not self.accel > 0.0:
            raise ValueError(f"accel must be > 0, got {self.accel:g}")
        if math.hypot(self.vx, self.vy) > self.speed:
            raise ValueError(f"initial speed ||[vx, vy]|| = {math.hypot(self.vx, self.vy):g} exceeds speed = {self.speed:g}")

    def start(self, poses: np.ndarray, dt: float) -> TargetState:
        p, v = np.array([self.x0, self.y0]), np.array([self.vx, self.vy])
        return TargetState(0, p, v, self.flee_acceleration(p, v, poses, dt))

    def advance(self, state: TargetState, poses: np.ndarray, dt: float) -> TargetState:
        """The state one tick later; ``poses`` (N, 3) are the agents' poses at that tick."""
        a = state.acceleration
        p = state.position + dt * state.velocity + (0.5 * dt * dt) * a
        v = state.velocity + dt * a
        return TargetState(state.tick + 1, p, v, self.flee_acceleration(p, v, poses, dt))

    def flee_acceleration(self, position: np.ndarray, velocity: np.ndarray, poses: np.ndarray, dt: float) -> np.ndarray:
        """The acceleration (2,) m/s^2 to hold over the next dt.

        Parameters
        ----------
        position, velocity : (2,)
            The target's, m and m/s.
        poses : (N, 3)
            The agents' [x m, y m, theta rad].
        dt : float
            s.
        """
        away = position - poses[:, :2]
        dist = np.hypot(away[:, 0], away[:, 1])
        nearest = int(np.argmin(dist))
        if dist[nearest] == 0.0:
            return np.zeros(2)
        change = self.speed * away[nearest] / dist[nearest] - velocity
        size = math.hypot(change[0], change[1])
        if size == 0.0:
            return np.zeros(2)
        return change * (min(1.0 / dt, self.accel / size))

    def acceleration_bound(self) -> float:
        return self.accel

    def speed_bound(self) -> float:
        return self.speed


TARGET_MODELS = {"sinusoid": SinusoidTarget, "line": LineTarget, "circle": CircleTarget, "evading": EvadingTarget}
