"""How a simulated autopilot reads one SET_POSITION_TARGET_LOCAL_NED (``ugvlearn simrover``).

Read :func:`interpret` first (each autopilot's rules: which masks it takes, what overrides what),
then :func:`guided_target` (ArduPilot's GUIDED reading, for
:mod:`ugvlearn.guided`) and :func:`target_path` (PX4: a setpoint as the path
the env's L1 tracker follows).

Setpoint following (how a setpoint becomes a :class:`world.Path` for the L1 tracker):

* position + velocity (+ acceleration, PX4): the points ``p + v tau + a_perp tau^2 / 2`` for
  tau in [0, ``lookahead``] s (a_perp: the acceleration across v, i.e. the curvature) plus 1 m
  straight on, at the speed ``|v| + along_track_gain * (p - rover) . v_hat`` (like PX4's
  rover position control, no acceleration feed-forward: the client leads the velocity
  instead); with ``v = 0`` a hold: stop within ``position_tolerance`` of ``p``, else creep
  there;
* velocity only: a straight path from the rover along ``v`` at speed ``|v|``;
* position only: a straight path from the rover to ``p`` at ``wp_speed``, slowing to stop there.

``config`` below is a :class:`ugvlearn.autopilot.simrover.vehicle.SimRoverConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ugvlearn import guided, world
from ugvlearn.autopilot.mavlink import protocol


@dataclass(frozen=True)
class Target:
    """What the vehicle was told to do by one SET_POSITION_TARGET_LOCAL_NED (world frame).

    Attributes:
        kind: "track" (position + velocity), "velocity" or "position".
        position, velocity, acceleration: (2,) world, SI units (unused ones zero).
        time: vehicle clock of receipt, s.
    """

    kind: str
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    time: float


def interpret(msg, autopilot: int, now: float) -> tuple[Target | None, str | None]:
    """Apply the autopilot's setpoint rules to one SET_POSITION_TARGET_LOCAL_NED.

    Both: only MAV_FRAME_LOCAL_NED. ArduPilot: a mask that does not ignore the acceleration is
    rejected ("set ACC_IGNORE in mask"); a position overrides a velocity. PX4: position +
    velocity (+ acceleration) is tracked; position only / velocity only as below.
    Returns (target, None) or (None, reason).
    """
    if msg.coordinate_frame != protocol.FRAME_LOCAL_NED:
        return None, f"setpoint frame {msg.coordinate_frame} unsupported (use LOCAL_NED)"
    m = msg.type_mask
    use_pos, use_vel = not m & protocol.IGNORE_POS, not m & protocol.IGNORE_VEL
    use_acc = not m & protocol.IGNORE_ACC
    p = protocol.ned_to_world([msg.x, msg.y])
    v = protocol.ned_to_world([msg.vx, msg.vy]) if use_vel else np.zeros(2)
    a = protocol.ned_to_world([msg.afx, msg.afy]) if use_acc else np.zeros(2)
    if not (np.all(np.isfinite(p)) or not use_pos) or not np.all(np.isfinite(v)):
        return None, "setpoint with NaN fields"
    if autopilot == protocol.AUTOPILOT_ARDUPILOT:
        return guided_target(m, p, v, msg.yaw, now)
    if use_pos and use_vel:
        return Target("track", p, v, a, now), None
    if use_pos:
        return Target("position", p, np.zeros(2), np.zeros(2), now), None
    if use_vel:
        return Target("velocity", np.zeros(2), v, np.zeros(2), now), None
    return None, "setpoint with neither position nor velocity"


def guided_target(mask: int, p: np.ndarray, v: np.ndarray, yaw_ned: float, now: float
                  ) -> tuple[guided.GuidedTarget | None, str | None]:
    """ArduPilot Rover's reading of one SET_POSITION_TARGET_LOCAL_NED (``p``, ``v`` (2,)
    world): a mask that does not ignore the acceleration is refused ("set ACC_IGNORE in
    mask"); a position overrides the velocity; a velocity is a heading + speed target whose
    heading is the velocity's direction, or the yaw field if the mask uses it (a zero velocity
    alone points north)."""
    use_pos, use_vel = not mask & protocol.IGNORE_POS, not mask & protocol.IGNORE_VEL
    if (mask & protocol.IGNORE_ACC) != protocol.IGNORE_ACC:
        return None, "set ACC_IGNORE in mask"
    if use_pos:
        return guided.GuidedTarget("position", position=(float(p[0]), float(p[1])),
                                      time=now), None
    if use_vel:
        yaw = (protocol.ned_yaw_to_world(yaw_ned) if not mask & protocol.IGNORE_YAW
               else math.atan2(v[1], v[0]) if np.any(v) else math.pi / 2)
        return guided.GuidedTarget("heading", yaw=yaw, speed=float(np.hypot(*v)), time=now), None
    return None, "setpoint with neither position nor velocity"


def target_path(target: Target, rover_p: np.ndarray, config,
                brake: float) -> world.Path | None:
    """The :class:`world.Path` the L1 tracker follows for ``target`` (module docstring)."""
    v, p = target.velocity, target.position
    speed = float(np.hypot(*v))
    if target.kind == "velocity":
        if speed < 1e-3:
            return None
        end = rover_p + v / speed * max(speed * config.lookahead, 1.0)
        return world.Path(np.stack([rover_p, end]), np.array([speed, speed]))
    if target.kind == "position":
        d = float(np.hypot(*(p - rover_p)))
        if d < config.position_tolerance:
            return None
        s = min(config.wp_speed, math.sqrt(2 * 0.5 * brake * d))
        return world.Path(np.stack([rover_p, p]), np.array([s, 0.0]))
    # "track": position + velocity (+ acceleration) feed-forward
    if speed < 1e-3:
        d = float(np.hypot(*(p - rover_p)))
        if d < config.position_tolerance:
            return None
        s = min(config.along_track_gain * d, config.wp_speed)
        return world.Path(np.stack([rover_p, p]), np.array([s, 0.0]))
    tau = np.linspace(0.0, config.lookahead, 6)
    v_hat = v / speed
    a = target.acceleration
    a_perp = a - float(a @ v_hat) * v_hat          # across v: the curvature of the path
    pts = p[None, :] + v[None, :] * tau[:, None] + 0.5 * a_perp[None, :] * tau[:, None] ** 2
    tail = pts[-1] - pts[-2]                       # go on 1 m so L1 never runs off the end
    pts = np.vstack([pts, pts[-1] + tail / max(float(np.hypot(*tail)), 1e-9)])
    along = float((p - rover_p) @ v_hat)           # how far the rover lags the setpoint
    s = max(speed + config.along_track_gain * along, 0.0)
    return world.Path(pts, np.full(len(pts), s))
