"""`ulscal demo`: the longest end-to-end chain that exists, on the built-in reference device.

Stages that exist today:

1. the refraction-aware camera model: the reference device's camera (pinhole + distortion)
   behind its flat port, with the water index from the given temperature and salinity; every
   4th pixel traced into the water (closed-form back-projection) and back (exact forward
   projection); what a pinhole with the focal length scaled by n_water gets wrong
   (``flatport_demo.json``, ``flatport_error.png``);
2. the virtual scanner: the factory rig images (laser off and on, in air) with their true
   corners, and an underwater sector scan of the test jig through both ports with the exact
   ground truth of every stripe row (``virtual_scanner/``, ``scan_ground_truth.png``);
3. the factory calibration station on the virtual scanner: board views, rig images and a head
   scan rendered, then calibrated blind (intrinsics, T_head_cam, laser plane, head axis and
   backlash), checked against the truth, verdict, ``calibration/cal.json`` and its report;
4. the test-jig scan of stage 2 converted with that calibration into a metric cloud
   (``cloud.ply``: stripe detection, port, refracted fan, head kinematics) and compared point by
   point with the simulator's truth.

Capture over the wire protocol and the jig report are later stages; the demo lists them as not
yet built rather than pretending.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ulscal import __version__

NOT_YET = ["wire protocol, firmware emulator and capture", "jig registration and measurement report"]


def reference_camera(device: str, n_water: float):
    """The camera + port of a reference device (provisional values until device profiles land)."""
    from ulscal.camera.pinhole import CameraModel
    from ulscal.camera.refractive import RefractiveCamera
    from ulscal.optics.flatport import FlatPort, PortLayer
    from ulscal.optics.glass import refractive_index

    if device == "uls100":
        cam = CameraModel(752, 582, 420.0, 420.0, 375.5, 290.5, (-0.08, 0.015, 3e-4, -2e-4, -0.002))
        layer = PortLayer(0.012, float(refractive_index("polycarbonate", 532.0)), "polycarbonate")
        port = FlatPort([0.0, 0.0, 1.0], 0.008, (layer,), n_water)
    elif device == "wide":
        cam = CameraModel(1280, 1024, 1100.0, 1100.0, 639.5, 511.5, (-0.05, 0.01, 2e-4, 1e-4, 0.0))
        layer = PortLayer(0.015, float(refractive_index("bk7", 532.0)), "bk7")
        port = FlatPort([0.0, 0.0, 1.0], 0.010, (layer,), n_water)
    else:
        raise SystemExit(f"unknown device {device!r}: choose uls100 or wide")
    return RefractiveCamera(cam, port)


def run_demo(out_dir, *, device: str = "uls100", temperature_c: float = 10.0, salinity_psu: float = 35.0) -> int:
    """Run the demo stages into ``out_dir``; returns the exit code."""
    from ulscal.optics.water import Water

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    water = Water(temperature_c, salinity_psu)
    n_w = water.refractive_index(532.0)
    rc = reference_camera(device, n_w)
    cam = rc.camera
    hfov, vfov = cam.fov_deg()
    print(f"ulscal {__version__} demo — device {device} ({cam.width_px}×{cam.height_px}, "
          f"{hfov:.0f}°×{vfov:.0f}° in air), water {temperature_c} °C, {salinity_psu} PSU, n = {n_w:.5f}")
    print("stage 1/4: refraction-aware camera model")

    u, v = np.meshgrid(np.arange(0, cam.width_px, 4.0), np.arange(0, cam.height_px, 4.0))
    q = np.stack([u, v], axis=-1)
    t0 = time.perf_counter()
    o, d, ok = rc.pixel_to_water_ray(q)
    t1 = time.perf_counter()
    dz = np.where(ok, d[..., 2], 1.0)
    p_1m = o + d * ((1.0 - o[..., 2]) / dz)[..., None]             # on the plane z = 1 m
    q_back, ok_back = rc.water_to_pixel(p_1m)
    t2 = time.perf_counter()
    good = ok & ok_back
    round_trip_px = float(np.max(np.linalg.norm(q_back - q, axis=-1)[good]))

    # The shortcut: in-air intrinsics with fx, fy scaled by n_water, rays from the camera centre.
    x_n, okn = cam.pixel_to_normalized(q)
    p_naive = np.concatenate([x_n / n_w, np.ones(x_n.shape[:-1] + (1,))], axis=-1)
    p_naive = p_naive * (1.0 / p_naive[..., 2:3])                     # same plane z = 1 m
    lateral_mm = np.linalg.norm(p_naive - p_1m, axis=-1) * 1e3
    q_naive_of_true, _ = cam.project(np.concatenate([p_1m[..., :2] * n_w, p_1m[..., 2:]], axis=-1))
    err_px = np.linalg.norm(q_naive_of_true - q, axis=-1)
    good &= okn
    n_pts = int(good.sum())

    summary = {
        "ulscal_version": __version__, "device": device, "stage": "refraction-aware camera model",
        "water": {"temperature_c": temperature_c, "salinity_psu": salinity_psu, "n_water_532nm": n_w},
        "pixels_traced": n_pts,
        "round_trip_max_px": round_trip_px,
        "back_projection_points_per_s": n_pts / (t1 - t0),
        "forward_projection_points_per_s": n_pts / (t2 - t1),
        "scaled_pinhole_error_at_1m": {
            "max_px": float(err_px[good].max()), "rms_px": float(np.sqrt(np.mean(err_px[good] ** 2))),
            "max_lateral_mm": float(lateral_mm[good].max()),
        },
        "not_yet_built": NOT_YET,
    }
    (out / "flatport_demo.json").write_text(json.dumps(summary, indent=2))
    _plot(out / "flatport_error.png", err_px, lateral_mm, good, device, n_w, (cam.width_px, cam.height_px))

    print(f"  traced {n_pts} pixels into the water and back: worst round trip {round_trip_px:.2e} px")
    print(f"  a pinhole with f × {n_w:.3f} is wrong by up to {summary['scaled_pinhole_error_at_1m']['max_px']:.1f} px "
          f"({summary['scaled_pinhole_error_at_1m']['max_lateral_mm']:.1f} mm at 1 m) at the image corners")
    print(f"  wrote {out / 'flatport_demo.json'} and {out / 'flatport_error.png'}")
    summary["virtual_scanner"] = _virtual_scanner_stage(out, device, water)
    summary["calibration"] = _calibration_stage(out, device)
    summary["cloud"] = _cloud_stage(out)
    (out / "demo.json").write_text(json.dumps(summary, indent=2))
    print(f"summary: {out / 'demo.json'}")
    print("not built yet: " + "; ".join(NOT_YET))
    return 0


def _virtual_scanner_stage(out: Path, device: str, water) -> dict:
    """Stage 2: factory rig images and an underwater scan of the test jig, with ground truth."""
    from tqdm import tqdm

    from ulscal.jigs.models import load_jig
    from ulscal.scanner.device import load_device
    from ulscal.scanner.kinematics import scan_steps
    from ulscal.cli.sim_cmd import scene_from_spec
    from ulscal.sim.output import ScanWriter, write_png
    from ulscal.sim.rig import render_rig_pair
    from ulscal.sim.stripe import VirtualScanner

    print("stage 2/4: virtual scanner (physically based frames with exact ground truth)")
    vs_dir = out / "virtual_scanner"
    (vs_dir / "rig").mkdir(parents=True, exist_ok=True)
    dev = load_device(device)
    rig = load_jig(f"calibration_rig_{dev.name}")
    off, on = render_rig_pair(dev, rig, seed=0)
    write_png(vs_dir / "rig" / "laser_off.png", off.image)
    write_png(vs_dir / "rig" / "laser_on.png", on.image)
    n_corners = int(sum(np.sum(v) for v in off.corners_visible.values()))
    print(f"  factory rig {rig.name}: laser-off and laser-on images, {n_corners} true corners, "
          f"{on.gt.rows.size} true stripe rows -> {vs_dir / 'rig'}")
    scene, info = scene_from_spec("test_jig")
    vs = VirtualScanner(dev, scene, water=water)
    steps, dirs = scan_steps(vs.kin.step_for_angle(-40.0), vs.kin.step_for_angle(40.0), int(round(2.0 / vs.kin.step_deg)))
    exposure = vs.auto_exposure_us(0.0)
    w = ScanWriter(vs_dir / "scan", {"schema": "ulscal.simscan/1", "device": dev.name, "serial_number": dev.serial_number,
                                      "scene": info, "exposure_us": exposure, "n_water": vs.n_water})
    pts, rng_m = [], []
    for f in tqdm(vs.scan(steps, dirs, exposure_us=exposure), total=steps.size, desc="  scanning the test jig",
                  unit="frame"):
        w.add(f)
        pts.append(f.gt.p_body)
        rng_m.append(np.linalg.norm(f.gt.p_cam, axis=1))
    w.close()
    P = np.concatenate(pts)
    R = np.concatenate(rng_m)
    _plot_cloud(out / "scan_ground_truth.png", P, R, dev.name)
    print(f"  test jig scan: {steps.size} frames over ±40°, {P.shape[0]} true points at {R.min():.2f}–{R.max():.2f} m "
          f"-> {vs_dir / 'scan'}, picture {out / 'scan_ground_truth.png'}")
    return {"rig": {"name": rig.name, "true_corners": n_corners, "true_stripe_rows": int(on.gt.rows.size)},
            "scan": {"frames": int(steps.size), "true_points": int(P.shape[0]), "range_m": [float(R.min()), float(R.max())],
                     "exposure_us": exposure}}


def _calibration_stage(out: Path, device: str) -> dict:
    """Stage 3: the factory station on the virtual scanner, and its errors against the truth."""
    from ulscal.calib.station import run_station, simulate_station
    from ulscal.geometry.transforms import rotation_angle
    from ulscal.scanner.device import load_device

    print("stage 3/4: factory calibration station on the virtual scanner")
    cdir = out / "calibration"
    images = simulate_station(device, cdir / "station_images", seed=0)
    res = run_station(images, cdir / "cal.json", device=device, report_dir=cdir / "report", progress=False)
    dev = load_device(device)
    cal = res.calibration.to_dict()
    intr = cal["intrinsics"]
    T = np.array(cal["T_head_cam"]["matrix"])
    n_true = dev.T_cam_laser[:3, 1] * np.sign(dev.T_cam_laser[0, 1])
    lp = cal["laser_plane"]
    errors = {
        "fx_rel": intr["fx_px"] / dev.camera.fx_px - 1.0, "fy_rel": intr["fy_px"] / dev.camera.fy_px - 1.0,
        "cx_px": intr["cx_px"] - dev.camera.cx_px, "cy_px": intr["cy_px"] - dev.camera.cy_px,
        "T_head_cam_mm": float(np.linalg.norm(T[:3, 3] - dev.T_head_cam[:3, 3]) * 1e3),
        "T_head_cam_deg": float(np.degrees(rotation_angle(T[:3, :3].T @ dev.T_head_cam[:3, :3]))),
        "laser_normal_deg": float(np.degrees(np.arccos(min(1.0, float(np.dot(lp["normal"], n_true)))))),
        "laser_offset_mm": float((lp["offset_m"] - n_true @ dev.T_cam_laser[:3, 3]) * 1e3),
        "head_axis_deg": float(np.degrees(np.arccos(min(1.0, float(np.dot(cal["head"]["axis_body"], dev.head.axis_body)))))),
        "backlash_arcmin": cal["stepper"]["backlash_arcmin"] - dev.head.backlash_arcmin,
    }
    verdict = "PASS" if res.passed else "FAIL"
    print(f"  verdict {verdict} ({sum(c['pass'] for c in res.checks)}/{len(res.checks)} checks), "
          f"RMS {intr['rms_px']:.3f} px, laser plane σ {np.degrees(lp['sigma_normal_rad']):.4f}° / "
          f"{lp['sigma_offset_m'] * 1e3:.3f} mm -> {cdir / 'cal.json'}, report {cdir / 'report' / 'report.html'}")
    print("  errors against the virtual device's truth: "
          f"fx {errors['fx_rel'] * 100:+.3f} %, T_head_cam {errors['T_head_cam_mm']:.2f} mm / {errors['T_head_cam_deg']:.3f}°, "
          f"laser normal {errors['laser_normal_deg']:.4f}°, offset {errors['laser_offset_mm']:+.3f} mm, "
          f"head axis {errors['head_axis_deg']:.3f}°, backlash {errors['backlash_arcmin']:+.2f}′")
    return {"verdict": verdict, "checks": res.checks, "errors_vs_truth": errors, "file": str(cdir / "cal.json")}


def _cloud_stage(out: Path) -> dict:
    """Stage 4: the scan converted with the station's calibration, against the truth."""
    from ulscal.cli.convert_cmd import convert_scan
    from ulscal.io.clouds import read_cloud

    print("stage 4/4: scan → metric cloud with the calibration, against the truth")
    scan = out / "virtual_scanner" / "scan"
    n = convert_scan(scan, out / "calibration" / "cal.json", out / "cloud.ply", progress=False)
    c = read_cloud(out / "cloud.ply")
    with np.load(scan / "ground_truth.npz") as z:
        truth = {(int(f), int(r)): p for f, r, p in zip(z["frame"], z["row"], z["p_body"])}
    keys = list(zip(c["frame"].astype(int).tolist(), c["row_px"].astype(int).tolist()))
    have = np.array([k in truth for k in keys])
    err = np.linalg.norm(c["xyz"][have] - np.array([truth[k] for k, h in zip(keys, have) if h]), axis=1)
    within = float(np.mean(err <= c["sigma_m"][have]))
    res = {"points": n, "matched": int(have.sum()), "error_median_mm": float(np.median(err) * 1e3),
           "error_p95_mm": float(np.percentile(err, 95) * 1e3), "fraction_within_1sigma": within}
    print(f"  {n} points -> {out / 'cloud.ply'}; against the truth: median {res['error_median_mm']:.2f} mm, "
          f"95 % {res['error_p95_mm']:.2f} mm, {100 * within:.0f} % within their reported 1-σ")
    return res


def _plot_cloud(path: Path, P, R, device: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), constrained_layout=True)
    for ax, (i, j), lab in ((axes[0], (0, 1), ("x (forward), m", "y (left), m")),
                            (axes[1], (1, 2), ("y (left), m", "z (up), m"))):
        sc = ax.scatter(P[:, i], P[:, j], c=R, s=0.3, cmap="viridis")
        ax.set_aspect("equal")
        ax.set_xlabel(lab[0])
        ax.set_ylabel(lab[1])
    fig.colorbar(sc, ax=axes, label="range from the camera, m")
    fig.suptitle(f"{device}: true surface points of a simulated test-jig scan (body frame; top and front views)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot(path: Path, err_px, lateral_mm, good, device: str, n_w: float, size) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, data, label in ((axes[0], err_px, "image error, px"), (axes[1], lateral_mm, "lateral error at 1 m, mm")):
        w, h = size
        im = ax.imshow(np.where(good, data, np.nan), cmap="viridis", origin="upper",
                       extent=(-0.5, w - 0.5, h - 0.5, -0.5))
        ax.set_xlabel("u, px")
        ax.set_ylabel("v, px")
        fig.colorbar(im, ax=ax, label=label)
    fig.suptitle(f"{device}: error of a pinhole with f × {n_w:.3f} behind a flat port (exact model: 0)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
