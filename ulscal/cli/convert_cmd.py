"""`ulscal convert`: stripe frames → a metric body-frame point cloud (PLY / E57 / LAS)."""

from __future__ import annotations

import json
import sys

CONVERT_HELP = """\
Convert a scan to a point cloud: per frame the laser stripe is detected on every image row
(centre of gravity over the laser-off background where the scan has laser-off frames, else over
the black level), each stripe pixel is back-projected through the camera port into the water,
intersected with the laser fan refracted by its window, and moved to the body frame by the
frame's head step (backlash compensated by its approach direction). Every point carries its
intensity (stripe peak, DN), range (m), 1-σ uncertainty (m), frame and image row.

Input today: a scan folder written by `ulscal sim scan` (manifest.json + frames/); the raw
capture format of the field scanner arrives with the capture issue."""


def add_convert_parser(sub) -> None:
    import argparse

    p = sub.add_parser("convert", help="scan frames → metric point cloud (PLY with attributes, E57, LAS)",
                       description=CONVERT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scan", help="scan folder (manifest.json + frames/)")
    p.add_argument("--cal", required=True, metavar="FILE", help="calibration file of the scanner (JSON)")
    p.add_argument("--out", required=True, metavar="FILE", help="cloud to write: .ply, .e57 or .las")
    p.add_argument("--temperature-c", type=float, help="water temperature, °C (default: the scan's record)")
    p.add_argument("--salinity-psu", type=float, help="water salinity, PSU (default: the scan's record)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_convert_cmd)


def run_convert_cmd(args) -> int:
    from ulscal.errors import UlscalError

    try:
        n = convert_scan(args.scan, args.cal, args.out, temperature_c=args.temperature_c,
                         salinity_psu=args.salinity_psu, progress=not args.no_progress)
    except (UlscalError, OSError, json.JSONDecodeError, KeyError) as e:
        print(f"ulscal convert: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {n} points to {args.out}")
    return 0


def convert_scan(scan_dir, cal_path, out_path, *, temperature_c=None, salinity_psu=None, progress=True) -> int:
    """Convert a scan folder to a cloud file; returns the number of points."""
    from pathlib import Path

    import cv2
    import numpy as np
    from tqdm import tqdm

    from ulscal.calib.calfile import read_calibration
    from ulscal.calib.errors import SerialNumberMismatch
    from ulscal.errors import UlscalError
    from ulscal.io.clouds import write_cloud
    from ulscal.laser.peaks import detect_stripe
    from ulscal.optics.water import Water
    from ulscal.scanner.assemble import ScannerModel, assemble_scan

    scan_dir = Path(scan_dir)
    man = json.loads((scan_dir / "manifest.json").read_text())
    serial = man.get("serial_number")
    try:
        cal = read_calibration(cal_path, expect_serial=serial)
    except SerialNumberMismatch as e:
        raise UlscalError(f"{e} — the scan {scan_dir} was taken by {serial}: use that scanner's calibration") from None
    w = man.get("water", {})
    water = Water(temperature_c if temperature_c is not None else w.get("temperature_c", 10.0),
                  salinity_psu if salinity_psu is not None else w.get("salinity_psu", 35.0))
    n_water = water.refractive_index(cal.to_dict()["laser"]["wavelength_nm"])
    model = ScannerModel.from_calibration(cal, n_water)
    black = float(man.get("device_profile", {}).get("sensor", {}).get("black_level_dn", 0.0))
    profiles, peaks = [], []
    background = None
    frames = man["frames"]
    it = tqdm(frames, desc="converting frames", unit="frame") if progress else frames
    for fr in it:
        img = cv2.imread(str(scan_dir / fr["file"]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UlscalError(f"{scan_dir / fr['file']}: not a readable image (the scan folder is damaged)")
        if not fr["laser_on"]:
            background = img
            continue
        if background is not None:
            diff = img.astype(np.float32) - background
        else:
            diff = img.astype(np.float32) - black
        noise = 1.4826 * float(np.median(np.abs(diff - np.median(diff))))
        sat = 255 if img.dtype == np.uint8 else 65535
        p = detect_stripe(img, background, black_level_dn=black, method="cog", threshold_dn=max(8.0, 10.0 * noise),
                          saturation_dn=sat)
        profiles.append((fr["step"], fr["direction"], p.u_px, p.valid & ~p.saturated))
        peaks.append(p.peak_dn)
    cloud = assemble_scan(model, profiles)
    rows = cloud.row_px.astype(int)
    intensity = np.array([peaks[f][r] for f, r in zip(cloud.frame, rows)]) if rows.size else np.zeros(0)
    write_cloud(out_path, {"xyz": cloud.p_body, "intensity": intensity, "range_m": cloud.range_m,
                           "sigma_m": cloud.sigma_m, "frame": cloud.frame, "row_px": cloud.row_px})
    return int(cloud.p_body.shape[0])
