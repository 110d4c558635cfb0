"""L-BFGS: limited-memory BFGS with the two-loop recursion and a backtracking line search.

A small generic minimiser (Nocedal & Wright, "Numerical Optimization", 2nd ed., Ch. 7): the
planner uses it on EGO-Planner's cost, as EGO-Planner uses liblbfgs. Read :func:`lbfgs` first,
then :func:`two_loop_direction`, the product H g it needs at every step. The compact
representation of the same product, faster for many pairs, is
:func:`ugvlearn.planner_extras.compact_direction`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class LbfgsResult(NamedTuple):
    """x: (n,) the final point; f: its value; iterations / evaluations: counts; converged."""

    x: np.ndarray
    f: float
    iterations: int
    evaluations: int
    converged: bool


def two_loop_direction(g: np.ndarray, S: list, Y: list, H0: np.ndarray) -> np.ndarray:
    """r = H g by L-BFGS's two-loop recursion (Nocedal & Wright, Algorithm 7.4).

    With rho_k = 1 / (y_k . s_k), H is the BFGS update of H0 by the pairs oldest to newest:
        H <- (I - rho_k s_k y_k^T) H (I - rho_k y_k s_k^T) + rho_k s_k s_k^T,
    applied to g without forming a matrix: q = g; newest to oldest a_k = rho_k s_k . q,
    q -= a_k y_k; r = H0 q; oldest to newest r += (a_k - rho_k y_k . r) s_k.
    g: (n,); S, Y: lists of the m most recent (n,) s_k, y_k, oldest first; H0: (n, n).
    Returns (n,).
    """
    q = g.copy()
    alphas = []
    for s, y in zip(reversed(S), reversed(Y)):
        a = (s @ q) / (y @ s)
        alphas.append(a)
        q -= a * y
    r = H0 @ q
    for s, y, a in zip(S, Y, reversed(alphas)):
        r += (a - (y @ r) / (y @ s)) * s
    return r


def lbfgs(fun, x0: np.ndarray, memory: int = 16, max_iterations: int = 200,
          g_eps: float = 1e-2, c1: float = 1e-4, max_backtracks: int = 30,
          preconditioner: np.ndarray | None = None, past: int = 0, delta: float = 0.0,
          direction=two_loop_direction) -> LbfgsResult:
    """Minimise ``fun(x) -> (f, g (n,))`` from x0 (n,) by L-BFGS with a backtracking search.

    Direction d = -H g (``direction``, the two-loop recursion) over the last ``memory`` pairs
    s_k = x_{k+1} - x_k, y_k = g_{k+1} - g_k (pairs with s.y <= 0 are skipped), on
    H0 = gamma P with gamma = s.y / (y.P y) of the newest pair (N&W Eq. 7.20; P = I unless a
    ``preconditioner`` is given). Step: from 1, shrunk by quadratic interpolation (to 10-50 %)
    until f(x + a d) <= f(x) + c1 a g.d (Armijo). Stop, like EGO's liblbfgs, when
    ||g|| <= g_eps max(1, ||x||), or when f fell by less than delta |f| over ``past`` steps.
    (Our own: SciPy's per-iteration overhead was 10-100x this small cost on this machine.)
    """
    x = np.array(x0, dtype=float)
    n = len(x)
    P = np.eye(n) if preconditioner is None else preconditioner
    f, g = fun(x)
    evaluations = 1
    S, Y = [], []
    f_hist = [f]
    for it in range(max_iterations):
        g_norm = math.sqrt(g @ g)
        if g_norm <= g_eps * max(1.0, math.sqrt(x @ x)):
            return LbfgsResult(x, f, it, evaluations, True)
        if past and len(f_hist) > past and f_hist[-past - 1] - f <= delta * abs(f):
            return LbfgsResult(x, f, it, evaluations, True)
        if S:
            gamma = (S[-1] @ Y[-1]) / (Y[-1] @ P @ Y[-1])
        else:
            gamma = 1.0 if preconditioner is not None else 1.0 / max(g_norm, 1.0)
        d = -direction(g, S, Y, gamma * P)
        slope = g @ d
        if slope >= 0:                                        # not a descent direction: reset
            S, Y = [], []
            d = -g / max(g_norm, 1.0)
            slope = g @ d
        step = 1.0
        for _ in range(max_backtracks):
            x_new = x + step * d
            f_new, g_new = fun(x_new)
            evaluations += 1
            if f_new <= f + c1 * step * slope:
                break
            denom = 2.0 * (f_new - f - slope * step)          # minimiser of the quadratic
            trial = -slope * step * step / denom if denom > 0 else 0.5 * step
            step = min(max(trial, 0.1 * step), 0.5 * step)
        else:
            return LbfgsResult(x, f, it, evaluations, False)  # line search failed
        s, y = x_new - x, g_new - g
        if s @ y > 1e-12:
            S.append(s)
            Y.append(y)
            if len(S) > memory:
                del S[0], Y[0]
        x, f, g = x_new, f_new, g_new
        f_hist.append(f)
    return LbfgsResult(x, f, max_iterations, evaluations, False)
