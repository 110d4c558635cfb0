"""The networks built from ``ugvlearn.nn``'s layers: ``RecurrentNet`` and its builders.

Read ``nn`` first (the layers), then :class:`RecurrentNet` (``forward`` then ``backward``):
encoder -> pre -> GRU -> head over (T, B) sequences, the shape of the paper's actor (Table 3).
Then the builders: :func:`conv_gru_net` (the paper's family, every size a parameter),
:func:`mlp_net` (the same without convolutions) and :func:`paper_actor` (Table 3's sizes).

The builders return the fast twin by default: :func:`from_plain` rebuilds a plain net from
``ugvlearn.nn_fast``'s layers, sharing its parameter arrays, as a :class:`FastRecurrentNet`
(which can also share its first convolution's patches between nets). ``fast=False`` keeps
``nn``'s plain layers, what the tutorials step through. tests/test_nn.py checks both equal.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ugvlearn import nn, nn_fast
from ugvlearn.nn import GRU, Conv2d, Flatten, Linear, ReLU, Sequential, Tanh


class RecurrentNetCache(NamedTuple):
    T: int
    B: int
    enc: list  # encoder caches
    pre: list  # pre-GRU caches
    gru: nn.GRUCache | None
    head: list  # head caches


class RecurrentNet(nn.Module):
    """encoder -> pre -> GRU -> head over (T, B) sequences: the shape of the paper's actor
    (Table 3). The ``encoder`` (convolutions) reads every observation, fully connected ``pre``
    layers follow, the GRU carries memory through time, fully connected ``head`` layers end.
    ``gru=None`` is a feed-forward net (T is one more batch axis). Each part is a
    ``Sequential`` (possibly empty); params are ``"encoder.<...>"``, ``"pre.<...>"``,
    ``"gru.<...>"``, ``"head.<...>"``."""

    def __init__(self, encoder: Sequential, pre: Sequential, gru: GRU | None, head: Sequential):
        self.encoder, self.pre, self.gru, self.head = encoder, pre, gru, head
        parts = {"encoder": encoder, "pre": pre, "gru": gru, "head": head}
        self.params = {f"{name}.{k}": v for name, m in parts.items() if m is not None
                       for k, v in m.params.items()}
        self.grads = {f"{name}.{k}": v for name, m in parts.items() if m is not None
                      for k, v in m.grads.items()}

    @property
    def hidden_size(self) -> int:
        return 0 if self.gru is None else self.gru.hidden_size

    def initial_state(self, batch: int) -> np.ndarray | None:
        """Zero hidden state (B, H), or None for a feed-forward net."""
        return None if self.gru is None else self.gru.initial_state(batch)

    def input_patches(self, obs) -> None:
        """None: a plain net shares nothing (:class:`FastRecurrentNet` returns its first
        convolution's patches of obs, for other nets' ``forward(..., patches=...)``)."""
        return None

    def encoder_input(self, x, patches):
        """What the encoder reads: the images x (T*B, *obs_shape); ``patches`` must be None."""
        if patches is not None:
            raise ValueError("a plain RecurrentNet takes no patches (see FastRecurrentNet)")
        return x

    def forward(self, obs, h0=None, starts=None, patches=None):
        """obs (T, B, *obs_shape), h0 (B, H) or None (zeros), starts (T, B) bool or None,
        patches: see :meth:`encoder_input`. Returns out (T, B, D), h_last (B, H) (None without
        a GRU), cache: RecurrentNetCache."""
        if obs.ndim < 3:
            raise ValueError(f"RecurrentNet obs: expected (T, B, *obs_shape), received "
                             f"shape {obs.shape}")
        T, B = obs.shape[:2]
        x = self.encoder_input(obs.reshape(T * B, *obs.shape[2:]), patches)
        f, c_enc = self.encoder.forward(x)
        p, c_pre = self.pre.forward(f)
        c_gru, h_last = None, None
        if self.gru is not None:
            hs, c_gru = self.gru.forward(p.reshape(T, B, -1), h0, starts)
            h_last, p = hs[-1], hs.reshape(T * B, -1)
        out, c_head = self.head.forward(p)
        return out.reshape(T, B, -1), h_last, RecurrentNetCache(T, B, c_enc, c_pre, c_gru,
                                                                c_head)

    def backward(self, dout, cache: RecurrentNetCache) -> None:
        """Backpropagate dout (T, B, D) into every parameter's grads (not into obs)."""
        T, B = cache.T, cache.B
        d = self.head.backward(dout.reshape(T * B, -1), cache.head)
        if self.gru is not None:
            d = self.gru.backward(d.reshape(T, B, -1), cache.gru)[0].reshape(T * B, -1)
        d = self.pre.backward(d, cache.pre, input_grad=bool(self.encoder.params))
        if self.encoder.params:
            self.encoder.backward(d, cache.enc, input_grad=False)


# ============================================================================ builders


def conv_gru_net(obs_shape=(2, 84, 84), out_dim=2, *, rng: np.random.Generator,
                 channels=(32, 64, 64), kernels=(8, 4, 3), strides=(4, 2, 1), fc=(512, 256),
                 hidden=512, head=(256, 128), final_tanh=False, dtype=np.float32,
                 fast: bool = True) -> RecurrentNet:
    """The paper's network family (Table 3), every size a parameter: obs (T, B, C, H, W) ->
    [Conv + ReLU] x len(channels) -> Flatten -> [Linear + ReLU] x len(fc) -> GRU(hidden)
    (none if 0) -> [Linear + ReLU] x len(head) -> Linear(out_dim) [-> Tanh].

    ``fast``: the same net, same parameters, from :func:`from_plain` (the trainer's
    default); ``False``: ``nn``'s plain layers."""
    C, H, W = obs_shape
    conv, c_in = [], C
    for c_out, k, s in zip(channels, kernels, strides):
        conv += [Conv2d(c_in, c_out, k, s, rng=rng, dtype=dtype), ReLU()]
        c_in, H, W = c_out, nn.conv_output_size(H, k, s), nn.conv_output_size(W, k, s)
        if H < 1 or W < 1:
            raise ValueError(f"observation {obs_shape} is too small for the conv stack")
    return _mlp_gru(Sequential(*conv, Flatten()), c_in * H * W, fc, hidden, head, out_dim,
                    final_tanh, rng, dtype, fast)


def mlp_net(in_dim, out_dim, *, rng: np.random.Generator, fc=(256, 256), hidden=0, head=(),
            final_tanh=False, dtype=np.float32, fast: bool = True) -> RecurrentNet:
    """:func:`conv_gru_net` without the convolutions, on flat observations (T, B, in_dim)."""
    return _mlp_gru(Sequential(), in_dim, fc, hidden, head, out_dim, final_tanh, rng, dtype,
                    fast)


def _mlp_gru(encoder, n_in, fc, hidden, head, out_dim, final_tanh, rng, dtype, fast):
    pre = []
    for n in fc:
        pre += [Linear(n_in, n, rng=rng, dtype=dtype), ReLU()]
        n_in = n
    gru = None
    if hidden:
        gru, n_in = GRU(n_in, hidden, rng=rng, dtype=dtype), hidden
    post = []
    for n in head:
        post += [Linear(n_in, n, rng=rng, dtype=dtype), ReLU()]
        n_in = n
    post += [Linear(n_in, out_dim, rng=rng, dtype=dtype)] + ([Tanh()] if final_tanh else [])
    net = RecurrentNet(encoder, Sequential(*pre), gru, Sequential(*post))
    return from_plain(net) if fast else net


def paper_actor(out_dim: int = 2, *, rng: np.random.Generator, final_tanh: bool = True,
                dtype=np.float32, fast: bool = True) -> RecurrentNet:
    """The actor of Table 3: Conv(2->32, k8, s4), Conv(32->64, k4, s2), Conv(64->64, k3, s1)
    (each + ReLU), Flatten (64*7*7 = 3136), Linear 3136->512, 512->256 (+ReLU), GRU(256 ->
    512), Linear 512->256, 256->128 (+ReLU), 128->out_dim (+Tanh). A SAC actor has out_dim =
    2*dim(A) and no Tanh (the policy squashes)."""
    return conv_gru_net((2, 84, 84), out_dim, rng=rng, final_tanh=final_tanh, dtype=dtype,
                        fast=fast)


# ============================================================================ the fast twin


class FastRecurrentNet(RecurrentNet):
    """A :class:`RecurrentNet` of ``nn_fast``'s layers, whose first convolution can read
    patches shared between nets (the SAC agent's five nets start with the same convolution
    of the same observations)."""

    def input_patches(self, obs) -> nn_fast.Patches | None:
        """The first convolution's im2col of obs (T, B, *obs_shape): a ``nn_fast.Patches``
        with cols (T*B*Ho*Wo, kh*kw*C), to share with other nets that start with the same
        convolution (``forward(obs, patches=...)``); None when the encoder does not start
        with a fast convolution."""
        first = self.encoder.layers[0] if self.encoder.layers else None
        if not isinstance(first, nn_fast.Conv2d):
            return None
        return first.patches(obs.reshape(-1, *obs.shape[2:]))

    def encoder_input(self, x, patches):
        """The images x (T*B, *obs_shape), or ``patches`` (``input_patches`` of the same
        images, by this or another net) for the first convolution to read instead."""
        if patches is None:
            return x
        if patches.x_shape != x.shape:
            raise ValueError(f"RecurrentNet patches: made from images {patches.x_shape}, "
                             f"obs holds {x.shape}")
        return patches


def from_plain(net: RecurrentNet) -> FastRecurrentNet:
    """The same network, sharing ``net``'s parameter arrays, in ``nn_fast``'s layers:
    convolutions in NHWC (the first reads NCHW) and a ``ToNCHW`` before their ``Flatten``,
    ReLUs after a Linear or Conv2d in place. Same outputs and gradients (bit for bit where the
    arithmetic is the same: everything but the convolutions)."""
    return FastRecurrentNet(_fast_layers(net.encoder), _fast_layers(net.pre), net.gru,
                            _fast_layers(net.head))


def _fast_layers(seq: Sequential) -> Sequential:
    layers, nhwc = [], False
    for m in seq.layers:
        if type(m) is Conv2d:
            first = not any(isinstance(x, nn_fast.Conv2d) for x in layers)
            layers.append(nn_fast.Conv2d(m, "NCHW->NHWC" if first else "NHWC"))
            nhwc = True
        elif type(m) is ReLU and layers and isinstance(layers[-1], (nn_fast.Conv2d, Linear)):
            layers.append(nn_fast.ReLU())
        elif type(m) is Flatten and nhwc:
            layers += [nn_fast.ToNCHW(), m]
            nhwc = False
        elif nhwc and type(m) is not ReLU:
            raise ValueError(f"from_plain: no NHWC version of {m!r} after a convolution")
        else:
            layers.append(m)
    return Sequential(*layers)
