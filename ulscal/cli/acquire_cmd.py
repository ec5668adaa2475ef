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

Then, on a real PORT, the rig stops and the head scan, driven the same way:
  rig   for each of the --rig-stops N stops (default 21: home, then -25..+25 mm along the rig's
        slide axis) the terminal asks the operator to put the rig at that slide position and to
        press Enter (a line on stdin), then grabs one laser-off and one laser-on image:
        rig/laser_off.png, rig/laser_on.png (home), rig/stop_NN_laser_off.png / _laser_on.png;
  head  the terminal asks for the scanner in its head fixture (Enter), then homes the head and
        moves it through the head-scan plan of the fixture (one sweep up, the same positions
        back down; the first position of each sweep approached from 20 motor steps before it,
        so that the backlash is taken up as planned), one laser-off image per position:
        head/head_NN.png.
  station.json gets "rig", "rig_stops" (slide_m and file names) and "head_scan" (the fixture;
  per frame the file, the step and the approach direction the device reports).
--port sim: the virtual scanner's camera with a simulated operator moving the board (seeded by
--seed; --random: the operator ignores the guidance), and the rig stops and the head scan
rendered as `ulscal calibrate station --sim` renders them (--rig-stops).

Writes DIR/boards/board_NN.png, DIR/rig/, DIR/head/, DIR/station.json (with "acquisition"),
DIR/acquisition.json (every grab and why it was kept or refused) and
DIR/acquisition_coverage.png (coverage map and bars): the folder `ulscal calibrate station
--images DIR` reads. Exit code: 0 enough board views collected, 1 stopped before (--max-views /
--max-grabs; the folder is written), 2 bad input, no answer from the port, or stdin closed
while the operator was asked for a rig stop or the fixture (nothing written)."""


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
                   help="rig stops, 1..1000: home, then spread over ±25 mm along the slide axis (default: 21)")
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
    if not sim and args.random:
        raise BadArgumentError("--random drives the simulated operator: give it with --port sim")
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
        from ulscal.calib.head import load_head_fixture, plan_head_scan
        from ulscal.jigs.models import load_jig
        from ulscal.protocol.client import ScannerClient

        rig_model = load_jig(f"calibration_rig_{dev.name}")   # the plans exist before anything is grabbed
        fixture = load_head_fixture(f"head_fixture_{dev.name}")
        head_steps, head_dirs = plan_head_scan(dev, fixture)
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
    steps_doc: dict = {}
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
            else:
                steps_doc = _rig_and_head(client, out, args, rig_model, fixture, head_steps, head_dirs,
                                          info.sector_steps, say)
            meta = record_acquisition(out, res, board_target=args.target, serial_number=dev.serial_number,
                                      device=dev.name, guided=not (sim and args.random))
    finally:
        if client is not None:
            client.close()
    st = res.status
    if args.json:
        print(json.dumps({"out": str(out), "station": str(meta), "stopped": res.stopped, **st.to_dict(),
                          **steps_doc}, indent=1, allow_nan=False))
    else:
        sig = "—" if st.max_projection_sigma_px is None else f"{st.max_projection_sigma_px:.3f} px"
        print(f"{'enough' if res.done else 'NOT enough'} ({res.stopped}): {st.n_views} views kept of {st.n_grabs} "
              f"grabs; verdict {st.verdict or '—'}; largest projection σ at {cfg.working_distance_m:g} m {sig}; "
              f"coverage {100 * st.coverage:.0f} %")
        for r in st.reasons:
            print(f"  {r}")
        print(f"wrote {out} (boards/, rig/, head/, station.json, acquisition.json, acquisition_coverage.png)")
    return 0 if res.done else 1


def _ask_operator(text: str) -> None:
    """Tell the operator what to do on stderr and wait for a line on stdin (Enter)."""
    from ulscal.cli.validate import BadArgumentError

    print(f"operator: {text}, then press Enter", file=sys.stderr, flush=True)
    if sys.stdin.readline() == "":
        raise BadArgumentError(f"stdin closed while waiting for the operator ({text}): nothing written")


def _rig_and_head(client, out, args, rig_model, fixture, head_steps, head_dirs, sector_steps, say) -> dict:
    """A real port: the rig stops and the head scan through ``client`` into ``out``
    (`ulscal.calib.acquire_station`); returns the summary's part about them."""
    from ulscal.calib.acquire_station import acquire_head_scan, acquire_rig_stops, record_station_steps
    from ulscal.calib.station import DEFAULT_RIG_STOPS, rig_slides_m

    slides = rig_slides_m(args.rig_stops or DEFAULT_RIG_STOPS)

    def ready(k, slide_m):
        home = " (home: the mounting position)" if k == 0 else ""
        _ask_operator(f"rig stop {k + 1}/{len(slides)}: put the rig at slide position {1000 * slide_m:+.1f} mm{home}")

    stops = acquire_rig_stops(client, out, slides, ready=ready,
                              on_stop=lambda k, e: say(f"rig stop {k + 1}: {e['laser_off']}, {e['laser_on']}"))
    _ask_operator(f"mount the scanner in the head fixture {fixture.name!r} ({len(head_steps)} head positions "
                  "follow; the head homes first)")
    head = acquire_head_scan(client, out, head_steps, head_dirs, fixture=fixture.name,
                             sector_steps=None if sector_steps is None else tuple(sector_steps),
                             on_frame=lambda k, e: say(f"head frame {k + 1}/{len(head_steps)}: step {e['step']} "
                                                       f"(direction {e['direction']:+d}) {e['file']}"))
    record_station_steps(out, rig=rig_model.name, rig_stops=stops, head_scan=head)
    return {"rig_stops": len(stops), "head_frames": len(head["frames"])}
