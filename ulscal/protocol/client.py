"""The host side of the wire protocol: a scanner client on pyserial (PROTOCOL.md §4–7, §10–11).

This module is the client's command layer: `ScannerClient` (the commands, the scan stream, image
and calibration transfers, reconnects) and what they return. It stands on two layers below it,
which know nothing of the commands: the transaction layer `ulscal.protocol.transaction` (seq
numbers, one command and its reply with deadline and retries, NAK → typed error, version
refusal, garbage floods) and the link layer `ulscal.protocol.link` (the port or URL, RS-485,
reads with a timeout, writes, `LinkStats`). Every name of those layers that a user meets (the
errors, `LinkStats`, `STANDARD_BAUDS`, `max_reply_wire_bytes`) is importable from here too.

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

import time
from dataclasses import dataclass, fields as dc_fields
from typing import TYPE_CHECKING, Any, Generic, Literal, TypeVar, cast, overload

from ulscal.protocol.errors import ProtocolError
from ulscal.protocol.link import (STANDARD_BAUDS, LinkError, LinkLostError, LinkStats, PortOpenError,
                                  SerialLink)
from ulscal.protocol.messages import Message
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.table import (DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN, PROTOCOL_MAJOR, DeviceState, ErrorCode,
                                   ErrorFlag, FrameFlag, ScanEnd)
from ulscal.protocol.transaction import (_MAX_RETRIES, DeviceBusyError, DeviceNakError, GarbageFloodError,
                                         NoReplyError, NotHomedError, ProfileNotHeldError, Transaction,
                                         VersionMismatchError)
from ulscal.protocol.transaction import max_reply_wire_bytes  # noqa: F401 - re-exported (it was defined here)

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator, Sequence

    import numpy as np
    from _typeshed import DataclassInstance
    from serial.rs485 import RS485Settings

_D = TypeVar("_D", bound="DataclassInstance")
_T = TypeVar("_T")

__all__ = ["ScannerClient", "DeviceInfo", "DeviceParams", "DeviceStatus", "LinkStats", "ProfileReceived",
           "ProfileLost", "ScanEnded", "DeviceErrorReport", "ScanStream", "STANDARD_BAUDS",
           "LinkError", "PortOpenError", "LinkLostError", "NoReplyError", "GarbageFloodError",
           "VersionMismatchError", "DeviceRestartedError", "DeviceNakError", "ProfileNotHeldError",
           "DeviceBusyError", "NotHomedError", "DeviceStalledError", "UnexpectedReplyError"]


# =============================================================================== errors
class DeviceRestartedError(LinkError):
    """The device restarted (power cut, brownout, watchdog): SYNC on its frames or state BOOT."""


class DeviceStalledError(LinkError):
    """The device says it is scanning but sends no profile for longer than the stall timeout."""


class UnexpectedReplyError(ProtocolError):
    """A reply that breaks the protocol rules (wrong type for the command, inconsistent values)."""


# =============================================================================== data
def _from_fields(cls: type[_D], m: Message, **conv: Callable[[Any], Any]) -> _D:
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
    sector_steps: tuple[int, int] | None = None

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

    def to_fields(self) -> dict[str, Any]:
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


# =============================================================================== client
class _Layer(Generic[_T]):
    """An attribute of `ScannerClient` that lives on one of its layers (``link`` or ``transaction``);
    ``_T`` is its type there."""

    def __init__(self, layer: str):
        self.layer = layer

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, owner: type | None = None) -> _Layer[_T]: ...
    @overload
    def __get__(self, obj: object, owner: type | None = None) -> _T: ...

    def __get__(self, obj: object, owner: type | None = None) -> _Layer[_T] | _T:
        if obj is None:
            return self
        value: _T = getattr(getattr(obj, self.layer), self.name)
        return value

    def __set__(self, obj: object, value: _T) -> None:
        setattr(getattr(obj, self.layer), self.name, value)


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

    Attributes
    ----------
    link : SerialLink
        The link layer (``port``, ``baud``, ``rs485``, ``write_timeout_s`` and ``stats`` are its).
    transaction : Transaction
        The transaction layer (``address``, ``timeout_s``, ``max_retries``, ``slack_s`` and
        ``info`` are its).
    """

    port: _Layer[str] = _Layer("link")
    baud: _Layer[int] = _Layer("link")
    rs485: _Layer[bool | RS485Settings] = _Layer("link")
    write_timeout_s: _Layer[float] = _Layer("link")
    stats: _Layer[LinkStats] = _Layer("link")
    address: _Layer[int] = _Layer("transaction")
    timeout_s: _Layer[float | None] = _Layer("transaction")
    max_retries: _Layer[int] = _Layer("transaction")
    slack_s: _Layer[float] = _Layer("transaction")
    info: _Layer[DeviceInfo | None] = _Layer("transaction")

    def __init__(self, port: str, *, baud: int = 115200, address: int = 1, rs485: bool | RS485Settings = False,
                 timeout_s: float | None = None, max_retries: int = _MAX_RETRIES, slack_s: float = 0.1,
                 write_timeout_s: float = 2.0) -> None:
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
        self.link = SerialLink(port, baud=baud, rs485=rs485, write_timeout_s=write_timeout_s)
        self.transaction = Transaction(self.link, address=address, timeout_s=timeout_s, max_retries=max_retries,
                                       slack_s=slack_s)

    # ------------------------------------------------------------------ port
    def open(self) -> "ScannerClient":
        """Open the port (idempotent). Raises `PortOpenError`."""
        self.transaction.open()
        return self

    def close(self) -> None:
        """Close the port (idempotent); the statistics and device info are kept."""
        self.link.close()

    @property
    def is_open(self) -> bool:
        return self.link.is_open

    def __enter__(self) -> ScannerClient:
        return self.open()

    def __exit__(self, *exc: object) -> Literal[False]:
        self.close()
        return False

    def __repr__(self) -> str:
        return f"ScannerClient({self.port!r}, baud={self.baud}, address={self.address}, " \
               f"{'open' if self.is_open else 'closed'})"

    def set_baud(self, baud: int) -> None:
        """Change the port's line rate (after a ``set_params`` baud change was acknowledged)."""
        self.link.set_baud(baud)

    def reply_timeout_s(self, command: str) -> float:
        """The reply timeout of one attempt of ``command`` (module docstring), s."""
        return self.transaction.reply_timeout_s(command)

    def drain_stream(self) -> list[Message]:
        """Take every stream message (profile, scan_done, error) received and not yet consumed."""
        return self.transaction.drain_stream()

    # ------------------------------------------------------------------ transactions
    def command(self, name: str, fields: dict[str, Any] | None = None, *,
                match: Callable[[Message], bool] | None = None, timeout_s: float | None = None,
                retries: int | None = None) -> Message:
        """Send a command and return its reply: stop-and-wait with retries (`Transaction.command`,
        which lists its parameters and errors)."""
        return self.transaction.command(name, fields, match=match, timeout_s=timeout_s, retries=retries)

    def broadcast(self, name: str, fields: dict[str, Any] | None = None, *, repeat: int = 2) -> None:
        """Send a broadcast command (``stop_scan``, ``laser``) to every device, ``repeat`` times;
        none replies (`Transaction.broadcast`)."""
        self.transaction.broadcast(name, fields, repeat=repeat)

    def _who(self) -> str:
        return self.transaction.who()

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
            self.transaction.refuse_version(m["protocol_major"], m["protocol_minor"], "its identify_reply")
        info = DeviceInfo(
            m["serial_number"], m["firmware_version"], m["device_profile"], m["protocol_major"], m["protocol_minor"],
            m["image_width_px"], m["image_height_px"], float(m["step_deg"]), m["max_held_profiles"],
            m["max_chunk_bytes"], self.address,
            None if m["sector_min_step"] is None else (int(m["sector_min_step"]), int(m["sector_max_step"])))
        self.info = info
        return info

    def get_params(self) -> DeviceParams:
        return _from_fields(DeviceParams, self.command("get_params"))

    def set_params(self, **changes: Any) -> DeviceParams:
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
            self.transaction.sync_pending = True
            self.identify()
        if p.address != self.address:
            self.address = p.address
        return p

    def get_status(self) -> DeviceStatus:
        m = self.command("get_status")
        st = _from_fields(DeviceStatus, m, state=DeviceState, error_flags=ErrorFlag)
        if st.state == DeviceState.BOOT or (st.error_flags & ErrorFlag.BROWNOUT):
            self.transaction.restart_seen = True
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
            self.transaction.listen(poll_s)

    def start_scan(self, first_index: int) -> None:
        """``start_scan`` with the parameters in force; profiles are numbered from ``first_index``."""
        self.transaction.drain_stream()   # leftovers of an earlier scan dropped (take them with drain_stream first)
        self.command("start_scan", {"first_profile_index": int(first_index)})
        self.transaction.scanning = True

    def stop_scan(self) -> None:
        """Ask the device to stop its scan after the profile in progress (ack also when idle)."""
        self.command("stop_scan")

    def stop_scan_and_collect(self, *, timeout_s: float = 30.0) -> list[ProfileRecord]:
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
        self.transaction.scanning = True
        try:
            self.stop_scan()
            # a decoded profile message always holds its ProfileRecord
            got = [cast(ProfileRecord, m.profile) for m in self.drain_stream() if m.name == "profile"]
            end = time.monotonic() + timeout_s
            while True:
                m = self.transaction.next_stream_message(min(1.0, max(0.0, end - time.monotonic())))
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
            self.transaction.scanning = False

    def retransmit_profile(self, index: int) -> ProfileRecord:
        """A held profile sent again (REPLAY); `ProfileNotHeldError` if it left the hold buffer."""
        self.stats.retransmit_requests += 1
        m = self.command("retransmit_profile", {"profile_index": int(index)},
                         match=lambda m: m.profile is not None and m.profile.index == int(index))
        self.stats.retransmitted += 1
        rec = m.profile
        assert rec is not None          # `match` accepts only a profile reply with a profile (a nak raised)
        return rec

    def capture_image(self, *, laser_on: bool = True, exposure_us: int = 0,
                      progress: Callable[[int, int], object] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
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
        parts: list[bytes] = []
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

        info = self.info
        if info is None:
            info = self.identify()          # sets self.info and returns it
        data = bytes(data)
        cb = info.max_chunk_bytes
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
    def reconnect(self, *, bauds: Sequence[int] | None = None) -> DeviceInfo:
        """Re-establish contact after a lost link (§11): reopen the port, reset decoder and
        sequence tracking, ``identify`` (SYNC) at the last baud rate, then at the standard rates.

        Raises
        ------
        PortOpenError, NoReplyError, GarbageFloodError, VersionMismatchError
            The last failure, if no rate worked.
        """
        if self.transaction.refused is not None:
            raise self.transaction.refused
        self.stats.reconnects += 1
        order = self.link.reconnect_bauds(bauds)
        last: NoReplyError | GarbageFloodError | LinkLostError | None = None
        for b in order:
            self.close()
            self.baud = b
            try:
                self.open()
                return self.identify()
            except (NoReplyError, GarbageFloodError, LinkLostError) as e:
                last = e
                if self.link.is_virtual:
                    break                       # a pty or socket has no baud rate to try
        self.baud = order[0]
        assert last is not None         # order is never empty (the last rate first), so one attempt failed
        raise last

    def acknowledge_restart(self) -> None:
        """Forget a seen device restart (after the caller handled it)."""
        self.transaction.restart_seen = False

    @property
    def restart_seen(self) -> bool:
        """The device restarted since the last `acknowledge_restart` (SYNC frame, BOOT, BROWNOUT)."""
        return self.transaction.restart_seen

    # ------------------------------------------------------------------ scans
    def scan_stream(self, first_index: int, n_profiles: int | None = None, *, start: bool = True,
                    stall_timeout_s: float = 60.0) -> "ScanStream":
        """Start a scan (unless ``start=False``) and iterate its events (`ScanStream`)."""
        if start:
            self.start_scan(first_index)
        else:
            self.transaction.scanning = True
        self.transaction.restart_seen = False          # the device accepted the scan: a restart from now on is news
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
        self.missing: dict[int, None] = {}               # index -> None, insertion-ordered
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

    def __iter__(self) -> Iterator[ProfileReceived | ProfileLost | ScanEnded | DeviceErrorReport]:
        c = self.client
        last_profile_t = time.monotonic()
        try:
            while True:
                held = c.info.max_held_profiles if c.info is not None else None
                while self.missing:
                    idx = next(iter(self.missing))
                    del self.missing[idx]
                    latest = max(self.expected - 1, c.transaction.latest_streamed_index())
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
                m = c.transaction.next_stream_message(self._silence_s())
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
                    assert rec is not None      # a decoded profile message always holds its ProfileRecord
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
            c.transaction.scanning = False
