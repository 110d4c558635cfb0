"""A tiny MAVLink 2 client that drives a ground rover (PX4 or ArduPilot) along a trajectory.

This replaces the paper's PX4-ROS2 / XRCE-DDS bridge (the paper's §III-C and §IV-C). It knows
nothing of the world, the planner or the policy: it streams any trajectory (``position(t)``,
``velocity(t)``, ``duration``; see :mod:`ugvlearn.autopilot.mavlink.setpoints`) to ``ugvlearn
simrover`` or a real autopilot (checked against ArduPilot Rover SITL:
``tests/test_ardupilot_sitl.py``).

Read first: :class:`RoverClient` -- :meth:`~RoverClient.connect` (heartbeats: who is the
vehicle), :meth:`~RoverClient.start_offboard` and :meth:`~RoverClient.arm` (modes and arming),
:meth:`~RoverClient.follow` and :meth:`~RoverClient._send_setpoint` (setpoints),
:meth:`~RoverClient._on_message` (telemetry) -- then what is sent,
:func:`ugvlearn.autopilot.mavlink.setpoints.trajectory_setpoint`.

The messages, one line each
---------------------------
* HEARTBEAT, both ways at 1 Hz: the vehicle's says what it is (type 10 = ground rover;
  autopilot 12 = PX4, 3 = ArduPilot), its mode (``custom_mode``) and whether it is armed
  (``base_mode`` bit 128); ours says a GCS is there.
* COMMAND_LONG -> COMMAND_ACK: arm / disarm (400), set the mode (176), ask for a message at
  a rate (511). An ACK is not enough: the next heartbeat must show the new mode or armed bit.
* SET_POSITION_TARGET_LOCAL_NED, ours at 20 Hz: the setpoint, in one of two forms -- the
  *trajectory form* (position + velocity + acceleration, type_mask 3072: PX4's legacy rover
  control) or the *heading form* (velocity only, 3527: ArduPilot, PX4's rover modules); a stop
  is a zero velocity with the heading (2503). Why: :mod:`ugvlearn.autopilot.mavlink.setpoints`.
* LOCAL_POSITION_NED + ATTITUDE, the vehicle's at 20 Hz: position, velocity, yaw, in NED
  (:mod:`ugvlearn.autopilot.mavlink.protocol` converts to the world frame: x east, y north).
* OBSTACLE_DISTANCE (PX4, simrover): 72 ranges around the rover; STATUSTEXT: what the vehicle
  says (e.g. why it refused to arm); PARAM_VALUE: :mod:`ugvlearn.autopilot.mavlink.params`.

The companions, each imported by this module only one way:
:mod:`ugvlearn.autopilot.mavlink.protocol` (the numbers, the frames, decoded telemetry, the errors),
:mod:`ugvlearn.autopilot.mavlink.setpoints` (what is sent), :mod:`ugvlearn.autopilot.mavlink.link`
(the I/O thread, TCP reconnects, signing), :mod:`ugvlearn.autopilot.mavlink.params` (parameters, the
autopilot's limits, its failsafes), :mod:`ugvlearn.autopilot.mavlink.stop` (the watchdog and the
stop sequence).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from ugvlearn.autopilot.mavlink import params as mavlink_params
from ugvlearn.autopilot.mavlink import protocol, setpoints
from ugvlearn.autopilot.mavlink.link import Link
from ugvlearn.autopilot.mavlink.protocol import CommandError, MavlinkError, SafetyStop, VehicleState
from ugvlearn.autopilot.mavlink.stop import StopReport, StopSequence, watchdog_fault
from ugvlearn.guided import HeadingTargetConfig

log = logging.getLogger("ugvlearn.autopilot.mavlink.client")


@dataclass(frozen=True)
class ClientConfig:
    """How the client talks to the vehicle and keeps it safe."""

    source_system: int = 255
    """Our MAVLink system id (255: a GCS)."""
    source_component: int = 190
    """Our component id (190: MAV_COMP_ID_MISSIONPLANNER)."""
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
    """Requested OBSTACLE_DISTANCE rate in Hz."""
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
    velocity_lead: float = HeadingTargetConfig.velocity_lead
    """Seconds ahead at which the plan's speed is read (feed-forward; the env tracker's)."""
    aim_time: float = HeadingTargetConfig.aim_time
    """Heading form: seconds ahead on the plan of the point the heading aims at."""
    aim_distance: float = HeadingTargetConfig.aim_distance
    """Heading form: the aim point is at least this far (m) ahead, unless the plan ends first."""
    speed_gain: float = HeadingTargetConfig.speed_gain
    """Heading form: commanded speed += speed_gain * (planned speed - measured speed)."""
    stop_speed: float = 0.1
    """The rover counts as stopped below this speed in m/s."""
    brake_decel: float = 1.0
    """Deceleration (m/s^2) assumed for the braking time when the autopilot gives none."""
    stop_deadline: float = 15.0
    """Seconds the stop sequence keeps trying to get HOLD and disarm confirmed."""


# ---------------------------------------------------------------------------------- client
class RoverClient:
    """Connects to one rover and drives it. Use as a context manager::

        with RoverClient("tcp:127.0.0.1:5760") as rover:     # connect() on entry
            rover.start_offboard()        # PX4: pre-stream + OFFBOARD; ArduPilot: GUIDED
            rover.arm()
            rover.follow(trajectory)      # streamed at setpoint_rate until replaced
            ...
            report = rover.stop_and_disarm()   # also runs on an exception or Ctrl-C

    A :class:`~ugvlearn.autopilot.mavlink.link.Link` receives every message in a background thread
    and calls back :meth:`_choose` (which vehicle), :meth:`_on_message` (telemetry) and
    :meth:`_tick` (stream the setpoint, watchdog, stop sequence). The public methods run in
    the caller's thread.

    Args:
        url: a pymavlink connection string (``tcp:HOST:PORT`` as ArduPilot SITL offers,
            ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, or a serial device, ``/dev/ttyUSB0``).
        config: :class:`ClientConfig`. signing_key: optional 32-byte MAVLink 2 signing key
            (:func:`ugvlearn.autopilot.mavlink.link.load_signing_key`).
    """

    def __init__(self, url: str, config: ClientConfig | None = None,
                 signing_key: bytes | None = None):
        self.url = url
        self.config = c = config or ClientConfig()
        self.link = Link(url, c.baud, c.source_system, c.source_component, c.heartbeat_period,
                         signing_key)
        self.autopilot = self.vehicle_type = None     # the vehicle's MAV_AUTOPILOT, MAV_TYPE
        self.form = setpoints.FORM_TRAJECTORY                # of the setpoints (setpoint_form)
        self.fault: str | None = None                 # why the watchdog stopped the rover
        self.limits = mavlink_params.AutopilotLimits()
        self.obstacle_distance: str | None = None     # why OBSTACLE_DISTANCE is unavailable
        self.sent_speeds: deque[float] = deque(maxlen=100_000)   # |v| of every setpoint sent
        self.statustext = self.link.statustext        # (time, severity, text), the last 200
        self.ignored = self.link.ignored              # {"bad_data": n, "foreign": n}
        self._refusal: str | None = None              # why the vehicle heard is refused
        self._hb_time, self._base_mode, self._custom_mode = -math.inf, 0, -1
        self._pos = self._att = None                  # raw (time, msg) of the latest samples
        self._state: VehicleState | None = None
        self._scan: protocol.ObstacleScan | None = None
        self._target = None                # ("stop", Setpoint) or ("traj", traj, t0)
        self._streaming = self._guarding = False
        self._next_setpoint = 0.0
        self._stopping: StopSequence | None = None
        self._report: StopReport | None = None
        self._t_start = time.monotonic()

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> RoverClient:
        if not self.link.running:                     # not yet connected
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
        has an origin, ~20 s after boot). Raises ``LinkError`` if the link cannot be opened,
        ``NoHeartbeatError`` without a vehicle heartbeat (or telemetry) in time, and
        ``NotARoverError`` for a vehicle that is not a PX4 / ArduPilot ground rover."""
        c = self.config
        self.link.open()
        self.link.start(self._choose, self._on_message, self._tick)
        try:
            if not self.link.wait(lambda: self.target_system is not None
                                  or self._refusal is not None, c.connect_timeout):
                raise protocol.NoHeartbeatError(
                    f"no vehicle HEARTBEAT on {self.url!r} within {c.connect_timeout:.1f} s: "
                    "is the vehicle (or `ugvlearn simrover`) running and sending to this "
                    "address?")
            if self._refusal is not None:
                raise protocol.NotARoverError(self._refusal)
            log.info("vehicle: system %d, %s ground rover", self.target_system, self.flavour)
            self._request_streams()
            modules = (self.autopilot == protocol.AUTOPILOT_PX4
                       and self.read_param("RO_SPEED_LIM", timeout=0.5) is not None)
            self.form = setpoints.setpoint_form(self.autopilot, modules)
            wait = max(c.connect_timeout, ready_timeout)
            if not self.link.wait(lambda: self._state is not None, wait):
                raise protocol.NoHeartbeatError(
                    f"no LOCAL_POSITION_NED + ATTITUDE within {wait:.1f} s after the "
                    "heartbeat: the vehicle has no position estimate yet (ArduPilot: "
                    "its EKF needs ~20-60 s after boot; try --wait-ready 90)")
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop the I/O thread and close the link (does not command the vehicle)."""
        self.link.close()

    # ------------------------------------------------------------------ state access
    @property
    def target_system(self) -> int | None:
        """The vehicle's system id (None until its heartbeat is accepted)."""
        return self.link.target_system

    @property
    def flavour(self) -> str:
        """"px4" or "ardupilot"."""
        return protocol.AUTOPILOT_NAMES.get(self.autopilot, "unknown")

    @property
    def armed(self) -> bool:
        """Armed bit of the vehicle's last HEARTBEAT."""
        with self.link.cv:
            return bool(self._base_mode & protocol.ARMED_FLAG)

    @property
    def mode(self) -> str:
        """Name of the vehicle's mode from its last HEARTBEAT."""
        with self.link.cv:
            return protocol.mode_name(self.autopilot, self._custom_mode)

    def state(self) -> VehicleState:
        """The latest :class:`VehicleState` (raises :class:`MavlinkError` before any)."""
        with self.link.cv:
            if self._state is None:
                raise MavlinkError("no telemetry received yet")
            return self._state

    def scan(self) -> protocol.ObstacleScan | None:
        """The latest OBSTACLE_DISTANCE, or None."""
        with self.link.cv:
            return self._scan

    def check(self) -> None:
        """Raise :class:`SafetyStop` if the watchdog has stopped the rover."""
        if self.fault is not None:
            raise SafetyStop(self.fault)

    def wait_state(self, after: float, timeout: float = 1.0) -> VehicleState:
        """Block until a position sample newer than ``after`` (monotonic s) arrives."""
        self.link.wait(lambda: (self._state is not None and self._state.time > after)
                       or self.fault is not None, timeout)
        st = self._state
        self.check()
        if st is None or st.time <= after:
            raise SafetyStop(f"no LOCAL_POSITION_NED within {timeout:.2f} s")
        return st

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout: float | None = None) -> int:
        """COMMAND_LONG with up to 7 params, acknowledged (:meth:`link.Link.command`)."""
        c = self.config
        return self.link.command(command, params, c.ack_timeout if timeout is None else timeout,
                                 c.command_retries)

    def arm(self, ready_timeout: float = 0.0) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM(1), ack, then the heartbeat's armed bit. A refusal
        (ArduPilot refuses while its EKF settles) is retried every 2 s for up to
        ``ready_timeout`` s; after that :class:`CommandError` carries the vehicle's reason."""
        deadline = time.monotonic() + ready_timeout
        while True:
            sent = time.monotonic()
            try:
                self.command(protocol.CMD_ARM_DISARM, 1)
                break
            except CommandError as e:
                if e.result is None or time.monotonic() + 2.0 > deadline:
                    raise CommandError(f"arming refused by the vehicle ({e.result})", e.result,
                                       e.reason) from None
                log.info("arming refused (%s); retrying", e.reason or e.result)
                self._sleep(2.0)
        self._wait_heartbeat(lambda: self._base_mode & protocol.ARMED_FLAG, "armed", sent)

    def set_mode(self, mode: str) -> None:
        """MAV_CMD_DO_SET_MODE to ``mode`` ("hold", "offboard" (PX4), "guided" (ArduPilot),
        "manual"); ack, then confirmed from the heartbeat's custom_mode."""
        main, sub = protocol.mode_numbers(self.autopilot, mode)
        sent = time.monotonic()
        try:
            self.command(protocol.CMD_DO_SET_MODE, protocol.CUSTOM_MODE_FLAG, main, sub)
        except CommandError as e:
            raise CommandError(f"mode {mode.upper()} refused by the vehicle ({e.result})",
                               e.result, e.reason) from None
        want = protocol.custom_mode_for(self.autopilot, mode)
        self._wait_heartbeat(lambda: self._custom_mode == want, f"mode {mode}", sent)

    def read_param(self, name: str, timeout: float | None = None) -> float | None:
        """Parameter ``name``, None if unanswered
        (:func:`ugvlearn.autopilot.mavlink.params.read_param`)."""
        t = self.config.ack_timeout if timeout is None else timeout
        return mavlink_params.read_param(self.link, self.autopilot, name, t)

    def set_param(self, name: str, value: float, timeout: float | None = None) -> float:
        """Set parameter ``name``, confirmed
        (:func:`ugvlearn.autopilot.mavlink.params.set_param`)."""
        t = self.config.ack_timeout if timeout is None else timeout
        return mavlink_params.set_param(self.link, self.autopilot, name, value, t)

    def read_limits(self) -> mavlink_params.AutopilotLimits:
        """:func:`ugvlearn.autopilot.mavlink.params.read_limits`, kept in :attr:`limits`."""
        self.limits = mavlink_params.read_limits(self.read_param, self.autopilot)
        return self.limits

    def check_failsafes(self) -> list[str]:
        """Weak vehicle failsafes (:func:`ugvlearn.autopilot.mavlink.params.failsafe_warnings`)."""
        return mavlink_params.failsafe_warnings(self.read_param, self.autopilot)

    # ------------------------------------------------------------------ driving
    def start_offboard(self) -> None:
        """Enter the mode that follows our setpoints, streaming a stop.

        PX4: stream for ``offboard_prestream`` s (PX4 refuses OFFBOARD without a stream),
        then OFFBOARD. ArduPilot: GUIDED, then stream. From here on the watchdog guards.
        """
        self._report = None
        self.stop()
        self._streaming = True
        if self.autopilot == protocol.AUTOPILOT_PX4:
            self._sleep(self.config.offboard_prestream)
            self.set_mode("offboard")
        else:
            self.set_mode("guided")
        self._guarding = True

    def follow(self, traj, t0: float | None = None) -> None:
        """Stream ``traj`` from now on; its time 0 is the monotonic instant ``t0`` (default
        now; pass the time of the state the plan started from)."""
        self.check()
        with self.link.cv:
            if self._stopping is None:
                self._target = ("traj", traj, time.monotonic() if t0 is None else float(t0))

    def stop(self) -> None:
        """Stream :func:`stop_setpoint` (a zero velocity) at the rover's heading."""
        with self.link.cv:
            st = self._state
            p, yaw = (st.position, st.yaw) if st is not None else (np.zeros(2), 0.0)
            self._target = ("stop", setpoints.stop_setpoint(p, yaw))

    def stop_and_disarm(self, reason: str = "requested") -> StopReport:
        """The safe way out: run the stop sequence (:mod:`ugvlearn.autopilot.mavlink.stop`) and wait
        for its :class:`StopReport` (at most ``stop_deadline`` s). Never raises for the
        vehicle's sake: what could not be confirmed is in the report."""
        with self.link.cv:
            if self._stopping is None and self._report is None:
                self._begin_stop(reason)
        while True:                           # a second Ctrl-C must not cut the sequence
            try:
                with self.link.cv:
                    while self._report is None and self.link.running:
                        self.link.cv.wait(0.1)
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
    def _sleep(self, seconds: float) -> None:
        """Sleep, raising :class:`SafetyStop` as soon as the watchdog stops the rover."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.check()
            time.sleep(min(0.02, max(deadline - time.monotonic(), 0.0)))

    def _request_streams(self) -> None:
        c = self.config
        for msg_id, rate in ((protocol.MSG_LOCAL_POSITION_NED, c.telemetry_rate),
                             (protocol.MSG_ATTITUDE, c.telemetry_rate),
                             (protocol.MSG_OBSTACLE_DISTANCE, c.obstacle_rate)):
            try:                       # MAV_CMD_SET_MESSAGE_INTERVAL, interval in us
                self.command(protocol.CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate)
            except CommandError as e:
                if msg_id == protocol.MSG_OBSTACLE_DISTANCE:   # ArduPilot Rover has none to send
                    self.obstacle_distance = f"the vehicle refused to send it ({e.result})"
                log.info("message interval for %d: %s", msg_id, e)

    def _wait_heartbeat(self, predicate, what: str, since: float) -> None:
        """Wait for the heartbeat to show ``what``; a timeout says what the vehicle said since."""
        if not self.link.wait(predicate, self.config.mode_timeout):
            raise CommandError(f"vehicle acknowledged but its heartbeat does not show {what} "
                               f"after {self.config.mode_timeout:.1f} s",
                               reason=self.link.texts_since(since))

    # ---------------------------------------------- called by the I/O thread, under link.cv
    def _choose(self, msg, src: int) -> None:
        """First heartbeat of a vehicle: accept a PX4 / ArduPilot ground rover, refuse others.
        Heartbeats of GCSs and other non-vehicles (autopilot INVALID) are ignored."""
        if msg.autopilot == protocol.AUTOPILOT_INVALID or src == self.config.source_system:
            return
        if msg.type != protocol.TYPE_GROUND_ROVER:
            self._refusal = (f"system {src} is MAV_TYPE {msg.type}, not a ground rover "
                             f"({protocol.TYPE_GROUND_ROVER}); refusing to drive it")
        elif msg.autopilot not in protocol.AUTOPILOT_NAMES:
            self._refusal = (f"system {src} runs MAV_AUTOPILOT {msg.autopilot}; only PX4 (12)"
                             " and ArduPilot (3) are supported")
        else:
            self.link.target_system, self.link.target_component = src, msg.get_srcComponent()
            self.autopilot, self.vehicle_type = msg.autopilot, msg.type
        self.link.cv.notify_all()

    def _on_message(self, kind: str, msg, now: float) -> bool:
        """Telemetry from the vehicle: its heartbeat, position, attitude, obstacles."""
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != self.link.target_component:
                return False
            self._hb_time, self._base_mode = now, msg.base_mode
            self._custom_mode = msg.custom_mode
        elif kind in ("LOCAL_POSITION_NED", "ATTITUDE"):
            if kind == "ATTITUDE":
                self._att = (now, msg)
            else:
                self._pos = (now, msg)
            if self._pos is not None and self._att is not None:
                self._state = protocol.vehicle_state(*self._pos, *self._att)
        elif kind == "OBSTACLE_DISTANCE":
            self._scan = protocol.parse_obstacle_distance(msg, now)
        else:
            return False
        return True

    def _tick(self, now: float) -> None:
        """Every I/O loop: the setpoint (at ``setpoint_rate``), the watchdog, the stop."""
        if self._streaming and now >= self._next_setpoint:
            self._send_setpoint(now)
            self._next_setpoint = now + 1.0 / self.config.setpoint_rate
        if self._guarding and self.fault is None:
            with self.link.cv:
                st, hb = self._state, self._hb_time
            reason = watchdog_fault(now, st, hb, self.link.lost, self.config)
            if reason is not None:
                self.fault = reason
                log.error("SAFETY STOP: %s; stopping the rover", reason)
                with self.link.cv:
                    if self._stopping is None and self._report is None:
                        self._begin_stop(reason)
                    self.link.cv.notify_all()
        if self._stopping is not None:
            self._advance_stop(now)

    def _send_setpoint(self, now: float) -> None:
        with self.link.cv:
            target, st = self._target, self._state
        if target is None or (target[0] == "traj" and st is None):
            return
        sp = target[1] if target[0] == "stop" else setpoints.trajectory_setpoint(
            self.form, target[1], now - target[2], st, self.config)
        sp = setpoints.apply_limits(sp, self.config)
        (pn, pe), (vn, ve), (an, ae) = (protocol.world_to_ned(sp.position),
                                        protocol.world_to_ned(sp.velocity),
                                        protocol.world_to_ned(sp.acceleration))
        boot_ms = int((now - self._t_start) * 1000) & 0xFFFFFFFF
        self.link.send("set_position_target_local_ned", boot_ms, self.target_system,
                       self.link.target_component, protocol.FRAME_LOCAL_NED, sp.type_mask, pn, pe,
                       0.0,
                       vn, ve, 0.0, an, ae, 0.0, protocol.world_yaw_to_ned(sp.yaw), 0.0)
        self.sent_speeds.append(float(np.hypot(*sp.velocity)))

    def _begin_stop(self, reason: str) -> None:
        """Start the stop sequence (with ``link.cv`` held): brake now, HOLD, disarm next."""
        st, c = self._state, self.config
        self.stop()
        self._streaming = True
        self._stopping = StopSequence.begin(reason, time.monotonic(), st,
                                            self.limits.decel or c.brake_decel, c)

    def _advance_stop(self, now: float) -> None:
        """One step of the :class:`StopSequence`: send what it asks, end it when it ends."""
        with self.link.cv:
            st, hb_time = self._state, self._hb_time
            in_hold = self._custom_mode == protocol.custom_mode_for(self.autopilot, "hold")
            disarmed = not self._base_mode & protocol.ARMED_FLAG
        can_send = self.link.lost is None and self.target_system is not None
        step = self._stopping.advance(now, st, hb_time, in_hold, disarmed, can_send,
                                      self.config)
        if step == "hold":
            main, sub = protocol.mode_numbers(self.autopilot, "hold")
            self.link.send_command(protocol.CMD_DO_SET_MODE, [protocol.CUSTOM_MODE_FLAG, main, sub,
                                                              0, 0, 0, 0])
        elif step == "disarm":
            self.link.send_command(protocol.CMD_ARM_DISARM, [0, 0, 0, 0, 0, 0, 0])
        elif step is not None:
            with self.link.cv:
                self._report, self._stopping = step, None
                self._streaming = self._guarding = False
                self.link.cv.notify_all()
            log.info("stop sequence: %s", step.describe())
