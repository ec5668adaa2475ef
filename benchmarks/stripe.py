"""Stripe extraction and triangulation throughput; prints one JSON document.

- detectors (`ulscal.laser.peaks.detect_stripe`, with laser-off subtraction) in frames/s at
  752×582 (uls100) and 1280×1024 (wide), beside a plain copy of the frame (the floor) and a
  naive per-row Python centre-of-mass loop: every method with one candidate per row
  (``max_peaks=1``, the default), the default method without a background (black level only),
  and the multi-peak path (``max_peaks`` 2 and 3) with its cost relative to ``max_peaks=1``;
  ``estimate_noise_dn`` for the per-frame noise figure;
- triangulation (`RefractiveCamera.pixel_to_water_ray` + `LaserFan.intersect` through the
  refracted fan) in points/s, beside a pinhole + dry-plane triangulation floor.

Best of several repeats on one core. Usage: python benchmarks/stripe.py [--repeats R]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (one thread per library before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

from ulscal.laser.fan import LaserFan  # noqa: E402
from ulscal.laser.peaks import METHODS, detect_stripe, estimate_noise_dn  # noqa: E402
from ulscal.scanner.device import load_device  # noqa: E402
from ulscal.sim.scene import Scene  # noqa: E402
from ulscal.sim.stripe import VirtualScanner  # noqa: E402


def naive_cog(frame, background):
    out = np.zeros(frame.shape[0])
    for v in range(frame.shape[0]):
        row = frame[v].astype(float) - background[v]
        k = int(np.argmax(row))
        lo, hi = max(0, k - 5), min(row.size, k + 6)
        w = np.clip(row[lo:hi], 0, None)
        out[v] = (w * np.arange(lo, hi)).sum() / max(w.sum(), 1e-12)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    out = {"benchmark": "stripe"}
    for name in ("uls100", "wide"):
        dev = load_device(name)
        vs = VirtualScanner(dev, Scene.wall(1.0, yaw_deg=10.0))
        f = vs.render(0, 1, rng=np.random.default_rng(0))
        off = vs.render(0, 1, laser=False, rng=np.random.default_rng(1))
        img, bg = f.image, off.image
        t_copy = best_time(lambda: img.copy(), args.repeats * 20, warmup=True)
        res = {"image_px": [int(img.shape[1]), int(img.shape[0])], "copy_frames_per_s": 1.0 / t_copy}
        t_one = {}
        for m in METHODS:
            t = best_time(lambda: detect_stripe(img, bg, method=m, threshold_dn=8), args.repeats, warmup=True)
            t_one[m] = t
            res[f"{m}_frames_per_s"] = 1.0 / t
            res[f"{m}_cost_vs_copy"] = t / t_copy
        t = best_time(lambda: detect_stripe(img, None, black_level_dn=dev.sensor.black_level_dn, threshold_dn=8),
                      args.repeats, warmup=True)
        res["gaussian_no_background_frames_per_s"] = 1.0 / t
        res["gaussian_no_background_cost_vs_copy"] = t / t_copy
        for m in ("gaussian", "cog"):
            for K in (2, 3):
                t = best_time(lambda: detect_stripe(img, bg, method=m, threshold_dn=8, max_peaks=K), args.repeats,
                              warmup=True)
                res[f"{m}_max_peaks{K}_frames_per_s"] = 1.0 / t
                res[f"{m}_max_peaks{K}_cost_vs_max_peaks1"] = t / t_one[m]
                res[f"{m}_max_peaks{K}_cost_vs_copy"] = t / t_copy
        t = best_time(lambda: estimate_noise_dn(img, bg), args.repeats, warmup=True)
        res["estimate_noise_dn_ms"] = 1e3 * t
        t_naive = best_time(lambda: naive_cog(img, bg), max(1, args.repeats // 2))
        res["naive_python_cog_frames_per_s"] = 1.0 / t_naive
        out[f"detect_{name}"] = res
        # triangulation of one frame's stripe, repeated to 10^5 points
        rc = dev.refractive_camera(vs.n_water)
        fan = LaserFan(dev.T_cam_laser, dev.laser_window(vs.n_water))
        q = np.column_stack([f.gt.u_px, f.gt.rows.astype(float)])
        q = np.tile(q, (max(1, 100_000 // len(q)), 1))
        n = q.shape[0]

        def refractive():
            o, d, _ = rc.pixel_to_water_ray(q)
            fan.intersect(o, d)

        def floor():
            v, _ = dev.camera.unproject(q)
            nrm = dev.T_cam_laser[:3, 1]
            off_ = nrm @ dev.T_cam_laser[:3, 3]
            t = off_ / (v @ nrm)
            return v * t[:, None]

        out[f"triangulate_{name}"] = {
            "points": n,
            "refractive_points_per_s": n / best_time(refractive, 2),
            "pinhole_dry_plane_points_per_s": n / best_time(floor, args.repeats),
        }
    out["targets"] = {"best_detector_frames_per_s_752x582": 1000, "best_detector_frames_per_s_1280x1024": 300,
                      "triangulation_points_per_s": 2e6}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
