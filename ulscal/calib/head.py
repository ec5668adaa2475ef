r"""Head geometry of an assembled scanner from a calibration scan.

The scanner's body is clamped in a *head fixture* that holds a chessboard at a known pose
``T_body_board`` in front of the head, in air. The head steps to N positions (step indices
``s_i``, approached in direction ``d_i = ±1``; both directions, so that the backlash is
observable) and the camera takes one image per position, through its port (air – glass – air:
no magnification, but still a lateral shift of every ray). With the intrinsics and
``T_head_cam`` known (factory rig, earlier step), `calibrate_head` estimates the head model of
`ulscal.scanner.kinematics`:

.. math:: T_{body,head}(s, d) = \mathrm{Rot}(a, c, s·Δ·k − d·β/2) · T_{body,head}^{step0}

- ``a`` — unit rotation axis (body frame), ``c`` — the point of the axis closest to the body
  origin (so ``a·c = 0``);
- ``T_body_head_step0`` — the head pose at step 0, the mean of the poses reached from both
  directions;
- ``β`` — the backlash (deg), ``Δ`` the step angle from the stepper constants
  (``device.head.step_deg``), ``k`` an optional scale factor on Δ (``estimate_step_scale``);
- ``θ0`` — the zero offset, *defined* relative to the device's design head orientation
  ``device.head.T_body_head0`` as the rotation angle about the calibrated axis that best takes
  the design orientation to the step-0 orientation:
  ``θ0 = argmin_φ ‖R_a(φ) R_design − R_step0‖_F`` (closed form, `zero_offset_deg_from`).
  The images only see the head pose at each step, so θ0 and a rotation of ``T_body_head0``
  about the axis are one and the same degree of freedom: any θ0 fits the data equally well
  with ``T_body_head0 = Rot(a, c, −θ0) · T_body_head_step0``. Estimating ``T_body_head_step0``
  and deriving θ0 against the fixed design orientation removes that degeneracy. What is left
  of the as-built orientation after that rotation (a tilt about axes ⟂ a, the as-built error
  of the back plate or of ``T_head_cam``) is reported as ``design_misalignment_deg``. Note that
  an error of ``T_head_cam`` is absorbed entirely by ``T_body_head_step0`` (and so θ0), while
  the axis, the axis point, β and k are invariant to it: the estimated head poses are the
  true ones times a constant on the right.

The body frame is the one in which the fixture gives ``T_body_board``: an error of the fixture
pose is an error of the body frame, which nothing in the images can reveal.

Method (DESIGN §8: the simulator renders by forward projection; this estimator only
back-projects)
---------------------------------------------------------------------------------------------
1. Every detected corner pixel becomes a ray in the outside medium
   (`RefractiveCamera.pixel_to_water_ray` of the camera and its port with air outside; the
   ray starts on the port's outer face).
2. Initialisation, per view: ``cv2.solvePnP`` on undistorted normalised coordinates, ignoring
   the port (IPPE, and the iterative solver started from the nominal pose; the better one
   wins). The head poses ``T_body_head_i = T_body_board · T_cam_board_i⁻¹ · T_head_cam⁻¹``
   give the axis as the principal direction of the rotation vectors of ``R_i R_ref⁻¹`` (sign:
   the angle grows with the step index), the angles and β by a linear fit of those rotation
   angles against ``s_i Δ`` and ``d_i``, ``R_step0`` as the chordal mean of
   ``R_a(−θ_i) R_i``, and ``t_step0`` with ``c`` by linear least squares on the translations.
3. Joint refinement over all views (`scipy.optimize.least_squares`) of the object-space error:
   for each corner, the board point mapped through the model to the camera frame is compared
   with its ray; the residual is the perpendicular offset of the point from the ray, divided
   by its range (a small angle, two components in a basis ⟂ the ray) and *whitened to pixel
   units* with the local 2×2 Jacobian of that angle with respect to the pixel (also from
   back-projection, by finite differences). The residuals are thus pixel-equivalent (px
   along u and v), whatever the lens distortion and the port do to the local scale.
4. Uncertainty: the covariance of the least-squares estimate is ``A Jᵀ Σ J A`` with
   ``A = (JᵀJ)⁻¹`` (J at the solution) and Σ the covariance of the corner errors. With
   ``error_model="independent"``, ``Σ = s² I`` (s² = RSS / (m − n)). The default
   ``error_model="view"`` adds errors shared by the corners of one image — a shift, a linear
   and a quadratic field over the board, per pixel axis — and likewise shared by the two
   images at one step (approached from both sides, they see the board almost at the same
   place): a sub-pixel corner detector locks to the pixel grid, so its bias depends on where
   the board falls on the grid and is common to a view (the simulation shows a few
   thousandths of a pixel of it at a corner noise of ~0.015 px), and a stepper that does not
   repeat exactly moves the whole board. The variances of these random effects are estimated
   from the residuals by the method of moments (`_variance_components`); a model that the data
   do not support gets variance 0 and the result reduces to ``s² A``. Derived quantities (θ0,
   the axis point closest to the origin, …) are propagated with their numerical Jacobians.
   The σ are statistical: an error of the inputs (intrinsics, ``T_head_cam``, the fixture's
   ``T_body_board``) is not in them.

Parameters of the refinement: a left rotation increment of ``R_step0`` (3), ``t_step0`` (3),
the axis as a unit vector moved in the plane ⟂ the initial axis (2), the axis point moved in
that plane (2), β (1, unless fixed), and k (1, if estimated).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from scipy import sparse
from scipy.optimize import least_squares

from ulscal import data_dir
from ulscal.calib.errors import CalibrationError
from ulscal.camera.pinhole import CameraModel
from ulscal.camera.refractive import RefractiveCamera
from ulscal.errors import ShapeError, document_errors
from ulscal.geometry.transforms import R_from_rotvec, _skew, invert, make_transform, rotvec_from_R
from ulscal.jigs.targets import ChessboardTarget, target_from_dict
from ulscal.scanner.device import pose_from_dict
from ulscal.scanner.kinematics import HeadKinematics

__all__ = [
    "HeadCalibrationError", "HeadFixtureError", "HeadFixture", "HeadObservation", "HeadCalibration",
    "load_head_fixture", "list_head_fixtures", "plan_head_scan", "predict_T_cam_board", "calibrate_head",
    "zero_offset_deg_from", "FIXTURE_DIR", "SCHEMA", "RESULT_KIND",
]

FIXTURE_DIR = data_dir("jig_models")
SCHEMA = "ulscal.head_fixture/1"
RESULT_KIND = "ulscal.head_calibration/1"

ZERO_OFFSET_DEFINITION = (
    "zero_offset_deg is the rotation angle about the calibrated axis (axis_body, through "
    "axis_point_body_m) that best takes the device's design head orientation head.T_body_head0 "
    "to the calibrated step-0 orientation: argmin_phi ||R_a(phi) R_design - R_step0||_F. "
    "The head pose is T_body_head(s, d) = Rot(a, c, s*step_deg - d*backlash_deg/2) @ T_body_head_step0 "
    "(= Rot(a, c, s*step_deg + zero_offset_deg - d*backlash_deg/2) @ Rot(a, c, -zero_offset_deg) "
    "@ T_body_head_step0). The remaining rotation between Rot(a, c, zero_offset_deg) @ T_design and "
    "T_body_head_step0 is design_misalignment_deg."
)


class HeadCalibrationError(CalibrationError):
    """The head calibration scan cannot give a unique, trustworthy head geometry
    (too few positions, one approach direction only, too small a range, board not found …)."""


class HeadFixtureError(CalibrationError):
    """A head fixture file is missing, not JSON, or violates the schema."""


# ============================================================================ the fixture
@dataclass(frozen=True)
class HeadFixture:
    """The calibration fixture: a chessboard held at a known pose in front of the head.

    Attributes
    ----------
    name : str
    target : ChessboardTarget
    T_body_board : ndarray, shape (4, 4)
        Board pose in the body frame (m). It *defines* the body frame for the calibration.
    half_range_deg : float
        The planned scan covers head angles ``[-half_range_deg, +half_range_deg]``.
    positions_per_direction : int
        Head positions per sweep (one sweep up, approached with d = +1, one down, d = −1).
    margin_px : float
        Minimum distance of the printed board outline from the image edge for the plan.
    device : str or None
        The device (profile name) the fixture was designed for.
    description : str
    source : str
        The file it was loaded from.
    """

    name: str
    target: ChessboardTarget
    T_body_board: np.ndarray
    half_range_deg: float = 25.0
    positions_per_direction: int = 7
    margin_px: float = 10.0
    device: str | None = None
    description: str = ""
    source: str = ""

    def to_dict(self) -> dict:
        return {"schema": SCHEMA, "name": self.name, "device": self.device, "description": self.description,
                "target": self.target.to_dict(),
                "T_body_board": {"R": self.T_body_board[:3, :3].tolist(), "t_m": self.T_body_board[:3, 3].tolist()},
                "scan": {"half_range_deg": self.half_range_deg, "positions_per_direction": self.positions_per_direction,
                         "margin_px": self.margin_px}}


def list_head_fixtures() -> list[str]:
    """Names of the built-in head fixtures (``jig_models/head_fixture_<name>.json``)."""
    return sorted(p.stem[len("head_fixture_"):] for p in FIXTURE_DIR.glob("head_fixture_*.json"))


def head_fixture_from_dict(doc: dict, source: str = "<dict>") -> HeadFixture:
    """Build a `HeadFixture` from its JSON document (schema ``ulscal.head_fixture/1``)."""
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else type(doc).__name__
        raise HeadFixtureError(f"{source}: schema is {got!r}, expected {SCHEMA!r}")
    with document_errors(source, HeadFixtureError):  # pose_from_dict's DeviceProfileError is a ValueError
        target = target_from_dict(doc["target"])
        if not isinstance(target, ChessboardTarget):
            raise HeadFixtureError(f"{source}: the head fixture target must be a chessboard; got {target.kind!r}")
        T = pose_from_dict(doc["T_body_board"], "T_body_board")
        scan = doc.get("scan", {})
        fx = HeadFixture(str(doc.get("name", Path(source).stem)), target, T,
                         float(scan.get("half_range_deg", 25.0)), int(scan.get("positions_per_direction", 7)),
                         float(scan.get("margin_px", 10.0)), doc.get("device"), str(doc.get("description", "")),
                         source)
    if not 0.0 < fx.half_range_deg < 85.0:
        raise HeadFixtureError(f"{source}: scan.half_range_deg must be in (0, 85); got {fx.half_range_deg}")
    if fx.positions_per_direction < 2:
        raise HeadFixtureError(f"{source}: scan.positions_per_direction must be ≥ 2; got {fx.positions_per_direction}")
    return fx


def load_head_fixture(name_or_path: str | Path) -> HeadFixture:
    """Load a head fixture by built-in name (``"uls100"``, ``"wide"`` or ``"head_fixture_uls100"``)
    or from a JSON file (schema ``ulscal.head_fixture/1``)."""
    p = Path(name_or_path)
    if not p.suffix:
        stem = str(name_or_path)
        if not stem.startswith("head_fixture_"):
            stem = f"head_fixture_{stem}"
        p = FIXTURE_DIR / f"{stem}.json"
    if not p.is_file():
        raise HeadFixtureError(f"no head fixture {str(name_or_path)!r} (looked for {p}); built-in: "
                               f"{', '.join(list_head_fixtures()) or 'none'}, or give a path to a JSON file")
    try:
        doc = json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise HeadFixtureError(f"{p}: cannot read the head fixture: {e}") from None
    return head_fixture_from_dict(doc, str(p))


def _outline_board(target, n: int = 16) -> np.ndarray:
    x0, y0, x1, y1 = target.extent_m()
    s = np.linspace(0.0, 1.0, n)
    xy = np.concatenate([np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y0)]),
                         np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y1)]),
                         np.column_stack([np.full_like(s, x0), y0 + (y1 - y0) * s]),
                         np.column_stack([np.full_like(s, x1), y0 + (y1 - y0) * s])])
    return np.column_stack([xy, np.zeros(len(xy))])


def predict_T_cam_board(kinematics: HeadKinematics, T_head_cam, T_body_board, steps, directions) -> np.ndarray:
    """Board poses in the camera frame, ``inv(T_body_head(s, d) @ T_head_cam) @ T_body_board``.

    Returns
    -------
    T_cam_board : ndarray, shape (F, 4, 4)
    """
    T_bh = kinematics.T_body_head_at_step(np.asarray(steps), np.asarray(directions))
    return invert(T_bh @ np.asarray(T_head_cam, dtype=float)) @ np.asarray(T_body_board, dtype=float)


def plan_head_scan(device, fixture: HeadFixture, *, check_visibility: bool = True):
    """Head positions of the calibration scan for ``fixture`` on ``device``.

    One sweep up over ``±fixture.half_range_deg`` (``positions_per_direction`` positions,
    approached with d = +1), then the same positions back down (d = −1). With
    ``check_visibility`` the nominal device must see the whole printed board (through its
    camera port, air outside) at every position, ``fixture.margin_px`` inside the image;
    otherwise a `HeadCalibrationError` says at which step it leaves.

    Returns
    -------
    steps : ndarray of int64, shape (2P,)
    directions : ndarray of int64, shape (2P,)
    """
    head = device.head
    R = float(fixture.half_range_deg)
    n = int(fixture.positions_per_direction)
    up = np.unique(np.rint(np.linspace(-R, R, n) / head.step_deg).astype(np.int64))
    steps = np.concatenate([up, up[::-1]])
    dirs = np.concatenate([np.ones(up.size, np.int64), -np.ones(up.size, np.int64)])
    kin = HeadKinematics.from_head_spec(head)
    kin.check_in_sector(kin.angle_deg(steps, dirs))
    if check_visibility:
        rcam = device.refractive_camera(1.0)
        T = predict_T_cam_board(kin, device.T_head_cam, fixture.T_body_board, steps, dirs)
        outline = _outline_board(fixture.target)
        p = np.einsum("fij,nj->fni", T[:, :3, :3], outline) + T[:, None, :3, 3]
        q, ok = rcam.water_to_pixel(p)
        inside = ok & rcam.in_image(q, fixture.margin_px)
        bad = np.flatnonzero(~inside.all(axis=1))
        if bad.size:
            i = int(bad[0])
            raise HeadCalibrationError(
                f"fixture {fixture.name!r}: the board leaves the image (margin {fixture.margin_px} px) at step "
                f"{int(steps[i])} ({steps[i] * head.step_deg:+.2f}°) on {device.name!r}; reduce "
                f"scan.half_range_deg ({R}°) or use a smaller board / a longer distance")
    return steps, dirs


# ============================================================================ observations
@dataclass(frozen=True)
class HeadObservation:
    """One image of the calibration scan.

    Attributes
    ----------
    step : int
        Step index of the head.
    direction : int
        +1 or −1: the direction of the last motion before the image.
    corners_px : ndarray, shape (N, 2), or None
        Detected corners in the target's corner order (OpenCV pixels); None: board not found.
    visible : ndarray of bool, shape (N,), or None
        Which corners are valid (None: all of them).
    name : str
        Image name for messages.
    """

    step: int
    direction: int
    corners_px: np.ndarray | None
    visible: np.ndarray | None = None
    name: str = ""


def _as_observation(o, i: int, n_corners: int) -> HeadObservation:
    if not isinstance(o, HeadObservation):
        try:
            o = HeadObservation(*o)
        except TypeError:
            raise HeadCalibrationError(f"observation {i}: expected a HeadObservation or a tuple (step, direction, "
                                       f"corners_px, visible[, name]); got {type(o).__name__}") from None
    name = o.name or f"view {i}"
    try:
        step = int(o.step)
    except (TypeError, ValueError):
        raise HeadCalibrationError(f"{name}: step must be an integer; got {o.step!r}") from None
    if step != o.step:
        raise HeadCalibrationError(f"{name}: step must be an integer; got {o.step!r}")
    if o.direction not in (1, -1):
        raise HeadCalibrationError(f"{name}: direction must be +1 or -1; got {o.direction!r}")
    q = None
    vis = None
    if o.corners_px is not None:
        q = np.asarray(o.corners_px, dtype=np.float64)
        if q.ndim == 3 and q.shape[1] == 1:          # OpenCV (N, 1, 2)
            q = q[:, 0, :]
        if q.shape != (n_corners, 2):
            raise ShapeError(f"{name}: corners_px must have shape ({n_corners}, 2) for the fixture board; "
                             f"got {q.shape}")
        vis = np.ones(n_corners, bool) if o.visible is None else np.asarray(o.visible, dtype=bool)
        if vis.shape != (n_corners,):
            raise ShapeError(f"{name}: visible must have shape ({n_corners},); got {vis.shape}")
        vis = vis & np.all(np.isfinite(q), axis=1)
    return HeadObservation(step, int(o.direction), q, vis, name)


# ============================================================================ the result
@dataclass(frozen=True)
class HeadCalibration:
    """Calibrated head geometry; see the module docstring for the model and definitions.

    Attributes
    ----------
    axis_body : ndarray, shape (3,)
        Unit rotation axis, body frame (positive steps turn the head positively about it).
    axis_point_body_m : ndarray, shape (3,)
        The point of the axis closest to the body origin, m.
    T_body_head_step0 : ndarray, shape (4, 4)
        Head pose at step 0 (mean of both approach directions).
    step_deg : float
        Step angle used (nominal × ``step_scale``), degrees.
    step_deg_nominal : float
        Step angle from the stepper constants, degrees.
    step_scale : float
        Estimated (or fixed 1) scale factor on the nominal step angle.
    backlash_deg : float
    zero_offset_deg : float
        See ``ZERO_OFFSET_DEFINITION``.
    design_misalignment_deg : float
        Rotation left between ``Rot(a, c, θ0) · T_design`` and ``T_body_head_step0``.
    T_body_head0_design : ndarray, shape (4, 4)
        The design head orientation θ0 refers to.
    axis_body_sigma : ndarray, shape (3,)
        Standard deviations of the components of ``axis_body``.
    axis_angle_sigma_deg : float
        RMS angular uncertainty of the axis direction, sqrt(trace of its covariance), degrees.
    axis_point_body_sigma_m : ndarray, shape (3,)
    step0_rotvec_sigma_deg : ndarray, shape (3,)
        Standard deviations of a small rotation (left, body frame) of ``T_body_head_step0``.
    step0_t_sigma_m : ndarray, shape (3,)
        Standard deviations of its translation.
    backlash_sigma_deg, zero_offset_sigma_deg, step_scale_sigma : float
        (0 where the quantity was fixed.)
    covariance : ndarray, shape (D, D)
        Covariance of ``derived_names`` (units as named there).
    derived_names : tuple of str
    rms_px : float
        RMS of the pixel-equivalent residuals (over both components of every corner).
    sigma0_px : float
        Estimated independent corner noise per pixel coordinate (px): sqrt(RSS / (m − n)) with
        ``error_model="independent"``, the independent component otherwise.
    view_shift_sigma_px : float
        Estimated error common to all corners of a view, per pixel axis (px; per view and per
        step together; 0 with ``error_model="independent"``).
    view_trend_sigma_px : float
        Estimated per-view linear trend of the corner errors across the board: the standard
        deviation of its coefficient per pixel axis and board axis (px at the board's edge).
    view_quadratic_sigma_px : float
        Likewise for a per-view quadratic error field (px).
    error_model : str
    rms_m : float
        RMS perpendicular distance of the modelled corners from their rays, m.
    n_views, n_corners, dof : int
    per_view : tuple of dict
        Per used view: name, step, direction, n_corners, rms_px, max_px, rms_m.
    rejected : dict
        View name → reason, for views that were not used.
    backlash_fixed : bool
        True if β was given (scan in one direction) rather than estimated.
    step_scale_estimated : bool
    sector_deg : (float, float)
    nfev : int
    """

    axis_body: np.ndarray
    axis_point_body_m: np.ndarray
    T_body_head_step0: np.ndarray
    step_deg: float
    step_deg_nominal: float
    step_scale: float
    backlash_deg: float
    zero_offset_deg: float
    design_misalignment_deg: float
    T_body_head0_design: np.ndarray
    axis_body_sigma: np.ndarray
    axis_angle_sigma_deg: float
    axis_point_body_sigma_m: np.ndarray
    step0_rotvec_sigma_deg: np.ndarray
    step0_t_sigma_m: np.ndarray
    backlash_sigma_deg: float
    zero_offset_sigma_deg: float
    step_scale_sigma: float
    covariance: np.ndarray = field(repr=False)
    derived_names: tuple = field(repr=False)
    rms_px: float = 0.0
    sigma0_px: float = 0.0
    view_shift_sigma_px: float = 0.0
    view_trend_sigma_px: float = 0.0
    view_quadratic_sigma_px: float = 0.0
    error_model: str = "view"
    rms_m: float = 0.0
    n_views: int = 0
    n_corners: int = 0
    dof: int = 0
    per_view: tuple = field(default=(), repr=False)
    rejected: dict = field(default_factory=dict)
    backlash_fixed: bool = False
    step_scale_estimated: bool = False
    sector_deg: tuple = (-85.0, 85.0)
    nfev: int = 0

    def kinematics(self, form: str = "design") -> HeadKinematics:
        """The calibrated head as a `HeadKinematics` (both forms give identical poses).

        ``form="design"``: ``zero_offset_deg = θ0`` and ``T_body_head0 = Rot(a, c, −θ0) ·
        T_body_head_step0`` — head angles keep the device's meaning (θ0 at step 0), so the
        sector limits apply unchanged; ``T_body_head0`` is the design orientation up to
        ``design_misalignment_deg``. ``form="step0"``: ``zero_offset_deg = 0`` and
        ``T_body_head0 = T_body_head_step0``.
        """
        if form == "step0":
            return HeadKinematics(self.step_deg, 0.0, self.backlash_deg, self.axis_body.copy(),
                                  self.axis_point_body_m.copy(), self.T_body_head_step0.copy(), tuple(self.sector_deg))
        if form == "design":
            T0 = _rot_about(self.axis_body, self.axis_point_body_m, -math.radians(self.zero_offset_deg)) \
                @ self.T_body_head_step0
            return HeadKinematics(self.step_deg, self.zero_offset_deg, self.backlash_deg, self.axis_body.copy(),
                                  self.axis_point_body_m.copy(), T0, tuple(self.sector_deg))
        raise ValueError(f"form must be 'design' or 'step0'; got {form!r}")

    def to_dict(self) -> dict:
        """The head block of the calibration file (JSON-ready; units in the key names)."""
        def fl(x):
            return [float(v) for v in np.ravel(x)]
        return {
            "kind": RESULT_KIND,
            "model": "T_body_head(s, d) = Rot(axis_body, axis_point_body_m, s*step_deg - d*backlash_deg/2) "
                     "@ T_body_head_step0",
            "axis_body": fl(self.axis_body),
            "axis_body_sigma": fl(self.axis_body_sigma),
            "axis_angle_sigma_deg": float(self.axis_angle_sigma_deg),
            "axis_point_body_m": fl(self.axis_point_body_m),
            "axis_point_body_sigma_m": fl(self.axis_point_body_sigma_m),
            "T_body_head_step0": np.asarray(self.T_body_head_step0).tolist(),
            "T_body_head_step0_rotvec_sigma_deg": fl(self.step0_rotvec_sigma_deg),
            "T_body_head_step0_t_sigma_m": fl(self.step0_t_sigma_m),
            "step_deg": float(self.step_deg),
            "step_deg_nominal": float(self.step_deg_nominal),
            "step_scale": float(self.step_scale),
            "step_scale_sigma": float(self.step_scale_sigma),
            "step_scale_estimated": bool(self.step_scale_estimated),
            "backlash_deg": float(self.backlash_deg),
            "backlash_sigma_deg": float(self.backlash_sigma_deg),
            "backlash_fixed": bool(self.backlash_fixed),
            "zero_offset_deg": float(self.zero_offset_deg),
            "zero_offset_sigma_deg": float(self.zero_offset_sigma_deg),
            "zero_offset_definition": ZERO_OFFSET_DEFINITION,
            "T_body_head0_design": np.asarray(self.T_body_head0_design).tolist(),
            "design_misalignment_deg": float(self.design_misalignment_deg),
            "sector_deg": fl(self.sector_deg),
            "covariance": {"names": list(self.derived_names), "matrix": np.asarray(self.covariance).tolist()},
            "rms_px": float(self.rms_px),
            "sigma0_px": float(self.sigma0_px),
            "view_shift_sigma_px": float(self.view_shift_sigma_px),
            "view_trend_sigma_px": float(self.view_trend_sigma_px),
            "view_quadratic_sigma_px": float(self.view_quadratic_sigma_px),
            "error_model": self.error_model,
            "rms_m": float(self.rms_m),
            "n_views": int(self.n_views),
            "n_corners": int(self.n_corners),
            "dof": int(self.dof),
            "per_view": [dict(v) for v in self.per_view],
            "rejected": dict(self.rejected),
        }


# ============================================================================ math helpers
def _rot_about(a, c, theta) -> np.ndarray:
    """``Rot(a, c, θ)`` (..., 4, 4): rotation by θ (rad) about the line through c along unit a."""
    th = np.asarray(theta, dtype=float)
    R = R_from_rotvec(th[..., None] * np.asarray(a, dtype=float))
    c = np.asarray(c, dtype=float)
    return make_transform(R, c - np.einsum("...ij,j->...i", R, c))


def zero_offset_deg_from(axis_body, R_design, R_step0) -> float:
    """θ0 (deg) = argmin_φ ‖R_a(φ) R_design − R_step0‖_F, in closed form.

    With ``M = R_design R_step0ᵀ``: ``tr(R_a(φ) M) = cos φ (tr M − aᵀMa) + sin φ tr([a]ₓ M) + aᵀMa``,
    maximal at ``φ = atan2(tr([a]ₓ M), tr M − aᵀ M a)``.
    """
    a = np.asarray(axis_body, dtype=float)
    a = a / np.linalg.norm(a)
    M = np.asarray(R_design, dtype=float) @ np.asarray(R_step0, dtype=float).T
    return math.degrees(math.atan2(float(np.trace(_skew(a) @ M)), float(np.trace(M) - a @ M @ a)))


def _perp_basis(v) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit v (..., 3) to a right-handed orthonormal basis."""
    v = np.asarray(v, dtype=float)
    ref = np.where((np.abs(v[..., 0]) < 0.9)[..., None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    e1 = ref - np.sum(ref * v, axis=-1, keepdims=True) * v
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(v, e1)
    return e1, e2


def _project_SO3(M) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _pnp(obj, x_n, T_guess):
    """Board pose from undistorted normalised coordinates (port ignored): IPPE, and the
    iterative solver from ``T_guess``; the one with the smaller reprojection error."""
    K = np.eye(3)
    img = np.ascontiguousarray(x_n.reshape(-1, 1, 2))
    objp = np.ascontiguousarray(obj.reshape(-1, 1, 3))
    cands = []
    try:
        ok, rv, tv = cv2.solvePnP(objp, img, K, None, flags=cv2.SOLVEPNP_IPPE)
        if ok:
            cands.append((rv.ravel(), tv.ravel()))
    except cv2.error:
        pass
    if T_guess is not None:
        rv0 = rotvec_from_R(T_guess[:3, :3]).reshape(3, 1)
        tv0 = T_guess[:3, 3].reshape(3, 1).copy()
        try:
            ok, rv, tv = cv2.solvePnP(objp, img, K, None, rv0, tv0, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
            if ok:
                cands.append((rv.ravel(), tv.ravel()))
        except cv2.error:
            pass
    best, best_err = None, np.inf
    for rv, tv in cands:
        T = make_transform(R_from_rotvec(rv), tv)
        p = obj @ T[:3, :3].T + T[:3, 3]
        if np.any(p[:, 2] <= 0):
            continue
        err = float(np.mean(np.sum((p[:, :2] / p[:, 2:3] - x_n) ** 2, axis=1)))
        if err < best_err:
            best, best_err = T, err
    return best


def _variance_components(J, r, Ainv, Zs):
    """Method-of-moments estimate of a variance-component model of the residuals.

    Every residual is ``e = n + Σ_t Z_t b_t``: ``n`` independent with variance ``σ_0²``, and
    random effects ``b_t`` (independent, variance ``σ_t²``) entering through the design
    matrices ``Z_t`` (m, G_t) — e.g. a shift common to all corners of one view. Hence
    ``Σ = σ_0² I + Σ_t σ_t² Z_t Z_tᵀ``. With ``P = I − J (JᵀJ)⁻¹ Jᵀ`` (residual maker of the
    linearised fit) the statistics ``q_0 = rᵀr`` and ``q_t = ‖Z_tᵀ r‖²`` have expectations
    ``E[q_0] = σ_0² (m − n) + Σ_t σ_t² tr(Z_tᵀ P Z_t)`` and
    ``E[q_s] = σ_0² tr(Z_sᵀ P Z_s) + Σ_t σ_t² ‖Z_sᵀ P Z_t‖_F²``, linear in the variances; they
    are solved exactly, dropping random effects whose variance would come out negative.

    Returns
    -------
    s2 : ndarray, shape (1 + len(Zs),)
        ``(σ_0², σ_1², …)``.
    """
    m, n = J.shape
    T = len(Zs)
    JZ = [np.asarray((Z.T @ J).T) for Z in Zs]                    # Jᵀ Z_t, (n, G_t)
    AJZ = [Ainv @ x for x in JZ]
    M = np.zeros((T + 1, T + 1))
    q = np.zeros(T + 1)
    M[0, 0] = m - n
    q[0] = float(r @ r)
    for s_ in range(T):
        # tr(Z_sᵀ P Z_s) = ‖Z_s‖_F² − tr((JᵀZ_s)ᵀ A (JᵀZ_s))
        tr_s = float(Zs[s_].multiply(Zs[s_]).sum()) - float(np.sum(JZ[s_] * AJZ[s_]))
        M[0, s_ + 1] = tr_s
        M[s_ + 1, 0] = tr_s
        zr = Zs[s_].T @ r
        q[s_ + 1] = float(zr @ zr)
        for t_ in range(s_, T):
            # Z_sᵀ P Z_t = Z_sᵀ Z_t − (JᵀZ_s)ᵀ A (JᵀZ_t)
            G = (Zs[s_].T @ Zs[t_]).toarray() - JZ[s_].T @ AJZ[t_]
            M[s_ + 1, t_ + 1] = M[t_ + 1, s_ + 1] = float(np.sum(G * G))
    # Active set: solve the square system; drop the most negative random effect and repeat.
    active = list(range(T + 1))
    sol = np.zeros(T + 1)
    while True:
        sub = M[np.ix_(active, active)]
        try:
            x = np.linalg.solve(sub, q[active])
        except np.linalg.LinAlgError:
            x = np.full(len(active), -1.0)
            x[0] = q[0] / (m - n)
        if len(active) == 1 or np.all(x[1:] >= 0.0):
            break
        active.pop(1 + int(np.argmin(x[1:])))
    sol[active] = x
    if not np.all(np.isfinite(sol)) or sol[0] <= 0.0:
        sol = np.zeros(T + 1)
        sol[0] = q[0] / (m - n)
    return sol


def _view_effects(group_of, xi, G) -> list:
    """Design matrices of random effects on the (u, v) residuals (rows ordered corner-major, u
    then v) shared by the corners of one group (a view, or all views at one head step), one
    per order of a smooth error field over the board, per group and per pixel axis: a shift (1), a linear trend (ξ, η) and a quadratic field
    (P₂(ξ), ξη, P₂(η), P₂ the Legendre polynomial), with board coordinates ξ, η ∈ [−1, 1].
    Each order gets one variance (the same for every group, axis and basis function)."""
    M = group_of.size
    rows = np.arange(2 * M)
    comp = np.tile([0, 1], M)
    vv = np.repeat(group_of, 2)
    x2 = np.repeat(xi, 2, axis=0)
    x, y = x2[:, 0], x2[:, 1]
    out = []
    for basis in ([np.ones(2 * M)], [x, y], [1.5 * x * x - 0.5, x * y, 1.5 * y * y - 0.5]):
        k = len(basis)
        r_idx = np.concatenate([rows] * k)
        c_idx = np.concatenate([(2 * vv + comp) * k + j for j in range(k)])
        out.append(sparse.csr_matrix((np.concatenate(basis), (r_idx, c_idx)), shape=(2 * M, 2 * k * G)))
    return out


# ============================================================================ the estimator's phases
_DERIVED_NAMES = ("axis_body_x", "axis_body_y", "axis_body_z", "axis_point_body_x_m", "axis_point_body_y_m",
                  "axis_point_body_z_m", "zero_offset_deg", "backlash_deg", "step_scale", "step0_rotvec_x_rad",
                  "step0_rotvec_y_rad", "step0_rotvec_z_rad", "step0_t_x_m", "step0_t_y_m", "step0_t_z_m")


@dataclass(frozen=True, eq=False)
class _CornerRays:
    """The corners of the used views that can be back-projected, stacked over the views.

    Attributes
    ----------
    view_of : ndarray of int, shape (M,)
        Index of each corner's view (into the used views).
    P_board : ndarray, shape (M, 3)
        The corner on the board, board frame (m).
    q_px : ndarray, shape (M, 2)
        The detected pixel.
    o, d : ndarray, shape (M, 3)
        Its ray outside the port (origin on the port's outer face, unit direction), camera frame.
    x_n : ndarray, shape (M, 2)
        Undistorted normalised coordinates of the pixel (port ignored; for the initialisation).
    """

    view_of: np.ndarray
    P_board: np.ndarray
    q_px: np.ndarray
    o: np.ndarray
    d: np.ndarray
    x_n: np.ndarray


def _head_angles_rad(ang_nom, dirs, k, beta) -> np.ndarray:
    """Head angles (rad) relative to step 0, ``s Δ k − d β / 2``, from the nominal angles
    ``ang_nom = s Δ`` (deg), the directions ``dirs``, the step scale ``k`` and the backlash ``β`` (deg)."""
    return np.radians(ang_nom * k - 0.5 * dirs * beta)


@dataclass(frozen=True, eq=False)
class _HeadModel:
    """The head model of the joint refinement, parameterised around its initial estimate.

    The parameter vector ``x`` (module docstring, end): a left rotation increment of ``R0``
    (``x[0:3]``), an increment of ``t0`` (``x[3:6]``), the axis moved in the plane ⟂ ``a0``
    spanned by ``u1, u2`` (``x[6:8]``), the axis point moved in that plane (``x[8:10]``), then β
    (``x[i_beta]``, unless fixed) and the relative change of k (``x[i_k]``, if estimated).
    ``x = 0`` is the initial estimate.

    Attributes
    ----------
    R0, t0 : ndarray, shapes (3, 3) and (3,)
        Initial step-0 head pose, body frame.
    a0, c0 : ndarray, shape (3,)
        Initial unit axis and axis point (``a0 · c0 = 0``).
    beta0, k0 : float
        Initial backlash (deg) and step scale.
    u1, u2 : ndarray, shape (3,)
        Basis of the plane ⟂ ``a0``.
    i_beta, i_k : int or None
        Indices of β and k in ``x`` (None: not estimated).
    n_par : int
    ang_nom, dirs : ndarray, shape (V,)
        Nominal head angle ``s Δ`` (deg) and approach direction of every used view.
    T_head_cam, T_body_board : ndarray, shape (4, 4)
    """

    R0: np.ndarray
    t0: np.ndarray
    a0: np.ndarray
    c0: np.ndarray
    beta0: float
    k0: float
    u1: np.ndarray
    u2: np.ndarray
    i_beta: int | None
    i_k: int | None
    n_par: int
    ang_nom: np.ndarray
    dirs: np.ndarray
    T_head_cam: np.ndarray
    T_body_board: np.ndarray

    def unpack(self, x):
        """``(R_step0, t_step0, a, c, β, k)`` at the parameters ``x``."""
        R0x = R_from_rotvec(x[0:3]) @ self.R0
        t0x = self.t0 + x[3:6]
        a = self.a0 + x[6] * self.u1 + x[7] * self.u2
        a = a / np.linalg.norm(a)
        c = self.c0 + x[8] * self.u1 + x[9] * self.u2
        beta = self.beta0 + x[self.i_beta] if self.i_beta is not None else self.beta0
        k = self.k0 * (1.0 + x[self.i_k]) if self.i_k is not None else self.k0
        return R0x, t0x, a, c, beta, k

    def model_points(self, x, rays: _CornerRays) -> np.ndarray:
        """The board corners of ``rays`` mapped through the model to the camera frame, (M, 3)."""
        R0x, t0x, a, c, beta, k = self.unpack(x)
        T_rot = _rot_about(a, c, _head_angles_rad(self.ang_nom, self.dirs, k, beta))     # (V, 4, 4)
        T_step0 = make_transform(R0x, t0x)
        T_cb = invert(T_rot @ T_step0 @ self.T_head_cam) @ self.T_body_board
        return np.einsum("mij,mj->mi", T_cb[rays.view_of, :3, :3], rays.P_board) + T_cb[rays.view_of, :3, 3]

    def residuals(self, x, rays: _CornerRays, E, W) -> np.ndarray:
        """Pixel-equivalent residuals (2M,): the offset of each model point from its ray over its
        range, in the basis ``E`` (M, 2, 3) ⟂ the ray, whitened to px with ``W`` (M, 2, 2)."""
        w = self.model_points(x, rays) - rays.o
        g = np.einsum("mkj,mj->mk", E, w) / np.sum(w * rays.d, axis=-1)[:, None]
        return np.einsum("mij,mj->mi", W, g).ravel()


def _select_views(observations, n_corners: int, min_corners: int):
    """Check every observation and keep the views with enough valid corners.

    Parameters
    ----------
    observations : sequence of HeadObservation or tuple
        As `calibrate_head` takes them.
    n_corners : int
        Corners of the fixture board.
    min_corners : int
        Fewest valid corners of a used view.

    Returns
    -------
    used : list of HeadObservation
        The used views, in the given order (checked, see `_as_observation`).
    rejected : dict
        View name → reason, for the others.

    Raises
    ------
    HeadCalibrationError
        A malformed observation, or fewer than 3 used views.
    ShapeError
        ``corners_px`` or ``visible`` of the wrong shape.
    """
    obs = [_as_observation(o, i, n_corners) for i, o in enumerate(observations)]
    rejected: dict = {}
    used = []
    for o in obs:
        if o.corners_px is None:
            rejected[o.name] = "board not found"
            continue
        nv = int(o.visible.sum())
        if nv < min_corners:
            rejected[o.name] = f"only {nv} valid corners (< {min_corners})"
            continue
        used.append(o)
    if len(used) < 3:
        raise HeadCalibrationError(
            f"only {len(used)} head position(s) with the board found (need ≥ 3 with ≥ {min_corners} corners); "
            f"rejected: {rejected or 'none'}. Check the fixture, lighting and the scan plan (plan_head_scan)")
    return used, rejected


def _scan_positions(used, step_deg: float, min_range_deg: float, fix_beta: bool, estimate_step_scale: bool):
    """Steps and directions of the used views, refused if they cannot determine the head model.

    Parameters
    ----------
    used : list of HeadObservation
    step_deg : float
        Nominal step angle Δ, degrees.
    min_range_deg : float
        Smallest accepted span of the nominal head angles.
    fix_beta : bool
        The backlash is given (then one approach direction suffices).
    estimate_step_scale : bool
        The step scale k is estimated (then ≥ 3 distinct steps are needed).

    Returns
    -------
    steps, dirs : ndarray of int64, shape (V,)
    ang_nom : ndarray, shape (V,)
        Nominal head angles ``s Δ`` relative to step 0, degrees.

    Raises
    ------
    HeadCalibrationError
        Too small a span, a single step, one direction with β free, or < 3 steps with k free.
    """
    steps = np.array([o.step for o in used], dtype=np.int64)
    dirs = np.array([o.direction for o in used], dtype=np.int64)
    ang_nom = steps * step_deg
    span = float(ang_nom.max() - ang_nom.min())
    if span < min_range_deg:
        raise HeadCalibrationError(
            f"the scan spans only {span:.3f}° of head angle (steps {int(steps.min())}..{int(steps.max())}); "
            f"need ≥ {min_range_deg}° to determine the axis. Scan a wider range (e.g. ±25°)")
    if np.unique(steps).size < 2:
        raise HeadCalibrationError(f"all views at one step ({int(steps[0])}); the axis is not observable")
    if not fix_beta and np.unique(dirs).size < 2:
        raise HeadCalibrationError(
            f"all {len(used)} positions were approached in direction {int(dirs[0]):+d}: the backlash is not "
            f"observable. Scan both directions (plan_head_scan), or pass backlash_deg=<known value> to fix it")
    if estimate_step_scale and np.unique(steps).size < 3:
        raise HeadCalibrationError("estimate_step_scale needs ≥ 3 distinct steps; "
                                   f"got {np.unique(steps).size}")
    return steps, dirs, ang_nom


def _corner_rays(used, P_board, rcam: RefractiveCamera, min_corners: int) -> _CornerRays:
    """Method step 1: every valid corner of the used views as a ray outside the port.

    Parameters
    ----------
    used : list of HeadObservation
    P_board : ndarray, shape (N, 3)
        The board's corners, board frame.
    rcam : RefractiveCamera
        Camera and port (air outside).
    min_corners : int
        Fewest back-projected corners of a view.

    Returns
    -------
    _CornerRays
        Corners that neither the lens model nor the port can back-project are left out.

    Raises
    ------
    HeadCalibrationError
        A view with fewer than ``min_corners`` back-projected corners.
    """
    view_of, Pk, Q = [], [], []
    for i, o in enumerate(used):
        idx = np.flatnonzero(o.visible)
        view_of.append(np.full(idx.size, i))
        Pk.append(P_board[idx])
        Q.append(o.corners_px[idx])
    view_of = np.concatenate(view_of)
    Pk = np.concatenate(Pk)
    Q = np.concatenate(Q)
    o_r, d_r, ok_r = rcam.pixel_to_water_ray(Q)
    x_n, ok_n = rcam.camera.pixel_to_normalized(Q)
    ok = ok_r & ok_n
    if not ok.all():
        # corners that the lens/port model cannot back-project: drop them, per view
        view_of, Pk, Q, o_r, d_r, x_n = (a[ok] for a in (view_of, Pk, Q, o_r, d_r, x_n))
    counts = np.bincount(view_of, minlength=len(used))
    if np.any(counts < min_corners):
        bad = [used[i].name for i in np.flatnonzero(counts < min_corners)]
        raise HeadCalibrationError(f"views {bad}: fewer than {min_corners} corners can be back-projected "
                                   f"(outside the lens model's domain); check the intrinsics")
    return _CornerRays(view_of, Pk, Q, o_r, d_r, x_n)


def _initial_head_poses(used, rays: _CornerRays, kin_nom: HeadKinematics, T_head_cam, T_body_board, steps, dirs,
                        max_init_deviation_deg: float) -> np.ndarray:
    """Method step 2, per view: the head pose from the board pose that PnP gives (port ignored).

    ``T_body_head_i = T_body_board · T_cam_board_i⁻¹ · T_head_cam⁻¹``, with ``T_cam_board_i`` from
    `_pnp` started at the nominal device's prediction.

    Parameters
    ----------
    used : list of HeadObservation
    rays : _CornerRays
    kin_nom : HeadKinematics
        The nominal head (PnP start, plausibility check).
    T_head_cam, T_body_board : ndarray, shape (4, 4)
    steps, dirs : ndarray, shape (V,)
    max_init_deviation_deg : float
        Largest accepted rotation between a view's head pose and the nominal one.

    Returns
    -------
    T_body_head : ndarray, shape (V, 4, 4)

    Raises
    ------
    HeadCalibrationError
        PnP fails on a view, or a view's head orientation is too far from the nominal one.
    """
    T_guess = predict_T_cam_board(kin_nom, T_head_cam, T_body_board, steps, dirs)
    T_bh = np.empty((len(used), 4, 4))
    inv_hc = invert(T_head_cam)
    for i in range(len(used)):
        m = rays.view_of == i
        T_cb = _pnp(rays.P_board[m], rays.x_n[m], T_guess[i])
        if T_cb is None:
            raise HeadCalibrationError(f"{used[i].name}: no board pose from the corners (PnP failed); "
                                       f"check the corner order and the target size")
        T_bh[i] = T_body_board @ invert(T_cb) @ inv_hc
    T_bh_nom = kin_nom.T_body_head_at_step(steps, dirs)
    dev_deg = np.degrees(np.linalg.norm(rotvec_from_R(T_bh[:, :3, :3] @ np.swapaxes(T_bh_nom[:, :3, :3], 1, 2)),
                                        axis=-1))
    far = np.flatnonzero(dev_deg > max_init_deviation_deg)
    if far.size:
        names = ", ".join(f"{used[i].name} ({dev_deg[i]:.1f}°)" for i in far)
        raise HeadCalibrationError(
            f"views {names}: the head orientation from the board differs from the nominal device by more than "
            f"{max_init_deviation_deg}°: wrong corner order, a wrong step / direction label, or the wrong "
            f"fixture / device? Fix or drop them")
    return T_bh


def _initial_model(T_bh, ang_nom, dirs, backlash_deg: float | None, estimate_step_scale: bool, T_head_cam,
                   T_body_board) -> _HeadModel:
    """Method step 2, over the views: the head model from the per-view head poses, in closed form.

    The axis is the principal direction of the rotation vectors of ``R_i R_ref⁻¹`` (sign: the
    angle grows with the step), k and β a linear fit of those angles against ``s_i Δ`` and
    ``d_i``, ``R_step0`` the chordal mean of ``R_a(−θ_i) R_i`` and ``t_step0`` with the axis
    point ``c`` (``a·c = 0``) linear least squares on ``t_i = R_a(θ_i) t_0 + (I − R_a(θ_i)) c``.

    Parameters
    ----------
    T_bh : ndarray, shape (V, 4, 4)
        Head poses of the views (`_initial_head_poses`).
    ang_nom, dirs : ndarray, shape (V,)
        Nominal head angles ``s Δ`` (deg) and approach directions.
    backlash_deg : float or None
        Fixed β, or None to estimate it.
    estimate_step_scale : bool
        Estimate k (else k = 1).
    T_head_cam, T_body_board : ndarray, shape (4, 4)

    Returns
    -------
    _HeadModel
        The model at ``x = 0``: this estimate.
    """
    fix_beta = backlash_deg is not None
    V = T_bh.shape[0]
    Rs = T_bh[:, :3, :3]
    ref = int(np.argmin(np.abs(ang_nom - np.median(ang_nom))))
    om = rotvec_from_R(Rs @ Rs[ref].T)                                   # (V, 3)
    _, _, Vt = np.linalg.svd(om)
    a0 = Vt[0] / np.linalg.norm(Vt[0])
    if float(np.dot(om @ a0, ang_nom - ang_nom[ref])) < 0:
        a0 = -a0
    phi = np.degrees(om @ a0)                                            # ≈ θ_i − θ_ref, deg
    cols = [np.ones(V)]
    rhs = phi.copy()
    if estimate_step_scale:
        cols.append(ang_nom)
    else:
        rhs = rhs - ang_nom
    if not fix_beta:
        cols.append(-0.5 * dirs)
    sol = np.linalg.lstsq(np.column_stack(cols), rhs, rcond=None)[0]
    k0 = float(sol[1]) if estimate_step_scale else 1.0
    if not np.isfinite(k0) or not 0.5 < k0 < 2.0:
        k0 = 1.0
    beta0 = float(backlash_deg) if fix_beta else float(sol[-1])
    th0 = _head_angles_rad(ang_nom, dirs, k0, beta0)
    Ra = R_from_rotvec(th0[:, None] * a0)
    R0 = _project_SO3(np.sum(np.swapaxes(Ra, 1, 2) @ Rs, axis=0))
    # t_i = Ra_i t0 + (I − Ra_i) c,  a·c = 0
    A = np.zeros((3 * V + 1, 6))
    b = np.zeros(3 * V + 1)
    A[:3 * V, :3] = Ra.reshape(-1, 3)
    A[:3 * V, 3:] = (np.eye(3)[None] - Ra).reshape(-1, 3)
    b[:3 * V] = T_bh[:, :3, 3].reshape(-1)
    A[-1, 3:] = a0
    z = np.linalg.lstsq(A, b, rcond=None)[0]
    u1, u2 = _perp_basis(a0)
    n_base = 10
    i_beta = n_base if not fix_beta else None
    i_k = (n_base + (0 if fix_beta else 1)) if estimate_step_scale else None
    n_par = n_base + (0 if fix_beta else 1) + (1 if estimate_step_scale else 0)
    return _HeadModel(R0, z[:3], a0, z[3:], beta0, k0, u1, u2, i_beta, i_k, n_par, ang_nom, dirs, T_head_cam,
                      T_body_board)


def _whitening(rays: _CornerRays, rcam: RefractiveCamera, T_cam_board) -> tuple[np.ndarray, np.ndarray]:
    """Method step 3, the whitening: from a ray's angle to pixels, by back-projection only.

    For each corner, a basis ``E`` ⟂ its ray and the inverse ``W`` of the 2×2 Jacobian of the
    angle (in that basis) of the neighbouring pixels' rays at the corner's range (central
    differences, ±0.25 px), so that ``W · angle`` is in px along u and v.

    Parameters
    ----------
    rays : _CornerRays
    rcam : RefractiveCamera
    T_cam_board : ndarray, shape (V, 4, 4)
        Board pose of every view (gives each corner's range).

    Returns
    -------
    E : ndarray, shape (M, 2, 3)
    W : ndarray, shape (M, 2, 2)

    Raises
    ------
    HeadCalibrationError
        A neighbouring pixel of a corner outside the lens model's domain.
    """
    Q, o_r, d_r = rays.q_px, rays.o, rays.d
    e1, e2 = _perp_basis(d_r)
    E = np.stack([e1, e2], axis=-2)                                      # (M, 2, 3)
    p0 = np.einsum("mij,mj->mi", T_cam_board[rays.view_of, :3, :3], rays.P_board) + T_cam_board[rays.view_of, :3, 3]
    L = np.maximum(np.sum((p0 - o_r) * d_r, axis=-1), 1e-3)             # range of each corner, m
    Pray = o_r + L[:, None] * d_r                                        # a point on each ray
    h = 0.25
    G = np.empty((Q.shape[0], 2, 2))
    for j, dq in enumerate(([h, 0.0], [0.0, h])):
        ok_p = np.ones(Q.shape[0], bool)
        X = []
        for sgn in (1.0, -1.0):
            o2, d2, okk = rcam.pixel_to_water_ray(Q + sgn * np.asarray(dq))
            ok_p &= okk
            s = np.sum((Pray - o2) * d_r, axis=-1) / np.where(okk, np.sum(d2 * d_r, axis=-1), 1.0)
            X.append(o2 + s[:, None] * d2)                               # ray q' at the depth of Pray
        if not ok_p.all():
            raise HeadCalibrationError("some corners lie at the edge of the lens model's domain; "
                                       "cannot whiten their residuals (check the intrinsics)")
        G[:, :, j] = np.einsum("mkj,mj->mk", E, (X[0] - X[1]) / (2 * h)) / L[:, None]
    return E, np.linalg.inv(G)                                           # W: angle → px


def _refine(model: _HeadModel, rays: _CornerRays, E, W, max_nfev: int):
    """Method step 3: the joint least-squares refinement of ``model`` over all corners.

    Parameters
    ----------
    model : _HeadModel
        Its ``x = 0`` is the start.
    rays : _CornerRays
    E, W : ndarray
        From `_whitening`.
    max_nfev : int

    Returns
    -------
    scipy.optimize.OptimizeResult
        ``x``, ``fun`` (the residuals, px), ``jac``, ``nfev``.

    Raises
    ------
    HeadCalibrationError
        The refinement did not converge.
    """
    res = least_squares(model.residuals, np.zeros(model.n_par), jac="3-point", method="trf", x_scale="jac",
                        max_nfev=max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-12, args=(rays, E, W))
    if res.status <= 0 or not np.all(np.isfinite(res.x)):
        raise HeadCalibrationError(f"the joint refinement did not converge ({res.message}); "
                                   f"check the observations (corner order, steps, directions)")
    return res


def _covariance(J, r, error_model: str, rays: _CornerRays, steps, n_views: int):
    """Method step 4: the covariance of the refined parameters, ``A Jᵀ Σ J A`` with ``A = (JᵀJ)⁻¹``.

    Parameters
    ----------
    J : ndarray, shape (m, n)
        Jacobian of the residuals at the solution.
    r : ndarray, shape (m,)
        The residuals (u, v of every corner of ``rays``, corner-major).
    error_model : {"view", "independent"}
        See `calibrate_head`.
    rays : _CornerRays
        Their corners (views and board positions, for the random effects).
    steps : ndarray, shape (V,)
        Step of every view (the views at one step share effects too).
    n_views : int

    Returns
    -------
    cov_x : ndarray, shape (n, n)
    dof : int
        ``m − n``.
    s2 : float
        Variance of the independent corner error (px²).
    s2_view, s2_lin, s2_quad : float
        Variances of the shared shift, linear and quadratic error fields (px²; 0 with
        ``error_model="independent"``).

    Raises
    ------
    HeadCalibrationError
        Not more residuals than parameters, or ill-conditioned normal equations.
    """
    m, n_par = r.size, J.shape[1]
    dof = m - n_par
    if dof <= 0:
        raise HeadCalibrationError(f"{m} residuals for {n_par} parameters: not enough corners")
    JtJ = J.T @ J
    scale = np.sqrt(np.maximum(np.diag(JtJ), 1e-300))
    Jn = JtJ / np.outer(scale, scale)
    cond = np.linalg.cond(Jn)
    if not np.isfinite(cond) or cond > 1e12:
        raise HeadCalibrationError(f"the scan does not determine every head parameter (condition number "
                                   f"{cond:.3g} of the normal equations); scan a wider range in both directions")
    Ainv = np.linalg.inv(Jn) / np.outer(scale, scale)                    # (JᵀJ)⁻¹
    s2 = float(r @ r) / dof
    if error_model != "view":
        return s2 * Ainv, dof, s2, 0.0, 0.0, 0.0
    P2 = rays.P_board[:, :2]
    lo, hi = P2.min(axis=0), P2.max(axis=0)
    xi = 2.0 * (P2 - lo) / np.where(hi > lo, hi - lo, 1.0) - 1.0
    step_group = np.unique(steps, return_inverse=True)[1].ravel()
    Zs = (_view_effects(rays.view_of, xi, n_views)
          + _view_effects(step_group[rays.view_of], xi, int(step_group.max()) + 1))
    comps = _variance_components(J, r, Ainv, Zs)
    s2 = float(comps[0])
    s2_effects = comps[1:]
    JZ = [np.asarray((Z.T @ J).T) for Z in Zs]
    Sigma_J = s2 * JtJ
    for v2, JZt in zip(s2_effects, JZ):
        Sigma_J = Sigma_J + v2 * (JZt @ JZt.T)
    s2_view, s2_lin, s2_quad = (float(s2_effects[j] + s2_effects[j + 3]) for j in range(3))
    return Ainv @ Sigma_J @ Ainv, dof, s2, s2_view, s2_lin, s2_quad


def _derived(model: _HeadModel, x, cov_x, R_design):
    """Method step 4, derived: the reported quantities (`_DERIVED_NAMES`) and their covariance.

    The axis, its point closest to the origin, θ0 (`zero_offset_deg_from` against ``R_design``),
    β, k, a left rotation vector of ``R_step0`` relative to the solution and ``t_step0``, with
    ``cov_x`` propagated through their central-difference Jacobian.

    Parameters
    ----------
    model : _HeadModel
    x : ndarray, shape (n,)
        The solution.
    cov_x : ndarray, shape (n, n)
    R_design : ndarray, shape (3, 3)
        The design head orientation.

    Returns
    -------
    f0 : ndarray, shape (15,)
        The quantities at ``x``.
    cov_d : ndarray, shape (15, 15)
    sd : ndarray, shape (15,)
        Their standard deviations.
    """
    R0_hat = model.unpack(x)[0]

    def derived(xx):
        R0x, t0x, a, c, beta, k = model.unpack(xx)
        c_close = c - np.dot(a, c) * a
        th0 = zero_offset_deg_from(a, R_design, R0x)
        drot = rotvec_from_R(R0x @ R0_hat.T)
        return np.concatenate([a, c_close, [th0, beta, k], drot, t0x])

    f0 = derived(x)
    Jd = np.empty((f0.size, model.n_par))
    for j in range(model.n_par):
        hj = 1e-7 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += hj
        xm[j] -= hj
        Jd[:, j] = (derived(xp) - derived(xm)) / (2 * hj)
    cov_d = Jd @ cov_x @ Jd.T
    return f0, cov_d, np.sqrt(np.maximum(np.diag(cov_d), 0.0))


def _view_figures(model: _HeadModel, x, rays: _CornerRays, r, used, max_view_rms_px: float):
    """The residual figures of every used view, refused where a view does not fit.

    Parameters
    ----------
    model : _HeadModel
    x : ndarray
        The solution.
    rays : _CornerRays
    r : ndarray, shape (2M,)
        The pixel-equivalent residuals at ``x``.
    used : list of HeadObservation
    max_view_rms_px : float
        See `calibrate_head`.

    Returns
    -------
    per_view : list of dict
        name, step, direction, n_corners, rms_px, max_px, rms_m.
    dist : ndarray, shape (M,)
        Perpendicular distance of every model corner from its ray, m.

    Raises
    ------
    HeadCalibrationError
        A view's RMS above ``max(max_view_rms_px, 5 × the median view RMS)``, naming it.
    """
    rr = r.reshape(-1, 2)
    w = model.model_points(x, rays) - rays.o
    perp = w - np.sum(w * rays.d, axis=-1)[:, None] * rays.d
    dist = np.linalg.norm(perp, axis=-1)
    per_view = []
    for i, o in enumerate(used):
        mm = rays.view_of == i
        e = np.sum(rr[mm] ** 2, axis=1)
        per_view.append({"name": o.name, "step": int(o.step), "direction": int(o.direction),
                         "n_corners": int(mm.sum()), "rms_px": float(np.sqrt(np.mean(e) / 2.0)),
                         "max_px": float(np.sqrt(np.max(e))), "rms_m": float(np.sqrt(np.mean(dist[mm] ** 2)))})
    view_rms = np.array([v["rms_px"] for v in per_view])
    limit = max(float(max_view_rms_px), 5.0 * float(np.median(view_rms)))
    bad = [f"{v['name']} ({v['rms_px']:.3g} px)" for v in per_view if v["rms_px"] > limit]
    if bad:
        raise HeadCalibrationError(
            f"views {', '.join(bad)} do not fit the head model (RMS above {limit:.3g} px; median view "
            f"{np.median(view_rms):.3g} px): wrong corner order, or a wrong step / direction label? "
            f"Fix or drop them")
    return per_view, dist


# ============================================================================ the estimator
# ============================================================================ the estimator
def calibrate_head(device_nominal, fixture: HeadFixture, observations: Sequence, *, T_head_cam=None,
                   camera: CameraModel | None = None, port=None, backlash_deg: float | None = None,
                   estimate_step_scale: bool = False, min_range_deg: float = 5.0, min_corners: int = 6,
                   error_model: str = "view", max_view_rms_px: float = 0.5, max_init_deviation_deg: float = 10.0,
                   max_nfev: int = 200) -> HeadCalibration:
    """Calibrate the head geometry from a calibration scan of ``fixture``.

    Parameters
    ----------
    device_nominal : DeviceProfile
        The nominal device: stepper constants (``head.step_deg``), the design head orientation
        ``head.T_body_head0`` (θ0 refers to it), the sector, and defaults for the optics.
    fixture : HeadFixture
        The board and its pose ``T_body_board``.
    observations : sequence of HeadObservation or (step, direction, corners_px, visible[, name])
        One per image; ``corners_px`` (N, 2) in the target's corner order, or None if the board
        was not found (the view is skipped and listed in ``rejected``).
    T_head_cam : array_like, shape (4, 4), optional
        Camera pose in the head (from the factory rig); default ``device_nominal.T_head_cam``.
    camera : CameraModel, optional
        Intrinsics (calibrated); default ``device_nominal.camera``.
    port : FlatPort, optional
        The camera port in the camera frame **with air outside** (the fixture is dry);
        default ``device_nominal.camera_port_model(1.0)``.
    backlash_deg : float, optional
        Fix β to this value instead of estimating it. Required for a scan in one approach
        direction only (where β is not observable); then ``backlash_fixed`` is True and its σ 0.
    estimate_step_scale : bool
        Also estimate a scale factor on the nominal step angle (needs ≥ 3 distinct steps).
    min_range_deg : float
        Smallest accepted span of nominal head angles over the used views (default 5°).
    min_corners : int
        Views with fewer valid corners are rejected (``rejected``).
    error_model : {"view", "independent"}
        Error model of the covariance. ``"independent"``: every corner coordinate has its own
        independent error, variance RSS / (m − n). ``"view"`` (default): plus an error common
        to all corners of one view along each pixel axis (sub-pixel corner detectors lock to
        the pixel grid, so the corners of one image share a bias that depends on where the
        board falls on the grid; a stepper that does not repeat exactly moves the whole board
        too); both variances are estimated from the residuals (`_variance_components`) and the
        covariance is ``(JᵀJ)⁻¹ Jᵀ Σ J (JᵀJ)⁻¹``. It reduces to the independent model when the
        per-view residual means are no larger than the independent noise explains.
    max_init_deviation_deg : float
        A view whose head orientation (from its board pose) differs from the nominal device's by
        more than this makes the calibration fail, naming it (corner order, labels, wrong
        fixture).
    max_view_rms_px : float
        A view whose residual RMS exceeds ``max(max_view_rms_px, 5 × the median view RMS)``
        makes the calibration fail, naming it (a gross error: corner order, labels).
    max_nfev : int
        Iteration budget of the joint refinement.

    Returns
    -------
    HeadCalibration

    Raises
    ------
    HeadCalibrationError
        Fewer than 3 usable positions (board not found in the others), one approach direction
        only without a given ``backlash_deg``, too small an angular range, a parameter that the
        scan does not determine, a view that does not fit (``max_view_rms_px``), or a
        refinement that does not converge.
    ShapeError
        ``corners_px`` or ``visible`` of the wrong shape.
    """
    if error_model not in ("view", "independent"):
        raise ValueError(f"error_model must be 'view' or 'independent'; got {error_model!r}")
    head = device_nominal.head
    step_deg = float(head.step_deg)
    T_hc = np.asarray(device_nominal.T_head_cam if T_head_cam is None else T_head_cam, dtype=float)
    if T_hc.shape != (4, 4):
        raise ShapeError(f"T_head_cam must be 4×4; got {T_hc.shape}")
    rcam = RefractiveCamera(device_nominal.camera if camera is None else camera,
                            device_nominal.camera_port_model(1.0) if port is None else port)
    T_bb = np.asarray(fixture.T_body_board, dtype=float)
    P_board = fixture.target.corners_board()
    fix_beta = backlash_deg is not None

    # method steps 1 and 2: views, rays, initialisation
    used, rejected = _select_views(observations, P_board.shape[0], min_corners)
    steps, dirs, ang_nom = _scan_positions(used, step_deg, min_range_deg, fix_beta, estimate_step_scale)
    rays = _corner_rays(used, P_board, rcam, min_corners)
    T_bh = _initial_head_poses(used, rays, HeadKinematics.from_head_spec(head), T_hc, T_bb, steps, dirs,
                               max_init_deviation_deg)
    model = _initial_model(T_bh, ang_nom, dirs, backlash_deg, estimate_step_scale, T_hc, T_bb)
    # method steps 3 and 4: whitening, joint refinement, uncertainty
    E, W = _whitening(rays, rcam, invert(T_bh @ T_hc) @ T_bb)
    res = _refine(model, rays, E, W, max_nfev)
    x, r = res.x, res.fun
    cov_x, dof, s2, s2_view, s2_lin, s2_quad = _covariance(res.jac, r, error_model, rays, steps, len(used))
    R_design = np.asarray(head.T_body_head0, dtype=float)[:3, :3]
    f0, cov_d, sd = _derived(model, x, cov_x, R_design)

    R0x, t0x, a, c, beta, k = model.unpack(x)
    c_close = c - np.dot(a, c) * a
    th0 = float(f0[6])
    mis = float(np.degrees(np.linalg.norm(rotvec_from_R(
        R0x @ (R_from_rotvec(math.radians(th0) * a) @ R_design).T))))
    per_view, dist = _view_figures(model, x, rays, r, used, max_view_rms_px)
    return HeadCalibration(
        axis_body=a, axis_point_body_m=c_close, T_body_head_step0=make_transform(R0x, t0x),
        step_deg=step_deg * k, step_deg_nominal=step_deg, step_scale=k, backlash_deg=float(beta),
        zero_offset_deg=th0, design_misalignment_deg=mis, T_body_head0_design=np.asarray(head.T_body_head0).copy(),
        axis_body_sigma=sd[0:3], axis_angle_sigma_deg=float(np.degrees(np.sqrt(np.trace(cov_d[0:3, 0:3])))),
        axis_point_body_sigma_m=sd[3:6], step0_rotvec_sigma_deg=np.degrees(sd[9:12]), step0_t_sigma_m=sd[12:15],
        backlash_sigma_deg=0.0 if fix_beta else float(sd[7]), zero_offset_sigma_deg=float(sd[6]),
        step_scale_sigma=float(sd[8]) if estimate_step_scale else 0.0,
        covariance=cov_d, derived_names=_DERIVED_NAMES,
        rms_px=float(np.sqrt(np.mean(r ** 2))), sigma0_px=math.sqrt(s2),
        view_shift_sigma_px=math.sqrt(s2_view), view_trend_sigma_px=math.sqrt(s2_lin),
        view_quadratic_sigma_px=math.sqrt(s2_quad), error_model=error_model, rms_m=float(np.sqrt(np.mean(dist ** 2))),
        n_views=len(used), n_corners=int(rays.q_px.shape[0]), dof=int(dof), per_view=tuple(per_view),
        rejected=rejected, backlash_fixed=fix_beta, step_scale_estimated=bool(estimate_step_scale),
        sector_deg=tuple(head.sector_deg), nfev=int(res.nfev))
