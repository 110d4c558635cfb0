"""The `ardupilot` vehicle profile against ArduPilot Rover SITL: record manoeuvres, fit, residuals.

    python benchmarks/fit_vehicle.py                          # fit the committed SITL log
    python benchmarks/fit_vehicle.py --record tcp:127.0.0.1:5760 --log FILE.csv
                                                              # drive the manoeuvres, log them

The profile (``ugvlearn.guided``: the client's heading + speed targets, ArduPilot's GUIDED
controllers, SITL's rover) has the autopilot's own parameters (``ugvlearn/data/ardupilot/
ugvlearn.parm``) and a few constants that are no ArduPilot parameter: how fast the turn rate
follows its target, and how late the autopilot acts on a target. Those are fitted here, to a
log of manoeuvres driven on ArduPilot Rover SITL with that parameter file: speed steps up and
down, a stop from speed, S-bends at two speeds, and speed steps and a stop at the plans' limits
(6 and 7.5 m/s^2). Each manoeuvre is a trajectory followed as
``ugvlearn drive`` follows a plan (the same client, heading form). The fit replays every
manoeuvre in the model from the logged start state, closed loop (the model's own targets),
and minimises the squared error of speed and yaw rate over a grid of the constants; it prints
the RMS and largest errors per manoeuvre before and after the fit, and with the constants
``guided.SitlRover`` ships where they differ from the fit's (on the committed log the grid's
costs differ by less than 0.1 %: the log does not tell the constants apart, and the shipped
ones, fitted before the ramps were raised, stay). ``--record`` drives the
manoeuvres on a running autopilot (start it as its own documentation says, with the
parameter file among its defaults) and writes the log.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np

from ugvlearn import guided, world

HERE = os.path.dirname(os.path.abspath(__file__))
LOG = os.path.join(HERE, "data", "sitl_manoeuvres.csv")
PARAMS = os.path.join(os.path.dirname(HERE), "ugvlearn", "data", "ardupilot", "ugvlearn.parm")
COLUMNS = ("manoeuvre", "t", "x", "y", "yaw", "speed", "yaw_rate", "cmd_speed")


# ============================================================================ manoeuvres
class PolylineTrajectory:
    """A timed trajectory along a polyline: ``position(t)``, ``velocity(t)``,
    ``acceleration(t)`` and ``duration``, as the planner's are read by the client.

    ``points`` (m, 2) is the path; ``speeds`` (m,) the speed at each point, reached with
    constant acceleration between points."""

    def __init__(self, points, speeds):
        self.points = np.asarray(points, dtype=float)
        v = np.asarray(speeds, dtype=float)
        ds = np.hypot(*np.diff(self.points, axis=0).T)
        dt = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-9)
        self.times = np.concatenate([[0.0], np.cumsum(dt)])
        self.speeds, self.s = v, np.concatenate([[0.0], np.cumsum(ds)])
        self.duration = float(self.times[-1])

    def _at(self, t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        tau = t - self.times[i]
        seg_t = np.maximum(self.times[i + 1] - self.times[i], 1e-9)
        a = (self.speeds[i + 1] - self.speeds[i]) / seg_t
        return i, tau, a

    def position(self, t):
        i, tau, a = self._at(t)
        s = self.s[i] + self.speeds[i] * tau + 0.5 * a * tau ** 2
        u = np.clip((s - self.s[i]) / np.maximum(self.s[i + 1] - self.s[i], 1e-9), 0, 1)
        p0, p1 = self.points[i], self.points[i + 1]
        return p0 + (p1 - p0) * np.asarray(u)[..., None]

    def velocity(self, t):
        i, tau, a = self._at(t)
        d = self.points[i + 1] - self.points[i]
        d = d / np.maximum(np.hypot(*np.moveaxis(d, -1, 0)), 1e-9)[..., None]
        return d * np.asarray(self.speeds[i] + a * tau)[..., None]

    def acceleration(self, t):
        return np.zeros_like(np.asarray(self.velocity(t)))


def speed_profile(s: np.ndarray, targets: np.ndarray, accel: float) -> np.ndarray:
    """Speeds at the arc lengths ``s`` (m,): ``targets`` (m,) where reachable from 0.3 m/s at
    the start and down to 0 at the end, changing at most at ``accel`` m/s^2 (a forward and a
    backward pass, as a planner's speed profile)."""
    v = np.minimum(targets, np.inf)
    v[0] = min(v[0], 0.3)
    ds = np.diff(s)
    for k in range(1, len(v)):
        v[k] = min(v[k], math.sqrt(v[k - 1] ** 2 + 2 * accel * ds[k - 1]))
    v[-1] = 0.0
    for k in range(len(v) - 2, -1, -1):
        v[k] = min(v[k], math.sqrt(v[k + 1] ** 2 + 2 * accel * ds[k]))
    return v


def straight(steps, accel: float = 2.25) -> tuple:
    """Points every 0.25 m along +x; ``steps`` [(until s m, speed m/s)], changed at
    ``accel``."""
    s = np.arange(0.0, steps[-1][0] + 1e-9, 0.25)
    ends = np.array([u for u, _ in steps])
    targets = np.array([steps[min(np.searchsorted(ends, x), len(steps) - 1)][1] for x in s])
    return np.column_stack([s, np.zeros_like(s)]), speed_profile(s, targets, accel)


def bends(speed: float, radius: float, lead: float = 6.0, accel: float = 2.0) -> tuple:
    """A straight lead-in, a left and a right quarter circle of ``radius``, a straight, at
    ``speed`` (ramps at ``accel``)."""
    pts = [np.array([x, 0.0]) for x in np.arange(0.0, lead, 0.25)]
    c1 = np.array([lead, radius])
    for a in np.linspace(-math.pi / 2, 0.0, int(radius * math.pi / 2 / 0.25) + 1):
        pts.append(c1 + radius * np.array([math.cos(a), math.sin(a)]))
    c2 = np.array([lead + 2 * radius, radius])
    for a in np.linspace(math.pi, math.pi / 2, int(radius * math.pi / 2 / 0.25) + 1)[1:]:
        pts.append(c2 + radius * np.array([math.cos(a), math.sin(a)]))
    end = pts[-1]
    pts = np.array(pts + [end + np.array([x, 0.0]) for x in np.arange(0.25, lead, 0.25)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    return pts, speed_profile(s, np.full_like(s, speed), accel)


MANOEUVRES = {
    "speed steps": straight([(20.0, 4.0), (34.0, 1.5), (48.0, 3.0), (60.0, 3.0)]),
    "stop from 4 m/s": straight([(30.0, 4.0)], accel=3.0),
    "bends at 2 m/s": bends(2.0, 4.0),
    "bends at 3.5 m/s": bends(3.5, 9.0, lead=10.0),
    "hard speed steps": straight([(14.0, 4.5), (24.0, 1.5), (40.0, 4.5), (52.0, 4.5)], accel=6.0),
    "hard stop from 4.5 m/s": straight([(25.0, 4.5)], accel=7.5),
}
"""name -> (points, speeds) in the rover's frame (x ahead), every one a plan the planner
could make on the profile: speeds at most 4.5 m/s, speed changes at up to 6 m/s^2 and stops at
up to 7.5 m/s^2 (75 % of ATC_ACCEL_MAX and ATC_DECEL_MAX, as ``guided.ardupilot_caps``)."""


def placed(points: np.ndarray, p0: np.ndarray, yaw: float) -> np.ndarray:
    """``points`` of the rover's frame in the world, the rover at ``p0`` heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return p0 + points @ np.array([[c, s], [-s, c]])


# ============================================================================ recording
def record(url: str, path: str, ready_timeout: float = 120.0) -> None:
    """Drive every manoeuvre on the autopilot at ``url`` and write the log to ``path``."""
    from ugvlearn.autopilot.mavlink import client as mavlink

    rows = []
    client = mavlink.RoverClient(url, mavlink.ClientConfig(connect_timeout=30.0))
    client.connect(ready_timeout)
    with client:
        print(f"limits: {client.read_limits().describe()}")
        client.start_offboard()
        client.arm(ready_timeout)
        for name, (pts, speeds) in MANOEUVRES.items():
            st = client.state()
            traj = PolylineTrajectory(placed(pts, st.position, st.yaw), speeds)
            client.follow(traj, t0=st.time)
            t0, last = st.time, st.time
            while True:
                st = client.wait_state(after=last, timeout=1.0)
                last = st.time
                cmd = client.sent_speeds[-1] if client.sent_speeds else 0.0
                rows.append((name, st.time - t0, *st.position, st.yaw, st.speed, st.yaw_rate,
                             cmd))
                if st.time - t0 > traj.duration + 1.0 and st.speed < 0.05:
                    break
            client.stop()
            time.sleep(1.0)
            print(f"{name}: {traj.duration:.1f} s planned, {st.time - t0:.1f} s logged")
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows([[r[0], *[f"{x:.4f}" for x in r[1:]]] for r in rows])
    print(f"{len(rows)} rows written to {path}")


def read_log(path: str) -> dict:
    """name -> (k, 7) float rows [t, x, y, yaw, speed, yaw_rate, cmd_speed]."""
    out: dict = {}
    with open(path, encoding="utf-8") as f:
        for row in csv.DictReader(f):
            out.setdefault(row["manoeuvre"], []).append([float(row[c]) for c in COLUMNS[1:]])
    return {k: np.array(v) for k, v in out.items()}


# ============================================================================ the model
@dataclass(frozen=True)
class Constants:
    """The profile's constants that are no ArduPilot parameter (``guided.SitlRover``)."""

    rate_tau: float = 0.0
    """Seconds the turn rate takes to follow its target (first order; 0: at once)."""
    delay: float = 0.0
    """Seconds between a target and the autopilot acting on it."""


def simulate(name: str, log: np.ndarray, params: guided.ArduRoverParams,
             k: Constants) -> np.ndarray:
    """The model's (k, 3) [t, speed, yaw_rate] on manoeuvre ``name`` from the logged start."""
    pts, speeds = MANOEUVRES[name]
    t0, x, y, yaw = log[0, :4]
    traj = PolylineTrajectory(placed(pts, np.array([x, y]), yaw), speeds)
    vehicle = replace(guided.SitlRover(), rate_tau=k.rate_tau, delay=k.delay)
    rover = world.RoverConfig(wheel_base=vehicle.wheel_base, max_steer=vehicle.max_wheel_turn,
                              max_steer_rate=100.0, max_accel=vehicle.max_accel,
                              max_brake=2 * vehicle.max_accel, max_speed=vehicle.max_speed,
                              mu=100.0)
    tracker = guided.GuidedTracker(rover.dt, params, vehicle)
    tracker.set_path(traj)
    s = world.RoverState(p=np.array([x, y]), yaw=yaw, v=float(log[0, 4]))
    out, t = [], 0.0
    while t <= log[-1, 0] - t0 + 1e-9:
        out.append((t, s.v, s.yaw_rate))
        steer, accel, _ = tracker.command(s)
        s = world.bicycle_step(s, steer, accel, rover)
        t += rover.dt
    return np.array(out)


def errors(name: str, log: np.ndarray, sim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed and yaw-rate errors of ``sim`` at the log's times."""
    t = log[:, 0] - log[0, 0]
    return (np.interp(t, sim[:, 0], sim[:, 1]) - log[:, 4],
            np.interp(t, sim[:, 0], sim[:, 2]) - log[:, 5])


def cost(logs: dict, params, k: Constants) -> float:
    """The mean over manoeuvres of the speed and the yaw-rate errors' mean squares, each in
    units of its signal's variance on SITL (so that neither dominates)."""
    total = 0.0
    for name, log in logs.items():
        ev, er = errors(name, log, simulate(name, log, params, k))
        total += float(np.mean(ev ** 2) / np.var(log[:, 4]) + np.mean(er ** 2) /
                       max(np.var(log[:, 5]), 1e-4))
    return total / len(logs)


GRID = {"rate_tau": (0.0, 0.03, 0.05, 0.08, 0.1, 0.15, 0.2),
        "delay": (0.0, 0.03, 0.05, 0.08, 0.1, 0.15)}
"""The grid :func:`fit` searches (seconds)."""


def fit(logs: dict, params) -> Constants:
    """The grid point of :class:`Constants` (:data:`GRID`) with the least :func:`cost`."""
    grid = [Constants(rate_tau=a, delay=b) for a, b in itertools.product(*GRID.values())]
    return min(grid, key=lambda k: cost(logs, params, k))


def report(logs: dict, params, k: Constants, label: str) -> None:
    print(f"\n{label}: rate_tau {k.rate_tau:.2f} s, delay {k.delay:.2f} s, "
          f"cost {cost(logs, params, k):.4f}")
    print("| manoeuvre | speed RMS m/s | speed max | yaw rate RMS deg/s | yaw rate max |")
    print("|---|---|---|---|---|")
    for name, log in logs.items():
        ev, er = errors(name, log, simulate(name, log, params, k))
        print(f"| {name} | {np.sqrt(np.mean(ev ** 2)):.3f} | {np.abs(ev).max():.3f} | "
              f"{math.degrees(np.sqrt(np.mean(er ** 2))):.2f} | "
              f"{math.degrees(np.abs(er).max()):.2f} |")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--record", metavar="URL", help="drive the manoeuvres on this autopilot")
    ap.add_argument("--log", default=LOG, help=f"the log to write or fit (default {LOG})")
    ap.add_argument("--params", default=PARAMS, help="the autopilot's parameter file")
    args = ap.parse_args(argv)
    if args.record:
        record(args.record, args.log)
        return
    params = guided.params_from(guided.read_parm(args.params))
    logs = read_log(args.log)
    print(f"{args.log}: {', '.join(f'{n} ({len(v)} rows)' for n, v in logs.items())}")
    report(logs, params, Constants(), "unfitted (the rate loop ideal, no delay)")
    k = fit(logs, params)
    report(logs, params, k, "fitted")
    shipped = Constants(guided.SitlRover().rate_tau, guided.SitlRover().delay)
    if shipped != k:
        report(logs, params, shipped, "shipped (guided.SitlRover)")


if __name__ == "__main__":
    main()
