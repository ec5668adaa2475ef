"""`ulscal convert`: a raw capture or a scan folder → a metric body-frame point cloud (PLY / PCD /
XYZ / E57 / LAS / LAZ / ROS 2 bag).

Parses the arguments and prints; the stage itself is `ulscal.capture.convert` (`convert_capture`,
`convert_scan`), the cloud's metadata sidecar `ulscal.io.cloud_meta`.
"""

from __future__ import annotations

import json
import sys

CONVERT_HELP = """\
Convert a scan to a point cloud: each stripe pixel is back-projected through the camera port
into the water, intersected with the laser fan refracted by its window, and moved to the body
frame by the profile's head step (backlash compensated by its approach direction). Every point
carries its intensity (stripe peak, DN), range (m), 1-σ uncertainty (m), frame (the profile
index of a capture, the frame number of a scan folder) and image row; points of a capture also
carry the row's quality bits (saturated, multi-peak, low SNR, …; see ulscal.protocol.profile).

INPUT is either
  a raw capture (.ulsraw, see docs/ulsraw.md): converted in chunks of profiles, with flat
    memory except for the output cloud. The calibration must belong to the capture's device
    (serial number); a calibration other than the one recorded in the capture is refused unless
    --allow-other-calibration is given (e.g. to reprocess with a newer calibration; a warning
    says so). Water: the capture's record unless --temperature-c / --salinity-psu are given. A
    torn tail (capture killed mid-record) or damaged records are skipped with a warning: the
    complete records are converted; or
  a scan folder written by `ulscal sim scan` (manifest.json + frames/): the stripe is detected on
    every image row (centre of gravity over the laser-off background where the scan has laser-off
    frames, else over the black level); saturated rows are dropped.

Stripe columns are corrected for the along-stripe lens blur (a slanted stripe fading along its
course, as where the laser grazes a sphere, reads off its true course by up to 0.3 px) when the
calibration has an 'optics' section; --no-blur-correction turns this off.

Output formats (by the suffix of --out; see docs/cloud_formats.md): .ply (binary, every
attribute), .pcd (binary, every attribute), .xyz (ASCII, x y z and the attributes, header
comment), .e57 (xyz, intensity, scan pose), .las / .laz (xyz as 0.01 mm integers, intensity, the
rest as extra bytes; .laz compressed), .mcap (ROS 2 bag of sensor_msgs/msg/PointCloud2 with
float32 x y z intensity range sigma, one message per profile or per scan: --bag-messages).
--float32 (PLY, PCD) stores x y z as float32 relative to the cloud's mean rounded to whole metres,
recorded as coordinate_offset_m in the file header and in <out>.meta.json (ulscal's reader adds it
back; other tools show coordinates relative to it); the default for .pcd where every point lies
within 100 m of it (< 10 µm), --float64 turns it off. --normals adds nx ny nz (Open3D).

Next to the cloud, <out>.meta.json records the device, calibration checksum, water (T, S,
n_water), software version, time, source, number of points and profiles (the jig report reads it).
Both are written into temp files and renamed into place together: an interrupted convert (Ctrl-C,
SIGTERM) leaves the previous cloud and sidecar as they were. An --out that is (or whose sidecar
is) one of the inputs is refused.
Exit code 0: written; 2: refused or failed (nothing written); 130/143: interrupted (nothing
written)."""


def add_convert_parser(sub) -> None:
    import argparse

    from ulscal.cli.validate import COUNT, FINITE, NONNEG, PathArg, Text

    p = sub.add_parser("convert", help="raw capture or scan frames → metric point cloud (PLY, PCD, XYZ, E57, LAS, LAZ, "
                                       "ROS 2 bag)",
                       description=CONVERT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="INPUT", type=PathArg("in-any", "capture file or scan folder"),
                   help="raw capture (.ulsraw) or scan folder (manifest.json + frames/)")
    p.add_argument("--cal", "--calibration", dest="cal", required=True, metavar="FILE",
                   type=PathArg("in-file", "calibration file", json=True),
                   help="calibration file of the scanner (JSON); --calibration is the same option")
    p.add_argument("--out", required=True, metavar="FILE", type=PathArg("out-file"),
                   help="cloud to write: .ply, .pcd, .xyz, .e57, .las, .laz or .mcap (ROS 2 bag)")
    prec = p.add_mutually_exclusive_group()
    prec.add_argument("--float32", dest="float32", action="store_const", const=True, default=None,
                      help=".ply / .pcd: x y z as float32 relative to the cloud's rounded mean (coordinate_offset_m "
                           "in the header and the .meta.json; < 10 µm within 100 m of it). Default: .pcd float32 "
                           "where that holds, .ply float64")
    prec.add_argument("--float64", dest="float32", action="store_const", const=False,
                      help=".ply / .pcd: x y z as float64 (absolute)")
    p.add_argument("--normals", action="store_true", help="estimate normals (Open3D) and store them as nx ny nz")
    p.add_argument("--bag-messages", choices=("profile", "scan"), default="profile",
                   help=".mcap: one PointCloud2 message per profile or one per scan (default: %(default)s)")
    p.add_argument("--frame-id", default="ulscal_body", metavar="NAME", type=Text("a ROS frame name"),
                   help=".mcap: header.frame_id of the messages (default: %(default)s)")
    p.add_argument("--temperature-c", type=FINITE, help="water temperature, °C (default: the scan's record)")
    p.add_argument("--salinity-psu", type=NONNEG, help="water salinity, PSU (default: the scan's record)")
    p.add_argument("--allow-other-calibration", action="store_true",
                   help="raw capture: convert with a calibration other than the one recorded in the capture "
                        "(same device), with a warning, instead of refusing")
    p.add_argument("--chunk-profiles", type=COUNT, default=256, metavar="N",
                   help="raw capture: profiles triangulated per chunk (default: %(default)s)")
    p.add_argument("--no-blur-correction", action="store_true",
                   help="do not correct the stripe columns for the along-stripe lens blur (ulscal.laser.blur; "
                        "needs the calibration's 'optics' section), e.g. to compare with an uncorrected cloud")
    p.add_argument("--json", action="store_true", help="print the conversion summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_convert_cmd)


def run_convert_cmd(args) -> int:
    import warnings

    from ulscal.capture.convert import convert
    from ulscal.errors import UlscalError
    from ulscal.io.cloud_meta import cloud_meta_path
    from ulscal.io.clouds import check_cloud_options

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            _check_scan_folder(args.input)
            check_cloud_options(args.out, float32=args.float32, bag_messages=args.bag_messages)
            summary = convert(args.input, args.cal, args.out, temperature_c=args.temperature_c,
                              salinity_psu=args.salinity_psu, allow_other_calibration=args.allow_other_calibration,
                              chunk_profiles=args.chunk_profiles, blur_correction=not args.no_blur_correction,
                              progress=not args.no_progress,
                              cloud_options={"float32": args.float32, "normals": args.normals,
                                             "bag_messages": args.bag_messages, "frame_id": args.frame_id})
        except (UlscalError, OSError, json.JSONDecodeError, KeyError) as e:
            _print_warnings(caught)
            print(f"ulscal convert: error: {e}", file=sys.stderr)
            return 2
    _print_warnings(caught)
    if args.json:
        print(json.dumps(summary, indent=1, allow_nan=False))
    else:
        print(f"wrote {summary['n_points']} points to {args.out} (metadata: {cloud_meta_path(args.out)})")
    return 0


def _check_scan_folder(path) -> None:
    """A scan folder's manifest.json must be a JSON object of `ulscal sim scan`'s schema (read by
    `ulscal.cli.validate`, which names the file whatever is wrong with it)."""
    from pathlib import Path

    from ulscal.cli.sim_cmd import SIMSCAN_SCHEMA
    from ulscal.cli.validate import BadArgumentError, read_json_object

    manifest = Path(path) / "manifest.json"
    if Path(path).is_dir() and manifest.is_file():
        schema = read_json_object(manifest, "", "scan manifest").get("schema")
        if schema != SIMSCAN_SCHEMA:
            raise BadArgumentError(f"{manifest}: schema is {schema!r}, expected {SIMSCAN_SCHEMA!r}: not a scan folder "
                                   "written by `ulscal sim scan`")


def _print_warnings(caught) -> None:
    import warnings

    from ulscal.capture.errors import CaptureDamageWarning, ConvertWarning

    for w in caught:
        if issubclass(w.category, (ConvertWarning, CaptureDamageWarning)):
            print(f"ulscal convert: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
