"""The host side of the wire protocol: a scanner client on pyserial (PROTOCOL.md §4–7, §10–11).

`ScannerClient` opens a device path (``/dev/ttyUSB0``, a pty ``/dev/pts/5``, ``COM3``) or any
pyserial URL (``socket://host:port``, ``rfc2217://host:port``, ``loop://``), optionally in
kernel RS-485 mode, and speaks to one device address:

- **connect**: `ScannerClient.connect` sends ``identify`` (its first frame carries SYNC) and
  checks the protocol version: another *major* version is a `VersionMismatchError` naming both
  versions, and the client then sends nothing more to that device (§10);
- **commands** are stop-and-wait (one outstanding): every one is answered (data reply, ``ack``
  or ``nak``); without an answer within the reply timeout it is repeated with the *same* seq
  and the RETRY flag (the device answers a retry from its cache, so non-idempotent commands
  are safe), up to ``max_retries`` (3) times; then the decoder is reset and
  `NoReplyError` says "no answer from … within … s: check cable, baud rate and address". A
  ``nak`` raises `DeviceNakError` (`ProfileNotHeldError`, `DeviceBusyError`,
  `NotHomedError` for those codes), with the device's error code and detail;
- **reply timeout** per attempt (§5): the command's reply deadline (20 ms; ``capture_image``
  1 s, ``cal_commit`` 2 s) + the wire time of its longest possible reply at the baud rate +
  30 ms margin, + the wire time of one maximum-size profile frame while a scan streams (the
  device may be mid-frame), + ``slack_s`` (default 0.1 s: the host's own latency — OS
  scheduling, a USB adapter's latency timer — which the wire rules cannot know). A fixed
  ``timeout_s`` overrides the computed value;
- **every read has a timeout**: the port is read with ``select`` on its file descriptor
  (serial devices, ptys, sockets) or, for URL handlers without one (``loop://``,
  ``rfc2217://``), with a 10 ms read timeout; nothing spins;
- **garbage**: if only bad frames (CRC, COBS, over-long floods, …) arrive during every attempt
  of a command, the error is `GarbageFloodError` (wrong baud rate, another protocol, a noisy
  line) instead of `NoReplyError`; a CRC-valid frame of another major version is a
  `VersionMismatchError` at once;
- **scans**: `ScannerClient.scan_stream` iterates the profile stream of a scan the host
  started (§7). It detects loss by profile index (and counts seq gaps with
  `ulscal.protocol.SequenceTracker`), asks ``retransmit_profile`` for every missing index at
  once, oldest first, while the device still holds it, and reports a profile the device no
  longer holds as a `ProfileLost` event — never silently. (The device holds its *last*
  ``max_held_profiles`` profiles and answers a request after the frame it is sending, so an
  index that will have left the buffer by then — ``index ≤ newest received + 1 − max_held`` —
  is reported lost without asking: that request slot saves the next index instead.) After ``scan_done`` it checks that every index of the
  scan arrived; if ``scan_done`` itself is lost, 3 profile periods + 0.5 s of silence make it
  poll ``get_status`` (§7). A device restart (SYNC frame, state BOOT) is a
  `DeviceRestartedError`.
- **link loss**: `ScannerClient.reconnect` closes and reopens the port, resets decoder and
  sequence tracking and sends ``identify`` (SYNC) at the last baud rate, then at the standard
  rates in turn (§11).

On a two-wire half-duplex bus (``rs485=True``) the host hears its own frames (they carry
``dst`` ≠ 0 and are dropped by the address filter), and while a scan streams it starts a frame
only right after a device frame ended (the device's listen window, §7).

Example
-------
>>> with ScannerClient("socket://127.0.0.1:5000") as c:          # doctest: +SKIP
...     info = c.connect()
...     c.home(); c.wait_idle(timeout_s=30)
...     c.set_params(sector_start_step=-500, sector_end_step=500, step_size_steps=5)
...     for ev in c.scan_stream(first_index=0):
...         if isinstance(ev, ProfileReceived): store(ev.record)
...         elif isinstance(ev, ProfileLost): note(ev.index)
"""

from __future__ import annotations

import select
import struct
import time
from collections import deque
from dataclasses import dataclass, field, fields as dc_fields

from ulscal.protocol.errors import ProtocolError
from ulscal.protocol.framing import BadFrame, BadFrameKind, max_wire_bytes, wire_time_s
from ulscal.protocol.messages import Message, MessageDecoder, encode_message
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.sequence import SequenceTracker
from ulscal.protocol.table import (BROADCAST_ADDRESS, DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN, FIXED_TYPES,
                                   HOST_ADDRESS, MAX_FRAME_BYTES, PROTOCOL_MAJOR, PROTOCOL_MINOR, TABLE,
                                   DeviceState, ErrorCode, ErrorFlag, FrameFlag, ScanEnd, message_spec)

__all__ = ["ScannerClient", "DeviceInfo", "DeviceParams", "DeviceStatus", "LinkStats", "ProfileReceived",
           "ProfileLost", "ScanEnded", "DeviceErrorReport", "ScanStream", "STANDARD_BAUDS",
           "LinkError", "PortOpenError", "LinkLostError", "NoReplyError", "GarbageFloodError",
           "VersionMismatchError", "DeviceRestartedError", "DeviceNakError", "ProfileNotHeldError",
           "DeviceBusyError", "NotHomedError", "DeviceStalledError", "UnexpectedReplyError"]

#: baud rates every device supports (PROTOCOL.md §1), tried in this order after the last one
STANDARD_BAUDS = (115200, 921600, 460800, 230400, 57600, 38400, 19200, 9600)
_T = TABLE.timing
_MAX_RETRIES = int(_T["max_retries"])
_MARGIN_S = float(_T["host_timeout_margin_ms"]) / 1e3
_TURNAROUND_CHARS = int(_T["turnaround_chars"])
_POLL_S = 0.01          # read timeout for URL handlers without a file descriptor
_READ_CHUNK = 65536
_INBOX_MAX = 4096


# =============================================================================== errors
class LinkError(ProtocolError):
    """The link to the device does not work (base of the link-level errors)."""


class PortOpenError(LinkError, OSError):
    """The port or URL cannot be opened (no such device, permission, refused connection, bad URL)."""


class LinkLostError(LinkError):
    """The port failed while open: the device was unplugged, the socket closed, the pty's other
    end went away."""


class NoReplyError(LinkError, TimeoutError):
    """No answer to a command after all its attempts (nothing, or nothing valid, came back)."""


class GarbageFloodError(LinkError):
    """Only undecodable bytes arrived for longer than the timeout: wrong baud rate, another
    protocol on the line, or a very noisy link."""


class VersionMismatchError(ProtocolError):
    """The device speaks another major protocol version; the client sends it nothing more.

    Attributes
    ----------
    device_version : str
        ``"major.minor"`` of the device.
    host_version : str
        ``"major.minor"`` of this host.
    """

    def __init__(self, message: str, device_version: str, host_version: str):
        super().__init__(message)
        self.device_version = device_version
        self.host_version = host_version


class DeviceRestartedError(LinkError):
    """The device restarted (power cut, brownout, watchdog): SYNC on its frames or state BOOT."""


class DeviceStalledError(LinkError):
    """The device says it is scanning but sends no profile for longer than the stall timeout."""


class UnexpectedReplyError(ProtocolError):
    """A reply that breaks the protocol rules (wrong type for the command, inconsistent values)."""


class DeviceNakError(ProtocolError):
    """The device refused a command (NAK); nothing was changed.

    Attributes
    ----------
    command : str
    error_code : ErrorCode
    detail : str
        The device's explanation (names the offending value).
    """

    def __init__(self, message: str, command: str, error_code: ErrorCode, detail: str):
        super().__init__(message)
        self.command = command
        self.error_code = error_code
        self.detail = detail


class ProfileNotHeldError(DeviceNakError):
    """``retransmit_profile`` of a profile that has left the device's hold buffer."""


class DeviceBusyError(DeviceNakError):
    """NAK BUSY: the command is not accepted in the device's current state (scanning, moving)."""


class NotHomedError(DeviceNakError):
    """NAK NOT_HOMED: the head must be homed first."""


_NAK_CLASSES = {ErrorCode.PROFILE_NOT_HELD: ProfileNotHeldError, ErrorCode.BUSY: DeviceBusyError,
                ErrorCode.NOT_HOMED: NotHomedError}


# =============================================================================== data
def _from_fields(cls, m: Message, **conv):
    kw = {}
    for f in dc_fields(cls):
        if f.name in m.fields:
            v = m.fields[f.name]
            kw[f.name] = conv[f.name](v) if f.name in conv else v
    return cls(**kw)


@dataclass(frozen=True)
class DeviceInfo:
    """The ``identify_reply`` of a device (plus the address it answered at).

    Attributes
    ----------
    serial_number, firmware_version, device_profile : str
    protocol_major, protocol_minor : int
    image_width_px, image_height_px : int
        Sensor size; a profile has ``image_height_px`` rows.
    step_deg : float
        Head angle of one motor step, degrees.
    max_held_profiles : int
        Size of the hold buffer for retransmission.
    max_chunk_bytes : int
        Largest ``data`` of image / calibration chunks.
    address : int
    sector_steps : tuple of int or None
        ``(sector_min_step, sector_max_step)``: the motor steps the head may be sent to (protocol
        1.1); None from a 1.0 device, which does not say.
    """

    serial_number: str
    firmware_version: str
    device_profile: str
    protocol_major: int
    protocol_minor: int
    image_width_px: int
    image_height_px: int
    step_deg: float
    max_held_profiles: int
    max_chunk_bytes: int
    address: int = 1
    sector_steps: tuple | None = None

    @property
    def protocol_version(self) -> str:
        return f"{self.protocol_major}.{self.protocol_minor}"


@dataclass(frozen=True)
class DeviceParams:
    """The parameters in force (``params``); field names as in the table (`set_params`)."""

    address: int
    baud: int
    sector_start_step: int
    sector_end_step: int
    step_size_steps: int
    exposure_us: int
    gain_db: float
    laser_power_pct: int
    threshold_dn: int

    def to_fields(self) -> dict:
        """The ``set_params`` fields."""
        return {f.name: getattr(self, f.name) for f in dc_fields(self)}

    @property
    def n_profiles(self) -> int:
        """Profiles a scan with these parameters produces."""
        return abs(self.sector_end_step - self.sector_start_step) // max(1, self.step_size_steps) + 1

    @property
    def direction(self) -> int:
        """Direction of travel of a scan: +1 if ``sector_end_step ≥ sector_start_step``, else −1."""
        return 1 if self.sector_end_step >= self.sector_start_step else -1


@dataclass(frozen=True)
class DeviceStatus:
    """The ``status`` reply (``error_flags`` are latched on the device and cleared by this read)."""

    state: DeviceState
    head_step: int
    temperature_c: float
    error_flags: ErrorFlag
    laser_on: bool
    next_profile_index: int
    held_first_index: int
    held_count: int


@dataclass
class LinkStats:
    """Running totals of a client (kept across reconnects).

    ``bytes_rx`` / ``bytes_tx`` on the port, ``commands`` sent (first attempts), ``retries``
    (attempts with RETRY), ``no_reply`` (commands that failed after every attempt),
    ``naks``, ``profiles`` received in streams (first copies), ``retransmit_requests``,
    ``retransmitted`` (answered with the profile), ``lost_profiles`` (no longer held),
    ``duplicate_profiles`` dropped, ``seq_lost`` (device frames missing by sequence number),
    ``bad_frames`` by kind, ``other_address`` (valid frames from another device address),
    ``reconnects``, ``restarts`` (device restarts seen).
    """

    bytes_rx: int = 0
    bytes_tx: int = 0
    commands: int = 0
    retries: int = 0
    no_reply: int = 0
    naks: int = 0
    profiles: int = 0
    retransmit_requests: int = 0
    retransmitted: int = 0
    lost_profiles: int = 0
    duplicate_profiles: int = 0
    seq_lost: int = 0
    other_address: int = 0
    reconnects: int = 0
    restarts: int = 0
    bad_frames: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dc_fields(self)}
        d["bad_frames"] = dict(self.bad_frames)
        return d


# stream events --------------------------------------------------------------------------
@dataclass(frozen=True)
class ProfileReceived:
    """A profile of the scan (``replay``: it came as the answer to ``retransmit_profile``)."""

    record: ProfileRecord
    replay: bool = False


@dataclass(frozen=True)
class ProfileLost:
    """A profile index that was lost on the link and that the device no longer holds.

    The capture must record it (and may re-acquire that step); it is never silently skipped.
    """

    index: int
    reason: str


@dataclass(frozen=True)
class ScanEnded:
    """The scan's end: from ``scan_done`` (``source="scan_done"``) or, when that frame was lost,
    from ``status`` (``source="status"``, ``reason`` None)."""

    first_index: int
    n_profiles: int
    reason: ScanEnd | None
    error_flags: ErrorFlag
    source: str = "scan_done"


@dataclass(frozen=True)
class DeviceErrorReport:
    """An unsolicited ``error`` the device sent during its scan (the scan ends with FAULT)."""

    error_code: ErrorCode
    error_flags: ErrorFlag
    detail: str


# =============================================================================== sizes
def _max_field_bytes(f, *, n_rows: int | None, chunk_bytes: int | None) -> int:
    if f.type in FIXED_TYPES:
        return struct.calcsize("<" + FIXED_TYPES[f.type])
    if f.type == "str":
        return 1 + 255
    if f.type == "bytes":
        return 2 + (chunk_bytes if chunk_bytes is not None else MAX_FRAME_BYTES)
    # profile: 23-byte header, n_runs, ≤ n_rows (quality, run) pairs, 2 varints per row
    mv = int(TABLE.profile["max_varint_bytes"])
    if n_rows is None:
        return MAX_FRAME_BYTES
    return 2 + 23 + mv + n_rows * (2 + 3) + 2 * n_rows * mv


def max_reply_wire_bytes(command: str, *, n_rows: int | None = None, chunk_bytes: int | None = None) -> int:
    """Wire bytes (delimiters included) of the longest possible reply to ``command``.

    Parameters
    ----------
    command : str
        A command name.
    n_rows : int, optional
        Rows per profile (bounds a ``profile`` reply); None: the maximum frame.
    chunk_bytes : int, optional
        The device's ``max_chunk_bytes`` (bounds ``bytes`` fields); None: the maximum frame.
    """
    spec = message_spec(command)
    longest = 0
    for r in spec.replies:
        body = sum(_max_field_bytes(f, n_rows=n_rows, chunk_bytes=chunk_bytes) for f in message_spec(r).fields)
        raw = min(MAX_FRAME_BYTES, 7 + body + 4)
        longest = max(longest, raw)
    return max_wire_bytes(longest) + 2


# =============================================================================== client
class ScannerClient:
    """Host client of one scanner (module docstring).

    Parameters
    ----------
    port : str
        Device path or pyserial URL (``socket://``, ``rfc2217://``, ``loop://``, …).
    baud : int
        Line rate, bit/s (ignored by sockets and ptys, used for the timeouts).
    address : int
        Device address 1..247.
    rs485 : bool or serial.rs485.RS485Settings
        Kernel RS-485 mode (the driver switches the transmitter with RTS); True uses RTS high
        while sending and releases the bus one character after the last byte. Leave False for
        adapters with automatic direction control and for full-duplex links.
    timeout_s : float, optional
        Fixed reply timeout per attempt, s (default: computed per command, module docstring).
    max_retries : int
        Repeats of an unanswered command (default 3, PROTOCOL.md §5).
    slack_s : float
        Host-side latency added to every computed reply timeout, s.
    write_timeout_s : float
        Longest a write may block (a port that does not drain is a lost link), s.
    """

    def __init__(self, port: str, *, baud: int = 115200, address: int = 1, rs485=False,
                 timeout_s: float | None = None, max_retries: int = _MAX_RETRIES, slack_s: float = 0.1,
                 write_timeout_s: float = 2.0):
        if isinstance(address, bool) or not isinstance(address, int) or \
                not DEVICE_ADDRESS_MIN <= address <= DEVICE_ADDRESS_MAX:
            raise ValueError(f"address must be a device address {DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}; "
                             f"got {address!r}")
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive integer; got {baud!r}")
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0 or None; got {timeout_s!r}")
        if isinstance(max_retries, bool) or not isinstance(max_retries, int) or max_retries < 0:
            raise ValueError(f"max_retries must be an integer ≥ 0; got {max_retries!r}")
        self.port = str(port)
        self.baud = int(baud)
        self.address = address
        self.rs485 = rs485
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.slack_s = float(slack_s)
        self.write_timeout_s = float(write_timeout_s)
        self.stats = LinkStats()
        self.info: DeviceInfo | None = None
        self._ser = None
        self._fd = None
        self._dec = MessageDecoder(address=HOST_ADDRESS)
        self._tracker = SequenceTracker()
        self._seq = 0
        self._sync_pending = True
        self._items: deque = deque()        # decoded, not yet examined
        # stream messages (profile, scan_done, error) not yet consumed; bounded (an overflow drops
        # the oldest, which the stream then sees as a gap and asks for again)
        self._inbox: deque = deque(maxlen=_INBOX_MAX)
        self._refused: VersionMismatchError | None = None
        self._restart_seen = False
        self._scanning = False
        self._frame_end_t = 0.0
        self._good_t = 0.0
        self._attempt_good = 0
        self._attempt_bad = 0
        self._other_src: set = set()

    # ------------------------------------------------------------------ port
    def open(self) -> "ScannerClient":
        """Open the port (idempotent). Raises `PortOpenError`."""
        if self._ser is not None:
            return self
        import serial

        try:
            ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0,
                                        write_timeout=self.write_timeout_s, do_not_open=True)
            if self.rs485:
                import serial.rs485

                if isinstance(self.rs485, serial.rs485.RS485Settings):
                    ser.rs485_mode = self.rs485
                else:
                    ser.rs485_mode = serial.rs485.RS485Settings(rts_level_for_tx=True, rts_level_for_rx=False,
                                                                delay_before_rx=10.0 / self.baud)
            ser.open()
        except (serial.SerialException, OSError, ValueError) as e:
            raise PortOpenError(f"cannot open {self.port!r} at {self.baud} baud: {e} (check the device path or URL, "
                                "that no other program holds the port, and your permissions"
                                + (", and that the adapter supports kernel RS-485 mode" if self.rs485 else "")
                                + ")") from None
        fd = None
        try:
            fd = ser.fileno()
            select.select([fd], [], [], 0)
        except (AttributeError, OSError, ValueError, TypeError, serial.SerialException):
            fd = None
        if fd is None:
            ser.timeout = _POLL_S
        self._ser, self._fd = ser, fd
        self._dec.reset()
        self._tracker.reset()
        self._items.clear()
        self._inbox.clear()
        self._sync_pending = True
        self._seq = 0
        self._scanning = False
        return self

    def close(self) -> None:
        """Close the port (idempotent); the statistics and device info are kept."""
        ser, self._ser, self._fd = self._ser, None, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - a port that fails to close is closed for us
                pass

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()
        return False

    def __repr__(self) -> str:
        return f"ScannerClient({self.port!r}, baud={self.baud}, address={self.address}, " \
               f"{'open' if self.is_open else 'closed'})"

    def set_baud(self, baud: int) -> None:
        """Change the port's line rate (after a ``set_params`` baud change was acknowledged)."""
        self.baud = int(baud)
        if self._ser is not None:
            try:
                self._ser.baudrate = self.baud
            except (ValueError, OSError) as e:
                raise LinkLostError(f"{self.port}: cannot switch to {baud} baud: {e}") from None

    # ------------------------------------------------------------------ low level I/O
    def _check_open(self):
        if self._ser is None:
            raise LinkLostError(f"{self.port}: the port is not open (call open() / connect())")
        return self._ser

    def _read_some(self, timeout: float) -> bytes:
        """Bytes that arrive within ``timeout`` s (possibly none); never blocks longer."""
        import serial

        ser = self._check_open()
        try:
            if self._fd is not None:
                r, _, _ = select.select([self._fd], [], [], max(0.0, timeout))
                if not r:
                    return b""
                data = ser.read(_READ_CHUNK)
            else:
                end = time.monotonic() + max(0.0, timeout)
                data = b""
                while True:
                    data = ser.read(1)
                    if data or time.monotonic() >= end:
                        break
                if data:
                    n = ser.in_waiting
                    if n:
                        data += ser.read(n)
        except (serial.SerialException, OSError) as e:
            self.close()
            raise LinkLostError(f"{self.port}: the link failed while reading ({e}): device unplugged, connection "
                                "closed or the other end went away") from None
        self.stats.bytes_rx += len(data)
        return data

    def _write(self, wire: bytes) -> None:
        import serial

        ser = self._check_open()
        if self.rs485 and self._scanning:
            self._wait_listen_window()
        try:
            ser.write(wire)
        except serial.SerialTimeoutException:
            self.close()
            raise LinkLostError(f"{self.port}: writing {len(wire)} bytes timed out after {self.write_timeout_s} s: "
                                "the port does not drain (flow control, or no reader on the other end)") from None
        except (serial.SerialException, OSError) as e:
            self.close()
            raise LinkLostError(f"{self.port}: the link failed while writing ({e})") from None
        self.stats.bytes_tx += len(wire)

    def _wait_listen_window(self) -> None:
        """Half-duplex during a scan: start a frame only in the device's listen window, i.e. right
        after one of its frames ended (and 3 character times of idle bus, §5)."""
        t_char = 10.0 / self.baud
        limit = time.monotonic() + wire_time_s(self._max_profile_wire(), self.baud) + 0.05
        while time.monotonic() < limit:
            if time.monotonic() - self._frame_end_t < 0.002 and self._dec.pending_bytes == 0:
                break
            self._pump(min(limit, time.monotonic() + 0.05), lambda m: False)
        time.sleep(_TURNAROUND_CHARS * t_char)

    def _max_profile_wire(self) -> int:
        n = self.info.image_height_px if self.info is not None else None
        return max_reply_wire_bytes("retransmit_profile", n_rows=n)

    def _next_seq(self) -> tuple:
        seq = self._seq
        self._seq = (self._seq + 1) % 65536
        flags = 0
        if self._sync_pending:
            flags |= FrameFlag.SYNC
            self._sync_pending = False
        return seq, int(flags)

    def reply_timeout_s(self, command: str) -> float:
        """The reply timeout of one attempt of ``command`` (module docstring), s."""
        if self.timeout_s is not None:
            return self.timeout_s
        spec = message_spec(command)
        info = self.info
        longest = max_reply_wire_bytes(command, n_rows=info.image_height_px if info else None,
                                       chunk_bytes=info.max_chunk_bytes if info else None)
        t = spec.reply_deadline_ms / 1e3 + wire_time_s(longest, self.baud) + _MARGIN_S + self.slack_s
        if self._scanning:
            t += wire_time_s(self._max_profile_wire(), self.baud)
        return t

    # ------------------------------------------------------------------ receiving
    def _examine(self, item):
        """Account for one decoded item; return a Message that may be a reply, else None."""
        now = time.monotonic()
        if isinstance(item, BadFrame):
            k = item.kind.value
            self.stats.bad_frames[k] = self.stats.bad_frames.get(k, 0) + 1
            self._attempt_bad += 1
            if item.kind is BadFrameKind.BAD_VERSION and item.frame is not None and item.frame.src == self.address:
                self._version_refusal(item.frame.version >> 4, item.frame.version & 0x0F,
                                      f"a {item.size_bytes}-byte frame (message id 0x{item.frame.msg_id:02X})")
            return None
        m: Message = item
        if m.src != self.address:
            self.stats.other_address += 1
            self._other_src.add(m.src)
            return None
        self._attempt_good += 1
        self._good_t = now
        ev = self._tracker.update(m.seq, sync=bool(m.flags & FrameFlag.SYNC))
        if ev.kind == "gap":
            self.stats.seq_lost += ev.lost
        elif ev.kind == "reset":
            self._restart_seen = True
            self.stats.restarts += 1
        if m.name == "profile" and not (m.flags & FrameFlag.REPLAY):
            self._inbox.append(m)
            return None
        if m.name in ("scan_done", "error"):
            self._inbox.append(m)
            return None
        return m

    def _version_refusal(self, major: int, minor: int, what: str):
        serial_no = self.info.serial_number if self.info is not None else "unknown (it never identified in 1.x)"
        err = VersionMismatchError(
            f"{self.port} address {self.address} speaks protocol {major}.{minor} (seen in {what}); this host speaks "
            f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}. Major versions are incompatible: upgrade the older side (device "
            f"serial number {serial_no}). No further command is sent to this device.",
            f"{major}.{minor}", f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}")
        self._refused = err
        raise err

    def _pump(self, deadline: float, match, *, until_inbox: bool = False):
        """Read and examine until ``match(message)`` is true (return it), until a stream message
        is queued (``until_inbox``; return None) or until ``deadline`` (return None)."""
        while True:
            while self._items:
                m = self._examine(self._items.popleft())
                if m is not None:
                    if match(m):
                        return m
                    if m.name == "profile":                 # a late REPLAY nobody waits for
                        self._inbox.append(m)
                if until_inbox and self._inbox:
                    return None
            if until_inbox and self._inbox:
                return None
            now = time.monotonic()
            if now >= deadline:
                return None
            data = self._read_some(deadline - now)
            if data:
                items = self._dec.feed(data)
                if items and self._dec.pending_bytes == 0:
                    self._frame_end_t = time.monotonic()
                self._items.extend(items)

    def _next_stream_message(self, timeout: float):
        """The next stream message (profile / scan_done / error) within ``timeout`` s, or None."""
        if not self._inbox:
            self._pump(time.monotonic() + timeout, lambda m: False, until_inbox=True)
        return self._inbox.popleft() if self._inbox else None

    def _latest_streamed_index(self) -> int:
        """Highest profile index among the stream frames received and not yet consumed (−1: none)."""
        self._pump(time.monotonic(), lambda m: False)          # take in what has arrived, without waiting
        return max((m.profile.index for m in self._inbox if m.name == "profile"), default=-1)

    def drain_stream(self) -> list:
        """Take every stream message (profile, scan_done, error) received and not yet consumed."""
        out = list(self._inbox)
        self._inbox.clear()
        return out

    # ------------------------------------------------------------------ commands
    def _describe_silence(self, command: str, attempts: int, t: float) -> str:
        extra = ""
        if self._other_src:
            extra = f"; frames from device address(es) {sorted(self._other_src)} were heard — is the address right?"
        return (f"no answer from {self.port} (device address {self.address}, {self.baud} baud) to {command} within "
                f"{t:.3f} s, {attempts} attempts: check cable, baud rate and address{extra}")

    def command(self, name: str, fields: dict | None = None, *, match=None, timeout_s: float | None = None,
                retries: int | None = None) -> Message:
        """Send a command and return its reply (stop-and-wait with retries; module docstring).

        Parameters
        ----------
        name : str
            Command name (``"get_status"`` …).
        fields : dict, optional
            Its fields.
        match : callable, optional
            Extra test a candidate reply must pass (used for ``retransmit_profile``).
        timeout_s : float, optional
            Per-attempt timeout (default `reply_timeout_s`).
        retries : int, optional
            Default ``max_retries``.

        Returns
        -------
        Message
            The data reply or ``ack``.

        Raises
        ------
        DeviceNakError
            (or a subclass) on NAK; `VersionMismatchError` for NAK VERSION_MISMATCH.
        NoReplyError, GarbageFloodError, LinkLostError, VersionMismatchError
        """
        if self._refused is not None:
            raise self._refused
        self._check_open()
        spec = message_spec(name)
        if not spec.from_host:
            raise ValueError(f"{name} is not a command (host->device message)")
        seq, flags = self._next_seq()
        wire = encode_message(name, fields, seq=seq, src=HOST_ADDRESS, dst=self.address, flags=flags)
        t_out = (timeout_s if timeout_s is not None else self.reply_timeout_s(name)) + wire_time_s(len(wire), self.baud)
        n_attempts = 1 + (self.max_retries if retries is None else retries)
        replies = set(spec.replies)
        garbage_only = True
        self.stats.commands += 1

        def is_reply(m: Message) -> bool:
            if m.name not in replies:
                return False
            if m.name == "profile":
                return bool(m.flags & FrameFlag.REPLAY) and (match is None or match(m))
            if m.fields.get("request_seq") != seq:
                return False
            if m.name in ("ack", "nak") and m.fields.get("request_id") != spec.msg_id:
                return False
            return match is None or m.name == "nak" or match(m)

        for attempt in range(n_attempts):
            if attempt:
                self.stats.retries += 1
                wire = encode_message(name, fields, seq=seq, src=HOST_ADDRESS, dst=self.address,
                                      flags=flags | int(FrameFlag.RETRY))
            self._attempt_good = self._attempt_bad = 0
            self._write(wire)
            m = self._pump(time.monotonic() + t_out, is_reply)
            if m is not None:
                if m.name == "nak":
                    self._raise_nak(name, m)
                return m
            if self._attempt_good or not self._attempt_bad:
                garbage_only = False
        self.stats.no_reply += 1
        self._dec.reset()
        self._items.clear()
        if garbage_only:
            c = self._dec.counters
            kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.stats.bad_frames.items()) if v)
            raise GarbageFloodError(
                f"{self.port}: only undecodable bytes arrived for {n_attempts * t_out:.3f} s while waiting for the "
                f"answer to {name} ({c.bytes} bytes so far, bad frames: {kinds}): wrong baud rate ({self.baud}?), "
                "another protocol on the line, or a very noisy link")
        raise NoReplyError(self._describe_silence(name, n_attempts, t_out))

    def _raise_nak(self, name: str, m: Message):
        self.stats.naks += 1
        code = ErrorCode(m["error_code"])
        detail = m["detail"]
        if code == ErrorCode.VERSION_MISMATCH:
            self._version_refusal(m.version >> 4, m.version & 0x0F, f"NAK VERSION_MISMATCH to {name} ({detail})")
        cls = _NAK_CLASSES.get(code, DeviceNakError)
        raise cls(f"device {self._who()} refused {name}: {code.name} — {detail}", name, code, detail)

    def _who(self) -> str:
        sn = self.info.serial_number if self.info is not None else "?"
        return f"{sn} at {self.port} address {self.address}"

    def broadcast(self, name: str, fields: dict | None = None, *, repeat: int = 2) -> None:
        """Send a broadcast command (``stop_scan``, ``laser``) to every device; none replies (§4).

        Sent ``repeat`` times (twice, for safety), each a new frame.
        """
        if self._refused is not None:
            raise self._refused
        spec = message_spec(name)
        if not spec.broadcast:
            raise ValueError(f"{name} may not be broadcast (only {[m.name for m in TABLE.messages if m.broadcast]})")
        for _ in range(repeat):
            seq, flags = self._next_seq()
            self._write(encode_message(name, fields, seq=seq, src=HOST_ADDRESS, dst=BROADCAST_ADDRESS, flags=flags))

    # ------------------------------------------------------------------ the commands
    def connect(self) -> DeviceInfo:
        """Open the port and identify the device (version check, §10)."""
        self.open()
        return self.identify()

    def identify(self) -> DeviceInfo:
        """``identify``: who is the device (raises `VersionMismatchError` on another major)."""
        m = self.command("identify")
        if m.name != "identify_reply":
            raise UnexpectedReplyError(f"{self.port}: identify was answered by {m.name}")
        if m["protocol_major"] != PROTOCOL_MAJOR:
            self._version_refusal(m["protocol_major"], m["protocol_minor"], "its identify_reply")
        self.info = DeviceInfo(
            m["serial_number"], m["firmware_version"], m["device_profile"], m["protocol_major"], m["protocol_minor"],
            m["image_width_px"], m["image_height_px"], float(m["step_deg"]), m["max_held_profiles"],
            m["max_chunk_bytes"], self.address,
            None if m["sector_min_step"] is None else (int(m["sector_min_step"]), int(m["sector_max_step"])))
        return self.info

    def get_params(self) -> DeviceParams:
        return _from_fields(DeviceParams, self.command("get_params"))

    def set_params(self, **changes) -> DeviceParams:
        """Read-modify-write of the parameters (``get_params``, then ``set_params`` with
        ``changes`` applied); returns the parameters the device applied.

        A baud change takes effect after the reply: the client switches and re-identifies.
        """
        cur = self.get_params().to_fields()
        unknown = sorted(set(changes) - set(cur))
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; known: {sorted(cur)}")
        new = {**cur, **changes}
        p = _from_fields(DeviceParams, self.command("set_params", new))
        if p.baud != self.baud:
            self.set_baud(p.baud)
            self._sync_pending = True
            self.identify()
        if p.address != self.address:
            self.address = p.address
        return p

    def get_status(self) -> DeviceStatus:
        m = self.command("get_status")
        st = _from_fields(DeviceStatus, m, state=DeviceState, error_flags=ErrorFlag)
        if st.state == DeviceState.BOOT or (st.error_flags & ErrorFlag.BROWNOUT):
            self._restart_seen = True
        return st

    def laser(self, on: bool) -> None:
        self.command("laser", {"on": bool(on)})

    def move_to_step(self, step: int) -> None:
        """Start moving the head (acknowledged at once; see `wait_idle`)."""
        self.command("move_to_step", {"step": int(step)})

    def home(self) -> None:
        """Start homing the head (acknowledged at once; see `wait_idle`)."""
        self.command("home")

    def wait_idle(self, *, timeout_s: float = 60.0, poll_s: float = 0.05) -> DeviceStatus:
        """Poll ``get_status`` until the device is IDLE (after a move or homing).

        Raises
        ------
        DeviceStalledError
            Not IDLE within ``timeout_s`` (the state and head step are named).
        DeviceRestartedError
            The device is in BOOT (it restarted while moving).
        """
        end = time.monotonic() + timeout_s
        while True:
            st = self.get_status()
            if st.state == DeviceState.IDLE:
                return st
            if st.state == DeviceState.BOOT:
                raise DeviceRestartedError(f"device {self._who()} is in BOOT: it restarted")
            if st.state == DeviceState.FAULT:
                raise DeviceStalledError(f"device {self._who()} is in FAULT (error flags {st.error_flags!r})")
            if time.monotonic() >= end:
                raise DeviceStalledError(f"device {self._who()} not IDLE after {timeout_s} s (state {st.state.name}, "
                                         f"head step {st.head_step})")
            self._pump(time.monotonic() + poll_s, lambda m: False)

    def start_scan(self, first_index: int) -> None:
        """``start_scan`` with the parameters in force; profiles are numbered from ``first_index``."""
        self._inbox.clear()              # leftovers of an earlier scan (take them with drain_stream first)
        self.command("start_scan", {"first_profile_index": int(first_index)})
        self._scanning = True

    def stop_scan(self) -> None:
        """Ask the device to stop its scan after the profile in progress (ack also when idle)."""
        self.command("stop_scan")

    def stop_scan_and_collect(self, *, timeout_s: float = 30.0) -> list:
        """Stop a running scan and return the profiles that still arrive before it ends.

        For a scan this host did not start or lost track of (after a reconnect, or a host that
        crashed): ``stop_scan``, then the stream is read until ``scan_done`` (or ``status`` no
        longer says SCANNING). Returns the `ProfileRecord` objects received (the caller keeps
        those it needs).

        Raises
        ------
        DeviceStalledError
            Still SCANNING after ``timeout_s``.
        """
        self._scanning = True
        try:
            self.stop_scan()
            got = [m.profile for m in self.drain_stream() if m.name == "profile"]
            end = time.monotonic() + timeout_s
            while True:
                m = self._next_stream_message(min(1.0, max(0.0, end - time.monotonic())))
                if m is None:
                    if self.get_status().state != DeviceState.SCANNING:
                        return got
                    if time.monotonic() >= end:
                        raise DeviceStalledError(f"device {self._who()} still SCANNING {timeout_s:.0f} s after stop_scan")
                    continue
                if m.name == "profile":
                    got.append(m.profile)
                elif m.name == "scan_done":
                    return got
        finally:
            self._scanning = False

    def retransmit_profile(self, index: int) -> ProfileRecord:
        """A held profile sent again (REPLAY); `ProfileNotHeldError` if it left the hold buffer."""
        self.stats.retransmit_requests += 1
        m = self.command("retransmit_profile", {"profile_index": int(index)},
                         match=lambda m: m.profile is not None and m.profile.index == int(index))
        self.stats.retransmitted += 1
        return m.profile

    def capture_image(self, *, laser_on: bool = True, exposure_us: int = 0, progress=None):
        """Capture one full sensor image and read it chunk by chunk (diagnostics, calibration).

        Returns
        -------
        image : ndarray, shape (H, W), uint8 or uint16 (DN), row-major ``image[v, u]``
        info : dict
            The ``image_info`` fields (step, direction, timestamp, exposure, laser state).

        Raises
        ------
        UnexpectedReplyError
            The chunks do not add up to the announced size or their CRC-32 differs.
        """
        import zlib

        import numpy as np

        m = self.command("capture_image", {"laser_on": bool(laser_on), "exposure_us": int(exposure_us)})
        info = dict(m.fields)
        n = info["n_chunks"]
        parts = []
        for k in range(n):
            c = self.command("get_image_chunk", {"image_id": info["image_id"], "chunk": k})
            if c["chunk"] != k or c["image_id"] != info["image_id"]:
                raise UnexpectedReplyError(f"asked for chunk {k} of image {info['image_id']}, got chunk {c['chunk']} of "
                                           f"image {c['image_id']}")
            parts.append(c["data"])
            if progress is not None:
                progress(k + 1, n)
        data = b"".join(parts)
        bpp = info["bytes_per_pixel"]
        W, H = info["width_px"], info["height_px"]
        if len(data) != W * H * bpp:
            raise UnexpectedReplyError(f"image {info['image_id']}: {len(data)} bytes received, {W}×{H}×{bpp} expected")
        if zlib.crc32(data) != info["image_crc32"]:
            raise UnexpectedReplyError(f"image {info['image_id']}: CRC-32 0x{zlib.crc32(data):08x} != announced "
                                       f"0x{info['image_crc32']:08x}")
        img = np.frombuffer(data, dtype="<u2" if bpp == 2 else np.uint8).reshape(H, W).copy()
        return img, info

    def upload_calibration(self, data: bytes) -> None:
        """Store a calibration file on the device (``cal_write`` chunks, then ``cal_commit``)."""
        import zlib

        if self.info is None:
            self.identify()
        data = bytes(data)
        cb = self.info.max_chunk_bytes
        n = max(1, -(-len(data) // cb))
        for k in range(n):
            self.command("cal_write", {"chunk": k, "n_chunks": n, "total_bytes": len(data),
                                       "data": data[k * cb:(k + 1) * cb]})
        self.command("cal_commit", {"total_bytes": len(data), "crc32": zlib.crc32(data)})

    def download_calibration(self) -> bytes:
        """The calibration file stored on the device (``cal_read_info`` + ``cal_read``), CRC-checked."""
        import zlib

        info = self.command("cal_read_info")
        parts = [self.command("cal_read", {"chunk": k})["data"] for k in range(info["n_chunks"])]
        data = b"".join(parts)
        if len(data) != info["total_bytes"] or zlib.crc32(data) != info["crc32"]:
            raise UnexpectedReplyError(f"calibration read back: {len(data)} bytes, CRC-32 0x{zlib.crc32(data):08x}; "
                                       f"the device announced {info['total_bytes']} bytes, 0x{info['crc32']:08x}")
        return data

    # ------------------------------------------------------------------ link recovery
    def reconnect(self, *, bauds=None) -> DeviceInfo:
        """Re-establish contact after a lost link (§11): reopen the port, reset decoder and
        sequence tracking, ``identify`` (SYNC) at the last baud rate, then at the standard rates.

        Raises
        ------
        PortOpenError, NoReplyError, GarbageFloodError, VersionMismatchError
            The last failure, if no rate worked.
        """
        if self._refused is not None:
            raise self._refused
        self.stats.reconnects += 1
        order = [self.baud] + [b for b in (bauds or STANDARD_BAUDS) if b != self.baud]
        last = None
        for b in order:
            self.close()
            self.baud = b
            try:
                self.open()
                return self.identify()
            except (NoReplyError, GarbageFloodError, LinkLostError) as e:
                last = e
                if self._fd is not None and self._is_virtual_port():
                    break                       # a pty or socket has no baud rate to try
        self.baud = order[0]
        raise last

    def _is_virtual_port(self) -> bool:
        return "://" in self.port or self.port.startswith("/dev/pts/")

    def acknowledge_restart(self) -> None:
        """Forget a seen device restart (after the caller handled it)."""
        self._restart_seen = False

    @property
    def restart_seen(self) -> bool:
        """The device restarted since the last `acknowledge_restart` (SYNC frame, BOOT, BROWNOUT)."""
        return self._restart_seen

    # ------------------------------------------------------------------ scans
    def scan_stream(self, first_index: int, n_profiles: int | None = None, *, start: bool = True,
                    stall_timeout_s: float = 60.0) -> "ScanStream":
        """Start a scan (unless ``start=False``) and iterate its events (`ScanStream`)."""
        if start:
            self.start_scan(first_index)
        else:
            self._scanning = True
        self._restart_seen = False          # the device accepted the scan: a restart from now on is news
        return ScanStream(self, first_index, n_profiles, stall_timeout_s=stall_timeout_s)


class ScanStream:
    """The events of one scan's profile stream, with loss recovery (PROTOCOL.md §7).

    Iterating yields `ProfileReceived` (in index order as they arrive; replays of lost profiles
    when they come back), `ProfileLost` (index no longer held by the device), and at most one
    `DeviceErrorReport`; it ends after `ScanEnded`. Memory is bounded by the indices still
    missing.

    Parameters
    ----------
    client : ScannerClient
    first_index : int
        Index of the scan's first profile.
    n_profiles : int, optional
        Profiles the scan will produce (known from the parameters; informative).
    stall_timeout_s : float
        The device reports SCANNING but sends nothing for this long: `DeviceStalledError`.

    Attributes
    ----------
    period_s : float
        Running estimate of the time between profiles (for the silence rule).
    """

    def __init__(self, client: ScannerClient, first_index: int, n_profiles: int | None = None, *,
                 stall_timeout_s: float = 60.0):
        self.client = client
        self.first = int(first_index)
        self.n_planned = None if n_profiles is None else int(n_profiles)
        self.stall_timeout_s = float(stall_timeout_s)
        self.expected = self.first
        self.end: int | None = None            # last index, once known
        self.missing: dict = {}                # index -> None, insertion-ordered
        self.period_s = 1.0
        self._last_t: float | None = None
        self.ended: ScanEnded | None = None

    def _silence_s(self) -> float:
        return 3.0 * self.period_s + 0.5

    def _note_arrival(self) -> None:
        now = time.monotonic()
        if self._last_t is not None:
            dt = now - self._last_t
            self.period_s = dt if self.period_s is None else 0.8 * self.period_s + 0.2 * dt
        self._last_t = now

    def _mark_missing(self, lo: int, hi: int) -> None:
        for i in range(lo, hi):
            self.missing[i] = None

    def __iter__(self):
        c = self.client
        last_profile_t = time.monotonic()
        try:
            while True:
                held = c.info.max_held_profiles if c.info is not None else None
                while self.missing:
                    idx = next(iter(self.missing))
                    del self.missing[idx]
                    latest = max(self.expected - 1, c._latest_streamed_index())
                    if held is not None and idx <= latest + 1 - held:
                        # the device holds its last `held` profiles; it has sent `latest` and is
                        # sending the next one while our request travels (it answers after that
                        # frame): this one will have left the buffer, asking would only cost the
                        # request slot that saves the next one
                        c.stats.lost_profiles += 1
                        yield ProfileLost(idx, f"left the device's hold buffer ({held} profiles) before it could be "
                                               f"asked for (the device has sent index {latest})")
                        continue
                    try:
                        rec = c.retransmit_profile(idx)
                    except ProfileNotHeldError as e:
                        c.stats.lost_profiles += 1
                        yield ProfileLost(idx, f"not held by the device any more ({e.detail})")
                        continue
                    yield ProfileReceived(rec, replay=True)
                if self.ended is not None:
                    yield self.ended
                    return
                if c.restart_seen:
                    raise DeviceRestartedError(f"device {c._who()} restarted during the scan (SYNC frame / BOOT): the "
                                               f"scan is lost from index {self.expected}")
                m = c._next_stream_message(self._silence_s())
                if m is None:
                    st = c.get_status()
                    if st.state == DeviceState.BOOT:
                        raise DeviceRestartedError(f"device {c._who()} is in BOOT: it restarted during the scan")
                    if st.state == DeviceState.SCANNING:
                        if time.monotonic() - last_profile_t > self.stall_timeout_s:
                            raise DeviceStalledError(f"device {c._who()} reports SCANNING but sent no profile for "
                                                     f"{self.stall_timeout_s:.0f} s")
                        continue
                    # the stream stopped without a scan_done we heard: the status says how far it got
                    last = st.next_profile_index - 1
                    if last >= self.expected:
                        self._mark_missing(self.expected, last + 1)
                        self.expected = last + 1
                    self.ended = ScanEnded(self.first, max(0, st.next_profile_index - self.first), None,
                                           st.error_flags, "status")
                    continue
                if m.name == "profile":
                    rec = m.profile
                    idx = rec.index
                    last_profile_t = time.monotonic()
                    if not (m.flags & FrameFlag.REPLAY):
                        self._note_arrival()
                    if idx == self.expected:
                        self.expected += 1
                    elif idx > self.expected:
                        self._mark_missing(self.expected, idx)
                        self.expected = idx + 1
                    elif idx in self.missing:
                        del self.missing[idx]
                    else:
                        c.stats.duplicate_profiles += 1
                        continue
                    c.stats.profiles += 1
                    yield ProfileReceived(rec, replay=bool(m.flags & FrameFlag.REPLAY))
                elif m.name == "scan_done":
                    first, n = m["first_profile_index"], m["n_profiles"]
                    if first != self.first:
                        raise UnexpectedReplyError(f"scan_done of a scan starting at index {first}; this scan started "
                                                   f"at {self.first}")
                    last = first + n - 1
                    if last >= self.expected:
                        self._mark_missing(self.expected, last + 1)
                        self.expected = last + 1
                    self.end = last
                    self.ended = ScanEnded(first, n, ScanEnd(m["reason"]), ErrorFlag(m["error_flags"]), "scan_done")
                elif m.name == "error":
                    yield DeviceErrorReport(ErrorCode(m["error_code"]), ErrorFlag(m["error_flags"]), m["detail"])
        finally:
            c._scanning = False
