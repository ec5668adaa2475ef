"""MSIS corners (issue 13): speed of segmentation → corners beside the sonar's beam rate, and the
acceptance table on the simulator (`ulscal.sim.msis`), the refined pipeline beside seed 000's.

Prints one JSON document. Usage::

    python benchmarks/msis_corners.py [--seeds 100] [--moving-seeds 40] [--harbour-seeds 30] [--quick]

Scoring (the simulator's exact scene truth; docs/msis_corners.md §6):

- a true corner is *in view* of a turn when it lies within the head's range (less 0.5 m) of the
  sonar with nothing in the way, the sonar where it was at the ping whose beam swept the corner
  (a moving vehicle crosses most of the pool in a turn); it is *observable* when, besides, both
  its walls meet that beam at ≤ 60° (the simulator's walls return −21 dB at 60°, §4 of
  docs/msis_simulator.md: beyond, the wall near the corner sinks into the seabed wash);
- a detection matches the nearest true corner within 0.3 m (one detection a corner); recall =
  matched / true corners of the 70–120° band (in view, observable); a detection farther than
  1 m from every true corner is a *ghost*; one between 0.3 and 1 m is *misplaced*;
- position RMS and NEES over the matched detections (NEES = eᵀΣ⁻¹e, 2 for a consistent
  covariance); positions are compared in the world, the sonar frame placed by the true sonar pose
  at the turn's central time (so that a static vehicle's output, in its sonar frame, is scored too).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (sets one thread per process)

from ulscal.geometry.se2 import oplus_point  # noqa: E402
from ulscal.msis.corners import detect_scan_corners, run_corners  # noqa: E402
from ulscal.msis.dead_reckoning import dead_reckoning_from_log  # noqa: E402
from ulscal.msis.rosbag import read_bag  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FULL = ROOT.parent / "shared" / "data" / "real" / "msis_miniking" / "full_sonar_scan_2015-05-26-11-38-04.bag"
BAND = (70.0, 120.0)


def speed(quick: bool) -> dict:
    beams = read_bag(FULL)
    rate = beams.beam_rate_hz
    two = beams.select(slice(0, 800))
    out = {"input": FULL.name, "sonar_beam_rate_hz": rate, "beams": len(two)}
    for pre in ("adaptive", "paper"):
        t = best_time(lambda: run_corners(two, pre), 3 if quick else 7, warmup=True)
        out[pre] = {"s": t, "beams_per_s": len(two) / t, "x_beam_rate": len(two) / t / rate}
    try:
        from ulscal.sim.msis import simulate_msis
    except ImportError:
        return out
    res = simulate_msis("pool", "micron", revolutions=1, seed=0)
    b = res.beams
    rate_m = 1.0 / float(np.median(np.diff(b.time_s)))
    sim = {"input": "simulated pool, Micron DST preset (600 bins)", "sonar_beam_rate_hz": rate_m, "beams": len(b)}
    for pre in ("adaptive", "paper"):
        t = best_time(lambda: detect_scan_corners(b, pre, closed=True), 3 if quick else 7, warmup=True)
        sim[pre] = {"s": t, "beams_per_s": len(b) / t, "x_beam_rate": len(b) / t / rate_m}
    out["micron"] = sim
    return out


# ------------------------------------------------------------------------------------------ scoring
def _segments(res) -> np.ndarray:
    segs = [s for w in res.scene.truth_dict()["walls"] for s in w["segments_world_m"]]
    return np.asarray(segs, float).reshape(-1, 2, 2)


def _in_sight(o, T, segs) -> np.ndarray:
    """Corners T (C, 2) seen from o (2,) with no wall segment in between."""
    out = np.ones(len(T), bool)
    a, b = segs[:, 0], segs[:, 1]
    e = b - a
    for j, t in enumerate(T):
        d = t - o
        L = float(np.hypot(*d))
        det = d[0] * (-e[:, 1]) - d[1] * (-e[:, 0])
        ok = np.abs(det) > 1e-12
        rhs = a - o
        u = (rhs[:, 0] * (-e[:, 1]) - rhs[:, 1] * (-e[:, 0])) / np.where(ok, det, 1.0)
        v = (d[0] * rhs[:, 1] - d[1] * rhs[:, 0]) / np.where(ok, det, 1.0)
        out[j] = not np.any(ok & (u > 1e-6) & (u < 1.0 - 0.05 / L) & (v >= 0) & (v <= 1))
    return out


def _sweep_beams(res, T) -> np.ndarray:
    """(C,) index of the ping whose beam pointed nearest each corner T (C, 2), true poses."""
    xw = res.x_world_sonar
    heading = xw[:, 2] + res.beams.bearing_rad
    ang = np.arctan2(T[:, None, 1] - xw[None, :, 1], T[:, None, 0] - xw[None, :, 0])
    return np.argmin(np.abs(np.angle(np.exp(1j * (ang - heading[None, :])))), axis=1).astype(np.int64)


def _seen_from(res, T) -> np.ndarray:
    """(C, 2) true sonar position at the ping whose beam swept each corner T (C, 2)."""
    return res.x_world_sonar[_sweep_beams(res, T), :2] if len(T) else np.zeros((0, 2))


def _static_reference(res, pool, seed: int) -> tuple[int, int]:
    """Like for like: each corner in view of a moving turn, looked for in a *stationary* turn at
    the true vehicle pose of the ping that swept it. Returns ``(found within 0.3 m, in view)``."""
    from ulscal.sim.msis import Trajectory, simulate_msis

    truth = res.scene.truth_dict()["corners"]
    T = np.array([t["xy_world_m"] for t in truth]).reshape(-1, 2)
    A = np.array([t["angle_deg"] for t in truth])
    xw = res.x_world_sonar
    segs = _segments(res)
    found = view = 0
    for j, (t, k) in enumerate(zip(T, _sweep_beams(res, T))):
        o = xw[k, :2]
        if not (BAND[0] <= A[j] <= BAND[1] and np.hypot(*(t - o)) < res.beams.range_m[0] - 0.5
                and _in_sight(o, T[j:j + 1], segs)[0]):
            continue
        view += 1
        xv = res.poses_true.at(res.beams.time_s[k:k + 1])[0]
        st = simulate_msis(pool, res.preset, revolutions=1, seed=seed, trajectory=Trajectory.static(xv))
        cs = detect_scan_corners(st.beams, "adaptive", closed=True).corners
        if len(cs):
            xy = oplus_point(st.x_world_sonar[0], cs.xy_m)
            found += int(np.min(np.hypot(*(xy - t).T)) < 0.3)
    return found, view


def _incidence_deg(o, T, truth) -> np.ndarray:
    """The larger incidence of a corner's two walls for a beam from o, degrees."""
    out = []
    for t, c in zip(T, truth):
        v = (t - o) / max(np.hypot(*(t - o)), 1e-9)
        inc = [math.degrees(math.acos(min(1.0, abs(v @ np.array([-d[1], d[0]]))))) for d in (c["d1_world"], c["d2_world"])]
        out.append(max(inc))
    return np.asarray(out)


class Tally:
    def __init__(self):
        self.turns = 0
        self.in_view = self.observable = self.found_view = self.found_obs = 0
        self.ghosts = self.misplaced = self.outside_band = 0
        self.err, self.nees, self.aerr, self.obs_match = [], [], [], []
        self.ghost_xy = []

    def add(self, res, sc, *, frame_pose=None):
        """Score one turn: ``sc`` a ScanCorners of ``res``; ``frame_pose`` places its frame in the
        true world (default: the true sonar pose at the frame's time)."""
        self.turns += 1
        cs = sc.corners
        i = int(np.argmin(np.abs(res.beams.time_s - sc.points.time_frame_s)))
        xw = res.x_world_sonar[i] if frame_pose is None else frame_pose
        c, s = math.cos(xw[2]), math.sin(xw[2])
        R = np.array([[c, -s], [s, c]])
        xy = oplus_point(xw, cs.xy_m) if len(cs) else np.zeros((0, 2))
        cov = R @ cs.cov_m2 @ R.T + cs.pose_cov_world_m2      # the poses' uncertainty too (zero: static)
        truth = res.scene.truth_dict()["corners"]
        T = np.array([t["xy_world_m"] for t in truth]).reshape(-1, 2)
        A = np.array([t["angle_deg"] for t in truth])
        # each corner as the beam that swept it saw it: the true sonar position at that ping
        # (one position for a static sonar; a moving one has crossed the pool by the turn's end)
        O = _seen_from(res, T)
        segs = _segments(res)
        rng = np.hypot(*(T - O).T) if len(T) else np.zeros(0)
        inband = (A >= BAND[0]) & (A <= BAND[1])
        sight = np.array([_in_sight(O[j], T[j:j + 1], segs)[0] for j in range(len(T))], bool)
        inc = np.array([_incidence_deg(O[j], T[j:j + 1], truth[j:j + 1])[0] for j in range(len(T))])
        view = inband & (rng < res.beams.range_m[0] - 0.5) & sight
        obs = view & (inc <= 60.0)
        self.in_view += int(view.sum())
        self.observable += int(obs.sum())
        used = set()
        for k in range(len(cs)):
            d = np.hypot(*(T - xy[k]).T)
            j = int(np.argmin(d))
            if d[j] < 0.3 and j not in used:
                used.add(j)
                self.found_view += int(view[j])
                self.found_obs += int(obs[j])
                self.outside_band += int(not inband[j])
                e = xy[k] - T[j]
                self.err.append(float(np.hypot(*e)))
                self.nees.append(float(e @ np.linalg.solve(cov[k], e)))
                self.aerr.append(math.degrees(cs.angle_rad[k]) - A[j])
                self.obs_match.append(bool(obs[j]))
            elif d[j] < 1.0:
                self.misplaced += 1
                self.outside_band += int(not inband[j])
            else:
                self.ghosts += 1
                self.ghost_xy.append([round(float(v), 2) for v in xy[k]])

    def table(self) -> dict:
        e, n = np.asarray(self.err), np.asarray(self.nees)
        ob = np.asarray(self.obs_match, bool)
        per100 = 100.0 / max(self.turns, 1)
        return {
            "turns": self.turns,
            "recall_in_view": self.found_view / self.in_view if self.in_view else None,
            "corners_in_view": self.in_view,
            "recall_observable": self.found_obs / self.observable if self.observable else None,
            "corners_observable": self.observable,
            "ghosts_per_100_turns": self.ghosts * per100,
            "misplaced_0p3_to_1m_per_100_turns": self.misplaced * per100,
            "reported_outside_band": self.outside_band,
            "position_rms_m": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
            "mean_nees": float(np.mean(n)) if n.size else None,
            "median_nees": float(np.median(n)) if n.size else None,
            "angle_rms_deg": float(np.sqrt(np.mean(np.square(self.aerr)))) if self.aerr else None,
            "observable_position_rms_m": float(np.sqrt(np.mean(e[ob] ** 2))) if ob.any() else None,
            "observable_mean_nees": float(np.mean(n[ob])) if ob.any() else None,
            "ghosts_at": self.ghost_xy[:10],
        }


def acceptance(seeds: int, moving_seeds: int, harbour_seeds: int) -> dict:
    from ulscal.sim.msis import Trajectory, load_msis_scene, simulate_msis

    pool = load_msis_scene("pool")
    out = {}
    t0 = time.perf_counter()
    tallies = {"adaptive": Tally(), "paper": Tally()}
    for seed in range(seeds):
        res = simulate_msis(pool, "micron", revolutions=1, seed=seed)
        for pre, tally in tallies.items():
            tally.add(res, detect_scan_corners(res.beams, pre, closed=True))
    out["pool_stationary_micron"] = {pre: t.table() for pre, t in tallies.items()}
    out["pool_stationary_micron"]["start_pose"] = list(pool.start_x_world_vehicle)
    # the same turns with rougher walls than the scene's tiles (the echo model's mirror-like
    # default, diffuse −15 dB, after seed 000's "very little or no signal from the walls further
    # away"): how the figures depend on the wall model
    sens = {}
    for ddb in (-10.0, -6.0):
        scene = replace(pool, seg_diffuse_db=np.full_like(pool.seg_diffuse_db, ddb))
        t = Tally()
        for seed in range(seeds):
            res = simulate_msis(scene, "micron", revolutions=1, seed=seed)
            t.add(res, detect_scan_corners(res.beams, "adaptive", closed=True))
        sens[f"walls_diffuse_{ddb:+.0f}_db"] = t.table()
    out["pool_stationary_micron_wall_model"] = sens
    # the same at random stationary poses in the pool (corners seen from the middle are at 45°)
    tallies = {"adaptive": Tally(), "paper": Tally()}
    for seed in range(seeds // 2):
        g = np.random.default_rng(1000 + seed)
        x0 = (g.uniform(-4, 4), g.uniform(-4, 4), g.uniform(-math.pi, math.pi))
        res = simulate_msis(pool, "micron", revolutions=1, seed=seed, trajectory=Trajectory.static(x0))
        for pre, tally in tallies.items():
            tally.add(res, detect_scan_corners(res.beams, pre, closed=True))
    out["pool_stationary_micron_random_poses"] = {pre: t.table() for pre, t in tallies.items()}
    # moving at 0.3 m/s, 40 s a turn (12 m): along the start heading across the pool, and the
    # scene's lawnmower (with turns); no poses, dead reckoning (its covariance in the corners'),
    # the true poses
    rough = replace(pool, seg_diffuse_db=np.full_like(pool.seg_diffuse_db, -6.0))
    for traj, scene, tag in (("line", pool, ""), ("lawnmower", pool, ""), ("lawnmower", rough, "_walls_diffuse_-6_db")):
        tallies = {"not_compensated": Tally(), "dead_reckoning": Tally(), "true_poses": Tally(),
                   "paper_dead_reckoning": Tally()}
        ref_found = ref_view = 0
        for seed in range(moving_seeds):
            res = simulate_msis(scene, "micron", revolutions=1, seed=seed, trajectory=traj, speed_m_s=0.3)
            f, v = _static_reference(res, scene, seed)
            ref_found, ref_view = ref_found + f, ref_view + v
            xvs = res.x_vehicle_sonar
            tallies["not_compensated"].add(res, detect_scan_corners(res.beams, "adaptive", closed=True))
            # dead reckoning as a user has it: the EKF of the DVL/compass log (`ulscal.msis.
            # dead_reckoning`), whose covariance carries the sensors' biases (the simulator's own
            # integration, `poses_dr`, leaves them out)
            dr = dead_reckoning_from_log(res.dvl, xy0_m=res.poses_true.x_world_vehicle[0, :2]).poses()
            for name, pre, poses in (("dead_reckoning", "adaptive", dr),
                                     ("true_poses", "adaptive", res.poses_true),
                                     ("paper_dead_reckoning", "paper", dr)):
                sc = detect_scan_corners(res.beams, pre, poses=poses, x_vehicle_sonar=xvs, closed=True)
                # the output frame as the poses place it (dead reckoning's error included)
                tallies[name].add(res, sc, frame_pose=sc.points.x_world_frame)
        key = f"pool_moving_0p3_m_s_micron_{traj}{tag}"
        out[key] = {k: t.table() for k, t in tallies.items()}
        out[key]["stationary_at_the_same_poses"] = {
            "recall_in_view": ref_found / ref_view if ref_view else None, "corners_in_view": ref_view,
            "what": "each corner in view of a moving turn looked for in a stationary turn at the true pose of "
                    "the ping that swept it (the same geometry without the motion)"}
    # harbour: corners of 28–169°, concave and convex; the Ictineu head of seed 001
    tallies = {"adaptive": Tally(), "paper": Tally()}
    for seed in range(harbour_seeds):
        res = simulate_msis("harbour", "ictineu", revolutions=1, seed=seed)
        for pre, tally in tallies.items():
            tally.add(res, detect_scan_corners(res.beams, pre, closed=True))
    out["harbour_stationary_ictineu"] = {pre: t.table() for pre, t in tallies.items()}
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100, help="stationary pool turns (default: %(default)s)")
    ap.add_argument("--moving-seeds", type=int, default=40, help="moving pool turns (default: %(default)s)")
    ap.add_argument("--harbour-seeds", type=int, default=30, help="harbour turns (default: %(default)s)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats and turns (a smoke run)")
    a = ap.parse_args(argv)
    if a.quick:
        a.seeds, a.moving_seeds, a.harbour_seeds = 10, 4, 3
    doc = {"speed": speed(a.quick)}
    try:
        import ulscal.sim.msis  # noqa: F401  (is the simulator there?)
    except ImportError:
        doc["acceptance"] = "the simulator (ulscal.sim.msis) is not available"
    else:
        doc["acceptance"] = acceptance(a.seeds, a.moving_seeds, a.harbour_seeds)
    print(json.dumps(doc, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
