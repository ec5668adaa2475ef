r"""Acoustic images: polar (beam × bin) and Cartesian, gaps filled, optionally motion-compensated.

The Cartesian image is built *pixel by pixel* (inverse mapping, so no pixel is left empty by
the spreading of the beams with range): for the centre of each pixel ``p`` the beams around its
bearing are found, and each candidate beam ``k`` is asked for the bin at ``p``'s range *from
that beam's own origin* and for ``p``'s angle off that beam's axis,

.. math::  ρ_k = \lVert p - o_k \rVert, \qquad δ_k = \operatorname{wrap}(\operatorname{atan2}(p - o_k) - φ_k),

where ``o_k`` and ``φ_k`` are the beam's origin and direction in the image frame. Two gap
fillers (seed 001 §4, Fig. 4):

- ``"nearest"``: the sample of the beam with the smallest ``|δ_k|`` (Fig. 4-b);
- ``"window"``: the samples of every beam with ``|δ_k| < w/2``, averaged with triangular
  weights ``1 − 2|δ_k|/w`` (the angular window of Fig. 1-a).

A pixel further than 0.75 of the median beam spacing from every beam (outside a sector, or in a
gap left by lost beams) is empty (NaN), as is one beyond the last bin.

Motion compensation (seed 001 eqs. 3–4): with a pose series, every beam is placed by the sonar
pose at its ping time, ``x_c_k = ⊖ x_world_c ⊕ x_world_sonar(t_k)``, in the frame of the sonar at
the scan's central time ``t_c``; without one the vehicle is static and the image is in the
sonar frame. Beams are taken in the order of their bearings in the image frame, so motion that
reorders them is handled; a pixel's nearest beam is found by a fixed-point search (from the
centre, then repeatedly from the origin of the beam found last, at most 16 rounds, each round
only over the pixels whose beam changed) and its two neighbours; a moving 500-bin × 200-beam
revolution at 0.15 m takes 0.25 s (nearest) / 0.43 s (window) on one core. On a vehicle moving 18 m during a 15 m-range turn (tests/test_msis_beams.py) 1.3 %
of the pixels that some beam sees within 0.75 step are left empty; none is filled wrongly.

Image layout: row ``i``, column ``j`` is the pixel centred at ``x = x_max_m − i·res`` (forward
up), ``y = y_min_m + j·res`` (starboard right): the view from above of a sonar whose x axis
points up the page.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ulscal.geometry.se2 import ominus, oplus
from ulscal.msis.beams import Beams, MsisError

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike

    from ulscal.msis.poses import Poses

__all__ = ["ImageError", "AcousticImage", "cartesian_image", "polar_image", "beam_poses_in_frame"]

TWO_PI = 2.0 * math.pi


class ImageError(MsisError):
    """An image that cannot be built (no beams, bad resolution, too large)."""


@dataclass(frozen=True, eq=False)
class AcousticImage:
    """A Cartesian acoustic image.

    Attributes
    ----------
    image_db : (H, W) float32
        Echo amplitude, dB; NaN where no beam sampled the pixel.
    resolution_m : float
        Pixel size, m.
    x_max_m, y_min_m : float
        Coordinates of the centre of pixel (0, 0) in the image frame (module doc).
    x_world_frame : (3,) float64
        Pose of the image frame in the world (the sonar at the scan's central time; zeros for a
        static scan in its own sonar frame).
    time_s : float
        Central time of the scan, s.
    """

    image_db: np.ndarray
    resolution_m: float
    x_max_m: float
    y_min_m: float
    x_world_frame: np.ndarray
    time_s: float

    @property
    def shape(self) -> tuple[int, int]:
        return self.image_db.shape

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(y_left, y_right, x_bottom, x_top)`` of the pixel edges, for ``imshow(extent=…)``."""
        h, w = self.shape
        r = self.resolution_m
        return (self.y_min_m - r / 2, self.y_min_m + (w - 0.5) * r, self.x_max_m - (h - 0.5) * r, self.x_max_m + r / 2)

    def xy_from_rc(self, rc: ArrayLike) -> np.ndarray:
        """Image-frame points (..., 2) of pixel coordinates (..., 2) ``(row, col)`` (sub-pixel allowed)."""
        rc = np.asarray(rc, dtype=np.float64)
        return np.stack([self.x_max_m - rc[..., 0] * self.resolution_m, self.y_min_m + rc[..., 1] * self.resolution_m], -1)

    def rc_from_xy(self, p: ArrayLike) -> np.ndarray:
        """Pixel coordinates (..., 2) ``(row, col)`` of image-frame points (..., 2), m."""
        p = np.asarray(p, dtype=np.float64)
        return np.stack([(self.x_max_m - p[..., 0]) / self.resolution_m, (p[..., 1] - self.y_min_m) / self.resolution_m], -1)

    def lookup(self, p: ArrayLike, *, outside: float = float("nan")) -> np.ndarray:
        """Bilinear look-up of the image (dB) at image-frame points (..., 2); ``outside`` off the image
        or where a neighbour is empty."""
        rc = self.rc_from_xy(p)
        h, w = self.shape
        r0 = np.floor(rc[..., 0]).astype(np.int64)
        c0 = np.floor(rc[..., 1]).astype(np.int64)
        fr, fc = rc[..., 0] - r0, rc[..., 1] - c0
        inside = (r0 >= 0) & (c0 >= 0) & (r0 < h - 1) & (c0 < w - 1)
        r0c, c0c = np.where(inside, r0, 0), np.where(inside, c0, 0)
        im = self.image_db
        v = ((1 - fr) * (1 - fc) * im[r0c, c0c] + (1 - fr) * fc * im[r0c, c0c + 1]
             + fr * (1 - fc) * im[r0c + 1, c0c] + fr * fc * im[r0c + 1, c0c + 1])
        return np.where(inside & np.isfinite(v), v, outside)


def polar_image(beams: Beams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polar image: dB per beam and bin, in time order.

    Returns
    -------
    image_db : (N, B) float32
        NaN past each beam's last bin.
    bearing_rad : (N,) float64
        Beam bearings, sonar frame.
    range_m : (N, B) float64
        Bin-centre ranges.
    """
    img = beams.db
    img[~beams.valid_bins] = np.nan
    return img, beams.bearing_rad, beams.bin_range_m()


def beam_poses_in_frame(beams: Beams, poses: Poses | None = None, *, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0),
                        centre_time_s: float | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Each beam's sonar pose in the frame of the sonar at the central time (seed 001 eq. 4).

    Returns
    -------
    x_c_k : (N, 3) float64
        Pose of beam k's sonar frame in the image frame.
    x_world_c : (3,) float64
        Pose of the image frame in the world.
    t_c : float
        The central time, s.
    """
    n = len(beams)
    t = beams.time_s
    t_c = float(0.5 * (t[0] + t[-1])) if centre_time_s is None else float(centre_time_s)
    if poses is None:
        return np.zeros((n, 3)), np.zeros(3), t_c
    x_ws = poses.sonar_at(t, x_vehicle_sonar)
    x_wc = poses.sonar_at(np.array([t_c]), x_vehicle_sonar)[0]
    return oplus(ominus(x_wc), x_ws), x_wc, t_c


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-π, π) (internal: the sign at exactly ±π does not matter here)."""
    wrapped: np.ndarray = np.mod(a + math.pi, TWO_PI) - math.pi
    return wrapped


def _sector_box(phs: np.ndarray, origin: np.ndarray, r_max: float,
                margin_rad: float) -> tuple[float, float, float, float]:
    """Bounding box ``(x_lo, x_hi, y_lo, y_hi)`` of a sector's wedge (bearings ``phs`` sorted in
    [0, 2π), beam origins ``origin`` (N, 2)); the sector is the complement of the widest gap."""
    gaps = np.diff(np.r_[phs, phs[0] + TWO_PI])
    g = int(np.argmax(gaps))
    start = phs[(g + 1) % phs.size]
    width = TWO_PI - gaps[g]
    a = start - margin_rad + np.linspace(0.0, width + 2 * margin_rad, 181)
    pts = np.concatenate([origin, r_max * np.stack([np.cos(a), np.sin(a)], -1)])
    return pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max()


def _median_step(phi_sorted: np.ndarray, full: bool) -> float:
    d = np.diff(phi_sorted)
    if full:
        d = np.r_[d, phi_sorted[0] + TWO_PI - phi_sorted[-1]]
    d = d[d > 1e-7]
    return float(np.median(d)) if d.size else 1e-3


#: Most fixed-point rounds of the motion-compensated beam search (`cartesian_image`).
_MOTION_ROUNDS = 16


class _BeamLookup:
    """The beams of a scan sorted by bearing in the image frame, asked about pixels (`cartesian_image`).

    Parameters
    ----------
    beams : Beams
    db : (K, B) float32
        ``beams.db``.
    phi : (K,) float64
        Beam directions in the image frame, rad in [0, 2π).
    order : (K,) int
        Beam indices in the order of ``phi`` (stable).
    origin : (K, 2) float64
        Beam origins in the image frame, m.
    P : (Q, 2) float64
        Pixel centres in the image frame, m.
    full : bool
        A full turn (bearings wrap around) rather than a sector.
    static : bool
        Every beam starts at the frame's origin (no pose series).
    """

    def __init__(self, beams: Beams, db: np.ndarray, phi: np.ndarray, order: np.ndarray, origin: np.ndarray,
                 P: np.ndarray, *, full: bool, static: bool):
        self.beams, self.db, self.phi, self.order, self.origin, self.P = beams, db, phi, order, origin, P
        self.full, self.static = full, static
        self.phs = phi[order]
        self.n = self.phs.size
        self.rho0 = np.hypot(P[:, 0], P[:, 1])
        self.alpha0 = np.mod(np.arctan2(P[:, 1], P[:, 0]), TWO_PI)

    def neighbour(self, js: np.ndarray, dj: int) -> np.ndarray:
        """Sorted index ``js + dj``: wrapped around a full turn, clipped to the ends of a sector."""
        out: np.ndarray = (js + dj) % self.n if self.full else np.clip(js + dj, 0, self.n - 1)
        return out

    def nearest_sorted(self, alpha: np.ndarray) -> np.ndarray:
        """Sorted index of the beam whose bearing is nearest to each of the angles ``alpha`` (rad)."""
        phs, n = self.phs, self.n
        j = np.searchsorted(phs, alpha)
        if self.full:
            a, b = (j - 1) % n, j % n
        else:
            a, b = np.clip(j - 1, 0, n - 1), np.clip(j, 0, n - 1)
        da = np.abs(_wrap(alpha - phs[a]))
        db_ = np.abs(_wrap(alpha - phs[b]))
        return np.where(da <= db_, a, b)

    def offset_and_range(self, k_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For each pixel and the beam of sorted index ``k_sorted`` (Q,): the beam's index (Q,), the
        pixel's range from the beam's origin (Q,) m, and its angle off the beam's axis (Q,) rad."""
        kb = self.order[k_sorted]
        if self.static:  # every beam starts at the origin: one range and bearing per pixel
            return kb, self.rho0, _wrap(self.alpha0 - self.phi[kb])
        d = self.P - self.origin[kb]
        return kb, np.hypot(d[:, 0], d[:, 1]), _wrap(np.arctan2(d[:, 1], d[:, 0]) - self.phi[kb])

    def sample(self, kb: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dB (Q,) of beam ``kb`` at range ``rho`` (m; NaN beyond its last bin), and whether it has that bin."""
        beams = self.beams
        b = np.floor(rho / beams.bin_length_m[kb]).astype(np.int64)
        ok = b < beams.n_bins[kb]
        return np.where(ok, self.db[kb, np.where(ok, b, 0)], np.nan), ok

    def nearest_beams(self) -> np.ndarray:
        """(Q,) sorted index of each pixel's nearest beam by bearing; with motion, the fixed point of
        the search from the origin of the beam found last (module doc)."""
        js = self.nearest_sorted(self.alpha0)
        if self.static:
            return js
        # fixed point: the beam nearest to the pixel's bearing as seen from the origin of the
        # beam found last (the origins move: one correction is not enough when the vehicle
        # moves far in a turn); stops when no pixel changes its beam, at most _MOTION_ROUNDS
        # (only the pixels whose beam changed in the last round are looked at again: the others
        # would give the same answer)
        active = np.arange(self.P.shape[0])
        for _ in range(_MOTION_ROUNDS):
            kb = self.order[js[active]]
            d = self.P[active] - self.origin[kb]
            new = self.nearest_sorted(np.mod(np.arctan2(d[:, 1], d[:, 0]), TWO_PI))
            changed = new != js[active]
            if not changed.any():
                break
            active = active[changed]
            js[active] = new[changed]
        return js


def _fill_nearest(look: _BeamLookup, js: np.ndarray, max_off: float) -> np.ndarray:
    """Per pixel (Q,) the dB of the beam with the smallest angle off its axis (the nearest beam
    ``js`` or, with motion, one of its two neighbours); NaN further than ``max_off`` (rad)."""
    best_kb, best_rho, best_d = look.offset_and_range(js)
    for dj in (() if look.static else (-1, 1)):  # the neighbours may be nearer from their own origins
        kb, rho, delta = look.offset_and_range(look.neighbour(js, dj))
        better = np.abs(delta) < np.abs(best_d)
        best_kb = np.where(better, kb, best_kb)
        best_rho = np.where(better, rho, best_rho)
        best_d = np.where(better, delta, best_d)
    val, ok = look.sample(best_kb, best_rho)
    return np.where(ok & (np.abs(best_d) <= max_off), val, np.nan)


def _fill_window(look: _BeamLookup, js: np.ndarray, w: float, step: float) -> np.ndarray:
    """Per pixel (Q,) the triangular-weighted mean dB of the beams less than ``w/2`` (rad) off their
    axis, searched within ``w/2`` of the nearest beam ``js`` (``step``: beam spacing, rad); NaN if none."""
    full, n = look.full, look.n
    Q = look.P.shape[0]
    half = 0.5 * w
    kmax = int(math.ceil(half / max(step, 1e-9))) + 1
    acc = np.zeros(Q)
    wsum = np.zeros(Q)
    seen = np.full((Q,), -1, dtype=np.int64)
    for dj in range(-kmax, kmax + 1):
        cand = (js + dj) % n if full else js + dj
        valid = (cand >= 0) & (cand < n) if not full else np.ones(Q, bool)
        if not full and not valid.any():
            continue
        cand = np.clip(cand, 0, n - 1)
        valid &= ~((not full) & (cand == seen))  # a clipped index must not count twice
        seen = np.where(valid, cand, seen)
        kb, rho, delta = look.offset_and_range(cand)
        wt = np.where(valid, np.clip(1.0 - np.abs(delta) / half, 0.0, None), 0.0)
        val, ok = look.sample(kb, rho)
        wt = np.where(ok, wt, 0.0)
        acc += wt * np.where(ok, val, 0.0)
        wsum += wt
    return np.where(wsum > 0, acc / np.where(wsum > 0, wsum, 1.0), np.nan)


def _check_image_settings(beams: Beams, fill: str, resolution_m: float | None) -> float:
    """The pixel size, m (default: the median bin length), once the beams and ``fill`` are checked."""
    if len(beams) == 0:
        raise ImageError("no beams to build an image from")
    if fill not in ("nearest", "window"):
        raise ImageError(f"fill must be 'nearest' or 'window', got {fill!r}")
    res = float(np.median(beams.bin_length_m)) if resolution_m is None else float(resolution_m)
    if not (math.isfinite(res) and res > 0):
        raise ImageError(f"resolution_m must be positive, got {resolution_m}")
    return res


def _angular_reach(beams: Beams, phs: np.ndarray, fill: str,
                   window_rad: float | None) -> tuple[bool, float, float | None, float]:
    """The angular figures of a scan: whether it is a full turn, the beam spacing, the window and
    how far off a beam a pixel may be.

    Parameters
    ----------
    phs : (K,) float64
        Beam directions in the image frame, sorted, rad in [0, 2π).

    Returns
    -------
    full : bool
    step : float
        Median beam spacing, rad.
    w : float or None
        Width of the angular window (``fill="window"``), rad.
    max_off : float
        Largest angle off a beam's axis that a pixel takes a value from, rad.
    """
    span = float(np.ptp(np.unwrap(beams.head_angle_rad))) if len(beams) > 1 else 0.0
    full = span >= TWO_PI * (1 - 1.5 / max(len(beams), 1))
    step = _median_step(phs, full)
    max_off = 0.75 * step
    w = None
    if fill == "window":
        w = 3.0 * step if window_rad is None else float(window_rad)
        if not (math.isfinite(w) and w > 0):
            raise ImageError(f"window_rad must be positive, got {window_rad}")
        max_off = max(max_off, 0.5 * w)
    return full, step, w, max_off


def _pixel_grid(n_side: int, res: float, full: bool, phs: np.ndarray, origin: np.ndarray, r_img: float,
                max_off: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pixel centres of the image: a (2 n_side + 1)² square of pitch ``res`` (m), cut to a
    sector's wedge when the scan is not a full turn.

    Returns
    -------
    xs : (H,) float64
        Row coordinates, m, from +r down.
    ys : (W,) float64
        Column coordinates, m, from −r up.
    P : (H·W, 2) float64
        Pixel centres ``(x, y)``, m, row by row.
    """
    coords = (np.arange(2 * n_side + 1) - n_side) * res
    xs, ys = coords[::-1], coords        # rows: x from +r down to −r; cols: y from −r to +r
    if not full:  # a sector: only the pixels of its wedge's bounding box
        x_lo, x_hi, y_lo, y_hi = _sector_box(phs, origin, r_img, max_off)
        xs = xs[(xs >= x_lo - res) & (xs <= x_hi + res)]
        ys = ys[(ys >= y_lo - res) & (ys <= y_hi + res)]
    P = np.empty((xs.size, ys.size, 2))
    P[..., 0], P[..., 1] = xs[:, None], ys[None, :]
    return xs, ys, P.reshape(-1, 2)


def cartesian_image(beams: Beams, *, resolution_m: float | None = None, fill: str = "nearest",
                    window_rad: float | None = None, max_range_m: float | None = None,
                    poses: Poses | None = None, x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0), centre_time_s: float | None = None,
                    max_pixels: int = 25_000_000) -> AcousticImage:
    """Build the Cartesian acoustic image of a scan (module doc).

    Parameters
    ----------
    beams : Beams
        One scan (a revolution or a sweep; more beams at one bearing are not averaged: the
        nearest one wins).
    resolution_m : float, optional
        Pixel size, m (default: the median bin length).
    fill : str
        ``"nearest"`` or ``"window"``.
    window_rad : float, optional
        Width of the angular window (``fill="window"``), rad; default 3 beam spacings.
    max_range_m : float, optional
        Radius of the image, m (default: the farthest bin).
    poses : ulscal.msis.poses.Poses, optional
        Vehicle poses for motion compensation (module doc).
    x_vehicle_sonar : (3,) array_like
        Mounting of the sonar on the vehicle.
    centre_time_s : float, optional
        Time of the image frame (default: mid-scan).

    Returns
    -------
    AcousticImage
    """
    res = _check_image_settings(beams, fill, resolution_m)
    db = beams.db
    x_ck, x_wc, t_c = beam_poses_in_frame(beams, poses, x_vehicle_sonar=x_vehicle_sonar, centre_time_s=centre_time_s)
    phi = np.mod(x_ck[:, 2] + beams.bearing_rad, TWO_PI)
    origin = x_ck[:, :2]
    reach = (beams.n_bins * beams.bin_length_m)
    r_img = float(np.max(np.hypot(origin[:, 0], origin[:, 1]) + reach)) if max_range_m is None else float(max_range_m)
    n_side = int(math.ceil(r_img / res))
    if (2 * n_side + 1) ** 2 > max_pixels:
        raise ImageError(f"an image of {2 * n_side + 1}² pixels at {res} m is too large: choose a coarser "
                         "--resolution-m (resolution_m), or in Python a smaller max_range_m")
    order = np.argsort(phi, kind="stable")
    phs = phi[order]
    full, step, w, max_off = _angular_reach(beams, phs, fill, window_rad)
    xs, ys, P = _pixel_grid(n_side, res, full, phs, origin, r_img, max_off)
    look = _BeamLookup(beams, db, phi, order, origin, P, full=full, static=poses is None)
    js = look.nearest_beams()
    if fill == "nearest":
        val = _fill_nearest(look, js, max_off)
    else:
        assert w is not None  # _angular_reach sets the window for fill="window" (fill checked above)
        val = _fill_window(look, js, w, step)
    img = val.reshape(xs.size, ys.size).astype(np.float32)
    return AcousticImage(image_db=img, resolution_m=res, x_max_m=float(xs[0]), y_min_m=float(ys[0]),
                         x_world_frame=np.asarray(x_wc, dtype=np.float64), time_s=t_c)


def display_levels(beams: Beams, *, min_range_m: float = 2.0,
                   quantiles: Sequence[float] = (0.75, 0.95)) -> tuple[float, float]:
    """Two amplitude levels that follow the data, for marking an image (not the segmentation).

    The quantiles (default the 75th and 95th percentiles) of the dB of the recorded bins beyond
    ``min_range_m`` (the ringing zone): a "noise" level that three bins in four stay under and an
    "object" level that only one in twenty reach — the roles of seed 000's 13 dB and 22 dB, taken
    from the recording itself. For the real MiniKing full scan: 32.0 and 38.0 dB.

    Returns
    -------
    noise_db, object_db : float
    """
    r = beams.bin_range_m()
    sel = beams.valid_bins & (r > min_range_m)
    if not sel.any():
        sel = beams.valid_bins
    v = beams.db[sel]
    if v.size == 0:
        raise ImageError("no recorded bins to take levels from")
    lo, hi = np.quantile(v, quantiles)
    return float(lo), float(hi)
