"""Optical water types at 532 nm for the simulator: attenuation and backscatter.

Beam attenuation ``c = a + b`` (absorption + scattering, 1/m) sets the Beer–Lambert loss
``exp(-c L)`` along the laser and the return paths; the backscattering coefficient ``b_b``
(1/m) scales the glow of the laser sheet in the water. Values are typical of the literature
(Mobley, *Light and Water*; Petzold's b_b/b ≈ 0.019 for ocean particles; pure-water
absorption ≈ 0.045 /m at 532 nm).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["WaterType", "WATER_TYPES", "get_water_type"]


@dataclass(frozen=True)
class WaterType:
    name: str
    attenuation_per_m: float        # c = a + b
    scattering_per_m: float         # b
    backscatter_ratio: float        # b_b / b
    description: str = ""

    @property
    def backscatter_per_m(self) -> float:
        return self.scattering_per_m * self.backscatter_ratio


WATER_TYPES = {w.name: w for w in (
    WaterType("clear", 0.10, 0.04, 0.019, "clear ocean / clean tank water"),
    WaterType("coastal", 0.45, 0.30, 0.019, "coastal water"),
    WaterType("harbour", 1.20, 0.95, 0.019, "turbid harbour water"),
    WaterType("pure", 0.047, 0.002, 0.5, "pure water (molecular scattering)"),
)}


def get_water_type(name: str) -> WaterType:
    try:
        return WATER_TYPES[name]
    except KeyError:
        raise KeyError(f"unknown water type {name!r}; known: {', '.join(WATER_TYPES)}") from None
