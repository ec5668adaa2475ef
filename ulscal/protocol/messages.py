"""The message codec, built at import from the message table (``messages.json``).

Nothing here hard-codes a message: every body layout comes from `ulscal.protocol.table.TABLE`.
A body is the message's fields in table order, little-endian, no padding: fixed-width types
(u8 … i64, f32, f64, bool) as themselves, ``str`` as u8 length + UTF-8, ``bytes`` as u16 length
+ data, ``profile`` as u16 length + the `ulscal.protocol.compress` blob.

Public API
----------
``encode_message(msg, fields=None, *, seq, src, dst, flags=0) -> bytes``
    Wire bytes of one message (a complete frame, delimiters included). ``msg`` is a name
    (``"set_params"``) or an id (``0x03``). Raises `UnknownMessageError`, `FieldError`,
    `AddressError`, `FramingError` (too long).
``decode_message(data) -> Message``
    One frame (wire bytes or a `Frame`) to a `Message`; raises the typed errors.
``MessageDecoder``
    Streaming: ``feed(data) -> list[Message | BadFrame]``, never raises on input; reports
    ``crc``, ``cobs``, ``too_short``, ``too_long``, ``bad_version``, ``unknown_message``,
    ``bad_body``, ``bad_address`` as `BadFrame` events and counts them in ``counters``.
``Message``
    ``name``, ``msg_id``, ``seq``, ``src``, ``dst``, ``flags``, ``fields`` (dict; a ``profile``
    field is a `ProfileRecord`); ``msg["field"]``, ``msg.profile``, ``msg.same_as(other)``.

Addressing (checked on encode, reported as ``bad_address`` on decode): a host→device command
goes from the host (0) to one device (1..247) or, if the table marks it ``broadcast``, to 255;
a device→host message goes from a device (1..247) to the host (0).

Versioning: frames of another major version are ``bad_version``. A frame of a *newer minor*
version may carry fields appended after the ones this table knows; they are ignored. From an
equal or older minor version the body must match exactly the fields of that version; the fields a
later minor appended (``since_minor``) decode as ``None``.

Example
-------
>>> wire = encode_message("move_to_step", {"step": -1200}, seq=5, src=0, dst=1)
>>> m = decode_message(wire)
>>> (m.name, m["step"], m.seq)
('move_to_step', -1200, 5)
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ulscal.protocol.compress import decode_profile, encode_profile
from ulscal.protocol.errors import (AddressError, CorruptProfileError, FieldError, FramingError,
                                    UnknownMessageError)
from ulscal.protocol.framing import (BadFrame, BadFrameKind, Frame, FrameDecoder, decode_frame, encode_frame)
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.table import (BROADCAST_ADDRESS, DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN, FIXED_TYPES,
                                   HOST_ADDRESS, MAX_FRAME_BYTES, PROTOCOL_MINOR, TABLE, VARIABLE_TYPES,
                                   VERSION_BYTE, MessageSpec, message_spec)

__all__ = ["Message", "encode_message", "decode_message", "MessageDecoder", "message_spec", "check_addresses"]

_INT_RANGES = {"u8": (0, 2**8 - 1), "u16": (0, 2**16 - 1), "u32": (0, 2**32 - 1), "u64": (0, 2**64 - 1),
               "i8": (-2**7, 2**7 - 1), "i16": (-2**15, 2**15 - 1), "i32": (-2**31, 2**31 - 1),
               "i64": (-2**63, 2**63 - 1)}
_F32_MAX = float(np.finfo(np.float32).max)
_LEN = {1: struct.Struct("<B"), 2: struct.Struct("<H")}


@dataclass(frozen=True, eq=False)
class Message:
    """A decoded (or to-be-sent) message.

    Attributes
    ----------
    name : str
        Table name, e.g. ``"status"``.
    msg_id : int
        Table id, e.g. ``0x89``.
    seq : int
        Sender's sequence number (u16).
    src, dst : int
        Addresses (host 0, devices 1..247, broadcast 255).
    flags : int
        `ulscal.protocol.table.FrameFlag` bits (RETRY, REPLAY, SYNC).
    fields : dict
        Field name → value: int, float, bool, str, bytes, or `ProfileRecord` for ``profile``.
    version : int
        Version byte of the frame, ``(major << 4) | minor``.
    """

    name: str
    msg_id: int
    seq: int
    src: int
    dst: int
    flags: int
    fields: dict
    version: int = VERSION_BYTE

    def __getitem__(self, key: str):
        return self.fields[key]

    @property
    def profile(self) -> ProfileRecord | None:
        """The `ProfileRecord` of a ``profile`` message, else None."""
        p = self.fields.get("profile")
        return p if isinstance(p, ProfileRecord) else None

    def same_as(self, other: "Message") -> bool:
        """Equality of header and every field (profiles compared with `ProfileRecord.same_as`)."""
        if not isinstance(other, Message):
            return False
        if (self.name, self.msg_id, self.seq, self.src, self.dst, self.flags, self.version) != \
                (other.name, other.msg_id, other.seq, other.src, other.dst, other.flags, other.version):
            return False
        if self.fields.keys() != other.fields.keys():
            return False
        for k, a in self.fields.items():
            b = other.fields[k]
            if isinstance(a, ProfileRecord):
                if not a.same_as(b):
                    return False
            elif type(a) is not type(b) or a != b:
                return False
        return True


# --------------------------------------------------------------------------- field checks
def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _check_value(spec: MessageSpec, f, v):
    """Validate and normalise one field value for encoding (raises FieldError)."""
    t = f.type
    where = f"{spec.name}.{f.name} ({t})"
    if t in _INT_RANGES:
        if not _is_int(v):
            raise FieldError(f"{where} must be an integer; got {type(v).__name__} {v!r}")
        lo, hi = _INT_RANGES[t]
        if not lo <= int(v) <= hi:
            raise FieldError(f"{where} = {v} is outside {lo}..{hi}")
        v = int(v)
        if f.enum is not None and v not in TABLE.enums[f.enum].values():
            raise FieldError(f"{where} = {v} is not a value of enum {f.enum!r} {TABLE.enums[f.enum]}")
        return v
    if t == "bool":
        if isinstance(v, (bool, np.bool_)) or (_is_int(v) and int(v) in (0, 1)):
            return int(bool(v))
        raise FieldError(f"{where} must be a bool (or 0/1); got {type(v).__name__} {v!r}")
    if t in ("f32", "f64"):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise FieldError(f"{where} must be a number; got {type(v).__name__} {v!r}")
        x = float(v)
        if not math.isfinite(x) or (t == "f32" and abs(x) > _F32_MAX):
            raise FieldError(f"{where} = {v!r} is not finite as {t}")
        return x
    if t == "str":
        if not isinstance(v, str):
            raise FieldError(f"{where} must be a str; got {type(v).__name__} {v!r}")
        b = v.encode("utf-8")
        if len(b) > 255:
            raise FieldError(f"{where} is {len(b)} bytes of UTF-8; at most 255")
        return b
    if t == "bytes":
        if not isinstance(v, (bytes, bytearray, memoryview)):
            raise FieldError(f"{where} must be bytes; got {type(v).__name__}")
        b = bytes(v)
        if len(b) > 0xFFFF:
            raise FieldError(f"{where} is {len(b)} bytes; at most 65535 (use chunks)")
        return b
    if t == "profile":
        if not isinstance(v, ProfileRecord):
            raise FieldError(f"{where} must be a ProfileRecord; got {type(v).__name__}")
        b = encode_profile(v)
        if len(b) > 0xFFFF:
            raise FieldError(f"{where} encodes to {len(b)} bytes; at most 65535")
        return b
    raise FieldError(f"{where}: unsupported type")  # pragma: no cover - the table loader rejects it


class _Codec:
    """Body encoder/decoder of one message, compiled from its `MessageSpec`.

    ``minor`` below the table's: the body of that older minor version, which holds only the fields
    with ``since_minor <= minor``; `decode` gives the later fields as ``None``.
    """

    def __init__(self, spec: MessageSpec, minor: int = PROTOCOL_MINOR):
        self.spec = spec
        self.names = frozenset(spec.field_names)
        self.absent = tuple(f.name for f in spec.fields if f.since_minor > minor)
        self.segments = []  # ("fixed", Struct, fields) | ("var", field)
        run: list = []
        for f in (f for f in spec.fields if f.since_minor <= minor):
            if f.fixed:
                run.append(f)
            else:
                if run:
                    self.segments.append(("fixed", struct.Struct("<" + "".join(FIXED_TYPES[x.type] for x in run)),
                                          tuple(run)))
                    run = []
                self.segments.append(("var", f))
        if run:
            self.segments.append(("fixed", struct.Struct("<" + "".join(FIXED_TYPES[x.type] for x in run)), tuple(run)))

    def encode(self, fields) -> bytes:
        spec = self.spec
        if fields is None:
            fields = {}
        if not isinstance(fields, Mapping):
            raise FieldError(f"{spec.name}: fields must be a mapping of name -> value; got {type(fields).__name__}")
        keys = set(fields)
        if keys != self.names:
            missing = sorted(self.names - keys)
            extra = sorted(str(k) for k in keys - self.names)
            raise FieldError(f"{spec.name}: missing fields {missing}, unexpected fields {extra}; "
                             f"it has {list(spec.field_names)}")
        out = []
        for seg in self.segments:
            if seg[0] == "fixed":
                out.append(seg[1].pack(*(_check_value(spec, f, fields[f.name]) for f in seg[2])))
            else:
                f = seg[1]
                b = _check_value(spec, f, fields[f.name])
                out.append(_LEN[VARIABLE_TYPES[f.type]].pack(len(b)))
                out.append(b)
        return b"".join(out)

    def decode(self, body: bytes, allow_trailing: bool) -> dict:
        spec = self.spec
        n = len(body)
        pos = 0
        out = {}
        for seg in self.segments:
            if seg[0] == "fixed":
                st = seg[1]
                if pos + st.size > n:
                    raise FieldError(f"{spec.name}: body of {n} bytes ends inside its fixed fields "
                                     f"{[f.name for f in seg[2]]}")
                vals = st.unpack_from(body, pos)
                pos += st.size
                for f, v in zip(seg[2], vals):
                    t = f.type
                    if t == "bool":
                        if v > 1:
                            raise FieldError(f"{spec.name}.{f.name} (bool) = {v}")
                        v = bool(v)
                    elif t in ("f32", "f64"):
                        if not math.isfinite(v):
                            raise FieldError(f"{spec.name}.{f.name} ({t}) = {v!r} is not finite")
                    elif f.enum is not None and v not in TABLE.enums[f.enum].values():
                        raise FieldError(f"{spec.name}.{f.name} = {v} is not a value of enum {f.enum!r}")
                    out[f.name] = v
            else:
                f = seg[1]
                ln = _LEN[VARIABLE_TYPES[f.type]]
                if pos + ln.size > n:
                    raise FieldError(f"{spec.name}: body of {n} bytes ends before the length of {f.name!r}")
                (k,) = ln.unpack_from(body, pos)
                pos += ln.size
                if pos + k > n:
                    raise FieldError(f"{spec.name}.{f.name}: length {k} runs past the body end ({n - pos} left)")
                chunk = body[pos:pos + k]
                pos += k
                if f.type == "str":
                    try:
                        out[f.name] = chunk.decode("utf-8")
                    except UnicodeDecodeError as e:
                        raise FieldError(f"{spec.name}.{f.name}: not UTF-8 ({e})") from None
                elif f.type == "bytes":
                    out[f.name] = bytes(chunk)
                else:
                    try:
                        out[f.name] = decode_profile(chunk)
                    except CorruptProfileError as e:
                        raise FieldError(f"{spec.name}.{f.name}: {e}") from None
        if pos != n and not allow_trailing:
            raise FieldError(f"{spec.name}: {n - pos} bytes after the last field (body {n} bytes, fields {pos})")
        out.update(dict.fromkeys(self.absent))
        return out


_CODECS = {m.msg_id: _Codec(m) for m in TABLE.messages}
#: Decoders of the bodies of older minor versions, ``{(msg_id, minor): _Codec}``.
_OLDER = {(m.msg_id, k): _Codec(m, k) for m in TABLE.messages for k in range(PROTOCOL_MINOR)}


def check_addresses(spec: MessageSpec, src: int, dst: int) -> None:
    """Raise `AddressError` unless ``src`` → ``dst`` is allowed for this message (module docstring)."""
    dev = range(DEVICE_ADDRESS_MIN, DEVICE_ADDRESS_MAX + 1)
    if spec.from_host:
        if src != HOST_ADDRESS:
            raise AddressError(f"{spec.name} is host->device: src must be the host address {HOST_ADDRESS}; got {src!r}")
        if dst not in dev and not (spec.broadcast and dst == BROADCAST_ADDRESS):
            allowed = f"{DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}" + (
                f" or broadcast {BROADCAST_ADDRESS}" if spec.broadcast else " (it may not be broadcast)")
            raise AddressError(f"{spec.name}: dst must be a device address {allowed}; got {dst!r}")
    else:
        if src not in dev:
            raise AddressError(f"{spec.name} is device->host: src must be a device address "
                               f"{DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}; got {src!r}")
        if dst != HOST_ADDRESS:
            raise AddressError(f"{spec.name} is device->host: dst must be the host address {HOST_ADDRESS}; got {dst!r}")


def encode_message(msg, fields: Mapping | None = None, *, seq: int, src: int, dst: int, flags: int = 0,
                   max_frame_bytes: int = MAX_FRAME_BYTES) -> bytes:
    """Wire bytes (a complete frame) of one message.

    Parameters
    ----------
    msg : str or int
        Message name or id.
    fields : mapping, optional
        Exactly the message's fields (none for messages without fields).
    seq : int
        Sequence number 0..65535 (a retry repeats it, with ``FrameFlag.RETRY``).
    src, dst : int
        Addresses; see `check_addresses`.
    flags : int
        `FrameFlag` bits.

    Returns
    -------
    bytes
        ``0x00 + COBS(header + body + crc32) + 0x00``.

    Raises
    ------
    UnknownMessageError, FieldError, AddressError, FramingError
    """
    spec = message_spec(msg)
    body = _CODECS[spec.msg_id].encode(fields)
    for name, v in (("src", src), ("dst", dst)):
        if not _is_int(v) or not 0 <= int(v) <= 255:
            raise AddressError(f"{name} must be an address 0..255; got {v!r}")
    check_addresses(spec, int(src), int(dst))
    if isinstance(flags, (bool, np.bool_)) or not _is_int(flags):
        raise FieldError(f"flags must be an int (FrameFlag); got {flags!r}")
    if not _is_int(seq):
        raise FieldError(f"seq must be an int 0..65535; got {seq!r}")
    return encode_frame(Frame(VERSION_BYTE, int(src), int(dst), spec.msg_id, int(seq), int(flags), body),
                        max_frame_bytes=max_frame_bytes)


def _message_from_frame(frame: Frame) -> Message:
    spec = message_spec(frame.msg_id)
    check_addresses(spec, frame.src, frame.dst)
    codec = _OLDER[spec.msg_id, frame.minor] if frame.minor < PROTOCOL_MINOR else _CODECS[spec.msg_id]
    fields = codec.decode(frame.body, allow_trailing=frame.minor > PROTOCOL_MINOR)
    return Message(spec.name, spec.msg_id, frame.seq, frame.src, frame.dst, frame.flags, fields, frame.version)


def decode_message(data) -> Message:
    """Decode one frame to a `Message`.

    Parameters
    ----------
    data : bytes or Frame
        Wire bytes of one frame (delimiters optional), or a `Frame` from `FrameDecoder`.

    Raises
    ------
    FramingError
        Framing, CRC or version failure (``.kind`` says which).
    UnknownMessageError, AddressError, FieldError
        A CRC-valid frame that is not a valid message.
    """
    frame = data if isinstance(data, Frame) else decode_frame(data)
    return _message_from_frame(frame)


class MessageDecoder:
    """Streaming message decoder: bytes in, `Message` objects and `BadFrame` events out.

    Wraps a `FrameDecoder` (same ``address`` filter and size bound) and adds the message
    layer's checks. Never raises on its input; ``counters`` (`DecoderCounters`) totals everything.

    Parameters
    ----------
    address : int, optional
        Accept only frames to this address or broadcast (host: 0; a device: its address).
    max_frame_bytes : int

    Examples
    --------
    >>> dec = MessageDecoder(address=0)
    >>> wire = encode_message("ack", {"request_seq": 4, "request_id": 6}, seq=1, src=1, dst=0)
    >>> out = dec.feed(wire[:3] + b"garbage" + wire)   # a cut-off frame, noise, a good frame
    >>> [type(x).__name__ for x in out], out[1]["request_seq"]
    (['BadFrame', 'Message'], 4)
    >>> dec.counters.bad_frames, dec.counters.messages
    (1, 1)
    """

    def __init__(self, *, address: int | None = None, max_frame_bytes: int = MAX_FRAME_BYTES):
        self.frames = FrameDecoder(address=address, max_frame_bytes=max_frame_bytes)
        self.counters = self.frames.counters

    def reset(self) -> None:
        """Drop a partial frame; counters are kept."""
        self.frames.reset()

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete frame held (at most one maximum encoded frame)."""
        return self.frames.pending_bytes

    def feed(self, data: bytes) -> list:
        """Consume bytes; return the `Message` objects and `BadFrame` events completed, in order."""
        out = []
        c = self.counters
        for item, size, offset in self.frames._feed(data):
            if isinstance(item, BadFrame):
                out.append(item)
                continue
            try:
                out.append(_message_from_frame(item))
                c.messages += 1
            except UnknownMessageError as e:
                c.unknown_message += 1
                out.append(BadFrame(BadFrameKind.UNKNOWN_MESSAGE, str(e), size, offset, item))
            except AddressError as e:
                c.bad_address += 1
                out.append(BadFrame(BadFrameKind.BAD_ADDRESS, str(e), size, offset, item))
            except (FieldError, FramingError) as e:
                c.bad_body += 1
                out.append(BadFrame(BadFrameKind.BAD_BODY, str(e), size, offset, item))
        return out
