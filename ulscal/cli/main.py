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
the MSIS (imaging sonar) commands arrive with their issue;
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
    p.add_argument("--out", default="demo_out", help="output folder (default: %(default)s)")
    p.add_argument("--device", default="uls100", help="reference device profile: uls100 or wide (default: %(default)s)")
    p.add_argument("--temperature-c", type=float, default=10.0, help="water temperature, °C (default: %(default)s)")
    p.add_argument("--salinity-psu", type=float, default=35.0, help="water salinity, PSU (default: %(default)s)")
    p.add_argument("--step-deg", type=float, default=0.108, help="head step between profiles of the jig scan, degrees "
                   "(default: %(default)s = 6 motor steps; coarser is faster, but the far boss edges need ≤ 0.108°; "
                   "0.054° measures them best)")
    p.add_argument("--sector", default="-76:74", metavar="A:B",
                   help="head angles of the jig scan, degrees (default: %(default)s, the whole jig)")
    p.add_argument("--rig-stops", type=int, default=None, metavar="N",
                   help="rig stops of the factory station (default: 21)")
    p.add_argument("--boards", type=int, default=14, metavar="N", help="board views of the station (default: %(default)s)")
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    from ulscal.cli.demo import run_demo

    try:
        a, b = (float(x) for x in args.sector.split(":"))
    except ValueError:
        raise SystemExit(f"ulscal demo: --sector must be A:B in degrees, e.g. -68:72; got {args.sector!r}") from None
    return run_demo(args.out, device=args.device, temperature_c=args.temperature_c, salinity_psu=args.salinity_psu,
                    step_deg=args.step_deg, sector_deg=(a, b), rig_stops=args.rig_stops, n_boards=args.boards)


def _add_water(sub) -> None:
    p = sub.add_parser(
        "water",
        help="refractive index and sound speed of water for given conditions",
        description=(
            "Print the refractive index of water (Quan & Fry 1995; 0–30 °C, 0–35 PSU, "
            "400–700 nm) and the speed of sound (Mackenzie 1981 for 25–40 PSU, Marczak 1997 "
            "for fresh water) for the conditions given."
        ),
    )
    p.add_argument("--temperature-c", type=float, required=True, help="temperature, °C")
    p.add_argument("--salinity-psu", type=float, default=0.0, help="salinity, PSU (default: %(default)s)")
    p.add_argument("--depth-m", type=float, default=0.0, help="depth, m, for sound speed (default: %(default)s)")
    p.add_argument("--wavelength-nm", type=float, default=532.0, help="vacuum wavelength, nm (default: %(default)s)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=_run_water)


def _run_water(args) -> int:
    import json

    from ulscal.errors import OutOfRangeError
    from ulscal.optics.water import Water

    w = Water(args.temperature_c, args.salinity_psu, args.depth_m)
    out = {"temperature_c": w.temperature_c, "salinity_psu": w.salinity_psu, "depth_m": w.depth_m,
           "wavelength_nm": args.wavelength_nm, "refractive_index": w.refractive_index(args.wavelength_nm)}
    try:
        out["sound_speed_m_s"] = w.sound_speed_m_s()
    except OutOfRangeError as e:
        out["sound_speed_m_s"] = None
        out["sound_speed_note"] = str(e)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"refractive index at {args.wavelength_nm:g} nm: {out['refractive_index']:.6f}")
        if out["sound_speed_m_s"] is None:
            print(f"sound speed: not available ({out['sound_speed_note']})")
        else:
            print(f"sound speed: {out['sound_speed_m_s']:.3f} m/s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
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
    add_convert_parser(sub)
    add_sim_parser(sub)
    from ulscal.cli.report_cmd import add_report_parser
    add_report_parser(sub)
    from ulscal.cli.scan_cmd import add_scan_parser, add_sim_device_parser

    add_scan_parser(sub)
    add_sim_device_parser(sub)
    _add_water(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    from ulscal.errors import UlscalError

    try:
        return int(args.func(args) or 0)
    except UlscalError as e:
        print(f"ulscal: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
