"""Virtual scanner stripe frames: ground truth consistency, realism, noise level, backlash."""

import numpy as np
import pytest

from ulscal.geometry.fit import fit_line
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.stripe import VirtualScanner


def cog(img, rows, half=6, bg=None):
    """Plain centre of gravity in a ±half window around each row's maximum."""
    img = np.asarray(img, dtype=float)
    if bg is not None:
        img = img - bg
    out = np.empty(len(rows))
    for k, r in enumerate(rows):
        line = img[r]
        i = int(np.argmax(line))
        lo, hi = max(0, i - half), min(line.size, i + half + 1)
        w = np.clip(line[lo:hi], 0, None)
        out[k] = (w * np.arange(lo, hi)).sum() / max(w.sum(), 1e-12)
    return out


@pytest.fixture(scope="module")
def uls100():
    return load_device("uls100")


def test_ground_truth_back_projects_onto_the_true_point(uls100):
    for dist in (0.3, 1.0, 3.0):
        vs = VirtualScanner(uls100, Scene.wall(dist, yaw_deg=15.0))
        f = vs.render(300, 1, noise=False)
        gt = f.gt
        assert gt.rows.size > 400
        rc = uls100.refractive_camera(vs.n_water)
        o, d, ok = rc.pixel_to_water_ray(np.column_stack([gt.u_px, gt.rows.astype(float)]))
        assert ok.all()
        w = gt.p_cam - o
        miss = np.linalg.norm(w - np.sum(w * d, 1)[:, None] * d, axis=1)
        assert miss.max() < 1e-6, (dist, miss.max())


def test_rendered_centroid_matches_ground_truth(uls100):
    for dist in (0.3, 1.0, 2.5):
        vs = VirtualScanner(uls100, Scene.wall(dist), ambient_e=0.0, backscatter=False)
        f = vs.render(0, 1, noise=False)
        # the expected image (no quantisation) and the quantised noise-free image
        err = cog(f.laser_expected_e, f.gt.rows) - f.gt.u_px
        assert np.abs(err).max() < 0.02, (dist, np.abs(err).max())
        t = vs.auto_exposure_us(0.0)
        fq = vs.render(0, 1, noise=False, exposure_us=t)
        errq = cog(fq.image, fq.gt.rows, bg=uls100.sensor.black_level_dn) - fq.gt.u_px
        assert np.sqrt(np.mean(errq**2)) < 0.02, (dist, np.sqrt(np.mean(errq**2)))


def stripe_peak_and_snr(vs, rng_seed=0, exposure_us=None):
    f = vs.render(0, 1, rng=np.random.default_rng(rng_seed), exposure_us=exposure_us)
    off = vs.render(0, 1, laser=False, rng=np.random.default_rng(rng_seed + 1), exposure_us=exposure_us)
    diff = f.image.astype(float) - off.image.astype(float)
    rows = f.gt.rows[(f.gt.rows > 150) & (f.gt.rows < 430)]
    peaks = diff[rows].max(axis=1)
    bg = np.concatenate([diff[r, :max(int(u) - 30, 10)] for r, u in zip(rows, f.gt.u_px[np.isin(f.gt.rows, rows)])])
    return float(np.mean(peaks)), float(np.mean(peaks) / bg.std()), float(f.laser_expected_e.max())


def test_intensity_and_snr_fall_with_range(uls100):
    # fixed exposure short enough that 0.3 m does not saturate
    res = [stripe_peak_and_snr(VirtualScanner(uls100, Scene.wall(d)), exposure_us=250.0)
           for d in (0.3, 0.5, 1.0, 2.0, 3.0)]
    peaks_e = [r[2] for r in res]
    snr = [r[1] for r in res]
    assert all(a > b for a, b in zip(peaks_e, peaks_e[1:])), peaks_e
    assert all(a > b for a, b in zip(snr, snr[1:])), snr


def test_intensity_falls_with_incidence(uls100):
    peaks = []
    for yaw in (0.0, 25.0, 45.0, 60.0, 75.0):
        vs = VirtualScanner(uls100, Scene.wall(1.0, yaw_deg=yaw), ambient_e=0.0, backscatter=False)
        f = vs.render(0, 1, noise=False)
        mid = (f.gt.rows > 200) & (f.gt.rows < 380)
        peaks.append(float(np.median(f.laser_expected_e[f.gt.rows[mid]].max(axis=1))))
    assert all(a > b for a, b in zip(peaks, peaks[1:])), peaks


def fan_hits_on_wall(device):
    vs = VirtualScanner(device, Scene.wall(1.0, size_m=8.0))
    T_body_cam, T_body_laser = vs.poses(0.0)
    phi = np.linspace(-0.4, 0.4, 200)
    o, d, T, ok, _ = vs._fan(phi, T_body_laser)
    h = vs.scene.cast(o, d)
    return h.p[h.hit & ok]


def test_fan_curves_when_the_window_is_tilted_to_it(uls100):
    # uls100's window is square to the head, not to its tilted fan: a curve on a flat wall
    p = fan_hits_on_wall(uls100)
    curved = np.abs(fit_line(p).residuals(p)).max()
    # the same device with the window normal in the fan plane (along the laser's centre ray)
    centre_ray_head = uls100.T_head_laser[:3, 2]
    flat = uls100.with_overrides({"laser": {"window": {"normal_head": centre_ray_head.tolist()}}})
    p2 = fan_hits_on_wall(flat)
    straight = np.abs(fit_line(p2).residuals(p2)).max()
    assert straight < 1e-9
    assert curved > 1e-4, curved      # > 0.1 mm sagitta over the swath at 1 m


def test_stripe_noise_is_realistic_at_1m(uls100):
    # DESIGN §2: ≥ 0.1 px RMS centre noise with a plain centre of gravity, clear water, 1 m
    vs = VirtualScanner(uls100, Scene.wall(1.0))
    errs = []
    for k in range(3):
        f = vs.render(0, 1, rng=np.random.default_rng(10 + k))
        off = vs.render(0, 1, laser=False, rng=np.random.default_rng(20 + k))
        errs.append(cog(f.image, f.gt.rows, bg=off.image) - f.gt.u_px)
    rms = float(np.sqrt(np.mean(np.concatenate(errs) ** 2)))
    assert 0.1 <= rms < 0.5, rms


def test_backlash_moves_the_stripe_by_the_backlash_angle(uls100):
    vs = VirtualScanner(uls100, Scene.wall(1.0))
    up = vs.render(500, +1, noise=False)
    down = vs.render(500, -1, noise=False)
    assert down.angle_deg - up.angle_deg == pytest.approx(uls100.head.backlash_deg, abs=1e-12)
    common, iu, idn = np.intersect1d(up.gt.rows, down.gt.rows, return_indices=True)
    # the stripe moves sideways on the wall by ≈ range × backlash
    shift = np.linalg.norm(up.gt.p_body[iu] - down.gt.p_body[idn], axis=1)
    assert np.median(shift) == pytest.approx(1.0 * np.radians(uls100.head.backlash_deg), rel=0.15)


def test_frames_are_deterministic_for_a_seed(uls100):
    vs = VirtualScanner(uls100, Scene.wall(0.8))
    a = vs.render(0, 1, rng=np.random.default_rng(3)).image
    b = vs.render(0, 1, rng=np.random.default_rng(3)).image
    c = vs.render(0, 1, rng=np.random.default_rng(4)).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_no_stripe_when_nothing_is_hit(uls100):
    vs = VirtualScanner(uls100, Scene.wall(1.0, size_m=0.05))     # a tiny plate: most rays miss
    f = vs.render(60 * 55, 1, noise=False)                          # head turned ~60° away
    assert f.gt.rows.size == 0
