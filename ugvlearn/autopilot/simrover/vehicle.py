"""A simulated rover that speaks MAVLink 2 (``ugvlearn simrover``), backed by ``ugvlearn.world``.

The vehicle is the same :class:`world.World` the agent trained in: the true map, the kinematic
bicycle, PX4-style L1 guidance and speed PI at 50 Hz, collisions against the true map. On top it
speaks enough MAVLink to be driven by :class:`ugvlearn.autopilot.mavlink.client.RoverClient` and to
show up in MAVProxy or QGroundControl:

* sends HEARTBEAT (1 Hz, MAV_TYPE_GROUND_ROVER; PX4-flavoured by default, ArduPilot-flavoured
  with ``autopilot="ardupilot"``), SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE,
  GLOBAL_POSITION_INT and OBSTACLE_DISTANCE (72 sectors of 5 degrees from a simulated 2-D
  lidar on the true map); honours MAV_CMD_SET_MESSAGE_INTERVAL (511) and REQUEST_MESSAGE (512);
* acknowledges every COMMAND_LONG (unknown ones with MAV_RESULT_UNSUPPORTED); arms / disarms
  (400) and switches modes (176) with each autopilot's mode numbers;
* follows SET_POSITION_TARGET_LOCAL_NED by each autopilot's rules
  (:func:`ugvlearn.autopilot.simrover.targets.interpret`);
* runs the vehicle-side failsafes: PX4's offboard loss (no setpoint for ``COM_OF_LOSS_T`` s in
  OFFBOARD -> Hold or Disarm, COM_OBL_RC_ACT), ArduPilot's 3 s GUIDED velocity-target timeout
  and (optional, off by default like FS_GCS_ENABLE) its GCS-heartbeat failsafe;
* for GCSs: answers PARAM_REQUEST_LIST / READ / SET with those failsafe parameters (settable,
  live) and Table 1's GND_* values, MISSION_REQUEST_LIST with an empty mission and
  REQUEST_AUTOPILOT_CAPABILITIES with AUTOPILOT_VERSION.

Frames: the local NED origin is the world map's origin (its lower-left corner), so ``north =
y_world`` and ``east = x_world`` (conversions in :mod:`ugvlearn.autopilot.mavlink.client`).

Clock: the vehicle runs on its own clock, ``speedup`` times the wall clock. Physics, telemetry
intervals and failsafe timeouts all run on it. The client always runs on the wall clock, so
drive a client with ``speedup = 1``; other values are for watching the sim in a GCS.

How each autopilot reads a setpoint: :mod:`ugvlearn.autopilot.simrover.targets`; the test maps and
the lidar: :mod:`ugvlearn.autopilot.simrover.maps`.

Read :class:`SimRover` first (``_loop`` and ``_step``: the vehicle at 50 Hz; ``_handle``: one
MAVLink message), then :mod:`ugvlearn.guided` for the ArduPilot flavour.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field

from ugvlearn.autopilot.mapfile import save_map
from ugvlearn.autopilot.mavlink import protocol
from ugvlearn.autopilot.mavlink.link import load_signing_key
from ugvlearn.autopilot.mavlink.params import encode_param, param_value
from ugvlearn.autopilot.simrover.maps import (
    demo_map,
    lidar_scan,
    map_from_arg,
    obstacle_distance_cm,
)
from ugvlearn.autopilot.simrover.targets import Target, interpret, target_path
from ugvlearn.env import sitl_rover_config
from ugvlearn.guided import (
    ArduRoverParams,
    GuidedController,
    GuidedTarget,
    SitlRover,
    params_from,
    read_parm,
)
from ugvlearn.world import (
    ControllerConfig,
    RoverConfig,
    RoverState,
    World,
    WorldMap,
    bicycle_step,
)

mavutil, mavlink = protocol.mavutil, protocol.mavlink

LOOPBACK = ("127.0.0.1", "localhost", "::1")
ARM_REFUSED_TEXT = "Arm: AHRS: not using configured AHRS type"
"""What ArduPilot Rover says when asked to arm while its EKF settles (SITL, ~40 s after boot)."""
EARTH_RADIUS = 6_378_137.0
"""WGS-84 equatorial radius in metres (flat-earth GLOBAL_POSITION_INT)."""


# ---------------------------------------------------------------------------- parameters
SETTABLE_PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT",
                   "FS_ACTION", *(f.name for f in dataclasses.fields(ArduRoverParams)))
"""Parameters a GCS may change (the failsafes, ArduPilot's controller limits); the rest
describe the simulated rover."""
INT_PARAMS = ("COM_OBL_RC_ACT", "COM_RCL_EXCEPT", "GND_SP_CTRL_MODE", "FS_GCS_ENABLE",
              "FS_ACTION")


def vehicle_params(autopilot: int, config: SimRoverConfig, world: World) -> dict:
    """The vehicle's parameters (PARAM_VALUE), named as on the real autopilot.

    PX4: the offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT 5 = Hold / 7 = Disarm,
    COM_RCL_EXCEPT 4) and the GND_* values of the paper's Table 1 of the simulated rover.
    ArduPilot: the GCS failsafe (FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_ACTION 2 = Hold) and every
    field of :class:`ardurover.ArduRoverParams` (WP_SPEED, ATC_ACCEL_MAX, ...).
    The values are live: the vehicle reads them every step.
    """
    if autopilot == protocol.AUTOPILOT_PX4:
        r, c = world.rover, world.tracker.config
        return {"COM_OF_LOSS_T": config.offboard_loss_timeout,
                "COM_OBL_RC_ACT": 7 if config.offboard_loss_action == "disarm" else 5,
                "COM_RCL_EXCEPT": 4, "GND_L1_PERIOD": c.l1_period,
                "GND_L1_DAMPING": c.l1_damping, "GND_MAX_ANG": r.max_steer,
                "GND_WHEEL_BASE": r.wheel_base, "GND_SP_CTRL_MODE": 1}
    return {"FS_GCS_ENABLE": int(config.gcs_failsafe), "FS_GCS_TIMEOUT": config.gcs_timeout,
            "FS_ACTION": 2, **dataclasses.asdict(config.ardupilot)}


# ---------------------------------------------------------------------------- the vehicle
@dataclass(frozen=True)
class SimRoverConfig:
    """The simulated vehicle's identity, link and failsafe parameters."""

    autopilot: str = "px4"
    """"px4" (MAV_AUTOPILOT 12) or "ardupilot" (3): mode numbers and setpoint rules."""
    vehicle_type: int = protocol.TYPE_GROUND_ROVER
    """MAV_TYPE in the heartbeat (10; other values exist only to test that clients refuse)."""
    system_id: int = 1
    """Our MAVLink system id."""
    component_id: int = 1
    """Our component id (1: the autopilot)."""
    speedup: float = 1.0
    """Vehicle clock / wall clock."""
    offboard_loss_timeout: float = 1.0
    """PX4 COM_OF_LOSS_T, seconds without a setpoint in OFFBOARD before the failsafe."""
    offboard_loss_action: str = "hold"
    """PX4 COM_OBL_RC_ACT: "hold" (5) or "disarm" (7)."""
    offboard_prestream: float = 1.0
    """PX4 refuses OFFBOARD unless setpoints have streamed for this long (s)."""
    guided_timeout: float = 3.0
    """ArduPilot: a heading + speed target older than this (s) stops the rover."""
    ardupilot: ArduRoverParams = field(default_factory=ArduRoverParams)
    """ArduPilot: the GUIDED controllers' parameters (WP_SPEED, ATC_ACCEL_MAX, ...; rover.parm)."""
    arm_delay: float = 0.0
    """Seconds (vehicle clock) after start during which arming is refused as ArduPilot refuses
    it while its EKF settles ("PreArm: AHRS: not using configured AHRS type")."""
    guided_delay: float = 0.0
    """Seconds (vehicle clock) after start during which GUIDED is refused as ArduPilot refuses
    it before it has a position: acknowledged, then "Flight mode change failed"."""
    obstacle_distance: bool | None = None
    """Whether OBSTACLE_DISTANCE can be requested (None: the flavour's default, PX4 yes,
    ArduPilot no: ArduPilot Rover does not send it)."""
    gcs_failsafe: bool = False
    """ArduPilot FS_GCS_ENABLE: hold when the GCS heartbeat stops (default off, as in AP)."""
    gcs_timeout: float = 5.0
    """ArduPilot FS_GCS_TIMEOUT in seconds."""
    wp_speed: float = 2.0
    """PX4: speed (m/s) for position-only targets (ArduPilot: ``ardupilot.WP_SPEED``)."""
    lookahead: float = 1.0
    """Seconds of a position + velocity setpoint extrapolated into the tracked path."""
    along_track_gain: float = 1.0
    """Speed correction (1/s) per metre the rover lags its position setpoint."""
    position_tolerance: float = 0.5
    """Acceptance radius (m): a position / hold target closer than this is reached (stop)."""
    lidar_range: float = 5.0
    """OBSTACLE_DISTANCE max range in metres (the env's sensing range)."""
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    """(lat deg, lon deg, alt m) of the local origin, for GLOBAL_POSITION_INT."""
    default_rates: dict = field(default_factory=lambda: {
        protocol.MSG_SYS_STATUS: 1.0, protocol.MSG_LOCAL_POSITION_NED: 10.0,
        protocol.MSG_ATTITUDE: 10.0,
        protocol.MSG_GLOBAL_POSITION_INT: 5.0, protocol.MSG_OBSTACLE_DISTANCE: 0.0})
    """Message id -> rate in Hz before any SET_MESSAGE_INTERVAL (0: off)."""


class SimRover:
    """A MAVLink vehicle around a :class:`world.World`.

    Args:
        url: pymavlink connection string. ``udpout:127.0.0.1:14550`` talks to a GCS or client
            listening there (like PX4 SITL); ``udpin:127.0.0.1:PORT`` waits for a client.
            Non-loopback addresses are refused unless ``allow_remote``.
        world_map: the map (default :func:`demo_map`).
        config: :class:`SimRoverConfig`.
        rover, controller: the ``world`` rover body and L1 / speed controllers (defaults: the
            env's, i.e. the paper's Table 1).
        signing_key: optional 32-byte MAVLink 2 signing key (unsigned input is then dropped).
        allow_remote: permit a non-loopback address.
    Use :meth:`start` / :meth:`stop` (a background thread) or :meth:`run` (blocking).
    Test hooks: ``mute_telemetry`` (stop position / attitude, keep heartbeats) and
    ``mute_heartbeat``.
    """

    def __init__(self, url: str = "udpout:127.0.0.1:14550", world_map: WorldMap | None = None,
                 config: SimRoverConfig | None = None, rover: RoverConfig | None = None,
                 controller: ControllerConfig | None = None, signing_key: bytes | None = None,
                 allow_remote: bool = False):
        self.config = config or SimRoverConfig()
        if self.config.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot'; got {self.config.autopilot}")
        host = url.split(":")[1] if url.count(":") >= 2 else ""
        if url.startswith("tcp:"):
            raise ValueError(f"simrover listens for a TCP client: use tcpin:HOST:PORT, not {url!r}")
        if url.startswith(("udp", "tcp")) and host not in LOOPBACK and not allow_remote:
            raise ValueError(f"simrover binds to loopback only; {url!r} needs allow_remote=True")
        self.url = url
        self.autopilot = (protocol.AUTOPILOT_PX4 if self.config.autopilot == "px4"
                          else protocol.AUTOPILOT_ARDUPILOT)
        ardupilot = self.autopilot == protocol.AUTOPILOT_ARDUPILOT
        if ardupilot and rover is None:
            rover = sitl_rover_config(SitlRover())
        self.world = World(world_map or demo_map(), rover, controller)
        self.guided = GuidedController(self.config.ardupilot) if ardupilot else None
        self.signing_key = signing_key
        self.conn = None
        self.lock = threading.Lock()
        self.armed = False
        self.mode = "manual" if ardupilot else "hold"          # ArduPilot boots in MANUAL
        self.target: Target | GuidedTarget | None = None
        self.stream_start = None            # vehicle time the current setpoint stream began
        self.last_setpoint = -math.inf      # vehicle time of the last accepted setpoint
        self.last_gcs_heartbeat = -math.inf
        self.params = vehicle_params(self.autopilot, self.config, self.world)
        self.rates = dict(self.config.default_rates)
        self.next_send = {k: 0.0 for k in self.rates}
        self.events: list[tuple[float, str]] = []
        self.sent = {k: 0 for k in self.rates}
        self.collisions = 0
        self.setpoints_received = 0
        self.mute_telemetry = False
        self.mute_heartbeat = False
        self.frozen = False                 # test hook: like SIGSTOP, nothing runs or is read
        self._path_dirty = False
        self._stop = threading.Event()
        self._thread = None
        self._next_hb = 0.0

    # ------------------------------------------------------------------ clock and life cycle
    @property
    def now(self) -> float:
        """Vehicle clock in seconds since start (the simulated time)."""
        return self.world.time

    def start(self) -> SimRover:
        """Open the link and run in a background daemon thread."""
        self._open()
        self._thread = threading.Thread(target=self._loop, name="simrover", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close the link."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.conn is not None:
            self.conn.close()

    def run(self, duration: float | None = None) -> None:
        """Run in this thread for ``duration`` wall seconds (None: until :meth:`stop`)."""
        self._open()
        try:
            self._loop(duration)
        finally:
            self.conn.close()

    def __enter__(self) -> SimRover:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _open(self) -> None:
        self.conn = mavutil.mavlink_connection(self.url, source_system=self.config.system_id,
                                               source_component=self.config.component_id)
        if self.signing_key is not None:
            self.conn.setup_signing(self.signing_key, sign_outgoing=True)

    def event(self, text: str, severity: int = 6) -> None:
        """Record ``text`` and send it as STATUSTEXT (severity 6 = info, 4 = warning)."""
        self.events.append((self.now, text))
        self.conn.mav.statustext_send(severity, text.encode()[:50])

    # ------------------------------------------------------------------ main loop
    def _loop(self, duration: float | None = None) -> None:
        dt = self.world.rover.dt
        wall0 = time.monotonic()
        sim0 = self.now
        while not self._stop.is_set():
            wall = time.monotonic() - wall0
            if duration is not None and wall >= duration:
                break
            goal = sim0 + wall * self.config.speedup
            if self.frozen:                          # the vehicle's clock stops with it
                sim0 -= dt / self.config.speedup
                time.sleep(dt)
                continue
            n = 0
            while self.now + 0.5 * dt < goal and n < 10:
                with self.lock:
                    self._step()
                n += 1
            if n == 10:                              # fell behind: do not try to catch up
                sim0 += goal - self.now
            self._receive(wall_timeout=dt / self.config.speedup / 2)
            self._send_due()

    def _step(self) -> None:
        """One physics step plus the failsafes."""
        self._failsafes()
        if self.guided is not None:
            self._guided_step()
        else:
            self._px4_step()
        if self.world.in_collision(self.world.state.p):
            self.collisions += 1
            s = self.world.state
            self.world.state = RoverState(p=s.p, yaw=s.yaw)     # stuck against it
            if self.collisions == 1:
                self.event("collision", 2)

    def _guided_step(self) -> None:
        """ArduPilot: GUIDED follows its target (none: stop); HOLD, MANUAL and disarmed
        coast with the throttle at zero (:mod:`ugvlearn.guided`)."""
        w, dt = self.world, self.world.rover.dt
        if not (self.armed and self.mode == "guided"):
            target = GuidedTarget("coast")
        else:
            target = self.target or GuidedTarget("stop")
        s = w.state
        steer, accel = self.guided.command(target, s.p, s.yaw, s.v, dt)
        w.state = bicycle_step(s, steer, accel, w.rover)
        w.time += dt

    def _px4_step(self) -> None:
        """PX4: OFFBOARD follows the setpoint with the env's L1 / speed PI tracker."""
        w, dt = self.world, self.world.rover.dt
        active = self.armed and self._following() and self.target is not None
        path = None
        if active and (self._path_dirty or w.tracker.path is None):
            path = target_path(self.target, w.state.p, self.config, w.rover.max_brake)
            if path is None:
                active = False
        self._path_dirty = False
        if not active:
            w.tracker.path = None                        # brake, wheels straight
        w.drive(path, dt)

    def _following(self) -> bool:
        return self.mode == ("offboard" if self.autopilot == protocol.AUTOPILOT_PX4 else "guided")

    def _failsafes(self) -> None:
        c, t = self.config, self.now
        if not self.armed:
            return
        p = self.params
        if self.autopilot == protocol.AUTOPILOT_PX4 and self.mode == "offboard":
            if t - self.last_setpoint > p["COM_OF_LOSS_T"]:
                self.mode = "hold"
                action = "disarm" if int(p["COM_OBL_RC_ACT"]) == 7 else "hold"
                self.armed = self.armed and action != "disarm"
                self.event(f"Failsafe: offboard lost, {action}", 4)
        if self.autopilot == protocol.AUTOPILOT_ARDUPILOT and self.mode == "guided":
            if (self.target is not None and self.target.kind == "heading"
                    and t - self.target.time > c.guided_timeout):
                self.target = None
                self.event("target not received last 3secs, stopping", 4)
            if p["FS_GCS_ENABLE"] >= 1 and t - self.last_gcs_heartbeat > p["FS_GCS_TIMEOUT"]:
                self.mode = "hold"
                self.event("Failsafe: GCS lost, hold", 4)

    # ------------------------------------------------------------------ receiving
    def _receive(self, wall_timeout: float) -> None:
        deadline = time.monotonic() + wall_timeout
        while True:
            left = deadline - time.monotonic()
            try:
                msg = self.conn.recv_match(blocking=left > 0, timeout=max(left, 0.0))
            except (OSError, ValueError):
                return
            if msg is None:
                return
            with self.lock:
                self._handle(msg)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        if kind == "HEARTBEAT":
            if msg.type == protocol.TYPE_GCS or msg.autopilot == protocol.AUTOPILOT_INVALID:
                self.last_gcs_heartbeat = self.now
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.config.system_id):
            return
        if kind == "COMMAND_LONG":
            result = self._command(msg)
            self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                           msg.get_srcComponent())
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._param_value(name)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id if msg.param_index < 0 else \
                list(self.params)[msg.param_index] if msg.param_index < len(self.params) else None
            if name in self.params:
                self._param_value(name)
        elif kind == "PARAM_SET":
            if msg.param_id in SETTABLE_PARAMS and msg.param_id in self.params:
                value = param_value(msg, self.autopilot)
                self.params[msg.param_id] = value
                self.event(f"{msg.param_id} = {value:g}")
                if self.guided is not None and msg.param_id in ArduRoverParams.__annotations__:
                    self.guided.params = dataclasses.replace(self.guided.params,
                                                             **{msg.param_id: value})
            if msg.param_id in self.params:
                self._param_value(msg.param_id)              # the echo confirms the value
        elif kind == "MISSION_REQUEST_LIST":                 # GCSs ask; we have no mission
            self.conn.mav.mission_count_send(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                             msg.mission_type)

    def _param_value(self, name: str) -> None:
        """PARAM_VALUE of ``name``: integers as each autopilot encodes them (PX4 bytewise)."""
        names = list(self.params)
        value = self.params[name]
        if name in INT_PARAMS:
            field_value, ptype = encode_param(int(value), self.autopilot)
        else:
            field_value, ptype = float(value), mavlink.MAV_PARAM_TYPE_REAL32
        self.conn.mav.param_value_send(name.encode(), field_value, ptype, len(names),
                                       names.index(name))

    def _setpoint(self, msg) -> None:
        t = self.now
        if self.autopilot == protocol.AUTOPILOT_ARDUPILOT and self.mode != "guided":
            return                                   # ArduPilot ignores targets outside GUIDED
        tgt, reason = interpret(msg, self.autopilot, t)
        if tgt is None:
            if not self.events or self.events[-1][1] != reason:
                self.event(reason, 4)
            return
        if t - self.last_setpoint > self.params.get("COM_OF_LOSS_T", 1.0):
            self.stream_start = t                    # a new stream begins
        self.last_setpoint = t
        self.setpoints_received += 1
        self.target = tgt
        self._path_dirty = True

    def _command(self, msg) -> int:
        """Execute one COMMAND_LONG; returns the MAV_RESULT."""
        cmd = msg.command
        if cmd == protocol.CMD_ARM_DISARM:
            if msg.param1 > 0.5 and not self.armed and self.now < self.config.arm_delay:
                self.event(ARM_REFUSED_TEXT, 3)              # ArduPilot's EKF is settling
                return mavlink.MAV_RESULT_FAILED
            self.armed = msg.param1 > 0.5
            self.event("Armed" if self.armed else "Disarmed")
            self._next_hb = self.now                 # announce the change at once
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == protocol.CMD_DO_SET_MODE:
            return self._set_mode(int(msg.param1), int(msg.param2), int(msg.param3))
        if cmd == protocol.CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(msg.param1), msg.param2
            if msg_id == protocol.MSG_OBSTACLE_DISTANCE and not self.sends_obstacle_distance:
                self.event(f"No ap_message for mavlink id ({msg_id})", 6)
                return mavlink.MAV_RESULT_DENIED             # as ArduPilot Rover answers
            if msg_id not in self.rates:
                return mavlink.MAV_RESULT_UNSUPPORTED
            if interval < 0:
                self.rates[msg_id] = 0.0
            elif interval == 0:
                self.rates[msg_id] = self.config.default_rates[msg_id]
            else:
                self.rates[msg_id] = 1e6 / interval
            self.next_send[msg_id] = self.now
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == 520:                          # MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
            self.conn.mav.autopilot_version_send(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, self.config.system_id)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == 512:                                          # MAV_CMD_REQUEST_MESSAGE
            if int(msg.param1) not in self.rates:
                return mavlink.MAV_RESULT_UNSUPPORTED
            self._send(int(msg.param1))
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    @property
    def sends_obstacle_distance(self) -> bool:
        """Whether OBSTACLE_DISTANCE can be requested (``SimRoverConfig.obstacle_distance``)."""
        if self.config.obstacle_distance is not None:
            return self.config.obstacle_distance
        return self.autopilot == protocol.AUTOPILOT_PX4

    def _set_mode(self, base: int, main: int, sub: int) -> int:
        if not base & protocol.CUSTOM_MODE_FLAG:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if self.autopilot == protocol.AUTOPILOT_PX4:
            names = {v: k for k, v in protocol.PX4_MODES.items()}
            name = names.get((main, sub)) or names.get((main, 0))
        else:
            name = {v: k for k, v in protocol.ARDUPILOT_MODES.items()}.get(main)
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if name == "guided" and self.now < self.config.guided_delay:
            self.event("Flight mode change failed", 4)        # ArduPilot acks, then says so
            return mavlink.MAV_RESULT_ACCEPTED
        if name == "offboard":
            t = self.now
            streaming = (t - self.last_setpoint <= self.params["COM_OF_LOSS_T"]
                         and self.stream_start is not None
                         and t - self.stream_start >= self.config.offboard_prestream)
            if not streaming:
                self.event("Offboard refused: no setpoint stream", 4)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if name != self.mode:
            self.mode = name
            if name == "guided":
                self.target = None
            self.event(f"Mode {name}")
            self._next_hb = self.now                 # announce the change at once
        return mavlink.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ sending
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the current mode."""
        return protocol.custom_mode_for(self.autopilot, self.mode)

    def _send_due(self) -> None:
        t = self.now
        if t >= self._next_hb:
            self._next_hb = t + 1.0
            if not self.mute_heartbeat:
                self._heartbeat()
        if self.mute_telemetry:
            return
        for msg_id, rate in self.rates.items():
            if rate > 0 and t >= self.next_send[msg_id]:
                self.next_send[msg_id] = max(self.next_send[msg_id] + 1.0 / rate, t)
                self._send(msg_id)

    def _heartbeat(self) -> None:
        base = protocol.CUSTOM_MODE_FLAG | (protocol.ARMED_FLAG if self.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(self.config.vehicle_type, self.autopilot, base,
                                     self.custom_mode(), status)

    def _send(self, msg_id: int) -> None:
        s, t = self.world.state, self.now
        ms = int(t * 1000) & 0xFFFFFFFF
        n, e = protocol.world_to_ned(s.p)
        vn, ve = protocol.world_to_ned(s.velocity)
        mav = self.conn.mav
        if msg_id == protocol.MSG_LOCAL_POSITION_NED:
            mav.local_position_ned_send(ms, n, e, 0.0, vn, ve, 0.0)
        elif msg_id == protocol.MSG_ATTITUDE:
            mav.attitude_send(ms, 0.0, 0.0, protocol.world_yaw_to_ned(s.yaw), 0.0, 0.0, -s.yaw_rate)
        elif msg_id == protocol.MSG_GLOBAL_POSITION_INT:
            lat0, lon0, alt0 = self.config.home
            lat = lat0 + math.degrees(n / EARTH_RADIUS)
            lon = lon0 + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
            hdg = int(round(math.degrees(protocol.world_yaw_to_ned(s.yaw)) * 100)) % 36000
            mav.global_position_int_send(ms, int(lat * 1e7), int(lon * 1e7), int(alt0 * 1000),
                                         0, int(vn * 100), int(ve * 100), 0, hdg)
        elif msg_id == protocol.MSG_SYS_STATUS:
            sensors = 0x20 | 0x04 | 0x02 | 0x01   # GPS, mag, accel, gyro: present, enabled, healthy
            mav.sys_status_send(sensors, sensors, sensors, 100, 12600, -1, 90, 0, 0, 0, 0, 0, 0)
        elif msg_id == protocol.MSG_OBSTACLE_DISTANCE:
            r = self.config.lidar_range
            d = lidar_scan(self.world.map.grid, s.p, s.yaw, r)
            mav.obstacle_distance_send(int(t * 1e6), 0, obstacle_distance_cm(d, 10, int(r * 100)),
                                       5, 10, int(r * 100), 5.0, 0.0, 12)
        else:
            return
        self.sent[msg_id] = self.sent.get(msg_id, 0) + 1


# ------------------------------------------------------------------------------ the cli
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``ugvlearn simrover``."""
    parser.add_argument("--connect", default="udpout:127.0.0.1:14550",
                        help="pymavlink URL to talk to (default: a GCS/client listening on "
                             "127.0.0.1:14550, like PX4 SITL)")
    parser.add_argument("--listen", metavar="[tcp:]HOST:PORT", default=None,
                        help="instead wait for a client on this UDP address (udpin), or with "
                             "tcp: for a TCP client, as ArduPilot SITL does on 5760")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    parser.add_argument("--map", default=None,
                        help="'demo' (default), a seed (int) or a map .npz file")
    parser.add_argument("--obstacles", type=int, default=50, help="obstacles for a seed map")
    parser.add_argument("--save-map", default=None, help="write the map to this .npz and go on")
    parser.add_argument("--speedup", type=float, default=1.0, help="vehicle clock / wall clock")
    parser.add_argument("--duration", type=float, default=None, help="stop after N wall s")
    parser.add_argument("--system-id", type=int, default=1)
    parser.add_argument("--arm-delay", type=float, default=0.0,
                        help="refuse arming for the first N s, as ArduPilot does while its EKF "
                             "settles")
    parser.add_argument("--guided-delay", type=float, default=0.0,
                        help="refuse GUIDED for the first N s, as ArduPilot does before it has "
                             "a position")
    parser.add_argument("--obstacle-distance", choices=("on", "off"), default=None,
                        help="whether OBSTACLE_DISTANCE can be requested (default: PX4 on, "
                             "ArduPilot off, as the real ones)")
    parser.add_argument("--params", metavar="FILE", default=None,
                        help="an ArduPilot parameter file for the model (e.g. ugvlearn's "
                             "ugvlearn/data/ardupilot/ugvlearn.parm; default: SITL's rover.parm)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="an ArduPilot parameter of the model, e.g. WP_SPEED=2, after "
                             "--params (repeatable)")
    parser.add_argument("--signing-key", default=None, help="file with a MAVLink 2 key")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback address (default: loopback only)")


def run(args: argparse.Namespace) -> int:
    """``ugvlearn simrover``: run the simulated rover until Ctrl-C or ``--duration``."""
    wm = map_from_arg(args.map, args.obstacles)
    if args.save_map:
        save_map(args.save_map, wm)
    url = args.connect
    if args.listen:
        url = (f"tcpin:{args.listen[4:]}" if args.listen.startswith("tcp:")
               else f"udpin:{args.listen}")
    params = read_parm(args.params) if args.params else {}
    for item in args.param:
        name, _, value = item.partition("=")
        if name not in ArduRoverParams.__annotations__:
            raise SystemExit(f"ugvlearn simrover: unknown --param {name!r}; one of "
                             + ", ".join(ArduRoverParams.__annotations__))
        params[name] = float(value)
    failsafe = {k: v for k, v in (("gcs_failsafe", params.get("FS_GCS_ENABLE")),
                                  ("gcs_timeout", params.get("FS_GCS_TIMEOUT"))) if v is not None}
    if "gcs_failsafe" in failsafe:
        failsafe["gcs_failsafe"] = bool(failsafe["gcs_failsafe"])
    cfg = SimRoverConfig(autopilot=args.autopilot, speedup=args.speedup,
                         system_id=args.system_id, arm_delay=args.arm_delay,
                         guided_delay=args.guided_delay,
                         obstacle_distance=None if args.obstacle_distance is None
                         else args.obstacle_distance == "on",
                         ardupilot=params_from(params), **failsafe)
    sim = SimRover(url, wm, cfg, signing_key=load_signing_key(args.signing_key),
                   allow_remote=args.allow_remote)
    print(f"simrover ({args.autopilot}) on {url}: start {wm.start.round(2)}, "
          f"goal {wm.goal.round(2)}", flush=True)
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        pass
    return 0
