"""Laser plane from the factory rig images of the virtual scanner."""

import numpy as np
import pytest

from ulscal.calib.errors import CalibrationError
from ulscal.calib.station import rig_pose_from_image
from ulscal.calib.laser_plane import (RigStop, calibrate_laser_plane, calibrate_laser_plane_stops, plane_in_frame,
                                      print_edge_rows, slide_axis_rig, stripe_points_on_plates)
from ulscal.jigs.models import load_jig
from ulscal.scanner.device import load_device
from ulscal.geometry.transforms import invert
from ulscal.sim.rig import render_rig_pair, slid_mount


def true_plane_cam(dev):
    T = dev.T_cam_laser
    n = T[:3, 1] * np.sign(T[0, 1])
    return n, float(n @ T[:3, 3])


def rig_pose(dev, rig, off):
    return rig_pose_from_image(off.image, "laser_off", rig, dev.camera)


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


def test_print_edges_across_the_line_are_flagged():
    # a horizontal print edge at row 50 under a vertical line: rows within ±3 of it are flagged
    img = np.full((100, 60), 200.0)
    img[50:] = 12.0
    q = np.column_stack([np.full(100, 30.0), np.arange(100.0)])
    flagged = print_edge_rows(img, q)
    assert set(np.flatnonzero(flagged)) == set(range(47, 53))
    # shot-noise-like texture on the dark print alone is not an edge
    rng = np.random.default_rng(0)
    img2 = np.full((100, 60), 200.0)
    img2[::2] = 200 + rng.normal(0, 3, (50, 60))
    assert not print_edge_rows(img2, q).any()


def test_print_edge_rows_remove_the_noise_free_stripe_bias(uls100_rig):
    # Noise-free, true rig pose: the points that survive lie on the true plane to ≤ 0.03 mm RMS on
    # the bottom plate; with the edge rows kept they scatter ≈ 0.09 mm (0.3 px pulls at the edges).
    dev, rig = uls100_rig
    off, on = render_rig_pair(dev, rig, seed=0, noise=False)
    from ulscal.laser.peaks import detect_stripe

    prof = detect_stripe(on.image, off.image, method="cog", threshold_dn=12.0)
    rows = np.flatnonzero(prof.valid)
    q = np.column_stack([prof.u_px[rows], rows.astype(float)])
    T_true = invert(np.asarray(rig.mount["T_rig_head"]) @ dev.T_head_cam)
    n, d = true_plane_cam(dev)

    def bottom_rms(qq):
        p, plate, _ = stripe_points_on_plates(qq, dev.camera, T_true, rig.targets, margin_m=0.003)
        r = p[plate == 0] @ n - d
        return float(np.sqrt(np.mean(r**2)))

    keep = ~print_edge_rows(off.image, q)
    assert 0.05 < keep.mean() < 0.95
    assert bottom_rms(q[keep]) < 0.03e-3 < 0.06e-3 < bottom_rms(q)


def test_slide_axis_lies_in_both_plates_and_keeps_their_planes(uls100_rig):
    dev, rig = uls100_rig
    a = slide_axis_rig(rig.targets)
    for tp in rig.targets:
        assert abs(a @ np.asarray(tp.T_rig_board)[:3, 2]) < 1e-12
    # the slid mounting moves the head along the axis only
    T0, T1 = np.asarray(rig.mount["T_rig_head"]), slid_mount(rig, 0.02)
    assert np.allclose(T1[:3, 3] - T0[:3, 3], -0.02 * a) and np.allclose(T1[:3, :3], T0[:3, :3])
    with pytest.raises(CalibrationError, match="two"):
        slide_axis_rig(rig.targets[:1])


def test_rig_stops_average_the_speckle(uls100_rig):
    # 4 stops: independent speckle → σ about half of one stop's, and the truth within 3σ
    dev, rig = uls100_rig
    n_true, d_true = true_plane_cam(dev)
    stops = []
    for s in (0.0, -0.01, 0.005, 0.015):
        off, on = render_rig_pair(dev, rig, seed=7, slide_m=s)
        stops.append(RigStop(on.image, off.image, rig_pose(dev, rig, off), (f"on {s}", f"off {s}")))
    one = calibrate_laser_plane_stops(stops[:1], dev.camera, rig.targets)
    four = calibrate_laser_plane_stops(stops, dev.camera, rig.targets)
    assert four.n_stops == 4 and four.n_points > 3.5 * one.n_points
    assert 0.4 < four.normal_sigma_rad / one.normal_sigma_rad < 0.65
    assert 0.4 < four.offset_sigma_m / one.offset_sigma_m < 0.65
    assert np.arccos(min(1.0, four.normal_cam @ n_true)) < 3 * four.normal_sigma_rad
    assert abs(four.offset_cam_m - d_true) < 3 * four.offset_sigma_m
