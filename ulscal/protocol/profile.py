"""One laser profile as the scanner sends it: the unit of capture, transport and storage.

A profile is what the head's onboard stripe detector produced for one frame: per image row
(sample line) the sub-pixel stripe column, its peak intensity and a quality bit field, plus the
frame's step index, approach direction, device timestamp and exposure. The wire codec
(`ulscal.protocol`) compresses it, the raw capture file (`ulscal.capture`) stores it, and
`ulscal.scanner.assemble.assemble_scan` turns a sequence of them into a cloud
(`ProfileRecord.as_assembly_tuple`).

Quality bits (``quality``, uint8 per row) — the same values as ``ulscal.laser.peaks.QUALITY_*``:

====  ===========  ==========================================================
bit   name         meaning
====  ===========  ==========================================================
0     VALID        a stripe was detected on this row (``valid``)
1     SATURATED    a pixel of the peak window reached the sensor maximum
2     MULTI_PEAK   another peak on the row was strong enough to be an alternate
3     LOW_SNR      peak below the good-SNR level (kept, less trusted)
4     WIDE         stripe wider than expected (blur, grazing incidence, mixed)
5     EDGE         peak window touches the image border
====  ===========  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ProfileRecord", "VALID", "SATURATED", "MULTI_PEAK", "LOW_SNR", "WIDE", "EDGE"]

VALID, SATURATED, MULTI_PEAK, LOW_SNR, WIDE, EDGE = 1, 2, 4, 8, 16, 32


@dataclass(frozen=True, eq=False)
class ProfileRecord:
    """One profile (see the module docstring).

    Attributes
    ----------
    index : int
        Profile number within the scan, 0, 1, 2, … (unique; gaps mean loss).
    step : int
        Head step index of the frame.
    direction : int
        Approach direction of that step, +1 or -1 (for backlash compensation).
    timestamp_us : int
        Device clock at the middle of the exposure, µs.
    exposure_us : float
    u_px : ndarray of float64, shape (H,)
        Stripe column per row, px (OpenCV convention; 0 where not valid).
    peak_dn : ndarray of float64, shape (H,)
        Background-subtracted peak signal per row, DN (0 where not valid).
    quality : ndarray of uint8, shape (H,)
        Bit field per row (module docstring); bit 0 is the validity.
    """

    index: int
    step: int
    direction: int
    timestamp_us: int
    exposure_us: float
    u_px: np.ndarray
    peak_dn: np.ndarray
    quality: np.ndarray

    def __post_init__(self):
        u = np.asarray(self.u_px, dtype=np.float64)
        pk = np.asarray(self.peak_dn, dtype=np.float64)
        q = np.asarray(self.quality, dtype=np.uint8)
        if u.ndim != 1 or pk.shape != u.shape or q.shape != u.shape:
            raise ValueError(f"u_px, peak_dn and quality must be 1-D of one length; got {u.shape}, {pk.shape}, {q.shape}")
        if int(self.direction) not in (-1, 1):
            raise ValueError(f"direction must be +1 or -1; got {self.direction!r}")
        object.__setattr__(self, "u_px", u)
        object.__setattr__(self, "peak_dn", pk)
        object.__setattr__(self, "quality", q)

    @property
    def valid(self) -> np.ndarray:
        """Rows with a detected stripe, bool (H,)."""
        return (self.quality & VALID) != 0

    @property
    def n_rows(self) -> int:
        return int(self.u_px.size)

    def as_assembly_tuple(self) -> tuple[int, int, np.ndarray, np.ndarray, None, np.ndarray]:
        """``(step, direction, u_px, valid, None, peak_dn)`` for
        `ulscal.scanner.assemble.assemble_scan` (noise estimated there; the peak signal enables
        the along-stripe blur correction)."""
        return (self.step, self.direction, self.u_px, self.valid, None, self.peak_dn)

    def same_as(self, other: "ProfileRecord") -> bool:
        """Exact equality of every field (arrays element by element)."""
        return (isinstance(other, ProfileRecord) and self.index == other.index and self.step == other.step
                and self.direction == other.direction and self.timestamp_us == other.timestamp_us
                and self.exposure_us == other.exposure_us and np.array_equal(self.u_px, other.u_px)
                and np.array_equal(self.peak_dn, other.peak_dn) and np.array_equal(self.quality, other.quality))
