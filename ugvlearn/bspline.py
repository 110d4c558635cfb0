"""Uniform cubic B-splines in the plane: evaluation, derivatives, fitting, feasibility, retiming.

A uniform cubic B-spline has control points ``Q_0 .. Q_{N-1}`` (an ``(N, 2)`` array) and one
knot span ``ts`` (seconds). Following EGO-Planner, the knots are ``u_i = (i - 3) * ts`` for
``i = 0 .. N + 3`` and the usable time is ``[0, (N - 3) * ts]``: the curve has ``N - 3``
segments and segment ``j`` (time ``[j*ts, (j+1)*ts)``) depends only on ``Q_j .. Q_{j+3}``.

Matrix form of one segment, with ``s = t / ts - j`` in ``[0, 1)``::

    p(t) = [1, s, s^2, s^3] @ M @ [Q_j, Q_{j+1}, Q_{j+2}, Q_{j+3}]^T,

    M = 1/6 * [[ 1,  4,  1, 0],
               [-3,  0,  3, 0],
               [ 3, -6,  3, 0],
               [-1,  3, -3, 1]]

Derivatives with respect to time divide each ``d/ds`` by ``ts``. The derivative curves are
themselves B-splines of lower degree whose control points are (EGO-Planner's notation)

    V_i = (Q_{i+1} - Q_i) / ts                       (N-1, 2), quadratic velocity curve
    A_i = (Q_{i+2} - 2 Q_{i+1} + Q_i) / ts^2         (N-2, 2), linear acceleration curve
    J_i = (Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i) / ts^3   (N-3, 2), piecewise-constant jerk

By the convex-hull property, ``|v(t)| <= max_i |V_i|`` and ``|a(t)| <= max_i |A_i|`` (the second
is an equality: the acceleration is piecewise linear between the ``A_i``). This is why the
feasibility check and the planner's feasibility cost act on these control points.

Read :func:`basis` and :class:`UniformBSpline` first, then :func:`fit_bspline` (EGO's fit),
then the feasibility check (:func:`free_peaks` and :func:`within_limits` on the control
points the planner may move) and :func:`reallocate_time`; :func:`polygon_points` and
:func:`curve_points` sample a spline densely for the planner's collision checks.
"""

from __future__ import annotations

import functools

import numpy as np

#: (4, 4) the uniform cubic B-spline basis matrix ``M`` (see the module docstring).
BASIS_MATRIX = np.array([[1.0, 4.0, 1.0, 0.0],
                         [-3.0, 0.0, 3.0, 0.0],
                         [3.0, -6.0, 3.0, 0.0],
                         [-1.0, 3.0, -3.0, 1.0]]) / 6.0


def basis(s, derivative: int = 0) -> np.ndarray:
    """Weights of the four control points of a segment at local parameter(s) ``s``.

    Args:
        s: (M,) local parameters in [0, 1].
        derivative: 0..3, the order of the derivative with respect to ``s``.
    Returns:
        (M, 4) weights ``w`` so that ``d^k p / ds^k = w @ [Q_j..Q_{j+3}]``.
    """
    s = np.atleast_1d(np.asarray(s, dtype=float))
    powers = np.zeros((len(s), 4))               # d^k/ds^k of [1, s, s^2, s^3]
    if derivative == 0:
        powers[:, 0], powers[:, 1], powers[:, 2], powers[:, 3] = 1.0, s, s * s, s * s * s
    elif derivative == 1:
        powers[:, 1], powers[:, 2], powers[:, 3] = 1.0, 2.0 * s, 3.0 * s * s
    elif derivative == 2:
        powers[:, 2], powers[:, 3] = 2.0, 6.0 * s
    elif derivative == 3:
        powers[:, 3] = 6.0
    else:
        raise ValueError(f"derivative must be 0..3; got {derivative}")
    return powers @ BASIS_MATRIX


class UniformBSpline:
    """A uniform cubic B-spline trajectory ``p(t)`` in the plane.

    Args:
        control_points: (N, 2) control points ``Q``, N >= 4.
        ts: knot span in seconds (> 0).

    Evaluation methods accept a scalar ``t`` (returning (2,)) or an (M,) array (returning
    (M, 2)); times are clamped to ``[0, duration]``.
    """

    def __init__(self, control_points, ts: float):
        Q = np.array(control_points, dtype=float)
        if Q.ndim != 2 or Q.shape[1] != 2 or Q.shape[0] < 4:
            raise ValueError(f"control_points must be (N >= 4, 2); got shape {Q.shape}")
        if not (np.isfinite(ts) and ts > 0):
            raise ValueError(f"ts must be a positive finite number; got {ts}")
        if not np.all(np.isfinite(Q)):
            raise ValueError("control_points must be finite")
        self.control_points = Q
        self.ts = float(ts)

    def __repr__(self) -> str:
        return f"UniformBSpline(N={len(self.control_points)}, ts={self.ts:.4g}, " \
               f"duration={self.duration:.4g})"

    # ------------------------------------------------------------------ basics
    @property
    def n_segments(self) -> int:
        """Number of polynomial segments, N - 3."""
        return len(self.control_points) - 3

    @property
    def duration(self) -> float:
        """Usable time (N - 3) * ts in seconds."""
        return self.n_segments * self.ts

    @property
    def knots(self) -> np.ndarray:
        """(N + 4,) the full knot vector u_i = (i - 3) * ts."""
        return (np.arange(len(self.control_points) + 4) - 3.0) * self.ts

    def _evaluate(self, t, derivative: int) -> np.ndarray:
        scalar = np.ndim(t) == 0
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), 0.0, self.duration)
        u = t / self.ts
        j = np.minimum(u.astype(np.int64), self.n_segments - 1)   # t = duration -> last span
        w = basis(u - j, derivative)                              # (M, 4)
        if derivative:
            w /= self.ts ** derivative
        Q = self.control_points
        out = (w[:, 0:1] * Q[j] + w[:, 1:2] * Q[j + 1] + w[:, 2:3] * Q[j + 2]
               + w[:, 3:4] * Q[j + 3])
        return out[0] if scalar else out

    def position(self, t) -> np.ndarray:
        """p(t): (2,) or (M, 2) metres."""
        return self._evaluate(t, 0)

    def velocity(self, t) -> np.ndarray:
        """dp/dt: (2,) or (M, 2) m/s."""
        return self._evaluate(t, 1)

    def acceleration(self, t) -> np.ndarray:
        """d^2p/dt^2: (2,) or (M, 2) m/s^2."""
        return self._evaluate(t, 2)

    def jerk(self, t) -> np.ndarray:
        """d^3p/dt^3: (2,) or (M, 2) m/s^3 (constant on each segment)."""
        return self._evaluate(t, 3)

    # ------------------------------------------------------ derivative control points
    def velocity_control_points(self) -> np.ndarray:
        """(N-1, 2) V_i = (Q_{i+1} - Q_i) / ts."""
        return np.diff(self.control_points, axis=0) / self.ts

    def acceleration_control_points(self) -> np.ndarray:
        """(N-2, 2) A_i = (Q_{i+2} - 2 Q_{i+1} + Q_i) / ts^2."""
        return np.diff(self.control_points, n=2, axis=0) / self.ts ** 2

    def jerk_control_points(self) -> np.ndarray:
        """(N-3, 2) J_i = (Q_{i+3} - 3 Q_{i+2} + 3 Q_{i+1} - Q_i) / ts^3."""
        return np.diff(self.control_points, n=3, axis=0) / self.ts ** 3

    def knot_positions(self) -> np.ndarray:
        """(N-2, 2) the curve at its knots t_k = k*ts: (Q_k + 4 Q_{k+1} + Q_{k+2}) / 6."""
        Q = self.control_points
        return (Q[:-2] + 4.0 * Q[1:-1] + Q[2:]) / 6.0

    # ------------------------------------------------------------------ helpers
    def sample(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """n evenly spaced times over [0, duration] and the positions there: (n,), (n, 2)."""
        t = np.linspace(0.0, self.duration, n)
        return t, self.position(t)

    def lengthen(self, ratio: float) -> UniformBSpline:
        """The same path traversed ``ratio`` times slower: same Q, ts * ratio (exact)."""
        return UniformBSpline(self.control_points, self.ts * ratio)


# ---------------------------------------------------------------------------- fitting
def fit_matrix(K: int, ts: float) -> np.ndarray:
    """The (K + 4, K + 2) least-squares matrix of EGO-Planner's ``parameterizeToBspline``.

    Rows 0..K-1: position at knot k, (1/6)[1 4 1] on Q_k..Q_{k+2}. Then start and end velocity,
    (1/(2 ts))[-1 0 1], and start and end acceleration, (1/ts^2)[1 -2 1].
    """
    if K < 2:
        raise ValueError(f"need at least 2 points to fit; got {K}")
    A = np.zeros((K + 4, K + 2))
    rows = np.arange(K)
    for c, w in enumerate((1.0, 4.0, 1.0)):
        A[rows, rows + c] = w / 6.0
    vel = np.array([-1.0, 0.0, 1.0]) / (2.0 * ts)
    acc = np.array([1.0, -2.0, 1.0]) / ts ** 2
    A[K, 0:3], A[K + 1, K - 1:K + 2] = vel, vel
    A[K + 2, 0:3], A[K + 3, K - 1:K + 2] = acc, acc
    return A


def fit_bspline(points, ts: float, v0=(0.0, 0.0), a0=(0.0, 0.0), v1=(0.0, 0.0),
                a1=(0.0, 0.0)) -> UniformBSpline:
    """Fit a uniform B-spline through K points at spacing ts with boundary derivatives.

    Least squares over EGO's (K + 4) x (K + 2) system (:func:`fit_matrix`): the curve at knot
    k should pass through ``points[k]``, and its velocity / acceleration at t = 0 and at the
    end should be ``v0, a0`` and ``v1, a1``.

    Args:
        points: (K, 2) positions at times 0, ts, ..., (K-1) ts; K >= 2.
        ts: knot span in seconds.
        v0, a0, v1, a1: (2,) boundary velocity and acceleration.
    Returns:
        a spline with K + 2 control points and duration (K - 1) * ts.
    """
    P = np.asarray(points, dtype=float)
    if P.ndim != 2 or P.shape[1] != 2:
        raise ValueError(f"points must be (K, 2); got shape {P.shape}")
    K = len(P)
    b = np.vstack([P, np.asarray(v0, float), np.asarray(v1, float),
                   np.asarray(a0, float), np.asarray(a1, float)])
    A = fit_matrix(K, ts)
    Q = np.linalg.solve(A.T @ A, A.T @ b)        # least squares by the normal equations
    return UniformBSpline(Q, ts)


def boundary_control_points(p, v, a, ts: float) -> np.ndarray:
    """The three control points that give a cubic B-spline position p, velocity v and
    acceleration a at a knot (exactly; the inverse of the fit's three boundary rows).

    Solving (Q0 + 4 Q1 + Q2)/6 = p, (Q2 - Q0)/(2 ts) = v, (Q0 - 2 Q1 + Q2)/ts^2 = a gives
    Q0 = p - v ts + a ts^2/3, Q1 = p - a ts^2/6, Q2 = p + v ts + a ts^2/3.

    Args:
        p, v, a: (2,) position, velocity, acceleration.
    Returns:
        (3, 2) control points [Q0, Q1, Q2] (for the end of a spline: the last three).
    """
    p, v, a = (np.asarray(x, dtype=float) for x in (p, v, a))
    h2 = ts * ts
    return np.stack([p - v * ts + a * h2 / 3.0, p - a * h2 / 6.0, p + v * ts + a * h2 / 3.0])


# ------------------------------------------------------------------------ feasibility
def peak_speed_acceleration(spline: UniformBSpline) -> tuple[float, float]:
    """(max_i |V_i|, max_i |A_i|): upper bounds on speed and acceleration norm (convex hull)."""
    v = np.linalg.norm(spline.velocity_control_points(), axis=1).max()
    a = np.linalg.norm(spline.acceleration_control_points(), axis=1).max()
    return float(v), float(a)


def sampled_peak_speed_acceleration(spline: UniformBSpline, n: int = 400) -> tuple[float, float]:
    """(max |v(t)|, max |a(t)|) over n evenly spaced times (what a rover would actually see)."""
    t = np.linspace(0.0, spline.duration, n)
    v = np.linalg.norm(spline.velocity(t), axis=1).max()
    a = np.linalg.norm(spline.acceleration(t), axis=1).max()
    return float(v), float(a)


def feasibility_ratio(spline: UniformBSpline, v_max: float, a_max: float) -> float:
    """ratio = max(v_peak / v_max, sqrt(a_peak / a_max)) from the derivative control points.

    Uses the Euclidean norm of velocity and acceleration (the rover's speed), not EGO-Planner's
    per-axis box, which would allow sqrt(2) * v_max along a diagonal. ``ratio <= 1`` means
    feasible; stretching time by ``ratio`` scales V by 1/ratio and A by 1/ratio^2.
    """
    v_peak, a_peak = peak_speed_acceleration(spline)
    return max(v_peak / v_max, np.sqrt(a_peak / a_max))


def is_feasible(spline: UniformBSpline, v_max: float, a_max: float, tol: float = 0.0) -> bool:
    """True when peak speed <= (1 + tol) v_max and peak acceleration <= (1 + tol) a_max."""
    v_peak, a_peak = peak_speed_acceleration(spline)
    return v_peak <= (1.0 + tol) * v_max and a_peak <= (1.0 + tol) * a_max


def free_peaks(Q: np.ndarray, ts: float, free: tuple[int, int] | None = None
               ) -> tuple[float, float]:
    """(peak |V_i|, peak |A_i|) of Q (N, 2) over V_i, i in [lo-1, hi-1], and A_i, i in
    [lo-2, hi-1], for free = [lo, hi) (default [3, N-3]): the others are fixed by the boundary
    states (a rover already faster than a new v_max cannot be slower at t = 0)."""
    lo, hi = free if free is not None else (3, len(Q) - 3)
    V = np.diff(Q, axis=0)[max(lo - 1, 0):hi] / ts
    A = np.diff(Q, n=2, axis=0)[max(lo - 2, 0):hi] / ts ** 2
    v = float(np.sqrt(np.einsum("md,md->m", V, V).max())) if len(V) else 0.0
    a = float(np.sqrt(np.einsum("md,md->m", A, A).max())) if len(A) else 0.0
    return v, a


def within_limits(Q, ts, v_max, a_max, tol, free=None) -> bool:
    """free_peaks within (1 + tol) of v_max and a_max."""
    v, a = free_peaks(Q, ts, free)
    return v <= (1.0 + tol) * v_max and a <= (1.0 + tol) * a_max


def reallocate_time(spline: UniformBSpline, ratio: float, v0=None, a0=None, v1=None,
                    a1=None) -> UniformBSpline:
    """Time reallocation (EGO-Planner's ``reparamBspline``): slow down by ``ratio`` and refit.

    The new knot span is ``ts' = ratio * ts`` with the same number of segments. Sampling the
    time-stretched curve at the new knots gives the old knot positions, which are refitted by
    :func:`fit_bspline` with the boundary derivatives: by default those of the stretched curve
    (v / ratio, a / ratio^2); pass ``v0, a0`` to keep a physical start state fixed instead.

    Args:
        spline: the trajectory to slow down.
        ratio: time-stretch factor (values below 1 are raised to 1).
    Returns:
        a spline with the same number of control points and duration ``ratio`` times longer.
    """
    ratio = max(float(ratio), 1.0)
    stretched = spline.lengthen(ratio)
    T = stretched.duration
    v0 = stretched.velocity(0.0) if v0 is None else v0
    a0 = stretched.acceleration(0.0) if a0 is None else a0
    v1 = stretched.velocity(T) if v1 is None else v1
    a1 = stretched.acceleration(T) if a1 is None else a1
    return fit_bspline(spline.knot_positions(), stretched.ts, v0, a0, v1, a1)


# --------------------------------------------------------------- dense sampling
def polygon_points(Q: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) points along the control polygon Q (N, 2): each segment cut into the same number
    k = ceil(max segment length / step) of pieces, then Q_{N-1}; M = (N-1) k + 1."""
    d = Q[1:] - Q[:-1]
    k = max(int(np.ceil(np.sqrt(np.einsum("nd,nd->n", d, d).max()) / step)), 1)
    pts = Q[:-1, None, :] + (np.arange(k) / k)[None, :, None] * d[:, None, :]
    return np.concatenate([pts.reshape(-1, 2), Q[-1:]])


@functools.lru_cache(maxsize=64)
def _span_basis(k: int) -> np.ndarray:
    """(k, 4) basis weights at s = 0, 1/k, ..., (k-1)/k, shared by every span (read-only)."""
    W = basis(np.arange(k) / k)
    W.setflags(write=False)
    return W


def curve_points(Q: np.ndarray, step: float) -> np.ndarray:
    """(M, 2) points along the curve of control points Q (N, 2), at most ``step`` metres apart.

    Every span is sampled at the same k local parameters (plus the curve's end point), with
    k = ceil(max_i |Q_{i+1} - Q_i| / step): a span is no longer than the longest polygon segment
    (its velocity lies in the hull of the V_i), so consecutive points are <= step apart;
    M = (N-3) k + 1.
    """
    seg = np.sqrt(np.einsum("nd,nd->n", np.diff(Q, axis=0), np.diff(Q, axis=0)).max())
    k = max(int(np.ceil(seg / step)), 1)
    windows = np.lib.stride_tricks.sliding_window_view(Q, 4, axis=0)      # (N-3, 2, 4)
    pts = np.einsum("kc,jdc->jkd", _span_basis(k), windows).reshape(-1, 2)
    end = (Q[-3] + 4.0 * Q[-2] + Q[-1]) / 6.0
    return np.concatenate([pts, end[None]])
