"""The scanner wire protocol: profile records, framing, codec, and the host client.

Specification: ``firmware_protocol/PROTOCOL.md``; every layout comes from the message table
``messages.json`` (`ulscal.protocol.table`). Knows nothing of the simulator; the firmware
emulator (`ulscal.sim`) and the capture session (`ulscal.capture`) build on it.

==========================================  ====================================================
``encode_message(msg, fields, *, seq,       wire bytes of one message (a whole frame)
src, dst, flags=0)``
``decode_message(data) -> Message``         one frame → `Message` (raises typed errors)
``MessageDecoder(address=None)``            streaming: ``feed(bytes) -> [Message | BadFrame]``
``Message``                                 ``name, msg_id, seq, src, dst, flags, fields``
``BadFrame``, ``BadFrameKind``              dropped-frame events (``crc``, ``cobs``, ...)
``SequenceTracker``                         gaps / duplicates / restarts from u16 ``seq``
``quantize_profile``, ``encode_profile``,   profile compression, exact round trip after
``decode_profile``                          quantisation
``message_spec(name_or_id)``                the table entry of a message
``FrameFlag``, ``ErrorCode``,               enumerations of the table
``DeviceState``, ``ScanEnd``, ``ErrorFlag``
``FrameDecoder``, ``encode_frame``,         the frame layer (COBS + CRC-32 + header)
``decode_frame``, ``Frame``
``ScannerClient``, ``ScanStream``, …        the host client on pyserial (`ulscal.protocol.client`;
                                            imported on first use)
==========================================  ====================================================
"""

from ulscal.protocol.compress import decode_profile, encode_profile, quantize_profile
from ulscal.protocol.errors import (AddressError, CorruptProfileError, FieldError, FramingError,
                                    MessageTableError, ProtocolError, UnknownMessageError)
from ulscal.protocol.framing import (BadFrame, BadFrameKind, DecoderCounters, Frame, FrameDecoder, decode_frame,
                                     encode_frame, wire_time_s)
from ulscal.protocol.messages import Message, MessageDecoder, decode_message, encode_message
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.sequence import SeqEvent, SequenceTracker
from ulscal.protocol.table import (BROADCAST_ADDRESS, HOST_ADDRESS, PROTOCOL_MAJOR, PROTOCOL_MINOR, TABLE,
                                   DeviceState, ErrorCode, ErrorFlag, FrameFlag, ScanEnd, message_spec)

__all__ = ["encode_message", "decode_message", "MessageDecoder", "Message", "BadFrame", "BadFrameKind",
           "DecoderCounters", "SequenceTracker", "SeqEvent", "quantize_profile", "encode_profile",
           "decode_profile", "ProfileRecord", "message_spec", "TABLE", "FrameFlag", "ErrorCode", "DeviceState",
           "ScanEnd", "ErrorFlag", "FrameDecoder", "Frame", "encode_frame", "decode_frame", "wire_time_s",
           "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "HOST_ADDRESS", "BROADCAST_ADDRESS", "ProtocolError",
           "MessageTableError", "FramingError", "UnknownMessageError", "FieldError", "AddressError",
           "CorruptProfileError"]


_CLIENT_NAMES = frozenset(("ScannerClient", "ScanStream", "DeviceInfo", "DeviceParams", "DeviceStatus", "LinkStats",
                           "ProfileReceived", "ProfileLost", "ScanEnded", "DeviceErrorReport", "LinkError",
                           "PortOpenError", "LinkLostError", "NoReplyError", "GarbageFloodError",
                           "VersionMismatchError", "DeviceRestartedError", "DeviceNakError", "ProfileNotHeldError",
                           "DeviceBusyError", "NotHomedError", "DeviceStalledError", "UnexpectedReplyError"))


def __getattr__(name):
    """The client API on first use (it imports pyserial; the codec does not need it)."""
    if name in _CLIENT_NAMES:
        from ulscal.protocol import client

        return getattr(client, name)
    raise AttributeError(f"module 'ulscal.protocol' has no attribute {name!r}")
