"""Stripe detectors (`ulscal.laser.peaks`) on analytic rows: exactness, bias bounds, flags,
laser-off subtraction, multi-peak resolution, input checks.

The rows are rendered here, independently of the detectors: a Gaussian line integrated over
each pixel (``Φ`` differences), Poisson/Gaussian noise from NumPy.
"""

import numpy as np
import pytest
from scipy.special import ndtr

from ulscal.errors import ShapeError
from ulscal.laser import peaks
from ulscal.laser.peaks import (
    QUALITY_EDGE,
    QUALITY_LOW_SNR,
    QUALITY_MULTI_PEAK,
    QUALITY_SATURATED,
    QUALITY_VALID,
    QUALITY_WIDE,
    StripeProfile,
    detect_stripe,
    estimate_noise_dn,
)

W = 96


def gaussian_rows(u_px, sigma_px, peak, width=W, *, point_sampled=False):
    """Rows (H, width) holding one Gaussian line each, centred at ``u_px`` (H,), whose brightest
    pixel is ``peak``; integrated over the pixel unless ``point_sampled``."""
    u = np.asarray(u_px, dtype=float)[:, None]
    s = np.broadcast_to(np.asarray(sigma_px, dtype=float), u.shape[:1])[:, None]
    x = np.arange(width, dtype=float)[None, :]
    if point_sampled:
        g = np.exp(-0.5 * ((x - u) / s) ** 2)
    else:
        g = ndtr((x + 0.5 - u) / s) - ndtr((x - 0.5 - u) / s)
    return np.asarray(peak, dtype=float).reshape(-1, 1) * g / g.max(axis=1, keepdims=True)


PHASES = 40.0 + np.linspace(-0.495, 0.495, 100)   # symmetric about the pixel centre

# Largest |error| (px) over all sub-pixel phases of a noise-free, pixel-integrated Gaussian line of
# σ = 1 px (docs/stripe_detectors.md, "systematic error"); measured 0.0000, 0.0001, 0.044, 0.018,
# 0.012, 0.027, 0.0046.
NOISE_FREE_BIAS_BOUND_PX = {
    ("cog", 5, 4, 0.0): 0.002,
    ("gaussian", 5, 4, 0.0): 0.002,
    ("parabolic", 5, 4, 0.0): 0.06,
    ("blais_rioux", 5, 4, 0.0): 0.025,
    ("blais_rioux", 5, 8, 0.0): 0.02,
    ("cog", 5, 4, 0.1): 0.035,
    ("cog", 3, 4, 0.0): 0.008,
}


def test_quality_bits_agree_with_the_wire_format():
    from ulscal.protocol import profile

    for name in ("VALID", "SATURATED", "MULTI_PEAK", "LOW_SNR", "WIDE", "EDGE"):
        assert getattr(peaks, f"QUALITY_{name}") == getattr(profile, name), name
    bits = [QUALITY_VALID, QUALITY_SATURATED, QUALITY_MULTI_PEAK, QUALITY_LOW_SNR, QUALITY_WIDE, QUALITY_EDGE]
    assert bits == [1, 2, 4, 8, 16, 32]


def test_gaussian_three_point_is_exact_on_a_sampled_gaussian():
    f = gaussian_rows(PHASES, 1.3, 500.0, point_sampled=True)
    p = detect_stripe(f, threshold_dn=1.0, method="gaussian")
    np.testing.assert_allclose(p.u_px, PHASES, atol=1e-9)


@pytest.mark.parametrize("key", list(NOISE_FREE_BIAS_BOUND_PX))
def test_noise_free_systematic_error_is_bounded(key):
    method, hw, order, floor = key
    f = gaussian_rows(PHASES, 1.0, 1000.0)
    p = detect_stripe(f, threshold_dn=1.0, method=method, half_window_px=hw, fir_order=order, cog_floor_frac=floor)
    assert p.valid.all()
    err = p.u_px - PHASES
    assert np.abs(err).max() <= NOISE_FREE_BIAS_BOUND_PX[key], (key, np.abs(err).max())
    # the error is an odd function of the phase (symmetric detector): no net shift
    assert abs(err.mean()) < 1e-6


def naive_row_estimates(row, hw, order):
    """Per-row reference implementations (plain Python loops) of CoG and Blais–Rioux."""
    k = int(np.argmax(row))
    s = np.clip(row, 0, None)
    num = den = 0.0
    for i in range(k - hw, k + hw + 1):
        num += s[i] * (i - k)
        den += s[i]
    cog = k + num / den
    n = order // 2

    def g(i):
        return sum(row[i + j] - row[i - j] for j in range(1, n + 1))

    if g(k) >= 0 > g(k + 1):
        br = k + g(k) / (g(k) - g(k + 1))
    elif g(k - 1) >= 0 > g(k):
        br = k - 1 + g(k - 1) / (g(k - 1) - g(k))
    else:
        br = np.nan
    return cog, br


@pytest.mark.parametrize("order", [4, 8])
def test_vectorised_detectors_match_a_per_row_loop(order):
    rng = np.random.default_rng(3)
    u = rng.uniform(20, 70, 64)
    f = gaussian_rows(u, rng.uniform(0.7, 2.0, 64), 200.0) + rng.normal(0, 2.0, (64, W))
    pc = detect_stripe(f, threshold_dn=5.0, method="cog", half_window_px=5)
    pb = detect_stripe(f, threshold_dn=5.0, method="blais_rioux", half_window_px=5, fir_order=order)
    ref = np.array([naive_row_estimates(r, 5, order) for r in f])
    np.testing.assert_allclose(pc.u_px, ref[:, 0], atol=1e-9)
    ok = np.isfinite(ref[:, 1])
    assert ok.mean() > 0.9
    np.testing.assert_allclose(pb.u_px[ok], ref[ok, 1], atol=1e-9)


def test_integer_and_float_frames_give_the_same_result():
    rng = np.random.default_rng(1)
    u = rng.uniform(20, 70, 50)
    on = np.clip(np.rint(gaussian_rows(u, 1.1, 180.0) + 20 + rng.normal(0, 1.5, (50, W))), 0, 255)
    off = np.clip(np.rint(20 + rng.normal(0, 1.5, (50, W))), 0, 255)
    res = []
    for dt in (np.uint8, np.uint16, np.int32, np.float32, np.float64):
        p = detect_stripe(on.astype(dt), off.astype(dt), threshold_dn=10.0, method="blais_rioux")
        res.append(p.u_px)
    for r in res[1:]:
        np.testing.assert_allclose(r, res[0], atol=1e-5)
    # uint8 subtraction must not wrap: a darker laser-on pixel is a negative signal, not 250 DN
    on8, off8 = on.astype(np.uint8), off.astype(np.uint8)
    off8[:, 5] = 255
    p = detect_stripe(on8, off8, threshold_dn=10.0, method="blais_rioux")
    np.testing.assert_allclose(p.u_px, res[0], atol=1e-5)


def test_inputs_are_not_modified_and_errors_are_typed():
    f = gaussian_rows(PHASES[:10], 1.0, 100.0).astype(np.float32)
    b = np.zeros_like(f)
    f0, b0 = f.copy(), b.copy()
    detect_stripe(f, b, max_peaks=3, threshold_dn=5.0)
    detect_stripe(f, None, max_peaks=3, threshold_dn=5.0)
    assert np.array_equal(f, f0) and np.array_equal(b, b0)
    with pytest.raises(ShapeError, match="2-D"):
        detect_stripe(f[None])
    with pytest.raises(ShapeError, match="background shape"):
        detect_stripe(f, b[:, :-1])
    with pytest.raises(ValueError, match="method"):
        detect_stripe(f, method="steger")
    with pytest.raises(ValueError, match="fir_order"):
        detect_stripe(f, method="blais_rioux", fir_order=6)
    with pytest.raises(ValueError, match="max_peaks"):
        detect_stripe(f, max_peaks=0)


def test_profile_is_backward_compatible():
    H = 7
    p = StripeProfile(np.zeros(H), np.array([1, 0, 1, 1, 0, 0, 1], bool), np.zeros(H), np.zeros(H),
                      np.array([1, 1, 0, 0, 0, 0, 0], bool))
    assert p.quality.dtype == np.uint8
    assert p.quality.tolist() == [3, 0, 1, 1, 0, 0, 1]
    assert p.alt_u_px.shape == (H, 0) and p.alt_peak_dn.shape == (H, 0)
    assert p.rows.tolist() == [0, 2, 3, 6]
    q = detect_stripe(gaussian_rows(PHASES, 1.0, 100.0))
    assert q.alt_u_px.shape == (PHASES.size, 0) and q.quality.shape == (PHASES.size,)


# ---------------------------------------------------------------------------------- flags
def test_low_snr_flag():
    rng = np.random.default_rng(7)
    H = 200
    sigma_dn = 2.0
    peak = np.where(np.arange(H) < 100, 12.0, 60.0)       # SNR 6 and 30
    f = gaussian_rows(np.full(H, 48.3), 1.0, peak) + rng.normal(0, sigma_dn, (H, W))
    p = detect_stripe(f, threshold_dn=6.0, noise_dn=sigma_dn, min_snr=10.0)
    low = p.flagged(QUALITY_LOW_SNR)
    assert p.valid[100:].all() and not low[100:].any()
    assert low[:100][p.valid[:100]].all() and p.valid[:100].mean() > 0.9
    # without a noise figure: peak < 2 × threshold
    p2 = detect_stripe(f, threshold_dn=10.0)
    assert p2.flagged(QUALITY_LOW_SNR)[100:].sum() == 0
    assert p2.flagged(QUALITY_LOW_SNR)[:100][p2.valid[:100]].all()
    # a flag is only ever set on valid rows
    assert np.all(p.quality[~p.valid] == 0)


def test_saturation_flag():
    H = 60
    u = np.linspace(30, 60, H)
    raw = gaussian_rows(u, 1.0, np.where(np.arange(H) % 2 == 0, 400.0, 150.0)) + 10.0
    img = np.clip(np.rint(raw), 0, 255).astype(np.uint8)
    p = detect_stripe(img, black_level_dn=10.0, threshold_dn=20.0, saturation_dn=255)
    sat = p.flagged(QUALITY_SATURATED)
    assert np.array_equal(sat, np.arange(H) % 2 == 0)
    assert np.array_equal(p.saturated, sat)
    assert np.abs(p.u_px - u)[~sat].max() < 0.05
    # without the sensor maximum nothing is flagged
    assert not detect_stripe(img, black_level_dn=10.0, threshold_dn=20.0).saturated.any()


def test_edge_flag():
    u = np.array([0.2, 2.0, 5.0, 6.0, 48.0, W - 7.0, W - 6.0, W - 2.0, W - 1.2])
    p = detect_stripe(gaussian_rows(u, 1.0, 100.0), threshold_dn=5.0, half_window_px=5)
    edge = p.flagged(QUALITY_EDGE)
    # the window k ± 5 includes column 0 or W − 1
    assert edge.tolist() == [True, True, True, False, False, False, True, True, True]
    assert p.valid.all()
    assert np.abs(p.u_px - u)[~edge].max() < 0.01


def test_wide_flag_and_width():
    sig = np.array([0.8, 1.0, 1.5, 2.6, 3.5])
    p = detect_stripe(gaussian_rows(np.full(5, 40.4), sig, 500.0), threshold_dn=5.0, half_window_px=8,
                      method="cog")
    # RMS width of a pixel-integrated Gaussian is √(σ² + 1/12)
    np.testing.assert_allclose(p.width_px[:4], np.sqrt(sig[:4] ** 2 + 1 / 12), rtol=0.03)
    # default limit half_window_px / 2.5 = 3.2 px
    assert p.flagged(QUALITY_WIDE).tolist() == [False, False, False, False, True]
    q = detect_stripe(gaussian_rows(np.full(5, 40.4), sig, 500.0), threshold_dn=5.0, max_width_px=1.2)
    assert q.flagged(QUALITY_WIDE).tolist() == [False, False, True, True, True]


# ------------------------------------------------------------------- laser-off subtraction
def textured_background(H, rng):
    """Ambient light on a surface with strong albedo edges (dark/bright steps at random columns)."""
    x = np.arange(W)
    edges = rng.uniform(35, 60, H)
    bright = np.where(x[None, :] > edges[:, None], 200.0, 20.0)          # 10:1 albedo step
    return bright * (1.0 + 0.3 * np.sin(x / 3.0))[None, :], edges


def test_laser_off_subtraction_removes_a_textured_background():
    rng = np.random.default_rng(11)
    H = 300
    bg_e, edges = textured_background(H, rng)
    u = edges + rng.uniform(-3.0, 3.0, H)                 # the stripe sits on the albedo edges
    laser = gaussian_rows(u, 1.0, 1600.0)
    on = rng.poisson(bg_e + laser).astype(float)
    off = rng.poisson(bg_e).astype(float)
    def to8(a):       # 8 e/DN, 8 bit, black level 4 DN
        return np.clip(np.rint(a / 8.0 + 4), 0, 255).astype(np.uint8)

    on8, off8 = to8(on), to8(off)
    assert on8.max() < 255
    # bias without subtraction, towards the bright side of the step (measured: 0.47, 0.027, 0.071)
    min_bias_without = {"cog": 0.3, "gaussian": 0.015, "blais_rioux": 0.04}
    # with it: the CoG of the signal clipped at 0 keeps a small bias where the background noise
    # differs on the two sides of the stripe (clipped noise is not zero-mean; measured 0.011-0.016)
    max_bias_with = {"cog": 0.03, "gaussian": 0.01, "blais_rioux": 0.01}
    for method in ("cog", "gaussian", "blais_rioux"):
        with_sub = detect_stripe(on8, off8, threshold_dn=15.0, method=method)
        err = with_sub.u_px - u
        assert with_sub.valid.all()
        assert np.sqrt(np.mean(err ** 2)) < 0.05, (method, np.sqrt(np.mean(err ** 2)))
        assert abs(err.mean()) < max_bias_with[method], (method, err.mean())
        without = detect_stripe(on8, black_level_dn=4.0, threshold_dn=15.0, method=method)
        e2 = without.u_px - u
        assert e2.mean() > min_bias_without[method], (method, e2.mean())


# ------------------------------------------------------------------------------ multi-peak
def two_stripe_frame(rng, H=240):
    v = np.arange(H)
    u_true = 30.0 + 0.05 * v + 2.0 * np.sin(v / 40.0)
    u_refl = u_true + 35.0 + 0.02 * v                          # a reflection off the port
    amp_true = np.full(H, 200.0)
    amp_refl = np.zeros(H)
    amp_refl[40:60] = 110.0            # weaker reflection
    amp_refl[100:112] = 320.0          # brighter than the stripe, on an isolated run of rows
    amp_refl[170:176] = 260.0          # another short bright run
    img = gaussian_rows(u_true, 1.0, amp_true) + gaussian_rows(u_refl, 1.3, np.maximum(amp_refl, 1e-9))
    img += rng.normal(0.0, 2.0, img.shape)
    return img, u_true, u_refl, amp_refl


def test_continuity_picks_the_true_stripe_over_a_brighter_reflection():
    rng = np.random.default_rng(21)
    img, u_true, u_refl, amp_refl = two_stripe_frame(rng)
    bright = amp_refl > 200
    has_refl = amp_refl > 0
    single = detect_stripe(img, threshold_dn=20.0, method="cog")
    # the strongest pixel alone takes the reflection where it is brighter …
    assert np.all(np.abs(single.u_px[bright] - u_refl[bright]) < 0.2)
    p = detect_stripe(img, threshold_dn=20.0, method="cog", max_peaks=2)
    # … continuity with the neighbouring rows keeps the true stripe
    assert np.abs(p.u_px - u_true).max() < 0.2
    assert p.alt_u_px.shape == (img.shape[0], 1)
    # the reflection is kept as the alternate and the rows flagged
    multi = p.flagged(QUALITY_MULTI_PEAK)
    assert np.array_equal(multi, has_refl)
    assert np.abs(p.alt_u_px[has_refl, 0] - u_refl[has_refl]).max() < 0.2
    np.testing.assert_allclose(p.alt_peak_dn[has_refl, 0], amp_refl[has_refl], rtol=0.1)
    assert np.all(p.alt_peak_dn[~has_refl] == 0) and np.all(p.alt_u_px[~has_refl] == 0)
    assert np.all(np.isfinite(p.alt_u_px))
    # the primary's peak is the true stripe's
    np.testing.assert_allclose(p.peak_dn[bright], 200.0, rtol=0.1)
    # with K = 3 there is no third peak: the extra column stays empty
    p3 = detect_stripe(img, threshold_dn=20.0, method="cog", max_peaks=3)
    np.testing.assert_allclose(p3.u_px, p.u_px)
    assert np.all(p3.alt_peak_dn[:, 1] == 0)


def test_without_unambiguous_neighbours_the_strongest_wins():
    rng = np.random.default_rng(5)
    img, u_true, u_refl, _ = two_stripe_frame(rng)
    amp = np.full(img.shape[0], 320.0)
    img2 = gaussian_rows(u_true, 1.0, 200.0) + gaussian_rows(u_refl, 1.3, amp) + rng.normal(0, 2.0, img.shape)
    p = detect_stripe(img2, threshold_dn=20.0, method="cog", max_peaks=2)
    assert np.abs(p.u_px - u_refl).max() < 0.2
    assert np.abs(p.alt_u_px[:, 0] - u_true).max() < 0.2
    assert p.flagged(QUALITY_MULTI_PEAK).all()


def test_a_broad_stripe_is_one_peak_not_two():
    rng = np.random.default_rng(9)
    H = 400
    img = gaussian_rows(np.full(H, 48.0) + rng.uniform(-0.5, 0.5, H), 6.0, 300.0) + rng.normal(0, 8.0, (H, W))
    p = detect_stripe(img, threshold_dn=20.0, max_peaks=3, method="cog", half_window_px=5)
    assert p.valid.all()
    assert p.flagged(QUALITY_MULTI_PEAK).mean() < 0.02
    # with the dip test disabled the shoulders would be taken for peaks
    q = detect_stripe(img, threshold_dn=20.0, max_peaks=3, method="cog", half_window_px=5, dip_frac=1e9)
    assert q.flagged(QUALITY_MULTI_PEAK).mean() > 0.2


def test_weak_alternates_below_the_ratio_are_ignored():
    rng = np.random.default_rng(2)
    H = 50
    u = np.full(H, 30.2)
    img = gaussian_rows(u, 1.0, 300.0) + gaussian_rows(u + 30, 1.0, 20.0) + rng.normal(0, 0.5, (H, W))
    p = detect_stripe(img, threshold_dn=10.0, max_peaks=2, alt_min_ratio=0.1)
    assert not p.flagged(QUALITY_MULTI_PEAK).any()
    p = detect_stripe(img, threshold_dn=10.0, max_peaks=2, alt_min_ratio=0.05)
    assert p.flagged(QUALITY_MULTI_PEAK).all()


# --------------------------------------------------------------------------- noise figure
def test_estimate_noise_dn():
    rng = np.random.default_rng(4)
    H = 240
    bg, _ = textured_background(H, rng)
    stripe = gaussian_rows(rng.uniform(20, 70, H), 1.0, 200.0)
    on = bg + stripe + rng.normal(0, 3.0, (H, W))
    off = bg + rng.normal(0, 3.0, (H, W))
    assert estimate_noise_dn(on, off) == pytest.approx(3.0 * np.sqrt(2), rel=0.06)
    # quantised data with sub-DN noise (a MAD would give 0)
    q_on = np.rint(10.3 + rng.normal(0, 0.5, (H, W)))
    assert estimate_noise_dn(q_on) == pytest.approx(np.sqrt(0.25 + 1 / 12), rel=0.12)
    with pytest.raises(ShapeError):
        estimate_noise_dn(on, off[:, 1:])
