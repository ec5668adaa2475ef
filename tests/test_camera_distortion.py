"""`ulscal.camera.pinhole.CameraModel` against OpenCV (projectPoints / undistortPoints).

Validity design under test: functions that can fail for some points return
``(result, valid)``; invalid entries are NaN on purpose, valid entries are finite, and
no numpy floating-point warning is emitted.
"""

from __future__ import annotations

import dataclasses
import warnings

import cv2
import numpy as np
import pytest

from ulscal.camera.pinhole import CameraModel
from ulscal.errors import DegenerateGeometryError, ShapeError

W, H = 752, 582
EPS = np.finfo(np.float64).eps
CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-15)
ZERO3 = np.zeros(3)


# --------------------------------------------------------------------------- models
def _radial_fold(d, r_hi=5.0, n=200_001):
    """Numeric first fold radius of r -> r R(r^2) on (0, r_hi] (inf if none), and g there."""
    d = np.zeros(8) if d is None else np.pad(np.asarray(d, float), (0, 8 - len(d)))
    k1, k2, _, _, k3, k4, k5, k6 = d
    r = np.linspace(0.0, r_hi, n)
    s = r * r
    b = 1 + s * (k4 + s * (k5 + s * k6))
    g = r * (1 + s * (k1 + s * (k2 + s * k3))) / b
    bad = (np.diff(g) <= 0) | (b[1:] <= 0)
    if not bad.any():
        return np.inf, g[-1]
    i = int(np.argmax(bad))
    return r[i], g[i]


def _realistic(m: CameraModel, margin=1.25) -> bool:
    """The fold of the radial map lies well outside the image (distorted radius margin)."""
    corners = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]])
    rd = np.hypot((corners[:, 0] - m.cx_px) / m.fx_px, (corners[:, 1] - m.cy_px) / m.fy_px)
    _, g_at_fold = _radial_fold(m.dist)
    return g_at_fold > margin * rd.max()


def _random_model(rng, kind):
    f = rng.uniform(380.0, 900.0)
    fy = f * (1.0 + rng.uniform(-3e-3, 3e-3))
    cx = (W - 1) / 2 + rng.uniform(-15, 15)
    cy = (H - 1) / 2 + rng.uniform(-15, 15)
    p1, p2 = rng.uniform(-2e-3, 2e-3, 2)
    if kind == "barrel":
        d = (rng.uniform(-0.4, -0.1), rng.uniform(0.0, 0.2), p1, p2, rng.uniform(-0.03, 0.03))
    elif kind == "pincushion":
        d = (rng.uniform(0.02, 0.3), rng.uniform(-0.1, 0.1), p1, p2, rng.uniform(-0.02, 0.02))
    elif kind == "tangential":  # 4 coefficients, larger decentring terms
        d = (rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05), *rng.uniform(-5e-3, 5e-3, 2))
    else:  # rational, 8 coefficients
        k4, k5, k6 = rng.uniform(0.0, 2.0), rng.uniform(-0.2, 0.4), rng.uniform(-0.05, 0.05)
        k1 = rng.uniform(-0.4, 0.1) + k4
        d = (k1, rng.uniform(-0.2, 0.3) + 0.8 * k5, p1, p2, rng.uniform(-0.05, 0.05), k4, k5, k6)
    return CameraModel(W, H, f, fy, cx, cy, d)


def _models():
    fixed = {
        "barrel80": CameraModel(W, H, 420.0, 420.0, 375.5, 290.5, (-0.35, 0.15, 0.0, 0.0, 0.0)),
        "barrel80_tang": CameraModel(
            W, H, 418.7, 419.9, 379.2, 287.4, (-0.36, 0.16, 8e-4, -1.2e-3, -0.015)
        ),
        "pincushion": CameraModel(W, H, 800.0, 800.0, 370.0, 295.0, (0.25, 0.08, 0.0, 0.0)),
        "tangential": CameraModel(W, H, 600.0, 600.5, 380.0, 285.0, (0.0, 0.0, 4e-3, -3e-3)),
        "rational8": CameraModel(
            W, H, 430.0, 430.0, 376.0, 290.0, (1.2, 0.3, 5e-4, -4e-4, 0.01, 1.55, 0.45, 0.05)
        ),
    }
    rng = np.random.default_rng(20240517)
    kinds = ["barrel", "pincushion", "tangential", "rational"]
    out = dict(fixed)
    i = 0
    while len(out) < len(fixed) + 24:
        m = _random_model(rng, kinds[i % 4])
        if _realistic(m):
            out[f"{kinds[i % 4]}{i}"] = m
            i += 1
    return out


MODELS = _models()
IDS = list(MODELS)


@pytest.fixture(params=IDS)
def model(request):
    return MODELS[request.param]


def _pixel_grid(nu=49, nv=39):
    """Pixels covering the whole image, edges included (image spans [-0.5, W-0.5])."""
    u, v = np.meshgrid(np.linspace(-0.5, W - 0.5, nu), np.linspace(-0.5, H - 0.5, nv))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


def _cv_undistort(m, q):
    K, d = m.to_opencv()
    return cv2.undistortPoints(q.reshape(-1, 1, 2), K, d, criteria=CRIT).reshape(-1, 2)


def _to_px(m, x):
    return np.stack([m.fx_px * x[..., 0] + m.cx_px, m.fy_px * x[..., 1] + m.cy_px], -1)


# --------------------------------------------------------------------------- tests
def test_models_are_realistic_and_varied():
    assert len(MODELS) >= 20
    assert all(_realistic(m) for m in MODELS.values())
    assert {len(m.dist) for m in MODELS.values()} == {4, 5, 8}
    assert min(m.dist[0] for m in MODELS.values()) <= -0.35  # strong barrel present


def test_construction_and_opencv_io():
    m = CameraModel(W, H, 420, 421.5, 375.5, 290.5, np.array([-0.3, 0.1, 1e-3, 2e-3, 0.01]))
    assert m.dist == (-0.3, 0.1, 1e-3, 2e-3, 0.01) and all(type(c) is float for c in m.dist)
    K, d = m.to_opencv()
    np.testing.assert_array_equal(K, [[420, 0, 375.5], [0, 421.5, 290.5], [0, 0, 1]])
    np.testing.assert_array_equal(m.K, K)
    assert CameraModel.from_opencv(K, d.reshape(1, 5), (W, H)) == m
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.fx_px = 1.0
    hash(m)
    for n in (4, 5, 8):
        assert len(CameraModel(W, H, 1, 1, 0, 0, np.zeros(n)).dist) == n
    m14 = CameraModel.from_opencv(K, np.r_[np.arange(1, 9) * 1e-3, np.zeros(6)], (W, H))
    assert len(m14.dist) == 8
    with pytest.raises(ShapeError):
        CameraModel(W, H, 1, 1, 0, 0, np.zeros(6))
    with pytest.raises(ValueError):
        CameraModel.from_opencv(K, np.r_[np.zeros(8), 1e-3, np.zeros(3)], (W, H))
    with pytest.raises(ValueError):
        CameraModel(W, H, -1, 1, 0, 0)
    with pytest.raises(ShapeError):
        CameraModel.from_opencv(np.eye(2), np.zeros(5), (W, H))


def test_distort_matches_opencv_formula(model):
    rng = np.random.default_rng(1)
    x_n = rng.uniform(-1.0, 1.0, (500, 2)) * 0.9 * min(1.0, np.sqrt(model.r2_max / 2))
    _, d = model.to_opencv()
    ref = cv2.projectPoints(np.c_[x_n, np.ones(len(x_n))], ZERO3, ZERO3, np.eye(3), d)[0]
    np.testing.assert_allclose(model.distort(x_n), ref.reshape(-1, 2), rtol=0, atol=1e-13)


def test_project_matches_cv2_projectPoints(model):
    """Points whose images cover the whole image (plus a margin), at random depths."""
    rng = np.random.default_rng(2)
    x_n = _cv_undistort(model, _pixel_grid())
    x_n = np.concatenate([x_n, x_n * rng.uniform(0.0, 1.03, (len(x_n), 1))])
    z = rng.uniform(0.2, 20.0, (len(x_n), 1))
    p_cam = np.c_[x_n * z, z]
    K, d = model.to_opencv()
    ref = cv2.projectPoints(p_cam.reshape(-1, 1, 3), ZERO3, ZERO3, K, d)[0].reshape(-1, 2)
    q_px, valid = model.project(p_cam)
    assert valid.all()
    np.testing.assert_allclose(q_px, ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(model.project_normalized(x_n), ref, rtol=0, atol=1e-6)


def test_undistort_and_unproject_match_cv2_undistortPoints(model):
    q = _pixel_grid()
    ref = _cv_undistort(model, q)
    x_d = np.c_[(q[:, 0] - model.cx_px) / model.fx_px, (q[:, 1] - model.cy_px) / model.fy_px]
    x_n, valid = model.undistort_normalized(x_d)
    assert valid.all()
    np.testing.assert_allclose(_to_px(model, x_n), _to_px(model, ref), rtol=0, atol=1e-6)
    x_n2, valid2 = model.pixel_to_normalized(q)
    assert valid2.all()
    np.testing.assert_allclose(_to_px(model, x_n2), _to_px(model, ref), rtol=0, atol=1e-6)
    d_cam, valid3 = model.unproject(q)
    assert valid3.all()
    np.testing.assert_allclose(np.linalg.norm(d_cam, axis=-1), 1.0, rtol=0, atol=1e-15)
    assert (d_cam[:, 2] > 0).all()
    np.testing.assert_allclose(
        _to_px(model, d_cam[:, :2] / d_cam[:, 2:]), _to_px(model, ref), rtol=0, atol=1e-6
    )


def test_undistort_converges_to_rounding_level(model):
    rng = np.random.default_rng(3)
    q = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], (4000, 2))
    x_d = np.c_[(q[:, 0] - model.cx_px) / model.fx_px, (q[:, 1] - model.cy_px) / model.fy_px]
    x_n, valid = model.undistort_normalized(x_d)
    assert valid.all()
    res = np.linalg.norm(model.distort(x_n) - x_d, axis=-1)
    assert (res <= 1e-15 * (1.0 + np.linalg.norm(x_d, axis=-1))).all()
    assert (np.sum(x_n**2, axis=-1) < model.r2_max).all()


def test_round_trip_project_unproject(model):
    q = np.concatenate([_pixel_grid(), np.random.default_rng(4).uniform(-0.5, W - 0.5, (500, 2))])
    q[-500:, 1] *= (H - 0.5) / (W - 0.5)
    d_cam, valid = model.unproject(q)
    assert valid.all()
    q2, valid2 = model.project(d_cam * 3.7)
    assert valid2.all()
    np.testing.assert_allclose(q2, q, rtol=0, atol=1e-9)


def test_distort_jacobian_matches_central_difference(model):
    rng = np.random.default_rng(5)
    rmax = 0.9 * min(1.5, np.sqrt(model.r2_max))
    ang, rad = rng.uniform(0, 2 * np.pi, 300), rmax * np.sqrt(rng.uniform(0, 1, 300))
    x = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    J = model.distort_jacobian(x)
    assert J.shape == (300, 2, 2)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (model.distort(x + e) - model.distort(x - e)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, rtol=0, atol=1e-8)


def test_fold_radius_matches_numeric_fold():
    for m in list(MODELS.values()) + [
        CameraModel(W, H, 420, 420, 375.5, 290.5, (-0.5, 0.0, 0.0, 0.0)),
        CameraModel(W, H, 420, 420, 375.5, 290.5, (-0.3, 0.02, 0.0, 0.0, -0.01)),
        CameraModel(W, H, 420, 420, 375.5, 290.5, (0.1, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0)),
    ]:
        r_fold, _ = _radial_fold(m.dist)
        if np.isfinite(r_fold):
            assert np.sqrt(m.r2_max) == pytest.approx(r_fold, abs=1e-4)
        else:
            assert m.r2_max > 25.0
    assert CameraModel(W, H, 1, 1, 0, 0).r2_max == np.inf
    assert CameraModel(W, H, 420, 420, 0, 0, (-0.5, 0, 0, 0)).r2_max == pytest.approx(2 / 3)


def test_points_behind_or_on_camera_plane_are_invalid():
    m = MODELS["barrel80"]
    p = np.array(
        [
            [0.1, 0.2, 1.0],  # valid
            [0.1, 0.2, -1.0],  # behind
            [0.0, 0.0, 0.0],  # 0/0
            [0.1, 0.0, 0.0],  # z = 0
            [0.0, 0.0, -0.0],
            [np.nan, 0.0, 1.0],
            [np.inf, 0.0, 1.0],
            [1e300, 0.0, 1e-300],  # overflow of x/z
            [1e75, 0.0, 1.0],  # finite x/z, overflow of the distortion polynomial
        ]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        q, valid = m.project(p)
    np.testing.assert_array_equal(valid, [True] + [False] * 8)
    assert np.isfinite(q[valid]).all() and (q[~valid] == 0).all()


def test_beyond_fold_pixel_is_invalid_not_silent_nan():
    # Strong barrel: r_d = r (1 - 0.5 r^2) peaks at r_fold = sqrt(2/3), r_d max = 0.5443;
    # the corners of the image (r_d = 1.13) have no pre-image.
    m = CameraModel(W, H, 420.0, 420.0, 375.5, 290.5, (-0.5, 0.0, 0.0, 0.0))
    gmax = np.sqrt(2 / 3) * (1 - 0.5 * 2 / 3)
    q = np.array(
        [
            [375.5, 290.5],  # centre
            [375.5 + 0.99 * gmax * 420, 290.5],  # just inside the fold
            [375.5 + 1.01 * gmax * 420, 290.5],  # just beyond
            [-0.5, -0.5],  # corner
            [W - 0.5, H - 0.5],
            [np.nan, 3.0],
        ]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        x_n, valid = m.pixel_to_normalized(q)
        d_cam, valid_r = m.unproject(q)
        grid_x, grid_valid = m.pixel_to_normalized(_pixel_grid())
    expect = [True, True, False, False, False, False]
    np.testing.assert_array_equal(valid, expect)
    np.testing.assert_array_equal(valid_r, expect)
    assert np.isfinite(x_n[valid]).all() and (x_n[~valid] == 0).all()
    assert np.isfinite(d_cam[valid]).all() and np.isfinite(d_cam).all()
    # The valid solution is the physical (inner) branch.
    assert np.sum(x_n[1] ** 2) < m.r2_max
    np.testing.assert_allclose(m.project_normalized(x_n[1]), q[1], atol=1e-9)
    # Over the whole image: valid exactly where the distorted radius is below the fold.
    rd = np.hypot(*((_pixel_grid() - [375.5, 290.5]) / 420.0).T)
    np.testing.assert_array_equal(grid_valid, rd < gmax)
    assert np.isfinite(grid_x[grid_valid]).all()
    # Points beyond the fold radius cannot be projected either (spurious folded image).
    _, pv = m.project(np.array([[0.5, 0.0, 1.0], [0.9, 0.0, 1.0]]))
    np.testing.assert_array_equal(pv, [True, False])
    with pytest.raises(DegenerateGeometryError):
        m.fov_deg()


def test_bad_shapes_raise_shape_error():
    m = MODELS["barrel80"]
    with pytest.raises(ShapeError):
        m.project(np.zeros((5, 2)))
    with pytest.raises(ShapeError):
        m.project(np.float64(1.0))
    for f in (m.unproject, m.pixel_to_normalized, m.undistort_normalized, m.distort,
              m.distort_jacobian, m.project_normalized, m.in_domain):
        with pytest.raises(ShapeError):
            f(np.zeros((4, 3)))


def test_broadcasting_and_chunking():
    m = MODELS["barrel80_tang"]
    rng = np.random.default_rng(6)
    q = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5], (3, 7, 1201, 2))  # > one chunk
    d, valid = m.unproject(q)
    assert d.shape == (3, 7, 1201, 3) and valid.shape == (3, 7, 1201) and valid.all()
    d1, _ = m.unproject(q[1, 2])
    np.testing.assert_array_equal(d1, d[1, 2])
    q2, v2 = m.project(d)
    assert q2.shape == q.shape and v2.all()
    assert m.distort_jacobian(q[0, 0, :5] / 1000).shape == (5, 2, 2)
    q0, v0 = m.project([0.0, 0.0, 1.0])  # single point: shape (2,), scalar mask
    assert q0.shape == (2,) and v0.shape == () and bool(v0)
    np.testing.assert_allclose(q0, [m.cx_px, m.cy_px])


def test_no_distortion_and_fov():
    m = CameraModel(W, H, 400.0, 400.0, (W - 1) / 2, (H - 1) / 2, (0.0, 0.0, 0.0, 0.0))
    q = _pixel_grid(7, 5)
    x_n, valid = m.pixel_to_normalized(q)
    assert valid.all()
    np.testing.assert_allclose(x_n, (q - [m.cx_px, m.cy_px]) / 400.0, atol=1e-16)
    h, v = m.fov_deg()
    assert h == pytest.approx(2 * np.degrees(np.arctan(W / 2 / 400.0)), abs=1e-12)
    assert v == pytest.approx(2 * np.degrees(np.arctan(H / 2 / 400.0)), abs=1e-12)
    # Barrel distortion widens the field of view relative to the bare pinhole.
    b = MODELS["barrel80"]
    hb, vb = b.fov_deg()
    assert hb > 2 * np.degrees(np.arctan(W / 2 / b.fx_px)) + 10
    assert vb > 2 * np.degrees(np.arctan(H / 2 / b.fy_px)) + 5
    # Consistency with OpenCV's undistortion of the edge midpoints.
    mid = np.array([[-0.5, (H - 1) / 2], [W - 0.5, (H - 1) / 2]])
    xr = _cv_undistort(b, mid)
    ang = np.degrees(np.arctan(-xr[0, 0]) + np.arctan(xr[1, 0]))  # y of both ~ equal
    assert hb == pytest.approx(ang, abs=1e-3)
