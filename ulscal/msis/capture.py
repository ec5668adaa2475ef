"""Capture from a SeaNet imaging head over a serial line (pyserial: a device path or a URL such as
``socket://host:port``) into an ``.msisraw`` file (`ulscal.msis.capture_file`).

The session: open the port, ask for the head's version (mtSendVersion) and wait for it to speak
(mtVersionData or mtAlive), send the settings (mtHeadCommand), then ask for beams one at a time
(mtSendData → mtHeadData), re-asking after a silence. Every byte read and written is recorded
as it comes, with the computer's clock, before it is parsed: nothing the head sent is lost, and
a capture killed at any point resumes (``open`` on an existing file) with its beams intact.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

from ulscal.msis.beams import MsisError
from ulscal.msis.capture_file import FROM_HEAD, TO_HEAD, MsisCaptureHeader, MsisRawWriter
from ulscal.msis.seanet import (MT, UNITS_PER_TURN, HeadCommand, HeadData, StreamParser, VersionData, message_to_dict,
                                send_data, send_version)

__all__ = ["MsisCaptureError", "HeadSilentError", "HeadStoppedError", "CaptureSettings", "run_capture"]


class MsisCaptureError(MsisError):
    """The capture cannot start or go on (port, head, settings)."""


class HeadSilentError(MsisCaptureError):
    """No SeaNet packet from the head: wrong port, wrong baud rate, or the head is off."""


class HeadStoppedError(MsisCaptureError):
    """The head stopped answering in the middle of a capture (what was captured is kept)."""


@dataclasses.dataclass(frozen=True)
class CaptureSettings:
    """What to ask the head for.

    Attributes
    ----------
    range_m : float
    step_deg : float
        Motor step between pings, degrees (rounded to whole 1/16 gradian: 0.05625°).
    n_bins : int
    sector_deg : (float, float) or None
        Left and right limits, degrees from ahead (clockwise positive); None: continuous.
    bits : int
    gain : int
        Initial gain 0..210.
    """

    range_m: float
    step_deg: float
    n_bins: int = 200
    sector_deg: tuple | None = None
    bits: int = 8
    gain: int = 84

    def command(self) -> HeadCommand:
        units = self.step_deg * UNITS_PER_TURN / 360.0
        step = int(round(units))
        if not 1 <= step <= 255 or abs(units - step) > 1e-6 * max(1.0, units):
            raise MsisCaptureError(f"--step-deg {self.step_deg}: a SeaNet head steps in 1/16 gradian (0.05625°); use "
                                   f"a multiple such as {max(1, step) * 360.0 / UNITS_PER_TURN:g}° (1..255 units)")
        if not (math.isfinite(self.range_m) and 0.1 <= self.range_m <= 1000):
            raise MsisCaptureError(f"--range-m {self.range_m}: give a range of 0.1 to 1000 m")
        sector = None
        if self.sector_deg is not None:
            a, b = self.sector_deg
            sector = tuple(int(round((UNITS_PER_TURN // 2 + v * UNITS_PER_TURN / 360.0))) % UNITS_PER_TURN
                           for v in (a, b))
        return HeadCommand.for_scan(range_m=self.range_m, n_bins=self.n_bins, step_units=step, sector_units=sector,
                                    bits=self.bits, gain=self.gain)


def _open_port(port: str, baud: int):
    import serial

    try:
        return serial.serial_for_url(port, baudrate=baud, timeout=0.05, write_timeout=2.0)
    except (serial.SerialException, ValueError, OSError) as e:
        raise MsisCaptureError(f"cannot open {port}: {e}; check the device path (ls /dev/ttyUSB*) or the URL") from None


class _HeadLink:
    """The serial line to the head, every byte recorded in the capture file before it is parsed.

    Parameters
    ----------
    ser : serial.Serial
        The open port.
    writer : MsisRawWriter
        The capture file.
    parser : StreamParser
    got : dict
        Updated as packets arrive: ``beams`` (mtHeadData count), ``last`` (the last `HeadData`),
        ``alive`` (mtAlive count), ``version`` (the mtVersionData as a dict, or None).
    """

    def __init__(self, ser, writer: MsisRawWriter, parser: StreamParser, got: dict):
        self.ser, self.writer, self.parser, self.got = ser, writer, parser, got

    def send(self, data: bytes) -> None:
        """Record ``data`` as sent to the head, then write it to the port."""
        self.writer.append(data, direction=TO_HEAD)
        self.ser.write(data)

    def pump(self, until_s: float, want) -> bool:
        """Read and record until ``want(packet)`` is true or time runs out (``time.monotonic()`` s)."""
        got = self.got
        while time.monotonic() < until_s:
            data = self.ser.read(1)               # waits at most the port's timeout (50 ms)
            if not data:
                continue
            data += self.ser.read(self.ser.in_waiting)
            self.writer.append(data, direction=FROM_HEAD)
            hit = False
            for p in self.parser.feed(data):
                if p.msg_type == MT["mtHeadData"]:
                    got["beams"] += 1
                    got["last"] = HeadData.from_packet(p)
                elif p.msg_type == MT["mtAlive"]:
                    got["alive"] += 1
                elif p.msg_type == MT["mtVersionData"]:
                    got["version"] = message_to_dict(VersionData.from_packet(p))
                hit = hit or want(p)
            if hit:
                return True
        return False


def _check_out(out: Path) -> None:
    """Refuse an ``--out`` that is a folder or whose folder does not exist."""
    if out.exists() and out.is_dir():
        raise MsisCaptureError(f"--out {out} is a folder; give a .msisraw file name")
    if not out.parent.is_dir():
        raise MsisCaptureError(f"the folder of --out ({out.parent}) does not exist: create it first")


def _wake_head(link: _HeadLink, port: str, baud: int, answer_timeout_s: float) -> None:
    """Ask for the head's version and wait up to ``answer_timeout_s`` (s) for mtVersionData or mtAlive.

    Raises
    ------
    HeadSilentError
        Nothing, or only garbage (a wrong baud rate), came back.
    """
    link.send(send_version())
    if not link.pump(time.monotonic() + answer_timeout_s,
                     lambda p: p.msg_type in (MT["mtVersionData"], MT["mtAlive"])):
        parser = link.parser
        if parser.skipped_bytes:
            why = (f"{parser.skipped_bytes} bytes arrived but not one SeaNet packet: the baud rate is wrong "
                   f"(--baud {baud}; SeaNet heads default to 115200 on RS-232) or the port is not a SeaNet head")
        else:
            why = f"nothing arrived in {answer_timeout_s:g} s: check the port, the cable, the head's power"
        raise HeadSilentError(f"no SeaNet head answered on {port}: {why}")


def _request_beams(link: _HeadLink, port: str, out: Path, beams: int | None, revolutions: float | None,
                   duration_s: float | None, progress) -> int:
    """Ask for beams one at a time until ``beams`` / ``revolutions`` (turns of head travel) /
    ``duration_s`` (s), the first reached; returns the number of new beams.

    Raises
    ------
    HeadStoppedError
        5 requests in a row unanswered (2 s each).
    """
    got = link.got
    t0 = time.monotonic()
    travel = 0
    last_bearing = None
    misses = 0
    n_new = 0
    while True:
        if beams is not None and n_new >= beams:
            break
        if revolutions is not None and travel >= revolutions * UNITS_PER_TURN:
            break
        if duration_s is not None and time.monotonic() - t0 >= duration_s:
            break
        before = got["beams"]
        link.send(send_data(int(time.time() * 1000) & 0xFFFFFFFF))
        if not link.pump(time.monotonic() + 2.0, lambda p: p.msg_type == MT["mtHeadData"]):
            misses += 1
            if misses >= 5:
                raise HeadStoppedError(f"the head stopped answering on {port} (5 requests in a row unanswered); "
                                       f"{n_new} beams captured are kept in {out}: run the same command again to "
                                       "resume")
            continue
        misses = 0
        n_new += got["beams"] - before
        b = got["last"].bearing
        if last_bearing is not None:
            d = (b - last_bearing) % UNITS_PER_TURN
            travel += min(d, UNITS_PER_TURN - d)
        last_bearing = b
        if progress is not None:
            progress(n_new)
    return n_new


def run_capture(port: str, out, settings: CaptureSettings, *, baud: int = 115200, beams: int | None = None,
                revolutions: float | None = None, duration_s: float | None = None, water: dict | None = None,
                mounting: str | None = None, answer_timeout_s: float = 5.0, progress=None) -> dict:
    """Capture beams until ``beams`` / ``revolutions`` / ``duration_s`` (the first reached),
    or Ctrl-C / SIGTERM (KeyboardInterrupt: the capture is closed cleanly and re-raised).

    ``out`` is created, or resumed if it exists (same settings). Returns a summary dict.

    Raises
    ------
    HeadSilentError
        Nothing, or only garbage, came back within ``answer_timeout_s`` (a new file is removed:
        it held no beam).
    HeadStoppedError
        The head stops answering mid-capture (the capture is kept: resume it).
    MsisCaptureError
        Port or settings.
    """
    cmd = settings.command()
    out = Path(out)
    _check_out(out)
    ser = _open_port(port, baud)
    new_file = not out.exists()
    parser = StreamParser()
    got = {"beams": 0, "alive": 0, "version": None}
    writer = None
    try:
        header = MsisCaptureHeader(port=port, baud=baud, command=dataclasses.asdict(cmd), water=dict(water or {}),
                                   mounting=mounting)
        writer = MsisRawWriter.open(out, header)
        start_beams = _beams_already(writer)
        link = _HeadLink(ser, writer, parser, got)
        _wake_head(link, port, baud, answer_timeout_s)
        writer.add_event("head", "the head answered", version=got["version"], alive=got["alive"])
        link.send(cmd.encode())
        n_new = _request_beams(link, port, out, beams, revolutions, duration_s, progress)
        writer.finish(beams=start_beams + n_new)
        summary = {"out": str(out), "beams_new": n_new, "beams_total": start_beams + n_new,
                   "resumed": not new_file, "torn_sidecar": str(writer.torn_sidecar) if writer.torn_sidecar else None,
                   "parser": parser.counters(), "version": got["version"]}
        writer = None
        return summary
    except HeadSilentError:
        if writer is not None:
            writer.close()
            writer = None
            if new_file:
                out.unlink(missing_ok=True)
        raise
    except KeyboardInterrupt:
        if writer is not None:
            writer.add_event("interrupted", "capture interrupted", beams=got["beams"])
            writer.close()
            writer = None
        raise
    finally:
        if writer is not None:
            writer.close()
        ser.close()


def _beams_already(writer: MsisRawWriter) -> int:
    if writer.resumed is None:
        return 0
    sp = StreamParser()
    n = 0
    for d, chunk in zip(writer.resumed.direction, writer.resumed.chunks):
        if d == FROM_HEAD:
            n += sum(p.msg_type == MT["mtHeadData"] for p in sp.feed(chunk))
    return n
