"""`ulscal msis capture` (from a SeaNet head) and `ulscal sim-msis` (the emulated head)."""

from __future__ import annotations

import argparse
import json
import sys

from ulscal.cli.validate import (COUNT, FINITE, NONNEG, POSITIVE, SEED, Number, PathArg, add_serve_options,
                                 angle_pair, check_port)

CAPTURE_HELP = """\
Capture beams from a Tritech SeaNet imaging head (Micron, MiniKing, SeaKing …) over a serial port
into an .msisraw file: every byte read and written is recorded with the computer's clock as it
comes, crash-safe (a record at a time, fsync every second). Run the same command again on an
existing file to resume it (same settings): what was captured is kept, a torn last record is
moved to <file>.torn-N.

  ulscal msis capture --port /dev/ttyUSB0 --range-m 30 --step-deg 0.9 --revolutions 2 --out rec.msisraw
  ulscal msis capture --port sim --range-m 20 --step-deg 1.8 --sector=-45:45 --beams 500 --out s.msisraw

--port sim starts the emulated head (ulscal sim-msis) for the capture. Then:
  ulscal msis info rec.msisraw;  ulscal msis image rec.msisraw --out rec.png

Exit codes: 0 done; 2 bad input or no head answering (the message says what to check; a new file
is not left behind); 1 the head stopped answering mid-capture (what was captured is kept:
resume); 130/143 interrupted (the capture is closed, resumable)."""

SIM_HELP = """\
Serve an emulated SeaNet imaging head on a pseudo-terminal (default) or a TCP port. Its first line
on stdout is `port: PORT`; open that port as the head's serial port. It answers mtSendVersion,
mtReBoot, mtHeadCommand and mtSendData like a head, sends mtAlive every second, and its beams come
from a recording played back (--recording: the beam nearest in angle to each ping) or, by default,
from the MSIS simulator (--scene/--preset). Stop it with Ctrl-C or SIGTERM."""


def add_msis_capture_parser(ss) -> None:
    p = ss.add_parser("capture", help="capture beams from a SeaNet head over a serial port (.msisraw)",
                      description=CAPTURE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", required=True, type=PathArg("port"),
                   help="serial device (/dev/ttyUSB0), pyserial URL (socket://host:port) "
                        "or 'sim' (the emulated head)")
    p.add_argument("--baud", type=Number(int, 50, 20_000_000), default=115200, help="line rate (default: %(default)s)")
    p.add_argument("--range-m", type=Number(float, 0.1, 1000.0), required=True, help="range setting, 0.1..1000 m")
    p.add_argument("--step-deg", type=POSITIVE, default=0.9,
                   help="step between pings, degrees: a multiple of 0.05625° (1/16 gradian; default: %(default)s)")
    p.add_argument("--bins", type=Number(int, 1, 4000), default=200,
                   help="bins per beam, 1..4000 (default: %(default)s)")
    p.add_argument("--bits", type=int, choices=(4, 8), default=8, help="sample depth (default: %(default)s)")
    p.add_argument("--sector", type=angle_pair("LEFT:RIGHT in degrees from ahead, e.g. --sector=-45:45 (with '=': "
                                               "the value starts with a minus)"), default=None, metavar="LEFT:RIGHT",
                   help="sector scan between these bearings, degrees from ahead, e.g. --sector=-45:45 (write it "
                        "with '=') (default: continuous)")
    p.add_argument("--gain", type=Number(int, 0, 210), default=84, help="initial gain 0..210 (default: %(default)s)")
    stop = p.add_argument_group("when to stop (the first reached; default: --revolutions 1)")
    stop.add_argument("--beams", type=COUNT, default=None, help="this many beams")
    stop.add_argument("--revolutions", type=POSITIVE, default=None, help="this many turns of head travel")
    stop.add_argument("--duration-s", type=POSITIVE, default=None, help="this long")
    p.add_argument("--out", required=True, metavar="REC.msisraw", type=PathArg("out-file"),
                   help="capture file (resumed if it exists)")
    p.add_argument("--temperature-c", type=FINITE, default=None, help="water temperature, °C (recorded; sets ranges)")
    p.add_argument("--salinity-psu", type=NONNEG, default=35.0, help="salinity, PSU (default: %(default)s)")
    p.add_argument("--depth-m", type=Number(float, 0.0, 11000.0), default=0.0,
                   help="sonar depth, 0..11000 m (default: %(default)s)")
    p.add_argument("--mounting", choices=("upright", "inverted"), default=None, help="how the head is mounted")
    p.add_argument("--sim-recording", default=None, metavar="REC", type=PathArg("in-any", "recording"),
                   help="--port sim: play this recording back instead of the simulator")
    p.add_argument("--sim-scene", default="basin", type=PathArg("name-or-file", "scene file"),
                   help="--port sim: the simulator's scene (default: %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run_capture_cmd)


def run_capture_cmd(args) -> int:
    from pathlib import Path

    from ulscal.msis.beams import MsisError
    from ulscal.msis.capture import CaptureSettings, HeadStoppedError, run_capture

    if args.beams is None and args.revolutions is None and args.duration_s is None:
        args.revolutions = 1.0
    settings = CaptureSettings(range_m=args.range_m, step_deg=args.step_deg, n_bins=args.bins, sector_deg=args.sector,
                               bits=args.bits, gain=args.gain)
    settings.command()                                   # bad settings refused before the port is opened
    if Path(args.out).suffix.lower() != ".msisraw":
        raise MsisError(f"--out {args.out}: give a .msisraw file name")
    water = {}
    if args.temperature_c is not None:
        from ulscal.optics.water import sound_speed

        c = float(sound_speed(args.temperature_c, args.salinity_psu, args.depth_m))
        water = {"temperature_c": args.temperature_c, "salinity_psu": args.salinity_psu, "depth_m": args.depth_m,
                 "sound_speed_m_s": c, "model": "teos10"}
    check_port(args.port)
    em = None
    port = args.port
    if port == "sim":
        em = _start_sim_head(args.sim_recording, pace=False, scene=args.sim_scene)
        port = em.port
    bar = None

    def progress(n):                        # the bar from the first beam on: a refusal stays one line
        nonlocal bar
        if bar is None and not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=args.beams, unit="beam", desc="capture", file=sys.stderr)
        if bar is not None:
            bar.update(n - bar.n)

    try:
        summary = run_capture(port, args.out, settings, baud=args.baud, beams=args.beams, revolutions=args.revolutions,
                              duration_s=args.duration_s, water=water, mounting=args.mounting, progress=progress)
    except HeadStoppedError as e:
        print(f"ulscal msis capture: {e}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
        if em is not None:
            em.stop()
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['beams_new']} beams captured ({summary['beams_total']} in {summary['out']}"
              + (", resumed" if summary["resumed"] else "") + ")")
    return 0


def _start_sim_head(recording, *, pace: bool, tcp_port=None, host="127.0.0.1", log=None, scene="basin",
                    preset="miniking", seed=0):
    from ulscal.sim.emulator import PtyLink, TcpLink
    from ulscal.sim.seanet_head import SeaNetHead

    source = _beam_source(recording, scene, preset, seed)
    link = PtyLink() if tcp_port is None else TcpLink(host, tcp_port)
    head = SeaNetHead(source, link, pace=pace, log=log)
    head.start()
    return head


def _beam_source(recording, scene, preset, seed):
    from ulscal.sim.seanet_head import RecordingSource, simulator_source

    if recording is not None:
        from ulscal.msis.recording import open_recording

        return RecordingSource(open_recording(recording))
    return simulator_source(scene, preset, seed)


def add_sim_msis_device_parser(sub) -> None:
    p = sub.add_parser("sim-msis", help="serve an emulated SeaNet imaging head (pty or TCP)", description=SIM_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    add_serve_options(p, "TCP address (default: %(default)s)")
    p.add_argument("--recording", default=None, metavar="REC", type=PathArg("in-any", "recording"),
                   help="play this recording back")
    p.add_argument("--scene", default="basin", type=PathArg("name-or-file", "scene file"),
                   help="without --recording: the simulator's scene (pool, harbour, basin "
                        "or a scene JSON; default: %(default)s)")
    p.add_argument("--preset", default="miniking", choices=("micron", "ictineu", "miniking"),
                   help="without --recording: the simulated head (its echo model; range, bins and step follow the "
                        "mtHeadCommand received; default: %(default)s)")
    p.add_argument("--seed", type=SEED, default=0, help="simulator seed (default: %(default)s)")
    p.add_argument("--no-pacing", action="store_true", help="answer at once instead of at a real head's ping rate")
    p.add_argument("--log", default=None, metavar="FILE.seanet", type=PathArg("out-file"),
                   help="also write every byte the head sends here")
    p.set_defaults(func=run_sim_msis_cmd)


def run_sim_msis_cmd(args) -> int:
    import signal
    import threading

    from pathlib import Path

    new_log = bool(args.log) and not Path(args.log).exists()
    log = open(args.log, "wb") if args.log else None
    try:
        head = _start_sim_head(args.recording, pace=not args.no_pacing, tcp_port=args.tcp, host=args.host, log=log,
                               scene=args.scene, preset=args.preset, seed=args.seed)
    except BaseException:
        if log is not None:
            log.close()
            if new_log:
                Path(args.log).unlink(missing_ok=True)     # a head that never ran leaves no log behind
        raise
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"port: {head.port}", flush=True)
    print(f"serving a SeaNet imaging head, source: {head.source.description}", flush=True)
    print(f"capture from it: ulscal msis capture --port {head.port} --range-m 30 --step-deg 0.9 --out rec.msisraw",
          flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        head.stop()
        if log is not None:
            log.close()
        print(f"stopped; {json.dumps(head.stats)}", file=sys.stderr, flush=True)
    return 0
