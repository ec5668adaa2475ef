"""The acoustic image as a likelihood field (seed 001): dead reckoning, fields and scans, matching,
its baselines, chaining, Monte Carlo localisation, and `ulscal msis match|localize`.

Estimators are checked by recovering known displacements from the simulator (seeded noise); the
real MiniKing full scan (stationary) must match itself across its two turns.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ulscal.geometry.se2 import ominus, oplus, wrap_angle
from ulscal.msis.beams import MsisError
from ulscal.msis.dead_reckoning import (EkfNoise, NavError, dead_reckoning_from_log, read_nav_csv, static_track,
                                        write_dvl_csv)
from ulscal.msis.likelihood import (FieldParams, Histories, LikelihoodError, LikelihoodField, acoustic_field,
                                    range_scan)
from ulscal.msis.matching import (Match, MatchError, MclParams, PoseGraph, correct_trajectory, fuse_both_ways, icp,
                                  match_field, match_pair, monte_carlo_localisation, mosaic, score)
from ulscal.msis.poses import PoseCoverageError
from ulscal.sim.msis import Trajectory, simulate_msis

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "msis_miniking"
FULL = "full_sonar_scan_2015-05-26-11-38-04.bag"
#: χ² of 3 degrees of freedom: 99.9 % quantile.
CHI2_3_999 = 16.266


def real(name: str) -> Path:
    """A real recording; a missing one fails the test (CI must not go green without the data)."""
    p = REAL / name
    assert p.is_file(), f"real MSIS recording {p} is missing: these tests need ../shared/data/real/msis_miniking"
    return p


def _err(x, x_true):
    e = np.asarray(x, dtype=np.float64) - x_true
    e[2] = wrap_angle(e[2])
    return e


def _mission(scene, preset, revolutions, trajectory, seed, speed_m_s=None):
    r = simulate_msis(scene, preset, revolutions=revolutions, trajectory=trajectory, speed_m_s=speed_m_s, seed=seed)
    track = dead_reckoning_from_log(r.dvl, xy0_m=r.poses_true.x_world_vehicle[0, :2])
    h = Histories(r.beams, track, x_vehicle_sonar=r.x_vehicle_sonar)
    tc = np.array([h.centre_time_s(k) for k in range(len(h))])
    x_true = oplus(r.trajectory.pose_at(tc - r.beams.time_s[0]), r.x_vehicle_sonar)
    return r, h, x_true


def _truth(x_true, i, j):
    return oplus(ominus(x_true[i]), x_true[j])


# ------------------------------------------------------------------------------------------ dead reckoning
def test_ekf_poses_stay_within_their_covariance_of_the_simulators_truth():
    r = simulate_msis("harbour", "ictineu", revolutions=12, trajectory="lawnmower", seed=3)
    track = dead_reckoning_from_log(r.dvl, xy0_m=r.poses_true.x_world_vehicle[0, :2])
    p = track.poses()
    truth = r.trajectory.pose_at(p.time_s - r.beams.time_s[0])
    e = p.x_world_vehicle - truth
    e[:, 2] = wrap_angle(e[:, 2])
    nees = np.einsum("ki,kij,kj->k", e[1:], np.linalg.inv(p.cov[1:]), e[1:])
    assert 1.0 < nees.mean() < 5.0, nees.mean()
    assert np.mean(nees < CHI2_3_999) > 0.99
    # the EKF is the simulator's dead reckoning, filtered: the same track to a few cm
    dr = r.poses_dr.at(p.time_s)
    assert np.max(np.hypot(*(dr[:, :2] - p.x_world_vehicle[:, :2]).T)) < 0.05
    # relative poses over one revolution, with their cross-covariance: consistent too
    n_rel = []
    for k in range(0, len(p) - 70, 40):
        ta, tb = p.time_s[k], p.time_s[k + 70]
        x, c = track.relative(ta, tb, r.x_vehicle_sonar)
        xs = oplus(r.trajectory.pose_at(np.array([ta, tb]) - r.beams.time_s[0]), r.x_vehicle_sonar)
        d = _err(x, oplus(ominus(xs[0]), xs[1]))
        n_rel.append(d @ np.linalg.solve(c, d))
        # the relative covariance is far smaller than the absolute one at the end
        assert np.trace(c[:2, :2]) < np.trace(p.cov[k + 70, :2, :2])
    assert 0.5 < np.mean(n_rel) < 6.0, np.mean(n_rel)


def test_nav_files_round_trip_and_a_static_track_has_no_motion(tmp_path):
    r = simulate_msis("pool", "micron", revolutions=0.2, trajectory="line", seed=0)
    path = write_dvl_csv(tmp_path / "dvl.csv", r.dvl)
    a = dead_reckoning_from_log(r.dvl)
    b = read_nav_csv(path)
    np.testing.assert_allclose(a.state, b.state, atol=1e-12)
    (tmp_path / "bad.csv").write_text("time_s,speed\n1,2\n")
    with pytest.raises(NavError):
        read_nav_csv(tmp_path / "bad.csv")
    with pytest.raises(NavError):
        dead_reckoning_from_log({"time_s": [0.0, 0.0], "u_m_s": [0, 0], "v_m_s": [0, 0], "heading_rad": [0, 0]})
    s = static_track(10.0, 20.0)
    x, c = s.relative(11.0, 19.0)
    assert np.all(x == 0) and np.all(c == 0)


# ------------------------------------------------------------------------------------------ fields and scans
def test_field_levels_are_normalised_and_the_field_round_trips(tmp_path):
    r = simulate_msis("pool", "micron", revolutions=1, seed=0)
    base = acoustic_field(r.beams)
    assert base.f.min() >= 0 and base.f.max() <= 1 and base.seen.mean() > 0.5
    for lv in base.pyramid():
        assert np.isclose(np.quantile(lv.f[lv.seen & (lv.f > 0)], 0.999), 1.0, atol=0.02)
    base.save(tmp_path / "f.npz")
    back = LikelihoodField.load(tmp_path / "f.npz")
    np.testing.assert_array_equal(back.f, base.f)
    assert back.resolution_m == base.resolution_m and np.all(back.x_world_frame == base.x_world_frame)
    (tmp_path / "junk.npz").write_bytes(b"not a field")
    with pytest.raises(LikelihoodError):
        LikelihoodField.load(tmp_path / "junk.npz")
    # the scan of the same revolution lies on its field's ridge: the score is best at zero
    s = range_scan(r.beams)
    pyr = base.pyramid()
    l0 = score(pyr[-1], s.p_frame_m, np.zeros(3))
    for d in ([0.15, 0, 0], [0, -0.15, 0], [0, 0, math.radians(1.5)]):
        assert score(pyr[-1], s.p_frame_m, np.array(d)) < l0


def test_a_recording_needs_two_revolutions_and_navigation_that_covers_it():
    r = simulate_msis("pool", "micron", revolutions=1.5, seed=0)
    with pytest.raises(LikelihoodError, match="at least 2"):
        Histories(r.beams, static_track(r.beams.time_s[0], r.beams.time_s[-1]))
    r2 = simulate_msis("pool", "micron", revolutions=2, trajectory="line", seed=0)
    log = {k: v[: v.size // 2] for k, v in r2.dvl.items()}
    with pytest.raises(PoseCoverageError):
        Histories(r2.beams, dead_reckoning_from_log(log))
    h = Histories(r2.beams, dead_reckoning_from_log(r2.dvl))
    with pytest.raises(MatchError, match="itself"):
        match_pair(h, 1, 1)
    with pytest.raises(MatchError, match="does not exist"):
        match_pair(h, 0, 5)
    with pytest.raises(MatchError, match="at least"):
        match_field(h.field(0), h.scan(1).p_frame_m[:3], np.zeros(3))
    assert issubclass(LikelihoodError, MsisError) and issubclass(MatchError, MsisError)


# ------------------------------------------------------------------------------------------ matching
#: Tolerances of a recovered displacement (translation m, rotation deg), per method.
TOLERANCE = {"acoustic": (0.12, 1.5), "sog": (0.2, 2.5), "ndt": (0.2, 2.5), "icp_point": (0.25, 3.0),
             "icp_line": (0.2, 2.5)}


def test_known_displacement_between_two_harbour_revolutions_each_method():
    """Two revolutions of a static vehicle at two known poses 3.2 m and 10° apart; the prior is off by
    (0.4 m, −0.3 m, 4°) for the fields (searched), (0.2 m, −0.1 m, 1.5°) for ICP (local)."""
    a, b = np.array([8.0, -8.0, math.pi]), np.array([5.0, -7.0, math.radians(170.0)])
    ra = simulate_msis("harbour", "ictineu", revolutions=1, trajectory=Trajectory.static(a), seed=11)
    rb = simulate_msis("harbour", "ictineu", revolutions=1, trajectory=Trajectory.static(b), seed=12)
    fa, sa, sb = acoustic_field(ra.beams), range_scan(ra.beams), range_scan(rb.beams)
    x_true = oplus(ominus(oplus(a, ra.x_vehicle_sonar)), oplus(b, rb.x_vehicle_sonar))
    from ulscal.msis.matching import _range_pyramid

    prm = FieldParams()
    res = fa.resolution_m
    pyramids = {"acoustic": fa.pyramid(prm.levels_m),
                "sog": _range_pyramid("sog", sa, prm.levels_m, res, prm.floor),
                "ndt": _range_pyramid("ndt", sa, prm.levels_m, res, prm.floor)}
    errs = {}
    for method, (tol_m, tol_deg) in TOLERANCE.items():
        if method in pyramids:
            m = match_field(pyramids[method], sb, x_true + [0.4, -0.3, math.radians(4.0)])
        else:
            m = icp(sa, sb, x_true + [0.2, -0.1, math.radians(1.5)],
                    mode="point_to_point" if method == "icp_point" else "point_to_line")
        e = _err(m.x_ij, x_true)
        errs[method] = (round(math.hypot(e[0], e[1]), 3), round(abs(math.degrees(e[2])), 2))
    for method, (tol_m, tol_deg) in TOLERANCE.items():
        assert errs[method][0] < tol_m and errs[method][1] < tol_deg, errs


def test_known_displacement_in_the_moving_pool_and_covariance_consistency_over_seeds():
    """A moving vehicle in the pool (lawnmower, two revolutions, dead reckoning from the DVL and
    compass): 24 seeds; each match within 0.15 m and 2.5°, the medians within 7 cm and 0.6°; the NEES
    of the reported covariance in a band (measured: mean 6.7, median 3.4 — heavier-tailed than χ²₃,
    whose mean is 3 and median 2.37: the pool's covariances are somewhat optimistic, the harbour's
    are not; docs/msis_matching.md)."""
    nees, errs = [], []
    for seed in range(24):
        r, h, x_true = _mission("pool", "micron", 2, "lawnmower", seed)
        m = match_pair(h, 0, 1)
        e = _err(m.x_ij, _truth(x_true, 0, 1))
        errs.append((math.hypot(e[0], e[1]), abs(math.degrees(e[2]))))
        nees.append(e @ np.linalg.solve(m.cov, e))
    errs = np.array(errs)
    assert errs[:, 0].max() < 0.15 and errs[:, 1].max() < 2.5, errs.max(0)
    assert np.median(errs[:, 0]) < 0.07 and np.median(errs[:, 1]) < 0.6, np.median(errs, 0)
    nees = np.array(nees)
    assert 1.5 < nees.mean() < 10.0 and 1.0 < np.median(nees) < 6.0, (nees.mean(), np.median(nees))


def _match(x, cov, i=0, j=1):
    return Match(i=i, j=j, method="acoustic", x_ij=np.asarray(x, float), cov=np.asarray(cov, float),
                 x_prior=np.zeros(3), score=0.0, score_per_point=0.0, n_points=100, fraction_on_field=1.0,
                 degenerate=False, converged=True, run_time_s=0.0)


def test_both_ways_fusion_is_the_information_weighted_mean_of_two_independent_estimates():
    """Monte Carlo, independent of the formula: draws of x_ij ~ N(x, Σ_a) and of x_ji ~ N(⊖x, Σ_b);
    the fused error (scale 1) is unbiased and its spread is the predicted (Σ_a⁻¹ + J Σ_b Jᵀ⁻¹)⁻¹:
    NEES mean 3 ± 0.15; with the same estimate both ways the fusion returns it, its covariance
    halved and scaled."""
    rng = np.random.default_rng(5)
    x = np.array([2.0, -1.0, math.radians(25.0)])
    Ca = np.diag([0.04, 0.01, math.radians(1.0) ** 2])
    Cb = np.diag([0.01, 0.03, math.radians(0.5) ** 2])
    la, lb = np.linalg.cholesky(Ca), np.linalg.cholesky(Cb)
    xb_true = ominus(x)
    nees, errs = [], []
    for _ in range(3000):
        a = x + la @ rng.standard_normal(3)
        b = xb_true + lb @ rng.standard_normal(3)
        f = fuse_both_ways(_match(a, Ca), _match(b, Cb, 1, 0), covariance_scale=1.0)
        e = _err(f.x_ij, x)
        errs.append(e)
        nees.append(e @ np.linalg.solve(f.cov, e))
    errs = np.array(errs)
    assert np.all(np.abs(errs.mean(0)) < 3.0 * errs.std(0) / math.sqrt(len(errs)) + 2e-3), errs.mean(0)
    assert abs(np.mean(nees) - 3.0) < 0.15, np.mean(nees)
    # the fused spread is smaller than either alone, along every axis
    assert np.all(errs.std(0) < np.sqrt(np.diag(Ca))) and errs[:, 2].std() < math.radians(0.5)
    same = fuse_both_ways(_match(x, Ca), _match(ominus(x), _inverse_cov(x, Ca), 1, 0), covariance_scale=1.3)
    assert np.allclose(same.x_ij, x, atol=1e-12) and np.allclose(same.cov, 1.3 * Ca / 2, atol=1e-12)
    assert same.method == "acoustic_both_ways"


def test_both_ways_with_a_direction_without_covariance_is_the_other_direction_not_a_crash():
    """ICP that finds no overlap returns a zero covariance (no information): fusing it must not
    raise (LinAlgError before); the direction with a covariance is the answer, and with neither
    the match j onto i as it is."""
    rng = np.random.default_rng(3)
    a = rng.uniform(-5, 5, (50, 2))
    far_ij, far_ji = icp(a, a + 100.0, np.zeros(3)), icp(a + 100.0, a, np.zeros(3))
    assert not np.any(far_ij.cov) and not np.any(far_ji.cov)
    f = fuse_both_ways(far_ij, far_ji)
    assert np.array_equal(f.x_ij, far_ij.x_ij) and not f.converged and f.method == "icp_line_both_ways"
    x = np.array([0.3, -0.2, 0.1])
    good = _match(ominus(x), np.diag([0.01, 0.01, 1e-4]), 1, 0)
    only = fuse_both_ways(_match(x + 1.0, np.zeros((3, 3))), good)
    assert np.allclose(only.x_ij, x, atol=1e-12) and np.all(np.linalg.eigvalsh(only.cov) > 0)
    nan = fuse_both_ways(_match(x, np.diag([0.01, 0.01, 1e-4])), _match(ominus(x), np.full((3, 3), np.nan), 1, 0))
    assert np.allclose(nan.x_ij, x) and np.all(np.isfinite(nan.cov))


def _inverse_cov(x, C):
    """Covariance of ⊖x by finite differences (not the library's Jacobian)."""
    J = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = 1e-6
        J[:, k] = _err(ominus(x + d), ominus(x - d)) / 2e-6
    return J @ C @ J.T


def test_both_ways_recovers_a_known_displacement_and_its_prior_is_inverted():
    """Two harbour revolutions at known poses, matched both ways from a prior off by
    (0.4 m, −0.3 m, 4°): within 0.1 m and 0.5°; the reverse match starts from ⊖ prior."""
    a, b = np.array([8.0, -8.0, math.pi]), np.array([5.0, -7.0, math.radians(170.0)])
    ra = simulate_msis("harbour", "ictineu", revolutions=1, trajectory=Trajectory.static(a), seed=11)
    rb = simulate_msis("harbour", "ictineu", revolutions=1, trajectory=Trajectory.static(b), seed=12)
    x_true = oplus(ominus(oplus(a, ra.x_vehicle_sonar)), oplus(b, rb.x_vehicle_sonar))
    fa, fb = acoustic_field(ra.beams).pyramid(FieldParams().levels_m), acoustic_field(rb.beams).pyramid(FieldParams().levels_m)
    sa, sb = range_scan(ra.beams), range_scan(rb.beams)
    x0 = x_true + [0.4, -0.3, math.radians(4.0)]
    m_ab = match_field(fa, sb, x0, i=0, j=1)
    m_ba = match_field(fb, sa, ominus(x0), i=1, j=0)
    f = fuse_both_ways(m_ab, m_ba)
    e = _err(f.x_ij, x_true)
    assert math.hypot(e[0], e[1]) < 0.1 and abs(math.degrees(e[2])) < 0.5, e
    assert np.all(np.linalg.eigvalsh(f.cov) > 0)
    # through a mission's histories: the dead-reckoning prior, inverted for the reverse match
    r, h, xt = _mission("pool", "micron", 2, "lawnmower", 3)
    mp = match_pair(h, 0, 1, both_ways=True)
    e = _err(mp.x_ij, _truth(xt, 0, 1))
    assert mp.method == "acoustic_both_ways" and math.hypot(e[0], e[1]) < 0.15 and abs(math.degrees(e[2])) < 2.5, e


def test_icp_matches_open3d_point_to_point_on_the_plane():
    o3d = pytest.importorskip("open3d")
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, 80)
    room = np.vstack([np.c_[10 * t - 5, np.full_like(t, -5)], np.c_[np.full_like(t, 5), 10 * t - 5],
                      np.c_[10 * t - 5, np.full_like(t, 5)], np.c_[np.full_like(t, -5), 6 * t - 3]])
    x_true = np.array([0.3, -0.2, math.radians(4.0)])
    b = oplus(ominus(x_true), np.c_[room[1::2], np.zeros(len(room[1::2]))])[:, :2] + 0.01 * rng.standard_normal((160, 2))
    a = room + 0.01 * rng.standard_normal(room.shape)
    mine = icp(a, b, np.zeros(3), mode="point_to_point")
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[b, np.zeros(len(b))]))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[a, np.zeros(len(a))]))
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, 0.5, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=100))
    T = reg.transformation
    theirs = np.array([T[0, 3], T[1, 3], math.atan2(T[1, 0], T[0, 0])])
    assert np.allclose(mine.x_ij, theirs, atol=[0.01, 0.01, math.radians(0.2)]), (mine.x_ij, theirs)
    # point-to-point creeps along walls sampled apart: both stop a degree short, together
    assert np.allclose(mine.x_ij, x_true, atol=[0.05, 0.05, math.radians(1.5)])


def test_real_miniking_second_turn_matches_the_first_within_20cm_and_1deg():
    from ulscal.msis.recording import open_recording

    beams = open_recording(real(FULL))
    h = Histories(beams, static_track(beams.time_s[0], beams.time_s[-1]))
    assert len(h) == 2
    m = match_pair(h, 0, 1, both_ways=False)
    assert math.hypot(m.x_ij[0], m.x_ij[1]) < 0.2 and abs(math.degrees(m.x_ij[2])) < 1.0, m.x_ij
    assert not m.degenerate and m.fraction_on_field > 0.9
    mb = match_pair(h, 0, 1)
    assert math.hypot(mb.x_ij[0], mb.x_ij[1]) < 0.2 and abs(math.degrees(mb.x_ij[2])) < 1.0, mb.x_ij


# ------------------------------------------------------------------------------------------ uses
def test_pose_graph_recovers_exact_relative_poses():
    rng = np.random.default_rng(1)
    x_true = np.cumsum(np.c_[rng.uniform(0.5, 1.0, 8), rng.uniform(-0.3, 0.3, 8), rng.uniform(-0.2, 0.2, 8)], 0)
    x_true[0] = 0.0
    x_true[:, 2] = wrap_angle(x_true[:, 2])
    g = PoseGraph(x_true + np.c_[rng.normal(0, 0.3, (8, 2)), rng.normal(0, 0.05, 8)] * (np.arange(8) > 0)[:, None])
    for a in range(7):
        for b in range(a + 1, min(a + 3, 8)):
            g.add(a, b, oplus(ominus(x_true[a]), x_true[b]), np.diag([1e-4, 1e-4, 1e-6]))
    x = g.optimise()
    assert np.allclose(x[:, :2], x_true[:, :2], atol=1e-6) and np.allclose(wrap_angle(x[:, 2] - x_true[:, 2]), 0, atol=1e-8)


def test_chained_matches_beat_dead_reckoning_on_a_short_mission():
    r, h, x_true = _mission("pool", "micron", 4, "line", 5, speed_m_s=0.08)
    matches = [match_pair(h, i, j) for i in range(len(h)) for j in range(i + 1, len(h))]
    x_nodes, poses, graph = correct_trajectory(h, matches)
    x_dr = np.stack([h.x_world_sonar(k) for k in range(len(h))])
    e_dr = np.hypot(*(x_dr[-1, :2] - x_true[-1, :2]))
    e_c = np.hypot(*(x_nodes[-1, :2] - x_true[-1, :2]))
    assert e_c < 0.5 * e_dr, (e_c, e_dr)
    assert len(poses) == len(h.track)


def test_mcl_converges_in_the_pool_from_a_uniform_start():
    m_pose = np.array([0.5, 0.5, 0.3])
    rm = simulate_msis("pool", "micron", revolutions=1, trajectory=Trajectory.static(m_pose), seed=1000)
    base = replace(acoustic_field(rm.beams), x_world_frame=oplus(m_pose, rm.x_vehicle_sonar))
    fmap = mosaic([base])
    r, h, x_true = _mission("pool", "micron", 3, "lawnmower", 0)
    res = monte_carlo_localisation(fmap.pyramid(), h, params=MclParams(n_particles=20000), seed=0,
                                   region=(-7.5, 7.5, -7.5, 7.5))
    k = res.first_converged
    assert 0 <= k <= 2
    e = _err(res.x_world_sonar[-1], x_true[-1])
    assert math.hypot(e[0], e[1]) < 0.3 and abs(math.degrees(e[2])) < 3.0, e


# ------------------------------------------------------------------------------------------ CLI
def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ulscal.cli.main", "msis", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd)


def test_cli_match_and_localize_on_the_real_scan(tmp_path):
    out = tmp_path / "m"
    p = _cli("match", real(FULL), "--out", out, "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["revolutions"] == 2 and doc["navigation"] == "static"
    pair = doc["pairs"][0]
    assert (pair["i"], pair["j"]) == (0, 1)
    assert set(pair["displacement"]) == {"x", "y", "theta"}
    assert np.array(pair["covariance"]).shape == (3, 3)
    assert all((out / n).is_file() for n in ("matches.json", "trajectory_corrected.csv", "map.npz", pair["png"]))
    p = _cli("match", real(FULL), "--out", out)
    assert p.returncode == 2 and "--force" in p.stderr
    assert doc["both_ways"] is True and pair["method"] == "acoustic_both_ways"
    p = _cli("match", real(FULL), "--out", tmp_path / "one", "--one-way", "--no-png", "--json")
    assert p.returncode == 0, p.stderr
    one = json.loads(p.stdout)
    assert one["both_ways"] is False and one["pairs"][0]["method"] == "acoustic"
    assert math.hypot(one["pairs"][0]["displacement"]["x"], one["pairs"][0]["displacement"]["y"]) < 0.2
    q = _cli("localize", real(FULL), "--map", out / "map.npz", "--out", tmp_path / "l", "--particles", "3000", "--json")
    assert q.returncode == 0, q.stderr
    loc = json.loads(q.stdout)
    assert loc["revolutions"] == 2 and {"x", "y", "theta"} == set(loc["estimates"][-1]["x_world_sonar"])


def test_cli_bad_input_exits_2(tmp_path):
    r = simulate_msis("pool", "micron", revolutions=1.5, seed=0)
    one = r.beams.save(tmp_path / "one.npz")
    p = _cli("match", one, "--out", tmp_path / "a")
    assert p.returncode == 2 and "at least 2" in p.stderr
    r2 = simulate_msis("pool", "micron", revolutions=2, trajectory="line", seed=0)
    two = r2.beams.save(tmp_path / "two.npz")
    nav = write_dvl_csv(tmp_path / "dvl.csv", {k: v[: v.size // 2] for k, v in r2.dvl.items()})
    p = _cli("match", two, "--nav", nav, "--out", tmp_path / "b")
    assert p.returncode == 2 and "navigation covers" in p.stderr
    (tmp_path / "map.npz").write_text("junk")
    p = _cli("localize", two, "--map", tmp_path / "map.npz", "--out", tmp_path / "c")
    assert p.returncode == 2 and "not a likelihood field" in p.stderr
    p = _cli("match", two, "--out", tmp_path / "d", "--pairs", "0:0")
    assert p.returncode == 2


def test_ekf_noise_is_checked():
    with pytest.raises(NavError):
        EkfNoise(compass_sigma_rad=0.0)
    with pytest.raises(NavError):
        EkfNoise(dvl_sigma_m_s=-1.0)
