"""Stripe-detector accuracy on simulated frames against ground truth; prints one JSON document.

Bias and RMS (px) of the sub-pixel stripe centre per detector (`ulscal.laser.peaks`) and peak
SNR level, for each reference device (`uls100` 752×582, `wide` 1280×1024), with the px → mm
meaning at 1 m (lateral and depth, through the device's exact refractive triangulation), in two
regimes:

(a) ``detector``: the detector alone. The noise-free expected laser image of a wall at 1 m
    (``StripeFrame.laser_expected_e``: beam thickness, lens PSF and defocus, pixel
    integration) is scaled row by row to the target peak SNR and exposed by the sensor model
    (`ulscal.sim.sensor.expose`) with shot, read, dark and quantisation noise but **no
    speckle**, beside a laser-off frame of the same ambient light. Reference: the centre of
    gravity of the noise-free expected profile on the row (what a detector can at best
    recover from the image); the offset of the simulator's ``gt.u_px`` (the projection of the
    fan's centre sheet) from it is the image-formation bias, reported separately.
(b) ``full``: the default image formation of `ulscal.sim.stripe.VirtualScanner` (speckle,
    backscatter, ambient light, clear water), SNR set by the laser power (the surface's brightness); errors against
    ``gt.u_px``. Speckle (DESIGN §2: ≥ 0.1 px at 1 m) bounds every detector here.

Peak SNR of a row: ``μ_p / σ_p`` with ``μ_p`` the expected laser electrons of the row's
brightest pixel and ``σ_p² = μ_p + 2 (μ_b + σ_read² + K²/12)`` (laser-on minus laser-off:
shot noise of the stripe, and twice the background, read and quantisation noise; ``K`` the
gain in e/DN). Rows with a saturated window are left out (their number is reported).

Usage: python benchmarks/stripe_accuracy.py [--devices uls100 wide] [--reps N] [--md] [--quick]
(``--md`` also writes the Markdown tables to stderr.)
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _timing  # noqa: E402,F401  (one thread per library before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402

import numpy as np  # noqa: E402

SNR_LEVELS = (5.0, 10.0, 20.0, 50.0, 80.0)
#: name → detect_stripe keyword arguments
DETECTORS = {
    "cog_w5": {"method": "cog", "half_window_px": 5},
    "cog_w3": {"method": "cog", "half_window_px": 3},
    "cog_w5_floor0.1": {"method": "cog", "half_window_px": 5, "cog_floor_frac": 0.1},
    "gaussian": {"method": "gaussian", "half_window_px": 5},
    "parabolic": {"method": "parabolic", "half_window_px": 5},
    "blais_rioux4": {"method": "blais_rioux", "half_window_px": 5, "fir_order": 4},
    "blais_rioux8": {"method": "blais_rioux", "half_window_px": 5, "fir_order": 8},
}
RANGE_M = 1.0
YAW_DEG = 20.0
GROSS_PX = 1.0
#: (range_m, yaw_deg) of the walls on which gt.u_px is compared with the expected centroid
OFFSET_GEOMETRIES = {"uls100": ((0.3, 0.0), (1.0, 0.0), (1.0, 45.0), (1.0, 70.0), (3.0, 0.0)),
                     "wide": ((0.5, 0.0), (1.0, 0.0), (1.0, 45.0), (1.0, 70.0), (1.5, 0.0))}


def noise_terms_e(sensor, mu_b_e):
    """Background variance term ``c`` (e²) of the laser-on − laser-off difference at a pixel."""
    return 2.0 * (mu_b_e + sensor.read_noise_e ** 2 + sensor.gain_e_per_dn ** 2 / 12.0)


def peak_for_snr(snr, c):
    """Expected peak electrons ``μ`` with ``μ / √(μ + c) = snr``."""
    return 0.5 * (snr * snr + np.sqrt(snr ** 4 + 4.0 * snr * snr * c))


def stats(err, sat_or_invalid_excluded, n_total):
    err = np.asarray(err, dtype=float)
    if err.size == 0:
        return {"n": 0}
    inl = err[np.abs(err) <= GROSS_PX]
    return {"bias_px": float(np.mean(err)), "rms_px": float(np.sqrt(np.mean(err ** 2))),
            "std_px": float(np.std(err)), "p95_abs_px": float(np.percentile(np.abs(err), 95)),
            "gross_frac": float(np.mean(np.abs(err) > GROSS_PX)),
            "bias_inliers_px": float(np.mean(inl)) if inl.size else None,
            "rms_inliers_px": float(np.sqrt(np.mean(inl ** 2))) if inl.size else None,
            "n": int(err.size), "detected_frac": float(err.size / max(n_total, 1)),
            "excluded_saturated": int(sat_or_invalid_excluded)}


def resolution(dev, vs, frame):
    """px → mm at the frame's central stripe row: lateral (along the row) and total 3-D shift
    per px of ``u``, through the exact refractive camera and refracted fan."""
    from ulscal.laser.fan import LaserFan

    rc = dev.refractive_camera(vs.n_water)
    fan = LaserFan(dev.T_cam_laser, dev.laser_window(vs.n_water))
    gt = frame.gt
    i = int(np.argmin(np.abs(gt.rows - dev.camera.height_px / 2)))
    q = np.array([[gt.u_px[i] - 0.5, gt.rows[i]], [gt.u_px[i] + 0.5, gt.rows[i]]], dtype=float)
    o, d, ok = rc.pixel_to_water_ray(q)
    p, _, ok2 = fan.intersect(o, d)
    if not (np.all(ok) and np.all(ok2)):
        raise RuntimeError(f"no triangulation at row {gt.rows[i]} of {dev.name}")
    dp = p[1] - p[0]
    return {"row_px": int(gt.rows[i]), "range_m": float(np.linalg.norm(p.mean(axis=0))),
            "mm_per_px_3d": float(1e3 * np.linalg.norm(dp)), "mm_per_px_depth_z": float(1e3 * abs(dp[2])),
            "mm_per_px_lateral_x": float(1e3 * abs(dp[0]))}


def run_detectors(on, off, rows, ref, ref2, thr, noise_dn, sat_dn, out, out2):
    """Detect with every detector; append errors against ``ref`` to ``out`` and against ``ref2``
    to ``out2`` (rows whose window saturated are left out and counted)."""
    from ulscal.laser.peaks import QUALITY_SATURATED, detect_stripe

    for name, kw in DETECTORS.items():
        p = detect_stripe(on, off, threshold_dn=thr, saturation_dn=sat_dn, noise_dn=noise_dn, **kw)
        ok = p.valid[rows] & ~p.flagged(QUALITY_SATURATED)[rows]
        nsat = int(np.count_nonzero(p.valid[rows] & p.flagged(QUALITY_SATURATED)[rows]))
        e = out.setdefault(name, [[], 0, 0])
        e[0].append(p.u_px[rows][ok] - ref[ok])
        e[1] += nsat
        e[2] += rows.size
        out2.setdefault(name, []).append(p.u_px[rows][ok] - ref2[ok])


def regime_detector(dev, angles, reps, seed):
    """(a) no speckle, rows scaled to each SNR level."""
    from ulscal.sim.scene import Scene
    from ulscal.sim.sensor import expose
    from ulscal.sim.stripe import VirtualScanner

    sen = dev.sensor
    vs = VirtualScanner(dev, Scene.wall(RANGE_M, yaw_deg=YAW_DEG), ambient_e=0.0, backscatter=False)
    H, W = dev.camera.height_px, dev.camera.width_px
    ambient_e = 40.0
    mu_b = ambient_e + sen.dark_current_e_per_s * sen.exposure_us * 1e-6
    c = noise_terms_e(sen, mu_b)
    sigma_bg_dn = np.sqrt(c) / sen.gain_e_per_dn
    bases = []
    for a in angles:
        f = vs.render_at_angle(a, noise=False)
        L = f.laser_expected_e
        gt = f.gt
        keep = gt.n_crossings == 1
        rows, gu = gt.rows[keep], gt.u_px[keep]
        Lr = L[rows]
        pk = Lr.max(axis=1)
        x = np.arange(W, dtype=float)
        ref = (Lr @ x) / np.maximum(Lr.sum(axis=1), 1e-300)
        m = (pk > 0) & (ref > 12) & (ref < W - 13)
        bases.append((L, rows[m], ref[m], gu[m], pk[m]))
    res = {"reference": "centre of gravity of the noise-free expected laser profile of the row",
           "scene": f"wall at {RANGE_M} m, yaw {YAW_DEG} deg, head angles {list(angles)} deg, no speckle",
           "sigma_background_dn": float(sigma_bg_dn),
           "image_formation_bias_px": float(np.mean(np.concatenate([b[3] - b[2] for b in bases]))),
           "image_formation_rms_px": float(np.sqrt(np.mean(np.concatenate([b[3] - b[2] for b in bases]) ** 2))),
           "levels": []}
    for snr in SNR_LEVELS:
        mu_p = peak_for_snr(snr, c)
        acc, acc_gt = {}, {}
        for ia, (L, rows, ref, gu, pk) in enumerate(bases):
            scale = np.zeros(H)
            scale[rows] = mu_p / pk
            Ls = L * scale[:, None]
            for r in range(reps):
                rng = np.random.default_rng([seed, int(snr * 10), ia, r])
                bg = np.full((H, W), ambient_e)
                on = expose(bg, sen, rng, laser_e=Ls, speckle_grains=None)
                off = expose(bg, sen, rng)
                run_detectors(on, off, rows, ref, gu, 3.0 * sigma_bg_dn, sigma_bg_dn, sen.max_dn, acc, acc_gt)
        lev = {"snr": snr, "peak_e": float(mu_p), "peak_dn": float(mu_p / sen.gain_e_per_dn), "methods": {}}
        for name, (errs, nsat, ntot) in acc.items():
            st = stats(np.concatenate(errs), nsat, ntot)
            eg = np.concatenate(acc_gt[name])
            st["bias_vs_gt_px"] = float(np.mean(eg)) if eg.size else None
            st["rms_vs_gt_px"] = float(np.sqrt(np.mean(eg ** 2))) if eg.size else None
            lev["methods"][name] = st
        res["levels"].append(lev)
    return res


def regime_full(dev, angles, seed, n_levels=SNR_LEVELS):
    """(b) default image formation (speckle, backscatter, ambient); SNR set by the laser power
    (equivalently the surface albedo), so the background and its noise stay the default."""
    from ulscal.sim.scene import Scene
    from ulscal.sim.stripe import VirtualScanner

    sen = dev.sensor
    H = dev.camera.height_px
    scene = Scene.wall(RANGE_M, yaw_deg=YAW_DEG)
    vs0 = VirtualScanner(dev, scene)
    P0 = dev.laser.power_w
    # per-row signal and background at the default power (noise-free renders)
    f0 = vs0.render_at_angle(angles[0], noise=False)
    off0 = vs0.render_at_angle(angles[0], noise=False, laser=False)
    gt = f0.gt
    central = (np.abs(gt.rows - H / 2) < H / 4) & (gt.n_crossings == 1)
    rows0 = gt.rows[central]
    mu_p0 = float(np.median(f0.laser_expected_e[rows0].max(axis=1)))
    mu_b = max(float(np.median((off0.image[rows0].astype(float) - sen.black_level_dn) * sen.gain_e_per_dn)), 0.0)
    c = noise_terms_e(sen, mu_b)
    sigma_bg_dn = np.sqrt(c) / sen.gain_e_per_dn
    snr0 = mu_p0 / np.sqrt(mu_p0 + c)
    levels = [("default", P0)] + [(snr, P0 * peak_for_snr(snr, c) / mu_p0) for snr in n_levels]
    res = {"reference": "gt.u_px (projection of the laser fan's centre sheet; the simulator's ground truth)",
           "scene": f"wall at {RANGE_M} m, yaw {YAW_DEG} deg, clear water, default VirtualScanner, "
                    f"head angles {list(angles)} deg (one speckle pattern each), central rows |v - H/2| < H/4; "
                    "SNR levels by laser power",
           "sigma_background_dn": float(sigma_bg_dn), "default_snr": float(snr0), "levels": []}
    for snr, P in levels:
        vs = VirtualScanner(dev.with_overrides({"laser": {"power_w": float(P)}}), scene)
        acc, acc_ref = {}, {}
        for ia, a in enumerate(angles):
            f = vs.render_at_angle(a, rng=np.random.default_rng([seed, ia, int(1e6 * P)]))
            off = vs.render_at_angle(a, laser=False, rng=np.random.default_rng([seed, ia, int(1e6 * P), 1]))
            g = f.gt
            sel = (np.abs(g.rows - H / 2) < H / 4) & (g.n_crossings == 1)
            rows, gu = g.rows[sel], g.u_px[sel]
            Lr = f.laser_expected_e[rows]
            ref = (Lr @ np.arange(Lr.shape[1], dtype=float)) / np.maximum(Lr.sum(axis=1), 1e-300)
            run_detectors(f.image, off.image, rows, gu, ref, 3.0 * sigma_bg_dn, sigma_bg_dn, sen.max_dn, acc, acc_ref)
        lev = {"snr": snr if snr == "default" else float(snr),
               "snr_median_rows": float(snr0 if snr == "default" else snr), "laser_power_w": float(P),
               "peak_e_median": float(mu_p0 * P / P0), "methods": {}}
        for name, (errs, nsat, ntot) in acc.items():
            st = stats(np.concatenate(errs), nsat, ntot)
            e2 = np.concatenate(acc_ref[name])
            st["rms_vs_expected_centroid_px"] = float(np.sqrt(np.mean(e2 ** 2))) if e2.size else None
            lev["methods"][name] = st
        res["levels"].append(lev)
    return res


def image_formation_offsets(dev, geometries):
    """``gt.u_px`` − centroid of the expected laser profile (px) for walls at (range_m, yaw_deg):
    the part of the stripe position that no detector can see (beam thickness on an inclined
    surface, perspective and blur across the beam)."""
    from ulscal.sim.scene import Scene
    from ulscal.sim.stripe import VirtualScanner

    out = []
    for rng_m, yaw in geometries:
        vs = VirtualScanner(dev, Scene.wall(rng_m, yaw_deg=yaw), ambient_e=0.0, backscatter=False)
        f = vs.render_at_angle(0.0, noise=False)
        keep = f.gt.n_crossings == 1
        Lr = f.laser_expected_e[f.gt.rows[keep]]
        ref = (Lr @ np.arange(Lr.shape[1], dtype=float)) / np.maximum(Lr.sum(axis=1), 1e-300)
        W = Lr.shape[1]
        m = (ref > 12) & (ref < W - 13) & (Lr.sum(axis=1) > 0)
        e = f.gt.u_px[keep][m] - ref[m]
        if e.size == 0:
            out.append({"range_m": rng_m, "yaw_deg": yaw, "rows": 0})
            continue
        out.append({"range_m": rng_m, "yaw_deg": yaw, "rows": int(m.sum()), "mean_px": float(np.mean(e)),
                    "rms_px": float(np.sqrt(np.mean(e ** 2))), "max_abs_px": float(np.max(np.abs(e)))})
    return out


def markdown(out) -> str:
    lines = []
    for dev_name, d in out["devices"].items():
        r = d["resolution"]
        lines.append(f"\n### {dev_name} ({d['image_px'][0]}×{d['image_px'][1]}): 1 px of u on the central row "
                     f"({r['range_m']:.2f} m from the camera) moves the point {r['mm_per_px_3d']:.2f} mm "
                     f"(depth {r['mm_per_px_depth_z']:.2f} mm)\n")
        for key, title in (("detector", ("(a) detector alone: shot + read + quantisation noise, no speckle; "
                                         "error vs centroid of the expected profile")),
                           ("full", "(b) full image formation (speckle, backscatter); error vs gt.u_px")):
            reg = d[key]
            lines.append(f"{title}. Cells: bias / RMS (px) of the detections within {GROSS_PX:g} px of the "
                         f"reference, [share of detections off by more: a wrong peak, %].\n")
            names = list(DETECTORS)
            lines.append("| SNR | " + " | ".join(names) + " |")
            lines.append("|---|" + "---|" * len(names))
            for lev in reg["levels"]:
                snr = lev["snr"]
                lab = f"{snr:g}" if not isinstance(snr, str) else f"default ({lev['snr_median_rows']:.0f})"
                cells = []
                for n in names:
                    m = lev["methods"][n]
                    if m.get("n", 0) == 0:
                        cells.append("–")
                        continue
                    gf = 100 * m["gross_frac"]
                    g = (f" [{gf:.1f}%]" if gf >= 0.05 else " [<0.1%]") if gf > 0 else ""
                    cells.append(f"{m['bias_inliers_px']:+.3f} / {m['rms_inliers_px']:.3f}{g}")
                lines.append(f"| {lab} | " + " | ".join(cells) + " |")
            if key == "detector":
                lines.append(f"\nImage-formation offset gt.u_px − expected centroid in this scene: mean "
                             f"{reg['image_formation_bias_px']:+.4f} px, RMS {reg['image_formation_rms_px']:.4f} px.\n")
            else:
                lines.append("")
        lines.append("Image-formation offset gt.u_px − expected centroid (px) on walls: " + "; ".join(
            f"{g['range_m']:g} m, {g['yaw_deg']:g}°: mean {g['mean_px']:+.4f}, RMS {g['rms_px']:.4f}, "
            f"max {g['max_abs_px']:.4f}" for g in d["image_formation_offsets"] if g["rows"]) + "\n")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", nargs="+", default=["uls100", "wide"])
    ap.add_argument("--reps", type=int, default=3, help="noise realisations per head angle in regime (a)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--md", action="store_true", help="also write Markdown tables to stderr")
    ap.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    args = ap.parse_args(argv)

    from ulscal.scanner.device import load_device
    from ulscal.sim.scene import Scene
    from ulscal.sim.stripe import VirtualScanner

    angles = (-4.0, -1.5, 1.0, 3.5) if not args.quick else (0.0,)
    reps = args.reps if not args.quick else 1
    snr_def = ("peak expected laser e / sqrt(peak + 2 (background + read^2 + gain^2/12)) of the laser-on minus "
               "laser-off image")
    out = {"benchmark": "stripe_accuracy", "snr_definition": snr_def, "detectors": DETECTORS,
           "gross_error_px": GROSS_PX, "devices": {}}
    for name in args.devices:
        dev = load_device(name)
        vs = VirtualScanner(dev, Scene.wall(RANGE_M, yaw_deg=YAW_DEG))
        f = vs.render_at_angle(0.0, noise=False)
        out["devices"][name] = {
            "image_px": [dev.camera.width_px, dev.camera.height_px],
            "resolution": resolution(dev, vs, f),
            "detector": regime_detector(dev, angles, reps, args.seed),
            "full": regime_full(dev, angles, args.seed),
            "image_formation_offsets": image_formation_offsets(
                dev, OFFSET_GEOMETRIES.get(name, ((0.5, 0.0), (1.0, 0.0), (1.0, 45.0)))),
        }
    print(json.dumps(out, indent=2))
    if args.md:
        print(markdown(out), file=sys.stderr)
    return out


if __name__ == "__main__":
    main()
