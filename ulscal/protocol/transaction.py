"""The transaction layer of the host client: a command and its reply (PROTOCOL.md §4–5, §10).

`Transaction` speaks to one device address over a `ulscal.protocol.link.SerialLink`. It numbers
the host's frames (u16 seq, SYNC on the first of a session), decodes and address-filters what
arrives and follows the device's seq (`ulscal.protocol.SequenceTracker`: gaps, restarts), and
runs one command at a time: sent, answered within its reply timeout (`reply_timeout_s`) or
repeated with the same seq and RETRY, up to ``max_retries`` times, then `NoReplyError` — or
`GarbageFloodError` if only bad frames came. A NAK is a `DeviceNakError` (subclasses for
PROFILE_NOT_HELD, BUSY, NOT_HOMED); another major version, in a frame or a NAK, is a
`VersionMismatchError`, after which nothing more is sent. While a scan streams it starts a frame
on a half-duplex bus only in the device's listen window, and it queues the stream messages
(profile, scan_done, error) that arrive meanwhile for the command layer.

The commands and the scan stream are `ulscal.protocol.client`'s; the port is the link layer's.
"""

from __future__ import annotations

import struct
import time
from collections import deque

from ulscal.protocol.errors import ProtocolError
from ulscal.protocol.framing import BadFrame, BadFrameKind, max_wire_bytes, wire_time_s
from ulscal.protocol.link import LinkError, SerialLink
from ulscal.protocol.messages import Message, MessageDecoder, encode_message
from ulscal.protocol.sequence import SequenceTracker
from ulscal.protocol.table import (BROADCAST_ADDRESS, FIXED_TYPES, HOST_ADDRESS, MAX_FRAME_BYTES, PROTOCOL_MAJOR,
                                   PROTOCOL_MINOR, TABLE, ErrorCode, FrameFlag, message_spec)

__all__ = ["Transaction", "max_reply_wire_bytes", "NoReplyError", "GarbageFloodError", "VersionMismatchError",
           "DeviceNakError", "ProfileNotHeldError", "DeviceBusyError", "NotHomedError"]

_T = TABLE.timing
_MAX_RETRIES = int(_T["max_retries"])
_MARGIN_S = float(_T["host_timeout_margin_ms"]) / 1e3
_INBOX_MAX = 4096


# =============================================================================== errors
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


# =============================================================================== transactions
class Transaction:
    """Stop-and-wait commands to one device over a link (module docstring; the arguments are
    checked by `ScannerClient`).

    Parameters
    ----------
    link : SerialLink
    address : int
        Device address 1..247.
    timeout_s : float, optional
        Fixed reply timeout per attempt, s (default: computed per command, `reply_timeout_s`).
    max_retries : int
        Repeats of an unanswered command (default 3, PROTOCOL.md §5).
    slack_s : float
        Host-side latency added to every computed reply timeout, s.

    Attributes
    ----------
    info : DeviceInfo or None
        What the device said of itself (set by the command layer's ``identify``): its rows per
        profile and chunk size bound the replies, its serial number names it in errors.
    decoder : MessageDecoder
        The frames addressed to the host.
    scanning : bool
        A scan streams (longer reply timeouts; the RS-485 listen window).
    sync_pending : bool
        The next frame carries SYNC (a new session: after opening, after a baud change).
    restart_seen : bool
        The device restarted (SYNC frame; the command layer also sets it for BOOT, BROWNOUT).
    refused : VersionMismatchError or None
        The device speaks another major version: raised again by every command.
    """

    def __init__(self, link: SerialLink, *, address: int = 1, timeout_s: float | None = None,
                 max_retries: int = _MAX_RETRIES, slack_s: float = 0.1):
        self.link = link
        self.address = address
        self.timeout_s = timeout_s
        self.max_retries = max_retries
        self.slack_s = float(slack_s)
        self.info = None
        self.decoder = MessageDecoder(address=HOST_ADDRESS)
        self._tracker = SequenceTracker()
        self._seq = 0
        self.sync_pending = True
        self._items: deque = deque()        # decoded, not yet examined
        # stream messages (profile, scan_done, error) not yet consumed; bounded (an overflow drops
        # the oldest, which the stream then sees as a gap and asks for again)
        self._inbox: deque = deque(maxlen=_INBOX_MAX)
        self.refused: VersionMismatchError | None = None
        self.restart_seen = False
        self.scanning = False
        self._frame_end_t = 0.0
        self._good_t = 0.0
        self._attempt_good = 0
        self._attempt_bad = 0
        self._other_src: set = set()

    @property
    def stats(self):
        """The client's `LinkStats` (the link's)."""
        return self.link.stats

    def open(self) -> None:
        """Open the link (idempotent); a new session: decoder, seq tracking and queues reset, SYNC next."""
        if self.link.is_open:
            return
        self.link.open()
        self.decoder.reset()
        self._tracker.reset()
        self._items.clear()
        self._inbox.clear()
        self.sync_pending = True
        self._seq = 0
        self.scanning = False

    def who(self) -> str:
        """The device, for messages: serial number, port and address."""
        sn = self.info.serial_number if self.info is not None else "?"
        return f"{sn} at {self.link.port} address {self.address}"

    # ------------------------------------------------------------------ sending
    def _send(self, wire: bytes) -> None:
        self.link.check_open()
        if self.link.rs485 and self.scanning:
            self._wait_listen_window()
        self.link.write(wire)

    def _wait_listen_window(self) -> None:
        """Half-duplex during a scan: start a frame only in the device's listen window, i.e. right
        after one of its frames ended (and 3 character times of idle bus, §5)."""
        baud = self.link.baud
        limit = time.monotonic() + wire_time_s(self._max_profile_wire(), baud) + 0.05
        while time.monotonic() < limit:
            if time.monotonic() - self._frame_end_t < 0.002 and self.decoder.pending_bytes == 0:
                break
            self._pump(min(limit, time.monotonic() + 0.05), lambda m: False)
        self.link.turnaround()

    def _max_profile_wire(self) -> int:
        n = self.info.image_height_px if self.info is not None else None
        return max_reply_wire_bytes("retransmit_profile", n_rows=n)

    def _next_seq(self) -> tuple:
        seq = self._seq
        self._seq = (self._seq + 1) % 65536
        flags = 0
        if self.sync_pending:
            flags |= FrameFlag.SYNC
            self.sync_pending = False
        return seq, int(flags)

    def reply_timeout_s(self, command: str) -> float:
        """The reply timeout of one attempt of ``command`` (`ulscal.protocol.client`'s module docstring), s."""
        if self.timeout_s is not None:
            return self.timeout_s
        spec = message_spec(command)
        info = self.info
        baud = self.link.baud
        longest = max_reply_wire_bytes(command, n_rows=info.image_height_px if info else None,
                                       chunk_bytes=info.max_chunk_bytes if info else None)
        t = spec.reply_deadline_ms / 1e3 + wire_time_s(longest, baud) + _MARGIN_S + self.slack_s
        if self.scanning:
            t += wire_time_s(self._max_profile_wire(), baud)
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
                self.refuse_version(item.frame.version >> 4, item.frame.version & 0x0F,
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
            self.restart_seen = True
            self.stats.restarts += 1
        if m.name == "profile" and not (m.flags & FrameFlag.REPLAY):
            self._inbox.append(m)
            return None
        if m.name in ("scan_done", "error"):
            self._inbox.append(m)
            return None
        return m

    def refuse_version(self, major: int, minor: int, what: str):
        """Raise (and remember, for every later command) the `VersionMismatchError` of a device
        that speaks ``major.minor``, seen in ``what``."""
        serial_no = self.info.serial_number if self.info is not None else "unknown (it never identified in 1.x)"
        err = VersionMismatchError(
            f"{self.link.port} address {self.address} speaks protocol {major}.{minor} (seen in {what}); this host "
            f"speaks {PROTOCOL_MAJOR}.{PROTOCOL_MINOR}. Major versions are incompatible: upgrade the older side "
            f"(device serial number {serial_no}). No further command is sent to this device.",
            f"{major}.{minor}", f"{PROTOCOL_MAJOR}.{PROTOCOL_MINOR}")
        self.refused = err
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
            data = self.link.read_some(deadline - now)
            if data:
                items = self.decoder.feed(data)
                if items and self.decoder.pending_bytes == 0:
                    self._frame_end_t = time.monotonic()
                self._items.extend(items)

    def listen(self, timeout: float) -> None:
        """Take in and examine what arrives within ``timeout`` s (stream messages are queued)."""
        self._pump(time.monotonic() + timeout, lambda m: False)

    def next_stream_message(self, timeout: float):
        """The next stream message (profile / scan_done / error) within ``timeout`` s, or None."""
        if not self._inbox:
            self._pump(time.monotonic() + timeout, lambda m: False, until_inbox=True)
        return self._inbox.popleft() if self._inbox else None

    def latest_streamed_index(self) -> int:
        """Highest profile index among the stream frames received and not yet consumed (−1: none)."""
        self.listen(0.0)                                  # take in what has arrived, without waiting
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
        return (f"no answer from {self.link.port} (device address {self.address}, {self.link.baud} baud) to {command} "
                f"within {t:.3f} s, {attempts} attempts: check cable, baud rate and address{extra}")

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
        if self.refused is not None:
            raise self.refused
        self.link.check_open()
        spec = message_spec(name)
        if not spec.from_host:
            raise ValueError(f"{name} is not a command (host->device message)")
        seq, flags = self._next_seq()
        wire = encode_message(name, fields, seq=seq, src=HOST_ADDRESS, dst=self.address, flags=flags)
        t_out = ((timeout_s if timeout_s is not None else self.reply_timeout_s(name))
                 + wire_time_s(len(wire), self.link.baud))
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
            self._send(wire)
            m = self._pump(time.monotonic() + t_out, is_reply)
            if m is not None:
                if m.name == "nak":
                    self._raise_nak(name, m)
                return m
            if self._attempt_good or not self._attempt_bad:
                garbage_only = False
        self.stats.no_reply += 1
        self.decoder.reset()
        self._items.clear()
        if garbage_only:
            raise GarbageFloodError(self._describe_garbage(name, n_attempts * t_out))
        raise NoReplyError(self._describe_silence(name, n_attempts, t_out))

    def _describe_garbage(self, command: str, t: float) -> str:
        c = self.decoder.counters
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.stats.bad_frames.items()) if v)
        return (f"{self.link.port}: only undecodable bytes arrived for {t:.3f} s while waiting for the answer to "
                f"{command} ({c.bytes} bytes so far, bad frames: {kinds}): wrong baud rate ({self.link.baud}?), "
                "another protocol on the line, or a very noisy link")

    def _raise_nak(self, name: str, m: Message):
        self.stats.naks += 1
        code = ErrorCode(m["error_code"])
        detail = m["detail"]
        if code == ErrorCode.VERSION_MISMATCH:
            self.refuse_version(m.version >> 4, m.version & 0x0F, f"NAK VERSION_MISMATCH to {name} ({detail})")
        cls = _NAK_CLASSES.get(code, DeviceNakError)
        raise cls(f"device {self.who()} refused {name}: {code.name} — {detail}", name, code, detail)

    def broadcast(self, name: str, fields: dict | None = None, *, repeat: int = 2) -> None:
        """Send a broadcast command (``stop_scan``, ``laser``) to every device; none replies (§4).

        Sent ``repeat`` times (twice, for safety), each a new frame.
        """
        if self.refused is not None:
            raise self.refused
        spec = message_spec(name)
        if not spec.broadcast:
            raise ValueError(f"{name} may not be broadcast (only {[m.name for m in TABLE.messages if m.broadcast]})")
        for _ in range(repeat):
            seq, flags = self._next_seq()
            self._send(encode_message(name, fields, seq=seq, src=HOST_ADDRESS, dst=BROADCAST_ADDRESS, flags=flags))
