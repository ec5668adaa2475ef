"""`ulscal device …`: drive one scanner's functions over the wire protocol — identify, status,
laser, head moves and homing, a sensor image, the stored calibration file, the parameters —
with the client (`ulscal.protocol.client.ScannerClient`) and the link options of `ulscal scan`
(``--port sim`` runs the firmware emulator in this process, as there)."""

from __future__ import annotations

import json
import math
import re
import sys

from ulscal.cli.scan_cmd import _add_sim_options, add_link_options, start_sim_emulator
from ulscal.cli.validate import Number, PathArg
from ulscal.errors import UlscalError

DEVICE_HELP = """\
Drive one scanner: each subcommand connects (identify, protocol version check), does one thing
and closes the port. PORT is a serial device (/dev/ttyUSB0, a pty from `ulscal sim-device`), a
pyserial URL (socket://HOST:PORT, rfc2217://HOST:PORT) or `sim` (the firmware emulator in this
process; see --sim-*). Exit code 0: done; 2: bad input, no answer, or the device refused."""

#: ``set`` subcommand → (``set_params`` field, type, unit, help).
PARAMS = {
    "exposure": ("exposure_us", Number(int, 1, 2**32 - 1), "µs", "exposure time, µs"),
    "threshold": ("threshold_dn", Number(int, 1, 65535), "DN", "onboard detector threshold, DN (1..65535)"),
    "gain": ("gain_db", Number(float, 0.0, 100.0), "dB", "sensor gain, dB (0..100)"),
    "laser-power": ("laser_power_pct", Number(int, 0, 100), "%", "laser power, %% (0..100)"),
}
WAIT_S = Number(float, 0.0, 86400.0, lo_open=True)
#: A value that starts with '-' and reads as a number (``-5``, ``-1e3``, ``-inf``) is a value, not an option:
#: ``ulscal device move -5`` (no option of these commands looks like a number).
_NEG_NUMBER = re.compile(r"^-(?:\d|\.\d|inf|nan)", re.IGNORECASE)


class DeviceCommandError(UlscalError, ValueError):
    """A device command that cannot be done as asked (a move outside the sector, a calibration
    of another device …)."""


# ------------------------------------------------------------------------------- parser
def _add_link_options(p) -> None:
    add_link_options(p)
    _add_sim_options(p)


def _leaf(sub, name: str, help_: str, func, description: str | None = None):
    p = sub.add_parser(name, help=help_, description=(description or help_).replace("%%", "%"))
    if hasattr(p, "_negative_number_matcher"):
        p._negative_number_matcher = _NEG_NUMBER
    _add_link_options(p)
    p.set_defaults(func=func)
    return p


def add_device_parser(sub) -> None:
    """Register ``ulscal device …``."""
    import argparse

    p = sub.add_parser("device", help="drive one scanner: info, status, laser, move, home, grab, calibration, set",
                       description=DEVICE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter)
    ds = p.add_subparsers(title="device commands", metavar="ACTION", required=True)

    for name, what in (("info", "who the device is and the parameters in force"),
                       ("status", "the device's state, head step, temperature and error flags (reading them "
                                  "clears the latched flags)")):
        q = _leaf(ds, name, what, _run_info if name == "info" else _run_status)
        q.add_argument("--json", action="store_true", help="print JSON instead of text")

    q = _leaf(ds, "laser", "switch the laser on or off", _run_laser)
    q.add_argument("state", choices=("on", "off"), help="on or off")

    q = _leaf(ds, "move", "move the head to an angle (rounded to whole motor steps; home it first)", _run_move)
    q.add_argument("deg", metavar="DEG", type=Number(float, -360.0, 360.0),
                   help="head angle, degrees (inside the device's sector)")
    q.add_argument("--home", action="store_true", help="home the head first (and wait for it)")
    _add_wait(q)

    _add_wait(_leaf(ds, "home", "home the head (find its reference)", _run_home))

    q = _leaf(ds, "grab", "capture one full sensor image and write it as PNG (8 or 16 bit, as the device sends "
                          "it)", _run_grab)
    q.add_argument("out", metavar="FILE.png", type=PathArg("out-file", "image file"),
                   help="PNG file to write (atomically; written as PNG whatever its name)")
    q.add_argument("--laser", dest="laser_on", choices=("on", "off"), default="on",
                   help="laser state for the image (default: %(default)s)")
    q.add_argument("--exposure-us", type=Number(int, 1, 2**32 - 1), default=None,
                   help="exposure for this image, µs (default: the device's)")

    q = _leaf(ds, "get-calibration", "download the calibration file stored on the device (its serial number "
                                     "must be the device's)", _run_get_calibration)
    q.add_argument("out", metavar="FILE", type=PathArg("out-file", "calibration file"),
                   help="calibration file to write (JSON, atomically)")

    q = _leaf(ds, "put-calibration", "store a calibration file on the device (refused if it is of another "
                                     "serial number)", _run_put_calibration)
    q.add_argument("cal", metavar="FILE", type=PathArg("in-file", "calibration file", json=True),
                   help="calibration file of this device (JSON)")

    q = ds.add_parser("set", help="set one parameter of the device", description="Set one parameter of the device "
                      "(read-modify-write of its parameters); prints the value the device applied.")
    ss = q.add_subparsers(title="parameters", metavar="PARAM", required=True)
    for name, (field, typ, unit, what) in PARAMS.items():
        s = _leaf(ss, name, f"set the {what}", _run_set)
        s.add_argument("value", metavar="VALUE", type=typ, help=what)
        s.set_defaults(param=name)


def _add_wait(p) -> None:
    p.add_argument("--wait-s", type=WAIT_S, default=120.0,
                   help="how long to wait for the head to stop, s (default: %(default)s)")
    p.add_argument("--no-wait", action="store_true", help="return once the device accepted the command")


# ------------------------------------------------------------------------------- the link
class _Device:
    """Context manager: the emulator for ``--port sim`` (started, stopped at the end) and a
    connected `ScannerClient` (identified; closed at the end)."""

    def __init__(self, args):
        self.args, self.em, self.client = args, None, None

    def __enter__(self):
        from ulscal.cli.validate import check_port
        from ulscal.protocol.client import ScannerClient

        a = self.args
        _check_sim_faults(a.sim_fault)
        check_port(a.port)
        port = a.port
        try:
            if port == "sim":
                self.em = start_sim_emulator(a)
                port = self.em.port
            self.client = ScannerClient(port, baud=a.baud, address=a.address, rs485=a.rs485, timeout_s=a.timeout_s)
            self.info = self.client.connect()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        try:
            if self.client is not None:
                self.client.close()
        finally:
            if self.em is not None:
                self.em.stop()
        return False


def _check_sim_faults(specs) -> None:
    """The --sim-fault specs parse and name a fault each (checked whatever the port: not ignored)."""
    from ulscal.cli.validate import BadArgumentError
    from ulscal.sim.faults import parse_fault_specs

    for spec in specs:
        if not any(part.strip() for part in str(spec).split(",")):
            raise BadArgumentError(f"--sim-fault {spec!r}: no fault in it (see `ulscal sim-device --help`)")
    parse_fault_specs(specs)


def _flags(flags) -> list:
    from ulscal.protocol.table import ErrorFlag

    return [f.name for f in ErrorFlag if f in flags]


def _who(info) -> str:
    return f"{info.serial_number} ({info.device_profile})"


# ------------------------------------------------------------------------------- the commands
def _run_info(args) -> int:
    from dataclasses import asdict

    with _Device(args) as d:
        info, params = d.info, d.client.get_params()
    doc = {"device": {**asdict(info), "protocol_version": info.protocol_version,
                      "sector_steps": list(info.sector_steps) if info.sector_steps else None},
           "params": asdict(params)}
    if args.json:
        print(json.dumps(doc, indent=1, allow_nan=False))
        return 0
    s = info.step_deg
    sector = (f"steps {info.sector_steps[0]}..{info.sector_steps[1]} ({info.sector_steps[0] * s:.3f}° .. "
              f"{info.sector_steps[1] * s:.3f}°)" if info.sector_steps else "not reported (protocol 1.0)")
    p = params
    print(f"device:        {_who(info)}, firmware {info.firmware_version}, protocol {info.protocol_version}, "
          f"address {info.address}")
    print(f"sensor:        {info.image_width_px} × {info.image_height_px} px")
    print(f"head:          one motor step {s:.6g}°; sector {sector}")
    print(f"buffers:       holds {info.max_held_profiles} profiles; chunks of {info.max_chunk_bytes} bytes")
    print(f"parameters:    exposure {p.exposure_us} µs, gain {p.gain_db:g} dB, laser power {p.laser_power_pct} %, "
          f"threshold {p.threshold_dn} DN")
    print(f"scan:          steps {p.sector_start_step}..{p.sector_end_step} by {p.step_size_steps} "
          f"({p.n_profiles} profiles); {p.baud} baud")
    return 0


def _status_doc(st, info) -> dict:
    return {"state": st.state.name, "head_step": st.head_step, "head_deg": st.head_step * info.step_deg,
            "temperature_c": st.temperature_c, "laser_on": st.laser_on, "error_flags": _flags(st.error_flags),
            "next_profile_index": st.next_profile_index, "held_first_index": st.held_first_index,
            "held_count": st.held_count}


def _run_status(args) -> int:
    with _Device(args) as d:
        st = d.client.get_status()
        doc = {"serial_number": d.info.serial_number, **_status_doc(st, d.info)}
    if args.json:
        print(json.dumps(doc, indent=1, allow_nan=False))
        return 0
    print(f"device:        {_who(d.info)}")
    print(f"state:         {doc['state']}")
    print(f"head:          step {doc['head_step']} ({doc['head_deg']:.3f}°)")
    print(f"temperature:   {doc['temperature_c']:.2f} °C")
    print(f"laser:         {'on' if doc['laser_on'] else 'off'}")
    print(f"error flags:   {', '.join(doc['error_flags']) or 'none'}")
    print(f"profiles:      next index {doc['next_profile_index']}; holds {doc['held_count']} from index "
          f"{doc['held_first_index']}")
    return 0


def _run_laser(args) -> int:
    with _Device(args) as d:
        d.client.laser(args.state == "on")
        on = d.client.get_status().laser_on
        if on != (args.state == "on"):
            raise DeviceCommandError(f"{_who(d.info)} acknowledged `laser {args.state}` but its status says the "
                                     f"laser is {'on' if on else 'off'}")
    print(f"{_who(d.info)}: laser {'on' if on else 'off'}")
    return 0


def _wait(d, args, what: str) -> str:
    if args.no_wait:
        return f"{what} started"
    st = d.client.wait_idle(timeout_s=args.wait_s)
    return f"head at step {st.head_step} ({st.head_step * d.info.step_deg:.3f}°)"


def _run_move(args) -> int:
    with _Device(args) as d:
        info = d.info
        step = int(round(args.deg / info.step_deg))
        if info.sector_steps is not None and not info.sector_steps[0] <= step <= info.sector_steps[1]:
            lo, hi = info.sector_steps
            raise DeviceCommandError(f"move {args.deg:g}°: that is motor step {step}, outside the sector of "
                                     f"{_who(info)}, steps {lo}..{hi} ({lo * info.step_deg:.3f}° .. "
                                     f"{hi * info.step_deg:.3f}°)")
        if args.home:
            d.client.home()
            d.client.wait_idle(timeout_s=args.wait_s)
        d.client.move_to_step(step)
        said = _wait(d, args, f"move to step {step} ({step * info.step_deg:.3f}°)")
    print(f"{_who(info)}: {said}")
    return 0


def _run_home(args) -> int:
    with _Device(args) as d:
        d.client.home()
        said = _wait(d, args, "homing")
    print(f"{_who(d.info)}: {'homed; ' if not args.no_wait else ''}{said}")
    return 0


def _run_grab(args) -> int:
    import cv2

    from ulscal.io.files import atomic_write_bytes

    progress = None
    if sys.stderr.isatty():
        def progress(k, n):
            print(f"\rimage chunk {k}/{n}", end="" if k < n else "\n", file=sys.stderr, flush=True)
    with _Device(args) as d:
        img, meta = d.client.capture_image(laser_on=args.laser_on == "on", exposure_us=args.exposure_us or 0,
                                           progress=progress)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise DeviceCommandError(f"{args.out}: the image ({img.shape[1]} × {img.shape[0]}, {img.dtype}) could not "
                                 "be encoded as PNG")
    atomic_write_bytes(args.out, png.tobytes())
    print(f"wrote {args.out}: {img.shape[1]} × {img.shape[0]} px, {8 * img.dtype.itemsize} bit, head step "
          f"{meta['step']}, exposure {meta['exposure_us']:g} µs, laser {'on' if meta['laser_on'] else 'off'}")
    return 0


def _run_get_calibration(args) -> int:
    from pathlib import Path

    from ulscal.calib.calfile import CalibrationFileError, SerialNumberMismatch, read_calibration
    from ulscal.io.files import atomic_paths

    with _Device(args) as d:
        data = d.client.download_calibration()
    who = _who(d.info)
    with atomic_paths(args.out) as (tmp,):
        Path(tmp).write_bytes(data)
        try:
            cal = read_calibration(tmp)
        except CalibrationFileError as e:
            raise CalibrationFileError(str(e).replace(str(tmp), f"the calibration stored on {who}")) from None
        if cal.serial_number != d.info.serial_number:
            raise SerialNumberMismatch(f"the calibration stored on {who} belongs to device {cal.serial_number!r}: "
                                       f"not written to {args.out}; store the calibration of "
                                       f"{d.info.serial_number!r} with `ulscal device put-calibration`")
    print(f"wrote {args.out}: the calibration of {who} ({len(data)} bytes, checksum "
          f"{cal.doc['checksum']['value'][:16]}…)")
    return 0


def _run_put_calibration(args) -> int:
    from pathlib import Path

    from ulscal.calib.calfile import SerialNumberMismatch, read_calibration

    cal = read_calibration(args.cal)                  # refused before the port is opened
    data = Path(args.cal).read_bytes()
    with _Device(args) as d:
        if cal.serial_number != d.info.serial_number:
            raise SerialNumberMismatch(f"{args.cal}: this calibration belongs to device {cal.serial_number!r}, but "
                                       f"the scanner at {args.port} is {_who(d.info)}: not stored; give the "
                                       f"calibration file of {d.info.serial_number!r}")
        d.client.upload_calibration(data)
    print(f"stored {args.cal} on {_who(d.info)} ({len(data)} bytes, checksum {cal.doc['checksum']['value'][:16]}…)")
    return 0


def _run_set(args) -> int:
    field, _, unit, _ = PARAMS[args.param]
    with _Device(args) as d:
        applied = getattr(d.client.set_params(**{field: args.value}), field)
    asked = "" if math.isclose(applied, args.value, rel_tol=1e-6, abs_tol=1e-9) else f" (asked for {args.value:g}; the device applied this)"
    print(f"{_who(d.info)}: {args.param} {applied:g} {unit}{asked}")
    return 0
