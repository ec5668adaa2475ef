"""Refraction-aware triangulation throughput; prints one JSON document.

Per reference device (`uls100`, `wide`; sea water 10 °C / 35 PSU), on realistic stripe pixels
(``--profiles`` frames × every image row, walls perpendicular to the optical axis at depths
spread over the device's range, 0.1 px of jitter on the columns):

- ``exact``: `triangulate_exact` (port back-projection + fan-angle solve), with the ``∂p/∂u``
  Jacobian (3 evaluations) and points only (1 evaluation);
- ``fast``: the certified lookup table (`TriangulationTable.lookup`, Jacobian included), and
  its largest deviation from the exact path on these pixels;
- ``floor``: pinhole + dry plane (`pinhole_plane_triangulate`: undistort, one ray–plane
  intersection; no port, no refraction) — the least a line scanner can do per point;
- ``assemble_scan``: the whole profiles → body-frame cloud, with the table and with the exact
  path, with σ_u given per row and with σ_u estimated from the stripe
  (`ulscal.laser.noise.stripe_noise_px`, batched); and the *default path* of a conversion —
  σ_u estimated and a per-row stripe signal (peak DN varying along the stripe), so the
  along-stripe blur correction runs (`assemble_scan_default_points_per_s`);
- ``table_build_s``: building the table (nodes + certification), and its size.

Best of ``--repeats`` on one core (the thread variables are set to 1 before numpy loads).
Target (DESIGN §7): ≥ 2·10⁶ points/s on one core. Usage:

    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/triangulation.py [--profiles F] [--repeats R]
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import best_time  # noqa: E402  (one thread per library before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402

import numpy as np  # noqa: E402

from ulscal.optics.water import Water  # noqa: E402
from ulscal.scanner.assemble import ScannerModel, assemble_scan  # noqa: E402
from ulscal.scanner.device import load_device  # noqa: E402
from ulscal.scanner.naive import pinhole_plane_triangulate  # noqa: E402
from ulscal.scanner.triangulation import TriangulationTable, triangulate_exact  # noqa: E402

DEPTHS_M = {"uls100": (0.3, 3.0), "wide": (0.5, 1.5)}


def stripe_profiles(model, n_profiles: int, depth_range_m, rng):
    """Per profile, the stripe a wall at camera depth Z (spread over ``depth_range_m``) makes:
    fan points at that depth projected forward into the image, the column interpolated on
    every integer row, plus 0.1 px of jitter. Returns ``(step, direction, u_px, valid)`` tuples."""
    cam = model.camera
    H = cam.camera.height_px
    phi = np.linspace(-0.75, 0.75, 4 * H)
    a, e, ok = model.fan.rays(phi)
    rows = np.arange(H, dtype=float)
    kin = model.kinematics
    steps = np.linspace(kin.step_for_angle(-60.0), kin.step_for_angle(60.0), n_profiles).astype(int)
    out = []
    for k, z in enumerate(np.geomspace(*depth_range_m, n_profiles)):
        s = (z - a[:, 2]) / e[:, 2]
        q, okq = cam.water_to_pixel(a + s[:, None] * e)
        good = ok & okq & (s > 0) & cam.in_image(q)
        v, u = q[good, 1], q[good, 0]
        order = np.argsort(v)
        v, u = v[order], u[order]
        valid = (rows >= v[0]) & (rows <= v[-1])
        u_row = np.where(valid, np.interp(rows, v, u) + rng.normal(0.0, 0.1, H), 0.0)
        valid &= (u_row >= 0) & (u_row <= cam.camera.width_px - 1)
        out.append((int(steps[k]), 1, np.where(valid, u_row, 0.0), valid))
    return out


def bench_device(name: str, n_profiles: int, repeats: int) -> dict:
    dev = load_device(name)
    n_water = float(Water(10.0, 35.0).refractive_index(dev.laser.wavelength_nm))
    model = ScannerModel.from_device(dev, n_water)
    rng = np.random.default_rng(0)
    profiles = stripe_profiles(model, n_profiles, DEPTHS_M[name], rng)
    q = np.concatenate([np.column_stack([p[2][p[3]], np.flatnonzero(p[3]).astype(float)]) for p in profiles])
    with_sigma = [(*p, np.full(p[2].shape, 0.1)) for p in profiles]
    rows_f = np.arange(profiles[0][2].size, dtype=float)
    with_signal = [(*p, None, 120.0 + 60.0 * np.sin(rows_f / 37.0 + k)) for k, p in enumerate(profiles)]
    n = q.shape[0]

    tab = model.triangulation_table()               # built on first use, kept on the model
    t_build = min([tab.build_time_s] + [TriangulationTable.build(model.camera, model.fan).build_time_s
                                        for _ in range(min(repeats, 2) - 1)])

    T_cl = dev.T_cam_laser
    n_plane = T_cl[:3, 1]
    d_plane = float(n_plane @ T_cl[:3, 3])
    t_exact = best_time(lambda: triangulate_exact(model.camera, model.fan, q), repeats)
    t_exact_pts = best_time(lambda: triangulate_exact(model.camera, model.fan, q, jacobian=False), repeats)
    t_fast = best_time(lambda: tab.lookup(model.camera, model.fan, q), repeats, warmup=True)
    t_floor = best_time(lambda: pinhole_plane_triangulate(dev.camera, n_plane, d_plane, q), repeats)
    t_asm = best_time(lambda: assemble_scan(model, with_sigma), repeats)
    t_asm_est = best_time(lambda: assemble_scan(model, profiles), repeats)
    t_asm_default = best_time(lambda: assemble_scan(model, with_signal), repeats)
    t_asm_exact = best_time(lambda: assemble_scan(model, with_sigma, method="exact"), max(1, repeats - 1))

    p_e, _, _, ok_e = triangulate_exact(model.camera, model.fan, q)
    p_t, _, _, ok_t = tab.lookup(model.camera, model.fan, q)
    _, _, inside = tab.locate(q[:, 0], q[:, 1])
    cloud = assemble_scan(model, with_sigma)
    return {
        "image": [dev.camera.width_px, dev.camera.height_px], "n_water": round(n_water, 6),
        "profiles": n_profiles, "points": int(n), "cloud_points": int(cloud.p_body.shape[0]),
        "depth_range_m": list(DEPTHS_M[name]),
        "exact_points_per_s": n / t_exact, "exact_points_only_per_s": n / t_exact_pts,
        "fast_points_per_s": n / t_fast, "floor_points_per_s": n / t_floor,
        "fast_over_floor_time_ratio": t_fast / t_floor, "fast_speedup_over_exact": t_exact / t_fast,
        "assemble_scan_points_per_s": n / t_asm,
        "assemble_scan_sigma_estimated_points_per_s": n / t_asm_est,
        "assemble_scan_default_points_per_s": n / t_asm_default,
        "assemble_scan_exact_points_per_s": n / t_asm_exact,
        "table_build_s": t_build, "table_step_px": tab.step_px, "table_mbytes": tab.nbytes / 1e6,
        "table_trusted_fraction": tab.trusted_fraction, "table_served_fraction": float(inside.mean()),
        "fast_vs_exact_max_m": float(np.max(np.linalg.norm(p_t - p_e, axis=1)[ok_e & ok_t], initial=0.0)),
        "valid_agree": bool(np.array_equal(ok_e, ok_t)),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profiles", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--devices", nargs="+", default=["uls100", "wide"])
    args = ap.parse_args(argv)
    result = {
        "benchmark": "triangulation",
        "machine": {"python": platform.python_version(), "numpy": np.__version__,
                    "cpu": platform.processor() or platform.machine()},
        "devices": {name: bench_device(name, args.profiles, args.repeats) for name in args.devices},
        "targets": {"fast_points_per_s_min": 2e6, "fast_vs_exact_max_m": 1e-7},
    }
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
