"""Laser plane from the factory rig images of the virtual scanner."""

import numpy as np
import pytest

from ulscal.calib.detect import detect_corners
from ulscal.calib.errors import CalibrationError
from ulscal.calib.extrinsics import estimate_pose
from ulscal.calib.laser_plane import calibrate_laser_plane, plane_in_frame
from ulscal.jigs.models import load_jig
from ulscal.scanner.device import load_device
from ulscal.sim.rig import render_rig_pair


def true_plane_cam(dev):
    T = dev.T_cam_laser
    n = T[:3, 1] * np.sign(T[0, 1])
    return n, float(n @ T[:3, 3])


def rig_pose(dev, rig, off):
    X, Q = [], []
    for tp in rig.targets:
        d = detect_corners(off.image, tp.target, name=tp.name)
        X.append(tp.corners_rig()[d.ids])
        Q.append(d.corners_px)
    return estimate_pose(np.vstack(X), np.vstack(Q), dev.camera)


@pytest.fixture(scope="module")
def uls100_rig():
    dev = load_device("uls100")
    rig = load_jig("calibration_rig_uls100")
    return dev, rig


def test_noise_free_plane_is_exact(uls100_rig):
    dev, rig = uls100_rig
    off, on = render_rig_pair(dev, rig, seed=0, noise=False)
    lp = calibrate_laser_plane(on.image, off.image, dev.camera, rig_pose(dev, rig, off), rig.targets)
    n, d = true_plane_cam(dev)
    assert np.degrees(np.arccos(min(1.0, lp.normal_cam @ n))) < 0.003
    assert abs(lp.offset_cam_m - d) < 0.03e-3
    assert min(lp.points_per_plate.values()) >= 30


def test_noisy_plane_within_its_uncertainty(uls100_rig):
    dev, rig = uls100_rig
    n_true, d_true = true_plane_cam(dev)
    z_n, z_d = [], []
    for seed in range(3):
        off, on = render_rig_pair(dev, rig, seed=seed)
        lp = calibrate_laser_plane(on.image, off.image, dev.camera, rig_pose(dev, rig, off), rig.targets,
                                   rng=np.random.default_rng(seed))
        ang = np.arccos(min(1.0, lp.normal_cam @ n_true))
        z_n.append(ang / lp.normal_sigma_rad)
        z_d.append((lp.offset_cam_m - d_true) / lp.offset_sigma_m)
        # in the head frame too
        T_head_cam = dev.T_head_cam
        nh, dh = lp.in_frame(T_head_cam)
        nt, dt = plane_in_frame(n_true, d_true, T_head_cam)
        assert abs(dh - dt) < 3.5 * lp.offset_sigma_m + 1e-4
    assert max(z_n) < 3.0 and max(np.abs(z_d)) < 3.0, (z_n, z_d)


def test_no_laser_line_is_a_clear_error(uls100_rig):
    dev, rig = uls100_rig
    off, on = render_rig_pair(dev, rig, seed=1)
    with pytest.raises(CalibrationError, match="no laser line"):
        calibrate_laser_plane(off.image, off.image, dev.camera, rig_pose(dev, rig, off), rig.targets)


def test_line_on_one_plate_only_is_refused(uls100_rig):
    dev, rig = uls100_rig
    off, on = render_rig_pair(dev, rig, seed=2)
    img = on.image.copy()
    img[400:] = off.image[400:]        # hide the line on the bottom plate
    with pytest.raises(CalibrationError, match="plate"):
        calibrate_laser_plane(img, off.image, dev.camera, rig_pose(dev, rig, off), rig.targets)


def test_wide_rig_12_bit_plane_within_its_uncertainty():
    # 12-bit images: the stripe threshold must follow the noise of the difference image
    dev = load_device("wide")
    rig = load_jig("calibration_rig_wide")
    off, on = render_rig_pair(dev, rig, seed=0)
    lp = calibrate_laser_plane(on.image, off.image, dev.camera, rig_pose(dev, rig, off), rig.targets)
    n, d = true_plane_cam(dev)
    assert min(lp.points_per_plate.values()) >= 30
    assert np.arccos(min(1.0, lp.normal_cam @ n)) < 3 * lp.normal_sigma_rad
    assert abs(lp.offset_cam_m - d) < 3 * lp.offset_sigma_m
