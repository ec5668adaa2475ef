"""Typed errors of the wire protocol (all derive from `ulscal.errors.UlscalError`).

Raised by the *one-shot* functions (`encode_message`, `decode_message`, `decode_frame`,
`encode_profile`, `decode_profile`, ...). The *streaming* decoders never raise on input bytes;
they report the same conditions as `ulscal.protocol.framing.BadFrame` events instead.

=========================  ================================================================
error                      raised when
=========================  ================================================================
`MessageTableError`        ``messages.json`` is malformed (a packaging or editing bug)
`FramingError`             a frame cannot be delimited, COBS-decoded, is too short or too
                           long, fails its CRC or has another major version; ``.kind`` is
                           the `BadFrameKind` value (``"crc"``, ``"cobs"``, ...)
`UnknownMessageError`      a message name or id that the table does not define
`FieldError`               a field is missing, unexpected, of the wrong type or out of range
                           (encode), or a body does not parse as its fields (decode)
`AddressError`             source / destination addresses that break the addressing rules
`CorruptProfileError`      a profile blob that is not a valid encoding (truncated, trailing
                           bytes, bad varint, runs not summing to the rows, ...)
=========================  ================================================================

`quantize_profile` raises `ulscal.errors.OutOfRangeError` for values the wire cannot carry.
"""

from __future__ import annotations

from ulscal.errors import UlscalError

__all__ = ["ProtocolError", "MessageTableError", "FramingError", "UnknownMessageError", "FieldError",
           "AddressError", "CorruptProfileError"]


class ProtocolError(UlscalError):
    """Base class of the wire-protocol errors."""


class MessageTableError(ProtocolError):
    """The message table (``messages.json``) is malformed."""


class FramingError(ProtocolError, ValueError):
    """A frame that cannot be accepted; ``kind`` is a `BadFrameKind` value such as ``"crc"``."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = str(kind)


class UnknownMessageError(ProtocolError, ValueError):
    """A message name or id that the table does not define."""


class FieldError(ProtocolError, ValueError):
    """A message field that is missing, unexpected, mistyped or out of range, or a body that does
    not parse as the message's fields."""


class AddressError(ProtocolError, ValueError):
    """Addresses that break the bus rules (host 0, devices 1..247, broadcast 255)."""


class CorruptProfileError(ProtocolError, ValueError):
    """A profile blob that is not a valid encoding."""
