r"""The acoustic image as a likelihood field (seed 001 §4–5), range scans, and Fig. 2's buffers.

Seed 001 proposes to use the acoustic image ``I_i`` of a revolution *itself* as the likelihood
field of a measurement model, instead of extracting ranges and inferring a field from them (NDT,
a sum of Gaussians: Fig. 1). This module builds

- ``I_i`` as a `LikelihoodField` (`acoustic_field`): the revolution's beams, normalised (below),
  put into a Cartesian image motion-compensated to the sonar pose at the revolution's central
  time (`ulscal.msis.image.cartesian_image`, gaps filled by the nearest sample or an angular
  window, §4), then smoothed per level of a coarse-to-fine pyramid;
- ``S_j`` as a `RangeScan` (`range_scan`): revolution j's segmented returns (`ulscal.msis.segment`,
  the best return of each beam, despiked), each moved along its beam to the centroid of the
  normalised echo around it (the ridge of the same echo in a field), placed in the frame of the
  sonar at its central time (`ulscal.msis.corners.scan_points`, seed 001 eq. 4);
- the fields the paper argues against, from a range scan ``S_i`` on the same raster:
  `sog_field` (a sum of Gaussians, one per point) and `ndt_field` (NDT: a Gaussian per cell of a
  grid, four grids shifted by half a cell, Biber & Straßer; the "interpolated NDT" of Fig. 1-c);
- `Histories`: the beams, ranges and transformations histories of Fig. 2, with ``I_i``, ``S_j``
  and the dead-reckoning prior of any pair i ≠ j, cached.

Normalisation (`FieldParams`)
-----------------------------
An image in dB is not a likelihood: its level follows the time-varied gain and the receiver
noise (it rises with range), the transducer ringing and the surface/seabed rings are bright at
every bearing, and speckle makes single bins bright anywhere. Each revolution is normalised in
the polar domain, before it becomes an image:

1. **Background per range ring**: ``b_r`` = the median over the revolution's beams of the dB of
   bin r. Walls and targets occupy a few beams of a ring, so the median is the ring's
   background — noise, ringing, the surface ring (every beam sees it).
2. **Excess**: ``e = dB − b_r``. ``normalisation="linear"`` (default): the power above the
   background, ``f = clip((10^{e/10} − 1) / (10^{span/10} − 1), 0, 1)`` — 1 at ``span_db``
   (20 dB) above the background, 0.09 at 10 dB, 0.01 at 3 dB: speckle (exponential power, a
   dB spread of 5.6 dB) stays near 0, echoes stand out. ``"excess_db"``: the ramp
   ``clip((e − margin_db)/span_db, 0, 1)`` in dB (kept for comparison: it lets speckle in).
3. The image of f (quantised to 1/255) is built as above, gaps filled by an angular window of
   three head steps (``fill="window"``, triangular weights; ``"nearest"`` is kept: it leaves the
   field flat in bearing within half a step, which costs rotation accuracy); pixels no beam saw
   are 0. Pixel: the bin length, at least 0.15 m (`FieldParams.resolution_for`).
4. **Levels**: per pyramid level, f is max-pooled to the level's pixel size (at most σ/2) and
   smoothed by a Gaussian of σ (``levels_m``: 0.6 m, 0.25 m and the finest at one pixel),
   then rescaled so that its 99.9th percentile over the seen pixels is 1 (clipped there): a
   thin wall blurred over a wider Gaussian keeps its height.
5. **Floor**: the measurement model of a point is ``ε + (1 − ε) f`` (``floor`` ε = 0.1, the
   "random measurement" of a likelihood-field model): a point off the image, in a gap or on
   dark water costs ``log ε``, never ``−∞``.

The score is in `ulscal.msis.matching`.

Frames: a field's raster is that of `ulscal.msis.image.AcousticImage` — row ``i`` at ``x =
x_max_m − i·res`` (forward up), column ``j`` at ``y = y_min_m + j·res`` — in the frame
``x_world_frame`` (the sonar at the revolution's central time, from the transformations
history). A range scan's points ``p_frame_m`` are in its own frame ``x_world_frame``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from scipy.ndimage import gaussian_filter

from ulscal.geometry.se2 import oplus
from ulscal.msis.beams import Beams, MsisError, split_revolutions
from ulscal.msis.image import cartesian_image

if TYPE_CHECKING:
    from collections.abc import Sequence
    from _typeshed import StrPath
    from numpy.typing import ArrayLike
    from ulscal.msis.dead_reckoning import DeadReckoningTrack
    from ulscal.msis.poses import Poses
    from ulscal.msis.segment import SegmentParams


__all__ = ["LikelihoodError", "FieldParams", "LikelihoodField", "normalised_beams", "acoustic_field",
           "RangeScan", "range_scan", "sog_field", "ndt_field", "Histories", "DEFAULT_LEVELS_M"]

#: Smoothing σ of the pyramid levels (coarse → fine), m; the finest is at least one pixel.
DEFAULT_LEVELS_M = (0.6, 0.25, 0.1)
#: Smallest default pixel of a field, m (finer costs image-building time for little accuracy).
MIN_RESOLUTION_M = 0.15


class LikelihoodError(MsisError):
    """A field or scan that cannot be built, or a field file that cannot be read."""


@dataclass(frozen=True)
class FieldParams:
    """How an acoustic image becomes a likelihood field (module doc).

    Attributes
    ----------
    resolution_m : float or None
        Pixel size of the image, m (default: the bin length, at least 0.15 m).
    fill : str
        ``"nearest"`` or ``"window"`` (gap filling of `cartesian_image`, seed 001 §4).
    window_steps : float
        ``"window"``: width of the angular window in head steps (2: linear interpolation between
        neighbouring beams).
    normalisation : str
        ``"linear"`` (power above the background) or ``"excess_db"`` (module doc).
    background : str
        ``"ring"`` (the median of each range ring over the revolution), ``"beam"`` (a running
        median along each beam over ``background_window_m``) or ``"both"`` (the larger).
    background_window_m : float
        Window of the running median along a beam, m.
    span_db : float
        Excess over the background that maps to 1, dB.
    margin_db : float
        ``"excess_db"``: excess that maps to 0, dB.
    levels_m : tuple of float
        Smoothing σ of the pyramid levels, coarse to fine, m.
    floor : float
        ε of the measurement model ``ε + (1 − ε) f``.
    max_range_m : float or None
        Radius of the image, m (default: the farthest bin).
    """

    resolution_m: float | None = None
    fill: str = "window"
    window_steps: float = 3.0
    normalisation: str = "linear"
    background: str = "ring"
    background_window_m: float = 4.0
    span_db: float = 20.0
    margin_db: float = 3.0
    levels_m: tuple[Any, ...] = DEFAULT_LEVELS_M
    floor: float = 0.1
    max_range_m: float | None = None

    def __post_init__(self) -> None:
        if self.fill not in ("nearest", "window"):
            raise LikelihoodError(f"fill must be 'nearest' or 'window', got {self.fill!r}")
        if self.background not in ("ring", "beam", "both"):
            raise LikelihoodError(f"background must be 'ring', 'beam' or 'both', got {self.background!r}")
        if self.normalisation not in ("linear", "excess_db"):
            raise LikelihoodError(f"normalisation must be 'linear' or 'excess_db', got {self.normalisation!r}")
        if not (0.0 < self.floor < 1.0):
            raise LikelihoodError(f"floor must lie in (0, 1), got {self.floor}")
        if not (self.span_db > 0 and math.isfinite(self.span_db)):
            raise LikelihoodError(f"span_db must be > 0, got {self.span_db}")
        if not self.levels_m or any(not (s > 0 and math.isfinite(s)) for s in self.levels_m):
            raise LikelihoodError(f"levels_m must be positive smoothing widths, got {self.levels_m}")
        if self.resolution_m is not None and not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise LikelihoodError(f"resolution_m must be > 0, got {self.resolution_m}")

    def resolution_for(self, beams: Beams) -> float:
        if self.resolution_m is not None:
            return float(self.resolution_m)
        return max(MIN_RESOLUTION_M, float(np.median(beams.bin_length_m)))


@dataclass(frozen=True, eq=False)
class LikelihoodField:
    """A likelihood field on a raster: ``f ∈ [0, 1]`` per pixel (module doc).

    Attributes
    ----------
    f : (H, W) float32
        Field values (0 where nothing was seen).
    resolution_m : float
        Pixel size, m.
    x_max_m, y_min_m : float
        Centre of pixel (0, 0) in the field's frame, m.
    x_world_frame : (3,) float64
        Pose of the field's frame in the world.
    time_s : float
        Time of the frame (the revolution's central time), s.
    floor : float
        ε of the measurement model ``ε + (1 − ε) f``.
    sigma_m : float
        Smoothing of this raster, m (0: the unsmoothed base).
    kind : str
        ``"acoustic"``, ``"sog"``, ``"ndt"`` or ``"map"``.
    seen : (H, W) bool or None
        Pixels some beam sampled (acoustic fields).
    """

    f: np.ndarray
    resolution_m: float
    x_max_m: float
    y_min_m: float
    x_world_frame: np.ndarray
    time_s: float
    floor: float = 0.1
    sigma_m: float = 0.0
    kind: str = "acoustic"
    seen: np.ndarray | None = None
    _grad: list[np.ndarray] = field(default_factory=list, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.f.shape

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(y_left, y_right, x_bottom, x_top)`` of the pixel edges (for ``imshow(extent=…)``)."""
        h, w = self.shape
        r = self.resolution_m
        return (self.y_min_m - r / 2, self.y_min_m + (w - 0.5) * r, self.x_max_m - (h - 0.5) * r, self.x_max_m + r / 2)

    def rc_from_xy(self, p: ArrayLike) -> np.ndarray:
        """Pixel coordinates ``(row, col)`` (..., 2) of frame points (..., 2), m."""
        p = np.asarray(p, dtype=np.float64)
        return np.stack([(self.x_max_m - p[..., 0]) / self.resolution_m, (p[..., 1] - self.y_min_m) / self.resolution_m],
                        -1)

    def _gradients(self) -> list[np.ndarray]:
        if not self._grad:
            gr, gc = cast("tuple[np.ndarray, np.ndarray]", np.gradient(self.f.astype(np.float32)))  # a 2-D raster
            # d f / d x = −(d f / d row)/res, d f / d y = (d f / d col)/res
            self._grad.extend([(-gr / self.resolution_m).astype(np.float32), (gc / self.resolution_m).astype(np.float32)])
        return self._grad

    def _bilinear(self, p: ArrayLike, images: Sequence[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray]:
        rc = self.rc_from_xy(p)
        h, w = self.shape
        r0 = np.floor(rc[..., 0])
        c0 = np.floor(rc[..., 1])
        fr, fc = rc[..., 0] - r0, rc[..., 1] - c0
        inside = (r0 >= 0) & (c0 >= 0) & (r0 < h - 1) & (c0 < w - 1)
        ri = np.where(inside, r0, 0).astype(np.intp)
        ci = np.where(inside, c0, 0).astype(np.intp)
        w00, w01, w10, w11 = (1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc
        out: list[np.ndarray] = []
        for im in images:
            v = w00 * im[ri, ci] + w01 * im[ri, ci + 1] + w10 * im[ri + 1, ci] + w11 * im[ri + 1, ci + 1]
            out.append(np.where(inside, v, 0.0))
        return out, inside

    def lookup(self, p: ArrayLike) -> np.ndarray:
        """Bilinear ``f`` at frame points (..., 2), m; 0 off the raster."""
        (v,), _ = self._bilinear(p, [self.f])
        return v

    def lookup_with_gradient(self, p: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``f`` (...), its gradient ``df_dp`` (..., 2) in 1/m, and ``inside`` (...) at points (..., 2)."""
        gx, gy = self._gradients()
        (v, dx, dy), inside = self._bilinear(p, [self.f, gx, gy])
        return v, np.stack([dx, dy], -1), inside

    def level(self, sigma_m: float) -> "LikelihoodField":
        """This field (the unsmoothed base) max-pooled to at most σ/2 pixels, smoothed by a Gaussian of
        σ (m) and rescaled so that its 99.9th percentile over the seen pixels is 1 (module doc)."""
        res = self.resolution_m
        k = max(1, int(math.floor(0.5 * sigma_m / res + 1e-9)))
        f = self.f
        seen = self.seen if self.seen is not None else np.ones(f.shape, bool)
        if k > 1:
            h, w = (f.shape[0] // k) * k, (f.shape[1] // k) * k
            f = f[:h, :w].reshape(h // k, k, w // k, k).max(axis=(1, 3))
            seen = cast("np.ndarray", seen[:h, :w].reshape(h // k, k, w // k, k).any(axis=(1, 3)))
        r = res * k
        sig_px = max(sigma_m, r) / r
        g = gaussian_filter(f.astype(np.float32), sig_px, mode="constant", truncate=3.0)
        vals = g[seen & (g > 0)]
        top = float(np.quantile(vals, 0.999)) if vals.size else 0.0
        if top > 0:
            g = np.minimum(g / top, 1.0)
        # the pooled raster's pixel (0, 0) is centred on the mean of the k×k block it pools
        off = 0.5 * (k - 1) * res
        return replace(self, f=g.astype(np.float32), resolution_m=r, x_max_m=self.x_max_m - off,
                       y_min_m=self.y_min_m + off, sigma_m=float(max(sigma_m, r)), seen=seen, _grad=[])

    def pyramid(self, levels_m: Sequence[float] = DEFAULT_LEVELS_M) -> tuple["LikelihoodField", ...]:
        """`level` for each σ (coarse to fine); the finest is at least one pixel."""
        return tuple(self.level(max(s, self.resolution_m)) for s in levels_m)

    # ---- storage ------------------------------------------------------------------------------
    def save(self, path: StrPath) -> Path:
        """Write to ``.npz`` (atomically); `LikelihoodField.load` reads it back."""
        import json

        from ulscal.io.files import atomic_output

        meta = {"format": "ulscal.likelihood_field", "version": 1, "resolution_m": self.resolution_m,
                "x_max_m": self.x_max_m, "y_min_m": self.y_min_m, "time_s": self.time_s, "floor": self.floor,
                "sigma_m": self.sigma_m, "kind": self.kind}
        arrays = {"f": self.f, "x_world_frame": np.asarray(self.x_world_frame, dtype=np.float64)}
        if self.seen is not None:
            arrays["seen"] = self.seen
        with atomic_output(Path(path)) as fh:
            np.savez_compressed(fh, meta=np.array(json.dumps(meta)), **arrays)  # type: ignore[arg-type]  # no key is allow_pickle
        return Path(path)

    @classmethod
    def load(cls, path: StrPath) -> "LikelihoodField":
        """Read a field written by `save`; raises `LikelihoodError` naming the file."""
        import json
        import zipfile

        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                f = z["f"].astype(np.float32)
                xw = z["x_world_frame"].astype(np.float64)
                seen = z["seen"].astype(bool) if "seen" in z.files else None
        except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise LikelihoodError(f"{path}: not a likelihood field written by ulscal ({e})") from None
        if meta.get("format") != "ulscal.likelihood_field" or f.ndim != 2 or xw.shape != (3,):
            raise LikelihoodError(f"{path}: not a likelihood field written by ulscal")
        return cls(f=f, resolution_m=float(meta["resolution_m"]), x_max_m=float(meta["x_max_m"]),
                   y_min_m=float(meta["y_min_m"]), x_world_frame=xw, time_s=float(meta["time_s"]),
                   floor=float(meta["floor"]), sigma_m=float(meta["sigma_m"]), kind=str(meta["kind"]), seen=seen)


# ============================================================================= acoustic field
def normalised_beams(beams: Beams, params: FieldParams | None = None) -> tuple[Beams, np.ndarray]:
    """Beams whose counts are the normalised field ``255 f`` (steps 1–2 of the module doc).

    Returns
    -------
    beams_f : Beams
        The same beams with ``intensity = round(255 f)``, ``db_low = 0``, ``db_span = 255``, so that
        ``beams_f.db`` is ``255 f``.
    background_db : (B,) or (N, B) float64
        The background, dB: per range ring (``background="ring"``), or per beam and bin
        (``"beam"``, ``"both"``).
    """
    p = params or FieldParams()
    db = beams.db.astype(np.float64)
    valid = beams.valid_bins
    d = np.where(valid, db, np.nan)
    with np.errstate(all="ignore"):
        ring = np.nanmedian(d, axis=0)
    ring = np.where(np.isfinite(ring), ring, 0.0)
    if p.background == "ring":
        bg = ring
        e = db - bg[None, :]
    else:
        from scipy.ndimage import median_filter

        w = max(3, 2 * int(round(0.5 * p.background_window_m / float(np.median(beams.bin_length_m)))) + 1)
        local = median_filter(np.where(valid, db, ring[None, :]), size=(1, w), mode="nearest")
        bg = local if p.background == "beam" else np.maximum(local, ring[None, :])
        e = db - bg
    if p.normalisation == "linear":
        f = (np.power(10.0, e / 10.0) - 1.0) / (10.0 ** (p.span_db / 10.0) - 1.0)
    else:
        f = (e - p.margin_db) / p.span_db
    f = np.where(valid, np.clip(f, 0.0, 1.0), 0.0)
    counts = np.rint(255.0 * f).astype(np.uint8)
    out = replace(beams, intensity=counts, db_low=np.zeros(len(beams)), db_span=np.full(len(beams), 255.0), bits=8)
    return out, bg


def acoustic_field(beams: Beams, *, poses: Poses | None = None, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0), params: FieldParams | None = None,
                   centre_time_s: float | None = None) -> LikelihoodField:
    """``I_i``: one revolution's acoustic image as a likelihood field (the unsmoothed base; take its
    `LikelihoodField.pyramid` to match).

    Parameters
    ----------
    beams : Beams
        One revolution (or sweep).
    poses : ulscal.msis.poses.Poses, optional
        Vehicle poses for motion compensation (None: static, the field is in the sonar frame).
    x_vehicle_sonar : (3,) array_like
        Mounting of the sonar on the vehicle.
    params : FieldParams, optional
    centre_time_s : float, optional
        Time of the field's frame (default mid-revolution).

    Returns
    -------
    LikelihoodField
    """
    p = params or FieldParams()
    if len(beams) < 2:
        raise LikelihoodError(f"an acoustic field needs a revolution of beams, got {len(beams)}")
    bf, _ = normalised_beams(beams, p)
    d = np.abs(np.diff(np.unwrap(beams.head_angle_rad)))
    d = d[d > 1e-9]
    window = p.window_steps * float(np.median(d)) if (p.fill == "window" and d.size) else None
    img = cartesian_image(bf, resolution_m=p.resolution_for(beams), fill=p.fill, window_rad=window, poses=poses,
                          x_vehicle_sonar=x_vehicle_sonar, centre_time_s=centre_time_s, max_range_m=p.max_range_m)
    seen = np.isfinite(img.image_db)
    f = np.where(seen, img.image_db / 255.0, 0.0).astype(np.float32)
    return LikelihoodField(f=f, resolution_m=img.resolution_m, x_max_m=img.x_max_m, y_min_m=img.y_min_m,
                           x_world_frame=np.asarray(img.x_world_frame, dtype=np.float64), time_s=float(img.time_s),
                           floor=p.floor, sigma_m=0.0, kind="acoustic", seen=seen)


# ============================================================================= range scans
@dataclass(frozen=True, eq=False)
class RangeScan:
    """``S_j``: one revolution's returns in the frame of the sonar at its central time.

    Attributes
    ----------
    p_frame_m : (M, 2) float64
        Points, m.
    x_world_frame : (3,) float64
        Pose of the frame in the world (zeros when static).
    time_s : float
        Time of the frame, s.
    beam : (M,) int64
        Beam of each point in the revolution.
    range_m : (M,) float64
        Range of each return, m.
    run_id : (M,) int64
        Continuous runs of the sequence (despiking).
    cov_frame_m2 : (M, 2, 2) float64
        Point covariances (range and bearing quantisation and beam width, `ulscal.msis.corners`).
    n_beams : int
        Beams of the revolution.
    """

    p_frame_m: np.ndarray
    x_world_frame: np.ndarray
    time_s: float
    beam: np.ndarray
    range_m: np.ndarray
    run_id: np.ndarray
    cov_frame_m2: np.ndarray
    n_beams: int

    def __len__(self) -> int:
        return int(self.beam.size)


def range_scan(beams: Beams, *, poses: Poses | None = None, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0),
               segmentation: SegmentParams | str = "adaptive",
               despike: bool = True, centroid_m: float | None = 0.5, params: FieldParams | None = None,
               centre_time_s: float | None = None) -> RangeScan:
    """``S_j``: segment a revolution (`ulscal.msis.segment.segment`, the best return of each beam),
    drop isolated returns and spikes (`despike_returns`), and place the points in the frame of the
    sonar at the central time (`ulscal.msis.corners.scan_points`).

    With ``centroid_m`` (default 0.5 m), each return's range is moved to the centroid of the
    normalised field ``f`` (`normalised_beams`, the same as the image's) of its beam within
    ± ``centroid_m`` of the segmented bin: the point where the likelihood field of the same echo
    has its ridge. The segmentation's range (the echo's leading edge or peak) lies in front of that
    ridge by up to half the echo's length, which would pull a scan outward on its field — a
    translation bias wherever the walls are not all around (measured: 2–8 cm noise-free in the
    harbour without it).
    """
    from ulscal.msis.corners import scan_points
    from ulscal.msis.segment import despike_returns, segment

    ret = segment(beams, segmentation).primary()
    span = float(np.ptp(np.unwrap(beams.head_angle_rad))) if len(beams) > 1 else 0.0
    closed = span >= 2 * math.pi * (1 - 1.5 / max(len(beams), 1))
    run_id = None
    if despike and len(ret):
        d = despike_returns(ret, closed=closed)
        ret = d.returns
        run_id = d.run_id[d.kept]
    if centroid_m is not None and centroid_m > 0 and len(ret):
        bf, _ = normalised_beams(beams, params)
        f = bf.intensity.astype(np.float64)
        dr = beams.bin_length_m[ret.beam]
        w = int(math.ceil(centroid_m / float(np.median(beams.bin_length_m))))
        b0 = np.rint(ret.range_m / dr - 0.5).astype(np.int64)
        idx = b0[:, None] + np.arange(-w, w + 1)[None, :]
        ok = (idx >= 0) & (idx < beams.n_bins[ret.beam][:, None])
        wt = np.where(ok, f[ret.beam[:, None], np.clip(idx, 0, beams.max_bins - 1)], 0.0)
        has = wt.sum(1) > 0
        cen = np.where(has, (wt * (idx + 0.5)).sum(1) / np.where(has, wt.sum(1), 1.0), b0 + 0.5)
        ret = replace(ret, range_m=cen * dr)
    pts = scan_points(beams, ret, poses=poses, x_vehicle_sonar=x_vehicle_sonar, centre_time_s=centre_time_s,
                      run_id=run_id)
    return RangeScan(p_frame_m=pts.p_frame_m, x_world_frame=np.asarray(pts.x_world_frame, dtype=np.float64),
                     time_s=float(pts.time_frame_s), beam=pts.beam, range_m=pts.range_m, run_id=pts.run_id,
                     cov_frame_m2=pts.cov_frame_m2, n_beams=pts.n_beams)


# ============================================================================= range-based fields
def _raster_like(scan: RangeScan, resolution_m: float, margin_m: float) -> tuple[int, int, float, float]:
    """An empty raster around a scan's points (and its origin), field-image layout."""
    p = np.vstack([scan.p_frame_m, np.zeros((1, 2))])
    lo = np.floor((p.min(0) - margin_m) / resolution_m) * resolution_m
    hi = np.ceil((p.max(0) + margin_m) / resolution_m) * resolution_m
    h = int(round((hi[0] - lo[0]) / resolution_m)) + 1
    w = int(round((hi[1] - lo[1]) / resolution_m)) + 1
    return h, w, float(hi[0]), float(lo[1])


def sog_field(scan: RangeScan, *, sigma_m: float = 0.25, resolution_m: float = 0.15, floor: float = 0.1
              ) -> LikelihoodField:
    """A sum-of-Gaussians field of a range scan (one isotropic Gaussian of σ per point), rasterised:
    the points are splatted bilinearly and blurred. The base is the splat (σ = 0); its levels add
    their own σ in quadrature with ``sigma_m`` (so the finest level is the SoG of σ)."""
    if len(scan) == 0:
        raise LikelihoodError("a sum-of-Gaussians field needs points: the scan is empty")
    h, w, x_max, y_min = _raster_like(scan, resolution_m, 4.0 * sigma_m + 2.0)
    rc = np.stack([(x_max - scan.p_frame_m[:, 0]) / resolution_m, (scan.p_frame_m[:, 1] - y_min) / resolution_m], -1)
    img = np.zeros((h, w), np.float64)
    r0 = np.floor(rc[:, 0]).astype(int)
    c0 = np.floor(rc[:, 1]).astype(int)
    fr, fc = rc[:, 0] - r0, rc[:, 1] - c0
    for dr, dc, wt in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc), (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        np.add.at(img, (r0 + dr, c0 + dc), wt)
    img = gaussian_filter(img, sigma_m / resolution_m, mode="constant")
    img = img / max(float(img.max()), 1e-12)
    return LikelihoodField(f=img.astype(np.float32), resolution_m=resolution_m, x_max_m=x_max, y_min_m=y_min,
                           x_world_frame=scan.x_world_frame.copy(), time_s=scan.time_s, floor=floor, sigma_m=0.0,
                           kind="sog", seen=None)


def ndt_field(scan: RangeScan, *, cell_m: float = 4.0, resolution_m: float = 0.15, min_points: int = 3,
              min_sigma_m: float = 0.1, floor: float = 0.1) -> LikelihoodField:
    """NDT of a range scan (Biber & Straßer 2003): per cell of a ``cell_m`` grid with at least
    ``min_points`` points, a Gaussian ``exp(−½ dᵀ Σ⁻¹ d)`` of the points' mean and covariance (its
    smaller eigenvalue raised to ``min_sigma_m²`` and to 1 % of the larger one); four grids shifted
    by half a cell, summed; rasterised and scaled to a maximum of 1."""
    if len(scan) < min_points:
        raise LikelihoodError(f"NDT needs at least {min_points} points, the scan has {len(scan)}")
    h, w, x_max, y_min = _raster_like(scan, resolution_m, cell_m)
    xs = x_max - resolution_m * np.arange(h)
    ys = y_min + resolution_m * np.arange(w)
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)     # (H, W, 2)
    acc = np.zeros((h, w))
    pts = scan.p_frame_m
    for ox, oy in ((0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5)):
        off = np.array([ox, oy]) * cell_m
        cell = np.floor((pts - off) / cell_m).astype(np.int64)
        keys, inv, cnt = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        good = np.flatnonzero(cnt >= min_points)
        if good.size == 0:
            continue
        mu = np.zeros((keys.shape[0], 2))
        ci = np.zeros((keys.shape[0], 2, 2))
        for g in good:
            q = pts[inv == g]
            mu[g] = q.mean(0)
            ev, V = np.linalg.eigh(np.cov(q.T))
            ev = np.maximum(ev, max(min_sigma_m ** 2, 0.01 * ev[-1]))
            ci[g] = (V / ev) @ V.T
        # each pixel's cell in this grid, looked up in a table over the cells' index range
        lo = keys.min(0)
        table = np.full(tuple(keys.max(0) - lo + 1), -1, np.int64)
        table[keys[good, 0] - lo[0], keys[good, 1] - lo[1]] = good
        pc = np.floor((P - off) / cell_m).astype(np.int64) - lo
        ok = (pc[..., 0] >= 0) & (pc[..., 1] >= 0) & (pc[..., 0] < table.shape[0]) & (pc[..., 1] < table.shape[1])
        g_px = np.full((h, w), -1, np.int64)
        g_px[ok] = table[pc[ok][:, 0], pc[ok][:, 1]]
        sel = g_px >= 0
        gi = g_px[sel]
        d = P[sel] - mu[gi]
        acc[sel] += np.exp(-0.5 * np.einsum("ki,kij,kj->k", d, ci[gi], d))
    acc = acc / max(float(acc.max()), 1e-12)
    return LikelihoodField(f=acc.astype(np.float32), resolution_m=resolution_m, x_max_m=x_max, y_min_m=y_min,
                           x_world_frame=scan.x_world_frame.copy(), time_s=scan.time_s, floor=floor, sigma_m=0.0,
                           kind="ndt", seen=None)


# ============================================================================= Fig. 2's buffers
class Histories:
    """The beams, ranges and transformations histories of seed 001's Fig. 2, with ``I_i`` and ``S_j``.

    Parameters
    ----------
    beams : Beams
        The recording (the beams history).
    track : ulscal.msis.dead_reckoning.DeadReckoningTrack
        The transformations history (`ekf_dead_reckoning`, `static_track`, `track_from_poses`).
    x_vehicle_sonar : (3,) array_like
        Mounting of the sonar on the vehicle.
    params : FieldParams, optional
    segmentation : str or SegmentParams
        Of the range scans.

    Attributes
    ----------
    slices : list of slice
        Beam slices of the full revolutions (`split_revolutions`).

    Raises
    ------
    LikelihoodError
        Fewer than two full revolutions.
    PoseCoverageError
        A track that does not cover the recording.
    """

    def __init__(self, beams: Beams, track: DeadReckoningTrack, *, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0),
                 params: FieldParams | None = None, segmentation: str | SegmentParams = "adaptive",
                 min_revolutions: int = 2) -> None:
        from ulscal.msis.dead_reckoning import check_covers

        self.beams = beams
        self.track = track
        self.x_vehicle_sonar = np.asarray(x_vehicle_sonar, dtype=np.float64)
        self.params = params or FieldParams()
        self.segmentation = segmentation
        rev = split_revolutions(beams)
        self.slices = rev.slices("full") or (rev.slices("sweep") if rev.mode == "sector" else [])
        if len(self.slices) < min_revolutions:
            raise LikelihoodError(f"the recording has {len(self.slices)} full revolution(s) ({len(beams)} beams): "
                                  f"matching needs at least {min_revolutions}")
        check_covers(track, beams.time_s, "the recording")
        self._poses = None if track.static else track.poses()
        self._bases: dict[int, LikelihoodField] = {}
        #: Field pyramids by revolution (the acoustic field) or by ``(method, revolution)`` (the
        #: fields of `ulscal.msis.matching` inferred from a range scan).
        self._fields: dict[int | tuple[str, int], tuple[LikelihoodField, ...]] = {}
        self._scans: dict[int, RangeScan] = {}

    def __len__(self) -> int:
        return len(self.slices)

    def revolution(self, i: int) -> Beams:
        return self.beams.select(self.slices[i])

    def centre_time_s(self, i: int) -> float:
        t = self.beams.time_s[self.slices[i]]
        return float(0.5 * (t[0] + t[-1]))

    def x_world_sonar(self, i: int) -> np.ndarray:
        """Dead-reckoned pose of revolution i's frame (the sonar at its central time), (3,)."""
        if self._poses is None:
            return oplus(self.track.state[0, :3], self.x_vehicle_sonar)
        x: np.ndarray = self._poses.sonar_at(np.array([self.centre_time_s(i)]), self.x_vehicle_sonar)[0]
        return x

    def field_base(self, i: int) -> LikelihoodField:
        """``I_i`` unsmoothed (`acoustic_field`)."""
        if i not in self._bases:
            self._bases[i] = acoustic_field(self.revolution(i), poses=self._poses,
                                            x_vehicle_sonar=self.x_vehicle_sonar, params=self.params)
        return self._bases[i]

    def field(self, i: int) -> tuple[LikelihoodField, ...]:
        """The pyramid of ``I_i`` (coarse to fine)."""
        if i not in self._fields:
            self._fields[i] = self.field_base(i).pyramid(self.params.levels_m)
        return self._fields[i]

    def scan(self, j: int) -> RangeScan:
        """``S_j``."""
        if j not in self._scans:
            self._scans[j] = range_scan(self.revolution(j), poses=self._poses, x_vehicle_sonar=self.x_vehicle_sonar,
                                        segmentation=self.segmentation, params=self.params)
        return self._scans[j]

    def prior(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Dead-reckoning prior of ``x_ij`` (the pose of frame j in frame i) and its covariance."""
        if self.track.static:
            return np.zeros(3), np.zeros((3, 3))
        return self.track.relative(self.centre_time_s(i), self.centre_time_s(j), self.x_vehicle_sonar)
