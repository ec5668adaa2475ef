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
    """Per-row 1-σ noise of stripe profiles (px), from their local smoothness.

    Parameters
    ----------
    u_px : ndarray, shape (..., H)
        One profile (H,) or a batch of profiles (F, H), each estimated on its own.
    valid : ndarray of bool, shape (..., H)
    half_window : int
        Rows on each side used for the local fit.
    floor_px : float
        Lower bound of the returned σ.

    Returns
    -------
    sigma_px : ndarray, shape (..., H)
        σ_u for valid rows whose window holds ≥ 6 valid rows; the profile's median σ elsewhere,
        or, for a profile with no full window of valid rows, the median over the batch's
        profiles (the floor only if no profile of the batch has one); 0 on invalid rows.
    """
    u = np.asarray(u_px, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    if ok.shape != u.shape or u.ndim < 1:
        raise ValueError(f"u_px and valid must have one shape (..., H); got {u.shape} and {ok.shape}")
    lead = u.shape[:-1]
    H = u.shape[-1]
    u = u.reshape(-1, H)
    ok = ok.reshape(-1, H)
    h = int(half_window)
    n = 2 * h + 1
    x = np.arange(-h, h + 1, dtype=float)
    A = np.column_stack([np.ones(n), x, x * x])
    # residual-maker of the least-squares quadratic: r = (I - A (AᵀA)⁻¹ Aᵀ) y, for full windows
    P = np.eye(n) - A @ np.linalg.solve(A.T @ A, A.T)
    up = np.pad(np.where(ok, u, 0.0), ((0, 0), (h, h)))
    U = sliding_window_view(up, n, axis=1)          # (F, H, n)
    c_ok = np.cumsum(np.pad(ok, ((0, 0), (h + 1, h))), axis=1, dtype=np.int32)
    full = (c_ok[:, n:] - c_ok[:, :-n]) == n        # every row of the window valid
    R = U @ P.T                                     # residuals of the centre-row window
    np.abs(R, out=R)
    mad = np.partition(R, h, axis=2)[..., h]        # the median of the 2h + 1 (no NaN here)
    sig = 1.4826 * mad / np.sqrt(np.mean(np.diag(P)))
    good = ok & full
    # pool the variances of neighbouring rows (a 15-residual MAD alone scatters by ~20 %):
    # a running sum over ±pool rows by cumulative sums along each profile
    var = np.where(good, sig * sig, 0.0)

    def window_sum(a):
        c = np.cumsum(np.pad(a, ((0, 0), (pool + 1, pool))), axis=1)
        return c[:, 2 * pool + 1:] - c[:, : -(2 * pool + 1)]

    num = window_sum(var)
    den = window_sum(good.astype(float))
    sig = np.sqrt(num / np.maximum(den, 1.0))
    good &= den >= 6
    sig_good = np.where(good, sig, np.nan)
    has = good.any(axis=1)
    med = np.full(u.shape[0], floor_px)
    if has.any():
        srt = np.sort(sig_good[has], axis=1)        # NaN last: the median of each row's finite values
        cnt = good[has].sum(axis=1)
        i = np.arange(srt.shape[0])
        med[has] = 0.5 * (srt[i, (cnt - 1) // 2] + srt[i, cnt // 2])
        # a profile without one full window (a short stripe: the fan grazing a sphere) takes the
        # batch's median, not the floor, which would weight its rows ~10× too much in a fit
        med[~has] = np.median(med[has])
    fill = np.maximum(med, floor_px)[:, None]
    out = np.where(ok, np.where(good, np.maximum(sig, floor_px), fill), 0.0)
    return out.reshape(*lead, H)
