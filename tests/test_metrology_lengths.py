"""Table-1 lengths (boss-centre distances) from line scans: accuracy, honest uncertainty, and the
edge model's behaviour where the truth is known exactly (simulated scans, seeded noise)."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from ulscal.geometry.transforms import apply_points
from ulscal.jigs.models import load_jig
from ulscal.metrology.bosses import measure_boss, profile_fan_planes
from ulscal.metrology.features import MeasurementContext, measure_features
from ulscal.metrology.synthetic import simulate_jig_scan



@lru_cache(maxsize=None)
def _jig():
    return load_jig("test_jig")


def _lengths():
    return [f.name for f in _jig().features if f.kind == "length"]


def _measure(scan, names):
    T = scan.T_jig_body
    c = scan.cloud
    ctx = MeasurementContext(apply_points(T, c["xyz"]), c.get("sigma_m"), c.get("frame"), T[:3, 3], _jig(),
                             axis_jig=T[:3, 2])
    return {f.name: f for f in measure_features(ctx, names)}, ctx


@lru_cache(maxsize=None)
def _fine(seed):
    # the recommended demo scan: 0.054° steps (3 motor steps), only the two boss plates' sectors
    near = simulate_jig_scan(_jig(), seed=seed, step_deg=0.054, sector_deg=(-79.0, -25.0))
    far = simulate_jig_scan(_jig(), seed=100 + seed, step_deg=0.054, sector_deg=(45.0, 75.0))
    names = _lengths()
    a, _ = _measure(near, [n for n in names if "near" in n])
    b, _ = _measure(far, [n for n in names if "far" in n])
    return {**a, **b}


def test_every_table1_length_within_1mm_and_its_uncertainty():
    """Acceptance 2 (metrology side) on simulated uls100 scans at the recommended 0.054° step:
    |deviation| ≤ 1 mm for all 12 lengths, near and far, and the deviations are covered by the
    stated uncertainties (≈ 95 % within k = 2 over 3 scans, and not grossly conservative)."""
    z = []
    for seed in (1, 2, 3):
        res = _fine(seed)
        assert set(res) == set(_lengths())
        for name, f in res.items():
            assert f.measured is not None, (name, f.message)
            assert abs(f.deviation) <= 1.0, (seed, name, f.deviation)
            assert f.passed and f.decision in ("conforms", "undecided")
            assert 0.005 < f.u_std < 0.8, (name, f.u_std)
            z.append(f.deviation / f.u_std)
    z = np.asarray(z)
    frac = np.mean(np.abs(z) <= 2.0)
    rms = float(np.sqrt(np.mean(z ** 2)))
    print(f"lengths: {z.size} deviations, {frac:.1%} within 2u, z RMS {rms:.2f}, max |z| {np.abs(z).max():.2f}")
    assert frac >= 0.85 and 0.5 <= rms <= 1.5 and np.abs(z).max() < 4.0


def test_report_keys_of_a_length():
    f = _fine(1)["L_far_V2"]
    d = f.to_dict()
    for k in ("nominal_mm", "measured_mm", "deviation_mm", "tolerance_mm", "uncertainty_mm", "pass", "n_points",
              "fit_rms_mm", "decision_iso14253_1"):
        assert k in d, k
    assert d["deviation_mm"] == pytest.approx(d["measured_mm"] - d["nominal_mm"])
    assert d["uncertainty_mm"] == pytest.approx(2 * d["u_std_mm"])
    bosses = d["details"]["bosses"]
    assert set(bosses) == {"splate_boss_r1_c1", "splate_boss_r2_c1"}
    b = bosses["splate_boss_r2_c1"]
    assert b["ok"] and set(b["edges"]) == {"+x", "-x", "+y", "-y"}
    assert 8.5 < b["height_mm"] < 11.5 and 0.5 < b["noise_scale"] < 1.5
    # the lit bottom wall (+y of a sloped-plate boss) is seen and fixes that edge
    assert b["edges"]["+y"]["n_wall_points"] >= 4


def test_coarse_step_is_quantisation_limited_but_honest():
    """At the demo's coarser 0.2° step a far boss is sampled every 3.5 mm across the profiles:
    the deviations grow, and so do the stated uncertainties (no overconfidence)."""
    scan = simulate_jig_scan(_jig(), seed=5, step_deg=0.2, sector_deg=(45.0, 75.0))
    res, _ = _measure(scan, [n for n in _lengths() if "far" in n])
    fine = _fine(1)
    for name, f in res.items():
        assert f.measured is not None
        assert abs(f.deviation) <= 3.0 * f.u_std + 0.05, (name, f.deviation, f.u_std)
    assert np.mean([f.u_std for f in res.values()]) > 1.5 * np.mean([fine[n].u_std for n in res])


def test_noise_free_scan_edges_exact_where_walls_are_lit():
    """Without noise the step model is exact: a lit side wall fixes its edge to ~µm, a bracketed
    edge lies inside its bracket (|offset| ≤ 2σ), every centre within 3σ of the truth."""
    jig = _jig()
    scan = simulate_jig_scan(jig, seed=9, step_deg=0.1, sector_deg=(-79.0, -25.0), noise=False)
    T = scan.T_jig_body
    p = apply_points(T, scan.cloud["xyz"])
    fr = scan.cloud["frame"]
    pl = profile_fan_planes(p, fr, origin=T[:3, 3], axis=T[:3, 2])
    n_lit = 0
    for name in ("vplate_boss_r0_c0", "vplate_boss_r1_c1", "vplate_boss_r2_c2"):
        b = measure_boss(p, np.full(len(p), 2e-4), jig.object(name), origin_jig=T[:3, 3], axis_jig=T[:3, 2],
                         frame=fr, global_planes=pl)
        assert b.ok, b.message
        for e in b.edges.values():
            if e.n_wall_points >= 4:
                n_lit += 1
                assert abs(e.offset_mm) < 0.01, (name, e)
            else:
                assert abs(e.offset_mm) <= 2.0 * e.sigma_mm + 0.01, (name, e)
        err = b.centre_jig_m - b.centre_nominal_jig_m
        sig = np.sqrt(np.diag(b.centre_cov_m2))
        assert np.all(np.abs(err) <= 3 * sig + 1e-5), (name, err, sig)
    assert n_lit >= 4


def test_missing_boss_is_reported_not_guessed():
    """A scan that misses the sloped plate: its lengths are 'not measured' and fail, with the reason."""
    scan = simulate_jig_scan(_jig(), seed=4, step_deg=0.2, sector_deg=(-79.0, 40.0))
    res, _ = _measure(scan, ["L_far_H1", "L_near_H1"])
    assert res["L_near_H1"].measured is not None
    f = res["L_far_H1"]
    assert f.measured is None and f.passed is False and f.decision == "not measured"
    assert "splate_boss" in f.message and "points" in f.message
