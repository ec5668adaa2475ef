"""The message table (``messages.json``), loaded and checked once: the single source of layouts.

The codec (`ulscal.protocol.messages`), the frame header (`ulscal.protocol.framing`) and the
profile blob (`ulscal.protocol.compress`) are built from this table; none of them hard-codes a
message layout. The canonical copy is ``firmware_protocol/messages.json``; this package ships a
byte-identical copy next to this module so an installed (non-editable) ulscal finds it.

Public names
------------
``TABLE``                      the loaded `MessageTable`
``message_spec(name_or_id)``   a `MessageSpec` (raises `UnknownMessageError`)
``PROTOCOL_MAJOR``, ``PROTOCOL_MINOR``, ``VERSION_BYTE`` (``major << 4 | minor``)
``HOST_ADDRESS`` (0), ``DEVICE_ADDRESS_MIN`` (1), ``DEVICE_ADDRESS_MAX`` (247),
``BROADCAST_ADDRESS`` (255), ``MAX_FRAME_BYTES``
Enumerations built from the table: ``DeviceState``, ``ScanEnd``, ``ErrorCode`` (`enum.IntEnum`),
``FrameFlag``, ``ErrorFlag`` (`enum.IntFlag`).

Example
-------
>>> message_spec("move_to_step").fields[0].name
'step'
>>> ErrorCode.PROFILE_NOT_HELD.value
6
"""

from __future__ import annotations

import enum
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ulscal.protocol.errors import MessageTableError, UnknownMessageError

__all__ = ["TABLE", "TABLE_PATH", "MessageTable", "MessageSpec", "FieldSpec", "message_spec", "load_table",
           "PROTOCOL_MAJOR", "PROTOCOL_MINOR", "VERSION_BYTE", "HOST_ADDRESS", "DEVICE_ADDRESS_MIN",
           "DEVICE_ADDRESS_MAX", "BROADCAST_ADDRESS", "MAX_FRAME_BYTES", "FIXED_TYPES", "VARIABLE_TYPES",
           "DeviceState", "ScanEnd", "ErrorCode", "FrameFlag", "ErrorFlag"]

TABLE_PATH = Path(__file__).resolve().parent / "messages.json"

#: struct codes of the fixed-width types (little-endian, no padding)
FIXED_TYPES = {"u8": "B", "u16": "H", "u32": "I", "u64": "Q", "i8": "b", "i16": "h", "i32": "i", "i64": "q",
               "f32": "f", "f64": "d", "bool": "B"}
#: variable-width types and the width of their length prefix, bytes
VARIABLE_TYPES = {"str": 1, "bytes": 2, "profile": 2}
DIRECTIONS = ("host->device", "device->host")


@dataclass(frozen=True)
class FieldSpec:
    """One field of a message (or of the frame header / profile header).

    Attributes
    ----------
    name : str
        Unit-suffixed where it has a unit (``exposure_us``, ``step_deg``).
    type : str
        One of `FIXED_TYPES` or `VARIABLE_TYPES`.
    enum : str or None
        Name of the table enum the value must belong to (``"state"``, ``"error_code"``, ...).
    bits : str or None
        Name of the table bit field the value is made of (documentation; any bits are accepted).
    doc : str
    since_minor : int
        The protocol minor version that appended this field (0: present since the major version
        began). Frames of an older minor carry only the fields of their version; the decoder gives
        the newer ones as ``None`` (PROTOCOL.md §10).
    """

    name: str
    type: str
    enum: str | None = None
    bits: str | None = None
    doc: str = ""
    since_minor: int = 0

    @property
    def fixed(self) -> bool:
        return self.type in FIXED_TYPES


@dataclass(frozen=True)
class MessageSpec:
    """One message of the table.

    Attributes
    ----------
    msg_id : int
        0..255; host→device commands are 0x01..0x7F, device→host messages 0x80..0xFF.
    name : str
    direction : str
        ``"host->device"`` or ``"device->host"``.
    fields : tuple of FieldSpec
        In wire order.
    replies : tuple of str
        Commands: the messages that may answer it (``("ack", "nak")``, ...); empty otherwise.
    broadcast : bool
        A command that devices execute when sent to `BROADCAST_ADDRESS` (never answered).
    while_scanning : bool
        A command accepted during a scan (others get NAK BUSY).
    reply_deadline_ms : float
        Latest start of the device's reply after the end of the command frame, ms.
    doc : str
    """

    msg_id: int
    name: str
    direction: str
    fields: tuple
    replies: tuple = ()
    broadcast: bool = False
    while_scanning: bool = False
    reply_deadline_ms: float = 0.0
    doc: str = ""

    @property
    def from_host(self) -> bool:
        return self.direction == "host->device"

    @property
    def field_names(self) -> tuple:
        return tuple(f.name for f in self.fields)


class MessageTable:
    """The parsed and checked message table (see the module docstring).

    Attributes
    ----------
    doc : dict
        The raw JSON document.
    major, minor : int
        Protocol version.
    messages : tuple of MessageSpec
    by_name, by_id : dict
    header : tuple of FieldSpec
        Frame header fields, in wire order.
    profile_header : tuple of FieldSpec
        Fixed header of the profile blob.
    profile : dict
        Profile encoding constants (``u_step_px``, ``peak_step_dn``, ``u_limit_px``, ...).
    enums : dict
        ``{enum name: {member: value}}``; ``bitfields`` likewise ``{name: {bit name: bit index}}``.
    timing : dict
        Timing constants (``reply_deadline_ms``, ``max_retries``, ...).
    """

    def __init__(self, doc: dict, source: str = "<dict>"):
        self.source = source
        self.doc = doc
        try:
            self._build(doc)
        except MessageTableError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise MessageTableError(f"{source}: malformed message table ({type(e).__name__}: {e})") from None

    def _err(self, msg: str):
        raise MessageTableError(f"{self.source}: {msg}")

    def _field(self, d: dict, where: str) -> FieldSpec:
        t = d["type"]
        if t not in FIXED_TYPES and t not in VARIABLE_TYPES:
            self._err(f"{where}: unknown field type {t!r}")
        fs = FieldSpec(str(d["name"]), t, d.get("enum"), d.get("bits"), str(d.get("doc", "")),
                       int(d.get("since_minor", 0)))
        if not 0 <= fs.since_minor <= self.minor:
            self._err(f"{where}: field {fs.name!r} since_minor {fs.since_minor} is not in 0..{self.minor}")
        if fs.enum is not None and fs.enum not in self.doc["enums"]:
            self._err(f"{where}: field {fs.name!r} names unknown enum {fs.enum!r}")
        if fs.bits is not None and fs.bits not in self.doc["bitfields"]:
            self._err(f"{where}: field {fs.name!r} names unknown bit field {fs.bits!r}")
        if (fs.enum or fs.bits) and t not in ("u8", "u16", "u32"):
            self._err(f"{where}: enum/bit field {fs.name!r} must be u8/u16/u32, not {t!r}")
        return fs

    def _build(self, doc: dict):
        if doc.get("schema") != "ulscal.protocol.messages/1":
            self._err(f"schema must be 'ulscal.protocol.messages/1'; got {doc.get('schema')!r}")
        if doc.get("byte_order") != "little":
            self._err(f"byte_order must be 'little'; got {doc.get('byte_order')!r}")
        self.major = int(doc["protocol"]["major"])
        self.minor = int(doc["protocol"]["minor"])
        if not (0 <= self.major <= 15 and 0 <= self.minor <= 15):
            self._err(f"protocol major/minor must be 0..15 (one nibble each); got {self.major}.{self.minor}")
        a = doc["addresses"]
        self.addresses = {k: int(a[k]) for k in ("host", "device_min", "device_max", "broadcast")}
        self.enums = {n: {k: int(v["value"]) for k, v in e["values"].items()} for n, e in doc["enums"].items()}
        self.bitfields = {n: {k: int(v["value"]) for k, v in e["bits"].items()} for n, e in doc["bitfields"].items()}
        fr = doc["frame"]
        self.header = tuple(self._field(d, "frame.header") for d in fr["header"])
        if any(not f.fixed for f in self.header):
            self._err("frame.header fields must be fixed-width")
        if [f.name for f in self.header] != ["version", "src", "dst", "msg_id", "seq", "flags"]:
            self._err(f"frame.header must be version, src, dst, msg_id, seq, flags; got {[f.name for f in self.header]}")
        self.max_frame_bytes = int(fr["max_frame_bytes"])
        self.crc_check = int(fr["crc"]["check_123456789"])
        self.leading_delimiter = bool(fr["leading_delimiter"])
        if int(fr["delimiter"]) != 0:
            self._err("frame.delimiter must be 0 (COBS)")
        pr = doc["types"]["profile"]
        self.profile_header = tuple(self._field(d, "types.profile.header") for d in pr["header"])
        if any(not f.fixed for f in self.profile_header):
            self._err("types.profile.header fields must be fixed-width")
        self.profile = {k: pr[k] for k in ("u_step_px", "peak_step_dn", "u_limit_px", "peak_limit_dn",
                                            "max_varint_bytes")}
        self.timing = dict(doc["timing"])
        msgs = []
        for d in doc["messages"]:
            where = f"message {d.get('name')!r}"
            mid = int(d["id"])
            if not 0 < mid <= 255:
                self._err(f"{where}: id must be 1..255; got {mid}")
            direction = d["direction"]
            if direction not in DIRECTIONS:
                self._err(f"{where}: direction must be one of {DIRECTIONS}; got {direction!r}")
            if (direction == "host->device") != (mid < 0x80):
                self._err(f"{where}: host->device ids are 0x01..0x7F, device->host 0x80..0xFF; got 0x{mid:02X}")
            fields = tuple(self._field(f, where) for f in d["fields"])
            names = [f.name for f in fields]
            if len(set(names)) != len(names):
                self._err(f"{where}: duplicate field names {names}")
            if any(f.type == "profile" for f in fields[:-1]):
                self._err(f"{where}: a profile field must be the last field")
            since = [f.since_minor for f in fields]
            if since != sorted(since):
                self._err(f"{where}: a minor version only appends fields (since_minor must not decrease: {since})")
            msgs.append(MessageSpec(mid, str(d["name"]), direction, fields, tuple(d.get("replies", ())),
                                    bool(d.get("broadcast", False)), bool(d.get("while_scanning", False)),
                                    float(d.get("reply_deadline_ms", self.timing["reply_deadline_ms"])),
                                    str(d.get("doc", ""))))
        self.messages = tuple(msgs)
        self.by_name = {m.name: m for m in msgs}
        self.by_id = {m.msg_id: m for m in msgs}
        if len(self.by_name) != len(msgs) or len(self.by_id) != len(msgs):
            self._err("message names and ids must be unique")
        for m in msgs:
            for r in m.replies:
                if r not in self.by_name or self.by_name[r].from_host:
                    self._err(f"message {m.name!r}: reply {r!r} is not a device->host message")
        for name in ("identify", "identify_reply", "ack", "nak", "profile"):
            if name not in self.by_name:
                self._err(f"the table must define message {name!r}")
        # the header struct is what framing uses; check it packs to a sane size
        struct.calcsize("<" + "".join(FIXED_TYPES[f.type] for f in self.header))

    def spec(self, name_or_id) -> MessageSpec:
        """The `MessageSpec` of a name (``"status"``) or id (``0x89``); `UnknownMessageError` else."""
        if isinstance(name_or_id, str):
            m = self.by_name.get(name_or_id)
        elif isinstance(name_or_id, int) and not isinstance(name_or_id, bool):
            m = self.by_id.get(int(name_or_id))
        else:
            raise UnknownMessageError(f"a message is named by str or int id; got {type(name_or_id).__name__} {name_or_id!r}")
        if m is None:
            shown = f"0x{name_or_id:02X}" if isinstance(name_or_id, int) else repr(name_or_id)
            raise UnknownMessageError(f"no message {shown} in the protocol {self.major}.{self.minor} table; "
                                      f"known: {', '.join(sorted(self.by_name))}")
        return m


def load_table(path: str | Path = TABLE_PATH) -> MessageTable:
    """Load and check a message table (default: the packaged copy)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MessageTableError(f"message table {p} not found (is ulscal/protocol/messages.json packaged?)") from None
    except json.JSONDecodeError as e:
        raise MessageTableError(f"{p}: not valid JSON: {e}") from None
    return MessageTable(doc, str(p))


TABLE = load_table()
PROTOCOL_MAJOR = TABLE.major
PROTOCOL_MINOR = TABLE.minor
VERSION_BYTE = (PROTOCOL_MAJOR << 4) | PROTOCOL_MINOR
HOST_ADDRESS = TABLE.addresses["host"]
DEVICE_ADDRESS_MIN = TABLE.addresses["device_min"]
DEVICE_ADDRESS_MAX = TABLE.addresses["device_max"]
BROADCAST_ADDRESS = TABLE.addresses["broadcast"]
MAX_FRAME_BYTES = TABLE.max_frame_bytes


def message_spec(name_or_id) -> MessageSpec:
    """The `MessageSpec` of a message name or id (raises `UnknownMessageError`)."""
    return TABLE.spec(name_or_id)


def _int_enum(name: str, key: str) -> type:
    return enum.IntEnum(name, TABLE.enums[key], module=__name__)


def _int_flag(name: str, key: str) -> type:
    return enum.IntFlag(name, {k: 1 << b for k, b in TABLE.bitfields[key].items()}, module=__name__)


if TYPE_CHECKING:
    # What a type checker sees: the same classes, written out (it cannot run the table). At run
    # time they are built from the table (below); tests/test_typing.py checks the two agree.
    class DeviceState(enum.IntEnum):
        BOOT = 0
        IDLE = 1
        MOVING = 2
        HOMING = 3
        SCANNING = 4
        CAPTURING = 5
        FAULT = 6

    class ScanEnd(enum.IntEnum):
        COMPLETE = 0
        STOPPED = 1
        FAULT = 2

    class ErrorCode(enum.IntEnum):
        UNKNOWN_MESSAGE = 1
        BAD_BODY = 2
        BAD_VALUE = 3
        BUSY = 4
        NOT_HOMED = 5
        PROFILE_NOT_HELD = 6
        BAD_CHUNK = 7
        CAL_CRC_MISMATCH = 8
        NO_CALIBRATION = 9
        STORAGE_FAILED = 10
        HARDWARE_FAULT = 11
        VERSION_MISMATCH = 12

    class FrameFlag(enum.IntFlag):
        RETRY = 1 << 0
        REPLAY = 1 << 1
        SYNC = 1 << 2

    class ErrorFlag(enum.IntFlag):
        MOTOR_STALL = 1 << 0
        NOT_HOMED = 1 << 1
        OVER_TEMPERATURE = 1 << 2
        LASER_FAULT = 1 << 3
        SENSOR_FAULT = 1 << 4
        NO_CALIBRATION = 1 << 5
        STORAGE_FAULT = 1 << 6
        RX_ERRORS = 1 << 7
        BROWNOUT = 1 << 8
else:
    DeviceState = _int_enum("DeviceState", "state")
    ScanEnd = _int_enum("ScanEnd", "scan_end")
    ErrorCode = _int_enum("ErrorCode", "error_code")
    FrameFlag = _int_flag("FrameFlag", "frame_flags")
    ErrorFlag = _int_flag("ErrorFlag", "error_flags")
