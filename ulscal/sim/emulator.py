"""Firmware emulator: a virtual scanner head that serves the wire protocol over a byte stream.

`EmulatedScanner` is the device side of ``firmware_protocol/PROTOCOL.md`` — every command of
the table, addressing, sequence numbers with SYNC, the retry cache, streaming with the listen
window, the hold buffer, versioning, power-up state — driven by a **profile source**:

- `RenderedSource` — the real thing: each profile is a frame rendered by the virtual scanner
  (`ulscal.sim.stripe.VirtualScanner`: forward projection through the laser window, the water
  and the camera port, radiometry, speckle, sensor noise) at the step and approach direction,
  then the onboard stripe detector (`ulscal.laser.peaks.detect_stripe`) on it, as the head's
  DSP does. ≈ 0.07 s per 752×582 frame of the test jig on one core (`benchmarks/sim.py`:
  15 profiles/s; the exact Poisson draw of the frame's shot noise alone is 0.02 s) — about a
  115200-baud line's rate; ``workers`` processes render a scan line ahead (`profiles`,
  `ulscal.sim.parallel`: the same profiles; the demo uses one per core). Optionally writes the exact
  ground truth of every profile (``truth_dir``). Used for the ground-truth acceptance test
  (a small sector at a coarse step) and by ``ulscal sim-device`` by default.
- `SyntheticSource` — fast (≈ 1 ms per profile): smooth, realistic stripes with 0.2 px centre
  noise, speckle-like peaks, gaps and flag bits (`ulscal.protocol.testing.synthetic_profile`).
  Same size on the wire as real profiles (≈ 2.3 bytes per valid point); the cloud they give is
  not a scene. Used for throughput, long-scan, memory, fuzz and resume runs.
- `CachedSource` — any source behind a bounded cache (a re-acquired step is not rendered twice).

Both sources are **deterministic per (seed, step, direction)** and device parameters, and the
emulator's default clock is *virtual* (`EmulatorConfig.clock`): ``timestamp_us`` of a profile is
``1 000 000 + 40 000 · |step − s₀|`` µs with ``s₀`` the mechanical sector limit the sweep
direction starts from (a whole-sector sweep at 25 profiles/s). So a profile re-acquired after a
disconnect, a power cut or a host crash is bit for bit the one an uninterrupted scan would have
sent. ``clock="real"``: µs since power-up.

Byte streams (`PtyLink`: a pseudo-terminal, the host opens its slave path like a serial port;
`TcpLink`: a TCP port, the host opens ``socket://host:port``). The device writes at the rate
the baud allows: bytes leave in chunks of ≈ 10 ms of line time, paced by
`ulscal.protocol.wire_time_s`, then it listens ``stream_listen_window_ms`` after each frame
(``pace=False``: as fast as the link takes them). Nobody listening (no host has the pty open or
is connected, a host that died) does not stall it: its bytes are lost, as on a real line.

Fault injection (`FaultConfig`, deterministic for its seed): bit flips and dropped bytes at a
rate per byte in both directions, garbage bursts before device frames, late replies (the host
retries and gets the cached reply), a disconnect (the link carries nothing for some seconds
while the device goes on scanning; a TCP connection is closed) or a power cut (the device comes
back in BOOT with an empty hold buffer, SYNC on its first frame and BROWNOUT latched) when the
scan reaches a chosen profile index (once).

The layers live in their own modules, all names importable from here:
`ulscal.sim.emulator_sources` (the profile sources, `load_truth`), `ulscal.sim.emulator_device`
(`DeviceModel`: the state machine, the command handlers, the head motion, the profile stream),
`ulscal.sim.emulator_link` (`PtyLink`, `TcpLink`, the byte pacing at the baud rate) and
`ulscal.sim.emulator_faults` (`FaultInjector`; the settings: `ulscal.sim.faults`). This module
holds `EmulatorConfig` and `EmulatedScanner`, the device's main loop that carries the model's
frames over the link through the faults.

Example
-------
>>> from ulscal.sim.emulator import EmulatedScanner, PtyLink, SyntheticSource
>>> dev = EmulatedScanner(SyntheticSource(), link=PtyLink())      # doctest: +SKIP
>>> dev.start()                                  # serves in a thread  # doctest: +SKIP
>>> ScannerClient(dev.port).connect()            # ulscal.protocol.client  # doctest: +SKIP
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

from ulscal import __version__
from ulscal.protocol.framing import BadFrame
from ulscal.protocol.messages import MessageDecoder
from ulscal.protocol.table import DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN
from ulscal.sim.emulator_device import SUPPORTED_BAUDS, DeviceModel
from ulscal.sim.emulator_faults import FaultInjector
from ulscal.sim.emulator_link import EmulatorError, LinePacer, PtyLink, TcpLink, _Link
from ulscal.sim.emulator_sources import CachedSource, ProfileSource, RenderedSource, SyntheticSource
from ulscal.sim.emulator_sources import load_truth  # noqa: F401 - imported from here (demo, notebook, tests)
from ulscal.sim.faults import FAULT_GRAMMAR, FaultConfig, FaultSpecError, parse_fault_specs

__all__ = ["EmulatedScanner", "EmulatorConfig", "FaultConfig", "FaultSpecError", "EmulatorError",
           "ProfileSource", "SyntheticSource", "RenderedSource", "CachedSource", "PtyLink", "TcpLink",
           "SUPPORTED_BAUDS", "parse_fault_specs", "FAULT_GRAMMAR"]


# =============================================================================== configuration
@dataclass(frozen=True)
class EmulatorConfig:
    """How the emulated device behaves.

    Attributes
    ----------
    address : int
        Device address 1..247 (factory default 1).
    serial_number : str or None
        Default: the source's (the device profile's) serial number.
    firmware_version : str
    baud : int
        Line rate the device paces its bytes at, bit/s.
    pace : bool
        Pace bytes at the line rate (False: as fast as the link takes them).
    max_held_profiles : int
        Hold buffer size (``identify_reply.max_held_profiles``).
    max_chunk_bytes : int
        Chunk size of images and calibration files.
    motion_steps_per_s : float or None
        Head speed for moves, homing and the take-up before a scan (default: the device
        profile's ``max_steps_per_s``; tests use a large value).
    frame_rate_hz : float or None
        Camera frame-rate limit of the profile stream (None: only the source and the line limit).
    clock : {"virtual", "real"}
        Profile timestamps (module docstring).
    boot_step : int
        Head position at power-up (unknown to the host until it homes).
    prefetch : int
        Profiles the source may compute ahead of the line.
    """

    address: int = 1
    serial_number: str | None = None
    firmware_version: str = f"ulscal-emulator {__version__}"
    baud: int = 115200
    pace: bool = True
    max_held_profiles: int = 2048
    max_chunk_bytes: int = 1024
    motion_steps_per_s: float | None = None
    frame_rate_hz: float | None = None
    clock: str = "virtual"
    boot_step: int = 1500
    prefetch: int = 4

    def __post_init__(self) -> None:
        if not DEVICE_ADDRESS_MIN <= int(self.address) <= DEVICE_ADDRESS_MAX:
            raise EmulatorError(f"address must be {DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}; got {self.address}")
        if self.baud not in SUPPORTED_BAUDS:
            raise EmulatorError(f"baud must be one of {SUPPORTED_BAUDS}; got {self.baud}")
        if not 0 <= int(self.max_held_profiles) <= 65535:
            raise EmulatorError(f"max_held_profiles must be 0..65535; got {self.max_held_profiles}")
        if not 16 <= int(self.max_chunk_bytes) <= 8192:
            raise EmulatorError(f"max_chunk_bytes must be 16..8192; got {self.max_chunk_bytes}")
        if self.clock not in ("virtual", "real"):
            raise EmulatorError(f"clock must be 'virtual' or 'real'; got {self.clock!r}")
        if self.motion_steps_per_s is not None and not self.motion_steps_per_s > 0:
            raise EmulatorError(f"motion_steps_per_s must be > 0; got {self.motion_steps_per_s}")
        if self.frame_rate_hz is not None and not self.frame_rate_hz > 0:
            raise EmulatorError(f"frame_rate_hz must be > 0; got {self.frame_rate_hz}")


# =============================================================================== the device
class EmulatedScanner(DeviceModel):
    """The emulated device (module docstring).

    Parameters
    ----------
    source : ProfileSource
    link : PtyLink or TcpLink, optional
        Byte stream to the host (default: a new `PtyLink`).
    config : EmulatorConfig, optional
    faults : FaultConfig, optional

    Attributes
    ----------
    port : str
        What a host opens: the pty's slave path, or ``socket://host:port``.
    stats : dict
        Counters (frames, profiles, replays, faults injected, commands by name, cache hits, …).
    """

    def __init__(self, source: ProfileSource, *, link: _Link | None = None, config: EmulatorConfig | None = None,
                 faults: FaultConfig | None = None):
        self.source = source
        self.config = config or EmulatorConfig()
        self.faults = faults or FaultConfig()
        self.link = link if link is not None else PtyLink()
        self.port = self.link.port
        self.serial_number = self.config.serial_number or source.serial_number
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.stats: dict[str, Any] = {"frames_sent": 0, "bytes_sent": 0, "profiles_sent": 0, "replays": 0, "naks": 0,
                      "commands": {}, "retries_from_cache": 0, "rx_bad_frames": 0, "bits_flipped": 0,
                      "bytes_dropped": 0, "garbage_bytes": 0, "late_replies": 0, "disconnects": 0,
                      "power_cuts": 0, "scans": 0, "bytes_received": 0}
        self._injector = FaultInjector(self.faults, self.stats)
        self.stored_calibration: bytes | None = None
        self._power_on(first=True)

    # ------------------------------------------------------------------ power
    def _power_on(self, *, first: bool) -> None:
        super()._power_on(first=first)
        self.rx = MessageDecoder(address=self.address)
        self.replies: deque[Any] = deque()           # (due time, wire bytes)
        self._cur: list[Any] | None = None      # frame in transmission: [bytes, offset, kind]
        self._pacer = LinePacer(self.config.pace)
        self._link_down_until = 0.0

    def _power_cut(self, seconds: float) -> None:
        self.stats["power_cuts"] += 1
        self._stop_producer()
        self._power_on(first=False)
        self._link_down_until = time.monotonic() + seconds
        self.link.cut(self._link_down_until)

    # ------------------------------------------------------------------ running
    def start(self) -> "EmulatedScanner":
        """Serve in a daemon thread; returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self.serve_forever, name="ulscal-emulator", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop serving (and the thread), close the link and the source."""
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._stop_producer()
        self.link.close()
        self.source.close()
        for s in (self._wake_r, self._wake_w):
            s.close()

    def __enter__(self) -> EmulatedScanner:
        return self.start()

    def __exit__(self, *exc: object) -> Literal[False]:
        self.stop()
        return False

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\x01")
        except OSError:
            pass

    def serve_forever(self) -> None:
        """The device's main loop (until `stop`)."""
        while not self._stop.is_set():
            now = time.monotonic()
            self._advance(now)
            self._transmit(now)
            timeout = self._wait_time(time.monotonic())
            fds = [self._wake_r.fileno()] + self.link.fds()   # read even while the cable is cut (and discard)
            try:
                r, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                r = []
            for fd in r:
                if fd == self._wake_r.fileno():
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except (BlockingIOError, OSError):
                        pass
                    continue
                data = self.link.read(fd)
                if data:
                    self._receive(data)

    def _wait_time(self, now: float) -> float:
        t = 0.5
        if self._cur is not None:
            t = self._pacer.wait_s(now)
        else:
            if self.replies:
                t = min(t, max(0.0, min(d for d, _ in self.replies) - now))
            sc = self.scan
            if sc is not None and not sc.stop and sc.t_next > now:
                t = min(t, sc.t_next - now)
            if sc is not None and sc.stop and not sc.done_queued:
                t = 0.0
            if sc is not None and sc.sent >= sc.steps.size and not sc.done_queued:
                t = 0.0
        if self._motion_end is not None:
            t = min(t, max(0.0, self._motion_end - now))
        if self._link_down_until > now:
            t = min(t, self._link_down_until - now)
        if self._baud_fallback is not None:
            t = min(t, max(0.0, self._baud_fallback[1] - now))
        lp = self.link.poll_interval()
        if lp is not None:
            t = min(t, lp)
        return t

    # ------------------------------------------------------------------ output
    def _enqueue(self, wire: bytes) -> None:
        due = time.monotonic() + self._injector.reply_delay_s()
        self.replies.append((due, wire))

    def _next_frame(self, now: float) -> tuple[bytes, str] | None:
        """The next frame to transmit: a due reply first, then the stream (None: nothing)."""
        if self.replies:
            for k, (due, wire) in enumerate(self.replies):
                if due <= now:
                    del self.replies[k]
                    return wire, "reply"
        return self._stream_frame(now)

    def _profile_fault(self, index: int, now: float) -> bool:
        fault = self._injector.at_profile(index)
        if fault is None:
            return False
        kind, seconds = fault
        if kind == "power_cut":
            self._power_cut(seconds)
            return True
        self.stats["disconnects"] += 1
        self._link_down_until = now + seconds
        self.link.cut(self._link_down_until)
        return False

    def _transmit(self, now: float) -> None:
        pacer = self._pacer
        while True:
            if self._cur is None:
                nxt = self._next_frame(now)
                if nxt is None:
                    return
                wire, kind = nxt
                self._cur = [self._injector.garbage(wire), 0, kind]
                self.stats["frames_sent"] += 1
            if pacer.busy(now):
                return
            wire, off, kind = self._cur
            chunk = wire[off:off + pacer.chunk_bytes(len(wire) - off, self.baud)]
            self._emit(chunk, now)
            self._cur[1] = off + len(chunk)
            done = self._cur[1] >= len(wire)
            pacer.sent(len(chunk), self.baud, now, frame_end=done)
            if done:
                self._cur = None
                if self._pending_address is not None and kind == "reply":
                    self.address = self._pending_address
                    self.rx.frames.address = self.address
                    self._pending_address = None
            now = time.monotonic()

    def _emit(self, data: bytes, now: float) -> None:
        self.stats["bytes_sent"] += len(data)
        if now < self._link_down_until:
            return
        data = self._injector.corrupt(data)
        if data:
            self.link.send(data)

    # ------------------------------------------------------------------ input
    def _receive(self, data: bytes) -> None:
        now = time.monotonic()
        if now < self._link_down_until:
            return                                  # cable cut / powered off: the bytes are gone
        self.stats["bytes_received"] += len(data)
        data = self._injector.corrupt(data)
        for item in self.rx.feed(data):
            if isinstance(item, BadFrame):
                self._bad_frame(item)
            else:
                self._command(item)
