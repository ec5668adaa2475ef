"""The MSIS capture file ``.msisraw``: the bytes a SeaNet head sent (and what was sent to it),
with the computer's clock, in the ``.ulsraw`` container (`ulscal.capture.rawfile`, docs/ulsraw.md).

No second format: the preamble, the record framing (sync, type, length, header CRC, payload,
payload CRC), the append-only writing, the advisory lock, the torn-tail sidecar on resume and
the reader's resynchronisation are those of ``.ulsraw``. What differs:

- the header record (type 1) has the schema ``ulscal.msisraw/1`` (`MsisCaptureHeader`): the port
  and baud rate, the head's version reply, the mtHeadCommand sent (its fields), the water and
  its sound speed, the software and the start time;
- the traffic record (type 5, `RECORD_SEANET`, which ``.ulsraw`` readers skip and count): a fixed
  part ``host_time_us i64 | direction u8 (0 from the head, 1 to the head) | 3 B pad`` and the
  bytes exactly as read from or written to the line — packets, partial packets, garbage alike, so
  that nothing the head sent is lost and the parsing can be redone;
- events (type 3) and the end record (type 4) as in ``.ulsraw``.

A record reaches the kernel in one write when `MsisRawWriter.append` returns; fsync every second
(and at events and close). A ``kill -9`` loses at most the chunk being written, which resume
moves to ``<file>.torn-<n>``.
"""

from __future__ import annotations

import json
import os
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ulscal import __version__
from ulscal.capture.rawfile import (_PREAMBLE, MAGIC, REC_END, REC_EVENT, REC_HEADER, _AppendOnlyFile, _frame,
                                    _fsync_dir, _json_bytes, _lock, _move_tail, _preamble, _records, _Source, _utc_now,
                                    _write_all)
from ulscal.msis.beams import NOMINAL_SOUND_SPEED_M_S, Beams, MsisError
from ulscal.msis.seanet import MT, HeadData, StreamParser

__all__ = ["MsisRawError", "MsisCaptureHeader", "MsisRawWriter", "read_msisraw", "read_traffic", "RECORD_SEANET",
           "SCHEMA", "SUFFIX", "FROM_HEAD", "TO_HEAD"]

SCHEMA = "ulscal.msisraw/1"
SUFFIX = ".msisraw"
RECORD_SEANET = 5
FROM_HEAD, TO_HEAD = 0, 1
_CHUNK = struct.Struct("<qB3x")
_CRC = struct.Struct("<I")


class MsisRawError(MsisError):
    """An ``.msisraw`` capture that cannot be read, created or resumed."""


@dataclass(frozen=True)
class MsisCaptureHeader:
    """What an ``.msisraw`` capture was made with (its header record, schema ``ulscal.msisraw/1``)."""

    port: str
    baud: int
    command: dict                       # the mtHeadCommand fields sent (ulscal.msis.seanet.HeadCommand)
    water: dict                         # temperature_c, salinity_psu, depth_m, sound_speed_m_s, model
    head: dict = field(default_factory=dict)     # the mtVersionData reply, if any
    mounting: str | None = None
    software: str = __version__
    created_utc: str = ""

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "port": self.port, "baud": int(self.baud), "command": self.command,
                "water": self.water, "head": self.head, "mounting": self.mounting, "software": self.software,
                "created_utc": self.created_utc or _utc_now()}

    @classmethod
    def from_dict(cls, d: dict, path="") -> "MsisCaptureHeader":
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise MsisRawError(f"{path}: not an MSIS capture (header schema {d.get('schema') if isinstance(d, dict) else None!r}, "
                               f"expected {SCHEMA!r}; a laser capture is read by 'ulscal convert')")
        try:
            return cls(port=str(d["port"]), baud=int(d["baud"]), command=dict(d["command"]), water=dict(d["water"]),
                       head=dict(d.get("head") or {}), mounting=d.get("mounting"), software=str(d.get("software", "")),
                       created_utc=str(d.get("created_utc", "")))
        except (KeyError, TypeError, ValueError) as e:
            raise MsisRawError(f"{path}: damaged MSIS capture header ({e})") from None

    def mismatches(self, other: "MsisCaptureHeader") -> dict:
        """The settings that make ``other`` another capture (the command and the water)."""
        out = {}
        for k in ("command", "water"):
            if getattr(self, k) != getattr(other, k):
                out[k] = (getattr(self, k), getattr(other, k))
        return out


def _walk(path: Path):
    """Records of a file: yields ``(kind, offset, payload_or_info)``; checks the preamble."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        pre = f.read(_PREAMBLE.size)
        if len(pre) < _PREAMBLE.size or pre[:8] != MAGIC:
            raise MsisRawError(f"{path}: not an .msisraw capture (no ULSRAW preamble)")
        if zlib.crc32(pre[:12]) != _CRC.unpack_from(pre, 12)[0]:
            raise MsisRawError(f"{path}: the capture's preamble is damaged")
        yield from _records(_Source(f, size), _PREAMBLE.size)


@dataclass
class Traffic:
    """What a capture holds: header, traffic chunks, events, damage."""

    header: MsisCaptureHeader | None
    time_us: np.ndarray
    direction: np.ndarray
    chunks: list
    events: list
    damaged: list
    torn_bytes: int
    good_end: int
    ended: bool


def read_traffic(path) -> Traffic:
    """Read every intact record of a capture (damaged regions are listed, not fatal)."""
    path = Path(path)
    if not path.exists():
        raise MsisRawError(f"{path}: no such capture")
    header, t, d, chunks, events, damaged = None, [], [], [], [], []
    torn, good_end, ended = 0, _PREAMBLE.size, False
    for kind, off, info in _walk(path):
        if kind == "record":
            rtype, payload, end = info
            good_end = end
            if rtype == REC_HEADER and header is None:
                header = MsisCaptureHeader.from_dict(json.loads(payload), path)
            elif rtype == RECORD_SEANET and len(payload) >= _CHUNK.size:
                tu, dr = _CHUNK.unpack_from(payload, 0)
                t.append(tu)
                d.append(dr)
                chunks.append(payload[_CHUNK.size:])
            elif rtype == REC_EVENT:
                events.append(json.loads(payload))
            elif rtype == REC_END:
                ended = True
        elif kind == "damaged":
            damaged.append((off, info[0], info[1]))
        else:
            torn = info[0]
    return Traffic(header, np.asarray(t, np.int64), np.asarray(d, np.int8), chunks, events, damaged, torn, good_end,
                   ended)


def read_msisraw(path, *, mounting: str | None = None, sound_speed_m_s: float | None = None) -> Beams:
    """The beams of a capture: the head's bytes re-parsed (`ulscal.msis.seanet.StreamParser`),
    each mtHeadData timed by the chunk that completed it, ranged with the header's sound speed
    (or ``sound_speed_m_s``).

    Raises
    ------
    MsisRawError
        Not a capture, no header, or no beam in it.
    """
    from ulscal.msis.seanet_beams import beams_from_head_data

    path = Path(path)
    tr = read_traffic(path)
    if tr.header is None:
        raise MsisRawError(f"{path}: the capture has no intact header: it cannot be read as beams")
    sp = StreamParser()
    msgs, times = [], []
    tu = 0
    for tu, dr, chunk in zip(tr.time_us, tr.direction, tr.chunks):
        if dr == FROM_HEAD:
            _collect(sp.feed(chunk), tu, msgs, times)
    _collect(sp.finish(), tu, msgs, times)
    if not msgs:
        raise MsisRawError(f"{path}: {len(tr.chunks)} traffic records but no beam (mtHeadData) in them")
    c = sound_speed_m_s or tr.header.water.get("sound_speed_m_s") or NOMINAL_SOUND_SPEED_M_S
    return beams_from_head_data(msgs, np.maximum.accumulate(np.asarray(times)), sound_speed_m_s=float(c),
                                mounting=mounting or tr.header.mounting, source=str(path))


def _collect(packets, time_us, msgs, times) -> None:
    for p in packets:
        if p.msg_type == MT["mtHeadData"]:
            msgs.append(HeadData.from_packet(p))
            times.append(time_us * 1e-6)


class MsisRawWriter(_AppendOnlyFile):
    """Append-only writer of an ``.msisraw`` capture (`create`, `resume`, `open`)."""

    def __init__(self, path: Path, fd: int, header: MsisCaptureHeader):
        self.path, self.header, self._fd = path, header, fd
        self._last_sync = time.monotonic()
        self.chunks = 0
        self.resumed: Traffic | None = None
        self.torn_sidecar: Path | None = None

    @classmethod
    def create(cls, path, header: MsisCaptureHeader) -> "MsisRawWriter":
        path = Path(path)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError:
            raise MsisRawError(f"{path} exists: resume it or choose another name") from None
        _lock(fd, path)
        w = cls(path, fd, header)
        w._write(_preamble() + _frame(REC_HEADER, _json_bytes(header.to_dict())))
        w.sync()
        _fsync_dir(path)
        return w

    @classmethod
    def resume(cls, path, *, expect: MsisCaptureHeader | None = None) -> "MsisRawWriter":
        """Re-open for appending: every complete record is kept, a torn tail is moved to
        ``<file>.torn-<n>``, the header must match ``expect`` (command and water), a ``resume``
        event is written."""
        path = Path(path)
        tr = read_traffic(path)
        if tr.header is None:
            raise MsisRawError(f"{path}: no intact header: it cannot be resumed; start a new capture")
        if expect is not None:
            diffs = tr.header.mismatches(expect)
            if diffs:
                raise MsisRawError(f"{path}: this capture was made with other settings ({', '.join(diffs)} differ); "
                                   "resume with the same settings or start a new file")
        fd = os.open(path, os.O_RDWR | os.O_APPEND)
        _lock(fd, path)
        side = None
        size = os.fstat(fd).st_size
        if tr.good_end < size:
            side = _move_tail(fd, path, tr.good_end, size)
        w = cls(path, fd, tr.header)
        w.resumed, w.torn_sidecar = tr, side
        w.chunks = len(tr.chunks)
        w.add_event("resume", "capture resumed", chunks=len(tr.chunks), torn_bytes=tr.torn_bytes,
                    torn_sidecar=str(side) if side else None, damaged_regions=len(tr.damaged))
        return w

    @classmethod
    def open(cls, path, header: MsisCaptureHeader) -> "MsisRawWriter":
        return cls.resume(path, expect=header) if Path(path).exists() else cls.create(path, header)

    def _write(self, data: bytes) -> None:
        if self._fd is None:
            raise MsisRawError(f"{self.path}: the capture writer is closed")
        _write_all(self._fd, data)

    def append(self, data: bytes, *, direction: int = FROM_HEAD, time_us: int | None = None) -> None:
        """Record bytes read from (``FROM_HEAD``) or written to (``TO_HEAD``) the line."""
        if not data:
            return
        tu = int(time.time() * 1e6) if time_us is None else int(time_us)
        self._write(_frame(RECORD_SEANET, _CHUNK.pack(tu, direction) + bytes(data)))
        self.chunks += 1
        if time.monotonic() - self._last_sync >= 1.0:
            self.sync()

    def add_event(self, kind: str, message: str = "", **data) -> None:
        self._write(_frame(REC_EVENT, _json_bytes({"kind": kind, "message": message, "utc": _utc_now("milliseconds"),
                                                   "data": data})))
        self.sync()

    def sync(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)
            self._last_sync = time.monotonic()

    def finish(self, **data) -> None:
        self._write(_frame(REC_END, _json_bytes({"complete": True, "chunks": self.chunks, "utc": _utc_now("milliseconds"),
                                                 **data})))
        self.close()
