"""Fault injection settings of the firmware emulator (`ulscal.sim.emulator`), and their CLI grammar.

Kept free of heavy imports so that ``ulscal sim-device --help`` answers at once.
"""

from __future__ import annotations

from dataclasses import dataclass

from ulscal.errors import UlscalError

__all__ = ["FaultConfig", "FaultSpecError", "parse_fault_specs", "FAULT_GRAMMAR"]


class FaultSpecError(UlscalError, ValueError):
    """A fault specification that cannot be parsed (names the spec and the grammar)."""


FAULT_GRAMMAR = """\
fault specs (several may be given, or joined by commas):
  bitflip=RATE               flip one random bit of a byte with probability RATE (both directions)
  drop=RATE                  drop a byte with probability RATE (both directions)
  garbage=RATE[:BYTES]       before a device frame, with probability RATE, a burst of 1..BYTES random bytes (256)
  late=RATE[:SECONDS]        delay a reply by SECONDS (0.3) with probability RATE (the host retries)
  disconnect=INDEX[:SECONDS] when the scan reaches profile INDEX, the link carries nothing for SECONDS (2.0)
  power-cut=INDEX[:SECONDS]  when the scan reaches profile INDEX, the device loses power for SECONDS (1.0)
  seed=N                     seed of the fault draws (0)"""


@dataclass(frozen=True)
class FaultConfig:
    """Faults to inject (see `FAULT_GRAMMAR` / `parse_fault_specs`); all off by default."""

    bit_flip_rate: float = 0.0
    drop_rate: float = 0.0
    garbage_rate: float = 0.0
    garbage_max_bytes: int = 256
    late_rate: float = 0.0
    late_s: float = 0.3
    disconnect_at_profile: int | None = None
    disconnect_s: float = 2.0
    power_cut_at_profile: int | None = None
    power_cut_s: float = 1.0
    seed: int = 0

    def __post_init__(self):
        for name in ("bit_flip_rate", "drop_rate", "garbage_rate", "late_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise FaultSpecError(f"{name} must be a probability in [0, 1]; got {v}")
        for name in ("late_s", "disconnect_s", "power_cut_s"):
            if not getattr(self, name) >= 0:
                raise FaultSpecError(f"{name} must be ≥ 0 s; got {getattr(self, name)}")
        if self.garbage_max_bytes < 1:
            raise FaultSpecError(f"garbage_max_bytes must be ≥ 1; got {self.garbage_max_bytes}")

    @property
    def any(self) -> bool:
        return bool(self.bit_flip_rate or self.drop_rate or self.garbage_rate or self.late_rate
                    or self.disconnect_at_profile is not None or self.power_cut_at_profile is not None)


def parse_fault_specs(specs) -> FaultConfig:
    """A `FaultConfig` from CLI fault specs (`FAULT_GRAMMAR`), e.g. ``["bitflip=1e-5", "disconnect=100:2"]``.

    Raises
    ------
    FaultSpecError
    """
    kw: dict = {}
    items = [p.strip() for s in (specs or ()) for p in str(s).split(",") if p.strip()]
    for it in items:
        name, eq, val = it.partition("=")
        name = name.strip().lower().replace("_", "-")
        if not eq:
            raise FaultSpecError(f"fault spec {it!r} has no '='\n{FAULT_GRAMMAR}")
        a, _, b = val.partition(":")
        try:
            if name == "bitflip":
                kw["bit_flip_rate"] = float(a)
            elif name == "drop":
                kw["drop_rate"] = float(a)
            elif name == "garbage":
                kw["garbage_rate"] = float(a)
                if b:
                    kw["garbage_max_bytes"] = int(b)
            elif name == "late":
                kw["late_rate"] = float(a)
                if b:
                    kw["late_s"] = float(b)
            elif name == "disconnect":
                kw["disconnect_at_profile"] = int(a)
                if b:
                    kw["disconnect_s"] = float(b)
            elif name in ("power-cut", "powercut"):
                kw["power_cut_at_profile"] = int(a)
                if b:
                    kw["power_cut_s"] = float(b)
            elif name == "seed":
                kw["seed"] = int(a)
            else:
                raise FaultSpecError(f"unknown fault {name!r} in {it!r}\n{FAULT_GRAMMAR}")
        except ValueError as e:
            if isinstance(e, FaultSpecError):
                raise
            raise FaultSpecError(f"fault spec {it!r}: {e}\n{FAULT_GRAMMAR}") from None
    return FaultConfig(**kw)
