"""Seeded study of the head-geometry calibration (`ulscal.calib.head`); prints JSON.

For each device (``uls100``, ``wide``) and seed, an as-built "true" device is drawn around the
profile (axis tilt ~0.1°, axis point ±0.5 mm, zero offset ±1°, backlash 6–15 arcmin), the
calibration scan of the built-in fixture is rendered on the virtual scanner
(`render_target_view(..., medium="water", n_water=1.0)`: through the camera port, air
outside, by forward projection), corners are detected with `ulscal.calib.detect`, and the head
is calibrated from the nominal device. Reported per device: errors against the truth, the
reported σ, normalised errors (z = error / σ: RMS and the fraction beyond 3) and timings —
for the image pipeline and, as a reference for the estimator alone, for exact corner
projections with seeded Gaussian noise (independent + a per-view shift). Finally the
sensitivity of the result to an error of the intrinsics (fx, fy +0.1 %) and of T_head_cam.

Usage: ``python benchmarks/calib_head.py [--seeds 10] [--devices uls100,wide] [--gauss-seeds 40]``
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from ulscal.calib.detect import detect_corners
from ulscal.calib.errors import DetectionError
from ulscal.calib.head import (HeadObservation, calibrate_head, load_head_fixture, plan_head_scan,
                               predict_T_cam_board)
from ulscal.calib.head import _perp_basis, _rot_about
from ulscal.camera.pinhole import CameraModel
from ulscal.geometry.transforms import R_from_rotvec, apply_points, make_transform
from ulscal.scanner.device import load_device
from ulscal.scanner.kinematics import HeadKinematics
from ulscal.sim.targets_render import project_points, render_target_view

QUANTITIES = ("axis_u1", "axis_u2", "point_u1", "point_u2", "backlash", "zero_offset")


def true_device(name: str, rng: np.random.Generator):
    """An as-built device drawn around the profile ``name``."""
    d = load_device(name)
    h = d.raw["head"]
    ax = np.array(h["axis_body"], dtype=float) + np.r_[rng.normal(0, 1.5e-3, 2), 0.0]
    cp = np.array(h["axis_point_body_m"], dtype=float) + np.r_[rng.normal(0, 5e-4, 2), 0.0]
    return d.with_overrides({"head": {"axis_body": ax.tolist(), "axis_point_body_m": cp.tolist(),
                                      "zero_offset_deg": float(rng.uniform(-1.0, 1.0)),
                                      "backlash_arcmin": float(rng.uniform(6.0, 15.0))}})


def angle_deg(a, b) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b))))


def truth(dev) -> dict:
    h = dev.head
    a = np.asarray(h.axis_body)
    c = np.asarray(h.axis_point_body_m)
    return {"axis": a, "point": c - (a @ c) * a, "backlash_deg": h.backlash_deg, "zero_offset_deg": h.zero_offset_deg,
            "T_step0": _rot_about(a, c, math.radians(h.zero_offset_deg)) @ h.T_body_head0}


def errors(cal, tr) -> dict:
    """Errors, σ and z of one calibration against the truth."""
    u1, u2 = _perp_basis(tr["axis"])
    C = cal.covariance
    da = cal.axis_body - tr["axis"]
    dc = cal.axis_point_body_m - tr["point"]
    z = [u @ da / math.sqrt(u @ C[0:3, 0:3] @ u) for u in (u1, u2)]
    z += [u @ dc / math.sqrt(u @ C[3:6, 3:6] @ u) for u in (u1, u2)]
    eb = cal.backlash_deg - tr["backlash_deg"]
    et = cal.zero_offset_deg - tr["zero_offset_deg"]
    z += [eb / cal.backlash_sigma_deg, et / cal.zero_offset_sigma_deg]
    return {
        "axis_err_deg": angle_deg(cal.axis_body, tr["axis"]),
        "axis_sigma_deg": cal.axis_angle_sigma_deg,
        "point_err_m": float(np.linalg.norm(dc)), "point_sigma_m": float(math.sqrt(np.trace(C[3:6, 3:6]))),
        "backlash_err_arcmin": 60 * eb, "backlash_sigma_arcmin": 60 * cal.backlash_sigma_deg,
        "zero_offset_err_deg": et, "zero_offset_sigma_deg": cal.zero_offset_sigma_deg,
        "rms_px": cal.rms_px, "rms_m": cal.rms_m, "sigma0_px": cal.sigma0_px,
        "view_shift_sigma_px": cal.view_shift_sigma_px, "z": z,
    }


def summarise(rows: list) -> dict:
    Z = np.array([r["z"] for r in rows])
    out = {"n": len(rows),
           "z_rms": dict(zip(QUANTITIES, np.sqrt(np.mean(Z ** 2, axis=0)).round(3).tolist())),
           "z_mean": dict(zip(QUANTITIES, np.mean(Z, axis=0).round(3).tolist())),
           "frac_abs_z_gt_3": float(np.mean(np.abs(Z) > 3.0))}
    for k in ("axis_err_deg", "axis_sigma_deg", "point_err_m", "point_sigma_m", "backlash_err_arcmin",
              "backlash_sigma_arcmin", "zero_offset_err_deg", "zero_offset_sigma_deg", "rms_px", "rms_m",
              "sigma0_px", "view_shift_sigma_px"):
        v = np.array([r[k] for r in rows], dtype=float)
        out[k] = {"rms": float(np.sqrt(np.mean(v ** 2))), "max_abs": float(np.max(np.abs(v)))}
    return out


def image_scan(dev, fixture, steps, dirs, rng):
    """Render + detect the calibration scan; returns observations and timings."""
    kin = HeadKinematics.from_head_spec(dev.head)
    Tcb = predict_T_cam_board(kin, dev.T_head_cam, fixture.T_body_board, steps, dirs)
    obs = []
    t_render = t_detect = 0.0
    for i, (s, d, T) in enumerate(zip(steps, dirs, Tcb)):
        t0 = time.perf_counter()
        im = render_target_view(dev, fixture.target, T, medium="water", n_water=1.0, rng=rng)
        t1 = time.perf_counter()
        try:
            q = detect_corners(im.image, fixture.target, name=f"view{i:02d}").corners_px
        except DetectionError:
            q = None
        t_detect += time.perf_counter() - t1
        t_render += t1 - t0
        obs.append(HeadObservation(int(s), int(d), q, None, f"view{i:02d}_s{int(s)}_d{int(d):+d}"))
    return obs, t_render, t_detect


def exact_scan(dev, fixture, steps, dirs, rng, sigma_px, view_sigma_px):
    kin = HeadKinematics.from_head_spec(dev.head)
    Tcb = predict_T_cam_board(kin, dev.T_head_cam, fixture.T_body_board, steps, dirs)
    q, _ = project_points(dev, apply_points(Tcb[:, None], fixture.target.corners_board()), medium="water",
                          n_water=1.0)
    return [HeadObservation(int(s), int(d), qq + rng.normal(0, sigma_px, qq.shape) + rng.normal(0, view_sigma_px, 2))
            for s, d, qq in zip(steps, dirs, q)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--gauss-seeds", type=int, default=40)
    ap.add_argument("--devices", default="uls100,wide")
    ap.add_argument("--seed0", type=int, default=1000, help="first seed of the image study")
    args = ap.parse_args(argv)
    report = {"benchmark": "calib_head", "seeds": args.seeds, "devices": {}}
    for name in args.devices.split(","):
        nom = load_device(name)
        fx = load_head_fixture(name)
        steps, dirs = plan_head_scan(nom, fx)
        dev_rep = {"fixture": fx.name, "n_views": int(steps.size), "half_range_deg": fx.half_range_deg,
                   "square_m": fx.target.square_m}
        rows, t_r, t_d, t_c = [], 0.0, 0.0, 0.0
        for seed in range(args.seeds):
            rng = np.random.default_rng(args.seed0 + seed)
            dev = true_device(name, rng)
            obs, tr_, td_ = image_scan(dev, fx, steps, dirs, rng)
            t0 = time.perf_counter()
            cal = calibrate_head(nom, fx, obs)
            t_c += time.perf_counter() - t0
            t_r += tr_
            t_d += td_
            rows.append(errors(cal, truth(dev)))
        dev_rep["images"] = summarise(rows)
        dev_rep["images"]["time_s_per_scan"] = {"render": t_r / args.seeds, "detect": t_d / args.seeds,
                                                "calibrate": t_c / args.seeds}
        gauss_cases = {"gauss_0.05px": (0.05, 0.0), "gauss_0.03px+view_0.03px": (0.03, 0.03)}
        for label, (s_px, v_px) in (gauss_cases.items() if args.gauss_seeds > 0 else ()):
            for em in ("view", "independent"):
                g = []
                for seed in range(args.gauss_seeds):
                    rng = np.random.default_rng(5000 + seed)
                    dev = true_device(name, rng)
                    g.append(errors(calibrate_head(nom, fx, exact_scan(dev, fx, steps, dirs, rng, s_px, v_px),
                                                   error_model=em), truth(dev)))
                dev_rep[f"{label}_{em}"] = summarise(g)
        # sensitivity to the inputs from the factory rig (exact corners of the profile's device)
        rng = np.random.default_rng(7)
        obs = exact_scan(nom, fx, steps, dirs, rng, 0.0, 0.0)
        ref = calibrate_head(nom, fx, obs)
        c = nom.camera
        cam2 = CameraModel(c.width_px, c.height_px, c.fx_px * 1.001, c.fy_px * 1.001, c.cx_px, c.cy_px, c.dist)
        T_hc2 = make_transform(R_from_rotvec(np.radians([0.05, -0.05, 0.05])), [0.001, -0.001, 0.0]) @ nom.T_head_cam
        sens = {}
        for label, kw in {"fx_fy_plus_0.1pct": {"camera": cam2}, "T_head_cam_0.087deg_1.4mm": {"T_head_cam": T_hc2}}.items():
            cal = calibrate_head(nom, fx, obs, **kw)
            sens[label] = {
                "axis_change_deg": angle_deg(cal.axis_body, ref.axis_body),
                "point_change_m": float(np.linalg.norm(cal.axis_point_body_m - ref.axis_point_body_m)),
                "backlash_change_arcmin": 60 * (cal.backlash_deg - ref.backlash_deg),
                "zero_offset_change_deg": cal.zero_offset_deg - ref.zero_offset_deg,
                "rms_px": cal.rms_px}
        dev_rep["sensitivity"] = sens
        report["devices"][name] = dev_rep
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
