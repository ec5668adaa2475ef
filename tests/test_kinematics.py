"""Head kinematics: step angle, backlash by approach direction, axis rotation."""

import numpy as np
import pytest

from ulscal.geometry.transforms import apply_points, invert, rotation_angle
from ulscal.scanner.device import load_device
from ulscal.scanner.kinematics import HeadKinematics, SectorError, scan_steps


@pytest.fixture
def kin():
    return HeadKinematics.from_head_spec(load_device("uls100").head)


def test_backlash_between_approach_directions(kin):
    # one step count approached from both directions differs by the configured backlash
    up = kin.angle_deg(1000, +1)
    down = kin.angle_deg(1000, -1)
    assert down - up == pytest.approx(kin.backlash_deg, abs=1e-12)
    assert kin.backlash_deg == pytest.approx(12.0 / 60.0)
    T_up = kin.T_body_head_at_step(1000, +1)
    T_down = kin.T_body_head_at_step(1000, -1)
    assert np.degrees(rotation_angle(T_up[:3, :3].T @ T_down[:3, :3])) == pytest.approx(kin.backlash_deg, abs=1e-9)


def test_steps_to_angle(kin):
    assert kin.step_deg == pytest.approx(0.018)
    a = kin.angle_deg(np.arange(0, 5000, 1000), +1)
    np.testing.assert_allclose(np.diff(a), 1000 * 0.018)
    assert kin.step_for_angle(kin.angle_deg(2345, 1) + kin.backlash_deg / 2) == 2345


def test_rotation_is_about_the_axis(kin):
    T0 = kin.T_body_head(0.0)
    T1 = kin.T_body_head(37.0)
    # points on the axis stay put; the relative rotation is 37° about axis_body
    c = kin.axis_point_body_m + 0.3 * kin.axis_body
    T_rel = T1 @ invert(T0)
    np.testing.assert_allclose(apply_points(T_rel, c), c, atol=1e-12)
    assert np.degrees(rotation_angle(T_rel[:3, :3])) == pytest.approx(37.0)
    w, v = np.linalg.eig(T_rel[:3, :3])
    axis = np.real(v[:, np.argmin(np.abs(w - 1))])
    assert abs(abs(axis @ kin.axis_body) - 1) < 1e-12
    # broadcasting over a scan
    assert kin.T_body_head(np.linspace(-80, 80, 7)).shape == (7, 4, 4)


def test_head_looks_along_body_x_at_zero(kin):
    T = kin.T_body_head(0.0)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)     # head z (view) → body x
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)    # head y (down) → −body z


def test_scan_steps_and_sector(kin):
    s, d = scan_steps(-100, 100, 50)
    np.testing.assert_array_equal(s, [-100, -50, 0, 50, 100])
    np.testing.assert_array_equal(d, 1)
    s, d = scan_steps(100, -100, 100, bidirectional=True)
    np.testing.assert_array_equal(s, [100, 0, -100, -100, 0, 100])
    np.testing.assert_array_equal(d, [-1, -1, -1, 1, 1, 1])
    kin.check_in_sector([-85.0, 85.0])
    with pytest.raises(SectorError, match="outside the sector"):
        kin.check_in_sector(90.0)
    with pytest.raises(ValueError):
        kin.angle_deg(3, 0)
