"""`ulscal calibrate station`: the factory station, on real station images or on the virtual scanner."""

from __future__ import annotations

import json
import sys
import time

STATION_HELP = """\
Run the factory calibration station on a station folder:

  DIR/station.json     {"schema": "ulscal.station/1", "board_target": "chessboard:9x6:30mm",
                        "head_scan": {"fixture": NAME, "frames": [{"file", "step", "direction"}]}}
  DIR/boards/*.png     views of a planar board (intrinsics)
  DIR/rig/laser_off.png, DIR/rig/laser_on.png    the back plate in the rig (T_head_cam, laser plane)
  DIR/rig/stop_NN_laser_{off,on}.png   optional: more pairs with the rig slid along the line its two
                       plates share (station.json "rig_stops": [{"slide_m", "laser_off", "laser_on"}]);
                       every stop puts the line on fresh plate surface and all go into one plane fit
  DIR/head/*.png       the assembled scanner in its head fixture (axis, zero offset, backlash)

With --sim the folder is first rendered on the virtual scanner of --device. Writes the
calibration file (only when every step ran), prints the verdict, writes the report with --report.
Every run that writes a calibration file adds a record to the station's records (--db FILE, else
$ULSCAL_STATION_DB, else $XDG_DATA_HOME/ulscal/station_records.sqlite, i.e.
~/.local/share/ulscal/station_records.sqlite; `ulscal station history SERIAL` lists them) with the
--note, and compares it with the serial's previous record: a re-calibration alert is printed when
the scanner's points move by more than --alert-mm (largest displacement at 0.5, 1 and 2 m; the
alert does not change the exit code).
An --out or --report that would overwrite an input (station.json, the images under boards/, rig/,
head/, or the --device, --rig or --thresholds file) is refused before anything is done.
The intrinsics step is judged by the verdict of `ulscal calibrate intrinsics` (docs/calibration.md),
with the station's rms_px_max and coverage_min as its FAIL limits: FAIL fails the station, WARN is
reported. The report and station.json give the 3-D point error at 0.5, 1 and 2 m where the stripe falls.
Exit code: 0 pass, 1 fail (a check out of its limit), 2 bad input."""


def add_station_parser(stages) -> None:
    import argparse

    from ulscal.calib.records import DEFAULT_ALERT_MM
    from ulscal.cli.validate import SEED, Number, PathArg, Text

    s = stages.add_parser("station", help="the whole factory station: intrinsics, T_head_cam, laser plane, head axis",
                          description=STATION_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("--images", metavar="DIR", type=PathArg("dir", "station folder"),
                   help="station folder (with --sim: where to render it; default OUT's folder/station_images)")
    s.add_argument("--rig", metavar="NAME|PATH", type=PathArg("name-or-file", "rig model"),
                   help="calibration rig model (default: the station.json's, or calibration_rig_DEVICE)")
    s.add_argument("--device", default="uls100", metavar="NAME|PATH", type=PathArg("name-or-file", "device profile"),
                   help="device profile: serial number, port/window geometry and stepper constants (default: %(default)s)")
    s.add_argument("--serial", metavar="SN", type=Text("a serial number"),
                   help="serial number (default: the station's or the device profile's)")
    s.add_argument("--out", required=True, metavar="FILE", type=PathArg("out-file"),
                   help="calibration file to write (JSON)")
    s.add_argument("--report", metavar="DIR", type=PathArg("out-dir"),
                   help="write report.html / report.json with plots into DIR")
    s.add_argument("--sim", action="store_true", help="render the station images on the virtual scanner first "
                   "(on every core; ULSCAL_WORKERS=N sets the number of processes, 1 none)")
    s.add_argument("--seed", type=SEED, default=0, help="seed of the simulated station (default: %(default)s)")
    s.add_argument("--rig-stops", type=Number(int, 1, 1000), default=None, metavar="N",
                   help="with --sim: rig stops for the laser plane, home + N-1 slide positions over ±25 mm, "
                        "1..1000 (default: 21; the plane's σ falls as 1/√N)")
    s.add_argument("--thresholds", metavar="JSON", type=PathArg("in-file", "thresholds file", json=True),
                   help="file of pass/fail limits overriding the defaults "
                   "(keys: rms_px_max, holdout_rms_px_max, coverage_min, focal_sigma_rel_max, rig_pose_rms_px_max, "
                   "plane_rms_m_max, plane_normal_sigma_deg_max, plane_offset_sigma_m_max, head_rms_m_max, backlash_arcmin_max)")
    s.add_argument("--db", metavar="FILE", type=PathArg("out-file"),
                   help="station records file to add the calibration to (created if missing; default: "
                        "$ULSCAL_STATION_DB or $XDG_DATA_HOME/ulscal/station_records.sqlite)")
    s.add_argument("--note", metavar="TEXT", type=Text("an operator note"),
                   help="operator note kept with the record (e.g. 'after port replacement')")
    s.add_argument("--alert-mm", type=Number(float, 0.0), default=DEFAULT_ALERT_MM, metavar="MM",
                   help="re-calibration alert when the points move by more than MM against the serial's previous "
                        "record, ≥ 0 mm (default: %(default)s)")
    s.add_argument("--json", action="store_true", help="print the verdict and figures as JSON on stdout")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=run_station_cmd)


def run_station_cmd(args) -> int:
    from pathlib import Path

    from ulscal.calib.calfile import read_calibration
    from ulscal.calib.records import add_record, check_records_db, default_db_path
    from ulscal.calib.station import rig_slides_m, run_station
    from ulscal.cli.validate import BadArgumentError, read_json_object, removing_new_folder_on_failure
    from ulscal.errors import UlscalError
    from ulscal.jigs.models import load_jig
    from ulscal.scanner.device import load_device
    from ulscal.sim.station import simulate_station

    t0 = time.perf_counter()
    out = Path(args.out)
    images = Path(args.images) if args.images else out.parent / "station_images"
    db = Path(args.db) if args.db else default_db_path()
    try:
        _refuse_overwriting_inputs(args, out, images, db)
        thresholds = _thresholds(args.thresholds)
        check_records_db(db)                             # a file that is not station records: refused now
        if args.rig_stops is not None and not args.sim:
            raise BadArgumentError("--rig-stops sets the stops of the simulated station: give it with --sim")
        if not args.sim:
            if not images.is_dir():
                raise BadArgumentError(f"--images {images}: no such station folder (or give --sim to render one)")
            if (images / "station.json").is_file():
                read_json_object(images / "station.json", "--images", "station file")
        dev = load_device(args.device)                   # bad models refused before anything is rendered
        if args.rig or args.sim:
            load_jig(args.rig or f"calibration_rig_{dev.name}")
        if args.sim:
            print(f"rendering the station on the virtual scanner ({args.device}) into {images}", file=sys.stderr)
            with removing_new_folder_on_failure(images):
                simulate_station(args.device, images, rig_name=args.rig, seed=args.seed, progress=not args.no_progress,
                                 workers=None, **({} if args.rig_stops is None else
                                                  {"rig_slides": rig_slides_m(args.rig_stops)}))
        res = run_station(images, out, device=args.device, rig=args.rig, report_dir=args.report,
                          thresholds=thresholds, serial=args.serial, progress=not args.no_progress,
                          command_line=["ulscal", *sys.argv[1:]])
    except (UlscalError, OSError) as e:
        print(f"ulscal calibrate station: error: {e}", file=sys.stderr)
        return 2
    try:
        rec = add_record(db, read_calibration(out), note=args.note, calibration_path=out, alert_mm=args.alert_mm)
    except (UlscalError, OSError) as e:
        print(f"ulscal calibrate station: error: the calibration {out} was written but not recorded: "
              f"{' '.join(str(e).split())}", file=sys.stderr)
        return 2
    elapsed = time.perf_counter() - t0
    verdict = "PASS" if res.passed else "FAIL"
    if args.json:
        print(json.dumps({"verdict": verdict, "checks": res.checks, "seconds": elapsed, "calibration": str(out),
                          "report": str(res.report_dir) if res.report_dir else None,
                          "laser_plane": res.figures.get("laser_plane"), "head": res.figures.get("head"),
                          "record": {"db": str(db), **rec.to_dict()}},
                         indent=1, default=str))
    else:
        w = max(len(c["check"]) for c in res.checks)
        for c in res.checks:
            if "verdict" in c:
                print(f"  {c['check']:<{w}}  {c['verdict']:<13} PASS or WARN  {'pass' if c['pass'] else 'FAIL'}")
                for reason in c["reasons"]:
                    print(f"    {reason}")
                continue
            op = "≤" if c["kind"] == "max" else "≥"
            print(f"  {c['check']:<{w}}  {c['value']:.4g} {c['unit']:<6} {op} {c['limit']:.4g}  {'pass' if c['pass'] else 'FAIL'}")
        print(_record_line(rec, db))
        print(f"verdict: {verdict} — calibration {out}" + (f", report {res.report_dir}/report.html" if res.report_dir else "")
              + f" ({elapsed:.0f} s)")
    return 0 if res.passed else 1


def _record_line(rec, db) -> str:
    """What `calibrate station` says of its record: where, and the comparison with the previous one."""
    a = rec.alert
    where = f"record {rec.record_id} of {rec.serial_number} in {db}"
    if a.previous_id is None:
        return f"recorded: {where} (the serial's first record: nothing to compare)"
    if a.max_mm is None:
        return f"recorded: {where} (not compared with record {a.previous_id})"
    ranges = ", ".join(f"{r['max_mm']:.2f} mm at {r['range_m']:g} m" for r in a.ranges)
    lost = sum(int(r["n_lost"]) for r in a.ranges)
    if a.fired and lost:
        return (f"RE-CALIBRATION ALERT: {lost} points that the previous calibration of {rec.serial_number} (record "
                f"{a.previous_id}) triangulates cannot be triangulated with this one ({ranges} for the rest): "
                f"check the scanner and this calibration before it is used; {where}")
    if a.fired:
        return (f"RE-CALIBRATION ALERT: the points move by up to {a.max_mm:.2f} mm against the previous calibration "
                f"of {rec.serial_number} (record {a.previous_id}; {ranges}), more than --alert-mm {a.threshold_mm:g}: "
                f"check the scanner (port, mounting, a knock) before it is used; {where}")
    return (f"recorded: {where}; the points move by up to {a.max_mm:.2f} mm against record {a.previous_id} "
            f"({ranges}; alert above {a.threshold_mm:g} mm)")


def _thresholds(path):
    """The pass/fail limits: the defaults, or those of the --thresholds file (a JSON object of
    finite numbers; anything else is refused naming the file and the key)."""
    import math

    from ulscal.calib.station import Thresholds
    from ulscal.cli.validate import BadArgumentError, read_json_object

    if not path:
        return Thresholds()
    doc = read_json_object(path, "--thresholds", "thresholds file")
    for key, value in doc.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise BadArgumentError(f"--thresholds {path}: {key} must be a finite number; got {value!r}")
    return Thresholds.from_dict(doc)


def _refuse_overwriting_inputs(args, out, images, db) -> None:
    """Neither --out nor the --report files (nor the records file ``db``, which must not be --out
    either) may be a file that the station reads (its
    station.json — with --sim, the one about to be rendered —, the files under boards/, rig/
    and head/) or one of the
    --device / --rig / --thresholds files (`ulscal.io.files.OverwritesInputError`, checked
    before anything is rendered, read or written)."""
    from pathlib import Path

    from ulscal.calib.station import station_report_files
    from ulscal.io.files import refuse_overwriting_inputs

    inputs = [("the station file of --images", images / "station.json")]
    for sub in ("boards", "rig", "head"):            # what run_station reads (and --sim renders)
        if (images / sub).is_dir():
            inputs += [(f"an image of the station folder --images ({sub}/)", f)
                       for f in sorted((images / sub).rglob("*")) if f.is_file()]
    for opt, value in (("--device", args.device), ("--rig", args.rig), ("--thresholds", args.thresholds)):
        if value and Path(value).is_file():
            inputs.append((f"the {opt} file", value))
    outputs = [(f"--out {out}", out)]
    if args.report:
        outputs.append((f"--report {args.report}", args.report, station_report_files()))
    refuse_overwriting_inputs(outputs, inputs, hint="write the calibration and the report outside the station "
                                                    "folder, or under names that are not inputs")
    refuse_overwriting_inputs([(f"--db {db}", db)], [*inputs, (f"--out {out}", out)],
                              hint="keep the station records in a file of their own")
