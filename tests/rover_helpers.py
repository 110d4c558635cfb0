"""Helpers shared by the MAVLink tests: ports, deadlines, simulated rovers over TCP, and
``ugvlearn drive`` run as a user runs it (a subprocess), with its track read back."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np

from ugvlearn.autopilot.drive import loop as drive
from ugvlearn.autopilot.mapfile import save_map
from ugvlearn.autopilot.simrover import maps as sim_maps
from ugvlearn.autopilot.simrover import vehicle as simrover
from ugvlearn.world import World, WorldMap


def free_port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ignore_sigint():
    """What a non-interactive shell does to a job it starts with ``&`` (a ``preexec_fn``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def wait_until(pred, timeout, step=0.01):
    """Poll ``pred`` until true (returns the elapsed seconds) or raise after ``timeout``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():
            return time.monotonic() - t0
        time.sleep(step)
    raise AssertionError(f"condition not met within {timeout} s")


@contextlib.contextmanager
def tcp_simrover(world_map: WorldMap, config: simrover.SimRoverConfig | None = None):
    """An ArduPilot-flavoured simrover listening on TCP as ArduPilot SITL does; yields
    (sim, url) with url the client's ``tcp:127.0.0.1:PORT``."""
    port = free_port(socket.SOCK_STREAM)
    sim = simrover.SimRover(f"tcpin:127.0.0.1:{port}", world_map,
                     config or simrover.SimRoverConfig(autopilot="ardupilot")).start()
    try:
        yield sim, f"tcp:127.0.0.1:{port}"
    finally:
        sim.stop()


class SpeedLog:
    """Samples the simulated rover's speed and position at 50 Hz in a thread (vehicle truth,
    not telemetry). ``rows``: (k, 5) [wall s, x, y, speed, target speed], the last the speed
    of an ArduPilot heading + speed target (nan for any other target)."""

    def __init__(self, sim: simrover.SimRover):
        import threading

        self.sim, self._rows, self._stop = sim, [], threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        while not self._stop.is_set():
            s, tgt = self.sim.world.state, self.sim.target
            ts = tgt.speed if getattr(tgt, "kind", None) == "heading" else math.nan
            self._rows.append((time.monotonic() - self._t0, s.p[0], s.p[1], s.v, ts))
            time.sleep(0.02)

    def stop(self) -> np.ndarray:
        self._stop.set()
        self._thread.join(timeout=1.0)
        return self.rows

    @property
    def rows(self) -> np.ndarray:
        return np.array(self._rows).reshape(-1, 5)


def load_benchmark(name: str):
    """The script ``benchmarks/NAME.py`` as a module (loaded as ``python benchmarks/NAME.py``
    loads it: its folder first on the path)."""
    import importlib.util

    folder = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks")
    sys.path.insert(0, folder)
    try:
        spec = importlib.util.spec_from_file_location(f"_bench_{name}",
                                                      os.path.join(folder, f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module         # dataclasses look their module up there
        spec.loader.exec_module(module)
        return module
    finally:
        sys.path.remove(folder)


def drive_cli(args: list[str], timeout: float = 120.0, **popen) -> subprocess.CompletedProcess:
    """``python -m ugvlearn drive ARGS`` as a user runs it: stdout and stderr together."""
    return subprocess.run([sys.executable, "-m", "ugvlearn", "drive", *args], capture_output=True,
                          text=True, timeout=timeout, **popen)


def read_track(path) -> np.ndarray:
    """The drive's CSV track, (k, len(TRACK_COLUMNS))."""
    return drive.read_track(path)


SITL_YAW = math.radians(95)
"""About where ArduPilot SITL's rover points after boot (north-ish), radians."""


def course(start=(0.0, 0.0), yaw=SITL_YAW, angle=0.0, distance=15.0, density=0.06,
           seed=0) -> WorldMap:
    """:func:`sim_maps.course_map` with the rover's pose as its start (SITL's rover boots near
    the origin, heading about 95 degrees, i.e. north-ish)."""
    return sim_maps.course_map(np.asarray(start, float), yaw, math.radians(angle), distance,
                               density, seed)


def column(track: np.ndarray, name: str) -> np.ndarray:
    return track[:, drive.TRACK_COLUMNS.index(name)]


# ------------------------------------------------------------------ courses on any autopilot
def read_pose(url: str, ready: float = 90.0):
    """(position (2,), yaw, speed) of the rover at ``url`` from a short connection."""
    from ugvlearn.autopilot.mavlink import client as mavlink

    client = mavlink.RoverClient(url, mavlink.ClientConfig(connect_timeout=20.0)).connect(ready)
    try:
        st = client.state()
        return st.position.copy(), st.yaw, st.speed
    finally:
        client.close()
        time.sleep(0.5)                         # SITL takes the next client on the same port


def read_ardupilot_params(url: str, ready: float = 90.0):
    """The ``guided.ArduRoverParams`` an ArduPilot autopilot at ``url`` runs with (each field
    read back from it), so that a simrover twin drives with the same parameters."""
    from ugvlearn import guided
    from ugvlearn.autopilot.mavlink import client as mavlink

    client = mavlink.RoverClient(url, mavlink.ClientConfig(connect_timeout=20.0)).connect(ready)
    try:
        values = {name: client.read_param(name) for name in guided.ArduRoverParams.__annotations__}
    finally:
        client.close()
        time.sleep(0.5)
    return guided.params_from({k: v for k, v in values.items() if v is not None})


def run_course(url: str, angle: float, mode: str, use_map: bool, workdir, distance=15.0,
               max_speed=4.5, seed=None, pose=None) -> dict:
    """Drive a :func:`course` (goal at ``angle`` deg to the rover's heading, obstacles if
    ``use_map``) on the autopilot at ``url`` with ``ugvlearn drive`` as a user does: ``mode``
    "fixed V,A" or "policy RUN". Returns what a user checks: the exit status, when the goal
    radius was first entered, where and how fast the rover is afterwards (read back from the
    autopilot), top speed, median cross-track error, least clearance to the map."""
    from pathlib import Path

    workdir = Path(workdir)
    p, yaw, _ = pose or read_pose(url)
    wm = course(p, yaw, angle, distance, 0.06 if use_map else 0.0,
                int(angle) if seed is None else seed)
    save_map(workdir / "course.npz", wm)
    kind, _, value = mode.partition(" ")
    args = ["--connect", url, "--map", str(workdir / "course.npz"), "--out",
            str(workdir / "track"), "--max-time", "90", "--max-speed", str(max_speed),
            "--wait-ready", "90", f"--{kind}", value]
    t0 = time.monotonic()
    proc = drive_cli(args, timeout=240)
    wall = time.monotonic() - t0
    end_p, _, end_v = read_pose(url)
    track = read_track(workdir / "track" / "track.csv")
    world = World(wm)
    inside = np.hypot(*(track[:, 1:3] - wm.goal).T) <= 0.5
    return dict(angle=angle, mode=mode, map=use_map, exit=proc.returncode, wall=wall,
                travel=float(track[np.argmax(inside), 0]) if inside.any() else math.nan,
                end_error=float(np.hypot(*(end_p - wm.goal))), end_speed=end_v,
                top_speed=float(column(track, "speed").max()),
                cross_track=float(np.nanmedian(column(track, "cross_track"))),
                clearance=min(world.clearance(q) for q in track[:, 1:3]),
                output=proc.stdout + proc.stderr, track=track, world_map=wm)


def speed_correlation(a: np.ndarray, b: np.ndarray, dt: float = 0.05) -> float:
    """Pearson correlation of two tracks' speed profiles on a common time grid (the shorter
    track's duration)."""
    t = np.arange(0.0, min(a[-1, 0], b[-1, 0]), dt)
    sa = np.interp(t, a[:, 0], column(a, "speed"))
    sb = np.interp(t, b[:, 0], column(b, "speed"))
    return float(np.corrcoef(sa, sb)[0, 1])
