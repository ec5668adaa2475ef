"""`ulscal msis corners`: corner features of an imaging-sonar recording (seed 000; docs/msis_corners.md).

Segments every revolution (full turn, or sector sweep) of a recording, finds the corners of
70–120° with seed 000's sliding-window detector (--preset paper, literally) or with the
refined detector (--preset adaptive: thresholds that follow the data, despiking, wall fits,
covariances), matches them across revolutions into a small map and writes corners.json, a PNG
overlay and an HTML page into --out.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

OUTPUTS = ("corners.json", "corners.png", "corners.html")


def add_msis_corners_parser(ss) -> None:
    """Register ``corners`` under ``ulscal msis``."""
    from ulscal.cli.msis_cmd import SONAR_POSE, _output_folder_args, _recording_args
    from ulscal.cli.validate import NONNEG_INT, PathArg

    c = ss.add_parser(
        "corners", help="corner features (70–120°) of every revolution, matched across revolutions",
        description=(__doc__ or "").split("\n\n", 1)[1].strip() + " Without --poses the vehicle is taken as static "
        "and the corners are in the sonar frame; with them, every beam is placed at its ping time and the corners "
        "are in the world frame. A revolution with no corner says why (in the JSON and on stderr).")
    _recording_args(c)
    c.add_argument("--poses", default=None, metavar="POSES.csv", type=PathArg("in-file", "pose file"),
                   help="vehicle poses time_s,x_m,y_m,theta_rad on the recording's clock (motion compensation)")
    c.add_argument("--sonar-pose", default="0,0,0", metavar="X,Y,DEG", type=SONAR_POSE,
                   help="mounting of the sonar on the vehicle: x, y in m, yaw in degrees (default: %(default)s)")
    c.add_argument("--preset", default="adaptive", choices=["adaptive", "paper"],
                   help="adaptive: thresholds from the data, despiking, refined detector; paper: seed 000 as "
                        "published (13/22 dB, 2 m gate, highest return, the literal detector) (default: %(default)s)")
    which = c.add_mutually_exclusive_group()
    which.add_argument("--revolution", type=NONNEG_INT, default=None, metavar="K",
                       help="only the K-th full turn (sector scans: sweep), from 0 (default: every full turn)")
    which.add_argument("--all", action="store_true", help="every scan, the partial first/last ones included")
    _output_folder_args(c, "output folder for corners.json, corners.png, corners.html (created if missing)",
                        "replace the corner files of an earlier run in --out")
    c.set_defaults(func=run_corners_cmd)


def _bad_input(msg: str):
    from ulscal.cli.msis_cmd import _bad_input as bad

    return bad(msg)


def run_corners_cmd(args) -> int:
    from ulscal.cli.validate import removing_new_folder_on_failure
    from ulscal.io.files import refuse_overwriting_inputs

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise _bad_input(f"--out {out} is a file; give a folder")
    if not out.parent.is_dir():
        raise _bad_input(f"the folder that should hold --out ({out.parent}) does not exist: create it first")
    if (out / "corners.json").exists() and not args.force:
        raise _bad_input(f"{out / 'corners.json'} exists: use --force to replace the corner files of that run, "
                         "or another --out (nothing was written)")
    refuse_overwriting_inputs([(f"--out {out}", out, OUTPUTS)],
                              [("the recording", args.recording), ("the pose file", args.poses)])
    with removing_new_folder_on_failure(out):            # a failed or interrupted run leaves no folder
        return _corners(args, out)


def _corners(args, out: Path) -> int:
    from ulscal.cli.msis_cmd import _open, read_poses
    from ulscal.cli.validate import naming
    from ulscal.msis.poses import PoseCoverageError
    from ulscal.io.files import atomic_write_text, to_plain
    from ulscal.msis.corners import run_corners
    from ulscal.msis.corners_report import corners_document, corners_html, save_corners_png

    x_vs = args.sonar_pose                       # (x_m, y_m, theta_rad), checked by its argparse type
    poses = read_poses(args.poses)
    beams = _open(args)
    if len(beams) == 0:
        raise _bad_input(f"{args.recording}: the recording has no beams")
    scans = "all" if args.all else ("full" if args.revolution is None else int(args.revolution))
    with naming(f"--poses {args.poses}", PoseCoverageError):
        run = run_corners(beams, args.preset, poses=poses, x_vehicle_sonar=x_vs, scans=scans)
    doc = to_plain(corners_document(run, recording=str(args.recording),
                                    extra={"sonar_pose": {"x_m": x_vs[0], "y_m": x_vs[1], "theta_rad": x_vs[2]},
                                           "poses": str(args.poses) if args.poses else None}), nonfinite="null")
    out.mkdir(exist_ok=True)
    save_corners_png(out / "corners.png", beams, run, poses=poses, x_vehicle_sonar=x_vs,
                     title=f"{Path(args.recording).name}: preset {args.preset}")
    atomic_write_text(out / "corners.html", corners_html(doc, (out / "corners.png").read_bytes(), png_name="corners.png"))
    atomic_write_text(out / "corners.json", json.dumps(doc, indent=1) + "\n")
    if args.json:
        print(json.dumps(doc, indent=1))
    n = len(doc["corners"])
    print(f"wrote {out}/corners.json, corners.png, corners.html: {n} corner{'s' if n != 1 else ''} in "
          f"{doc['revolutions']} revolution{'s' if doc['revolutions'] != 1 else ''} (frame {doc['frame']}"
          f"{', static vehicle' if doc['static'] else ''}), {len(doc['map']['landmarks'])} landmarks", file=sys.stderr)
    for s in doc["scans"]:
        if s["corners"] == 0:
            print(f"  revolution {s['revolution']}: no corners: {s['why']}", file=sys.stderr)
    return 0
