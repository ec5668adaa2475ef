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

Example
-------
>>> from ulscal.sim.emulator import EmulatedScanner, PtyLink, SyntheticSource
>>> dev = EmulatedScanner(SyntheticSource(), link=PtyLink())      # doctest: +SKIP
>>> dev.start()                                  # serves in a thread  # doctest: +SKIP
>>> ScannerClient(dev.port).connect()            # ulscal.protocol.client  # doctest: +SKIP
"""

from __future__ import annotations

import math
import os
import queue
import select
import socket
import threading
import time
import zlib
from collections import OrderedDict, deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ulscal import __version__
from ulscal.errors import UlscalError
from ulscal.protocol.compress import decode_profile, encode_profile
from ulscal.protocol.framing import BadFrame, BadFrameKind, wire_time_s
from ulscal.protocol.messages import Message, MessageDecoder, encode_message
from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.table import (BROADCAST_ADDRESS, DEVICE_ADDRESS_MAX, DEVICE_ADDRESS_MIN, HOST_ADDRESS,
                                   PROTOCOL_MAJOR, PROTOCOL_MINOR, TABLE, DeviceState, ErrorCode, ErrorFlag,
                                   FrameFlag, ScanEnd, message_spec)
from ulscal.protocol.testing import synthetic_profile
from ulscal.sim.faults import FAULT_GRAMMAR, FaultConfig, FaultSpecError, parse_fault_specs

__all__ = ["EmulatedScanner", "EmulatorConfig", "FaultConfig", "FaultSpecError", "EmulatorError",
           "ProfileSource", "SyntheticSource", "RenderedSource", "CachedSource", "PtyLink", "TcpLink",
           "SUPPORTED_BAUDS", "parse_fault_specs", "FAULT_GRAMMAR"]

SUPPORTED_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)
_T = TABLE.timing
_LISTEN_S = float(_T["stream_listen_window_ms"]) / 1e3
_BAUD_FALLBACK_S = float(_T["baud_fallback_s"])
_SEND_WAIT_S = 0.2               # bytes the link does not take within this are lost (nobody reading)
_CLOCK_EPOCH_US = 1_000_000
_CLOCK_US_PER_STEP = 40_000


class EmulatorError(UlscalError):
    """The emulator cannot be set up (no pty support, port in use, bad configuration)."""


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

    def __post_init__(self):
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


# =============================================================================== profile sources
def _key_rng(seed: int, step: int, direction: int, salt: int = 0) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, int(step) + 2**31, 1 if direction > 0 else 0, salt])


class ProfileSource:
    """What the emulated head sees and detects. Subclasses set ``n_rows``, ``width_px``,
    ``serial_number``, ``device_name``, ``step_deg``, ``sector_steps`` ((min, max) mechanical
    step limits), ``zero_offset_deg``, ``max_steps_per_s``, ``max_dn`` and implement `profile`
    and `image`. Both must be deterministic for (step, direction) and the parameters."""

    n_rows: int = 582
    width_px: int = 752
    serial_number: str = "SIM-0000"
    device_name: str = "synthetic"
    step_deg: float = 0.018
    sector_steps: tuple = (-4699, 4699)
    zero_offset_deg: float = 0.0
    max_steps_per_s: float = 2000.0
    max_dn: int = 255
    description: str = ""

    def default_exposure_us(self) -> float:
        return 4000.0

    def profile(self, step: int, direction: int, *, exposure_us: float, threshold_dn: float, gain_db: float,
                laser_power_pct: int, laser_on: bool) -> ProfileRecord:
        """The profile the head's detector finds at ``step`` approached in ``direction``
        (``index`` and ``timestamp_us`` are set by the device)."""
        raise NotImplementedError

    def profiles(self, steps, direction: int, **params):
        """`profile` of every step of a scan line, in order (a generator): what the device's
        producer asks for. Sources that can render several at once (`RenderedSource` with
        workers) override it; the profiles are the same."""
        for st in steps:
            yield self.profile(int(st), int(direction), **params)

    def image(self, step: int, direction: int, *, laser_on: bool, exposure_us: float, gain_db: float,
              laser_power_pct: int) -> np.ndarray:
        """A full sensor image (H, W) uint8 (or uint16) at ``step``."""
        raise NotImplementedError

    def close(self) -> None:
        """Flush whatever the source writes (ground truth)."""


def _empty_profile(step, direction, n_rows, exposure_us):
    z = np.zeros(n_rows)
    return ProfileRecord(0, int(step), int(direction), 0, float(exposure_us), z, z, np.zeros(n_rows, np.uint8))


class SyntheticSource(ProfileSource):
    """Fast synthetic stripes (module docstring); deterministic per (seed, step, direction).

    Parameters
    ----------
    n_rows, width_px : int
    seed : int
    noise_px : float
        RMS stripe-centre noise, px.
    serial_number, device_name : str
    step_deg : float
        Head angle per motor step, degrees; ``sector_deg`` the mechanical limits.
    """

    def __init__(self, n_rows: int = 582, width_px: int = 752, *, seed: int = 0, noise_px: float = 0.2,
                 serial_number: str = "ULS100-SIM-0001", device_name: str = "uls100", step_deg: float = 0.018,
                 sector_deg: tuple = (-85.0, 85.0), zero_offset_deg: float = 0.0, max_steps_per_s: float = 2000.0):
        self.n_rows, self.width_px = int(n_rows), int(width_px)
        self.seed, self.noise_px = int(seed), float(noise_px)
        self.serial_number, self.device_name = serial_number, device_name
        self.step_deg, self.zero_offset_deg = float(step_deg), float(zero_offset_deg)
        self.sector_steps = (int(math.ceil((sector_deg[0] - zero_offset_deg) / step_deg - 1e-9)),
                             int(math.floor((sector_deg[1] - zero_offset_deg) / step_deg + 1e-9)))
        self.max_steps_per_s = float(max_steps_per_s)
        self.description = f"synthetic stripes ({noise_px} px noise, seed {seed})"

    @classmethod
    def for_device(cls, device, *, seed: int = 0, noise_px: float = 0.2) -> "SyntheticSource":
        """Synthetic stripes with a device profile's size, serial number and head."""
        h = device.head
        return cls(device.camera.height_px, device.camera.width_px, seed=seed, noise_px=noise_px,
                   serial_number=device.serial_number, device_name=device.name, step_deg=h.step_deg,
                   sector_deg=tuple(h.sector_deg), zero_offset_deg=h.zero_offset_deg, max_steps_per_s=h.max_steps_per_s)

    def profile(self, step, direction, *, exposure_us, threshold_dn, gain_db, laser_power_pct, laser_on):
        if not laser_on:
            return _empty_profile(step, direction, self.n_rows, exposure_us)
        rng = _key_rng(self.seed, step, direction)
        scale = 10 ** (gain_db / 20.0) * laser_power_pct / 100.0 * exposure_us / 4000.0
        r = synthetic_profile(rng, n_rows=self.n_rows, width_px=self.width_px, noise_px=self.noise_px,
                              peak_mean_dn=90.0 * scale, step=int(step), direction=int(direction),
                              exposure_us=float(exposure_us))
        low = r.peak_dn < threshold_dn
        if np.any(low & r.valid):
            q = np.where(low, 0, r.quality).astype(np.uint8)
            r = replace(r, u_px=np.where(low, 0.0, r.u_px), peak_dn=np.where(low, 0.0, r.peak_dn), quality=q)
        return r

    def image(self, step, direction, *, laser_on, exposure_us, gain_db, laser_power_pct):
        H, W = self.n_rows, self.width_px
        rng = _key_rng(self.seed, step, direction, 7)
        img = 4.0 + rng.normal(0.0, 1.0, (H, W))
        if laser_on:
            p = self.profile(step, direction, exposure_us=exposure_us, threshold_dn=1, gain_db=gain_db,
                             laser_power_pct=laser_power_pct, laser_on=True)
            u = np.arange(W)[None, :]
            g = np.exp(-0.5 * ((u - p.u_px[:, None]) / 1.2) ** 2) * p.peak_dn[:, None]
            img += np.where(p.valid[:, None], g, 0.0)
        return np.clip(np.round(img), 0, 255).astype(np.uint8)


class RenderedSource(ProfileSource):
    """Frames rendered by the virtual scanner, stripe detected onboard (module docstring).

    Parameters
    ----------
    device : ulscal.scanner.device.DeviceProfile
        The true device.
    scene : ulscal.sim.scene.Scene
        Surfaces in the body frame.
    water : ulscal.optics.water.Water, optional
        Default 10 °C, 35 PSU.
    water_type : str
        Optical water type (`ulscal.sim.water_types`).
    seed : int
        Noise and speckle seed: a profile is a function of (seed, step, direction, parameters).
    method : str
        Onboard sub-pixel estimator (`ulscal.laser.peaks.detect_stripe`); default the centre of
        gravity, the best under speckle (≈ 0.11 px at 1 m; docs/stripe_detectors.md).
    half_window_px : int
        Its half window (3).
    ambient_e : float
    truth_dir : path, optional
        Write the exact ground truth of every rendered profile to
        ``truth_dir/step_<step>_<+1|-1>.npz`` (``rows`` int, ``u_px`` px, ``p_body`` m, body frame).
    exposure_us : float, optional
        Default exposure; None: the shortest auto exposure over the head's sector (probed every
        10°), so the brightest surface of the scene does not clip.
    workers : int
        Processes that render a scan line's profiles ahead (`profiles`, `ulscal.sim.parallel`);
        1 renders in the calling thread. More than 1 needs ``scene_spec``, from which each
        worker builds the scene again (the profiles are the same bytes).
    scene_spec : str, optional
        The scene spec ``scene`` was made from (`ulscal.sim.scene.scene_from_spec`).
    """

    def __init__(self, device, scene, *, water=None, water_type: str = "clear", seed: int = 0,
                 method: str = "cog", half_window_px: int = 3, ambient_e: float = 40.0, truth_dir=None,
                 exposure_us: float | None = None, workers: int = 1, scene_spec: str | None = None):
        if int(workers) > 1 and scene_spec is None:
            raise ValueError("RenderedSource: workers > 1 needs the scene_spec the workers build the scene from")
        self.device = device
        self.scene = scene
        self.workers = int(workers)
        self.scene_spec = scene_spec
        self.water = water
        self.water_type = water_type
        self.seed = int(seed)
        self.method = method
        self.half_window_px = int(half_window_px)
        self.ambient_e = float(ambient_e)
        self.truth_dir = Path(truth_dir) if truth_dir is not None else None
        if self.truth_dir is not None:
            self.truth_dir.mkdir(parents=True, exist_ok=True)
        h = device.head
        self.n_rows, self.width_px = device.camera.height_px, device.camera.width_px
        self.serial_number, self.device_name = device.serial_number, device.name
        self.step_deg, self.zero_offset_deg = h.step_deg, h.zero_offset_deg
        self.sector_steps = (int(math.ceil((h.sector_deg[0] - h.zero_offset_deg) / h.step_deg - 1e-9)),
                             int(math.floor((h.sector_deg[1] - h.zero_offset_deg) / h.step_deg + 1e-9)))
        self.max_steps_per_s = h.max_steps_per_s
        self.max_dn = device.sensor.max_dn
        self._scanners: dict = {}
        self._vs = self._scanner(0.0, 100)
        if exposure_us is not None:
            self._exposure = float(exposure_us)
        else:
            # The firmware's exposure control: the shortest auto exposure over the head's sector
            # (probed every 10°), so that the brightest surface anywhere does not clip.
            probes = np.linspace(h.sector_deg[0], h.sector_deg[1], max(2, int(round((h.sector_deg[1] - h.sector_deg[0]) / 10.0)) + 1))
            self._exposure = float(min(self._vs.auto_exposure_us(float(a)) for a in probes))
        self.description = (f"rendered frames of {device.name} ({water_type} water), {method} detector "
                            f"(h = {half_window_px} px), seed {seed}")

    def _scanner(self, gain_db: float, laser_power_pct: int):
        """A `VirtualScanner` for the sensor gain and laser power in force (cached)."""
        from ulscal.sim.stripe import VirtualScanner

        key = (round(float(gain_db), 6), int(laser_power_pct))
        vs = self._scanners.get(key)
        if vs is None:
            dev = self.device
            if key != (0.0, 100):
                dev = dev.with_overrides({"sensor": {"gain_e_per_dn": dev.sensor.gain_e_per_dn / 10 ** (key[0] / 20)},
                                          "laser": {"power_w": dev.laser.power_w * key[1] / 100.0}})
            vs = VirtualScanner(dev, self.scene, water=self.water, water_type=self.water_type,
                                ambient_e=self.ambient_e, speckle_seed=self.seed)
            if len(self._scanners) > 4:
                self._scanners.clear()
            self._scanners[key] = vs
        return vs

    def default_exposure_us(self) -> float:
        return self._exposure

    def profile(self, step, direction, *, exposure_us, threshold_dn, gain_db, laser_power_pct, laser_on):
        from ulscal.laser.peaks import detect_stripe

        vs = self._scanner(gain_db, laser_power_pct)
        want_truth = self.truth_dir is not None and laser_on
        f = vs.render(int(step), int(direction), laser=laser_on, rng=_key_rng(self.seed, step, direction, 1),
                      exposure_us=float(exposure_us), ground_truth=want_truth)
        p = detect_stripe(f.image, black_level_dn=self.device.sensor.black_level_dn, method=self.method,
                          half_window_px=self.half_window_px, threshold_dn=float(threshold_dn),
                          saturation_dn=self.device.sensor.max_dn)
        if want_truth:
            self._write_truth(step, direction, f.gt)
        v = p.valid
        return ProfileRecord(0, int(step), int(direction), 0, float(exposure_us), np.where(v, p.u_px, 0.0),
                             np.where(v, p.peak_dn, 0.0), np.where(v, p.quality, 0).astype(np.uint8))

    def profiles(self, steps, direction: int, **params):
        if self.workers <= 1:
            yield from super().profiles(steps, direction, **params)
            return
        from ulscal.sim.parallel import run_ordered

        w = self.water
        spec = (self.device, self.scene_spec, None if w is None else (w.temperature_c, w.salinity_psu), self.water_type,
                self.seed, self.method, self.half_window_px, self.ambient_e,
                None if self.truth_dir is None else str(self.truth_dir), self._exposure)
        yield from run_ordered(_worker_profile, ((int(st), int(direction), params) for st in steps),
                               workers=self.workers, initializer=_worker_source, initargs=(spec,),
                               preload=["ulscal.sim.emulator"])

    def _write_truth(self, step, direction, gt) -> None:
        path = self.truth_dir / f"step_{int(step)}_{int(direction):+d}.npz"
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")      # worker processes never share one
        np.savez(tmp, rows=gt.rows, u_px=gt.u_px, p_body=gt.p_body, step=int(step), direction=int(direction))
        os.replace(tmp, path)

    def image(self, step, direction, *, laser_on, exposure_us, gain_db, laser_power_pct):
        vs = self._scanner(gain_db, laser_power_pct)
        f = vs.render(int(step), int(direction), laser=laser_on, rng=_key_rng(self.seed, step, direction, 2),
                      exposure_us=float(exposure_us), ground_truth=False)
        return f.image


_WORKER_SOURCE: list = []


def _worker_source(spec) -> None:
    """Process-pool initializer: this worker's `RenderedSource` (one process, no workers)."""
    from ulscal.optics.water import Water
    from ulscal.sim.scene import scene_from_spec

    dev, scene_spec, water, water_type, seed, method, h, ambient, truth_dir, exposure = spec
    sc, _ = scene_from_spec(scene_spec)
    _WORKER_SOURCE[:] = [RenderedSource(dev, sc, water=None if water is None else Water(*water), water_type=water_type,
                                        seed=seed, method=method, half_window_px=h, ambient_e=ambient,
                                        truth_dir=truth_dir, exposure_us=exposure)]


def _worker_profile(step: int, direction: int, params: dict) -> ProfileRecord:
    return _WORKER_SOURCE[0].profile(step, direction, **params)


def load_truth(truth_dir, scan_steps: dict) -> dict:
    """The exact truth a `RenderedSource` wrote for a scan: ``{(profile index, row): p_body (3,)}``.

    ``scan_steps`` is the capture header's ``notes["scan_steps"]`` (``first_step``,
    ``direction``, ``step_size_steps``, ``n_profiles``): profile ``i`` is the frame at step
    ``first_step + direction · step_size_steps · i``. Profiles without a truth file are skipped."""
    truth_dir = Path(truth_dir)
    truth: dict = {}
    d = int(scan_steps["direction"])
    for i in range(int(scan_steps["n_profiles"])):
        st = int(scan_steps["first_step"]) + d * int(scan_steps["step_size_steps"]) * i
        f = truth_dir / f"step_{st}_{d:+d}.npz"
        if f.exists():
            with np.load(f) as z:
                truth.update({(i, int(r)): p for r, p in zip(z["rows"], z["p_body"])})
    return truth


class CachedSource(ProfileSource):
    """A source behind a bounded LRU cache of profiles (keyed by step, direction and parameters).

    Parameters
    ----------
    source : ProfileSource
    max_profiles : int
        Cache size (≈ 10 kB per 582-row profile).
    """

    def __init__(self, source: ProfileSource, max_profiles: int = 4096):
        self.source = source
        self.max_profiles = int(max_profiles)
        self._cache: OrderedDict = OrderedDict()
        self._lock = threading.Lock()
        for k in ("n_rows", "width_px", "serial_number", "device_name", "step_deg", "sector_steps",
                  "zero_offset_deg", "max_steps_per_s", "max_dn"):
            setattr(self, k, getattr(source, k))
        self.description = f"{source.description} (cached, {max_profiles} profiles)"

    def default_exposure_us(self) -> float:
        return self.source.default_exposure_us()

    def profile(self, step, direction, **kw):
        key = (int(step), int(direction), *sorted(kw.items()))
        with self._lock:
            r = self._cache.get(key)
            if r is not None:
                self._cache.move_to_end(key)
                return r
        r = self.source.profile(step, direction, **kw)
        with self._lock:
            self._cache[key] = r
            while len(self._cache) > self.max_profiles:
                self._cache.popitem(last=False)
        return r

    def profiles(self, steps, direction, **kw):
        steps = [int(st) for st in steps]
        with self._lock:
            cached = {}
            for st in steps:
                key = (st, int(direction), *sorted(kw.items()))
                cached[st] = self._cache.get(key)
                if cached[st] is not None:
                    self._cache.move_to_end(key)
        fresh = self.source.profiles([st for st in steps if cached[st] is None], direction, **kw)
        try:
            for st in steps:
                r = cached[st]
                if r is None:
                    r = next(fresh)
                    key = (st, int(direction), *sorted(kw.items()))
                    with self._lock:
                        self._cache[key] = r
                        while len(self._cache) > self.max_profiles:
                            self._cache.popitem(last=False)
                yield r
        finally:
            fresh.close()

    def image(self, step, direction, **kw):
        return self.source.image(step, direction, **kw)

    def close(self) -> None:
        self.source.close()


# =============================================================================== links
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

    def fds(self) -> list:
        raise NotImplementedError

    def read(self, fd: int) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def cut(self, until: float) -> None:
        """The cable is cut until ``until`` (monotonic s)."""

    def poll_interval(self):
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

    def __init__(self):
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

    def fds(self) -> list:
        if self.host_present or time.monotonic() >= self._probe_at:
            return [self._master]
        return []

    def poll_interval(self):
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

    def fds(self) -> list:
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


# =============================================================================== the device
@dataclass
class _Scan:
    first: int
    steps: np.ndarray
    direction: int
    sent: int = 0                   # profile frames completed (or in progress)
    produced: int = 0
    stop: bool = False
    done_queued: bool = False
    reason: int = int(ScanEnd.COMPLETE)
    cancel: threading.Event = field(default_factory=threading.Event)
    q: queue.Queue | None = None
    thread: threading.Thread | None = None
    t_next: float = 0.0             # earliest time of the next profile (motion, frame rate)
    error: str | None = None


class EmulatedScanner:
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
        self._frng = np.random.default_rng([int(self.faults.seed) & 0xFFFFFFFF, 1])
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fault_fired: set = set()
        self.stats = {"frames_sent": 0, "bytes_sent": 0, "profiles_sent": 0, "replays": 0, "naks": 0,
                      "commands": {}, "retries_from_cache": 0, "rx_bad_frames": 0, "bits_flipped": 0,
                      "bytes_dropped": 0, "garbage_bytes": 0, "late_replies": 0, "disconnects": 0,
                      "power_cuts": 0, "scans": 0, "bytes_received": 0}
        self.stored_calibration: bytes | None = None
        self._power_on(first=True)

    # ------------------------------------------------------------------ power
    def _power_on(self, *, first: bool) -> None:
        c, s = self.config, self.source
        self.state = DeviceState.BOOT
        self.homed = False
        self.head_step = int(c.boot_step)
        self.last_direction = 1
        self.laser_on = False
        self.error_flags = ErrorFlag.NOT_HOMED | (ErrorFlag(0) if first else ErrorFlag.BROWNOUT)
        self.address = int(c.address)
        self.baud = int(c.baud)
        self._baud_fallback = None
        lo, hi = s.sector_steps
        self.params = {"address": self.address, "baud": self.baud, "sector_start_step": lo, "sector_end_step": hi,
                       "step_size_steps": 5, "exposure_us": int(round(s.default_exposure_us() / 10.0) * 10),
                       "gain_db": 0.0, "laser_power_pct": 100, "threshold_dn": 10}
        self.tx_seq = 0
        self.sync_next = True
        self.cache = None                       # (cmd seq, cmd id, reply name, fields, reply seq, flags)
        self.held: OrderedDict = OrderedDict()  # index -> profile blob
        self.scan: _Scan | None = None
        self.next_profile_index = 0
        self.rx = MessageDecoder(address=self.address)
        self.replies: deque = deque()           # (due time, wire bytes)
        self._cur = None                        # frame in transmission: [bytes, offset, kind]
        self._t_line = time.monotonic()
        self._link_down_until = 0.0
        self._motion_end = None
        self._motion_target = None
        self._image = None
        self._image_id = 0
        self._staging: dict = {}
        self._boot_t = time.monotonic()
        self._pending_address = None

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

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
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
            t = max(0.0, self._t_line - now) if self.config.pace else 0.0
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

    def _advance(self, now: float) -> None:
        if self._motion_end is not None and now >= self._motion_end:
            self._motion_end = None
            if self.state == DeviceState.HOMING:
                self.head_step = 0
                self.homed = True
                self.error_flags &= ~ErrorFlag.NOT_HOMED
            elif self._motion_target is not None:
                self.head_step = self._motion_target
            if self.state in (DeviceState.MOVING, DeviceState.HOMING):
                self.state = DeviceState.IDLE
        if self._baud_fallback is not None and now >= self._baud_fallback[1]:
            self.baud = self._baud_fallback[0]
            self.params["baud"] = self.baud
            self._baud_fallback = None

    # ------------------------------------------------------------------ output
    def _encode(self, name: str, fields: dict, flags: int = 0, seq: int | None = None) -> tuple:
        if seq is None:
            seq = self.tx_seq
            self.tx_seq = (self.tx_seq + 1) % 65536
            if self.sync_next:
                flags |= int(FrameFlag.SYNC)
                self.sync_next = False
        return seq, flags, encode_message(name, fields, seq=seq, src=self.address, dst=HOST_ADDRESS, flags=flags)

    def _queue_reply(self, cmd_seq: int, cmd_id: int, name: str, fields: dict, flags: int = 0,
                     cache: bool = True) -> None:
        seq, flags, wire = self._encode(name, fields, flags)
        if cache:
            self.cache = (cmd_seq, cmd_id, name, fields, seq, flags)
        self._enqueue(wire)

    def _enqueue(self, wire: bytes) -> None:
        due = time.monotonic()
        f = self.faults
        if f.late_rate and self._frng.random() < f.late_rate:
            due += f.late_s
            self.stats["late_replies"] += 1
        self.replies.append((due, wire))

    def _next_frame(self, now: float):
        """The next frame to transmit: a due reply first, then the stream (None: nothing)."""
        if self.replies:
            for k, (due, wire) in enumerate(self.replies):
                if due <= now:
                    del self.replies[k]
                    return wire, "reply"
        sc = self.scan
        if sc is None or self.state != DeviceState.SCANNING:
            return None
        if (sc.stop or sc.sent >= sc.steps.size or sc.error) and not sc.done_queued:
            return self._finish_scan()
        if sc.stop or now < sc.t_next:
            return None
        try:
            item = sc.q.get_nowait()
        except queue.Empty:
            return None
        if isinstance(item, BaseException):
            sc.error = f"{type(item).__name__}: {item}"
            return self._send_error(item)
        k, rec = item
        index = sc.first + k
        f = self.faults
        if f.power_cut_at_profile == index and "power" not in self._fault_fired:
            self._fault_fired.add("power")
            self._power_cut(f.power_cut_s)
            return None
        if f.disconnect_at_profile == index and "disconnect" not in self._fault_fired:
            self._fault_fired.add("disconnect")
            self.stats["disconnects"] += 1
            self._link_down_until = now + f.disconnect_s
            self.link.cut(self._link_down_until)
        rec = replace(rec, index=index, timestamp_us=self._timestamp_us(rec.step, rec.direction))
        blob = encode_profile(rec)
        if self.config.max_held_profiles:
            self.held.pop(index, None)
            self.held[index] = blob
            while len(self.held) > self.config.max_held_profiles:
                self.held.popitem(last=False)
        sc.sent += 1
        self.next_profile_index = sc.first + sc.sent
        self.head_step = int(rec.step)
        self.last_direction = int(rec.direction)
        self.stats["profiles_sent"] += 1
        gap = abs(int(self.params["step_size_steps"])) / self._speed()
        if self.config.frame_rate_hz:
            gap = max(gap, 1.0 / self.config.frame_rate_hz)
        sc.t_next = now + gap
        _, _, wire = self._encode("profile", {"profile": rec})
        return wire, "profile"

    def _send_error(self, exc) -> tuple:
        self.error_flags |= ErrorFlag.SENSOR_FAULT
        _, _, wire = self._encode("error", {"error_code": int(ErrorCode.HARDWARE_FAULT),
                                            "error_flags": int(self.error_flags),
                                            "detail": f"profile source failed: {exc}"[:200]})
        return wire, "error"

    def _finish_scan(self) -> tuple:
        sc = self.scan
        sc.done_queued = True
        reason = ScanEnd.FAULT if sc.error else (ScanEnd.STOPPED if sc.stop and sc.sent < sc.steps.size
                                                 else ScanEnd.COMPLETE)
        self._stop_producer()
        self.state = DeviceState.IDLE
        _, _, wire = self._encode("scan_done", {"first_profile_index": sc.first, "n_profiles": sc.sent,
                                                "reason": int(reason), "error_flags": int(self.error_flags)})
        self.scan = None
        return wire, "scan_done"

    def _timestamp_us(self, step: int, direction: int) -> int:
        if self.config.clock == "real":
            return int((time.monotonic() - self._boot_t) * 1e6)
        lo, hi = self.source.sector_steps
        origin = lo if direction > 0 else hi
        return _CLOCK_EPOCH_US + _CLOCK_US_PER_STEP * abs(int(step) - origin)

    def _transmit(self, now: float) -> None:
        c = self.config
        while True:
            if self._cur is None:
                nxt = self._next_frame(now)
                if nxt is None:
                    return
                wire, kind = nxt
                f = self.faults
                if f.garbage_rate and self._frng.random() < f.garbage_rate:
                    n = int(self._frng.integers(1, f.garbage_max_bytes + 1))
                    wire = self._frng.integers(0, 256, n, dtype=np.uint8).tobytes() + wire
                    self.stats["garbage_bytes"] += n
                self._cur = [wire, 0, kind]
                self.stats["frames_sent"] += 1
            if c.pace and now < self._t_line:
                return
            wire, off, kind = self._cur
            n = len(wire) - off if not c.pace else max(16, int(self.baud / 10 * 0.01))
            chunk = wire[off:off + n]
            self._emit(chunk, now)
            self._cur[1] = off + len(chunk)
            if c.pace:
                self._t_line = max(self._t_line, now - 0.02) + wire_time_s(len(chunk), self.baud)
            if self._cur[1] >= len(wire):
                self._cur = None
                if c.pace:
                    self._t_line += _LISTEN_S
                if self._pending_address is not None and kind == "reply":
                    self.address = self._pending_address
                    self.rx.frames.address = self.address
                    self._pending_address = None
            now = time.monotonic()

    def _emit(self, data: bytes, now: float) -> None:
        self.stats["bytes_sent"] += len(data)
        if now < self._link_down_until:
            return
        data = self._corrupt(data)
        if data:
            self.link.send(data)

    def _corrupt(self, data: bytes) -> bytes:
        f = self.faults
        if not (f.bit_flip_rate or f.drop_rate) or not data:
            return data
        a = np.frombuffer(data, dtype=np.uint8).copy()
        if f.bit_flip_rate:
            hit = np.flatnonzero(self._frng.random(a.size) < f.bit_flip_rate)
            if hit.size:
                a[hit] ^= (1 << self._frng.integers(0, 8, hit.size)).astype(np.uint8)
                self.stats["bits_flipped"] += int(hit.size)
        if f.drop_rate:
            keep = self._frng.random(a.size) >= f.drop_rate
            self.stats["bytes_dropped"] += int(a.size - keep.sum())
            a = a[keep]
        return a.tobytes()

    # ------------------------------------------------------------------ input
    def _receive(self, data: bytes) -> None:
        now = time.monotonic()
        if now < self._link_down_until:
            return                                  # cable cut / powered off: the bytes are gone
        self.stats["bytes_received"] += len(data)
        data = self._corrupt(data)
        for item in self.rx.feed(data):
            if isinstance(item, BadFrame):
                self._bad_frame(item)
            else:
                self._command(item)

    def _bad_frame(self, b: BadFrame) -> None:
        self.stats["rx_bad_frames"] += 1
        self.error_flags |= ErrorFlag.RX_ERRORS
        fr = b.frame
        if fr is None or fr.dst != self.address or fr.src != HOST_ADDRESS:
            return                                  # never answer a frame whose header cannot be trusted
        if b.kind is BadFrameKind.BAD_VERSION:
            if fr.msg_id == message_spec("identify").msg_id:
                self._queue_reply(fr.seq, fr.msg_id, "identify_reply", self._identify_fields(fr.seq), cache=False)
            else:
                self._nak(fr.seq, fr.msg_id, ErrorCode.VERSION_MISMATCH,
                          f"this device speaks protocol {PROTOCOL_MAJOR}.{PROTOCOL_MINOR}, the frame "
                          f"{fr.version >> 4}.{fr.version & 15}")
        elif b.kind is BadFrameKind.UNKNOWN_MESSAGE:
            self._nak(fr.seq, fr.msg_id, ErrorCode.UNKNOWN_MESSAGE, f"message id 0x{fr.msg_id:02X} is not a command")
        elif b.kind is BadFrameKind.BAD_BODY:
            self._nak(fr.seq, fr.msg_id, ErrorCode.BAD_BODY, b.detail[:200])

    def _nak(self, seq: int, msg_id: int, code: ErrorCode, detail: str) -> None:
        self.stats["naks"] += 1
        self._queue_reply(seq, msg_id, "nak", {"request_seq": seq, "request_id": msg_id, "error_code": int(code),
                                                "detail": detail[:255]})

    def _identify_fields(self, seq: int) -> dict:
        s = self.source
        return {"request_seq": seq, "protocol_major": PROTOCOL_MAJOR, "protocol_minor": PROTOCOL_MINOR,
                "serial_number": self.serial_number, "firmware_version": self.config.firmware_version,
                "device_profile": s.device_name, "image_width_px": s.width_px,
                "image_height_px": s.n_rows, "step_deg": float(s.step_deg),
                "max_held_profiles": int(self.config.max_held_profiles),
                "max_chunk_bytes": int(self.config.max_chunk_bytes),
                "sector_min_step": int(s.sector_steps[0]), "sector_max_step": int(s.sector_steps[1])}

    def _speed(self) -> float:
        return float(self.config.motion_steps_per_s or self.source.max_steps_per_s)

    def _command(self, m: Message) -> None:
        if self._baud_fallback is not None:
            self._baud_fallback = None               # a valid frame at the new rate
        spec = message_spec(m.msg_id)
        if not spec.from_host:
            return
        broadcast = m.dst == BROADCAST_ADDRESS
        if broadcast:
            if spec.broadcast:
                self._execute(m, reply=False)
            return
        if m.flags & FrameFlag.SYNC:
            self.cache = None                        # a new host session: nothing of it was executed yet
        elif (m.flags & FrameFlag.RETRY) and self.cache is not None and self.cache[:2] == (m.seq, m.msg_id):
            _, _, name, fields, seq, flags = self.cache
            self.stats["retries_from_cache"] += 1
            _, _, wire = self._encode(name, fields, flags | int(FrameFlag.RETRY), seq=seq)
            self._enqueue(wire)
            return
        self._execute(m, reply=True)

    def _execute(self, m: Message, *, reply: bool) -> None:
        name = m.name
        cmds = self.stats["commands"]
        cmds[name] = cmds.get(name, 0) + 1
        spec = message_spec(name)
        seq, mid = m.seq, m.msg_id

        def nak(code, detail):
            if reply:
                self._nak(seq, mid, code, detail)

        def ack():
            if reply:
                self._queue_reply(seq, mid, "ack", {"request_seq": seq, "request_id": mid})

        if self.state == DeviceState.SCANNING and not spec.while_scanning:
            return nak(ErrorCode.BUSY, f"{name} is not accepted while scanning (stop_scan first)")
        handler = getattr(self, f"_cmd_{name}")
        handler(m, seq, mid, reply, ack, nak)

    # ------------------------------------------------------------------ commands
    def _cmd_identify(self, m, seq, mid, reply, ack, nak):
        self._queue_reply(seq, mid, "identify_reply", self._identify_fields(seq))

    def _params_reply(self, seq, mid):
        self._queue_reply(seq, mid, "params", {"request_seq": seq, **self.params})

    def _cmd_get_params(self, m, seq, mid, reply, ack, nak):
        self._params_reply(seq, mid)

    def _cmd_set_params(self, m, seq, mid, reply, ack, nak):
        p = dict(m.fields)
        p.pop("request_seq", None)
        lo, hi = self.source.sector_steps
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"set_params while {self.state.name}")
        checks = [("address", DEVICE_ADDRESS_MIN <= p["address"] <= DEVICE_ADDRESS_MAX,
                   f"{DEVICE_ADDRESS_MIN}..{DEVICE_ADDRESS_MAX}"),
                  ("baud", p["baud"] in SUPPORTED_BAUDS, f"one of {SUPPORTED_BAUDS}"),
                  ("sector_start_step", lo <= p["sector_start_step"] <= hi, f"the mechanical sector {lo}..{hi}"),
                  ("sector_end_step", lo <= p["sector_end_step"] <= hi, f"the mechanical sector {lo}..{hi}"),
                  ("step_size_steps", p["step_size_steps"] >= 1, "≥ 1"),
                  ("exposure_us", 10 <= p["exposure_us"] <= 1_000_000, "10..1000000 µs"),
                  ("gain_db", 0.0 <= p["gain_db"] <= 24.0, "0..24 dB"),
                  ("laser_power_pct", 0 <= p["laser_power_pct"] <= 100, "0..100 %"),
                  ("threshold_dn", 1 <= p["threshold_dn"] <= self.source.max_dn, f"1..{self.source.max_dn} DN")]
        for key, ok, rng in checks:
            if not ok:
                return nak(ErrorCode.BAD_VALUE, f"{key} = {p[key]} is outside {rng}")
        p["exposure_us"] = int(round(p["exposure_us"] / 10.0) * 10)     # the sensor clock: 10 µs
        old_baud = self.baud
        self.params = p
        self._params_reply(seq, mid)
        if p["baud"] != old_baud:
            self.baud = p["baud"]
            self._baud_fallback = (old_baud, time.monotonic() + _BAUD_FALLBACK_S)
        if p["address"] != self.address:
            self._pending_address = p["address"]

    def _cmd_laser(self, m, seq, mid, reply, ack, nak):
        self.laser_on = bool(m["on"])
        ack()

    def _cmd_move_to_step(self, m, seq, mid, reply, ack, nak):
        lo, hi = self.source.sector_steps
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        if not self.homed:
            return nak(ErrorCode.NOT_HOMED, "home the head first")
        target = int(m["step"])
        if not lo <= target <= hi:
            return nak(ErrorCode.BAD_VALUE, f"step = {target} is outside the mechanical sector {lo}..{hi}")
        ack()
        self.last_direction = 1 if target >= self.head_step else -1
        self._start_motion(DeviceState.MOVING, target)

    def _start_motion(self, state, target) -> None:
        self.state = state
        self._motion_target = target
        self._motion_end = time.monotonic() + abs(target - self.head_step) / self._speed()

    def _cmd_home(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        ack()
        self.last_direction = 1 if self.head_step <= 0 else -1
        self._start_motion(DeviceState.HOMING, 0)

    def _cmd_start_scan(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING, DeviceState.CAPTURING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        if not self.homed:
            return nak(ErrorCode.NOT_HOMED, "home the head before scanning")
        p = self.params
        a, b, inc = p["sector_start_step"], p["sector_end_step"], p["step_size_steps"]
        d = 1 if b >= a else -1
        steps = np.arange(a, b + d, d * inc, dtype=np.int64)
        ack()
        first = int(m["first_profile_index"])
        sc = _Scan(first, steps, d)
        # take-up: back off and approach the first step in the scan direction
        take_up = abs(self.head_step - (a - d * 20)) + 20
        sc.t_next = time.monotonic() + take_up / self._speed()
        self.scan = sc
        self.state = DeviceState.SCANNING
        self.next_profile_index = first
        self.stats["scans"] += 1
        self._start_producer(sc)

    def _cmd_stop_scan(self, m, seq, mid, reply, ack, nak):
        ack()
        if self.scan is not None and self.state == DeviceState.SCANNING:
            self.scan.stop = True
            self._stop_producer()
            self._wake()

    def _cmd_get_status(self, m, seq, mid, reply, ack, nak):
        held = self.held
        flags = self.error_flags
        self._queue_reply(seq, mid, "status", {
            "request_seq": seq, "state": int(self.state), "head_step": int(self.head_step),
            "temperature_c": 21.5 + 0.01 * (self.stats["profiles_sent"] % 100), "error_flags": int(flags),
            "laser_on": self.laser_on, "next_profile_index": int(self.next_profile_index),
            "held_first_index": int(min(held)) if held else 0, "held_count": len(held)})
        self.error_flags = ErrorFlag.NOT_HOMED if not self.homed else ErrorFlag(0)    # latched flags cleared

    def _cmd_capture_image(self, m, seq, mid, reply, ack, nak):
        if self.state in (DeviceState.MOVING, DeviceState.HOMING):
            return nak(ErrorCode.BUSY, f"the head is {self.state.name}")
        exp = int(m["exposure_us"]) or int(self.params["exposure_us"])
        p = self.params
        img = self.source.image(self.head_step, self.last_direction, laser_on=bool(m["laser_on"]), exposure_us=exp,
                                gain_db=p["gain_db"], laser_power_pct=p["laser_power_pct"])
        img = np.ascontiguousarray(img)
        bpp = 2 if img.dtype.itemsize == 2 else 1
        data = img.astype("<u2" if bpp == 2 else np.uint8).tobytes()
        cb = self.config.max_chunk_bytes
        self._image_id = (self._image_id + 1) % 65536
        self._image = (self._image_id, data, cb)
        H, W = img.shape
        self._queue_reply(seq, mid, "image_info", {
            "request_seq": seq, "image_id": self._image_id, "width_px": W, "height_px": H, "bytes_per_pixel": bpp,
            "chunk_bytes": cb, "n_chunks": -(-len(data) // cb), "image_crc32": zlib.crc32(data),
            "step": int(self.head_step), "direction": int(self.last_direction),
            "timestamp_us": self._timestamp_us(self.head_step, self.last_direction), "exposure_us": float(exp),
            "laser_on": bool(m["laser_on"])})

    def _cmd_get_image_chunk(self, m, seq, mid, reply, ack, nak):
        if self._image is None or m["image_id"] != self._image[0]:
            return nak(ErrorCode.BAD_CHUNK, f"image_id {m['image_id']} is not the held image "
                                            f"({self._image[0] if self._image else 'none'})")
        iid, data, cb = self._image
        n = -(-len(data) // cb)
        k = int(m["chunk"])
        if not 0 <= k < n:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} is outside 0..{n - 1}")
        self._queue_reply(seq, mid, "image_chunk", {"request_seq": seq, "image_id": iid, "chunk": k, "n_chunks": n,
                                                    "data": data[k * cb:(k + 1) * cb]})

    def _cmd_cal_write(self, m, seq, mid, reply, ack, nak):
        k, n, total, data = int(m["chunk"]), int(m["n_chunks"]), int(m["total_bytes"]), m["data"]
        cb = self.config.max_chunk_bytes
        if n < 1 or not 0 <= k < n or total > n * cb or total <= (n - 1) * cb:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} of {n} for {total} bytes does not fit {cb}-byte chunks")
        want = cb if k < n - 1 else total - (n - 1) * cb
        if len(data) != want:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} has {len(data)} bytes; {want} expected")
        if k == 0 or self._staging.get("n") != n or self._staging.get("total") != total:
            self._staging = {"n": n, "total": total, "chunks": {}}
        self._staging["chunks"][k] = bytes(data)
        ack()

    def _cmd_cal_commit(self, m, seq, mid, reply, ack, nak):
        st = self._staging
        total, crc = int(m["total_bytes"]), int(m["crc32"])
        if not st or len(st["chunks"]) != st["n"] or st["total"] != total:
            have = len(st.get("chunks", {})) if st else 0
            return nak(ErrorCode.BAD_CHUNK, f"staging holds {have} of {st.get('n', 0) if st else 0} chunks for "
                                            f"{st.get('total', 0) if st else 0} bytes; commit asked for {total}")
        data = b"".join(st["chunks"][k] for k in range(st["n"]))
        if zlib.crc32(data) != crc:
            return nak(ErrorCode.CAL_CRC_MISMATCH, f"CRC-32 of the staged file is 0x{zlib.crc32(data):08x}, "
                                                   f"not 0x{crc:08x}")
        self.stored_calibration = data
        self._staging = {}
        ack()

    def _cmd_cal_read_info(self, m, seq, mid, reply, ack, nak):
        data = self.stored_calibration
        if data is None:
            return nak(ErrorCode.NO_CALIBRATION, "no calibration file is stored")
        cb = self.config.max_chunk_bytes
        self._queue_reply(seq, mid, "cal_info", {"request_seq": seq, "total_bytes": len(data),
                                                 "crc32": zlib.crc32(data), "chunk_bytes": cb,
                                                 "n_chunks": max(1, -(-len(data) // cb))})

    def _cmd_cal_read(self, m, seq, mid, reply, ack, nak):
        data = self.stored_calibration
        if data is None:
            return nak(ErrorCode.NO_CALIBRATION, "no calibration file is stored")
        cb = self.config.max_chunk_bytes
        n = max(1, -(-len(data) // cb))
        k = int(m["chunk"])
        if not 0 <= k < n:
            return nak(ErrorCode.BAD_CHUNK, f"chunk {k} is outside 0..{n - 1}")
        self._queue_reply(seq, mid, "cal_chunk", {"request_seq": seq, "chunk": k, "n_chunks": n,
                                                  "data": data[k * cb:(k + 1) * cb]})

    def _cmd_retransmit_profile(self, m, seq, mid, reply, ack, nak):
        idx = int(m["profile_index"])
        blob = self.held.get(idx)
        if blob is None:
            held = self.held
            rng = f"{min(held)}..{max(held)} ({len(held)} profiles)" if held else "none"
            return nak(ErrorCode.PROFILE_NOT_HELD, f"profile {idx} is not held; held: {rng}")
        self.stats["replays"] += 1
        self._queue_reply(seq, mid, "profile", {"profile": decode_profile(blob)}, flags=int(FrameFlag.REPLAY))

    # ------------------------------------------------------------------ the profile producer
    def _start_producer(self, sc: _Scan) -> None:
        sc.q = queue.Queue(maxsize=max(1, int(self.config.prefetch)))
        p = dict(self.params)
        laser = self.laser_on
        src = self.source

        def work():
            line = src.profiles(sc.steps, sc.direction, exposure_us=float(p["exposure_us"]),
                                threshold_dn=float(p["threshold_dn"]), gain_db=float(p["gain_db"]),
                                laser_power_pct=int(p["laser_power_pct"]), laser_on=laser)
            try:
                for k in range(sc.steps.size):
                    if sc.cancel.is_set():
                        return
                    rec = next(line)
                    while not sc.cancel.is_set():
                        try:
                            sc.q.put((k, rec), timeout=0.2)
                            break
                        except queue.Full:
                            continue
                    self._wake()
            except Exception as e:  # noqa: BLE001 - reported to the host as a device fault
                sc.q.put(e)
                self._wake()
            finally:
                line.close()

        sc.thread = threading.Thread(target=work, name="ulscal-emulator-source", daemon=True)
        sc.thread.start()

    def _stop_producer(self) -> None:
        sc = self.scan
        if sc is not None and sc.thread is not None:
            sc.cancel.set()
            if sc.thread is not threading.current_thread():
                sc.thread.join(5.0)
            sc.thread = None

