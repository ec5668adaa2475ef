r"""Sub-pixel laser-stripe detection along the sample lines (image rows) of a frame.

Every detector works on all rows of a frame at once (vectorised over rows). Method, equations,
quality bits, the multi-peak rule and measured accuracy and speed: ``docs/stripe_detectors.md``.

Pipeline, per row ``v`` (pixel convention of docs/conventions.md: integer ``u`` at pixel
centres):

1. **signal** ``s = frame − background`` (laser-off subtraction) when a background is given,
   else ``s = frame − black_level_dn``; integer frames are subtracted in integers;
2. **candidates**: the strongest pixel ``k = argmax_u s[v, u]`` (``max_peaks=1``, the default);
   with ``max_peaks = K > 1`` up to ``K`` local maxima found by greedy non-maximum suppression
   (``±min_separation_px`` around each one found) and kept when they pass the tests of
   `detect_stripe` (threshold, strength ratio, local maximum, a dip towards the nearer stronger
   peak);
3. a row has a stripe (``valid``) where the strongest candidate has ``s ≥ threshold_dn``;
4. the **sub-pixel centre** ``u = k + δ`` by one of (``a, b, c = s[k−1], s[k], s[k+1]``):

   - ``"cog"``: centre of gravity of the floored signal ``w = max(s − f·s[k], 0)``,
     ``f = cog_floor_frac``, over ``k ± half_window_px``: ``δ = Σ x w / Σ w``;
   - ``"gaussian"``: vertex of the parabola through ``ln a, ln b, ln c`` (exact for a sampled
     Gaussian): ``δ = ½ (ln a − ln c) / (ln a − 2 ln b + ln c)``;
   - ``"parabolic"``: vertex of the parabola through ``a, b, c``:
     ``δ = ½ (a − c) / (a − 2 b + c)``;
   - ``"blais_rioux"``: zero crossing of the FIR derivative
     ``g(i) = Σ_{j=1}^{n} (s[i + j] − s[i − j])`` (``n = fir_order/2``; order 4 is the filter
     ``[1, 1, 0, −1, −1]`` of Blais & Rioux 1986, order 8 its longer variant), linearly
     interpolated between the two samples of ``i ∈ {k−1, k, k+1}`` that bracket the sign
     change from + to −: ``δ = i₀ − k + g(i₀) / (g(i₀) − g(i₀ + 1))``;

   where a three-point or FIR estimate is not defined (a zero neighbour for the logarithm,
   a flat top, no bracketed zero crossing, the image border) the centre of gravity is used;
5. per row also the peak ``s[k]``, an RMS width, saturation and a bit field ``quality``
   (`QUALITY_VALID` … `QUALITY_EDGE`, the same values as ``ulscal.protocol.profile``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache, partial
from typing import NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ulscal.errors import ShapeError

__all__ = [
    "METHODS",
    "QUALITY_EDGE",
    "QUALITY_LOW_SNR",
    "QUALITY_MULTI_PEAK",
    "QUALITY_NAMES",
    "QUALITY_SATURATED",
    "QUALITY_VALID",
    "QUALITY_WIDE",
    "StripeProfile",
    "detect_stripe",
    "estimate_noise_dn",
]

METHODS = ("cog", "gaussian", "parabolic", "blais_rioux")

#: Quality bits per row (uint8), identical to ``ulscal.protocol.profile`` (VALID … EDGE).
QUALITY_VALID = 1
QUALITY_SATURATED = 2
QUALITY_MULTI_PEAK = 4
QUALITY_LOW_SNR = 8
QUALITY_WIDE = 16
QUALITY_EDGE = 32
QUALITY_NAMES = {QUALITY_VALID: "VALID", QUALITY_SATURATED: "SATURATED", QUALITY_MULTI_PEAK: "MULTI_PEAK",
                 QUALITY_LOW_SNR: "LOW_SNR", QUALITY_WIDE: "WIDE", QUALITY_EDGE: "EDGE"}

#: SNR (peak / background noise of the signal image) below which a row is flagged LOW_SNR when
#: ``noise_dn`` is given; see docs/stripe_detectors.md for the measured accuracy at each SNR.
DEFAULT_MIN_SNR = 10.0
#: Without ``noise_dn``: LOW_SNR when the peak is below this multiple of ``threshold_dn``.
LOW_SNR_THRESHOLD_FACTOR = 2.0


@dataclass
class StripeProfile:
    """Stripe detections of one frame, one entry per image row.

    Attributes
    ----------
    u_px : ndarray of float64, shape (H,)
        Sub-pixel column of the (primary) stripe centre, px (0 where ``valid`` is False).
    valid : ndarray of bool, shape (H,)
        A stripe was found on the row (its peak reached ``threshold_dn``).
    peak_dn : ndarray of float64, shape (H,)
        Peak of the background-subtracted signal at the primary's pixel, DN (on rows that are
        not valid: the row's maximum, below the threshold).
    width_px : ndarray of float64, shape (H,)
        RMS width of the signal around the primary, px (see `detect_stripe`, ``WIDE``).
    saturated : ndarray of bool, shape (H,)
        A pixel of the primary's window reached ``saturation_dn`` (valid rows only).
    quality : ndarray of uint8, shape (H,)
        Bit field `QUALITY_VALID` | `QUALITY_SATURATED` | `QUALITY_MULTI_PEAK` |
        `QUALITY_LOW_SNR` | `QUALITY_WIDE` | `QUALITY_EDGE`; 0 on rows that are not valid.
        Built from ``valid`` and ``saturated`` when not given.
    alt_u_px : ndarray of float64, shape (H, K − 1)
        Sub-pixel centres of the alternate peaks of each row (the accepted candidates that were
        not chosen as the primary), strongest first; 0 where absent (``alt_peak_dn == 0``).
        Shape ``(H, 0)`` with ``max_peaks=1``.
    alt_peak_dn : ndarray of float64, shape (H, K − 1)
        Their peak signals, DN, > 0 where an alternate exists, 0 where absent.
    """

    u_px: np.ndarray
    valid: np.ndarray
    peak_dn: np.ndarray
    width_px: np.ndarray
    saturated: np.ndarray
    quality: np.ndarray | None = None
    alt_u_px: np.ndarray | None = None
    alt_peak_dn: np.ndarray | None = None

    def __post_init__(self):
        H = int(np.shape(self.valid)[0])
        if self.quality is None:
            v = np.asarray(self.valid, dtype=bool)
            self.quality = (v * QUALITY_VALID | (v & np.asarray(self.saturated, dtype=bool)) * QUALITY_SATURATED
                            ).astype(np.uint8)
        if self.alt_u_px is None:
            self.alt_u_px = np.zeros((H, 0))
        if self.alt_peak_dn is None:
            self.alt_peak_dn = np.zeros(np.shape(self.alt_u_px))

    @property
    def rows(self) -> np.ndarray:
        """Rows with a stripe, int (R,)."""
        return np.flatnonzero(self.valid)

    @property
    def alt_valid(self) -> np.ndarray:
        """Where an alternate exists, bool (H, K − 1)."""
        return self.alt_peak_dn > 0

    def flagged(self, bit: int) -> np.ndarray:
        """Rows whose ``quality`` has ``bit`` set (e.g. `QUALITY_LOW_SNR`), bool (H,)."""
        return (self.quality & np.uint8(bit)) != 0


def _signal(f: np.ndarray, background, black_level_dn: float):
    """Signal image ``d`` and the offset still to subtract from it; ``d`` is a new array when a
    background is given, else the frame itself (with the black level as offset)."""
    if background is None:
        return f, float(black_level_dn), False
    b = np.asarray(background)
    if b.shape != f.shape:
        raise ShapeError(f"background shape {b.shape} differs from frame shape {f.shape}")
    if f.dtype == np.uint8 and b.dtype == np.uint8:
        d = np.subtract(f, b, dtype=np.int16)
    elif f.dtype.kind in "ui" and b.dtype.kind in "ui" and max(f.dtype.itemsize, b.dtype.itemsize) <= 2:
        d = np.subtract(f, b, dtype=np.int32)
    else:
        d = np.subtract(f, b, dtype=np.float32) if f.dtype.itemsize <= 4 and b.dtype.itemsize <= 4 \
            else np.subtract(f, b, dtype=np.float64)
    return d, 0.0, True


@lru_cache(maxsize=32)
def _floor_width_factor(frac: float) -> float:
    """RMS width of ``max(G − frac·G(0), 0)`` for a unit Gaussian G (so widths can be reported
    as the σ of a Gaussian of the same shape)."""
    if frac <= 0.0:
        return 1.0
    x = np.linspace(-8.0, 8.0, 200_001)
    w = np.maximum(np.exp(-0.5 * x * x) - frac, 0.0)
    return float(np.sqrt(np.sum(w * x * x) / np.sum(w)))


def _refine(dflat, fflat, W, rows, k, offset, *, method, hw, fir_n, floor_frac, saturation_dn):
    """Sub-pixel centre, peak, width, saturation and border contact of candidates.

    Parameters
    ----------
    dflat, fflat : ndarray, shape (H·W,)
        Signal image (before subtracting ``offset``) and raw frame, flattened.
    rows, k : ndarray of int, shape (N,)
        Row and integer column of each candidate.

    Returns
    -------
    u, peak, width : ndarray of float64, shape (N,)
    sat, edge : ndarray of bool, shape (N,)
    """
    hg = max(hw, fir_n + 1 if method == "blais_rioux" else 1)
    offs = np.arange(-hg, hg + 1)
    cols = k[:, None] + offs[None, :]
    inside = (cols >= 0) & (cols < W)
    flat = rows[:, None] * W + np.clip(cols, 0, W - 1)
    win = dflat[flat].astype(np.float64)
    if offset:
        win -= offset
    if not inside.all():
        win[~inside] = 0.0
    c = hg                                                  # column of k in the window
    peak = win[:, c].copy()
    sw = np.maximum(win[:, c - hw:c + hw + 1], 0.0)         # the ±hw window, clipped at 0
    x = offs[c - hw:c + hw + 1].astype(np.float64)
    w = np.maximum(sw - (floor_frac * peak)[:, None], 0.0) if floor_frac > 0 else sw
    wsum = w.sum(axis=1)
    pos = wsum > 0
    wsafe = np.where(pos, wsum, 1.0)
    d_cog = (w @ x) / wsafe
    var = (w @ (x * x)) / wsafe - d_cog * d_cog
    width = np.sqrt(np.maximum(var, 0.0)) / _floor_width_factor(floor_frac)
    edge = (k - hw <= 0) | (k + hw >= W - 1)
    if method == "cog":
        delta = d_cog
    elif method in ("gaussian", "parabolic"):
        a, b, cc = win[:, c - 1], peak, win[:, c + 1]
        ok = (k > 0) & (k < W - 1)
        if method == "gaussian":
            ok &= (a > 0) & (b > 0) & (cc > 0)
            la = np.log(np.where(ok, a, 1.0))
            lb = np.log(np.where(ok, b, 1.0))
            lc = np.log(np.where(ok, cc, 1.0))
        else:
            la, lb, lc = a, b, cc
        den = la - 2.0 * lb + lc
        ok &= den < 0
        delta = np.where(ok, 0.5 * (la - lc) / np.where(ok, den, -1.0), d_cog)
        delta = np.where(ok, np.clip(delta, -0.5, 0.5), delta)
    else:   # blais_rioux: g(i) = Σ_{j=1..n} s[i+j] − s[i−j], at i = k−1, k, k+1 (unclipped signal)
        n = fir_n
        cs = np.concatenate([np.zeros((win.shape[0], 1)), np.cumsum(win, axis=1)], axis=1)

        def g(i):      # i relative to k; window column c + i; cs[:, m] = Σ win[:, :m]
            j = c + i
            return (cs[:, j + n + 1] - cs[:, j + 1]) - (cs[:, j] - cs[:, j - n])

        gm, g0, gp = g(-1), g(0), g(1)
        right = (g0 >= 0) & (gp < 0)
        left = (g0 < 0) & (gm >= 0)
        dr = np.where(right, g0 / np.where(right, g0 - gp, 1.0), 0.0)
        dl = np.where(left, -1.0 + gm / np.where(left, gm - g0, 1.0), 0.0)
        ok = (right | left) & (k - n - 1 >= 0) & (k + n + 1 <= W - 1)
        delta = np.where(ok, np.where(right, dr, dl), d_cog)
    u = k + delta
    sat = np.zeros(k.shape, dtype=bool)
    if saturation_dn is not None:
        fw = fflat[flat[:, c - hw:c + hw + 1]]
        sat = np.any((fw >= saturation_dn) & inside[:, c - hw:c + hw + 1], axis=1)
    return u, peak, width, sat, edge


def _candidates(d, owned, rows, K, sep, offset, threshold_dn, alt_min_ratio, dip_frac):
    """Up to K candidate columns per row by greedy non-maximum suppression; see `detect_stripe`.

    Returns
    -------
    k : ndarray of int, shape (H, K)
    acc : ndarray of bool, shape (H, K)
        Accepted candidates (column 0: the strongest, accepted when above the threshold).
    """
    H, W = d.shape
    work = d if owned else d.copy()
    low = np.iinfo(work.dtype).min if work.dtype.kind in "ui" else -np.inf
    wflat = work.reshape(-1)
    offs = np.arange(-sep, sep + 1)
    k = np.zeros((H, K), dtype=np.int64)
    val = np.zeros((H, K), dtype=np.float64)
    saved = []
    for j in range(K):
        kj = np.argmax(work, axis=1)
        k[:, j] = kj
        val[:, j] = wflat[rows * W + kj]
        if j < K - 1:
            idx = rows[:, None] * W + np.clip(kj[:, None] + offs[None, :], 0, W - 1)
            saved.append((idx, wflat[idx].copy()))
            wflat[idx] = low
    for idx, vals in reversed(saved):                 # restore the signal (reverse order)
        wflat[idx] = vals
    suppressed = val <= low                           # the whole row was already suppressed
    sig = val - offset
    acc = (sig >= threshold_dn) & ~suppressed
    if K > 1:
        dflat = d.reshape(-1)
        kk = k[:, 1:]
        left = np.where(kk > 0, dflat[rows[:, None] * W + np.maximum(kk - 1, 0)], low)
        right = np.where(kk < W - 1, dflat[rows[:, None] * W + np.minimum(kk + 1, W - 1)], low)
        centre = val[:, 1:]
        ok = acc[:, 1:] & (sig[:, 1:] >= alt_min_ratio * sig[:, :1]) & (centre >= left) & (centre >= right)
        ok &= acc[:, :1]
        # dip: towards the nearest stronger accepted candidate, the signal falls to ≤ dip_frac
        # of this candidate's peak within min_separation_px
        steps = np.arange(1, sep + 1)
        for j in range(1, K):
            cand_prev = np.concatenate([acc[:, :1], ok[:, :j - 1]], axis=1)       # (H, j)
            dist = np.where(cand_prev, np.abs(k[:, :j] - k[:, j:j + 1]), W + 1)
            near = np.argmin(dist, axis=1)
            kn = k[rows, near]
            direction = np.sign(kn - k[:, j])
            path = k[:, j:j + 1] + direction[:, None] * steps[None, :]
            path_in = (path >= 0) & (path < W)
            pv = np.where(path_in, dflat[rows[:, None] * W + np.clip(path, 0, W - 1)], np.inf)
            dip = (pv.min(axis=1) - offset) <= dip_frac * sig[:, j]
            ok[:, j - 1] &= dip
        acc[:, 1:] = ok
    return k, acc, sig


def _reference_track(u0, ref_ok, R: int, min_rows: int):
    """Median of ``u0`` over the rows ``ref_ok`` within ``±R`` rows of each row, and whether at
    least ``min_rows`` such rows exist; shapes (H,)."""
    H = u0.size
    up = np.full(H + 2 * R, np.nan)
    up[R:R + H] = np.where(ref_ok, u0, np.nan)
    win = sliding_window_view(up, 2 * R + 1)
    n = np.count_nonzero(~np.isnan(win), axis=1)
    srt = np.sort(win, axis=1)                                 # NaN sort last
    r = np.arange(H)
    lo = srt[r, np.maximum((n - 1) // 2, 0)]
    hi = srt[r, np.maximum(n // 2, 0)]
    has = n >= min_rows
    med = np.where(has, 0.5 * (lo + hi), 0.0)
    return med, has


def _checked_options(method, fir_order, half_window_px, max_peaks, cog_floor_frac) -> tuple[int, int]:
    """Check the detector options of `detect_stripe` (`ValueError`); ``(half_window_px,
    max_peaks)`` as ints."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if fir_order not in (4, 8):
        raise ValueError(f"fir_order must be 4 or 8; got {fir_order!r}")
    hw = int(half_window_px)
    if hw < 1:
        raise ValueError(f"half_window_px must be ≥ 1; got {half_window_px!r}")
    K = int(max_peaks)
    if K < 1:
        raise ValueError(f"max_peaks must be ≥ 1; got {max_peaks!r}")
    if not 0.0 <= cog_floor_frac < 1.0:
        raise ValueError(f"cog_floor_frac must be in [0, 1); got {cog_floor_frac!r}")
    return hw, K


def _checked_frame(frame) -> np.ndarray:
    """``frame`` as a C-contiguous 2-D array of numbers, shape (H, W), DN (`ShapeError`,
    `ValueError` otherwise)."""
    f = np.asarray(frame)
    if f.ndim != 2:
        raise ShapeError(f"frame must be a 2-D image (H, W); got shape {f.shape}")
    if f.dtype.kind not in "uif":
        raise ValueError(f"frame must hold numbers; got dtype {f.dtype}")
    return np.ascontiguousarray(f)


def _separation_px(min_separation_px, hw: int) -> int:
    """Non-maximum-suppression radius between candidates, px (default ``2 hw + 1``; ≥ 1)."""
    sep = int(min_separation_px) if min_separation_px is not None else 2 * hw + 1
    if sep < 1:
        raise ValueError(f"min_separation_px must be ≥ 1; got {min_separation_px!r}")
    return sep


class _RowPeaks(NamedTuple):
    """The primary peak of every row and its alternates, before the quality bits.

    ``u`` (sub-pixel column, px), ``peak`` (DN), ``width`` (px), ``sat``, ``edge``, ``valid``,
    ``multi`` (an alternate kept): shape (H,); ``alt_u`` (px), ``alt_pk`` (DN): shape (H, K − 1),
    0 where absent.
    """

    u: np.ndarray
    peak: np.ndarray
    width: np.ndarray
    sat: np.ndarray
    edge: np.ndarray
    valid: np.ndarray
    multi: np.ndarray
    alt_u: np.ndarray
    alt_pk: np.ndarray


def _strongest_peak(d, refine, threshold_dn: float) -> _RowPeaks:
    """``max_peaks=1``: the strongest pixel of each row of the signal ``d`` (H, W), refined by
    ``refine(rows, k)`` (`_refine`); valid where its peak reaches ``threshold_dn``."""
    H = d.shape[0]
    k = np.argmax(d, axis=1)
    u, peak, width, sat, edge = refine(np.arange(H), k)
    return _RowPeaks(u, peak, width, sat, edge, peak >= threshold_dn, np.zeros(H, dtype=bool), np.zeros((H, 0)),
                     np.zeros((H, 0)))


def _resolve_peaks(kc, acc, refine, continuity_ratio, continuity_rows, continuity_min_rows) -> _RowPeaks:
    """``max_peaks = K > 1``: refine the candidates, choose each row's primary and order the rest
    as its alternates (the multi-peak rule of `detect_stripe`).

    Parameters
    ----------
    kc : ndarray of int, shape (H, K)
        Candidate columns, strongest first (`_candidates`).
    acc : ndarray of bool, shape (H, K)
        Accepted candidates.
    refine : callable
        ``refine(rows (N,), k (N,))`` → `_refine`'s ``u, peak, width, sat, edge``, shapes (N,).
    """
    H, K = kc.shape
    rows = np.arange(H)
    rr = np.repeat(rows, K)
    uc, pc, wc, sc, ec = (a.reshape(H, K) for a in refine(rr, kc.reshape(-1)))
    valid = acc[:, 0]
    choice = _primary_choice(uc, pc, acc, valid, continuity_ratio, continuity_rows, continuity_min_rows)
    u, peak, width, sat, edge = (a[rows, choice] for a in (uc, pc, wc, sc, ec))
    # alternates: the other candidates in order of strength
    i = np.arange(K - 1)[None, :]
    order = i + (i >= choice[:, None])
    alt_acc = np.take_along_axis(acc, order, axis=1) & valid[:, None]
    alt_u = np.where(alt_acc, np.take_along_axis(uc, order, axis=1), 0.0)
    alt_pk = np.where(alt_acc, np.take_along_axis(pc, order, axis=1), 0.0)
    return _RowPeaks(u, peak, width, sat, edge, valid, alt_acc.any(axis=1), alt_u, alt_pk)


def _primary_choice(uc, pc, acc, valid, continuity_ratio, continuity_rows, continuity_min_rows) -> np.ndarray:
    """Candidate index (int, shape (H,)) of each row's primary: on ambiguous rows with a
    reference track the contender nearest to it, elsewhere 0 (the strongest).

    ``uc`` (px), ``pc`` (DN), ``acc``: the refined candidates' centres, peaks and acceptance,
    shape (H, K); ``valid``: shape (H,).
    """
    contender = acc & (pc >= continuity_ratio * pc[:, :1])
    ambiguous = valid & contender[:, 1:].any(axis=1)
    choice = np.zeros(uc.shape[0], dtype=np.int64)
    if ambiguous.any():
        ref, has_ref = _reference_track(uc[:, 0], valid & ~ambiguous, int(continuity_rows),
                                        int(continuity_min_rows))
        dist = np.where(contender, np.abs(uc - ref[:, None]), np.inf)
        choice = np.where(ambiguous & has_ref, np.argmin(dist, axis=1), 0)
    return choice


def _profile(found: _RowPeaks, low_snr_dn: float, max_width_px: float) -> StripeProfile:
    """The `StripeProfile` of ``found``, with its quality bits (flags on valid rows only):
    ``LOW_SNR`` below ``low_snr_dn`` (DN), ``WIDE`` above ``max_width_px`` (px)."""
    valid, sat, multi = found.valid, found.sat, found.multi
    low = found.peak < low_snr_dn
    sat &= valid
    q = (valid * QUALITY_VALID | sat * QUALITY_SATURATED | (multi & valid) * QUALITY_MULTI_PEAK
         | (low & valid) * QUALITY_LOW_SNR | ((found.width > max_width_px) & valid) * QUALITY_WIDE
         | (found.edge & valid) * QUALITY_EDGE).astype(np.uint8)
    return StripeProfile(np.where(valid, found.u, 0.0), valid, found.peak, found.width, sat, q, found.alt_u,
                         found.alt_pk)


def detect_stripe(frame, background=None, *, threshold_dn: float = 10.0, half_window_px: int = 5,
                  method: str = "gaussian", black_level_dn: float = 0.0, saturation_dn: float | None = None,
                  fir_order: int = 4, cog_floor_frac: float = 0.0, max_width_px: float | None = None,
                  noise_dn: float | None = None, min_snr: float = DEFAULT_MIN_SNR, max_peaks: int = 1,
                  min_separation_px: int | None = None, alt_min_ratio: float = 0.1, dip_frac: float = 0.5,
                  continuity_ratio: float = 0.3, continuity_rows: int = 15,
                  continuity_min_rows: int = 3) -> StripeProfile:
    """Detect the laser stripe on every row of a frame.

    Parameters
    ----------
    frame : ndarray, shape (H, W), integer or float
        Laser-on image (DN).
    background : ndarray, shape (H, W), optional
        Laser-off image of the same scene and exposure (DN); else ``black_level_dn`` is
        subtracted.
    threshold_dn : float
        Minimum peak signal (DN, after subtraction) for a row to have a stripe.
    half_window_px : int
        Half-width (px) of the window around the peak pixel used for the centre of gravity, the
        width and the saturation test (and for the ``EDGE`` flag).
    method : {"cog", "gaussian", "parabolic", "blais_rioux"}
        Sub-pixel estimator (module docstring).
    black_level_dn : float
        Subtracted when no background is given.
    saturation_dn : float, optional
        Sensor maximum (e.g. 255); rows whose window holds a raw pixel ``≥`` it are flagged
        ``saturated`` / ``SATURATED``.
    fir_order : {4, 8}
        Length of the Blais–Rioux derivative filter (``[1, 1, 0, −1, −1]`` or
        ``[1, 1, 1, 1, 0, −1, −1, −1, −1]``).
    cog_floor_frac : float, in [0, 1)
        ``"cog"`` weights are ``max(s − cog_floor_frac·peak, 0)``; 0 is the plain centre of
        gravity of the signal clipped at 0.
    max_width_px : float, optional
        ``WIDE`` is set where ``width_px`` exceeds it; default ``half_window_px / 2.5`` (a
        Gaussian stripe wider than that is cut by the window at less than ±2.5 σ).
    noise_dn : float, optional
        RMS noise of the signal image off the stripe (DN; e.g. from `estimate_noise_dn`).
        ``LOW_SNR`` is set where ``peak_dn < min_snr · noise_dn``; without it, where
        ``peak_dn < 2 · threshold_dn``.
    min_snr : float
        See ``noise_dn``.
    max_peaks : int ≥ 1
        Candidates per row. 1 (default) is the fastest: the strongest pixel only. With K > 1
        a row can keep up to K − 1 alternates and the primary is chosen by strength and
        continuity (Notes).
    min_separation_px : int, optional
        Non-maximum-suppression radius between candidates (default ``2 half_window_px + 1``);
        peaks closer than that are not resolved.
    alt_min_ratio : float
        An alternate must have at least this fraction of the strongest peak (and reach
        ``threshold_dn``).
    dip_frac : float
        An alternate must be separated from the nearest stronger candidate by a dip: within
        ``min_separation_px`` towards it the signal falls to ``≤ dip_frac`` of the alternate's
        peak (rejects shoulders and noise ripples of one broad peak).
    continuity_ratio : float
        A row is *ambiguous* when an alternate reaches this fraction of the strongest peak.
    continuity_rows : int
        Half-height (rows) of the neighbourhood of the continuity reference.
    continuity_min_rows : int
        Unambiguous rows the reference needs; with fewer the strongest candidate is kept.

    Returns
    -------
    StripeProfile
        Arrays of shape (H,) (alternates (H, max_peaks − 1)).

    Raises
    ------
    ShapeError
        ``frame`` is not 2-D, or ``background`` has another shape.
    ValueError
        An unknown ``method`` or an out-of-range parameter.

    Notes
    -----
    Quality bits, on valid rows only:

    - ``VALID``: the strongest candidate reached ``threshold_dn``;
    - ``SATURATED``: a raw pixel of the primary's ``±half_window_px`` window ``≥ saturation_dn``;
    - ``MULTI_PEAK``: the row kept at least one alternate (only with ``max_peaks > 1``);
    - ``LOW_SNR``: ``peak_dn < min_snr · noise_dn`` (or ``< 2 · threshold_dn`` without
      ``noise_dn``);
    - ``WIDE``: ``width_px > max_width_px``;
    - ``EDGE``: the primary's window ``k ± half_window_px`` touches (includes) the first or
      last column; the estimate there may be cut by the border.

    Multi-peak rule (``max_peaks = K > 1``): candidates are found strongest first by
    ``argmax`` with ``±min_separation_px`` suppressed around each one found; a candidate after
    the first is accepted as an alternate when it reaches ``threshold_dn`` and
    ``alt_min_ratio`` of the strongest, is a local maximum, and shows a dip (``dip_frac``)
    towards the nearest stronger accepted candidate. A row is ambiguous when an alternate
    reaches ``continuity_ratio`` of the strongest. The *reference track* of a row is the median
    of the strongest candidate's centre over the unambiguous valid rows within
    ``±continuity_rows``; on ambiguous rows with a reference (≥ ``continuity_min_rows`` rows)
    the primary is the contender (candidates ≥ ``continuity_ratio`` of the strongest) nearest to
    the reference, elsewhere the strongest. The other accepted candidates become the row's
    alternates, strongest first.
    """
    hw, K = _checked_options(method, fir_order, half_window_px, max_peaks, cog_floor_frac)
    f = _checked_frame(frame)
    d, offset, owned = _signal(f, background, black_level_dn)
    d = np.ascontiguousarray(d)
    refine = partial(_refine, d.reshape(-1), f.reshape(-1), f.shape[1], offset=offset, method=method, hw=hw,
                     fir_n=fir_order // 2, floor_frac=float(cog_floor_frac), saturation_dn=saturation_dn)
    if K == 1:
        found = _strongest_peak(d, refine, threshold_dn)
    else:
        sep = _separation_px(min_separation_px, hw)
        kc, acc, _ = _candidates(d, owned, np.arange(d.shape[0]), K, sep, offset, threshold_dn, alt_min_ratio, dip_frac)
        found = _resolve_peaks(kc, acc, refine, continuity_ratio, continuity_rows, continuity_min_rows)
    max_w = float(max_width_px) if max_width_px is not None else hw / 2.5
    low_snr_dn = min_snr * float(noise_dn) if noise_dn is not None else LOW_SNR_THRESHOLD_FACTOR * threshold_dn
    return _profile(found, low_snr_dn, max_w)


def estimate_noise_dn(frame, background=None, *, row_step: int = 8) -> float:
    """RMS noise (DN) of one pixel of the signal image ``frame − background`` (or of ``frame``:
    a constant black level does not change the differences used).

    From the horizontal first differences of every ``row_step``-th row: a sigma-clipped
    (4 σ, three passes) RMS divided by √2. Smooth shading and the few pixels of the stripe and
    of albedo edges are clipped away; integer (quantised) data are fine (unlike a MAD, which
    is 0 when the noise is below 1 DN).

    Parameters
    ----------
    frame, background : ndarray, shape (H, W)
        Laser-on and (optional) laser-off image, DN.
    row_step : int
        Every ``row_step``-th row is used.

    Returns
    -------
    float
        σ of one pixel of the signal image, DN.
    """
    f = np.asarray(frame)
    if f.ndim != 2:
        raise ShapeError(f"frame must be a 2-D image (H, W); got shape {f.shape}")
    step = max(1, int(row_step))
    sl = f[::step].astype(np.float32)
    if background is not None:
        b = np.asarray(background)
        if b.shape != f.shape:
            raise ShapeError(f"background shape {b.shape} differs from frame shape {f.shape}")
        sl -= b[::step]
    dx = np.diff(sl, axis=1).reshape(-1).astype(np.float64)
    if dx.size == 0:
        raise ShapeError(f"frame must be at least 2 pixels wide; got shape {f.shape}")
    s = float(np.sqrt(np.mean(dx * dx)))
    for _ in range(3):
        keep = np.abs(dx) <= 4.0 * s
        if not keep.any():
            break
        s = float(np.sqrt(np.mean(dx[keep] ** 2)))
    return s / np.sqrt(2.0)
