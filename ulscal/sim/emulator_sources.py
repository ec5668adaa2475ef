"""Profile sources of the firmware emulator (`ulscal.sim.emulator`): what the emulated head sees
and its onboard stripe detector finds.

- `ProfileSource` — the interface (the device's sensor, head sector and detector output);
- `SyntheticSource` — fast synthetic stripes (`ulscal.protocol.testing.synthetic_profile`);
- `RenderedSource` — frames rendered by the virtual scanner (`ulscal.sim.stripe`), stripe
  detected as the head's DSP does, optionally in ``workers`` processes (`ulscal.sim.parallel`:
  the workers unpickle `_worker_source` / `_worker_profile` of this module by name);
- `CachedSource` — any source behind a bounded LRU cache;
- `load_truth` — the exact truth a `RenderedSource` wrote for a scan.

Every source is deterministic per (seed, step, direction) and device parameters (`_key_rng`).
The names are importable from `ulscal.sim.emulator` as well.
"""

from __future__ import annotations

import math
import os
import threading
from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.protocol.profile import ProfileRecord
from ulscal.protocol.testing import synthetic_profile

if TYPE_CHECKING:
    from collections.abc import Generator, Iterable

    from _typeshed import StrPath

    from ulscal.optics.water import Water
    from ulscal.scanner.device import DeviceProfile
    from ulscal.sim.scene import Scene
    from ulscal.sim.stripe import StripeGroundTruth, VirtualScanner

__all__ = ["ProfileSource", "SyntheticSource", "RenderedSource", "CachedSource", "load_truth"]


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
    sector_steps: tuple[int, int] = (-4699, 4699)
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

    def profiles(self, steps: Iterable[int], direction: int, **params: Any) -> Generator[ProfileRecord, None, None]:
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


def _empty_profile(step: int, direction: int, n_rows: int, exposure_us: float) -> ProfileRecord:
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
                 sector_deg: tuple[float, float] = (-85.0, 85.0), zero_offset_deg: float = 0.0, max_steps_per_s: float = 2000.0):
        self.n_rows, self.width_px = int(n_rows), int(width_px)
        self.seed, self.noise_px = int(seed), float(noise_px)
        self.serial_number, self.device_name = serial_number, device_name
        self.step_deg, self.zero_offset_deg = float(step_deg), float(zero_offset_deg)
        self.sector_steps = (int(math.ceil((sector_deg[0] - zero_offset_deg) / step_deg - 1e-9)),
                             int(math.floor((sector_deg[1] - zero_offset_deg) / step_deg + 1e-9)))
        self.max_steps_per_s = float(max_steps_per_s)
        self.description = f"synthetic stripes ({noise_px} px noise, seed {seed})"

    @classmethod
    def for_device(cls, device: DeviceProfile, *, seed: int = 0, noise_px: float = 0.2) -> "SyntheticSource":
        """Synthetic stripes with a device profile's size, serial number and head."""
        h = device.head
        return cls(device.camera.height_px, device.camera.width_px, seed=seed, noise_px=noise_px,
                   serial_number=device.serial_number, device_name=device.name, step_deg=h.step_deg,
                   sector_deg=tuple(h.sector_deg), zero_offset_deg=h.zero_offset_deg, max_steps_per_s=h.max_steps_per_s)

    def profile(self, step: int, direction: int, *, exposure_us: float, threshold_dn: float, gain_db: float,
                laser_power_pct: int, laser_on: bool) -> ProfileRecord:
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

    def image(self, step: int, direction: int, *, laser_on: bool, exposure_us: float, gain_db: float,
              laser_power_pct: int) -> np.ndarray:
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

    def __init__(self, device: DeviceProfile, scene: Scene, *, water: Water | None = None, water_type: str = "clear",
                 seed: int = 0, method: str = "cog", half_window_px: int = 3, ambient_e: float = 40.0,
                 truth_dir: StrPath | None = None,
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
        self._scanners: dict[tuple[float, int], VirtualScanner] = {}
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

    def _scanner(self, gain_db: float, laser_power_pct: int) -> VirtualScanner:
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

    def profile(self, step: int, direction: int, *, exposure_us: float, threshold_dn: float, gain_db: float,
                laser_power_pct: int, laser_on: bool) -> ProfileRecord:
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
        assert p.quality is not None            # StripeProfile.__post_init__ sets it
        return ProfileRecord(0, int(step), int(direction), 0, float(exposure_us), np.where(v, p.u_px, 0.0),
                             np.where(v, p.peak_dn, 0.0), np.where(v, p.quality, 0).astype(np.uint8))

    def profiles(self, steps: Iterable[int], direction: int, **params: Any) -> Generator[ProfileRecord, None, None]:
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
                               preload=["ulscal.sim.emulator_sources"])

    def _write_truth(self, step: int, direction: int, gt: StripeGroundTruth) -> None:
        assert self.truth_dir is not None       # profile() writes truth only when truth_dir is set
        path = self.truth_dir / f"step_{int(step)}_{int(direction):+d}.npz"
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")      # worker processes never share one
        np.savez(tmp, rows=gt.rows, u_px=gt.u_px, p_body=gt.p_body, step=int(step), direction=int(direction))
        os.replace(tmp, path)

    def image(self, step: int, direction: int, *, laser_on: bool, exposure_us: float, gain_db: float,
              laser_power_pct: int) -> np.ndarray:
        vs = self._scanner(gain_db, laser_power_pct)
        f = vs.render(int(step), int(direction), laser=laser_on, rng=_key_rng(self.seed, step, direction, 2),
                      exposure_us=float(exposure_us), ground_truth=False)
        return f.image


_WORKER_SOURCE: list[RenderedSource] = []


def _worker_source(spec: tuple[Any, ...]) -> None:
    """Process-pool initializer: this worker's `RenderedSource` (one process, no workers)."""
    from ulscal.optics.water import Water
    from ulscal.sim.scene import scene_from_spec

    dev, scene_spec, water, water_type, seed, method, h, ambient, truth_dir, exposure = spec
    sc, _ = scene_from_spec(scene_spec)
    _WORKER_SOURCE[:] = [RenderedSource(dev, sc, water=None if water is None else Water(*water), water_type=water_type,
                                        seed=seed, method=method, half_window_px=h, ambient_e=ambient,
                                        truth_dir=truth_dir, exposure_us=exposure)]


def _worker_profile(step: int, direction: int, params: dict[str, Any]) -> ProfileRecord:
    return _WORKER_SOURCE[0].profile(step, direction, **params)


def load_truth(truth_dir: StrPath, scan_steps: dict[str, Any]) -> dict[tuple[int, int], np.ndarray]:
    """The exact truth a `RenderedSource` wrote for a scan: ``{(profile index, row): p_body (3,)}``.

    ``scan_steps`` is the capture header's ``notes["scan_steps"]`` (``first_step``,
    ``direction``, ``step_size_steps``, ``n_profiles``): profile ``i`` is the frame at step
    ``first_step + direction · step_size_steps · i``. Profiles without a truth file are skipped."""
    truth_dir = Path(truth_dir)
    truth: dict[tuple[int, int], np.ndarray] = {}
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
        self._cache: OrderedDict[tuple[Any, ...], ProfileRecord] = OrderedDict()
        self._lock = threading.Lock()
        for k in ("n_rows", "width_px", "serial_number", "device_name", "step_deg", "sector_steps",
                  "zero_offset_deg", "max_steps_per_s", "max_dn"):
            setattr(self, k, getattr(source, k))
        self.description = f"{source.description} (cached, {max_profiles} profiles)"

    def default_exposure_us(self) -> float:
        return self.source.default_exposure_us()

    def profile(self, step: int, direction: int, **kw: Any) -> ProfileRecord:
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

    def profiles(self, steps: Iterable[int], direction: int, **kw: Any) -> Generator[ProfileRecord, None, None]:
        steps = [int(st) for st in steps]
        with self._lock:
            cached: dict[int, ProfileRecord | None] = {}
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

    def image(self, step: int, direction: int, **kw: Any) -> np.ndarray:
        return self.source.image(step, direction, **kw)

    def close(self) -> None:
        self.source.close()
