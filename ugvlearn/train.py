"""The paper's Algorithm 1: train the SAC agent that sets (v_max, a_max) online.

One run, in the order of Algorithm 1::

    for episode i = 0, 1, ...:                       (until total_steps env steps)
        n_i = min(ceil(n0 + k i), n_max)              Eq. 7: a new random map, n_i obstacles
        o_0 = env.reset(map_seed = training_seed(seed, i), n_obstacles = n_i,
                        family = training_family(seed, i)); h = 0
        for t = 0, 1, ...:                            (sac_loop.learn_episode)
            u_t, h = actor(o_t, h)  (uniform random for the first learning_starts steps)
            o_t+1, r_t, done = env.step(u_t)           Eq. 6 reward
            replay <- (o_t, u_t, r_t, o_t+1, terminated, truncated)
            updates_per_step SAC updates (Eq. 3-5) and polyak (agent.update)

A run lives in one directory::

    RUN/config.json        the resolved TrainConfig (SAC and env configs included)
    RUN/episodes.csv       one row per episode (reward, steps, travel time, outcome, ...)
    RUN/updates.csv        one row per gradient step (losses, alpha, entropy)
    RUN/LATEST             name of the newest complete checkpoint folder
    RUN/ckpt-<step>/       agent.npz (+ .json), replay.npz, state.json
    RUN/policies/          policy-<step>.npz: the actor at every scheduled checkpoint
    RUN/policy.npz         the final actor (what ``evaluate``, ``demo`` and ``drive`` load):
                           the last one, or the best snapshot on validation maps
                           (``select_maps`` > 0; ``RUN/selection.csv``); written last, so
                           that a run with a ``policy.npz`` is a finished run

Checkpoints are taken at episode boundaries, on a schedule of the run's own: at the first
episode end ``checkpoint_every`` steps after the last scheduled checkpoint
(``RunState.checkpoint_step``), and at the end. Each is written into a fresh folder that
``LATEST`` points to only once it is complete: a killed process loses at most the steps since
the last checkpoint, and never a half-written one. ``Ctrl-C`` finishes the current episode,
checkpoints and exits (a second ``Ctrl-C`` stops at once). That checkpoint is an extra one:
it keeps no snapshot in ``policies/`` and leaves the schedule where it was. Resuming restores
the agent, its optimisers, the replay, every random generator and the schedule, and truncates
the logs to the checkpoint, so that an interrupted and resumed run gives bit for bit the
result of one that was not interrupted: the same snapshots, the same ``selection.csv``, the
same ``policy.npz``, wherever the interruption fell (model selection included: it starts
again from the first snapshot).

Read :func:`train` (the outer loop) and :func:`_run_episode` (one episode: Eq. 7, then
``sac_loop.learn_episode``), then :func:`save_checkpoint` / :func:`load_checkpoint`; the presets
(:func:`laptop_preset` first) say what each run is. Logs, selection, atomic writes: ``runlog``,
``selection``, ``atomic``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import time
import typing
from dataclasses import dataclass, field

import numpy as np

from ugvlearn import families, sac, sac_loop, sac_presets, world
from ugvlearn.env import EnvConfig, ParamControlEnv
from ugvlearn.fast.agent import accelerate
from ugvlearn.plumbing import configs
from ugvlearn.plumbing.atomic import load_npz, save_npz, write_json_atomic, write_text_atomic
from ugvlearn.plumbing.overrides import apply_override
from ugvlearn.plumbing.progress import advance, progress_bar
from ugvlearn.plumbing.runlog import CsvLog, read_csv
from ugvlearn.selection import select_policy

# ============================================================================ configuration


@dataclass
class TrainConfig:
    """One training run. Every field can be overridden from the command line
    (``--set total_steps=2000 --set sac.batch_size=32 --set env.control_period=0.4``)."""

    preset: str = "laptop"
    """Name of the preset this config was built from ('laptop', 'paper', 'tiny')."""
    total_steps: int = 20_000
    """Environment steps to train for (Algorithm 1's M episodes, counted in steps)."""
    seed: int = 0
    """Seed of the run: maps (via ``world.training_seed``) and the agent (:func:`make_agent`
    gives it to the agent as ``sac.seed``, whatever that field holds; ``make_config`` refuses
    an override of ``sac.seed``)."""
    checkpoint_every: int = 2_000
    """Checkpoint at the first episode end after every this many steps (and at the end)."""
    eval_maps: int = 200
    """Held-out maps for the evaluation that ``ugvlearn train`` runs at the end (0: none)."""
    select_maps: int = 0
    """Model selection: at the end, score every policy snapshot (``RUN/policies/``) on this
    many ``val`` maps (shared among ``selection.selection_sets``) and make the best one
    ``policy.npz`` (0: the last actor). ``test``, ``final`` and ``*-final`` never choose."""
    select_workers: int = 2
    """Processes for the model selection's episodes."""
    curriculum: world.CurriculumConfig = field(default_factory=world.CurriculumConfig)
    """Eq. 7: n0, k, n_max (of the scatter maps)."""
    map_families: tuple = ()
    """Families of the maps, one drawn per episode (``families.training_family``; () : scatter)."""
    sac: sac.SACConfig = field(default_factory=sac_presets.small_conv_config)
    """The agent (networks, SAC hyper-parameters, replay)."""
    env: EnvConfig = field(default_factory=EnvConfig)
    """The POMDP (action ranges, control period, observation, world, rover)."""


def laptop_preset() -> TrainConfig:
    """Sized to train on a 2-core laptop: 22 minutes in all on this project's 2-core AMD
    machine with another job on the second core, selection and evaluation included
    (``benchmarks/RESULTS.md``): ``sac_presets.small_conv_config``'s networks on the paper's
    8.4 m window at 0.2 m per cell (42 x 42), 18k env steps, one SAC update every other step.

    Departures from the paper, each from measured runs (see ``benchmarks/RESULTS.md``):

    * a third observation channel, ``o_plan``, the full-speed *probe* (``env.plan_horizon``
      2 s): the plan the planner would make at 4.5 m/s from here, -1 where
      it needs more than 3 m/s^2 of lateral grip (the tyres give 3.4) or is not "ok". The
      paper's two channels do not show when speed is about to make the rover slide, and
      agents trained on them only tied the best fixed setting;
    * 18k steps at 0.5 updates per step (9k updates: experience costs less than updates).
      Runs of 30k steps chose snapshots of steps 15-21k on ``val``, and their last 12k
      steps took 15 of 37 training minutes; the 18k runs are those runs' first 18k steps, bit for
      bit. The cost, on 100 ``val`` maps: a mean score of 0.645 over seeds 0-3, against 0.660;
    * the actor learns at 3e-4 and the critics at 1e-3 (Table 4: 1e-3 and 1e-4);
    * a collision costs -20 instead of Eq. 6's -1. Eq. 6 prices a crash like a few seconds
      of driving, and an agent maximising it drives as fast as the riskiest fixed setting;
      at -8 two seeds reached 90 % and 78.5 % success on the test maps, at -20 97 % and
      91.5 %, with higher scores too;
    * a reward per metre made good toward the goal (``env.reward_progress``, 0.074: it pays
      back the step cost at full speed) and ``gamma = 0.95``: the time a faster step saves
      shows at once, not at a goal the window rarely holds;
    * v_max is one of two speeds, 2.5 or 4.0 m/s (``env.v_max_levels``; a_max stays
      continuous): agents choosing it freely ranked the risky stretches well but were not
      decisive, slowing to about 3.2 m/s where 2.5 was needed. The fast speed is 4.0, not the
      top of the range: braking on the tyres' 3.4 m/s^2 plus one control period of reaction
      takes 3.5 m at 4.0 m/s, inside the 4.2 m the observation shows ahead, but 4.3 m at 4.5.

    The paper claims only a shorter travel time than the fixed baseline (about 28 %). On the
    500 held-out ``final`` maps this preset's four seeds (0-3) drive 56-60 % shorter at
    95.0-96.6 % success (the baseline 98.6 %), score 0.625-0.684 against the best fixed
    setting's 0.609 and the hand-written rule ``probe-2.5``'s 0.654 (which reads the same probe
    channel; 3 of 4 seeds at or above it), and lose to the rule ``replan`` (0.712). Success
    within 2 points of the baseline holds for 1 seed of 4 (``benchmarks/RESULTS.md``, issue 20).

    The evaluation always reports outcomes, never these rewards. The run ends with model
    selection: the actor of each of its 6 checkpoints is scored on 50 ``val`` maps and the
    best becomes ``policy.npz``. How it compares with the fixed settings, seed by seed, is in
    ``benchmarks/RESULTS.md``. ``info_timing`` is on as the shipped run recorded it (training
    and evaluation turn it off: wall-clock times are not part of a result)."""
    env = EnvConfig(obs_size=sac_presets.SMALL_CONV_WINDOW, obs_resolution=0.2,
                    reward_collision=-20.0, reward_progress=0.074, v_max_levels=(2.5, 4.0),
                    plan_horizon=2.0, plan_grip=3.0, info_timing=True)
    agent = sac_presets.small_conv_config(actor_lr=3e-4, critic_lr=1e-3, updates_per_step=0.5,
                                          gamma=0.95)
    return TrainConfig(preset="laptop", total_steps=18_000, checkpoint_every=3_000,
                       select_maps=50, env=env, sac=agent)


def ardupilot_preset() -> TrainConfig:
    """The laptop preset on the vehicle ``ugvlearn drive`` drives: ArduPilot Rover's GUIDED
    mode on SITL's rover with ``ugvlearn/data/ardupilot/ugvlearn.parm`` (``env.vehicle =
    "ardupilot"``), the deploy loop's 0.1 m map margin and plan caps (5 m/s, 6 m/s^2: a_max is
    not the policy's to choose here). v_max is continuous on [3.0, 4.5] m/s, no levels: two
    levels (3.0 / 4.5) flipped every metre or two on a few centimetres of state, and their
    speed profiles on SITL correlated 0.69-0.86 with the env's, the continuous choice's
    0.93-0.98 (``benchmarks/RESULTS.md``). The rest, and why, is :func:`laptop_preset`'s."""
    cfg = laptop_preset()
    env = dataclasses.replace(cfg.env, vehicle="ardupilot", clearance_margin=0.1,
                              v_max_levels=(), v_max_range=(3.0, 4.5))
    return dataclasses.replace(cfg, preset="ardupilot", env=env)


def paper_preset() -> TrainConfig:
    """Table 3 networks and Table 4 values; 500 episodes are about 30,000 steps (Fig. 5)."""
    return TrainConfig(preset="paper", total_steps=30_000, checkpoint_every=5_000,
                       sac=sac_presets.paper_config())


def tiny_preset() -> TrainConfig:
    """A smoke test, not an experiment: it checks in seconds that every stage of a run works
    (training, checkpoints, resume, model selection, evaluation, sweeps), and the numbers of
    its barely trained policy mean nothing. A few hundred steps on small networks, for tests
    and CI. Its episodes may last 150 steps (45 s), so that its evaluation's table compares
    with a baseline that arrives (1.5 m/s: 24-28 s on the first 20 ``test`` maps), and with
    ``--grid`` with every fixed setting (1 m/s: up to 43 s)."""
    env = EnvConfig(obs_size=42, obs_resolution=0.2, max_steps=150)
    cfg = sac_presets.small_conv_config(channels=(4, 4, 4), fc=(32,), gru_hidden=16,
                                        head=(16,), batch_size=4, seq_len=4, burn_in=2,
                                        buffer_size=2_000, learning_starts=50)
    return TrainConfig(preset="tiny", total_steps=300, checkpoint_every=100, eval_maps=3,
                       sac=cfg, env=env, curriculum=world.CurriculumConfig(n0=50, k=1, n_max=250))


PRESETS = {"laptop": laptop_preset, "ardupilot": ardupilot_preset, "paper": paper_preset,
           "tiny": tiny_preset}


SET_BY_THE_RUN = {"sac.seed": "seed"}
"""Fields a run sets itself, each with the field to set instead: the agent's seed is the
run's (:func:`make_agent`), so an override of ``sac.seed`` would be recorded and ignored."""


def make_config(preset: str = "laptop", overrides: typing.Sequence[str] = ()) -> TrainConfig:
    """A preset with ``key=value`` overrides applied (dotted keys reach nested configs; the
    keys of :data:`SET_BY_THE_RUN` are refused)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    cfg = PRESETS[preset]()
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if key in SET_BY_THE_RUN:
            use = SET_BY_THE_RUN[key]
            raise ValueError(f"override {key!r}: the run sets it from {use!r}; set that "
                             f"instead ({use}=N)")
        cfg = apply_override(cfg, item)
    return cfg


def config_to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> TrainConfig:
    """Rebuild a TrainConfig saved by :func:`config_to_dict` (nested dataclasses included;
    an unknown field is a ``ValueError``)."""
    return configs.from_dict(TrainConfig, d)


# ============================================================================ logs

EPISODE_FIELDS = ["episode", "step", "family", "n_obstacles", "map_seed", "reward", "steps",
                  "travel_time", "outcome", "mean_v_max", "mean_a_max", "wall_time"]
UPDATE_FIELDS = ["update", "step", "loss_q", "loss_pi", "loss_alpha", "alpha", "entropy", "q1"]


# ============================================================================ checkpoints


@dataclass
class RunState:
    """Where a run is: what a checkpoint must restore besides the agent and the replay."""

    episode: int = 0
    """Index of the next episode (Eq. 7's i)."""
    step: int = 0
    """Environment steps taken so far."""
    update_debt: float = 0.0
    """Fractional gradient steps owed (updates_per_step may be < 1)."""
    episode_rows: int = 0
    """Rows of episodes.csv written at this point."""
    update_rows: int = 0
    """Rows of updates.csv written at this point."""
    wall_time: float = 0.0
    """Seconds of training wall time so far (across resumes)."""
    checkpoint_step: int = 0
    """``step`` at the last scheduled checkpoint, the last that kept a snapshot (the next is
    due at the first episode end ``checkpoint_every`` steps later). A Ctrl-C's checkpoint
    leaves it alone: the schedule is the uninterrupted run's."""


def save_checkpoint(run_dir: str, agent: sac.SACAgent, state: RunState,
                    snapshot: bool = True) -> str:
    """Write a complete checkpoint folder, then point ``LATEST`` at it; remove older ones.
    With ``snapshot`` (every scheduled checkpoint; not a Ctrl-C's) the actor alone is also
    kept, for good, as ``policies/policy-<step>.npz`` (a few hundred kB each), so that every
    stage of training can be evaluated afterwards and model selection can choose among them.
    """
    name = f"ckpt-{state.step:08d}"
    if snapshot:
        os.makedirs(os.path.join(run_dir, "policies"), exist_ok=True)
        agent.save(os.path.join(run_dir, "policies", f"policy-{state.step:08d}.npz"),
                   actor_only=True)
    final = os.path.join(run_dir, name)
    arrays, scalars = agent.buffer.state()
    meta = {"run": dataclasses.asdict(state), "replay": scalars}
    if os.path.isdir(final):
        # this step has its checkpoint already (a Ctrl-C's at the run's last episode, then
        # resumed): the same agent and replay, so only the run state is written (a folder
        # that LATEST may name is never removed)
        write_json_atomic(os.path.join(final, "state.json"), meta)
    else:
        tmp = final + ".tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        agent.save(os.path.join(tmp, "agent.npz"))
        save_npz(os.path.join(tmp, "replay.npz"), arrays)
        write_json_atomic(os.path.join(tmp, "state.json"), meta)
        os.replace(tmp, final)
    write_text_atomic(os.path.join(run_dir, "LATEST"), name + "\n")
    for old in os.listdir(run_dir):
        if old.startswith("ckpt-") and old != name:
            shutil.rmtree(os.path.join(run_dir, old), ignore_errors=True)
    return final


def load_checkpoint(run_dir: str) -> tuple[sac.SACAgent, RunState]:
    """The agent (with its replay) and the run state of the newest complete checkpoint."""
    latest = os.path.join(run_dir, "LATEST")
    if not os.path.exists(latest):
        raise ValueError(f"'{run_dir}' holds no checkpoint (no LATEST file)")
    with open(latest) as f:
        folder = os.path.join(run_dir, f.read().strip())
    try:
        agent = accelerate(sac.SACAgent.load(os.path.join(folder, "agent.npz")))
        with open(os.path.join(folder, "state.json")) as f:
            meta = json.load(f)
        agent.buffer.load_state(load_npz(os.path.join(folder, "replay.npz")),
                                meta["replay"])
        state = RunState(**meta["run"])
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"checkpoint '{folder}' is unreadable: {e}") from e
    return agent, state


def load_run_config(run_dir: str) -> TrainConfig:
    path = os.path.join(run_dir, "config.json")
    if not os.path.isdir(run_dir):
        raise ValueError(f"run directory '{run_dir}' does not exist")
    if not os.path.exists(path):
        raise ValueError(f"'{run_dir}' is not a ugvlearn run (no config.json)")
    try:
        with open(path) as f:
            return config_from_dict(json.load(f))
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise ValueError(f"'{path}' is not a valid run config: {e}") from e


# ============================================================================ Algorithm 1


class _Interrupt:
    """Turns the first Ctrl-C into a request to stop at the end of the episode."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            if self.requested:  # second Ctrl-C: stop now
                raise KeyboardInterrupt
            self.requested = True
            print("\nCtrl-C: finishing this episode, then saving a checkpoint "
                  "(Ctrl-C again to stop at once)", flush=True)

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not in the main thread: leave Ctrl-C alone
            self._old = None
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def make_env(cfg: TrainConfig) -> ParamControlEnv:
    return ParamControlEnv(dataclasses.replace(cfg.env, info_timing=False))


def make_agent(cfg: TrainConfig, env: ParamControlEnv) -> sac.SACAgent:
    sac_cfg = dataclasses.replace(cfg.sac, seed=cfg.seed)
    space = env.action_space
    return accelerate(sac.SACAgent(env.observation_space.shape, space.low, space.high, sac_cfg))


def train(run_dir: str, cfg: TrainConfig | None = None, *, resume: bool = False,
          progress: bool = True, stop_after_steps: int | None = None) -> str:
    """Run Algorithm 1 into ``run_dir``; returns the path of the final ``policy.npz``.

    Args:
        run_dir: the run's folder (created; must not hold a run unless ``resume``).
        cfg: the configuration (ignored with ``resume``: the run's own is used).
        resume: continue the run in ``run_dir`` from its newest checkpoint.
        progress: show a progress bar.
        stop_after_steps: stop (with a checkpoint) at the first episode end after this many
            total steps, as an interruption would; for tests of resuming.
    """
    cfg = load_run_config(run_dir) if resume else _new_run(run_dir, cfg or laptop_preset())
    env = make_env(cfg)
    agent, state = load_checkpoint(run_dir) if resume else (make_agent(cfg, env), RunState())
    policy = os.path.join(run_dir, "policy.npz")
    if not _train_episodes(run_dir, cfg, env, agent, state, resume, progress,
                           stop_after_steps):
        return policy                          # interrupted: a checkpoint was saved
    if state.step != state.checkpoint_step or not os.path.exists(
            os.path.join(run_dir, "LATEST")):
        state.checkpoint_step = state.step     # the end: always a scheduled checkpoint
        save_checkpoint(run_dir, agent, state)
    if cfg.select_maps > 0:
        select_policy(run_dir, cfg, progress=progress)
    else:
        agent.save(policy, actor_only=True)  # the full agent stays in the checkpoint folder
    return policy


def _new_run(run_dir: str, cfg: TrainConfig) -> TrainConfig:
    """Create ``run_dir`` with its ``config.json`` (refused where a run already is)."""
    if os.path.exists(os.path.join(run_dir, "config.json")):
        raise ValueError(f"'{run_dir}' already holds a run; use --resume to continue it "
                         f"or choose another directory")
    os.makedirs(run_dir, exist_ok=True)
    write_json_atomic(os.path.join(run_dir, "config.json"), config_to_dict(cfg))
    return cfg


def _train_episodes(run_dir: str, cfg: TrainConfig, env, agent: sac.SACAgent, state: RunState,
                    resume: bool, progress: bool, stop_after_steps: int | None) -> bool:
    """Episodes of Algorithm 1 until ``total_steps``, each logged, with a checkpoint (and a
    snapshot) at the first episode end ``checkpoint_every`` steps after the last scheduled one;
    True when done, False when stopped early (Ctrl-C or ``stop_after_steps``: after the
    episode under way, with a checkpoint of its own that changes neither the snapshots nor the
    schedule)."""
    episodes = CsvLog(os.path.join(run_dir, "episodes.csv"), EPISODE_FIELDS)
    updates = CsvLog(os.path.join(run_dir, "updates.csv"), UPDATE_FIELDS)
    if resume:
        episodes.truncate(state.episode_rows)
        updates.truncate(state.update_rows)
    bar = progress_bar(max(cfg.total_steps, state.step), progress, initial=state.step,
                       unit="step", desc="train")    # the last episode ends past total_steps
    recent: list[dict] = [] if not resume else _recent_rows(episodes.path)
    t_start = time.perf_counter() - state.wall_time
    try:
        with _Interrupt() as interrupt:
            while state.step < cfg.total_steps:
                row = _run_episode(env, agent, cfg, state, updates, bar)
                state.wall_time = time.perf_counter() - t_start
                row["wall_time"] = state.wall_time
                episodes.write(row)
                episodes.flush()
                updates.flush()
                recent = (recent + [row])[-20:]
                _show(bar, recent)
                state.episode += 1
                state.episode_rows, state.update_rows = episodes.rows, updates.rows
                stop = interrupt.requested or (
                    stop_after_steps is not None and state.step >= stop_after_steps)
                scheduled = state.step - state.checkpoint_step >= cfg.checkpoint_every
                if scheduled:
                    state.checkpoint_step = state.step
                if scheduled or stop:   # a stop's own checkpoint: no snapshot, same schedule
                    episodes.flush(sync=True)
                    updates.flush(sync=True)
                    save_checkpoint(run_dir, agent, state, snapshot=scheduled)
                if stop:
                    if interrupt.requested:
                        print(f"saved a checkpoint at step {state.step}; continue with "
                              f"`ugvlearn train --resume {run_dir}`")
                    return False
    finally:
        bar.close()
        episodes.close()
        updates.close()
    return True


def _run_episode(env, agent: sac.SACAgent, cfg: TrainConfig, state: RunState,
                 updates: CsvLog, bar) -> dict:
    """One episode of Algorithm 1 (lines 4-20; ``sac_loop.learn_episode`` for lines 5-19);
    returns its row for episodes.csv."""
    n_i = world.curriculum_n_obstacles(state.episode, cfg.curriculum)  # Eq. 7
    map_seed = world.training_seed(cfg.seed, state.episode)
    family = families.training_family(cfg.seed, state.episode, cfg.map_families)
    obs, info = env.reset(seed=map_seed, options={"map_seed": map_seed, "n_obstacles": n_i,
                                                  "family": family})
    params = []

    def on_step(info):
        params.append((info["v_max"], info["a_max"]))
        advance(bar)

    def on_update(out):
        updates.write({"update": agent.updates, "step": state.step, **out})

    ret, _, info = sac_loop.learn_episode(agent, env, obs, state, on_step=on_step,
                                        on_update=on_update)
    outcome = "goal" if info.get("reached") else "collision" if info.get("collided") \
        else "timeout"
    p = np.array(params)
    return {"episode": state.episode, "step": state.step, "family": family,
            "n_obstacles": env.world.map.n_obstacles, "map_seed": map_seed, "reward": ret,
            "steps": env.steps, "travel_time": float(info["time"]), "outcome": outcome,
            "mean_v_max": float(p[:, 0].mean()), "mean_a_max": float(p[:, 1].mean())}


def _recent_rows(path: str) -> list:
    """The last 20 rows of episodes.csv, for the progress bar of a resumed run."""
    log = read_csv(path)
    n = len(log.get("episode", []))
    return [{k: log[k][i] for k in ("reward", "outcome", "mean_v_max", "mean_a_max")}
            for i in range(max(n - 20, 0), n)]


def _show(bar, recent: list) -> None:
    last = recent[-10:]
    success = np.mean([r["outcome"] == "goal" for r in recent])
    bar.set_postfix_str(
        f"R {np.mean([r['reward'] for r in last]):+.2f} success {success:.0%} "
        f"v {np.mean([r['mean_v_max'] for r in last]):.2f} "
        f"a {np.mean([r['mean_a_max'] for r in last]):.1f}")
