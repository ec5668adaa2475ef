"""Links of the firmware emulator (`ulscal.sim.emulator`): the byte streams to the host and the
pacing of the device's bytes at the line rate.

- `PtyLink` — a pseudo-terminal: the host opens its slave path like a serial port;
- `TcpLink` — a TCP port: the host opens ``socket://host:port``;
- `LinePacer` — when the device's UART may put the next bytes on the line: chunks of ≈ 10 ms
  of line time at the baud rate (`ulscal.protocol.wire_time_s`), and after each frame the
  stream listen window (``stream_listen_window_ms``: the half-duplex turn-around in which the
  host may talk);
- `EmulatorError` — the emulator cannot be set up (no pty support, port in use, bad configuration).

Nobody listening (no host has the pty open or is connected, a host that died) does not stall
the device: what a link does not take within ``_SEND_WAIT_S`` is lost, as on a real line.
`PtyLink`, `TcpLink` and `EmulatorError` are importable from `ulscal.sim.emulator` as well.
"""

from __future__ import annotations

import os
import select
import socket
import time

from ulscal.errors import UlscalError
from ulscal.protocol.framing import wire_time_s
from ulscal.protocol.table import TABLE

__all__ = ["EmulatorError", "PtyLink", "TcpLink", "LinePacer"]

_LISTEN_S = float(TABLE.timing["stream_listen_window_ms"]) / 1e3
_SEND_WAIT_S = 0.2               # bytes the link does not take within this are lost (nobody reading)


class EmulatorError(UlscalError):
    """The emulator cannot be set up (no pty support, port in use, bad configuration)."""


def _send_within(write, waitable, data: bytes) -> tuple[int, bool]:
    """Write ``data`` through a non-blocking ``write(memoryview) -> n``, waiting on ``waitable``
    for at most ``_SEND_WAIT_S``: ``(bytes not sent, the link failed)``. What the link does not
    take in time is lost, as on a line nobody reads."""
    mv = memoryview(data)
    end = time.monotonic() + _SEND_WAIT_S
    while mv:
        try:
            mv = mv[write(mv):]
            continue
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            return len(mv), True
        left = end - time.monotonic()
        if left <= 0:
            break
        select.select([], [waitable], [], left)
    return len(mv), False


class _Link:
    """A byte stream to the host (see `PtyLink`, `TcpLink`)."""

    port: str = ""
    dropped_unread = 0

    def fds(self) -> list[int]:
        raise NotImplementedError

    def read(self, fd: int) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def cut(self, until: float) -> None:
        """The cable is cut until ``until`` (monotonic s)."""

    def poll_interval(self) -> float | None:
        """Longest the device may wait in ``select`` because of the link (None: no limit)."""
        return None

    def close(self) -> None:
        raise NotImplementedError


class PtyLink(_Link):
    """A pseudo-terminal: the device holds the master, the host opens ``port`` (the slave path)
    like a serial port, and may close and reopen it (or die) at any time.

    While no host has the slave open (the master reads EIO), the device's bytes are lost — as on
    a line nobody listens to — and the link looks for a host again every 50 ms.
    """

    _PROBE_S = 0.05

    def __init__(self) -> None:
        try:
            import tty

            master, slave = os.openpty()
        except (ImportError, OSError, AttributeError) as e:
            raise EmulatorError(f"cannot open a pseudo-terminal on this system ({e}); use a TCP port "
                                "(ulscal sim-device --tcp PORT)") from None
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        os.close(slave)
        os.set_blocking(master, False)
        self._master = master
        self.host_present = False
        self._probe_at = 0.0
        self.dropped_unread = 0

    def fds(self) -> list[int]:
        if self.host_present or time.monotonic() >= self._probe_at:
            return [self._master]
        return []

    def poll_interval(self) -> float | None:
        """Longest the device may wait before looking for a host again (None: it is there)."""
        return None if self.host_present else self._PROBE_S

    def read(self, fd: int) -> bytes:
        try:
            data = os.read(self._master, 65536)
        except (BlockingIOError, InterruptedError):
            self.host_present = True
            return b""
        except OSError:                        # EIO: no process has the slave open
            self.host_present = False
            self._probe_at = time.monotonic() + self._PROBE_S
            return b""
        self.host_present = True
        return data

    def send(self, data: bytes) -> None:
        if not self.host_present:
            self.dropped_unread += len(data)
            return
        unsent, failed = _send_within(lambda mv: os.write(self._master, mv), self._master, data)
        if failed:
            self.host_present = False
        self.dropped_unread += unsent

    def close(self) -> None:
        try:
            os.close(self._master)
        except OSError:
            pass


class TcpLink(_Link):
    """A TCP port: the host opens ``socket://host:port`` (one connection at a time; a new one
    replaces the old, e.g. after the host crashed).

    Parameters
    ----------
    host : str
    port : int
        0: any free port (see ``port``/``tcp_port`` after construction).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        if not 0 <= int(port) <= 65535:
            raise EmulatorError(f"TCP port {port} is not 0..65535 (0: any free port)")
        try:
            ls = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            ls.bind((host, int(port)))
            ls.listen(2)
        except OSError as e:
            raise EmulatorError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
        ls.setblocking(False)
        self._ls = ls
        self._conn = None
        self._hold_until = 0.0
        self.host = host
        self.tcp_port = ls.getsockname()[1]
        self.port = f"socket://{host}:{self.tcp_port}"
        self.dropped_unread = 0
        self.connections = 0

    def fds(self) -> list[int]:
        out = [] if time.monotonic() < self._hold_until else [self._ls.fileno()]
        if self._conn is not None:
            out.append(self._conn.fileno())
        return out

    def read(self, fd: int) -> bytes:
        if fd == self._ls.fileno():
            try:
                conn, _ = self._ls.accept()
            except (BlockingIOError, OSError):
                return b""
            if self._conn is not None:
                self._conn.close()
            conn.setblocking(False)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._conn = conn
            self.connections += 1
            return b""
        if self._conn is None:
            return b""
        try:
            data = self._conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self._conn.close()
            self._conn = None
        return data

    def send(self, data: bytes) -> None:
        if self._conn is None:
            self.dropped_unread += len(data)
            return
        unsent, failed = _send_within(self._conn.send, self._conn, data)
        if failed:
            self._conn.close()
            self._conn = None
        self.dropped_unread += unsent

    def cut(self, until: float) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        self._hold_until = until

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
        self._ls.close()


class LinePacer:
    """When the device's bytes may leave: at the rate the line's baud allows, frame by frame.

    A frame leaves in chunks of ≈ 10 ms of line time (at least 16 bytes), each when the line is
    free; after its last byte the line stays quiet for the stream listen window. A line that
    fell behind (the device's loop was late) sends at most 20 ms of it at once to catch up.

    Parameters
    ----------
    pace : bool
        Pace the bytes (False: whole frames, as fast as the link takes them).
    """

    def __init__(self, pace: bool):
        self.pace = pace
        self.t_free = time.monotonic()          # monotonic s at which the line takes the next chunk

    def wait_s(self, now: float) -> float:
        """Seconds until the line takes the next chunk (0: now)."""
        return max(0.0, self.t_free - now) if self.pace else 0.0

    def busy(self, now: float) -> bool:
        """The line is still sending the previous chunk (or listening after a frame)."""
        return self.pace and now < self.t_free

    def chunk_bytes(self, left: int, baud: int) -> int:
        """How many of the ``left`` bytes of a frame to send now."""
        return left if not self.pace else max(16, int(baud / 10 * 0.01))

    def sent(self, n: int, baud: int, now: float, *, frame_end: bool) -> None:
        """``n`` bytes left at ``now`` (the last of their frame: ``frame_end``)."""
        if self.pace:
            self.t_free = max(self.t_free, now - 0.02) + wire_time_s(n, baud)
            if frame_end:
                self.t_free += _LISTEN_S
