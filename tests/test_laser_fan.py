"""Refracted laser fan: exact triangulation of the virtual scanner's ground truth."""

import numpy as np
import pytest

from ulscal.laser.fan import LaserFan
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def reconstruct(dev, vs, gt):
    rc = dev.refractive_camera(vs.n_water)
    o, d, ok = rc.pixel_to_water_ray(np.column_stack([gt.u_px, gt.rows.astype(float)]))
    fan = LaserFan(dev.T_cam_laser, dev.laser_window(vs.n_water))
    p, t, valid = fan.intersect(o, d)
    return p, valid & ok


@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_noise_free_stripes_triangulate_to_the_truth(name):
    dev = load_device(name)
    worst = 0.0
    for dist, yaw in ((0.3, 0.0), (1.0, 20.0), (3.0, -15.0)):
        vs = VirtualScanner(dev, Scene.wall(dist, yaw_deg=yaw, size_m=10.0))
        f = vs.render(0, 1, noise=False)
        if f.gt.rows.size == 0:
            continue
        p, ok = reconstruct(dev, vs, f.gt)
        assert ok.all()
        worst = max(worst, float(np.max(np.linalg.norm(p - f.gt.p_cam, axis=1))))
    assert worst < 1e-5, worst          # 0.01 mm


def test_the_dry_plane_is_wrong_for_a_tilted_window():
    dev = load_device("uls100")
    vs = VirtualScanner(dev, Scene.wall(1.0))
    f = vs.render(0, 1, noise=False)
    rc = dev.refractive_camera(vs.n_water)
    o, d, _ = rc.pixel_to_water_ray(np.column_stack([f.gt.u_px, f.gt.rows.astype(float)]))
    p_dry, _, ok = LaserFan(dev.T_cam_laser, None).intersect(o, d)
    err = np.linalg.norm(p_dry[ok] - f.gt.p_cam[ok], axis=1)
    assert np.median(err) > 1e-3            # ignoring the window costs millimetres at 1 m


def test_rays_that_miss_the_fan_are_invalid_not_nan():
    dev = load_device("uls100")
    fan = LaserFan(dev.T_cam_laser, dev.laser_window(1.34))
    # a ray looking away from the laser's side never crosses the fan
    d = np.array([[-0.5, 0.0, 1.0]]) / np.hypot(0.5, 1.0)
    p, t, ok = fan.intersect(np.zeros((1, 3)), d)
    assert not ok[0] and np.all(np.isfinite(p))


def test_fast_path_equals_the_exhaustive_search():
    dev = load_device("uls100")
    vs = VirtualScanner(dev, Scene.wall(2.0, yaw_deg=30.0, size_m=10.0))
    f = vs.render(0, 1, noise=False)
    rc = dev.refractive_camera(vs.n_water)
    o, d, _ = rc.pixel_to_water_ray(np.column_stack([f.gt.u_px, f.gt.rows.astype(float)]))
    fan = LaserFan(dev.T_cam_laser, dev.laser_window(vs.n_water))
    p1, t1, v1 = fan.intersect(o, d)
    p2, t2, v2 = fan.intersect_exhaustive(o, d)
    assert v1.all() and v2.all()
    assert np.max(np.linalg.norm(p1 - p2, axis=1)) < 1e-11
    assert np.max(np.linalg.norm(p1 - f.gt.p_cam, axis=1)) < 1e-11


def strongly_tilted_uls100():
    """`uls100` with its laser window turned so that its normal is 20° out of the fan plane
    (the device has 5.8°): a strongly curved refracted fan."""
    dev = load_device("uls100")
    y_l = dev.T_head_laser[:3, 1]                       # fan-plane normal in the head frame
    a = np.arcsin(np.sin(np.radians(20.0))) - np.arcsin(y_l[2])
    n_head = [np.sin(a), 0.0, np.cos(a)]               # turned about head y from (0, 0, 1)
    dev = dev.with_overrides({"laser": {"window": {"normal_head": n_head}}})
    tilt = np.degrees(np.arcsin(abs(dev.laser.window.normal_head @ dev.T_head_laser[:3, 1])))
    assert tilt == pytest.approx(20.0, abs=0.5)
    return dev


@pytest.mark.parametrize("name", ["uls100", "wide", "tilted20"])
def test_fast_path_equals_the_exhaustive_search_over_the_whole_image(name):
    """Every 12th pixel of the image, rays that miss the fan (or meet it beyond 12 m) included:
    the fan-angle solve and the bracketing search on the forward projection agree on which
    rays hit, and where."""
    dev = strongly_tilted_uls100() if name == "tilted20" else load_device(name)
    rc = dev.refractive_camera(1.3405)
    fan = LaserFan(dev.T_cam_laser, dev.laser_window(1.3405))
    U, V = np.meshgrid(np.arange(0, dev.camera.width_px, 12.0), np.arange(0, dev.camera.height_px, 12.0))
    o, d, ok = rc.pixel_to_water_ray(np.column_stack([U.ravel(), V.ravel()]))
    assert ok.all()
    p1, t1, v1 = fan.intersect(o, d)
    p2, t2, v2 = fan.intersect_exhaustive(o, d)
    assert 0.3 < v2.mean() < 1.0                       # hits and misses
    assert np.array_equal(v1, v2)
    assert np.max(np.linalg.norm(p1 - p2, axis=1)[v1]) < 1e-10
    assert np.all(p1[~v1] == 0) and np.all(t1[~v1] == 0)


def test_the_dry_fan_is_a_plane_in_closed_form():
    dev = load_device("wide")
    rc = dev.refractive_camera(1.34)
    dry = LaserFan(dev.T_cam_laser, None)
    U, V = np.meshgrid(np.arange(0, 1280, 40.0), np.arange(0, 1024, 40.0))
    o, d, _ = rc.pixel_to_water_ray(np.column_stack([U.ravel(), V.ravel()]))
    p1, _, v1 = dry.intersect(o, d)
    p2, _, v2 = dry.intersect_exhaustive(o, d)
    assert np.array_equal(v1, v2) and v1.any()
    assert np.max(np.linalg.norm(p1 - p2, axis=1)[v1]) < 1e-10
    n = dev.T_cam_laser[:3, 1]
    assert np.max(np.abs(p1[v1] @ n - n @ dev.T_cam_laser[:3, 3])) < 1e-12
