"""`ulscal station history|diff|acquire`: the station's records of what it calibrated, what a change of
calibration means in millimetres (`ulscal.calib.records`, `ulscal.calib.compare`), and the guided
acquisition of its board views (`ulscal.cli.acquire_cmd`)."""

from __future__ import annotations

import json

HISTORY_HELP = """\
Every calibration of one serial number that the station recorded (each `ulscal calibrate
station` that writes a calibration file adds one): time (UTC), verdict, fx, cx, the laser
plane and head axis against the first record, the largest point displacement against the
previous record (mm, at 0.5, 1 and 2 m over the field of view), the re-calibration alert and
the operator's note. --png draws the drift plots (fx, cx, laser plane, head axis, zero offset,
displacement over time). The records file is --db, else $ULSCAL_STATION_DB, else
$XDG_DATA_HOME/ulscal/station_records.sqlite (~/.local/share/ulscal/…); it is only read.
Exit code: 0, or 2 (no such file, not station records, no record of SERIAL)."""

DIFF_HELP = """\
What replacing calibration A by calibration B means for the scanner's points: the same grid of
stripe pixels (the columns where A sees the laser at 0.5, 1 and 2 m along the ray in water, on
25 image rows) triangulated with each calibration and taken to the body frame at 9 head angles
over A's sector; per range the largest and the RMS displacement (mm). A file against itself is
0 mm. Also the change of fx, fy, cx, cy, the laser plane and the head geometry.
Exit code: 0, or 2 (bad input)."""


def add_station_records_parser(sub) -> None:
    """Register ``station`` with ``history``, ``diff`` and ``acquire`` on the top-level subparsers."""
    import argparse

    from ulscal.cli.validate import PathArg, Text

    p = sub.add_parser("station", help="the factory station: guided acquisition of board views; its records: history "
                                       "of a serial, diff of two calibrations",
                       description="The factory station: acquire its board views; its records (`ulscal calibrate "
                                   "station` writes them).")
    cmds = p.add_subparsers(title="what to do", metavar="WHAT", required=True)
    h = cmds.add_parser("history", help="every recorded calibration of a serial number: table and drift plots",
                        description=HISTORY_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    h.add_argument("serial", metavar="SERIAL", type=Text("a serial number"), help="the scanner's serial number")
    h.add_argument("--db", metavar="FILE", type=PathArg("in-file", "station records file"),
                   help="the station records file (default: $ULSCAL_STATION_DB or "
                        "$XDG_DATA_HOME/ulscal/station_records.sqlite)")
    h.add_argument("--png", metavar="FILE", type=PathArg("out-file"), help="write the drift plots into this PNG")
    h.add_argument("--json", action="store_true", help="print the records as JSON on stdout")
    h.set_defaults(func=run_history)
    d = cmds.add_parser("diff", help="two calibration files: how far the scanner's points move, mm at 0.5/1/2 m",
                        description=DIFF_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("a", metavar="A.json", type=PathArg("in-file", "calibration file"),
                   help="calibration A (its stripe pixels are the grid)")
    d.add_argument("b", metavar="B.json", type=PathArg("in-file", "calibration file"), help="calibration B")
    d.add_argument("--json", action="store_true", help="print the figures as JSON on stdout")
    d.set_defaults(func=run_diff)
    from ulscal.cli.acquire_cmd import add_acquire_parser

    add_acquire_parser(cmds)


def _fmt(x, spec: str, empty: str = "—") -> str:
    import math

    return empty if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def run_history(args) -> int:
    from ulscal.calib.records import default_db_path, drift_series, history, plot_history

    db = args.db or default_db_path()
    recs = history(db, args.serial)                     # StationRecordsError: exit 2 (main)
    png = plot_history(recs, args.png) if args.png else None
    if args.json:
        print(json.dumps({"serial_number": args.serial, "db": str(db), "png": str(png) if png else None,
                          "records": [r.to_dict() for r in recs]}, indent=1, allow_nan=False))
        return 0
    s = drift_series(recs)
    print(f"{len(recs)} calibration{'s' if len(recs) != 1 else ''} of {args.serial} in {db}")
    head = (f"{'#':>3} {'id':>5}  {'recorded (UTC)':<20} {'verdict':<7} {'fx px':>9} {'cx px':>8} {'plane °':>7} "
            f"{'plane mm':>8} {'axis °':>7} {'zero °':>7} {'Δprev mm':>8} {'Δfirst mm':>9} {'alert':<5}  note")
    print(head)
    for k, r in enumerate(recs):
        print(f"{k + 1:>3} {r.record_id:>5}  {r.recorded_utc:<20} {r.verdict or '—':<7} {r.figures['fx_px']:>9.3f} "
              f"{r.figures['cx_px']:>8.3f} {_fmt(s['plane_angle_deg'][k], '7.4f'):>7} "
              f"{_fmt(s['plane_offset_mm'][k], '8.3f'):>8} {_fmt(s['axis_angle_deg'][k], '7.4f'):>7} "
              f"{_fmt(s['zero_offset_deg'][k], '7.4f'):>7} {_fmt(r.alert.max_mm, '8.3f'):>8} "
              f"{_fmt(r.alert.drift_mm, '9.3f'):>9} {'ALERT' if r.alert.fired else '':<5}  {r.note or ''}")
    n_alerts = sum(r.alert.fired for r in recs)
    thr = next((r.alert.threshold_mm for r in reversed(recs) if r.alert.threshold_mm is not None), None)
    print(f"{n_alerts} re-calibration alert{'s' if n_alerts != 1 else ''}"
          + (f" (threshold {thr:g} mm against the previous record)" if thr is not None else "")
          + (f"; drift plots: {png}" if png else ""))
    return 0


def run_diff(args) -> int:
    from ulscal.calib.calfile import read_calibration
    from ulscal.calib.compare import diff_calibrations
    from ulscal.calib.records import calibration_figures, figure_changes

    a, b = read_calibration(args.a), read_calibration(args.b)     # a bad file: exit 2 (main)
    d = diff_calibrations(a, b)
    changes = figure_changes(calibration_figures(a), calibration_figures(b))
    if args.json:
        print(json.dumps({"a": str(args.a), "b": str(args.b), **d.to_dict(), "changes": changes}, indent=1))
        return 0
    same = " (same serial)" if d.serial_a == d.serial_b else f" — different serials: {d.serial_a} / {d.serial_b}"
    print(f"A {args.a} ({d.serial_a}, {(d.checksum_a or '')[:12]}…)\nB {args.b} ({d.serial_b}, "
          f"{(d.checksum_b or '')[:12]}…){same}")
    print("change B − A: " + ", ".join(f"{k} {v:+.4g}" for k, v in changes.items() if v is not None))
    print(f"point displacement over the field of view ({d.n_rows} image rows × {d.n_head_angles} head angles "
          f"{d.head_sector_deg[0]:.1f}..{d.head_sector_deg[1]:.1f}°, water {d.temperature_c:g} °C "
          f"{d.salinity_psu:g} PSU):")
    print(f"  {'range m':>7} {'points':>6} {'lost':>5} {'max mm':>9} {'RMS mm':>9}")
    for r in d.ranges:
        print(f"  {r.range_m:>7.2f} {r.n_points:>6} {r.n_lost:>5} {r.max_mm:>9.4f} {r.rms_mm:>9.4f}")
    print(f"largest: {d.max_mm:.4f} mm")
    return 0
