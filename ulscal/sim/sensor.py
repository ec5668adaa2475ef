"""Image sensor model: expected photoelectrons → a noisy digital image.

Steps, per pixel, in this order (EMVA 1288 linear camera model):

1. laser speckle (optional, laser light only): the expected laser signal is multiplied by an
   integrated-speckle factor ``Gamma(M, 1/M)`` (mean 1, contrast ``1/√M``), where
   ``M = max(1, A_pixel / A_grain)`` is the number of speckle grains a pixel integrates and the
   grain diameter at the sensor is ``d = 2.44 λ N`` (N the f-number; Goodman, *Speckle
   Phenomena in Optics*, §5.2);
2. dark current ``μ_d = i_d t``;
3. shot noise: Poisson with the mean number of electrons;
4. read noise: Gaussian, ``read_noise_e`` RMS;
5. saturation at the full-well capacity;
6. gain and quantisation: ``DN = round(e / K + black_level)``, clipped to ``[0, 2^bits − 1]``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["speckle_grains_per_pixel", "speckle_factor", "expose"]


def speckle_grains_per_pixel(wavelength_nm: float, f_number: float, pixel_pitch_um) -> float:
    """Number of speckle grains a pixel integrates, ``M = A_pixel / (π d²/4)``, at least 1.

    ``d = 2.44 λ N`` is the grain (Airy disc) diameter of subjective speckle at the sensor.
    """
    d_um = 2.44 * wavelength_nm * 1e-3 * f_number
    pu, pv = (float(pixel_pitch_um[0]), float(pixel_pitch_um[1])) if np.ndim(pixel_pitch_um) else (pixel_pitch_um,) * 2
    return max(1.0, (pu * pv) / (np.pi * d_um * d_um / 4.0))


def speckle_factor(shape, grains_per_pixel: float, rng: np.random.Generator) -> np.ndarray:
    """Integrated speckle intensity factors, mean 1, contrast ``1/√M``; shape ``shape``."""
    M = float(grains_per_pixel)
    return rng.gamma(M, 1.0 / M, size=shape)


def expose(signal_e, sensor, rng: np.random.Generator, *, laser_e=None, speckle_grains: float | None = None,
           noise: bool = True, speckle_rng: np.random.Generator | None = None) -> np.ndarray:
    """Turn expected photoelectrons into a digital image.

    Parameters
    ----------
    signal_e : ndarray, shape (H, W)
        Expected photoelectrons from incoherent light (ambient, backscatter), per pixel.
    sensor : ulscal.scanner.device.SensorSpec
    rng : numpy.random.Generator
    laser_e : ndarray, shape (H, W), optional
        Expected photoelectrons of coherent laser light from surfaces (gets speckle).
    speckle_grains : float, optional
        Grains per pixel `M` for the speckle of ``laser_e``; no speckle if None.
    speckle_rng : numpy.random.Generator, optional
        Generator for the speckle pattern (default ``rng``). Speckle is fixed by the geometry
        of surface, laser and camera, so a static scene seen twice has the same pattern: give
        the same generator state for the same geometry.
    noise : bool
        False gives the noise-free image: expected electrons, saturated and quantised only.

    Returns
    -------
    image : ndarray, shape (H, W), uint8 for ≤ 8-bit sensors else uint16, DN.
    """
    e = np.array(signal_e, dtype=np.float64, order="C")           # a C-ordered copy: the caller's stays
    if laser_e is not None:
        lz = np.ascontiguousarray(laser_e, dtype=np.float64)
        if noise and speckle_grains is not None:
            flat = lz.reshape(-1)
            lit = np.flatnonzero(flat > 0)                            # speckle only where laser light falls
            e.reshape(-1)[lit] += flat[lit] * speckle_factor(lit.size, speckle_grains, speckle_rng or rng)
        else:
            e += lz
    e += sensor.dark_current_e_per_s * sensor.exposure_us * 1e-6
    if noise:
        np.maximum(e, 0.0, out=e)
        e = rng.poisson(e).astype(np.float64)
        e += rng.normal(0.0, sensor.read_noise_e, size=e.shape)
    np.clip(e, 0.0, sensor.full_well_e, out=e)
    e /= sensor.gain_e_per_dn
    e += sensor.black_level_dn
    np.rint(e, out=e)
    np.clip(e, 0, sensor.max_dn, out=e)
    return e.astype(np.uint8 if sensor.adc_bits <= 8 else np.uint16)
