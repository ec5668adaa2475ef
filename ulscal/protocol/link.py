"""The link layer of the host client: a port or pyserial URL as a pipe of bytes (PROTOCOL.md §1, §5, §11).

`SerialLink` opens a device path (``/dev/ttyUSB0``, a pty ``/dev/pts/5``, ``COM3``) or any
pyserial URL (``socket://``, ``rfc2217://``, ``loop://``), optionally in kernel RS-485 mode,
reads what arrives within a timeout (``select`` on the file descriptor, or a 10 ms read timeout
for URL handlers without one: nothing spins), writes with a write timeout, idles the bus for the
RS-485 turn-around, switches the line rate and is closed and reopened for a reconnect (the rates
to try: `SerialLink.reconnect_bauds`). A port that fails while open is a `LinkLostError`, one
that cannot be opened a `PortOpenError`. `LinkStats` holds the running totals of the whole
client (this layer counts the bytes).

It knows bytes only; frames, sequence numbers and replies are the transaction layer's
(`ulscal.protocol.transaction`), the commands are `ulscal.protocol.client`'s.
"""

from __future__ import annotations

import select
import time
from dataclasses import dataclass, field, fields as dc_fields

from ulscal.protocol.errors import ProtocolError
from ulscal.protocol.table import TABLE

__all__ = ["SerialLink", "LinkStats", "STANDARD_BAUDS", "LinkError", "PortOpenError", "LinkLostError"]

#: baud rates every device supports (PROTOCOL.md §1), tried in this order after the last one
STANDARD_BAUDS = (115200, 921600, 460800, 230400, 57600, 38400, 19200, 9600)
_TURNAROUND_CHARS = int(TABLE.timing["turnaround_chars"])
_POLL_S = 0.01          # read timeout for URL handlers without a file descriptor
_READ_CHUNK = 65536


# =============================================================================== errors
class LinkError(ProtocolError):
    """The link to the device does not work (base of the link-level errors)."""


class PortOpenError(LinkError, OSError):
    """The port or URL cannot be opened (no such device, permission, refused connection, bad URL)."""


class LinkLostError(LinkError):
    """The port failed while open: the device was unplugged, the socket closed, the pty's other
    end went away."""


# =============================================================================== statistics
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


# =============================================================================== the port
class SerialLink:
    """A port or pyserial URL, opened on demand.

    Parameters
    ----------
    port : str
    baud : int
    rs485 : bool or serial.rs485.RS485Settings
    write_timeout_s : float
        As documented, and checked, by `ScannerClient`.
    stats : LinkStats, optional
        The totals to count into (default: new ones).
    """

    def __init__(self, port: str, *, baud: int = 115200, rs485=False, write_timeout_s: float = 2.0,
                 stats: LinkStats | None = None):
        self.port = str(port)
        self.baud = int(baud)
        self.rs485 = rs485
        self.write_timeout_s = float(write_timeout_s)
        self.stats = LinkStats() if stats is None else stats
        self._ser = None
        self._fd = None

    def open(self) -> "SerialLink":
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
        return self

    def close(self) -> None:
        """Close the port (idempotent)."""
        ser, self._ser, self._fd = self._ser, None, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # noqa: BLE001 - a port that fails to close is closed for us
                pass

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    @property
    def serial(self):
        """The pyserial port object while open, else None."""
        return self._ser

    @property
    def is_virtual(self) -> bool:
        """An open pty or socket: a port without a baud rate (a reconnect need not try others)."""
        return self._fd is not None and ("://" in self.port or self.port.startswith("/dev/pts/"))

    def reconnect_bauds(self, bauds=None) -> list:
        """The rates a reconnect tries: the last one, then ``bauds`` (default `STANDARD_BAUDS`)."""
        return [self.baud] + [b for b in (bauds or STANDARD_BAUDS) if b != self.baud]

    def set_baud(self, baud: int) -> None:
        """Change the port's line rate."""
        self.baud = int(baud)
        if self._ser is not None:
            try:
                self._ser.baudrate = self.baud
            except (ValueError, OSError) as e:
                raise LinkLostError(f"{self.port}: cannot switch to {baud} baud: {e}") from None

    def check_open(self):
        """The pyserial port; `LinkLostError` if it is not open."""
        if self._ser is None:
            raise LinkLostError(f"{self.port}: the port is not open (call open() / connect())")
        return self._ser

    def read_some(self, timeout: float) -> bytes:
        """Bytes that arrive within ``timeout`` s (possibly none); never blocks longer."""
        import serial

        ser = self.check_open()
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

    def write(self, wire: bytes) -> None:
        """Send ``wire`` (blocks at most ``write_timeout_s``; a failure closes the port)."""
        import serial

        ser = self.check_open()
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

    def turnaround(self) -> None:
        """Idle the bus for the RS-485 turn-around (3 character times at the line rate, §5)."""
        time.sleep(_TURNAROUND_CHARS * (10.0 / self.baud))
