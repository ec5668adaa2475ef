r"""Segmentation of MSIS beams into returns (seed 000 §3.1), and a despiking filter (§6).

Seed 000 segments each beam in three steps: keep the bins above a *noise* threshold (13 dB:
receiver noise, ringing, aeration), then above an *object* threshold (22 dB: most multiples and
surface/bottom echoes), then the bin of the *highest* return of the beam (or its local maxima, for
beams that cross more than one wall); the first 2 m are ignored (transducer ringing). `segment`
does exactly this with the preset ``"paper"``. Fixed dB thresholds only suit the head, gain and
water they were chosen for: on the real MiniKing recording (median ≈ 26 dB) 22 dB keeps 66 % of
the bins beyond 2 m. The default preset ``"adaptive"`` follows the data (docs/msis_corners.md §2):

- **Smoothing.** The echo power is averaged over ``smooth_m`` of range (0.1 m: 5 bins of the
  Micron, none for 0.15 m bins) before anything else: a long echo (an oblique wall, the vertical
  beam's spread) is one return, not a comb of speckle.
- **Background level** ``L[k, i]`` (beam ``k``, bin ``i``), ``background=``:
  ``"ring"`` — the median of ring ``i`` (all beams at that range) over the revolution, opened along
  range (running minimum, then maximum, over ``background_window_m``: a narrow bump, a wall
  concentric with the sonar, does not raise it); ``"local"`` — along each beam, medians of blocks of
  ``background_window_m`` eroded over ±1 block and interpolated (a level per beam: a wall shadows
  the seabed behind it, so the background differs from beam to beam at one range); ``"both"``
  (default) — the higher of the two (an echo that every beam sees at one range — the surface ring,
  the clutter beyond a round tank's wall — is background, not an object).
- **Spread** ``s_i``: over the beams, the 84.13th percentile minus the median of the excess
  ``z = dB − L`` in ring ``i`` (one σ for Gaussian noise; it measures the tail the thresholds cut
  whatever the noise's shape — the dB of Rayleigh noise has a long lower tail of fades and a short
  upper one — and ignores up to 16 % of beams that see an object in the ring), at most twice ``c``
  times the ring's lower spread (median − 15.87th percentile), ``c`` the median ratio of the upper
  to the lower spread over the rings (the background's own asymmetry): objects that fill more of a
  ring's beams — walls at about one range from a vehicle crossing a pool — swell its upper tail,
  not its lower, and would otherwise lift the threshold above themselves; opened along range,
  floored at ``sigma_floor_db`` (two counts).
- **Thresholds.** noise: ``z ≥ med_i(z) + k_noise s_i``; object: ``z ≥ med_i(z) + max(k_object s_i,
  min_excess_db)``.
- **Ringing gate.** Fixed (``ringing_gate_m``; 2 m in the paper), or found from the recording:
  the first range at which the ring median falls to the near background (the smallest ring median
  up to twice ``max_ringing_gate_m``) plus ``ringing_margin_db``, one bin further, capped at
  ``max_ringing_gate_m``.
- **Returns.** ``"highest"``: per beam, among the bins above both thresholds beyond the gate, the
  one with the highest score: dB (``pick="db"``, the paper), ``z`` (``"snr"``, the default: a wall at
  25 dB over a 1 dB background beats clutter at 45 dB over a 38 dB one) or the excess over the object
  threshold (``"excess"``). ``"local_maxima"``: every such bin that is the largest within
  ``± min_separation_m``, up to ``max_returns`` per beam, ranked by the same score.
- **Range.** ``range_at="peak"``: the bin of the return (the paper); ``"edge"`` (default): its
  leading edge on the raw amplitudes — back from the highest raw bin of the return over the bins
  within ``edge_db`` (6 dB) of it, one-bin fades allowed — since an echo starts at the geometric
  range and peaks later (pulse length, vertical beam). On the simulated Micron pool the peak reads
  4–6 cm long at every incidence, the edge within ±1 cm (docs/msis_corners.md §2).

`Returns` is columnar (one row per return) and carries the `Thresholds` used and why.

Despiking (§6, "a smoothing filter ... will get rid of outlier points"): `despike_returns` drops
isolated outliers along the beam sequence and moves no point (so a real corner, a kink of the
range profile, is not rounded): (1) the sequence is cut where the range jumps by more than a wall
at ``max_incidence_deg`` can make between two beams, or beams are missing, and runs shorter than
``min_run`` are dropped (an outlier jumps away and back); (2) cut again without them, a Hampel
test drops the points whose range stands further than ``k`` spreads from the medians of their
``half_window`` neighbours on *both* sides (the vertex of a corner is in line with one of its
walls, a spike with neither), the spread being the largest of 1.4826·MAD, the median range step
and ``sigma_floor_m``; (3) the kept points are cut into runs for the detector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d

from ulscal.geometry.se2 import wrap_angle
from ulscal.msis._presets import preset_with
from ulscal.msis.beams import Beams, MsisError

__all__ = ["SegmentError", "SegmentParams", "SEGMENT_PRESETS", "segment_params", "Thresholds", "Returns",
           "estimate_thresholds", "segment", "DespikeParams", "Despiked", "despike_returns"]

#: Consistency factor of the MAD for a Gaussian (σ = 1.4826 MAD).
MAD_TO_SIGMA = 1.4826


class SegmentError(MsisError):
    """Beams that cannot be segmented (none, mixed bin lengths) or bad segmentation settings."""


@dataclass(frozen=True)
class SegmentParams:
    """Settings of `segment` (module doc).

    Attributes
    ----------
    preset : str
        Name shown in outputs.
    thresholds : str
        ``"fixed"`` (``noise_db``/``object_db``) or ``"adaptive"`` (background per range ring).
    noise_db, object_db : float
        Fixed thresholds, dB (seed 000: 13 and 22).
    k_noise, k_object : float
        Adaptive: thresholds at the background plus this many robust spreads.
    min_excess_db : float
        Adaptive: the object threshold is at least this far above the background, dB.
    sigma_floor_db : float or None
        Adaptive: smallest spread, dB (default: two counts of the dB mapping).
    background : str
        Adaptive: ``"local"`` (a level per beam along range), ``"ring"`` (one per range ring) or
        ``"both"`` (the higher of the two).
    background_window_m : float
        Adaptive: the blocks of the local level, and the opening of the per-ring curves along
        range, m.
    ringing_gate_m : float or None
        Bins nearer than this are ignored, m; None: found from the recording (module doc).
    max_ringing_gate_m : float
        Cap of the gate found from the recording, m.
    ringing_margin_db : float
        The ringing ends where the ring median is within this of the near background, dB.
    returns : str
        ``"highest"`` or ``"local_maxima"``.
    pick : str
        Which bin of a beam is its return, among those above both thresholds: ``"db"`` (the
        highest amplitude, the paper), ``"snr"`` (the highest amplitude over the background level)
        or ``"excess"`` (the highest amplitude over the object threshold).
    max_returns : int
        ``"local_maxima"``: most returns per beam.
    min_separation_m : float
        ``"local_maxima"``: a maximum is the largest within ± this range, m.
    range_at : str
        ``"peak"`` (the bin of the highest amplitude, the paper) or ``"edge"`` (the echo's leading
        edge, on the raw amplitudes: back from the highest raw bin of the return over the bins
        within ``edge_db`` of it and above the noise threshold — a one-bin fade allowed —, at most
        ``edge_window_m`` before it).
    edge_db, edge_window_m : float
        See ``range_at``.
    smooth_m : float
        The amplitudes are a moving average of the echo power over this much range (an odd number
        of bins; 0 or less than two bins: none) before anything else, m.
    """

    preset: str = "adaptive"
    thresholds: str = "adaptive"
    noise_db: float = 13.0
    object_db: float = 22.0
    k_noise: float = 1.5
    k_object: float = 3.0
    min_excess_db: float = 6.0
    sigma_floor_db: float | None = None
    background: str = "both"
    background_window_m: float = 1.5
    ringing_gate_m: float | None = None
    max_ringing_gate_m: float = 3.0
    ringing_margin_db: float = 3.0
    returns: str = "highest"
    pick: str = "snr"
    max_returns: int = 3
    min_separation_m: float = 0.5
    range_at: str = "edge"
    edge_db: float = 6.0
    edge_window_m: float = 1.0
    smooth_m: float = 0.1

    def __post_init__(self):
        if self.thresholds not in ("fixed", "adaptive"):
            raise SegmentError(f"thresholds must be 'fixed' or 'adaptive', got {self.thresholds!r}")
        if self.returns not in ("highest", "local_maxima"):
            raise SegmentError(f"returns must be 'highest' or 'local_maxima', got {self.returns!r}")
        if self.background not in ("local", "ring", "both"):
            raise SegmentError(f"background must be 'local', 'ring' or 'both', got {self.background!r}")
        if self.range_at not in ("peak", "edge"):
            raise SegmentError(f"range_at must be 'peak' or 'edge', got {self.range_at!r}")
        if self.pick not in ("db", "excess", "snr"):
            raise SegmentError(f"pick must be 'db', 'snr' or 'excess', got {self.pick!r}")
        if self.thresholds == "fixed" and not self.object_db >= self.noise_db:
            raise SegmentError(f"object_db ({self.object_db}) must be ≥ noise_db ({self.noise_db})")
        for name in ("k_noise", "k_object", "min_excess_db", "background_window_m", "max_ringing_gate_m",
                     "min_separation_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise SegmentError(f"{name} must be finite and ≥ 0, got {v}")
        if self.ringing_gate_m is not None and not (math.isfinite(self.ringing_gate_m) and self.ringing_gate_m >= 0):
            raise SegmentError(f"ringing_gate_m must be ≥ 0 m or None, got {self.ringing_gate_m}")
        if int(self.max_returns) != self.max_returns or self.max_returns < 1:
            raise SegmentError(f"max_returns must be a positive integer, got {self.max_returns}")


#: The two presets: seed 000's literal settings and the data-following default.
SEGMENT_PRESETS = {
    "paper": SegmentParams(preset="paper", thresholds="fixed", noise_db=13.0, object_db=22.0, ringing_gate_m=2.0,
                           returns="highest", pick="db", range_at="peak", smooth_m=0.0),
    "adaptive": SegmentParams(),
}


def segment_params(preset="adaptive", **overrides) -> SegmentParams:
    """A preset of `SEGMENT_PRESETS` (or a `SegmentParams`) with fields changed."""
    return preset_with(SEGMENT_PRESETS, preset, overrides, SegmentParams, SegmentError, "segmentation")


@dataclass(frozen=True, eq=False)
class Thresholds:
    """The thresholds a segmentation used, and why.

    A bin ``(k, i)`` (beam, range bin) passes the noise threshold when ``db ≥ level_db[k, i] +
    noise_excess_db[i]`` and the object threshold when ``db ≥ level_db[k, i] + object_excess_db[i]``
    (fixed thresholds: level 0, the excesses the fixed dB values).

    Attributes
    ----------
    preset, mode : str
        Preset name; ``"fixed"`` or ``"adaptive"``.
    background : str
        ``"none"`` (fixed), ``"ring"`` (one level per range ring) or ``"local"`` (a level per beam
        along range).
    range_m : (B,) float64
        Bin-centre range of each ring, m.
    level_db : (B,) or (N, B) float
        Background level, dB (zeros for fixed thresholds).
    ring_median_db : (B,) float64
        Median dB of each ring over the beams (whatever the mode; the ringing gate is found on it).
    spread_db : (B,) float64
        Upper spread of the excess over the level per ring, dB (NaN for fixed thresholds).
    noise_excess_db, object_excess_db : (B,) float64
        The noise and object thresholds above the level, per ring, dB.
    ringing_gate_m : float
        Bins whose centre is nearer than this were ignored, m.
    gate_source : str
        ``"fixed"`` or ``"recording"``.
    bins_considered : int
        Recorded bins beyond the gate.
    fraction_above_noise, fraction_above_object : float
        Of those, the fractions at or above the noise and at or above both thresholds (steps 1
        and 2 of seed 000 §3.1).
    why : str
        One paragraph for a person: what was used, and from what.
    """

    preset: str
    mode: str
    background: str
    range_m: np.ndarray
    level_db: np.ndarray
    ring_median_db: np.ndarray
    spread_db: np.ndarray
    noise_excess_db: np.ndarray
    object_excess_db: np.ndarray
    ringing_gate_m: float
    gate_source: str
    bins_considered: int
    fraction_above_noise: float
    fraction_above_object: float
    why: str

    @property
    def noise_db(self) -> np.ndarray:
        """Noise threshold, dB, (B,) or (N, B)."""
        return self.level_db + self.noise_excess_db

    @property
    def object_db(self) -> np.ndarray:
        """Object threshold, dB, (B,) or (N, B)."""
        return self.level_db + self.object_excess_db

    def summary(self) -> dict:
        """JSON-ready figures (medians over the bins beyond the gate)."""
        far = self.range_m >= self.ringing_gate_m

        def med(a):
            a = np.asarray(a)[..., far]
            return float(np.nanmedian(a)) if a.size and np.isfinite(a).any() else None

        return {"preset": self.preset, "mode": self.mode, "background": self.background,
                "ringing_gate_m": self.ringing_gate_m, "gate_source": self.gate_source,
                "median_noise_threshold_db": med(self.noise_db), "median_object_threshold_db": med(self.object_db),
                "median_level_db": med(self.level_db) if self.mode == "adaptive" else None,
                "median_object_excess_db": med(self.object_excess_db) if self.mode == "adaptive" else None,
                "bins_considered": self.bins_considered, "fraction_above_noise": self.fraction_above_noise,
                "fraction_above_object": self.fraction_above_object, "why": self.why}


@dataclass(frozen=True, eq=False)
class Returns:
    """Segmented returns, one row per return (columnar).

    Attributes
    ----------
    beam : (M,) int64
        Index of the beam in the `Beams` segmented.
    bin : (M,) int64
        Bin the range is taken from (the peak, or the echo's leading edge: ``range_at``).
    peak_bin : (M,) int64
        Bin of the return's highest amplitude.
    range_m : (M,) float64
        Bin-centre range of ``bin``, m.
    bearing_rad : (M,) float64
        Bearing of the beam, sonar frame, rad.
    db : (M,) float64
        Amplitude, dB.
    excess_db : (M,) float64
        Amplitude over the object threshold of its ring, dB (≥ 0).
    time_s : (M,) float64
        Ping time of the beam, s.
    rank : (M,) int64
        0 for the beam's best return (highest score), 1 for the next, …
    n_beams : int
        Beams segmented.
    bin_length_m : float
        δr of the beams, m.
    thresholds : Thresholds
        What was used, and why.
    """

    beam: np.ndarray
    bin: np.ndarray
    peak_bin: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    db: np.ndarray
    excess_db: np.ndarray
    time_s: np.ndarray
    rank: np.ndarray
    n_beams: int
    bin_length_m: float
    thresholds: Thresholds

    _COLUMNS = ("beam", "bin", "peak_bin", "range_m", "bearing_rad", "db", "excess_db", "time_s", "rank")

    def __len__(self) -> int:
        return int(self.beam.size)

    def select(self, idx) -> "Returns":
        """The returns at ``idx`` (index array, slice or boolean mask)."""
        return replace(self, **{c: getattr(self, c)[idx] for c in self._COLUMNS})

    def primary(self) -> "Returns":
        """The best return of each beam (``rank == 0``), in beam order."""
        return self.select(np.flatnonzero(self.rank == 0))

    @property
    def beams_with_return(self) -> int:
        return int(np.unique(self.beam).size)


#: The upper spread of a ring is its 84.13th percentile minus its median (one σ for a Gaussian).
UPPER_QUANTILE = 0.8413447460685429


def _ring_stats_counts(counts: np.ndarray):
    """Median and 84.13th percentile (counts) of every bin over the beams, by partial sorts of
    small integers; the median exactly as `numpy.median` (mean of the two middle values for an
    even number of beams), the percentile the order statistic of rank ``floor(0.8413 (N − 1))``."""
    x = np.ascontiguousarray(counts.T)                           # (B, N) uint8
    n = x.shape[1]
    k = sorted({(n - 1) // 2, n // 2, int(math.floor(UPPER_QUANTILE * (n - 1)))})
    part = np.partition(x, k, axis=1)
    med = 0.5 * (part[:, (n - 1) // 2].astype(np.float64) + part[:, n // 2])
    return med, part[:, int(math.floor(UPPER_QUANTILE * (n - 1)))].astype(np.float64)


def _ring_stats(beams: Beams, db: np.ndarray, valid: np.ndarray):
    """Median and upper spread (84.13th percentile − median) of the dB of each bin over the beams
    (NaN where no beam recorded the bin). The upper spread measures the background's upper tail,
    the side thresholds cut, and ignores up to 16 % of beams that see an object in the ring."""
    if valid.all() and np.ptp(beams.db_low) == 0 and np.ptp(beams.db_span) == 0:  # one mapping: on the counts
        scale = float(beams.db_span[0]) / float((1 << beams.bits) - 1)
        med, q = _ring_stats_counts(beams.intensity)
        return float(beams.db_low[0]) + scale * med, scale * (q - med)
    import warnings

    x = np.where(valid, db, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(x, axis=0)
        q = np.nanquantile(x, UPPER_QUANTILE, axis=0, method="lower")
    return med, q - med


def _opening(a: np.ndarray, width: int) -> np.ndarray:
    """Grey opening of a 1-D curve (running min then max over ``width`` samples); NaN kept."""
    if width <= 1:
        return a
    ok = np.isfinite(a)
    if not ok.any():
        return a
    lo = minimum_filter1d(np.where(ok, a, np.inf), width, mode="nearest")
    out = maximum_filter1d(np.where(ok, lo, -np.inf), width, mode="nearest")
    return np.where(ok, out, np.nan)


def _find_ringing_gate(med: np.ndarray, r: np.ndarray, dr: float, p: SegmentParams, floor_db: float):
    """Ringing gate from the ring medians (module doc): (gate_m, sentence)."""
    search = r <= 2.0 * p.max_ringing_gate_m
    finite = np.isfinite(med) & search
    if not finite.any():
        return 0.0, "no bins within the ringing search range"
    near_bg = float(np.min(med[finite]))
    level = near_bg + max(p.ringing_margin_db, floor_db)
    below = np.flatnonzero(finite & (med <= level))
    first = int(below[0])
    if first == 0:
        return 0.0, (f"no near-field ringing: the first ring's median {med[0]:.1f} dB is already within "
                     f"{level - near_bg:.1f} dB of the near background {near_bg:.1f} dB")
    gate = min((first + 1) * dr, p.max_ringing_gate_m)
    capped = (first + 1) * dr > p.max_ringing_gate_m
    return gate, (f"ringing gate {gate:.2f} m found from the recording: the ring median falls from "
                  f"{med[0]:.1f} dB at {r[0]:.2f} m to the near background {near_bg:.1f} dB (+{level - near_bg:.1f}) "
                  f"at {r[first]:.2f} m" + (f"; capped at {p.max_ringing_gate_m:g} m" if capped else ""))


def _check_beams(beams: Beams) -> float:
    if len(beams) == 0:
        raise SegmentError("no beams to segment")
    dr = beams.bin_length_m
    if np.ptp(dr) > 0.01 * float(np.median(dr)):
        raise SegmentError(f"the beams mix bin lengths {dr.min():.4g}–{dr.max():.4g} m (a range change "
                           "mid-scan): segment the parts of each setting separately")
    return float(np.median(dr))


def _smoothed_db(beams: Beams, smooth_m: float, dr: float) -> np.ndarray:
    """dB (N, B) after a centred moving average of the *power* over ``smooth_m`` of range (an odd
    number of bins; none for fewer than 2): the echo integrated over about its length, which
    tames the bin-to-bin speckle of a long echo. Bins past a beam's end stay 0 dB."""
    w = int(round(smooth_m / dr)) if smooth_m > 0 else 1
    if w < 2:
        return beams.db
    w += 1 - w % 2
    h = w // 2
    if np.ptp(beams.db_low) == 0 and np.ptp(beams.db_span) == 0:      # one dB mapping: a table of 256 powers
        scale = float(beams.db_span[0]) / float((1 << beams.bits) - 1)
        lut = np.power(10.0, 0.1 * (float(beams.db_low[0]) + scale * np.arange(256))).astype(np.float32)
        pw = lut[beams.intensity]
    else:
        pw = np.power(10.0, 0.1 * beams.db.astype(np.float32))
    pad = np.pad(pw, ((0, 0), (h, h)), mode="edge")
    acc = pad[:, :pw.shape[1]].copy()
    for k in range(1, w):                                # w shifted sums: exact, no running-sum cancellation
        acc += pad[:, k:k + pw.shape[1]]
    out = 10.0 * np.log10(np.maximum(acc / w, np.float32(1e-12)))
    return out if np.all(beams.n_bins == beams.max_bins) else np.where(beams.valid_bins, out, np.float32(0.0))


def _local_level(db: np.ndarray, block: int) -> np.ndarray:
    """Background level along each beam (N, B): medians of blocks of ``block`` bins, eroded over
    ±1 block (a wall's echo, even spread by an oblique incidence over most of a block, does not
    raise it), interpolated linearly between block centres."""
    N, B = db.shape
    nb = max(1, -(-B // block))
    padded = np.pad(db, ((0, 0), (0, nb * block - B)), mode="edge") if nb * block > B else db
    srt = np.sort(padded.reshape(N, nb, block), axis=2)
    med = 0.5 * (srt[..., (block - 1) // 2] + srt[..., block // 2])
    if nb > 2:
        ero = np.minimum(np.minimum(med[:, :-2], med[:, 1:-1]), med[:, 2:])
        med = np.concatenate([np.minimum(med[:, :1], med[:, 1:2]), ero, np.minimum(med[:, -2:-1], med[:, -1:])], 1)
    elif nb == 2:
        med = np.repeat(med.min(axis=1, keepdims=True), 2, axis=1)
    if nb == 1:
        return np.repeat(med, B, axis=1)
    f = (np.arange(B) + 0.5) / block - 0.5                  # position in block-centre units
    j = np.clip(np.floor(f).astype(np.int64), 0, nb - 2)
    t = np.clip(f - j, 0.0, 1.0)
    return med[:, j] * (1.0 - t) + med[:, j + 1] * t


def _ring_median_and_spread(x: np.ndarray):
    """Median, upper spread (84.13th percentile − median) and lower spread (median − 15.87th
    percentile) of each column of ``x`` (N, B)."""
    n = x.shape[0]
    ku, kl = int(math.floor(UPPER_QUANTILE * (n - 1))), int(math.ceil((1.0 - UPPER_QUANTILE) * (n - 1)))
    k = sorted({(n - 1) // 2, n // 2, ku, kl})
    part = np.partition(np.ascontiguousarray(x.T), k, axis=1)
    med = 0.5 * (part[:, (n - 1) // 2] + part[:, n // 2])
    return med, part[:, ku] - med, med - part[:, kl]


def _capped_spread(upper: np.ndarray, lower: np.ndarray, far: np.ndarray) -> tuple[np.ndarray, float]:
    """The upper spread of each ring, at most ``2c`` times its lower spread, ``c`` the median
    ratio of the two over the rings beyond the gate (the background's own asymmetry: log-speckle
    is skewed). Where objects fill many beams of a ring — walls at about one range from a vehicle
    crossing a pool — they swell the upper tail, not the lower: the cap keeps the threshold at the
    background's (the factor 2 leaves a ring its own spread unless objects at least double it).
    Returns ``(spread, c)``."""
    ok = far & np.isfinite(upper) & np.isfinite(lower) & (lower > 0) & (upper > 0)   # degenerate rings say nothing
    if not ok.any():
        return upper, math.nan
    c = float(np.median(upper[ok] / lower[ok]))
    return np.where(np.isfinite(lower) & (lower > 0), np.minimum(upper, 2.0 * c * lower), upper), c


def estimate_thresholds(beams: Beams, params: SegmentParams | str = "adaptive", *, _db=None) -> Thresholds:
    """The noise and object thresholds and the ringing gate for ``beams`` (module doc).

    Parameters
    ----------
    beams : Beams
        One scan (a revolution or a sweep): the adaptive statistics are taken over it.
    params : SegmentParams or str
        Settings or a preset name.

    Returns
    -------
    Thresholds
    """
    p = segment_params(params)
    dr = _check_beams(beams)
    db = _smoothed_db(beams, p.smooth_m, dr) if _db is None else _db
    valid = beams.valid_bins
    B = beams.max_bins
    r = (np.arange(B) + 0.5) * dr
    count_db = float(np.median(beams.db_span)) / float((1 << beams.bits) - 1)
    floor = 2.0 * count_db if p.sigma_floor_db is None else float(p.sigma_floor_db)
    ring_med, ring_spread = _ring_stats(beams, db, valid)
    if p.ringing_gate_m is None:
        gate, gate_why = _find_ringing_gate(ring_med, r, dr, p, floor)
        source = "recording"
    else:
        gate, gate_why, source = float(p.ringing_gate_m), f"ringing gate {p.ringing_gate_m:g} m (fixed)", "fixed"
    far = r >= gate
    if p.thresholds == "fixed":
        level = np.zeros(B)
        sp = np.full(B, np.nan)
        noise_x = np.full(B, float(p.noise_db))
        obj_x = np.full(B, float(p.object_db))
        bgname = "none"
        why = (f"fixed thresholds (preset {p.preset}): noise {p.noise_db:g} dB, object {p.object_db:g} dB "
               f"(seed 000 §3.1, for its Micron DST); {gate_why}")
    else:
        width = max(1, int(round(p.background_window_m / dr)))
        width += 1 - width % 2
        ring_level = np.where(far, _opening(np.where(far, ring_med, np.nan), width), ring_med)
        if p.background == "ring":
            level = ring_level
            how = (f"background per range ring = median of the ring over the beams, opened over {width * dr:.2f} m "
                   "of range")
        else:
            block = max(8, int(round(p.background_window_m / dr)))
            level = _local_level(db if valid.all() else np.where(valid, db, 0.0), block)
            how = (f"background along each beam = medians of {block * dr:.2f} m blocks, eroded over ±1 block "
                   "(a level per beam: walls shadow what lies behind them)")
            if p.background == "both":
                level = np.maximum(level, ring_level[None, :])
                how += (f", or the median of its range ring over the beams (opened over {width * dr:.2f} m) where "
                        "that is higher (echoes every beam sees at one range: the surface, clutter beyond a round "
                        "tank's wall)")
            level = level.astype(np.float32)
        c_asym = math.nan
        if level.ndim == 1:
            z_med, z_spread = np.zeros(B), ring_spread + (ring_med - level)
        else:
            if valid.all():
                z_med, z_up, z_lo = _ring_median_and_spread(np.subtract(db, level, dtype=np.float32))
            else:
                import warnings

                z = np.where(valid, db - level, np.nan)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    z_med = np.nanmedian(z, axis=0)
                    z_up = np.nanquantile(z, UPPER_QUANTILE, axis=0, method="lower") - z_med
                    z_lo = z_med - np.nanquantile(z, 1.0 - UPPER_QUANTILE, axis=0, method="higher")
            z_spread, c_asym = _capped_spread(z_up, z_lo, far)
        sp = np.maximum(_opening(np.where(far, z_spread, np.nan), width), floor)
        sp = np.where(far, sp, floor)
        z_med = np.where(np.isfinite(z_med), z_med, 0.0)
        noise_x = z_med + p.k_noise * sp
        obj_x = z_med + np.maximum(p.k_object * sp, p.min_excess_db)
        bgname = p.background
        why = (f"adaptive thresholds (preset {p.preset}) from the {len(beams)} beams given: {how}; upper spread of "
               f"the excess over it per ring = 84th percentile − median over the beams"
               f"{'' if not math.isfinite(c_asym) else f', at most {2 * c_asym:.2f} × its lower spread'} "
               f"(floor {floor:.2f} dB), opened "
               f"over {width * dr:.2f} m; noise = level + {p.k_noise:g}·spread, object = level + max({p.k_object:g}·"
               f"spread, {p.min_excess_db:g} dB); {gate_why}")
    consider = valid[:, far]
    n = int(np.count_nonzero(consider))
    zf = np.subtract(db[:, far], level[..., far], dtype=np.float32)
    above_noise = consider & (zf >= noise_x[far])
    fn = float(np.count_nonzero(above_noise)) / n if n else 0.0
    fo = float(np.count_nonzero(above_noise & (zf >= obj_x[far]))) / n if n else 0.0
    return Thresholds(preset=p.preset, mode=p.thresholds, background=bgname, range_m=r, level_db=level,
                      ring_median_db=ring_med, spread_db=sp, noise_excess_db=noise_x, object_excess_db=obj_x,
                      ringing_gate_m=float(gate), gate_source=source, bins_considered=n, fraction_above_noise=fn,
                      fraction_above_object=fo, why=why)


def _leading_edge(beams, db_s, z, th, beam, b, p, dr, r):
    """The leading edge of each return (``range_at="edge"``), on the *raw* amplitudes: from the
    highest raw bin within the smoothing window of the return, back over the bins within
    ``edge_db`` of it (one bin below may be a speckle fade; two end the echo) that lie beyond the
    gate and above the noise threshold of the smoothed amplitudes."""
    raw = beams.db
    w = int(round(p.smooth_m / dr)) if p.smooth_m > 0 else 1
    hs = (w + 1 - w % 2) // 2 if w >= 2 else 0
    B = raw.shape[1]
    if hs:
        win = np.clip(b[:, None] + np.arange(-hs, hs + 1)[None, :], 0, B - 1)
        bm = win[np.arange(b.size), np.argmax(raw[beam[:, None], win], axis=1)]
    else:
        bm = b
    W = max(1, int(math.ceil(p.edge_window_m / dr)))
    idx = bm[:, None] - np.arange(W + 1)[None, :]
    inside = idx >= 0
    idx = np.maximum(idx, 0)
    lvl = (raw[beam, bm] - p.edge_db)[:, None]
    cond = inside & (r[idx] >= th.ringing_gate_m) & (raw[beam[:, None], idx] >= lvl) \
        & (z[beam[:, None], idx] >= th.noise_excess_db[idx])
    cond[:, 0] = True
    two_off = ~cond[:, 1:] & ~np.c_[cond[:, 2:], np.zeros((b.size, 1), bool)]    # bins k and k+1 both out
    stop = np.argmax(np.c_[two_off, np.ones((b.size, 1), bool)], axis=1)       # first k ≥ 1 (as k − 1)
    # the edge: the last bin in the echo before the stop
    ok = cond & (np.arange(W + 1)[None, :] <= stop[:, None])
    last = W - np.argmax(ok[:, ::-1], axis=1)
    return bm - last


def segment(beams: Beams, params: SegmentParams | str = "adaptive") -> Returns:
    """Segment beams into returns (seed 000 §3.1; module doc).

    Parameters
    ----------
    beams : Beams
        One scan (the adaptive thresholds are estimated over it).
    params : SegmentParams or str
        Settings or a preset name (``"paper"``, ``"adaptive"``).

    Returns
    -------
    Returns
        Sorted by beam, then rank. A beam with no bin above the object threshold has no return.
    """
    p = segment_params(params)
    dr = _check_beams(beams)
    db = _smoothed_db(beams, p.smooth_m, dr)
    th = estimate_thresholds(beams, p, _db=db)
    B = beams.max_bins
    r = (np.arange(B) + 0.5) * dr
    z = np.subtract(db, th.level_db, dtype=np.float32)
    thr = np.maximum(th.noise_excess_db, th.object_excess_db).astype(np.float32)
    thr[r < th.ringing_gate_m] = np.inf
    ok = z >= thr
    if not np.all(beams.n_bins == B):
        ok &= beams.valid_bins
    excess = z - th.object_excess_db.astype(np.float32)
    score = np.where(ok, db if p.pick == "db" else (z if p.pick == "snr" else excess), -np.inf)
    n_beams = len(beams)
    if p.returns == "highest":
        k = np.argmax(score, axis=1)               # first of equal maxima: the nearest
        has = np.isfinite(score[np.arange(n_beams), k])
        beam = np.flatnonzero(has)
        b = k[has]
        rank = np.zeros(beam.size, np.int64)
    else:
        sep = max(1, int(round(p.min_separation_m / dr)))
        # a maximum: strictly above the `sep` bins before it, not below the `sep` after it
        padded = np.pad(score, ((0, 0), (sep, sep)), constant_values=-np.inf)
        win = np.lib.stride_tricks.sliding_window_view(padded, 2 * sep + 1, axis=1)
        left = win[..., :sep].max(-1)
        right = win[..., sep + 1:].max(-1)
        peak = np.isfinite(score) & (score > left) & (score >= right)
        beam, b = np.nonzero(peak)
        s = score[beam, b]
        order = np.lexsort((-s, beam))
        beam, b = beam[order], b[order]
        start = np.r_[0, np.flatnonzero(np.diff(beam)) + 1]
        rank = np.arange(beam.size) - np.repeat(start, np.diff(np.r_[start, beam.size]))
        keep = rank < p.max_returns
        beam, b, rank = beam[keep], b[keep], rank[keep]
    beam = beam.astype(np.int64)
    b = b.astype(np.int64)
    rb = b
    if p.range_at == "edge" and b.size:
        rb = _leading_edge(beams, db, z, th, beam, b, p, dr, r)
    return Returns(beam=beam, bin=rb, peak_bin=b, range_m=(rb + 0.5) * beams.bin_length_m[beam],
                   bearing_rad=beams.bearing_rad[beam], db=db[beam, b], excess_db=np.maximum(excess[beam, b], 0.0),
                   time_s=beams.time_s[beam], rank=rank.astype(np.int64), n_beams=n_beams, bin_length_m=dr,
                   thresholds=th)


# ------------------------------------------------------------------------------------------ despiking
@dataclass(frozen=True)
class DespikeParams:
    """Settings of `despike_returns` (module doc).

    Attributes
    ----------
    half_window : int
        Neighbours on each side in the Hampel median (window ``2·half_window + 1``).
    k : float
        Hampel threshold in robust spreads.
    sigma_floor_m : float or None
        Smallest robust spread, m (default: one bin length).
    jump_m : float or None
        A range step between consecutive returns larger than this *and* than the step a wall at
        ``max_incidence_deg`` makes over their bearing difference (``r tan(ψ_max) |Δα|``) cuts the
        sequence, m (default: 6 bin lengths).
    max_incidence_deg : float
        The most oblique wall whose range steps must not cut the sequence, degrees.
    max_beam_gap : int
        More than this many beams without a return also cut it.
    min_run : int
        Runs with fewer returns are dropped as isolated.
    """

    half_window: int = 3
    k: float = 3.0
    sigma_floor_m: float | None = None
    jump_m: float | None = None
    max_incidence_deg: float = 80.0
    max_beam_gap: int = 3
    min_run: int = 3

    def __post_init__(self):
        if int(self.half_window) != self.half_window or self.half_window < 1:
            raise SegmentError(f"half_window must be a positive integer, got {self.half_window}")
        if not (math.isfinite(self.k) and self.k > 0):
            raise SegmentError(f"k must be > 0, got {self.k}")
        if int(self.min_run) != self.min_run or self.min_run < 1:
            raise SegmentError(f"min_run must be a positive integer, got {self.min_run}")


@dataclass(frozen=True, eq=False)
class Despiked:
    """What `despike_returns` kept and dropped.

    Attributes
    ----------
    returns : Returns
        The kept returns (primary returns only, beam order).
    kept : (M,) bool
        Over the primary returns given.
    isolated : (M,) bool
        Dropped as members of runs shorter than ``min_run``.
    spikes : (M,) bool
        Dropped by the Hampel test.
    run_id : (M,) int64
        Run of each kept primary return (cuts at range jumps and beam gaps between kept returns;
        −1 for a dropped one); ``run_id[kept]`` goes with ``returns``.
    """

    returns: Returns
    kept: np.ndarray
    isolated: np.ndarray
    spikes: np.ndarray
    run_id: np.ndarray

    def summary(self) -> dict:
        return {"returns_in": int(self.kept.size), "kept": int(self.kept.sum()),
                "dropped_isolated": int(self.isolated.sum()), "dropped_spikes": int(self.spikes.sum())}


def _jumps(r0, r1, a0, a1, jump: float, tan_max: float):
    """Range steps between consecutive returns too large for one wall."""
    allowed = np.maximum(jump, tan_max * np.minimum(r0, r1) * np.abs(wrap_angle(a1 - a0)))
    return np.abs(r1 - r0) > allowed


def _runs(rng_m: np.ndarray, bearing: np.ndarray, beam: np.ndarray, n_beams: int, jump: float, tan_max: float,
          max_gap: int, closed: bool):
    """Run ids of a sequence cut at range jumps and beam gaps (a closed sequence may join its ends)."""
    m = rng_m.size
    if m == 0:
        return np.zeros(0, np.int64)
    cut = np.zeros(m, bool)
    cut[1:] = _jumps(rng_m[:-1], rng_m[1:], bearing[:-1], bearing[1:], jump, tan_max) | (np.diff(beam) > max_gap + 1)
    run = np.cumsum(cut)
    if closed and m > 1 and run[-1] > 0:
        wrap_gap = beam[0] + n_beams - beam[-1]
        if not _jumps(rng_m[-1], rng_m[0], bearing[-1], bearing[0], jump, tan_max) and wrap_gap <= max_gap + 1:
            run[run == run[-1]] = 0      # the last run continues into the first
    return run.astype(np.int64)


def _row_nanmedian(v: np.ndarray) -> np.ndarray:
    """Median of each row ignoring NaN (NaN for an all-NaN row), for short rows."""
    s = np.sort(v, axis=1)                       # NaN sort last
    n = np.count_nonzero(np.isfinite(v), axis=1)
    r = np.arange(v.shape[0])
    lo, hi = np.maximum((n - 1) // 2, 0), np.maximum(n // 2, 0)
    lo, hi = np.minimum(lo, v.shape[1] - 1), np.minimum(hi, v.shape[1] - 1)
    return np.where(n > 0, 0.5 * (s[r, lo] + s[r, hi]), np.nan)


def _windows(m: int, h: int, closed: bool):
    """Indices (m, 2h+1) of each point's window and whether each index is a real neighbour."""
    idx = np.arange(m)[:, None] + np.arange(-h, h + 1)[None, :]
    if closed:
        inside = np.ones_like(idx, bool) if m >= 2 * h + 1 else (np.abs(np.arange(-h, h + 1)) <= (m - 1) // 2)[None, :] \
            .repeat(m, 0)
        return np.mod(idx, m), inside
    inside = (idx >= 0) & (idx < m)
    return np.clip(idx, 0, m - 1), inside


def despike_returns(returns: Returns, params: DespikeParams | None = None, *, closed: bool = False) -> Despiked:
    """Drop isolated returns and range spikes along the beam sequence (module doc).

    Three passes over the primary returns, in beam order: (1) cut the sequence into runs at range
    jumps and beam gaps and drop the runs shorter than ``min_run`` (isolated returns: an outlier
    jumps away and back); (2) cut again without them (an outlier no longer splits its wall) and,
    within each run, drop the points whose range is further than ``k`` spreads from the medians
    of both their ``half_window`` neighbours before and after them (a corner's vertex is in line
    with one of its walls), the spread being the largest of 1.4826·MAD of the ``2·half_window + 1``
    neighbours, their median range step (a wall seen obliquely is a trend, not a spike) and
    ``sigma_floor_m``; (3) cut the kept points into runs once more
    (`Despiked.run_id`, for the detector). No point is moved.

    Parameters
    ----------
    returns : Returns
        Segmented returns; only the primary ones (``rank == 0``) are filtered.
    params : DespikeParams, optional
    closed : bool
        The beams make a full turn: the sequence wraps around (its last beam neighbours its first).

    Returns
    -------
    Despiked
    """
    p = params or DespikeParams()
    prim = returns.primary()
    m = len(prim)
    dr = returns.bin_length_m
    floor = dr if p.sigma_floor_m is None else float(p.sigma_floor_m)
    jump = 6.0 * dr if p.jump_m is None else float(p.jump_m)
    tan_max = math.tan(math.radians(min(max(p.max_incidence_deg, 0.0), 89.9)))

    def runs(sel):
        return _runs(prim.range_m[sel], prim.bearing_rad[sel], prim.beam[sel], returns.n_beams, jump, tan_max,
                     p.max_beam_gap, closed)

    if m == 0:
        z = np.zeros(0, bool)
        return Despiked(prim, z, z, z, np.zeros(0, np.int64))
    run1 = runs(slice(None))
    isolated = np.bincount(run1)[run1] < p.min_run
    keep1 = np.flatnonzero(~isolated)
    spikes = np.zeros(m, bool)
    if keep1.size:
        run2 = runs(keep1)
        r2 = prim.range_m[keep1]
        h = int(p.half_window)
        idx, inside = _windows(keep1.size, h, closed)
        same = inside & (run2[idx] == run2[:, None])
        vals = np.where(same, r2[idx], np.nan)
        med = _row_nanmedian(vals)
        mad = _row_nanmedian(np.abs(vals - med[:, None]))
        step = _row_nanmedian(np.abs(np.diff(vals, axis=1)))
        spread = np.fmax(np.fmax(MAD_TO_SIGMA * mad, step), floor)
        # a spike stands off the neighbours on *both* sides: the vertex of a corner is in line
        # with the points of one of its walls
        left, right = _row_nanmedian(vals[:, :h]), _row_nanmedian(vals[:, h + 1:])
        dev = np.fmin(np.abs(r2 - left), np.abs(r2 - right))
        dev = np.where(np.isfinite(dev), dev, np.abs(r2 - med))
        spikes[keep1] = dev > p.k * spread
    kept = ~isolated & ~spikes
    sel = np.flatnonzero(kept)
    run_all = np.full(m, -1, np.int64)
    run_all[sel] = runs(sel)
    return Despiked(prim.select(kept), kept, isolated, spikes, run_all)
