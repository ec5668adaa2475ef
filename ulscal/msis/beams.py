r"""Beams: the columnar artefact of an MSIS recording, and its split into revolutions.

A mechanically scanned imaging sonar turns its transducer head in steps; at each step it pings
and records one *beam*: echo amplitude in ``n_bins`` range *bins*. A recording is held here as
numpy arrays, one row per beam (never a list of objects), so that every algorithm above works on
whole recordings at once.

Frames and angles (docs/conventions.md, "Frames"; docs/msis.md)
----------------------------------------------------------------
- ``head_angle_rad`` is the angle the head reports, as it reports it: in ``[0, 2π)``, increasing
  in the head's own sense of rotation (for Tritech heads: clockwise seen from above the head's
  top, in 1/16 gradian on the wire).
- ``bearing_rad`` is the beam direction in the ``sonar`` frame: x forward (the head's zero),
  y starboard, z down, so a bearing is measured from x toward y, *clockwise seen from above*, in
  ``(-π, π]``. For a head mounted upright ``bearing = head_angle + offset``; mounted inverted
  (upside down under a vehicle, seed 000 §4.3) the sense flips: ``bearing = -head_angle + offset``.
  A point of range ``r`` on a beam is ``p_sonar = r (cos bearing, sin bearing)``.

Ranges (the bin-centre convention)
----------------------------------
Bin ``i`` (0-based, ``0 ≤ i < n_bins``) collects the echo of the two-way time interval
``[i, i+1)·τ`` after the ping (``τ`` the sampling interval, SeaNet's ADInterval); its range is that
of the interval's centre,

.. math::  r_i = (i + \tfrac12)\,δr, \qquad δr = c\,τ / 2,

with ``c`` the sound speed. With no ``τ`` recorded, the nominal ``δr = R/N`` (seed 000 eq. 2) is
used; seed 000's eq. 1 ``r_n = n δr`` with ``n = 1..N`` reads the far edge of each bin, half a bin
further than the centre used here.

Amplitudes
----------
``intensity`` holds the raw counts (``0..15`` for 4-bit, ``0..255`` for 8-bit data) and
``db = db_low + intensity · db_span / (2**bits - 1)`` maps them to dB, per beam (SeaNet's ADlow
and ADspan; 0..80 dB for a MiniKing driver's 8-bit data).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import json
import math
import zipfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import numpy as np

from ulscal.errors import UlscalError
from ulscal.geometry.polar import cartesian_from_polar
from ulscal.geometry.se2 import wrap_angle

if TYPE_CHECKING:
    from _typeshed import StrPath
    from numpy.typing import ArrayLike

__all__ = [
    "MsisError",
    "BeamsFormatError",
    "SonarInfo",
    "Beams",
    "Revolutions",
    "split_revolutions",
    "NOMINAL_SOUND_SPEED_M_S",
]

#: The sound speed that sonar heads assume when they turn a range setting into bins (m/s).
NOMINAL_SOUND_SPEED_M_S = 1500.0

TWO_PI = 2.0 * math.pi


class MsisError(UlscalError, ValueError):
    """Base of the MSIS module's input errors (bad recordings, mappings, settings)."""


class BeamsFormatError(MsisError):
    """Arrays that do not make a valid `Beams` (shapes, dtypes, values out of range)."""


@dataclass(frozen=True)
class SonarInfo:
    """What is known of the sonar that made a recording (constant over the recording).

    Attributes
    ----------
    model : str
        e.g. ``"Tritech MiniKing"``; ``"unknown"`` when the source does not say.
    frequency_hz : float
        Transmit frequency, Hz (NaN if unknown).
    beamwidth_h_rad, beamwidth_v_rad : float
        Horizontal and vertical −3 dB beam widths, rad (NaN if unknown).
    mounting : str
        ``"upright"`` or ``"inverted"`` (fixes the sense of ``bearing_rad``, see module doc).
    bearing_offset_rad : float
        Bearing of the head's zero in the sonar frame, rad.
    source : str
        Where the beams came from (file, topic, simulator preset).
    """

    model: str = "unknown"
    frequency_hz: float = float("nan")
    beamwidth_h_rad: float = float("nan")
    beamwidth_v_rad: float = float("nan")
    mounting: str = "upright"
    bearing_offset_rad: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        if self.mounting not in ("upright", "inverted"):
            raise BeamsFormatError(f"mounting must be 'upright' or 'inverted', got {self.mounting!r}")

    @property
    def sense(self) -> int:
        """+1 for an upright head, −1 for an inverted one."""
        return 1 if self.mounting == "upright" else -1


_PER_BEAM_FLOAT = ("time_s", "head_angle_rad", "range_m", "bin_length_m", "db_low", "db_span", "gain",
                   "ad_interval_s")


@dataclass(frozen=True, eq=False)
class Beams:
    """The beams of one recording, columnar (``N`` beams of at most ``B`` bins).

    Attributes
    ----------
    time_s : (N,) float64
        Time of each ping, s (the recording's clock; non-decreasing).
    head_angle_rad : (N,) float64
        Head angle as reported, rad, in [0, 2π) (see module doc).
    intensity : (N, B) uint8
        Raw bin counts; bins past ``n_bins[k]`` are 0.
    n_bins : (N,) int32
        Bins actually recorded in each beam (≤ B).
    range_m : (N,) float64
        The range setting of each beam, m.
    bin_length_m : (N,) float64
        δr of each beam, m, at ``sound_speed_m_s``.
    db_low, db_span : (N,) float64
        dB mapping of the counts (module doc).
    gain : (N,) float64
        Receiver gain as a fraction 0..1 of the device's maximum (NaN if unknown).
    ad_interval_s : (N,) float64
        Sampling interval τ of the bins, s (NaN if the source does not record it).
    bits : int
        4 or 8.
    sound_speed_m_s : float
        The sound speed that ``bin_length_m`` assumes, m/s.
    info : SonarInfo
    """

    time_s: np.ndarray
    head_angle_rad: np.ndarray
    intensity: np.ndarray
    n_bins: np.ndarray
    range_m: np.ndarray
    bin_length_m: np.ndarray
    db_low: np.ndarray
    db_span: np.ndarray
    gain: np.ndarray
    ad_interval_s: np.ndarray
    bits: int = 8
    sound_speed_m_s: float = NOMINAL_SOUND_SPEED_M_S
    info: SonarInfo = field(default_factory=SonarInfo)

    def __post_init__(self) -> None:
        inten = np.asarray(self.intensity)
        if inten.ndim != 2:
            raise BeamsFormatError(f"intensity must be (N, B), got shape {inten.shape}")
        if inten.dtype != np.uint8:
            if inten.size and (np.nanmin(inten) < 0 or np.nanmax(inten) > 255):
                raise BeamsFormatError("intensity counts must lie in 0..255")
            inten = inten.astype(np.uint8)
        n = inten.shape[0]
        object.__setattr__(self, "intensity", inten)
        for name in _PER_BEAM_FLOAT:
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.ndim == 0:
                a = np.full(n, float(a))
            if a.shape != (n,):
                raise BeamsFormatError(f"{name} must have shape ({n},), got {a.shape}")
            object.__setattr__(self, name, a)
        nb = np.asarray(self.n_bins)
        if nb.ndim == 0:
            nb = np.full(n, int(nb))
        nb = nb.astype(np.int32)
        if nb.shape != (n,) or (n and (nb.min() < 0 or nb.max() > inten.shape[1])):
            raise BeamsFormatError(f"n_bins must be (N,) in 0..{inten.shape[1]}, got shape {nb.shape}")
        object.__setattr__(self, "n_bins", nb)
        if self.bits not in (4, 8):
            raise BeamsFormatError(f"bits must be 4 or 8, got {self.bits}")
        if self.bits == 4 and inten.size and inten.max() > 15:
            raise BeamsFormatError("4-bit beams hold counts 0..15; found larger values")
        for name in ("time_s", "head_angle_rad", "range_m", "bin_length_m", "db_low", "db_span"):
            a = getattr(self, name)
            if not np.all(np.isfinite(a)):
                raise BeamsFormatError(f"{name} has non-finite values (first at beam {int(np.argmin(np.isfinite(a)))})")
        if n and (np.any(self.bin_length_m <= 0) or np.any(self.range_m <= 0)):
            raise BeamsFormatError("range_m and bin_length_m must be positive")
        if n > 1 and np.any(np.diff(self.time_s) < 0):
            k = int(np.argmax(np.diff(self.time_s) < 0))
            raise BeamsFormatError(f"time_s decreases at beam {k + 1} ({self.time_s[k]:.6f} -> {self.time_s[k + 1]:.6f} s)")
        ha = self.head_angle_rad
        if n and (ha.min() < 0 or ha.max() >= TWO_PI):
            object.__setattr__(self, "head_angle_rad", np.mod(ha, TWO_PI))
        if not (math.isfinite(self.sound_speed_m_s) and 1300.0 < self.sound_speed_m_s < 1800.0):
            raise BeamsFormatError(f"sound_speed_m_s={self.sound_speed_m_s} is not a sound speed in water")

    # ---- sizes -----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.intensity.shape[0])

    @property
    def max_bins(self) -> int:
        """B, the width of ``intensity``."""
        return int(self.intensity.shape[1])

    # ---- derived quantities ----------------------------------------------------------------
    @property
    def bearing_rad(self) -> np.ndarray:
        """(N,) beam bearings in the sonar frame, rad, in (-π, π] (module doc)."""
        return wrap_angle(self.info.sense * self.head_angle_rad + self.info.bearing_offset_rad)

    @property
    def db(self) -> np.ndarray:
        """(N, B) float32 amplitudes in dB (0 past each beam's ``n_bins``)."""
        scale = (self.db_span / float((1 << self.bits) - 1)).astype(np.float32)
        out = self.intensity.astype(np.float32) * scale[:, None] + self.db_low.astype(np.float32)[:, None]
        out[self.valid_bins == 0] = 0.0
        db: np.ndarray = out
        return db

    @property
    def valid_bins(self) -> np.ndarray:
        """(N, B) bool: bin recorded."""
        return np.arange(self.max_bins)[None, :] < self.n_bins[:, None]

    def bin_range_m(self, beam: int | slice | np.ndarray | None = None) -> np.ndarray:
        """Range of each bin's centre, m: ``(i + ½)·δr`` (module doc).

        Parameters
        ----------
        beam : int or index array, optional
            Beams to give; all by default.

        Returns
        -------
        (N, B) or (B,) float64
        """
        i = np.arange(self.max_bins) + 0.5
        dr = self.bin_length_m if beam is None else self.bin_length_m[beam]
        return np.asarray(dr)[..., None] * i if np.ndim(dr) else float(dr) * i

    def points_sonar(self, beam_idx: ArrayLike, bin_idx: ArrayLike) -> np.ndarray:
        """Sonar-frame points (..., 2), m, of bins ``bin_idx`` on beams ``beam_idx`` (broadcast)."""
        beam_idx = np.asarray(beam_idx)
        r = (np.asarray(bin_idx) + 0.5) * self.bin_length_m[beam_idx]
        return cartesian_from_polar(r, self.bearing_rad[beam_idx])

    @property
    def beam_rate_hz(self) -> float:
        """Median beams per second (NaN for fewer than 2 beams)."""
        if len(self) < 2:
            return float("nan")
        dt = np.diff(self.time_s)
        dt = dt[dt > 0]
        return float(1.0 / np.median(dt)) if dt.size else float("nan")

    # ---- new Beams from this one -----------------------------------------------------------
    def select(self, idx: slice | ArrayLike) -> "Beams":
        """The beams at ``idx`` (slice, index array or boolean mask), as a new `Beams`."""
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for name in (*_PER_BEAM_FLOAT, "intensity", "n_bins"):
            kw[name] = kw[name][idx]
        return Beams(**kw)

    def with_sound_speed(self, sound_speed_m_s: float) -> "Beams":
        """The same beams with their bins re-ranged for another sound speed.

        Where ``ad_interval_s`` is known, ``δr = c τ / 2`` exactly; elsewhere the nominal δr is
        scaled by ``c / sound_speed_m_s`` of this recording (the device turned its range setting
        into a sampling interval at that speed). The range setting is scaled alike.
        """
        c = float(sound_speed_m_s)
        scale = c / self.sound_speed_m_s
        exact = np.isfinite(self.ad_interval_s)
        dr = np.where(exact, 0.5 * c * np.where(exact, self.ad_interval_s, 0.0), self.bin_length_m * scale)
        return replace(self, bin_length_m=dr, range_m=self.range_m * scale, sound_speed_m_s=c)

    def with_mounting(self, mounting: str, bearing_offset_rad: float | None = None) -> "Beams":
        """The same beams for a head mounted ``upright`` or ``inverted`` (and an optional offset)."""
        off = self.info.bearing_offset_rad if bearing_offset_rad is None else float(bearing_offset_rad)
        return replace(self, info=replace(self.info, mounting=mounting, bearing_offset_rad=off))

    # ---- storage ---------------------------------------------------------------------------
    def save(self, path: StrPath) -> Path:
        """Write to a ``.npz`` file (atomically); `Beams.load` reads it back bit-exact."""
        from ulscal.io.files import atomic_output, to_plain

        path = Path(path)
        arrays = {name: getattr(self, name) for name in (*_PER_BEAM_FLOAT, "intensity", "n_bins")}
        meta = {"bits": self.bits, "sound_speed_m_s": self.sound_speed_m_s,
                **{f"info.{f.name}": getattr(self.info, f.name) for f in fields(self.info)},
                "format": "ulscal.beams", "version": 1}
        with atomic_output(path) as fh:
            np.savez_compressed(fh, **arrays, meta=np.array(json.dumps(to_plain(meta))))
        return path

    @classmethod
    def load(cls, path: StrPath) -> "Beams":
        """Read a file written by `Beams.save`."""
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                kw = {name: z[name] for name in (*_PER_BEAM_FLOAT, "intensity", "n_bins")}
        except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise BeamsFormatError(f"{path}: not a beams file written by ulscal ({e})") from None
        if meta.get("format") != "ulscal.beams":
            raise BeamsFormatError(f"{path}: not a beams file written by ulscal")
        info = SonarInfo(**{k[5:]: v for k, v in meta.items() if k.startswith("info.")})
        return cls(**kw, bits=meta["bits"], sound_speed_m_s=meta["sound_speed_m_s"], info=info)

    @classmethod
    def concatenate(cls, parts: list["Beams"]) -> "Beams":
        """Beams of several recordings (or chunks) in one, bins padded to the widest."""
        if not parts:
            raise BeamsFormatError("nothing to concatenate")
        b = max(p.max_bins for p in parts)
        inten = np.concatenate([np.pad(p.intensity, ((0, 0), (0, b - p.max_bins))) for p in parts])
        kw = {name: np.concatenate([getattr(p, name) for p in parts]) for name in (*_PER_BEAM_FLOAT, "n_bins")}
        first = parts[0]
        for p in parts[1:]:
            if p.bits != first.bits or p.sound_speed_m_s != first.sound_speed_m_s:
                raise BeamsFormatError("cannot concatenate beams of other bit depths or sound speeds")
        return cls(**kw, intensity=inten, bits=first.bits, sound_speed_m_s=first.sound_speed_m_s, info=first.info)


@dataclass(frozen=True)
class Revolutions:
    """A recording split into scans: full 360° turns, or sector sweeps between turning points.

    Attributes
    ----------
    start, stop : (M,) int
        Beam index range ``[start, stop)`` of each scan.
    kind : tuple of str
        ``"full"`` (a whole turn), ``"sweep"`` (one pass of a sector scan, turning point to
        turning point), ``"partial"`` (an incomplete turn or an incomplete first/last sweep).
    direction : (M,) int
        +1 when the head angle increases through the scan, −1 when it decreases.
    span_rad : (M,) float
        Angle the head travelled from the first to the last beam of the scan, rad.
    mode : str
        ``"continuous"`` or ``"sector"``.
    """

    start: np.ndarray
    stop: np.ndarray
    kind: tuple[Any, ...]
    direction: np.ndarray
    span_rad: np.ndarray
    mode: str

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def n_full(self) -> int:
        """Number of full 360° turns."""
        return sum(k == "full" for k in self.kind)

    def slices(self, kind: str | None = None) -> list[slice]:
        """Beam slices of the scans (of one kind, if given)."""
        return [slice(int(a), int(b)) for a, b, k in zip(self.start, self.stop, self.kind) if kind in (None, k)]


def split_revolutions(beams: Beams) -> Revolutions:
    """Split a recording into full turns (continuous mode) or sweeps (sector ping-pong).

    The head angle is unwrapped; the direction of travel is the sign of its non-zero steps
    (repeated angles are ignored). A recording whose direction never reverses (apart from
    isolated single-step reversals, treated as jitter) is *continuous*: it is cut every 2π of
    travel from its first beam; the cuts hold ``"full"`` turns, the remainder a ``"partial"``
    one (or a full one, when it covers the circle to within one step). Otherwise it is a
    *sector* scan, cut at its turning points (the beam where the head turns back belongs to the
    sweep it ends); the first and last sweeps are ``"partial"`` when
    they span clearly less than the median sweep.
    """
    n = len(beams)
    if n == 0:
        return Revolutions(np.zeros(0, int), np.zeros(0, int), (), np.zeros(0, int), np.zeros(0), "continuous")
    a = np.unwrap(beams.head_angle_rad)
    d = np.diff(a)
    step = np.median(np.abs(d[np.abs(d) > 1e-9])) if np.any(np.abs(d) > 1e-9) else 0.0
    moving = np.abs(d) > 0.25 * step if step > 0 else np.zeros_like(d, bool)
    sgn = np.sign(d) * moving
    nz = np.flatnonzero(sgn)
    turning = []  # beam index where a new sweep starts (the turning beam ends the old one)
    if nz.size:
        s = sgn[nz]
        change = set(np.flatnonzero(s[1:] != s[:-1]).tolist())  # change between nz[c] and nz[c+1]
        for c in sorted(change):
            if c not in change:
                continue
            # a reversal that is reversed again at once is jitter, not a turning point: the
            # pair of changes is dropped
            if (c + 1) in change and (nz[c + 2] - nz[c + 1]) <= 1 \
                    and abs(a[nz[c + 2] + 1] - a[nz[c + 1]]) < 2.5 * step:
                change.discard(c + 1)
                continue
            turning.append(int(nz[c + 1]))  # the beam at the apex
    total = a[-1] - a[0]
    if not turning:
        direction = 1 if total >= 0 else -1
        travel = np.abs(a - a[0])
        k = np.floor(travel / TWO_PI + 1e-9).astype(int)
        # a beam belongs to turn k; turn k is full when some later beam belongs to turn k+1
        starts: np.ndarray = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
        stops = np.r_[starts[1:], n]
        span = np.array([abs(a[e - 1] - a[s0]) for s0, e in zip(starts, stops)])
        # the last turn is full too when it covers the circle (its last beam one step short of 2π)
        kinds: tuple[str, ...] = tuple("full" if i < len(starts) - 1 or span[i] >= TWO_PI - 1.5 * step else "partial"
                      for i in range(len(starts)))
        return Revolutions(starts, stops, kinds, np.full(len(starts), direction), span, "continuous")
    bounds = [0, *turning, n - 1]
    starts_l: list[int] = []
    stops_l: list[int] = []
    dirs_l: list[int] = []
    spans_l: list[float] = []
    for i in range(len(bounds) - 1):
        s0, e = bounds[i], bounds[i + 1]
        first = s0 if i == 0 else s0 + 1
        starts_l.append(first)
        stops_l.append(e + 1)
        dirs_l.append(1 if a[e] >= a[s0] else -1)
        spans_l.append(abs(a[e] - a[first]))
    spans = np.asarray(spans_l)
    inner = spans[1:-1] if len(spans) > 2 else spans
    ref = float(np.median(inner))
    kinds_l: list[str] = []
    for i, sp in enumerate(spans):
        edge = i in (0, len(spans) - 1)
        kinds_l.append("partial" if edge and sp < ref - 1.5 * step else "sweep")
    return Revolutions(np.asarray(starts_l), np.asarray(stops_l), tuple(kinds_l), np.asarray(dirs_l), spans, "sector")
