"""`ulscal sim …`: write simulated data sets (images + ground truth) from the virtual scanner."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ulscal import __version__
from ulscal.cli.validate import (ANGLE_STEP, FINITE, NONNEG, NONNEG_INT, SEED, Number, PathArg, Spec,
                                 check_motor_step, removing_new_folder_on_failure)

#: The schema of a scan folder's manifest.json (`ulscal convert` reads the folder).
SIMSCAN_SCHEMA = "ulscal.simscan/1"
WATER_HELP = "optical water type: clear, coastal, harbour or pure (attenuation and backscatter at 532 nm)"


def add_sim_parser(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="write simulated scans, rig images and board views with exact ground truth",
        description=(
            "The virtual scanner: a physically based simulator of the reference devices. Every "
            "data set is deterministic for a seed and comes with its ground truth (true stripe "
            "centres and 3-D points, true corner pixels). Images are PNG (8 or 16 bit), ground "
            "truth NPZ/JSON, with a manifest.json describing the run."
        ),
    )
    ss = p.add_subparsers(title="what to simulate", metavar="KIND", required=True)

    s = ss.add_parser("scan", help="a sector scan underwater: stripe frames + ground truth",
                      description="Render a sector scan of a scene underwater through both ports.")
    _common(s)
    s.add_argument("--scene", default="test_jig", type=PathArg("name-or-file", "scene (jig model)"),
                   help="jig model name or path (see jig_models/), or wall:DISTANCE_M[:YAW_DEG] for a flat wall "
                        "(default: %(default)s)")
    s.add_argument("--sector-deg", nargs=2, type=FINITE, default=(-20.0, 20.0), metavar=("MIN", "MAX"),
                   help="head angles to scan, degrees (default: -20 20)")
    s.add_argument("--step-deg", type=ANGLE_STEP, default=0.5,
                   help="angle between frames, degrees, at least one motor step of the device and rounded to whole "
                        "motor steps (default: %(default)s)")
    s.add_argument("--bidirectional", action="store_true", help="scan the sector forth and back (ping-pong)")
    s.add_argument("--temperature-c", type=FINITE, default=10.0, help="water temperature, °C (default: %(default)s)")
    s.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="water salinity, PSU (default: %(default)s)")
    s.add_argument("--water-type", default="clear", choices=["clear", "coastal", "harbour", "pure"],
                   help=WATER_HELP + " (default: %(default)s)")
    s.add_argument("--ambient-e", type=NONNEG, default=40.0,
                   help="ambient light, photoelectrons per pixel at the device's default exposure (default: %(default)s)")
    s.add_argument("--exposure-us", default="auto", type=Number(float, 0.0, 1e7, lo_open=True, words=("auto",)),
                   help="exposure time, µs, or 'auto' (set once at the middle of the sector so the brightest "
                        "stripe pixel is at 60 %% of the range) (default: %(default)s)")
    s.add_argument("--laser-off-every", type=NONNEG_INT, default=0,
                   help="also write a laser-off frame before every N-th frame; 0 = none (default: %(default)s)")
    s.set_defaults(func=run_scan)
    add_more_sim_parsers(ss)


def _common(s) -> None:
    s.add_argument("--device", default="uls100", type=PathArg("name-or-file", "device profile"),
                   help="device profile name or JSON path (default: %(default)s)")
    s.add_argument("--seed", type=SEED, default=0, help="random seed: same seed, same data (default: %(default)s)")
    s.add_argument("--no-noise", action="store_true", help="noise-free images (expected signal, quantised)")
    s.add_argument("--out", required=True, type=PathArg("out-dir"),
                   help="output folder (created; removed again if the command fails or is interrupted)")


def run_scan(args) -> int:
    from tqdm import tqdm

    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device
    from ulscal.scanner.kinematics import scan_steps
    from ulscal.sim.output import ScanWriter
    from ulscal.sim.scene import scene_from_spec
    from ulscal.sim.stripe import VirtualScanner

    dev = load_device(args.device)
    scene, scene_info = scene_from_spec(args.scene)
    water = Water(args.temperature_c, args.salinity_psu)
    vs = VirtualScanner(dev, scene, water=water, water_type=args.water_type, ambient_e=args.ambient_e,
                        speckle_seed=args.seed)
    lo, hi = args.sector_deg
    vs.kin.check_in_sector([lo, hi])
    check_motor_step(args.step_deg, vs.kin.step_deg, device=dev.name)
    inc = max(1, int(round(args.step_deg / vs.kin.step_deg)))
    steps, dirs = scan_steps(vs.kin.step_for_angle(lo), vs.kin.step_for_angle(hi), inc, bidirectional=args.bidirectional)
    exposure = vs.auto_exposure_us(0.5 * (lo + hi)) if args.exposure_us == "auto" else float(args.exposure_us)
    header = {
        "schema": SIMSCAN_SCHEMA, "ulscal_version": __version__, "device": dev.name,
        "serial_number": dev.serial_number, "device_profile": dev.raw, "scene": scene_info,
        "water": {"temperature_c": water.temperature_c, "salinity_psu": water.salinity_psu,
                  "water_type": args.water_type, "n_water": vs.n_water},
        "seed": args.seed, "noise": not args.no_noise, "exposure_us": exposure,
        "sector_deg": [lo, hi], "step_increment": inc, "step_deg": vs.kin.step_deg * inc,
    }
    with removing_new_folder_on_failure(args.out):
        w = ScanWriter(args.out, header)
        n_frames = steps.size * (1 + (1 if args.laser_off_every else 0) / max(args.laser_off_every, 1))
        frames = vs.scan(steps, dirs, noise=not args.no_noise, seed=args.seed, exposure_us=exposure,
                         laser_off_every=args.laser_off_every)
        for f in tqdm(frames, total=int(np.ceil(n_frames)), desc="rendering frames", unit="frame"):
            w.add(f)
        path = w.close()
    n_rows = sum(f["stripe_rows"] for f in w.frames)
    print(f"wrote {len(w.frames)} frames ({n_rows} stripe rows with ground truth), exposure {exposure:.0f} µs: {path}")
    return 0


def add_more_sim_parsers(ss) -> None:
    b = ss.add_parser("boards", help="views of a planar calibration board with true corner pixels",
                      description="Render views of a planar target at well-spread random poses, in air or "
                                  "through the camera port in water, with their true corner pixels.")
    _common(b)
    b.add_argument("--target", default="chessboard:9x6:30mm", type=Spec("a target spec, e.g. chessboard:9x6:30mm"),
                   help="chessboard:COLSxROWS:SQUARE_mm or charuco:SXxSY:SQUARE_mm:MARKER_mm[:DICT] "
                        "(inner corners for a chessboard, squares for ChArUco) (default: %(default)s)")
    b.add_argument("--views", type=Number(int, 1, 10000), default=15, help="number of views (default: %(default)s)")
    b.add_argument("--medium", choices=["air", "water"], default="air",
                   help="air (factory, no port) or water (through the camera port) (default: %(default)s)")
    b.add_argument("--distance-m", nargs=2, type=Number(float, 0.0, 100.0, lo_open=True), default=None,
                   metavar=("MIN", "MAX"),
                   help="board distance range, m (default: sized so the board fills 40–85 %% of the image)")
    b.add_argument("--temperature-c", type=FINITE, default=10.0, help="water temperature, °C (default: %(default)s)")
    b.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="water salinity, PSU (default: %(default)s)")
    b.set_defaults(func=run_boards)

    r = ss.add_parser("rig", help="the factory calibration rig: laser-off and laser-on images in air",
                      description="Render the factory calibration rig as the back plate (camera + laser, no "
                                  "ports) sees it from the rig's mounting: a laser-off and a laser-on image, the "
                                  "true corner pixels of every rig target and the true laser-stripe pixels.")
    _common(r)
    r.add_argument("--rig", default=None, type=PathArg("name-or-file", "rig model"),
                   help="rig model name or path (default: calibration_rig_DEVICE)")
    r.set_defaults(func=run_rig)

    e = ss.add_parser("export-jig", help="export a jig model's mesh to PLY or STL",
                      description="Write the triangle mesh of a jig model (rig, test jig or scene) in its own frame, m.")
    e.add_argument("name", type=PathArg("name-or-file", "jig model"), help="jig model name or path")
    e.add_argument("--out", required=True, type=PathArg("out-file"), help="output file, .ply or .stl")
    e.set_defaults(func=run_export_jig)

    from ulscal.cli.sim_msis_cmd import add_sim_msis_parser

    add_sim_msis_parser(ss)


def run_boards(args) -> int:
    from tqdm import tqdm

    from ulscal.cli.validate import BadArgumentError
    from ulscal.io.files import atomic_write_text
    from ulscal.jigs.targets import parse_target
    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device
    from ulscal.sim.output import write_png
    from ulscal.sim.targets_render import random_board_poses, render_target_view

    dev = load_device(args.device)
    target = parse_target(args.target, what="--target")
    n_water = Water(args.temperature_c, args.salinity_psu).refractive_index(dev.laser.wavelength_nm)
    rng = np.random.default_rng(args.seed)
    kw = {}
    if args.distance_m:
        if args.distance_m[0] > args.distance_m[1]:
            raise BadArgumentError(f"--distance-m {args.distance_m[0]:g} {args.distance_m[1]:g}: give MIN ≤ MAX")
        kw = {"distance_m": tuple(args.distance_m)}
    try:
        poses = random_board_poses(dev, target, args.views, rng, medium=args.medium, n_water=n_water, **kw)
    except RuntimeError as e:                     # the board does not fit the image at those distances
        raise BadArgumentError(f"{e} (--target {args.target}, --distance-m, --views)") from None
    out = Path(args.out)
    views = []
    with removing_new_folder_on_failure(out):
        out.mkdir(parents=True, exist_ok=True)
        for k, T in enumerate(tqdm(poses, desc="rendering views", unit="view")):
            im = render_target_view(dev, target, T, medium=args.medium, n_water=n_water,
                                    rng=np.random.default_rng([args.seed, k]), noise=not args.no_noise)
            name = f"view_{k:03d}.png"
            write_png(out / name, im.image)
            views.append({"file": name, "T_cam_board": np.asarray(T).tolist(), "corners_px": im.corners_px.tolist(),
                          "corners_visible": im.corners_visible.tolist()})
        manifest = {"schema": "ulscal.simboards/1", "ulscal_version": __version__, "device": dev.name,
                    "serial_number": dev.serial_number, "target": target.to_dict(), "medium": args.medium,
                    "n_water": n_water if args.medium == "water" else None, "seed": args.seed,
                    "noise": not args.no_noise,
                    "true_camera": {"K": dev.camera.K.tolist(), "dist": list(dev.camera.dist)}, "views": views}
        atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1))
    print(f"wrote {len(views)} views of {args.target} ({args.medium}) to {out}")
    return 0


def run_rig(args) -> int:
    from ulscal.jigs.models import load_jig
    from ulscal.scanner.device import load_device
    from ulscal.io.files import atomic_write_text
    from ulscal.sim.output import write_png

    dev = load_device(args.device)
    rig = load_jig(args.rig or f"calibration_rig_{dev.name}")
    from ulscal.sim.rig import render_rig_pair

    off, on = render_rig_pair(dev, rig, seed=args.seed, noise=not args.no_noise)
    out = Path(args.out)
    with removing_new_folder_on_failure(out):
        out.mkdir(parents=True, exist_ok=True)
        write_png(out / "laser_off.png", off.image)
        write_png(out / "laser_on.png", on.image)
        np.savez_compressed(out / "stripe_ground_truth.npz", row=on.gt.rows, u_px=on.gt.u_px, p_rig=on.gt.p_body,
                            p_cam=on.gt.p_cam, object_index=on.gt.object_index)
        manifest = {"schema": "ulscal.simrig/1", "ulscal_version": __version__, "device": dev.name,
                    "serial_number": dev.serial_number, "rig": rig.name, "seed": args.seed,
                    "noise": not args.no_noise, "images": {"laser_off": "laser_off.png", "laser_on": "laser_on.png"},
                    "T_rig_cam": off.T_rig_cam.tolist(), "exposure_us": on.exposure_us,
                    "corners": {k: {"corners_px": v.tolist(), "visible": off.corners_visible[k].tolist()}
                                for k, v in off.corners_px.items()},
                    "stripe_ground_truth": "stripe_ground_truth.npz"}
        atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=1))
    n_c = sum(int(np.sum(v)) for v in off.corners_visible.values())
    print(f"wrote the {rig.name} laser-off/laser-on images ({n_c} visible corners, {on.gt.rows.size} stripe rows) to {out}")
    return 0


def run_export_jig(args) -> int:
    from ulscal.jigs.models import load_jig

    jig = load_jig(args.name)
    jig.export_mesh(args.out)
    print(f"wrote {args.out}")
    return 0
