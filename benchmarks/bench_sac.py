"""SAC benchmark: time of one ``update()`` per preset, and Pendulum return vs environment steps.

    python benchmarks/bench_sac.py                  # everything (tens of minutes on 1 core)
    python benchmarks/bench_sac.py --only update    # update() timings only
    python benchmarks/bench_sac.py --only mlp --steps 20000
    python benchmarks/bench_sac.py --only gru --steps 30000

``update`` times the paper preset (Table 3 nets, batch 32 sequences x (8 + 4 burn-in) steps of
2x84x84 observations) and the laptop preset (``sac_presets.small_conv_config``'s nets on the
3x42x42 observations of ``train.make_config("laptop")``) on random rover-like observations.
``mlp`` trains the feed-forward agent on Pendulum (target: mean return >= -200 at 20k steps);
``gru`` the recurrent agent on Pendulum *without* angular velocity (target >= -500). Prints
the figures; it writes nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

from ugvlearn import sac, sac_loop, sac_presets, train
from ugvlearn.env import ParamControlEnv
from ugvlearn.fast.agent import accelerate
from ugvlearn.pendulum import Pendulum


def blas_threads(n: int | None):
    """Limit BLAS threads (threadpoolctl, if installed); None leaves them alone."""
    if n is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(n, user_api="blas")


def fill_rover_like(agent: sac.SACAgent, steps: int, rng: np.random.Generator) -> None:
    """A random {0,1} map channel and {-1,0,1} path channels, episodes of 50 steps."""
    shape = agent.obs_shape
    obs = rng.integers(0, 2, size=shape).astype(np.float32)
    for t in range(steps):
        nxt = np.stack([rng.random(shape[1:]) < 0.1] +
                       [rng.integers(-1, 2, size=shape[1:])] * (shape[0] - 1)).astype(np.float32)
        end = (t + 1) % 50 == 0
        agent.buffer.add(obs, agent.random_action(), -0.1, nxt, False, end)
        obs = nxt


def bench_update(name: str, cfg: sac.SACConfig, repeats: int, obs_shape=(2, 84, 84)) -> float:
    agent = accelerate(sac.SACAgent(obs_shape, [1.0, 6.0], [4.5, 10.0], cfg))  # as trained
    fill_rover_like(agent, 200, np.random.default_rng(0))
    agent.update()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        agent.update()
        times.append(time.perf_counter() - t0)
    ms = 1000 * float(np.median(times))
    print(f"update() {name:7s}: batch {cfg.batch_size} x ({cfg.seq_len} + {cfg.burn_in} burn-in)"
          f" steps, {agent.actor.num_params():,} actor params: median {ms:.0f} ms "
          f"over {repeats} (min {1000 * min(times):.0f} ms)", flush=True)
    return ms


def bench_pendulum(recurrent: bool, steps: int, seed: int, every: int) -> list:
    env = Pendulum(observe_velocity=not recurrent)
    cfg = sac_presets.pendulum_config(recurrent, seed=seed)
    agent = accelerate(sac.SACAgent(env.observation_space.shape, env.action_space.low,
                                    env.action_space.high, cfg))
    label = "GRU, no velocity" if recurrent else "MLP"
    t0 = time.perf_counter()
    rows, next_report = [], every

    def report(step, log):
        nonlocal next_report
        if step >= next_report:
            next_report += every
            m = float(np.mean(log.episode_returns[-10:]))
            rows.append((step, m))
            print(f"  {label}: step {step:6d}  mean return of last 10 episodes {m:8.1f}  "
                  f"alpha {agent.alpha:.3f}  {time.perf_counter() - t0:6.0f} s", flush=True)

    log = sac_loop.learn(agent, env, steps, callback=report)
    final = float(np.mean(log.episode_returns[-10:]))
    ev = float(np.mean(sac_loop.episode_returns(agent, env, 10, seed=1000)))
    print(f"Pendulum {label} seed {seed}: last-10 training return {final:.1f} at {steps} steps, "
          f"deterministic eval (10 episodes) {ev:.1f}, {time.perf_counter() - t0:.0f} s",
          flush=True)
    return rows


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=["update", "mlp", "gru"], action="append")
    p.add_argument("--steps", type=int, default=None, help="Pendulum steps (20k MLP, 30k GRU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=5, help="timed update() calls per preset")
    p.add_argument("--threads", type=int, default=1,
                   help="BLAS threads (0: leave the library default)")
    args = p.parse_args(argv)
    parts = args.only or ["update", "mlp", "gru"]
    with blas_threads(args.threads or None):
        if "update" in parts:
            bench_update("paper", sac_presets.paper_config(), args.repeats)
            laptop = train.make_config("laptop")
            shape = ParamControlEnv(laptop.env).observation_space.shape  # (3, 42, 42)
            bench_update("laptop", laptop.sac, args.repeats, shape)
        if "mlp" in parts:
            bench_pendulum(False, args.steps or 20_000, args.seed, 2000)
        if "gru" in parts:
            bench_pendulum(True, args.steps or 30_000, args.seed, 2000)


if __name__ == "__main__":
    main()
