"""A NumPy inverted pendulum with the dynamics and reward of Gymnasium's ``Pendulum-v1``.

The classic swing-up task, small enough to learn on a laptop in a few minutes, used by the SAC
tests, benchmark and tutorial. Equations (theta = 0 is upright, dt = 0.05 s, g = 10, m = l = 1):

    u        = clip(action, -2, 2)                                  torque, N m
    cost     = wrap(theta)^2 + 0.1 * theta_dot^2 + 0.001 * u^2      wrap to [-pi, pi)
    theta_dot' = clip(theta_dot + (3 g / (2 l) sin(theta) + 3 u / (m l^2)) dt, -8, 8)
    theta'   = theta + theta_dot' dt                                (semi-implicit Euler)
    reward   = -cost  (computed from the state *before* the step)

The observation is ``(cos theta, sin theta, theta_dot)`` as float32, or, with
``observe_velocity=False``, only ``(cos theta, sin theta)``: the velocity must then be inferred
from the history, which makes the task a POMDP for a recurrent agent. Episodes never terminate;
they are truncated after ``max_episode_steps`` (200, like ``gymnasium.make("Pendulum-v1")``).
``reset(seed=s)`` draws ``theta ~ U(-pi, pi)``, ``theta_dot ~ U(-1, 1)`` from
``np.random.default_rng(s)``, the same generator Gymnasium seeds, so trajectories match it
step for step (tested). Read :class:`Pendulum` (``reset``, then ``step``).

Read :meth:`Pendulum.step` first.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Box:
    """A box-shaped space with the attributes the agents use (``low``, ``high``, ``shape``).

    Attributes:
        low: lower bounds, any shape.
        high: upper bounds, same shape as ``low``.
    """

    low: np.ndarray
    high: np.ndarray

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(np.shape(self.low))

    @property
    def dtype(self):
        return np.asarray(self.low).dtype

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """A uniform sample inside the box (finite bounds only)."""
        return rng.uniform(self.low, self.high).astype(self.dtype)

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return x.shape == self.shape and bool(np.all(x >= self.low) and np.all(x <= self.high))


def angle_normalize(theta):
    """Wrap an angle to [-pi, pi)."""
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


class Pendulum:
    """Pendulum-v1 with a Gymnasium-style API: ``reset`` -> (obs, info), ``step`` -> 5-tuple.

    Args:
        observe_velocity: include ``theta_dot`` in the observation (``False``: a POMDP).
        max_episode_steps: truncate after this many steps (Gymnasium's TimeLimit is 200).
        g: gravity, m s^-2.
    """

    max_speed = 8.0
    max_torque = 2.0
    dt = 0.05
    m = 1.0
    l = 1.0

    def __init__(self, observe_velocity: bool = True, max_episode_steps: int = 200,
                 g: float = 10.0):
        self.observe_velocity = observe_velocity
        self.max_episode_steps = max_episode_steps
        self.g = g
        self.action_space = Box(np.array([-self.max_torque], np.float32),
                                np.array([self.max_torque], np.float32))
        high = np.array([1.0, 1.0, self.max_speed], np.float32)[: 3 if observe_velocity else 2]
        self.observation_space = Box(-high, high)
        self.np_random = np.random.default_rng()
        self.state = np.zeros(2)  # (theta, theta_dot), float64
        self._t = 0

    def _obs(self) -> np.ndarray:
        theta, theta_dot = self.state
        obs = np.array([np.cos(theta), np.sin(theta), theta_dot], dtype=np.float32)
        return obs if self.observe_velocity else obs[:2]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode; ``seed`` re-seeds the generator (as in Gymnasium)."""
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        high = np.array([np.pi, 1.0])
        self.state = self.np_random.uniform(low=-high, high=high)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        """Apply torque ``action`` (shape (1,)) for dt; returns (obs, reward, terminated,
        truncated, info)."""
        theta, theta_dot = self.state
        # keep the action's dtype (float32 from a Box) so the arithmetic matches Gymnasium's
        u = np.clip(np.asarray(action), -self.max_torque, self.max_torque).reshape(-1)[0]
        cost = angle_normalize(theta) ** 2 + 0.1 * theta_dot**2 + 0.001 * u**2
        accel = 3.0 * self.g / (2.0 * self.l) * np.sin(theta) + 3.0 / (self.m * self.l**2) * u
        theta_dot = np.clip(theta_dot + accel * self.dt, -self.max_speed, self.max_speed)
        theta = theta + theta_dot * self.dt
        self.state = np.array([theta, theta_dot])
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        return self._obs(), float(-cost), False, truncated, {}
