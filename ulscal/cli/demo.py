"""`ulscal demo`: the longest end-to-end chain that exists, on the built-in reference device.

Today (foundation stage) the chain is the refraction-aware camera model. The demo
1. builds the reference device's camera (pinhole + distortion) behind its flat port, with the
   water index from the given temperature and salinity;
2. traces every 4th pixel of the image into the water (closed-form back-projection) and back
   (exact forward projection), and reports the worst round-trip error in px;
3. measures what a pinhole model with the focal length scaled by n_water (the usual shortcut)
   gets wrong: the pixel error of points 1 m away and the lateral error in mm, over the image;
4. writes ``flatport_demo.json`` and ``flatport_error.png`` into the output folder.

Calibration, the virtual scanner, stripe extraction, capture and the jig report are later
stages; the demo lists them as not yet built rather than pretending.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ulscal import __version__

NOT_YET = ["virtual scanner (rig and stripe rendering)", "factory calibration", "stripe extraction and triangulation",
           "wire protocol, firmware emulator and capture", "jig registration and measurement report"]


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
    print("stage 1/1: refraction-aware camera model (the only stage built so far)")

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
    print(f"wrote {out / 'flatport_demo.json'} and {out / 'flatport_error.png'}")
    print("not built yet: " + "; ".join(NOT_YET))
    return 0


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
