"""Throughput of the refraction-aware camera model; prints one JSON document.

Back-projection (pixel → ray in water) and forward projection (water point → pixel) of 10^6
points through a 2-layer flat port, each beside the same camera model (distortion included)
without a port — the floor. Best of several repeats on one core, so that a noisy shared machine
disturbs the figures less; compare the ratios, which are measured in the same run.

Usage: python benchmarks/optics.py [--points N] [--repeats R]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (sets one thread per library before numpy loads)

import argparse
import json
import platform

import numpy as np

from ulscal.camera.pinhole import CameraModel
from ulscal.camera.refractive import RefractiveCamera
from ulscal.optics.flatport import FlatPort, PortLayer


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    cam = CameraModel(752, 582, 420.0, 421.0, 377.2, 289.1, (-0.08, 0.015, 3e-4, -2e-4, -0.002))
    tilt = np.radians(3.0)
    port = FlatPort([np.sin(tilt), 0.0, np.cos(tilt)], 0.008,
                    (PortLayer(0.010, 1.5195, "bk7"), PortLayer(0.004, 1.7717, "sapphire")), 1.3430)
    rc = RefractiveCamera(cam, port)
    rng = np.random.default_rng(0)
    n = args.points
    q = np.column_stack([rng.uniform(-0.5, cam.width_px - 0.5, n), rng.uniform(-0.5, cam.height_px - 0.5, n)])
    o, d, ok = rc.pixel_to_water_ray(q)
    p_water = o + d * rng.uniform(0.1, 3.0, n)[:, None]
    v_air, _ = cam.unproject(q)
    p_dry = v_air * rng.uniform(0.1, 3.0, n)[:, None]

    t_floor_back = best_time(lambda: cam.unproject(q), args.repeats)
    t_back = best_time(lambda: rc.pixel_to_water_ray(q), args.repeats)
    t_floor_fwd = best_time(lambda: cam.project(p_dry), args.repeats)
    t_fwd = best_time(lambda: rc.water_to_pixel(p_water), args.repeats)
    t_port_fwd = best_time(lambda: port.forward_project(p_water), args.repeats)

    q2, ok2 = rc.water_to_pixel(p_water)
    result = {
        "benchmark": "optics",
        "points": n,
        "port": "2 layers (10 mm BK7 + 4 mm sapphire), tilted 3°, 752×582 camera with distortion",
        "machine": {"python": platform.python_version(), "numpy": np.__version__, "cpu": platform.processor() or platform.machine()},
        "back_projection_points_per_s": n / t_back,
        "back_projection_floor_points_per_s": n / t_floor_back,
        "back_projection_cost_ratio": t_back / t_floor_back,
        "forward_projection_points_per_s": n / t_fwd,
        "forward_projection_floor_points_per_s": n / t_floor_fwd,
        "forward_projection_cost_ratio": t_fwd / t_floor_fwd,
        "port_forward_solve_points_per_s": n / t_port_fwd,
        "round_trip_max_px": float(np.max(np.linalg.norm(q2 - q, axis=1)[ok2 & ok])),
        "targets": {"back_projection_cost_ratio_max": 4.0, "forward_projection_points_per_s_min": 1e6},
    }
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
