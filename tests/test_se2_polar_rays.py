"""SE(2) compounding, polar conversions, rays and planes."""

import numpy as np
import pytest

from ulscal.errors import DegenerateGeometryError, ShapeError
from ulscal.geometry import polar, rays, se2


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def random_poses(rng, n):
    return np.column_stack([rng.normal(size=(n, 2)) * 5, rng.uniform(-np.pi, np.pi, n)])


def test_oplus_matches_matrix_product(rng):
    a, b = random_poses(rng, 500), random_poses(rng, 500)
    M = se2.matrix_from_pose2(a) @ se2.matrix_from_pose2(b)
    np.testing.assert_allclose(se2.oplus(a, b), se2.pose2_from_matrix(M), atol=1e-12)


def test_ominus_is_inverse_and_associativity(rng):
    a, b, c = (random_poses(rng, 500) for _ in range(3))
    np.testing.assert_allclose(se2.oplus(a, se2.ominus(a)), 0, atol=1e-12)
    np.testing.assert_allclose(se2.oplus(se2.ominus(a), a), 0, atol=1e-12)
    lhs = se2.oplus(se2.oplus(a, b), c)
    rhs = se2.oplus(a, se2.oplus(b, c))
    d = lhs - rhs
    d[:, 2] = se2.wrap_angle(d[:, 2])
    np.testing.assert_allclose(d, 0, atol=1e-11)
    p = rng.normal(size=(500, 2))
    np.testing.assert_allclose(se2.oplus_point(se2.ominus(a), se2.oplus_point(a, p)), p, atol=1e-12)


def test_wrap_angle_interval():
    w = se2.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi, 0.1 - 4 * np.pi, 7.0]))
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(w[:2], np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos([np.pi, -np.pi, 3 * np.pi, 0.1 - 4 * np.pi, 7.0]))


def numeric_jacobian(f, x, eps=1e-6):
    cols = []
    for i in range(x.shape[-1]):
        dx = np.zeros_like(x)
        dx[..., i] = eps
        diff = f(x + dx) - f(x - dx)
        if diff.shape[-1] == 3:
            diff[..., 2] = se2.wrap_angle(diff[..., 2])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=-1)


def test_jacobians_against_finite_differences(rng):
    a, b = random_poses(rng, 20), random_poses(rng, 20)
    J1, J2 = se2.oplus_jacobians(a, b)
    np.testing.assert_allclose(J1, numeric_jacobian(lambda x: se2.oplus(x, b), a), atol=1e-7)
    np.testing.assert_allclose(J2, numeric_jacobian(lambda x: se2.oplus(a, x), b), atol=1e-7)
    np.testing.assert_allclose(se2.ominus_jacobian(a), numeric_jacobian(se2.ominus, a), atol=1e-7)
    p = rng.normal(size=(20, 2))
    Jx, Jp = se2.oplus_point_jacobians(a, p)
    np.testing.assert_allclose(Jx, numeric_jacobian(lambda x: se2.oplus_point(x, p), a), atol=1e-7)
    np.testing.assert_allclose(Jp, numeric_jacobian(lambda x: se2.oplus_point(a, x), p), atol=1e-7)


def test_polar_round_trip_and_jacobian(rng):
    p = rng.normal(size=(1000, 2)) * 10
    r, a = polar.polar_from_cartesian(p)
    np.testing.assert_allclose(polar.cartesian_from_polar(r, a), p, atol=1e-12)
    assert polar.polar_from_cartesian([0.0, 0.0]) == (0.0, 0.0)
    J = polar.polar_jacobian(r[:5], a[:5])
    eps = 1e-6
    num = np.stack([(polar.cartesian_from_polar(r[:5] + eps, a[:5]) - polar.cartesian_from_polar(r[:5] - eps, a[:5])) / (2 * eps),
                    (polar.cartesian_from_polar(r[:5], a[:5] + eps) - polar.cartesian_from_polar(r[:5], a[:5] - eps)) / (2 * eps)], -1)
    np.testing.assert_allclose(J, num, atol=1e-6)


def test_ray_plane_intersection(rng):
    n = rays.normalize(rng.normal(size=(100, 3)))
    off = rng.normal(size=100)
    o = rng.normal(size=(100, 3))
    d = rng.normal(size=(100, 3))
    t, p, valid = rays.intersect_ray_plane(o, d, n, off)
    assert valid.all()
    np.testing.assert_allclose(rays.signed_distance_to_plane(p, n, off), 0, atol=1e-9)
    np.testing.assert_allclose(o + t[:, None] * d, p)
    # parallel ray: flagged, finite
    t, p, valid = rays.intersect_ray_plane([0, 0, 1.0], [1.0, 0, 0], [0, 0, 1.0], 0.0)
    assert not valid and np.isfinite(t) and np.all(np.isfinite(p))


def test_closest_points_of_rays(rng):
    o1, o2 = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    d1, d2 = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    p1, p2, s, t, dist, valid = rays.closest_points_of_rays(o1, d1, o2, d2)
    assert valid.all()
    # the connecting segment is orthogonal to both lines
    w = p1 - p2
    np.testing.assert_allclose(np.sum(w * d1, 1), 0, atol=1e-10)
    np.testing.assert_allclose(np.sum(w * d2, 1), 0, atol=1e-10)
    # intersecting lines give distance 0 at the common point
    X = rng.normal(size=(100, 3))
    p1, p2, s, t, dist, valid = rays.closest_points_of_rays(X - d1, d1, X + 2 * d2, d2)
    np.testing.assert_allclose(p1, X, atol=1e-10)
    np.testing.assert_allclose(dist, 0, atol=1e-10)
    # parallel lines: flagged, with the right distance
    p1, p2, s, t, dist, valid = rays.closest_points_of_rays([0, 0, 0.0], [1.0, 0, 0], [0, 1.0, 0], [2.0, 0, 0])
    assert not valid and np.isclose(dist, 1.0)


def test_plane_helpers():
    n, off, valid = rays.plane_from_points([0, 0, 1.0], [1, 0, 1.0], [0, 1, 1.0])
    assert valid and np.allclose(n, [0, 0, 1]) and np.isclose(off, 1)
    _, _, valid = rays.plane_from_points([0, 0, 0.0], [1, 1, 1.0], [2, 2, 2.0])
    assert not valid
    pl = rays.Plane.from_point_normal([0, 0, 2.0], [0, 0, 5.0])
    assert np.isclose(pl.signed_distance([1, 1, 3.0]), 1.0)
    with pytest.raises(DegenerateGeometryError):
        rays.Plane([0, 0, 0.0], 1.0)
    with pytest.raises(ShapeError):
        rays.intersect_ray_plane([0, 0], [0, 0, 1], [0, 0, 1], 0)
    np.testing.assert_allclose(rays.distance_point_to_line([[0, 3.0, 4.0]], [0, 0, 0.0], [1.0, 0, 0]), [5.0])
