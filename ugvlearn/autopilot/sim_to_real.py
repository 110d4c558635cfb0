"""The paper's real-world test on the autopilot (§V-C, Fig. 9 and 10) and its sim-to-real check
(§V-D, Fig. 11): the same courses driven on the vehicle and in the training env, compared.

Read :data:`COURSES` first (the paper's three courses: one obstacle on 14 m, two obstacles on
15 m, two widely spaced obstacles on 33 m) and :func:`course_map` (a course laid out ahead of
wherever the rover stands). A *record* is one drive: a folder with ``drive.json`` (what was
driven, how it ended), ``track.csv`` (``drive.TRACK_COLUMNS``) and ``course.npz`` (the map),
laid out as ``ROOT/<world>/<course>/<mode>/run-<k>/``; ``ugvlearn drive --out`` writes the
vehicle's (``benchmarks/sim_to_real.py drive`` drives them all), :func:`env_record` the env's
of the same course from the same start. Then :func:`read_records`, :func:`summary` (the table
and the criteria of :func:`criteria`) and the figures :func:`plot_paths` (Fig. 9),
:func:`plot_profiles` (Fig. 10: speed and yaw rate, mean +- std over runs, along the course)
and :func:`plot_sim_to_real` (Fig. 11: the policy's in both worlds).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from ugvlearn import world
from ugvlearn.autopilot import mapfile
from ugvlearn.autopilot.drive.loop import TRACK_COLUMNS, read_track, write_csv
from ugvlearn.autopilot.simrover.maps import placed_map
from ugvlearn.env import ParamControlEnv, params_to_action
from ugvlearn.plumbing.atomic import write_json_atomic


@dataclass(frozen=True)
class Course:
    """A straight course: the goal ``length`` m ahead of the start, cylinders at ``obstacles``
    [(m along, m to the left, diameter m)]."""

    length: float
    obstacles: tuple


COURSES = {
    "one obstacle": Course(14.0, ((7.0, 0.3, 1.2),)),
    "two obstacles": Course(15.0, ((5.0, -0.4, 1.2), (10.0, 0.5, 1.2))),
    "widely spaced": Course(33.0, ((9.0, 0.4, 1.4), (24.0, -0.4, 1.4))),
}
"""The paper's three real-world courses (§V-C: 14 m past one obstacle, 15 m past two, 33 m past
two widely spaced), with obstacles near the straight line so that each must be driven round."""
MODES = {"policy": None, "baseline": (1.5, 6.0)}
"""The modes every course is driven in: the policy and the paper's fixed baseline; the fixed
settings at each of the policy's levels are added by :func:`level_modes`."""


def level_modes(levels) -> dict:
    """``{"fixed 2.5": (2.5, 6.0), ...}``: a fixed setting at each of the policy's levels."""
    return {f"fixed {v:g}": (float(v), 6.0) for v in levels}


def course_map(name: str, start, yaw: float, margin: float = 8.0,
               resolution: float = 0.1) -> world.WorldMap:
    """The course ``name`` laid out ahead of a rover at ``start`` (2,) heading ``yaw`` (world
    rad); the map covers it with ``margin`` m around (its edge is a wall)."""
    c = COURSES[name]
    start = np.asarray(start, dtype=float).reshape(2)
    ahead = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-ahead[1], ahead[0]])
    goal = start + c.length * ahead
    obstacles = np.array([[world.CYLINDER, *(start + a * ahead + b * left), d, 0.0, 0.0]
                          for a, b, d in c.obstacles])
    origin = np.floor((np.minimum(start, goal) - margin) / resolution) * resolution
    size = np.maximum(start, goal) + margin - origin
    cfg = world.MapConfig(width=float(size[0]), height=float(size[1]), resolution=resolution)
    return placed_map(obstacles, origin, cfg, start, goal, yaw)


# ============================================================================ the env's record
def env_record(out_dir: str, env_config, world_map: world.WorldMap, policy=None,
               fixed=(1.5, 6.0), label: str | None = None) -> dict:
    """Drive ``world_map`` in the training env (``env_config``: the policy's, its vehicle
    included) with ``policy`` (``obs -> action``, made anew by the caller for the episode) or
    ``fixed``, and write its record into ``out_dir`` as ``ugvlearn drive --out`` does; returns
    the ``drive.json`` dict."""
    env = ParamControlEnv(env_config)
    obs, _ = env.reset(options={"world_map": world_map})
    act = policy or (lambda _obs: params_to_action(*fixed, env_config))
    rows, done, info = [], False, {}
    while not done:
        obs, _, term, trunc, info = env.step(act(obs))
        done = term or trunc
        for t, x, y, yaw, v, rate in env.last_drive.trace:
            rows.append((t, x, y, v * math.cos(yaw), v * math.sin(yaw), v, yaw, rate,
                         info["v_max"], info["a_max"], info["v_plan"], info["a_plan"],
                         math.nan, math.nan, env.world.clearance(np.array([x, y]))))
    outcome = "goal" if info["reached"] else "collision" if info["collided"] else "timeout"
    track = np.array(rows, dtype=float).reshape(-1, len(TRACK_COLUMNS))
    os.makedirs(out_dir, exist_ok=True)
    write_csv(os.path.join(out_dir, "track.csv"), track)
    mapfile.save_map(os.path.join(out_dir, "course.npz"), world_map)
    rec = {"format": "ugvlearn.drive/1", "world": "env", "vehicle": env_config.vehicle,
           "mode": "policy" if policy else "fixed", "fixed": list(fixed), "label": label,
           "outcome": outcome, "travel_time": float(info["time"]) if outcome == "goal"
           else None, "final_error": float(info["distance_to_goal"]),
           "min_clearance": float(np.min(track[:, -1])), "replans": int(info["step"])}
    write_json_atomic(os.path.join(out_dir, "drive.json"), rec)
    return rec


# ============================================================================ reading records
@dataclass
class Record:
    """One recorded drive: where (``world``: "sitl", "env", ...), which course and mode, its
    run number, ``drive.json`` (``meta``), the track and the course's map."""

    world: str
    course: str
    mode: str
    run: int
    meta: dict
    track: np.ndarray
    world_map: world.WorldMap

    @property
    def reached(self) -> bool:
        return self.meta.get("outcome") == "goal"

    @property
    def travel_time(self) -> float:
        t = self.meta.get("travel_time")
        return math.nan if t is None else float(t)

    def column(self, name: str) -> np.ndarray:
        return self.track[:, TRACK_COLUMNS.index(name)]

    def along(self) -> np.ndarray:
        """(k,) metres along the course (the start-goal line) of each track row."""
        return course_frame(self)[:, 0]


def course_frame(rec: Record) -> np.ndarray:
    """(k, 2) the track in its course's frame: metres along the start-goal line and to its
    left (each drive's course was laid out ahead of wherever its rover stood)."""
    s, g = rec.world_map.start, rec.world_map.goal
    d = (g - s) / np.linalg.norm(g - s)
    return (rec.track[:, 1:3] - s) @ np.column_stack([d, [-d[1], d[0]]])


def read_records(root: str) -> list[Record]:
    """Every record under ``root`` (``<world>/<course>/<mode>/run-<k>/``), sorted."""
    out = []
    for dirpath, _, files in sorted(os.walk(root)):
        if "drive.json" not in files or "track.csv" not in files:
            continue
        parts = os.path.relpath(dirpath, root).split(os.sep)
        if len(parts) != 4 or not parts[3].startswith("run-"):
            continue
        with open(os.path.join(dirpath, "drive.json"), encoding="utf-8") as f:
            meta = json.load(f)
        out.append(Record(parts[0], parts[1], parts[2], int(parts[3][4:]), meta,
                          read_track(os.path.join(dirpath, "track.csv")),
                          mapfile.load_map(os.path.join(dirpath, "course.npz"))))
    return out


def record_dir(root: str, world_name: str, course: str, mode: str, run: int) -> str:
    """Where the record of that drive goes."""
    return os.path.join(root, world_name, course, mode, f"run-{run}")


# ============================================================================ profiles
def profile(rec: Record, name: str, ds: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """(s (n,), values (n,)): column ``name`` of the track at every ``ds`` m along the course
    from 0 to where the rover got (the first time it passed each point)."""
    s = np.maximum.accumulate(rec.along())
    grid = np.arange(0.0, max(float(s.max()), 0.0), ds)
    keep = np.concatenate([[True], np.diff(s) > 1e-6])
    return grid, np.interp(grid, s[keep], rec.column(name)[keep])


def mean_std(records: list[Record], name: str, ds: float = 0.25):
    """(s, mean, std) of column ``name`` over the runs, on the runs' common stretch."""
    profs = [profile(r, name, ds) for r in records]
    n = min(len(p[0]) for p in profs)
    vals = np.array([p[1][:n] for p in profs])
    return profs[0][0][:n], vals.mean(axis=0), vals.std(axis=0)


def correlation(a: Record, b: Record, name: str = "speed") -> float:
    """Pearson correlation of two records' ``name`` profiles over the course."""
    (sa, va), (sb, vb) = profile(a, name), profile(b, name)
    n = min(len(sa), len(sb))
    return float(np.corrcoef(va[:n], vb[:n])[0, 1])


# ============================================================================ the table
def group(records, **match) -> list[Record]:
    return [r for r in records if all(getattr(r, k) == v for k, v in match.items())]


def summary(records: list[Record]) -> list[dict]:
    """One row per (world, course, mode): runs, goals reached, travel time mean and std,
    average speed (length / time), least clearance, least margin to the rover's radius."""
    rows = []
    keys = sorted({(r.world, r.course, r.mode) for r in records},
                  key=lambda k: (k[0], list(COURSES).index(k[1]) if k[1] in COURSES else 9,
                                 k[2]))
    for w, c, m in keys:
        rs = group(records, world=w, course=c, mode=m)
        times = np.array([r.travel_time for r in rs])
        length = np.linalg.norm(rs[0].world_map.goal - rs[0].world_map.start)
        rows.append({"world": w, "course": c, "mode": m, "runs": len(rs),
                     "reached": sum(r.reached for r in rs),
                     "time": float(np.nanmean(times)) if np.isfinite(times).any() else math.nan,
                     "time_std": float(np.nanstd(times)) if np.isfinite(times).any() else
                     math.nan, "speed": float(length / np.nanmean(times))
                     if np.isfinite(times).any() else math.nan,
                     "clearance": float(min(r.meta.get("min_clearance") or math.inf
                                            for r in rs))})
    return rows


def criteria(records: list[Record], vehicle: str = "sitl", sim: str = "env",
             radius: float = 0.25) -> list[dict]:
    """Per course, the issue's checks: every vehicle run reached the goal and stayed more
    than ``radius`` from the obstacles; the policy's mean time >= 20 % shorter than the
    baseline's and >= 5 % shorter than the fixed setting at its slowest level; the env's mean
    time within 10 % of the vehicle's, and the speed profiles correlated >= 0.9 (mean over
    paired runs)."""
    out = []
    for c in COURSES:
        rs = group(records, world=vehicle, course=c)
        if not rs:
            continue
        mean = {m: np.nanmean([r.travel_time for r in group(rs, mode=m)])
                for m in sorted({r.mode for r in rs})}
        levels = sorted((m for m in mean if m.startswith("fixed ")),
                        key=lambda m: float(m.split()[1]))
        slowest = levels[0] if levels else None
        pol = group(rs, mode="policy")
        twins = [(r, next(iter(group(records, world=sim, course=c, mode="policy", run=r.run)),
                          None)) for r in pol]
        twins = [(a, b) for a, b in twins if b is not None]
        env_time = np.nanmean([b.travel_time for _, b in twins]) if twins else math.nan
        out.append({
            "course": c,
            "all reached": all(r.reached for r in rs),
            "clear": all((r.meta.get("min_clearance") or math.inf) > radius for r in rs),
            "vs baseline": 1 - mean.get("policy", math.nan) / mean.get("baseline", math.nan),
            "slowest level": slowest,
            "vs slowest level": 1 - mean.get("policy", math.nan) / mean[slowest]
            if slowest else math.nan,
            "env vs vehicle": env_time / mean.get("policy", math.nan) - 1,
            "speed correlation": float(np.mean([correlation(a, b) for a, b in twins]))
            if twins else math.nan})
    for row in out:
        row["met"] = bool(row["all reached"] and row["clear"] and row["vs baseline"] >= 0.20
                          and row["vs slowest level"] >= 0.05
                          and abs(row["env vs vehicle"]) <= 0.10
                          and row["speed correlation"] >= 0.9)
    return out


def format_tables(records: list[Record], vehicle: str = "sitl") -> str:
    """The table of :func:`summary` and the checks of :func:`criteria`, as Markdown."""
    lines = ["| world | course | mode | runs | reached | travel time s (mean +- std) | "
             "average speed m/s | least clearance m |", "|---|---|---|---|---|---|---|---|"]
    for r in summary(records):
        lines.append(f"| {r['world']} | {r['course']} | {r['mode']} | {r['runs']} | "
                     f"{r['reached']} | {r['time']:.2f} +- {r['time_std']:.2f} | "
                     f"{r['speed']:.2f} | {r['clearance']:.2f} |")
    lines += ["", "| course | all reached | clear of obstacles | policy vs baseline | vs its "
              "slowest level | env vs vehicle (time) | speed correlation | met |",
              "|---|---|---|---|---|---|---|---|"]
    for c in criteria(records, vehicle):
        lines.append(f"| {c['course']} | {c['all reached']} | {c['clear']} | "
                     f"{c['vs baseline']:.1%} shorter | {c['vs slowest level']:.1%} shorter "
                     f"({c['slowest level']}) | {c['env vs vehicle']:+.1%} | "
                     f"{c['speed correlation']:.3f} | {c['met']} |")
    return "\n".join(lines)


# ============================================================================ the figures
def _axes(n: int, rows: int = 1, height: float = 3.6):
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(rows, n, figsize=(5 * n, height * rows), squeeze=False)
    return fig, axes


def _finish(fig, path: str | None, top: float = 1.0):
    """Save ``fig`` to ``path`` and close it, or (``path`` None) return it to be shown
    (``top``: the share of its height the axes may fill, below a figure legend)."""
    import matplotlib.pyplot as plt

    fig.tight_layout(rect=(0, 0, 1, top))
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def plot_paths(records: list[Record], path: str | None = None, vehicle: str = "sitl"):
    """Fig. 9: each course's obstacles and the paths of every run, the policy's and the
    baseline's, on the vehicle (metres along and across the course). Saved to ``path``, or
    returned (None)."""
    import matplotlib.pyplot as plt

    fig, axes = _axes(len(COURSES), height=3.2)
    for ax, c in zip(axes[0], COURSES):
        rs = group(records, world=vehicle, course=c)
        if not rs:
            continue
        for a, b, dia in COURSES[c].obstacles:
            ax.add_patch(plt.Circle((a, b), dia / 2, color="0.4"))
        for mode, color in (("policy", "tab:red"), ("baseline", "tab:orange")):
            for k, r in enumerate(group(rs, mode=mode)):
                xy = course_frame(r)
                ax.plot(xy[:, 0], xy[:, 1], color=color, lw=1.2,
                        label=mode if k == 0 else None)
        ax.plot(0, 0, "ks", label="start")
        ax.plot(COURSES[c].length, 0, "k*", ms=12, label="goal")
        ax.set_aspect("equal")
        ax.set_ylim(-3, 3)
        ax.set_title(c)
        ax.set_xlabel("along the course (m)")
        ax.set_ylabel("across (m)")
    handles, labels = max((ax.get_legend_handles_labels() for ax in axes[0]),
                          key=lambda hl: len(hl[1]))
    if labels:                              # one legend above the courses
        fig.legend(handles, labels, loc="upper center", ncol=len(labels), fontsize=8)
    return _finish(fig, path, top=0.88)


def _bands(ax, records, name, color, label, scale=1.0):
    s, m, sd = mean_std(records, name)
    ax.plot(s, m * scale, color=color, label=label)
    ax.fill_between(s, (m - sd) * scale, (m + sd) * scale, color=color, alpha=0.25)


def _obstacle_marks(ax, course: str) -> None:
    for a, _, dia in COURSES[course].obstacles:
        ax.axvspan(a - dia / 2, a + dia / 2, color="0.85", zorder=0)


def _label_profiles(top, bottom, title: str) -> None:
    """Titles, axis labels and legends of a course's speed (top) and yaw-rate (bottom) axes."""
    top.set_title(title)
    top.set_ylabel("speed (m/s)")
    bottom.set_ylabel("yaw rate (deg/s)")
    bottom.set_xlabel("along the course (m)")
    top.legend(fontsize=7)
    bottom.legend(fontsize=7)


def plot_profiles(records: list[Record], path: str | None = None, vehicle: str = "sitl"):
    """Fig. 10: speed (with the policy's planned v_max) and yaw rate along each course, mean
    +- std over the runs, the policy's against the baseline's, on the vehicle; grey: where an
    obstacle stands beside the line. Saved to ``path``, or returned (None)."""
    fig, axes = _axes(len(COURSES), rows=2)
    for k, c in enumerate(COURSES):
        pol, base = (group(records, world=vehicle, course=c, mode=m)
                     for m in ("policy", "baseline"))
        if not pol or not base:
            continue
        top, bottom = axes[0][k], axes[1][k]
        for ax in (top, bottom):
            _obstacle_marks(ax, c)
        _bands(top, pol, "speed", "tab:red", "policy: speed")
        _bands(top, base, "speed", "tab:orange", "baseline: speed")
        s, m, _ = mean_std(pol, "v_plan")
        top.plot(s, m, ":", color="tab:red", label="policy: planned v_max")
        _bands(bottom, pol, "yaw_rate", "tab:red", "policy", scale=180 / math.pi)
        _bands(bottom, base, "yaw_rate", "tab:orange", "baseline", scale=180 / math.pi)
        _label_profiles(top, bottom, c)
    return _finish(fig, path)


def plot_sim_to_real(records: list[Record], path: str | None = None, vehicle: str = "sitl",
                     sim: str = "env"):
    """Fig. 11: the policy's speed and yaw rate along each course in the training env and on
    the vehicle, mean +- std over the runs. Saved to ``path``, or returned (None)."""
    fig, axes = _axes(len(COURSES), rows=2)
    for k, c in enumerate(COURSES):
        real, twin = (group(records, world=w, course=c, mode="policy") for w in (vehicle, sim))
        if not real or not twin:
            continue
        top, bottom = axes[0][k], axes[1][k]
        for ax in (top, bottom):
            _obstacle_marks(ax, c)
        _bands(top, real, "speed", "tab:blue", f"{vehicle}")
        _bands(top, twin, "speed", "tab:green", f"{sim} (trained in)")
        _bands(bottom, real, "yaw_rate", "tab:blue", f"{vehicle}", scale=180 / math.pi)
        _bands(bottom, twin, "yaw_rate", "tab:green", f"{sim}", scale=180 / math.pi)
        _label_profiles(top, bottom, f"{c}: the policy")
    return _finish(fig, path)


def report(root: str, out: str | None = None, vehicle: str = "sitl") -> str:
    """The table and the three figures of the records under ``root``, written into ``out``
    (default ``root``): ``sim_to_real.md``, ``fig9_paths.png``, ``fig10_profiles.png``,
    ``fig11_sim_to_real.png``. Returns the table."""
    out = out or root
    records = read_records(root)
    if not records:
        raise ValueError(f"no drive records under {root!r}")
    os.makedirs(out, exist_ok=True)
    table = format_tables(records, vehicle)
    with open(os.path.join(out, "sim_to_real.md"), "w", encoding="utf-8") as f:
        f.write(table + "\n")
    plot_paths(records, os.path.join(out, "fig9_paths.png"), vehicle)
    plot_profiles(records, os.path.join(out, "fig10_profiles.png"), vehicle)
    plot_sim_to_real(records, os.path.join(out, "fig11_sim_to_real.png"), vehicle)
    return table


def env_twins(root: str, env_config, make_policy, vehicle: str = "sitl",
              sim: str = "env") -> int:
    """For every record on the vehicle under ``root``, the env's record of the same course from
    the same start (``root/<sim>/...``): the policy's with ``make_policy()`` (a fresh one per
    episode), the fixed settings' in the env a fixed setting drives in. Returns the count."""
    from ugvlearn.episodes import fixed_setting_config

    n = 0
    for r in read_records(root):
        if r.world != vehicle:
            continue
        policy = make_policy() if r.mode == "policy" else None
        fixed = tuple(r.meta.get("fixed") or (1.5, 6.0))
        cfg = env_config if policy else fixed_setting_config(env_config)
        env_record(record_dir(root, sim, r.course, r.mode, r.run), cfg, r.world_map, policy,
                   fixed, label=r.meta.get("label"))
        n += 1
    return n

