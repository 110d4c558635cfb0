"""Checks on the arrays of a loss (``ugvlearn.sac``): equal shapes, and a mask of weights."""

from __future__ import annotations

import numpy as np


def loss_weights(x: np.ndarray, weight) -> np.ndarray:
    """The weights of a weighted mean over ``x``: ``weight`` (x's shape), or ones if None."""
    if weight is None:
        return np.ones_like(x)
    weight = np.asarray(weight, dtype=x.dtype)
    if weight.shape != x.shape:
        raise ValueError(f"weight shape {weight.shape} != value shape {x.shape}")
    return weight


def same_shape(**arrays) -> None:
    """Refuse (B, 1) vs (B,) style broadcasting, which silently gives a B x B loss."""
    shapes = {k: np.shape(v) for k, v in arrays.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"shapes must be equal, received {shapes}")
