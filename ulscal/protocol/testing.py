"""Synthetic profiles for codec tests, fuzzing and benchmarks (no physics; not the simulator).

``synthetic_profile(rng, ...)`` draws a `ProfileRecord` that looks like a real stripe to the
codec: a smooth curve across the rows (a tilted surface with a bend), white centre noise of a
given RMS (the ≥ 0.1 px speckle level, default 0.2 px), integer peaks with speckle-like (contrast 0.4)
fluctuation, a few invalid gaps, and the occasional flag bits (saturated, low-SNR, multi-peak).
Realistic *images* come from `ulscal.sim`; this only feeds the wire codec.
"""

from __future__ import annotations

import numpy as np

from ulscal.protocol.profile import LOW_SNR, MULTI_PEAK, SATURATED, VALID, ProfileRecord

__all__ = ["synthetic_profile"]


def synthetic_profile(rng: np.random.Generator, *, n_rows: int = 582, width_px: int = 752, noise_px: float = 0.2,
                      n_gaps: int = 3, peak_mean_dn: float = 90.0, peak_max_dn: float = 255.0, index: int = 0,
                      step: int = 0, direction: int = 1, timestamp_us: int = 0,
                      exposure_us: float = 4000.0) -> ProfileRecord:
    """A realistic-looking profile (module docstring).

    Parameters
    ----------
    rng : numpy.random.Generator
    n_rows, width_px : int
        Rows of the profile and image width (px).
    noise_px : float
        RMS of the stripe-centre noise, px.
    n_gaps : int
        Number of invalid gaps (each 1–60 rows, random positions).
    peak_mean_dn, peak_max_dn : float
        Mean and clip of the integer peak values, DN.

    Returns
    -------
    ProfileRecord
        ``u_px`` float64 (H,), ``peak_dn`` integer-valued float64 (H,), ``quality`` uint8 (H,).
    """
    v = np.arange(n_rows, dtype=np.float64)
    c = rng.uniform(0.3, 0.7) * width_px
    slope = rng.uniform(-0.6, 0.6)
    bend = rng.uniform(-40.0, 40.0)
    u = c + slope * (v - n_rows / 2) + bend * np.sin(np.pi * v / max(n_rows, 1)) + rng.normal(0.0, noise_px, n_rows)
    u = np.clip(u, -0.5, width_px - 0.5)
    envelope = 0.6 + 0.4 * np.cos(np.pi * (v / max(n_rows, 1) - 0.5))
    speckle = rng.gamma(6.0, 1.0 / 6.0, n_rows)  # intensity contrast 0.4: several speckle grains per pixel
    peak = np.clip(np.round(peak_mean_dn * envelope * speckle), 8, peak_max_dn)
    q = np.full(n_rows, VALID, dtype=np.uint8)
    q[peak >= peak_max_dn] |= SATURATED
    q[peak < 15] |= LOW_SNR
    q[rng.random(n_rows) < 0.01] |= MULTI_PEAK
    for _ in range(n_gaps):
        a = int(rng.integers(0, max(n_rows, 1)))
        q[a:a + int(rng.integers(1, 61))] = 0
    valid = (q & VALID) != 0
    return ProfileRecord(index, step, direction, timestamp_us, exposure_us, np.where(valid, u, 0.0),
                         np.where(valid, peak, 0.0), q)
