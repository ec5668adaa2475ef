"""SE(3): round trips and invariants over seeded random draws."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ulscal.errors import ShapeError
from ulscal.geometry import transforms as tf


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotvecs(rng, n):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0, np.pi, size=n)
    # include the hard cases: zero, tiny and (almost) π
    angles[:4] = [0.0, 1e-9, np.pi - 1e-9, np.pi]
    return axes * angles[:, None]


def test_rotvec_matches_scipy_and_round_trips(rng):
    r = random_rotvecs(rng, 2000)
    R = tf.R_from_rotvec(r)
    np.testing.assert_allclose(R, Rotation.from_rotvec(r).as_matrix(), atol=1e-13)
    r2 = tf.rotvec_from_R(R)
    # rotvec is unique except at exactly π where r and -r are the same rotation
    np.testing.assert_allclose(tf.R_from_rotvec(r2), R, atol=1e-12)
    ok = np.linalg.norm(r, axis=1) < np.pi - 1e-6
    np.testing.assert_allclose(r2[ok], r[ok], atol=1e-10)


def test_quaternion_round_trip_and_scipy_order(rng):
    r = random_rotvecs(rng, 2000)
    R = tf.R_from_rotvec(r)
    q = tf.quat_from_R(R)
    q_scipy = Rotation.from_matrix(R).as_quat()  # scalar last
    q_scipy = np.where(q_scipy[:, 3:4] < 0, -q_scipy, q_scipy)
    same = np.minimum(np.abs(q - q_scipy).max(1), np.abs(q + q_scipy).max(1))
    assert same.max() < 1e-12
    np.testing.assert_allclose(tf.R_from_quat(q), R, atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)


def test_compose_invert_apply(rng):
    T_ab = tf.transform_from_rotvec(random_rotvecs(rng, 50), rng.normal(size=(50, 3)))
    T_bc = tf.transform_from_rotvec(random_rotvecs(rng, 50), rng.normal(size=(50, 3)))
    p_c = rng.normal(size=(50, 3))
    T_ac = tf.compose(T_ab, T_bc)
    np.testing.assert_allclose(tf.apply_points(T_ac, p_c),
                               tf.apply_points(T_ab, tf.apply_points(T_bc, p_c)), atol=1e-12)
    np.testing.assert_allclose(tf.compose(T_ac, tf.invert(T_ac)), np.broadcast_to(np.eye(4), (50, 4, 4)), atol=1e-12)
    # directions ignore translation and keep length
    v = rng.normal(size=(50, 3))
    vd = tf.apply_directions(T_ac, v)
    np.testing.assert_allclose(np.linalg.norm(vd, axis=1), np.linalg.norm(v, axis=1), rtol=1e-13)
    # distances are preserved by points
    q = tf.apply_points(T_ac[0], p_c)
    np.testing.assert_allclose(np.linalg.norm(q[1:] - q[:-1], axis=1),
                               np.linalg.norm(p_c[1:] - p_c[:-1], axis=1), rtol=1e-12)


def test_broadcasting_one_transform_many_points(rng):
    T = tf.transform_from_quat([0, 0, np.sin(0.3), np.cos(0.3)], [1.0, 2.0, 3.0])
    p = rng.normal(size=(4, 5, 3))
    out = tf.apply_points(T, p)
    assert out.shape == (4, 5, 3)
    np.testing.assert_allclose(out[2, 3], tf.apply_points(T, p[2, 3]))


def test_shape_errors():
    with pytest.raises(ShapeError, match=r"\(\.\.\., 3\)"):
        tf.apply_points(np.eye(4), np.zeros((5, 2)))
    with pytest.raises(ShapeError, match="4, 4"):
        tf.invert(np.eye(3))
    with pytest.raises(ShapeError):
        tf.R_from_rotvec([1.0, 2.0])


def test_framed_transform_refuses_wrong_composition(rng):
    T_body_head = tf.Transform(tf.transform_from_rotvec([0, 0, 0.2], [0, 0, 0.1]), "body", "head")
    T_head_cam = tf.Transform(tf.transform_from_rotvec([0.1, 0, 0], [0.05, 0, 0]), "head", "cam")
    T_body_cam = T_body_head @ T_head_cam
    assert (T_body_cam.dst, T_body_cam.src) == ("body", "cam")
    np.testing.assert_allclose(T_body_cam.matrix, T_body_head.matrix @ T_head_cam.matrix)
    with pytest.raises(ValueError, match="inner frames"):
        T_head_cam @ T_body_head
    p = rng.normal(size=(3, 3))
    np.testing.assert_allclose(T_body_cam.inv().apply(T_body_cam.apply(p)), p, atol=1e-13)
    with pytest.raises(ValueError, match="rigid"):
        tf.Transform(np.diag([2.0, 1, 1, 1]), "a", "b")
