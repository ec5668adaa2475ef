"""Cost of the jig report's stages on a simulated uls100 scan of the test jig; prints one JSON
document.

- registration: seconds per `register` call from the mounting pose (with its uniqueness
  restarts) and from a 10° / 5 cm offset start; the pose spread over the starts, mm and deg;
- measurements: seconds for all features (18 bosses, 3 spheres, flatness, planes);
- deviation: seconds for the signed cloud-to-mesh deviation of every point;
- points: the scan size (default step 0.2°, the whole −80…76° sector).

Best of several repeats on one core. Usage: python benchmarks/registration.py [--repeats R]
[--step-deg S]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (sets one thread per library before numpy loads)

import argparse
import json

import numpy as np

from ulscal.geometry.transforms import R_from_rotvec, apply_points, make_transform
from ulscal.jigs.models import load_jig
from ulscal.metrology.deviation import signed_deviation
from ulscal.metrology.features import MeasurementContext, measure_features
from ulscal.metrology.registration import model_points, pose_difference, register
from ulscal.metrology.synthetic import simulate_jig_scan


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--step-deg", type=float, default=0.2)
    args = ap.parse_args(argv)
    jig = load_jig("test_jig")
    scan = simulate_jig_scan(jig, seed=0, step_deg=args.step_deg)
    c = scan.cloud
    model_points(jig)                                   # the model is built once and cached
    ref = register(c["xyz"], jig, sigma_m=c["sigma_m"])
    T_off = make_transform(R_from_rotvec(np.radians([0.0, 3.0, 9.5])), [0.04, -0.03, 0.02]) @ jig.mount["T_jig_body"]
    res = {}
    t_mount = best_time(lambda: res.setdefault("a", register(c["xyz"], jig, sigma_m=c["sigma_m"])), args.repeats)
    t_off = best_time(lambda: res.__setitem__("b", register(c["xyz"], jig, T_init=T_off, sigma_m=c["sigma_m"])),
                      args.repeats)
    spread = pose_difference(ref.T_jig_body, res["b"].T_jig_body)
    truth = pose_difference(scan.T_jig_body, ref.T_jig_body)
    p_jig = apply_points(ref.T_jig_body, c["xyz"])

    def features():
        ctx = MeasurementContext(p_jig, c["sigma_m"], c["frame"], ref.T_jig_body[:3, 3], jig,
                                 axis_jig=ref.T_jig_body[:3, 2])
        return measure_features(ctx)

    t_feat = best_time(features, max(1, args.repeats - 1))
    t_dev = best_time(lambda: signed_deviation(p_jig, jig, origin_jig=ref.T_jig_body[:3, 3], sigma_m=c["sigma_m"]),
                      args.repeats)
    out = {"benchmark": "registration", "points": int(c["xyz"].shape[0]), "step_deg": args.step_deg,
           "register_from_mount_s": t_mount, "register_from_offset_s": t_off,
           "offset_start_spread_mm": spread[0], "offset_start_spread_deg": spread[1],
           "pose_error_vs_truth_mm": truth[0], "pose_error_vs_truth_deg": truth[1],
           "pose_sigma_mm": ref.sigma_position_mm, "pose_sigma_deg": ref.sigma_rotation_deg,
           "features_s": t_feat, "deviation_s": t_dev,
           "deviation_points_per_s": c["xyz"].shape[0] / t_dev}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
