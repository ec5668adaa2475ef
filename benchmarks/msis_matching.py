"""The acoustic image as a likelihood field (seed 001), measured against range-based matching;
prints one JSON document with the acceptance tables of issue 14.

Simulated missions (`ulscal.sim.msis`, seeded): the Ictineu preset (50 m, 500 bins, 200 beams a
turn of 13.8 s) in the harbour, a 10-minute survey transect at 0.05 m/s (30 m straight down the
marina from (12, −8) heading south), dead reckoning from the simulator's DVL and compass (biases
(4, −3) mm/s and 1°, `DeadReckoningNoise()`) fused by the EKF (`ulscal.msis.dead_reckoning`):
it drifts ≈ 2.9 m in the 10 minutes. Seeds 0–4 (the likelihood settings and the covariance
scale were chosen on seeds 100–101, not used here).

1. ``pairs``: 200 revolution pairs (40 per mission: gaps of 1, 2 and 4 revolutions, 0.7–2.8 m
   apart, drawn evenly) — translation and rotation error (median, 95th percentile), run time,
   for the acoustic likelihood field, a sum-of-Gaussians field and NDT (the same search and
   optimiser on fields inferred from the range scan ``S_i``), ICP point-to-point and
   point-to-line (``S_j`` on ``S_i``), and the dead reckoning alone; the acoustic field, NDT and
   ICP point-to-line also matched both ways (j onto i and i onto j, fused: `fuse_both_ways`); NEES
   of the acoustic covariance (reported, the raw Hessian, the cluster sandwich, both ways).
2. ``basin``: success (within 0.25 m and 2° of the truth) from priors off by 0.25 m/2.5° …
   2.5 m/25° (random directions; the field methods' search window is ±2.5 m/±25° when the prior
   says less), 50 gap-1 pairs, each method; the acoustic field also without the
   coarse-to-fine search (local optimisation only); and the rate of the *same answer* as from the
   dead-reckoning prior (within 5 cm and 0.5°: the basin alone, whatever the accuracy).
3. ``mission``: every pair of gaps 1, 2, 4 of each mission (125) chained in the pose graph with
   the dead reckoning and the compass (`correct_trajectory`); ATE RMS of the revolutions' frames
   raw (the start is known) and after a rigid SE(2) alignment (the usual ATE), final error; the
   same with ICP point-to-line and NDT matches.
4. ``mcl``: the pool (Micron), a map from one static revolution at a known pose, a lawnmower
   mission of 4 revolutions localised from a uniform start over the pool (40 000 particles).
5. ``speed``: one match of a 500-bin × 200-beam revolution (harbour, moving), one core.
6. ``real``: the MiniKing full scan (stationary): revolution 2 on revolution 1's image.

Usage: python benchmarks/msis_matching.py [--seeds 0,1,2,3,4] [--quick]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (sets one thread per library before numpy loads)

import argparse
import json
import math
import time
from dataclasses import replace

import numpy as np

from ulscal.geometry.se2 import ominus, oplus, wrap_angle
from ulscal.msis.dead_reckoning import dead_reckoning_from_log, static_track
from ulscal.msis.likelihood import Histories, acoustic_field, range_scan
from ulscal.msis.matching import (MatchParams, MclParams, _procrustes_2d, correct_trajectory, match_field, match_pair,
                                  monte_carlo_localisation, mosaic, multi_gap_pairs)
from ulscal.sim.msis import Trajectory, msis_preset, simulate_msis

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "msis_miniking" / \
    "full_sonar_scan_2015-05-26-11-38-04.bag"
METHODS = ("acoustic", "sog", "ndt", "icp_point", "icp_line")
#: Matched both ways (j onto i and i onto j, fused: `fuse_both_ways`) as well: the acoustic field and,
#: like for like, the two best baselines.
BOTH_WAYS = ("acoustic", "ndt", "icp_line")
GAPS = (1, 2, 4)
SUCCESS_M, SUCCESS_DEG = 0.25, 2.0
SAME_M, SAME_DEG = 0.05, 0.5
CHI2_3_95 = 7.814727903251178


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def transect_mission(seed: int, minutes: float = 10.0):
    turn = msis_preset("ictineu").turn_s
    traj = Trajectory.line((12.0, -8.0, math.pi), 0.05)
    r = simulate_msis("harbour", "ictineu", revolutions=math.ceil(minutes * 60 / turn), trajectory=traj, seed=seed)
    track = dead_reckoning_from_log(r.dvl, xy0_m=r.poses_true.x_world_vehicle[0, :2])
    h = Histories(r.beams, track, x_vehicle_sonar=r.x_vehicle_sonar)
    tc = np.array([h.centre_time_s(k) for k in range(len(h))])
    x_true = oplus(r.trajectory.pose_at(tc - r.beams.time_s[0]), r.x_vehicle_sonar)
    return r, h, x_true


def err(x, x_true):
    e = np.asarray(x, dtype=np.float64) - x_true
    e[2] = wrap_angle(e[2])
    return e


def truth(x_true, i, j):
    return oplus(ominus(x_true[i]), x_true[j])


def summary(rows) -> dict:
    a = np.asarray(rows, dtype=np.float64)
    return {"n": int(a.shape[0]), "translation_error_m": {"median": float(np.median(a[:, 0])),
                                                          "p95": float(np.percentile(a[:, 0], 95))},
            "rotation_error_deg": {"median": float(np.median(a[:, 1])), "p95": float(np.percentile(a[:, 1], 95))},
            "run_time_s": {"mean": float(np.mean(a[:, 2])), "median": float(np.median(a[:, 2]))}}


def paired(table, who: str) -> dict:
    """``who`` against every other method on the same pairs: the median of the per-pair difference
    of the errors (negative: ``who`` is better), the fraction of pairs where ``who`` is better, and
    the two-sided p-value of Wilcoxon's signed-rank test (the pairs are the same, so the errors are
    compared pair by pair, not as two samples)."""
    from scipy.stats import wilcoxon

    a = np.asarray(table[who], dtype=np.float64)
    out = {}
    for m, rows in table.items():
        if m in (who, "dead_reckoning"):
            continue
        b = np.asarray(rows, dtype=np.float64)
        doc = {}
        for col, name in ((0, "translation_m"), (1, "rotation_deg")):
            d = a[:, col] - b[:, col]
            doc[name] = {"median_difference": float(np.median(d)), "fraction_better": float(np.mean(d < 0)),
                         "wilcoxon_p": float(wilcoxon(a[:, col], b[:, col]).pvalue)}
        out[m] = doc
    return out


def nees_summary(v) -> dict:
    v = np.asarray(v, dtype=np.float64)
    return {"mean": float(v.mean()), "median": float(np.median(v)), "fraction_within_chi2_95": float(np.mean(v < CHI2_3_95)),
            "chi2_3dof_reference": {"mean": 3.0, "median": 2.366, "fraction_within_chi2_95": 0.95}}


def ate(x, x_true) -> dict:
    d = x[:, :2] - x_true[:, :2]
    T = _procrustes_2d(x[:, :2], x_true[:, :2], np.ones(len(x)))
    c, s = math.cos(T[2]), math.sin(T[2])
    y = np.c_[T[0] + c * x[:, 0] - s * x[:, 1], T[1] + s * x[:, 0] + c * x[:, 1]]
    return {"ate_rms_raw_m": float(np.sqrt((d ** 2).sum(1).mean())),
            "ate_rms_aligned_m": float(np.sqrt(((y - x_true[:, :2]) ** 2).sum(1).mean())),
            "final_error_m": float(np.hypot(*d[-1])), "final_heading_error_deg": float(math.degrees(wrap_angle(x[-1, 2] - x_true[-1, 2])))}


def run_missions(seeds, n_pairs_per_seed: int, n_basin_per_seed: int, levels):
    table = {m: [] for m in (*METHODS, *(f"{b}_both_ways" for b in BOTH_WAYS), "dead_reckoning")}
    nees = {"reported": [], "hessian_unscaled": [], "sandwich": [], "both_ways": []}
    basin = {}
    missions = []
    rng = np.random.default_rng(1234)
    for seed in seeds:
        t0 = time.perf_counter()
        r, h, x_true = transect_mission(seed)
        log(f"mission {seed}: {len(h)} revolutions simulated in {time.perf_counter() - t0:.1f} s")
        pairs = multi_gap_pairs(len(h), GAPS)
        chain = {m: [] for m in ("acoustic", "icp_line", "ndt", "acoustic_both_ways")}
        for n, (i, j) in enumerate(pairs):
            for method in chain:
                base, both = method.removesuffix("_both_ways"), method.endswith("_both_ways")
                chain[method].append(match_pair(h, i, j, method=base, both_ways=both))
            if n % 25 == 0:
                log(f"  pair {n}/{len(pairs)}")
        # the table: pairs drawn evenly from the chaining set
        pick = np.unique(np.linspace(0, len(pairs) - 1, n_pairs_per_seed).round().astype(int))
        for k in pick:
            i, j = pairs[k]
            xt = truth(x_true, i, j)
            for method in METHODS:
                m = chain[method][k] if method in chain else match_pair(h, i, j, method=method, both_ways=False)
                e = err(m.x_ij, xt)
                table[method].append((math.hypot(e[0], e[1]), abs(math.degrees(e[2])), m.run_time_s))
                if method == "acoustic":
                    nees["reported"].append(float(e @ np.linalg.solve(m.cov, e)))
                    s = MatchParams().covariance_scale
                    nees["hessian_unscaled"].append(float(e @ np.linalg.solve(m.cov / s, e)))
                    ms = match_pair(h, i, j, params=MatchParams(covariance="sandwich", covariance_scale=1.0), both_ways=False)
                    es = err(ms.x_ij, xt)
                    nees["sandwich"].append(float(es @ np.linalg.solve(ms.cov, es)))
            for b in BOTH_WAYS:
                key = f"{b}_both_ways"
                m = chain[key][k] if key in chain else match_pair(h, i, j, method=b, both_ways=True)
                e = err(m.x_ij, xt)
                table[key].append((math.hypot(e[0], e[1]), abs(math.degrees(e[2])), m.run_time_s))
                if b == "acoustic":
                    nees["both_ways"].append(float(e @ np.linalg.solve(m.cov, e)))
            x0, _ = h.prior(i, j)
            e = err(x0, xt)
            table["dead_reckoning"].append((math.hypot(e[0], e[1]), abs(math.degrees(e[2])), 0.0))
        # the basin: priors off by growing amounts
        gap1 = [k for k, (i, j) in enumerate(pairs) if j - i == 1]
        for k in np.array(gap1)[np.linspace(0, len(gap1) - 1, n_basin_per_seed).round().astype(int)]:
            i, j = pairs[k]
            xt = truth(x_true, i, j)
            own = {}                         # each method's answer from the dead-reckoning prior
            basin_methods = (*METHODS, "acoustic_local", *(f"{b}_both_ways" for b in BOTH_WAYS))
            for method in basin_methods:
                if method == "acoustic_local":
                    own[method] = match_field(h.field(i), h.scan(j), h.prior(i, j)[0], params=MatchParams(search="local"))
                else:
                    own[method] = match_pair(h, i, j, method=method.removesuffix("_both_ways"),
                                             both_ways=method.endswith("_both_ways"))
            for lv in levels:
                a = rng.uniform(0, 2 * math.pi)
                off = np.array([lv * math.cos(a), lv * math.sin(a), math.radians(10.0 * lv) * rng.choice([-1, 1])])
                x0 = xt + off
                for method in basin_methods:
                    if method == "acoustic_local":
                        m = match_field(h.field(i), h.scan(j), x0, params=MatchParams(search="local"))
                    else:
                        m = match_pair(h, i, j, method=method.removesuffix("_both_ways"), x_prior=x0,
                                       prior_cov=np.zeros((3, 3)), both_ways=method.endswith("_both_ways"))
                    e = err(m.x_ij, xt)
                    ok = math.hypot(e[0], e[1]) < SUCCESS_M and abs(math.degrees(e[2])) < SUCCESS_DEG
                    d = err(m.x_ij, own[method].x_ij)
                    same = math.hypot(d[0], d[1]) < SAME_M and abs(math.degrees(d[2])) < SAME_DEG
                    basin.setdefault(method, {}).setdefault(lv, []).append((ok, same))
        # the mission: chaining
        x_dr = np.stack([h.x_world_sonar(k) for k in range(len(h))])
        res = {"seed": seed, "revolutions": len(h), "pairs_chained": len(pairs), "dead_reckoning": ate(x_dr, x_true)}
        for method, matches in chain.items():
            t1 = time.perf_counter()
            x_nodes, _, g = correct_trajectory(h, matches)
            res[method] = {**ate(x_nodes, x_true), "matches_kept": int(g.n_matches_kept),
                           "graph_time_s": time.perf_counter() - t1}
        for key in ("ate_rms_raw_m", "ate_rms_aligned_m", "final_error_m"):
            for who in ("acoustic", "acoustic_both_ways"):
                res[who][f"{key}_dead_reckoning_over_this"] = res["dead_reckoning"][key] / max(res[who][key], 1e-9)
        missions.append(res)
        log(f"mission {seed} done in {time.perf_counter() - t0:.1f} s: ATE raw DR {res['dead_reckoning']['ate_rms_raw_m']:.3f}"
            f" → {res['acoustic']['ate_rms_raw_m']:.3f} m, aligned {res['dead_reckoning']['ate_rms_aligned_m']:.3f} → "
            f"{res['acoustic']['ate_rms_aligned_m']:.3f} m")
    pairs_doc = {m: summary(v) for m, v in table.items()}
    pairs_doc["paired_acoustic_both_ways"] = paired(table, "acoustic_both_ways")
    pairs_doc["acoustic_nees"] = {k: nees_summary(v) for k, v in nees.items()}
    basin_doc = {"success": f"within {SUCCESS_M} m and {SUCCESS_DEG}° of the truth",
                 "initial_error": [{"translation_m": lv, "rotation_deg": 10.0 * lv} for lv in levels],
                 "success_rate": {m: [float(np.mean([o for o, _ in d[lv]])) for lv in levels] for m, d in basin.items()},
                 "same_answer": f"within {SAME_M} m and {SAME_DEG}° of the method's own answer from the dead-reckoning "
                                "prior (the basin alone, whatever the accuracy)",
                 "same_answer_rate": {m: [float(np.mean([a for _, a in d[lv]])) for lv in levels]
                                      for m, d in basin.items()},
                 "pairs_per_level": len(next(iter(next(iter(basin.values())).values())))}
    keys = ("ate_rms_raw_m", "ate_rms_aligned_m", "final_error_m")
    mission_doc = {"missions": missions,
                   "mean": {who: {k: float(np.mean([m[who][k] for m in missions])) for k in keys}
                            for who in ("dead_reckoning", "acoustic", "icp_line", "ndt", "acoustic_both_ways")}}
    mission_doc["mean_ratio_dead_reckoning_over_acoustic"] = {
        k: mission_doc["mean"]["dead_reckoning"][k] / mission_doc["mean"]["acoustic"][k] for k in keys}
    mission_doc["mean_ratio_dead_reckoning_over_acoustic_both_ways"] = {
        k: mission_doc["mean"]["dead_reckoning"][k] / mission_doc["mean"]["acoustic_both_ways"][k] for k in keys}
    return pairs_doc, basin_doc, mission_doc


def run_mcl(seeds) -> dict:
    out = []
    for seed in seeds:
        m_pose = np.array([0.5, 0.5, 0.3])
        rm = simulate_msis("pool", "micron", revolutions=1, trajectory=Trajectory.static(m_pose), seed=1000 + seed)
        base = replace(acoustic_field(rm.beams), x_world_frame=oplus(m_pose, rm.x_vehicle_sonar))
        fmap = mosaic([base])
        r = simulate_msis("pool", "micron", revolutions=4, trajectory="lawnmower", seed=seed)
        track = dead_reckoning_from_log(r.dvl, xy0_m=r.poses_true.x_world_vehicle[0, :2])
        h = Histories(r.beams, track, x_vehicle_sonar=r.x_vehicle_sonar, min_revolutions=1)
        tc = np.array([h.centre_time_s(k) for k in range(len(h))])
        x_true = oplus(r.trajectory.pose_at(tc - r.beams.time_s[0]), r.x_vehicle_sonar)
        t0 = time.perf_counter()
        res = monte_carlo_localisation(fmap.pyramid(), h, params=MclParams(), seed=seed, region=(-7.5, 7.5, -7.5, 7.5))
        dt = time.perf_counter() - t0
        e = [err(res.x_world_sonar[k], x_true[k]) for k in range(len(h))]
        out.append({"seed": seed, "first_converged_revolution": res.first_converged,
                    "error_m": [float(math.hypot(v[0], v[1])) for v in e],
                    "error_deg": [float(abs(math.degrees(v[2]))) for v in e],
                    "spread_m": [float(max(s[0], s[1])) for s in res.spread], "run_time_s": dt})
        log(f"mcl {seed}: converged at {res.first_converged}, final error {out[-1]['error_m'][-1]:.3f} m")
    conv = [o["first_converged_revolution"] for o in out]
    return {"scene": "pool", "preset": "micron", "particles": MclParams().n_particles,
            "start": "uniform over the pool (15 m × 15 m × 360°)", "runs": out,
            "converged_runs": int(sum(c >= 0 for c in conv)), "of": len(out),
            "final_error_m_max": float(max(o["error_m"][-1] for o in out)),
            "final_error_deg_max": float(max(o["error_deg"][-1] for o in out))}


def run_speed(repeats: int) -> dict:
    r = simulate_msis("harbour", "ictineu", revolutions=2, trajectory=Trajectory.line((12.0, -8.0, math.pi), 0.25), seed=7)
    track = dead_reckoning_from_log(r.dvl, xy0_m=r.poses_true.x_world_vehicle[0, :2])
    poses = track.poses()
    b0, b1 = r.beams.select(slice(0, 200)), r.beams.select(slice(200, 400))
    h = Histories(r.beams, track, x_vehicle_sonar=r.x_vehicle_sonar)
    pyr, scan = h.field(0), h.scan(1)
    x0, c0 = h.prior(0, 1)
    t_match = best_time(lambda: match_field(pyr, scan, x0, prior_cov=c0), repeats, warmup=True)
    t_field = best_time(lambda: acoustic_field(b0, poses=poses, x_vehicle_sonar=r.x_vehicle_sonar).pyramid(), repeats)
    t_scan = best_time(lambda: range_scan(b1, poses=poses, x_vehicle_sonar=r.x_vehicle_sonar), repeats)
    t_static = best_time(lambda: acoustic_field(b0).pyramid(), repeats)
    return {"revolution": {"beams": len(b0), "bins": int(b0.max_bins), "field_pixels": list(pyr[-1].shape),
                           "pixel_m": pyr[-1].resolution_m, "scan_points": len(scan)},
            "one_match_s": t_match, "target_s": 0.5,
            "field_build_motion_compensated_s": t_field, "field_build_static_s": t_static, "range_scan_s": t_scan,
            "match_plus_field_plus_scan_s": t_match + t_field + t_scan}


def run_real() -> dict:
    from ulscal.msis.recording import open_recording

    beams = open_recording(REAL)
    h = Histories(beams, static_track(beams.time_s[0], beams.time_s[-1]))
    m = match_pair(h, 0, 1, both_ways=False)
    mb = match_pair(h, 0, 1, both_ways=True)
    sd = np.sqrt(np.diag(m.cov))
    return {"recording": REAL.name, "revolutions": len(h), "pair": [0, 1],
            "displacement": {"x_m": float(m.x_ij[0]), "y_m": float(m.x_ij[1]), "theta_deg": float(math.degrees(m.x_ij[2]))},
            "sigma": {"x_m": float(sd[0]), "y_m": float(sd[1]), "theta_deg": float(math.degrees(sd[2]))},
            "within_0.2m_1deg": bool(math.hypot(m.x_ij[0], m.x_ij[1]) < 0.2 and abs(math.degrees(m.x_ij[2])) < 1.0),
            "both_ways": {"x_m": float(mb.x_ij[0]), "y_m": float(mb.x_ij[1]),
                          "theta_deg": float(math.degrees(mb.x_ij[2]))}}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--quick", action="store_true", help="one mission, fewer pairs (a smoke run)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.quick:
        seeds = seeds[:1]
    t0 = time.perf_counter()
    levels = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5)
    pairs, basin, mission = run_missions(seeds, 12 if args.quick else 40, 4 if args.quick else 10, levels)
    out = {"benchmark": "msis_matching",
           "setting": {"scene": "harbour", "preset": "ictineu", "trajectory": "line (12, -8) heading 180°, 0.05 m/s, "
                       "10 min", "dead_reckoning": "simulator DVL + compass (DeadReckoningNoise()), EKF",
                       "seeds": seeds, "gaps": list(GAPS)},
           "pairs": pairs, "basin": basin, "mission": mission,
           "mcl": run_mcl(seeds[:1] if args.quick else seeds),
           "speed": run_speed(args.repeats), "real": run_real()}
    out["total_time_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
