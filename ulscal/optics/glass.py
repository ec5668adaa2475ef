r"""Port and window materials: refractive index against wavelength.

Each material is a Sellmeier dispersion formula with its published coefficients and validity
range (λ in µm):

.. math:: n^2(λ) - 1 = \sum_i \frac{B_i λ^2}{λ^2 - C_i}

- ``bk7``: Schott N-BK7 data sheet, 0.3–2.5 µm.
- ``fused_silica``: Malitson (1965), JOSA 55, 1205; 0.21–6.7 µm.
- ``sapphire``: Malitson & Dodge (1972), ordinary ray; 0.2–5.5 µm. (A c-axis window viewed
  along its axis sees the ordinary index.)
- ``acrylic`` (PMMA) and ``polycarbonate``: Sultanova et al. (2009), Acta Phys. Pol. A 116, 585;
  0.437–1.052 µm.

At 532 nm: BK7 1.5195, fused silica 1.4607, sapphire 1.7717, acrylic 1.4937, polycarbonate 1.5917.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.errors import OutOfRangeError

__all__ = ["Material", "MATERIALS", "get_material", "refractive_index"]


@dataclass(frozen=True)
class Material:
    """A transparent material with a Sellmeier dispersion formula.

    Attributes
    ----------
    name : str
    B : tuple of float
        Sellmeier numerators (dimensionless).
    C_um2 : tuple of float
        Sellmeier resonance terms (µm²).
    range_nm : (float, float)
        Wavelength range (nm) over which the formula is valid.
    source : str
    """

    name: str
    B: tuple
    C_um2: tuple
    range_nm: tuple
    source: str

    def index(self, wavelength_nm) -> np.ndarray:
        """Refractive index at vacuum wavelength(s) in nm; raises outside `range_nm`."""
        lam = np.asarray(wavelength_nm, dtype=np.float64)
        lo, hi = self.range_nm
        if not np.all(np.isfinite(lam)) or np.any(lam < lo) or np.any(lam > hi):
            raise OutOfRangeError(
                f"wavelength {wavelength_nm} nm outside [{lo}, {hi}] nm of the {self.name} formula"
            )
        l2 = (lam * 1e-3) ** 2
        n2 = 1.0 + sum(b * l2 / (l2 - c) for b, c in zip(self.B, self.C_um2))
        return np.sqrt(n2)


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("bk7", (1.03961212, 0.231792344, 1.01046945),
                 (0.00600069867, 0.0200179144, 103.560653), (300.0, 2500.0), "Schott N-BK7"),
        Material("fused_silica", (0.6961663, 0.4079426, 0.8974794),
                 (0.0684043**2, 0.1162414**2, 9.896161**2), (210.0, 6700.0), "Malitson 1965"),
        Material("sapphire", (1.4313493, 0.65054713, 5.3414021),
                 (0.0726631**2, 0.1193242**2, 18.028251**2), (200.0, 5500.0),
                 "Malitson & Dodge 1972 (ordinary)"),
        Material("acrylic", (1.1819,), (0.011313,), (437.0, 1052.0), "Sultanova et al. 2009 (PMMA)"),
        Material("polycarbonate", (1.4182,), (0.021304,), (437.0, 1052.0), "Sultanova et al. 2009"),
    )
}
_ALIASES = {"pmma": "acrylic", "n-bk7": "bk7", "silica": "fused_silica", "pc": "polycarbonate"}


def get_material(name: str) -> Material:
    """Look a material up by name (case-insensitive; aliases pmma, n-bk7, silica, pc)."""
    key = name.strip().lower().replace(" ", "_")
    key = _ALIASES.get(key, key)
    try:
        return MATERIALS[key]
    except KeyError:
        raise KeyError(f"unknown material {name!r}; known: {', '.join(sorted(MATERIALS))}") from None


def refractive_index(material: str, wavelength_nm) -> np.ndarray:
    """Refractive index of a named material at vacuum wavelength(s) in nm."""
    return get_material(material).index(wavelength_nm)
