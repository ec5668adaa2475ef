"""Frames on the wire: COBS, CRC-32, the header, and a streaming decoder that never raises.

A frame on the wire is ::

    0x00 | COBS( header | body | crc32 ) | 0x00

- header (7 bytes, little-endian, layout from the table's ``frame.header``):
  ``version u8`` (``major << 4 | minor``), ``src u8``, ``dst u8``, ``msg_id u8``, ``seq u16``,
  ``flags u8``;
- body: the message's fields (`ulscal.protocol.messages`), 0..`MAX_FRAME_BYTES` − 11 bytes;
- crc32: CRC-32/ISO-HDLC (``zlib.crc32``) of header + body, u32 little-endian;
- COBS (Cheshire & Baker 1999, canonical form) removes every 0x00, so 0x00 delimits frames.
  The leading 0x00 ends whatever garbage came before: a frame whose own bytes are intact is
  decoded whatever happened to its neighbours (a lost delimiter costs one frame, not two).

Public API
----------
``cobs_encode(data) -> bytes`` / ``cobs_decode(data) -> bytes``
``Frame``                        header fields + body; ``Frame.pack()`` gives header+body+crc
``encode_frame(frame) -> bytes`` the wire bytes (delimiters included)
``decode_frame(wire) -> Frame``  one frame, raises `FramingError` (``.kind`` as below)
``FrameDecoder``                 streaming: ``feed(data) -> list[Frame | BadFrame]``,
                                 ``counters`` (`DecoderCounters`), ``reset()``
``BadFrame``, ``BadFrameKind``   the events of bad frames: ``crc``, ``cobs``, ``too_short``,
                                 ``too_long``, ``bad_version`` (+ ``unknown_message``,
                                 ``bad_body``, ``bad_address`` from the message layer)
``wire_time_s(n_bytes, baud)``   time the bytes take on the line (10 bits per byte)

The decoder's work is linear in its input and its memory is bounded by one maximum frame
(`MAX_FRAME_BYTES` before COBS); a flood of garbage without a 0x00 is reported once as
``too_long`` and skipped up to the next delimiter.

Example
-------
>>> f = Frame(VERSION_BYTE, 0, 1, 0x01, 7, 0, b"")
>>> dec = FrameDecoder()
>>> dec.feed(encode_frame(f)[:5]) + dec.feed(encode_frame(f)[5:]) == [f]
True
"""

from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, fields as dc_fields

from ulscal.protocol.errors import FieldError, FramingError
from ulscal.protocol.table import (BROADCAST_ADDRESS, FIXED_TYPES, MAX_FRAME_BYTES, PROTOCOL_MAJOR, TABLE,
                                   VERSION_BYTE)

__all__ = ["cobs_encode", "cobs_decode", "Frame", "encode_frame", "decode_frame", "FrameDecoder", "BadFrame",
           "BadFrameKind", "DecoderCounters", "wire_time_s", "max_wire_bytes", "HEADER_BYTES", "CRC_BYTES",
           "MIN_FRAME_BYTES", "MAX_FRAME_BYTES", "VERSION_BYTE"]

_HEADER = struct.Struct("<" + "".join(FIXED_TYPES[f.type] for f in TABLE.header))
HEADER_BYTES = _HEADER.size
CRC_BYTES = 4
#: shortest valid frame before COBS: header + empty body + crc
MIN_FRAME_BYTES = HEADER_BYTES + CRC_BYTES
_CRC = struct.Struct("<I")
_CHAR_BITS = int(TABLE.timing["char_bits"])

if zlib.crc32(b"123456789") != TABLE.crc_check:  # pragma: no cover - a broken zlib
    raise RuntimeError("zlib.crc32 does not give the CRC-32/ISO-HDLC check value the protocol table states")


def max_wire_bytes(max_frame_bytes: int = MAX_FRAME_BYTES) -> int:
    """Most wire bytes of one COBS-encoded frame of ``max_frame_bytes`` (delimiters excluded)."""
    return max_frame_bytes + max_frame_bytes // 254 + 1


def wire_time_s(n_bytes: int, baud: float) -> float:
    """Time ``n_bytes`` take on an asynchronous serial line at ``baud`` bit/s (10 bits each), s."""
    return n_bytes * _CHAR_BITS / float(baud)


# --------------------------------------------------------------------------- COBS
def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing, canonical form (no 0x00 in the output).

    Parameters
    ----------
    data : bytes-like, length n

    Returns
    -------
    bytes, length n + 1 + n // 254 at most, without any 0x00 and without the delimiter.
    An input ending exactly on a full 254-byte block gets no trailing code byte (as the
    reference C encoder).
    """
    data = bytes(data)
    out = bytearray()
    parts = data.split(b"\x00")
    last = len(parts) - 1
    for k, p in enumerate(parts):
        n = len(p)
        i = 0
        while n - i >= 254:
            out.append(0xFF)
            out += p[i:i + 254]
            i += 254
        if k == last and n > 0 and i == n:
            break
        out.append(n - i + 1)
        out += p[i:]
    return bytes(out)


def _cobs_decode(enc: bytes):
    """COBS-decode a zero-free block; None if a code byte points past the end."""
    out = bytearray()
    n = len(enc)
    i = 0
    while i < n:
        code = enc[i]
        j = i + code
        if j > n:
            return None
        out += enc[i + 1:j]
        i = j
        if code != 0xFF and i < n:
            out.append(0)
    return out


def cobs_decode(data: bytes) -> bytes:
    """Inverse of `cobs_encode`.

    Raises
    ------
    FramingError
        ``kind="cobs"``: empty input, a 0x00 inside, or a code byte pointing past the end.
    """
    data = bytes(data)
    if not data:
        raise FramingError("cobs", "COBS block is empty (a valid encoding has at least one code byte)")
    z = data.find(b"\x00")
    if z >= 0:
        raise FramingError("cobs", f"COBS block contains 0x00 at offset {z}")
    out = _cobs_decode(data)
    if out is None:
        raise FramingError("cobs", f"COBS code byte points past the end of the {len(data)}-byte block")
    return bytes(out)


# --------------------------------------------------------------------------- frames
@dataclass(frozen=True)
class Frame:
    """A frame that passed COBS, length, CRC and version checks (or one to be sent).

    Attributes
    ----------
    version : int
        ``(major << 4) | minor``; `VERSION_BYTE` for this protocol.
    src, dst : int
        Sender and receiver address (host 0, devices 1..247, broadcast 255).
    msg_id : int
        Message id (`ulscal.protocol.table.message_spec`).
    seq : int
        Sender's sequence number, 0..65535.
    flags : int
        `ulscal.protocol.table.FrameFlag` bits.
    body : bytes
        The encoded fields.
    """

    version: int
    src: int
    dst: int
    msg_id: int
    seq: int
    flags: int
    body: bytes

    @property
    def major(self) -> int:
        return self.version >> 4

    @property
    def minor(self) -> int:
        return self.version & 0x0F

    def pack(self) -> bytes:
        """Header + body + CRC-32, before COBS (raises `FieldError` for a header value out of range)."""
        for name, hi in (("version", 0xFF), ("src", 0xFF), ("dst", 0xFF), ("msg_id", 0xFF), ("seq", 0xFFFF),
                         ("flags", 0xFF)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= hi:
                raise FieldError(f"frame header {name} must be an int in 0..{hi}; got {v!r}")
        raw = _HEADER.pack(self.version, self.src, self.dst, self.msg_id, self.seq, self.flags) + bytes(self.body)
        return raw + _CRC.pack(zlib.crc32(raw))


def encode_frame(frame: Frame, *, max_frame_bytes: int = MAX_FRAME_BYTES) -> bytes:
    """The wire bytes of a frame: ``0x00 + COBS(header + body + crc) + 0x00``.

    Raises
    ------
    FieldError
        A header value out of range.
    FramingError
        ``kind="too_long"``: header + body + crc longer than ``max_frame_bytes``.
    """
    raw = frame.pack()
    if len(raw) > max_frame_bytes:
        raise FramingError("too_long", f"frame of {len(raw)} bytes (msg_id 0x{frame.msg_id:02X}) exceeds the "
                                       f"{max_frame_bytes}-byte maximum; split the data into chunks")
    return b"\x00" + cobs_encode(raw) + b"\x00"


class BadFrameKind(str, enum.Enum):
    """Why a received frame was dropped (the `BadFrame` event kinds and `FramingError.kind`)."""

    CRC = "crc"                          #: CRC-32 mismatch (noise)
    COBS = "cobs"                        #: a COBS code byte points past the end of the frame
    TOO_SHORT = "too_short"              #: fewer than header + crc bytes
    TOO_LONG = "too_long"                #: longer than the maximum frame (or a delimiter-free flood)
    BAD_VERSION = "bad_version"          #: another protocol major version
    UNKNOWN_MESSAGE = "unknown_message"  #: a message id this table does not define
    BAD_BODY = "bad_body"                #: the body does not parse as the message's fields
    BAD_ADDRESS = "bad_address"          #: src/dst break the addressing rules for this message


@dataclass(frozen=True)
class BadFrame:
    """A dropped frame, reported by the streaming decoders (never raised).

    Attributes
    ----------
    kind : BadFrameKind
    detail : str
        What exactly was wrong, with the offending values.
    size_bytes : int
        Bytes between the delimiters (encoded size) that were dropped.
    offset : int
        Stream offset (bytes fed so far) of the delimiter that ended the bad frame (for
        ``too_long``: where the limit was crossed).
    frame : Frame or None
        The CRC-valid frame for ``bad_version``, ``unknown_message``, ``bad_body``, ``bad_address``
        (its header can be trusted); None otherwise.
    """

    kind: BadFrameKind
    detail: str
    size_bytes: int
    offset: int
    frame: Frame | None = None


@dataclass
class DecoderCounters:
    """Running totals of a streaming decoder (one object shared by the frame and message layers).

    ``bytes`` fed, good ``frames`` (frames that passed framing; the message layer may still
    drop them as ``unknown_message`` / ``bad_body`` / ``bad_address``), ``messages`` decoded, one
    counter per `BadFrameKind`, and ``not_addressed``: good frames for another address (dropped
    silently when the decoder has an ``address``).
    """

    bytes: int = 0
    frames: int = 0
    messages: int = 0
    not_addressed: int = 0
    crc: int = 0
    cobs: int = 0
    too_short: int = 0
    too_long: int = 0
    bad_version: int = 0
    unknown_message: int = 0
    bad_body: int = 0
    bad_address: int = 0

    @property
    def bad_frames(self) -> int:
        """All dropped frames (every `BadFrameKind`)."""
        return sum(getattr(self, k.value) for k in BadFrameKind)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dc_fields(self)} | {"bad_frames": self.bad_frames}


def _check_raw(raw, max_frame_bytes: int):
    """(Frame, None) or (None, (kind, detail, frame|None)) for a COBS-decoded frame."""
    n = len(raw)
    if n > max_frame_bytes:
        return None, (BadFrameKind.TOO_LONG, f"{n}-byte frame exceeds the {max_frame_bytes}-byte maximum", None)
    if n < MIN_FRAME_BYTES:
        return None, (BadFrameKind.TOO_SHORT, f"{n}-byte frame is shorter than header + crc ({MIN_FRAME_BYTES})",
                      None)
    got = int.from_bytes(raw[n - 4:], "little")
    want = zlib.crc32(memoryview(raw)[:n - 4])
    if got != want:
        return None, (BadFrameKind.CRC, f"CRC-32 0x{got:08x} != 0x{want:08x} over {n - 4} bytes", None)
    version, src, dst, msg_id, seq, flags = _HEADER.unpack_from(raw, 0)
    frame = Frame(version, src, dst, msg_id, seq, flags, bytes(raw[HEADER_BYTES:n - 4]))
    if version >> 4 != PROTOCOL_MAJOR:
        return None, (BadFrameKind.BAD_VERSION,
                      f"frame from address {src} speaks protocol {version >> 4}.{version & 15}; this host speaks "
                      f"{PROTOCOL_MAJOR}.x (major versions are incompatible: upgrade the older side)", frame)
    return frame, None


def decode_frame(wire: bytes, *, max_frame_bytes: int = MAX_FRAME_BYTES) -> Frame:
    """Decode one frame (with or without its 0x00 delimiters).

    Raises
    ------
    FramingError
        ``.kind`` is the `BadFrameKind` value (``"cobs"``, ``"too_short"``, ``"too_long"``,
        ``"crc"``, ``"bad_version"``).
    """
    enc = bytes(wire).strip(b"\x00")
    if len(enc) > max_wire_bytes(max_frame_bytes):
        raise FramingError("too_long", f"{len(enc)} encoded bytes exceed the maximum frame")
    if not enc:
        raise FramingError("too_short", "no frame bytes between the delimiters")
    raw = cobs_decode(enc)
    frame, bad = _check_raw(raw, max_frame_bytes)
    if bad is not None:
        raise FramingError(bad[0].value, bad[1])
    return frame


class FrameDecoder:
    """Streaming frame decoder: bytes in, `Frame` objects and `BadFrame` events out, in order.

    It never raises on its input, resynchronises at every 0x00 (a corrupted frame costs that
    frame only), and holds at most one maximum-size frame in memory.

    Parameters
    ----------
    address : int, optional
        Accept only frames addressed to it or broadcast; others are dropped silently and
        counted as ``counters.not_addressed`` (a host passes 0, a device its own address).
    max_frame_bytes : int
        Largest frame (header + body + crc before COBS) accepted.

    Examples
    --------
    >>> dec = FrameDecoder(address=0)
    >>> for item in dec.feed(serial_port.read(4096)):      # doctest: +SKIP
    ...     if isinstance(item, BadFrame): log(item.kind, item.detail)
    ...     else: handle(item)
    """

    def __init__(self, *, address: int | None = None, max_frame_bytes: int = MAX_FRAME_BYTES):
        if address is not None and not (isinstance(address, int) and 0 <= address <= 255):
            raise FieldError(f"address must be 0..255 or None; got {address!r}")
        self.address = address
        self.max_frame_bytes = int(max_frame_bytes)
        self._max_enc = max_wire_bytes(self.max_frame_bytes)
        self.counters = DecoderCounters()
        self.reset()

    def reset(self) -> None:
        """Drop a partial frame (e.g. after a port reopen); the counters are kept."""
        self._buf = bytearray()
        self._discard = False

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete frame held (never more than one maximum encoded frame)."""
        return len(self._buf)

    def _bad(self, out: list, kind: BadFrameKind, detail: str, size: int, offset: int, frame=None) -> None:
        c = self.counters
        setattr(c, kind.value, getattr(c, kind.value) + 1)
        out.append((BadFrame(kind, detail, size, offset, frame), size, offset))

    def _segment(self, seg: bytes, out: list, offset: int) -> None:
        n = len(seg)
        if n > self._max_enc:
            self._bad(out, BadFrameKind.TOO_LONG, f"{n} encoded bytes exceed the maximum frame", n, offset)
            return
        raw = _cobs_decode(seg)
        if raw is None:
            self._bad(out, BadFrameKind.COBS, f"COBS code byte points past the end of the {n}-byte frame", n, offset)
            return
        frame, bad = _check_raw(raw, self.max_frame_bytes)
        if bad is not None:
            self._bad(out, bad[0], bad[1], n, offset, bad[2])
            return
        a = self.address
        if a is not None and frame.dst != a and frame.dst != BROADCAST_ADDRESS:
            self.counters.not_addressed += 1
            return
        self.counters.frames += 1
        out.append((frame, n, offset))

    def feed(self, data: bytes) -> list:
        """Consume bytes; return the frames completed (and bad-frame events) in stream order.

        Parameters
        ----------
        data : bytes-like
            Any amount, cut anywhere (a frame may span many calls).

        Returns
        -------
        list of Frame | BadFrame
        """
        return [item for item, _, _ in self._feed(data)]

    def _feed(self, data: bytes) -> list:
        """`feed`, with each item's encoded size and stream offset: ``[(item, size, offset), ...]``."""
        out: list = []
        if not data:
            return out
        data = bytes(data)
        c = self.counters
        pos = c.bytes
        c.bytes += len(data)
        parts = data.split(b"\x00")
        tail = parts.pop()
        for i, p in enumerate(parts):
            end = pos + len(p)  # offset of this part's delimiter
            pos = end + 1
            if i == 0:
                if self._discard:  # the rest of an over-long flood; already reported
                    self._discard = False
                    self._buf.clear()
                    continue
                if self._buf:
                    if len(self._buf) + len(p) > self._max_enc:
                        size = len(self._buf) + len(p)
                        self._buf.clear()
                        self._bad(out, BadFrameKind.TOO_LONG, f"{size} encoded bytes exceed the maximum frame",
                                  size, end)
                        continue
                    p = bytes(self._buf) + p
                    self._buf.clear()
            if p:
                self._segment(p, out, end)
        if tail:
            if self._discard:
                pass
            elif len(self._buf) + len(tail) > self._max_enc:
                size = len(self._buf) + len(tail)
                self._buf.clear()
                self._discard = True
                self._bad(out, BadFrameKind.TOO_LONG,
                          f"{size} bytes without a delimiter exceed the maximum frame; skipping to the next 0x00",
                          size, c.bytes)
            else:
                self._buf += tail
        return out
