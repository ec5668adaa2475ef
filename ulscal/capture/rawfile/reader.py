"""The reader layer of a ``.ulsraw`` capture: buffered access and record scanning with
resynchronisation (`_Source`, `_probe`, `_records`, `_walk`), what a file holds
(`CaptureSummary`, `DamagedRegion`) and the readers (`iter_profiles` / `ProfileStream`,
`summarize`, `read_header`, `is_capture_file`).

The format reference and the reader's guarantees are in the docstring of `ulscal.capture.rawfile`.
"""

from __future__ import annotations

import json
import os
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Literal, cast

from ulscal.capture.errors import CaptureDamageWarning, RawCaptureError, RawCaptureFormatError
from ulscal.capture.rawfile.codec import (_FRAME, _FRAME_OVERHEAD, _MAX_PAYLOAD, _RECORD_NAMES, REC_END, REC_EVENT,
                                          REC_HEADER, REC_PROFILE, SYNC, _decode_profile, _Undecodable)
from ulscal.capture.rawfile.header import _CRC, _PREAMBLE, FORMAT_VERSION, MAGIC, CaptureHeader, _preamble
from ulscal.io.files import to_plain

if TYPE_CHECKING:
    from collections.abc import Generator, Iterable, Iterator

    from _typeshed import StrPath

    from ulscal.protocol.profile import ProfileRecord

    #: An intact record: ``(record type, payload, offset just after it)``.
    _Record = tuple[int, bytes, int]
    #: What `ProfileStream` yields: a `ProfileRecord`, or a list of them (``chunk_profiles``).
    _StreamItem = ProfileRecord | list[ProfileRecord]


__all__ = ["DamagedRegion", "CaptureSummary", "ProfileStream", "read_header", "iter_profiles", "summarize",
           "is_capture_file"]


def _short(checksum: str | None) -> str:
    """A calibration checksum as a message shows it: its first 12 hex digits, or "none" (a capture
    may carry no calibration checksum)."""
    return f"{checksum[:12]}…" if checksum else "none"

_READ_BLOCK = 1 << 20


# =============================================================================== scanning
@dataclass(frozen=True)
class DamagedRegion:
    """Bytes of a capture that were skipped because they are not an intact record.

    Attributes
    ----------
    offset : int
        Byte offset of the first skipped byte.
    nbytes : int
        Number of bytes skipped (up to the next intact record).
    reason : str
        ``bad_sync`` (no sync marker), ``header_crc``, ``payload_crc``, ``bad_length``,
        ``truncated`` (claims to extend past the next intact record / the end),
        ``preamble_crc`` or ``undecodable: …`` (intact CRC, invalid content).
    """

    offset: int
    nbytes: int
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"offset": self.offset, "nbytes": self.nbytes, "reason": self.reason}


class _Source:
    """Buffered random access to the first ``size`` bytes of a file (one 1 MiB window)."""

    def __init__(self, f: BinaryIO, size: int, block: int = _READ_BLOCK) -> None:
        self.f, self.size, self.block = f, size, block
        self.buf, self.off = b"", 0

    def read(self, off: int, n: int) -> bytes:
        n = max(0, min(n, self.size - off))
        if not (self.off <= off and off + n <= self.off + len(self.buf)):
            self.f.seek(off)
            self.buf = self.f.read(min(max(n, self.block), self.size - off))
            self.off = off
        i = off - self.off
        return self.buf[i:i + n]

    def find(self, pattern: bytes, start: int) -> int:
        pos, k = start, len(pattern)
        while pos + k <= self.size:
            chunk = self.read(pos, self.block + k - 1)
            i = chunk.find(pattern)
            if i >= 0:
                return pos + i
            pos += max(1, len(chunk) - (k - 1))
        return -1


def _probe(src: _Source, off: int) -> tuple[str, _Record | None]:
    """``(status, (rtype, payload, end))`` of the record starting at ``off``."""
    h = src.read(off, _FRAME.size)
    if len(h) < _FRAME.size:
        return "truncated", None
    sync, rtype, _flags, _res, n, hcrc = _FRAME.unpack(h)
    if sync != SYNC:
        return "bad_sync", None
    if zlib.crc32(h[:12]) != hcrc:
        return "header_crc", None
    if n > _MAX_PAYLOAD:
        return "bad_length", None
    end = off + _FRAME_OVERHEAD + n
    if end > src.size:
        return "truncated", None
    body = src.read(off + _FRAME.size, n + _CRC.size)
    if zlib.crc32(body[:n]) != _CRC.unpack_from(body, n)[0]:
        return "payload_crc", None
    return "ok", (rtype, body[:n], end)


def _records(src: _Source, start: int) -> Iterator[tuple[str, int, _Record | tuple[int, str]]]:
    """Yield ``("record", offset, (rtype, payload, end))``, ``("damaged", offset, nbytes,
    reason)`` and, last, possibly ``("torn", offset, nbytes, reason)``."""
    pos = start
    while pos < src.size:
        status, rec = _probe(src, pos)
        if rec is not None:  # status "ok"
            yield "record", pos, rec
            pos = rec[2]
            continue
        q = src.find(SYNC, pos + 1)
        while q >= 0 and _probe(src, q)[0] != "ok":
            q = src.find(SYNC, q + 1)
        if q < 0:
            yield "torn", pos, (src.size - pos, status)
            return
        yield "damaged", pos, (q - pos, status)
        pos = q


@dataclass
class CaptureSummary:
    """What a capture file holds, and what was skipped (filled by `summarize`, by a
    `ProfileStream` as it reads, and by `RawCaptureWriter.resume`).

    Attributes
    ----------
    path : str
    file_bytes : int
        Size of the file when it was read.
    format_version : int or None
    header : CaptureHeader or None
        None if the header record is missing or damaged.
    n_profiles : int
        Profiles read (each index once).
    indices : frozenset of int
        Their indices.
    duplicates : list of int
        Indices met again after their first record (not yielded again).
    events : list of dict
        The event records, in file order (``kind``, ``message``, ``utc``, ``data`` …).
    end : dict or None
        The last end record.
    ended : bool
        The last intact record is an end record.
    damaged : list of DamagedRegion
        Skipped regions before the last intact record.
    torn_bytes : int
        Bytes after the last intact record (a torn tail).
    good_end : int
        Offset just after the last intact record (where a resumed capture continues).
    unknown_records : int
        Intact records of an unknown type (from a newer writer), skipped.
    problems : list of str
        Human-readable notes on everything above that is not normal.
    finished : bool
        The whole file was read (False while a stream is still reading).
    torn_sidecar : str or None
        Where `RawCaptureWriter.resume` moved the torn tail.
    """

    path: str
    file_bytes: int = 0
    format_version: int | None = None
    header: CaptureHeader | None = None
    n_profiles: int = 0
    indices: frozenset[int] = frozenset()
    duplicates: list[int] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    ended: bool = False
    damaged: list[DamagedRegion] = field(default_factory=list)
    torn_bytes: int = 0
    good_end: int = 0
    unknown_records: int = 0
    problems: list[str] = field(default_factory=list)
    finished: bool = False
    torn_sidecar: str | None = None

    @property
    def next_index(self) -> int:
        """One past the highest index present (0 if none): the next profile to request."""
        return max(self.indices) + 1 if self.indices else 0

    @property
    def missing(self) -> list[int]:
        """Planned indices (``0 … plan.n_profiles − 1``) that are absent, ascending; without a
        header, the absent indices below `next_index`."""
        n = self.header.plan.n_profiles if self.header is not None else self.next_index
        return sorted(set(range(n)) - self.indices)

    @property
    def gaps(self) -> list[int]:
        """Absent indices below `next_index` (holes in what was captured), ascending."""
        return sorted(set(range(self.next_index)) - self.indices)

    @property
    def beyond_plan(self) -> list[int]:
        """Indices present at or beyond the planned count."""
        if self.header is None:
            return []
        return sorted(i for i in self.indices if i >= self.header.plan.n_profiles)

    @property
    def intact(self) -> bool:
        """No damaged region, no torn tail, no duplicate, a header."""
        return not (self.damaged or self.torn_bytes or self.duplicates) and self.header is not None

    @property
    def complete(self) -> bool:
        """Ended by an end record that says complete, and no planned profile missing."""
        return bool(self.ended and self.end and self.end.get("complete")) and not self.missing

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able report (indices as counts and ranges, not listed one by one)."""
        doc: dict[str, Any] = to_plain({
            "path": self.path, "file_bytes": self.file_bytes, "format_version": self.format_version,
            "header": self.header.to_dict() if self.header is not None else None,
            "n_profiles": self.n_profiles, "n_planned": self.header.plan.n_profiles if self.header else None,
            "next_index": self.next_index, "missing": _ranges(self.missing), "n_missing": len(self.missing),
            "gaps": _ranges(self.gaps), "duplicates": sorted(set(self.duplicates)), "n_events": len(self.events),
            "end": self.end, "complete": self.complete, "damaged": [d.to_dict() for d in self.damaged],
            "torn_bytes": self.torn_bytes, "good_end": self.good_end, "unknown_records": self.unknown_records,
            "problems": list(self.problems), "torn_sidecar": self.torn_sidecar,
        })
        return doc

    def describe(self) -> str:
        """One line per fact, for people."""
        h = self.header
        lines = [f"{self.path}: {self.file_bytes} bytes, format {self.format_version}"]
        if h is not None:
            lines.append(f"device {h.serial_number} ({h.device_name}), calibration "
                         f"{(h.calibration_checksum or 'none')[:16]}…, water {h.temperature_c} °C / {h.salinity_psu} PSU")
            lines.append(f"profiles {self.n_profiles} of {h.plan.n_profiles} planned, missing {len(self.missing)}, "
                         f"next index {self.next_index}")
        else:
            lines.append(f"no intact header; profiles {self.n_profiles}, next index {self.next_index}")
        lines.append(f"events {len(self.events)}, {'complete' if self.complete else 'not complete'}")
        lines.extend(self.problems)
        return "\n".join(lines)


def _ranges(idx: Iterable[int]) -> list[list[int]]:
    """[[first, last], …] runs of consecutive integers."""
    out: list[list[int]] = []
    for i in idx:
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


def _walk(f: BinaryIO, size: int, summary: CaptureSummary, *, decode: bool,
          warn: bool) -> Iterator[ProfileRecord | int]:
    """Read a capture, filling ``summary``; yield ProfileRecords (``decode``) or indices."""
    path = summary.path
    summary.file_bytes = size

    def damaged(off: int, n: int, reason: str) -> None:
        summary.damaged.append(DamagedRegion(off, n, reason))
        msg = f"{path}: {n} damaged bytes at offset {off} ({reason}) skipped; reading resumes after them"
        summary.problems.append(msg)
        if warn:
            warnings.warn(msg, CaptureDamageWarning, stacklevel=3)

    pre = f.read(_PREAMBLE.size)
    if len(pre) < _PREAMBLE.size:
        if _preamble().startswith(pre):
            summary.torn_bytes = len(pre)
            if pre:
                summary.problems.append(f"{path}: only {len(pre)} bytes: the capture was interrupted while it "
                                        "was being created (nothing was captured)")
            summary.indices = frozenset()
            summary.finished = True
            return
        raise RawCaptureFormatError(f"{path}: not a .ulsraw capture (it starts with {pre[:8]!r})")
    magic, version, _flags, crc = _PREAMBLE.unpack(pre)
    if magic != MAGIC:
        raise RawCaptureFormatError(f"{path}: not a .ulsraw capture (it starts with {pre[:8]!r}, expected {MAGIC!r})")
    if zlib.crc32(pre[:12]) != crc:
        damaged(0, _PREAMBLE.size, "preamble_crc")
        version = FORMAT_VERSION
    elif version != FORMAT_VERSION:
        raise RawCaptureFormatError(f"{path}: format version {version}; this ulscal reads version {FORMAT_VERSION}: "
                                    "use a newer ulscal")
    summary.format_version = version
    summary.good_end = _PREAMBLE.size
    seen: set[Any] = set()
    first = True
    try:
        for kind, off, info in _records(_Source(f, size), _PREAMBLE.size):
            if kind == "damaged":
                damaged(off, *cast("tuple[int, str]", info))
                first = False
                continue
            if kind == "torn":
                info = cast("tuple[int, str]", info)
                summary.torn_bytes = info[0]
                msg = (f"{path}: torn tail of {info[0]} bytes at offset {off} ({info[1]}) after the last complete "
                       "record, not read")
                summary.problems.append(msg)
                if warn:
                    warnings.warn(msg, CaptureDamageWarning, stacklevel=3)
                break
            rtype, payload, end = cast("_Record", info)  # kind "record"
            summary.good_end = end
            summary.ended = rtype == REC_END
            was_first, first = first, False
            if was_first and rtype != REC_HEADER:
                summary.problems.append(f"{path}: the first record is a {_RECORD_NAMES.get(rtype, 'unknown')} record, "
                                        "not the header")
            if rtype == REC_HEADER:
                if was_first:
                    try:
                        summary.header = CaptureHeader.from_dict(json.loads(payload.decode("ascii")))
                    except (UnicodeDecodeError, json.JSONDecodeError) as e:
                        raise RawCaptureFormatError(f"{path}: the header record is not JSON: {e}") from None
                    except RawCaptureFormatError as e:
                        raise RawCaptureFormatError(f"{path}: {e}") from None
                else:
                    # a writer never writes a second header: this is two captures in one file
                    # (e.g. concatenated with cat), whose profiles must not be merged
                    other = ""
                    try:
                        h2 = CaptureHeader.from_dict(json.loads(payload.decode("ascii")))
                        h1 = summary.header
                        other = (f" (the first of {h1.serial_number}, calibration {_short(h1.calibration_checksum)}; "
                                 f"the second of {h2.serial_number}, calibration {_short(h2.calibration_checksum)})"
                                 if h1 is not None else "")
                    except (UnicodeDecodeError, json.JSONDecodeError, RawCaptureFormatError):
                        pass
                    start = max(0, off - _PREAMBLE.size)
                    raise RawCaptureFormatError(
                        f"{path}: two captures in one file: a second header at byte {off}{other}; their profiles "
                        f"cannot be converted as one scan: split the file at byte {start} (e.g. head -c {start}) "
                        "and convert each part with its own calibration")
            elif rtype == REC_PROFILE:
                if len(payload) < 8:
                    damaged(off, end - off, "undecodable: short profile")
                    continue
                idx = struct.unpack_from("<q", payload, 0)[0]
                if idx in seen:
                    summary.duplicates.append(idx)
                    summary.problems.append(f"{path}: profile {idx} stored again at offset {off}: the first one is used")
                    continue
                if decode:
                    try:
                        item = _decode_profile(payload)
                    except _Undecodable as e:
                        damaged(off, end - off, f"undecodable: {e}")
                        continue
                else:
                    item = idx
                seen.add(idx)
                summary.n_profiles += 1
                yield item
            elif rtype in (REC_EVENT, REC_END):
                try:
                    doc = json.loads(payload.decode("ascii"))
                except (UnicodeDecodeError, json.JSONDecodeError) as e:
                    damaged(off, end - off, f"undecodable: {_RECORD_NAMES[rtype]} record is not JSON ({e.__class__.__name__})")
                    continue
                if rtype == REC_EVENT:
                    summary.events.append(doc)
                else:
                    summary.end = doc
            else:
                summary.unknown_records += 1
        if summary.header is None and size > _PREAMBLE.size:
            summary.problems.append(f"{path}: no intact header record: device, calibration and water are unknown")
    finally:
        summary.indices = frozenset(seen)
    summary.finished = True


# =============================================================================== reading
class ProfileStream:
    """The profiles of a capture, read as they are consumed (see `iter_profiles`).

    Iterate once. ``summary`` (`CaptureSummary`) is filled while reading and complete when the
    iteration ends (``summary.finished``); ``header`` is available after the first item.
    Usable as a context manager (closes the file if the iteration is abandoned).
    """

    def __init__(self, path: StrPath, chunk_profiles: int | None = None) -> None:
        if chunk_profiles is not None and (isinstance(chunk_profiles, bool) or not isinstance(chunk_profiles, int)
                                           or chunk_profiles < 1):
            raise ValueError(f"chunk_profiles must be None or an integer ≥ 1; got {chunk_profiles!r}")
        self.path = Path(path)
        self.chunk_profiles = chunk_profiles
        self.summary = CaptureSummary(str(self.path))
        self._gen: Generator[_StreamItem, None, None] | None = None

    @property
    def header(self) -> CaptureHeader | None:
        return self.summary.header

    def __iter__(self) -> Iterator[_StreamItem]:
        if self._gen is not None:
            raise RawCaptureError(f"{self.path}: a ProfileStream can be iterated once; call iter_profiles again")
        self._gen = self._generate()
        return self._gen

    def _generate(self) -> Generator[_StreamItem, None, None]:
        try:
            f = open(self.path, "rb")
        except FileNotFoundError:
            raise RawCaptureError(f"{self.path}: no such capture file") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            walk = cast("Iterator[ProfileRecord]", _walk(f, size, self.summary, decode=True, warn=True))  # decoded
            n = self.chunk_profiles
            if n is None:
                yield from walk
                return
            chunk: list[ProfileRecord] = []
            for rec in walk:
                chunk.append(rec)
                if len(chunk) == n:
                    yield chunk
                    chunk = []
            if chunk:
                yield chunk

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()

    def __enter__(self) -> ProfileStream:
        return self

    def __exit__(self, *exc: object) -> Literal[False]:
        self.close()
        return False


def iter_profiles(path: StrPath, *, chunk_profiles: int | None = None) -> ProfileStream:
    """Stream the profiles of a capture with flat memory.

    Parameters
    ----------
    path : path
    chunk_profiles : int, optional
        None: yield one `ProfileRecord` at a time; N ≥ 1: yield lists of up to N records.

    Returns
    -------
    ProfileStream
        Iterable once; its ``summary`` tells what was read, skipped (damaged regions,
        duplicates) and discarded (``torn_bytes``) once the iteration has ended. Damage also
        issues a `CaptureDamageWarning`. Records come in file order, each index once.

    Raises
    ------
    RawCaptureFormatError
        Not a capture file, or a format version this ulscal cannot read (on first iteration).
    """
    return ProfileStream(path, chunk_profiles)


def summarize(path: StrPath) -> CaptureSummary:
    """Scan a capture without decoding the profile arrays (every CRC is still checked).

    Returns
    -------
    CaptureSummary
        Counts, indices, missing and gaps against the plan, duplicates, events, end record,
        damaged regions and torn bytes. No warnings are issued: the summary is the report.
    """
    p = Path(path)
    s = CaptureSummary(str(p))
    try:
        f = open(p, "rb")
    except FileNotFoundError:
        raise RawCaptureError(f"{p}: no such capture file") from None
    with f:
        for _ in _walk(f, os.fstat(f.fileno()).st_size, s, decode=False, warn=False):
            pass
    return s


def read_header(path: StrPath) -> CaptureHeader:
    """The header of a capture (reads only the beginning of the file).

    Raises
    ------
    RawCaptureError
        No such file.
    RawCaptureFormatError
        Not a capture, an unsupported version, or no intact header record at the start (the
        file was interrupted while being created, or its header is damaged; `summarize` and
        `iter_profiles` still read what is left).
    """
    p = Path(path)
    try:
        f = open(p, "rb")
    except FileNotFoundError:
        raise RawCaptureError(f"{p}: no such capture file") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        pre = f.read(_PREAMBLE.size)
        if len(pre) < _PREAMBLE.size or pre[:8] != MAGIC:
            if len(pre) < _PREAMBLE.size and _preamble().startswith(pre):
                raise RawCaptureFormatError(f"{p}: the capture was interrupted before its header was written")
            raise RawCaptureFormatError(f"{p}: not a .ulsraw capture (it starts with {pre[:8]!r})")
        _m, version, _fl, crc = _PREAMBLE.unpack(pre)
        if zlib.crc32(pre[:12]) == crc and version != FORMAT_VERSION:
            raise RawCaptureFormatError(f"{p}: format version {version}; this ulscal reads version {FORMAT_VERSION}")
        status, rec = _probe(_Source(f, size, block=64 << 10), _PREAMBLE.size)
        if rec is None or rec[0] != REC_HEADER:  # rec is None: status is not "ok"
            why = status if rec is None else f"the first record is a {_RECORD_NAMES.get(rec[0], 'unknown')} record"
            raise RawCaptureFormatError(f"{p}: no intact header record at offset {_PREAMBLE.size} ({why}); the "
                                        "capture is damaged or was interrupted while being created")
        try:
            return CaptureHeader.from_dict(json.loads(rec[1].decode("ascii")))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RawCaptureFormatError(f"{p}: the header record is not JSON: {e}") from None
        except RawCaptureFormatError as e:
            raise RawCaptureFormatError(f"{p}: {e}") from None


def is_capture_file(path: StrPath) -> bool:
    """True if ``path`` is a file starting with the ``.ulsraw`` magic."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False
