"""Corner features from MSIS beams (seed 000; docs/msis_corners.md): segmentation, despiking, the
paper's sliding-window detector and the refined one, covariance (NEES), matching across
revolutions, the real MiniKing recording, and ``ulscal msis corners``.

Synthetic beams come from `tests/_msis_forward.py` (rays of a polygonal basin, forward geometry,
nothing of the code under test); the figures the tests assert are in docs/msis_corners.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from _msis_forward import polygon_angles, render
from _shared_data import shared_path
from ulscal.geometry.line2d import (fit_line_2d, fit_line_2d_ransac, intersect_lines_2d, line_2d_param_cov,
                                    line_2d_param_jacobian)
from ulscal.geometry.se2 import ominus, oplus_point
from ulscal.msis.beams import Beams, MsisError, SonarInfo
from ulscal.msis.corners import (CHI2_2DOF_95, MAP_MODEL_SIGMA_M, PIPELINE_PRESETS, CornerError, build_corner_map, corner_params,
                                 detect_corners, detect_scan_corners, match_corners, run_corners, scan_points)
from ulscal.geometry.se2 import oplus_point_jacobians
from ulscal.msis.poses import PoseCoverageError, PoseError, Poses
from ulscal.msis.segment import (DespikeParams, SegmentError, despike_returns, estimate_thresholds, segment,
                                 segment_params)

FULL = "data/real/msis_miniking/full_sonar_scan_2015-05-26-11-38-04.bag"
NARROW = "data/real/msis_miniking/narrow_sonar_scan_2015-05-26-11-41-49.bag"
POOL = np.array([[-7.5, -7.5], [7.5, -7.5], [7.5, 7.5], [-7.5, 7.5]])
#: Corners of 90°, 90°, 53° and 127°: two inside seed 000's band, two outside.
ROOM = np.array([[-6.0, -5.0], [8.0, -5.0], [-1.0, 7.0], [-6.0, 7.0]])


def _pose(seed):
    rng = np.random.default_rng(100 + seed)
    return (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))


def _truth_in_frame(r, pts):
    """True corners in the frame of `pts` (static: the sonar's)."""
    return oplus_point(ominus(r.x_world_sonar[0]), r.corners_world)


def _score(pairs_cs_truth, band=(70.0, 120.0), max_range_m=13.2, tol_m=0.3):
    """recall, ghosts, position errors (m), angle errors (deg), NEES over (CornerSet, truth xy, angles)."""
    found = total = ghosts = outside = 0
    err, aerr, nees = [], [], []
    for cs, T, A in pairs_cs_truth:
        inband = (np.degrees(A) >= band[0]) & (np.degrees(A) <= band[1])
        vis = inband & (np.hypot(*T.T) < max_range_m)
        total += int(vis.sum())
        used = set()
        for k in range(len(cs)):
            d = np.hypot(*(T - cs.xy_m[k]).T)
            j = int(np.argmin(d))
            if d[j] < tol_m and j not in used:
                used.add(j)
                found += int(vis[j])
                outside += int(not inband[j])
                e = cs.xy_m[k] - T[j]
                err.append(float(np.hypot(*e)))
                aerr.append(math.degrees(cs.angle_rad[k] - A[j]))
                nees.append(float(e @ np.linalg.solve(cs.cov_m2[k], e)))
            else:
                ghosts += 1
    return dict(recall=found / max(total, 1), total=total, ghosts=ghosts, outside=outside, err=np.array(err),
                aerr=np.array(aerr), nees=np.array(nees))


@pytest.fixture(scope="module")
def full_scan():
    from ulscal.msis.recording import open_recording

    return open_recording(shared_path(FULL))


@pytest.fixture(scope="module")
def full_run(full_scan):
    return run_corners(full_scan, "adaptive")


# ------------------------------------------------------------------------------------------ geometry
def test_line_fit_jacobian_and_covariance_match_finite_differences_and_monte_carlo():
    rng = np.random.default_rng(0)
    t = np.linspace(-1.0, 1.5, 15)
    p0 = np.stack([2.0 + 0.8 * t, -1.0 + 0.6 * t], -1) + rng.normal(0, 0.01, (15, 2))
    fit = fit_line_2d(p0)
    J = line_2d_param_jacobian(fit, p0)
    eps = 1e-7
    for j in (0, 7, 14):
        for a in range(2):
            q = p0.copy()
            q[j, a] += eps
            f2 = fit_line_2d(q)
            dphi = math.remainder(f2.phi_rad - fit.phi_rad, 2 * math.pi)
            assert dphi / eps == pytest.approx(J[j, 0, a], rel=1e-4, abs=1e-6)
            assert (f2.offset_m - fit.offset_m) / eps == pytest.approx(J[j, 1, a], rel=1e-4, abs=1e-6)
    # propagated covariance of (φ, d) against 4000 noisy fits
    C = np.tile(np.array([[0.02 ** 2, 0.0], [0.0, 0.005 ** 2]]), (15, 1, 1))
    S = line_2d_param_cov(fit, p0, C)
    draws = []
    for _ in range(4000):
        f2 = fit_line_2d(p0 + rng.normal(0, 1, (15, 2)) * [0.02, 0.005])
        draws.append([math.remainder(f2.phi_rad - fit.phi_rad, 2 * math.pi), f2.offset_m - fit.offset_m])
    emp = np.cov(np.array(draws).T)
    assert np.allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(S)), rtol=0.06)


def test_line_intersection_and_its_jacobian():
    p, J, ok = intersect_lines_2d(0.3, 2.0, 1.9, -1.0)
    na, nb = np.array([math.cos(0.3), math.sin(0.3)]), np.array([math.cos(1.9), math.sin(1.9)])
    assert ok and p @ na == pytest.approx(2.0) and p @ nb == pytest.approx(-1.0)
    x0 = np.array([0.3, 2.0, 1.9, -1.0])
    for k in range(4):
        x = x0.copy()
        x[k] += 1e-7
        p2, _, _ = intersect_lines_2d(*x)
        assert np.allclose((p2 - p) / 1e-7, J[:, k], atol=1e-5)
    _, _, ok = intersect_lines_2d(0.3, 1.0, 0.3 + 1e-12, 2.0)
    assert not ok


def test_exhaustive_line_consensus_ignores_outliers_and_fails_falsy():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 3, 20)
    p = np.stack([x, 0.5 * x + 1.0], -1) + rng.normal(0, 0.01, (20, 2))
    p[[3, 11]] += [0.0, 0.8]
    fit = fit_line_2d_ransac(p, 0.05)
    assert fit and fit.n_inliers == 18 and not fit.inlier_mask[3] and not fit.inlier_mask[11]
    assert abs(fit.direction[1] / fit.direction[0] - 0.5) < 0.01
    assert not fit_line_2d_ransac(p[:2], 0.05)              # too few: falsy, with a message
    assert "coincide" in fit_line_2d(np.ones((4, 2))).message


# ------------------------------------------------------------------------------------------ segmentation
def test_segmentation_of_the_real_miniking_scan_adaptive_keeps_few_bins_the_paper_most(full_scan):
    """Real MiniKing, turn 0 (400 beams × 200 bins, median 26 dB): seed 000's fixed 13/22 dB keep
    84 % / 66 % of the bins beyond its 2 m gate; the adaptive thresholds keep ≈ 11 % / 2 %."""
    turn = full_scan.select(slice(0, 400))
    paper = estimate_thresholds(turn, "paper")
    adaptive = estimate_thresholds(turn, "adaptive")
    assert paper.ringing_gate_m == 2.0 and paper.gate_source == "fixed"
    assert np.all(paper.noise_db == 13.0) and np.all(paper.object_db == 22.0)
    assert 0.80 < paper.fraction_above_noise < 0.88 and 0.60 < paper.fraction_above_object < 0.72
    assert adaptive.fraction_above_object < 0.05 and adaptive.fraction_above_noise < 0.2
    assert paper.fraction_above_object > 12 * adaptive.fraction_above_object
    # the ringing ends where the ring median falls to the near background: 0.75 m, not 2 m
    assert adaptive.gate_source == "recording" and 0.5 <= adaptive.ringing_gate_m <= 1.0
    assert "found from the recording" in adaptive.why
    ret = segment(turn, "adaptive")
    assert len(ret) == ret.beams_with_return and len(ret) > 0.8 * len(turn)   # one return a beam
    assert np.all(ret.range_m >= adaptive.ringing_gate_m)


def test_the_ringing_gate_is_found_where_the_synthetic_ringing_ends():
    r = render(POOL, x_world_sonar0=(1.0, -0.5, 0.3), ringing_m=1.2, seed=3)
    th = estimate_thresholds(r.beams, "adaptive")
    assert 0.9 < th.ringing_gate_m <= 1.3
    assert estimate_thresholds(r.beams, segment_params("adaptive", ringing_gate_m=2.0)).ringing_gate_m == 2.0


def test_local_maxima_give_several_returns_a_beam_with_a_minimum_separation():
    n, bins, dr = 60, 300, 0.05
    rng = np.random.default_rng(0)
    db = rng.uniform(0, 4, (n, bins))
    k = np.arange(n)
    near, far = 60 + k, 230 - k          # two walls, their ranges changing from beam to beam
    db[k, near] = 40.0
    db[k, near + 4] = 38.0               # within 0.5 m: the same return
    db[k[::2], far[::2]] = 30.0          # the far wall in every other beam
    b = Beams(time_s=np.arange(n) * 0.1, head_angle_rad=np.radians(np.arange(n) * 0.9),
              intensity=np.round(db * 255 / 80).astype(np.uint8), n_bins=bins, range_m=bins * dr, bin_length_m=dr,
              db_low=0.0, db_span=80.0, gain=0.5, ad_interval_s=float("nan"), info=SonarInfo())
    p = segment_params("adaptive", returns="local_maxima", range_at="peak", smooth_m=0.0, background="local",
                       min_separation_m=0.5)
    ret = segment(b, p)
    per_beam = np.bincount(ret.beam, minlength=n)
    assert np.all(per_beam[::2] == 2) and np.all(per_beam[1::2] == 1)
    assert np.allclose(ret.range_m[ret.rank == 0], (near + 0.5) * dr)
    assert np.allclose(ret.range_m[ret.rank == 1], (far[::2] + 0.5) * dr)
    assert len(segment(b, replace(p, max_returns=1))) == n


def test_walls_at_about_one_range_in_many_beams_are_still_objects():
    """A vehicle crossing the pool (0.3 m/s, 12 m a turn) sees walls at 9–11 m in many beams:
    they swell those rings' upper spread, which must not lift the object threshold above them
    (the spread is capped by the ring's lower spread, `segment`). Every beam whose axis meets a
    wall with a detectable echo keeps that wall as its return (measured: 99 %; 71 % with the
    uncapped spread, the object threshold at 26 dB over the background there)."""
    from ulscal.sim.msis import msis_preset, simulate_msis

    pre = msis_preset("micron", echo={"diffuse_db": -6.0})           # rough walls: visible at 45°
    for seed in range(2):
        res = simulate_msis("pool", pre, revolutions=1, seed=seed, trajectory="line", speed_m_s=0.3)
        prim = segment(res.beams, "adaptive").primary()
        wall = (res.hit_kind == 1) & res.detectable & (res.range_true_m > 2.5)
        got = np.zeros(len(res.beams), bool)
        got[prim.beam[np.abs(prim.range_m - res.range_true_m[prim.beam]) < 0.3]] = True
        assert wall.sum() > 300 and got[wall].mean() > 0.95, got[wall].mean()


def test_bad_segmentation_settings_and_beams_raise_typed_errors():
    with pytest.raises(SegmentError):
        segment_params("nonsense")
    with pytest.raises(SegmentError):
        segment_params("adaptive", returns="all")
    with pytest.raises(SegmentError):
        segment_params("paper", noise_db=30.0)            # object below noise
    with pytest.raises(MsisError):
        segment(render(POOL, n_beams=20).beams.select(slice(0, 0)))


# ------------------------------------------------------------------------------------------ despiking
def test_despiking_drops_isolated_outliers_without_moving_or_dropping_corner_points():
    r = render(POOL, x_world_sonar0=(1.0, -0.5, 0.3), outliers=6, seed=1)
    ret = segment(r.beams, "adaptive")
    ds = despike_returns(ret, closed=True)
    prim = ret.primary()
    err = np.abs(prim.range_m - r.range_true_m[prim.beam])
    outlier = err > 0.3
    assert outlier.sum() >= 5
    assert np.all(~ds.kept[outlier])                       # every outlier dropped
    assert np.mean(ds.kept[~outlier]) > 0.985              # hardly a good point lost
    # the points next to each true corner (the kink of the range profile) are all kept
    pts = scan_points(r.beams, prim, closed=True)
    T = _truth_in_frame(r, pts)
    for t in T:
        near = np.argsort(np.hypot(*(pts.p_frame_m - t).T))[:3]
        assert np.all(ds.kept[near])
    assert np.array_equal(ds.returns.range_m, prim.range_m[ds.kept])   # nothing moved
    s = ds.summary()
    assert s["dropped_isolated"] + s["dropped_spikes"] == s["returns_in"] - s["kept"]
    with pytest.raises(SegmentError):
        DespikeParams(half_window=0)


def test_despiking_measured_effect_on_corners_fewer_ghosts_same_positions():
    """With 8 isolated outliers a turn, 25 turns (99 corners), the refined detector with and
    without despiking: recall 0.99 against 0.95 (an outlier inside a wall breaks its inliers), no
    ghosts either way, the same position RMS (0.110 / 0.112 m): despiking drops, it does not move."""
    rows = {}
    for name, dp in (("with", DespikeParams()), ("without", None)):
        pp = replace(PIPELINE_PRESETS["adaptive"], despike=dp)
        res = []
        for seed in range(25):
            r = render(POOL, x_world_sonar0=_pose(seed), outliers=8, seed=seed)
            sc = detect_scan_corners(r.beams, pp)
            res.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
        rows[name] = _score(res)
    w, wo = rows["with"], rows["without"]
    assert w["recall"] >= 0.97 and w["ghosts"] == 0
    assert w["recall"] > wo["recall"] and wo["ghosts"] >= w["ghosts"]
    # despiking does not move corners: their RMS errors agree within 1 cm
    assert abs(np.sqrt(np.mean(w["err"] ** 2)) - np.sqrt(np.mean(wo["err"] ** 2))) < 0.01
    assert np.sqrt(np.mean(w["err"] ** 2)) < 0.13


# ------------------------------------------------------------------------------------------ detector
def test_refined_detector_finds_the_pool_corners_with_their_angles():
    res = []
    for seed in range(30):
        r = render(POOL, x_world_sonar0=_pose(seed), outliers=3, seed=seed)
        sc = detect_scan_corners(r.beams, "adaptive")
        res.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
    s = _score(res)
    assert s["total"] >= 110
    assert s["recall"] >= 0.97 and s["ghosts"] == 0
    assert np.sqrt(np.mean(s["err"] ** 2)) < 0.12          # measured ≈ 0.10 m (σ_bearing ≈ β/4 at 10 m)
    assert np.sqrt(np.mean(s["aerr"] ** 2)) < 4.0          # measured ≈ 2.8°
    cs = res[0][0]
    assert np.all(~cs.convex)                              # seen from inside: concave
    # orientation: the bisector points from the corner into the pool, toward its centre
    T = res[0][1]
    for k in range(len(cs)):
        j = int(np.argmin(np.hypot(*(T - cs.xy_m[k]).T)))
        c_pool = oplus_point(ominus(_pose(0)), np.zeros(2))
        to_c = c_pool - T[j]
        assert math.degrees(abs(math.remainder(math.atan2(to_c[1], to_c[0]) - cs.orientation_rad[k], 2 * math.pi))) < 6


def test_only_corners_inside_the_70_120_band_are_reported():
    assert np.allclose(np.degrees(polygon_angles(ROOM)), [90.0, 53.13, 126.87, 90.0], atol=0.01)
    res = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        r = render(ROOM, x_world_sonar0=(rng.uniform(-3, 0), rng.uniform(-2, 2), rng.uniform(-3, 3)), seed=seed)
        sc = detect_scan_corners(r.beams, "adaptive")
        res.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
    s = _score(res)
    assert s["outside"] == 0 and s["ghosts"] == 0
    assert s["recall"] >= 0.95


def test_the_papers_literal_detector_against_the_refined_one():
    """Same 30 noisy turns: the literal detector (corner = the window's mid-point, every inner pair
    validated) finds fewer corners, less precisely, and its covariance (the point's own) is far too
    small. Even on noise-free beams of a pencil beam it misses some: the innermost pair, one step
    either side of a mid-point that is not exactly on the corner, sees up to ≈ 130° (measured: 9 of
    12 found); the refined detector finds all 12."""
    paper, refined = [], []
    for seed in range(30):
        r = render(POOL, x_world_sonar0=_pose(seed), outliers=3, seed=seed)
        for out, pre in ((paper, "paper"), (refined, "adaptive")):
            sc = detect_scan_corners(r.beams, pre)
            out.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
    sp, sr = _score(paper), _score(refined)
    assert sp["recall"] < 0.75 < 0.95 <= sr["recall"]
    assert np.sqrt(np.mean(sp["err"] ** 2)) > np.sqrt(np.mean(sr["err"] ** 2))
    assert np.mean(sp["nees"]) > 10 * np.mean(sr["nees"])
    clean = {"paper": [], "adaptive": []}
    for seed in range(3):
        r = render(POOL, x_world_sonar0=_pose(seed), beamwidth_deg=0.05, range_noise_m=0.0, speckle_db=0.0, seed=seed)
        for pre, out in clean.items():
            sc = detect_scan_corners(r.beams, pre)
            out.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
    cp, cr = _score(clean["paper"]), _score(clean["adaptive"])
    assert cp["total"] == cr["total"] == 12
    assert 0.5 <= cp["recall"] < 1.0 and cp["ghosts"] == 0
    assert cr["recall"] == 1.0 and cr["ghosts"] == 0 and np.sqrt(np.mean(cr["err"] ** 2)) < 0.03


def test_the_literal_detector_validates_every_inner_pair():
    """An L of points with one inner point pushed off: the outer pair alone passes, inward
    validation rejects the window (seed 000 §3.3)."""
    t = np.arange(1, 7) * 0.2
    P = np.concatenate([np.stack([5 - t[::-1], np.zeros(6)], -1), [[5.0, 0.0]], np.stack([5 + 0 * t, t], -1)])
    P = P + [0.0, -1.0]
    n = P.shape[0]
    b = Beams(time_s=np.arange(n) * 0.1, head_angle_rad=np.mod(np.arctan2(P[:, 1], P[:, 0]), 2 * np.pi),
              intensity=np.zeros((n, 10), np.uint8), n_bins=10, range_m=10.0, bin_length_m=1.0, db_low=0.0,
              db_span=80.0, gain=0.5, ad_interval_s=float("nan"))

    def pts_of(Q):
        from ulscal.msis.segment import Returns

        r, a = np.hypot(*Q.T), np.arctan2(Q[:, 1], Q[:, 0])
        th = estimate_thresholds(b, "paper")
        ret = Returns(beam=np.arange(n), bin=np.zeros(n, int), peak_bin=np.zeros(n, int), range_m=r, bearing_rad=a,
                      db=np.full(n, 30.0), excess_db=np.full(n, 8.0), time_s=b.time_s, rank=np.zeros(n, int),
                      n_beams=n, bin_length_m=1.0, thresholds=th)
        return scan_points(b, ret, closed=False)

    cs = detect_corners(pts_of(P), "paper")
    assert len(cs) == 1 and np.allclose(cs.xy_m[0], [5.0, -1.0]) and math.degrees(cs.angle_rad[0]) == pytest.approx(90)
    Q = P.copy()
    Q[5] += [0.0, 0.3]                                   # the pair (k−1, k+1) now makes ≈ 130°
    cs = detect_corners(pts_of(Q), "paper")
    assert len(cs) == 0 and "inner pair" in cs.why


def test_the_covariance_is_consistent_nees_about_two():
    """NEES of the refined corners on 40 noisy turns: mean ≈ 2 (χ² of 2 dof), 95 % of them
    within the 95 % ellipse."""
    res = []
    for seed in range(40):
        r = render(POOL, x_world_sonar0=_pose(seed), seed=seed)
        sc = detect_scan_corners(r.beams, "adaptive")
        res.append((sc.corners, _truth_in_frame(r, sc.points), r.angles_rad))
    s = _score(res)
    assert s["nees"].size >= 140
    assert 1.5 <= float(np.mean(s["nees"])) <= 2.5
    assert 0.88 <= float(np.mean(s["nees"] <= CHI2_2DOF_95)) <= 0.99


def test_motion_compensation_places_a_moving_sonars_corners():
    """0.18 m/s and 1°/s during a 40 s turn (7 m and 40°): with the poses the corners are where
    they are; without, the turn is smeared and they are lost or misplaced."""
    errs = {True: [], False: []}
    for seed in range(6):
        r = render(POOL, x_world_sonar0=(-3.0, -2.0, 0.4), velocity=(0.15, 0.1, math.radians(1.0)), seed=seed)
        for with_poses in (True, False):
            sc = detect_scan_corners(r.beams, "adaptive", poses=r.poses if with_poses else None)
            assert sc.points.static is (not with_poses)
            xw = sc.points.x_world_frame if with_poses else r.x_world_sonar[np.argmin(np.abs(r.beams.time_s - sc.points.time_frame_s))]
            xy, _, _ = sc.corners.in_world() if with_poses else (oplus_point(xw, sc.corners.xy_m), None, None)
            xc = r.x_world_sonar[np.argmin(np.abs(r.beams.time_s - sc.points.time_frame_s))]
            for t in r.corners_world:
                if np.hypot(*(t - xc[:2])) > 12.5:
                    continue                                 # out of range for part of the turn
                d = np.hypot(*(xy - t).T) if len(xy) else np.array([np.inf])
                errs[with_poses].append(float(d.min()))
    comp, raw = np.array(errs[True]), np.array(errs[False])
    assert np.mean(comp < 0.3) >= 0.85
    assert np.mean(raw < 0.3) < np.mean(comp < 0.3) - 0.3


def test_poses_that_do_not_cover_the_scan_raise():
    r = render(POOL, n_beams=100)
    short = Poses(r.beams.time_s[:10], r.x_world_sonar[:10])
    with pytest.raises(PoseCoverageError):
        detect_scan_corners(r.beams, "adaptive", poses=short)
    with pytest.raises(CornerError):
        corner_params("refined", window=12)


# ------------------------------------------------------------------------------------------ map
def test_pose_covariance_reaches_the_corners_in_the_world():
    """Poses with a covariance: a corner's world covariance is its measurement's, rotated, plus the
    pose's at the corner's time through ∂(x ⊕ p)/∂x; without poses (or without covariance) it is
    the measurement's alone; `Poses.cov_at` interpolates a random walk's linear variance exactly."""
    t = np.linspace(0.0, 100.0, 11)
    cov = np.zeros((11, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = 0.01 * t
    cov[:, 2, 2] = 1e-4
    P = Poses(t, np.c_[t * 0.1, np.zeros(11), np.full(11, 0.3)], cov)
    np.testing.assert_allclose(P.cov_at(np.array([5.0, 37.0]))[:, 0, 0], [0.05, 0.37])
    C = P.sonar_cov_at(np.array([37.0]), (0.5, 0.0, 0.0))[0]
    assert C[2, 2] == pytest.approx(1e-4) and C[1, 1] > 0.37            # the mounting's lever arm adds
    with pytest.raises(PoseCoverageError):
        P.cov_at(np.array([150.0]))
    assert Poses(t, np.zeros((11, 3))).cov_at(np.array([1.0])) is None
    for bad in (np.nan, -1e-4):
        c2 = cov.copy()
        c2[4, 1, 1] = bad
        with pytest.raises(PoseError, match="pose 4"):             # a NaN would make every corner NaN
            Poses(t, np.zeros((11, 3)), c2)
    # a scan from a static pose with a known pose covariance
    res = render(POOL, x_world_sonar0=(0.5, -0.5, 0.2), seed=1)
    b = res.beams
    sig = np.diag([0.2 ** 2, 0.1 ** 2, math.radians(2.0) ** 2])
    poses = Poses(np.array([b.time_s[0] - 1, b.time_s[-1] + 1]), np.tile([0.5, -0.5, 0.2], (2, 1)),
                  np.stack([sig, sig]))
    sc = detect_scan_corners(b, "adaptive", poses=poses)
    cs = sc.corners
    assert len(cs) >= 3
    xy, cw, _ = cs.in_world()
    _, c0, _ = cs.in_world(pose_uncertainty=False)
    for k in range(len(cs)):
        Jx, _ = oplus_point_jacobians(np.array([0.5, -0.5, 0.2]), cs.xy_sonar_m[k])
        np.testing.assert_allclose(cw[k] - c0[k], Jx @ sig @ Jx.T, atol=1e-12)
        c, sn = math.cos(cs.x_world_frame[2]), math.sin(cs.x_world_frame[2])
        R = np.array([[c, -sn], [sn, c]])
        np.testing.assert_allclose(c0[k], R @ cs.cov_m2[k] @ R.T, atol=1e-15)
    # the sonar-frame covariance is the measurement's, rotated back (static frame: the same)
    np.testing.assert_allclose(cs.cov_sonar_m2, cs.cov_m2, atol=1e-15)
    static = detect_scan_corners(b, "adaptive").corners
    assert np.all(static.pose_cov_world_m2 == 0.0)


def test_matching_and_the_corner_map_fuse_repeated_corners():
    a = np.array([[0.0, 0.0], [5.0, 1.0]])
    b = np.array([[5.05, 0.98], [0.02, -0.03], [9.0, 9.0]])
    ca = np.tile(np.eye(2) * 0.05 ** 2, (2, 1, 1))
    cb = np.tile(np.eye(2) * 0.05 ** 2, (3, 1, 1))
    ia, ib, d = match_corners(a, ca, b, cb)
    assert sorted(zip(ia.tolist(), ib.tolist())) == [(0, 1), (1, 0)] and np.all(d < 0.1)
    ia, _, _ = match_corners(a, ca * 1e-4, b, cb * 1e-4)         # tiny covariances: gated out
    assert ia.size == 0
    # three turns of the same pool from the same place: four landmarks, each seen three times,
    # fused to a smaller covariance than any single observation (each with the map's model noise)
    sets = [detect_scan_corners(render(POOL, x_world_sonar0=(0.5, -0.5, 0.2), seed=s).beams, "adaptive").corners
            for s in range(3)]
    m = build_corner_map(sets)
    assert len(m) == 4 and np.all(m.n_seen == 3) and all(s == (0, 1, 2) for s in m.scans)
    q = 2 * MAP_MODEL_SIGMA_M ** 2
    for i in range(4):
        single = min(np.trace(cs.cov_m2[list(m.observation_landmark[s]).index(i)]) for s, cs in enumerate(sets))
        assert np.trace(m.cov_m2[i]) < single + q
        assert np.trace(m.cov_m2[i]) > q / 3 - 1e-12           # never below what revisits show
    m0 = build_corner_map(sets, model_sigma_m=0.0)              # without it: the observations' own
    for i in range(4):
        single = min(np.trace(cs.cov_m2[list(m0.observation_landmark[s]).index(i)]) for s, cs in enumerate(sets))
        assert np.trace(m0.cov_m2[i]) < single


# ------------------------------------------------------------------------------------------ real data
def test_real_miniking_corners_repeat_across_the_two_revolutions(full_run):
    """The round basin: at most 2 corners a revolution, and every corner of revolution 0 is found
    again in revolution 1 within 0.5 m."""
    assert len(full_run.scans) == 2 and full_run.static and full_run.frame == "sonar"
    c0, c1 = (sc.corners for sc in full_run.scans)
    assert len(c0) <= 2 and len(c1) <= 2
    for k in range(len(c0)):
        assert np.min(np.hypot(*(c1.xy_m - c0.xy_m[k]).T)) <= 0.5 if len(c1) else False
    assert len(full_run.map) == max(len(c0), len(c1))
    assert np.all(full_run.map.n_seen[: len(c0)] >= 1)


def test_real_miniking_outlines_of_the_two_revolutions_agree(full_run, full_scan):
    """The segmented outline (one return a beam) of turn 0 against turn 1 at the same head angle:
    median |Δr| ≤ 2 bins (measured: 0 bins; 80 % of the beams within 2 bins)."""
    s0, s1 = (sc.points for sc in full_run.scans)
    ha = np.round(np.degrees(full_scan.head_angle_rad), 2)
    r0 = dict(zip(ha[s0.beam], s0.range_m))
    r1 = dict(zip(ha[400 + s1.beam], s1.range_m))
    common = sorted(set(r0) & set(r1))
    assert len(common) > 200
    d = np.abs(np.array([r0[a] - r1[a] for a in common]))
    assert np.median(d) <= 2 * 0.15
    assert np.mean(d <= 2 * 0.15) > 0.7


def test_real_narrow_sector_scan_has_no_corners_and_says_why():
    from ulscal.msis.recording import open_recording

    b = open_recording(shared_path(NARROW))
    run = run_corners(b, "adaptive", scans=3)
    assert len(run.scans) == 1 and len(run.scans[0].corners) == 0
    assert "fewer than a window" in run.scans[0].corners.why


# ------------------------------------------------------------------------------------------ CLI
def _cli(argv, capsys):
    from ulscal.cli.main import main

    rc = main(argv)
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_writes_json_png_html_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "c"
    rec = shared_path(FULL)
    rc, so, se = _cli(["msis", "corners", str(rec), "--out", str(out), "--json"], capsys)
    assert rc == 0, se
    doc = json.loads(so)
    assert doc == json.loads((out / "corners.json").read_text())
    assert doc["revolutions"] == 2 and doc["frame"] == "sonar" and doc["static"] is True
    for c in doc["corners"]:
        assert set(c) >= {"revolution", "time", "x", "y", "covariance", "angle_deg", "orientation_deg", "support",
                          "score"}
        assert 70 <= c["angle_deg"] <= 120 and np.all(np.linalg.eigvalsh(np.array(c["covariance"])) > 0)
    assert (out / "corners.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<table>" in (out / "corners.html").read_text()
    rc, _, se = _cli(["msis", "corners", str(rec), "--out", str(out)], capsys)
    assert rc == 2 and "exists" in se and "--force" in se
    rc, _, se = _cli(["msis", "corners", str(rec), "--out", str(out), "--force", "--revolution", "1",
                      "--preset", "paper"], capsys)
    assert rc == 0
    doc = json.loads((out / "corners.json").read_text())
    assert doc["revolutions"] == 1 and doc["preset"] == "paper" and doc["scans"][0]["revolution"] == 1


def test_cli_bad_inputs_exit_2_and_noise_gives_no_corners_with_a_reason(tmp_path, capsys):
    rec = shared_path(FULL)
    rc, _, se = _cli(["msis", "corners", str(rec), "--out", str(tmp_path / "a"), "--revolution", "5"], capsys)
    assert rc == 2 and "0..1" in se
    poses = tmp_path / "p.csv"
    poses.write_text("time_s,x_m,y_m,theta_rad\n0,0,0,0\n1,0,0,0\n")
    rc, _, se = _cli(["msis", "corners", str(rec), "--out", str(tmp_path / "b"), "--poses", str(poses)], capsys)
    assert rc == 2 and "cover" in se and not (tmp_path / "b" / "corners.json").exists()
    empty = Beams(time_s=np.zeros(0), head_angle_rad=np.zeros(0), intensity=np.zeros((0, 50), np.uint8),
                  n_bins=np.zeros(0), range_m=np.zeros(0), bin_length_m=np.zeros(0), db_low=np.zeros(0),
                  db_span=np.zeros(0), gain=np.zeros(0), ad_interval_s=np.zeros(0))
    empty.save(tmp_path / "empty.npz")
    rc, _, se = _cli(["msis", "corners", str(tmp_path / "empty.npz"), "--out", str(tmp_path / "e")], capsys)
    assert rc == 2 and "no beams" in se
    rng = np.random.default_rng(0)
    n = 400
    noise = Beams(time_s=np.arange(n) * 0.1, head_angle_rad=np.radians(np.arange(n) * 0.9),
                  intensity=rng.integers(0, 40, (n, 200)).astype(np.uint8), n_bins=200, range_m=30.0,
                  bin_length_m=0.15, db_low=0.0, db_span=80.0, gain=0.5, ad_interval_s=float("nan"))
    noise.save(tmp_path / "noise.npz")
    rc, _, se = _cli(["msis", "corners", str(tmp_path / "noise.npz"), "--out", str(tmp_path / "n")], capsys)
    assert rc == 0 and "no corners" in se
    doc = json.loads((tmp_path / "n" / "corners.json").read_text())
    assert doc["corners"] == [] and doc["scans"][0]["why"]
    rc, _, se = _cli(["msis", "corners", str(tmp_path / "noise.npz"), "--out", str(tmp_path / "noise.npz")], capsys)
    assert rc == 2 and "Traceback" not in se


# ------------------------------------------------------------------------------------------ simulator
def test_simulated_pool_with_the_micron_preset_the_near_corner():
    """The simulator's pool (seed 000's 15 × 15 m, Micron DST, stationary at the scene's start): its
    nearest corner (5.9 m, walls at 38° and 52°) is found within 0.3 m in 8 turns of 8."""
    import ulscal.sim.msis as sim
    ok = 0
    for seed in range(8):
        res = sim.simulate_msis("pool", "micron", revolutions=1, seed=seed)
        sc = detect_scan_corners(res.beams, "adaptive", closed=True)
        i = int(np.argmin(np.abs(res.beams.time_s - sc.points.time_frame_s)))
        xy = oplus_point(res.x_world_sonar[i], sc.corners.xy_m) if len(sc.corners) else np.zeros((0, 2))
        ok += bool(len(xy)) and float(np.min(np.hypot(*(xy - [-7.5, -7.5]).T))) < 0.3
    assert ok == 8


def test_the_batched_wall_fit_agrees_with_the_geometry_packages_line_consensus():
    """corners' vectorised consensus (every candidate's walls at once) against
    `ulscal.geometry.line2d.fit_line_2d_ransac` on the same points: same inliers, same line."""
    from ulscal.msis import corners as C

    r = render(POOL, x_world_sonar0=(1.0, -0.5, 0.3), outliers=0, seed=4)
    pts = scan_points(r.beams, segment(r.beams, "adaptive").primary(), closed=True)
    p = corner_params("refined", max_outlier_run=100, max_gap_beams=1e6)     # consensus and refit only
    seeds = np.array([40, 120, 250])
    idx, valid = C._sides(pts, seeds, +1, p.side_points, p.respect_runs)
    use = valid.copy()
    use[:, 3] = False
    w = C._fit_walls(pts, idx, use, p)
    for g in range(seeds.size):
        sel = np.flatnonzero(use[g])
        ref = fit_line_2d_ransac(pts.p_frame_m[idx[g, sel]], float(w["thr"][g]), min_inliers=p.min_side_inliers)
        assert np.array_equal(w["mask"][g, sel], ref.inlier_mask)
        assert abs(math.remainder(w["phi"][g] - ref.phi_rad, math.pi)) < 1e-9
        assert abs(abs(w["d"][g]) - abs(ref.offset_m)) < 1e-9
