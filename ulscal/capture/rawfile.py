r"""The raw capture file ``.ulsraw`` (DESIGN §6): append-only, checksummed, crash-safe, resumable.

A capture holds what the scanner sent during one scan — one record per `ProfileRecord` — with
the device, the calibration checksum, the water conditions and the scan plan in a header, and a
log of session events. The capture process may be killed at any byte and the disk may hold a
torn last record: the reader keeps every complete record, a damaged record in the middle is
reported and skipped (never silently accepted), and a writer re-opened for resume keeps
everything that was complete and continues after it.

This docstring is the reference of the format; ``docs/ulsraw.md`` is the overview (what it is
for, which requirement each part meets, conversion, the ``.msisraw`` variant).

File layout (all integers little-endian; CRC-32 is ``zlib.crc32``, the IEEE 802.3 polynomial)
------------------------------------------------------------------------------------------------
::

    preamble  16 B   magic b"\x89ULSRAW\n" (8) | format version u16 (= 1) | flags u16 (= 0)
                     | CRC-32 of the first 12 bytes u32
    record    20 B + n, repeated:
        sync     4 B   b"\xa5ULR"      (resynchronisation point; 0xA5 never occurs in JSON payloads)
        type     u8    1 header, 2 profile, 3 event, 4 end; 5 SeaNet traffic (``.msisraw`` only,
                       `ulscal.msis.capture_file`); others: skipped and counted (forward
                       compatibility)
        flags    u8    0
        reserved u16   0
        length   u32   n, payload bytes (≤ 64 MiB)
        hcrc     u32   CRC-32 of the 12 bytes above (a damaged length cannot pass as a torn tail)
        payload  n B
        crc      u32   CRC-32 of the payload

The first record is the **header** (type 1): ASCII JSON, schema ``ulscal.rawcapture/1``
(`CaptureHeader`): device serial number and profile name, the calibration file's checksum
(``Calibration.checksum``), water temperature_c / salinity_psu, the scan plan (sector start / end
and step in degrees, planned profile count), rows per profile, software version, start time
(UTC) and host::

    {"schema": "ulscal.rawcapture/1",
     "device": {"serial_number": "ULS100-SIM-0001", "name": "uls100"},
     "calibration_checksum": "<64 hex digits or null>",
     "water": {"temperature_c": 10.0, "salinity_psu": 35.0},
     "scan_plan": {"sector_start_deg": -85.0, "sector_end_deg": 85.0, "step_deg": 0.018, "n_profiles": 9445},
     "rows_per_profile": 582,
     "software": "ulscal", "software_version": "0.1.0", "started_utc": "2024-05-01T10:00:00Z",
     "host": {"hostname": "...", "platform": "...", "python_version": "..."}, "notes": {}}

**Events** (type 3) are ASCII JSON ``{"kind", "message", "utc", "n_profiles", "data"}`` —
``resume`` (written by every resume: torn bytes, sidecar, state, the new session's water and
host), ``disconnect``, ``note``, …; the **end** record (type 4, optional) is
``{"complete", "n_profiles", "n_missing", "next_index", "utc", "message"}``.

A **profile** record (type 2) is a fixed part (40 B: ``index i64 | step i64 | timestamp_us
i64 | exposure_us f64 | direction i8 | 3 B pad | n_rows u32``) and three array blocks —
``u_px`` (float64), ``peak_dn`` (float64), ``quality`` (uint8) — each ``codec u8 | width u8 |
shift u8 | flags u8 | nbytes u32 | data``:

- codec 0 *plain*: the little-endian values (width = item size);
- codec 1 *fixed point*: every value is exactly ``k · 2**-shift`` with integer ``k`` (what a
  head that sends stripe columns in 1/2**s px and peaks in whole DN produces); ``k`` stored in
  ``width`` bytes, as differences along the rows when flag bit 0 is set;
- codec 2 *constant*: one value, repeated ``n_rows`` times (e.g. an empty profile);

flag bit 1: the data is zlib-compressed (level 1); bit 2: byte-shuffled before compression
(all first bytes of the values, then all second bytes, …). The writer picks the smallest and
checks bit for bit that the block decodes to the input, so any float64 (NaN payloads, −0.0,
subnormals) round-trips exactly: a read record is `ProfileRecord.same_as` the written one.
Size of a 582-row profile record (framing included): 9 894 B of arrays raw; ≈ 7.4 kB for
full-precision float64 stripe columns and peaks with noise (the worst case); ≈ 1.1 kB when the
columns are 1/256-px fixed point and the peaks whole DN (``benchmarks/convert.py``).

Durability (``fsync`` of `RawCaptureWriter`)
--------------------------------------------
Every record reaches the kernel in one ``write(2)`` before `RawCaptureWriter.append` returns
(no user-space buffer), so killing the process loses at most the record being written (a torn
tail). What an operating-system crash or power cut can lose depends on the policy:

- ``"every"``: fsync after every record — nothing that ``append`` returned from;
- ``"interval"`` (default): fsync when ``fsync_every`` records (64) or ``fsync_interval_s``
  seconds (1 s) have passed since the last one, checked at each append, and after every event
  — at most those last records (call `RawCaptureWriter.sync` before a long pause);
- ``"never"``: only at the header and at close — whatever the OS had not yet written back
  (Linux: typically up to 30 s).

The header write and `RawCaptureWriter.close` always fsync. Records that were fsynced are never
lost; records that were not may be missing, torn, or (blocks written back out of order) leave
a damaged region that the reader skips while keeping what follows.

Resume
------
`RawCaptureWriter.resume` (or `RawCaptureWriter.open` on an existing file) scans the file, keeps
every complete record, **moves** the torn tail (bytes after the last complete record) to a
sidecar ``<file>.torn-<n>`` (fsynced) rather than deleting it, truncates, checks that the
header matches the expected one (same device serial number and name, calibration checksum, scan
plan and rows per profile; else `HeaderMismatchError` naming each difference), records a
``resume`` event and reports the state (`CaptureSummary`: indices present, missing indices
relative to the plan, next index to request). Water, host and time may differ between sessions
(the resume event records them). A file whose header record is missing because it was
interrupted while being created (nothing captured) is moved to a sidecar and started afresh; a
damaged header followed by profiles is refused (the profiles stay readable with
`iter_profiles`). Profile indices are unique: `append` refuses one that is already in the file
(`DuplicateProfileError`; test with ``index in writer``); the indices of damaged records in the
middle count as missing and may be appended again. One writer at a time (``flock``;
`CaptureLockedError`).

Reading
-------
`read_header` (the header only), `iter_profiles` (streaming, flat memory: one read buffer of
1 MiB plus the records in flight; optionally in chunks of profiles; the stream's ``summary``
tells what was skipped) and `summarize` (counts, gaps, duplicates, events, damaged regions,
torn bytes, without decoding the arrays). A damaged record (any CRC failure) is reported as a
`DamagedRegion`, a `CaptureDamageWarning` is issued, and reading resumes at the next sync marker
that starts an intact record. A second record with an index already read is not yielded again
(first one wins; counted in ``duplicates``). A file that is still being written can be read: the
reader takes the size at open, so a record in flight shows as a torn tail (with a warning) and
is simply not read yet.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import re
import socket
import struct
import time
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ulscal import __version__
from ulscal.capture.errors import (CaptureDamageWarning, CaptureLockedError, DuplicateProfileError,
                                   HeaderMismatchError, RawCaptureError, RawCaptureFormatError)
from ulscal.io.files import to_plain
from ulscal.protocol.profile import ProfileRecord

__all__ = [
    "MAGIC", "SYNC", "FORMAT_VERSION", "SCHEMA", "SUFFIX",
    "REC_HEADER", "REC_PROFILE", "REC_EVENT", "REC_END",
    "FSYNC_MODES",
    "ScanPlan", "CaptureHeader", "DamagedRegion", "CaptureSummary", "ProfileStream",
    "InvalidProfileError", "RawCaptureWriter",
    "read_header", "iter_profiles", "summarize", "is_capture_file",
    "encode_profile", "decode_profile",
]

MAGIC = b"\x89ULSRAW\n"
SYNC = b"\xa5ULR"
FORMAT_VERSION = 1
SCHEMA = "ulscal.rawcapture/1"
SUFFIX = ".ulsraw"
REC_HEADER, REC_PROFILE, REC_EVENT, REC_END = 1, 2, 3, 4
FSYNC_MODES = ("every", "interval", "never")

_PREAMBLE = struct.Struct("<8sHHI")
_FRAME = struct.Struct("<4sBBHII")
_CRC = struct.Struct("<I")
_PROFILE_FIXED = struct.Struct("<qqqdbxxxI")
_BLOCK = struct.Struct("<BBBBI")
_FRAME_OVERHEAD = _FRAME.size + _CRC.size            # 20 bytes per record
_MAX_PAYLOAD = 64 << 20
_MAX_ROWS = 1 << 20
_READ_BLOCK = 1 << 20

_CODEC_PLAIN, _CODEC_FIXED, _CODEC_CONST = 0, 1, 2
_FLAG_DELTA, _FLAG_ZLIB, _FLAG_SHUFFLE = 1, 2, 4
_MAX_SHIFT = 40
_ZLIB_LEVEL = 1
_RECORD_NAMES = {REC_HEADER: "header", REC_PROFILE: "profile", REC_EVENT: "event", REC_END: "end"}
_clock = time.monotonic          # the interval policy's clock (a module attribute, so tests can drive it)
_EVENT_KIND = re.compile(r"[a-z][a-z0-9_]{0,63}")
_HEX64 = re.compile(r"[0-9a-f]{64}")


class InvalidProfileError(RawCaptureError, ValueError):
    """A profile that cannot be stored as given: negative or non-integral index, step or
    timestamp, a value outside the int64 range, or another row count than the header's."""


class _Undecodable(Exception):
    """A record whose CRC passed but whose content does not decode (internal)."""


# =============================================================================== header
def _utc_now(timespec: str = "seconds") -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec=timespec).replace("+00:00", "Z")


def _host_info() -> dict:
    return {"hostname": socket.gethostname(), "platform": platform.platform(),
            "python_version": platform.python_version()}


def _finite(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise RawCaptureFormatError(f"{what} must be a finite number; got {v!r}")
    return float(v)


@dataclass(frozen=True)
class ScanPlan:
    """The scan the capture is meant to hold.

    Attributes
    ----------
    sector_start_deg, sector_end_deg : float
        Head angles of the first and last planned profile, degrees.
    step_deg : float
        Head angle between profiles, degrees (> 0).
    n_profiles : int
        Planned number of profiles; their indices are ``0 … n_profiles − 1``.
    """

    sector_start_deg: float
    sector_end_deg: float
    step_deg: float
    n_profiles: int

    def __post_init__(self):
        object.__setattr__(self, "sector_start_deg", _finite(self.sector_start_deg, "scan_plan.sector_start_deg"))
        object.__setattr__(self, "sector_end_deg", _finite(self.sector_end_deg, "scan_plan.sector_end_deg"))
        step = _finite(self.step_deg, "scan_plan.step_deg")
        if not step > 0:
            raise RawCaptureFormatError(f"scan_plan.step_deg must be > 0; got {step}")
        object.__setattr__(self, "step_deg", step)
        n = self.n_profiles
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise RawCaptureFormatError(f"scan_plan.n_profiles must be an integer ≥ 0; got {n!r}")
        object.__setattr__(self, "n_profiles", int(n))

    @classmethod
    def from_sector(cls, start_deg: float, end_deg: float, step_deg: float) -> "ScanPlan":
        """The plan of a sweep from ``start_deg`` to ``end_deg`` (inclusive) every ``step_deg``."""
        n = int(math.floor(abs(end_deg - start_deg) / step_deg + 1e-9)) + 1
        return cls(start_deg, end_deg, step_deg, n)

    def to_dict(self) -> dict:
        return {"sector_start_deg": self.sector_start_deg, "sector_end_deg": self.sector_end_deg,
                "step_deg": self.step_deg, "n_profiles": self.n_profiles}


_HEADER_KEYS = ("schema", "device", "calibration_checksum", "water", "scan_plan", "rows_per_profile", "software",
                "software_version", "started_utc", "host", "notes")


@dataclass(frozen=True)
class CaptureHeader:
    """The header record of a capture (schema ``ulscal.rawcapture/1``).

    Attributes
    ----------
    serial_number : str
        Serial number of the device that captured (non-empty).
    device_name : str or None
        Its device profile name (e.g. ``"uls100"``).
    calibration_checksum : str or None
        ``Calibration.checksum`` (64 lowercase hex digits, SHA-256) of the calibration file in
        use when capturing; None if none was known.
    temperature_c : float
        Water temperature, °C.
    salinity_psu : float
        Water salinity, PSU.
    plan : ScanPlan
    rows_per_profile : int or None
        Rows (sample lines) of every profile (the image height); None: not fixed.
    software_version : str
        ``ulscal.__version__`` of the writer.
    started_utc : str
        ISO 8601 UTC time the capture was created, ending in ``Z``.
    host : dict
        ``{"hostname", "platform", "python_version"}`` of the capturing computer.
    notes : dict
        Free-form JSON-able information (operator, site, …).
    """

    serial_number: str
    device_name: str | None
    calibration_checksum: str | None
    temperature_c: float
    salinity_psu: float
    plan: ScanPlan
    rows_per_profile: int | None = None
    software_version: str = __version__
    started_utc: str = field(default_factory=_utc_now)
    host: dict = field(default_factory=_host_info)
    notes: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.serial_number, str) or not self.serial_number.strip():
            raise RawCaptureFormatError(f"device.serial_number must be a non-empty string; got {self.serial_number!r}")
        if self.device_name is not None and not isinstance(self.device_name, str):
            raise RawCaptureFormatError(f"device.name must be a string or null; got {self.device_name!r}")
        c = self.calibration_checksum
        if c is not None and (not isinstance(c, str) or not _HEX64.fullmatch(c)):
            raise RawCaptureFormatError(f"calibration_checksum must be 64 lowercase hex digits or null; got {c!r}")
        object.__setattr__(self, "temperature_c", _finite(self.temperature_c, "water.temperature_c"))
        object.__setattr__(self, "salinity_psu", _finite(self.salinity_psu, "water.salinity_psu"))
        if not isinstance(self.plan, ScanPlan):
            raise RawCaptureFormatError(f"plan must be a ScanPlan; got {type(self.plan).__name__}")
        r = self.rows_per_profile
        if r is not None:
            if isinstance(r, bool) or not isinstance(r, (int, np.integer)) or not 0 < r <= _MAX_ROWS:
                raise RawCaptureFormatError(f"rows_per_profile must be an integer in 1..{_MAX_ROWS} or null; got {r!r}")
            object.__setattr__(self, "rows_per_profile", int(r))
        for name in ("software_version", "started_utc"):
            if not isinstance(getattr(self, name), str):
                raise RawCaptureFormatError(f"{name} must be a string; got {getattr(self, name)!r}")
        for name in ("host", "notes"):
            if not isinstance(getattr(self, name), dict):
                raise RawCaptureFormatError(f"{name} must be an object; got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        """The JSON document of the header record."""
        return {"schema": SCHEMA,
                "device": {"serial_number": self.serial_number, "name": self.device_name},
                "calibration_checksum": self.calibration_checksum,
                "water": {"temperature_c": self.temperature_c, "salinity_psu": self.salinity_psu},
                "scan_plan": self.plan.to_dict(),
                "rows_per_profile": self.rows_per_profile,
                "software": "ulscal", "software_version": self.software_version,
                "started_utc": self.started_utc,
                "host": to_plain(self.host), "notes": to_plain(self.notes)}

    @classmethod
    def from_dict(cls, d) -> "CaptureHeader":
        """Parse and validate a header document.

        Raises
        ------
        RawCaptureFormatError
            Another schema, a missing or unknown key, or a value of the wrong type.
        """
        if not isinstance(d, dict):
            raise RawCaptureFormatError(f"the header must be a JSON object; got {type(d).__name__}")
        if d.get("schema") != SCHEMA:
            raise RawCaptureFormatError(f"header schema is {d.get('schema')!r}; this ulscal reads {SCHEMA!r}")
        unknown = sorted(set(d) - set(_HEADER_KEYS))
        if unknown:
            raise RawCaptureFormatError(f"unknown header key(s) {unknown}; known: {list(_HEADER_KEYS)}")
        try:
            dev, water, plan = d["device"], d["water"], d["scan_plan"]
            return cls(serial_number=dev["serial_number"], device_name=dev.get("name"),
                       calibration_checksum=d["calibration_checksum"], temperature_c=water["temperature_c"],
                       salinity_psu=water["salinity_psu"],
                       plan=ScanPlan(plan["sector_start_deg"], plan["sector_end_deg"], plan["step_deg"],
                                     plan["n_profiles"]),
                       rows_per_profile=d.get("rows_per_profile"), software_version=d["software_version"],
                       started_utc=d["started_utc"], host=d.get("host", {}), notes=d.get("notes", {}))
        except KeyError as e:
            raise RawCaptureFormatError(f"header key {e.args[0]!r} is missing") from None
        except (TypeError, AttributeError) as e:
            raise RawCaptureFormatError(f"header has a value of the wrong type: {e}") from None

    def identity(self) -> dict:
        """The fields a resumed capture must share with its file (see `mismatches`)."""
        return {"device.serial_number": self.serial_number, "device.name": self.device_name,
                "calibration_checksum": self.calibration_checksum,
                **{f"scan_plan.{k}": v for k, v in self.plan.to_dict().items()},
                "rows_per_profile": self.rows_per_profile}

    def mismatches(self, other: "CaptureHeader") -> dict:
        """``{field: (self's value, other's value)}`` for every identity field that differs.

        Identity: device serial number and name, calibration checksum, scan plan, rows per
        profile. Water, times, host, software version and notes may differ between the sessions
        of one capture (a resume records the new session's values in its event)."""
        a, b = self.identity(), other.identity()
        return {k: (a[k], b[k]) for k in a if a[k] != b[k]}


def _json_bytes(obj) -> bytes:
    try:
        return json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=True,
                          allow_nan=False).encode("ascii")
    except (TypeError, ValueError) as e:
        raise RawCaptureError(f"cannot store {obj!r:.80} as strict JSON: {e}") from None


# =============================================================================== array codecs
def _int_width(lo: int, hi: int) -> int:
    for w in (1, 2, 4):
        lim = 1 << (8 * w - 1)
        if -lim <= lo and hi < lim:
            return w
    return 8


def _fixed_point(x: np.ndarray):
    """``(k int64, shift)`` with ``x == k · 2**-shift`` exactly, or None."""
    if not np.all(np.isfinite(x)) or np.any((x == 0) & np.signbit(x)):
        return None
    m, e = np.frexp(x)
    M = np.ldexp(m, 53).astype(np.int64)
    nz = M != 0
    shift = 0
    if np.any(nz):
        Mn = M[nz]
        tz = np.frexp((Mn & -Mn).astype(np.float64))[1] - 1      # trailing zero bits of the mantissa
        shift = max(0, int(np.max(53 - e[nz] - tz)))
    if shift > _MAX_SHIFT:
        return None
    k = np.ldexp(x, shift)
    if k.size and np.max(np.abs(k)) >= 2.0**62:
        return None
    return k.astype(np.int64), shift


def _pack(raw: bytes, width: int):
    """``(flags, data)``: zlib (after a byte shuffle for width > 1) when that is smaller."""
    src = raw
    if width > 1:
        src = np.frombuffer(raw, np.uint8).reshape(-1, width).T.tobytes()
    z = zlib.compress(src, _ZLIB_LEVEL)
    if len(z) < len(raw):
        return _FLAG_ZLIB | (_FLAG_SHUFFLE if width > 1 else 0), z
    return 0, raw


def _unpack(data: bytes, flags: int, width: int, n: int) -> bytes:
    size = n * width
    if flags & _FLAG_ZLIB:
        if size == 0:
            raise _Undecodable("compressed block for an empty array")
        d = zlib.decompressobj()
        try:
            raw = d.decompress(data, size)
        except zlib.error as e:
            raise _Undecodable(f"zlib: {e}") from None
        if len(raw) != size or d.unconsumed_tail or not d.eof:
            raise _Undecodable(f"block inflates to {len(raw)}+ bytes, expected {size}")
        if flags & _FLAG_SHUFFLE and width > 1:
            raw = np.frombuffer(raw, np.uint8).reshape(width, n).T.tobytes()
        return raw
    if len(data) != size:
        raise _Undecodable(f"plain block of {len(data)} bytes, expected {size}")
    return data


def _encode_array(x: np.ndarray) -> bytes:
    """One array block (float64 or uint8, 1-D), the smallest exact encoding."""
    item = x.dtype.itemsize
    bits = x.view(np.uint8 if item == 1 else np.uint64)
    if x.size and np.all(bits == bits[0]):
        return _BLOCK.pack(_CODEC_CONST, item, 0, 0, item) + x[:1].tobytes()
    if item == 8:
        fx = _fixed_point(x)
        if fx is not None:
            k, shift = fx
            d = np.diff(k, prepend=np.int64(0))
            wk = _int_width(int(k.min()), int(k.max())) if k.size else 1
            wd = _int_width(int(d.min()), int(d.max())) if d.size else 1
            use_delta = wd < wk
            vals, w = (d, wd) if use_delta else (k, wk)
            flags, data = _pack(vals.astype(f"<i{w}").tobytes(), w)
            flags |= _FLAG_DELTA if use_delta else 0
            block = _BLOCK.pack(_CODEC_FIXED, w, shift, flags, len(data)) + data
            back, _ = _decode_array(block, 0, x.size, np.dtype("<f8"))
            if np.array_equal(back.view(np.uint64), bits):          # bit-exact, else plain
                return block
    flags, data = _pack(x.astype(x.dtype.newbyteorder("<")).tobytes(), item)
    return _BLOCK.pack(_CODEC_PLAIN, item, 0, flags, len(data)) + data


def _decode_array(buf: bytes, off: int, n: int, dtype: np.dtype):
    if off + _BLOCK.size > len(buf):
        raise _Undecodable("array block header runs past the payload")
    codec, width, shift, flags, nbytes = _BLOCK.unpack_from(buf, off)
    off += _BLOCK.size
    data = buf[off:off + nbytes]
    if len(data) != nbytes:
        raise _Undecodable(f"array block of {nbytes} bytes runs past the payload")
    off += nbytes
    item = dtype.itemsize
    if codec == _CODEC_CONST:
        if width != item or nbytes != item:
            raise _Undecodable(f"constant block of width {width}, {nbytes} bytes for {dtype}")
        return np.tile(np.frombuffer(data, dtype), n), off
    if codec == _CODEC_PLAIN:
        if width != item:
            raise _Undecodable(f"plain block of width {width} for {dtype}")
        return np.frombuffer(_unpack(data, flags, width, n), dtype).astype(dtype.newbyteorder("=")), off
    if codec == _CODEC_FIXED:
        if item != 8 or width not in (1, 2, 4, 8) or shift > _MAX_SHIFT:
            raise _Undecodable(f"fixed-point block (width {width}, shift {shift}) for {dtype}")
        k = np.frombuffer(_unpack(data, flags, width, n), f"<i{width}").astype(np.int64)
        if flags & _FLAG_DELTA:
            k = np.cumsum(k)
        return np.ldexp(k.astype(np.float64), -shift), off
    raise _Undecodable(f"unknown array codec {codec}")


def encode_profile(rec: ProfileRecord) -> bytes:
    """The payload of a profile record (see the module docstring); lossless.

    Raises
    ------
    InvalidProfileError
        A negative or non-integral index, a non-integral step or timestamp, or a value outside
        the int64 range.
    """
    if not isinstance(rec, ProfileRecord):
        raise TypeError(f"expected a ProfileRecord; got {type(rec).__name__}")
    ints = {}
    for name in ("index", "step", "timestamp_us"):
        v = getattr(rec, name)
        try:
            iv = int(v)
        except (TypeError, ValueError, OverflowError):
            raise InvalidProfileError(f"profile {name} must be an integer; got {v!r}") from None
        if iv != v:
            raise InvalidProfileError(f"profile {name} must be an integer; got {v!r} (it would not be stored exactly)")
        ints[name] = iv
    if ints["index"] < 0:
        raise InvalidProfileError(f"profile index must be ≥ 0; got {ints['index']}")
    n = rec.n_rows
    if n > _MAX_ROWS:
        raise InvalidProfileError(f"a profile has at most {_MAX_ROWS} rows; got {n}")
    try:
        head = _PROFILE_FIXED.pack(ints["index"], ints["step"], ints["timestamp_us"], float(rec.exposure_us),
                                   int(rec.direction), n)
    except struct.error as e:
        raise InvalidProfileError(f"profile {ints['index']}: a value is outside the int64 range ({e})") from None
    return b"".join((head, _encode_array(rec.u_px), _encode_array(rec.peak_dn), _encode_array(rec.quality)))


def decode_profile(payload: bytes) -> ProfileRecord:
    """Inverse of `encode_profile`.

    Raises
    ------
    RawCaptureFormatError
        If the payload is not a valid profile (the CRC protects against damage, so this means
        a writer bug or a file from another program).
    """
    try:
        return _decode_profile(payload)
    except _Undecodable as e:
        raise RawCaptureFormatError(f"not a valid profile payload: {e}") from None


def _decode_profile(payload: bytes) -> ProfileRecord:
    if len(payload) < _PROFILE_FIXED.size:
        raise _Undecodable(f"profile payload of {len(payload)} bytes is shorter than its fixed part")
    index, step, ts, exposure, direction, n = _PROFILE_FIXED.unpack_from(payload, 0)
    if direction not in (-1, 1) or index < 0 or n > _MAX_ROWS:
        raise _Undecodable(f"profile fields out of range (index {index}, direction {direction}, rows {n})")
    off = _PROFILE_FIXED.size
    u, off = _decode_array(payload, off, n, np.dtype("<f8"))
    pk, off = _decode_array(payload, off, n, np.dtype("<f8"))
    q, off = _decode_array(payload, off, n, np.dtype("u1"))
    if off != len(payload):
        raise _Undecodable(f"{len(payload) - off} trailing bytes after the profile arrays")
    return ProfileRecord(index, step, direction, ts, exposure, u, pk, q)


def _frame(rtype: int, payload: bytes) -> bytes:
    if len(payload) > _MAX_PAYLOAD:
        raise RawCaptureError(f"record payload of {len(payload)} bytes exceeds the {_MAX_PAYLOAD}-byte limit")
    h = struct.pack("<4sBBHI", SYNC, rtype, 0, 0, len(payload))
    return b"".join((h, _CRC.pack(zlib.crc32(h)), payload, _CRC.pack(zlib.crc32(payload))))


def _preamble() -> bytes:
    h = struct.pack("<8sHH", MAGIC, FORMAT_VERSION, 0)
    return h + _CRC.pack(zlib.crc32(h))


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

    def to_dict(self) -> dict:
        return {"offset": self.offset, "nbytes": self.nbytes, "reason": self.reason}


class _Source:
    """Buffered random access to the first ``size`` bytes of a file (one 1 MiB window)."""

    def __init__(self, f, size: int, block: int = _READ_BLOCK):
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


def _probe(src: _Source, off: int):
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


def _records(src: _Source, start: int):
    """Yield ``("record", offset, (rtype, payload, end))``, ``("damaged", offset, nbytes,
    reason)`` and, last, possibly ``("torn", offset, nbytes, reason)``."""
    pos = start
    while pos < src.size:
        status, rec = _probe(src, pos)
        if status == "ok":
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
    indices: frozenset = frozenset()
    duplicates: list = field(default_factory=list)
    events: list = field(default_factory=list)
    end: dict | None = None
    ended: bool = False
    damaged: list = field(default_factory=list)
    torn_bytes: int = 0
    good_end: int = 0
    unknown_records: int = 0
    problems: list = field(default_factory=list)
    finished: bool = False
    torn_sidecar: str | None = None

    @property
    def next_index(self) -> int:
        """One past the highest index present (0 if none): the next profile to request."""
        return max(self.indices) + 1 if self.indices else 0

    @property
    def missing(self) -> list:
        """Planned indices (``0 … plan.n_profiles − 1``) that are absent, ascending; without a
        header, the absent indices below `next_index`."""
        n = self.header.plan.n_profiles if self.header is not None else self.next_index
        return sorted(set(range(n)) - self.indices)

    @property
    def gaps(self) -> list:
        """Absent indices below `next_index` (holes in what was captured), ascending."""
        return sorted(set(range(self.next_index)) - self.indices)

    @property
    def beyond_plan(self) -> list:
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

    def to_dict(self) -> dict:
        """A JSON-able report (indices as counts and ranges, not listed one by one)."""
        return to_plain({
            "path": self.path, "file_bytes": self.file_bytes, "format_version": self.format_version,
            "header": self.header.to_dict() if self.header is not None else None,
            "n_profiles": self.n_profiles, "n_planned": self.header.plan.n_profiles if self.header else None,
            "next_index": self.next_index, "missing": _ranges(self.missing), "n_missing": len(self.missing),
            "gaps": _ranges(self.gaps), "duplicates": sorted(set(self.duplicates)), "n_events": len(self.events),
            "end": self.end, "complete": self.complete, "damaged": [d.to_dict() for d in self.damaged],
            "torn_bytes": self.torn_bytes, "good_end": self.good_end, "unknown_records": self.unknown_records,
            "problems": list(self.problems), "torn_sidecar": self.torn_sidecar,
        })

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


def _ranges(idx) -> list:
    """[[first, last], …] runs of consecutive integers."""
    out = []
    for i in idx:
        if out and i == out[-1][1] + 1:
            out[-1][1] = i
        else:
            out.append([i, i])
    return out


def _walk(f, size: int, summary: CaptureSummary, *, decode: bool, warn: bool):
    """Read a capture, filling ``summary``; yield ProfileRecords (``decode``) or indices."""
    path = summary.path
    summary.file_bytes = size

    def damaged(off, n, reason):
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
    seen: set = set()
    first = True
    try:
        for kind, off, info in _records(_Source(f, size), _PREAMBLE.size):
            if kind == "damaged":
                damaged(off, info[0], info[1])
                first = False
                continue
            if kind == "torn":
                summary.torn_bytes = info[0]
                msg = (f"{path}: torn tail of {info[0]} bytes at offset {off} ({info[1]}) after the last complete "
                       "record, not read")
                summary.problems.append(msg)
                if warn:
                    warnings.warn(msg, CaptureDamageWarning, stacklevel=3)
                break
            rtype, payload, end = info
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
                        other = (f" (the first of {h1.serial_number}, calibration {h1.calibration_checksum[:12]}…; "
                                 f"the second of {h2.serial_number}, calibration {h2.calibration_checksum[:12]}…)"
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

    def __init__(self, path, chunk_profiles: int | None = None):
        if chunk_profiles is not None and (isinstance(chunk_profiles, bool) or not isinstance(chunk_profiles, int)
                                           or chunk_profiles < 1):
            raise ValueError(f"chunk_profiles must be None or an integer ≥ 1; got {chunk_profiles!r}")
        self.path = Path(path)
        self.chunk_profiles = chunk_profiles
        self.summary = CaptureSummary(str(self.path))
        self._gen = None

    @property
    def header(self) -> CaptureHeader | None:
        return self.summary.header

    def __iter__(self):
        if self._gen is not None:
            raise RawCaptureError(f"{self.path}: a ProfileStream can be iterated once; call iter_profiles again")
        self._gen = self._generate()
        return self._gen

    def _generate(self):
        try:
            f = open(self.path, "rb")
        except FileNotFoundError:
            raise RawCaptureError(f"{self.path}: no such capture file") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            walk = _walk(f, size, self.summary, decode=True, warn=True)
            n = self.chunk_profiles
            if n is None:
                yield from walk
                return
            chunk = []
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

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def iter_profiles(path, *, chunk_profiles: int | None = None) -> ProfileStream:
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


def summarize(path) -> CaptureSummary:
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


def read_header(path) -> CaptureHeader:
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
        if status != "ok" or rec[0] != REC_HEADER:
            why = status if status != "ok" else f"the first record is a {_RECORD_NAMES.get(rec[0], 'unknown')} record"
            raise RawCaptureFormatError(f"{p}: no intact header record at offset {_PREAMBLE.size} ({why}); the "
                                        "capture is damaged or was interrupted while being created")
        try:
            return CaptureHeader.from_dict(json.loads(rec[1].decode("ascii")))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise RawCaptureFormatError(f"{p}: the header record is not JSON: {e}") from None
        except RawCaptureFormatError as e:
            raise RawCaptureFormatError(f"{p}: {e}") from None


def is_capture_file(path) -> bool:
    """True if ``path`` is a file starting with the ``.ulsraw`` magic."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


# =============================================================================== writing
def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _fsync_dir(path: Path) -> None:
    """Make the creation of ``path`` durable: fsync its folder (`ulscal.io.files.fsync_dir`)."""
    from ulscal.io.files import fsync_dir

    fsync_dir(path.parent if str(path.parent) else Path("."))


def _lock(fd: int, path: Path) -> None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover  (not POSIX: no advisory lock)
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise CaptureLockedError(f"{path}: another process is writing this capture; stop it first") from None


def _move_tail(fd: int, path: Path, start: int, size: int, kind: str = "torn") -> Path:
    """Copy bytes ``start:size`` to a new ``<file>.<kind>-<n>`` (fsynced), then truncate."""
    n = 1
    while True:
        side = path.with_name(f"{path.name}.{kind}-{n}")
        try:
            sfd = os.open(side, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            break
        except FileExistsError:
            n += 1
    try:
        pos = start
        while pos < size:
            chunk = os.pread(fd, min(_READ_BLOCK, size - pos), pos)
            if not chunk:
                break
            _write_all(sfd, chunk)
            pos += len(chunk)
        os.fsync(sfd)
    finally:
        os.close(sfd)
    _fsync_dir(side)
    os.ftruncate(fd, start)
    os.fsync(fd)
    return side


def _check_policy(fsync, every, interval) -> None:
    if fsync not in FSYNC_MODES:
        raise ValueError(f"fsync must be one of {FSYNC_MODES}; got {fsync!r}")
    for name, v in (("fsync_every", every), ("fsync_interval_s", interval)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ValueError(f"{name} must be a number > 0 or None; got {v!r}")


class RawCaptureWriter:
    """Append-only writer of a ``.ulsraw`` capture; create one with `create`, `resume` or
    `open` (see the module docstring for the layout, the durability and the resume rules).

    Parameters (of `create`, `resume`, `open`)
    ----------------------------------------
    fsync : {"every", "interval", "never"}
        Durability policy (module docstring: what a crash can lose in each mode).
    fsync_every : int or None
        ``"interval"``: fsync after this many records (None: no count limit).
    fsync_interval_s : float or None
        ``"interval"``: fsync when this many seconds passed since the last fsync, checked at
        each append (None: no time limit).

    Attributes
    ----------
    path : Path
    header : CaptureHeader
    resumed : CaptureSummary or None
        The state found on resume (indices present, missing, torn bytes, ``torn_sidecar``).
    torn_sidecar : Path or None
        Where the torn tail was moved on resume.
    fsync_count : int
        fsyncs of the capture so far (header and close included).
    """

    def __init__(self, path: Path, fd: int, header: CaptureHeader, indices: set, *, fsync: str,
                 fsync_every, fsync_interval_s):
        self.path = path
        self.header = header
        self._fd: int | None = fd
        self._indices = set(indices)
        self._end = os.lseek(fd, 0, os.SEEK_END)
        self._mode = fsync
        self._every = fsync_every
        self._interval = fsync_interval_s
        self._since = 0
        self._last = _clock()
        self.fsync_count = 0
        self.resumed: CaptureSummary | None = None
        self.torn_sidecar: Path | None = None
        self.replaced_sidecar: Path | None = None      # a profile-less file of another scan, moved aside
        self._broken: str | None = None

    # ------------------------------------------------------------------ opening
    @classmethod
    def create(cls, path, header: CaptureHeader, *, fsync: str = "interval", fsync_every: int | None = 64,
               fsync_interval_s: float | None = 1.0) -> "RawCaptureWriter":
        """Create a new capture (refuses an existing file) and write its header, fsynced.

        Raises
        ------
        RawCaptureError
            The file exists (resume it, or choose another name).
        """
        if not isinstance(header, CaptureHeader):
            raise TypeError(f"header must be a CaptureHeader; got {type(header).__name__}")
        _check_policy(fsync, fsync_every, fsync_interval_s)
        path = Path(path)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError:
            raise RawCaptureError(f"{path} exists: resume it (RawCaptureWriter.resume / open) or choose another "
                                  "name") from None
        _lock(fd, path)
        w = cls(path, fd, header, set(), fsync=fsync, fsync_every=fsync_every, fsync_interval_s=fsync_interval_s)
        w._write_header()
        _fsync_dir(path)
        return w

    @classmethod
    def resume(cls, path, *, expect: CaptureHeader | None = None, fsync: str = "interval",
               fsync_every: int | None = 64, fsync_interval_s: float | None = 1.0,
               message: str = "capture resumed") -> "RawCaptureWriter":
        """Re-open an existing capture for appending (see "Resume" in the module docstring).

        Parameters
        ----------
        path : path
        expect : CaptureHeader, optional
            The header the caller would write for this scan; the file's must match it
            (`CaptureHeader.mismatches`). Needed to restart a file that was interrupted before
            its header was complete (nothing captured): its bytes go to a sidecar and the file
            starts afresh with ``expect``.
        message : str
            Message of the ``resume`` event.

        Returns
        -------
        RawCaptureWriter
            With ``resumed`` (the `CaptureSummary` found) and ``torn_sidecar``.

        Raises
        ------
        RawCaptureError
            No such file.
        HeaderMismatchError
            The file belongs to another device, calibration or scan plan.
        RawCaptureFormatError
            Not a capture, or its header is damaged while profiles follow it (read them with
            `iter_profiles`; start a new file).
        CaptureLockedError
            Another writer has the file open.
        """
        _check_policy(fsync, fsync_every, fsync_interval_s)
        path = Path(path)
        restarted = None
        try:
            fd = os.open(path, os.O_RDWR | os.O_APPEND)
        except FileNotFoundError:
            raise RawCaptureError(f"{path}: no such capture to resume") from None
        _lock(fd, path)
        try:
            s = CaptureSummary(str(path))
            with os.fdopen(os.dup(fd), "rb") as f:
                for _ in _walk(f, os.fstat(fd).st_size, s, decode=False, warn=False):
                    pass
            size = s.file_bytes
            sidecar = None
            header = s.header
            if header is None:
                nothing = s.n_profiles == 0 and not s.events and s.end is None and not s.unknown_records
                if not nothing:
                    raise RawCaptureFormatError(
                        f"{path}: the header record is damaged ({'; '.join(s.problems) or 'missing'}); the "
                        f"{s.n_profiles} profiles in it can be read with iter_profiles, but it cannot be resumed "
                        "without knowing its device: start a new capture file")
                if expect is None:
                    raise RawCaptureFormatError(
                        f"{path}: the capture was interrupted before its header was written (nothing was "
                        "captured); resume it with expect=<the header> to start it afresh")
                if size:
                    sidecar = _move_tail(fd, path, 0, size)
                s.torn_bytes, s.good_end = size, 0
                header = expect
            else:
                diffs = header.mismatches(expect) if expect is not None else {}
                empty = s.n_profiles == 0 and not s.damaged and not s.unknown_records
                if diffs and empty:
                    # a file of another scan that holds no profile (e.g. a scan the device refused):
                    # nothing to resume and nothing to lose — its bytes (header, events) go to a
                    # sidecar and the file starts afresh with ``expect``
                    sidecar = _move_tail(fd, path, 0, size, kind="replaced")
                    s.torn_bytes, s.good_end = 0, 0
                    header = expect
                    restarted = diffs
                elif diffs:
                    what = "; ".join(f"{k}: file has {a!r}, expected {b!r}" for k, a, b in
                                     ((k, *v) for k, v in diffs.items()))
                    raise HeaderMismatchError(f"{path}: this capture is of another scan ({what}); resume the "
                                              "matching capture or start a new file", diffs)
                if s.torn_bytes:
                    sidecar = _move_tail(fd, path, s.good_end, size)
        except BaseException:
            os.close(fd)
            raise
        w = cls(path, fd, header, set(s.indices), fsync=fsync, fsync_every=fsync_every,
                fsync_interval_s=fsync_interval_s)
        if restarted:
            # not a resume: a new capture in the place of a file that held no profile of another scan
            w.resumed, w.torn_sidecar, w.replaced_sidecar = None, None, sidecar
            w._write_header()
            _fsync_dir(path)
            w.add_event("restart", f"the file held no profile of another scan ({', '.join(sorted(restarted))} "
                                   f"differed); its bytes are in {sidecar.name}: a new capture starts",
                        replaced_sidecar=str(sidecar), differed=sorted(restarted), software_version=__version__,
                        host=_host_info())
            return w
        s.torn_sidecar = str(sidecar) if sidecar is not None else None
        w.resumed, w.torn_sidecar = s, sidecar
        if s.header is None:
            w._write_header()
            _fsync_dir(path)
        data = {"n_profiles": s.n_profiles, "next_index": s.next_index, "n_missing": len(s.missing),
                "torn_bytes": s.torn_bytes, "torn_sidecar": s.torn_sidecar,
                "damaged_regions": len(s.damaged), "software_version": __version__, "host": _host_info()}
        if expect is not None:
            data["water"] = {"temperature_c": expect.temperature_c, "salinity_psu": expect.salinity_psu}
        w.add_event("resume", message, **data)
        return w

    @classmethod
    def open(cls, path, header: CaptureHeader, **kw) -> "RawCaptureWriter":
        """`create` if ``path`` does not exist, else `resume` it with ``expect=header``."""
        return cls.resume(path, expect=header, **kw) if Path(path).exists() else cls.create(path, header, **kw)

    # ------------------------------------------------------------------ state
    def __contains__(self, index) -> bool:
        return int(index) in self._indices

    @property
    def indices(self) -> frozenset:
        """Indices of the profiles in the file."""
        return frozenset(self._indices)

    @property
    def n_profiles(self) -> int:
        return len(self._indices)

    @property
    def next_index(self) -> int:
        """One past the highest index present (0 if none)."""
        return max(self._indices) + 1 if self._indices else 0

    def missing(self) -> list:
        """Planned indices not in the file, ascending."""
        return sorted(set(range(self.header.plan.n_profiles)) - self._indices)

    def gaps(self) -> list:
        """Indices below `next_index` not in the file (to request again), ascending."""
        return sorted(set(range(self.next_index)) - self._indices)

    @property
    def closed(self) -> bool:
        return self._fd is None

    # ------------------------------------------------------------------ writing
    def _check(self) -> None:
        if self._fd is None:
            raise RawCaptureError(f"{self.path}: the capture writer is closed")
        if self._broken:
            raise RawCaptureError(f"{self.path}: {self._broken}")

    def _write_header(self) -> None:
        data = _frame(REC_HEADER, _json_bytes(self.header.to_dict()))
        if self._end == 0:
            data = _preamble() + data
        self._append(data, "the header")
        self.sync()

    def _append(self, data: bytes, what: str) -> None:
        try:
            _write_all(self._fd, data)
        except OSError as e:
            try:                                   # leave no partial record behind if we can
                os.ftruncate(self._fd, self._end)
            except OSError:
                pass
            self._broken = (f"writing {what} failed ({e.strerror or e}); every record before it is intact: free "
                            "the disk / fix the fault and resume the capture")
            raise RawCaptureError(f"{self.path}: {self._broken}") from e
        self._end += len(data)

    def sync(self) -> None:
        """fsync now (e.g. before a pause in interval mode)."""
        self._check()
        os.fsync(self._fd)
        self.fsync_count += 1
        self._since = 0
        self._last = _clock()

    def append(self, rec: ProfileRecord) -> None:
        """Append one profile.

        Raises
        ------
        DuplicateProfileError
            A profile with this index is already in the capture (nothing is written); test
            ``rec.index in writer`` first when re-requested profiles may arrive twice.
        InvalidProfileError
            The record cannot be stored (see `encode_profile`) or has another number of rows
            than ``header.rows_per_profile``.
        RawCaptureError
            The writer is closed, or the write failed (disk full …; the file stays valid up to
            the previous record).
        """
        self._check()
        if not isinstance(rec, ProfileRecord):
            raise TypeError(f"expected a ProfileRecord; got {type(rec).__name__}")
        idx = int(rec.index)
        if idx in self._indices:
            raise DuplicateProfileError(f"{self.path}: profile {idx} is already in the capture; a profile is stored "
                                        "once", idx)
        rows = self.header.rows_per_profile
        if rows is not None and rec.n_rows != rows:
            raise InvalidProfileError(f"profile {idx} has {rec.n_rows} rows; this capture holds {rows} per profile")
        self._append(_frame(REC_PROFILE, encode_profile(rec)), f"profile {idx}")
        self._indices.add(idx)
        self._since += 1
        if self._mode == "every":
            self.sync()
        elif self._mode == "interval":
            if ((self._every is not None and self._since >= self._every)
                    or (self._interval is not None and _clock() - self._last >= self._interval)):
                self.sync()

    def add_event(self, kind: str, message: str = "", **data) -> None:
        """Append an event to the session log (fsynced unless the policy is ``"never"``).

        Parameters
        ----------
        kind : str
            Lowercase identifier: ``"disconnect"``, ``"reconnect"``, ``"resume"``, ``"note"``,
            ``"error"`` … (``[a-z][a-z0-9_]*``).
        message : str
            For people.
        **data
            JSON-able details (numbers, strings, lists, dicts; numpy values are converted).
        """
        self._check()
        if not isinstance(kind, str) or not _EVENT_KIND.fullmatch(kind):
            raise ValueError(f"event kind must match [a-z][a-z0-9_]* (≤ 64 characters); got {kind!r}")
        doc = {"kind": kind, "message": str(message), "utc": _utc_now("milliseconds"),
               "n_profiles": len(self._indices), "data": data}
        self._append(_frame(REC_EVENT, _json_bytes(doc)), f"a {kind} event")
        if self._mode != "never":
            self.sync()

    def finish(self, *, complete: bool | None = None, message: str = "") -> dict:
        """Write the end record and close.

        Parameters
        ----------
        complete : bool, optional
            Whether the scan is complete; default: no planned profile is missing.

        Returns
        -------
        dict
            The end record.
        """
        self._check()
        missing = self.missing()
        doc = {"complete": (not missing) if complete is None else bool(complete), "n_profiles": len(self._indices),
               "n_missing": len(missing), "next_index": self.next_index, "utc": _utc_now("milliseconds"),
               "message": str(message)}
        self._append(_frame(REC_END, _json_bytes(doc)), "the end record")
        self.close()
        return doc

    def close(self) -> None:
        """fsync and close (idempotent). Does not write an end record (see `finish`)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if not self._broken:
                os.fsync(fd)
                self.fsync_count += 1
        finally:
            os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __repr__(self) -> str:
        state = "closed" if self._fd is None else "open"
        return f"RawCaptureWriter({str(self.path)!r}, {len(self._indices)} profiles, {state})"
