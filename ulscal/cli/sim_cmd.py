"""`ulscal sim …`: write simulated data sets (images + ground truth) from the virtual scanner."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ulscal import __version__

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
    ss = p.add_subparsers(title="what to simulate", metavar="KIND")

    s = ss.add_parser("scan", help="a sector scan underwater: stripe frames + ground truth",
                      description="Render a sector scan of a scene underwater through both ports.")
    _common(s)
    s.add_argument("--scene", default="test_jig",
                   help="jig model name or path (see jig_models/), or wall:DISTANCE_M[:YAW_DEG] for a flat wall "
                        "(default: %(default)s)")
    s.add_argument("--sector-deg", nargs=2, type=float, default=(-20.0, 20.0), metavar=("MIN", "MAX"),
                   help="head angles to scan, degrees (default: -20 20)")
    s.add_argument("--step-deg", type=float, default=0.5,
                   help="angle between frames, degrees, rounded to whole motor steps of the device (default: %(default)s)")
    s.add_argument("--bidirectional", action="store_true", help="scan the sector forth and back (ping-pong)")
    s.add_argument("--temperature-c", type=float, default=10.0, help="water temperature, °C (default: %(default)s)")
    s.add_argument("--salinity-psu", type=float, default=35.0, help="water salinity, PSU (default: %(default)s)")
    s.add_argument("--water-type", default="clear", choices=["clear", "coastal", "harbour", "pure"],
                   help=WATER_HELP + " (default: %(default)s)")
    s.add_argument("--ambient-e", type=float, default=40.0,
                   help="ambient light, photoelectrons per pixel at the device's default exposure (default: %(default)s)")
    s.add_argument("--exposure-us", default="auto",
                   help="exposure time, µs, or 'auto' (set once at the middle of the sector so the brightest "
                        "stripe pixel is at 60 %% of the range) (default: %(default)s)")
    s.add_argument("--laser-off-every", type=int, default=0,
                   help="also write a laser-off frame before every N-th frame; 0 = none (default: %(default)s)")
    s.set_defaults(func=run_scan)


def _common(s) -> None:
    s.add_argument("--device", default="uls100", help="device profile name or JSON path (default: %(default)s)")
    s.add_argument("--seed", type=int, default=0, help="random seed: same seed, same data (default: %(default)s)")
    s.add_argument("--no-noise", action="store_true", help="noise-free images (expected signal, quantised)")
    s.add_argument("--out", required=True, help="output folder (created)")


def scene_from_spec(spec: str):
    """A body-frame `Scene` from a CLI scene spec."""
    from ulscal.geometry.transforms import invert
    from ulscal.sim.scene import Scene

    if spec.startswith("wall:"):
        parts = spec.split(":")[1:]
        try:
            dist = float(parts[0])
            yaw = float(parts[1]) if len(parts) > 1 else 0.0
        except (ValueError, IndexError):
            raise SystemExit(f"bad scene {spec!r}: use wall:DISTANCE_M[:YAW_DEG], e.g. wall:1.0:20") from None
        return Scene.wall(dist, yaw_deg=yaw), {"kind": "wall", "distance_m": dist, "yaw_deg": yaw}
    from ulscal.jigs.models import load_jig

    jig = load_jig(spec)
    key = next((k for k in ("T_jig_body", "T_scene_body", "T_rig_body") if k in jig.mount), None)
    if key is None:
        raise SystemExit(f"jig model {spec!r} has no scanner mounting pose (mount T_jig_body / T_scene_body)")
    T_body_jig = invert(np.asarray(jig.mount[key]))
    return Scene.from_jig(jig, T_body_jig), {"kind": jig.kind, "name": jig.name, "T_body_jig": T_body_jig.tolist()}


def run_scan(args) -> int:
    from tqdm import tqdm

    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device
    from ulscal.scanner.kinematics import scan_steps
    from ulscal.sim.output import ScanWriter
    from ulscal.sim.stripe import VirtualScanner

    dev = load_device(args.device)
    scene, scene_info = scene_from_spec(args.scene)
    water = Water(args.temperature_c, args.salinity_psu)
    vs = VirtualScanner(dev, scene, water=water, water_type=args.water_type, ambient_e=args.ambient_e)
    lo, hi = args.sector_deg
    vs.kin.check_in_sector([lo, hi])
    inc = max(1, int(round(args.step_deg / vs.kin.step_deg)))
    steps, dirs = scan_steps(vs.kin.step_for_angle(lo), vs.kin.step_for_angle(hi), inc, bidirectional=args.bidirectional)
    if args.exposure_us == "auto":
        exposure = vs.auto_exposure_us(0.5 * (lo + hi))
    else:
        try:
            exposure = float(args.exposure_us)
        except ValueError:
            raise SystemExit(f"--exposure-us must be a number of µs or 'auto'; got {args.exposure_us!r}") from None
    header = {
        "schema": "ulscal.simscan/1", "ulscal_version": __version__, "device": dev.name,
        "serial_number": dev.serial_number, "device_profile": dev.raw, "scene": scene_info,
        "water": {"temperature_c": water.temperature_c, "salinity_psu": water.salinity_psu,
                  "water_type": args.water_type, "n_water": vs.n_water},
        "seed": args.seed, "noise": not args.no_noise, "exposure_us": exposure,
        "sector_deg": [lo, hi], "step_increment": inc, "step_deg": vs.kin.step_deg * inc,
    }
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
