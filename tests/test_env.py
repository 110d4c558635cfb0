"""Tests for ugvlearn.env: Gymnasium API, action mapping, observation cells, Eq. 6, seeding,
what a fixed setting ignores; ugvlearn.plumbing.gym_compat's stand-in Box."""

import dataclasses

import numpy as np
import pytest

from ugvlearn import train, world
from ugvlearn.bspline import UniformBSpline
from ugvlearn.env import (
    REWARD_GOAL,
    REWARD_STEP,
    EnvConfig,
    ParamControlEnv,
    action_to_params,
    params_to_action,
    render_observation,
)
from ugvlearn.episodes import (
    FIXED_SETTING_IGNORES,
    FixedParamPolicy,
    fixed_setting_config,
    rollout,
    travel_score,
)
from ugvlearn.grid import OccupancyGrid
from ugvlearn.planner import PlanResult
from ugvlearn.plumbing import gym_compat
from ugvlearn.probe import plan_trace, probe_trace


def straight_planner(state, goal, grid, v_max, a_max, previous=None, config=None):
    """A stand-in planner that ignores obstacles: a straight line to the goal at v_max."""
    d = np.asarray(goal) - state.p
    dist = max(float(np.linalg.norm(d)), 1e-6)
    u, ts = d / dist, 0.1
    n = int(dist / (v_max * ts)) + 4
    Q = state.p + (np.arange(n) - 1)[:, None] * (v_max * ts) * u
    return PlanResult(UniformBSpline(Q, ts), "ok", "ok", time_s=0.0)


def corridor_map(obstacle_at=None):
    """20 m x 10 m map, start (2, 5) facing +x, goal (12, 5); optional cylinder (d = 0.6 m)."""
    cfg = world.MapConfig(width=20.0, height=10.0)
    rows = np.zeros((0, 6)) if obstacle_at is None else np.array(
        [[world.CYLINDER, obstacle_at, 5.0, 0.6, 0.0, 0.0]])
    return world.WorldMap(world.rasterise(rows, cfg), np.array([2.0, 5.0]), np.array([12.0, 5.0]),
                      0.0, rows)


def roll(env, action, options, max_steps=1000):
    env.reset(seed=0, options=options)
    rewards, flags = [], []
    for _ in range(max_steps):
        _, r, term, trunc, info = env.step(action)
        rewards.append(r)
        flags.append((term, trunc))
        if term or trunc:
            break
    return rewards, flags, info


# --------------------------------------------------------------------------------- API
def test_gymnasium_check_env_on_the_default_env():
    """The default env (250 obstacles, no wall-clock times in info) passes Gymnasium's
    checker, which steps it twice from the same seed and compares observations and infos."""
    gym_checker = pytest.importorskip("gymnasium.utils.env_checker")
    gym_checker.check_env(ParamControlEnv(), skip_render_check=True)
    timed = ParamControlEnv(EnvConfig(info_timing=True))
    with pytest.raises(AssertionError, match="info"):           # why timing is opt-in
        gym_checker.check_env(timed, skip_render_check=True)


def test_the_stand_in_box_behaves_like_gymnasiums():
    spaces = pytest.importorskip("gymnasium.spaces")
    ours = gym_compat.Box(-1.0, 1.0, (3, 4), np.float32)
    theirs = spaces.Box(low=-1.0, high=1.0, shape=(3, 4), dtype=np.float32)
    assert ours.shape == theirs.shape and ours.dtype == theirs.dtype
    assert np.array_equal(ours.low, theirs.low) and np.array_equal(ours.high, theirs.high)
    ours.seed(3)
    x = ours.sample()
    assert x.dtype == np.float32 and ours.contains(x) and theirs.contains(x)
    for y in (np.full((3, 4), 1.5, np.float32), np.zeros((4, 3), np.float32)):
        assert ours.contains(y) == theirs.contains(y) == False  # noqa: E712


def test_action_mapping_and_baseline():
    c = EnvConfig()
    assert action_to_params([-1, -1], c) == (1.0, 6.0)
    assert action_to_params([1, 1], c) == (4.5, 10.0)
    assert action_to_params([0, 0], c) == pytest.approx((2.75, 8.0))
    assert action_to_params([5, -7], c) == (4.5, 6.0)                      # clipped
    assert action_to_params(FixedParamPolicy()(None), c) == pytest.approx((1.5, 6.0))
    u = params_to_action(3.2, 7.1, c)
    assert action_to_params(u, c) == pytest.approx((3.2, 7.1), abs=1e-5)
    levels = EnvConfig(v_max_levels=(2.5, 4.5))                # snapped to the nearest
    assert action_to_params(params_to_action(3.4, 7.1, c), levels)[0] == 2.5
    assert action_to_params(params_to_action(3.6, 7.1, c), levels)[0] == 4.5
    assert action_to_params([-1, 0], levels) == (2.5, 8.0)


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [0.0], [0.0, 0.0, 0.0],
                                 [[0.0, 0.0]], "fast"])
def test_bad_actions_raise(bad):
    env = ParamControlEnv(replan=straight_planner)
    env.reset(seed=1, options={"world_map": corridor_map()})
    with pytest.raises(ValueError):
        env.step(np.asarray(bad) if not isinstance(bad, str) else bad)


# ------------------------------------------------------------------------- observation
def test_observation_exact_cells():
    c = EnvConfig()
    known = np.zeros((500, 500), dtype=bool)
    known[250, 255] = True                                # one obstacle 0.5 m east of rover
    p = np.array([25.05, 25.05])                          # centre of map cell (250, 250)
    obs = render_observation(known, 0.1, p, velocity=np.array([0.0, 2.0]),
                               goal=np.array([40.05, 25.05]), config=c)
    assert obs.shape == (2, 84, 84) and obs.dtype == np.float32
    assert np.argwhere(obs[0] == 1).tolist() == [[42, 47]]
    plus = np.argwhere(obs[1] == 1)
    minus = np.argwhere(obs[1] == -1)
    assert plus.tolist() == [[42, ix] for ix in range(43, 84)]   # east to the window edge
    assert minus.tolist() == [[iy, 42] for iy in range(42, 63)]  # 2 m north = 20 cells
    assert set(np.unique(obs[1])) == {-1.0, 0.0, 1.0}


def test_observation_diagonal_and_edges():
    c = EnvConfig()
    known = np.zeros((500, 500), dtype=bool)
    p = np.array([1.05, 1.05])                            # near the south-west corner
    obs = render_observation(known, 0.1, p, np.zeros(2), np.array([2.05, 2.05]), c)
    assert obs[0, :, :32].all() and obs[0, :32, :].all()  # off the map = occupied
    assert not obs[0, 32:, 32:].any()
    plus = {tuple(x) for x in np.argwhere(obs[1] == 1)}
    assert {(42 + k, 42 + k) for k in range(1, 11)} <= plus   # diagonal through cell centres
    assert all(abs(iy - ix) <= 1 for iy, ix in plus)
    # zero velocity: the -1 "line" is the rover's own cell, drawn over the +1 line
    assert np.argwhere(obs[1] == -1).tolist() == [[42, 42]]


def test_observation_coarse_resolution_max_pools():
    c = EnvConfig(obs_size=42, obs_resolution=0.2)
    known = np.zeros((500, 500), dtype=bool)
    known[251, 253] = True
    obs = render_observation(known, 0.1, np.array([25.05, 25.05]), np.zeros(2),
                               np.array([25.05, 30.05]), c)
    assert obs.shape == (2, 42, 42)
    assert np.argwhere(obs[0] == 1).tolist() == [[21, 22]]
    plus = np.argwhere(obs[1] == 1)                       # north in the rover's column,
    assert plus.tolist() == [[iy, 21] for iy in range(22, 42)]   # clipped at the edge


def test_plan_channel_draws_the_plan_ahead():
    c = EnvConfig(plan_horizon=1.5)
    known = np.zeros((500, 500), dtype=bool)
    p = np.array([25.05, 25.05])
    plan = np.array([[25.05, 25.05], [25.55, 25.05], [25.55, 25.55]])  # 0.5 m east, 0.5 north
    obs = render_observation(known, 0.1, p, np.zeros(2), np.array([40.05, 25.05]), c,
                               (plan, np.array([1.0, -1.0])))
    assert obs.shape == (3, 84, 84)
    plus = {tuple(x) for x in np.argwhere(obs[2] == 1)}
    minus = {tuple(x) for x in np.argwhere(obs[2] == -1)}
    assert plus == {(42, 42 + k) for k in range(5)}                  # east, up to the corner
    assert minus == {(42 + k, 47) for k in range(6)}                 # north, drawn second
    assert render_observation(known, 0.1, p, np.zeros(2), p, EnvConfig()).shape[0] == 2


def test_observation_does_not_depend_on_where_the_map_lies():
    """A map whose grid starts elsewhere (the sim-to-real courses' maps start at
    (-11.4, -8.0)) is seen as the same map moved: the observation is relative to the rover."""
    cfg = dataclasses.replace(train.make_config("ardupilot").env, verdict_levels=(2.5,))
    wm = world.map_from_seed(5, 250)
    shift = np.array([-11.4, -8.0])
    obstacles = wm.obstacles.copy()
    obstacles[:, 1:3] += shift
    moved = dataclasses.replace(
        wm, grid=OccupancyGrid(wm.grid.occupied, wm.grid.resolution, tuple(shift)),
        start=wm.start + shift, goal=wm.goal + shift, obstacles=obstacles)
    envs = [ParamControlEnv(cfg) for _ in range(2)]
    obs = [e.reset(seed=0, options={"world_map": m})[0] for e, m in zip(envs, (wm, moved))]
    assert obs[0][0].mean() < 0.5                       # the rover is on the map, not off it
    np.testing.assert_array_equal(obs[0], obs[1])
    for action in ([1.0, 0.0], [-1.0, 0.5]):
        obs = [e.step(np.array(action))[0] for e in envs]
        np.testing.assert_array_equal(obs[0], obs[1])


def test_probe_shows_full_speed_without_changing_the_drive():
    """o_plan is the planner's answer at (v_hi, a_lo) from the current state; the rover still
    follows the agent's plan, so a fixed policy drives exactly as without the channel."""
    calls = []

    def recording(state, goal, grid, v_max, a_max, previous=None, config=None):
        calls.append((v_max, a_max))
        return straight_planner(state, goal, grid, v_max, a_max)

    probing = EnvConfig(plan_horizon=1.0)
    env = ParamControlEnv(probing, replan=recording)
    obs, _ = env.reset(seed=1, options={"world_map": corridor_map()})
    assert obs.shape == env.observation_space.shape == (3, 84, 84)
    assert calls == [(4.5, 6.0)] and (obs[2] == 1).sum() >= 0.8 * 4.5 / 0.1  # 4.5 m of probe
    calls.clear()
    obs, *_ = env.step(params_to_action(2.0, 8.0, probing))
    assert np.allclose(calls, [(2.0, 8.0), (4.5, 6.0)])       # follow, then probe
    assert env.v_max == pytest.approx(2.0)                    # the rover follows 2 m/s
    assert env.plan.trajectory.velocity(np.array([1.0]))[0, 0] < 2.1
    pts, values = probe_trace(env.probe(), probing)
    assert np.linalg.norm(pts[-1] - pts[0]) == pytest.approx(4.5, abs=0.2) and (values == 1).all()

    traces = []
    for config in (EnvConfig(), EnvConfig(plan_horizon=1.5, plan_grip=3.0)):
        env = ParamControlEnv(config)
        r = rollout(env, FixedParamPolicy(3.0, 6.0, env.config), seed=0,
                          options={"world_map": corridor_map(obstacle_at=7.0)})
        traces.append(r.trace)
    assert np.array_equal(traces[0], traces[1])


def test_a_fixed_setting_ignores_exactly_what_fixed_setting_config_resets():
    """fixed_setting_config changes only FIXED_SETTING_IGNORES (to their defaults); apart from
    the v_max levels (which would snap the fixed v_max) none changes a fixed setting's drive:
    the probe, the observation and the rewards are not read."""
    laptop = train.make_config("laptop").env
    fixed = fixed_setting_config(laptop)
    a, b = dataclasses.asdict(laptop), dataclasses.asdict(fixed)
    assert {k for k in a if a[k] != b[k]} <= set(FIXED_SETTING_IGNORES)
    assert {k for k in a if a[k] != b[k]} >= {"plan_horizon", "v_max_levels", "obs_size"}
    assert all(b[k] == getattr(EnvConfig(), k) for k in FIXED_SETTING_IGNORES)
    traces = []
    for config in (dataclasses.replace(laptop, v_max_levels=()), fixed):
        env = ParamControlEnv(dataclasses.replace(config, max_steps=25))
        r = rollout(env, FixedParamPolicy(2.5, 6.0, env.config),
                          options={"world_map": corridor_map(obstacle_at=7.0)})
        traces.append((r.trace, r.actions, r.outcome))
    assert np.array_equal(traces[0][0], traces[1][0]) and traces[0][2] == traces[1][2]
    assert np.array_equal(traces[0][1], traces[1][1])


def test_a_probe_that_is_not_ok_is_drawn_all_minus_one():
    def failing(state, goal, grid, v_max, a_max, previous=None, config=None):
        r = straight_planner(state, goal, grid, v_max, a_max)
        return PlanResult(r.trajectory, "failed", "test", time_s=0.0)

    env = ParamControlEnv(EnvConfig(plan_horizon=1.0), replan=failing)
    obs, _ = env.reset(seed=1, options={"world_map": corridor_map()})
    assert (obs[2] == -1).sum() >= 40 and not (obs[2] == 1).any()


class CircleTrajectory:
    """A circle of radius 2 m at 3 m/s: 4.5 m/s^2 of lateral acceleration all along."""

    duration = 10.0

    def _w(self, t):
        return 1.5 * np.asarray(t, float)

    def position(self, t):
        w = self._w(t)
        return 2.0 * np.column_stack([np.cos(w), np.sin(w)])

    def velocity(self, t):
        w = self._w(t)
        return 3.0 * np.column_stack([-np.sin(w), np.cos(w)])

    def acceleration(self, t):
        w = self._w(t)
        return -4.5 * np.column_stack([np.cos(w), np.sin(w)])


def test_plan_trace_marks_what_needs_more_grip():
    """A circle of radius 2 m at 3 m/s needs 4.5 m/s^2 lateral: marked -1 above 4, not above 5."""
    pts, v = plan_trace(CircleTrajectory(), EnvConfig(plan_horizon=1.0, plan_grip=4.0))
    assert pts.shape == (11, 2) and np.all(v == -1.0)
    _, v = plan_trace(CircleTrajectory(), EnvConfig(plan_horizon=1.0, plan_grip=5.0))
    assert np.all(v == 1.0)


# ------------------------------------------------------------------------------ reward
def test_reward_goal():
    env = ParamControlEnv(replan=straight_planner)
    rewards, flags, info = roll(env, params_to_action(2.0, 6.0, env.config),
                                {"world_map": corridor_map()})
    assert rewards[-1] == 1.0 and flags[-1] == (True, False) and info["reached"]
    assert all(r == -0.1 for r in rewards[:-1]) and all(f == (False, False) for f in flags[:-1])
    assert np.linalg.norm(info["position"] - np.array([12.0, 5.0])) <= 0.5


def test_reward_collision():
    env = ParamControlEnv(replan=straight_planner)
    rewards, flags, info = roll(env, params_to_action(2.0, 6.0, env.config),
                                {"world_map": corridor_map(obstacle_at=7.0)})
    assert rewards[-1] == -1.0 and flags[-1] == (True, False) and info["collided"]
    assert 6.0 < info["position"][0] < 7.0
    assert all(r == -0.1 for r in rewards[:-1])


def test_collision_reward_is_configurable():
    env = ParamControlEnv(EnvConfig(reward_collision=-5.0), replan=straight_planner)
    rewards, flags, info = roll(env, params_to_action(2.0, 6.0, env.config),
                                {"world_map": corridor_map(obstacle_at=7.0)})
    assert rewards[-1] == -5.0 and info["collided"]


def test_progress_reward_adds_the_distance_made_good():
    """Each step gains reward_progress per metre it brought the rover closer to the goal: the
    shaping sums to reward_progress * (d_start - d_end), and a faster step earns more."""
    cfg = EnvConfig(reward_progress=0.5)
    per_step = {}
    for v in (1.0, 2.0):
        env = ParamControlEnv(cfg, replan=straight_planner)
        wm = corridor_map()
        rewards, flags, info = roll(env, params_to_action(v, 6.0, cfg), {"world_map": wm})
        assert info["reached"]
        plain = [REWARD_STEP] * (len(rewards) - 1) + [REWARD_GOAL]
        shaping = np.array(rewards) - plain
        made_good = np.linalg.norm(wm.goal - wm.start) - info["distance_to_goal"]
        assert shaping.sum() == pytest.approx(0.5 * made_good, rel=1e-9)
        assert np.all(shaping[1:-1] > 0)
        per_step[v] = shaping[3]  # a step in full motion
    assert per_step[2.0] > 1.6 * per_step[1.0]


def test_travel_score_is_the_straight_time_at_full_speed_over_the_travel_time():
    env = ParamControlEnv(replan=straight_planner)
    _, _, info = roll(env, params_to_action(2.0, 6.0, env.config),
                      {"world_map": corridor_map()})
    wm = env.world.map
    d = float(np.linalg.norm(wm.goal - wm.start))
    score = travel_score(wm, info["time"], 4.5)
    assert info["reached"] and score == pytest.approx((d / 4.5) / info["time"])
    assert 0.2 < score < 0.5                # about v / v_hi = 2 / 4.5 (goal radius 0.5 m)


def test_reward_step_limit():
    env = ParamControlEnv(EnvConfig(max_steps=3), replan=straight_planner)
    rewards, flags, info = roll(env, params_to_action(1.0, 6.0, env.config),
                                {"world_map": corridor_map()})
    assert rewards == [-0.1, -0.1, -1.0]
    assert flags == [(False, False), (False, False), (False, True)]
    assert not info["reached"] and not info["collided"]


# ------------------------------------------------------------------------ real planner
def test_info_fields_and_timing():
    env = ParamControlEnv()
    env.reset(seed=2, options={"n_obstacles": 50})
    assert env.step(params_to_action(1.5, 6.0, env.config))[4]["planner_time_s"] is None
    env = ParamControlEnv(EnvConfig(info_timing=True))              # opt-in wall clock
    _, info0 = env.reset(seed=2, options={"n_obstacles": 50})
    _, _, _, _, info = env.step(params_to_action(1.5, 6.0, env.config))
    for key in ("position", "velocity", "heading", "yaw_rate", "time", "v_max", "a_max",
                "planner_status", "planner_reason", "planner_time_s"):
        assert key in info
    assert info["time"] == pytest.approx(env.config.control_period)
    assert (info["v_max"], info["a_max"]) == pytest.approx((1.5, 6.0), abs=1e-6)
    assert info["planner_status"] in ("ok", "infeasible", "failed")
    assert info["planner_time_s"] > 0 and info["speed"] > 0
    assert np.linalg.norm(info["position"] - info0["position"]) > 0.01


def test_same_seed_same_episode():
    def episode(seed):
        env = ParamControlEnv()
        obs, _ = env.reset(seed=seed, options={"n_obstacles": 150})
        out = [obs]
        rng = np.random.default_rng(0)
        for _ in range(15):
            obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
            out += [obs, np.array([r]), info["position"]]
            if term or trunc:
                break
        return out, env.world.map

    a, map_a = episode(11)
    b, map_b = episode(11)
    c, map_c = episode(12)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert np.array_equal(map_a.grid.occupied, map_b.grid.occupied)
    assert not np.array_equal(map_a.grid.occupied, map_c.grid.occupied)


def test_baseline_episode_reaches_goal_on_sparse_map():
    env = ParamControlEnv()
    r = rollout(env, FixedParamPolicy(1.5, 6.0, env.config), seed=5,
                      options={"n_obstacles": 50})
    assert r.outcome == "goal" and 50 <= r.steps <= 150
    assert r.trace[:, 4].max() <= 1.5 * 1.15                    # v_max respected (+PI overshoot)
    assert r.ret == pytest.approx(1.0 - 0.1 * (r.steps - 1))


def test_map_options_and_eval_seed():
    env = ParamControlEnv()
    seed = int(world.evaluation_seeds("test", 1)[0])
    env.reset(options={"map_seed": seed, "n_obstacles": 80})
    ref = world.map_from_seed(seed, 80)
    assert np.array_equal(env.world.map.grid.occupied, ref.grid.occupied)
    env.reset(seed=4)
    assert env.map_seed < world.EVAL_SEED_BASE                    # drawn seeds are training seeds
    assert env.world.map.n_obstacles == env.config.n_obstacles
    assert isinstance(env.world.map.grid, OccupancyGrid)


def test_control_period_must_be_whole_steps():
    with pytest.raises(ValueError):
        ParamControlEnv(EnvConfig(control_period=0.25), replan=straight_planner)  # 12.5 steps




def test_reset_draws_the_map_of_the_family_it_is_told():
    from ugvlearn import families
    env = ParamControlEnv(EnvConfig())
    env.reset(seed=0, options={"map_seed": 5, "family": "gaps"})
    gaps = families.family_map("gaps", 5)
    assert np.array_equal(env.world.map.grid.occupied, gaps.grid.occupied)
    env.reset(seed=0, options={"map_seed": 5, "n_obstacles": 40})          # scatter, as before
    assert env.world.map.n_obstacles == 40
    with pytest.raises(KeyError, match="unknown map family 'mazes'"):
        env.reset(seed=0, options={"map_seed": 5, "family": "mazes"})


def test_a_stalled_rover_ends_its_episode_as_a_timeout_after_stall_steps():
    """On a ``clutter-val`` map where the ArduPilot vehicle's rover never leaves its start at
    3.5 m/s (``benchmarks/RESULTS.md``), ``stall_steps=3`` ends the episode at step 3 as a
    timeout; off (0), it runs to ``max_steps``. A rover that drives is never stopped by it."""
    cfg = fixed_setting_config(train.make_config("ardupilot").env)
    seed = 51539607559
    for stall, steps in ((3, 3), (0, 6)):
        env = ParamControlEnv(dataclasses.replace(cfg, stall_steps=stall, max_steps=6))
        r = rollout(env, FixedParamPolicy(3.5, 6.0, env.config), seed=seed % 2**31,
                    options={"map_seed": seed, "family": "clutter"})
        assert (r.outcome, r.steps) == ("timeout", steps)
    runs = [rollout(ParamControlEnv(EnvConfig(stall_steps=stall)), FixedParamPolicy(), seed=0,
                    options={"map_seed": 3, "n_obstacles": 40}) for stall in (0, 1)]
    assert runs[0].outcome == "goal" and runs[1].steps == runs[0].steps
