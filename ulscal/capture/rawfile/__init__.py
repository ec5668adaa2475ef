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

Code layout
-----------
One module per layer, each importing only those before it: `ulscal.capture.rawfile.header`
(preamble, `ScanPlan`, `CaptureHeader`) ← `ulscal.capture.rawfile.codec` (record framing, JSON
payloads, array and profile codecs) ← `ulscal.capture.rawfile.reader` (record scanning,
`CaptureSummary`, the readers) ← `ulscal.capture.rawfile.writer` (`RawCaptureWriter`: fsync,
lock, torn tail, resume). Import from ``ulscal.capture.rawfile``: it re-exports their public
names and the private helpers that `ulscal.msis.capture_file` builds its container on.
"""

from __future__ import annotations

from ulscal.capture.rawfile.codec import (REC_END, REC_EVENT, REC_HEADER, REC_PROFILE, SYNC, InvalidProfileError,
                                          decode_profile, encode_profile)
from ulscal.capture.rawfile.header import FORMAT_VERSION, MAGIC, SCHEMA, SUFFIX, CaptureHeader, ScanPlan
from ulscal.capture.rawfile.reader import (CaptureSummary, DamagedRegion, ProfileStream, is_capture_file, iter_profiles,
                                           read_header, summarize)
from ulscal.capture.rawfile.writer import FSYNC_MODES, RawCaptureWriter

# the private helpers that ulscal.msis.capture_file writes and reads its container with
from ulscal.capture.rawfile.codec import _frame, _json_bytes  # noqa: F401
from ulscal.capture.rawfile.header import _PREAMBLE, _preamble, _utc_now  # noqa: F401
from ulscal.capture.rawfile.reader import _records, _Source  # noqa: F401
from ulscal.capture.rawfile.writer import _AppendOnlyFile, _fsync_dir, _lock, _move_tail, _write_all  # noqa: F401

__all__ = [
    "MAGIC", "SYNC", "FORMAT_VERSION", "SCHEMA", "SUFFIX",
    "REC_HEADER", "REC_PROFILE", "REC_EVENT", "REC_END",
    "FSYNC_MODES",
    "ScanPlan", "CaptureHeader", "DamagedRegion", "CaptureSummary", "ProfileStream",
    "InvalidProfileError", "RawCaptureWriter",
    "read_header", "iter_profiles", "summarize", "is_capture_file",
    "encode_profile", "decode_profile",
]
