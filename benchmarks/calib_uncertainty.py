"""Are the intrinsics' standard deviations honest? A seeded study on the virtual scanner.

For each run: ``--views`` random, well-spread poses of a 9×6 chessboard (25 mm squares) in
front of the ``--device`` camera in air, rendered with the default sensor noise
(`ulscal.sim.targets_render`), corners detected by `ulscal.calib.detect` (not the renderer's
truth), intrinsics by `ulscal.calib.intrinsics.calibrate_intrinsics`. Against the device's true
intrinsics it records, per parameter, the normalised error ``z = (estimate − truth) / σ``.

Honest σ: ``z`` ≈ N(0, 1): std(z) ≈ 1 and |z| ≤ 3 in ≈ 99.7 % of the runs (acceptance: ≥ 90 %).
Also printed: relative focal errors (acceptance ≤ 0.1 %), RMS, timings.

Usage::

    python benchmarks/calib_uncertainty.py [--runs 20] [--views 12] [--device uls100] [--seed 1000]

prints one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def run_study(runs: int = 20, views: int = 12, device: str = "uls100", seed: int = 1000, square_mm: float = 25.0,
              cols: int = 9, rows: int = 6, model: str = "k1k2p1p2k3") -> dict:
    import numpy as np

    from ulscal.calib.detect import detect_corners
    from ulscal.calib.errors import DetectionError
    from ulscal.calib.intrinsics import calibrate_intrinsics
    from ulscal.jigs.targets import ChessboardTarget
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses, render_target_view

    dev = load_device(device)
    cam = dev.camera
    target = ChessboardTarget(cols, rows, square_mm / 1000.0)
    out_runs = []
    t_render = t_detect = t_cal = 0.0
    names = None
    truth = None
    for k in range(runs):
        rng = np.random.default_rng(seed + k)
        poses = random_board_poses(dev, target, views, rng)
        obj, img, nm, ids = [], [], [], []
        n_fail = 0
        n_order = 0
        for j, T in enumerate(poses):
            t0 = time.perf_counter()
            ti = render_target_view(dev, target, T, rng=rng)
            t1 = time.perf_counter()
            try:
                d = detect_corners(ti.image, target, name=f"run{k:02d}_view{j:02d}")
            except DetectionError:
                n_fail += 1
                continue
            finally:
                t_render += t1 - t0
                t_detect += time.perf_counter() - t1
            err = np.linalg.norm(d.corners_px - ti.corners_px[d.ids], axis=1)
            n_order += int(np.median(err) > 1.0)
            obj.append(d.object_points)
            img.append(d.corners_px)
            nm.append(d.file)
            ids.append(d.ids)
        t0 = time.perf_counter()
        r = calibrate_intrinsics(obj, img, (cam.width_px, cam.height_px), names=nm, corner_ids=ids, model=model)
        t_cal += time.perf_counter() - t0
        if truth is None:
            names = r.param_names
            full = np.zeros(len(names) - 4)
            full[: len(cam.dist)] = cam.dist
            truth = np.concatenate([[cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px], full])
        free = np.array([n in r.free for n in names])
        z = np.where(free, (r.params - truth) / np.where(r.sigma > 0, r.sigma, 1.0), 0.0)
        out_runs.append({
            "seed": seed + k, "n_views_used": r.n_views_used, "n_detect_failed": n_fail, "n_misordered": n_order,
            "rejected": r.rejected, "rms_px": r.rms_px,
            "z": {n: float(v) for n, v, f in zip(names, z, free) if f},
            "sigma": {n: float(s) for n, s, f in zip(names, r.sigma, free) if f},
            "sigma_over_opencv": {n: float(s / so) for n, s, so, f in zip(names, r.sigma, r.sigma_opencv, free)
                                  if f and so > 0},
            "fx_rel_err": float((r.camera.fx_px - cam.fx_px) / cam.fx_px),
            "fy_rel_err": float((r.camera.fy_px - cam.fy_px) / cam.fy_px),
        })
    free_names = list(out_runs[0]["z"])
    Z = np.array([[run["z"][n] for n in free_names] for run in out_runs])
    fx = np.array([run["fx_rel_err"] for run in out_runs])
    fy = np.array([run["fy_rel_err"] for run in out_runs])
    return {
        "device": device, "runs": runs, "views_per_run": views, "target": target.to_dict(), "model": model,
        "truth": {n: float(v) for n, v in zip(names, truth)},
        "within_3sigma_fraction": {n: float(np.mean(np.abs(Z[:, i]) <= 3.0)) for i, n in enumerate(free_names)},
        "z_std": {n: float(np.std(Z[:, i], ddof=1)) for i, n in enumerate(free_names)},
        "z_mean": {n: float(np.mean(Z[:, i])) for i, n in enumerate(free_names)},
        "focal_rel_err_max_abs": {"fx": float(np.max(np.abs(fx))), "fy": float(np.max(np.abs(fy)))},
        "focal_rel_err_rms": {"fx": float(np.sqrt(np.mean(fx ** 2))), "fy": float(np.sqrt(np.mean(fy ** 2)))},
        "rms_px_median": float(np.median([run["rms_px"] for run in out_runs])),
        "n_rejected_views_total": int(sum(len(run["rejected"]) for run in out_runs)),
        "n_detect_failed_total": int(sum(run["n_detect_failed"] for run in out_runs)),
        "n_misordered_total": int(sum(run["n_misordered"] for run in out_runs)),
        "timing_s": {"render": t_render, "detect": t_detect, "calibrate": t_cal},
        "per_run": out_runs,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--device", default="uls100")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--model", default="k1k2p1p2k3")
    p.add_argument("--brief", action="store_true", help="omit the per-run records")
    a = p.parse_args(argv)
    res = run_study(a.runs, a.views, a.device, a.seed, model=a.model)
    if a.brief:
        res.pop("per_run")
    json.dump(res, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
