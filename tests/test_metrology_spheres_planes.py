"""VDI/VDE 2634-2 figures (PS, PF, SD, F), plate faces and the sloped plate's inclination from
simulated scans: each recovers the truth within its stated uncertainty over seeds; the sphere
fit along the rays removes the bias a radial fit has for noise along the rays."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from ulscal.geometry.transforms import apply_points
from ulscal.jigs.models import load_jig
from ulscal.metrology.features import MeasurementContext, measure_features
from ulscal.metrology.fits import range_statistic, sphere_along_rays, sphere_with_covariance, trim_largest
from ulscal.metrology.synthetic import simulate_jig_scan


@lru_cache(maxsize=None)
def _jig():
    return load_jig("test_jig")


def _ctx(scan):
    T = scan.T_jig_body
    c = scan.cloud
    return MeasurementContext(apply_points(T, c["xyz"]), c["sigma_m"], c["frame"], T[:3, 3], _jig(), axis_jig=T[:3, 2])


def _cap(rng, n=800, R=0.025, dist=0.65, sigma=1e-3, along_rays=True):
    """A sphere cap seen from the origin, noise along the rays (or along the normals)."""
    C = np.array([dist, 0.0, 0.0])
    ang = np.arcsin(R / dist)
    u = rng.uniform(-1, 1, (4 * n, 2)) * ang
    d = np.column_stack([np.ones(4 * n), np.tan(u[:, 0]), np.tan(u[:, 1])])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = d @ C
    disc = b * b - (C @ C - R * R)
    ok = disc > 0
    d, b, disc = d[ok][:n], b[ok][:n], disc[ok][:n]
    p = (b - np.sqrt(disc))[:, None] * d
    nrm = (p - C) / R
    keep = -np.sum(nrm * d, axis=1) > np.cos(np.radians(85.0))
    p, d, nrm = p[keep], d[keep], nrm[keep]
    e = rng.normal(0.0, sigma, len(p))[:, None]
    return p + e * (d if along_rays else nrm), d, C, R


def test_sphere_fit_along_rays_is_unbiased_where_the_radial_fit_is_not():
    rng = np.random.default_rng(3)
    radial, ray, z = [], [], []
    for _ in range(30):
        q, d, C, R = _cap(rng)
        radial.append(2 * sphere_with_covariance(q, k_sigma=np.inf).radius_m - 2 * R)
        f = sphere_along_rays(q, d, np.full(len(q), 1e-3))
        ray.append(2 * f.radius_m - 2 * R)
        z.append((2 * f.radius_m - 2 * R) / (2 * f.radius_sigma_m))
    radial, ray = np.array(radial) * 1e3, np.array(ray) * 1e3
    assert radial.mean() < -0.15                          # the radial fit shrinks the cap (≈ −0.24 mm)
    assert abs(ray.mean()) < 3 * ray.std() / np.sqrt(ray.size) + 0.01
    assert 0.6 < np.sqrt(np.mean(np.square(z))) < 1.4
    # without noise both are exact
    q, d, C, R = _cap(rng, sigma=0.0)
    for f in (sphere_with_covariance(q, k_sigma=np.inf), sphere_along_rays(q, d)):
        assert f.radius_m == pytest.approx(R, abs=1e-9) and np.allclose(f.center, C, atol=1e-9)
    assert not sphere_along_rays(q[:10], d[:10])             # too few points: a falsy failure


def test_range_statistic_trims_and_predicts_pure_noise():
    rng = np.random.default_rng(0)
    r = rng.normal(0, 1e-3, 2000)
    r[:3] = [0.02, -0.03, 0.025]                           # three gross outliers
    keep = trim_largest(r, 0.003)
    assert keep.sum() == 2000 - 6 and not keep[:3].any()
    val, sig, noise_only = range_statistic(r, fraction=0.003)
    assert val < 0.008 and abs(val - noise_only) < 4 * sig and 0 < sig < 1e-3
    val2, _, _ = range_statistic(r, fraction=0.0)
    assert val2 == pytest.approx(0.055)


@lru_cache(maxsize=None)
def _sphere_runs():
    out = []
    for seed in range(8):
        scan = simulate_jig_scan(_jig(), seed=seed, step_deg=0.2, sector_deg=(5.0, 35.0))
        out.append({f.name: f for f in measure_features(_ctx(scan), ["PS", "PF", "SD"])})
    return out


def test_ps_sd_pf_recover_the_truth_within_their_uncertainty():
    z = {"PS": [], "SD": [], "PF": []}
    for res in _sphere_runs():
        for name in ("PS", "SD"):
            f = res[name]
            assert f.measured is not None and f.passed, (name, f.message)
            z[name].append(f.deviation / f.u_std)
        pf = res["PF"]
        # PF of a perfect sphere is the range of the noise: compare with what pure noise gives
        z["PF"].append((pf.measured - pf.nominal - pf.details["expected_noise_only_mm"]) / pf.u_std)
        assert pf.passed and 2.0 < pf.measured < 6.0
        assert pf.n_points > 500 and 0.3 < pf.fit_rms_mm < 1.0
        assert res["PS"].details["excluded_objects"] == ["sphere_stem"]
        assert res["SD"].details["spheres"]["bar_sphere_a"]["excluded_objects"] == ["bar_tube"]
    for name, v in z.items():
        v = np.asarray(v)
        assert np.all(np.abs(v) < 3.5), (name, v)
        assert 0.3 < np.sqrt(np.mean(v ** 2)) < 1.6, (name, v)


def test_stem_points_are_kept_out_of_the_sphere():
    res = _sphere_runs()[0]
    ps = res["PS"].details
    assert ps["n_selected"] >= 500
    # a fit that swallowed stem points would come out well off the certified diameter
    assert abs(res["PS"].deviation) < 0.5


def test_flatness_plane_faces_and_inclination():
    scan = simulate_jig_scan(_jig(), seed=4, step_deg=0.2, sector_deg=(-25.0, 5.0))
    f = {x.name: x for x in measure_features(_ctx(scan), ["F"])}["F"]
    assert f.n_points > 10000 and f.form
    # F of a flat plate is the noise range: agrees with the pure-noise expectation
    assert abs(f.measured - f.nominal - f.details["expected_noise_only_mm"]) < 4 * f.u_std + 0.1
    assert f.details["tilt_from_model_deg"] < 0.05
    scan = simulate_jig_scan(_jig(), seed=5, step_deg=0.2, sector_deg=(45.0, 75.0))
    res = {x.name: x for x in measure_features(_ctx(scan), ["splate_face", "splate_inclination"])}
    face, inc = res["splate_face"], res["splate_inclination"]
    assert face.passed is None and face.unit is None and face.n_points > 5000
    assert face.details["tilt_from_model_deg"] < 0.1
    assert inc.unit == "deg" and abs(inc.deviation) <= 3 * inc.u_std + 0.005, (inc.deviation, inc.u_std)
    d = inc.to_dict()
    assert {"nominal_deg", "measured_deg", "deviation_deg", "tolerance_deg", "uncertainty_deg"} <= set(d)


def test_gross_outliers_do_not_move_the_spheres():
    """2 % of the points thrown ±0.2 m along their rays (reflections, fish): the band selection
    and the robust location keep PS and SD on the truth."""
    scan = simulate_jig_scan(_jig(), seed=11, step_deg=0.2, sector_deg=(5.0, 35.0), outlier_fraction=0.02)
    res = {f.name: f for f in measure_features(_ctx(scan), ["PS", "SD"])}
    for name in ("PS", "SD"):
        f = res[name]
        assert f.measured is not None and abs(f.deviation) <= 3.5 * f.u_std + 0.05, (name, f.deviation, f.u_std)


def test_stripe_end_rows_are_left_out_of_the_sphere_fits():
    """The rows at the ends of each stripe segment pulled 6 mm toward the scanner (what the
    blurred tail past a sphere's limb reads on rendered frames): with the image rows known,
    the fit leaves them out and PS stays on the truth; without, it reads large."""
    scan = simulate_jig_scan(_jig(), seed=2, step_deg=0.2, sector_deg=(5.0, 35.0))
    T, c = scan.T_jig_body, scan.cloud
    from ulscal.metrology.features import stripe_end_points

    xyz = c["xyz"].copy()
    end = stripe_end_points(c["frame"], c["row_px"], xyz)
    ray = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    xyz[end] -= 0.006 * ray[end]
    p_jig = apply_points(T, xyz)
    args = (p_jig, c["sigma_m"], c["frame"], T[:3, 3], _jig())
    with_rows = MeasurementContext(*args, axis_jig=T[:3, 2], row_px=c["row_px"])
    without = MeasurementContext(*args, axis_jig=T[:3, 2])
    ps = {f.name: f for f in measure_features(with_rows, ["PS"])}["PS"]
    ps0 = {f.name: f for f in measure_features(without, ["PS"])}["PS"]
    assert ps.details["n_stripe_end_points_left_out"] > 20 and ps0.details["n_stripe_end_points_left_out"] == 0
    assert abs(ps.deviation) <= 3 * ps.u_std
    assert ps0.deviation > ps.deviation + 3 * ps.u_std


def test_range_statistic_takes_only_the_real_heterogeneity_of_the_scales():
    """Per-point σ estimates carry estimation noise: at face value it passes for heterogeneity
    and predicts too wide a range; fitted to the residuals, the prediction holds — and real
    heterogeneity (σ varying ×3 over the points) is still kept."""
    rng = np.random.default_rng(7)
    n = 20000
    vals, face, fitted = [], [], []
    for _ in range(6):
        r = rng.normal(0, 1e-3, n)                                   # homogeneous noise …
        noisy_scales = 1e-3 * rng.lognormal(0.0, 0.35, n)            # … with noisy estimates of it
        v, sig, no = range_statistic(r, fraction=0.003, scales=noisy_scales)
        sc_face = noisy_scales * np.sqrt(np.mean(r**2) / np.mean(noisy_scales**2))
        sims = rng.normal(0, 1, (100, n)) * sc_face
        k = int(0.003 * n)
        face.append(np.mean([np.ptp(np.sort(x)[k // 2: n - k // 2]) for x in sims]))
        vals.append(v)
        fitted.append((v - no) / sig)
    assert np.mean(face) > np.mean(vals) + 0.5e-3                 # face value: too wide
    assert np.sqrt(np.mean(np.square(fitted))) < 2.0               # fitted: agrees
    s_true = 1e-3 * np.linspace(0.5, 1.5, n)
    r = rng.normal(0, 1, n) * s_true
    v, sig, no = range_statistic(r, fraction=0.003, scales=s_true)
    v0, sig0, no0 = range_statistic(r, fraction=0.003)
    assert abs(v - no) < 3 * sig and abs(no - no0) > 3 * sig        # real heterogeneity kept
