"""`ulscal calibrate …`: calibrate a scanner and write its calibration file.

``ulscal calibrate intrinsics --images DIR --target chessboard:9x6:25mm --out cal.json``
detects the target in every image of DIR, calibrates the camera (k1, k2, p1, p2, k3 by
default), rejects outlier views by a stated rule, computes a held-out RMS on a train/hold-out
split, and writes a checksummed calibration file (ulscal.calibration/1). Images without corners
are reported by name with the reason and left out; with ``--strict`` any such image is an error.

Target grammar (``--target``)::

    chessboard:COLSxROWS:SQUARE_mm               inner corners, e.g. chessboard:9x6:25mm
    charuco:SXxSY:SQUARE_mm:MARKER_mm[:DICT]     squares, e.g. charuco:8x6:30:22:DICT_5X5_100

(the ``mm`` suffix is optional; the numbers are millimetres).

Verdict: every calibration is judged PASS, WARN or FAIL, with its reasons, by views used,
reprojection RMS, held-out / train RMS, image coverage, board tilt spread, undetermined
distortion terms and the projection uncertainty at a working distance (docs/calibration.md;
``--thresholds FILE``: a JSON object of finite numbers overriding the default limits, keys
views_min_warn, views_min_fail, rms_px_warn, rms_px_fail, holdout_ratio_warn,
holdout_ratio_fail, coverage_min_warn, coverage_min_fail, tilt_spread_deg_min_warn,
tilt_spread_deg_min_fail, distortion_sigma_corner_px_warn, distortion_sigma_corner_px_fail,
projection_sigma_px_warn, projection_sigma_px_fail, working_distance_m). The verdict and its
reasons are printed, in ``--json`` (``"verdict"``, ``"reasons"``; ``"ok"`` is false for FAIL),
in the calibration file's provenance and in the report.

Exit codes: 0 PASS or WARN; 1 FAIL (the calibration file and the report are still written, the
verdict in them); 2 bad input (the typed error on stderr says what to do) — then no
calibration file is written (an existing one is left untouched). An output (--out, --report
files, the YAML exports) that would overwrite an input image or the --thresholds file is
refused (exit 2).
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_calibrate_parser", "run_intrinsics", "parse_holdout"]

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_BAD_INPUT = 2


def add_calibrate_parser(subparsers):
    """Register ``calibrate`` (with its ``intrinsics`` stage) on an argparse subparsers object.

    Returns the ``calibrate`` command's own subparsers object, so that further stages
    (``station`` …) can be added to it.
    """
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the scanner (camera intrinsics, …) and write its calibration file",
        description=(__doc__ or "").split("\n\n")[0],
    )
    stages = p.add_subparsers(title="what to calibrate", metavar="STAGE", required=True)
    i = stages.add_parser(
        "intrinsics",
        help="camera intrinsics from a folder of target images",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from ulscal.cli.validate import NONNEG, POSITIVE, PathArg, Spec, Text

    i.add_argument("--images", required=True, metavar="DIR", type=PathArg("in-dir", "folder of images"),
                   help="folder of target images (PNG, JPEG, …)")
    i.add_argument("--target", required=True, metavar="SPEC", type=Spec("a target spec, e.g. chessboard:9x6:25mm"),
                   help="target: chessboard:COLSxROWS:SQUARE_mm or charuco:SXxSY:SQUARE_mm:MARKER_mm[:DICT]")
    i.add_argument("--out", required=True, metavar="FILE", type=PathArg("out-file"),
                   help="calibration file to write (JSON)")
    i.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    i.add_argument("--report", metavar="DIR", type=PathArg("out-dir"),
                   help="also write report.html / report.json with plots into DIR")
    i.add_argument("--serial", metavar="SN", type=Text("a serial number"),
                   help="serial number of the device the calibration belongs to (default: the --device profile's)")
    i.add_argument("--device", metavar="NAME", type=PathArg("name-or-file", "device profile"),
                   help="device profile (name or JSON path) whose port, laser, head and stepper geometry go into "
                        "the file")
    i.add_argument("--holdout", default="0.2", metavar="N|FRACTION",
                   type=Spec("a count of views or a fraction in [0, 1)", parse_holdout, keep_text=True),
                   help="views held out for the held-out RMS: a count (the last N images by name) or a fraction; "
                        "0 = none (default: %(default)s)")
    i.add_argument("--model", default="k1k2p1p2k3", choices=["k1k2", "k1k2p1p2", "k1k2p1p2k3", "rational"],
                   help="distortion model (default: %(default)s)")
    i.add_argument("--outlier-factor", type=POSITIVE, default=3.0,
                   help="views with RMS > max(FACTOR × median view RMS, --outlier-floor-px) are dropped "
                        "(default: %(default)s)")
    i.add_argument("--outlier-floor-px", type=NONNEG, default=0.1,
                   help="lower bound of the outlier threshold, px (default: %(default)s)")
    i.add_argument("--no-outlier-rejection", action="store_true", help="keep every view")
    i.add_argument("--strict", action="store_true", help="fail if any image gives no corners")
    i.add_argument("--opencv-yaml", metavar="FILE", type=PathArg("out-file"),
                   help="also export OpenCV FileStorage YAML")
    i.add_argument("--ros-yaml", metavar="FILE", type=PathArg("out-file"), help="also export ROS camera_info YAML")
    i.add_argument("--thresholds", metavar="JSON", type=PathArg("in-file", "thresholds file", json=True),
                   help="file of verdict limits overriding the defaults (a JSON object of numbers; keys in the "
                        "description above and docs/calibration.md)")
    i.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    i.set_defaults(func=run_intrinsics)
    return stages


# ----------------------------------------------------------------------------- parsing
def parse_holdout(text: str):
    """``"5"`` → 5 views, ``"0.2"`` → 20 %, ``"0"`` → None."""
    from ulscal.calib.errors import CalibrationError

    t = str(text).strip()
    try:
        if t.isdigit():
            k = int(t)
            return k if k > 0 else None
        f = float(t)
    except ValueError:
        f = None
    if f is None or not 0.0 <= f < 1.0:
        raise CalibrationError(f"bad --holdout {text!r}: give a count of views (e.g. 5) or a fraction in [0, 1) "
                               "(e.g. 0.2)")
    return f if f > 0 else None


def _command_line(args) -> list[str]:
    cl = ["ulscal", "calibrate", "intrinsics", "--images", str(args.images), "--target", str(args.target),
          "--out", str(args.out), "--holdout", str(args.holdout), "--model", args.model]
    for opt, val in (("--serial", args.serial), ("--device", args.device), ("--report", args.report),
                     ("--opencv-yaml", args.opencv_yaml), ("--ros-yaml", args.ros_yaml),
                     ("--thresholds", getattr(args, "thresholds", None))):
        if val is not None:
            cl += [opt, str(val)]
    if args.no_outlier_rejection:
        cl.append("--no-outlier-rejection")
    else:
        cl += ["--outlier-factor", repr(args.outlier_factor), "--outlier-floor-px", repr(args.outlier_floor_px)]
    if args.strict:
        cl.append("--strict")
    if args.json:
        cl.append("--json")
    return cl


def _refuse_overwriting_inputs(args) -> None:
    """No output (--out, --opencv-yaml, --ros-yaml, the --report files) may be one of the input
    images or the --device file (`ulscal.io.files.OverwritesInputError`, checked before
    anything is read or written)."""
    from pathlib import Path

    from ulscal.calib.detect import list_images
    from ulscal.calib.errors import DetectionError
    from ulscal.calib.report import INTRINSICS_REPORT_FILES
    from ulscal.io.files import refuse_overwriting_inputs

    try:
        images, _ = list_images(args.images)
    except DetectionError:
        return                                   # not a folder: detect_folder says so, as before
    inputs = [(f"an input image of --images {args.images}", p) for p in images]
    if args.device and Path(args.device).is_file():
        inputs.append(("the device profile --device", args.device))
    if getattr(args, "thresholds", None) and Path(args.thresholds).is_file():
        inputs.append(("the --thresholds file", args.thresholds))
    outputs = [(f"{opt} {path}", path) for opt, path in (("--out", args.out), ("--opencv-yaml", args.opencv_yaml),
                                                          ("--ros-yaml", args.ros_yaml)) if path is not None]
    if args.report:
        outputs.append((f"--report {args.report}", args.report, INTRINSICS_REPORT_FILES))
    refuse_overwriting_inputs(outputs, inputs, hint="write the outputs outside the image folder, or under names "
                                                    "that are not inputs")


# ----------------------------------------------------------------------------- handler
def intrinsics_thresholds(path):
    """The verdict limits: the defaults, or those of the ``--thresholds`` file (a JSON object of
    finite numbers, keys of `IntrinsicsThresholds`; anything else is refused naming the file and
    the key, `BadArgumentError`)."""
    from ulscal.calib.errors import CalibrationError
    from ulscal.calib.verdict import IntrinsicsThresholds
    from ulscal.cli.validate import BadArgumentError, read_json_object

    if not path:
        return IntrinsicsThresholds()
    doc = read_json_object(path, "--thresholds", "thresholds file")
    try:
        return IntrinsicsThresholds.from_dict(doc)
    except CalibrationError as e:
        raise BadArgumentError(f"--thresholds {path}: {e}") from None


def run_intrinsics(args) -> int:
    """Handler of ``ulscal calibrate intrinsics``: returns the exit code (0 PASS / WARN, 1 FAIL, 2 bad input)."""
    import json

    from ulscal.errors import UlscalError

    rejected: dict = {}
    try:
        return _run_intrinsics(args, rejected)
    except (UlscalError, OSError) as e:
        msg = str(e) if isinstance(e, UlscalError) else f"cannot read or write a file: {e}"
        print(f"ulscal calibrate intrinsics: error: {msg}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"ok": False, "error": msg, "error_type": type(e).__name__, "rejected": rejected},
                             indent=2))
        return EXIT_BAD_INPUT


def _run_intrinsics(args, rejected: dict) -> int:
    import json
    from collections import Counter
    from pathlib import Path

    from ulscal.calib.calfile import (calibration_from_intrinsics, export_opencv_yaml, export_ros_camera_info,
                                      write_calibration)
    from ulscal.calib.detect import detect_folder, duplicate_views
    from ulscal.calib.errors import CalibrationError
    from ulscal.calib.intrinsics import MIN_VIEWS, OutlierRule, calibrate_intrinsics
    from ulscal.jigs.targets import parse_target

    target = parse_target(args.target, what="--target")
    holdout = parse_holdout(args.holdout)
    thresholds = intrinsics_thresholds(getattr(args, "thresholds", None))
    out = Path(args.out)
    for label, path in (("--out", out), ("--opencv-yaml", args.opencv_yaml), ("--ros-yaml", args.ros_yaml)):
        if path is not None and not Path(path).parent.resolve().is_dir():
            raise CalibrationError(f"{label} {path}: the folder {Path(path).parent} does not exist; create it first")
    _refuse_overwriting_inputs(args)
    device = None
    if args.device:
        from ulscal.scanner.device import load_device

        device = load_device(args.device)
    serial = args.serial or (device.serial_number if device is not None else None)
    if args.outlier_factor <= 0 or args.outlier_floor_px < 0:
        raise CalibrationError("--outlier-factor must be > 0 and --outlier-floor-px ≥ 0")
    rule = None if args.no_outlier_rejection else OutlierRule(args.outlier_factor, args.outlier_floor_px)

    fd = detect_folder(args.images, target, progress=not args.no_progress)
    notes = [str(err) for err in fd.failures.values()]     # printed once the calibration can go ahead: a
    rejected.update(fd.rejected)                            # refusal is one line that names them all
    if fd.n_images == 0:
        raise CalibrationError(f"no images in {args.images} (looked for *.png, *.jpg, … ; other files: "
                               f"{', '.join(fd.skipped) or 'none'}): give the folder of target images")
    if args.strict and fd.failures:
        names = ", ".join(fd.failures)
        raise CalibrationError(f"--strict: {len(fd.failures)} of {fd.n_images} images gave no corners ({names}); "
                               "remove or retake them")
    dets = list(fd.detections)
    if dets:
        size, _ = Counter(d.image_size for d in dets).most_common(1)[0]
        for d in [d for d in dets if d.image_size != size]:
            rejected[d.file] = (f"wrong_image_size: {d.image_size[0]}×{d.image_size[1]} px, the other images are "
                                f"{size[0]}×{size[1]} px: all images must come from one camera mode")
            notes.append(f"{d.file}: {rejected[d.file]}")
        dets = [d for d in dets if d.image_size == size]
        dup = duplicate_views(dets)
        for f, first in dup.items():
            rejected[f] = (f"duplicate_view: the same board pose as {first} (its corners within 0.5 px): a copy or "
                           "a retake without moving adds no geometry and would be counted twice")
            notes.append(f"{f}: {rejected[f]}")
        dets = [d for d in dets if d.file not in dup]
    if len(dets) < MIN_VIEWS:
        why = "; ".join(f"{k}: {v}" for k, v in rejected.items())
        good = f" ({', '.join(d.file for d in dets)})" if dets else ""
        raise CalibrationError(f"only {len(dets)} of {fd.n_images} images in {args.images}{good} gave usable corners; at "
                               f"least {MIN_VIEWS} views are needed{' (' + why + ')' if why else ''}: fix or "
                               "retake the images")
    for note in notes:
        print(f"ulscal calibrate intrinsics: {note}", file=sys.stderr)
    res = calibrate_intrinsics([d.object_points for d in dets], [d.corners_px for d in dets], dets[0].image_size,
                               names=[d.file for d in dets], corner_ids=[d.ids for d in dets], model=args.model,
                               outlier_rule=rule, holdout=holdout)
    rejected.update(res.rejected)
    from ulscal.calib.verdict import exit_code_of, intrinsics_verdict

    verdict = intrinsics_verdict(res, thresholds)
    if serial is None:
        serial = "unspecified"
        print("ulscal calibrate intrinsics: warning: no --serial or --device given: the file's serial number is "
              "'unspecified' and loading it with an expected serial number will refuse it", file=sys.stderr)
    cal = calibration_from_intrinsics(res, serial_number=serial, device=device, target=target.to_dict(),
                                      images_rejected={k: v for k, v in rejected.items() if k not in res.rejected},
                                      command_line=_command_line(args), verdict=verdict)
    report_path = None
    if args.report:
        from ulscal.calib.diagnostics_report import image_sources
        from ulscal.calib.report import write_intrinsics_report

        det_rej = {k: v for k, v in rejected.items() if k not in res.rejected}
        report_path, _ = write_intrinsics_report(
            args.report, res, detection_rejected=det_rej, verdict=verdict, images=image_sources(dets),
            meta={"serial_number": serial, "images": str(args.images), "target": args.target,
                  "calibration_file": str(out), "verdict": verdict.verdict})
    # The calibration file last: if it exists, everything before it succeeded.
    written = write_calibration(out, cal)
    if args.opencv_yaml:
        export_opencv_yaml(args.opencv_yaml, written)
    if args.ros_yaml:
        export_ros_camera_info(args.ros_yaml, written)
    s = res.summary()
    summary = {
        "ok": verdict.verdict != "FAIL", "verdict": verdict.verdict, "reasons": list(verdict.reasons),
        "verdict_checks": verdict.checks, "projection_uncertainty": verdict.projection.summary(),
        "rms_px": res.rms_px, "fx_px": res.camera.fx_px, "fy_px": res.camera.fy_px,
        "cx_px": res.camera.cx_px, "cy_px": res.camera.cy_px, "dist": s["dist"], "sigma": s["sigma"],
        "holdout_rms_px": s["holdout_rms_px"], "train_rms_px": s["train_rms_px"],
        "holdout_views": list(res.holdout.held_out) if res.holdout else [],
        "n_images": fd.n_images, "n_views_used": res.n_views_used, "rejected": dict(rejected),
        "coverage": res.coverage, "worst_residual_px": res.worst[0]["residual_px"] if res.worst else None,
        "model": res.model, "serial_number": serial, "out": str(out), "checksum": written.checksum,
        "report": str(report_path) if report_path else None, "notes": res.notes,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        c = res.camera
        sg = s["sigma"]
        print(f"calibrated {res.n_views_used} of {fd.n_images} images ({len(rejected)} rejected): "
              f"RMS {res.rms_px:.4f} px"
              + (f", held-out RMS {res.holdout.holdout_rms_px:.4f} px ({len(res.holdout.held_out)} views)"
                 if res.holdout else ""))
        print(f"  fx {c.fx_px:.3f} ± {sg['fx_px']:.3f}  fy {c.fy_px:.3f} ± {sg['fy_px']:.3f}  "
              f"cx {c.cx_px:.3f} ± {sg['cx_px']:.3f}  cy {c.cy_px:.3f} ± {sg['cy_px']:.3f} px")
        print("  dist " + "  ".join(f"{n} {v:.6g} ± {sg[n]:.2g}" for n, v in s["dist"].items()))
        print(f"  coverage {100 * res.coverage:.0f} % of the image; written {out}"
              + (f"; report {report_path}" if report_path else ""))
        for k, v in rejected.items():
            print(f"  rejected {k}: {v}")
        print(f"verdict: {verdict.verdict}" + ("" if verdict.reasons else " (every criterion passes)"))
        for reason in verdict.reasons:
            print(f"  {reason}")
    return EXIT_OK if exit_code_of(verdict.verdict) == 0 else EXIT_FAIL
