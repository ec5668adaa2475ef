r"""The along-stripe blur bias of a row-wise stripe detector, and its correction.

A row detector (centre of gravity, Gaussian fit, …) takes the stripe centre of image row
``v₀`` from the light that falls on that row. With a lens blur of standard deviation ``σ``
along the stripe, that light comes from the stripe's source points ``v′`` near ``v₀`` (weight
``L(v′) G_σ(v₀ − v′)``), each at its own column ``u(v′)``. For a Gaussian blur, the row
centroid is the weighted mean of ``u(v′)``, and with the identities of the Gaussian

    E[v′ − v₀]   = σ² I′(v₀) / I(v₀),
    E[(v′ − v₀)²] = σ² + σ⁴ I″(v₀) / I(v₀),

where ``I = L ∗ G_σ`` is the *observed* row signal, a stripe ``u(v′) ≈ u₀ + s (v′ − v₀) +
½ κ (v′ − v₀)²`` is measured at

    u_row(v₀) = u₀ + s σ² I′/I + ½ κ (σ² + σ⁴ I″/I).

The first term is the bias of a slanted stripe whose brightness changes along it (the
stripe's end on a sphere, where the laser grazes: 0.1–0.3 px on uls100 at 70–90° of
incidence, +0.4 mm along the sphere's normal); the second that of a curved stripe. Both vanish on a
straight, uniformly lit stripe, and neither depends on the detector's window.

`along_stripe_shift_px` estimates the shift from the profile alone: ``s`` and ``κ`` from a
local quadratic fit of the detected columns (``±half_window`` rows of the same stripe
segment, iterated on the corrected columns), ``I′/I`` and ``I″/I`` from the peak signal of the
row and its two neighbours (a neighbour with no stripe, or another segment's, counts as dark,
one beyond the image's edge as equal; the peak pixel's own dependence on the stripe's
sub-pixel position is divided out).
``σ`` is the lens blur of the camera at the point's distance (`LensBlur`), from the spec
sheet's PSF, f-number and focus distance.

The estimate is first order. On the rendered test jig's spheres it removes about three quarters
of the bias at 60–80° of incidence and changes nothing beyond 0.004 px below 60°
(`benchmarks/blur_bias.py`, docs/stripe_detectors.md §7). Its size is also a measure of how far
a row is from the simple case, so `ulscal.scanner.assemble` adds it to the row's noise
(``σ_u² + Δu²``). Rows past the stripe's end (its blurred tail only) are beyond any first-order
model; the jig report's sphere fits leave the segment ends out
(`ulscal.metrology.features.stripe_end_points`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LensBlur", "along_stripe_shift_px", "stripe_segments"]


def stripe_segments(u_px, valid, *, jump_px: float = 2.0) -> np.ndarray:
    """Labels of the continuous stripe pieces of profiles.

    Parameters
    ----------
    u_px : ndarray, shape (F, H)
    valid : ndarray of bool, shape (F, H)
    jump_px : float
        A column change larger than this between adjacent rows starts a new piece.

    Returns
    -------
    labels : ndarray of int, shape (F, H)
        Positive labels, unique within a profile; 0 on invalid rows.
    """
    u = np.asarray(u_px, dtype=float)
    ok = np.asarray(valid, dtype=bool)
    start = ok.copy()
    start[:, 1:] &= ~(ok[:, :-1] & (np.abs(np.diff(u, axis=1)) <= jump_px))
    return np.where(ok, np.cumsum(start, axis=1), 0)


def _segment_neighbour(x, labels, k: int):
    """``x`` of row ``v + k`` (``k = ±1``) where that row is in the segment of row ``v``, else 0."""
    out = np.zeros_like(x)
    if k > 0:
        same = (labels[:, 1:] == labels[:, :-1]) & (labels[:, :-1] > 0)
        out[:, :-1] = np.where(same, x[:, 1:], 0.0)
    else:
        same = (labels[:, :-1] == labels[:, 1:]) & (labels[:, 1:] > 0)
        out[:, 1:] = np.where(same, x[:, :-1], 0.0)
    return out


def _local_slope_curvature(u, labels, half_window: int, min_quad: int = 5):
    """Slope ``du/dv`` and curvature ``d²u/dv²`` of a least-squares quadratic over the rows of
    the same segment within ``±half_window``; (F, H) each, 0 where the fit is not possible.

    Rows whose whole window lies in their segment (most) take the fixed Savitzky–Golay
    weights; only the others (segment ends, short segments) are solved one by one."""
    from numpy.lib.stride_tricks import sliding_window_view

    F, H = u.shape
    h = int(half_window)
    n = 2 * h + 1
    t = np.arange(-h, h + 1, dtype=float)
    lab_p = np.pad(labels, ((0, 0), (h, h)))
    u_p = np.pad(np.where(labels > 0, u, 0.0), ((0, 0), (h, h)))
    L = sliding_window_view(lab_p, n, axis=1)                 # (F, H, n) views, no copies
    U = sliding_window_view(u_p, n, axis=1)
    slope = np.zeros((F, H))
    curv = np.zeros((F, H))
    full = (labels > 0) & (L[..., 0] == labels) & (L[..., -1] == labels)   # segments are runs
    if np.any(full) and n >= 3:
        A = np.column_stack([np.ones(n), t, t * t])
        W = np.linalg.solve(A.T @ A, A.T)                     # (3, n) Savitzky–Golay weights
        # element-wise sums in a fixed order (not a BLAS product): a row's result must not
        # depend on how many profiles share the batch (chunked conversion is bit-identical)
        # (over whole rows of contiguous shifted slices — the same sums per element as over the
        # gathered windows, without gathering them)
        s1 = np.zeros((F, H))
        s2 = np.zeros((F, H))
        for k in range(n):
            uk = u_p[:, k:k + H]
            s1 += W[1, k] * uk
            s2 += W[2, k] * uk
        slope[full], curv[full] = s1[full], 2.0 * s2[full]
    part = (labels > 0) & ~full
    if np.any(part):
        m = (L[part] == labels[part][:, None]).astype(float)  # (P, n) rows of the same segment
        y = U[part]
        S = np.stack([(m * t**k).sum(axis=1) for k in range(5)], axis=1)      # (P, 5)
        T = np.stack([(m * y * t**k).sum(axis=1) for k in range(3)], axis=1)
        cnt = S[:, 0]
        A3 = np.stack([S[:, 0:3], S[:, 1:4], S[:, 2:5]], axis=1)  # (P, 3, 3)
        det = np.linalg.det(A3)
        quad = (cnt >= min_quad) & (np.abs(det) > 1e-9 * np.maximum(1.0, np.abs(A3).max(axis=(1, 2))) ** 3)
        sl = np.zeros(cnt.size)
        cv = np.zeros(cnt.size)
        if np.any(quad):
            sol = np.linalg.solve(A3[quad], T[quad][..., None])[..., 0]
            sl[quad], cv[quad] = sol[:, 1], 2.0 * sol[:, 2]
        # fewer rows: a straight line
        den = S[:, 0] * S[:, 2] - S[:, 1] ** 2
        lin = (cnt >= 3) & ~quad & (np.abs(den) > 1e-12)
        sl[lin] = (S[lin, 0] * T[lin, 1] - S[lin, 1] * T[lin, 0]) / den[lin]
        slope[part], curv[part] = sl, cv
    return slope, curv


def along_stripe_shift_px(u_px, signal, valid, sigma_px, *, half_window: int = 6, iterations: int = 2,
                          jump_px: float = 2.0, max_shift_px: float = 1.0, width_px=None) -> np.ndarray:
    """The along-stripe blur bias of detected stripe columns (module docstring).

    Parameters
    ----------
    u_px : ndarray, shape (H,) or (F, H)
        Detected stripe columns (px) of one profile or a batch.
    signal : ndarray, shape like ``u_px``
        The rows' stripe signal (peak DN above the background).
    valid : ndarray of bool, shape like ``u_px``
    sigma_px : float or ndarray broadcastable to ``u_px``
        Lens blur (1 σ, px) at each row's point.
    half_window : int
        Rows on each side of the local quadratic fit of the stripe's course.
    iterations : int ≥ 1
        Fits of the course on the corrected columns.
    jump_px : float
        Stripe-segment break (`stripe_segments`).
    max_shift_px : float
        Bound of the returned shift (larger estimates come from a broken course).
    width_px : float or ndarray broadcastable to ``u_px``, optional
        The stripe's 1-σ width across the row (px) when ``signal`` is a peak pixel value: the
        peak of a Gaussian profile centred ``δ`` from its pixel's centre is low by
        ``exp(−δ²/2w²)``, which would pass for a brightness change along the stripe; the
        signal is divided by it. None: the signal is used as given (e.g. a row sum).

    Returns
    -------
    shift_px : ndarray, shape like ``u_px``
        ``u_row − u_true``: subtract it from ``u_px``. 0 on invalid rows.
    """
    u = np.asarray(u_px, dtype=float)
    one = u.ndim == 1
    u = np.atleast_2d(u)
    I = np.atleast_2d(np.asarray(signal, dtype=float))
    ok = np.atleast_2d(np.asarray(valid, dtype=bool))
    if I.shape != u.shape or ok.shape != u.shape:
        raise ValueError(f"u_px, signal and valid must have one shape; got {u.shape}, {I.shape}, {ok.shape}")
    if int(iterations) < 1:
        raise ValueError(f"iterations must be ≥ 1; got {iterations}")
    ok = ok & np.isfinite(u) & np.isfinite(I) & (I > 0)
    if width_px is not None:
        w = np.maximum(np.broadcast_to(np.asarray(width_px, dtype=float), u.shape), 0.3)
        delta = np.where(ok, u - np.round(u), 0.0)
        I = I * np.exp(np.minimum(0.5 * (delta / w) ** 2, 2.0))
    sig2 = np.broadcast_to(np.asarray(sigma_px, dtype=float) ** 2, u.shape)
    labels = stripe_segments(u, ok, jump_px=jump_px)
    Ip, Im = _segment_neighbour(I, labels, 1), _segment_neighbour(I, labels, -1)
    # beyond the image's first and last rows nothing is known: no gradient there (not "dark")
    Ip[:, -1], Im[:, 0] = I[:, -1], I[:, 0]
    I0 = np.where(ok, I, 1.0)
    g = 0.5 * (Ip - Im) / I0                   # I′/I
    c2 = (Ip - 2.0 * I + Im) / I0              # I″/I
    shift = np.zeros_like(u)
    for _ in range(int(iterations)):
        s, k = _local_slope_curvature(np.where(ok, u - shift, 0.0), labels, int(half_window))
        shift = s * sig2 * g + 0.5 * k * (sig2 + sig2 * sig2 * c2)
        shift = np.where(ok, np.clip(shift, -max_shift_px, max_shift_px), 0.0)
    return shift[0] if one else shift


@dataclass(frozen=True)
class LensBlur:
    """The camera's blur (1 σ, px) as a function of depth: the lens PSF combined with a thin
    lens's defocus, for points in a medium of index ``n_medium`` behind a flat port.

    The defocus blur circle is ``D f |1/z′ − 1/z_f′|`` (``D = f / N`` the pupil, ``z′ = z / n``
    the apparent depth, ``z_f′ = focus_distance_m / n`` the focus set in the same medium), taken
    as a uniform disc (σ = diameter / 4), and added in quadrature to ``psf_sigma_px``.

    Attributes
    ----------
    focal_m : float
        Focal length (m): the mean of fx, fy (px) times the pixel pitch.
    pitch_m : float
        Pixel pitch (m).
    f_number, psf_sigma_px, focus_distance_m : float
        The spec sheet's lens data (calibration file ``optics``).
    n_medium : float
        Refractive index where the points are (the water's underwater, 1 in air).
    """

    focal_m: float
    pitch_m: float
    f_number: float
    psf_sigma_px: float
    focus_distance_m: float
    n_medium: float = 1.0

    @classmethod
    def from_optics(cls, optics: dict, fx_px: float, fy_px: float, n_medium: float = 1.0) -> "LensBlur":
        """From an ``optics`` mapping (``pixel_pitch_um`` [2], ``f_number``, ``psf_sigma_px``,
        ``focus_distance_m``, as in the calibration file) and the focal lengths in px."""
        pitch_m = 1e-6 * float(np.mean(optics["pixel_pitch_um"]))
        return cls(0.5 * (float(fx_px) + float(fy_px)) * pitch_m, pitch_m, float(optics["f_number"]),
                   float(optics["psf_sigma_px"]), float(optics["focus_distance_m"]), float(n_medium))

    def sigma_px(self, z_m) -> np.ndarray:
        """Blur (1 σ, px) of points at camera-frame depths ``z_m`` (m), any shape."""
        D = self.focal_m / self.f_number
        z_app = np.maximum(np.asarray(z_m, dtype=float), 1e-3) / self.n_medium
        z_f = self.focus_distance_m / self.n_medium
        sig_defocus = D * self.focal_m * np.abs(1.0 / z_app - 1.0 / z_f) / 4.0 / self.pitch_m
        return np.sqrt(self.psf_sigma_px**2 + sig_defocus**2)
