r"""Corner features from MSIS returns: seed 000's sliding-window detector, refined by line fits.

Pipeline (`detect_scan_corners`, `run_corners`): `segment` → `despike_returns` → `scan_points`
→ `detect_corners` → `build_corner_map` over revolutions.

Points and motion (seed 000 §3.3, seed 001 eq. 4)
-------------------------------------------------
A return of range ``r`` on a beam of bearing ``α`` is ``p_sonar = r (cos α, sin α)``. With a
pose series, each beam's sonar pose ``x_c_k = ⊖ x_world_c ⊕ x_world_vehicle(t_k) ⊕
x_vehicle_sonar`` in the frame ``c`` of the sonar at the scan's central time (`beam_poses_in_frame`)
places its point, ``p_c = x_c_k ⊕ p_sonar``: every point of a scan is in one frame. The detector's
distances and angles are invariant under a rigid motion, so they are the same as in the frame of
each window's centre beam (the paper's "current vehicle pose"); each corner is also given in the
sonar frame at the time of its centre beam (``xy_sonar_m``). Without poses the vehicle is static
and the frame is the sonar's (`ScanPoints.static`).

Point covariance: ``Σ_p = R J diag(σ_r², σ_α²) Jᵀ Rᵀ`` with ``J = ∂(x, y)/∂(r, α)`` and ``R``
the rotation of ``x_c_k``; by default ``σ_r² = δr²/12 + (δr/4)²`` (the bin's quantisation and the
echo's position within it) and ``σ_α² = step²/12 + (β/4)²`` (``β`` the horizontal beam width:
the echo comes from somewhere in the main lobe, not from its axis), `PointNoise`. Pose
uncertainty is not included.

The paper's detector (``mode="paper"``, seed 000 §3.3, literally)
----------------------------------------------------------------
Windows of ``W`` (odd, 13) consecutive points of the sequence of returns; ``k`` its mid-point,
``i``/``j`` the first and last. ``dis(i, j) = ‖p_j − p_i‖``: the *Euclidean* distance (the
paper's eqs. 3–5 print a second square root, ``sqrt(sqrt(Δx² + Δy²))``; that is a typesetting
slip, read here, as in the laser-scan detectors it comes from, as ``sqrt(Δx² + Δy²)``). A window
with ``dis(i, j) > max_dis_m`` is skipped; otherwise the angle at the mid-point is
``θ = arccos(a·b / (|a||b|))``, ``a = p_i − p_k``, ``b = p_j − p_k`` (eqs. 6–8), and must lie in
[70°, 120°]. Inward validation: every inner pair ``(k − m, k + m)``, ``m = h − 1 … 1``
(``h = (W − 1)/2``), must pass the same distance and angle tests. Windows that pass form runs
along the sequence; non-maximum suppression keeps the sharpest (smallest ``θ``) of each run.
The corner is the mid-point ``p_k``; its covariance is that point's ``Σ_p`` (the paper gives
none); its angle is the outer pair's ``θ``.

Refined (``mode="refined"``, beyond the paper)
---------------------------------------------
1. Candidates: the same windows, over the despiked sequence, whose outer pair and inner pairs
   ``m ≥ h/2`` lie in the band widened by ``candidate_margin_deg`` (the innermost pairs, a step or
   two either side, see the vertex off the corner whenever the corner falls between two beams —
   up to ≈ 130° on noise-free data — and are dominated by the bin quantisation); no distance test
   by default (``max_dis_m=None``: the wall fits check continuity). Runs of candidates (centres at
   most ``h/2`` apart) are one place; its ``seeds_per_run`` sharpest windows are refined and the
   first one confirmed is the place's corner.
2. Walls, every candidate's two at once (arrays over candidates × ``side_points``): the points on
   each side of the seed, less those within ``guard`` of the corner's bearing (half the beam width
   and half a step: the beam meets both walls there and rounds the corner); a consensus line of
   all pairs of points (exhaustive RANSAC, threshold ``ransac_k`` times the points' spread
   ``sqrt(tr Σ_p)``), refitted by total least squares and re-selected once; the inliers contiguous
   from the seed (``max_outlier_run``), cut at the first gap wider than ``max_gap_beams`` expected
   spacings; a "wall" seen beyond ``max_incidence_deg`` is refused (a grazing wall returns no
   echo: such points are of several things in a row). Once more with the guard about the
   intersection's bearing.
3. Corner: the intersection of the two lines, within the range of the head (an intersection
   beyond it is an extrapolation); every inlier on its own side of it; each wall's nearest inlier
   within the guard and ``max_gap_beams`` spacings of it; the angle between the
   walls (from the corner toward each wall's points) in [70°, 120°]; orientation = their bisector.
4. Covariance: ``Σ_c = J_∩ diag(Σ_a, Σ_b) J_∩ᵀ`` with ``Σ_a = Σ_j J_j Σ_p,j J_jᵀ`` the covariance of
   a wall's ``(φ, d)`` from its points (`ulscal.geometry.line2d.line_2d_param_jacobian`, batched),
   inflated by the wall's ``χ²/dof`` when that exceeds 1 (``inflate=True``: residuals larger than
   the point noise says). The 95 % ellipse is ``Δᵀ Σ_c⁻¹ Δ ≤ 5.991``.
5. One corner per place: corners within ``nms_radius_m`` keep the best score.

A candidate that is not confirmed says why (`CornerSet.why` sums the reasons up by kind).

Corners across revolutions (`match_corners`, `build_corner_map`): a corner of a revolution is
the same as a landmark of the map when both are within ``max_distance_m`` and the Mahalanobis
distance of their difference under ``Σ_landmark + Σ_corner`` is within ``gate_chi2`` (99 %,
9.21); the assignment is optimal (Hungarian), the landmark fused by information weighting. Poses
make the frame the world; a static vehicle keeps the sonar frame for every revolution.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.geometry.line2d import intersect_lines_2d
from ulscal.geometry.polar import cartesian_from_polar, polar_jacobian
from ulscal.geometry.se2 import ominus, oplus, oplus_point, oplus_point_jacobians, wrap_angle
from ulscal.msis._presets import preset_with
from ulscal.msis.beams import Beams, MsisError, split_revolutions
from ulscal.msis.image import beam_poses_in_frame
from ulscal.msis.segment import (DespikeParams, Despiked, Returns, SegmentParams, despike_returns, segment,
                                 segment_params)

if TYPE_CHECKING:
    from collections.abc import Iterable

    from numpy.typing import ArrayLike
    from ulscal.msis.poses import Poses


__all__ = ["CornerError", "PointNoise", "ScanPoints", "scan_points", "CornerParams", "CORNER_PRESETS",
           "corner_params", "CornerSet", "detect_corners", "PipelineParams", "PIPELINE_PRESETS",
           "pipeline_params", "ScanCorners", "detect_scan_corners", "CornerMap", "match_corners",
           "build_corner_map", "CornerRun", "run_corners", "CHI2_2DOF_95", "CHI2_2DOF_99",
           "DEFAULT_BEAMWIDTH_RAD"]

#: χ² quantiles of 2 degrees of freedom.
CHI2_2DOF_95 = 5.991464547107979
CHI2_2DOF_99 = 9.210340371976184
#: Horizontal beam width assumed when a recording does not say (Tritech Micron/MiniKing: 3°).
DEFAULT_BEAMWIDTH_RAD = math.radians(3.0)


class CornerError(MsisError):
    """Bad corner-detection settings, or a scan the detector cannot work on."""


# ------------------------------------------------------------------------------------------ points
@dataclass(frozen=True)
class PointNoise:
    """Measurement noise of a return's point (module doc).

    Attributes
    ----------
    sigma_range_m : float or None
        1-σ range error, m; default ``sqrt(δr²/12 + (δr/4)²)``.
    sigma_bearing_rad : float or None
        1-σ bearing error, rad; default ``sqrt(step²/12 + (β/4)²)``.
    beamwidth_rad : float or None
        Horizontal beam width β, rad; default the recording's, else `DEFAULT_BEAMWIDTH_RAD`.
    """

    sigma_range_m: float | None = None
    sigma_bearing_rad: float | None = None
    beamwidth_rad: float | None = None

    def resolve(self, bin_length_m: float, step_rad: float, beamwidth_rad: float) -> tuple[float, float, float]:
        """``(σ_r m, σ_α rad, β rad)`` for a recording."""
        beta = float(self.beamwidth_rad) if self.beamwidth_rad is not None else beamwidth_rad
        sr = (math.sqrt(bin_length_m ** 2 / 12.0 + (bin_length_m / 4.0) ** 2) if self.sigma_range_m is None
              else float(self.sigma_range_m))
        sa = (math.sqrt(step_rad ** 2 / 12.0 + (beta / 4.0) ** 2) if self.sigma_bearing_rad is None
              else float(self.sigma_bearing_rad))
        return sr, sa, beta


@dataclass(frozen=True, eq=False)
class ScanPoints:
    """The points of one scan's returns in one frame (module doc), in beam order.

    Attributes
    ----------
    p_frame_m : (M, 2) float64
        Points in the frame (``frame``), m.
    cov_frame_m2 : (M, 2, 2) float64
        Their covariances, m².
    beam : (M,) int64
        Beam index in the scan.
    range_m, bearing_rad, time_s, db, excess_db : (M,) float64
        The returns' range, bearing (sonar frame), ping time, amplitude and excess over the
        object threshold (dB).
    x_frame_sonar : (M, 3) float64
        Pose of the sonar at each point's ping in the frame.
    x_world_frame : (3,) float64
        Pose of the frame in the world (zeros when static).
    time_frame_s : float
        Time of the frame (the scan's central time), s.
    static : bool
        No poses: the vehicle is taken as static, the frame is the sonar's.
    closed : bool
        The scan is a full turn: its sequence wraps around.
    n_beams : int
        Beams of the scan.
    bin_length_m, step_rad, beamwidth_rad, sigma_range_m, sigma_bearing_rad : float
        The recording's δr, head step and beam width, and the noise used for ``cov_frame_m2``.
    run_id : (M,) int64
        Continuous runs of the sequence (from the despiking; all 0 when not despiked).
    max_range_m : float
        The farthest bin's range, m (a corner beyond it is an extrapolation, not an observation).
    sonar_pose_cov_world : (N_beams, 3, 3) float64 or None
        Covariance of each beam's sonar pose in the world (`Poses.sonar_cov_at`), when the poses
        have one: what the world position of a corner seen by that beam inherits.
    """

    p_frame_m: np.ndarray
    cov_frame_m2: np.ndarray
    beam: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    time_s: np.ndarray
    db: np.ndarray
    excess_db: np.ndarray
    x_frame_sonar: np.ndarray
    x_world_frame: np.ndarray
    time_frame_s: float
    static: bool
    closed: bool
    n_beams: int
    bin_length_m: float
    step_rad: float
    beamwidth_rad: float
    sigma_range_m: float
    sigma_bearing_rad: float
    run_id: np.ndarray
    max_range_m: float = math.inf
    sonar_pose_cov_world: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.beam.size)

    @functools.cached_property
    def spread_m(self) -> np.ndarray:
        """(M,) ``sqrt(tr Σ_p)`` of each point, m (the RANSAC thresholds' unit)."""
        spread: np.ndarray = np.sqrt(np.trace(self.cov_frame_m2, axis1=1, axis2=2))
        return spread

    @property
    def frame(self) -> str:
        """``"sonar"`` (static) or ``"scan"`` (the sonar at ``time_frame_s``, placed in the world by
        ``x_world_frame``)."""
        return "sonar" if self.static else "scan"


def _step_rad(beams: Beams) -> float:
    d = np.abs(np.diff(np.unwrap(beams.head_angle_rad)))
    d = d[d > 1e-9]
    return float(np.median(d)) if d.size else 0.0


def scan_points(beams: Beams, returns: Returns, *, poses: Poses | None = None,
                x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0), centre_time_s: float | None = None, noise: PointNoise | None = None, closed: bool | None = None,
                run_id: ArrayLike | None = None) -> ScanPoints:
    """Points of ``returns`` (of ``beams``) in the frame of the sonar at the scan's central time.

    Parameters
    ----------
    beams : Beams
        The scan that was segmented.
    returns : Returns
        Its returns (use ``returns.primary()`` or the despiked ones for the detector).
    poses : ulscal.msis.poses.Poses, optional
        Vehicle poses (world); None: static vehicle (the output says so).
    x_vehicle_sonar : (3,) array_like
        Mounting of the sonar on the vehicle ``(x_m, y_m, θ_rad)``.
    centre_time_s : float, optional
        Time of the frame; default mid-scan.
    noise : PointNoise, optional
    closed : bool, optional
        Whether the sequence wraps (default: the scan spans a full turn).
    run_id : (M,) array_like of int, optional
        Continuous runs (`Despiked.run_id` of the kept returns).

    Returns
    -------
    ScanPoints

    Raises
    ------
    ulscal.msis.poses.PoseCoverageError
        If the poses do not cover the scan.
    """
    if len(beams) == 0:
        raise CornerError("no beams: nothing to place")
    x_ck, x_wc, t_c = beam_poses_in_frame(beams, poses, x_vehicle_sonar=x_vehicle_sonar, centre_time_s=centre_time_s)
    b = returns.beam
    r, a = returns.range_m, returns.bearing_rad
    p_sonar = cartesian_from_polar(r, a)
    xs = x_ck[b]
    p = oplus_point(xs, p_sonar) if b.size else np.zeros((0, 2))
    step = _step_rad(beams)
    bw = beams.info.beamwidth_h_rad
    bw = float(bw) if np.isfinite(bw) and bw > 0 else DEFAULT_BEAMWIDTH_RAD
    sr, sa, beta = (noise or PointNoise()).resolve(returns.bin_length_m, step, bw)
    J = polar_jacobian(r, a)
    cs = J @ np.diag([sr ** 2, sa ** 2]) @ np.swapaxes(J, -1, -2) if b.size else np.zeros((0, 2, 2))
    c, s = np.cos(xs[:, 2]), np.sin(xs[:, 2])
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    cov = R @ cs @ np.swapaxes(R, -1, -2)
    if closed is None:
        span = float(np.ptp(np.unwrap(beams.head_angle_rad))) if len(beams) > 1 else 0.0
        closed = span >= 2 * math.pi - 1.5 * max(step, 1e-9)
    rid = np.zeros(b.size, np.int64) if run_id is None else np.asarray(run_id, dtype=np.int64)
    if rid.shape != b.shape:
        raise CornerError(f"run_id must have shape {b.shape}, got {rid.shape}")
    return ScanPoints(p_frame_m=p, cov_frame_m2=cov, beam=b.astype(np.int64), range_m=r, bearing_rad=a,
                      time_s=returns.time_s, db=returns.db, excess_db=returns.excess_db, x_frame_sonar=xs, x_world_frame=np.asarray(x_wc, float),
                      time_frame_s=float(t_c), static=poses is None, closed=bool(closed), n_beams=len(beams),
                      bin_length_m=float(returns.bin_length_m), step_rad=step, beamwidth_rad=beta,
                      sigma_range_m=sr, sigma_bearing_rad=sa, run_id=rid,
                      max_range_m=float(np.max(beams.n_bins * beams.bin_length_m)),
                      sonar_pose_cov_world=None if poses is None else poses.sonar_cov_at(beams.time_s, x_vehicle_sonar))


# ------------------------------------------------------------------------------------------ detector
@dataclass(frozen=True)
class CornerParams:
    """Settings of `detect_corners` (module doc).

    Attributes
    ----------
    mode : str
        ``"paper"`` (seed 000, literally) or ``"refined"``.
    window : int
        Points in a window (odd, ≥ 3; seed 000: 13).
    min_angle_deg, max_angle_deg : float
        The corner band (seed 000 §3.2: 70°–120°).
    max_dis_m : float or None
        Largest ``dis(i, j)`` of a window's end points, m. The paper gives no value; its preset
        uses 4 m (a 90° corner of walls seen at up to 70° incidence passes at 13 m with 0.9°
        steps). None (the refined default): no distance test — the wall fits check continuity.
    candidate_margin_deg : float
        Refined: widening of the band for the candidate windows, degrees.
    side_points : int
        Refined: most points on each side fitted to a wall.
    min_side_inliers : int
        Refined: fewest wall inliers on each side.
    ransac_k : float
        Refined: RANSAC threshold in units of the points' RMS spread ``sqrt(tr Σ_p)``.
    guard_beamwidths : float
        Refined: points within this many beam widths (plus a step) of the corner's bearing are left
        out of the wall fits.
    max_gap_beams : float
        Refined: a wall's consecutive inliers are at most this many expected spacings apart
        (a beam step plus twice the bearing noise at their range, over the cosine of their
        incidence), and its nearest inlier at most the guard and this many spacings from the
        corner.
    max_incidence_deg : float
        Refined: a wall seen more obliquely than this is not a wall (grazing walls return no
        echo: such a "wall" is points of several things in a row).
    max_outlier_run : int
        Refined: a wall's inliers stop at this many consecutive outliers from the seed outward.
    nms_radius_m : float
        One corner within this distance, m.
    inflate : bool
        Refined: inflate each wall's covariance by its ``χ²/dof`` when above 1.
    seed : int
        RANSAC's random seed (results are reproducible).
    """

    mode: str = "refined"
    window: int = 13
    min_angle_deg: float = 70.0
    max_angle_deg: float = 120.0
    max_dis_m: float | None = None
    candidate_margin_deg: float = 20.0
    side_points: int = 14
    min_side_inliers: int = 6
    ransac_k: float = 2.5
    guard_beamwidths: float = 0.5
    max_gap_beams: float = 3.0
    max_incidence_deg: float = 80.0
    max_outlier_run: int = 2
    nms_radius_m: float = 0.75
    inflate: bool = True
    respect_runs: bool = False
    seeds_per_run: int = 2
    min_fit_excess_db: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in ("paper", "refined"):
            raise CornerError(f"mode must be 'paper' or 'refined', got {self.mode!r}")
        if int(self.window) != self.window or self.window < 3 or self.window % 2 == 0:
            raise CornerError(f"window must be an odd integer ≥ 3, got {self.window}")
        if not 0.0 < self.min_angle_deg < self.max_angle_deg < 180.0:
            raise CornerError(f"the angle band {self.min_angle_deg}–{self.max_angle_deg}° must lie in (0, 180)")
        if self.max_dis_m is not None and not self.max_dis_m > 0:
            raise CornerError(f"max_dis_m must be > 0 or None, got {self.max_dis_m}")
        if self.min_side_inliers < 2 or self.side_points < self.min_side_inliers:
            raise CornerError("need side_points ≥ min_side_inliers ≥ 2")


#: The paper's literal detector and the refined one.
CORNER_PRESETS = {"paper": CornerParams(mode="paper", max_dis_m=4.0), "refined": CornerParams()}


def corner_params(preset: CornerParams | str = "refined", **overrides: Any) -> CornerParams:
    """A preset of `CORNER_PRESETS` (or a `CornerParams`) with fields changed."""
    return preset_with(CORNER_PRESETS, preset, overrides, CornerParams, CornerError, "corner")


@dataclass(frozen=True, eq=False)
class CornerSet:
    """Corners of one scan, columnar (``K`` corners), in the frame of its `ScanPoints`.

    Attributes
    ----------
    xy_m : (K, 2) float64
        Corner positions, m, in ``frame``.
    cov_m2 : (K, 2, 2) float64
        Their covariances, m².
    angle_rad : (K,) float64
        Angle between the two walls at the corner, rad.
    orientation_rad : (K,) float64
        Direction of the bisector of the walls (from the corner between them), in ``frame``, rad.
    convex : (K,) bool
        The sonar sees the corner from outside the angle (a pier's corner) rather than inside
        (a pool's).
    support : (K,) int64
        Points that made the corner (refined: wall inliers on both sides; paper: the window).
    score : (K,) float64
        Refined: ``min(n_a, n_b) / side_points``; paper: the sharpness ``1 − θ/180°``.
    time_s : (K,) float64
        Ping time of the corner's centre beam, s.
    beam : (K,) int64
        That beam's index in the scan.
    xy_sonar_m : (K, 2) float64
        The corner in the sonar frame at ``time_s``, m.
    cov_sonar_m2 : (K, 2, 2) float64
        ``cov_m2`` in that sonar frame: the measurement covariance an EKF-SLAM update takes.
    walls_m : (K, 2, 2, 2) float64
        For drawing: per corner, per wall, the segment ``[corner, far end of its inliers]``.
    pose_cov_world_m2 : (K, 2, 2) float64
        What the uncertainty of the sonar's pose at ``time_s`` adds to the corner's covariance in
        the world (``J_x Σ_x J_xᵀ``, `Poses.sonar_cov_at`); zeros when static or when the poses
        carry no covariance. ``cov_m2`` is the measurement's own (relative to its frame).
    frame : str
        ``"sonar"`` or ``"scan"`` (`ScanPoints.frame`).
    x_world_frame : (3,) float64
        Pose of that frame in the world.
    static : bool
    mode : str
    n_candidates : int
        Windows that passed the window test (before suppression and refinement).
    why : str
        When there is no corner: why not (else "").
    """

    xy_m: np.ndarray
    cov_m2: np.ndarray
    angle_rad: np.ndarray
    orientation_rad: np.ndarray
    convex: np.ndarray
    support: np.ndarray
    score: np.ndarray
    time_s: np.ndarray
    beam: np.ndarray
    xy_sonar_m: np.ndarray
    cov_sonar_m2: np.ndarray
    walls_m: np.ndarray
    pose_cov_world_m2: np.ndarray
    frame: str
    x_world_frame: np.ndarray
    static: bool
    mode: str
    n_candidates: int
    why: str = ""

    _COLUMNS = ("xy_m", "cov_m2", "angle_rad", "orientation_rad", "convex", "support", "score", "time_s", "beam",
                "xy_sonar_m", "cov_sonar_m2", "walls_m", "pose_cov_world_m2")

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])

    def select(self, idx: ArrayLike) -> "CornerSet":
        return replace(self, **{c: getattr(self, c)[idx] for c in self._COLUMNS})

    def in_world(self, *, pose_uncertainty: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(xy_world_m (K, 2), cov_world_m2 (K, 2, 2), orientation_world_rad (K,))``: the corners
        placed by ``x_world_frame`` (the same as the frame's when static); the covariance is the
        measurement's, rotated into the world, plus (``pose_uncertainty``) what the pose of the
        sonar at each corner's time adds (`pose_cov_world_m2`)."""
        x = self.x_world_frame
        c, s = math.cos(x[2]), math.sin(x[2])
        R = np.array([[c, -s], [s, c]])
        xy = oplus_point(x, self.xy_m) if len(self) else np.zeros((0, 2))
        cov = R @ self.cov_m2 @ R.T
        if pose_uncertainty:
            cov = cov + self.pose_cov_world_m2
        return xy, cov, wrap_angle(self.orientation_rad + x[2])

    @classmethod
    def empty(cls, pts: ScanPoints, mode: str, why: str, n_candidates: int = 0) -> "CornerSet":
        z = np.zeros(0)
        return cls(xy_m=np.zeros((0, 2)), cov_m2=np.zeros((0, 2, 2)), angle_rad=z, orientation_rad=z,
                   convex=np.zeros(0, bool), support=np.zeros(0, np.int64), score=z, time_s=z,
                   beam=np.zeros(0, np.int64), xy_sonar_m=np.zeros((0, 2)), cov_sonar_m2=np.zeros((0, 2, 2)),
                   walls_m=np.zeros((0, 2, 2, 2)), pose_cov_world_m2=np.zeros((0, 2, 2)),
                   frame=pts.frame, x_world_frame=pts.x_world_frame, static=pts.static, mode=mode,
                   n_candidates=n_candidates, why=why)


def _window_geometry(P: np.ndarray, h: int, closed: bool
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every window's pairs at once: centres (K,), angles (K, h) rad, dis(i, j) (K, h) m, leg
    lengths (K, h), and the indices I, J (K, h) of the pairs m = 1..h."""
    M = P.shape[0]
    centres = np.arange(M) if closed else np.arange(h, M - h)
    m = np.arange(1, h + 1)
    I = centres[:, None] - m[None, :]
    J = centres[:, None] + m[None, :]
    if closed:
        I, J = np.mod(I, M), np.mod(J, M)
    pk = P[centres][:, None, :]
    a = P[I] - pk
    b = P[J] - pk
    la = np.hypot(a[..., 0], a[..., 1])
    lb = np.hypot(b[..., 0], b[..., 1])
    ok = (la > 0) & (lb > 0)
    cosang = np.einsum("kmi,kmi->km", a, b) / np.where(ok, la * lb, 1.0)
    theta = np.arccos(np.clip(cosang, -1.0, 1.0))
    dis = np.hypot(*(P[J] - P[I]).transpose(2, 0, 1))
    return centres, theta, dis, ok, I, J


def _candidate_groups(centres: np.ndarray, passed: np.ndarray, M: int, closed: bool, gap: int) -> list[np.ndarray]:
    """Runs of passing windows along the sequence (passing centres at most ``gap`` apart; a closed
    sequence joins its ends), each as indices into ``centres``."""
    idx = np.flatnonzero(passed)
    if idx.size == 0:
        return []
    c = centres[idx]
    new = np.r_[True, np.diff(c) > gap]
    gid = np.cumsum(new) - 1
    if closed and gid[-1] > 0 and (c[0] + M - c[-1]) <= gap:
        gid[gid == gid[-1]] = 0
    return [idx[gid == g] for g in np.unique(gid)]


def _suppress_runs(centres: np.ndarray, passed: np.ndarray, score: np.ndarray, M: int, closed: bool,
                   gap: int) -> np.ndarray:
    """Indices (into ``centres``) of the best-scoring window of each run of passing windows."""
    groups = _candidate_groups(centres, passed, M, closed, gap)
    return np.asarray([g[np.argmax(score[g])] for g in groups], dtype=np.int64)


def _paper(pts: ScanPoints, p: CornerParams) -> CornerSet:
    P = pts.p_frame_m
    M = P.shape[0]
    h = (p.window - 1) // 2
    centres, theta, dis, ok, I, J = _window_geometry(P, h, pts.closed)
    lo, hi = math.radians(p.min_angle_deg), math.radians(p.max_angle_deg)
    max_dis = np.inf if p.max_dis_m is None else p.max_dis_m
    pair_ok = ok & (dis <= max_dis) & (theta >= lo) & (theta <= hi)
    passed = pair_ok.all(axis=1)                # the outer pair and every inner pair
    n_cand = int(passed.sum())
    if n_cand == 0:
        outer = ok[:, -1] & (dis[:, -1] <= max_dis) & (theta[:, -1] >= lo) & (theta[:, -1] <= hi)
        return CornerSet.empty(pts, "paper", f"no window of {p.window} points passed: {int(outer.sum())} of "
                               f"{centres.size} outer pairs within {max_dis:g} m and {p.min_angle_deg:g}–"
                               f"{p.max_angle_deg:g}°, none with every inner pair too")
    sharp = 1.0 - theta[:, -1] / math.pi
    keep = _suppress_runs(centres, passed, sharp, M, pts.closed, gap=1)
    k = centres[keep]
    a = P[I[keep, -1]] - P[k]
    b = P[J[keep, -1]] - P[k]
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    bis = ua + ub
    orient = np.arctan2(bis[:, 1], bis[:, 0])
    xy = P[k]
    walls = np.stack([np.stack([xy, P[I[keep, -1]]], 1), np.stack([xy, P[J[keep, -1]]], 1)], 1)
    cs = _finish(pts, xy, pts.cov_frame_m2[k], theta[keep, -1], orient, np.full(k.size, p.window, np.int64),
                 sharp[keep], k, walls, "paper", n_cand)
    return _nms(cs, p.nms_radius_m)


def _finish(pts: ScanPoints, xy: np.ndarray, cov: ArrayLike, angle: ArrayLike, orient: np.ndarray, support: ArrayLike,
            score: ArrayLike, seq_idx: np.ndarray, walls: ArrayLike, mode: str, n_cand: int) -> CornerSet:
    """A CornerSet from per-corner arrays (seq_idx: the centre points in the sequence)."""
    xs = pts.x_frame_sonar[seq_idx]
    xy_sonar = oplus_point(ominus(xs), xy) if len(seq_idx) else np.zeros((0, 2))
    cs_, sn_ = np.cos(xs[:, 2]), np.sin(xs[:, 2])
    R_fs = np.stack([np.stack([cs_, -sn_], -1), np.stack([sn_, cs_], -1)], -2)        # sonar -> frame
    cov_sonar = np.swapaxes(R_fs, -1, -2) @ np.asarray(cov, float).reshape(-1, 2, 2) @ R_fs
    pose_cov = np.zeros((len(seq_idx), 2, 2))
    if pts.sonar_pose_cov_world is not None and len(seq_idx):
        # the corner in the world is x_world_sonar(t_k) ⊕ xy_sonar: the pose's part, J_x Σ_x J_xᵀ
        Jx, _ = oplus_point_jacobians(oplus(pts.x_world_frame, xs), xy_sonar)
        C = pts.sonar_pose_cov_world[pts.beam[seq_idx]]
        pose_cov = Jx @ C @ np.swapaxes(Jx, -1, -2)
    o = xs[:, :2]
    bis = np.stack([np.cos(orient), np.sin(orient)], -1)
    convex = np.einsum("ki,ki->k", bis, o - xy) < 0   # the sonar is not between the walls
    return CornerSet(xy_m=np.asarray(xy, float), cov_m2=np.asarray(cov, float), angle_rad=np.asarray(angle, float),
                     orientation_rad=wrap_angle(orient), convex=convex, support=np.asarray(support, np.int64),
                     score=np.asarray(score, float), time_s=pts.time_s[seq_idx], beam=pts.beam[seq_idx],
                     xy_sonar_m=xy_sonar, cov_sonar_m2=cov_sonar, walls_m=np.asarray(walls, float),
                     pose_cov_world_m2=pose_cov,
                     frame=pts.frame,
                     x_world_frame=pts.x_world_frame, static=pts.static, mode=mode, n_candidates=int(n_cand))


def _nms(cs: CornerSet, radius_m: float) -> CornerSet:
    """Keep one corner within ``radius_m``: the best score (ties: the smaller covariance)."""
    if len(cs) < 2:
        return cs
    order = np.lexsort((np.trace(cs.cov_m2, axis1=1, axis2=2), -cs.score))
    keep: list[int] = []
    for i in order:
        if all(np.hypot(*(cs.xy_m[i] - cs.xy_m[j])) > radius_m for j in keep):
            keep.append(i)
    return cs.select(np.sort(np.asarray(keep, dtype=np.int64)))


# ------------------------------------------------------------------------------------------ refinement
# Every candidate's two walls are fitted at once: arrays over (G sides, L points a side), padded.

class _Rejected:
    """Why a candidate was not confirmed: a category and a sentence."""

    __slots__ = ("code", "text")

    def __init__(self, code: str, text: str) -> None:
        self.code, self.text = code, text

    def __repr__(self) -> str:
        return f"_Rejected({self.code!r}, {self.text!r})"


_REASONS = {"few": "too few wall points", "nowall": "no wall fitted", "grazing": "a grazing 'wall'",
            "parallel": "parallel walls", "cross": "walls that cross", "gap": "a wall ending short of the corner",
            "angle": "an angle outside the band", "range": "a corner beyond the range"}


def _summarise(reasons: list[_Rejected]) -> str:
    """``3 × too few wall points (e.g. …); 1 × …``, most frequent first."""
    by: dict[str, list[str]] = {}
    for r in reasons:
        by.setdefault(r.code, []).append(r.text)
    parts = [f"{len(v)} × {_REASONS.get(c, c)} (e.g. {v[0]})" for c, v in sorted(by.items(), key=lambda kv: -len(kv[1]))]
    return "; ".join(parts)


def _sides(pts: ScanPoints, seeds: np.ndarray, direction: int, n: int,
           respect_runs: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sequence indices (S, n) of up to ``n`` points from each seed (exclusive) in ``direction``,
    and which exist (S, n)."""
    M = len(pts)
    idx = seeds[:, None] + direction * np.arange(1, n + 1)[None, :]
    if pts.closed:
        valid = np.broadcast_to(np.arange(n)[None, :] < max(0, min(n, (M - 1) // 2)), idx.shape).copy()
        idx = np.mod(idx, M)
    else:
        valid = (idx >= 0) & (idx < M)
        idx = np.clip(idx, 0, M - 1)
    if respect_runs:
        valid &= np.logical_and.accumulate(pts.run_id[idx] == pts.run_id[seeds][:, None], axis=1)
    return idx, valid


def _masked_median(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Median of each row of ``x`` over the entries where ``m`` (NaN for none)."""
    v = np.sort(np.where(m, x, np.inf), axis=1)
    n = m.sum(axis=1)
    r = np.arange(x.shape[0])
    lo, hi = np.maximum((n - 1) // 2, 0), np.maximum(n // 2, 0)
    return np.where(n > 0, 0.5 * (v[r, lo] + v[r, np.minimum(hi, x.shape[1] - 1)]), np.nan)


def _tls(P: np.ndarray, m: np.ndarray) -> dict[str, Any]:
    """Total-least-squares lines (`ulscal.geometry.line2d.fit_line_2d`, batched) through the points
    ``P`` (G, L, 2) where ``m`` (G, L)."""
    w = m.astype(np.float64)
    n = w.sum(axis=1)
    c = (w[..., None] * P).sum(axis=1) / np.maximum(n, 1.0)[:, None]
    u = (P - c[:, None, :]) * w[..., None]
    sxx, syy, sxy = (u[..., 0] ** 2).sum(1), (u[..., 1] ** 2).sum(1), (u[..., 0] * u[..., 1]).sum(1)
    alpha = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
    root = np.hypot(0.5 * (sxx - syy), sxy)
    phi = wrap_angle(alpha + 0.5 * math.pi)
    normal = np.stack([np.cos(phi), np.sin(phi)], -1)
    return {"n": n, "c": c, "phi": phi, "normal": normal, "dir": np.stack([-normal[:, 1], normal[:, 0]], -1),
            "d": np.einsum("gi,gi->g", normal, c), "lam_t": 0.5 * (sxx + syy) + root,
            "lam_n": np.maximum(0.5 * (sxx + syy) - root, 0.0)}


def _spacing_m(pts: ScanPoints, r_m: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
    """Expected spacing of consecutive points along a wall at range ``r_m`` and incidence
    ``acos(cos_inc)``: a beam step plus twice the bearing noise, stretched by the obliquity."""
    spacing: np.ndarray = r_m * (pts.step_rad + 2.0 * pts.sigma_bearing_rad) / np.maximum(cos_inc, 0.1)
    return spacing


def _cos_incidence(pts: ScanPoints, idx: np.ndarray, m: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """(G,) median cosine of the incidence of the beams of the points ``idx`` (G, L) where ``m`` on
    walls of unit ``normal`` (G, 2)."""
    v = pts.p_frame_m[idx] - pts.x_frame_sonar[idx, :2]
    cos = np.abs(np.einsum("gli,gi->gl", v, normal)) / np.maximum(np.hypot(v[..., 0], v[..., 1]), 1e-12)
    return _masked_median(cos, m)


def _fit_walls(pts: ScanPoints, idx: np.ndarray, use: np.ndarray, p: CornerParams) -> dict[str, Any]:
    """Walls through the points ``idx`` (G, L), ordered from each seed outward, where ``use``:
    exhaustive two-point consensus, one re-selection, inliers contiguous from the seed, cut at
    the first gap, refitted. Returns the lines, the inlier mask (G, L) and a reason code ("" ok)."""
    G, L = idx.shape
    P = pts.p_frame_m[idx]
    need = p.min_side_inliers
    spread = pts.spread_m[idx]
    thr = np.maximum(p.ransac_k * _masked_median(spread, use), 0.5 * pts.bin_length_m)
    thr = np.where(np.isfinite(thr), thr, 0.5 * pts.bin_length_m)
    code = np.where(use.sum(1) < need, "few", "").astype(object)
    iu, ju = np.triu_indices(L, 1)
    d = P[:, ju] - P[:, iu]
    ln = np.hypot(d[..., 0], d[..., 1])
    okh = use[:, iu] & use[:, ju] & (ln > 0)
    nrm = np.stack([-d[..., 1], d[..., 0]], -1) / np.where(ln > 0, ln, 1.0)[..., None]
    res = np.abs(np.matmul(nrm, P.transpose(0, 2, 1)) - np.einsum("ghi,ghi->gh", P[:, iu], nrm)[..., None])
    inl = (res <= thr[:, None, None]) & use[:, None, :] & okh[..., None]
    count = inl.sum(2)
    ssr = np.where(inl, res * res, 0.0).sum(2)
    score = count - ssr / (thr[:, None] ** 2 * (L + 1))            # most inliers, then the smaller SSR
    best = np.argmax(np.where(okh, score, -1.0), axis=1)
    mask = inl[np.arange(G), best]
    code = np.where((code == "") & (mask.sum(1) < need), "nowall", code)
    line = _tls(P, mask)                                          # refit, then re-select once
    re = np.abs(np.einsum("gli,gi->gl", P, line["normal"]) - line["d"][:, None]) <= thr[:, None]
    re &= use
    better = re.sum(1) >= need
    mask = np.where(better[:, None], re, mask)
    # inliers contiguous from the seed: after the first inlier, more than max_outlier_run outliers
    # in a row end the wall (guarded points neither count nor break)
    out = use & ~mask
    cols = np.arange(L)[None, :]
    last_in = np.maximum.accumulate(np.where(mask, cols, -1), axis=1)
    co = np.cumsum(out, axis=1)
    co_at_last = np.take_along_axis(np.c_[np.zeros((G, 1), int), co], last_in + 1, axis=1)
    run = np.where(last_in >= 0, co - co_at_last, 0)
    broken = np.logical_or.accumulate(run > p.max_outlier_run, axis=1)
    mask &= ~broken
    # a wall does not jump: cut it at the first gap between consecutive inliers wider than
    # `max_gap_beams` expected spacings
    line = _tls(P, mask)
    cos_inc = _cos_incidence(pts, idx, mask, line["normal"])
    code = np.where((code == "") & (mask.sum(1) >= 2) & (cos_inc < math.cos(math.radians(p.max_incidence_deg))),
                    "grazing", code)
    r_w = _masked_median(pts.range_m[idx], mask)
    max_step = p.max_gap_beams * _spacing_m(pts, r_w, cos_inc) + 2.0 * pts.bin_length_m
    prev = np.maximum.accumulate(np.where(mask, cols, -1), axis=1)
    prev = np.c_[np.full((G, 1), -1), prev[:, :-1]]
    pp = np.take_along_axis(P, np.maximum(prev, 0)[..., None], axis=1)
    step = np.hypot(*(P - pp).transpose(2, 0, 1))
    wide = mask & (prev >= 0) & (step > max_step[:, None])
    mask &= ~np.logical_or.accumulate(wide, axis=1)
    code = np.where((code == "") & (mask.sum(1) < need), "few", code)
    line = _tls(P, mask)
    line.update(mask=mask, code=code, idx=idx, thr=thr)
    return line


def _wall_cov(pts: ScanPoints, w: dict[str, Any], inflate: bool) -> np.ndarray:
    """(G, 2, 2) covariance of each wall's ``(φ, d)`` from its points' covariances (first order,
    `ulscal.geometry.line2d.line_2d_param_jacobian`, batched), inflated by ``χ²/dof`` > 1."""
    P = pts.p_frame_m[w["idx"]]
    C = pts.cov_frame_m2[w["idx"]]
    m = w["mask"].astype(np.float64)
    n, t, c = w["normal"], w["dir"], w["c"]
    u = P - c[:, None, :]
    gap = np.maximum(w["lam_t"] - w["lam_n"], 1e-300)
    ut, un = np.einsum("gli,gi->gl", u, t), np.einsum("gli,gi->gl", u, n)
    dphi = -(ut[..., None] * n[:, None, :] + un[..., None] * t[:, None, :]) / gap[:, None, None]
    dd = n[:, None, :] / np.maximum(w["n"], 1.0)[:, None, None] + np.einsum("gi,gi->g", t, c)[:, None, None] * dphi
    J = np.stack([dphi, dd], axis=2) * m[..., None, None]            # (G, L, 2, 2)
    cov = np.einsum("glij,gljk,glmk->gim", J, C, J)
    var_perp = np.einsum("gi,glij,gj->gl", n, C, n)
    r = un                                                            # n·(p − c) = n·p − d
    chi2_dof = (m * r * r / var_perp).sum(1) / np.maximum(w["n"] - 2.0, 1.0)
    if inflate:
        cov = cov * np.maximum(chi2_dof, 1.0)[:, None, None]
    out: np.ndarray = cov
    return out


def _refine(pts: ScanPoints, seeds: np.ndarray, p: CornerParams) -> dict[str, Any]:
    """Refine the candidates at sequence indices ``seeds`` (S,) all at once (module doc, steps 2–4)."""
    S = seeds.size
    P = pts.p_frame_m
    o = pts.x_frame_sonar[seeds, :2]
    guard = p.guard_beamwidths * pts.beamwidth_rad + 0.5 * pts.step_rad
    ia, va = _sides(pts, seeds, -1, p.side_points, p.respect_runs)
    ib, vb = _sides(pts, seeds, +1, p.side_points, p.respect_runs)
    idx = np.concatenate([ia, ib])
    valid = np.concatenate([va, vb])
    oo = np.concatenate([o, o])
    ang = np.arctan2(P[idx, 1] - oo[:, 1:2], P[idx, 0] - oo[:, 0:1])
    base = valid & (pts.excess_db[idx] >= p.min_fit_excess_db)
    min_sin = math.sin(math.radians(20.0))

    def fit(corner_dir: np.ndarray) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray]:
        cd = np.concatenate([corner_dir, corner_dir])
        w = _fit_walls(pts, idx, base & (np.abs(wrap_angle(ang - cd[:, None])) >= guard), p)
        c, J, ok = intersect_lines_2d(w["phi"][:S], w["d"][:S], w["phi"][S:], w["d"][S:], min_sin=min_sin)
        return w, c, J, ok

    d0 = np.arctan2(P[seeds, 1] - o[:, 1], P[seeds, 0] - o[:, 0])
    w, c, J, ok = fit(d0)
    d1 = np.arctan2(c[:, 1] - o[:, 1], c[:, 0] - o[:, 0])
    again = ok & (np.abs(wrap_angle(d1 - d0)) >= 0.25 * pts.step_rad)
    if again.any():                                          # once more with the intersection's bearing
        w2, c2, J2, ok2 = fit(np.where(again, d1, d0))
        a2 = np.concatenate([again, again])
        for k in w:
            if isinstance(w[k], np.ndarray) and w[k].shape[:1] == (2 * S,):
                w[k] = np.where(a2.reshape((-1,) + (1,) * (w[k].ndim - 1)), w2[k], w[k])
        c = np.where(again[:, None], c2, c)
        J = np.where(again[:, None, None], J2, J)
        ok = np.where(again, ok2, ok)
    code = np.where(w["code"][:S] != "", w["code"][:S], w["code"][S:]).astype(object)
    code = np.where((code == "") & ~ok, "parallel", code)
    # the corner: every inlier on its own side of it, walls reaching it, the angle in the band
    mask, I = w["mask"], idx
    cc = np.concatenate([c, c])
    s = np.einsum("gli,gi->gl", P[I] - cc[:, None, :], w["dir"])
    sgn = np.where(_masked_median(s, mask) >= 0, 1.0, -1.0)
    s = s * sgn[:, None]
    thr = np.maximum(p.ransac_k * _masked_median(pts.spread_m[I], mask), 0.5 * pts.bin_length_m)
    cross = (mask & (s < -thr[:, None])).any(axis=1)
    code = np.where((code == "") & (cross[:S] | cross[S:]), "cross", code)
    gap = np.where(mask.any(1), np.min(np.where(mask, s, np.inf), axis=1), np.inf)
    far = np.where(mask.any(1), np.max(np.where(mask, s, -np.inf), axis=1), 0.0)
    rc = np.hypot(*(c - o).T)
    rcc = np.concatenate([rc, rc])
    ci = _cos_incidence(pts, I, mask, w["normal"])
    max_gap = rcc * guard / np.maximum(ci, 0.1) + p.max_gap_beams * _spacing_m(pts, rcc, ci) + 2.0 * pts.bin_length_m
    short = gap > max_gap
    code = np.where((code == "") & (short[:S] | short[S:]), "gap", code)
    beyond = rc > pts.max_range_m - 2.0 * pts.bin_length_m
    code = np.where((code == "") & beyond, "range", code)
    u = sgn[:, None] * w["dir"]
    angle = np.arccos(np.clip(np.einsum("si,si->s", u[:S], u[S:]), -1.0, 1.0))
    lo, hi = math.radians(p.min_angle_deg), math.radians(p.max_angle_deg)
    code = np.where((code == "") & ~((angle >= lo) & (angle <= hi)), "angle", code)
    covw = _wall_cov(pts, w, p.inflate)
    Sg = np.zeros((S, 4, 4))
    Sg[:, :2, :2], Sg[:, 2:, 2:] = covw[:S], covw[S:]
    cov = J @ Sg @ np.swapaxes(J, -1, -2)
    bis = u[:S] + u[S:]
    n_in = mask.sum(1)
    ends = cc + u * far[:, None]
    texts = []
    for i in range(S):
        ci_ = code[i]
        if ci_ == "":
            texts.append("")
        elif ci_ in ("few", "nowall"):
            g = i if w["code"][i] != "" else S + i
            texts.append(f"{int(n_in[g])} wall inliers contiguous from the corner, fewer than {p.min_side_inliers}"
                         if ci_ == "few" else "no consensus of a wall")
        elif ci_ == "grazing":
            g = i if w["code"][i] == "grazing" else S + i
            texts.append(f"a wall at {math.degrees(math.acos(min(1.0, ci[g]))):.0f}° incidence (beyond "
                         f"{p.max_incidence_deg:g}°: a grazing wall returns no echo; points of other things in a row)")
        elif ci_ == "parallel":
            texts.append("the two walls are nearly parallel")
        elif ci_ == "cross":
            texts.append("a wall's points lie on both sides of the intersection (the walls cross, they do not meet)")
        elif ci_ == "range":
            texts.append(f"the walls meet {rc[i]:.2f} m away, at or beyond the range ({pts.max_range_m:.2f} m)")
        elif ci_ == "gap":
            g = i if short[i] else S + i
            texts.append(f"a wall ends {gap[g]:.2f} m from the intersection (more than {max_gap[g]:.2f} m)")
        else:
            texts.append(f"the walls meet at {math.degrees(angle[i]):.1f}°, outside {p.min_angle_deg:g}–"
                         f"{p.max_angle_deg:g}°")
    return {"ok": code == "", "code": code, "text": texts, "xy": c, "cov": cov, "angle": angle,
            "orient": np.arctan2(bis[:, 1], bis[:, 0]), "support": n_in[:S] + n_in[S:],
            "score": np.minimum(n_in[:S], n_in[S:]) / p.side_points,
            "walls": np.stack([np.stack([c, ends[:S]], 1), np.stack([c, ends[S:]], 1)], 1)}


def _refined(pts: ScanPoints, p: CornerParams) -> CornerSet:
    P = pts.p_frame_m
    M = P.shape[0]
    h = (p.window - 1) // 2
    centres, theta, dis, ok, I, J = _window_geometry(P, h, pts.closed)
    margin = math.radians(p.candidate_margin_deg)
    lo, hi = math.radians(p.min_angle_deg) - margin, math.radians(p.max_angle_deg) + margin
    pair_ok = ok & (dis <= (np.inf if p.max_dis_m is None else p.max_dis_m)) & (theta >= lo) & (theta <= hi)
    m0 = max(2, int(math.ceil(h / 2)))
    run = pts.run_id
    same_run = (run[I[:, -1]] == run[centres]) & (run[J[:, -1]] == run[centres])
    passed = pair_ok[:, m0 - 1:].all(axis=1) & (same_run | (not p.respect_runs))
    n_cand = int(passed.sum())
    if n_cand == 0:
        return CornerSet.empty(pts, "refined", f"no window of {p.window} points has an angle within "
                               f"{p.min_angle_deg - p.candidate_margin_deg:g}–{p.max_angle_deg + p.candidate_margin_deg:g}° "
                               f"at its outer and inner pairs ({centres.size} windows)")
    sharp = 1.0 - theta[:, -1] / math.pi
    groups = _candidate_groups(centres, passed, M, pts.closed, gap=max(1, h // 2))
    # the sharpest windows of each run of candidates; the first confirmed one is the run's corner
    order = [g[np.argsort(-sharp[g], kind="stable")[: p.seeds_per_run]] for g in groups]
    seeds = centres[np.concatenate(order)]
    gid = np.repeat(np.arange(len(groups)), [o.size for o in order])
    r = _refine(pts, seeds, p)
    chosen, seen = [], set()
    for i in np.flatnonzero(r["ok"]):
        if gid[i] not in seen:
            seen.add(gid[i])
            chosen.append(i)
    if not chosen:
        reasons = [_Rejected(c, t) for c, t in zip(r["code"], r["text"])]
        return CornerSet.empty(pts, "refined", f"{len(groups)} candidate place(s), none confirmed by two walls: "
                               f"{_summarise(reasons)}", n_cand)
    k = np.asarray(chosen, dtype=np.int64)
    cs = _finish(pts, r["xy"][k], r["cov"][k], r["angle"][k], r["orient"][k], r["support"][k], r["score"][k],
                 seeds[k], r["walls"][k], "refined", n_cand)
    return _nms(cs, p.nms_radius_m)


def detect_corners(pts: ScanPoints, params: CornerParams | str = "refined") -> CornerSet:
    """Corners of one scan's points (module doc).

    Parameters
    ----------
    pts : ScanPoints
        In beam order (one return per beam: the primary or despiked ones).
    params : CornerParams or str
        Settings or a preset (``"paper"``, ``"refined"``).

    Returns
    -------
    CornerSet
        Possibly empty, with ``why`` saying why.
    """
    p = corner_params(params)
    if len(pts) and np.any(np.diff(pts.beam) <= 0):
        raise CornerError("detect_corners needs one point per beam in beam order (use Returns.primary())")
    if len(pts) < p.window:
        return CornerSet.empty(pts, p.mode, f"{len(pts)} points: fewer than a window of {p.window}")
    return _paper(pts, p) if p.mode == "paper" else _refined(pts, p)


# ------------------------------------------------------------------------------------------ pipeline
@dataclass(frozen=True)
class PipelineParams:
    """Segmentation, despiking, point noise and detector settings of one pipeline.

    Attributes
    ----------
    name : str
    segment : SegmentParams
    despike : DespikeParams or None
        None: no despiking (the paper).
    corners : CornerParams
    noise : PointNoise
    """

    name: str
    segment: SegmentParams
    despike: DespikeParams | None
    corners: CornerParams
    noise: PointNoise = field(default_factory=PointNoise)


#: ``paper``: seed 000 as published (13/22 dB, 2 m gate, highest return, no smoothing, the literal
#: detector); ``adaptive``: data-following thresholds, despiking, the refined detector.
PIPELINE_PRESETS = {
    "paper": PipelineParams("paper", segment_params("paper"), None, corner_params("paper")),
    "adaptive": PipelineParams("adaptive", segment_params("adaptive"), DespikeParams(), corner_params("refined")),
}


def pipeline_params(preset: PipelineParams | str = "adaptive", **overrides: Any) -> PipelineParams:
    """A preset of `PIPELINE_PRESETS` (or a `PipelineParams`) with fields changed."""
    base = preset if isinstance(preset, PipelineParams) else PIPELINE_PRESETS.get(str(preset))
    if base is None:
        raise CornerError(f"no preset {preset!r}: choose one of {', '.join(PIPELINE_PRESETS)}")
    return replace(base, **overrides) if overrides else base


@dataclass(frozen=True, eq=False)
class ScanCorners:
    """Everything the pipeline made of one scan.

    Attributes
    ----------
    index : int
        Which scan of the recording: its index among the full turns (sector scans: the sweeps), as
        ``run_corners(scans=K)`` counts them; with ``scans="all"``, among all its scans.
    beams : slice
        Its beams in the recording.
    returns : Returns
        All returns of the segmentation.
    despiked : Despiked or None
    points : ScanPoints
        The points the detector used.
    corners : CornerSet
    """

    index: int
    beams: slice
    returns: Returns
    despiked: Despiked | None
    points: ScanPoints
    corners: CornerSet


def detect_scan_corners(beams: Beams, params: PipelineParams | str = "adaptive", *, poses: Poses | None = None,
                        x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0), closed: bool | None = None, index: int = 0,
                        beam_slice: slice | None = None) -> ScanCorners:
    """Segment, despike, place and detect the corners of one scan (a revolution or a sweep).

    Parameters
    ----------
    beams : Beams
        The scan.
    params : PipelineParams or str
        ``"adaptive"`` or ``"paper"`` (`PIPELINE_PRESETS`).
    poses : Poses, optional
        Vehicle poses for motion compensation (none: static).
    x_vehicle_sonar : (3,) array_like
        The sonar's mounting on the vehicle.
    closed : bool, optional
        The scan is a full turn (default: from its span).

    Returns
    -------
    ScanCorners
    """
    pp = pipeline_params(params)
    if len(beams) == 0:
        raise CornerError("an empty scan: no beams")
    if closed is None:
        span = float(np.ptp(np.unwrap(beams.head_angle_rad))) if len(beams) > 1 else 0.0
        closed = span >= 2 * math.pi - 1.5 * max(_step_rad(beams), 1e-9)
    ret = segment(beams, pp.segment)
    if len(beams) < pp.corners.window:
        pts = scan_points(beams, ret.primary(), poses=poses, x_vehicle_sonar=x_vehicle_sonar, noise=pp.noise,
                          closed=closed)
        cs = CornerSet.empty(pts, pp.corners.mode, f"{len(beams)} beams: fewer than a window of {pp.corners.window} "
                             "points (a narrow sector scan?)")
        return ScanCorners(index=index, beams=beam_slice if beam_slice is not None else slice(0, len(beams)),
                           returns=ret, despiked=None, points=pts, corners=cs)
    if pp.despike is not None:
        ds = despike_returns(ret, pp.despike, closed=closed)
        use, run = ds.returns, ds.run_id[ds.kept]
    else:
        ds, use, run = None, ret.primary(), None
    pts = scan_points(beams, use, poses=poses, x_vehicle_sonar=x_vehicle_sonar, noise=pp.noise, closed=closed,
                      run_id=run)
    cs = detect_corners(pts, pp.corners)
    if len(cs) == 0 and len(use) == 0:
        th = ret.thresholds
        cs = replace(cs, why=f"no returns: no bin of the {len(beams)} beams reaches the object threshold "
                             f"(median {th.summary()['median_object_threshold_db'] or float('nan'):.1f} dB) beyond "
                             f"the {th.ringing_gate_m:.2f} m gate — a scan of noise only?")
    elif len(cs) == 0 and ds is not None and len(use) < 0.2 * len(ret.primary()):
        cs = replace(cs, why=cs.why + f"; the despiking dropped {len(ret.primary()) - len(use)} of "
                                      f"{len(ret.primary())} returns as isolated or spikes (noise-like returns)")
    return ScanCorners(index=index, beams=beam_slice if beam_slice is not None else slice(0, len(beams)),
                       returns=ret, despiked=ds, points=pts, corners=cs)


@dataclass(frozen=True, eq=False)
class CornerMap:
    """Corners matched across scans into landmarks (module doc), in the world (or the static
    sonar) frame.

    Attributes
    ----------
    xy_m : (L, 2) float64
        Fused landmark positions, m.
    cov_m2 : (L, 2, 2) float64
        Their covariances (information-weighted fusion), m².
    angle_rad : (L,) float64
        Mean corner angle, rad.
    n_seen : (L,) int64
        Scans in which each landmark was found.
    scans : tuple of tuple of int
        The scans of each landmark.
    observation_landmark : tuple of (L_k,) int64 arrays
        Per scan, the landmark of each of its corners.
    """

    xy_m: np.ndarray
    cov_m2: np.ndarray
    angle_rad: np.ndarray
    n_seen: np.ndarray
    scans: tuple[Any, ...]
    observation_landmark: tuple[Any, ...]

    def __len__(self) -> int:
        return int(self.xy_m.shape[0])


def match_corners(xy_a: ArrayLike, cov_a: ArrayLike, xy_b: ArrayLike, cov_b: ArrayLike, *, max_distance_m: float = 0.5,
                  gate_chi2: float = CHI2_2DOF_99) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optimal one-to-one matching of two sets of corners in one frame.

    Parameters
    ----------
    xy_a, xy_b : (Ka, 2), (Kb, 2) array_like
        Positions, m.
    cov_a, cov_b : (Ka, 2, 2), (Kb, 2, 2) array_like
        Covariances, m².
    max_distance_m : float
        Largest distance of a pair, m.
    gate_chi2 : float
        Largest squared Mahalanobis distance of a pair under ``Σ_a + Σ_b``.

    Returns
    -------
    ia, ib : (P,) int64
        Matched indices.
    d_m : (P,) float64
        Their distances, m.
    """
    from scipy.optimize import linear_sum_assignment

    A, B = np.asarray(xy_a, float).reshape(-1, 2), np.asarray(xy_b, float).reshape(-1, 2)
    if A.shape[0] == 0 or B.shape[0] == 0:
        z = np.zeros(0, np.int64)
        return z, z, np.zeros(0)
    d = A[:, None, :] - B[None, :, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    S = np.asarray(cov_a, float)[:, None] + np.asarray(cov_b, float)[None, :]
    det = S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
    inv = np.stack([np.stack([S[..., 1, 1], -S[..., 0, 1]], -1), np.stack([-S[..., 1, 0], S[..., 0, 0]], -1)], -2)
    inv = inv / np.where(det > 0, det, np.inf)[..., None, None]
    m2 = np.einsum("abi,abij,abj->ab", d, inv, d)
    ok = (dist <= max_distance_m) & (m2 <= gate_chi2) & (det > 0)
    cost = np.where(ok, dist, 1e6)
    ia, ib = linear_sum_assignment(cost)
    good = ok[ia, ib]
    return ia[good].astype(np.int64), ib[good].astype(np.int64), dist[ia[good], ib[good]]


#: 1-σ of a corner's position from one revolution to the next beyond its covariance (per axis, m):
#: real corners are not the intersection of two perfect lines (rounded edges, a wall seen near
#: grazing in one turn and not the next). The real MiniKing basin's two turns place its corners
#: 0.28 and 0.32 m apart at 6.5 m where their covariances give 5–7 cm (docs/msis_corners.md §6).
MAP_MODEL_SIGMA_M = 0.15


def build_corner_map(corner_sets: Iterable[CornerSet], *, max_distance_m: float = 0.5, gate_chi2: float = CHI2_2DOF_99,
                     model_sigma_m: float = MAP_MODEL_SIGMA_M) -> CornerMap:
    """Landmarks from the corners of successive scans (module doc).

    Parameters
    ----------
    corner_sets : sequence of CornerSet
        One per scan, in order; placed in the world by `CornerSet.in_world`.
    max_distance_m, gate_chi2 : float
        Association: within this distance, and this squared Mahalanobis distance.
    model_sigma_m : float
        Added (as ``σ² I``) to every observation's covariance for the association and the fusion
        (`MAP_MODEL_SIGMA_M`): a landmark's covariance does not shrink below what revisits show.

    Returns
    -------
    CornerMap
    """
    xy: list[np.ndarray] = []
    cov: list[np.ndarray] = []
    ang: list[list[float]] = []
    seen: list[list[int]] = []
    obs: list[np.ndarray] = []
    q = float(model_sigma_m) ** 2 * np.eye(2)
    for s, cs in enumerate(corner_sets):
        cxy, ccov, _ = cs.in_world()
        ccov = ccov + q
        lid = np.full(len(cs), -1, np.int64)
        if xy and len(cs):
            ia, ib, _ = match_corners(np.array(xy), np.array(cov), cxy, ccov, max_distance_m=max_distance_m,
                                      gate_chi2=gate_chi2)
            for a, b in zip(ia, ib):
                Ia, Ib = np.linalg.inv(cov[a]), np.linalg.inv(ccov[b])
                C = np.linalg.inv(Ia + Ib)
                xy[a] = C @ (Ia @ xy[a] + Ib @ cxy[b])
                cov[a] = C
                ang[a].append(float(cs.angle_rad[b]))
                seen[a].append(s)
                lid[b] = a
        for b in np.flatnonzero(lid < 0):
            xy.append(cxy[b].copy())
            cov.append(ccov[b].copy())
            ang.append([float(cs.angle_rad[b])])
            seen.append([s])
            lid[b] = len(xy) - 1
        obs.append(lid)
    L = len(xy)
    return CornerMap(xy_m=np.array(xy).reshape(L, 2), cov_m2=np.array(cov).reshape(L, 2, 2),
                     angle_rad=np.array([float(np.mean(a)) for a in ang]), n_seen=np.array([len(s) for s in seen], np.int64),
                     scans=tuple(tuple(s) for s in seen), observation_landmark=tuple(obs))


@dataclass(frozen=True, eq=False)
class CornerRun:
    """The pipeline over the scans of a recording (`run_corners`).

    Attributes
    ----------
    scans : tuple of ScanCorners
    map : CornerMap
    params : PipelineParams
    static : bool
    frame : str
        ``"world"`` with poses, ``"sonar"`` without (the frame of the map and of ``in_world``).
    mode : str
        ``"continuous"`` or ``"sector"``.
    """

    scans: tuple[Any, ...]
    map: CornerMap
    params: PipelineParams
    static: bool
    frame: str
    mode: str


def run_corners(beams: Beams, params: PipelineParams | str = "adaptive", *, poses: Poses | None = None,
                x_vehicle_sonar: ArrayLike = (0.0, 0.0, 0.0), scans: str | int = "full",
                max_match_m: float = 0.5) -> CornerRun:
    """Corners of every selected scan of a recording, and the map of those found again.

    Parameters
    ----------
    beams : Beams
        A recording.
    params : PipelineParams or str
    poses : Poses, optional
    x_vehicle_sonar : (3,) array_like
    scans : str or int
        ``"full"``: the full turns (sector scans: the sweeps); ``"all"``: every scan, partial
        ones included; an int ``K``: the K-th of the full turns (sweeps).
    max_match_m : float
        Largest distance of a corner from a landmark it is matched to, m.

    Returns
    -------
    CornerRun

    Raises
    ------
    CornerError
        No beams, no scan of the kind asked for, or ``K`` out of range.
    ulscal.msis.poses.PoseCoverageError
        Poses that do not cover the scans.
    """
    pp = pipeline_params(params)
    if len(beams) == 0:
        raise CornerError("the recording has no beams")
    rev = split_revolutions(beams)
    kind = "full" if rev.mode == "continuous" else "sweep"
    if scans == "all":
        chosen = list(zip(rev.slices(), rev.kind))
    else:
        chosen = [(s, kind) for s in rev.slices(kind)]
        if not chosen:
            raise CornerError(f"the recording ({len(beams)} beams) has no {'full turn' if kind == 'full' else 'sweep'}"
                              ": use scans='all' for its partial scans")
        if not isinstance(scans, str):
            k = int(scans)
            if not 0 <= k < len(chosen):
                raise CornerError(f"scan {k}: the recording has {len(chosen)} "
                                  f"{'full turns' if kind == 'full' else 'sweeps'} (0..{len(chosen) - 1})")
            chosen = [chosen[k]]
        elif scans != "full":
            raise CornerError(f"scans must be 'full', 'all' or an index, got {scans!r}")
    if poses is not None:
        for s, _ in chosen:
            t = beams.time_s[s]
            if not poses.covers(t):
                from ulscal.msis.poses import PoseCoverageError

                raise PoseCoverageError(f"the poses cover {poses.time_s[0]:.3f}–{poses.time_s[-1]:.3f} s but scan "
                                        f"beams {s.start}–{s.stop - 1} span {t[0]:.3f}–{t[-1]:.3f} s: give poses over "
                                        "the whole recording (same clock), or none for a static vehicle")
    numbering = rev.slices() if scans == "all" else rev.slices(kind)   # as `scans=K` counts them
    out = []
    for s, k in chosen:
        idx = numbering.index(s)
        out.append(detect_scan_corners(beams.select(s), pp, poses=poses, x_vehicle_sonar=x_vehicle_sonar,
                                       closed=(k == "full"), index=idx, beam_slice=s))
    cmap = build_corner_map([sc.corners for sc in out], max_distance_m=max_match_m)
    return CornerRun(scans=tuple(out), map=cmap, params=pp, static=poses is None,
                     frame="sonar" if poses is None else "world", mode=rev.mode)
