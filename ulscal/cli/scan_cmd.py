"""`ulscal scan` (capture a scan from a scanner into a raw file) and `ulscal sim-device` (the
firmware emulator on a pty or a TCP port)."""

from __future__ import annotations

import json
import re
import sys

from ulscal.cli.validate import (FINITE, NONNEG, POSITIVE, SEED, ANGLE_STEP, Number, PathArg, Spec, Text,
                                 add_serve_options, angle_pair, check_port)

SCAN_HELP = """\
Capture a scan: connect to the scanner (identify, protocol version, the calibration's serial
number must be the device's), home the head if needed, scan the sector and write every profile
once into an append-only raw capture (.ulsraw: one checksummed record per profile; every record
reaches the kernel as it arrives and is fsynced every 64 records / 1 s by default, --fsync every
for each record). Lost frames are asked again while the device holds them; profiles it no longer
holds are re-acquired by scanning those steps again; a lost link is re-established. After a crash
or Ctrl-C run the same command again: the capture resumes with only the missing profiles (the
header must match: same device, calibration and sector).

At the end the capture is converted to a point cloud (ulscal convert), unless --no-convert.

PORT is a serial device (/dev/ttyUSB0, a pty from `ulscal sim-device`), a pyserial URL
(socket://HOST:PORT, rfc2217://HOST:PORT) or `sim`: the firmware emulator in this process on the
built-in virtual scanner (see --sim-*; the calibration must be of the simulated device).

Sector angles are head angles in degrees: --sector=-85:85 (or --sector -85:85).
Exit code 0: complete (and converted); 1: ended with profiles missing (resumable); 2: error;
130 / 143: interrupted by Ctrl-C / SIGTERM (resumable)."""

SIM_DEVICE_HELP = """\
Serve the virtual scanner over the wire protocol until killed (Ctrl-C / SIGTERM): a firmware
emulator on a pseudo-terminal (default; prints its path — give it to `ulscal scan --port`) or
on a TCP port (prints socket://HOST:PORT). The first line printed is `port: <path or URL>`.

Sources: `rendered` (default) renders every frame of the scan with the physically based virtual
scanner and detects the stripe onboard (≈ 0.1–0.5 s per frame: slower than 115200 baud);
`synthetic` streams realistic synthetic stripes at the line rate (for throughput and long-scan
tests; its cloud is not a scene). Both are deterministic per seed, step and direction.

""" + "{faults}"

_NEG_ARG = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.]+:-?[\d.]+$")


def _add_sim_options(p) -> None:
    g = p.add_argument_group("virtual scanner (ulscal sim-device, ulscal scan --port sim)")
    g.add_argument("--sim-device", dest="sim_device", default="uls100", type=PathArg("name-or-file", "device profile"),
                   help="device profile of the simulated scanner (default: %(default)s)")
    g.add_argument("--sim-scene", dest="sim_scene", default="test_jig", type=PathArg("name-or-file", "scene"),
                   help="jig model name/path or wall:DISTANCE_M[:YAW_DEG] (default: %(default)s)")
    g.add_argument("--sim-source", dest="sim_source", choices=("rendered", "synthetic"), default="rendered",
                   help="rendered frames + onboard detection, or fast synthetic stripes (default: %(default)s)")
    g.add_argument("--sim-seed", dest="sim_seed", type=SEED, default=0, help="noise seed (default: %(default)s)")
    g.add_argument("--sim-water-type", dest="sim_water_type", default="clear",
                   choices=("clear", "coastal", "harbour", "pure"), help="optical water type (default: %(default)s)")
    g.add_argument("--sim-fault", dest="sim_fault", action="append", default=[], metavar="SPEC",
                   type=Spec("a fault spec"),
                   help="inject a fault (repeatable; see `ulscal sim-device --help`)")
    g.add_argument("--sim-held", dest="sim_held", type=Number(int, 1, 10**6), default=2048,
                   help="hold buffer of the simulated device, profiles (default: %(default)s)")
    g.add_argument("--sim-motion-steps-per-s", dest="sim_motion", type=POSITIVE, default=None,
                   help="head speed of the simulated device, motor steps/s (default: the device profile's)")
    g.add_argument("--sim-render-workers", dest="sim_render_workers", type=WORKERS, default=1, metavar="N|auto",
                   help="processes rendering the simulated device's frames ahead (auto: one per core; "
                        "the profiles are the same; default: %(default)s)")


#: ``N`` (≥ 1) or ``auto`` (one per core: `ulscal.sim.parallel.worker_count`).
WORKERS = Number(int, 1, 1024, words=("auto",))
#: A line rate, bit/s (the emulator takes the protocol's rates only: checked when it is built).
BAUD = Number(int, 50, 20_000_000)
ADDRESS = Number(int, 1, 247)


def add_link_options(p) -> None:
    """The link to the scanner, as ``scan`` and ``device`` take it: ``--port`` (device, URL or
    ``sim``), ``--baud``, ``--address``, ``--rs485``, ``--timeout-s``."""
    p.add_argument("--port", required=True, type=PathArg("port"), help="serial device, pyserial URL, or `sim`")
    p.add_argument("--baud", type=BAUD, default=115200, help="line rate, bit/s (default: %(default)s)")
    p.add_argument("--address", type=ADDRESS, default=1, help="device address 1..247 (default: %(default)s)")
    p.add_argument("--rs485", action="store_true", help="kernel RS-485 mode (the driver switches the transmitter)")
    p.add_argument("--timeout-s", type=Number(float, 0.0, 3600.0, lo_open=True), default=None,
                   help="fixed reply timeout per attempt, s (default: from the protocol's timing rules)")


def start_sim_emulator(args, *, temperature_c: float = 10.0, salinity_psu: float = 35.0):
    """The firmware emulator of ``--port sim`` (the ``--sim-*`` options of `_add_sim_options`),
    started on a pty; its ``port`` is what the client opens."""
    from ulscal.sim.serve import build_emulator

    _check_scene(args.sim_scene, args.sim_source)
    em = build_emulator(device=args.sim_device, scene=args.sim_scene, source=args.sim_source, seed=args.sim_seed,
                        temperature_c=temperature_c, salinity_psu=salinity_psu, water_type=args.sim_water_type,
                        baud=args.baud if args.baud in _bauds() else 115200, held=args.sim_held,
                        motion_steps_per_s=args.sim_motion, faults=args.sim_fault,
                        render_workers=_n_workers(args.sim_render_workers))
    em.start()
    return em


def add_scan_parser(sub) -> None:
    """Register ``ulscal scan``."""
    import argparse

    p = sub.add_parser("scan", help="capture a scan from a scanner (or the built-in emulator) into a raw file",
                       description=SCAN_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    if hasattr(p, "_negative_number_matcher"):
        p._negative_number_matcher = _NEG_ARG         # lets `--sector -85:85` through as a value
    add_link_options(p)
    p.add_argument("--cal", "--calibration", dest="calibration", required=True, metavar="FILE",
                   type=PathArg("in-file", "calibration file", json=True),
                   help="calibration file of the scanner (JSON); --calibration is the same option")
    p.add_argument("--sector", required=True, type=angle_pair("START:END in degrees, e.g. -85:85"), metavar="A:B",
                   help="first and last head angle, degrees")
    p.add_argument("--step-deg", required=True, type=ANGLE_STEP, help="head angle between profiles, degrees (at "
                                                                        "least one motor step; rounded to whole ones)")
    p.add_argument("--water-temp-c", "--temperature-c", dest="water_temp_c", type=FINITE, default=10.0,
                   help="water temperature, °C (default: %(default)s)")
    p.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="water salinity, PSU (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="FILE", type=PathArg("out-file"),
                   help="raw capture to write or resume (.ulsraw)")
    p.add_argument("--fsync", choices=("every", "interval", "never"), default="interval",
                   help="capture durability: fsync every record, every 64 records / 1 s, or at close "
                        "(default: %(default)s)")
    p.add_argument("--exposure-us", type=Number(int, 1, 2**32 - 1), default=None, help="set the device's exposure, µs")
    p.add_argument("--threshold-dn", type=Number(int, 1, 65535), default=None,
                   help="set the onboard detector's threshold, DN (1..65535)")
    p.add_argument("--gain-db", type=Number(float, 0.0, 100.0), default=None, help="set the sensor gain, dB")
    p.add_argument("--laser-power-pct", type=Number(int, 0, 100), default=None, help="set the laser power, 0..100 %%")
    p.add_argument("--reconnect-timeout-s", type=Number(float, 0.0, 86400.0), default=60.0,
                   help="how long to keep re-establishing a lost link, s (default: %(default)s)")
    p.add_argument("--no-convert", action="store_true", help="do not convert the capture to a cloud at the end")
    p.add_argument("--cloud", metavar="FILE", default=None, type=PathArg("out-file"),
                   help="cloud to write at the end: .ply, .pcd, .xyz, .e57, .las, .laz or .mcap (ROS 2 bag) (default: the "
                        "capture's name with .ply)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the session summary as JSON")
    _add_sim_options(p)
    p.set_defaults(func=run_scan_cmd)


def add_sim_device_parser(sub) -> None:
    """Register ``ulscal sim-device``."""
    import argparse

    from ulscal.sim.faults import FAULT_GRAMMAR

    p = sub.add_parser("sim-device", help="serve the virtual scanner over the wire protocol (pty or TCP)",
                       description=SIM_DEVICE_HELP.format(faults=FAULT_GRAMMAR),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_serve_options(p, "TCP address to listen on (default: %(default)s)")
    p.add_argument("--device", default="uls100", type=PathArg("name-or-file", "device profile"),
                   help="device profile (default: %(default)s)")
    p.add_argument("--scene", default="test_jig", type=PathArg("name-or-file", "scene"),
                   help="jig model name/path or wall:DISTANCE_M[:YAW_DEG] (default: %(default)s)")
    p.add_argument("--source", choices=("rendered", "synthetic"), default="rendered",
                   help="what the head sees (default: %(default)s)")
    p.add_argument("--baud", type=BAUD, default=115200, help="line rate the device paces its bytes at, one of the "
                                                             "protocol's (default: %(default)s)")
    p.add_argument("--no-pacing", action="store_true", help="send as fast as the link takes bytes")
    p.add_argument("--address", type=ADDRESS, default=1, help="device address (default: %(default)s)")
    p.add_argument("--serial-number", default=None, type=Text("a serial number"),
                   help="override the device's serial number")
    p.add_argument("--seed", type=SEED, default=0, help="noise seed (default: %(default)s)")
    p.add_argument("--temperature-c", type=FINITE, default=10.0, help="water temperature, °C (default: %(default)s)")
    p.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="water salinity, PSU (default: %(default)s)")
    p.add_argument("--water-type", default="clear", choices=("clear", "coastal", "harbour", "pure"),
                   help="optical water type (default: %(default)s)")
    p.add_argument("--held", type=Number(int, 1, 10**6), default=2048,
                   help="hold buffer, profiles (default: %(default)s)")
    p.add_argument("--motion-steps-per-s", type=POSITIVE, default=None,
                   help="head speed, motor steps/s (default: the device profile's)")
    p.add_argument("--frame-rate-hz", type=POSITIVE, default=None, help="camera frame-rate limit (default: none)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC", type=Spec("a fault spec"),
                   help="inject a fault (repeatable)")
    p.add_argument("--truth-dir", default=None, metavar="DIR", type=PathArg("out-dir"),
                   help="rendered source: write the exact ground truth of every profile to DIR/step_<s>_<±1>.npz")
    p.add_argument("--render-workers", type=WORKERS, default=1, metavar="N|auto",
                   help="rendered source: processes rendering a scan line ahead (auto: one per core; the profiles "
                        "are the same; default: %(default)s)")
    p.set_defaults(func=run_sim_device_cmd)


def _n_workers(n) -> int:
    from ulscal.sim.parallel import worker_count

    return worker_count() if n == "auto" else int(n)


def run_sim_device_cmd(args) -> int:
    import signal
    import threading

    from ulscal.cli.validate import BadArgumentError
    from ulscal.sim.serve import build_emulator

    if args.baud not in _bauds():
        raise BadArgumentError(f"--baud {args.baud}: the emulated device speaks {', '.join(map(str, _bauds()))} baud")
    _check_scene(args.scene, args.source)
    em = build_emulator(device=args.device, scene=args.scene, source=args.source, seed=args.seed,
                        temperature_c=args.temperature_c, salinity_psu=args.salinity_psu, water_type=args.water_type,
                        baud=args.baud, pace=not args.no_pacing, address=args.address,
                        serial_number=args.serial_number, held=args.held, motion_steps_per_s=args.motion_steps_per_s,
                        frame_rate_hz=args.frame_rate_hz, faults=args.fault, truth_dir=args.truth_dir,
                        tcp_port=args.tcp, host=args.host, render_workers=_n_workers(args.render_workers))
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(f"port: {em.port}", flush=True)
    print(f"serving {em.source.device_name} ({em.serial_number}), address {em.config.address}, "
          f"{em.config.baud} baud{'' if em.config.pace else ' (no pacing)'}, source: {em.source.description}"
          + (f", faults: {em.faults}" if em.faults.any else ""), flush=True)
    print(f"scan it: ulscal scan --port {em.port} --cal CAL.json --sector=-20:20 --step-deg 0.5 "
          "--out capture.ulsraw", flush=True)
    em.start()
    try:
        while not stop.wait(1.0):
            pass
    finally:
        em.stop()
        print(f"stopped; {json.dumps({k: v for k, v in em.stats.items()})}", file=sys.stderr, flush=True)
    return 0


# ------------------------------------------------------------------------------- scan
def run_scan_cmd(args) -> int:
    from pathlib import Path

    from ulscal.capture.session import ScanConfig, ScanSession

    if not args.no_convert:                    # refused before the scan, not after it
        from ulscal.capture.convert import refuse_overwriting_convert_inputs

        refuse_overwriting_convert_inputs(Path(args.cloud) if args.cloud else Path(args.out).with_suffix(".ply"),
                                          [("the capture --out", args.out),
                                           ("the calibration file --cal", args.calibration)],
                                          option="--cloud")
    _check_plan(args)                          # the plan, before an emulator is started or a port opened
    check_port(args.port)
    em = None
    port = args.port
    if port == "sim":
        em = start_sim_emulator(args, temperature_c=args.water_temp_c, salinity_psu=args.salinity_psu)
        port = em.port
        print(f"ulscal scan: the emulator serves {em.source.device_name} ({em.serial_number}) on {port} "
              f"({em.source.description})", file=sys.stderr, flush=True)
    cfg = ScanConfig(port=port, calibration=args.calibration, out=args.out, sector_start_deg=args.sector[0],
                     sector_end_deg=args.sector[1], step_deg=args.step_deg, temperature_c=args.water_temp_c,
                     salinity_psu=args.salinity_psu, baud=args.baud, address=args.address, rs485=args.rs485,
                     timeout_s=args.timeout_s, fsync=args.fsync, exposure_us=args.exposure_us,
                     threshold_dn=args.threshold_dn, gain_db=args.gain_db, laser_power_pct=args.laser_power_pct,
                     reconnect_timeout_s=args.reconnect_timeout_s,
                     notes={"command": "ulscal scan", "sim": args.port == "sim"})
    try:
        try:
            res = ScanSession(cfg, progress=not args.no_progress).run()
        except KeyboardInterrupt as e:
            from ulscal.cli.signals import Terminated

            term = isinstance(e, Terminated)
            print(f"ulscal scan: {'terminated (SIGTERM)' if term else 'interrupted'}; the capture {args.out} is kept: "
                  "run the same command to resume", file=sys.stderr)
            return 143 if term else 130
    finally:
        if em is not None:
            em.stop()
    summary = {"scan": res.to_dict()}
    s = res
    if s.sector_trimmed_steps:
        lo, hi = s.device["sector_steps"]
        print(f"note: the sector's ends moved inward by {s.sector_trimmed_steps} motor step(s) onto the device's "
              f"mechanical sector (steps {lo}..{hi})", file=sys.stderr)
    print(f"captured {s.n_profiles} of {s.n_planned} profiles into {s.path} ({s.received} this session"
          f"{', resumed' if s.resumed else ''}; retransmitted {s.retransmitted}, re-acquired {s.reacquired}, "
          f"{s.profiles_per_s:.1f} profiles/s, link {100 * s.link_use:.0f} %)", file=sys.stderr)
    if not s.complete:
        print(f"ulscal scan: {len(s.missing)} planned profiles are missing (see the capture's gap event); run the "
              "same command again to try them again", file=sys.stderr)
        if args.json:
            print(json.dumps(summary, indent=1, allow_nan=False))
        return 1
    if not args.no_convert:
        from ulscal.capture.convert import convert_capture

        cloud = Path(args.cloud) if args.cloud else Path(args.out).with_suffix(".ply")
        conv = convert_capture(args.out, args.calibration, cloud, progress=not args.no_progress)
        summary["convert"] = {k: conv[k] for k in ("output", "n_points", "n_profiles", "n_missing", "warnings")}
        print(f"wrote {conv['n_points']} points to {cloud}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=1, allow_nan=False))
    return 0


def _check_plan(args) -> None:
    """The calibration readable, the sector inside its head's sector and the step at least one
    motor step (`ulscal.capture.session.plan_steps` would round a smaller one up to a step)."""
    from ulscal.calib.calfile import read_calibration
    from ulscal.capture.session import _kinematics, plan_steps
    from ulscal.cli.validate import check_motor_step

    kin = _kinematics(read_calibration(args.calibration))
    plan_steps(kin, args.sector[0], args.sector[1], args.step_deg)
    check_motor_step(args.step_deg, kin.step_deg, device=f"the calibration {args.calibration}")


def _check_scene(spec: str, source: str) -> None:
    """The scene is checked with the synthetic source too, which does not use it: a bad --scene is
    refused, not ignored."""
    if source == "synthetic":
        from ulscal.sim.scene import scene_from_spec

        scene_from_spec(spec)


def _bauds():
    from ulscal.sim.emulator import SUPPORTED_BAUDS

    return SUPPORTED_BAUDS
