"""The autopilot's vehicle as a model: ArduPilot Rover's GUIDED mode on SITL's rover.

This is the vehicle of the ``ardupilot`` profile (``EnvConfig.vehicle``): what the env trains
on, what ``simrover --autopilot ardupilot`` runs, and what ``ugvlearn drive`` drives on
ArduPilot Rover SITL. One model, in three parts, read in this order:

1. the client's side, :func:`heading_target`: the deploy loop's trajectory becomes, 20 times
   a second, a heading + speed target (the heading to a point 0.6 s ahead on the plan,
   the planned speed read a little ahead, corrected by the speed error), exactly what the
   MAVLink client streams (``ugvlearn.autopilot.mavlink.setpoints``);
2. the autopilot's side, :class:`GuidedController`: ArduPilot's heading and speed controllers
   turn the target into steering and throttle (below), with the parameters of
   :class:`ArduRoverParams` (a ``.parm`` file: :func:`read_parm`);
3. the vehicle, :class:`SitlRover`: SITL's simulated rover, a first-order motor (a 2 s lag)
   and a turning circle.

:class:`GuidedTracker` chains 1 and 2 behind the interface of ``control.PathTracker``, so that
``world.World`` drives it as it drives the PX4-style tracker, and :func:`plan_caps` gives the
limits the planner must respect on this vehicle (also the deploy loop's, read from the real
autopilot). The constants that are not ArduPilot parameters were fitted to logs of ArduPilot
Rover SITL (``benchmarks/fit_vehicle.py``; ``docs/vehicle.md`` has the residuals). Every
behaviour was read from ArduPilot's source (``Rover/mode_guided.cpp``, ``Rover/GCS_Mavlink.cpp``,
``libraries/APM_Control/AR_AttitudeControl.cpp``, ``libraries/AR_Motors/AP_MotorsUGV.cpp``,
``libraries/SITL/SIM_Rover.cpp``) and checked against SITL.

What a GUIDED target does (:class:`GuidedTarget`):

* **heading + speed** -- a velocity-only SET_POSITION_TARGET_LOCAL_NED: the speed is the
  velocity's length clamped to ``WP_SPEED``, the heading its direction (a zero velocity points
  north, so a stop sends the heading in the yaw field). Dropped 3 s after it was sent ("target
  not received last 3secs, stopping"): the rover stops and stays GUIDED and armed;
* **position** -- a leg from the rover's *stopping point* to the point, driven at up to
  ``WP_SPEED``: straight on to the stopping point (:data:`STOP_POINT_FACTOR` times the
  braking distance ahead), then to the point, stopping within ``WP_RADIUS``. It is not a
  brake: a rover asked to hold where it is speeds up, stops far on and drives back;
* **stop** -- GUIDED with no target: brake to zero along the speed ramp;
* HOLD and MANUAL (no RC): throttle 0, wheels straight: the rover *coasts*.

The controllers, at the vehicle's 50 Hz:

* heading: turn rate ``ATC_STR_ANG_P * heading error``, clipped to ``ATC_STR_RAT_MAX``, to
  ``sqrt(2 |error| ATC_STR_ACC_MAX)`` (no overshoot), slewed at ``ATC_STR_ACC_MAX`` and capped
  by ``ATC_TURN_MAX_G * g / speed``; the turn rate follows it with a lag of
  ``SitlRover.rate_tau`` (fitted);
* speed: the desired speed is slewed at ``ATC_ACCEL_MAX`` (``ATC_DECEL_MAX`` when slowing;
  0 means "as ATC_ACCEL_MAX"); throttle = feed-forward ``desired * CRUISE_THROTTLE /
  CRUISE_SPEED`` + PI on the error, slewed at ``MOT_SLEWRATE`` and clipped to +-1; while the
  last throttle was slewed or clipped the integrator only shrinks (AC_PID's ``limit``: without
  it a 4.5 m/s step at 8 m/s^2 overshoots to 5.5 m/s, where SITL reaches 4.55).

The vehicle is SITL's rover (``SIM_Rover``): ``accel = max_accel (throttle max_speed - v) /
max_speed`` (a 2 s lag) and a turning circle of 1.8 m at full steering. With rover.parm's
CRUISE_THROTTLE 30 % at CRUISE_SPEED 5 m/s the feed-forward asks for more throttle than this
rover needs (25 %), so the speed overshoots a ramp until the integrator catches up: a
2 m/s target reaches about 2.45 m/s, as on SITL. ``ugvlearn/data/ardupilot/ugvlearn.parm``
sets what the policy needs instead (its comments say why).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.80665
"""ArduPilot's GRAVITY_MSS."""
STOP_POINT_FACTOR = 1.8
"""How many braking distances (v^2 / 2 ATC_DECEL) ahead a position leg starts, fitted to SITL:
streaming a position target at its own position while at 3 m/s, SITL's rover accelerated to
3.96 m/s, stopped 12.3 m on, turned round and came back to within 1 m; the model accelerates
to 4.04 m/s, stops 9.1 m on and comes back (its speed loop overshoots a little more)."""


@dataclass(frozen=True)
class ArduRoverParams:
    """The parameters the model reads, named as on ArduPilot (defaults: SITL's rover.parm)."""

    WP_SPEED: float = 5.0
    """GUIDED/AUTO speed limit, m/s (rover.parm 5; ArduPilot's own default 2)."""
    WP_RADIUS: float = 3.0
    """A position target this close (m) counts as reached (rover.parm 3; default 2)."""
    ATC_ACCEL_MAX: float = 1.0
    """Ramp of the desired speed, m/s^2 (and of its decrease when ATC_DECEL_MAX is 0)."""
    ATC_DECEL_MAX: float = 0.0
    """Ramp of a decreasing desired speed, m/s^2 (0: ATC_ACCEL_MAX)."""
    ATC_STR_ANG_P: float = 2.0
    """Heading error (rad) to desired turn rate (rad/s)."""
    ATC_STR_RAT_MAX: float = 120.0
    """Turn-rate limit, deg/s."""
    ATC_STR_ACC_MAX: float = 120.0
    """Turn-rate slew limit, deg/s^2."""
    ATC_TURN_MAX_G: float = 0.6
    """Lateral acceleration limit in g: turn rate <= ATC_TURN_MAX_G g / speed."""
    ATC_SPEED_P: float = 0.1
    """Speed PI proportional gain, throttle per m/s (rover.parm 0.1; default 0.2)."""
    ATC_SPEED_I: float = 0.2
    """Speed PI integral gain, throttle per m."""
    ATC_SPEED_IMAX: float = 1.0
    """Integrator limit, throttle."""
    ATC_STOP_SPEED: float = 0.1
    """Below this speed (m/s) with a zero target the stop controller cuts the throttle."""
    CRUISE_SPEED: float = 5.0
    """Speed at CRUISE_THROTTLE (the throttle feed-forward), m/s."""
    CRUISE_THROTTLE: float = 30.0
    """Throttle at CRUISE_SPEED, %."""
    MOT_SLEWRATE: float = 100.0
    """Throttle slew limit, % of full range per second."""


@dataclass(frozen=True)
class SitlRover:
    """SITL's simulated rover (``libraries/SITL/SIM_Rover.cpp``), in bicycle terms."""

    max_speed: float = 20.0
    """Speed at full throttle, m/s."""
    max_accel: float = 10.0
    """Acceleration at full throttle from standstill, m/s^2."""
    turning_circle: float = 1.8
    """Turning-circle diameter at full steering, m."""
    max_wheel_turn: float = math.radians(35.0)
    """Full steering angle, rad."""
    rate_tau: float = 0.03
    """Seconds the turn rate takes to follow the heading controller's (first order): ArduPilot's
    rate loop is not ideal. Not a SIM_Rover constant: fitted to SITL
    (``benchmarks/fit_vehicle.py``; ``benchmarks/RESULTS.md`` has the residuals)."""
    delay: float = 0.05
    """Seconds between the client sending a target and the autopilot acting on it (MAVLink,
    the autopilot's loop): fitted to SITL like ``rate_tau``."""

    @property
    def wheel_base(self) -> float:
        """The bicycle's L with the same smallest turning radius: (d / 2) tan(delta_max)."""
        return 0.5 * self.turning_circle * math.tan(self.max_wheel_turn)


@dataclass(frozen=True)
class GuidedTarget:
    """One GUIDED target in the world frame.

    Attributes:
        kind: "heading" (heading + speed), "position", "stop" or "coast" (HOLD / MANUAL).
        yaw: world heading, rad (kind "heading"). speed: m/s >= 0 (kind "heading").
        position: (2,) world metres (kind "position").
        time: vehicle clock when it was received, s.
    """

    kind: str
    yaw: float = 0.0
    speed: float = 0.0
    position: tuple[float, float] = (0.0, 0.0)
    time: float = 0.0


def wrap_pi(a: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


class GuidedController:
    """The heading and speed controllers of ArduPilot Rover (module docstring), one 50 Hz
    step at a time. State: the slewed desired speed and turn rate, the speed integrator and
    the last throttle."""

    def __init__(self, params: ArduRoverParams | None = None, vehicle: SitlRover | None = None):
        self.params = params or ArduRoverParams()
        self.vehicle = vehicle or SitlRover()
        self.desired_speed = 0.0
        self.desired_rate = 0.0
        self.rate = 0.0                         # the turn rate the rover follows (rate_tau)
        self.integrator = 0.0
        self.throttle = 0.0
        self.limited = False                   # the motor clipped or slewed the last throttle
        self.leg: tuple | None = None          # (destination, start point, past the start)

    def command(self, target: GuidedTarget, p: np.ndarray, yaw: float, speed: float,
                dt: float) -> tuple[float, float]:
        """(steering angle rad, longitudinal acceleration m/s^2) for the rover at ``p`` (2,),
        world ``yaw`` and forward ``speed`` under ``target``."""
        if target.kind == "coast":
            self.desired_speed, self.desired_rate, self.integrator = speed, 0.0, 0.0
            self.rate = 0.0
            return 0.0, self._motor(0.0, speed, dt)
        yaw_sp, speed_sp = yaw, 0.0
        if target.kind == "heading":
            yaw_sp, speed_sp = target.yaw, min(target.speed, self.params.WP_SPEED)
        elif target.kind == "position":
            yaw_sp, speed_sp = self._leg(np.asarray(target.position, float), p, yaw, speed)
        return self._steer(yaw_sp, yaw, speed, dt), self._speed(speed_sp, speed, dt)

    def _leg(self, dest: np.ndarray, p: np.ndarray, yaw: float, speed: float):
        """(heading, speed) of a position leg (module docstring): first straight on to its
        start point, then to ``dest``; stop within WP_RADIUS of it."""
        heading = np.array([math.cos(yaw), math.sin(yaw)])
        if self.leg is None or not np.allclose(self.leg[0], dest):
            start = p + heading * STOP_POINT_FACTOR * speed ** 2 / (2 * self._decel())
            self.leg = (dest.copy(), start, False)
        dest, start, past = self.leg
        if not past and (np.hypot(*(start - p)) < 0.5 or (start - p) @ heading < 0):
            self.leg = (dest, start, True)
            past = True
        to = (dest if past else start) - p
        d = float(np.hypot(*to))
        if past and d <= self.params.WP_RADIUS:
            return yaw, 0.0
        return (math.atan2(to[1], to[0]),                   # slowing to stop at each end
                min(self.params.WP_SPEED, math.sqrt(2 * self._decel() * d)))

    # ------------------------------------------------------------------ heading
    def _steer(self, yaw_sp: float, yaw: float, speed: float, dt: float) -> float:
        c = self.params
        err = wrap_pi(yaw_sp - yaw)
        rate_max, acc_max = math.radians(c.ATC_STR_RAT_MAX), math.radians(c.ATC_STR_ACC_MAX)
        rate = float(np.clip(c.ATC_STR_ANG_P * err, -rate_max, rate_max))
        no_overshoot = math.sqrt(2 * abs(err) * acc_max)
        rate = min(max(rate, -no_overshoot), no_overshoot)
        rate = min(max(rate, self.desired_rate - acc_max * dt), self.desired_rate + acc_max * dt)
        lateral = max(c.ATC_TURN_MAX_G * GRAVITY / max(abs(speed), 1e-6), math.radians(1.0))
        self.desired_rate = min(max(rate, -lateral), lateral)
        tau = self.vehicle.rate_tau
        self.rate += (self.desired_rate - self.rate) * (1.0 - math.exp(-dt / tau) if tau > 0
                                                        else 1.0)
        steer = math.atan(self.vehicle.wheel_base * self.rate / max(speed, 0.05))
        m = self.vehicle.max_wheel_turn
        return min(max(steer, -m), m)

    # ------------------------------------------------------------------ speed
    def _decel(self) -> float:
        c = self.params
        return c.ATC_DECEL_MAX if c.ATC_DECEL_MAX > 0 else c.ATC_ACCEL_MAX

    def _speed(self, speed_sp: float, speed: float, dt: float) -> float:
        c = self.params
        slower = abs(speed_sp) < abs(self.desired_speed)
        step = (self._decel() if slower else c.ATC_ACCEL_MAX) * dt
        self.desired_speed = min(max(speed_sp, self.desired_speed - step),
                                 self.desired_speed + step)
        if speed_sp == 0.0 and self.desired_speed == 0.0 and speed < c.ATC_STOP_SPEED:
            self.integrator = 0.0                        # stopped: the stop controller idles
            return self._motor(0.0, speed, dt)
        err = self.desired_speed - speed
        if not self.limited or self.integrator * err < 0:   # no wind-up at the motor's limit
            self.integrator = min(max(self.integrator + c.ATC_SPEED_I * err * dt,
                                      -c.ATC_SPEED_IMAX), c.ATC_SPEED_IMAX)
        ff = self.desired_speed * (c.CRUISE_THROTTLE / 100.0) / c.CRUISE_SPEED
        return self._motor(ff + c.ATC_SPEED_P * err + self.integrator, speed, dt)

    def _motor(self, throttle: float, speed: float, dt: float) -> float:
        """Slew and clip the asked ``throttle`` (``limited``: whether that changed it); SITL's
        motor gives the acceleration."""
        slew = self.params.MOT_SLEWRATE / 100.0 * dt
        out = min(max(throttle, self.throttle - slew, -1.0), self.throttle + slew, 1.0)
        self.throttle, self.limited = out, out != throttle
        v = self.vehicle
        return v.max_accel * (out * v.max_speed - speed) / v.max_speed


# ============================================================================ parameter files
def read_parm(path) -> dict:
    """An ArduPilot parameter file (``NAME VALUE`` per line, ``#`` comments, commas allowed as
    in MAVProxy's files) as ``{name: float}``; a line that is not a name and a number is a
    ``ValueError`` naming the file and the line."""
    params = {}
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            text = line.split("#", 1)[0].replace(",", " ").strip()
            if not text:
                continue
            parts = text.split()
            try:
                if len(parts) != 2:
                    raise ValueError
                params[parts[0]] = float(parts[1])
            except ValueError:
                raise ValueError(f"{path}:{n}: expected 'NAME VALUE', got {line.strip()!r}"
                                 ) from None
    return params


def params_from(values: dict, base: ArduRoverParams | None = None) -> ArduRoverParams:
    """``base`` (default: rover.parm's values) with the fields of :class:`ArduRoverParams`
    that ``values`` holds; the other names are ignored (an autopilot has hundreds)."""
    base = base or ArduRoverParams()
    known = {k: float(v) for k, v in values.items() if k in ArduRoverParams.__annotations__}
    return dataclasses.replace(base, **known)


# ============================================================================ the client's side
def aim_point(traj, t: float, position: np.ndarray, aim_time: float,
              aim_distance: float) -> np.ndarray:
    """(2,) the point of ``traj`` the heading aims at: ``aim_time`` s after ``t``, moved on in
    0.1 s steps until it is ``aim_distance`` m from ``position`` (2,) (or the trajectory ends,
    or 10 s more of it have passed)."""
    T = float(traj.duration)
    tau = min(t + aim_time, T)
    q = np.asarray(traj.position(tau), dtype=float).reshape(2)
    for _ in range(100):                  # at most 10 s on: a plan that stands still ends
        if tau >= T or np.hypot(*(q - position)) >= aim_distance:
            break
        tau = min(tau + 0.1, T)
        q = np.asarray(traj.position(tau), dtype=float).reshape(2)
    return q


@dataclass(frozen=True)
class HeadingTargetConfig:
    """How a trajectory becomes heading + speed targets (the MAVLink client's defaults)."""

    aim_time: float = 0.6
    """Seconds ahead on the plan of the point the heading aims at (1 s cut the corners of dense
    maps' plans: ``docs/vehicle.md``)."""
    aim_distance: float = 0.6
    """The aim point is at least this far (m) ahead, unless the plan ends first."""
    velocity_lead: float = 0.33
    """Seconds ahead the planned speed is read (the env's speed feed-forward lead)."""
    speed_gain: float = 2.0
    """Commanded speed += speed_gain * (planned speed - measured speed)."""
    max_speed: float = 4.5
    """The client's clamp on every commanded speed, m/s."""
    period: float = 0.05
    """Seconds between two targets (the client streams at 20 Hz)."""


def heading_target(traj, t: float, position, yaw: float, speed: float,
                   config: HeadingTargetConfig) -> tuple[float, float] | None:
    """The heading (world rad) and speed (m/s) to send at ``t`` s into ``traj`` for a rover at
    ``position`` (2,) with heading ``yaw`` and ``speed``; None: stop (the end of the plan is
    reached or behind, or the speed to send is below 0.05 m/s).

    Heading: from the rover to :func:`aim_point`. Speed: ``|v_ref(t + lead)| + speed_gain
    (|v_ref(t)| - speed)``, at least 0 and at most ``max_speed``."""
    T = float(traj.duration)
    t = min(max(float(t), 0.0), T)
    position = np.asarray(position, dtype=float).reshape(2)
    s_now = float(np.hypot(*np.asarray(traj.velocity(t), dtype=float).reshape(2)))
    s_lead = float(np.hypot(*np.asarray(traj.velocity(min(t + config.velocity_lead, T)))))
    command = max(s_lead + config.speed_gain * (s_now - speed), 0.0)
    to_aim = aim_point(traj, t, position, config.aim_time, config.aim_distance) - position
    dist = float(np.hypot(*to_aim))
    ahead = np.array([math.cos(yaw), math.sin(yaw)])
    past_end = dist < config.aim_distance and to_aim @ ahead < 0   # the end is behind us
    if t >= T or command < 0.05 or dist < 1e-3 or past_end:
        return None
    return math.atan2(to_aim[1], to_aim[0]), min(command, config.max_speed)


# ============================================================================ the tracker
class GuidedTracker:
    """A trajectory followed as on the vehicle: :func:`heading_target` every
    ``target.period`` s (the client), :class:`GuidedController` every step (the autopilot).
    The interface of ``control.PathTracker``: :meth:`set_path`, :meth:`command`, ``clock``.
    """

    def __init__(self, dt: float, params: ArduRoverParams | None = None,
                 vehicle: SitlRover | None = None, target: HeadingTargetConfig | None = None):
        self.dt = dt
        self.controller = GuidedController(params, vehicle)
        self.target_config = target or HeadingTargetConfig()
        self.path = None
        self.clock = 0.0
        self.target: GuidedTarget | None = None   # the target the autopilot acts on
        self._next_target = 0.0
        self._time = 0.0                          # s since the tracker was made
        self._sent: list = []                     # (time, target) not yet acted on

    def set_path(self, trajectory) -> None:
        """Follow ``trajectory`` (``position(t)``, ``velocity(t)``, ``duration``) from now:
        its time 0 is now, and the next target is computed at once."""
        self.path, self.clock, self._next_target = trajectory, 0.0, 0.0

    def command(self, state) -> tuple[float, float, dict]:
        """(steering rad, acceleration m/s^2, debug dict) for the rover ``state`` (its ``p``,
        ``yaw``, ``v`` are read); with no trajectory, a stop on the current heading."""
        if self.clock >= self._next_target - 1e-9:
            self._sent.append((self._time, self._target(state)))
            self._next_target += self.target_config.period
        while self._sent and self._sent[0][0] <= self._time - self.controller.vehicle.delay + 1e-9:
            self.target = self._sent.pop(0)[1]
        if self.target is None:
            self.target = GuidedTarget("heading", yaw=state.yaw, speed=0.0)
        self.clock += self.dt
        self._time += self.dt
        steer, accel = self.controller.command(self.target, state.p, state.yaw, state.v,
                                               self.dt)
        return steer, accel, {"speed_sp": self.target.speed, "yaw_sp": self.target.yaw}

    def _target(self, state) -> GuidedTarget:
        aim = None if self.path is None else heading_target(
            self.path, self.clock, state.p, state.yaw, state.v, self.target_config)
        if aim is None:
            return GuidedTarget("heading", yaw=state.yaw, speed=0.0)
        return GuidedTarget("heading", yaw=aim[0], speed=aim[1])


# ============================================================================ the planner's limits
def plan_caps(speed_limit: float | None, accel: float | None, decel: float | None,
              sensing_range: float | None, accel_share: float = 0.75,
              sensing_margin: float = 1.5) -> tuple[float, float]:
    """(v cap m/s, a cap m/s^2) of the plans on an autopilot with a speed limit
    (``WP_SPEED``), an acceleration ramp (``ATC_ACCEL_MAX``) and a deceleration ramp
    (``ATC_DECEL_MAX``, already resolved: 0 means as the acceleration): no faster than the
    limit, no harder than ``accel_share`` of the ramp, and slow enough to stop within the
    sensing range (less ``sensing_margin``) at ``accel_share`` of the deceleration, ``v <=
    sqrt(2 share decel (range - margin))``. None: that limit is unknown (no cap from it).

    The share: the autopilot's speed target ramps at exactly its limit and its speed loop lags
    behind, so a plan at the limit arrives too fast (on SITL a 1 m/s^2 plan entered the goal at
    1.5 m/s and overshot by 0.6 m)."""
    v = speed_limit if speed_limit else math.inf
    a = accel_share * accel if accel else math.inf
    if decel and sensing_range:
        reach = max(sensing_range - sensing_margin, 0.5)
        v = min(v, math.sqrt(2 * accel_share * decel * reach))
    return v, a


def ardupilot_caps(params: ArduRoverParams, sensing_range: float | None,
                   accel_share: float = 0.75, sensing_margin: float = 1.5
                   ) -> tuple[float, float]:
    """:func:`plan_caps` of an ArduPilot Rover with ``params`` (ATC_DECEL_MAX 0: as
    ATC_ACCEL_MAX)."""
    decel = params.ATC_DECEL_MAX if params.ATC_DECEL_MAX > 0 else params.ATC_ACCEL_MAX
    return plan_caps(params.WP_SPEED, params.ATC_ACCEL_MAX, decel, sensing_range,
                     accel_share, sensing_margin)
