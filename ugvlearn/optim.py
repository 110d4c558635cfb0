"""The optimiser: Adam, updating a network's ``params`` in place from its ``grads``.

Read :meth:`Adam.step`: the two moment estimates, their bias corrections and the update; then
:func:`polyak_update`, the target networks' slow average (Algorithm 1 step 19). NumPy only;
the ``params`` and ``grads`` dicts are those of any ``nn.Module`` (same keys).
"""

from __future__ import annotations

import numpy as np


class Adam:
    """Adam (Kingma & Ba 2015), torch's ``optim.Adam`` without weight decay, updating
    ``params`` in place; per parameter p with gradient g at step t:

        m <- b1 m + (1 - b1) g;    v <- b2 v + (1 - b2) g^2
        p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)

    ``max_grad_norm``: if set, the grads are first scaled so that their global L2 norm (over
    this optimiser's parameters) is at most this; ``step`` returns the norm before."""

    def __init__(self, params: dict, grads: dict, lr: float = 1e-3, betas=(0.9, 0.999),
                 eps: float = 1e-8, max_grad_norm: float | None = None):
        if set(params) != set(grads):
            raise ValueError("Adam: params and grads must have the same keys")
        if not lr > 0:
            raise ValueError(f"Adam: lr must be positive, received {lr}")
        self.params, self.grads = params, grads
        self.lr, self.betas, self.eps, self.max_grad_norm = lr, betas, eps, max_grad_norm
        self.t = 0
        self.m = {k: np.zeros_like(p) for k, p in params.items()}  # first moments
        self.v = {k: np.zeros_like(p) for k, p in params.items()}  # second moments

    def step(self) -> float:
        """Apply one update from the current grads; returns the global grad norm (unclipped)."""
        norm = float(np.sqrt(sum(float(np.vdot(g, g)) for g in self.grads.values())))
        scale = 1.0
        if self.max_grad_norm is not None and norm > self.max_grad_norm:
            scale = self.max_grad_norm / (norm + 1e-6)
        self.t += 1
        b1, b2 = self.betas
        step_size, root_c2 = self.lr / (1 - b1 ** self.t), np.sqrt(1 - b2 ** self.t)
        for k, p in self.params.items():
            g = self.grads[k] if scale == 1.0 else self.grads[k] * scale
            m, v = self.m[k], self.v[k]
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            p -= (step_size * m / (np.sqrt(v) / root_c2 + self.eps)).astype(p.dtype)
        return norm

    def state_dict(self) -> dict:
        """Flat dict of arrays: ``t``, ``m.<key>``, ``v.<key>`` (savable with
        ``atomic.save_npz``)."""
        return {"t": np.array(self.t), **{f"m.{k}": v.copy() for k, v in self.m.items()},
                **{f"v.{k}": v.copy() for k, v in self.v.items()}}

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict`; a key or shape mismatch is a ``ValueError``."""
        mine = self.state_dict()
        if set(state) != set(mine):
            raise ValueError(f"Adam state mismatch: missing {sorted(set(mine) - set(state))}, "
                             f"unexpected {sorted(set(state) - set(mine))}")
        for key, buf in mine.items():
            if np.shape(state[key]) != buf.shape:
                raise ValueError(f"Adam state: '{key}' has shape {np.shape(state[key])}, "
                                 f"expected {buf.shape}")
        self.t = int(state["t"])
        for k in self.m:
            self.m[k][...], self.v[k][...] = state[f"m.{k}"], state[f"v.{k}"]


def polyak_update(target: dict, online: dict, tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, in place (Algorithm 1 step 19)."""
    if set(target) != set(online):
        raise ValueError("polyak_update: target and online params have different keys")
    for k, t in target.items():
        t *= 1.0 - tau
        t += tau * online[k]
