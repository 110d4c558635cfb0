"""Finite-difference gradient checks, shared by the tests and the tutorials.

The check every hand-written backward pass must pass: perturb one input entry at a time, see
how a scalar loss moves, and compare with the analytic gradient entry by entry.

Read :func:`numeric_gradient` first, then :func:`relative_error`.
"""

from __future__ import annotations

import numpy as np


def numeric_gradient(f, x: np.ndarray, eps: float = 1e-4) -> np.ndarray:
    """d f() / d x by five-point centred differences, one entry of ``x`` at a time.

    Args:
        f: a function of no arguments returning a float; it must read ``x`` (which is
            perturbed in place and restored).
        x: float64 array of any shape.
    Returns:
        an array shaped like ``x``. Error O(eps^4) from truncation plus ~1e-16 |f| / eps from
        rounding; an entry that ``f`` does not depend on comes out exactly 0.
    """
    if x.dtype != np.float64:
        raise ValueError(f"gradient checks need float64; received {x.dtype}")
    g = np.zeros_like(x)
    it = np.nditer(x, flags=["multi_index"])
    for _ in it:
        i = it.multi_index
        old = x[i]
        f_at = []
        for h in (2 * eps, eps, -eps, -2 * eps):
            x[i] = old + h
            f_at.append(f())
        x[i] = old
        # differences first, so an entry f does not depend on gives exactly 0
        g[i] = (8 * (f_at[1] - f_at[2]) - (f_at[0] - f_at[3])) / (12 * eps)
    return g


def relative_error(a, b) -> float:
    """max over entries of |a - b| / max(1e-8, |a| + |b|)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f"shapes differ: {a.shape} vs {b.shape}")
    return float(np.max(np.abs(a - b) / np.maximum(1e-8, np.abs(a) + np.abs(b)), initial=0.0))
