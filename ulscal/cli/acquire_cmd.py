"""`ulscal station acquire`: guided acquisition of the station's board views through the
scanner's camera (`ulscal.calib.acquire`), into the station folder `ulscal calibrate station` reads."""

from __future__ import annotations

import json
import sys

ACQUIRE_HELP = """\
Grab board views through the scanner's own camera (the wire protocol's frame grab, laser off),
detect the board live, refuse near-duplicates (corners within --near-duplicate-px RMS of a kept
view), show the coverage as ROS's camera calibrator does (x, y, size and skew bars in [0, 1],
coverage of the image grid) and tell the operator where the next view should go (the view that
most lowers the largest projection σ). Enough when the intrinsics verdict of the kept views is
PASS and their largest projection σ over the image at --working-distance-m is at most
--stop-sigma-ratio × the corner noise (docs/calibration.md, "Acquisition").

--port sim: the virtual scanner's camera with a simulated operator moving the board (seeded by
--seed; --random: the operator ignores the guidance), and the rig stops and the head scan
rendered as `ulscal calibrate station --sim` renders them (--rig-stops). A real PORT gives the
board views only: boards/, station.json; the rig and head images are still to be added.

Writes DIR/boards/board_NN.png, DIR/station.json (with "acquisition"), DIR/acquisition.json
(every grab and why it was kept or refused) and DIR/acquisition_coverage.png (coverage map and
bars). Exit code: 0 enough collected, 1 stopped before (--max-views / --max-grabs; the folder is
written), 2 bad input or no answer from the port (nothing written)."""


def add_acquire_parser(cmds) -> None:
    """Register ``station acquire`` on the ``station`` group's subparsers."""
    import argparse

    from ulscal.calib.acquire import AcquisitionConfig
    from ulscal.cli.scan_cmd import add_link_options
    from ulscal.cli.validate import POSITIVE, SEED, Number, PathArg, Spec

    d = AcquisitionConfig()
    a = cmds.add_parser("acquire", help="guided acquisition of the board views through the scanner's camera, into a "
                                        "station folder", description=ACQUIRE_HELP,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_link_options(a)
    a.add_argument("--out", required=True, metavar="DIR", type=PathArg("out-dir"),
                   help="station folder to write (must not hold a station yet)")
    a.add_argument("--device", default="uls100", metavar="NAME|PATH", type=PathArg("name-or-file", "device profile"),
                   help="device profile (with --port sim: the true device; default: %(default)s)")
    a.add_argument("--target", default="chessboard:9x6:30mm", metavar="SPEC",
                   type=Spec("a target spec, e.g. chessboard:9x6:30mm"),
                   help="the board: chessboard:COLSxROWS:SQUARE_mm or charuco:… (default: %(default)s)")
    a.add_argument("--seed", type=SEED, default=0, help="--port sim: seed of the operator and the images "
                                                        "(default: %(default)s)")
    a.add_argument("--random", action="store_true", help="--port sim: the operator ignores the guidance (random poses)")
    a.add_argument("--rig-stops", type=Number(int, 1, 1000), default=None, metavar="N",
                   help="--port sim: rig stops to render, 1..1000 (default: 21)")
    a.add_argument("--near-duplicate-px", type=POSITIVE, default=d.near_duplicate_px, metavar="PX",
                   help="refuse a view whose corners are within PX RMS of a kept view's (default: %(default)s)")
    a.add_argument("--stop-sigma-ratio", type=POSITIVE, default=d.stop_sigma_ratio, metavar="R",
                   help="enough when the largest projection σ is at most R × the corner noise (default: %(default)s)")
    a.add_argument("--stop-sigma-px", type=POSITIVE, default=None, metavar="PX",
                   help="… and at most PX (default: no absolute limit)")
    a.add_argument("--working-distance-m", type=POSITIVE, default=d.working_distance_m, metavar="M",
                   help="distance of the projection σ, m (default: %(default)s)")
    a.add_argument("--max-views", type=Number(int, 3, 1000), default=d.max_views, metavar="N",
                   help="stop after N kept views, 3..1000 (default: %(default)s)")
    a.add_argument("--max-grabs", type=Number(int, 3, 100000), default=d.max_grabs, metavar="N",
                   help="stop after N grabs, 3..100000 (default: %(default)s)")
    a.add_argument("--grab-interval-s", type=Number(float, 0.0, 60.0), default=1.0, metavar="S",
                   help="a real port: pause before each grab for the operator to move the board, s "
                        "(default: %(default)s)")
    a.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    a.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    a.set_defaults(func=run_acquire)


def run_acquire(args) -> int:
    from pathlib import Path

    from ulscal.calib.acquire import AcquisitionConfig, acquire_boards, record_acquisition
    from ulscal.cli.validate import BadArgumentError, check_port, removing_new_folder_on_failure
    from ulscal.jigs.targets import parse_target
    from ulscal.scanner.device import load_device

    out = Path(args.out)
    for name in ("station.json", "boards"):
        if (out / name).exists():
            raise BadArgumentError(f"--out {out}: already holds a station ({name}): give a new folder")
    target = parse_target(args.target, what="--target")
    dev = load_device(args.device)
    cfg = AcquisitionConfig(near_duplicate_px=args.near_duplicate_px, stop_sigma_ratio=args.stop_sigma_ratio,
                            stop_projection_sigma_px=args.stop_sigma_px, working_distance_m=args.working_distance_m,
                            max_views=args.max_views, max_grabs=args.max_grabs)
    sim = args.port == "sim"
    if not sim and (args.random or args.rig_stops is not None):
        raise BadArgumentError("--random and --rig-stops drive the simulated station: give them with --port sim")
    say = (lambda *_: None) if args.no_progress else (lambda text: print(text, file=sys.stderr, flush=True))
    size = (dev.camera.width_px, dev.camera.height_px)

    def on_offer(o, st):
        say(f"grab {o.grab + 1:>3}: {o.name + ' kept' if o.kept else o.reason}")
        say(f"          {st.progress_line()}")

    client = None
    if sim:
        from ulscal.calib.head import load_head_fixture
        from ulscal.jigs.models import load_jig
        from ulscal.sim.station_camera import SimulatedOperator, VirtualStationCamera

        load_jig(f"calibration_rig_{dev.name}")          # the rig and the fixture exist before anything is grabbed
        load_head_fixture(f"head_fixture_{dev.name}")
        operator = SimulatedOperator(dev, target, seed=args.seed, guided=not args.random)
        source = VirtualStationCamera(dev, target, operator, seed=args.seed)

        def guide(g):
            operator.hear(g)
            say(f"operator: {g.describe(size)}")
    else:
        import time

        from ulscal.calib.acquire import ClientCamera
        from ulscal.protocol.client import ScannerClient

        check_port(args.port)
        client = ScannerClient(args.port, baud=args.baud, address=args.address, rs485=args.rs485,
                               timeout_s=args.timeout_s)
        try:
            info = client.connect()
        except BaseException:
            client.close()
            raise
        size = (info.image_width_px, info.image_height_px)
        source = ClientCamera(client)

        def guide(g):
            print(f"operator: {g.describe(size)}", file=sys.stderr, flush=True)
            time.sleep(args.grab_interval_s)
    try:
        with removing_new_folder_on_failure(out):
            res = acquire_boards(source, target, config=cfg, guide=guide, on_offer=on_offer)
            if sim:
                from ulscal.calib.station import rig_slides_m
                from ulscal.sim.station import simulate_station

                say(f"rendering the rig stops and the head scan on the virtual scanner ({args.device}) into {out}")
                simulate_station(args.device, out, n_boards=0, board_target=args.target, seed=args.seed,
                                 progress=not args.no_progress, workers=None,
                                 **({} if args.rig_stops is None else {"rig_slides": rig_slides_m(args.rig_stops)}))
            meta = record_acquisition(out, res, board_target=args.target, serial_number=dev.serial_number,
                                      device=dev.name, guided=not (sim and args.random))
    finally:
        if client is not None:
            client.close()
    st = res.status
    if args.json:
        print(json.dumps({"out": str(out), "station": str(meta), "stopped": res.stopped, **st.to_dict()}, indent=1,
                         allow_nan=False))
    else:
        sig = "—" if st.max_projection_sigma_px is None else f"{st.max_projection_sigma_px:.3f} px"
        print(f"{'enough' if res.done else 'NOT enough'} ({res.stopped}): {st.n_views} views kept of {st.n_grabs} "
              f"grabs; verdict {st.verdict or '—'}; largest projection σ at {cfg.working_distance_m:g} m {sig}; "
              f"coverage {100 * st.coverage:.0f} %")
        for r in st.reasons:
            print(f"  {r}")
        print(f"wrote {out} (boards/, station.json, acquisition.json, acquisition_coverage.png"
              + (", rig/, head/" if sim else "; rig/ and head/ still to be taken") + ")")
    return 0 if res.done else 1
