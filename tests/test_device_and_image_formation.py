"""Device profiles, splatting and the sensor model."""

import numpy as np
import pytest

from ulscal.scanner.device import DeviceProfileError, list_devices, load_device
from ulscal.sim.sensor import expose, speckle_factor, speckle_grains_per_pixel
from ulscal.sim.splat import splat, splat_normalized


def test_reference_devices_load_with_design_geometry():
    assert {"uls100", "wide"} <= set(list_devices())
    u = load_device("uls100")
    assert (u.camera.width_px, u.camera.height_px) == (752, 582)
    assert u.camera.fx_px == pytest.approx(420, rel=0.05)
    assert u.head.step_deg == pytest.approx(0.018)
    assert 6 <= u.head.backlash_arcmin <= 15
    baseline = np.linalg.norm(u.T_cam_laser[:3, 3])
    assert baseline == pytest.approx(0.075, abs=0.003)
    w = load_device("wide")
    assert w.camera.fx_px == pytest.approx(1100, rel=0.05)
    assert np.linalg.norm(w.T_cam_laser[:3, 3]) == pytest.approx(0.300, abs=0.005)
    # ports are built in the frame of the device behind them, pointing into the water
    for d in (u, w):
        assert d.camera_port_model(1.34).normal_cam[2] > 0.99
        assert d.laser_window(1.34).normal_cam[2] > 0.9


def test_overrides_and_errors(tmp_path):
    d = load_device("uls100", {"head": {"backlash_arcmin": 30.0}})
    assert d.head.backlash_deg == pytest.approx(0.5)
    d2 = load_device("uls100").with_overrides({"camera": {"fx_px": 430.0}})
    assert d2.camera.fx_px == 430.0 and d2.serial_number == "ULS100-SIM-0001"
    with pytest.raises(DeviceProfileError, match="built-in"):
        load_device("nonexistent")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "ulscal.device/1", "name": "x"}')
    with pytest.raises(DeviceProfileError, match="missing field"):
        load_device(bad)
    with pytest.raises(DeviceProfileError, match="unknown material"):
        load_device("uls100", {"camera_port": {"layers": [{"thickness_m": 0.01, "material": "cheese"}]}})
    with pytest.raises(DeviceProfileError, match="rotation"):
        load_device("uls100", {"T_head_cam": {"R": [[1, 0, 0], [0, 2, 0], [0, 0, 1]], "t_m": [0, 0, 0]}})


def test_splat_conserves_energy_and_centroid():
    rng = np.random.default_rng(5)
    q = rng.uniform(20, 80, size=(500, 2))
    w = rng.uniform(0.5, 2.0, 500)
    # σ ≥ 0.8 px: for narrower footprints the centroid of the *pixelised* image is itself
    # biased towards pixel centres ("pixel locking", ∝ exp(-2π²σ²)), a real effect.
    s = rng.uniform(0.8, 2.0, 500)
    img = splat((100, 100), q, w, s)
    assert img.sum() == pytest.approx(w.sum(), rel=1e-4)
    vv, uu = np.mgrid[0:100, 0:100]
    cu = (img * uu).sum() / img.sum()
    cv = (img * vv).sum() / img.sum()
    assert cu == pytest.approx(np.average(q[:, 0], weights=w), abs=1e-4)
    assert cv == pytest.approx(np.average(q[:, 1], weights=w), abs=1e-4)


def test_splat_pixel_convention():
    # a sample exactly at a pixel centre puts its peak there, symmetric about it
    img = splat((9, 9), [[4.0, 4.0]], 1.0, 0.6)
    assert np.unravel_index(np.argmax(img), img.shape) == (4, 4)
    np.testing.assert_allclose(img[4, 3], img[4, 5], rtol=1e-12)
    # half a pixel to the right: two equal columns
    img = splat((9, 9), [[4.5, 4.0]], 1.0, 0.6)
    np.testing.assert_allclose(img[4, 4], img[4, 5], rtol=1e-12)
    # off-image samples are dropped, not wrapped
    assert splat((9, 9), [[-50.0, 4.0]], 1.0, 0.6).sum() == 0


def test_splat_normalized_mean():
    q = np.stack(np.meshgrid(np.arange(0, 20, 0.25), np.arange(0, 20, 0.25)), -1).reshape(-1, 2)
    img, cov = splat_normalized((20, 20), q, 0.7, 0.5)
    np.testing.assert_allclose(img[3:17, 3:17], 0.7, rtol=1e-12)


def test_sensor_model_statistics():
    sensor = load_device("wide").sensor
    rng = np.random.default_rng(0)
    mean_e = np.full((200, 200), 4000.0)
    img = expose(mean_e, sensor, rng).astype(float)
    dn = (img - sensor.black_level_dn) * sensor.gain_e_per_dn
    dark = sensor.dark_current_e_per_s * sensor.exposure_us * 1e-6
    assert dn.mean() == pytest.approx(4000 + dark, rel=0.01)
    # variance = shot + read + quantisation (photon transfer)
    expect_var = 4000 + dark + sensor.read_noise_e**2 + sensor.gain_e_per_dn**2 / 12
    assert dn.var() == pytest.approx(expect_var, rel=0.05)
    # saturation and type
    sat = expose(np.full((4, 4), 1e9), sensor, rng)
    assert sat.dtype == np.uint16 and np.all(sat <= sensor.max_dn)
    u8 = expose(np.zeros((4, 4)), load_device("uls100").sensor, rng, noise=False)
    assert u8.dtype == np.uint8


def test_speckle_statistics():
    M = speckle_grains_per_pixel(532.0, 2.0, (8.6, 8.3))
    assert 10 < M < 20     # d = 2.6 µm grains on 8.6 × 8.3 µm cells
    f = speckle_factor((400, 400), M, np.random.default_rng(1))
    assert f.mean() == pytest.approx(1.0, abs=0.01)
    assert f.std() == pytest.approx(1 / np.sqrt(M), rel=0.03)
    assert speckle_grains_per_pixel(532.0, 16.0, 3.0) == 1.0   # fully developed speckle


def test_expose_does_not_depend_on_the_memory_layout_of_its_inputs():
    """A Fortran-ordered (or strided) expected image gives the same picture as a C-ordered one —
    the laser's speckle included (the in-place speckle step must not write into a temporary)."""
    sensor = load_device("uls100").sensor
    sig = np.full((40, 60), 40.0)
    laser = np.zeros((40, 60))
    laser[:, 28:32] = 5000.0
    kw = dict(speckle_grains=3.0)
    a = expose(sig, sensor, np.random.default_rng(1), laser_e=laser, speckle_rng=np.random.default_rng(2), **kw)
    b = expose(np.asfortranarray(sig), sensor, np.random.default_rng(1), laser_e=np.asfortranarray(laser),
               speckle_rng=np.random.default_rng(2), **kw)
    c = expose(np.asfortranarray(sig), sensor, np.random.default_rng(1), laser_e=laser,
               speckle_rng=np.random.default_rng(2), **kw)
    assert np.array_equal(a, b) and np.array_equal(a, c)
    assert a[:, 28:32].mean() > 10 * a[:, :20].mean()          # the stripe is there
