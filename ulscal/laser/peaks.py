"""Sub-pixel laser-stripe detection along the sample lines (image rows) of a frame.

All detectors work on every row at once (vectorised) on the *signal* image
``s = frame − background`` (laser-off subtraction when a background is given, else the frame
minus its black level), clipped at 0:

1. the strongest pixel of each row, ``k = argmax s[v, :]``;
2. a row has a stripe where ``s[v, k] ≥ threshold_dn``;
3. the sub-pixel centre, by one of

   - ``"cog"``: centre of gravity of ``s`` over ``k ± half_window_px``;
   - ``"gaussian"``: the vertex of the parabola through ``ln s`` at ``k − 1, k, k + 1``
     (exact for a Gaussian profile): ``δ = ½ (ln a − ln c) / (ln a − 2 ln b + ln c)``;
   - ``"parabolic"``: the vertex of the parabola through ``s`` at the same three pixels;

4. per row also the peak value, an RMS width (second moment in the window), and a saturation
   flag (any pixel of the window at the sensor's maximum).

Pixel convention: integer ``u`` at pixel centres (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["StripeProfile", "detect_stripe", "METHODS"]

METHODS = ("cog", "gaussian", "parabolic")


@dataclass
class StripeProfile:
    """Stripe detections of one frame, one entry per image row.

    Attributes
    ----------
    u_px : ndarray, shape (H,)
        Sub-pixel column of the stripe centre (0 where ``valid`` is False).
    valid : ndarray of bool, shape (H,)
    peak_dn : ndarray, shape (H,)
        Peak of the background-subtracted signal (DN).
    width_px : ndarray, shape (H,)
        RMS width of the signal in the window (px).
    saturated : ndarray of bool, shape (H,)
    """

    u_px: np.ndarray
    valid: np.ndarray
    peak_dn: np.ndarray
    width_px: np.ndarray
    saturated: np.ndarray

    @property
    def rows(self) -> np.ndarray:
        return np.flatnonzero(self.valid)


def detect_stripe(frame, background=None, *, threshold_dn: float = 10.0, half_window_px: int = 5,
                  method: str = "gaussian", black_level_dn: float = 0.0, saturation_dn: float | None = None) -> StripeProfile:
    """Detect the laser stripe on every row of a frame.

    Parameters
    ----------
    frame : ndarray, shape (H, W), integer or float
        Laser-on image (DN).
    background : ndarray, shape (H, W), optional
        Laser-off image of the same scene (DN); else ``black_level_dn`` is subtracted.
    threshold_dn : float
        Minimum peak signal for a row to count.
    half_window_px : int
        Half-width of the centre-of-gravity / width window.
    method : {"cog", "gaussian", "parabolic"}
    saturation_dn : float, optional
        Sensor maximum (e.g. 255); windows touching it are flagged ``saturated``.

    Returns
    -------
    StripeProfile
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    f = np.asarray(frame)
    if f.ndim != 2:
        raise ValueError(f"frame must be a 2-D image; got shape {f.shape}")
    s = f.astype(np.float32)
    if background is not None:
        b = np.asarray(background)
        if b.shape != f.shape:
            raise ValueError(f"background shape {b.shape} differs from frame shape {f.shape}")
        s -= b.astype(np.float32)
    else:
        s -= np.float32(black_level_dn)
    np.maximum(s, 0.0, out=s)
    H, W = s.shape
    rows = np.arange(H)
    k = np.argmax(s, axis=1)
    peak = s[rows, k].astype(np.float64)
    valid = peak >= threshold_dn
    hw = int(half_window_px)
    offs = np.arange(-hw, hw + 1)
    cols = k[:, None] + offs[None, :]
    inside = (cols >= 0) & (cols < W)
    win = np.where(inside, s[rows[:, None], np.clip(cols, 0, W - 1)], 0.0).astype(np.float64)
    wsum = win.sum(axis=1)
    cog = (win * cols).sum(axis=1) / np.where(wsum > 0, wsum, 1.0)
    var = (win * (cols - cog[:, None]) ** 2).sum(axis=1) / np.where(wsum > 0, wsum, 1.0)
    width = np.sqrt(np.maximum(var, 0.0))
    if method == "cog":
        u = cog
    else:
        a = win[:, hw - 1] if hw >= 1 else peak
        b = win[:, hw]
        c = win[:, hw + 1] if hw >= 1 else peak
        edge = (k == 0) | (k == W - 1)
        if method == "gaussian":
            ok3 = (a > 0) & (c > 0) & ~edge
            la = np.log(np.where(ok3, a, 1.0))
            lb = np.log(np.where(b > 0, b, 1.0))
            lc = np.log(np.where(ok3, c, 1.0))
            den = la - 2.0 * lb + lc
        else:
            ok3 = ~edge
            la, lb, lc = a, b, c
            den = a - 2.0 * b + c
        ok3 &= den < 0
        delta = np.where(ok3, 0.5 * (la - lc) / np.where(ok3, den, -1.0), 0.0)
        delta = np.clip(delta, -0.5, 0.5)
        # where the three-point fit is not possible (flat top, zero neighbours) fall back to the CoG
        u = np.where(ok3, k + delta, cog)
    sat = np.zeros(H, dtype=bool)
    if saturation_dn is not None:
        fw = np.where(inside, f[rows[:, None], np.clip(cols, 0, W - 1)], 0)
        sat = np.any(fw >= saturation_dn, axis=1)
    return StripeProfile(np.where(valid, u, 0.0), valid, peak, width, sat & valid)
