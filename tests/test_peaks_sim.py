"""Stripe detectors on virtual-scanner frames against ground truth (the small version of
``benchmarks/stripe_accuracy.py``).

Frames come from `ulscal.sim.stripe.VirtualScanner` (forward splatting of the beam) and the
sensor model `ulscal.sim.sensor.expose`; neither shares code with `ulscal.laser.peaks`.
"""

import numpy as np
import pytest

from ulscal.laser.peaks import QUALITY_LOW_SNR, QUALITY_SATURATED, detect_stripe
from ulscal.scanner.device import load_device
from ulscal.sim.scene import Scene
from ulscal.sim.sensor import expose
from ulscal.sim.stripe import VirtualScanner

DETECTORS = {
    "cog_w5": {"method": "cog", "half_window_px": 5},
    "cog_w3": {"method": "cog", "half_window_px": 3},
    "gaussian": {"method": "gaussian"},
    "parabolic": {"method": "parabolic"},
    "blais_rioux4": {"method": "blais_rioux", "fir_order": 4},
    "blais_rioux8": {"method": "blais_rioux", "fir_order": 8},
}
AMBIENT_E = 40.0
# |bias| bound (px) of every detector at SNR 50 without speckle; the benchmark measures
# ≤ 0.010 (parabolic, the largest), the others ≤ 0.004.
BIAS_BOUND_PX = 0.02


def background_sigma_e(sen):
    """σ of laser-on − laser-off off the stripe (e): twice ambient + dark shot, read, quantisation."""
    mu_b = AMBIENT_E + sen.dark_current_e_per_s * sen.exposure_us * 1e-6
    return np.sqrt(2.0 * (mu_b + sen.read_noise_e ** 2 + sen.gain_e_per_dn ** 2 / 12.0))


@pytest.fixture(scope="module", params=["uls100", "wide"])
def expected_stripe(request):
    dev = load_device(request.param)
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=20.0), ambient_e=0.0, backscatter=False)
    f = vs.render_at_angle(1.0, noise=False)
    L = f.laser_expected_e
    keep = f.gt.n_crossings == 1
    rows, u_gt = f.gt.rows[keep], f.gt.u_px[keep]
    Lr = L[rows]
    # reference: centroid of the noise-free expected profile of the row (what the image holds)
    ref = (Lr @ np.arange(L.shape[1], dtype=float)) / Lr.sum(axis=1)
    m = (ref > 12) & (ref < L.shape[1] - 13)
    return dev, L, rows[m], ref[m], u_gt[m], Lr[m].max(axis=1)


def expose_at_snr(dev, L, rows, peak_e, snr, rng):
    """Laser-on and laser-off frames with every row's stripe scaled to the peak SNR ``snr``
    (``μ / √(μ + σ_bg²)``), shot + read + quantisation noise, no speckle."""
    sen = dev.sensor
    c = background_sigma_e(sen) ** 2
    mu = 0.5 * (snr * snr + np.sqrt(snr ** 4 + 4 * snr * snr * c))
    scale = np.zeros(L.shape[0])
    scale[rows] = mu / peak_e
    bg = np.full(L.shape, AMBIENT_E)
    on = expose(bg, sen, rng, laser_e=L * scale[:, None], speckle_grains=None)
    off = expose(bg, sen, rng)
    return on, off, np.sqrt(c) / sen.gain_e_per_dn


def test_ground_truth_reference_is_the_expected_centroid(expected_stripe):
    # at 1 m, 20° yaw the fan-centre projection and the beam's image centroid agree; the tables
    # in docs/stripe_detectors.md rest on this
    _, _, _, ref, u_gt, _ = expected_stripe
    assert np.sqrt(np.mean((u_gt - ref) ** 2)) < 0.002


def test_best_detector_reaches_0_05_px_at_good_snr_without_speckle(expected_stripe):
    dev, L, rows, ref, _, peak_e = expected_stripe
    rms, bias = {}, {}
    errs = {k: [] for k in DETECTORS}
    for r in range(2):
        on, off, sigma_dn = expose_at_snr(dev, L, rows, peak_e, 50.0, np.random.default_rng([7, r]))
        for name, kw in DETECTORS.items():
            p = detect_stripe(on, off, threshold_dn=3 * sigma_dn, noise_dn=sigma_dn, saturation_dn=dev.sensor.max_dn,
                              **kw)
            assert p.valid[rows].all() and not p.flagged(QUALITY_SATURATED)[rows].any()
            assert not p.flagged(QUALITY_LOW_SNR)[rows].any()
            errs[name].append(p.u_px[rows] - ref)
    for name, e in errs.items():
        e = np.concatenate(e)
        rms[name], bias[name] = float(np.sqrt(np.mean(e ** 2))), float(np.mean(e))
        assert abs(bias[name]) < BIAS_BOUND_PX, (name, bias[name])
        assert rms[name] < 0.1, (name, rms[name])
    best = min(rms, key=rms.get)
    assert rms[best] <= 0.05, rms


def test_low_snr_rows_are_flagged(expected_stripe):
    dev, L, rows, _, _, peak_e = expected_stripe
    on, off, sigma_dn = expose_at_snr(dev, L, rows, peak_e, 6.0, np.random.default_rng(3))
    p = detect_stripe(on, off, threshold_dn=3 * sigma_dn, noise_dn=sigma_dn, min_snr=10.0, method="blais_rioux")
    v = p.valid[rows]
    assert v.mean() > 0.8
    # SNR 6 < 10: flagged wherever detected (the detected peak includes the noise, so a few
    # rows may reach 10 σ)
    assert p.flagged(QUALITY_LOW_SNR)[rows][v].mean() > 0.95


def test_speckle_bounds_every_detector(expected_stripe):
    """DESIGN §2: with the default image formation (speckle) no detector beats ~0.1 px at 1 m."""
    dev = expected_stripe[0]
    vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=20.0))
    f = vs.render_at_angle(1.0, rng=np.random.default_rng(1))
    off = vs.render_at_angle(1.0, laser=False, rng=np.random.default_rng(2))
    H = dev.camera.height_px
    sel = (np.abs(f.gt.rows - H / 2) < H / 4) & (f.gt.n_crossings == 1)
    rows, u = f.gt.rows[sel], f.gt.u_px[sel]
    for name, kw in DETECTORS.items():
        p = detect_stripe(f.image, off.image, threshold_dn=8.0, **kw)
        e = p.u_px[rows] - u
        assert p.valid[rows].all()
        assert 0.08 < np.sqrt(np.mean(e ** 2)) < 0.5, (name, np.sqrt(np.mean(e ** 2)))
