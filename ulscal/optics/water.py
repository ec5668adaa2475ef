r"""Optical and acoustic properties of natural water.

Refractive index (Quan & Fry 1995, Appl. Opt. 34(18) 3477), an empirical fit to the Austin &
Halikas data at atmospheric pressure:

.. math::
    n(S, T, λ) = n_0 + (n_1 + n_2 T + n_3 T^2) S + n_4 T^2
                 + \frac{n_5 + n_6 S + n_7 T}{λ} + \frac{n_8}{λ^2} + \frac{n_9}{λ^3}

with T in °C, S in PSU (‰), λ in nm, valid for 0 ≤ T ≤ 30 °C, 0 ≤ S ≤ 35 PSU,
400 ≤ λ ≤ 700 nm (the index is relative to air, as used for a camera in an air-filled housing).

Sound speed (Mackenzie 1981, JASA 70(3) 807), valid for -2 ≤ T ≤ 30 °C, 25 ≤ S ≤ 40 PSU,
0 ≤ D ≤ 8000 m:

.. math::
    c = 1448.96 + 4.591 T - 5.304·10^{-2} T^2 + 2.374·10^{-4} T^3 + 1.340 (S - 35)
        + 1.630·10^{-2} D + 1.675·10^{-7} D^2 - 1.025·10^{-2} T (S - 35) - 7.139·10^{-13} T D^3

and, for fresh water (Mackenzie does not cover S < 25), Marczak (1997, Ultrasonics 35, 65) for
pure water at atmospheric pressure, 0–95 °C.
Out-of-range inputs raise `OutOfRangeError` rather than extrapolating silently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.errors import OutOfRangeError

__all__ = [
    "QUAN_FRY_RANGE",
    "MACKENZIE_RANGE",
    "refractive_index_water",
    "sound_speed_mackenzie",
    "sound_speed_pure_water",
    "Water",
]

# (min, max) of each input, in the units of the argument names.
QUAN_FRY_RANGE = {"temperature_c": (0.0, 30.0), "salinity_psu": (0.0, 35.0), "wavelength_nm": (400.0, 700.0)}
MACKENZIE_RANGE = {"temperature_c": (-2.0, 30.0), "salinity_psu": (25.0, 40.0), "depth_m": (0.0, 8000.0)}
MARCZAK_RANGE = {"temperature_c": (0.0, 95.0)}

_QF = (1.31405, 1.779e-4, -1.05e-6, 1.6e-8, -2.02e-6, 15.868, 0.01155, -0.00423, -4382.0, 1.1455e6)


def _check_range(model: str, ranges: dict, **values) -> None:
    for name, v in values.items():
        lo, hi = ranges[name]
        a = np.asarray(v, dtype=np.float64)
        if not np.all(np.isfinite(a)) or np.any(a < lo) or np.any(a > hi):
            raise OutOfRangeError(
                f"{name}={v} is outside the validity range [{lo}, {hi}] of {model}"
            )


def refractive_index_water(temperature_c, salinity_psu, wavelength_nm) -> np.ndarray:
    """Refractive index of water (Quan & Fry 1995); arguments broadcast.

    Parameters
    ----------
    temperature_c : float or array_like, °C, in [0, 30]
    salinity_psu : float or array_like, PSU (‰), in [0, 35]
    wavelength_nm : float or array_like, nm (in vacuum), in [400, 700]

    Returns
    -------
    n : ndarray (0-d for scalar input)

    Raises
    ------
    OutOfRangeError
        If any input is outside the range of the fit.

    Examples
    --------
    >>> round(float(refractive_index_water(20.0, 0.0, 589.3)), 4)
    1.333
    """
    _check_range("Quan & Fry (1995)", QUAN_FRY_RANGE, temperature_c=temperature_c,
                 salinity_psu=salinity_psu, wavelength_nm=wavelength_nm)
    T = np.asarray(temperature_c, dtype=np.float64)
    S = np.asarray(salinity_psu, dtype=np.float64)
    L = np.asarray(wavelength_nm, dtype=np.float64)
    n0, n1, n2, n3, n4, n5, n6, n7, n8, n9 = _QF
    return (n0 + (n1 + n2 * T + n3 * T * T) * S + n4 * T * T
            + (n5 + n6 * S + n7 * T) / L + n8 / (L * L) + n9 / (L * L * L))


def sound_speed_mackenzie(temperature_c, salinity_psu, depth_m) -> np.ndarray:
    """Speed of sound in sea water (m/s), Mackenzie (1981); arguments broadcast.

    Examples
    --------
    >>> round(float(sound_speed_mackenzie(25.0, 35.0, 1000.0)), 3)
    1550.744
    """
    _check_range("Mackenzie (1981)", MACKENZIE_RANGE, temperature_c=temperature_c,
                 salinity_psu=salinity_psu, depth_m=depth_m)
    T = np.asarray(temperature_c, dtype=np.float64)
    S = np.asarray(salinity_psu, dtype=np.float64)
    D = np.asarray(depth_m, dtype=np.float64)
    return (1448.96 + 4.591 * T - 5.304e-2 * T**2 + 2.374e-4 * T**3 + 1.340 * (S - 35.0)
            + 1.630e-2 * D + 1.675e-7 * D**2 - 1.025e-2 * T * (S - 35.0) - 7.139e-13 * T * D**3)


def sound_speed_pure_water(temperature_c) -> np.ndarray:
    """Speed of sound in pure water at atmospheric pressure (m/s), Marczak (1997), 0–95 °C."""
    _check_range("Marczak (1997)", MARCZAK_RANGE, temperature_c=temperature_c)
    T = np.asarray(temperature_c, dtype=np.float64)
    return (1.402385e3 + 5.038813 * T - 5.799136e-2 * T**2 + 3.287156e-4 * T**3
            - 1.398845e-6 * T**4 + 2.787860e-9 * T**5)


@dataclass(frozen=True)
class Water:
    """Water conditions given by the field user.

    Attributes
    ----------
    temperature_c : float
        Temperature, °C.
    salinity_psu : float
        Practical salinity, PSU (0 for fresh water, ≈35 for the open ocean).
    depth_m : float
        Depth, m (sound speed only; the optical index is taken at atmospheric pressure).
    """

    temperature_c: float = 20.0
    salinity_psu: float = 0.0
    depth_m: float = 0.0

    def __post_init__(self):
        # Validate eagerly with the optical model, which every scan uses.
        _check_range("Quan & Fry (1995)", QUAN_FRY_RANGE, temperature_c=self.temperature_c,
                     salinity_psu=self.salinity_psu, wavelength_nm=532.0)
        if not 0.0 <= self.depth_m <= 11000.0:
            raise OutOfRangeError(f"depth_m={self.depth_m} must lie in [0, 11000]")

    def refractive_index(self, wavelength_nm: float) -> float:
        """Refractive index at a vacuum wavelength in nm."""
        return float(refractive_index_water(self.temperature_c, self.salinity_psu, wavelength_nm))

    def sound_speed_m_s(self) -> float:
        """Sound speed: Mackenzie (1981) for S ≥ 25 PSU, Marczak (1997) for fresh water (S = 0).

        Brackish water (0 < S < 25 PSU) is outside both models and raises `OutOfRangeError`.
        """
        if self.salinity_psu >= MACKENZIE_RANGE["salinity_psu"][0]:
            return float(sound_speed_mackenzie(self.temperature_c, self.salinity_psu, self.depth_m))
        if self.salinity_psu == 0.0 and self.depth_m <= 100.0:
            return float(sound_speed_pure_water(self.temperature_c))
        raise OutOfRangeError(
            f"no sound-speed model here for S={self.salinity_psu} PSU at {self.depth_m} m: "
            "Mackenzie covers 25–40 PSU, Marczak pure water near the surface; give the sound "
            "speed measured on site instead"
        )
