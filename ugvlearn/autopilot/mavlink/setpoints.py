"""What the rover client sends: one SET_POSITION_TARGET_LOCAL_NED, in one of two forms.

Read :func:`trajectory_setpoint` first (the setpoint at time t of a plan), then
:func:`setpoint_form` (which form an autopilot gets) and :func:`apply_limits` (the speed clamp and
geofence every setpoint passes). :class:`ugvlearn.autopilot.mavlink.client.RoverClient` calls them
20 times a second; everything here is pure (no I/O) and in the world frame.

A trajectory is any object with ``.position(t)``, ``.velocity(t)`` (each (2,) or (k, 2) world,
metres and m/s), optionally ``.acceleration(t)``, and ``.duration`` (s): the planner's
B-spline, or :class:`LineTrajectory` for bring-up and tests.

Setpoint form per autopilot (and why)
-------------------------------------
* **PX4, legacy rover position control** (the paper's GND_* parameters; ``simrover``'s PX4
  flavour) -- position + velocity + acceleration, type_mask 3072 (the *trajectory form*):
  the position keeps the rover on the planned curve, the rest is feed-forward.
* **PX4 rover modules** (v1.15 on, found by their RO_SPEED_LIM parameter) follow only the
  position of that triple, and a plan that starts at the rover puts it under the wheels: they
  get the heading form below (checked on PX4's SIH rover).
* **ArduPilot Rover** (autopilot 3) -- velocity only, type_mask 3527, which ArduPilot reads as
  a heading + speed target (the *heading form*). It rejects every mask that uses the
  acceleration, and a position would override the velocity (the rover would drive to the
  point at ``WP_SPEED``).
* The heading form's heading points from the measured position to the plan ``aim_time``
  (1 s) ahead -- a pure pursuit; the plan's own direction "now" would be useless, because
  every replan starts at the rover's pose and so points where the rover already points. Its
  speed is the plan's, read ``velocity_lead`` s ahead, corrected by ``speed_gain`` times the
  speed error: the correction holds back ArduPilot's speed loop, which overshoots a ramp by
  ~20 % (and PX4's SIH rover, which runs ~25 % fast).
* **Stop** (both) -- a zero velocity with the current heading in the yaw field (mask 2503):
  both autopilots read a zero velocity alone as "heading north". Never a position: both drive
  to a position (ArduPilot at ``WP_SPEED``), so a rover past it would turn round and speed
  up; nor HOLD while moving (ArduPilot then coasts, PX4 loops back to where HOLD began).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ugvlearn.autopilot.mavlink.protocol import (
    AUTOPILOT_ARDUPILOT,
    MASK_POS_VEL_ACC,
    MASK_VEL,
    MASK_VEL_YAW,
)
from ugvlearn.guided import HeadingTargetConfig, heading_target
from ugvlearn.guided import aim_point as guided_aim_point


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED in the world frame (converted at send time).

    Attributes:
        type_mask: the MAVLink ignore mask (see the module docstring).
        position: (2,) world metres. velocity: (2,) m/s. acceleration: (2,) m/s^2.
        yaw: world heading in radians (sent only when the mask uses it).
    """

    type_mask: int
    position: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(2))
    yaw: float = 0.0


FORM_TRAJECTORY, FORM_HEADING = "trajectory", "heading"
"""The two setpoint forms of :func:`trajectory_setpoint`: position + velocity + acceleration,
or a heading + speed (a velocity only)."""


def setpoint_form(autopilot: int, rover_modules: bool) -> str:
    """Which form an autopilot follows well. ArduPilot: the heading form (it refuses the
    acceleration and drives to a position at WP_SPEED). PX4 with its rover modules (v1.15 on,
    ``rover_modules``): the heading form too -- they follow a position setpoint's position
    only, and a plan that starts at the rover puts that point under its wheels. The legacy PX4
    rover position control (the paper's Table 1, GND_* parameters, and ``simrover``'s PX4
    flavour): the trajectory form, its position on the curve and the rest feed-forward."""
    if autopilot == AUTOPILOT_ARDUPILOT or rover_modules:
        return FORM_HEADING
    return FORM_TRAJECTORY


def stop_setpoint(position, yaw: float) -> Setpoint:
    """Stop where you are, for either autopilot: a zero velocity with ``yaw`` (the rover's
    heading, rad) in the yaw field (mask 2503). ``position`` (2,) is carried for the geofence
    only."""
    return Setpoint(MASK_VEL_YAW, np.asarray(position, dtype=float).reshape(2).copy(),
                    yaw=float(yaw))


def heading_config(config) -> HeadingTargetConfig:
    """The :class:`guided.HeadingTargetConfig` of a ``ClientConfig``: its aim point, speed
    lead, speed gain and speed clamp."""
    return HeadingTargetConfig(aim_time=config.aim_time, aim_distance=config.aim_distance,
                               velocity_lead=config.velocity_lead,
                               speed_gain=config.speed_gain, max_speed=config.max_speed)


def aim_point(traj, t: float, position: np.ndarray, config) -> np.ndarray:
    """(2,) the point of ``traj`` the heading aims at (:func:`guided.aim_point` with
    ``config``'s ``aim_time`` and ``aim_distance``)."""
    return guided_aim_point(traj, t, position, config.aim_time, config.aim_distance)


def trajectory_setpoint(form: str, traj, t: float, state, config) -> Setpoint:
    """The setpoint at time ``t`` (s since the trajectory's start) in ``form``
    (:data:`FORM_TRAJECTORY` or :data:`FORM_HEADING`, see :func:`setpoint_form`), with ``state`` the
    rover's measured :class:`~ugvlearn.autopilot.mavlink.client.VehicleState` (``position``,
    ``speed``, ``yaw``) and ``config`` a :class:`~ugvlearn.autopilot.mavlink.client.ClientConfig`.

    The planned speed is read ``lead = velocity_lead`` s ahead, ``s_lead = |v_ref(t + lead)|``:
    a rover's speed loop has no acceleration input, and the env's tracker reads its speed
    setpoint just as far ahead (``world.ControllerConfig.speed_lookahead``), so the rover gets
    the feed-forward it was trained with.

    Trajectory form: position ``p_ref(t)``, velocity ``s_lead`` along ``v_ref(t)``,
    acceleration ``a_ref(t)`` (mask 3072).

    Heading form: velocity only (mask 3527), a heading + speed target. Heading: from the
    measured position to :func:`aim_point`. Speed: ``s_lead + speed_gain (|v_ref(t)| -
    speed)``, at least 0.

    At the end of the trajectory, or where the speed to send is below 0.05 m/s,
    :func:`stop_setpoint` with the rover's heading.
    """
    T = float(traj.duration)
    t = min(max(float(t), 0.0), T)
    position = np.asarray(state.position, dtype=float)
    p = np.asarray(traj.position(t), dtype=float).reshape(2)
    v_now = np.asarray(traj.velocity(t), dtype=float).reshape(2)
    s_now = float(np.hypot(*v_now))
    s_lead = float(np.hypot(*np.asarray(traj.velocity(min(t + config.velocity_lead, T)))))
    if form == FORM_HEADING:          # the vehicle model's own rule (guided.heading_target)
        aim = heading_target(traj, t, position, state.yaw, state.speed, heading_config(config))
        if aim is None:
            return stop_setpoint(position, state.yaw)
        heading, speed = aim
        return Setpoint(MASK_VEL, p, speed * np.array([math.cos(heading), math.sin(heading)]))
    if t >= T or s_lead < 0.05:
        return stop_setpoint(position, state.yaw)
    direction = v_now / s_now if s_now > 1e-3 else np.zeros(2)
    acc = getattr(traj, "acceleration", None)
    a = np.zeros(2) if acc is None else np.asarray(acc(t), dtype=float).reshape(2)
    return Setpoint(MASK_POS_VEL_ACC, p, direction * s_lead, a)


def apply_limits(sp: Setpoint, config) -> Setpoint:
    """Speed clamp and geofence on one setpoint (``config``: ``max_speed``, ``geofence``).

    The velocity is scaled down to ``max_speed`` (m/s) if faster, the acceleration is left as
    it is; with a geofence, a reference position outside is moved onto the fence and the
    velocity and acceleration are zeroed (the rover stops at the fence; a velocity-only
    setpoint becomes a stop that keeps its heading). This holds for velocity-only setpoints
    too, whose ``position`` is the trajectory's reference point.
    """
    v = np.asarray(sp.velocity, dtype=float)
    speed = float(np.hypot(*v))
    if speed > config.max_speed:
        v = v * (config.max_speed / speed)
    p, a = np.asarray(sp.position, dtype=float), np.asarray(sp.acceleration, dtype=float)
    mask, yaw = sp.type_mask, sp.yaw
    if config.geofence is not None:
        x0, x1, y0, y1 = config.geofence
        q = np.array([min(max(p[0], x0), x1), min(max(p[1], y0), y1)])
        if not np.allclose(q, p):
            if mask == MASK_VEL:                  # keep the heading (ArduPilot reads v's)
                mask, yaw = MASK_VEL_YAW, math.atan2(v[1], v[0]) if speed > 0 else yaw
            p, v, a = q, np.zeros(2), np.zeros(2)
    return Setpoint(mask, p, v, a, yaw)


def inside_fence(p: np.ndarray, fence) -> bool:
    """True if world point ``p`` (2,) lies in ``fence`` (x_min, x_max, y_min, y_max) or
    there is no fence."""
    if fence is None:
        return True
    x0, x1, y0, y1 = fence
    return bool(x0 <= p[0] <= x1 and y0 <= p[1] <= y1)


@dataclass(frozen=True)
class LineTrajectory:
    """A straight-line trajectory with a trapezoidal speed profile (for bring-up and tests).

    Has the trajectory interface: ``position(t)``, ``velocity(t)``, ``acceleration(t)`` (each
    (2,) world, SI units) and ``duration`` (s).

    Attributes:
        start: (2,) world metres. end: (2,) world metres.
        speed: cruise speed m/s. accel: acceleration and deceleration m/s^2.
    """

    start: tuple[float, float]
    end: tuple[float, float]
    speed: float = 1.0
    accel: float = 1.0

    def _profile(self):
        """(length L m, cruise speed v m/s, ramp time t_a s, cruise time t_c s)."""
        L = float(np.hypot(self.end[0] - self.start[0], self.end[1] - self.start[1]))
        v = min(self.speed, math.sqrt(max(L, 0.0) * self.accel))
        t_a = v / self.accel if v > 0 else 0.0
        t_c = (L - v * t_a) / v if v > 0 else 0.0
        return L, v, t_a, t_c

    @property
    def duration(self) -> float:
        """Total time in seconds."""
        _, _, t_a, t_c = self._profile()
        return 2 * t_a + t_c

    def _s(self, t: float) -> tuple[float, float, float]:
        """(arc length m, speed m/s, acceleration m/s^2) at time t."""
        L, v, t_a, t_c = self._profile()
        t = min(max(float(t), 0.0), 2 * t_a + t_c)
        if t < t_a:
            return 0.5 * self.accel * t * t, self.accel * t, self.accel
        if t < t_a + t_c:
            return 0.5 * v * t_a + v * (t - t_a), v, 0.0
        r = 2 * t_a + t_c - t
        return L - 0.5 * self.accel * r * r, self.accel * r, -self.accel

    def _dir(self) -> np.ndarray:
        d = np.subtract(self.end, self.start).astype(float)
        n = float(np.hypot(*d))
        return d / n if n > 0 else np.zeros(2)

    def position(self, t) -> np.ndarray:
        """(2,) world metres at time ``t`` (s)."""
        return np.asarray(self.start, float) + self._s(t)[0] * self._dir()

    def velocity(self, t) -> np.ndarray:
        """(2,) m/s at time ``t``."""
        return self._s(t)[1] * self._dir()

    def acceleration(self, t) -> np.ndarray:
        """(2,) m/s^2 at time ``t``."""
        return self._s(t)[2] * self._dir()


@dataclass(frozen=True)
class ArcTrajectory:
    """A left-turning circular arc from (0, 0) heading +x at constant speed (for tests and
    the tutorial: where the plan's direction differs from the rover's heading).

    ``position(t) = r (sin(v t / r), 1 - cos(v t / r))``, ``velocity(t) = v (cos, sin)(v t /
    r)``, each (..., 2) world; no ``acceleration`` (the trajectory form then sends zero).

    Attributes:
        radius: metres. speed: m/s. angle: radians turned by the end (pi / 2: a quarter).
    """

    radius: float = 5.0
    speed: float = 2.0
    angle: float = 0.5 * math.pi

    @property
    def duration(self) -> float:
        return self.angle * self.radius / self.speed

    def position(self, t):
        a = self.speed * np.asarray(t, float) / self.radius
        return np.stack([self.radius * np.sin(a), self.radius * (1 - np.cos(a))], axis=-1)

    def velocity(self, t):
        a = self.speed * np.asarray(t, float) / self.radius
        return self.speed * np.stack([np.cos(a), np.sin(a)], axis=-1)
