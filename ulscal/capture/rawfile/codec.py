"""The codec layer of a ``.ulsraw`` capture: record framing (sync marker, type, length, CRCs),
the JSON payloads, the array block codecs (plain, exact fixed point, constant; zlib, byte
shuffle) and the profile payload (`encode_profile`, `decode_profile`).

The format reference is the docstring of `ulscal.capture.rawfile`.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

from ulscal.capture.errors import RawCaptureError, RawCaptureFormatError
from ulscal.capture.rawfile.header import _CRC, _MAX_ROWS
from ulscal.io.files import to_plain
from ulscal.protocol.profile import ProfileRecord

__all__ = ["SYNC", "REC_HEADER", "REC_PROFILE", "REC_EVENT", "REC_END", "InvalidProfileError",
           "encode_profile", "decode_profile"]

SYNC = b"\xa5ULR"
REC_HEADER, REC_PROFILE, REC_EVENT, REC_END = 1, 2, 3, 4

_FRAME = struct.Struct("<4sBBHII")
_PROFILE_FIXED = struct.Struct("<qqqdbxxxI")
_BLOCK = struct.Struct("<BBBBI")
_FRAME_OVERHEAD = _FRAME.size + _CRC.size            # 20 bytes per record
_MAX_PAYLOAD = 64 << 20

_CODEC_PLAIN, _CODEC_FIXED, _CODEC_CONST = 0, 1, 2
_FLAG_DELTA, _FLAG_ZLIB, _FLAG_SHUFFLE = 1, 2, 4
_MAX_SHIFT = 40
_ZLIB_LEVEL = 1
_RECORD_NAMES = {REC_HEADER: "header", REC_PROFILE: "profile", REC_EVENT: "event", REC_END: "end"}


class InvalidProfileError(RawCaptureError, ValueError):
    """A profile that cannot be stored as given: negative or non-integral index, step or
    timestamp, a value outside the int64 range, or another row count than the header's."""


class _Undecodable(Exception):
    """A record whose CRC passed but whose content does not decode (internal)."""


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
    """The payload of a profile record (see the `ulscal.capture.rawfile` docstring); lossless.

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

