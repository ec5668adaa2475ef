"""`ulscal report`: measure a scan of the test jig against its model (HTML + JSON + plots)."""

from __future__ import annotations

import sys

REPORT_HELP = """\
Register a scan of the test jig to the jig model (coarse from the scanner's mounting pose, or
FPFH + RANSAC; point-to-plane ICP; fitness, RMSE and uniqueness checks), measure every feature
of the model from the scan's own geometry — the Table-1 150 mm boss-centre lengths near and far,
the VDI/VDE 2634-2 figures PF, PS, SD and F, the plate faces and the sloped plate's inclination
— each with its expanded uncertainty (k = 2) and pass/fail, and the signed deviation of every
point from the model against range and incidence angle.

Writes DIR/report.json, DIR/report.html (self-contained) and the PNG plots, and prints the
feature table. The header takes device serial, calibration checksum, water conditions and
software version from the cloud's <cloud>.meta.json sidecar (or --meta), else says "unknown".

Exit code: 0 every toleranced feature passes; 1 a feature fails; 2 no report could be made
(unreadable cloud or metadata, registration failed or ambiguous, or a report file would
overwrite the scan, its metadata or the jig model)."""


def add_report_parser(sub) -> None:
    import argparse

    from ulscal.cli.validate import SEED, PathArg

    p = sub.add_parser("report", help="test-jig measurement report of a scan (HTML + JSON + plots)",
                       description=REPORT_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scan", metavar="SCAN", type=PathArg("in-file", "cloud file"),
                   help="the scan cloud: .ply, .pcd, .xyz, .e57, .las, .laz or .mcap (body frame, m)")
    p.add_argument("--jig", required=True, metavar="JIG", type=PathArg("name-or-file", "jig model"),
                   help="jig model: a built-in name (e.g. test_jig) or a JSON file in jig_models/")
    p.add_argument("--out", required=True, metavar="DIR", type=PathArg("out-dir"), help="output folder (created)")
    p.add_argument("--meta", metavar="FILE", type=PathArg("in-file", "metadata file", json=True),
                   help="metadata file (default: the cloud's <cloud>.meta.json sidecar)")
    p.add_argument("--coarse", choices=("auto", "mount", "fpfh"), default="auto",
                   help="coarse registration: mounting pose with FPFH fallback (auto), mount only, FPFH only")
    p.add_argument("--seed", type=SEED, default=0, help="seed of the registration's subsamples (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print the report JSON instead of the table")
    p.set_defaults(func=run_report_cmd)


def run_report_cmd(args) -> int:
    import json

    from ulscal.errors import UlscalError
    from ulscal.metrology.report import run_report, summary_table

    def say(msg):
        if not args.json:
            print(f"  {msg} …", file=sys.stderr)

    try:
        _refuse_overwriting_inputs(args)
        doc = run_report(args.scan, args.jig, args.out, args.meta, coarse=args.coarse, seed=args.seed, progress=say)
    except (UlscalError, OSError) as e:
        print(f"ulscal report: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(summary_table(doc))
        print(f"wrote {doc['paths']['html']} and {doc['paths']['json']}; deviation cloud (jig frame, scalar field "
              f"deviation_m, for CloudCompare) {doc['paths']['deviation_cloud']}")
    return 0 if doc["verdict"] == "PASS" else 1


def _refuse_overwriting_inputs(args) -> None:
    """The report files (report.json, report.html, the PNGs) must not overwrite the scan, its
    metadata (--meta or the sidecar) or the --jig model file (`ulscal.io.files.OverwritesInputError`)."""
    from pathlib import Path

    from ulscal.io.cloud_meta import cloud_meta_path
    from ulscal.io.files import refuse_overwriting_inputs
    from ulscal.metrology.report import REPORT_FILES

    inputs = [("the scan", args.scan), ("the metadata --meta" if args.meta else "the scan's metadata sidecar",
                                        args.meta or cloud_meta_path(args.scan))]
    if Path(args.jig).is_file():
        inputs.append(("the jig model --jig", args.jig))
    refuse_overwriting_inputs([(f"--out {args.out}", args.out, REPORT_FILES)], inputs,
                              hint="give --out another folder")
