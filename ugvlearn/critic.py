"""SAC's critic network: Q(o_<=t, a) = head([body(o)_t, a]), the action joining after the body.

Read :class:`Critic`: ``features`` runs the body (conv encoder, then fc + GRU for a recurrent
critic) once over a window of observations, and ``q`` scores any action from those features,
so that one body pass serves the replayed action, the policy's action and (target critic) the
next action. ``backward_q`` and ``backward_features`` are their backward passes.
Then :func:`build_actor_critics`, which builds the actor and two of them for ``sac.SACAgent``
(a body from ``nets``' builders, a head of ``nn``'s layers).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ugvlearn import nets, nn


class QHeadCache(NamedTuple):
    """What :meth:`Critic.backward_q` needs from :meth:`Critic.q`."""

    head: list  # the head's layer caches
    T: int
    B: int
    F: int  # feature width: the first F inputs of the head are features, the rest the action


class Critic(nn.Module):
    """Q(o_<=t, a) = head([body(o)_t, a]); body: encoder (+ fc + GRU for a recurrent critic).

    ``body`` is a ``SequenceNet`` with an empty head (its output is the GRU state, the
    encoder's features, or the raw flat observation); ``head`` is a ``Sequential`` ending in one
    output. Params are ``"body.<...>"`` and ``"head.<...>"``.
    """

    def __init__(self, body: nets.SequenceNet, head: nn.Sequential):
        self.body, self.head = body, head
        self.params = {**{f"body.{k}": v for k, v in body.params.items()},
                       **{f"head.{k}": v for k, v in head.params.items()}}
        self.grads = {**{f"body.{k}": v for k, v in body.grads.items()},
                      **{f"head.{k}": v for k, v in head.grads.items()}}

    def features(self, obs, starts=None, patches=None):
        """obs (T, B, *obs_shape) -> (features (T, B, F), cache); ``patches``: see
        ``nets.SequenceNet.forward``."""
        f, _, cache = self.body.forward(obs, None, starts, patches=patches)
        return f, cache

    def q(self, feats, a_norm):
        """features (T, B, F), action in [-1, 1] (T, B, A) -> (q (T, B), cache)."""
        T, B, F = feats.shape
        x = np.concatenate([feats, a_norm], axis=-1).reshape(T * B, -1)
        q, cache = self.head.forward(x)
        return q.reshape(T, B), QHeadCache(cache, T, B, F)

    def backward_q(self, dq, cache: QHeadCache, param_grads=True):
        """dq (T, B) -> (d features (T, B, F), d action (T, B, A))."""
        T, B, F = cache.T, cache.B, cache.F
        dx = self.head.backward(dq.reshape(T * B, 1), cache.head, param_grads)
        dx = dx.reshape(T, B, -1)
        return dx[..., :F], dx[..., F:]

    def backward_features(self, dfeats, cache) -> None:
        if self.body.params:
            self.body.backward(np.ascontiguousarray(dfeats), cache)


def build_actor_critics(obs_shape, action_dim: int, cfg, rng: np.random.Generator):
    """(actor, critic 1, critic 2) of a ``sac.SACConfig`` ``cfg``: the actor a ``SequenceNet``
    (-> 2A: mean and raw log-std), two :class:`Critic`s, from ``nn``'s plain layers
    (``ugvlearn.fast.agent.accelerate`` swaps in their fast twins)."""
    dtype = np.dtype(cfg.dtype)
    A = action_dim

    def trunk(out_dim, fc, hidden, head):
        if cfg.conv:
            return nets.conv_gru_net(tuple(obs_shape), out_dim, rng=rng, channels=cfg.channels,
                                     kernels=cfg.kernels, strides=cfg.strides,
                                     fc=fc, hidden=hidden, head=head, dtype=dtype)
        if len(obs_shape) != 1:
            raise ValueError(f"an MLP agent needs flat observations, received {obs_shape}; "
                             "set conv=True for images")
        return nets.mlp_net(obs_shape[0], out_dim, rng=rng, fc=fc, hidden=hidden, head=head,
                            dtype=dtype)

    actor = trunk(2 * A, cfg.fc, cfg.gru_hidden, cfg.head)
    critics = []
    for _ in range(2):
        if cfg.gru_hidden:  # recurrent: body = encoder + fc + GRU, head on [h, a]
            t = trunk(1, cfg.fc, cfg.gru_hidden, ())
            body = nets.SequenceNet(t.encoder, t.pre, t.gru, nn.Sequential())
            n_in, widths = cfg.gru_hidden, cfg.head
        else:  # feed-forward: body = encoder only, every fc layer on [features, a]
            t = trunk(1, (), 0, ())
            body = nets.SequenceNet(t.encoder, nn.Sequential(), None, nn.Sequential())
            n_in = t.head.layers[0].in_features
            widths = tuple(cfg.fc) + tuple(cfg.head)
        layers = []
        n_in += A
        for w in widths:
            layers += [nn.Linear(n_in, w, rng=rng, dtype=dtype), nn.ReLU()]
            n_in = w
        layers.append(nn.Linear(n_in, 1, rng=rng, dtype=dtype))
        critics.append(Critic(body, nn.Sequential(*layers)))
    return actor, critics[0], critics[1]
