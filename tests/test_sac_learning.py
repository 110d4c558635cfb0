"""SAC must learn: SB3's identity and infinite-horizon checks, and Pendulum (fixed seeds).

Runs with one BLAS thread when threadpoolctl is there: these tiny matrices are several
times slower with OpenBLAS threads competing for two cores.
"""


import numpy as np
import pytest

from ugvlearn import sac, sac_loop, sac_presets
from ugvlearn.pendulum import Box, Pendulum

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_blas_thread")]


class IdentityEnv:
    """SB3's IdentityEnvBox(eps=0.5): s ~ U(-1, 1) each step, reward 1 if |a - s| <= 0.5,
    100 steps per episode (truncated)."""

    def __init__(self, episode_steps=100):
        self.observation_space = Box(-np.ones(1, np.float32), np.ones(1, np.float32))
        self.action_space = Box(-np.ones(1, np.float32), np.ones(1, np.float32))
        self.episode_steps = episode_steps
        self.rng = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.s = self.rng.uniform(-1, 1, 1).astype(np.float32)
        return self.s, {}

    def step(self, action):
        reward = float(abs(float(action[0]) - float(self.s[0])) <= 0.5)
        self.t += 1
        self.s = self.rng.uniform(-1, 1, 1).astype(np.float32)
        return self.s, reward, False, self.t >= self.episode_steps, {}


class ForeverEnv:
    """Reward 1 every step, a constant observation, and a time limit of 8 steps: the true
    (infinite-horizon) value is 1 / (1 - gamma). ``limit_is_termination`` reports the time
    limit as a termination instead, the classic bug."""

    def __init__(self, limit_is_termination=False):
        self.observation_space = Box(-np.ones(1, np.float32), np.ones(1, np.float32))
        self.action_space = Box(-np.ones(1, np.float32), np.ones(1, np.float32))
        self.limit_is_termination = limit_is_termination

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        limit = self.t >= 8
        return (np.zeros(1, np.float32), 1.0, limit and self.limit_is_termination,
                limit and not self.limit_is_termination, {})


def test_identity_task_reaches_90_of_100():
    cfg = sac.SACConfig(fc=(64, 64), batch_size=64, learning_starts=100, seed=0)
    agent = sac.SACAgent((1,), [-1.0], [1.0], cfg)
    before = np.mean(sac_loop.episode_returns(agent, IdentityEnv(), 5, seed=100))
    sac_loop.learn(agent, IdentityEnv(), 500)
    after = np.mean(sac_loop.episode_returns(agent, IdentityEnv(), 5, seed=100))
    assert before < 80 and after >= 90, (before, after)


def _q_at_start(agent):
    o = np.zeros((1, 1, 1), np.float32)
    a, _ = agent.act(o[0, 0], deterministic=True)
    f, _ = agent.critic1.features(o)
    q, _ = agent.critic1.q(f, agent.normalize(a)[None, None].astype(np.float32))
    return float(q[0, 0])


@pytest.mark.parametrize("limit_is_termination", [False, True])
def test_infinite_horizon_q_is_one_over_one_minus_gamma(limit_is_termination):
    """Bootstrapping through truncation gives Q(s0, pi(s0)) ~ 50; treating the time limit as
    termination gives the 8-step value instead (about 7.5), far from 50. Alpha is held tiny so
    the entropy bonus does not shift the value."""
    cfg = sac.SACConfig(fc=(32, 32), batch_size=64, learning_starts=100, gamma=0.98, tau=0.1,
                        critic_lr=3e-3, learn_alpha=False, alpha0=1e-4, seed=0)
    agent = sac.SACAgent((1,), [-1.0], [1.0], cfg)
    sac_loop.learn(agent, ForeverEnv(limit_is_termination), 3000)
    q = _q_at_start(agent)
    if limit_is_termination:
        assert abs(q - 50.0) > 10.0, q
        assert q < 8.0
    else:
        assert abs(q - 50.0) <= 1.0, q


def test_pendulum_mlp_learns_within_20k_steps():
    env = Pendulum()
    cfg = sac_presets.pendulum_config(seed=0)
    agent = sac.SACAgent(env.observation_space.shape, env.action_space.low,
                         env.action_space.high, cfg)
    log = sac_loop.learn(agent, env, 11_000)   # last 10 episodes: about -180 at 11k steps
    first, last = np.mean(log.episode_returns[:5]), np.mean(log.episode_returns[-10:])
    assert first < -900  # random torque: about -1200
    assert last >= -400, log.episode_returns


class CueEnv:
    """A memory task: the first observation shows a cue c = +-1 (with a flag), the next three
    show zeros; every step pays 1 - |a - c|. Remembering gives about 4 per episode; a
    memoryless policy can only guess after the first step (about 1)."""

    def __init__(self):
        self.observation_space = Box(-np.ones(2, np.float32), np.ones(2, np.float32))
        self.action_space = Box(-np.ones(1, np.float32), np.ones(1, np.float32))
        self.rng = np.random.default_rng()

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.cue = float(self.rng.choice([-1.0, 1.0]))
        return np.array([self.cue, 1.0], np.float32), {}

    def step(self, action):
        reward = 1.0 - abs(float(action[0]) - self.cue)
        self.t += 1
        return np.zeros(2, np.float32), reward, False, self.t >= 4, {}


@pytest.mark.parametrize("recurrent", [True, False])
def test_recurrent_agent_learns_to_remember_a_cue(recurrent):
    """The GRU agent, trained on replayed sequences, carries the cue through its memory; the
    same agent without a GRU cannot (a fast CI stand-in for the velocity-less Pendulum, which
    is in benchmarks/bench_sac.py)."""
    cfg = sac.SACConfig(fc=(32,), gru_hidden=32 if recurrent else 0, head=(32,), batch_size=32,
                        seq_len=4, burn_in=0, learning_starts=200, gamma=0.9, seed=0)
    agent = sac.SACAgent((2,), [-1.0], [1.0], cfg)
    sac_loop.learn(agent, CueEnv(), 3000)
    score = np.mean(sac_loop.episode_returns(agent, CueEnv(), 20, seed=100))
    if recurrent:
        assert score >= 3.5, score
    else:
        assert score <= 1.5, score
