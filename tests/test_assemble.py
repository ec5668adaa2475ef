"""Scan assembly: ground-truth stripes of the virtual scanner → body-frame cloud."""

import numpy as np
import pytest

from ulscal.geometry.fit import fit_plane
from ulscal.scanner.assemble import ScannerModel, assemble_scan
from ulscal.scanner.device import load_device
from ulscal.scanner.kinematics import scan_steps
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def gt_profiles(frames, H):
    out = []
    for f in frames:
        u = np.zeros(H)
        valid = np.zeros(H, dtype=bool)
        u[f.gt.rows] = f.gt.u_px
        valid[f.gt.rows] = True
        out.append((f.step, f.direction, u, valid))
    return out


@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_noise_free_scan_assembles_onto_the_truth(name):
    dev = load_device(name)
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=25.0, size_m=8.0))
    steps, dirs = scan_steps(-600, 600, 300, bidirectional=True)
    frames = [vs.render(int(s), int(d), noise=False) for s, d in zip(steps, dirs)]
    cloud = assemble_scan(ScannerModel.from_device(dev, vs.n_water), gt_profiles(frames, dev.camera.height_px))
    truth = np.concatenate([f.gt.p_body for f in frames])
    assert cloud.p_body.shape == truth.shape
    assert np.max(np.linalg.norm(cloud.p_body - truth, axis=1)) < 1e-5      # 0.01 mm


def test_backlash_compensation_makes_both_directions_agree():
    dev = load_device("uls100")
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=30.0, size_m=8.0))
    model = ScannerModel.from_device(dev, vs.n_water)

    def plane(direction, compensate):
        steps = np.arange(-600, 601, 300)
        frames = [vs.render(int(s), direction, noise=False) for s in steps]
        c = assemble_scan(model, gt_profiles(frames, dev.camera.height_px), compensate_backlash=compensate)
        return c.p_body

    up, down = plane(+1, True), plane(-1, True)
    f = fit_plane(np.vstack([up, down]))
    assert f.rms_m < 1e-6                                   # one plane: the directions agree
    up0, down0 = plane(+1, False), plane(-1, False)
    # without compensation the two sweeps are turned against each other by the backlash
    fu, fd = fit_plane(up0), fit_plane(down0)
    ang = np.degrees(np.arccos(min(1.0, abs(float(fu.normal @ fd.normal)))))
    assert ang == pytest.approx(dev.head.backlash_deg, rel=0.05)


def test_model_from_a_calibration_file_reproduces_the_device(tmp_path):
    from ulscal.calib.station import run_station, simulate_station
    from ulscal.calib.calfile import read_calibration

    dev = load_device("uls100")
    images = simulate_station("uls100", tmp_path / "st", n_boards=8, seed=2, progress=False)
    run_station(images, tmp_path / "cal.json", device="uls100", progress=False)
    cal = read_calibration(tmp_path / "cal.json", expect_serial=dev.serial_number)
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=10.0, size_m=8.0))
    frames = [vs.render(s, 1, noise=False) for s in (-300, 0, 300)]
    cloud = assemble_scan(ScannerModel.from_calibration(cal, vs.n_water), gt_profiles(frames, dev.camera.height_px))
    truth = np.concatenate([f.gt.p_body for f in frames])
    err = np.linalg.norm(cloud.p_body - truth, axis=1)
    # calibrated, not true, parameters: the error is the calibration's, a few tenths of a mm at 1 m
    assert np.median(err) < 2e-3, np.median(err)


@pytest.mark.parametrize("name,depth_rms_max_m", [("uls100", 3.5e-3), ("wide", 0.5e-3)])
def test_noisy_points_and_honest_sigma_at_1m(name, depth_rms_max_m):
    from ulscal.laser.peaks import detect_stripe

    dev = load_device(name)
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=10.0, size_m=8.0))
    model = ScannerModel.from_device(dev, vs.n_water)
    frames, profiles = [], []
    for k, s in enumerate((-200, 0, 200)):
        f = vs.render(s, 1, rng=np.random.default_rng(k))
        off = vs.render(s, 1, laser=False, rng=np.random.default_rng(10 + k))
        diff = f.image.astype(float) - off.image
        noise = 1.4826 * np.median(np.abs(diff - np.median(diff)))
        p = detect_stripe(f.image, off.image, method="cog", threshold_dn=max(8.0, 10 * noise))
        on_truth = np.zeros_like(p.valid)
        on_truth[f.gt.rows] = True
        profiles.append((s, 1, p.u_px, p.valid & on_truth))
        frames.append(f)
    c = assemble_scan(model, profiles)
    err = []
    for k, f in enumerate(frames):
        sel = c.frame == k
        truth = dict(zip(f.gt.rows.tolist(), f.gt.p_body))
        err.append(np.linalg.norm(c.p_body[sel] - np.array([truth[int(r)] for r in c.row_px[sel]]), axis=1))
    err = np.concatenate(err)
    assert err.size > 1000
    assert np.sqrt(np.mean(err**2)) < depth_rms_max_m
    # the reported 1-σ is honest: 68 ± 5 % of the errors fall within it
    assert 0.63 <= np.mean(err <= c.sigma_m) <= 0.73
