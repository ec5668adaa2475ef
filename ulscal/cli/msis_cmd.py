"""`ulscal msis …`: imaging-sonar recordings — what is in them, their acoustic images, capture from a head."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ulscal.cli.validate import FINITE, NONNEG, NONNEG_INT, POSITIVE, Number, PathArg, Text, number_tuple

RECORDING_HELP = ("a recording: ROS1 bag (.bag), ROS2 bag folder, .msisraw capture, SeaNet byte stream "
                  "(.seanet/.bin) or beams .npz")
#: ``X,Y,THETA_DEG``: the sonar's mounting on the vehicle → ``(x_m, y_m, theta_rad)``.
SONAR_POSE = number_tuple(3, ",", "X,Y,THETA_DEG, e.g. 0.5,0,180", radians_last=True)


def _bad_input(msg: str):
    from ulscal.msis.beams import MsisError

    return MsisError(msg)


def _recording_args(p) -> None:
    p.add_argument("recording", metavar="REC", type=PathArg("in-any", "recording"), help=RECORDING_HELP)
    p.add_argument("--topic", default=None, type=Text("a topic"),
                   help="bags: the beam topic (name or message type); default: the only "
                        "topic whose type a mapping preset fits")
    p.add_argument("--mapping", default=None, type=Text("a mapping preset"),
                   help="bags: field mapping preset, miniking_ros or micron_scanline "
                        "(default: chosen by the message's fields)")
    p.add_argument("--mounting", default=None, choices=["upright", "inverted"],
                   help="how the head is mounted: inverted (upside down) flips the sense of the bearings "
                        "(default: what the recording says — SeaNet's HdCtrl invert bit —, else upright)")
    w = p.add_argument_group("water (exact ranges: bins are re-ranged with the water's sound speed)")
    w.add_argument("--sound-speed-m-s", type=Number(float, 1300.0, 1800.0, lo_open=True, hi_open=True), default=None,
                   help="sound speed in water, 1300–1800 m/s (measured on site)")
    w.add_argument("--temperature-c", type=FINITE, default=None, help="water temperature, °C (sound speed from "
                   "T, S and depth)")
    w.add_argument("--salinity-psu", type=NONNEG, default=0.0, help="salinity, PSU (default: %(default)s)")
    w.add_argument("--depth-m", type=Number(float, 0.0, 11000.0), default=0.0,
                   help="sonar depth, 0..11000 m (default: %(default)s)")


def _output_folder_args(p, out_help: str = "output folder (created if missing)",
                        force_help: str = "replace the files of an earlier run in --out") -> None:
    """``--out DIR``, ``--force`` and ``--json`` of a command that writes its results into a folder."""
    p.add_argument("--out", required=True, metavar="DIR", type=PathArg("out-dir"), help=out_help)
    p.add_argument("--force", action="store_true", help=force_help)
    p.add_argument("--json", action="store_true", help="print the JSON document on stdout")


def add_msis_parser(sub) -> None:
    p = sub.add_parser(
        "msis",
        help="imaging sonar (MSIS): recording info, acoustic images, capture from a SeaNet head",
        description=(
            "Mechanically scanned imaging sonar. Reads ROS1/ROS2 bags (MiniKing and Micron driver layouts, "
            "or any driver through a field mapping), Tritech SeaNet byte streams and ulscal's own .msisraw "
            "captures; splits them into full turns or sector sweeps; builds polar and Cartesian acoustic "
            "images; captures from a real head over a serial port (or from the emulator)."),
    )
    ss = p.add_subparsers(title="what to do", metavar="ACTION", required=True)

    i = ss.add_parser("info", help="beams, revolutions, settings, beam rate, time span of a recording",
                      description="Summarise a recording: beams, full 360° turns (`revolutions`), sector sweeps, "
                                  "bins and bin length, range, bit depth, dB mapping, beam rate, time span.")
    _recording_args(i)
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=run_info)

    m = ss.add_parser("image", help="polar and Cartesian acoustic image of a scan, as a PNG",
                      description="Draw one scan (a full turn or a sector sweep) of a recording: the polar image "
                                  "(bearing × range) beside the Cartesian one, in dB with a colour bar on which the "
                                  "amplitude levels are marked. Gaps between beams are filled by the nearest sample "
                                  "or an angular window; with --poses the beams are motion-compensated into the "
                                  "frame of the sonar at the scan's central time.")
    _recording_args(m)
    m.add_argument("--out", required=True, type=PathArg("out-file"), help="PNG to write")
    m.add_argument("--scan", type=NONNEG_INT, default=None, metavar="K",
                   help="which scan: the K-th full turn (continuous) or sweep (sector), from 0 (default: the first "
                        "full turn of a continuous recording, all sweeps of a sector one)")
    m.add_argument("--all", action="store_true", help="all beams of the recording at once instead of one scan")
    m.add_argument("--poses", default=None, metavar="POSES.csv", type=PathArg("in-file", "pose file"),
                   help="vehicle poses time_s,x_m,y_m,theta_rad on the recording's clock, for motion compensation")
    m.add_argument("--sonar-pose", default="0,0,0", metavar="X,Y,THETA_DEG", type=SONAR_POSE,
                   help="mounting of the sonar on the vehicle: x, y in m, yaw in degrees (default: %(default)s)")
    m.add_argument("--resolution-m", type=POSITIVE, default=None, help="pixel size, m (default: the bin length)")
    m.add_argument("--fill", default="window", choices=["nearest", "window"],
                   help="gap filling between beams (default: %(default)s)")
    m.add_argument("--window-deg", type=Number(float, 0.0, 360.0, lo_open=True), default=None,
                   help="angular window, degrees (default: 3 beam steps)")
    m.add_argument("--levels-db", default=None, metavar="NOISE,OBJECT",
                   type=number_tuple(2, ",", "NOISE,OBJECT in dB, e.g. 13,22"),
                   help="amplitude levels to mark, dB (default: from the data: the 75th and 95th percentiles "
                        "of the bins beyond 2 m); e.g. 13,22 for seed 000's thresholds")
    m.add_argument("--save-beams", default=None, metavar="BEAMS.npz", type=PathArg("out-file"),
                   help="also save the beams read, as .npz")
    m.set_defaults(func=run_image)
    add_capture_parser(ss)
    from ulscal.cli.msis_match_cmd import add_msis_match_parsers

    add_msis_match_parsers(ss)                       # match, localize
    from ulscal.cli.msis_corners_cmd import add_msis_corners_parser

    add_msis_corners_parser(ss)


def add_capture_parser(ss) -> None:
    """`ulscal msis capture` (`ulscal.cli.msis_capture_cmd`)."""
    from ulscal.cli.msis_capture_cmd import add_msis_capture_parser

    add_msis_capture_parser(ss)


def _sound_speed(args):
    from ulscal.errors import UlscalError

    if args.sound_speed_m_s is not None:                  # 1300–1800 m/s (its argparse type)
        return float(args.sound_speed_m_s), "given"
    if args.temperature_c is None:
        return None, "nominal"
    from ulscal.optics.water import Water

    try:
        w = Water(args.temperature_c, args.salinity_psu, args.depth_m)
        return float(w.sound_speed_m_s()), "water"
    except UlscalError as e:
        raise _bad_input(str(e)) from None


def read_poses(path):
    """The --poses file (`ulscal.msis.poses.read_poses_csv`), or None without one."""
    if not path:
        return None
    from ulscal.cli.validate import reading
    from ulscal.msis.poses import read_poses_csv

    with reading("--poses", path, "pose file"):
        return read_poses_csv(path)


def _open(args):
    from ulscal.msis.recording import open_recording

    c, _ = _sound_speed(args)
    return open_recording(args.recording, topic=args.topic, mapping=args.mapping, mounting=args.mounting,
                          sound_speed_m_s=c)


def run_info(args) -> int:
    from ulscal.io.files import to_plain
    from ulscal.msis.recording import describe

    beams = _open(args)
    d = describe(beams)
    if args.json:
        print(json.dumps(to_plain(d, nonfinite="null"), indent=2))
        return 0
    print(f"{args.recording}: {d['beams']} beams, {d['revolutions']} full turns, {d['sweeps']} sector sweeps "
          f"({d['mode']} scan)")
    print(f"  sonar: {d['sonar']['model']}, mounted {d['sonar']['mounting']}")
    print(f"  bins: {_values(d['bins'])} of {_values(d['bin_length_m'])} m, range {_values(d['range_m'])} m, "
          f"{d['bits']}-bit, dB = {_values(d['db_low'])} + count × {_values(d['db_span'])}/{(1 << d['bits']) - 1}")
    rate = d["beam_rate_hz"]
    print(f"  {d['time_span_s']:.1f} s, {rate:.2f} beams/s, step {d['step_deg']:.4g}°"
          + (f", {d['seconds_per_turn']:.1f} s a turn" if d["seconds_per_turn"] else ""))
    print(f"  head angles {d['head_angle_deg']['min']:.2f}°–{d['head_angle_deg']['max']:.2f}°, "
          f"median amplitude {d['median_db']:.1f} dB, ranges at {d['sound_speed_m_s']:.1f} m/s")
    return 0


def _values(v) -> str:
    """The distinct values of a setting, for a person: ``200`` or ``200/400``."""
    return "/".join(x if isinstance(x, str) else f"{x:g}" for x in v) if isinstance(v, list) else f"{v:g}"


def run_image(args) -> int:
    from ulscal.io.files import refuse_overwriting_inputs
    from ulscal.msis.beams import split_revolutions
    from ulscal.msis.image import cartesian_image, display_levels
    from ulscal.msis.plot import save_polar_cartesian_png

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise _bad_input(f"--out must be a .png file, got {out}")
    if not out.parent.is_dir():
        raise _bad_input(f"the folder of --out ({out.parent}) does not exist: create it first")
    if out.is_dir():
        raise _bad_input(f"--out {out} is a folder; give a .png file name")
    inputs = [("the recording", args.recording), ("the pose file", args.poses)]
    refuse_overwriting_inputs([(f"--out {out}", out), (f"--save-beams {args.save_beams}", args.save_beams)], inputs)
    levels, x_vs = args.levels_db, args.sonar_pose          # parsed and checked by their argparse types
    poses = read_poses(args.poses)
    beams = _open(args)
    rev = split_revolutions(beams)
    if args.all or len(rev) == 0 or (args.scan is None and rev.mode == "sector"):
        scan, label = beams, ("all sweeps" if rev.mode == "sector" else "all beams")
    else:
        kind = "full" if rev.mode == "continuous" else "sweep"
        slices = rev.slices(kind) or rev.slices()
        if args.scan is None:
            args.scan = 0
        if not 0 <= args.scan < len(slices):
            raise _bad_input(f"--scan {args.scan}: the recording has {len(slices)} "
                             f"{'full turns' if kind == 'full' else 'sweeps'} (0..{len(slices) - 1})")
        s = slices[args.scan]
        scan = beams.select(s)
        label = f"{'turn' if kind == 'full' and rev.n_full else 'scan'} {args.scan} (beams {s.start}–{s.stop - 1})"
    if poses is not None and not poses.covers(scan.time_s):
        from ulscal.msis.poses import PoseCoverageError

        raise PoseCoverageError(f"{args.poses}: the poses cover {poses.time_s[0]:.3f}–{poses.time_s[-1]:.3f} s, the "
                                f"scan {scan.time_s[0]:.3f}–{scan.time_s[-1]:.3f} s: give poses over the whole scan "
                                "(on the recording's clock), or none for a static vehicle")
    import math

    window = math.radians(args.window_deg) if args.window_deg is not None else None
    image = cartesian_image(scan, resolution_m=args.resolution_m, fill=args.fill, window_rad=window, poses=poses,
                            x_vehicle_sonar=x_vs)
    if levels is None:
        levels = display_levels(beams)
    if args.save_beams:
        beams.save(args.save_beams)
    save_polar_cartesian_png(out, scan, image, levels_db=levels,
                             title=f"{Path(args.recording).name}: {label}, {len(scan)} beams")
    print(f"wrote {out}: {label}, {len(scan)} beams, image {image.shape[1]}×{image.shape[0]} px of "
          f"{image.resolution_m:.3g} m, levels {levels[0]:.1f}/{levels[1]:.1f} dB", file=sys.stderr)
    return 0
