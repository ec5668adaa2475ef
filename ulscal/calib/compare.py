"""What a change of calibration means in millimetres: one grid of stripe pixels, two calibrations.

`diff_calibrations` answers "if this scanner had been converted with calibration B instead of
A, how far would its points have moved?" over the scanner's field of view, at stated ranges:

1. the stripe pixels: for every one of ``n_rows`` image rows, spread from the top row to the
   bottom one, the column ``u`` at which calibration A sees the laser stripe at range ``R``
   (the range along the camera ray in water from the port's outer face, the cloud's
   ``range_m``), for each ``R`` of ``ranges_m`` (default 0.5, 1 and 2 m). The column is found on
   a scan of the row every `COLUMN_STEP_PX` through the exact path
   (`ulscal.scanner.triangulation.triangulate_exact`), interpolated in ``1/t`` (nearly affine in
   ``u``); a row whose stripe does not reach ``R`` inside the image has no pixel at that range;
2. those same pixels triangulated with A and with B (the exact path of `ScannerModel`, the one
   ``ulscal convert`` uses, ``ScannerModel.from_calibration`` in the same water), each point
   taken to the body frame through its own calibration's ``T_head_cam`` and head kinematics at
   ``n_head_angles`` head steps spread over A's sector (the same motor step for both,
   approached in the positive direction);
3. per range: the largest and the RMS displacement ``|p_body_B − p_body_A|`` (mm) over every
   row × head step, with the number of points and of points B cannot triangulate (its ray
   misses B's fan).

A calibration against itself is exactly 0 mm (one code path, deterministic). The figure
depends on the water only through refraction (default 10 °C, 35 PSU, at A's laser wavelength).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ulscal.calib.errors import CalibrationFileError

__all__ = ["RangeDisplacement", "CalibrationDiff", "diff_calibrations", "stripe_pixels", "DEFAULT_RANGES_M",
           "COLUMN_STEP_PX", "SCANNER_SECTIONS"]

#: Ranges of the displacement figures, m (along the camera ray in water).
DEFAULT_RANGES_M = (0.5, 1.0, 2.0)
#: Column spacing of the row scan that locates the stripe at a range, px.
COLUMN_STEP_PX = 2.0
#: Sections a calibration needs to be turned into body-frame points.
SCANNER_SECTIONS = ("intrinsics", "laser", "camera_port", "T_head_cam", "head", "stepper")


@dataclass(frozen=True)
class RangeDisplacement:
    """The displacement of the scanner's points at one range.

    Attributes
    ----------
    range_m : float
        The range of the stripe pixels under calibration A, m (along the ray in water).
    n_points : int
        Points compared (rows × head steps where both calibrations triangulate).
    n_lost : int
        Points of A that B cannot triangulate (not in ``n_points``).
    max_mm, rms_mm : float
        Largest and RMS ``|p_B − p_A|``, body frame, mm (0 when ``n_points`` is 0).
    """

    range_m: float
    n_points: int
    n_lost: int
    max_mm: float
    rms_mm: float


@dataclass(frozen=True)
class CalibrationDiff:
    """`diff_calibrations`' result.

    Attributes
    ----------
    serial_a, serial_b : str
        Serial numbers of the two calibrations.
    checksum_a, checksum_b : str or None
        Their checksums (sha256 hex; None for an unwritten document).
    ranges : tuple of RangeDisplacement
        One per range, in the order asked.
    n_rows, n_head_angles : int
        Image rows and head steps of the grid.
    head_sector_deg : (float, float)
        First and last head angle of the grid under A, degrees.
    temperature_c, salinity_psu, n_water : float
        The water of the comparison (°C, PSU, refractive index at A's laser wavelength).
    """

    serial_a: str
    serial_b: str
    checksum_a: str | None
    checksum_b: str | None
    ranges: tuple
    n_rows: int
    n_head_angles: int
    head_sector_deg: tuple
    temperature_c: float
    salinity_psu: float
    n_water: float

    @property
    def max_mm(self) -> float:
        """The largest displacement over every range, mm (of the points both calibrations triangulate)."""
        return max((r.max_mm for r in self.ranges), default=0.0)

    @property
    def n_lost(self) -> int:
        """Points of A that B cannot triangulate, over every range: a change no displacement measures."""
        return sum(r.n_lost for r in self.ranges)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ranges"] = [asdict(r) for r in self.ranges]
        d["head_sector_deg"] = list(self.head_sector_deg)
        d["max_mm"] = self.max_mm
        return d


def _as_cal(cal, label: str):
    from ulscal.calib.calfile import Calibration

    if isinstance(cal, dict):
        cal = Calibration(cal)
    if not isinstance(cal, Calibration):
        raise TypeError(f"{label}: expected a Calibration or its dict; got {type(cal).__name__}")
    missing = [s for s in SCANNER_SECTIONS if s not in cal.doc]
    if missing:
        raise CalibrationFileError(f"{label} (serial {cal.serial_number!r}) has no {', '.join(missing)} section"
                                   f"{'s' if len(missing) > 1 else ''}: a displacement needs a scanner calibration "
                                   "(ulscal calibrate station), not a camera-only one")
    return cal


def stripe_pixels(model, width_px: int, height_px: int, range_m: float, n_rows: int) -> np.ndarray:
    """Stripe pixels of ``model`` at one range: per image row, the column where the stripe lies
    ``range_m`` away (module docstring, step 1).

    Parameters
    ----------
    model : ulscal.scanner.assemble.ScannerModel
    width_px, height_px : int
        Image size, px.
    range_m : float
        Range along the ray in water, m (> 0).
    n_rows : int
        Rows spread evenly from row 0 to row ``height_px − 1``.

    Returns
    -------
    q_px : ndarray, shape (M, 2)
        ``(u, v)`` of the rows whose stripe reaches ``range_m`` inside the image (M ≤ n_rows).
    """
    v = np.linspace(0.0, height_px - 1.0, int(n_rows))
    u = np.arange(0.0, width_px - 1.0 + 1e-9, COLUMN_STEP_PX)
    uu, vv = np.meshgrid(u, v)
    _, t, _, ok = model.triangulate(np.column_stack([uu.ravel(), vv.ravel()]), method="exact", jacobian=False)
    t, ok = t.reshape(uu.shape), ok.reshape(uu.shape)
    out = []
    target = 1.0 / range_m
    for k in range(v.size):
        good = ok[k] & (t[k] > 0)
        if np.count_nonzero(good) < 2:
            continue
        uk, wk = u[good], 1.0 / t[k][good]
        # a bracket of consecutive valid samples around the target disparity
        cross = np.flatnonzero(((wk[:-1] - target) * (wk[1:] - target) <= 0) & (np.diff(uk) <= COLUMN_STEP_PX + 1e-9))
        if cross.size == 0:
            continue
        j = cross[0]
        dw = wk[j + 1] - wk[j]
        s = 0.0 if dw == 0 else (target - wk[j]) / dw
        out.append((uk[j] + s * (uk[j + 1] - uk[j]), v[k]))
    return np.asarray(out, dtype=float).reshape(-1, 2)


def _points_body(model, q_px: np.ndarray, steps: np.ndarray):
    """``p_body`` (S, M, 3) of pixels ``q_px`` (M, 2) at head steps ``steps`` (S,), and the valid
    mask (M,)."""
    p_cam, _, _, ok = model.triangulate(q_px, method="exact", jacobian=False)
    T = model.kinematics.T_body_head_at_step(steps, np.ones_like(steps)) @ model.T_head_cam
    p = np.einsum("sij,mj->smi", T[:, :3, :3], p_cam) + T[:, None, :3, 3]
    return p, ok


def diff_calibrations(cal_a, cal_b, *, ranges_m=DEFAULT_RANGES_M, n_rows: int = 25, n_head_angles: int = 9,
                      temperature_c: float = 10.0, salinity_psu: float = 35.0) -> CalibrationDiff:
    """How far the scanner's points move between calibration A and calibration B (module docstring).

    Parameters
    ----------
    cal_a, cal_b : ulscal.calib.calfile.Calibration or dict
        Two scanner calibrations (intrinsics, laser, camera port, T_head_cam, head, stepper);
        the stripe pixels are A's. Their images must have one size.
    ranges_m : sequence of float
        Ranges, m (> 0), along the camera ray in water.
    n_rows : int
        Image rows of the grid (≥ 2).
    n_head_angles : int
        Head steps of the grid over A's sector (≥ 1; 1: the middle of the sector).
    temperature_c, salinity_psu : float
        The water (°C, PSU).

    Returns
    -------
    CalibrationDiff

    Raises
    ------
    CalibrationFileError
        A calibration lacks a section the scanner model needs.
    CalibrationError
        The two images differ in size, or a range is not > 0.
    """
    from ulscal.calib.errors import CalibrationError
    from ulscal.optics.water import Water
    from ulscal.scanner.assemble import ScannerModel

    a, b = _as_cal(cal_a, "calibration A"), _as_cal(cal_b, "calibration B")
    ia, ib = a.doc["intrinsics"], b.doc["intrinsics"]
    size_a, size_b = (ia["image_width_px"], ia["image_height_px"]), (ib["image_width_px"], ib["image_height_px"])
    if size_a != size_b:
        raise CalibrationError(f"calibration A is of a {size_a[0]}×{size_a[1]} px image, B of "
                               f"{size_b[0]}×{size_b[1]} px: they are not calibrations of one camera")
    ranges = tuple(float(r) for r in ranges_m)
    if not ranges or not all(np.isfinite(r) and r > 0 for r in ranges):
        raise CalibrationError(f"ranges must be finite and > 0 m; got {ranges_m!r}")
    if int(n_rows) < 2 or int(n_head_angles) < 1:
        raise CalibrationError(f"n_rows must be ≥ 2 and n_head_angles ≥ 1; got {n_rows}, {n_head_angles}")
    water = Water(temperature_c, salinity_psu)
    n_water = float(water.refractive_index(a.doc["laser"]["wavelength_nm"]))
    ma, mb = ScannerModel.from_calibration(a, n_water), ScannerModel.from_calibration(b, n_water)
    lo, hi = (float(x) for x in a.doc["stepper"]["sector_deg"])
    angles = np.linspace(lo, hi, int(n_head_angles)) if int(n_head_angles) > 1 else np.array([0.5 * (lo + hi)])
    kin = ma.kinematics
    steps = np.array([kin.step_for_angle(x) for x in angles], dtype=int)
    steps = np.clip(steps, int(np.ceil((lo - kin.zero_offset_deg) / kin.step_deg)),
                    int(np.floor((hi - kin.zero_offset_deg) / kin.step_deg)))
    out = []
    for r in ranges:
        q = stripe_pixels(ma, size_a[0], size_a[1], r, int(n_rows))
        if q.shape[0] == 0:
            out.append(RangeDisplacement(r, 0, 0, 0.0, 0.0))
            continue
        pa, oka = _points_body(ma, q, steps)
        pb, okb = _points_body(mb, q, steps)
        both = oka & okb
        d_mm = 1e3 * np.linalg.norm(pb[:, both] - pa[:, both], axis=-1).ravel()
        n = int(d_mm.size)
        out.append(RangeDisplacement(r, n, int(np.count_nonzero(oka & ~okb)) * steps.size,
                                     float(d_mm.max()) if n else 0.0,
                                     float(np.sqrt(np.mean(d_mm**2))) if n else 0.0))
    angles_a = kin.angle_deg(steps, np.ones_like(steps))
    return CalibrationDiff(a.serial_number, b.serial_number, a.checksum, b.checksum, tuple(out), int(n_rows),
                           int(steps.size), (float(angles_a[0]), float(angles_a[-1])), float(temperature_c),
                           float(salinity_psu), n_water)
