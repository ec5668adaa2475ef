"""`ulscal demo`: the whole chain on the built-in virtual scanner, no hardware.

Stages:

1. the refraction-aware camera model: the device profile's camera behind its flat port (as built,
   the camera the later stages render and calibrate), every 4th pixel traced into the water and back; what a pinhole with the focal length scaled by
   n_water gets wrong (``flatport_demo.json``, ``flatport_error.png``);
2. the factory calibration station on the virtual scanner: board views, the rig at its stops
   (laser off and on) and a head scan rendered, then calibrated blind — intrinsics,
   T_head_cam, laser plane, head axis and backlash — with its verdict, checked against the
   device's truth (``calibration/cal.json``, ``calibration/report/``);
3. the field scan: the firmware emulator serves the virtual scanner in the water of the test
   jig over a pty, speaking the wire protocol; ``ulscal scan``'s session drives it and writes the
   raw capture (``capture.ulsraw``; the emulator's exact truth in ``scan_truth/``);
4. the capture converted with the station's calibration into a metric cloud (``cloud.ply`` +
   ``cloud.ply.meta.json``) and compared point by point with the truth (``scan_cloud.png``);
5. the jig report: registration to the test jig's model, Table-1 lengths, VDI/VDE 2634-2
   figures, deviations (``report/report.html``, ``report/report.json``).

The summary is ``demo.json``; a table of the main figures is printed at the end.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ulscal import __version__

DEFAULT_SECTOR_DEG = (-76.0, 74.0)   # the whole jig, both outer boss columns


def run_demo(out_dir, *, device: str = "uls100", temperature_c: float = 10.0, salinity_psu: float = 35.0,
             step_deg: float = 0.108, sector_deg=DEFAULT_SECTOR_DEG, rig_stops: int | None = None,
             n_boards: int = 14) -> int:
    """Run the demo stages into ``out_dir``; returns the exit code (0: the chain ran).

    ``step_deg``/``sector_deg``: the test-jig scan; ``rig_stops``/``n_boards``: the station
    (defaults: the station's, `ulscal.calib.station.DEFAULT_RIG_STOPS`)."""
    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device

    t_demo = time.perf_counter()
    dev = load_device(device)                   # the camera and port of stages 2–5 too
    water = Water(temperature_c, salinity_psu)
    n_w = water.refractive_index(dev.laser.wavelength_nm)
    _check_scan(dev, sector_deg, step_deg)      # refused before the folder is made or anything is rendered
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rc = dev.refractive_camera(n_w)
    cam = rc.camera
    hfov, vfov = cam.fov_deg()
    print(f"ulscal {__version__} demo — device {device} ({cam.width_px}×{cam.height_px}, "
          f"{hfov:.0f}°×{vfov:.0f}° in air), water {temperature_c} °C, {salinity_psu} PSU, n = {n_w:.5f}")
    print("stage 1/5: refraction-aware camera model")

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
    }
    (out / "flatport_demo.json").write_text(json.dumps(summary, indent=2))
    _plot(out / "flatport_error.png", err_px, lateral_mm, good, device, n_w, (cam.width_px, cam.height_px))

    print(f"  traced {n_pts} pixels into the water and back: worst round trip {round_trip_px:.2e} px")
    print(f"  a pinhole with f × {n_w:.3f} is wrong by up to {summary['scaled_pinhole_error_at_1m']['max_px']:.1f} px "
          f"({summary['scaled_pinhole_error_at_1m']['max_lateral_mm']:.1f} mm at 1 m) at the image corners")
    print(f"  wrote {out / 'flatport_demo.json'} and {out / 'flatport_error.png'}")
    summary["camera_model_seconds"] = time.perf_counter() - t_demo
    print(f"  ({summary['camera_model_seconds']:.1f} s)")
    for key, stage in (("calibration", lambda: _calibration_stage(out, device, rig_stops=rig_stops, n_boards=n_boards)),
                       ("scan", lambda: _scan_stage(out, device, water, sector_deg, step_deg)),
                       ("cloud", lambda: _cloud_stage(out, device)),
                       ("report", lambda: _report_stage(out))):
        t_stage = time.perf_counter()
        summary[key] = stage()
        summary[key]["seconds"] = time.perf_counter() - t_stage
        print(f"  ({summary[key]['seconds']:.1f} s)")
    summary["seconds"] = time.perf_counter() - t_demo
    from ulscal.io.files import to_plain

    (out / "demo.json").write_text(json.dumps(to_plain(summary), indent=2))
    _print_summary(out, summary)
    return 0


def _check_scan(dev, sector_deg, step_deg: float) -> None:
    """The jig scan's sector inside the head's and its step at least one motor step (a smaller one
    would be scanned at one motor step)."""
    from ulscal.cli.validate import check_motor_step
    from ulscal.scanner.kinematics import HeadKinematics

    kin = HeadKinematics.from_head_spec(dev.head)
    kin.check_in_sector([float(a) for a in sector_deg])
    check_motor_step(float(step_deg), kin.step_deg, device=dev.name)


def _calibration_stage(out: Path, device: str, *, rig_stops=None, n_boards: int = 14) -> dict:
    """Stage 2: the factory station on the virtual scanner, and its errors against the truth."""
    from ulscal.calib.station import DEFAULT_RIG_STOPS, rig_slides_m, run_station
    from ulscal.geometry.transforms import rotation_angle
    from ulscal.scanner.device import load_device
    from ulscal.sim.station import simulate_station

    stops = DEFAULT_RIG_STOPS if rig_stops is None else int(rig_stops)
    print(f"stage 2/5: factory calibration station on the virtual scanner ({n_boards} board views, "
          f"{stops} rig stops, head scan)")
    cdir = out / "calibration"
    images = simulate_station(device, cdir / "station_images", seed=0, n_boards=n_boards, rig_slides=rig_slides_m(stops),
                              workers=None)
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
        **_plane_errors_in_head(lp, T, n_true, dev),
        "head_axis_deg": float(np.degrees(np.arccos(min(1.0, float(np.dot(cal["head"]["axis_body"], dev.head.axis_body)))))),
        "backlash_arcmin": cal["stepper"]["backlash_arcmin"] - dev.head.backlash_arcmin,
    }
    verdict = "PASS" if res.passed else "FAIL"
    print(f"  verdict {verdict} ({sum(c['pass'] for c in res.checks)}/{len(res.checks)} checks), "
          f"RMS {intr['rms_px']:.3f} px, laser plane σ {np.degrees(lp['sigma_normal_rad']):.4f}° / "
          f"{lp['sigma_offset_m'] * 1e3:.3f} mm -> {cdir / 'cal.json'}, report {cdir / 'report' / 'report.html'}")
    print("  errors against the virtual device's truth: "
          f"fx {errors['fx_rel'] * 100:+.3f} %, T_head_cam {errors['T_head_cam_mm']:.2f} mm / {errors['T_head_cam_deg']:.3f}°, "
          f"laser normal {errors['laser_normal_deg']:.4f}°, offset {errors['laser_offset_mm']:+.3f} mm in the camera frame "
          f"({errors['laser_normal_head_deg']:.4f}°, {errors['laser_offset_head_mm']:+.3f} mm relative to the head), "
          f"head axis {errors['head_axis_deg']:.3f}°, backlash {errors['backlash_arcmin']:+.2f}′")
    return {"verdict": verdict, "checks": res.checks, "errors_vs_truth": errors, "file": str(cdir / "cal.json")}


def _plane_errors_in_head(lp, T_head_cam, n_true, dev) -> dict:
    """The calibrated laser plane against the truth relative to the head (where an error of the
    camera frame itself, e.g. of the principal point, cancels against T_head_cam)."""
    from ulscal.calib.laser_plane import plane_in_frame

    nh, dh = plane_in_frame(np.asarray(lp["normal"], dtype=float), float(lp["offset_m"]), T_head_cam)
    nt, dt = plane_in_frame(n_true, float(n_true @ dev.T_cam_laser[:3, 3]), dev.T_head_cam)
    return {"laser_normal_head_deg": float(np.degrees(np.arccos(min(1.0, float(nh @ nt))))),
            "laser_offset_head_mm": float((dh - dt) * 1e3)}


def _scan_stage(out: Path, device: str, water, sector_deg, step_deg: float) -> dict:
    """Stage 3: the test jig scanned through the firmware emulator over a pty."""
    from ulscal.capture.session import ScanConfig, ScanSession
    from ulscal.sim.serve import build_emulator

    a, b = (float(x) for x in sector_deg)
    n = int(round(abs(b - a) / step_deg)) + 1
    print(f"stage 3/5: field scan of the test jig through the firmware emulator ({a:g}° to {b:g}° at "
          f"{step_deg:g}°, ≈ {n} profiles, rendered and detected onboard, streamed over a pty)")
    capture = out / "capture.ulsraw"
    for old in [capture, *out.glob("capture.ulsraw.*")]:
        if old.exists():
            old.unlink()               # a fresh scan (a kept file would be resumed)
    baud = 921600
    from ulscal.sim.parallel import worker_count

    em = build_emulator(device=device, scene="test_jig", source="rendered", seed=0, temperature_c=water.temperature_c,
                        salinity_psu=water.salinity_psu, water_type="clear", baud=baud, truth_dir=out / "scan_truth",
                        render_workers=(n_render := worker_count()))
    em.start()
    try:
        cfg = ScanConfig(port=em.port, calibration=out / "calibration" / "cal.json", out=capture, sector_start_deg=a,
                         sector_end_deg=b, step_deg=step_deg, temperature_c=water.temperature_c,
                         salinity_psu=water.salinity_psu, baud=baud, notes={"command": "ulscal demo"})
        res = ScanSession(cfg, progress=True).run()
    finally:
        em.stop()
    limit = "the link is the limit" if res.link_use > 0.8 else f"the renderer is the limit, {n_render} process(es)"
    print(f"  {res.n_profiles}/{res.n_planned} profiles in {res.duration_s:.0f} s ({res.profiles_per_s:.1f} profiles/s, "
          f"{limit}; link {100 * res.link_use:.0f} % of {baud} baud) -> {capture}")
    if not res.complete:
        raise SystemExit(f"ulscal demo: the scan is missing {len(res.missing)} profiles")
    return {"file": str(capture), **{k: v for k, v in res.to_dict().items() if k not in ("link_stats", "device")}}


def _cloud_stage(out: Path, device: str) -> dict:
    """Stage 4: the capture converted with the station's calibration, against the truth."""
    from ulscal.capture.rawfile import read_header
    from ulscal.capture.convert import convert_capture
    from ulscal.io.clouds import read_cloud
    from ulscal.sim.emulator import load_truth

    print("stage 4/5: capture → metric cloud with the station's calibration, against the truth")
    capture, cloud = out / "capture.ulsraw", out / "cloud.ply"
    conv = convert_capture(capture, out / "calibration" / "cal.json", cloud, progress=False)
    c = read_cloud(cloud)
    truth = load_truth(out / "scan_truth", read_header(capture).notes["scan_steps"])
    keys = list(zip(c["frame"].astype(int).tolist(), c["row_px"].astype(int).tolist()))
    have = np.array([k in truth for k in keys])
    err = np.linalg.norm(c["xyz"][have] - np.array([truth[k] for k, h in zip(keys, have) if h]), axis=1)
    rng_m = c["range_m"][have]
    within = float(np.mean(err <= c["sigma_m"][have]))
    n = int(c["xyz"].shape[0])
    res = {"file": str(cloud), "points": n, "matched": int(have.sum()), "error_median_mm": float(np.median(err) * 1e3),
           "error_rms_mm": float(np.sqrt(np.mean(err**2)) * 1e3), "error_p95_mm": float(np.percentile(err, 95) * 1e3),
           "fraction_within_1sigma": within, "range_m": [float(rng_m.min()), float(rng_m.max())],
           "convert_s": conv.get("timings_s", conv.get("seconds"))}
    _plot_cloud(out / "scan_cloud.png", c["xyz"], c["range_m"], device)
    print(f"  {n} points -> {cloud}; against the truth: median {res['error_median_mm']:.2f} mm, "
          f"95 % {res['error_p95_mm']:.2f} mm, {100 * within:.0f} % within their reported 1-σ; picture {out / 'scan_cloud.png'}")
    return res


def _report_stage(out: Path) -> dict:
    """Stage 5: the jig report of the cloud."""
    from ulscal.metrology import run_report

    print("stage 5/5: jig report (registration, Table-1 lengths, VDI/VDE 2634-2 figures, deviations)")
    rep = run_report(out / "cloud.ply", "test_jig", out / "report")
    return rep


def _print_summary(out: Path, summary: dict) -> None:
    cal, cl, rep = summary["calibration"], summary["cloud"], summary["report"]
    rows = [("calibration verdict", cal["verdict"], str(Path(cal["file"]))),
            ("scan profiles", f"{summary['scan']['n_profiles']}", summary["scan"]["file"]),
            ("cloud points", f"{cl['points']}", cl["file"]),
            ("cloud error vs truth", f"median {cl['error_median_mm']:.2f} mm, 95 % {cl['error_p95_mm']:.2f} mm", ""),
            ("report verdict", str(rep.get("verdict", "?")), str(out / "report" / "report.html")),
            ("time", f"{summary['seconds']:.0f} s: camera model {summary['camera_model_seconds']:.1f}, station "
                     f"{cal['seconds']:.0f}, scan {summary['scan']['seconds']:.0f}, cloud {cl['seconds']:.0f}, "
                     f"report {rep['seconds']:.0f}", "")]
    feats = rep.get("features", [])
    for f in feats:
        if f.get("measured_mm") is not None and f.get("nominal_mm") is not None:
            rows.append((f"  {f['name']}", f"{f['measured_mm']:.3f} mm (dev {f['deviation_mm']:+.3f}, tol ±{f.get('tolerance_mm', float('nan')):g})",
                         "pass" if f.get("pass") else ("FAIL" if f.get("pass") is False else "")))
    w = max(len(r[0]) for r in rows)
    print("\nsummary")
    for name, val, where in rows:
        print(f"  {name:<{w}}  {val:<48} {where}")
    print(f"everything is in {out}; the summary is {out / 'demo.json'}")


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
    fig.suptitle(f"{device}: the test-jig scan as converted (body frame; top and front views)")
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
