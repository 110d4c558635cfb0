"""ugvlearn.bspline: evaluation against SciPy, derivative control points, fitting, retiming."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BSpline

from ugvlearn.bspline import (
    BASIS_MATRIX,
    UniformBSpline,
    basis,
    curve_points,
    feasibility_ratio,
    fit_bspline,
    is_feasible,
    peak_speed_acceleration,
    reallocate_time,
    sampled_peak_speed_acceleration,
)


def random_spline(rng, n=9, ts=0.3):
    return UniformBSpline(rng.normal(scale=2.0, size=(n, 2)), ts)


def scipy_twin(spline):
    return BSpline(spline.knots, spline.control_points, 3, extrapolate=False)


@pytest.mark.parametrize("seed", range(5))
def test_matches_scipy_positions_and_derivatives(seed):
    rng = np.random.default_rng(seed)
    spline = random_spline(rng, n=int(rng.integers(4, 15)), ts=float(rng.uniform(0.05, 1.0)))
    ref = scipy_twin(spline)
    t = np.concatenate([rng.uniform(0, spline.duration, 200), [0.0, spline.duration],
                        np.arange(spline.n_segments) * spline.ts])
    t_in = np.minimum(t, spline.duration * (1 - 1e-12))  # scipy is open at the right end
    t_mid = rng.uniform(0, spline.duration, 200)  # jerk jumps at knots: compare inside segments
    for k, f in enumerate([spline.position, spline.velocity, spline.acceleration, spline.jerk]):
        tk = t_mid if k == 3 else t_in
        ours = f(tk)
        theirs = ref(tk, nu=k)
        scale = max(1.0, np.abs(theirs).max())
        np.testing.assert_allclose(ours, theirs, atol=1e-10 * scale, rtol=0)


def test_scalar_and_vector_shapes():
    spline = random_spline(np.random.default_rng(0))
    assert spline.position(0.3).shape == (2,)
    assert spline.velocity(np.array([0.1, 0.2, 0.3])).shape == (3, 2)
    np.testing.assert_allclose(spline.position(0.3), spline.position(np.array([0.3]))[0])
    assert spline.duration == pytest.approx(6 * 0.3)


def test_basis_partition_of_unity_and_derivatives():
    s = np.linspace(0, 1, 11)
    np.testing.assert_allclose(basis(s).sum(axis=1), 1.0)
    for k in (1, 2, 3):
        np.testing.assert_allclose(basis(s, k).sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(BASIS_MATRIX[0], [1 / 6, 4 / 6, 1 / 6, 0])


def test_derivative_control_points_are_the_derivative_curves_at_knots():
    rng = np.random.default_rng(1)
    spline = random_spline(rng, n=10, ts=0.4)
    knots = np.arange(spline.n_segments + 1) * spline.ts
    V, A = spline.velocity_control_points(), spline.acceleration_control_points()
    # velocity at knot k is the midpoint of V_k and V_{k+1}; acceleration at knot k equals A_k.
    np.testing.assert_allclose(spline.velocity(knots), (V[:-1] + V[1:]) / 2, atol=1e-12)
    np.testing.assert_allclose(spline.acceleration(knots), A, atol=1e-12)
    J = spline.jerk_control_points()
    mids = (np.arange(spline.n_segments) + 0.5) * spline.ts
    np.testing.assert_allclose(spline.jerk(mids), J, atol=1e-9)
    np.testing.assert_allclose(spline.position(knots), spline.knot_positions(), atol=1e-12)


def test_convex_hull_bounds_hold():
    rng = np.random.default_rng(2)
    for _ in range(10):
        spline = random_spline(rng, n=12, ts=0.2)
        v_cp, a_cp = peak_speed_acceleration(spline)
        v_s, a_s = sampled_peak_speed_acceleration(spline, 2000)
        assert v_s <= v_cp + 1e-9
        assert a_s <= a_cp + 1e-9
        knots = np.arange(spline.n_segments + 1) * spline.ts  # piecewise linear: peak at a knot
        a_knots = np.linalg.norm(spline.acceleration(knots), axis=1).max()
        assert a_knots == pytest.approx(a_cp, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(3, 25), st.floats(0.05, 1.0))
def test_fit_reproduces_boundary_conditions(seed, K, ts):
    rng = np.random.default_rng(seed)
    t = np.arange(K) * ts
    # points from a smooth path; the boundary derivatives are those of the same path, so the
    # over-determined system is consistent up to the spline's approximation error.
    v0, a0, v1, a1 = rng.normal(size=(4, 2))
    pts = np.cumsum(rng.normal(scale=0.3, size=(K, 2)), axis=0)
    spline = fit_bspline(pts, ts, v0, a0, v1, a1)
    assert len(spline.control_points) == K + 2
    assert spline.duration == pytest.approx((K - 1) * ts)
    # Cubic polynomial data is represented exactly by a cubic spline: the fit is exact.
    c = rng.normal(size=(4, 2))

    def poly(tt):
        return c[0] + c[1] * tt[:, None] + c[2] * tt[:, None] ** 2 + c[3] * tt[:, None] ** 3

    def dpoly(tt):
        return c[1] + 2 * c[2] * tt[:, None] + 3 * c[3] * tt[:, None] ** 2

    def ddpoly(tt):
        return 2 * c[2] + 6 * c[3] * tt[:, None]

    T = np.array([0.0, (K - 1) * ts])
    exact = fit_bspline(poly(t), ts, dpoly(T)[0], ddpoly(T)[0], dpoly(T)[1], ddpoly(T)[1])
    tol = 1e-7 * max(1.0, np.abs(c).max() * max(1.0, T[1]) ** 3)
    np.testing.assert_allclose(exact.position(t[:-1]), poly(t[:-1]), atol=tol)
    np.testing.assert_allclose(exact.velocity(T), dpoly(T), atol=tol / ts)
    np.testing.assert_allclose(exact.acceleration(T), ddpoly(T), atol=tol / ts ** 2)


def test_fit_hits_boundary_velocity_on_a_straight_line():
    ts = 0.2
    pts = np.stack([np.linspace(0, 4, 21), np.zeros(21)], axis=1)  # 1 m/s spacing 0.2 m
    spline = fit_bspline(pts, ts, v0=(1.0, 0.0), v1=(1.0, 0.0))
    np.testing.assert_allclose(spline.velocity(0.0), [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(spline.velocity(spline.duration), [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(spline.acceleration(np.linspace(0, 4, 9)), 0.0, atol=1e-8)


@pytest.mark.parametrize("seed", range(5))
def test_reallocation_restores_feasibility(seed):
    rng = np.random.default_rng(seed)
    # a fast wiggly path from rest to rest
    K = 15
    pts = np.cumsum(rng.normal(scale=0.8, size=(K, 2)), axis=0)
    spline = fit_bspline(pts, 0.1)
    v_max, a_max = 2.0, 6.0
    ratio = feasibility_ratio(spline, v_max, a_max)
    assert ratio > 1.5  # the test is meaningful: the spline violates the limits
    new = reallocate_time(spline, ratio)
    assert new.duration == pytest.approx(spline.duration * ratio)
    for _ in range(3):  # the refit can overshoot slightly; iterate as the planner does
        r = feasibility_ratio(new, v_max, a_max)
        if r <= 1.0:
            break
        new = reallocate_time(new, r)
    v, a = sampled_peak_speed_acceleration(new, 2000)
    assert v <= 1.05 * v_max and a <= 1.05 * a_max
    assert is_feasible(new, v_max, a_max, tol=0.05)
    # the geometry is kept: the new curve passes near the old knot positions
    err = np.linalg.norm(new.knot_positions() - spline.knot_positions(), axis=1).max()
    assert err < 0.2 * np.linalg.norm(np.diff(pts, axis=0), axis=1).mean()


def test_lengthen_scales_derivatives():
    spline = random_spline(np.random.default_rng(3))
    slow = spline.lengthen(2.0)
    t = np.linspace(0, spline.duration, 17)
    np.testing.assert_allclose(slow.position(2 * t), spline.position(t), atol=1e-12)
    np.testing.assert_allclose(slow.velocity(2 * t), spline.velocity(t) / 2, atol=1e-12)
    np.testing.assert_allclose(slow.acceleration(2 * t), spline.acceleration(t) / 4, atol=1e-12)


def test_invalid_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="N >= 4"):
        UniformBSpline(np.zeros((3, 2)), 0.1)
    with pytest.raises(ValueError, match="ts"):
        UniformBSpline(np.zeros((5, 2)), 0.0)
    with pytest.raises(ValueError, match="at least 2"):
        fit_bspline(np.zeros((1, 2)), 0.1)


def test_curve_points_are_dense_and_on_the_curve():
    rng = np.random.default_rng(3)
    Q = np.cumsum(rng.normal(scale=0.4, size=(15, 2)), axis=0)
    pts = curve_points(Q, 0.04)
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 0.04
    spline = UniformBSpline(Q, 1.0)
    t, dense = spline.sample(20000)
    dist = np.linalg.norm(pts[:, None, :] - dense[None, ::10, :], axis=2).min(axis=1)
    assert dist.max() < 0.01
    np.testing.assert_allclose(pts[[0, -1]], spline.position([0.0, spline.duration]), atol=1e-12)
