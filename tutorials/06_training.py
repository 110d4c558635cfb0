# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 · Training the agent (Algorithm 1) and comparing it with fixed parameters
#
# `ugvlearn.train` runs Algorithm 1 of the paper: every episode draws a new random map whose
# obstacle count follows the curriculum of Eq. 7, the recurrent actor picks (v_max, a_max)
# every control period, the environment replans and drives, and SAC updates the networks
# from replayed sequences. `ugvlearn.evaluate` then compares the trained policy with the
# planner at fixed settings on held-out maps.
#
# Here we write Algorithm 1 down, train a *tiny* agent for a few hundred steps, check its logs
# against the algorithm, evaluate it, and look at the figures. `ugvlearn train` (the laptop
# preset, about 25 minutes on 2 cores) is how the shipped policy was made; the last section
# loads it.
# The exercises' answers are in `tutorials/solutions/06_training.py`.

# %%
import math
import os
import tempfile

import matplotlib.pyplot as plt
import numpy as np

from ugvlearn import evaluate, sac_loop, selection, train, world
from ugvlearn.plumbing.runlog import read_csv

SMALL = os.environ.get("UGVLEARN_SMALL") == "1"
workdir = tempfile.mkdtemp(prefix="ugvlearn-tutorial-")

# %% [markdown]
# ## 1 · The math: Algorithm 1
#
# One run, for episodes $i = 0, 1, \ldots$ until `total_steps` environment steps:
#
# * **Curriculum (Eq. 7).** A new random map with $n_i = \min(\lceil n_0 + k\,i\rceil,
#   n_{max})$ obstacles, its seed `world.training_seed(seed, i)` (never an evaluation seed).
# * **Act, step, store** (lines 5-12). $o_0$ = `env.reset(...)`, $h_0 = 0$; then per control
#   period $u_t, h_{t+1} = \pi_\phi(o_t, h_t)$ (uniform random for the first
#   `learning_starts` steps of the run), $o_{t+1}, r_t$ = `env.step(u_t)` (Eq. 6 reward) and
#   $(o_t, u_t, r_t, o_{t+1}, \text{terminated}, \text{truncated})$ into the replay. An
#   observation is `(3, 42, 42)` in the laptop preset: `o_map` (obstacles), `o_path` (the
#   straight line to the goal) and `o_plan` (the full-speed probe).
# * **Learn** (lines 13-19). From step `learning_starts` on, `updates_per_step` SAC updates
#   per environment step (Eq. 3-5 and polyak; a fraction carries over), each on a batch of
#   `batch_size` windows `obs (burn_in + seq_len + 1, batch_size, 3, 42, 42)`.
#
# So after $N$ steps a run has made $\lfloor (N - \text{learning\_starts} + 1) \cdot
# \text{updates\_per\_step} \rfloor$ updates. The code: `train.train` runs the outer loop
# (curriculum, logs, checkpoints); the inner loop is `sac_loop.learn_episode`, the same function
# that `sac_loop.learn` runs on a pendulum in tutorial 02.
#
# **Check** Eq. 7 by hand against `world.curriculum_n_obstacles`:

# %%
cfg = train.make_config("tiny", [f"total_steps={150 if SMALL else 600}"])
c = cfg.curriculum
for i in (0, 1, 100, 250, 1000):
    n_i = min(math.ceil(c.n0 + c.k * i), c.n_max)
    assert world.curriculum_n_obstacles(i, c) == n_i
print(f"n0 = {c.n0}, k = {c.k}, n_max = {c.n_max}: n_i for episodes 0, 100, 250 =",
      [world.curriculum_n_obstacles(i, c) for i in (0, 100, 250)])
print("the inner loop:", sac_loop.learn_episode.__doc__.splitlines()[0])

# %% [markdown]
# ## 2 · The configuration
#
# A run is described by one `TrainConfig`: the curriculum (Eq. 7), the SAC agent, the
# environment. Presets give sensible values; any field can be overridden with `key=value`
# strings, exactly as on the command line (`ugvlearn train --set total_steps=5000`).

# %%
print("preset:", cfg.preset, "| steps:", cfg.total_steps)
print("observation:", cfg.env.obs_size, "x", cfg.env.obs_size, "cells of",
      cfg.env.obs_resolution, "m")
print("agent: conv channels", cfg.sac.channels, "GRU", cfg.sac.gru_hidden,
      "batch", cfg.sac.batch_size, "x", cfg.sac.seq_len, "steps")
assert train.apply_override(cfg, "sac.batch_size=8").sac.batch_size == 8

# %% [markdown]
# ## 3 · Train
#
# `train.train(run_dir, cfg)` writes the config, a CSV row per episode and per update,
# checkpoints, and finally `policy.npz`. **Check** the logs against section 1: the episodes
# add up to the steps, their obstacle counts follow Eq. 7, and the number of updates is the
# formula's.

# %%
run_dir = os.path.join(workdir, "tiny-run")
policy_path = train.train(run_dir, cfg, progress=False)
print(sorted(os.listdir(run_dir)))
episodes = read_csv(os.path.join(run_dir, "episodes.csv"))
updates = read_csv(os.path.join(run_dir, "updates.csv"))
N, ls, ups = int(episodes["step"][-1]), cfg.sac.learning_starts, cfg.sac.updates_per_step
print(f"{len(episodes['episode'])} episodes, {N} steps, {len(updates['update'])} updates")
assert os.path.exists(policy_path) and N >= cfg.total_steps
assert episodes["steps"].sum() == N
assert all(n == world.curriculum_n_obstacles(int(i), c)
           for i, n in zip(episodes["episode"], episodes["n_obstacles"]))
assert len(updates["update"]) == math.floor((N - ls + 1) * ups)

# %% [markdown]
# Every checkpoint also keeps the actor as `policies/policy-<step>.npz`. An RL policy changes a
# lot from one checkpoint to the next, so the last one is not necessarily the best: with
# `select_maps > 0` the run ends with *model selection* (`ugvlearn.selection`), scoring every
# snapshot on maps of the `val` set (never the `test` maps of the evaluation) and copying the
# best to `policy.npz`.

# %%
sel_cfg = train.apply_override(train.apply_override(cfg, "select_maps=2"), "select_workers=1")
table = selection.select_policy(run_dir, sel_cfg, progress=False)
for row in table:
    print(row)
assert sum(r["selected"] for r in table) == 1

# %% [markdown]
# ## 4 · Read the logs
#
# The per-update log has the three losses of Eq. 3-5, the temperature α and the policy's
# entropy; the per-episode log has the outcome and the mean limits the agent chose.

# %%
fig, ax = plt.subplots(1, 3, figsize=(13, 3.2))
ax[0].plot(updates["update"], updates["loss_q"])
ax[0].set_title("critic loss (Eq. 3)")
ax[1].plot(updates["update"], updates["alpha"])
ax[1].set_title("temperature α (Eq. 5)")
ax[2].plot(episodes["step"], episodes["mean_v_max"], "o-")
ax[2].set_title("mean v_max per episode")
for a in ax:
    a.set_xlabel("update" if a is not ax[2] else "env step")
plt.tight_layout()
plt.show()
assert np.all(np.isfinite(updates["loss_q"])) and np.all(updates["alpha"] > 0)

# %% [markdown]
# ## 5 · Evaluate against fixed parameters
#
# On held-out maps (seeds that training never draws), the policy acts deterministically and
# the planner also runs with fixed limits: the paper's baseline (1.5 m/s, 6 m/s²) and a grid.
# The score of map $j$ is the success-weighted travel time,
# $s_j = (d_j / 4.5\ \text{m/s}) / t_j$ for a success and 0 for a failure ($d_j$ the straight
# start-goal distance), and a method's score is $\text{mean}_j\, s_j$.

# %%
ecfg = evaluate.EvalConfig(maps=2 if SMALL else 10, grid_v=(1.5, 3.0, 4.5), grid_a=(6.0,),
                           workers=1, figure_maps=1 if SMALL else 2)
report = evaluate.evaluate(policy_path, cfg.env, ecfg, os.path.join(run_dir, "eval"),
                           episodes_csv=os.path.join(run_dir, "episodes.csv"),
                           progress=False)
print(evaluate.format_table(report))
assert set(report["summary"]) == {"policy", "fixed 1.5,6", "fixed 3,6", "fixed 4.5,6"}
assert all(0 <= r["score"] <= r["success"] for r in report["summary"].values())

# %% [markdown]
# The figures the evaluation wrote: the trajectories (paper Fig. 7) and the speed / yaw-rate
# profiles with the commanded limits (Fig. 8; grey where the rover passes within 1 m of an
# obstacle).

# %%
for name in ("trajectories.png", "profiles.png"):
    img = plt.imread(os.path.join(run_dir, "eval", name))
    plt.figure(figsize=(12, 6))
    plt.imshow(img)
    plt.axis("off")
    plt.show()

# %% [markdown]
# ## 6 · The shipped policy
#
# A tiny agent after a few hundred steps has learned little. The policy that ships with the
# package was trained by `ugvlearn train --set seed=2` (laptop preset: 18k steps; 22-26 minutes
# on a 2-core machine with selection and evaluation; seed 2 of 0-3, chosen on `val`);
# `ugvlearn demo` evaluates it.
#
# *The paper's claim* is about the baseline only: about 28 % shorter travel than fixed (1.5 m/s, 6
# m/s²). *Ours*, measured on the 500 held-out `final` maps that nothing was chosen by
# (`benchmarks/RESULTS.md` has every table, with paired 95 % CIs): four training seeds of the laptop
# preset drive 56-60 % shorter than the baseline, at 95.0-96.6 % success against its 98.6 %, with
# scores 0.625-0.684 against its 0.279 and the best fixed setting's 0.609 (4.0 m/s, 8 m/s², at 83 %
# success). That is the paper's claim with room to spare, paid for with 2-3.6 points of success.
# Against the strongest comparators it is a lesson: the hand-written rule `probe-2.5` (full speed
# unless the probe channel the agent sees is marked, then 2.5 m/s) scores 0.654 at 97.2 %, which
# three seeds of four match or beat (the shipped one by +0.030), and the rule `replan` (the fastest
# of four speeds whose own plan passes) 0.712 at 98.4 %, above every seed. The goal we set
# ourselves, all of that with success within 2 points of the baseline in 3 seeds of 4, is met by one
# seed; the ideas tried on `val` to close the gap (a shield, the rule as a prior, ...:
# `benchmarks/RESULTS.md`, 2026-12-17) did not. The laptop preset departs from the paper in six ways
# (probe channel, two speeds, collision -20, a progress reward, gamma 0.95, other learning rates:
# `train.laptop_preset`'s docstring says why and what each did), and trains 18k steps instead of
# about 30k, to stay under 30 minutes.
#
# *Beyond one kind of map* (open): every training map above is the paper's uniform scatter.
# `ugvlearn/families.py` draws three more kinds, dense small clutter, walls with one narrow gap
# each, and a slalom that training never sees, each with its own held-out sets. There no
# method wins everywhere. On 30 `gaps-val` maps (the ArduPilot vehicle) fixed 4.5 m/s scores
# 0.438 and the rule `replan` 0.352. On `clutter-val` fixed 3.5 m/s scores 0.505 and `replan`
# 0.533. Four seeds trained on scatter, clutter and gaps, with the probe's verdict as an
# input, tie the best fixed setting on some families and trail it on others, and lose about
# 0.03 on scatter against seeds trained on scatter alone (`benchmarks/RESULTS.md`, "A policy
# worth learning"). Let the speed go down to 2.5 m/s, and three seeds of four beat the best
# fixed setting on scatter, two on clutter and one on gaps. Give the agent every test and speed
# of the rule `replan`, and it crashes less, but it is no faster. Start it from `replan` (the
# rule as a prior it corrects), and it learns one offset everywhere. Hold each choice for 0.9 s,
# so that the critic can see a choice's effect through the vehicle's 2 s motor lag, and it reacts
# too late. A floor that slows it at once wherever every verdict fails changes one map in a
# hundred. Start it from `replan` inside the agent and pull it back there (`ugvlearn.rule_prior`,
# tutorial 02), and three seeds of four meet the goal on `val`, but what RL learns is `replan`
# with two of its speeds raised. Start it from the weaker rule `probe-2.5` with a lighter pull,
# and RL beats the rule it started from (three seeds of four, by +0.037 to +0.058 on `val`), but
# crashes on 5-11 % of the maps; a pull between makes success a matter of the seed (86-99 %).
# The crashes happen where no verdict is safe, and holding the rule's 1.5 m/s there does not
# stop them: the rover comes in too fast from where only the slowest verdict was safe. Price
# instead only speed above a ceiling per verdict outcome (`SACConfig.ceiling_table`, a
# one-sided pull). At `replan`'s speeds RL learns to drive at the ceiling, which is `replan`.
# One band higher, RL has room, and it learns speeds of its own: slower than `replan` where
# 3.5 m/s is the fastest safe verdict, faster where only 2.5 is or none is. All four seeds
# then meet the goal on `val`, three of four beat the best fixed setting on clutter, and all
# four beat `replan` among the gaps, but not fixed 4.5 m/s there. Whether it holds on maps
# nobody tuned on (`final`, the held-out slalom) is still to be measured.
#
# Its observation has a third channel, the *probe* (`env.plan_horizon`): the plan the planner
# would make at full speed from the current state, drawn −1 where it needs more lateral grip
# than 3 m/s² (the tyres give 3.4) or when the planner cannot make one. Its v_max is one of
# two speeds, 2.5 or 4.0 m/s (`env.v_max_levels`: the env snaps the actor's continuous output
# to the nearer one). Below, the policy drives one test map; at every step we also ask whether
# full speed is safe.

# %%
from ugvlearn import demo  # noqa: E402
from ugvlearn.autopilot.drive.loop import load_policy  # noqa: E402
from ugvlearn.env import ParamControlEnv  # noqa: E402

shipped = demo.shipped_run()
print("shipped run:", shipped)
if shipped is not None:
    shipped_cfg = train.load_run_config(shipped)
    log = read_csv(os.path.join(shipped, "episodes.csv"))
    print(f"trained for {int(log['step'][-1])} steps in {log['wall_time'][-1] / 60:.1f} min")
    policy = load_policy(shipped)
    env = ParamControlEnv(shipped_cfg.env)
    seed = int(world.evaluation_seeds("test", 6)[5])   # a test map with a few tight swerves
    obs, _ = env.reset(seed=seed % 2**31, options={"map_seed": seed, "n_obstacles": 250})
    steps, done = [], False
    while not done:
        marked = bool((obs[2] < 0).any())           # the probe says: full speed is unsafe
        obs, _, term, trunc, info = env.step(policy(obs))
        steps.append((info["time"], marked, info["v_max"], info["a_max"]))
        done = term or trunc
    t, marked, v, a = map(np.array, zip(*steps))
    print("outcome:", "goal" if info["reached"] else "collision" if info["collided"] else
          "timeout", f"after {t[-1]:.1f} s")
    print(f"v_max where the probe is clear {v[~marked].mean():.2f} m/s, where it is marked "
          f"{v[marked].mean() if marked.any() else float('nan'):.2f} m/s")
    fig, ax = plt.subplots(1, 2, figsize=(12, 3.2))
    ax[0].plot(log["step"], log["reward"], ".", alpha=0.3)
    ax[0].set_xlabel("env step")
    ax[0].set_ylabel("episode reward")
    ax[1].step(t, v, where="post", label="v_max")
    ax[1].step(t, a / 2, where="post", label="a_max / 2")
    ax[1].fill_between(t, 0, 5, where=marked, step="post", color="0.85", label="probe marked")
    ax[1].set_xlabel("time (s)")
    ax[1].legend(loc="lower right")
    plt.show()

# %% [markdown]
# What it learned: it drives at its fast speed, 4.0 m/s, most of the time, and takes the slow
# one where the probe shows a swerve that full speed would make the rover slide through. On
# the first 50 test maps (`python benchmarks/bench_probe_usage.py ugvlearn/data/laptop`) the
# probe is marked at 38 % of the steps; there the policy's v_max averages 3.64 m/s (the slow
# speed at about one step in four), against 4.00 m/s (never the slow one) where it is clear,
# and its a_max 8.5 m/s² against 9.6 (gentler plans where the probe is marked). By the rover's
# clearance to the nearest obstacle, v_max is 3.77 within 1 m, 3.86 at 1-2 m and 3.97 beyond.
# Fixed settings cannot do this: a fast one slides in the sharp swerves, a slow one wastes the
# open stretches. A hand-written rule that goes full speed unless the probe is marked, then
# 2.5 m/s, reaches the goal more often (97 % on `val`, against the policy's 95 %) at about the
# same score: the agent has not learned more than that rule knows.
#
# Three changes from the paper made this policy (`benchmarks/RESULTS.md`, 2026-12-12 and 13). First,
# the time a faster step saves was invisible to the critics: the goal is rarely inside the window,
# so it showed only at the end of the episode. A reward per metre made good toward the goal
# (`env.reward_progress=0.074`, which pays back the step cost at full speed) and a shorter horizon
# (`sac.gamma=0.95`) make it visible at once. Second, agents that chose v_max freely ranked the
# risky stretches well but were not decisive: where the probe was marked they asked for about 3.2
# m/s, where 2.5 was needed, and crashed after several such steps. With two speeds to choose from,
# "slow down" is a whole step down. Third, the fast speed is 4.0 m/s, not the range's 4.5: braking
# at the tyres' 3.4 m/s² after one 0.3 s control period takes 3.5 m from 4.0 m/s, inside the 4.2 m
# of map the observation shows ahead, but 4.3 m from 4.5.

# %% [markdown]
# ## 7 · Seeds, not one run: `ugvlearn sweep`
#
# One run is one draw: four seeds of the laptop preset scored 0.625-0.684 on the same `final`
# maps. A claim needs several seeds, and `ugvlearn sweep` trains them all, each as its own
# `ugvlearn train` run and its own [Ray](https://docs.ray.io) task (an optional extra: `pip
# install -e '.[cluster]'`): one run per core on a laptop, or across a cluster with
# `--address`. On this 2-core machine the laptop preset's four seeds took 46 minutes as a sweep
# against 90 by hand, one after another (`benchmarks/RESULTS.md`). Every task runs with one
# BLAS thread and its run's own seed, so a run inside a sweep is the run trained alone, bit
# for bit (`tests/test_sweep.py` checks it). The sweep writes `sweep.md`: every run's
# figures and, per configuration, the mean and 95 % CI over the seeds. **Check** it with two
# tiny seeds: the configuration's score is the mean of its runs' scores, as
# `evaluate.mean_ci` computes it; with fewer than `evaluate.MIN_CI_SAMPLES` (3) seeds there is
# no interval (nan), and `sweep.md` shows "n=2" in its place instead of a Student-t interval
# that two samples cannot support.

# %%
from ugvlearn.plumbing import raycluster  # noqa: E402  (neither imports Ray before it runs)
from ugvlearn.sweep import plan as sweep_plan
from ugvlearn.sweep import runs as sweep_runs

try:
    ray = raycluster.import_ray()
except raycluster.RayMissing as missing:
    print(missing)
else:
    sc = sweep_plan.SweepConfig(preset="tiny", seeds=(0, 1), sets=("total_steps=60", "eval_maps=1"),
                           cache_dir=os.path.join(workdir, "cache"))
    summary = sweep_runs.run_sweep(os.path.join(workdir, "sweep"), sc, progress=False, say=print)
    ray.shutdown()
    scores = [r["figures"]["score"] for r in summary["runs"]]
    (conf,) = summary["configurations"]
    assert [r["status"] for r in summary["runs"]] == ["finished"] * 2
    assert np.allclose(conf["score"], evaluate.mean_ci(scores), equal_nan=True)
    print(open(os.path.join(workdir, "sweep", "sweep.md")).read())

# %% [markdown]
# ## Summary
#
# * A run is a directory: config, CSV logs, atomic checkpoints, the final policy.
# * Algorithm 1 = curriculum map (Eq. 7) → act with the recurrent actor → step → store →
#   SAC update (Eq. 3-5) → polyak; `sac_loop.learn_episode` is its inner loop, and the logs
#   obey its arithmetic (steps, obstacle counts, number of updates).
# * Evaluation pairs methods on the same held-out maps, so differences come with paired
#   confidence intervals.
# * Claims rest on several seeds: `ugvlearn sweep` trains them as Ray tasks, each run the run
#   trained alone, and reports the mean and CI over seeds.
#
# ## What you should now be able to do
#
# * interrupt and resume a run and show that it is the same run (exercise 1);
# * say how an env setting changes what the agent decides and how often (exercise 2);
# * read the fixed-setting table and explain why the fastest setting is not the best
#   (exercise 3);
# * measure how much each of the policy's choices matters (exercise 4);
# * compare the paper's reward (Eq. 6) with the shaped one, step for step (exercise 5).
#
# ## Exercises
#
# Answers, each checked by an assert: `tutorials/solutions/06_training.py`.
#
# 1. Resume: interrupt the tiny run with `stop_after_steps` and resume it; check that the
#    logs equal an uninterrupted run's.
# 2. Train with `env.control_period=0.6` instead of 0.3: how does the number of decisions
#    (steps) per episode change, for the same maps?
# 3. Which fixed setting has the best score on your maps, and why not the fastest one?
# 4. Pin the shipped policy's a_max at 6 m/s² (keep its v_max): does its choice of a_max
#    matter as much as its choice of v_max? (`benchmarks/bench_policy_variants.py --variants
#    a-low` does this on many maps.)
# 5. `env.reward_progress` is 0 in Eq. 6 and 0.074 in the laptop preset. Drive the same
#    actions on the same map with both: how do the rewards compare, step for step, and over
#    the episode?
