"""Guided acquisition of the station's board views: grab, detect live, refuse near-duplicates,
show coverage, tell the operator what is missing, say when enough has been collected.

The views come from a `FrameSource` — anything with ``grab() -> image``: the scanner's own
camera over the wire protocol (`ClientCamera`, ``ScannerClient.capture_image`` with the laser
off) or, on the virtual scanner, `ulscal.sim.station_camera.VirtualStationCamera`, whose board a
simulated operator moves (composed by ``ulscal station acquire``: calib does not import sim).
Each grab is offered to a `BoardAcquisition`:

1. **detect** the board (`ulscal.calib.detect.detect_corners`); no board, no view;
2. **refuse a near-duplicate**: the library's duplicate rule (`duplicate_views`) with the looser
   tolerance ``near_duplicate_px`` (RMS distance of the same corners to those of a kept view,
   default 15 px): a board that was not moved enough adds almost no geometry;
3. **keep** it and, from 3 views on, calibrate the kept set (`calibrate_intrinsics`, the last
   ``max(2, n // 5)`` views held out as at the station), judge it (`intrinsics_verdict`) and
   propagate its covariance to the image (`projection_uncertainty` at ``working_distance_m``).

**Coverage** is shown the way ROS's ``camera_calibration`` shows it, plus a map:

* per view the parameters ``x``, ``y`` (the corners' mean position with the image shrunk by
  half the board's apparent size, in [0, 1]), ``size`` (``sqrt(area / (W H))`` of the outer
  corners' quadrilateral) and ``skew`` (``min(1, 2 |π/2 − angle at the second outer corner|)``);
* the bars: for each parameter the range covered by the kept views over ROS's required range
  (0.7, 0.7, 0.4, 0.5; size and skew counted from 0), clipped to 1;
* the coverage map: corners per cell of the intrinsics' coverage grid (10 × 8 on 752 × 582),
  the cells with none are what the verdict's coverage criterion counts.

**Stop rule** (`AcquisitionConfig`): enough when the intrinsics verdict of the kept set is
PASS *and* the largest projection σ over the image at ``working_distance_m`` is at most
``stop_sigma_ratio`` (12) times the corner noise (the calibration's residual σ; optionally also
at most ``stop_projection_sigma_px``). A ratio, because the projection σ scales with the corner
noise: 12 × 0.017 px ≈ 0.20 px on the virtual scanner, 12 × 0.15 px ≈ 1.8 px on the real 9 × 6
set of ``../shared`` (whose 25 views give 1.55 px). The verdict's PASS needs at least 10 views
(its views criterion), so no acquisition stops before 10. The ROS bars are shown, not used to
stop: they measure the variety of the poses, not how well the result is determined. The
acquisition also ends, not done, at ``max_views`` kept views or ``max_grabs`` grabs.

**Guidance** (`BoardAcquisition.guidance`): once three views calibrate, a next-best-view search
over candidate poses (board centres on a 6 × 5 grid of the image, three distances — the board
spanning 30, 50 or 80 % of the image height —, leaning 30° or 45° in 8 directions, each pulled
towards the principal point until it fits the image, `board_pose_at`, through the current
estimate of the camera): for each, the information its corners would add to the intrinsics
(``JᵀJ / s²`` of ``cv2.projectPoints``' Jacobian, its own pose eliminated by a Schur complement)
is added to the current one (``Σ_θ⁻¹``), and the largest projection σ over the 16 × 12 grid is
predicted; the candidate with the smallest is asked for (`Guidance`: where the board's centre
goes, how far, which way it leans, the predicted σ). Candidates whose corners would be
near-duplicates of a kept view are skipped. Before three views: the grid point farthest from
every corner collected, leaning along a golden-angle sequence. A human operator reads it as a
sentence (`Guidance.describe`), the simulated one places the board around it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ulscal.calib.errors import CalibrationError

if TYPE_CHECKING:
    from _typeshed import StrPath

    from ulscal.calib.detect import Detection
    from ulscal.calib.intrinsics import IntrinsicsResult
    from ulscal.calib.uncertainty import ProjectionUncertainty
    from ulscal.calib.verdict import IntrinsicsThresholds, IntrinsicsVerdict

__all__ = ["FrameSource", "ClientCamera", "AcquisitionConfig", "ViewParams", "Guidance", "Offer",
           "AcquisitionStatus", "BoardAcquisition", "AcquisitionResult", "acquire_boards", "view_params", "board_pose_at",
           "record_acquisition", "BAR_NAMES", "ROS_PARAM_RANGES", "COVERAGE_PNG", "ACQUISITION_JSON"]

#: The ROS bars, in order.
BAR_NAMES = ("x", "y", "size", "skew")
#: ROS ``camera_calibration``'s required range of each parameter (``param_ranges``).
ROS_PARAM_RANGES = (0.7, 0.7, 0.4, 0.5)
#: The coverage figure and the acquisition summary the acquisition writes into the station folder.
COVERAGE_PNG = "acquisition_coverage.png"
ACQUISITION_JSON = "acquisition.json"


class FrameSource(Protocol):
    """Where the board views come from: one camera image per call (H, W), uint8 or uint16."""

    def grab(self) -> np.ndarray: ...


class ClientCamera:
    """The scanner's own camera as a `FrameSource`: ``ScannerClient.capture_image`` (the wire
    protocol's frame grab), laser off so that the stripe does not cross the board.

    Parameters
    ----------
    client : ScannerClient
        Connected (identified).
    exposure_us : int
        Exposure of each grab, µs; 0 the device's.
    """

    def __init__(self, client: Any, *, exposure_us: int = 0) -> None:
        self.client, self.exposure_us = client, int(exposure_us)

    def grab(self) -> np.ndarray:
        img, _ = self.client.capture_image(laser_on=False, exposure_us=self.exposure_us)
        return img


@dataclass(frozen=True)
class AcquisitionConfig:
    """Rules of the acquisition (module docstring).

    Attributes
    ----------
    near_duplicate_px : float
        A view whose corners lie within this RMS distance of a kept view's is refused, px.
    stop_sigma_ratio : float
        Stop rule: largest projection σ over the image at ``working_distance_m`` at most this
        many times the corner noise (the calibration's residual σ, px), with the verdict PASS.
        A ratio, so that the rule means the same on a camera with noisier corners.
    stop_projection_sigma_px : float or None
        Stop rule, optional: that σ also at most this many px.
    working_distance_m : float
        Where the projection σ is evaluated, m (also the verdict's working distance).
    max_views : int
        Kept views at most (the acquisition ends there, done or not).
    max_grabs : int
        Grabs at most.
    thresholds : IntrinsicsThresholds or None
        The verdict's limits (default: `IntrinsicsThresholds` at ``working_distance_m``).
    """

    near_duplicate_px: float = 15.0
    stop_sigma_ratio: float = 12.0
    stop_projection_sigma_px: float | None = None
    working_distance_m: float = 1.0
    max_views: int = 40
    max_grabs: int = 200
    thresholds: IntrinsicsThresholds | None = None

    def __post_init__(self) -> None:
        for name in ("near_duplicate_px", "stop_sigma_ratio", "stop_projection_sigma_px", "working_distance_m"):
            v = getattr(self, name)
            if v is None and name == "stop_projection_sigma_px":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number; got {v!r}")
        for name in ("max_views", "max_grabs"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 3:
                raise ValueError(f"{name} must be an integer ≥ 3; got {v!r}")

    def verdict_thresholds(self) -> IntrinsicsThresholds:
        from dataclasses import replace

        from ulscal.calib.verdict import IntrinsicsThresholds

        return replace(self.thresholds or IntrinsicsThresholds(), working_distance_m=float(self.working_distance_m))

    def to_dict(self) -> dict[str, Any]:
        return {"near_duplicate_px": self.near_duplicate_px, "stop_sigma_ratio": self.stop_sigma_ratio,
                "stop_projection_sigma_px": self.stop_projection_sigma_px,
                "working_distance_m": self.working_distance_m, "max_views": self.max_views,
                "max_grabs": self.max_grabs, "thresholds": self.verdict_thresholds().to_dict(),
                "stop_rule": "intrinsics verdict PASS and max projection sigma over the image at the working "
                             "distance <= stop_sigma_ratio x the residual sigma of the corners (and <= "
                             "stop_projection_sigma_px if set)"}


@dataclass(frozen=True)
class ViewParams:
    """ROS's parameters of one view, each in [0, 1] (module docstring)."""

    x: float
    y: float
    size: float
    skew: float

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.size, self.skew)


def _outer_corners(det: Detection, target: Any) -> np.ndarray | None:
    """The four outer corners of the detected grid (first row's first and last, last row's last
    and first), px, (4, 2); None if one of them was not detected (a partial ChArUco view)."""
    cols, rows = getattr(target, "pattern_size", (None, None))
    if cols is None:
        return None
    want = [0, cols - 1, cols * rows - 1, cols * (rows - 1)]
    ids = list(np.asarray(det.ids))
    if not all(w in ids for w in want):
        return None
    return np.array([det.corners_px[ids.index(w)] for w in want], dtype=np.float64)


def view_params(det: Detection, target: Any) -> ViewParams:
    """ROS ``camera_calibration``'s (x, y, size, skew) of one detection.

    Parameters
    ----------
    det : Detection
    target : ChessboardTarget or CharucoTarget

    Returns
    -------
    ViewParams
        ``x = clip((mean u − b/2) / (W − b))``, ``y`` likewise with v and H, ``b = sqrt(area)``;
        ``size = sqrt(area / (W H))``; ``skew = min(1, 2 |π/2 − ∠(c0, c1, c2)|)`` with the outer
        corners ``c0..c3``. Without all four outer corners the convex hull of the corners gives
        the area and the skew is 0.
    """
    import cv2

    W, H = det.image_size
    q = np.asarray(det.corners_px, dtype=np.float64)
    oc = _outer_corners(det, target)
    if oc is not None:
        a, b, c = oc[1] - oc[0], oc[2] - oc[1], oc[3] - oc[2]
        p, r = b + c, a + b
        area = abs(p[0] * r[1] - p[1] * r[0]) / 2.0
        ab, cb = oc[0] - oc[1], oc[2] - oc[1]
        ang = math.acos(float(np.clip(ab @ cb / (np.linalg.norm(ab) * np.linalg.norm(cb)), -1.0, 1.0)))
        skew = min(1.0, 2.0 * abs(math.pi / 2.0 - ang))
    else:
        area = float(cv2.contourArea(cv2.convexHull(q.astype(np.float32))))
        skew = 0.0
    border = math.sqrt(area)
    px = min(1.0, max(0.0, (float(np.mean(q[:, 0])) - border / 2) / max(W - border, 1e-9)))
    py = min(1.0, max(0.0, (float(np.mean(q[:, 1])) - border / 2) / max(H - border, 1e-9)))
    return ViewParams(px, py, math.sqrt(area / (W * H)), skew)


@dataclass(frozen=True)
class Guidance:
    """What the operator should do next (module docstring).

    Attributes
    ----------
    target_px : (float, float)
        Where the board's centre should go, px ``(u, v)``.
    distance_m : float or None
        Wanted distance of the board's centre from the camera, m (None: any).
    lean_dir : (float, float)
        Unit (x, y) direction, camera frame, towards which the board normal should lean.
    tilt_deg : float
        Wanted tilt of the board against the image plane, degrees.
    why : str
        How the target was chosen.
    predicted_sigma_px : float or None
        The largest projection σ the kept views plus this one are predicted to give, px.
    """

    target_px: tuple[float, float]
    distance_m: float | None
    lean_dir: tuple[float, float]
    tilt_deg: float
    why: str
    predicted_sigma_px: float | None = None

    def describe(self, image_size: tuple[int, int]) -> str:
        """The instruction as a sentence ("board to the top left, at 0.62 m, leaning left by 35°")."""
        W, H = image_size
        u, v = self.target_px
        col = "left" if u < W / 3 else "right" if u > 2 * W / 3 else "centre"
        row = "top" if v < H / 3 else "bottom" if v > 2 * H / 3 else "middle"
        where = "the centre" if (col, row) == ("centre", "middle") else f"the {row} {col}".replace(" centre", "")
        tx, ty = self.lean_dir
        lean = (("right" if tx > 0 else "left") if abs(tx) >= abs(ty) else ("down" if ty > 0 else "up"))
        at = "" if self.distance_m is None else f" at about {self.distance_m:.2f} m"
        pred = "" if self.predicted_sigma_px is None else f"; predicted σmax {self.predicted_sigma_px:.3f} px"
        return (f"board to {where} (u {u:.0f}, v {v:.0f} px){at}, its face turned {lean} by about "
                f"{self.tilt_deg:.0f}° ({self.why}{pred})")

    def to_dict(self) -> dict[str, Any]:
        return {"target_px": list(self.target_px), "distance_m": self.distance_m, "lean_dir": list(self.lean_dir),
                "tilt_deg": self.tilt_deg, "why": self.why, "predicted_sigma_px": self.predicted_sigma_px}


def board_pose_at(camera: Any, target: Any, u_px: float, v_px: float, distance_m: float, lean_dir, tilt_deg: float,
                  roll_rad: float = 0.0, *, margin_px: float = 4.0, pull: float = 0.9,
                  max_pulls: int = 25) -> np.ndarray | None:
    """A board pose with its centre on the ray of pixel ``(u_px, v_px)`` at ``distance_m``, its
    normal leaning towards ``lean_dir`` by ``tilt_deg``, rolled by ``roll_rad`` in its plane —
    pulled towards the principal point (by ``pull`` per try) until the printed board is inside
    the image by ``margin_px``.

    Parameters
    ----------
    camera : CameraModel
        ``project``, ``pixel_to_normalized``, ``cx_px``, ``cy_px``, ``width_px``, ``height_px``.
    target : ChessboardTarget or CharucoTarget
    u_px, v_px : float
        Wanted pixel of the board's centre.
    distance_m : float
        Distance of the board's centre from the camera centre, m.
    lean_dir : (float, float)
        Unit (x, y) direction in the camera frame.
    tilt_deg : float

    Returns
    -------
    ndarray, shape (4, 4) or None
        ``T_cam_board``, m; None if no pull makes it fit.
    """
    from ulscal.geometry.transforms import make_transform

    outline, centre_b = _board_outline(target)
    R = _lean_rotation(lean_dir, tilt_deg, roll_rad)
    rays, ok = _pulled_rays(camera, np.array([[u_px, v_px]], dtype=np.float64), pull, max_pulls)   # (1, K, 3)
    centres = distance_m * rays[0]
    fits = ok[0] & _fits(camera, centres[:, None, :] + (outline @ R.T - R @ centre_b)[None], margin_px)
    if not fits.any():
        return None
    return make_transform(R, centres[int(np.argmax(fits))] - R @ centre_b)


def _board_outline(target: Any) -> tuple[np.ndarray, np.ndarray]:
    """(points along the printed area's border (52, 3), its centre (3,)), board frame, m."""
    x0, y0, x1, y1 = target.extent_m()
    s = np.linspace(0.0, 1.0, 13)
    ring = np.concatenate([np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y0)]),
                           np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y1)]),
                           np.column_stack([np.full_like(s, x0), y0 + (y1 - y0) * s]),
                           np.column_stack([np.full_like(s, x1), y0 + (y1 - y0) * s])])
    return np.column_stack([ring, np.zeros(len(ring))]), np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])


def _lean_rotation(lean_dir, tilt_deg: float, roll_rad: float = 0.0) -> np.ndarray:
    """``R_cam_board`` whose normal (board z) leans towards ``lean_dir`` by ``tilt_deg``: a
    rotation about ``(−ly, lx, 0)``, after a roll about the normal."""
    from ulscal.geometry.transforms import R_from_rotvec

    lx, ly = (float(c) for c in lean_dir)
    return R_from_rotvec(math.radians(tilt_deg) * np.array([-ly, lx, 0.0])) @ R_from_rotvec([0.0, 0.0, roll_rad])


def _pulled_rays(camera: Any, q_px: np.ndarray, pull: float, max_pulls: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit rays (P, K, 3) of the pixels ``q_px`` (P, 2) pulled towards the principal point by
    ``pull ** k``, k = 0..K-1, and whether they back-project (P, K)."""
    c = np.array([camera.cx_px, camera.cy_px])
    a = pull ** np.arange(max_pulls)
    q = c + a[None, :, None] * (np.asarray(q_px, dtype=np.float64)[:, None, :] - c)
    x_n, ok = camera.pixel_to_normalized(q)
    rays = np.concatenate([x_n, np.ones(x_n.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True), np.asarray(ok, dtype=bool)


def _fits(camera: Any, p_cam: np.ndarray, margin_px: float) -> np.ndarray:
    """Every point of the last-but-one axis of ``p_cam`` (..., N, 3) projects inside the image
    by ``margin_px``."""
    W, H = camera.width_px, camera.height_px
    q, vis = camera.project(p_cam)
    return np.all(vis & (q[..., 0] >= margin_px - 0.5) & (q[..., 0] <= W - 0.5 - margin_px)
                  & (q[..., 1] >= margin_px - 0.5) & (q[..., 1] <= H - 0.5 - margin_px), axis=-1)
    return None


@dataclass(frozen=True)
class Offer:
    """What became of one grab.

    Attributes
    ----------
    grab : int
        Grab number, from 0.
    kept : bool
    name : str or None
        The kept view's file name in ``boards/`` (``board_NN.png``).
    reason : str
        ``"kept"``, ``"no board: …"`` or ``"near-duplicate: …"``.
    params : ViewParams or None
        ROS parameters (None without a board).
    """

    grab: int
    kept: bool
    name: str | None
    reason: str
    params: ViewParams | None = None


@dataclass(frozen=True)
class AcquisitionStatus:
    """Where the acquisition stands after a grab.

    Attributes
    ----------
    n_views, n_grabs : int
        Kept views, grabs so far.
    bars : dict str → float
        ROS progress of x, y, size, skew, each in [0, 1].
    coverage : float
        Fraction of the coverage grid's cells holding a corner (0 before any view).
    coverage_grid : ndarray of int, shape (rows, cols)
        Corners per cell.
    verdict : str or None
        The intrinsics verdict of the kept set (None before 3 views or if it does not calibrate).
    reasons : list of str
        The verdict's reasons (or why there is no calibration yet).
    max_projection_sigma_px : float or None
        Largest projection σ over the image at the working distance, px.
    residual_sigma_px : float or None
        The corner noise of the calibration (its residual σ), px.
    done : bool
        The stop rule holds.
    """

    n_views: int
    n_grabs: int
    bars: dict[str, float]
    coverage: float
    coverage_grid: np.ndarray
    verdict: str | None
    reasons: list[str]
    max_projection_sigma_px: float | None
    residual_sigma_px: float | None
    done: bool

    def progress_line(self, width: int = 10) -> str:
        """One line of text: the four bars, coverage, verdict, σ max and whether it is done."""
        def bar(p: float) -> str:
            k = int(round(p * width))
            return "#" * k + "." * (width - k)
        bars = "  ".join(f"{n} [{bar(p)}] {p:.2f}" for n, p in self.bars.items())
        sig = "—" if self.max_projection_sigma_px is None else f"{self.max_projection_sigma_px:.3f} px"
        if self.max_projection_sigma_px is not None and self.residual_sigma_px:
            sig += f" ({self.max_projection_sigma_px / self.residual_sigma_px:.1f} × noise)"
        return (f"{self.n_views:>2} views / {self.n_grabs:>3} grabs  {bars}  coverage {100 * self.coverage:.0f} %  "
                f"verdict {self.verdict or '—'}  σmax {sig}{'  ENOUGH' if self.done else ''}")

    def to_dict(self) -> dict[str, Any]:
        return {"n_views": self.n_views, "n_grabs": self.n_grabs, "bars": dict(self.bars), "coverage": self.coverage,
                "coverage_grid": self.coverage_grid.tolist(), "verdict": self.verdict, "reasons": list(self.reasons),
                "max_projection_sigma_px": self.max_projection_sigma_px, "residual_sigma_px": self.residual_sigma_px,
                "done": self.done}


class BoardAcquisition:
    """The board views kept so far and what they amount to (module docstring).

    Parameters
    ----------
    target : ChessboardTarget or CharucoTarget
        The board.
    config : AcquisitionConfig, optional
    """

    def __init__(self, target: Any, config: AcquisitionConfig | None = None) -> None:
        self.target = target
        self.config = config or AcquisitionConfig()
        self.detections: list[Detection] = []
        self.images: list[np.ndarray] = []
        self.params: list[ViewParams] = []
        self.offers: list[Offer] = []
        self.result: IntrinsicsResult | None = None
        self.verdict: IntrinsicsVerdict | None = None
        self.projection: ProjectionUncertainty | None = None
        self._calibration_note = "fewer than 3 views: no calibration yet"
        self.image_size: tuple[int, int] | None = None

    # ------------------------------------------------------------------ one grab
    def offer(self, image: np.ndarray) -> Offer:
        """Detect, refuse or keep one grabbed image (and recalibrate the kept set if kept)."""
        from ulscal.calib.detect import DetectionError, detect_corners, duplicate_views

        k = len(self.offers)
        name = f"board_{len(self.detections):02d}.png"
        try:
            det = detect_corners(image, self.target, name=name)
        except DetectionError as e:
            return self._note(Offer(k, False, None, f"no board: {e.reason}: {e.detail}"))
        if self.image_size is not None and det.image_size != self.image_size:
            return self._note(Offer(k, False, None, f"refused: image {det.image_size} px, the kept views are "
                                                    f"{self.image_size} px"))
        par = view_params(det, self.target)
        tol = float(self.config.near_duplicate_px)
        dup = duplicate_views([*self.detections, det], tol_px=tol)
        if name in dup:
            first = dup[name]
            j = [d.file for d in self.detections].index(first)
            rms = float(np.sqrt(np.mean(np.sum((self.detections[j].corners_px - det.corners_px) ** 2, axis=1))))
            return self._note(Offer(k, False, None, f"near-duplicate: its corners are within {rms:.1f} px RMS of "
                                                    f"{first}'s (limit {tol:g} px): move the board further", par))
        self.detections.append(det)
        self.images.append(np.asarray(image))
        self.params.append(par)
        self.image_size = det.image_size
        self._calibrate()
        return self._note(Offer(k, True, name, "kept", par))

    def _note(self, o: Offer) -> Offer:
        self.offers.append(o)
        return o

    def _calibrate(self) -> None:
        from ulscal.calib.intrinsics import MIN_VIEWS, calibrate_intrinsics
        from ulscal.calib.uncertainty import projection_uncertainty
        from ulscal.calib.verdict import intrinsics_verdict

        ds = self.detections
        self.result = self.verdict = self.projection = None
        if len(ds) < MIN_VIEWS:
            self._calibration_note = f"{len(ds)} views: a calibration needs {MIN_VIEWS}"
            return
        try:
            res = calibrate_intrinsics([d.object_points for d in ds], [d.corners_px for d in ds], ds[0].image_size,
                                       names=[d.file for d in ds], holdout=max(2, len(ds) // 5) if len(ds) >= 5 else None)
        except CalibrationError as e:
            self._calibration_note = f"the kept views do not calibrate yet: {e}"
            return
        th = self.config.verdict_thresholds()
        proj = projection_uncertainty(res, th.working_distance_m)
        self.result, self.projection = res, proj
        self.verdict = intrinsics_verdict(res, th, projection=proj)

    # ------------------------------------------------------------------ where it stands
    def bars(self) -> dict[str, float]:
        """ROS's progress per parameter (size and skew counted from 0), each in [0, 1]."""
        if not self.params:
            return {n: 0.0 for n in BAR_NAMES}
        P = np.array([p.as_tuple() for p in self.params])
        lo, hi = P.min(axis=0), P.max(axis=0)
        lo[2:] = 0.0
        return {n: float(min((h - lw) / r, 1.0)) for n, lw, h, r in zip(BAR_NAMES, lo, hi, ROS_PARAM_RANGES)}

    def coverage(self) -> tuple[float, np.ndarray]:
        """(fraction, corners per cell) of the intrinsics' coverage grid over the kept corners."""
        from ulscal.calib.intrinsics import corner_coverage

        size = self.image_size or (10, 8)
        return corner_coverage([d.corners_px for d in self.detections], size)

    def status(self) -> AcquisitionStatus:
        frac, grid = self.coverage()
        v, p = self.verdict, self.projection
        mx = None if p is None else p.max_sigma_px
        cfg = self.config
        s = None if self.result is None else float(self.result.residual_sigma_px)
        done = (v is not None and v.verdict == "PASS" and mx is not None and s is not None
                and mx <= cfg.stop_sigma_ratio * s
                and (cfg.stop_projection_sigma_px is None or mx <= cfg.stop_projection_sigma_px))
        reasons = list(v.reasons) if v is not None else [self._calibration_note]
        return AcquisitionStatus(len(self.detections), len(self.offers), self.bars(), frac, grid,
                                 None if v is None else v.verdict, reasons, mx, s, bool(done))

    def guidance(self) -> Guidance:
        """Where the board should go next (module docstring); deterministic for the kept views."""
        if self.result is not None:
            g = _next_best_view(self.result, self.target, self.detections, self.config)
            if g is not None:
                return g
        W, H = self.image_size or (752, 582)
        gc, gr = 16, 12
        u = (np.arange(gc) + 0.5) * W / gc - 0.5
        v = (np.arange(gr) + 0.5) * H / gr - 0.5
        G = np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1)            # (rows, cols, 2)
        if self.detections:
            Q = np.vstack([d.corners_px for d in self.detections])
            s = ((G[..., None, :] - Q[None, None, :, :]) ** 2).sum(-1).min(-1)
            why = "farthest from every corner collected"
        else:
            s = -((G[..., 0] - W / 2) ** 2 + (G[..., 1] - H / 2) ** 2)      # the first view: the centre
            why = "first view"
        r, c = np.unravel_index(int(np.argmax(s)), s.shape)
        k = len(self.detections)
        phi = k * math.pi * (3.0 - math.sqrt(5.0))                          # golden-angle leans
        return Guidance((float(G[r, c, 0]), float(G[r, c, 1])), None, (math.cos(phi), math.sin(phi)), 35.0, why)

    # ------------------------------------------------------------------ output
    def write_boards(self, out_dir: StrPath) -> list[Path]:
        """Write the kept views as ``boards/board_NN.png`` in the station folder ``out_dir``."""
        from ulscal.calib.acquire_station import write_station_png

        boards = Path(out_dir) / "boards"
        boards.mkdir(parents=True, exist_ok=True)
        return [write_station_png(boards / det.file, img) for det, img in zip(self.detections, self.images)]

    def coverage_png(self, path: StrPath) -> Path:
        """The coverage figure: the map (corners per cell, the kept corners dotted, the projection
        σ as contours when there is a calibration) and the four ROS bars."""
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        from ulscal.io.files import atomic_write_bytes

        st = self.status()
        W, H = self.image_size or (752, 582)
        fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 1.3]})
        try:
            g = st.coverage_grid
            ax.imshow(g, extent=(-0.5, W - 0.5, H - 0.5, -0.5), cmap="Greens", vmin=0, vmax=max(1, int(g.max())),
                      interpolation="nearest", alpha=0.8)
            for k, d in enumerate(self.detections):
                ax.plot(d.corners_px[:, 0], d.corners_px[:, 1], ".", ms=2, color=f"C{k % 10}")
            p = self.projection
            if p is not None and p.max_sigma_px is not None:
                cs = ax.contour(p.q_px[..., 0], p.q_px[..., 1], np.where(p.valid, p.sigma_px, np.nan), colors="k",
                                linewidths=0.7)
                ax.clabel(cs, fmt="%.2g px", fontsize=7)
            for (r, c) in zip(*np.nonzero(g == 0)):
                cw, ch = W / g.shape[1], H / g.shape[0]
                ax.add_patch(plt.Rectangle((c * cw - 0.5, r * ch - 0.5), cw, ch, fill=False, ec="r", lw=0.6, ls=":"))
            ax.set_xlim(-0.5, W - 0.5)
            ax.set_ylim(H - 0.5, -0.5)
            ax.set_aspect("equal")
            ax.set_title(f"coverage {100 * st.coverage:.0f} % of cells (red: empty); {st.n_views} views; "
                         f"σ at {self.config.working_distance_m:g} m", fontsize=9)
            names = list(st.bars)
            vals = [st.bars[n] for n in names]
            bx.barh(names, vals, color=["tab:green" if x >= 1.0 else "tab:orange" for x in vals])
            bx.set_xlim(0, 1)
            bx.invert_yaxis()
            sig = "—" if st.max_projection_sigma_px is None else f"{st.max_projection_sigma_px:.3f} px"
            bx.set_title(f"verdict {st.verdict or '—'}; σmax {sig}\n{'enough' if st.done else 'not enough yet'}",
                         fontsize=9)
            fig.tight_layout()
            import io

            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=90)
        finally:
            plt.close(fig)
        atomic_write_bytes(path, buf.getvalue())
        return Path(path)

    def summary(self) -> dict[str, Any]:
        """JSON-able: the rules, the status, every grab's outcome and the kept views' parameters."""
        return {"config": self.config.to_dict(), "status": self.status().to_dict(),
                "views": [{"file": d.file, **p.__dict__} for d, p in zip(self.detections, self.params)],
                "grabs": [{"grab": o.grab, "kept": o.kept, "file": o.name, "reason": o.reason} for o in self.offers],
                "projection_uncertainty": None if self.projection is None else self.projection.summary()}


@dataclass
class AcquisitionResult:
    """Outcome of `acquire_boards`.

    Attributes
    ----------
    acquisition : BoardAcquisition
    status : AcquisitionStatus
        The last one.
    stopped : str
        Why it ended: ``"enough"``, ``"max_views"`` or ``"max_grabs"``.
    guidance : list of Guidance
        What the operator was told before each grab.
    """

    acquisition: BoardAcquisition
    status: AcquisitionStatus
    stopped: str
    guidance: list[Guidance] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.stopped == "enough"


def acquire_boards(source: FrameSource, target: Any, *, config: AcquisitionConfig | None = None,
                   guide: Callable[[Guidance], None] | None = None,
                   on_offer: Callable[[Offer, AcquisitionStatus], None] | None = None) -> AcquisitionResult:
    """Grab board views from ``source`` until the stop rule holds (module docstring).

    Parameters
    ----------
    source : FrameSource
        ``grab() -> image``.
    target : ChessboardTarget or CharucoTarget
    config : AcquisitionConfig, optional
    guide : callable, optional
        Called with the `Guidance` before every grab (shown to a human operator, or heard by the
        simulated one); None: no guidance.
    on_offer : callable, optional
        Called after every grab with its `Offer` and the new `AcquisitionStatus` (progress).

    Returns
    -------
    AcquisitionResult
    """
    acq = BoardAcquisition(target, config)
    cfg = acq.config
    told: list[Guidance] = []
    st = acq.status()
    stopped = "max_grabs"
    while len(acq.offers) < cfg.max_grabs:
        if guide is not None:
            g = acq.guidance()
            told.append(g)
            guide(g)
        o = acq.offer(source.grab())
        st = acq.status()
        if on_offer is not None:
            on_offer(o, st)
        if st.done:
            stopped = "enough"
            break
        if st.n_views >= cfg.max_views:
            stopped = "max_views"
            break
    return AcquisitionResult(acq, st, stopped, told)


def record_acquisition(out_dir: StrPath, result: AcquisitionResult, *, board_target: str,
                       serial_number: str | None = None, device: str | None = None, guided: bool = True) -> Path:
    """Write the acquisition's part of the station folder ``out_dir``: ``boards/``, the coverage
    figure (`COVERAGE_PNG`), `ACQUISITION_JSON`, and its summary under ``"acquisition"`` in
    ``station.json`` (created with the station schema if missing; its other keys — the rig stops
    and the head scan — kept).

    Returns
    -------
    Path
        ``out_dir/station.json``.
    """
    from ulscal.calib.acquire_station import update_station_json
    from ulscal.io.files import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    acq = result.acquisition
    acq.write_boards(out)
    acq.coverage_png(out / COVERAGE_PNG)
    summary = {**acq.summary(), "stopped": result.stopped, "guided": bool(guided)}
    atomic_write_text(out / ACQUISITION_JSON, json.dumps(summary, indent=1, allow_nan=False))
    st = result.status
    return update_station_json(out, {"acquisition": {
        "views": st.n_views, "grabs": st.n_grabs, "stopped": result.stopped, "verdict": st.verdict,
        "max_projection_sigma_px": st.max_projection_sigma_px, "guided": bool(guided), "summary": ACQUISITION_JSON,
        "coverage_png": COVERAGE_PNG}}, board_target=board_target, serial_number=serial_number or None,
        device=device or None)


# ----------------------------------------------------------------------------- next best view
#: Candidate poses of the next-best-view search: board centres on a 6 × 5 grid of the image, at
#: the distances where the board spans these fractions of the image height, leaning 30° or 45°
#: in 8 directions.
_NBV_GRID = (6, 5)
_NBV_SPANS = (0.3, 0.5, 0.8)
_NBV_LEANS = 8
_NBV_TILTS_DEG = (30.0, 45.0)


def _view_information(camera: Any, free: list[str], T_cam_board: np.ndarray, X_board: np.ndarray, s2: float):
    """The information (F, F) that one view of the corners ``X_board`` at ``T_cam_board`` adds
    to the free intrinsics, its pose eliminated (Schur complement), and its pixels (N, 2)."""
    import cv2

    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_cam_board[:3, :3]))
    q, jac = cv2.projectPoints(X_board.reshape(-1, 1, 3), rvec, np.ascontiguousarray(T_cam_board[:3, 3]),
                               np.asarray(camera.K, dtype=np.float64), np.asarray(camera.dist, dtype=np.float64))
    col = {"fx_px": 6, "fy_px": 7, "cx_px": 8, "cy_px": 9, "k1": 10, "k2": 11, "p1": 12, "p2": 13, "k3": 14,
           "k4": 15, "k5": 16, "k6": 17}
    Jt = jac[:, [col[n] for n in free]]
    Jp = jac[:, :6]
    B = Jt.T @ Jp
    info = (Jt.T @ Jt - B @ np.linalg.solve(Jp.T @ Jp, B.T)) / s2
    return info, q.reshape(-1, 2)


def _candidate_poses(camera: Any, target: Any):
    """The next-best-view candidates: ``(T_cam_board, lean_dir, tilt_deg)`` for every board centre
    of `_NBV_GRID`, distance of `_NBV_SPANS`, lean of `_NBV_LEANS` and tilt of `_NBV_TILTS_DEG`
    that fits the image (pulled
    towards the principal point as `board_pose_at` does)."""
    from ulscal.geometry.transforms import make_transform

    W, H = camera.width_px, camera.height_px
    outline, centre_b = _board_outline(target)
    x0, y0, x1, y1 = target.extent_m()
    f = math.sqrt(camera.fx_px * camera.fy_px)
    nu, nv = _NBV_GRID
    q = np.array([((i + 0.5) * W / nu, (j + 0.5) * H / nv) for j in range(nv) for i in range(nu)])
    rays, ok = _pulled_rays(camera, q, 0.9, 25)                            # (P, K, 3)
    out = []
    for span in _NBV_SPANS:
        d = f * max(x1 - x0, y1 - y0) / (span * H)
        for k in range(_NBV_LEANS):
            phi = 2 * math.pi * k / _NBV_LEANS
            lean = (math.cos(phi), math.sin(phi))
            for tilt in _NBV_TILTS_DEG:
                R = _lean_rotation(lean, tilt)
                rel = outline @ R.T - R @ centre_b
                fits = ok & _fits(camera, d * rays[:, :, None, :] + rel[None, None], 4.0)   # (P, K)
                for p in np.nonzero(fits.any(axis=1))[0]:
                    out.append((make_transform(R, d * rays[p, int(np.argmax(fits[p]))] - R @ centre_b), lean, tilt))
    return out


def _next_best_view(result: Any, target: Any, detections: list[Any], config: AcquisitionConfig) -> Guidance | None:
    """The candidate pose (`_candidate_poses`) whose view, added to the kept ones, gives the
    smallest predicted largest projection σ over the image (the intrinsics' information plus the
    candidate's, its pose eliminated; corner noise the calibration's residual σ). Candidates
    whose corners would lie within ``near_duplicate_px`` of a kept view's are skipped. None if
    no candidate fits the image."""
    from ulscal.calib.uncertainty import DEFAULT_GRID, projection_jacobian

    cam = result.camera
    names = list(result.param_names)
    free = [n for n in result.free if n in names]
    idx = [names.index(n) for n in free]
    C = np.asarray(result.covariance, dtype=np.float64)[np.ix_(idx, idx)]
    try:
        info0 = np.linalg.inv(C)
    except np.linalg.LinAlgError:
        return None
    s2 = max(float(result.residual_sigma_px) ** 2, 1e-6)
    W, H = (int(x) for x in result.image_size)
    gc, gr = DEFAULT_GRID
    gu = (np.arange(gc) + 0.5) * W / gc - 0.5
    gv = (np.arange(gr) + 0.5) * H / gr - 0.5
    G = np.stack(np.meshgrid(gu, gv, indexing="xy"), axis=-1).reshape(-1, 2)
    x_n, ok = cam.pixel_to_normalized(G)
    Jg = projection_jacobian(result.params, names, x_n[ok], free)          # (M, 2, F)
    X = np.asarray(target.corners_board(), dtype=np.float64)
    n = X.shape[0]
    kept = np.array([d.corners_px for d in detections if d.corners_px.shape[0] == n]).reshape(-1, n, 2)
    best: tuple[float, Guidance] | None = None
    for T, lean, tilt in _candidate_poses(cam, target):
        info, q = _view_information(cam, free, T, X, s2)
        if kept.size and np.sqrt(np.mean(np.sum((kept - q) ** 2, axis=-1), axis=-1)).min() <= config.near_duplicate_px:
            continue
        try:
            Cn = np.linalg.inv(info0 + info)
        except np.linalg.LinAlgError:
            continue
        cov = Jg @ Cn @ np.swapaxes(Jg, -1, -2)
        tr, det = cov[:, 0, 0] + cov[:, 1, 1], cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
        smax = float(np.sqrt(max(float(np.max(tr / 2 + np.sqrt(np.maximum(tr * tr / 4 - det, 0.0)))), 0.0)))
        if best is None or smax < best[0]:
            c = q.mean(axis=0)
            best = (smax, Guidance((float(c[0]), float(c[1])), float(np.linalg.norm(T[:3, 3])), lean, tilt,
                                   "the view that most lowers the largest projection sigma", smax))
    return None if best is None else best[1]
