"""Tests of ulscal.geometry.fit: least-squares and RANSAC fits of planes, lines, circles, spheres
and cylinders.

Accuracy tolerances are derived, not guessed. For each model the residual of a sample point is
linearised in a small local parameter vector θ (tilts, shifts, radius) at the true model, giving a
Jacobian ``J`` (N×k) over the noise-free sample points. With noise σ along the residual direction,
the least-squares estimate has covariance ``σ² (JᵀJ)⁻¹`` (the Cramér-Rao bound, attained to first
order), so the Mahalanobis distance ``θ̂ᵀ JᵀJ θ̂ / σ²`` of the estimation error θ̂ is χ²(k)
distributed; we require it below the ``1 - 1e-4`` quantile. Likewise the sum of squared residuals
over σ² is χ²(dof) with ``dof = (noise dimensions of the residual)·N - k``; the RMS test
requires it between the ``1e-4`` and ``1 - 1e-4`` quantiles.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

from ulscal.errors import ShapeError
from ulscal.geometry.fit import (
    CircleFit,
    CylinderFit,
    FitFailure,
    LineFit,
    PlaneFit,
    SphereFit,
    fit_circle,
    fit_circle_ransac,
    fit_cylinder,
    fit_cylinder_ransac,
    fit_line,
    fit_line_ransac,
    fit_plane,
    fit_plane_ransac,
    fit_sphere,
    fit_sphere_ransac,
    ransac,
)

SIGMA = 0.5e-3  # m, noise standard deviation per coordinate
TAIL = 1e-4  # tail probability of every statistical bound
OUTLIER_FRACTION = 0.3


# --------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------


def unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def perp_basis(a):
    """Two unit vectors completing ``a`` to an orthonormal basis (independent of the module)."""
    h = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.6 else np.array([0.0, 1.0, 0.0])
    e1 = unit(np.cross(a, h))
    return e1, np.cross(a, e1)


def assert_error_within_crb(err, J, sigma=SIGMA):
    """Mahalanobis distance of the parameter error ``err`` (k,) under cov σ²(JᵀJ)⁻¹ is χ²(k)."""
    err = np.asarray(err)
    m2 = err @ (J.T @ J) @ err / sigma**2
    bound = chi2.ppf(1 - TAIL, err.size)
    assert m2 <= bound, (
        f"parameter error too large: Mahalanobis² {m2:.2f} > χ²({err.size}) bound {bound:.2f}"
    )


def assert_rms_consistent(rms, n, dof, sigma=SIGMA):
    """``n rms² / σ²`` must be a plausible χ²(dof) draw."""
    q = n * rms**2 / sigma**2
    lo, hi = chi2.ppf(TAIL, dof), chi2.ppf(1 - TAIL, dof)
    assert lo <= q <= hi, (
        f"rms {rms * 1e3:.4f} mm inconsistent with noise σ = {sigma * 1e3:.3f} mm: "
        f"SSR/σ² = {q:.1f} not in [{lo:.1f}, {hi:.1f}] (dof {dof})"
    )


def add_outliers(rng, inliers, margin=0.05):
    """Append uniform outliers in the inliers' box grown by ``margin`` so that they make up
    ``OUTLIER_FRACTION`` of the result; shuffle; return (points, is_inlier)."""
    n_in = inliers.shape[0]
    n_out = int(round(n_in * OUTLIER_FRACTION / (1 - OUTLIER_FRACTION)))
    lo, hi = inliers.min(0) - margin, inliers.max(0) + margin
    out = rng.uniform(lo, hi, size=(n_out, inliers.shape[1]))
    pts = np.vstack([inliers, out])
    truth = np.r_[np.ones(n_in, bool), np.zeros(n_out, bool)]
    order = rng.permutation(pts.shape[0])
    return pts[order], truth[order]


def assert_mask_identifies_outliers(mask, truth):
    assert mask is not None and mask.dtype == bool and mask.shape == truth.shape
    accuracy = np.mean(mask == truth)
    outliers_flagged = np.mean(~mask[~truth])
    inliers_kept = np.mean(mask[truth])
    assert accuracy >= 0.97, f"inlier mask only {accuracy:.3f} correct"
    assert outliers_flagged >= 0.95, f"only {outliers_flagged:.3f} of the outliers flagged"
    assert inliers_kept >= 0.95, f"only {inliers_kept:.3f} of the inliers kept"


# --------------------------------------------------------------------------------------------
# Ground-truth scenes: (clean points, noisy points, Jacobian of residuals w.r.t. local params,
# function mapping a fit to its local parameter error)
# --------------------------------------------------------------------------------------------

PLANE_N = unit([0.2, -0.3, 1.0])
PLANE_D = 1.5


def plane_scene(rng, n=400, size=(0.4, 0.1)):
    e1, e2 = perp_basis(PLANE_N)
    uv = rng.uniform(-0.5, 0.5, size=(n, 2)) * size + [0.05, -0.02]
    clean = PLANE_D * PLANE_N + uv[:, :1] * e1 + uv[:, 1:] * e2
    c = clean.mean(0)
    # r_i ≈ t₁ e₁·(x_i - c) + t₂ e₂·(x_i - c) + (n̂·c - d̂)
    J = np.column_stack([(clean - c) @ e1, (clean - c) @ e2, np.ones(n)])

    def error(fit):
        nh = fit.normal if fit.normal @ PLANE_N > 0 else -fit.normal
        dh = fit.offset_m if fit.normal @ PLANE_N > 0 else -fit.offset_m
        return np.array([nh @ e1, nh @ e2, nh @ c - dh])

    return clean, clean + rng.normal(0, SIGMA, clean.shape), J, error


LINE_U = unit([1.0, 2.0, -0.5])
LINE_P = np.array([0.1, -0.2, 0.8])


def line_scene(rng, n=300, half_length=0.3):
    e1, e2 = perp_basis(LINE_U)
    tau = rng.uniform(-half_length, half_length, n) + 0.05
    clean = LINE_P + tau[:, None] * LINE_U
    c = LINE_P  # reference plane through LINE_P ⟂ LINE_U
    # perpendicular displacement in e_k ≈ -(s_k + τ_i t_k): two residual components per point
    Z = np.zeros(n)
    one = np.ones(n)
    J = np.vstack([np.column_stack([tau, Z, one, Z]), np.column_stack([Z, tau, Z, one])])

    def error(fit):
        u = fit.direction if fit.direction @ LINE_U > 0 else -fit.direction
        lam = (c - fit.point) @ LINE_U / (u @ LINE_U)
        s = fit.point + lam * u - c
        return np.array([u @ e1, u @ e2, s @ e1, s @ e2])

    return clean, clean + rng.normal(0, SIGMA, clean.shape), J, error


CIRCLE_C = np.array([0.3, -0.1])
CIRCLE_R = 0.08


def circle_scene(rng, n=300, arc_deg=270.0):
    phi = rng.uniform(0, np.deg2rad(arc_deg), n)
    radial = np.column_stack([np.cos(phi), np.sin(phi)])
    clean = CIRCLE_C + CIRCLE_R * radial
    J = np.column_stack([-radial, -np.ones(n)])

    def error(fit):
        return np.r_[fit.center - CIRCLE_C, fit.radius_m - CIRCLE_R]

    return clean, clean + rng.normal(0, SIGMA, clean.shape), J, error


SPHERE_C = np.array([0.2, 0.1, 1.2])
SPHERE_R = 0.05


def sphere_scene(rng, n=500, cap_deg=110.0):
    # A cap facing a camera at the origin: polar angle ≤ cap_deg around -SPHERE_C.
    axis = unit(-SPHERE_C)
    e1, e2 = perp_basis(axis)
    cos_t = rng.uniform(np.cos(np.deg2rad(cap_deg)), 1.0, n)  # uniform in area
    sin_t = np.sqrt(1 - cos_t**2)
    phi = rng.uniform(0, 2 * np.pi, n)
    around = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    radial = cos_t[:, None] * axis + sin_t[:, None] * around
    clean = SPHERE_C + SPHERE_R * radial
    J = np.column_stack([-radial, -np.ones(n)])

    def error(fit):
        return np.r_[fit.center - SPHERE_C, fit.radius_m - SPHERE_R]

    return clean, clean + rng.normal(0, SIGMA, clean.shape), J, error


CYL_A = unit([0.3, -0.2, 1.0])
CYL_P = np.array([0.5, -0.2, 2.0])
CYL_R = 0.1


def cylinder_scene(rng, n=600, arc_deg=200.0, half_length=0.2):
    e1, e2 = perp_basis(CYL_A)
    phi = rng.uniform(0, np.deg2rad(arc_deg), n)
    tau = rng.uniform(-half_length, half_length, n)
    radial = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    clean = CYL_P + tau[:, None] * CYL_A + CYL_R * radial
    # residual ≈ -n̂_i·(s + τ_i t) - δr
    n1, n2 = radial @ e1, radial @ e2
    J = -np.column_stack([tau * n1, tau * n2, n1, n2, np.ones(n)])

    def error(fit):
        a = fit.axis if fit.axis @ CYL_A > 0 else -fit.axis
        lam = (CYL_P - fit.point_on_axis) @ CYL_A / (a @ CYL_A)
        s = fit.point_on_axis + lam * a - CYL_P
        return np.array([a @ e1, a @ e2, s @ e1, s @ e2, fit.radius_m - CYL_R])

    return clean, clean + rng.normal(0, SIGMA, clean.shape), J, error


# name: (scene, fit, ransac fit, result type, n params, residual noise dims, threshold in σ)
MODELS = {
    "plane": (plane_scene, fit_plane, fit_plane_ransac, PlaneFit, 3, 1, 3.0),
    "line": (line_scene, fit_line, fit_line_ransac, LineFit, 4, 2, 3.5),
    "circle": (circle_scene, fit_circle, fit_circle_ransac, CircleFit, 3, 1, 3.0),
    "sphere": (sphere_scene, fit_sphere, fit_sphere_ransac, SphereFit, 4, 1, 3.0),
    "cylinder": (cylinder_scene, fit_cylinder, fit_cylinder_ransac, CylinderFit, 5, 1, 3.0),
}
MIN_POINTS = {"plane": 3, "line": 2, "circle": 3, "sphere": 4, "cylinder": 5}
DIM = {"plane": 3, "line": 3, "circle": 2, "sphere": 3, "cylinder": 3}
FITS = {name: m[1] for name, m in MODELS.items()}
SEEDS = {"plane": 11, "line": 12, "circle": 13, "sphere": 14, "cylinder": 15}


# --------------------------------------------------------------------------------------------
# Recovery of known models
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(MODELS))
def test_least_squares_recovers_model(name):
    scene, fit_fn, _, result_type, k, noise_dims, _ = MODELS[name]
    rng = np.random.default_rng(SEEDS[name])
    _, noisy, J, error = scene(rng)
    fit = fit_fn(noisy)
    assert fit, f"fit failed: {fit}"
    assert isinstance(fit, result_type)
    assert fit.inlier_mask is None
    assert fit.n_inliers == noisy.shape[0]
    assert_error_within_crb(error(fit), J)
    assert_rms_consistent(fit.rms_m, noisy.shape[0], noise_dims * noisy.shape[0] - k)
    # rms_m is the true RMS of the residuals of the fitted points
    np.testing.assert_allclose(fit.rms_m, np.sqrt(np.mean(fit.residuals(noisy) ** 2)), rtol=1e-9)


@pytest.mark.parametrize("name", list(MODELS))
def test_ransac_recovers_model_with_30_percent_outliers(name):
    scene, _, ransac_fn, result_type, k, noise_dims, thr_sigma = MODELS[name]
    rng = np.random.default_rng(SEEDS[name] + 100)
    _, noisy, J, error = scene(rng)
    pts, truth = add_outliers(rng, noisy)
    fit = ransac_fn(pts, thr_sigma * SIGMA, rng=np.random.default_rng(SEEDS[name]))
    assert fit, f"RANSAC failed: {fit}"
    assert isinstance(fit, result_type)
    assert_mask_identifies_outliers(fit.inlier_mask, truth)
    assert fit.n_inliers == int(fit.inlier_mask.sum())
    # Same accuracy bound as the outlier-free least-squares fit on the true inliers.
    assert_error_within_crb(error(fit), J)
    # The inlier residuals are truncated at the threshold, which only lowers the RMS slightly
    # (by < 1 % for a 3σ cut); the χ² upper bound still applies and the RMS is the true one.
    inl = pts[fit.inlier_mask]
    np.testing.assert_allclose(fit.rms_m, np.sqrt(np.mean(fit.residuals(inl) ** 2)), rtol=1e-9)
    q = fit.n_inliers * fit.rms_m**2 / SIGMA**2
    assert q <= chi2.ppf(1 - TAIL, noise_dims * fit.n_inliers - k)
    assert fit.rms_m >= 0.9 * SIGMA * np.sqrt(noise_dims)


def test_cylinder_with_axis_guess_matches_search():
    rng = np.random.default_rng(21)
    _, noisy, J, error = cylinder_scene(rng)
    guess = unit(CYL_A + [0.05, 0.03, 0.0])  # ≈ 3.5° off, and of the opposite sign
    fit = fit_cylinder(noisy, axis_guess=-guess)
    assert fit
    assert_error_within_crb(error(fit), J)
    ref = fit_cylinder(noisy)
    np.testing.assert_allclose(fit.radius_m, ref.radius_m, atol=1e-9)
    assert abs(fit.axis @ ref.axis) > 1 - 1e-12


def test_cylinder_ransac_with_axis_guess():
    rng = np.random.default_rng(22)
    _, noisy, J, error = cylinder_scene(rng)
    pts, truth = add_outliers(rng, noisy)
    fit = fit_cylinder_ransac(pts, 3 * SIGMA, axis_guess=CYL_A, rng=5)
    assert fit
    assert_mask_identifies_outliers(fit.inlier_mask, truth)
    assert_error_within_crb(error(fit), J)


def _perturbations(fit, h):
    """Copies of ``fit`` with each parameter moved by ±h (m, or rad for directions)."""
    out = []
    for sign in (-1.0, 1.0):
        d = sign * h
        if isinstance(fit, (CircleFit, SphereFit)):
            for i in range(fit.center.size):
                out.append(replace(fit, center=fit.center + d * np.eye(fit.center.size)[i]))
            out.append(replace(fit, radius_m=fit.radius_m + d))
        else:
            e1, e2 = perp_basis(fit.axis)
            for e in (e1, e2):
                out.append(replace(fit, axis=unit(fit.axis + d * e)))
                out.append(replace(fit, point_on_axis=fit.point_on_axis + d * e))
            out.append(replace(fit, radius_m=fit.radius_m + d))
    return out


@pytest.mark.parametrize("name", ["circle", "sphere", "cylinder"])
def test_fit_minimises_orthogonal_distances(name):
    # Short arcs with large noise, where an algebraic (Kåsa) fit is visibly biased: the result
    # must be a minimum of the sum of squared geometric residuals, so no ±h step lowers it.
    rng = np.random.default_rng(SEEDS[name] + 200)
    scene, fit_fn = MODELS[name][0], MODELS[name][1]
    kwargs = {
        "cylinder": {"arc_deg": 90.0},
        "circle": {"arc_deg": 60.0},
        "sphere": {"cap_deg": 30.0},
    }
    clean, _, _, _ = scene(rng, n=200, **kwargs[name])
    noisy = clean + rng.normal(0, 10 * SIGMA, clean.shape)
    fit = fit_fn(noisy)
    assert fit
    ssr = np.sum(fit.residuals(noisy) ** 2)
    for other in _perturbations(fit, 1e-5):
        assert np.sum(other.residuals(noisy) ** 2) >= ssr * (1 - 1e-12)


def test_exact_points_give_exact_fits():
    rng = np.random.default_rng(3)
    for name, (scene, fit_fn, *_rest) in MODELS.items():
        clean, _, _, error = scene(rng, n=50)
        fit = fit_fn(clean)
        assert fit, name
        assert fit.rms_m < 1e-9, name
        np.testing.assert_allclose(error(fit), 0.0, atol=1e-8, err_msg=name)


def test_minimal_point_sets_fit_exactly():
    rng = np.random.default_rng(4)
    for name, (scene, fit_fn, *_rest) in MODELS.items():
        clean, *_ = scene(rng, n=MIN_POINTS[name])
        fit = fit_fn(clean)
        assert fit, f"{name}: {fit}"
        assert np.max(np.abs(fit.residuals(clean))) < 1e-9, name


def test_fits_do_not_depend_on_units_or_origin():
    rng = np.random.default_rng(5)
    _, noisy, _, _ = sphere_scene(rng)
    a = fit_sphere(noisy)
    b = fit_sphere((noisy + [1e3, -2e3, 5e2]) * 1e3)  # far origin, millimetres
    np.testing.assert_allclose(b.center / 1e3 - [1e3, -2e3, 5e2], a.center, atol=1e-9)
    np.testing.assert_allclose(b.radius_m / 1e3, a.radius_m, rtol=1e-7)


# --------------------------------------------------------------------------------------------
# Result objects
# --------------------------------------------------------------------------------------------


def test_residuals_are_signed_and_broadcast():
    sph = fit_sphere(SPHERE_C + SPHERE_R * np.vstack([np.eye(3), -np.eye(3)]))
    assert sph
    r = sph.residuals(SPHERE_C + np.array([[2 * SPHERE_R, 0, 0], [0, SPHERE_R / 2, 0]]))
    np.testing.assert_allclose(r, [SPHERE_R, -SPHERE_R / 2], atol=1e-12)
    assert sph.residuals(np.zeros((2, 5, 3))).shape == (2, 5)

    plane = fit_plane([[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0], [1, 1, 1.0]])
    np.testing.assert_allclose(plane.normal, [0, 0, 1], atol=1e-12)
    assert plane.offset_m == pytest.approx(1.0)
    np.testing.assert_allclose(plane.residuals([[5, 5, 3.0], [0, 0, 0.5]]), [2.0, -0.5])

    line = fit_line([[0, 0, 0], [1, 0, 0.0]])
    np.testing.assert_allclose(line.residuals([[3, 0, -2.0], [0, 3, 4.0]]), [2.0, 5.0])


def test_plane_normal_points_away_from_origin():
    rng = np.random.default_rng(6)
    for normal in ([0, 0, 1.0], [0, 0, -1.0], [1, -1, 0.2]):
        n = unit(normal)
        e1, e2 = perp_basis(n)
        uv = rng.uniform(-1, 1, (20, 2))
        pts = 2.0 * n + uv[:, :1] * e1 + uv[:, 1:] * e2
        fit = fit_plane(pts)
        assert fit.offset_m == pytest.approx(2.0)
        np.testing.assert_allclose(fit.normal, n, atol=1e-12)


def test_results_are_truthy_frozen_and_readonly():
    fit = fit_plane(np.random.default_rng(7).normal(size=(10, 3)) * [1, 1, 1e-3])
    assert fit and bool(fit) is True
    with pytest.raises(AttributeError):
        fit.offset_m = 3.0
    with pytest.raises(ValueError):
        fit.normal[0] = 1.0
    text = repr(fit)
    assert text.startswith("PlaneFit(") and "normal=" in text and "rms_m=" in text


def test_fit_failure_is_falsy_with_message():
    f = FitFailure("plane fit: points are collinear", n_points=3)
    assert not f and bool(f) is False
    assert "collinear" in repr(f) and "n_points=3" in repr(f)
    with pytest.raises(AttributeError):
        f.message = "other"


# --------------------------------------------------------------------------------------------
# Failure modes: FitFailure, never numbers, never exceptions
# --------------------------------------------------------------------------------------------


def assert_failure(result, *words):
    assert isinstance(result, FitFailure), f"expected FitFailure, got {result!r}"
    assert not result
    assert isinstance(result.message, str) and result.message
    for w in words:
        assert w in result.message, f"{w!r} not in {result.message!r}"


@pytest.mark.parametrize("name", list(FITS))
def test_too_few_points_returns_failure(name):
    pts = np.random.default_rng(8).normal(size=(MIN_POINTS[name] - 1, DIM[name]))
    assert_failure(FITS[name](pts), "at least", str(MIN_POINTS[name]))
    assert_failure(FITS[name](np.empty((0, DIM[name]))), "at least")


@pytest.mark.parametrize("name", list(FITS))
def test_nan_input_returns_failure(name):
    pts = np.random.default_rng(9).normal(size=(20, DIM[name]))
    pts[4, 1] = np.nan
    assert_failure(FITS[name](pts), "NaN")
    pts[4, 1] = np.inf
    assert_failure(FITS[name](pts), "infinite")


@pytest.mark.parametrize("name", list(FITS))
def test_identical_points_return_failure(name):
    pts = np.tile(np.arange(1.0, DIM[name] + 1), (12, 1))
    assert_failure(FITS[name](pts), "coincide")
    assert_failure(FITS[name](np.zeros((12, DIM[name]))), "coincide")


def test_collinear_points_plane_returns_failure():
    t = np.linspace(-1, 1, 15)[:, None]
    pts = np.array([0.3, 1.0, 2.0]) + t * unit([1.0, 2.0, 3.0])
    assert_failure(fit_plane(pts), "collinear")


def test_collinear_points_circle_returns_failure():
    t = np.linspace(-1, 1, 15)[:, None]
    assert_failure(fit_circle(np.array([0.3, 1.0]) + t * unit([1.0, -2.0])), "collinear")


def test_collinear_points_cylinder_returns_failure():
    t = np.linspace(-1, 1, 15)[:, None]
    assert_failure(fit_cylinder(t * unit([1.0, 2.0, 3.0])), "collinear")


def test_coplanar_points_sphere_returns_failure():
    rng = np.random.default_rng(10)
    n = unit([1.0, 1.0, 0.5])
    e1, e2 = perp_basis(n)
    uv = rng.uniform(-1, 1, (30, 2))
    pts = 0.7 * n + uv[:, :1] * e1 + uv[:, 1:] * e2
    assert_failure(fit_sphere(pts), "coplanar")
    # four points on a circle are coplanar too
    ring = np.column_stack([np.cos([0, 1, 2, 3]), np.sin([0, 1, 2, 3]), np.ones(4)])
    assert_failure(fit_sphere(ring), "coplanar")


def test_coplanar_points_cylinder_returns_failure():
    # a single planar laser profile across a cylinder does not determine its axis
    phi = np.linspace(0, 2, 40)
    pts = np.column_stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)]) * 0.1
    assert_failure(fit_cylinder(pts), "coplanar")


@pytest.mark.parametrize("name", list(FITS))
def test_bad_shapes_raise_shape_error(name):
    d = DIM[name]
    for shape in [(10, d + 1), (10, d - 1), (d,), (2, 10, d), ()]:
        with pytest.raises(ShapeError):
            FITS[name](np.ones(shape))


def test_bad_axis_guess_raises():
    pts = cylinder_scene(np.random.default_rng(0), n=30)[1]
    with pytest.raises(ShapeError):
        fit_cylinder(pts, axis_guess=[1.0, 0.0])
    with pytest.raises(ValueError):
        fit_cylinder(pts, axis_guess=[0.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# RANSAC behaviour
# --------------------------------------------------------------------------------------------


def test_ransac_no_consensus_returns_failure():
    pts = np.random.default_rng(11).uniform(-1, 1, (200, 3))
    fit = fit_line_ransac(pts, 1e-6, rng=0, max_trials=200)
    assert_failure(fit, "consensus", "inliers")


def test_ransac_nan_and_too_few_points_return_failure():
    pts = np.random.default_rng(12).normal(size=(50, 3))
    pts[3] = np.nan
    assert_failure(fit_plane_ransac(pts, 0.01, rng=0), "NaN")
    assert_failure(fit_sphere_ransac(pts[4:7], 0.01, rng=0), "at least")


def test_ransac_all_degenerate_samples_returns_failure():
    t = np.linspace(0, 1, 50)[:, None]
    pts = t * [1.0, 2.0, 3.0]  # collinear: every plane sample is degenerate
    assert_failure(fit_plane_ransac(pts, 0.01, rng=0, max_trials=30), "degenerate")


def test_ransac_bad_arguments_raise():
    pts = np.random.default_rng(13).normal(size=(50, 3))
    with pytest.raises(ValueError):
        fit_plane_ransac(pts, -1.0)
    with pytest.raises(ValueError):
        fit_plane_ransac(pts, 0.01, confidence=1.0)
    with pytest.raises(ShapeError):
        fit_plane_ransac(pts[:, :2], 0.01)
    with pytest.raises(ShapeError):
        ransac(pts[0], fit_plane, 0.01, 3)


def test_ransac_is_reproducible_with_seed_and_matches_generic():
    rng = np.random.default_rng(14)
    _, noisy, _, _ = plane_scene(rng, n=200)
    pts, _ = add_outliers(rng, noisy)
    a = fit_plane_ransac(pts, 3 * SIGMA, rng=42)
    b = ransac(pts, fit_plane, 3 * SIGMA, 3, rng=np.random.default_rng(42))
    assert a and b
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    np.testing.assert_array_equal(a.normal, b.normal)


def test_ransac_stops_early_on_clean_data():
    # With no outliers the adaptive trial count collapses to a few samples.
    calls = []

    def counting_fit(p):
        calls.append(len(p))
        return fit_plane(p)

    _, noisy, _, _ = plane_scene(np.random.default_rng(15), n=300)
    fit = ransac(noisy, counting_fit, 4 * SIGMA, 3, max_trials=1000, rng=0)
    assert fit and fit.n_inliers >= 295
    n_samples = sum(1 for c in calls if c == 3)
    assert n_samples <= 10, f"{n_samples} trials drawn on outlier-free data"


# --------------------------------------------------------------------------------------------
# Honesty of the plane-normal uncertainty
# --------------------------------------------------------------------------------------------


def test_plane_normal_sigma_is_honest():
    """Over many small fits the normal error is consistent with the reported uncertainty.

    The angle θ between fitted and true normals is a 2-D error with E[θ²] = normal_sigma_rad², so
    RMS(θ / normal_sigma_rad) ≈ 1 (≈ sqrt(dof/(dof-2)) ≈ 1.03 with σ estimated from N = 40
    points). The anisotropy is checked too: the tilt vector's Mahalanobis² under normal_cov is
    χ²(2), so sqrt(mean/2) ≈ 1; and the offset error over offset_sigma_m has RMS ≈ 1.
    """
    rng = np.random.default_rng(16)
    n_trials, n = 200, 40
    theta_ratio, mahal2, offset_ratio = [], [], []
    for _ in range(n_trials):  # a loop over independent fits, not over points
        _, noisy, _, _ = plane_scene(rng, n=n, size=(0.2, 0.05))
        fit = fit_plane(noisy)
        assert fit
        cos = np.clip(fit.normal @ PLANE_N, -1.0, 1.0)
        theta_ratio.append(np.arccos(cos) / fit.normal_sigma_rad)
        tilt = fit.normal - cos * PLANE_N  # ≈ error vector, ⟂ the true normal
        mahal2.append(tilt @ np.linalg.pinv(fit.normal_cov, rcond=1e-10, hermitian=True) @ tilt)
        offset_ratio.append((fit.offset_m - PLANE_D) / fit.offset_sigma_m)
    rms_theta = np.sqrt(np.mean(np.square(theta_ratio)))
    rms_mahal = np.sqrt(np.mean(mahal2) / 2)
    rms_offset = np.sqrt(np.mean(np.square(offset_ratio)))
    assert 0.8 <= rms_theta <= 1.25, f"RMS(θ/σθ) = {rms_theta:.3f}"
    assert 0.8 <= rms_mahal <= 1.25, f"sqrt(mean Mahalanobis²/2) = {rms_mahal:.3f}"
    assert 0.8 <= rms_offset <= 1.25, f"RMS(δd/σd) = {rms_offset:.3f}"


def test_plane_sigma_unknown_for_three_points():
    fit = fit_plane([[0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0]])
    assert fit and np.isinf(fit.normal_sigma_rad) and np.isinf(fit.offset_sigma_m)
