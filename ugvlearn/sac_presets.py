"""Named SAC agent configurations: the paper's, a small conv agent for 42 x 42 windows, Pendulum.

Each returns a :class:`ugvlearn.sac.SACConfig`, with ``**overrides`` applied on top. The
training presets of ``ugvlearn.train`` (``laptop``, ``paper``, ``tiny``) start from these and
say in their own docstrings what they change.

Read :func:`paper_config` first (Table 4).
"""

from __future__ import annotations

import dataclasses

from ugvlearn.sac import SACConfig


def paper_config(**overrides) -> SACConfig:
    """Table 3 networks, Table 4 values.

    "Target entropy 0.2" (Table 4) is read as SPEC.md does: skrl's *initial* temperature,
    alpha0 = 0.2, with the usual target entropy -dim(A). The literal reading is
    ``paper_config(target_entropy=0.2)``. Not in the paper (our choices, skrl's defaults where
    it has one): gamma 0.99, batch 32 sequences of 8 steps + 4 burn-in, replay 30k steps
    (about the whole run of Fig. 5) as int8, 1000 random steps first.
    """
    cfg = SACConfig(conv=True, channels=(32, 64, 64), fc=(512, 256), gru_hidden=512,
                    head=(256, 128), actor_lr=1e-3, critic_lr=1e-4, alpha_lr=1e-3, tau=0.005,
                    alpha0=0.2, target_entropy=None, gamma=0.99, batch_size=32, seq_len=8,
                    burn_in=4, buffer_size=30_000, obs_dtype="int8", learning_starts=1000)
    return dataclasses.replace(cfg, **overrides)


SMALL_CONV_WINDOW = 42
"""Cells per side of the window ``small_conv_config``'s encoder is sized for: the paper's
8.4 m x 8.4 m window at 0.2 m per cell (the conv layers take any number of channels)."""


def small_conv_config(**overrides) -> SACConfig:
    """A small recurrent conv agent for ``(C, 42, 42)`` observations, with Table 4's rates.

    Conv(C->8, k6 s3) -> 13x13, Conv(8->16, k4 s2) -> 5x5, Conv(16->16, k3 s1) -> 3x3,
    fc 256, GRU 128, head 128; batch 16 sequences x (8 + 4 burn-in) steps; Table 4's learning
    rates (actor 1e-3, critics 1e-4), tau and the alpha0 = 0.2 reading of "target entropy
    0.2". The ``laptop`` training preset uses these networks with other rates and gamma
    (``train.laptop_preset``); the ``tiny`` one shrinks them further.
    """
    cfg = SACConfig(conv=True, channels=(8, 16, 16), kernels=(6, 4, 3), strides=(3, 2, 1),
                    fc=(256,), gru_hidden=128, head=(128,),
                    actor_lr=1e-3, critic_lr=1e-4, alpha_lr=1e-3, tau=0.005, alpha0=0.2,
                    gamma=0.99, batch_size=16, seq_len=8, burn_in=4, buffer_size=20_000,
                    obs_dtype="int8", learning_starts=500)
    return dataclasses.replace(cfg, **overrides)


def pendulum_config(recurrent: bool = False, **overrides) -> SACConfig:
    """Pendulum settings (rl-zoo-like rates, small nets so CI stays fast); ``recurrent``: the
    GRU agent for the velocity-less Pendulum (``benchmarks/bench_sac.py --only gru``)."""
    if recurrent:
        cfg = SACConfig(fc=(64,), gru_hidden=64, head=(64,), batch_size=32, seq_len=8,
                        burn_in=4, learning_starts=1000, gamma=0.98)
    else:
        cfg = SACConfig(fc=(64, 64), batch_size=128, learning_starts=1000, gamma=0.98)
    return dataclasses.replace(cfg, **overrides)
