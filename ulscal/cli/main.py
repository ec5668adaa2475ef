"""ulscal — calibrate, capture, reconstruct and verify an underwater line-laser scanner.

Arguments are parsed before any heavy import so that ``--help`` answers at once; each command
imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import sys

from ulscal import __version__

EPILOG = """\
conventions (frames, units, names): docs/conventions.md
imaging sonar (MSIS): `ulscal msis info|image|corners|match|localize|capture`, `ulscal sim-msis`, `ulscal sim msis`
(docs/msis.md);
`ulscal demo` runs the whole chain on the virtual scanner."""


def _add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole chain on the built-in virtual scanner (no hardware needed)",
        description=(
            "Run the whole chain of ulscal on the built-in virtual scanner, with no hardware: "
            "(1) the refraction-aware camera model behind its flat port; (2) the factory station — "
            "board views, the rig at its stops and a head scan rendered, then calibrated blind, "
            "with its verdict and report; (3) the test jig scanned underwater through the firmware "
            "emulator, which speaks the wire protocol on a pty, into a raw capture; (4) the capture "
            "converted into a metric cloud and compared with the exact truth; (5) the jig report: "
            "Table-1 lengths, VDI/VDE 2634-2 figures, deviation plots. Takes a few minutes; "
            "everything lands in --out, with demo.json as the summary."
        ),
    )
    from ulscal.cli.validate import ANGLE_STEP, FINITE, NONNEG, Number, PathArg, angle_pair

    p.add_argument("--out", default="demo_out", type=PathArg("out-dir"), help="output folder (default: %(default)s)")
    p.add_argument("--device", default="uls100", type=PathArg("name-or-file", "device profile"),
                   help="reference device profile: uls100 or wide (default: %(default)s)")
    p.add_argument("--temperature-c", type=FINITE, default=10.0, help="water temperature, °C (default: %(default)s)")
    p.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="water salinity, PSU (default: %(default)s)")
    p.add_argument("--step-deg", type=ANGLE_STEP, default=0.108, help="head step between profiles of the jig scan, "
                   "degrees, at least one motor step (default: %(default)s = 6 motor steps; coarser is faster, but the "
                   "far boss edges need ≤ 0.108°; 0.054° measures them best)")
    p.add_argument("--sector", default="-76:74", metavar="A:B", type=angle_pair("A:B in degrees, e.g. -68:72"),
                   help="head angles of the jig scan, degrees (default: %(default)s, the whole jig)")
    p.add_argument("--rig-stops", type=Number(int, 1, 1000), default=None, metavar="N",
                   help="rig stops of the factory station, 1..1000 (default: 21)")
    p.add_argument("--boards", type=Number(int, 3, 1000), default=14, metavar="N",
                   help="board views of the station, 3..1000 (default: %(default)s)")
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from ulscal.cli.demo import run_demo

    return run_demo(args.out, device=args.device, temperature_c=args.temperature_c, salinity_psu=args.salinity_psu,
                    step_deg=args.step_deg, sector_deg=args.sector, rig_stops=args.rig_stops, n_boards=args.boards)


def _add_water(sub) -> None:
    p = sub.add_parser(
        "water",
        help="refractive index and sound speed of water for given conditions",
        description=(
            "Print the refractive index of water (Quan & Fry 1995; 0–30 °C, 0–35 PSU, "
            "400–700 nm) and the speed of sound for the conditions given: by default TEOS-10 "
            "(gsw; −2–40 °C, 0–42 g/kg, 0–10 000 dbar: fresh, brackish and sea water at any "
            "depth), or UNESCO (Chen & Millero 1977, Wong & Zhu 1995; 0–40 °C, 0–40, "
            "0–1000 bar), Mackenzie (1981; 25–40 PSU) or Marczak (1997; pure water at the "
            "surface). Either is reported as unavailable, with the reason, outside its range. "
            "See docs/sound_speed.md."
        ),
    )
    from ulscal.cli.validate import FINITE, NONNEG, POSITIVE, Number

    p.add_argument("--temperature-c", type=FINITE, required=True, help="in-situ temperature (ITS-90), °C")
    p.add_argument("--salinity-psu", type=NONNEG, default=0.0, help="practical salinity, PSU (default: %(default)s)")
    p.add_argument("--depth-m", type=Number(float, 0.0, 11000.0), default=0.0,
                   help="depth, 0..11000 m, for sound speed (default: %(default)s)")
    p.add_argument("--wavelength-nm", type=POSITIVE, default=532.0, help="vacuum wavelength, nm (default: %(default)s)")
    p.add_argument("--sound-speed-model", choices=("teos10", "unesco", "mackenzie", "marczak"), default="teos10",
                   help="sound-speed model (default: %(default)s)")
    p.add_argument("--latitude-deg", type=Number(float, -90.0, 90.0), default=45.0,
                   help="latitude, degrees, for the depth-to-pressure conversion (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_run_water)


def _run_water(args) -> int:
    import json

    from ulscal.errors import OutOfRangeError
    from ulscal.optics.water import SOUND_SPEED_MODEL_NAMES, refractive_index_water, sound_speed

    out = {"temperature_c": args.temperature_c, "salinity_psu": args.salinity_psu, "depth_m": args.depth_m,
           "wavelength_nm": args.wavelength_nm, "latitude_deg": args.latitude_deg}
    notes = []
    try:
        out["refractive_index"] = float(refractive_index_water(args.temperature_c, args.salinity_psu,
                                                               args.wavelength_nm))
    except OutOfRangeError as e:
        out["refractive_index"] = None
        out["refractive_index_note"] = str(e)
        notes.append(str(e))
    out["sound_speed_model"] = args.sound_speed_model
    try:
        out["sound_speed_m_s"] = float(sound_speed(args.temperature_c, args.salinity_psu, args.depth_m,
                                                   latitude_deg=args.latitude_deg, model=args.sound_speed_model))
    except OutOfRangeError as e:
        out["sound_speed_m_s"] = None
        out["sound_speed_note"] = str(e)
        notes.append(str(e))
    if len(notes) == 2:  # nothing to report: an error, as before
        raise OutOfRangeError("; ".join(notes))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        if out["refractive_index"] is None:
            print(f"refractive index at {args.wavelength_nm:g} nm: not available ({out['refractive_index_note']})")
        else:
            print(f"refractive index at {args.wavelength_nm:g} nm: {out['refractive_index']:.6f}")
        model = SOUND_SPEED_MODEL_NAMES[args.sound_speed_model]
        if out["sound_speed_m_s"] is None:
            print(f"sound speed, {model}: not available ({out['sound_speed_note']})")
        else:
            print(f"sound speed, {model}: {out['sound_speed_m_s']:.3f} m/s")
    return 0


class Parser(argparse.ArgumentParser):
    """The parser of ``ulscal`` and (by argparse's default) of every subcommand: a usage error is
    one line on stderr, ``PROG: error: MESSAGE (see PROG --help)``, exit 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(str(message).split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="ulscal",
        description=(__doc__ or "").splitlines()[0],
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"ulscal {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    _add_demo(sub)
    from ulscal.cli.calibrate_cmd import add_calibrate_parser
    from ulscal.cli.convert_cmd import add_convert_parser
    from ulscal.cli.sim_cmd import add_sim_parser

    from ulscal.cli.station_cmd import add_station_parser

    add_station_parser(add_calibrate_parser(sub))
    from ulscal.cli.records_cmd import add_station_records_parser

    add_station_records_parser(sub)
    add_convert_parser(sub)
    add_sim_parser(sub)
    from ulscal.cli.report_cmd import add_report_parser
    add_report_parser(sub)
    from ulscal.cli.scan_cmd import add_scan_parser, add_sim_device_parser

    add_scan_parser(sub)
    add_sim_device_parser(sub)
    from ulscal.cli.device_cmd import add_device_parser

    add_device_parser(sub)
    from ulscal.cli.msis_cmd import add_msis_parser

    add_msis_parser(sub)
    from ulscal.cli.msis_capture_cmd import add_sim_msis_device_parser

    add_sim_msis_device_parser(sub)
    _add_water(sub)
    return parser


def command_parser(parser, args):
    """The parser of the command that ``args`` runs (the one whose ``func`` default it holds)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found = command_parser(sub, args)
                if found is not None:
                    return found
    return parser if parser._defaults.get("func") is getattr(args, "func", None) else None


def main(argv=None) -> int:
    """Parse, check the paths (`ulscal.cli.validate.check_paths`), run the command. Bad input is
    exit 2 with one line on stderr (usage errors: argparse's SystemExit(2); an OSError that escapes
    a command: "cannot read or write a file"); SIGINT and SIGTERM, from before the first import
    on, end with exit 130 / 143 and one line (`ulscal.cli.signals`)."""
    from ulscal.cli import signals
    from ulscal.errors import UlscalError

    try:
        with signals.signals_as_interrupts(sys._getframe()):
            parser = build_parser()
            args = parser.parse_args(argv)
            if not hasattr(args, "func"):
                parser.print_help()
                return 0
            from ulscal.cli.validate import check_paths

            check_paths(command_parser(parser, args), args)
            code = int(args.func(args) or 0)
        if signals.undelivered():                    # it came in the command's last import: honour it
            return _interrupted(None)
        return code
    except UlscalError as e:
        print(f"ulscal: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except OSError as e:                             # the file system refused (disk full, permissions …)
        if signals.received() is not None:           # — unless a signal is what really happened
            return _interrupted(e)
        print(f"ulscal: error: cannot read or write a file: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except BaseException as e:                       # noqa: BLE001 — re-raised unless it is an interrupt
        if not isinstance(e, KeyboardInterrupt) and signals.received() is None:
            raise
        return _interrupted(e)


def _interrupted(e: BaseException | None) -> int:
    """One line and 130 (SIGINT) or 143 (SIGTERM), for an interrupt or what a signal turned into."""
    import signal

    from ulscal.cli.signals import Terminated, received

    terminated = isinstance(e, Terminated) or received() == signal.SIGTERM
    print(f"ulscal: {'terminated (SIGTERM)' if terminated else 'interrupted'}", file=sys.stderr)
    return 128 + (15 if terminated else 2)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
