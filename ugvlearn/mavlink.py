"""A tiny MAVLink 2 client that drives a ground rover (PX4 or ArduPilot) along a trajectory.

This replaces the paper's PX4-ROS2 / XRCE-DDS bridge (``paper.txt`` IV-C). It knows nothing of
the world, the planner or the policy: it takes any trajectory object with ``.position(t)``,
``.velocity(t)`` (each (2,) or (k, 2) in the world frame, metres and m/s), optionally
``.acceleration(t)``, and ``.duration`` (s), and streams it as SET_POSITION_TARGET_LOCAL_NED.
The same client drives ``ugvlearn simrover`` and a real autopilot (it is checked against
ArduPilot Rover SITL: ``tests/test_ardupilot_sitl.py``). Read first: :func:`trajectory_setpoint`
(what is sent), then :class:`RoverClient` (how, and how it stops).

Frames -- the one place where NED and the world frame meet
----------------------------------------------------------
MAVLink's MAV_FRAME_LOCAL_NED is x north, y east, z down, yaw 0 = north, positive clockwise.
ugvlearn's world frame is x east, y north (ENU in the plane), yaw counter-clockwise from east.
With the same origin (the vehicle's local / EKF origin):

    x_world = y_ned (east)          y_world = x_ned (north)
    yaw_world = pi/2 - yaw_ned      yaw_rate_world = -yaw_rate_ned

Every conversion goes through :func:`ned_to_world` / :func:`world_to_ned` (positions, velocities
and accelerations alike: a swap of the two axes) and :func:`ned_yaw_to_world` /
:func:`world_yaw_to_ned`.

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

Limits the autopilot imposes
----------------------------
ArduPilot caps GUIDED speed at ``WP_SPEED`` and ramps its speed target at ``ATC_ACCEL_MAX``
(1 m/s^2 by default; ``ATC_DECEL_MAX`` when slowing, if set), turns at most
``ATC_STR_RAT_MAX`` and ``ATC_TURN_MAX_G``; PX4's rover modules have ``RO_SPEED_LIM``,
``RO_ACCEL_LIM``, ``RO_DECEL_LIM`` and ``RO_YAW_RATE_LIM``. :meth:`RoverClient.read_limits`
reads them; the deploy loop plans within them.

Safety (client side)
--------------------
* every setpoint goes through :func:`apply_limits`: speed clamp to ``max_speed`` and a
  rectangular geofence;
* a watchdog in the I/O thread: LOCAL_POSITION_NED / ATTITUDE older than
  ``telemetry_timeout`` (0.5 s), no vehicle HEARTBEAT for ``heartbeat_timeout``, a TCP link
  closed by the vehicle, or the rover outside the geofence -> :attr:`RoverClient.fault` holds
  a clear message, every blocking call raises :class:`SafetyStop`, and the stop sequence
  starts;
* the **stop sequence** (:meth:`RoverClient.stop_and_disarm`, also what the watchdog runs), in
  the I/O thread so that it goes on whatever the caller does: stream a zero velocity until the
  rover is below ``stop_speed`` (or for the braking time at the autopilot's deceleration), then
  command HOLD until the heartbeat shows it, then disarm until the heartbeat shows it --
  retrying (and reconnecting a lost TCP link) until ``stop_deadline``. Its
  :class:`StopReport` says what was confirmed;
* leaving a ``with RoverClient(...)`` block by an exception (including Ctrl-C) runs it.

Vehicle-side failsafes that back the client up (set them before a real drive)
-----------------------------------------------------------------------------
* PX4: ``COM_OF_LOSS_T`` (1 s) without setpoints in OFFBOARD -> ``COM_OBL_RC_ACT``
  (5 = Hold, 7 = Disarm); ``COM_RCL_EXCEPT = 4`` lets OFFBOARD run without an RC link.
* ArduPilot Rover: heading + speed GUIDED targets time out after 3 s and the rover stops (but
  stays GUIDED and armed); ``FS_GCS_ENABLE = 1`` (default 0!) with ``FS_GCS_TIMEOUT`` (5 s)
  and ``FS_ACTION = 2`` (Hold) stops it when our heartbeat disappears.

:meth:`RoverClient.check_failsafes` reads these parameters and warns about weak settings.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")                  # before pymavlink.mavutil: MAVLink 2
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":        # mavutil imported earlier as v1
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

log = logging.getLogger("ugvlearn.mavlink")

# ------------------------------------------------------------------------------ constants
AUTOPILOT_ARDUPILOT = 3
"""MAV_AUTOPILOT_ARDUPILOTMEGA."""
AUTOPILOT_INVALID = 8
"""MAV_AUTOPILOT_INVALID: a GCS or another non-vehicle component."""
AUTOPILOT_PX4 = 12
"""MAV_AUTOPILOT_PX4."""
TYPE_GCS = 6
"""MAV_TYPE_GCS (our identity)."""
TYPE_GROUND_ROVER = 10
"""MAV_TYPE_GROUND_ROVER."""
ARMED_FLAG = 128
"""MAV_MODE_FLAG_SAFETY_ARMED in HEARTBEAT.base_mode."""
CUSTOM_MODE_FLAG = 1
"""MAV_MODE_FLAG_CUSTOM_MODE_ENABLED."""
FRAME_LOCAL_NED = 1
"""MAV_FRAME_LOCAL_NED."""

CMD_ARM_DISARM = 400
CMD_DO_SET_MODE = 176
CMD_SET_MESSAGE_INTERVAL = 511
MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT = 30, 32, 33
MSG_SYS_STATUS, MSG_OBSTACLE_DISTANCE = 1, 330

# SET_POSITION_TARGET_LOCAL_NED.type_mask: a set bit means "ignore this field".
IGNORE_POS, IGNORE_VEL, IGNORE_ACC = 1 | 2 | 4, 8 | 16 | 32, 64 | 128 | 256
IGNORE_FORCE, IGNORE_YAW, IGNORE_YAW_RATE = 512, 1024, 2048
MASK_POS_VEL_ACC = IGNORE_YAW | IGNORE_YAW_RATE                              # 3072
MASK_POS_VEL = MASK_POS_VEL_ACC | IGNORE_ACC                                 # 3520
MASK_POS = MASK_POS_VEL | IGNORE_VEL                                         # 3576
MASK_VEL = IGNORE_POS | IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE            # 3527
MASK_VEL_YAW = IGNORE_POS | IGNORE_ACC | IGNORE_YAW_RATE                     # 2503

PX4_MODES: dict[str, tuple[int, int]] = {"manual": (1, 0), "hold": (4, 3), "offboard": (6, 0)}
"""PX4 (main mode, sub mode): MANUAL, AUTO.LOITER (hold), OFFBOARD."""
ARDUPILOT_MODES: dict[str, int] = {"manual": 0, "hold": 4, "auto": 10, "rtl": 11, "guided": 15}
"""ArduPilot Rover custom mode numbers."""
AUTOPILOT_NAMES = {AUTOPILOT_PX4: "px4", AUTOPILOT_ARDUPILOT: "ardupilot"}
LIMIT_PARAMS_ARDUPILOT = ("WP_SPEED", "ATC_ACCEL_MAX", "ATC_DECEL_MAX", "ATC_STR_RAT_MAX",
                          "ATC_TURN_MAX_G")
"""ArduPilot Rover's speed (m/s), acceleration, deceleration (m/s^2), turn-rate (deg/s) and
lateral-acceleration (g) limits, in that order (:meth:`RoverClient.read_limits`)."""
LIMIT_PARAMS_PX4 = ("RO_SPEED_LIM", "RO_ACCEL_LIM", "RO_DECEL_LIM", "RO_YAW_RATE_LIM")
"""PX4's rover modules' (v1.15 and later) speed, acceleration, deceleration and yaw-rate
limits, in the same units."""
INT_PARAM_TYPES = (1, 2, 3, 4, 5, 6)
"""MAV_PARAM_TYPE_UINT8 ... INT32: PX4 sends these bytewise in PARAM_VALUE's float."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT.custom_mode for a (main, sub) mode: ``main << 16 | sub << 24``."""
    return (int(main) << 16) | (int(sub) << 24)


def custom_mode_for(autopilot: int, mode: str) -> int:
    """The HEARTBEAT.custom_mode that confirms ``mode`` ("hold", "offboard", "guided", ...)."""
    if autopilot == AUTOPILOT_PX4:
        return px4_custom_mode(*PX4_MODES[mode])
    return ARDUPILOT_MODES[mode]


def mode_name(autopilot: int, custom_mode: int) -> str:
    """Name of a HEARTBEAT.custom_mode ("hold", "offboard", "guided", ...; else "mode<N>")."""
    for name in (PX4_MODES if autopilot == AUTOPILOT_PX4 else ARDUPILOT_MODES):
        if custom_mode_for(autopilot, name) == custom_mode:
            return name
    return f"mode{custom_mode}"


# ------------------------------------------------------------------- frames (NED <-> world)
def ned_to_world(ne) -> np.ndarray:
    """(..., 2) [north, east] (position, velocity or acceleration) -> (..., 2) world [x, y]
    = [east, north]."""
    return np.asarray(ne, dtype=float)[..., ::-1].copy()


def world_to_ned(xy) -> np.ndarray:
    """(..., 2) world [x (east), y (north)] -> (..., 2) [north, east]."""
    return np.asarray(xy, dtype=float)[..., ::-1].copy()


def wrap_angle(a: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def ned_yaw_to_world(yaw_ned: float) -> float:
    """NED yaw (0 = north, clockwise) -> world yaw (0 = east, counter-clockwise), radians."""
    return wrap_angle(math.pi / 2 - yaw_ned)


def world_yaw_to_ned(yaw: float) -> float:
    """World yaw -> NED yaw (its own inverse), radians."""
    return wrap_angle(math.pi / 2 - yaw)


# --------------------------------------------------------------------------- data types
class MavlinkError(RuntimeError):
    """Anything that went wrong talking to the vehicle."""


class LinkError(MavlinkError):
    """The link could not be opened (refused, no such device, address in use) or was lost."""


class NoHeartbeatError(LinkError):
    """No vehicle HEARTBEAT (or no position telemetry) arrived within the timeout."""


class NotARoverError(MavlinkError):
    """The vehicle is not a ground rover on a supported autopilot (we refuse to drive it)."""


class CommandError(MavlinkError):
    """A command was not acknowledged, was refused, or its effect was not confirmed.

    Attributes: ``result`` the MAV_RESULT name (None: no answer), ``reason`` what the vehicle
    said in STATUSTEXT around the refusal (e.g. "PreArm: AHRS: not using configured AHRS
    type"), or "".
    """

    def __init__(self, message: str, result: str | None = None, reason: str = ""):
        super().__init__(message + (f": {reason}" if reason else ""))
        self.result, self.reason = result, reason


class SafetyStop(MavlinkError):
    """The watchdog stopped the rover (stale telemetry, lost heartbeat or link, geofence)."""


@dataclass(frozen=True)
class ClientConfig:
    """How the client talks to the vehicle and keeps it safe."""

    source_system: int = 255
    """Our MAVLink system id (255: a GCS)."""
    source_component: int = 190
    """Our component id (190: MAV_COMP_ID_MISSIONPLANNER)."""
    system_id: int | None = None
    """Talk only to this vehicle (None: the first vehicle heard, refused if not a rover)."""
    baud: int = 57600
    """Serial baud rate (serial connection strings only)."""
    heartbeat_period: float = 1.0
    """Seconds between two of our HEARTBEATs (1 Hz)."""
    connect_timeout: float = 10.0
    """Seconds to wait for the vehicle's first HEARTBEAT and first telemetry."""
    heartbeat_timeout: float = 3.0
    """The vehicle counts as lost when its last HEARTBEAT is older than this (s)."""
    telemetry_timeout: float = 0.5
    """LOCAL_POSITION_NED / ATTITUDE older than this (s) while driving -> stop."""
    telemetry_rate: float = 20.0
    """Requested LOCAL_POSITION_NED and ATTITUDE rate in Hz."""
    obstacle_rate: float = 10.0
    """Requested OBSTACLE_DISTANCE rate in Hz (0: do not request)."""
    setpoint_rate: float = 20.0
    """SET_POSITION_TARGET_LOCAL_NED rate in Hz (>= 10)."""
    offboard_prestream: float = 1.2
    """PX4: seconds of setpoints streamed before switching to OFFBOARD (PX4 wants >= 1 s)."""
    ack_timeout: float = 1.0
    """Seconds to wait for one COMMAND_ACK."""
    command_retries: int = 3
    """Attempts per command (the confirmation field counts them)."""
    mode_timeout: float = 3.0
    """Seconds to wait for the heartbeat to confirm a mode or the armed state."""
    max_speed: float = 4.5
    """Speed clamp on every setpoint in m/s (the paper's largest v_max)."""
    geofence: tuple[float, float, float, float] | None = None
    """(x_min, x_max, y_min, y_max) world metres; setpoints are kept inside; None: no fence."""
    velocity_lead: float = 0.33
    """Seconds ahead at which the plan's speed is read (feed-forward; the env tracker's)."""
    aim_time: float = 1.0
    """ArduPilot: seconds ahead on the plan of the point the heading aims at."""
    aim_distance: float = 1.0
    """ArduPilot: the aim point is at least this far (m) ahead, unless the plan ends first."""
    speed_gain: float = 2.0
    """ArduPilot: commanded speed += speed_gain * (planned speed - measured speed)."""
    stop_speed: float = 0.1
    """The rover counts as stopped below this speed in m/s."""
    brake_decel: float = 1.0
    """Deceleration (m/s^2) assumed for the braking time when the autopilot gives none."""
    stop_deadline: float = 15.0
    """Seconds the stop sequence keeps trying to get HOLD and disarm confirmed."""


@dataclass(frozen=True)
class AutopilotLimits:
    """Limits the autopilot puts on what it is asked (None: not known).

    Attributes:
        speed: m/s (ArduPilot WP_SPEED). accel: m/s^2 (ATC_ACCEL_MAX). decel: m/s^2
        (ATC_DECEL_MAX, or ATC_ACCEL_MAX when that is 0). turn_rate: rad/s (ATC_STR_RAT_MAX).
        lateral: m/s^2 (ATC_TURN_MAX_G * g). params: the raw values read, by name.
    """

    speed: float | None = None
    accel: float | None = None
    decel: float | None = None
    turn_rate: float | None = None
    lateral: float | None = None
    params: dict = field(default_factory=dict)

    def describe(self) -> str:
        """One line: what was read."""
        if not self.params:
            return "no limits read"
        unit = dict(zip(LIMIT_PARAMS_ARDUPILOT, (" m/s", " m/s^2", " m/s^2", " deg/s", " g")))
        unit.update(zip(LIMIT_PARAMS_PX4, (" m/s", " m/s^2", " m/s^2", " deg/s")))
        return ", ".join(f"{k} {'?' if v is None else f'{v:g}'}{unit.get(k, '')}"
                         for k, v in self.params.items())


@dataclass
class StopSequence:
    """The state of a running stop sequence (:meth:`RoverClient.stop_and_disarm`), monotonic
    seconds.

    Brake: stream a zero velocity until the speed is below ``stop_speed`` or ``brake_until``
    (the braking time at ``decel`` plus 1.5 s). While telemetry is stale nothing else is
    sent until ``blind_after`` (at least half the ``stop_deadline``): commands to a frozen
    vehicle wait in its socket, and a HOLD processed on waking would let it coast; when
    telemetry returns, the braking time starts again from the speed then. Hold, then disarm:
    the command every 0.5 s until a heartbeat after the phase began shows it.
    """

    reason: str
    """Why the stop began."""
    start: float
    """When it began."""
    decel: float
    """The autopilot's deceleration (m/s^2) the braking time is reckoned with."""
    brake_until: float
    """Give up waiting for a standstill then (fresh telemetry)."""
    blind_after: float
    """Command HOLD then even without telemetry."""
    phase_start: float
    """When the current phase began."""
    phase: str = "brake"
    """"brake", "hold" or "disarm"."""
    next_command: float = 0.0
    """When the next HOLD / disarm command is due."""
    was_fresh: bool = True
    """Telemetry was fresh at the last step."""
    stopped: bool | None = None
    """The speed was seen below ``stop_speed`` (None: no telemetry to tell)."""
    hold: bool = False
    """The heartbeat showed HOLD."""


@dataclass
class StopReport:
    """What the stop sequence achieved.

    Attributes:
        reason: why it began ("requested", or the watchdog's fault).
        stopped: the speed was seen below ``stop_speed`` (None: no telemetry to tell).
        hold: the heartbeat showed HOLD. disarmed: the heartbeat showed disarmed.
        seconds: from its start to its end.
    """

    reason: str
    stopped: bool | None = None
    hold: bool = False
    disarmed: bool = False
    seconds: float = 0.0

    @property
    def confirmed(self) -> bool:
        """HOLD and disarm both confirmed by the vehicle."""
        return self.hold and self.disarmed

    def describe(self) -> str:
        """One line for a user."""
        if self.confirmed:
            return f"stopped, HOLD and disarm confirmed by the vehicle after {self.seconds:.1f} s"
        missing = [w for w, ok in (("HOLD", self.hold), ("disarm", self.disarmed)) if not ok]
        return (f"{' and '.join(missing)} NOT confirmed within {self.seconds:.1f} s: the rover "
                "may still be armed (ArduPilot stops by itself 3 s after the last target; "
                "PX4 after COM_OF_LOSS_T)")


@dataclass(frozen=True)
class VehicleState:
    """The vehicle's state in the world frame, stamped with the client's monotonic clock.

    Attributes:
        time: ``time.monotonic()`` when the last LOCAL_POSITION_NED arrived, s.
        position: (2,) [x east, y north] in metres (local origin).
        velocity: (2,) world velocity in m/s.
        yaw: heading in radians, counter-clockwise from east.
        yaw_rate: d(yaw)/dt in rad/s (counter-clockwise positive).
        attitude_time: ``time.monotonic()`` of the last ATTITUDE, s.
        boot_ms: the vehicle's time_boot_ms of the position sample.
    """

    time: float
    position: np.ndarray
    velocity: np.ndarray
    yaw: float
    yaw_rate: float
    attitude_time: float
    boot_ms: int = 0

    @property
    def speed(self) -> float:
        """Ground speed in m/s."""
        return float(np.hypot(*self.velocity))


@dataclass(frozen=True)
class ObstacleScan:
    """One OBSTACLE_DISTANCE message in metres and radians.

    Attributes:
        time: ``time.monotonic()`` on receipt, s.
        distances: (72,) metres; ``inf`` where nothing was seen, ``nan`` where unknown.
        angles: (72,) body-frame angles in radians, clockwise from forward (FRD).
        max_distance: sensor range in metres.
    """

    time: float
    distances: np.ndarray
    angles: np.ndarray
    max_distance: float

    def hits_world(self, position: np.ndarray, yaw: float) -> np.ndarray:
        """(k, 2) world positions of the seen obstacles, for a rover at ``position`` (2,)
        with world ``yaw``. A body angle theta (clockwise) is world direction yaw - theta."""
        ok = np.isfinite(self.distances)
        ang = yaw - self.angles[ok]
        d = self.distances[ok]
        return np.asarray(position)[None, :] + d[:, None] * np.column_stack(
            [np.cos(ang), np.sin(ang)])


def parse_obstacle_distance(msg, now: float) -> ObstacleScan:
    """OBSTACLE_DISTANCE (distances in cm; max+1 = nothing; 65535 = unknown) -> ObstacleScan."""
    raw = np.asarray(msg.distances, dtype=float)
    inc = msg.increment_f if msg.increment_f > 0 else float(msg.increment)
    angles = np.radians(msg.angle_offset + inc * np.arange(len(raw)))
    d = raw / 100.0
    d[raw > msg.max_distance] = np.inf
    d[raw == 65535] = np.nan
    d[raw < msg.min_distance] = np.nan
    return ObstacleScan(now, d, angles, msg.max_distance / 100.0)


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
    rover position control (``paper.txt``'s GND_* parameters, and ``simrover``'s PX4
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


def aim_point(traj, t: float, position: np.ndarray, config: ClientConfig) -> np.ndarray:
    """(2,) the point of ``traj`` the heading aims at: ``aim_time`` s after ``t``, moved on in
    0.1 s steps until it is ``aim_distance`` m from ``position`` (or the trajectory ends)."""
    T = float(traj.duration)
    tau = min(t + config.aim_time, T)
    q = np.asarray(traj.position(tau), dtype=float).reshape(2)
    while tau < T and np.hypot(*(q - position)) < config.aim_distance:
        tau = min(tau + 0.1, T)
        q = np.asarray(traj.position(tau), dtype=float).reshape(2)
    return q


def trajectory_setpoint(form: str, traj, t: float, state, config: ClientConfig) -> Setpoint:
    """The setpoint at time ``t`` (s since the trajectory's start) in ``form``
    (:data:`FORM_TRAJECTORY` or :data:`FORM_HEADING`, see :func:`setpoint_form`), with
    ``state`` the rover's measured :class:`VehicleState` (``position``, ``speed``, ``yaw``).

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
    if form == FORM_HEADING:
        speed = max(s_lead + config.speed_gain * (s_now - state.speed), 0.0)
        to_aim = aim_point(traj, t, position, config) - position
        dist = float(np.hypot(*to_aim))
        heading = np.array([math.cos(state.yaw), math.sin(state.yaw)])
        past_end = dist < config.aim_distance and to_aim @ heading < 0   # end behind us
        if t >= T or speed < 0.05 or dist < 1e-3 or past_end:
            return stop_setpoint(position, state.yaw)
        return Setpoint(MASK_VEL, p, to_aim / dist * speed)
    if t >= T or s_lead < 0.05:
        return stop_setpoint(position, state.yaw)
    direction = v_now / s_now if s_now > 1e-3 else np.zeros(2)
    acc = getattr(traj, "acceleration", None)
    a = np.zeros(2) if acc is None else np.asarray(acc(t), dtype=float).reshape(2)
    return Setpoint(MASK_POS_VEL_ACC, p, direction * s_lead, a)


def apply_limits(sp: Setpoint, config: ClientConfig) -> Setpoint:
    """Speed clamp and geofence on one setpoint.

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

    Has the duck-typed trajectory interface: ``position(t)``, ``velocity(t)``,
    ``acceleration(t)`` (each (2,) world, SI units) and ``duration`` (s).

    Attributes:
        start: (2,) world metres. end: (2,) world metres.
        speed: cruise speed m/s. accel: acceleration and deceleration m/s^2.
    """

    start: tuple[float, float]
    end: tuple[float, float]
    speed: float = 1.0
    accel: float = 1.0

    def _profile(self):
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
        return np.asarray(self.start, float) + self._s(t)[0] * self._dir()

    def velocity(self, t) -> np.ndarray:
        return self._s(t)[1] * self._dir()

    def acceleration(self, t) -> np.ndarray:
        return self._s(t)[2] * self._dir()


def load_signing_key(path: str | None = None, env_var: str = "UGVLEARN_MAVLINK_KEY"
                     ) -> bytes | None:
    """A 32-byte MAVLink 2 signing key from a file or an environment variable.

    The text (file content, else ``$env_var``) is either 64 hex digits (the key itself) or a
    passphrase, hashed with SHA-256 (MAVProxy's convention). Returns None if neither is set.
    """
    text = None
    if path:
        with open(path, encoding="utf-8") as f:
            text = f.read().strip()
    elif os.environ.get(env_var):
        text = os.environ[env_var].strip()
    if not text:
        return None
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    return hashlib.sha256(text.encode()).digest()


def param_value(msg, autopilot: int) -> float:
    """The value of a PARAM_VALUE: PX4 sends integer parameters *bytewise* (the int's four
    bytes in the float field), ArduPilot as a float that holds the integer."""
    if autopilot == AUTOPILOT_PX4 and msg.param_type in INT_PARAM_TYPES:
        return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
    return float(msg.param_value)


def encode_param(value: float, autopilot: int) -> tuple[float, int]:
    """(float field, MAV_PARAM_TYPE) to send ``value`` in PARAM_SET (or PARAM_VALUE): an
    integer bytewise for PX4 (see :func:`param_value`), else as a float."""
    if not float(value).is_integer():
        return float(value), mavlink.MAV_PARAM_TYPE_REAL32
    if autopilot == AUTOPILOT_PX4:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0], mavlink.MAV_PARAM_TYPE_INT32
    return float(value), mavlink.MAV_PARAM_TYPE_INT32


# ------------------------------------------------------------------------------- client
class RoverClient:
    """Connects to one rover and drives it. Use as a context manager::

        with RoverClient("tcp:127.0.0.1:5760") as rover:     # connect() on entry
            rover.start_offboard()        # PX4: pre-stream + OFFBOARD; ArduPilot: GUIDED
            rover.arm()
            rover.follow(trajectory)      # streamed at setpoint_rate until replaced
            ...
            report = rover.stop_and_disarm()   # also runs on an exception or Ctrl-C

    One background I/O thread receives every message, sends our HEARTBEAT at 1 Hz, streams
    the current setpoint, runs the watchdog and the stop sequence. The public methods run in
    the caller's thread.

    Args:
        url: a pymavlink connection string (``tcp:HOST:PORT`` as ArduPilot SITL offers,
            ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, or a serial device such as
            ``/dev/ttyUSB0``).
        config: :class:`ClientConfig`.
        signing_key: optional 32-byte MAVLink 2 signing key (see :func:`load_signing_key`).
    """

    def __init__(self, url: str, config: ClientConfig | None = None,
                 signing_key: bytes | None = None):
        self.url = url
        self.config = config or ClientConfig()
        self.signing_key = signing_key
        self.conn = None
        self.target_system: int | None = None
        self.target_component: int = 1
        self.autopilot: int | None = None
        self.vehicle_type: int | None = None
        self.form = FORM_TRAJECTORY                   # of the setpoints (setpoint_form)
        self.fault: str | None = None
        self.stop_time: float | None = None          # monotonic s of the watchdog stop
        self.limits = AutopilotLimits()
        self.obstacle_distance: str | None = None     # why OBSTACLE_DISTANCE is unavailable
        self.statustext: deque[tuple[float, int, str]] = deque(maxlen=200)
        self._chunks: dict[int, str] = {}            # STATUSTEXT id -> text so far
        self.ignored = {"bad_data": 0, "foreign": 0}
        self.sent_speeds: deque[float] = deque(maxlen=100_000)   # |v| of every setpoint sent
        self._cv = threading.Condition()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._refusal: str | None = None
        self._hb_time = -math.inf
        self._base_mode = 0
        self._custom_mode = -1
        self._pos = self._att = None               # raw (time, msg) of the latest samples
        self._state: VehicleState | None = None
        self._scan: ObstacleScan | None = None
        self._acks: dict[int, object] = {}
        self.params: dict[str, float] = {}          # PARAM_VALUEs heard, by name
        self._target = None                         # ("stop", Setpoint) or ("traj", traj, t0)
        self._streaming = False
        self._guarding = False
        self._link_lost: str | None = None          # a TCP link the vehicle closed
        self._next_reconnect = 0.0
        self._stopping: StopSequence | None = None
        self._report: StopReport | None = None
        self._t_start = time.monotonic()
        self.setpoints_sent = 0

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> RoverClient:
        if self._thread is None:                       # not yet connected
            self.connect()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is not None and self.target_system is not None:
                log.info("leaving on %s: stop, hold, disarm", exc_type.__name__)
                self.stop_and_disarm()
        finally:
            self.close()

    def connect(self, ready_timeout: float = 0.0) -> RoverClient:
        """Open the link, start the I/O thread, wait for a rover's HEARTBEAT, request the
        telemetry streams and wait for the first position and attitude (up to
        ``max(connect_timeout, ready_timeout)`` s: ArduPilot sends no position until its EKF
        has an origin, ~20 s after boot).

        Raises :class:`LinkError` if the link cannot be opened, :class:`NoHeartbeatError`
        after ``connect_timeout`` without a vehicle heartbeat (or without telemetry), and
        :class:`NotARoverError` for a vehicle that is not a PX4 / ArduPilot ground rover.
        """
        c = self.config
        try:
            self.conn = mavutil.mavlink_connection(
                self.url, baud=c.baud, source_system=c.source_system,
                source_component=c.source_component, retries=0)
        except OSError as e:
            why = "connection refused" if isinstance(e, ConnectionRefusedError) else str(e)
            raise LinkError(f"cannot open {self.url!r}: {why} (is the autopilot running, "
                            "and is this its address and port?)") from None
        if hasattr(self.conn, "handle_eof"):                 # TCP: hear the peer go away
            self.conn.handle_eof = lambda: self._lose_link("the vehicle closed the TCP link")
            self.conn.handle_disconnect = lambda: self._lose_link("the TCP link was reset")
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True)
        self._stop.clear()
        self._thread = threading.Thread(target=self._io_loop, name="mavlink-io", daemon=True)
        self._thread.start()
        try:
            self._wait_for_vehicle(c.connect_timeout)
            self._request_streams()
            modules = (self.autopilot == AUTOPILOT_PX4
                       and self.read_param("RO_SPEED_LIM", timeout=0.5) is not None)
            self.form = setpoint_form(self.autopilot, modules)
            self._wait_for_telemetry(max(c.connect_timeout, ready_timeout))
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop the I/O thread and close the link (does not command the vehicle)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self.conn is not None and getattr(self.conn, "port", True) is not None:
            try:
                self.conn.close()
            except (OSError, AttributeError):
                pass

    # ------------------------------------------------------------------ state access
    @property
    def flavour(self) -> str:
        """"px4" or "ardupilot"."""
        return AUTOPILOT_NAMES.get(self.autopilot, "unknown")

    @property
    def armed(self) -> bool:
        """Armed bit of the vehicle's last HEARTBEAT."""
        with self._cv:
            return bool(self._base_mode & ARMED_FLAG)

    @property
    def mode(self) -> str:
        """Name of the vehicle's mode from its last HEARTBEAT."""
        with self._cv:
            return mode_name(self.autopilot, self._custom_mode)

    def state(self) -> VehicleState:
        """The latest :class:`VehicleState` (raises :class:`MavlinkError` before any)."""
        with self._cv:
            if self._state is None:
                raise MavlinkError("no telemetry received yet")
            return self._state

    def scan(self) -> ObstacleScan | None:
        """The latest OBSTACLE_DISTANCE, or None."""
        with self._cv:
            return self._scan

    def check(self) -> None:
        """Raise :class:`SafetyStop` if the watchdog has stopped the rover."""
        if self.fault is not None:
            raise SafetyStop(self.fault)

    def wait_state(self, after: float, timeout: float = 1.0) -> VehicleState:
        """Block until a position sample newer than ``after`` (monotonic s) arrives."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._state is None or self._state.time <= after:
                left = deadline - time.monotonic()
                if left <= 0 or self.fault is not None:
                    break
                self._cv.wait(left)
            st = self._state
        self.check()
        if st is None or st.time <= after:
            raise SafetyStop(f"no LOCAL_POSITION_NED within {timeout:.2f} s")
        return st

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout: float | None = None) -> int:
        """Send COMMAND_LONG ``command`` with up to 7 params; wait for its COMMAND_ACK.

        Retries ``command_retries`` times (confirmation 0, 1, ...). Returns MAV_RESULT_ACCEPTED
        (0); raises :class:`CommandError` for any other result (with what the vehicle said in
        STATUSTEXT meanwhile) or no ack at all.
        """
        c = self.config
        p = list(params) + [0.0] * (7 - len(params))
        timeout = c.ack_timeout if timeout is None else timeout
        sent = time.monotonic()
        for attempt in range(c.command_retries):
            self.check_link()
            with self._cv:
                self._acks.pop(command, None)
            self._send_command(command, p, attempt)
            ack = self._wait_ack(command, timeout)
            if ack is None:
                continue
            if ack.result != 0:
                name = mavlink.enums["MAV_RESULT"][ack.result].name \
                    if ack.result in mavlink.enums["MAV_RESULT"] else str(ack.result)
                time.sleep(0.2)                      # the reason may follow the ack
                raise CommandError(f"command {command} refused ({name})", name,
                                   self._texts_since(sent))
            return 0
        raise CommandError(f"no COMMAND_ACK for command {command} after "
                           f"{c.command_retries} attempts of {timeout:.1f} s")

    def check_link(self) -> None:
        """Raise :class:`LinkError` while a TCP link is down."""
        if self._link_lost is not None:
            raise LinkError(f"link lost: {self._link_lost}")

    def arm(self, ready_timeout: float = 0.0) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(1), ack, then wait for the heartbeat's armed bit.

        A refusal (ArduPilot refuses while its EKF settles) is retried every 2 s for up to
        ``ready_timeout`` s; after that :class:`CommandError` carries the vehicle's reason.
        """
        deadline = time.monotonic() + ready_timeout
        while True:
            sent = time.monotonic()
            try:
                self.command(CMD_ARM_DISARM, 1)
                break
            except CommandError as e:
                if e.result is None or time.monotonic() + 2.0 > deadline:
                    raise CommandError(f"arming refused by the vehicle ({e.result})", e.result,
                                       e.reason) from None
                log.info("arming refused (%s); retrying", e.reason or e.result)
                self._sleep(2.0)
        self._wait_heartbeat(lambda: self._base_mode & ARMED_FLAG, "armed", sent)

    def disarm(self, force: bool = False) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(0) (21196 forces it), ack, then the heartbeat."""
        sent = time.monotonic()
        self.command(CMD_ARM_DISARM, 0, 21196 if force else 0)
        self._wait_heartbeat(lambda: not self._base_mode & ARMED_FLAG, "disarmed", sent)

    def set_mode(self, mode: str) -> None:
        """MAV_CMD_DO_SET_MODE to ``mode`` ("hold", "offboard" (PX4), "guided" (ArduPilot),
        "manual"); ack, then confirmed from the heartbeat's custom_mode."""
        main, sub = self._mode_numbers(mode)
        sent = time.monotonic()
        try:
            self.command(CMD_DO_SET_MODE, CUSTOM_MODE_FLAG, main, sub)
        except CommandError as e:
            raise CommandError(f"mode {mode.upper()} refused by the vehicle ({e.result})",
                               e.result, e.reason) from None
        want = custom_mode_for(self.autopilot, mode)
        self._wait_heartbeat(lambda: self._custom_mode == want, f"mode {mode}", sent)

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ``rate_hz`` > 0, or 0 to stop the message."""
        interval = 1e6 / rate_hz if rate_hz > 0 else -1
        self.command(CMD_SET_MESSAGE_INTERVAL, message_id, interval)

    def read_param(self, name: str, timeout: float | None = None) -> float | None:
        """PARAM_REQUEST_READ ``name``; its value, or None if the vehicle does not answer."""
        timeout = self.config.ack_timeout if timeout is None else timeout
        with self._cv:
            self.params.pop(name, None)
        with self._send_lock:
            self.conn.mav.param_request_read_send(self.target_system, self.target_component,
                                                  name.encode(), -1)
        return self._wait_param(name, timeout)

    def set_param(self, name: str, value: float, timeout: float | None = None) -> float:
        """PARAM_SET; returns the value the vehicle echoes (raises :class:`CommandError` if
        it does not echo ``value``)."""
        timeout = self.config.ack_timeout if timeout is None else timeout
        field_value, ptype = encode_param(value, self.autopilot)
        with self._cv:
            self.params.pop(name, None)
        with self._send_lock:
            self.conn.mav.param_set_send(self.target_system, self.target_component,
                                         name.encode(), field_value, ptype)
        got = self._wait_param(name, timeout)
        if got is None or not math.isclose(got, float(value), rel_tol=1e-6):
            raise CommandError(f"parameter {name} = {value} not confirmed (vehicle says {got})")
        return got

    def read_limits(self) -> AutopilotLimits:
        """Read the speed, acceleration and turn limits the autopilot imposes, keep them in
        :attr:`limits` and return them. ArduPilot: WP_SPEED, ATC_ACCEL_MAX, ATC_DECEL_MAX
        (0: the same as ATC_ACCEL_MAX), ATC_STR_RAT_MAX, ATC_TURN_MAX_G. PX4's rover modules:
        RO_SPEED_LIM, RO_ACCEL_LIM, RO_DECEL_LIM, RO_YAW_RATE_LIM. A limit that is missing
        (an older PX4 has none of these) or not positive counts as unknown (None)."""
        names = (LIMIT_PARAMS_PX4 if self.autopilot == AUTOPILOT_PX4
                 else LIMIT_PARAMS_ARDUPILOT)
        got = {n: self.read_param(n) for n in names}
        values = [got[n] for n in names] + [None] * (5 - len(names))     # PX4: no lateral
        speed, accel, decel, rate, lateral = (v if v is not None and v > 0 else None
                                              for v in values)
        self.limits = AutopilotLimits(
            speed=speed, accel=accel, decel=decel or accel,
            turn_rate=None if rate is None else math.radians(rate),
            lateral=None if lateral is None else lateral * 9.80665, params=got)
        return self.limits

    def check_failsafes(self) -> list[str]:
        """Read the vehicle-side failsafe parameters that back this client up; returns a list
        of warnings (empty: all set). PX4: COM_OF_LOSS_T <= 2 s and COM_OBL_RC_ACT Hold (5) or
        Disarm (7). ArduPilot: FS_GCS_ENABLE on (the 3 s GUIDED timeout works regardless)."""
        warn = []
        if self.autopilot == AUTOPILOT_PX4:
            t, act = self.read_param("COM_OF_LOSS_T"), self.read_param("COM_OBL_RC_ACT")
            if t is None or t > 2.0:
                warn.append(f"COM_OF_LOSS_T = {t}: set <= 2 s (offboard-loss failsafe delay)")
            if act is None or int(act) not in (5, 7):
                warn.append(f"COM_OBL_RC_ACT = {act}: set 5 (Hold) or 7 (Disarm)")
        else:
            fs = self.read_param("FS_GCS_ENABLE")
            if not fs:
                warn.append(f"FS_GCS_ENABLE = {fs}: the GCS failsafe is off; only the 3 s "
                            "GUIDED timeout stops the rover if this client dies")
        for w in warn:
            log.info("failsafe check: %s", w)
        return warn

    # ------------------------------------------------------------------ driving
    def start_offboard(self) -> None:
        """Enter the mode that follows our setpoints, streaming a stop.

        PX4: stream for ``offboard_prestream`` s (PX4 refuses OFFBOARD without a stream),
        then OFFBOARD. ArduPilot: GUIDED, then stream. From here on the watchdog guards.
        """
        self._report = None
        self.stop()
        self._streaming = True
        if self.autopilot == AUTOPILOT_PX4:
            self._sleep(self.config.offboard_prestream)
            self.set_mode("offboard")
        else:
            self.set_mode("guided")
        self._guarding = True

    def follow(self, traj, t0: float | None = None) -> None:
        """Stream ``traj`` from now on; its time 0 is the monotonic instant ``t0`` (default
        now; pass the time of the state the plan started from)."""
        self.check()
        with self._cv:
            if self._stopping is None:
                self._target = ("traj", traj, time.monotonic() if t0 is None else float(t0))

    def stop(self) -> None:
        """Stream :func:`stop_setpoint` (a zero velocity) at the rover's heading."""
        with self._cv:
            st = self._state
            p, yaw = (st.position, st.yaw) if st is not None else (np.zeros(2), 0.0)
            self._target = ("stop", stop_setpoint(p, yaw))

    def wait_stopped(self, timeout: float = 5.0) -> bool:
        """Block until the speed is below ``stop_speed`` (True) or the timeout (False).
        Returns False at once when telemetry is stale (the speed is unknown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self._state
            if st is None or time.monotonic() - st.time > self.config.telemetry_timeout:
                return False
            if st.speed < self.config.stop_speed:
                return True
            time.sleep(0.02)
        return False

    def stop_and_disarm(self, reason: str = "requested") -> StopReport:
        """The safe way out: run the stop sequence (module docstring) and wait for its
        :class:`StopReport` (at most ``stop_deadline`` s). Never raises for the vehicle's
        sake: what could not be confirmed is in the report."""
        with self._cv:
            if self._stopping is None and self._report is None:
                self._begin_stop(reason)
        while True:                           # a second Ctrl-C must not cut the sequence
            try:
                with self._cv:
                    while self._report is None and self._thread is not None:
                        self._cv.wait(0.1)
                    break
            except KeyboardInterrupt:
                log.warning("still stopping the rover (at most %.0f s)", self.config.stop_deadline)
        self._streaming = self._guarding = False
        return self._report or StopReport(reason)

    @property
    def stop_report(self) -> StopReport | None:
        """The :class:`StopReport` of the last stop sequence (None: none has finished)."""
        return self._report

    # ------------------------------------------------------------------ internals
    def _mode_numbers(self, mode: str) -> tuple[int, int]:
        if self.autopilot == AUTOPILOT_PX4:
            if mode not in PX4_MODES:
                raise ValueError(f"PX4 mode must be one of {sorted(PX4_MODES)}; got {mode!r}")
            return PX4_MODES[mode]
        if mode not in ARDUPILOT_MODES:
            raise ValueError(f"ArduPilot mode must be one of {sorted(ARDUPILOT_MODES)}")
        return ARDUPILOT_MODES[mode], 0

    def _send_command(self, command: int, p: list, confirmation: int = 0) -> None:
        with self._send_lock:
            self.conn.mav.command_long_send(self.target_system, self.target_component,
                                            command, confirmation, *p)

    def _texts_since(self, t: float) -> str:
        """What the vehicle said in STATUSTEXT since monotonic ``t``, joined."""
        with self._cv:
            texts = [text for when, _, text in self.statustext if when >= t]
        return "; ".join(dict.fromkeys(texts))

    def _sleep(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.check()
            time.sleep(min(0.02, max(deadline - time.monotonic(), 0.0)))

    def _wait_for_vehicle(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while self.target_system is None and self._refusal is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NoHeartbeatError(
                        f"no vehicle HEARTBEAT on {self.url!r} within {timeout:.1f} s: is the "
                        "vehicle (or `ugvlearn simrover`) running and sending to this address?")
                self._cv.wait(left)
            if self._refusal is not None:
                raise NotARoverError(self._refusal)
        log.info("vehicle: system %d, %s ground rover", self.target_system, self.flavour)

    def _request_streams(self) -> None:
        c = self.config
        for msg_id, rate in ((MSG_LOCAL_POSITION_NED, c.telemetry_rate),
                             (MSG_ATTITUDE, c.telemetry_rate),
                             (MSG_OBSTACLE_DISTANCE, c.obstacle_rate)):
            if rate <= 0:
                continue
            try:
                self.set_message_interval(msg_id, rate)
            except CommandError as e:
                if msg_id == MSG_OBSTACLE_DISTANCE:   # ArduPilot Rover has none to send
                    self.obstacle_distance = f"the vehicle refused to send it ({e.result})"
                log.info("message interval for %d: %s", msg_id, e)

    def _wait_for_telemetry(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._state is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NoHeartbeatError(
                        f"no LOCAL_POSITION_NED + ATTITUDE within {timeout:.1f} s after the "
                        "heartbeat: the vehicle has no position estimate yet (ArduPilot: "
                        "its EKF needs ~20-60 s after boot; try --wait-ready 90)")
                self._cv.wait(left)

    def _wait_ack(self, command: int, timeout: float):
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                ack = self._acks.get(command)
                if ack is not None and ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                    return ack
                left = deadline - time.monotonic()
                if left <= 0 or self._link_lost is not None:
                    return None
                self._cv.wait(left)

    def _wait_param(self, name: str, timeout: float) -> float | None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while name not in self.params:
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(left)
            return self.params[name]

    def _wait_heartbeat(self, predicate, what: str, since: float) -> None:
        """Wait for the heartbeat to show ``what``; a timeout names what the vehicle said in
        STATUSTEXT since the command was sent (monotonic ``since``)."""
        deadline = time.monotonic() + self.config.mode_timeout
        with self._cv:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CommandError(f"vehicle acknowledged but its heartbeat does not show "
                                       f"{what} after {self.config.mode_timeout:.1f} s",
                                       reason=self._texts_since(since))
                self._cv.wait(left)

    # ------------------------------------------------------------------ the I/O thread
    def _io_loop(self) -> None:
        c = self.config
        next_hb = next_sp = time.monotonic()
        while not self._stop.is_set():
            msg = None
            if self._link_lost is None:
                try:
                    msg = self.conn.recv_match(blocking=True, timeout=0.01)
                except (OSError, ValueError, AttributeError) as e:   # closed socket, ...
                    if self._stop.is_set():
                        break
                    log.debug("recv: %s", e)
                    time.sleep(0.01)
            else:
                time.sleep(0.01)
                self._reconnect()
            if msg is not None:
                self._handle(msg)
            now = time.monotonic()
            if now >= next_hb:
                self._send_heartbeat()
                next_hb = now + c.heartbeat_period
            if self._streaming and now >= next_sp:
                self._send_setpoint(now)
                next_sp = now + 1.0 / c.setpoint_rate
            if self._guarding:
                self._watchdog(now)
            if self._stopping is not None:
                self._advance_stop(now)

    def _lose_link(self, reason: str) -> None:
        """pymavlink's TCP hook: the vehicle closed or reset the link. Remember why, drop the
        socket (writes are then skipped) and let the I/O loop reconnect."""
        if self._link_lost is None:
            log.info("link lost: %s", reason)
        self._link_lost = reason
        port, self.conn.port = self.conn.port, None
        if port is not None:
            try:
                port.close()
            except OSError:
                pass

    def _reconnect(self) -> None:
        """Every 0.5 s while a TCP link is down: one connection attempt (0.5 s timeout)."""
        now = time.monotonic()
        if now < self._next_reconnect:
            return
        self._next_reconnect = now + 0.5
        try:
            sock = socket.create_connection(self.conn.destination_addr, timeout=0.5)
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.conn.port, self.conn.fd = sock, sock.fileno()
        log.warning("link back: reconnected to %s", self.url)
        self._link_lost = None

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.ignored["bad_data"] += 1
            return
        src = msg.get_srcSystem()
        now = time.monotonic()
        with self._cv:
            if kind == "HEARTBEAT" and self.target_system is None:
                self._consider_vehicle(msg, src)
            if src != self.target_system:
                self.ignored["foreign"] += 1
                return
            if kind == "HEARTBEAT":
                if msg.get_srcComponent() != self.target_component:
                    return
                self._hb_time, self._base_mode = now, msg.base_mode
                self._custom_mode = msg.custom_mode
            elif kind == "LOCAL_POSITION_NED":
                self._pos = (now, msg)
                self._update_state()
            elif kind == "ATTITUDE":
                self._att = (now, msg)
                self._update_state()
            elif kind == "COMMAND_ACK":
                self._acks[msg.command] = msg
            elif kind == "PARAM_VALUE":
                self.params[msg.param_id] = param_value(msg, self.autopilot)
            elif kind == "OBSTACLE_DISTANCE":
                self._scan = parse_obstacle_distance(msg, now)
            elif kind == "STATUSTEXT":
                text = self._statustext(msg)
                if text is None:
                    return
                self.statustext.append((now, msg.severity, text))
                log.info("vehicle says: %s", text)
            else:
                return
            self._cv.notify_all()

    def _statustext(self, msg) -> str | None:
        """The text of a STATUSTEXT, its chunks joined (MAVLink 2 sends a long text as
        50-character chunks with one ``id``; PX4 ends its texts with a tab); None while a
        text is incomplete."""
        text, sid = msg.text, getattr(msg, "id", 0)
        if sid:
            text = self._chunks.pop(sid, "") + text
            if len(msg.text) == 50:
                self._chunks[sid] = text
                return None
        return text.rstrip("\t")

    def _consider_vehicle(self, msg, src: int) -> None:
        """First heartbeat of a vehicle: accept a PX4 / ArduPilot ground rover, refuse others.
        Heartbeats of GCSs and other non-vehicles (autopilot INVALID) are ignored."""
        if msg.autopilot == AUTOPILOT_INVALID or src == self.config.source_system:
            return
        if self.config.system_id is not None and src != self.config.system_id:
            return
        if msg.type != TYPE_GROUND_ROVER:
            self._refusal = (f"system {src} is MAV_TYPE {msg.type}, not a ground rover "
                             f"({TYPE_GROUND_ROVER}); refusing to drive it")
        elif msg.autopilot not in AUTOPILOT_NAMES:
            self._refusal = (f"system {src} runs MAV_AUTOPILOT {msg.autopilot}; only PX4 (12)"
                             " and ArduPilot (3) are supported")
        else:
            self.target_system, self.target_component = src, msg.get_srcComponent()
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
        self._cv.notify_all()

    def _update_state(self) -> None:
        if self._pos is None or self._att is None:
            return
        (tp, p), (ta, a) = self._pos, self._att
        self._state = VehicleState(
            time=tp, position=ned_to_world([p.x, p.y]), velocity=ned_to_world([p.vx, p.vy]),
            yaw=ned_yaw_to_world(a.yaw), yaw_rate=-float(a.yawspeed), attitude_time=ta,
            boot_ms=int(p.time_boot_ms))

    def _send_heartbeat(self) -> None:
        with self._send_lock:
            self.conn.mav.heartbeat_send(TYPE_GCS, AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_ACTIVE)

    def _current_setpoint(self, now: float) -> Setpoint | None:
        with self._cv:
            target, st = self._target, self._state
        if target is None:
            return None
        if target[0] == "stop":
            return target[1]
        _, traj, t0 = target
        if st is None:
            return None
        return trajectory_setpoint(self.form, traj, now - t0, st, self.config)

    def _send_setpoint(self, now: float) -> None:
        sp = self._current_setpoint(now)
        if sp is None:
            return
        sp = apply_limits(sp, self.config)
        (pn, pe), (vn, ve), (an, ae) = (world_to_ned(sp.position), world_to_ned(sp.velocity),
                                        world_to_ned(sp.acceleration))
        boot_ms = int((now - self._t_start) * 1000) & 0xFFFFFFFF
        with self._send_lock:
            self.conn.mav.set_position_target_local_ned_send(
                boot_ms, self.target_system, self.target_component, FRAME_LOCAL_NED,
                sp.type_mask, pn, pe, 0.0, vn, ve, 0.0, an, ae, 0.0, world_yaw_to_ned(sp.yaw),
                0.0)
        self.setpoints_sent += 1
        self.sent_speeds.append(float(np.hypot(*sp.velocity)))

    def _watchdog(self, now: float) -> None:
        if self.fault is not None:
            return
        c = self.config
        with self._cv:
            st, hb = self._state, self._hb_time
        reason = None
        if self._link_lost is not None:
            reason = f"link lost: {self._link_lost}"
        elif now - hb > c.heartbeat_timeout:
            reason = f"vehicle HEARTBEAT lost: none for {now - hb:.2f} s"
        elif st is None or now - st.time > c.telemetry_timeout:
            age = math.inf if st is None else now - st.time
            reason = (f"telemetry stale: LOCAL_POSITION_NED is {age:.2f} s old "
                      f"(limit {c.telemetry_timeout} s)")
        elif now - st.attitude_time > c.telemetry_timeout:
            reason = (f"telemetry stale: ATTITUDE is {now - st.attitude_time:.2f} s old "
                      f"(limit {c.telemetry_timeout} s)")
        elif not inside_fence(st.position, c.geofence):
            reason = f"geofence: rover at {np.round(st.position, 2)} outside {c.geofence}"
        if reason is not None:
            self.fault = reason
            self.stop_time = now
            log.error("SAFETY STOP: %s; stopping the rover", reason)
            with self._cv:
                if self._stopping is None and self._report is None:
                    self._begin_stop(reason)
                self._cv.notify_all()

    # ------------------------------------------------------------------ the stop sequence
    def _begin_stop(self, reason: str) -> None:
        """Start the stop sequence (call with ``_cv`` held): brake now, HOLD and disarm next."""
        now, st, c = time.monotonic(), self._state, self.config
        decel = self.limits.decel or c.brake_decel
        braking = (0.0 if st is None else st.speed) / decel + 1.5
        self.stop()
        self._streaming = True
        self._stopping = StopSequence(reason, now, decel, now + braking,
                                      now + max(braking, 0.5 * c.stop_deadline), now)

    def _advance_stop(self, now: float) -> None:
        """One step of the :class:`StopSequence` (I/O thread): brake -> hold -> disarm."""
        s, c = self._stopping, self.config
        with self._cv:
            st, hb_time = self._state, self._hb_time
            in_hold = self._custom_mode == custom_mode_for(self.autopilot, "hold")
            disarmed = not self._base_mode & ARMED_FLAG
        fresh = st is not None and now - st.time <= c.telemetry_timeout
        if s.phase == "brake":
            if fresh and not s.was_fresh:                       # telemetry is back
                s.brake_until = now + st.speed / s.decel + 1.5
            s.was_fresh = fresh
            if fresh and st.speed < c.stop_speed:
                s.stopped = True
            elif fresh and now >= s.brake_until:
                s.stopped = False
            elif not fresh and now >= s.blind_after:
                s.stopped = None
            else:
                return
            s.phase, s.phase_start = "hold", now
        heard = hb_time > s.phase_start                 # a heartbeat since this phase began
        if s.phase == "hold" and (in_hold or disarmed) and heard:
            s.phase, s.phase_start, s.hold = "disarm", now, True
        elif s.phase == "disarm" and disarmed and heard:
            self._finish_stop(now, disarmed=True)
            return
        if now - s.start > c.stop_deadline:
            self._finish_stop(now, disarmed=False)
            return
        if now >= s.next_command and self._link_lost is None and self.target_system is not None:
            s.next_command = now + 0.5
            if s.phase == "hold":
                self._send_command(CMD_DO_SET_MODE, [CUSTOM_MODE_FLAG,
                                                     *self._mode_numbers("hold"), 0, 0, 0, 0])
            else:
                self._send_command(CMD_ARM_DISARM, [0, 0, 0, 0, 0, 0, 0])

    def _finish_stop(self, now: float, disarmed: bool) -> None:
        s = self._stopping
        with self._cv:
            self._report = StopReport(s.reason, s.stopped, s.hold, disarmed, now - s.start)
            self._stopping = None
            self._streaming = self._guarding = False
            self._cv.notify_all()
        log.info("stop sequence: %s", self._report.describe())
