"""The parameter protocol, and what the client reads with it: the autopilot's limits and its
failsafe settings.

Read :func:`read_param` first (PARAM_REQUEST_READ -> PARAM_VALUE), then :func:`param_value`
(PX4 sends integers bytewise), then :func:`read_limits` and :func:`failsafe_warnings`.
:class:`ugvlearn.autopilot.mavlink.client.RoverClient` wraps each as a method.

Limits the autopilot imposes
----------------------------
ArduPilot caps GUIDED speed at ``WP_SPEED`` and ramps its speed target at ``ATC_ACCEL_MAX``
(1 m/s^2 by default; ``ATC_DECEL_MAX`` when slowing, if set), turns at most
``ATC_STR_RAT_MAX`` and ``ATC_TURN_MAX_G``; PX4's rover modules have ``RO_SPEED_LIM``,
``RO_ACCEL_LIM``, ``RO_DECEL_LIM`` and ``RO_YAW_RATE_LIM``. The deploy loop
(:func:`ugvlearn.autopilot.drive.loop.plan_limits`) plans within them.

Vehicle-side failsafes that back the client up (set them before a real drive)
-----------------------------------------------------------------------------
* PX4: ``COM_OF_LOSS_T`` (1 s) without setpoints in OFFBOARD -> ``COM_OBL_RC_ACT``
  (5 = Hold, 7 = Disarm); ``COM_RCL_EXCEPT = 4`` lets OFFBOARD run without an RC link.
* ArduPilot Rover: heading + speed GUIDED targets time out after 3 s and the rover stops (but
  stays GUIDED and armed); ``FS_GCS_ENABLE = 1`` (default 0!) with ``FS_GCS_TIMEOUT`` (5 s)
  and ``FS_ACTION = 2`` (Hold) stops it when our heartbeat disappears.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field

from ugvlearn.autopilot.mavlink.protocol import AUTOPILOT_PX4, CommandError, mavlink

log = logging.getLogger("ugvlearn.autopilot.mavlink.client")

LIMIT_PARAMS_ARDUPILOT = ("WP_SPEED", "ATC_ACCEL_MAX", "ATC_DECEL_MAX", "ATC_STR_RAT_MAX",
                          "ATC_TURN_MAX_G")
"""ArduPilot Rover's speed (m/s), acceleration, deceleration (m/s^2), turn-rate (deg/s) and
lateral-acceleration (g) limits, in that order (:func:`read_limits`)."""
LIMIT_PARAMS_PX4 = ("RO_SPEED_LIM", "RO_ACCEL_LIM", "RO_DECEL_LIM", "RO_YAW_RATE_LIM")
"""PX4's rover modules' (v1.15 and later) speed, acceleration, deceleration and yaw-rate
limits, in the same units."""
INT_PARAM_TYPES = (1, 2, 3, 4, 5, 6)
"""MAV_PARAM_TYPE_UINT8 ... INT32: PX4 sends these bytewise in PARAM_VALUE's float."""


# ------------------------------------------------------------------------ the value field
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


# ------------------------------------------------------------------------- the protocol
def read_param(link, autopilot: int, name: str, timeout: float) -> float | None:
    """PARAM_REQUEST_READ ``name`` on ``link`` (a :class:`~ugvlearn.autopilot.mavlink.link.Link`);
    its value, or None if the vehicle does not answer within ``timeout`` s."""
    with link.cv:
        link.params.pop(name, None)
    link.send("param_request_read", link.target_system, link.target_component, name.encode(),
              -1)
    return _wait_param(link, autopilot, name, timeout)


def set_param(link, autopilot: int, name: str, value: float, timeout: float) -> float:
    """PARAM_SET; returns the value the vehicle echoes (raises
    :class:`~ugvlearn.autopilot.mavlink.protocol.CommandError` if it does not echo ``value``)."""
    field_value, ptype = encode_param(value, autopilot)
    with link.cv:
        link.params.pop(name, None)
    link.send("param_set", link.target_system, link.target_component, name.encode(),
              field_value, ptype)
    got = _wait_param(link, autopilot, name, timeout)
    if got is None or not math.isclose(got, float(value), rel_tol=1e-6):
        raise CommandError(f"parameter {name} = {value} not confirmed (vehicle says {got})")
    return got


def _wait_param(link, autopilot: int, name: str, timeout: float) -> float | None:
    """The value of the next PARAM_VALUE ``name`` heard (None after ``timeout`` s)."""
    if not link.wait(lambda: name in link.params, timeout):
        return None
    with link.cv:
        return param_value(link.params[name], autopilot)


# ------------------------------------------------------------------------------ limits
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
        """One line: what was read, read as the autopilot reads it (ArduPilot's
        ATC_DECEL_MAX 0 is "as ATC_ACCEL_MAX")."""
        if not self.params:
            return "no limits read"
        unit = dict(zip(LIMIT_PARAMS_ARDUPILOT, (" m/s", " m/s^2", " m/s^2", " deg/s", " g")))
        unit.update(zip(LIMIT_PARAMS_PX4, (" m/s", " m/s^2", " m/s^2", " deg/s")))
        parts = []
        for k, v in self.params.items():
            text = f"{k} {'?' if v is None else f'{v:g}'}{unit.get(k, '')}"
            if k == "ATC_DECEL_MAX" and v == 0 and self.decel:
                text = f"{k} 0 (= ATC_ACCEL_MAX, {self.decel:g} m/s^2)"
            parts.append(text)
        return ", ".join(parts)


def read_limits(read, autopilot: int) -> AutopilotLimits:
    """The speed, acceleration and turn limits the autopilot imposes, each read with
    ``read(name) -> float | None``. ArduPilot: WP_SPEED, ATC_ACCEL_MAX, ATC_DECEL_MAX (0: the
    same as ATC_ACCEL_MAX), ATC_STR_RAT_MAX, ATC_TURN_MAX_G. PX4's rover modules:
    RO_SPEED_LIM, RO_ACCEL_LIM, RO_DECEL_LIM, RO_YAW_RATE_LIM. A limit that is missing (an
    older PX4 has none of these) or not positive counts as unknown (None)."""
    names = LIMIT_PARAMS_PX4 if autopilot == AUTOPILOT_PX4 else LIMIT_PARAMS_ARDUPILOT
    got = {n: read(n) for n in names}
    values = [got[n] for n in names] + [None] * (5 - len(names))     # PX4: no lateral
    speed, accel, decel, rate, lateral = (v if v is not None and v > 0 else None
                                          for v in values)
    return AutopilotLimits(speed=speed, accel=accel, decel=decel or accel,
                           turn_rate=None if rate is None else math.radians(rate),
                           lateral=None if lateral is None else lateral * 9.80665, params=got)


def failsafe_warnings(read, autopilot: int) -> list[str]:
    """Warnings about the vehicle-side failsafes (module docstring), each parameter read with
    ``read(name)``; empty: all set. PX4: COM_OF_LOSS_T <= 2 s and COM_OBL_RC_ACT Hold (5) or
    Disarm (7). ArduPilot: FS_GCS_ENABLE on (the 3 s GUIDED timeout works regardless)."""
    warn = []
    if autopilot == AUTOPILOT_PX4:
        t, act = read("COM_OF_LOSS_T"), read("COM_OBL_RC_ACT")
        if t is None or t > 2.0:
            warn.append(f"COM_OF_LOSS_T = {t}: set <= 2 s (offboard-loss failsafe delay)")
        if act is None or int(act) not in (5, 7):
            warn.append(f"COM_OBL_RC_ACT = {act}: set 5 (Hold) or 7 (Disarm)")
    else:
        fs = read("FS_GCS_ENABLE")
        if not fs:
            warn.append(f"FS_GCS_ENABLE = {fs}: the GCS failsafe is off; only the 3 s "
                        "GUIDED timeout stops the rover if this client dies")
    for w in warn:
        log.info("failsafe check: %s", w)
    return warn
