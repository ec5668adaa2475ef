"""Forward rendering by splatting: point samples → pixel-integrated Gaussian footprints.

Each sample ``i`` at sub-pixel position ``q_i = (u_i, v_i)`` (OpenCV convention: integer values
at pixel centres) carries an energy ``w_i`` spread with an isotropic Gaussian of standard
deviation ``σ_i`` (px: lens PSF, defocus, the sample's own extent). Pixel (u, v) receives the
exact integral of that Gaussian over its area,

.. math:: E_{uv} = \\sum_i w_i\\,[Φ(\\tfrac{u + ½ - u_i}{σ_i}) - Φ(\\tfrac{u - ½ - u_i}{σ_i})]
                    \\,[Φ(\\tfrac{v + ½ - v_i}{σ_i}) - Φ(\\tfrac{v - ½ - v_i}{σ_i})],

so the total energy is conserved (for footprints inside the image) and there is no aliasing:
the energy-weighted centroid of the image equals the weighted mean of the sample positions.
The simulator renders with this (forward projection of scene points); reconstruction
back-projects — the two never share a code path.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import ndtr

from ulscal.geometry._checks import as_vectors

__all__ = ["splat", "splat_normalized", "splat_smooth"]

_CHUNK = 1 << 15
_FLUSH = 1 << 23   # pixel contributions gathered before one bincount over the image


def _axis_weights(c: np.ndarray, sigma: np.ndarray, K: int):
    """Integer start pixels (N,) and pixel-integrated weights (N, 2K+1) along one axis."""
    base = np.floor(c + 0.5).astype(np.int64) - K
    edges = base[:, None] + np.arange(2 * K + 2)[None, :] - 0.5      # (N, 2K+2) pixel edges
    cdf = ndtr((edges - c[:, None]) / sigma[:, None])
    return base, np.diff(cdf, axis=1)


def _samples(shape_hw, q_px, weight, sigma_px):
    """``(H, W, q (N, 2), weight (N,), sigma (N,))`` of a splat's arguments, broadcast."""
    q = as_vectors(q_px, 2, "q_px").reshape(-1, 2)
    n = q.shape[0]
    return (int(shape_hw[0]), int(shape_hw[1]), q, np.broadcast_to(np.asarray(weight, dtype=np.float64), (n,)),
            np.broadcast_to(np.asarray(sigma_px, dtype=np.float64), (n,)))


def splat(shape_hw, q_px, weight, sigma_px, *, out: np.ndarray | None = None, nsigma: float = 5.0) -> np.ndarray:
    """Accumulate Gaussian footprints of samples into an image.

    Parameters
    ----------
    shape_hw : (int, int)
        Image height and width (px).
    q_px : array_like, shape (N, 2)
        Sample positions (u, v), px.
    weight : array_like, shape (N,) or scalar
        Energy of each sample (any unit: photoelectrons, reflectance × area...).
    sigma_px : array_like, shape (N,) or scalar
        Footprint standard deviation (px), > 0.
    out : ndarray, shape (H, W), optional
        Image to accumulate into (float64); a new zero image if None.
    nsigma : float
        Footprints are cut at ``nsigma`` σ (5 σ loses < 1e-6 of the energy).

    Returns
    -------
    image : ndarray, shape (H, W), float64
    """
    H, W, q, w, s = _samples(shape_hw, q_px, weight, sigma_px)
    if np.any(s <= 0):
        raise ValueError("sigma_px must be > 0")
    img = np.zeros((H, W)) if out is None else out
    flat = img.reshape(-1)
    keep = (np.isfinite(q).all(axis=1) & (w != 0) & (q[:, 0] > -nsigma * s - 1) & (q[:, 0] < W + nsigma * s)
            & (q[:, 1] > -nsigma * s - 1) & (q[:, 1] < H + nsigma * s))
    q, w, s = q[keep], w[keep], s[keep]
    if q.shape[0] == 0:
        return img
    # Group samples by footprint size so each group has one window width; gather the pixel
    # contributions and add them with as few full-image bincounts as memory allows.
    K_all = np.ceil(nsigma * s + 0.5).astype(np.int64)
    pend_lin, pend_val, pend_n = [], [], 0

    def flush():
        nonlocal pend_lin, pend_val, pend_n
        if pend_n:
            flat[:] += np.bincount(np.concatenate(pend_lin), weights=np.concatenate(pend_val), minlength=H * W)
        pend_lin, pend_val, pend_n = [], [], 0

    for K in np.unique(K_all):
        sel = np.flatnonzero(K_all == K)
        for i in range(0, sel.size, _CHUNK):
            idx = sel[i:i + _CHUNK]
            u0, wu = _axis_weights(q[idx, 0], s[idx], int(K))
            v0, wv = _axis_weights(q[idx, 1], s[idx], int(K))
            offs = np.arange(2 * K + 1)
            uu = u0[:, None] + offs[None, :]                          # (n, 2K+1)
            vv = v0[:, None] + offs[None, :]
            wu = np.where((uu >= 0) & (uu < W), wu, 0.0)
            wv = np.where((vv >= 0) & (vv < H), wv, 0.0) * w[idx, None]
            lin = np.clip(vv, 0, H - 1)[:, :, None] * W + np.clip(uu, 0, W - 1)[:, None, :]
            vals = wv[:, :, None] * wu[:, None, :]
            pend_lin.append(lin.ravel())
            pend_val.append(vals.ravel())
            pend_n += lin.size
            if pend_n > _FLUSH:
                flush()
    flush()
    return img


def splat_normalized(shape_hw, q_px, value, sigma_px, *, coverage_floor: float = 1e-6, nsigma: float = 5.0):
    """Resample scattered samples onto the pixel grid: ``Σ w v / Σ w`` with Gaussian weights.

    Used to render textured surfaces from dense forward-projected samples: each pixel gets the
    footprint-weighted mean of the values of the samples that land near it (an anti-aliasing
    filter), independent of the sample density.

    Returns
    -------
    image : ndarray, shape (H, W)
        Mean value; 0 where no sample contributes.
    coverage : ndarray, shape (H, W)
        Σ w: the sample density seen by each pixel (0 where the surface is not seen).
    """
    num = splat(shape_hw, q_px, value, sigma_px, nsigma=nsigma)
    den = splat(shape_hw, q_px, 1.0, sigma_px, nsigma=nsigma)
    img = np.where(den > coverage_floor, num / np.maximum(den, coverage_floor), 0.0)
    return img, den


def splat_smooth(shape_hw, q_px, weight, sigma_px, *, classes_per_octave: int = 4) -> np.ndarray:
    """`splat` for a smooth field of many wide footprints (a glow), at a fraction of its cost.

    Each sample's energy is laid on its four nearest pixels (bilinear: energy and centroid kept
    exactly), the samples are grouped by footprint width into ``classes_per_octave`` classes an
    octave (each width rounded to its class's in the log, ≤ 9 % off at 4), and each class's
    image is blurred once with its Gaussian, less the bilinear tent's own variance (1/6 px²).
    Energy falling outside the image is lost, as in `splat`. Differences from `splat`: a
    footprint's width is its class's, its profile is a Gaussian sampled at pixel centres
    rather than integrated over pixels — a few per cent of a footprint's peak, nothing of its
    energy or its centre. For narrow features (a laser stripe) use `splat`.

    Parameters
    ----------
    shape_hw : (int, int)
    q_px : array_like, shape (N, 2)
        Sample positions (u, v), px.
    weight : array_like, shape (N,)
    sigma_px : array_like, shape (N,)
        Footprint standard deviations, px, ≥ 0.5.
    classes_per_octave : int

    Returns
    -------
    image : ndarray, shape (H, W), float64
    """
    H, W, q, w, s = _samples(shape_hw, q_px, weight, sigma_px)
    if np.any(s < 0.5):
        raise ValueError("sigma_px must be >= 0.5 px (narrower footprints: use splat)")
    out = np.zeros((H, W))
    keep = np.isfinite(q).all(axis=1) & (w != 0) & np.isfinite(s)
    if not keep.any():
        return out
    q, w, s = q[keep], w[keep], s[keep]
    cls = np.rint(classes_per_octave * np.log2(s / 0.5)).astype(np.int64)
    P = int(np.ceil(5.0 * 0.5 * 2.0 ** (cls.max() / classes_per_octave))) + 2        # pad: the widest 5 σ
    Hp, Wp = H + 2 * P, W + 2 * P
    inside = (q[:, 0] > -P + 1) & (q[:, 0] < W + P - 2) & (q[:, 1] > -P + 1) & (q[:, 1] < H + P - 2)
    q, w, cls = q[inside], w[inside], cls[inside]
    u0 = np.floor(q[:, 0]).astype(np.int64)
    v0 = np.floor(q[:, 1]).astype(np.int64)
    fu = q[:, 0] - u0
    fv = q[:, 1] - v0
    base = (v0 + P) * Wp + (u0 + P)
    for c in np.unique(cls):
        m = cls == c
        b, a_u, a_v, ww = base[m], fu[m], fv[m], w[m]
        lin = np.concatenate([b, b + 1, b + Wp, b + Wp + 1])
        val = np.concatenate([ww * (1 - a_u) * (1 - a_v), ww * a_u * (1 - a_v), ww * (1 - a_u) * a_v, ww * a_u * a_v])
        img = np.bincount(lin, weights=val, minlength=Hp * Wp).reshape(Hp, Wp)
        sg = math.sqrt(max((0.5 * 2.0 ** (c / classes_per_octave)) ** 2 - 1.0 / 6.0, 1e-6))
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sg, sigmaY=sg, borderType=cv2.BORDER_CONSTANT)
        out += img[P:P + H, P:P + W]
    return out
