"""Fault injection of the firmware emulator (`ulscal.sim.emulator`): `FaultInjector` applies a
`ulscal.sim.faults.FaultConfig` (the settings and their CLI grammar live there, free of heavy
imports).

One random stream, seeded by ``FaultConfig.seed``, drawn in the order the device meets the
faults: late replies as they are queued, garbage bursts as a frame starts, bit flips and
dropped bytes on every chunk in both directions; the disconnect and the power cut fire once,
when the scan reaches their profile index. So a run is deterministic for its seed and the
order of its frames. The injector decides and counts (``stats``); the device applies what it
decides (`ulscal.sim.emulator.EmulatedScanner`).
"""

from __future__ import annotations

import numpy as np

from ulscal.sim.faults import FaultConfig

__all__ = ["FaultInjector"]


class FaultInjector:
    """The faults of a `FaultConfig`, drawn from its seed.

    Parameters
    ----------
    config : FaultConfig
    stats : dict
        The device's counters; ``late_replies``, ``garbage_bytes``, ``bits_flipped`` and
        ``bytes_dropped`` are counted here.
    """

    def __init__(self, config: FaultConfig, stats: dict):
        self.config = config
        self.stats = stats
        self._rng = np.random.default_rng([int(config.seed) & 0xFFFFFFFF, 1])
        self._fired: set = set()

    def reply_delay_s(self) -> float:
        """How late a reply being queued goes out (0: on time)."""
        f = self.config
        if f.late_rate and self._rng.random() < f.late_rate:
            self.stats["late_replies"] += 1
            return f.late_s
        return 0.0

    def garbage(self, wire: bytes) -> bytes:
        """A frame about to be sent, maybe behind a burst of random bytes."""
        f = self.config
        if f.garbage_rate and self._rng.random() < f.garbage_rate:
            n = int(self._rng.integers(1, f.garbage_max_bytes + 1))
            wire = self._rng.integers(0, 256, n, dtype=np.uint8).tobytes() + wire
            self.stats["garbage_bytes"] += n
        return wire

    def corrupt(self, data: bytes) -> bytes:
        """Bytes on the line (either direction) with bits flipped and bytes dropped."""
        f = self.config
        if not (f.bit_flip_rate or f.drop_rate) or not data:
            return data
        a = np.frombuffer(data, dtype=np.uint8).copy()
        if f.bit_flip_rate:
            hit = np.flatnonzero(self._rng.random(a.size) < f.bit_flip_rate)
            if hit.size:
                a[hit] ^= (1 << self._rng.integers(0, 8, hit.size)).astype(np.uint8)
                self.stats["bits_flipped"] += int(hit.size)
        if f.drop_rate:
            keep = self._rng.random(a.size) >= f.drop_rate
            self.stats["bytes_dropped"] += int(a.size - keep.sum())
            a = a[keep]
        return a.tobytes()

    def at_profile(self, index: int) -> tuple[str, float] | None:
        """The fault that fires as the scan reaches profile ``index``, once each:
        ``("power_cut", seconds)`` (the profile is not sent), ``("disconnect", seconds)`` or None."""
        f = self.config
        if f.power_cut_at_profile == index and "power" not in self._fired:
            self._fired.add("power")
            return "power_cut", f.power_cut_s
        if f.disconnect_at_profile == index and "disconnect" not in self._fired:
            self._fired.add("disconnect")
            return "disconnect", f.disconnect_s
        return None
