r"""Stripe-centre noise estimated from the stripe itself.

On a smooth surface the true stripe column ``u(v)`` varies slowly from row to row, while the
detection noise (speckle, shot, read noise) is independent between rows. A local quadratic fit
of ``u`` over a sliding window of ``2h + 1`` rows leaves residuals whose RMS, corrected for the
fit's degrees of freedom (residual variance ``σ² (1 − 3/(2h+1))`` on average), estimates the
per-row noise σ_u. Robust against edges and outliers by using the MAD of the residuals within
each window; the per-row estimates are then pooled over ``±pool`` rows (mean of variances).
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

__all__ = ["stripe_noise_px"]


def stripe_noise_px(u_px, valid, *, half_window: int = 7, pool: int = 15, floor_px: float = 0.01) -> np.ndarray:
    """Per-row 1-σ noise of a stripe profile (px), from its local smoothness.

    Parameters
    ----------
    u_px : ndarray, shape (H,)
    valid : ndarray of bool, shape (H,)
    half_window : int
        Rows on each side used for the local fit.
    floor_px : float
        Lower bound of the returned σ.

    Returns
    -------
    sigma_px : ndarray, shape (H,)
        σ_u for valid rows whose window holds ≥ 6 valid rows; the profile's median σ elsewhere
        (0 on invalid rows).
    """
    u = np.asarray(u_px, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    H = u.size
    h = int(half_window)
    n = 2 * h + 1
    x = np.arange(-h, h + 1, dtype=float)
    A = np.column_stack([np.ones(n), x, x * x])
    # residual-maker of the least-squares quadratic: r = (I - A (AᵀA)⁻¹ Aᵀ) y, for full windows
    P = np.eye(n) - A @ np.linalg.solve(A.T @ A, A.T)
    up = np.pad(u, h)
    okp = np.pad(ok, h)
    U = sliding_window_view(up, n)          # (H, n)
    M = sliding_window_view(okp, n)
    full = M.all(axis=1)
    R = U @ P.T                              # residuals of the centre-row window
    mad = np.median(np.abs(R), axis=1)
    sig = 1.4826 * mad / np.sqrt(np.mean(np.diag(P)))
    good = ok & full
    # pool the variances of neighbouring rows (a 15-residual MAD alone scatters by ~20 %)
    var = np.where(good, sig * sig, 0.0)
    k = np.ones(2 * pool + 1)
    num = np.convolve(var, k, mode="same")
    den = np.convolve(good.astype(float), k, mode="same")
    sig = np.sqrt(num / np.maximum(den, 1.0))
    good &= den >= 6
    out = np.zeros(H)
    med = float(np.median(sig[good])) if np.any(good) else floor_px
    out[ok] = np.where(good[ok], np.maximum(sig[ok], floor_px), max(med, floor_px))
    return out
