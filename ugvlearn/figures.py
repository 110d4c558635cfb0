"""The evaluation's figures (matplotlib): training curve (the paper's Fig. 5), trajectories
(Fig. 7), velocity and yaw-rate profiles with the commanded limits (Fig. 8).

Read :func:`write_all` (what ``evaluate`` calls), then the ``plot_*`` functions. It reads the
training log with ``runlog.read_csv`` and never imports ``train``.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.ndimage import gaussian_filter1d  # noqa: E402

from ugvlearn.env import ParamControlEnv  # noqa: E402
from ugvlearn.episodes import FixedParamPolicy, fixed_setting_config, rollout_on_map
from ugvlearn.families import family_sets  # noqa: E402
from ugvlearn.fast.agent import load_agent  # noqa: E402
from ugvlearn.plumbing.runlog import read_csv  # noqa: E402
from ugvlearn.sac import EpisodePolicy  # noqa: E402

NEAR_OBSTACLE = 1.0
"""Clearance (m) below which a stretch of a run counts as obstacle-near (shaded)."""


def ewma(x, alpha: float = 0.05) -> np.ndarray:
    """Exponentially weighted moving average, y_t = (1 - alpha) y_{t-1} + alpha x_t."""
    y = np.empty(len(x))
    acc = float(x[0]) if len(x) else 0.0
    for i, v in enumerate(x):
        acc = (1 - alpha) * acc + alpha * float(v)
        y[i] = acc
    return y


EWMA_ALPHA = 0.05
"""Weight of the newest episode in the smoothed training curves (:func:`ewma`): about the
last 1 / alpha = 20 episodes."""


def plot_training_curve(episodes: dict, path: str):
    """Episode return, success and the commanded v_max against env steps, raw and smoothed
    (:func:`ewma`) (Fig. 5); returns the (closed) figure."""
    step, reward = episodes["step"], episodes["reward"]
    success = (episodes["outcome"] == "goal").astype(float)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4.2))
    ax[0].plot(step, reward, ".", alpha=0.3, label="one episode")
    ax[0].plot(step, ewma(reward, EWMA_ALPHA), lw=2, label="smoothed")
    ax[0].set_xlabel("environment step")
    ax[0].set_ylabel("episode return (sum of rewards)")
    ax[0].set_title("Return", fontsize=10)
    ax[0].legend(fontsize=8)
    ax[1].plot(step, 100 * ewma(success, EWMA_ALPHA), lw=2, color="C2",
               label="success (episodes reaching the goal)")
    ax[1].plot(step, 100 * ewma(episodes["mean_v_max"] / 4.5, EWMA_ALPHA), lw=2, color="C3",
               label="mean commanded v_max (as % of 4.5 m/s)")
    ax[1].set_ylim(0, 105)
    ax[1].set_xlabel("environment step")
    ax[1].set_ylabel("% (smoothed)")
    ax[1].set_title("Success and speed", fontsize=10)
    ax[1].legend(fontsize=8, loc="lower right")
    fig.suptitle("Training")
    fig.text(0.5, 0.01, f"smoothed: exponentially weighted moving average over episodes, "
                        f"α = {EWMA_ALPHA:g} (about the last {1 / EWMA_ALPHA:.0f} episodes)",
             ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig


def _episode(env, policy, seed, n_obstacles, family):
    return rollout_on_map(env, policy, seed, n_obstacles, family), env.world.map


def _near_mask(world_map, xy) -> np.ndarray:
    dist = world_map.grid.distance_to_obstacle()
    cells = world_map.grid.to_cell(xy)
    ny, nx = dist.shape
    ix = np.clip(cells[:, 0], 0, nx - 1)
    iy = np.clip(cells[:, 1], 0, ny - 1)
    return dist[iy, ix] < NEAR_OBSTACLE


def _shade(ax, t, mask) -> None:
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0)


def drive_maps(env_config, seeds, cfg, policy_path=None) -> list:
    """Drive the baseline (and the policy) on ``seeds``, maps of ``cfg.eval_set``'s family:
    ``[(seed, world_map, {label: EpisodeResult})]``. The baseline drives as in the table, in
    the env of :func:`~ugvlearn.episodes.fixed_setting_config` (its v_max is never snapped to
    the policy's levels)."""
    fixed_env = ParamControlEnv(fixed_setting_config(env_config))
    baseline = FixedParamPolicy(*cfg.baseline, fixed_env.config)
    env, agent = ParamControlEnv(env_config), None
    if policy_path is not None:
        agent = load_agent(policy_path)
    family, runs = family_sets()[cfg.eval_set][0], []
    for s in seeds:
        r, wm = _episode(fixed_env, baseline, s, cfg.n_obstacles, family)
        res = {f"baseline {cfg.baseline[0]:g},{cfg.baseline[1]:g}": r}
        if agent is not None:
            res["policy"] = _episode(env, EpisodePolicy(agent), s, cfg.n_obstacles, family)[0]
        runs.append((s, wm, res))
    return runs


def write_all(out_dir, env_config, seeds, cfg, policy_path=None, episodes_csv=None) -> list:
    """Write every figure into ``out_dir``; returns their paths.

    The evaluation's worker processes return only per-map metrics (traces are large), so the
    few maps drawn here are driven again (:func:`drive_maps`); episodes are deterministic, so
    these are the same runs the table counts."""
    paths = []
    if episodes_csv is not None and os.path.exists(episodes_csv):
        episodes = read_csv(episodes_csv)
        if len(episodes.get("step", [])):
            paths.append(os.path.join(out_dir, "training_curve.png"))
            plot_training_curve(episodes, paths[-1])
    runs = drive_maps(env_config, seeds, cfg, policy_path)
    paths.append(os.path.join(out_dir, "trajectories.png"))
    plot_trajectories(runs, paths[-1])
    paths.append(os.path.join(out_dir, "profiles.png"))
    plot_profiles(runs, paths[-1])
    return paths


_PATH_STYLES = ({"lw": 5.0, "alpha": 0.45, "zorder": 2},    # the baseline: wide, below
                {"lw": 1.6, "zorder": 3})                    # the policy: thin, on top
"""Line styles of the methods drawn on a map, in order: where two paths coincide, the first
shows around the second."""


def plot_trajectories(runs, path: str):
    """The maps with each method's driven path, the start and the goal (Fig. 7); the legend
    below each map, where it hides nothing. Returns the (closed) figure."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5 * len(runs), 6.2), squeeze=False)
    for ax, (seed, wm, res) in zip(axes[0], runs):
        ax.imshow(wm.grid.occupied, origin="lower", extent=wm.grid.extent, cmap="Greys",
                  interpolation="nearest")
        for i, (label, r) in enumerate(res.items()):
            ax.plot(r.trace[:, 1], r.trace[:, 2], color=f"C{i}",
                    label=f"{label}: {r.outcome}, {r.time:.1f} s",
                    **_PATH_STYLES[min(i, len(_PATH_STYLES) - 1)])
        ax.plot(*wm.start, "o", color="g", ms=8, zorder=4, label="start")
        ax.plot(*wm.goal, "*", color="r", ms=14, zorder=4, label="goal")
        ax.plot([], [], "s", color="k", ms=6, label="obstacle")
        centre = (wm.start + wm.goal) / 2
        half = np.abs(wm.goal - wm.start).max() / 2 + 3.0  # a square window around both
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"map seed {seed}")
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2)
    fig.suptitle("Paths driven on held-out maps (baseline v,a: fixed v_max in m/s, a_max in "
                 "m/s²)")
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")     # with the legends below the maps
    plt.close(fig)
    return fig


def plot_profiles(runs, path: str, sigma_s: float = 0.2):
    """Speed and yaw rate (Gaussian-filtered) against time, obstacle-near stretches shaded,
    and the commanded v_max / a_max (Fig. 8); returns the (closed) figure."""
    fig, axes = plt.subplots(4, len(runs), figsize=(5 * len(runs), 10), squeeze=False,
                             sharex="col")
    for col, (seed, wm, res) in enumerate(runs):
        ax_v, ax_w, ax_vmax, ax_amax = axes[:, col]
        # shade where the last method (the policy, when there is one) runs near obstacles
        last = list(res.values())[-1]
        near = _near_mask(wm, last.trace[:, 1:3])
        for ax in axes[:, col]:
            _shade(ax, last.trace[:, 0], near)
        for i, (label, r) in enumerate(res.items()):
            t, v, w = r.trace[:, 0], r.trace[:, 4], r.trace[:, 5]
            dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.02
            ax_v.plot(t, gaussian_filter1d(v, sigma_s / dt), color=f"C{i}", label=label)
            ax_w.plot(t, gaussian_filter1d(w, sigma_s / dt), color=f"C{i}", label=label)
            steps = np.arange(len(r.actions)) * (r.time / max(len(r.actions), 1))
            ax_vmax.step(steps, r.actions[:, 0], where="post", color=f"C{i}", label=label)
            ax_amax.step(steps, r.actions[:, 1], where="post", color=f"C{i}", label=label)
        ax_v.set_ylabel("speed (m/s)")
        ax_w.set_ylabel("yaw rate (rad/s)")
        ax_vmax.set_ylabel("commanded v_max (m/s)")
        ax_amax.set_ylabel("commanded a_max (m/s²)")
        ax_amax.set_xlabel("time (s)")
        ax_v.set_title(f"map seed {seed}\n(grey: {list(res)[-1]} within {NEAR_OBSTACLE:g} m "
                       f"of an obstacle)", fontsize=9)
        ax_v.legend(fontsize=8)
    fig.text(0.5, 0.005, f"speed and yaw rate Gaussian-smoothed (σ = {sigma_s:g} s); baseline "
                         "v,a: fixed v_max in m/s, a_max in m/s²", ha="center", fontsize=8)
    fig.tight_layout(rect=(0, 0.015, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fig
