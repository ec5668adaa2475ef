"""Profile compression: what the head sends for one `ProfileRecord`, exactly invertible.

The device quantises a profile (`quantize_profile`), then encodes it (`encode_profile`); the
host decodes the very same record (`decode_profile`)::

    decode_profile(encode_profile(r)).same_as(quantize_profile(r))      # always, exactly

Quantisation (steps from the table's ``types.profile``)
-------------------------------------------------------
- ``u_px`` to ``U_STEP_PX`` = 1/64 px (round half to even). A uniform quantiser of step q has
  RMS error q/√12 = 0.0045 px; added in quadrature to the ≥ 0.1 px speckle-limited stripe noise
  it raises the noise by ≤ 0.1 % (√(0.1² + 0.0045²) = 0.1001 px), far below anything a
  calibration or a measurement can resolve. Valid rows must satisfy |u_px| ≤ 2²⁰ px.
- ``peak_dn`` to ``PEAK_STEP_DN`` = 1 DN: lossless for detectors that report the peak of an
  integer image minus an integer background (every ADC, and `ulscal.laser.peaks`); for a
  fractional (fitted or averaged-background) peak the error RMS is 0.29 DN, the ADC's own LSB
  quantisation and below its read noise. |peak_dn| ≤ 2²⁴ DN.
- rows without bit 0 (VALID) of ``quality`` carry no stripe: u_px and peak_dn become 0, their
  quality byte is kept.
- ``exposure_us`` to the nearest IEEE binary32; ``index`` u32, ``step`` i32, ``timestamp_us``
  u64 must fit (else `ulscal.errors.OutOfRangeError`).

Encoding (the blob, also the body of a ``profile`` message after its u16 length)
---------------------------------------------------------------------------------
fixed header (table ``types.profile.header``, 23 bytes, little-endian)::

    index u32 | step i32 | direction i8 | timestamp_us u64 | exposure_us f32 | n_rows u16

then unsigned LEB128 varints (7 bits per byte, low group first, bit 7 = more follows,
canonical: at most 5 bytes, no trailing 0x80-padding):

1. ``n_runs`` and ``n_runs`` pairs ``(quality, run_rows)``: the quality byte of every row,
   run-length coded (adjacent runs differ, runs ≥ 1, sum = n_rows). Bit 0 gives validity,
   so invalid gaps cost one pair each and the flag bits are "packed" for free when constant;
2. for the V valid rows in order, ``zigzag(q_u[i] − q_u[i−1])`` with ``q_u = u_px / U_STEP_PX``
   and q_u[−1] = 0 (zigzag: 0, −1, 1, −2 → 0, 1, 2, 3);
3. likewise ``zigzag(q_peak[i] − q_peak[i−1])`` with ``q_peak = peak_dn / PEAK_STEP_DN``.

The decoder requires exactly 1 + 2·n_runs + 2·V varints and checks every structural rule, so
truncation, trailing bytes and most corruptions give `CorruptProfileError`. A value flip that
stays in range is caught by the frame's CRC-32 (which the streaming decoders check first), not
here. Size: ≈ 2.0–2.3 bytes per valid row on realistic stripes (PROTOCOL.md, measured by
``benchmarks/protocol.py``) against 7 bytes for fixed-width f32 u + u16 peak + u8 quality.

Public API
----------
``quantize_profile(rec) -> ProfileRecord``   the values the device sends
``encode_profile(rec) -> bytes``             blob of ``quantize_profile(rec)``
``decode_profile(blob) -> ProfileRecord``    raises `CorruptProfileError`
``U_STEP_PX``, ``PEAK_STEP_DN``, ``FIXED_WIDTH_BYTES_PER_ROW`` (7), ``PROFILE_HEADER_BYTES`` (23)
"""

from __future__ import annotations

import math
import struct

import numpy as np

from ulscal.errors import OutOfRangeError
from ulscal.protocol.errors import CorruptProfileError, MessageTableError
from ulscal.protocol.profile import VALID, ProfileRecord
from ulscal.protocol.table import FIXED_TYPES, TABLE

__all__ = ["quantize_profile", "encode_profile", "decode_profile", "U_STEP_PX", "PEAK_STEP_DN",
           "U_LIMIT_PX", "PEAK_LIMIT_DN", "FIXED_WIDTH_BYTES_PER_ROW", "PROFILE_HEADER_BYTES"]

_P = TABLE.profile
U_STEP_PX = float(_P["u_step_px"])
PEAK_STEP_DN = float(_P["peak_step_dn"])
U_LIMIT_PX = float(_P["u_limit_px"])
PEAK_LIMIT_DN = float(_P["peak_limit_dn"])
_MAX_VARINT = int(_P["max_varint_bytes"])
#: a plain fixed-width row: f32 u_px + u16 peak_dn + u8 quality
FIXED_WIDTH_BYTES_PER_ROW = 7

_HDR_FIELDS = tuple(f.name for f in TABLE.profile_header)
if sorted(_HDR_FIELDS) != sorted(("index", "step", "direction", "timestamp_us", "exposure_us", "n_rows")):
    raise MessageTableError(f"types.profile.header must hold index, step, direction, timestamp_us, exposure_us, "
                            f"n_rows; got {_HDR_FIELDS}")
if not (U_STEP_PX > 0 and PEAK_STEP_DN > 0 and 0 < _MAX_VARINT <= 9):
    raise MessageTableError(f"bad profile constants in the table: {_P}")
_HDR = struct.Struct("<" + "".join(FIXED_TYPES[f.type] for f in TABLE.profile_header))
_HDR_TYPES = {f.name: f.type for f in TABLE.profile_header}
PROFILE_HEADER_BYTES = _HDR.size
_QU_LIMIT = int(round(U_LIMIT_PX / U_STEP_PX))
_QP_LIMIT = int(round(PEAK_LIMIT_DN / PEAK_STEP_DN))
_VAL_LIMIT = 1 << (7 * _MAX_VARINT)
if 4 * max(_QU_LIMIT, _QP_LIMIT) + 2 > _VAL_LIMIT:
    raise MessageTableError("profile limits do not fit max_varint_bytes after delta + zigzag")
_INT_RANGES = {"u8": (0, 2**8 - 1), "u16": (0, 2**16 - 1), "u32": (0, 2**32 - 1), "u64": (0, 2**64 - 1),
               "i8": (-2**7, 2**7 - 1), "i16": (-2**15, 2**15 - 1), "i32": (-2**31, 2**31 - 1),
               "i64": (-2**63, 2**63 - 1)}
_F32_MAX = float(np.finfo(np.float32).max)


# --------------------------------------------------------------------------- varints
def _varint_encode(v: np.ndarray) -> bytes:
    """LEB128 of non-negative int64 values < 2**(7*_MAX_VARINT), vectorised."""
    v = v.astype(np.uint64, copy=False)
    if v.size == 0:
        return b""
    n = np.ones(v.shape, dtype=np.int64)
    for k in range(1, _MAX_VARINT):
        n += v >= np.uint64(1 << (7 * k))
    if int(n.max()) == 1:
        return v.astype(np.uint8).tobytes()
    starts = np.cumsum(n) - n
    idx = np.repeat(np.arange(v.size), n)
    k = np.arange(int(starts[-1] + n[-1])) - starts[idx]
    byte = (v[idx] >> (np.uint64(7) * k.astype(np.uint64))) & np.uint64(0x7F)
    cont = (k < n[idx] - 1).astype(np.uint64) << np.uint64(7)
    return (byte | cont).astype(np.uint8).tobytes()


def _varint_decode(buf) -> np.ndarray:
    """Inverse of `_varint_encode` (int64 values); raises CorruptProfileError."""
    b = np.frombuffer(buf, dtype=np.uint8)
    if b.size == 0:
        return np.zeros(0, dtype=np.int64)
    term = b < 0x80
    if term.all():
        return b.astype(np.int64)
    if not term[-1]:
        raise CorruptProfileError("profile blob ends inside a varint (truncated)")
    ends = np.flatnonzero(term)
    starts = np.empty_like(ends)
    starts[0] = 0
    starts[1:] = ends[:-1] + 1
    lens = ends - starts + 1
    if int(lens.max()) > _MAX_VARINT:
        at = int(starts[np.argmax(lens)])
        raise CorruptProfileError(f"varint of {int(lens.max())} bytes at offset {at} (at most {_MAX_VARINT})")
    over = (lens > 1) & (b[ends] == 0)
    if over.any():
        raise CorruptProfileError(f"non-canonical (zero-padded) varint at offset {int(starts[np.argmax(over)])}")
    k = (np.arange(b.size) - np.repeat(starts, lens)).astype(np.uint64)
    parts = (b & 0x7F).astype(np.uint64) << (np.uint64(7) * k)
    return np.add.reduceat(parts, starts).astype(np.int64)


def _zigzag(d: np.ndarray) -> np.ndarray:
    return (d << 1) ^ (d >> 63)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return (z >> 1) ^ -(z & 1)


# --------------------------------------------------------------------------- quantisation
def _check_int(name: str, value) -> int:
    lo, hi = _INT_RANGES[_HDR_TYPES[name]]
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise OutOfRangeError(f"profile {name} must be an integer; got {type(value).__name__} {value!r}")
    if not lo <= int(value) <= hi:
        raise OutOfRangeError(f"profile {name}={value} does not fit the wire type {_HDR_TYPES[name]} ({lo}..{hi})")
    return int(value)


def _quantize_rows(x: np.ndarray, valid: np.ndarray, step: float, limit: float, what: str, unit: str):
    """Integer quanta of the valid rows (int64) and the dequantised full array (float64)."""
    xv = x[valid]
    bad = ~np.isfinite(xv) | (np.abs(xv) > limit)
    if bad.any():
        row = int(np.flatnonzero(valid)[np.argmax(bad)])
        raise OutOfRangeError(f"{what}[{row}] = {x[row]!r} {unit} on a valid row is not finite or beyond "
                              f"±{limit:g} {unit}; the wire cannot carry it (clear the row's VALID bit?)")
    q = np.rint(xv / step).astype(np.int64)
    full = np.zeros(x.shape, dtype=np.float64)
    full[valid] = q * step
    return q, full


def quantize_profile(rec: ProfileRecord) -> ProfileRecord:
    """The profile exactly as the device sends it (module docstring, "Quantisation").

    Parameters
    ----------
    rec : ProfileRecord
        ``u_px`` (H,) px, ``peak_dn`` (H,) DN, ``quality`` (H,) uint8, H ≤ 65535.

    Returns
    -------
    ProfileRecord
        New arrays: ``u_px`` on the 1/64 px grid, ``peak_dn`` on the 1 DN grid, both 0 on rows
        without VALID; ``exposure_us`` rounded to binary32; the rest unchanged. Idempotent.

    Raises
    ------
    ulscal.errors.OutOfRangeError
        A non-finite or out-of-range value on a valid row, or a header value that does not fit
        its wire type (the message names the row / field and the value).
    """
    if not isinstance(rec, ProfileRecord):
        raise TypeError(f"quantize_profile needs a ProfileRecord; got {type(rec).__name__}")
    H = rec.n_rows
    if H > _INT_RANGES[_HDR_TYPES["n_rows"]][1]:
        raise OutOfRangeError(f"profile has {H} rows; the wire carries at most 65535")
    e = rec.exposure_us
    if isinstance(e, (bool, np.bool_)) or not isinstance(e, (int, float, np.integer, np.floating)):
        raise OutOfRangeError(f"profile exposure_us must be a number; got {type(e).__name__} {e!r}")
    if not (math.isfinite(float(e)) and 0.0 <= float(e) <= _F32_MAX):
        raise OutOfRangeError(f"profile exposure_us={e!r} must be finite, ≥ 0 and fit a binary32")
    e32 = float(np.float32(e))
    if not math.isfinite(e32):
        raise OutOfRangeError(f"profile exposure_us={e!r} overflows a binary32")
    valid = rec.valid
    _, u = _quantize_rows(rec.u_px, valid, U_STEP_PX, U_LIMIT_PX, "u_px", "px")
    _, pk = _quantize_rows(rec.peak_dn, valid, PEAK_STEP_DN, PEAK_LIMIT_DN, "peak_dn", "DN")
    return ProfileRecord(index=_check_int("index", rec.index), step=_check_int("step", rec.step),
                         direction=_check_int("direction", rec.direction),
                         timestamp_us=_check_int("timestamp_us", rec.timestamp_us), exposure_us=e32,
                         u_px=u, peak_dn=pk, quality=rec.quality.copy())


# --------------------------------------------------------------------------- encode / decode
def encode_profile(rec: ProfileRecord) -> bytes:
    """Blob of ``quantize_profile(rec)`` (module docstring, "Encoding").

    Parameters
    ----------
    rec : ProfileRecord

    Returns
    -------
    bytes
        23-byte header + varints; about 2 bytes per valid row on realistic stripes.

    Raises
    ------
    ulscal.errors.OutOfRangeError
        As `quantize_profile`.
    """
    q = quantize_profile(rec)
    H = q.n_rows
    hdr = {"index": q.index, "step": q.step, "direction": q.direction, "timestamp_us": q.timestamp_us,
           "exposure_us": q.exposure_us, "n_rows": H}
    head = _HDR.pack(*(hdr[n] for n in _HDR_FIELDS))
    qual = q.quality
    if H:
        starts = np.flatnonzero(np.concatenate(([True], qual[1:] != qual[:-1])))
        runs = np.diff(np.append(starts, H))
        pairs = np.empty(2 * starts.size, dtype=np.int64)
        pairs[0::2] = qual[starts]
        pairs[1::2] = runs
    else:
        pairs = np.zeros(0, dtype=np.int64)
    valid = (qual & VALID) != 0
    qu = np.rint(q.u_px[valid] / U_STEP_PX).astype(np.int64)
    qp = np.rint(q.peak_dn[valid] / PEAK_STEP_DN).astype(np.int64)
    ints = np.concatenate(([pairs.size // 2], pairs, _zigzag(np.diff(qu, prepend=0)),
                           _zigzag(np.diff(qp, prepend=0)))).astype(np.int64)
    return head + _varint_encode(ints)


def decode_profile(blob: bytes) -> ProfileRecord:
    """Inverse of `encode_profile`.

    Parameters
    ----------
    blob : bytes-like

    Returns
    -------
    ProfileRecord
        Equal (`ProfileRecord.same_as`) to ``quantize_profile`` of the encoded record.

    Raises
    ------
    CorruptProfileError
        Truncated header or varints, trailing bytes, a bad direction or exposure, quality runs
        that do not tile the rows, values beyond the limits — the message says which.
    """
    blob = bytes(blob)
    if len(blob) < PROFILE_HEADER_BYTES:
        raise CorruptProfileError(f"profile blob of {len(blob)} bytes is shorter than its "
                                  f"{PROFILE_HEADER_BYTES}-byte header")
    h = dict(zip(_HDR_FIELDS, _HDR.unpack_from(blob, 0)))
    H = h.pop("n_rows")
    if h["direction"] not in (-1, 1):
        raise CorruptProfileError(f"profile direction {h['direction']} is not +1 or -1")
    if not (math.isfinite(h["exposure_us"]) and h["exposure_us"] >= 0.0):
        raise CorruptProfileError(f"profile exposure_us {h['exposure_us']!r} is not finite and ≥ 0")
    vals = _varint_decode(memoryview(blob)[PROFILE_HEADER_BYTES:])
    if vals.size == 0:
        raise CorruptProfileError("profile blob has no row data (n_runs missing)")
    n_runs = int(vals[0])
    need = 1 + 2 * n_runs
    if n_runs > H or (H > 0 and n_runs == 0) or vals.size < need:
        raise CorruptProfileError(f"profile claims {n_runs} quality runs for {H} rows with {vals.size - 1} values")
    qv = vals[1:need:2]
    rl = vals[2:need:2]
    if n_runs:
        if int(qv.max()) > 255 or int(rl.min()) < 1 or int(rl.sum()) != H or bool(np.any(qv[1:] == qv[:-1])):
            raise CorruptProfileError(f"quality runs do not tile the {H} rows (values ≤ 255, runs ≥ 1, sum "
                                      f"{int(rl.sum())}, adjacent runs distinct)")
    quality = np.repeat(qv.astype(np.uint8), rl)
    valid = (quality & VALID) != 0
    V = int(np.count_nonzero(valid))
    if vals.size != need + 2 * V:
        raise CorruptProfileError(f"profile holds {vals.size} varints; {V} valid rows need {need + 2 * V}")
    qu = np.cumsum(_unzigzag(vals[need:need + V]))
    qp = np.cumsum(_unzigzag(vals[need + V:]))
    if V and (int(np.abs(qu).max()) > _QU_LIMIT or int(np.abs(qp).max()) > _QP_LIMIT):
        raise CorruptProfileError("profile u_px or peak_dn beyond the wire limits")
    u = np.zeros(H, dtype=np.float64)
    pk = np.zeros(H, dtype=np.float64)
    u[valid] = qu * U_STEP_PX
    pk[valid] = qp * PEAK_STEP_DN
    return ProfileRecord(u_px=u, peak_dn=pk, quality=quality, **h)
