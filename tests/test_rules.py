"""ugvlearn.rules: the hand-written v_max rules' decisions on hand-built states, and the rules
as comparators in ugvlearn.evaluate (paired CIs, cache)."""

import dataclasses
import math

import numpy as np
import pytest

from ugvlearn import evaluate, probe, rule_prior, rules, sac, train, world
from ugvlearn.env import EnvConfig, ParamControlEnv, action_to_params
from ugvlearn.episodes import fixed_setting_config
from ugvlearn.probe import probe_limits

LAPTOP = train.make_config("laptop").env
RULE_ENV = fixed_setting_config(dataclasses.replace(LAPTOP, info_timing=False))
"""The env rules drive in (as in ``evaluate``): the laptop preset's, no probe channel, no
levels."""


def corridor_state(*obstacles):
    """An env at the start of a 30 m x 14 m map, rover at (2, 7) facing +x, goal (25, 7),
    with the given obstacle rows ``[kind, x, y, a, b, yaw]`` (all within sensing range)."""
    rows = np.array(obstacles, float).reshape(-1, 6)
    wm = world.WorldMap(world.rasterise(rows, world.MapConfig(width=30.0, height=14.0)),
                    np.array([2.0, 7.0]), np.array([25.0, 7.0]), 0.0, rows)
    env = ParamControlEnv(RULE_ENV)
    env.reset(seed=0, options={"world_map": wm})
    return env


class Circle:
    """A trajectory on a circle of radius ``r`` at constant speed ``v``: |v x a| / |v| =
    v^2 / r everywhere."""

    def __init__(self, v, r, duration=3.0):
        self.v, self.r, self.duration = v, r, duration

    def velocity(self, t):
        w = self.v / self.r
        return self.v * np.stack([-np.sin(w * t), np.cos(w * t)], axis=1)

    def acceleration(self, t):
        w = self.v / self.r
        return -self.v * w * np.stack([np.cos(w * t), np.sin(w * t)], axis=1)


class StubEnv:
    """An env whose planner answers from a table: {v_max: (status, turn radius m)}; records
    every planner call."""

    def __init__(self, answers):
        self.answers, self.calls, self.config = answers, [], EnvConfig()

    def plan_from_here(self, v_max, a_max):
        self.calls.append((v_max, a_max))
        status, r = self.answers[v_max]
        return type("Plan", (), {"status": status, "trajectory": Circle(v_max, r)})()

    def probe(self):
        return self.plan_from_here(*probe_limits(self.config))


def test_peak_lateral_acceleration_and_the_safety_test_on_a_circle():
    assert probe.peak_lateral_acceleration(Circle(3.0, 4.0), 0.0, 2.0) == pytest.approx(2.25,
                                                                                    rel=1e-6)
    env = StubEnv({4.5: ("ok", 6.0), 3.5: ("ok", 6.0)})
    assert not rules.plan_is_safe(env.plan_from_here(4.5, 6.0))       # 4.5^2 / 6 = 3.375 > 3.0
    assert rules.plan_is_safe(env.plan_from_here(3.5, 6.0))           # 3.5^2 / 6 = 2.04
    env.answers[3.5] = ("infeasible", 6.0)
    assert not rules.plan_is_safe(env.plan_from_here(3.5, 6.0))       # not "ok"


def test_replan_picks_the_fastest_acceptable_candidate_with_one_call_per_try():
    env = StubEnv({4.5: ("ok", 6.0), 3.5: ("failed", 100.0), 2.5: ("ok", 6.0),
                   1.5: ("ok", 6.0)})
    assert rules.REPLAN(env) == 2.5                      # 4.5 slides, 3.5 failed, 2.5 is fine
    assert env.calls == [(4.5, 6.0), (3.5, 6.0), (2.5, 6.0)]   # stops at the first safe one
    env = StubEnv({v: ("ok", 1.0) for v in rules.CANDIDATES})      # every candidate slides
    assert rules.REPLAN(env) == 1.5
    env = StubEnv({4.5: ("ok", 6.0), 2.5: ("ok", 6.0)})
    assert rules.ProbeRule("p", fast=4.5, slow=2.5)(env) == 2.5 and env.calls == [(4.5, 6.0)]


def test_the_rules_on_real_states_open_map_fast_wall_ahead_slow():
    levels = rules.levels_rule(LAPTOP)
    assert (levels.fast, levels.slow) == (4.0, 2.5)              # the preset's own speeds
    open_map = corridor_state()
    assert rules.plan_is_safe(open_map.probe())
    assert (rules.PROBE_2_5(open_map), levels(open_map), rules.REPLAN(open_map)) == (4.5, 4.0, 4.5)
    wall = corridor_state([world.BOX, 5.5, 7.0, 0.4, 3.0, 0.0])      # 3 m ahead, 3 m wide
    assert not rules.plan_is_safe(wall.probe())
    assert (rules.PROBE_2_5(wall), levels(wall), rules.REPLAN(wall)) == (2.5, 2.5, 2.5)
    post = corridor_state([world.CYLINDER, 6.0, 7.0, 1.0, 0.0, 0.0])  # a 1 m post 4 m ahead
    assert not rules.plan_is_safe(post.plan_from_here(4.5, 6.0))
    assert rules.plan_is_safe(post.plan_from_here(3.5, 6.0))
    assert rules.PROBE_2_5(post) == 2.5 and rules.REPLAN(post) == 3.5    # replan: the fastest safe
    action = rules.RulePolicy(rules.REPLAN, post)(None)
    assert action_to_params(action, post.config) == pytest.approx((3.5, 6.0), abs=1e-5)


def test_comparators_and_their_cache_keys():
    assert [r.name for r in rules.comparators(LAPTOP)] == ["probe-2.5", "probe-levels", "replan"]
    assert [r.name for r in rules.comparators(EnvConfig())] == ["probe-2.5", "replan"]
    with pytest.raises(ValueError, match="two v_max levels"):
        rules.levels_rule(EnvConfig())
    seeds, cfg = world.evaluation_seeds("test", 3), evaluate.EvalConfig()
    key = lambda rule, env=LAPTOP: evaluate.cache_key(env, seeds, cfg, ("rule", rule))  # noqa
    keys = {key(r) for r in rules.comparators(LAPTOP)}
    assert len(keys) == 3
    assert key(rules.PROBE_2_5) == key(rules.PROBE_2_5, RULE_ENV)  # the agent's fields do not count
    assert key(rules.PROBE_2_5) != key(dataclasses.replace(rules.PROBE_2_5, name="other"))
    assert key(rules.PROBE_2_5) != key(dataclasses.replace(rules.PROBE_2_5, slow=3.5))
    assert key(rules.PROBE_2_5) != evaluate.cache_key(LAPTOP, seeds, cfg, ("fixed", 4.5, 6.0))
    slippery = dataclasses.replace(LAPTOP, rover=dataclasses.replace(LAPTOP.rover, mu=0.3))
    assert key(rules.PROBE_2_5) != key(rules.PROBE_2_5, slippery)


def test_a_new_rule_version_is_a_new_cache_key(monkeypatch):
    seeds, cfg = world.evaluation_seeds("test", 3), evaluate.EvalConfig()
    before = evaluate.cache_key(LAPTOP, seeds, cfg, ("rule", rules.REPLAN))
    monkeypatch.setattr(rules.ReplanRule, "version", rules.ReplanRule.version + 1)
    assert evaluate.cache_key(LAPTOP, seeds, cfg, ("rule", rules.REPLAN)) != before


def test_rule_results_are_cached_once_per_map_set(tmp_path, monkeypatch):
    env = dataclasses.replace(LAPTOP, max_steps=8, info_timing=False)
    seeds, cfg = world.evaluation_seeds("test", 2), evaluate.EvalConfig(workers=1)
    first = evaluate.rule_results(env, seeds, cfg, str(tmp_path))
    assert list(first) == ["rule probe-2.5", "rule probe-levels", "rule replan"]
    assert len(list(tmp_path.glob("*.json"))) == 3
    speeds = {"rule probe-2.5": (2.5, 4.5), "rule probe-levels": (2.5, 4.0),
              "rule replan": (1.5, 4.5)}
    for name, metrics in first.items():
        assert [m["outcome"] for m in metrics] == ["timeout", "timeout"]   # 8 steps: no goal
        lo, hi = speeds[name]
        assert all(lo - 1e-5 <= m["mean_v_max"] <= hi + 1e-5 for m in metrics), name
        assert all(m["mean_a_max"] == pytest.approx(6.0, abs=1e-5) for m in metrics)

    def no_episodes(*args, **kwargs):
        raise AssertionError("a cached rule was driven again")

    monkeypatch.setattr(evaluate, "run_method", no_episodes)
    assert evaluate.rule_results(env, seeds, cfg, str(tmp_path)) == first


def test_the_report_pairs_the_policy_with_every_comparator():
    rng = np.random.default_rng(3)

    def metrics(scores):
        return [{"outcome": "goal" if s > 0 else "collision", "time": 10.0, "speed": 3.0,
                 "score": float(s), "mean_v_max": 3.0, "mean_a_max": 6.0} for s in scores]

    base = rng.uniform(0.2, 0.3, 30)
    scores = {"fixed 1.5,6": base, "fixed 4,6": base + 0.3, "fixed 4.5,6": base + 0.25,
              "rule probe-2.5": base + 0.35, "rule replan": base + 0.4,
              "policy": base + 0.38 + rng.normal(0, 0.02, 30)}
    results = {name: metrics(s) for name, s in scores.items()}
    report = evaluate.compare(results, evaluate.EvalConfig(grid_v=(1.5, 4.0, 4.5),
                                                           grid_a=(6.0,)))
    assert report["best_fixed"] == "fixed 4,6"                   # the highest mean score
    assert report["rules"] == ["rule probe-2.5", "rule replan"]
    for name in report["rules"]:
        assert report["policy_vs_rules"][name] == evaluate.paired_ci(scores["policy"],
                                                                     scores[name])
    d, lo, hi = report["policy_vs_rules"]["rule replan"]
    assert lo < d < hi and d == pytest.approx(float(np.mean(scores["policy"] - scores[
        "rule replan"])))
    table = evaluate.format_table(report)
    for label in ("baseline", "best fixed (fixed 4,6)", "rule probe-2.5", "rule replan"):
        assert f"score(policy) - score({label}) = " in table
    brief = evaluate.format_table(report, brief=True)
    assert "| fixed 4.5,6 |" in table and "| fixed 4.5,6 |" not in brief
    assert "| fixed 4,6 (best fixed) |" in brief and "| rule replan |" in brief
    assert math.isclose(report["summary"]["rule replan"]["score"],
                        float(np.mean(scores["rule replan"])))


# --------------------------------------------------------------- parity: the agent's inputs
VERDICT_ENV = dataclasses.replace(LAPTOP, info_timing=False, verdict_levels=(4.5,),
                                  v_max_levels=(2.5, 4.5))
"""The laptop env with the probe's verdict as a channel and probe-2.5's two speeds."""


def rule_copying_agent(obs_shape):
    """A SAC agent of the laptop preset's networks whose actor's weights are set by hand to
    drive ``probe-2.5`` from the observation alone: the first convolution sums the last
    channel (``o_verdict``, one band: the probe's verdict everywhere) into a "safe" and an
    "unsafe" feature, the next two pass them on, the fc layer and the GRU (update gate shut)
    carry their difference, and the mean of u_0 is +-10: tanh gives v_max 4.5 or 1.0, the
    nearest level 4.5 or 2.5; u_1's mean is -10: a_max at the bottom, 6 m/s^2."""
    cfg = dataclasses.replace(train.make_config("laptop").sac, dtype="float64")
    agent = sac.SACAgent(obs_shape, -np.ones(2), np.ones(2), cfg)
    p = agent.actor.params
    for v in p.values():
        v[...] = 0.0
    p["encoder.0.weight"][0, -1], p["encoder.0.weight"][1, -1] = 1.0, -1.0   # safe, unsafe
    for conv in ("encoder.2.weight", "encoder.4.weight"):
        p[conv][0, 0], p[conv][1, 1] = 1.0, 1.0
    cells = p["pre.0.weight"].shape[1] // p["encoder.4.weight"].shape[0]   # per channel
    p["pre.0.weight"][0, 0], p["pre.0.weight"][1, cells] = 1.0, 1.0
    H = agent.actor.hidden_size
    p["gru.bias_ih"][H:2 * H] = -30.0                    # z = 0: h = n = tanh(safe - unsafe)
    p["gru.weight_ih"][2 * H, 0], p["gru.weight_ih"][2 * H, 1] = 1.0, -1.0
    p["head.0.weight"][0, 0], p["head.0.weight"][1, 0] = 1.0, -1.0   # relu(h), relu(-h)
    p["head.2.weight"][0, 0], p["head.2.weight"][0, 1] = 10.0, -10.0
    p["head.2.bias"][1] = -10.0
    return agent


def test_the_verdict_channel_is_the_rules_safety_test():
    assert (LAPTOP.plan_grip, LAPTOP.plan_horizon) == (rules.GRIP_MARGIN, rules.SAFE_HORIZON)
    env = corridor_state()
    env.config = dataclasses.replace(VERDICT_ENV, verdict_levels=(4.5, 3.5))
    obs = env.observe()
    assert obs.shape == (4, 42, 42)
    assert np.all(obs[-1, :21] == 1.0) and np.all(obs[-1, 21:] == 1.0)     # open map: both safe
    post = corridor_state([world.CYLINDER, 6.0, 7.0, 1.0, 0.0, 0.0])  # 4.5 slides, 3.5 does not
    post.config = env.config
    obs = post.observe()
    assert np.all(obs[-1, :21] == -1.0) and np.all(obs[-1, 21:] == 1.0)
    with pytest.raises(ValueError, match="plan_horizon > 0"):
        ParamControlEnv(EnvConfig(verdict_levels=(4.5,)))


def test_a_policy_that_copies_probe_2_5_exists_on_the_agents_inputs():
    """Parity (issue 32): with the verdict channel and the levels (2.5, 4.5), an actor of the
    preset's family drives exactly as ``probe-2.5`` at every step, on maps where the rule
    chooses both speeds."""
    env = ParamControlEnv(VERDICT_ENV)
    agent = rule_copying_agent(env.observation_space.shape)
    chosen = []
    for seed in (3, 4):
        obs, _ = env.reset(seed=seed, options={"map_seed": seed})
        policy, rule = sac.EpisodePolicy(agent), rules.RulePolicy(rules.PROBE_2_5, env)
        for _ in range(60):
            want = action_to_params(rule(), env.config)
            got = action_to_params(policy(obs), env.config)
            assert got == pytest.approx(want, abs=1e-6)
            chosen.append(want[0])
            obs, _, terminated, truncated, _ = env.step(rule())
            if terminated or truncated:
                break
    assert {2.5, 4.5} <= set(chosen)                     # both speeds were copied


def test_replan_is_a_function_of_the_verdict_bands():
    """Parity with the strongest rule: with the verdicts at replan's first three candidates
    (two planner calls per step beyond the probe), "the fastest level whose band is +1, else
    1.5" (``rule_prior.first_safe_band``) is replan's choice at every step; with the four
    levels the agent can choose it."""
    levels = rules.CANDIDATES[:-1]
    env = ParamControlEnv(dataclasses.replace(VERDICT_ENV, verdict_levels=levels,
                                              v_max_levels=rules.CANDIDATES))
    chosen = []
    for seed in (3,):
        obs, _ = env.reset(seed=seed, options={"map_seed": seed})
        for _ in range(40):
            decoded = rules.CANDIDATES[rule_prior.first_safe_band(obs, len(levels))]
            want = rules.REPLAN(env)
            assert decoded == want
            chosen.append(want)
            action = rules.RulePolicy(rules.REPLAN, env)()
            assert action_to_params(action, env.config)[0] == pytest.approx(want, abs=1e-6)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    assert len(set(chosen)) >= 2


@pytest.mark.parametrize("rule, table, levels_used", [
    (rules.REPLAN, [[1, -1], [1 / 3, -1], [-1 / 3, -1], [-1, -1]], 3),
    (rules.PROBE_2_5, [[1, -1], [-1 / 3, -1], [-1 / 3, -1], [-1 / 3, -1]], 2)])
def test_an_actor_with_zero_output_drives_the_rule_through_its_prior(tmp_path, rule, table,
                                                                      levels_used):
    """``rules.prior_table`` as the agent's ``prior_table`` (``ugvlearn.rule_prior``): where
    the actor outputs zero, the agent -- saved and loaded -- chooses the rule's speed at every
    step (to the 1.5 % that keeps atanh finite) and its a_max; a table needs verdict levels
    the rule can be read from."""
    env_cfg = dataclasses.replace(VERDICT_ENV, verdict_levels=rules.CANDIDATES[:-1],
                                  v_max_levels=(), v_max_range=(1.5, 4.5))
    written = rules.prior_table(rule, env_cfg)
    assert np.allclose(written, table, atol=1e-6)
    env = ParamControlEnv(env_cfg)
    cfg = dataclasses.replace(train.make_config("laptop").sac, prior_table=written)
    agent = sac.SACAgent(env.observation_space.shape, -np.ones(2), np.ones(2), cfg)
    for v in agent.actor.params.values():
        v[...] = 0.0
    agent.save(tmp_path / "prior.npz", actor_only=True)
    agent = sac.SACAgent.load(tmp_path / "prior.npz")
    obs, _ = env.reset(seed=3, options={"map_seed": 3})
    policy, chosen = sac.EpisodePolicy(agent), []
    for _ in range(40):
        want = rule(env)
        got = action_to_params(policy(obs), env.config)
        assert got[0] == pytest.approx(want, abs=0.05) and got[1] == pytest.approx(6.0, abs=0.1)
        chosen.append(want)
        obs, _, terminated, truncated, _ = env.step(rules.RulePolicy(rule, env)())
        if terminated or truncated:
            break
    assert len(set(chosen)) >= levels_used
    with pytest.raises(ValueError, match="as a prior needs"):
        rules.prior_table(rule, dataclasses.replace(env_cfg, verdict_levels=(4.0, 2.5)))
