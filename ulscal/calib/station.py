"""The factory calibration station: from station images to a verified calibration file.

A station run reads one folder (written by the station's cameras, or by
`ulscal.sim.station.simulate_station` on the virtual scanner — composed with `run_station` by
the caller, ``ulscal calibrate station --sim`` or the demo: calib does not import sim)::

    station.json        {"schema": "ulscal.station/1", "board_target": "chessboard:9x6:30mm",
                         "head_scan": {"fixture": NAME, "frames": [{"file", "step", "direction"}]}}
    boards/*.png        views of a planar board (intrinsics)
    rig/laser_off.png   the back plate clamped in the rig, laser off …
    rig/laser_on.png    … and on (camera pose in the rig → T_head_cam; laser plane)
    rig/stop_NN_*.png   optional further laser-off/on pairs with the rig slid along the line its
                        two plates share ("rig_stops" in station.json: slide_m and file names)
    head/*.png          the assembled scanner in its head fixture at several head steps
                        (axis, zero offset, backlash)

and does, in order (DESIGN §6, thesis §3.6):

1. intrinsics from the board views and the rig's home view (`ulscal.calib.intrinsics`; the
   rig's two perpendicular plates pin the principal point and focal length), judged by the same
   verdict as ``ulscal calibrate intrinsics`` (`ulscal.calib.verdict`, with the station's RMS and
   coverage limits as its FAIL limits): a FAIL fails the station, a WARN is reported;
2. the camera pose in the rig from the rig targets' corners (`estimate_pose`), hence
   ``T_head_cam = T_rig_head⁻¹ · T_rig_cam``;
3. the laser plane from the laser-on/laser-off pairs on the rig's plates, all rig stops in one
   fit (`laser_plane.calibrate_laser_plane_stops`);
4. the head geometry from the head scan (`head`);
5. the verdict against configurable thresholds, the calibration file (only if every step ran:
   a failed step leaves no file) and the report, with the 3-D point error of the scanner at 0.5,
   1 and 2 m where the stripe falls, from the intrinsics' and the laser plane's covariances
   (`ulscal.calib.uncertainty.stripe_point_uncertainty`; in air, the head's σ not included).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np

from ulscal.calib.errors import CalibrationError
from ulscal.errors import read_json_object

if TYPE_CHECKING:
    from collections.abc import Sequence

    from _typeshed import StrPath

    from numpy.typing import ArrayLike

    from ulscal.calib.detect import FolderDetection
    from ulscal.calib.extrinsics import PoseEstimate
    from ulscal.calib.head import HeadCalibration
    from ulscal.calib.intrinsics import IntrinsicsResult
    from ulscal.calib.laser_plane import LaserPlane
    from ulscal.calib.uncertainty import StripePointUncertainty
    from ulscal.calib.verdict import IntrinsicsThresholds, IntrinsicsVerdict
    from ulscal.camera.pinhole import CameraModel
    from ulscal.jigs.models import JigModel
    from ulscal.jigs.targets import CharucoTarget, ChessboardTarget
    from ulscal.scanner.device import DeviceProfile

__all__ = ["Thresholds", "StationResult", "run_station", "rig_pose_from_image", "rig_slides_m",
           "STATION_SCHEMA", "DEFAULT_RIG_STOPS", "DEFAULT_RIG_SLIDES_M", "station_report_files"]

STATION_SCHEMA = "ulscal.station/1"

#: Rig stops of a station (and of the simulated one): home first, then ±25 mm along the slide axis in 2.5 mm
#: steps (the laser sheet is ≈ 1 mm thick on the plates, so every stop sees fresh surface grain
#: and fresh print under the line: independent speckle). The plane's σ falls as 1/√stops.
DEFAULT_RIG_STOPS = 21


def rig_slides_m(n_stops: int = DEFAULT_RIG_STOPS, half_range_m: float = 0.025) -> tuple[float, ...]:
    """Slide positions of ``n_stops`` rig stops: home (0) first, the others spread evenly over
    ``±half_range_m`` (21 stops: 2.5 mm apart)."""
    n = int(n_stops)
    if n < 1:
        raise ValueError(f"n_stops must be ≥ 1; got {n_stops}")
    if n == 1:
        return (0.0,)
    x = np.linspace(-half_range_m, half_range_m, n if n % 2 else n + 1)
    x = [float(round(v, 6)) for v in x if abs(v) > 1e-12][: n - 1]
    return (0.0, *x)


DEFAULT_RIG_SLIDES_M = rig_slides_m()


@dataclass
class Thresholds:
    """Pass/fail limits of the station (each check is reported with its value and limit)."""

    rms_px_max: float = 0.25                 # intrinsics reprojection RMS
    holdout_rms_px_max: float = 0.35         # held-out views
    coverage_min: float = 0.45               # fraction of image cells with corners
    focal_sigma_rel_max: float = 5e-4        # σ(f)/f
    rig_pose_rms_px_max: float = 0.3         # rig corners after the pose fit
    plane_rms_m_max: float = 0.5e-3          # laser-plane fit residual
    plane_normal_sigma_deg_max: float = 0.02
    plane_offset_sigma_m_max: float = 0.1e-3
    head_rms_m_max: float = 0.5e-3           # head-scan residual
    backlash_arcmin_max: float = 20.0

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Thresholds":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise CalibrationError(f"unknown threshold(s) {sorted(unknown)}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**d)


    def intrinsics_thresholds(self) -> IntrinsicsThresholds:
        """The limits of the intrinsics verdict at the station: the defaults, with this station's
        RMS and coverage limits as the FAIL limits (the WARN limits no looser than them)."""
        from ulscal.calib.verdict import IntrinsicsThresholds

        d = IntrinsicsThresholds()
        return IntrinsicsThresholds(**{**d.to_dict(), "rms_px_fail": self.rms_px_max,
                                       "rms_px_warn": min(d.rms_px_warn, self.rms_px_max),
                                       "coverage_min_fail": self.coverage_min,
                                       "coverage_min_warn": max(d.coverage_min_warn, self.coverage_min)})


@dataclass
class StationResult:
    calibration: object
    checks: list[Any] = field(default_factory=list)
    passed: bool = False
    figures: dict[str, Any] = field(default_factory=dict)
    report_dir: Path | None = None
    seconds: float = 0.0
    intrinsics_verdict: IntrinsicsVerdict | None = None          # the verdict of step 1
    point_uncertainty: list[StripePointUncertainty] = field(default_factory=list)   # at 0.5, 1, 2 m


def _check(checks: list[Any], name: str, value: float, limit: float, kind: str = "max", unit: str = "") -> None:
    ok = (value <= limit) if kind == "max" else (value >= limit)
    checks.append({"check": name, "value": float(value), "limit": float(limit), "kind": kind, "unit": unit,
                   "pass": bool(ok)})


@overload
def rig_pose_from_image(image: ArrayLike, path: StrPath, rig_model: JigModel, camera: CameraModel,
                        T_cam_rig_guess: ArrayLike | None = ..., *, margin_px: float = ...,
                        with_corners: Literal[False] = ...) -> PoseEstimate: ...
@overload
def rig_pose_from_image(image: ArrayLike, path: StrPath, rig_model: JigModel, camera: CameraModel,
                        T_cam_rig_guess: ArrayLike | None = ..., *, margin_px: float = ...,
                        with_corners: Literal[True]) -> tuple[PoseEstimate, np.ndarray, np.ndarray]: ...
def rig_pose_from_image(image: ArrayLike, path: StrPath, rig_model: JigModel, camera: CameraModel,
                        T_cam_rig_guess: ArrayLike | None = None, *, margin_px: float = 30.0,
                        with_corners: bool = False) -> PoseEstimate | tuple[PoseEstimate, np.ndarray, np.ndarray]:
    """``T_cam_rig`` (`PoseEstimate`) from the corners of every rig target in a laser-off image;
    with ``with_corners`` also the corners used: ``(pose, corners_rig (N, 3), corners_px (N, 2))``.

    With ``T_cam_rig_guess`` (the rig mounting's design pose, or the home stop's pose moved by
    the slide) each board is looked for only inside its predicted outline (the printed area
    projected through ``camera``, grown by ``margin_px``); the rest of the image is filled with
    the board's white level. The rig's plates meet, so another plate's squares can lie one
    square beyond a board's border, where a detector may take a wrong sub-grid. The boards'
    sizes are the rig model's, so the "board is larger" check is off here.
    """
    import cv2

    from ulscal.calib.detect import detect_corners
    from ulscal.calib.extrinsics import estimate_pose
    from ulscal.geometry.transforms import apply_points

    path = Path(path)
    img = np.asarray(image)
    X, Q = [], []
    for tp in rig_model.targets:
        view = img
        if T_cam_rig_guess is not None:
            c = tp.extent_rig()
            t = np.linspace(0.0, 1.0, 17)[:-1, None]
            outline = np.vstack([c[k] + t * (c[(k + 1) % 4] - c[k]) for k in range(4)])
            q, ok = camera.project(apply_points(np.asarray(T_cam_rig_guess, dtype=float), outline))
            if np.all(ok):
                mask = np.zeros(img.shape[:2], np.uint8)
                cv2.fillPoly(mask, [np.round(q).astype(np.int32)], 1)
                k = int(2 * margin_px + 1)
                mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))).astype(bool)
                if mask.any():
                    white = np.percentile(img[mask], 90)
                    view = np.where(mask, img, np.asarray(white, dtype=img.dtype))
        d = detect_corners(view, tp.target, name=f"{path.name} ({tp.name})", path=str(path), size_check=False)
        X.append(tp.corners_rig()[d.ids])
        Q.append(d.corners_px)
    X, Q = np.vstack(X), np.vstack(Q)
    pose = estimate_pose(X, Q, camera, what=str(path))
    return (pose, X, Q) if with_corners else pose


# ----------------------------------------------------------------------------- the station's steps
@dataclass(frozen=True, eq=False)
class _RigHome:
    """The rig's laser-off/on pair at its home (mounting) stop and the rig's design pose in the camera."""

    off_path: Path
    on_path: Path
    off: np.ndarray
    on: np.ndarray
    T_cam_rig_design: np.ndarray


def _station_inputs(images: Path, device: str, rig: str | None
                    ) -> tuple[dict[str, Any], DeviceProfile, JigModel, ChessboardTarget | CharucoTarget]:
    """``station.json`` of the folder ``images``, the device, the rig model and the board target.

    Returns
    -------
    meta : dict
    dev : DeviceProfile
    rig_model : the calibration rig (`ulscal.jigs.models.load_jig`)
    target : the board target of the intrinsics views

    Raises
    ------
    CalibrationError
        ``station.json`` missing, not JSON, of another schema, or a bad ``board_target``.
    """
    from ulscal.jigs.models import load_jig
    from ulscal.jigs.targets import TargetSpecError, parse_target
    from ulscal.scanner.device import load_device

    meta_path = images / "station.json"
    if not meta_path.exists():
        raise CalibrationError(f"{meta_path}: missing: a station folder holds station.json, boards/, rig/ and head/ "
                               "(see `ulscal calibrate station --help`)")
    meta = read_json_object(meta_path, CalibrationError, "station description")
    if meta.get("schema") != STATION_SCHEMA:
        raise CalibrationError(f"{meta_path}: schema is {meta.get('schema')!r}, expected {STATION_SCHEMA!r}")
    dev = load_device(device)
    rig_model = load_jig(rig or meta.get("rig") or f"calibration_rig_{dev.name}")
    try:
        target = parse_target(meta.get("board_target", "chessboard:9x6:30mm"), what="board_target")
    except TargetSpecError as e:
        raise CalibrationError(f"{meta_path}: {e}") from None
    return meta, dev, rig_model, target


def _station_intrinsics(images: Path, target: ChessboardTarget | CharucoTarget, rig_model: JigModel, dev: DeviceProfile,
                        progress: bool, checks: list[Any], thresholds: Thresholds
                        ) -> tuple[FolderDetection, dict[str, str], IntrinsicsResult, _RigHome, IntrinsicsVerdict]:
    """Step 1: the intrinsics from the board views and the rig's home view, with their checks.

    A first calibration on the distinct board views (copies of one pose are one view) gives the
    camera that finds the rig's corners; the rig's home view then joins the board views. It goes
    first, so that the held-out views (the last ones) stay board views.

    Returns
    -------
    det : the board folder's detections (`detect_folder`)
    rejected : dict
        Board image → reason (detection failures and duplicate views).
    intr : IntrinsicsResult
    home : _RigHome

    Raises
    ------
    CalibrationError
        Fewer than 3 distinct board views, or a failing detection / calibration.
    """
    from ulscal.calib.detect import detect_folder, duplicate_views, load_image
    from ulscal.calib.intrinsics import calibrate_intrinsics
    from ulscal.geometry.transforms import invert

    det = detect_folder(images / "boards", target, progress=progress)
    dup = duplicate_views(det.detections)                 # copies of one pose are one view
    ds = [d for d in det.detections if d.file not in dup]
    rej = {**det.rejected, **{f: (f"duplicate_view: the same board pose as {first} (its corners within 0.5 px): a "
                                  "copy or a retake without moving adds no geometry") for f, first in dup.items()}}
    if len(ds) < 3:
        raise CalibrationError(f"{images / 'boards'}: {len(ds)} usable distinct board views "
                               f"(rejected: {rej}); the station needs at least 3, better 10–20")
    hold = max(2, len(ds) // 5)
    intr0 = calibrate_intrinsics([d.object_points for d in ds], [d.corners_px for d in ds], ds[0].image_size,
                                 names=[d.file for d in ds], holdout=hold)
    # The rig's home view joins them: its two perpendicular plates (a non-planar target) fix the
    # principal point and the focal length better than planar views alone.
    off_path, on_path = images / "rig" / "laser_off.png", images / "rig" / "laser_on.png"
    home = _RigHome(off_path, on_path, load_image(off_path), load_image(on_path),
                    invert(np.asarray(rig_model.mount["T_rig_head"]) @ dev.T_head_cam_design))
    _, X0, Q0 = rig_pose_from_image(home.off, off_path, rig_model, intr0.camera, home.T_cam_rig_design,
                                    with_corners=True)
    rig_view = f"rig/{off_path.name}"
    intr = calibrate_intrinsics([X0] + [d.object_points for d in ds], [Q0] + [d.corners_px for d in ds],
                                ds[0].image_size, names=[rig_view] + [d.file for d in ds], holdout=hold,
                                camera_guess=intr0.camera)
    cam = intr.camera
    _check(checks, "intrinsics RMS", intr.rms_px, thresholds.rms_px_max, unit="px")
    if intr.holdout is not None:
        _check(checks, "intrinsics held-out RMS", intr.holdout.holdout_rms_px, thresholds.holdout_rms_px_max, unit="px")
    _check(checks, "corner coverage", intr.coverage, thresholds.coverage_min, kind="min")
    _check(checks, "focal length σ/f", max(intr.sigma_of("fx_px") / cam.fx_px, intr.sigma_of("fy_px") / cam.fy_px),
           thresholds.focal_sigma_rel_max)
    from ulscal.calib.verdict import VERDICTS, intrinsics_verdict

    verdict = intrinsics_verdict(intr, thresholds.intrinsics_thresholds())
    checks.append({"check": "intrinsics verdict", "value": float(VERDICTS.index(verdict.verdict)),
                   "limit": float(VERDICTS.index("WARN")), "kind": "max", "unit": "", "pass": verdict.passed,
                   "verdict": verdict.verdict, "reasons": list(verdict.reasons)})
    return det, rej, intr, home, verdict


def _station_laser_plane(images: Path, meta: dict[str, Any], rig_model: JigModel, home: _RigHome, intr: IntrinsicsResult,
                         checks: list[Any], thresholds: Thresholds) -> tuple[PoseEstimate, np.ndarray, LaserPlane]:
    """Steps 2 and 3: the camera pose in the rig (hence ``T_head_cam``), then the laser plane from
    every rig stop (the first is the mounting position), with their checks.

    Returns
    -------
    pose : PoseEstimate
        ``T_cam_rig`` at the home stop.
    T_head_cam : ndarray, shape (4, 4)
    lp : the laser plane (`calibrate_laser_plane_stops`)
    """
    from ulscal.calib.detect import load_image
    from ulscal.calib.laser_plane import RigStop, calibrate_laser_plane_stops, slide_axis_rig
    from ulscal.geometry.transforms import invert

    cam = intr.camera
    pose, X0, Q0 = rig_pose_from_image(home.off, home.off_path, rig_model, cam, home.T_cam_rig_design,
                                       with_corners=True)
    T_rig_cam = invert(pose.T_cam_obj)
    T_head_cam = invert(np.asarray(rig_model.mount["T_rig_head"])) @ T_rig_cam
    _check(checks, "rig pose RMS", pose.rms_px, thresholds.rig_pose_rms_px_max, unit="px")

    stops = [RigStop(home.on, home.off, pose, (str(home.on_path), str(home.off_path)), X0, Q0)]
    for st in meta.get("rig_stops", [])[1:]:
        p_off, p_on = images / "rig" / st["laser_off"], images / "rig" / st["laser_on"]
        im_off, im_on = load_image(p_off), load_image(p_on)
        T_guess = pose.T_cam_obj.copy()            # the rig slid by slide_m along its axis
        T_guess[:3, 3] += T_guess[:3, :3] @ (float(st.get("slide_m", 0.0)) * slide_axis_rig(rig_model.targets))
        pose_k, Xk, Qk = rig_pose_from_image(im_off, p_off, rig_model, cam, T_guess, with_corners=True)
        stops.append(RigStop(im_on, im_off, pose_k, (str(p_on), str(p_off)), Xk, Qk))
    if len(stops) > 1:
        _check(checks, "rig pose RMS, worst stop", max(st.rig_pose.rms_px for st in stops),
               thresholds.rig_pose_rms_px_max, unit="px")
    lp = calibrate_laser_plane_stops(stops, cam, rig_model.targets, intrinsics=intr)
    _check(checks, "laser plane RMS", lp.rms_m, thresholds.plane_rms_m_max, unit="m")
    _check(checks, "laser plane normal σ", np.degrees(lp.normal_sigma_rad), thresholds.plane_normal_sigma_deg_max, unit="deg")
    _check(checks, "laser plane offset σ", lp.offset_sigma_m, thresholds.plane_offset_sigma_m_max, unit="m")
    return pose, T_head_cam, lp


def _station_head(images: Path, head_meta: dict[str, Any] | None, dev: DeviceProfile, T_head_cam: np.ndarray,
                  cam: CameraModel, checks: list[Any], thresholds: Thresholds) -> HeadCalibration | None:
    """Step 4: the head geometry from the head scan (through the camera port, in air), with its
    checks; None without a ``head_scan`` in ``station.json``. A frame whose board is not found
    goes in as not found (`calibrate_head` lists it as rejected)."""
    from ulscal.calib.detect import detect_corners, load_image
    from ulscal.calib.head import HeadObservation, calibrate_head, load_head_fixture

    if not head_meta:
        return None
    fixture = load_head_fixture(head_meta["fixture"])
    obs = []
    for fr in head_meta["frames"]:
        p = images / "head" / fr["file"]
        try:
            d = detect_corners(load_image(p), fixture.target, name=p.name, path=str(p))
            corners = np.full((len(fixture.target.corners_board()), 2), 0.0)
            vis = np.zeros(len(corners), dtype=bool)
            corners[d.ids] = d.corners_px
            vis[d.ids] = True
        except CalibrationError:
            corners, vis = None, None
        obs.append(HeadObservation(int(fr["step"]), int(fr["direction"]), corners, vis, p.name))
    port = dev.camera_port_model(1.0)
    head_res = calibrate_head(dev, fixture, obs, T_head_cam=T_head_cam, camera=cam, port=port)
    hd = head_res.to_dict()
    _check(checks, "head scan RMS", float(hd.get("rms_m", 0.0)), thresholds.head_rms_m_max, unit="m")
    _check(checks, "gear backlash", float(hd.get("backlash_deg", 0.0)) * 60.0, thresholds.backlash_arcmin_max, unit="arcmin")
    return head_res


def _station_document(intr: IntrinsicsResult, lp: LaserPlane, head_res: HeadCalibration | None, pose: PoseEstimate,
                      T_head_cam: np.ndarray, dev: DeviceProfile, serial: str, target: ChessboardTarget | CharucoTarget,
                      rejected: dict[str, Any], command_line: Sequence[str] | None,
                      checks: list[Any]) -> tuple[dict[str, Any], bool, dict[str, Any]]:
    """Step 5: the calibration document of the station run, with its verdict (not yet validated).

    Returns
    -------
    doc : dict
    passed : bool
        Every check passed.
    figures : dict
        The station's figures (also in ``doc["provenance"]["figures"]``).
    """
    from ulscal.calib.calfile import calibration_from_intrinsics

    laser_section = {"frame": "cam", "normal": lp.normal_cam.tolist(), "offset_m": lp.offset_cam_m,
                     "sigma_normal_rad": lp.normal_sigma_rad, "sigma_offset_m": lp.offset_sigma_m,
                     "rms_m": lp.rms_m, "n_points": lp.n_points}
    cal = calibration_from_intrinsics(intr, serial_number=serial, device=dev, target=target.to_dict(),
                                      images_rejected=rejected, command_line=command_line,
                                      laser_plane=laser_section)
    doc = cal.to_dict()
    doc["T_head_cam"] = {"source": "calibration:station", "matrix": T_head_cam.tolist()}
    if head_res is not None:
        hd = head_res.to_dict()
        doc["head"] = {"source": "calibration:station", "axis_body": list(hd["axis_body"]),
                       "axis_point_body_m": list(hd["axis_point_body_m"]), "zero_offset_deg": float(hd["zero_offset_deg"]),
                       "T_body_head0": np.asarray(dev.head.T_body_head0).tolist()}
        doc["stepper"]["backlash_arcmin"] = float(hd["backlash_deg"]) * 60.0
        doc["stepper"]["source"] = "calibration:station (backlash); device_profile (constants)"
    passed = all(c["pass"] for c in checks)
    figures = {"intrinsics_rms_px": intr.rms_px, "rig_pose_rms_px": pose.rms_px,
               "laser_plane_normal_sigma_deg": float(np.degrees(lp.normal_sigma_rad)),
               "laser_plane_offset_sigma_m": lp.offset_sigma_m, "laser_plane_rms_m": lp.rms_m}
    doc["provenance"]["figures"].update(figures)
    doc["provenance"]["verdict"] = "PASS" if passed else "FAIL"
    doc["provenance"]["checks"] = checks
    doc["provenance"]["notes"] = list(doc["provenance"].get("notes", [])) + [
        f"station verdict: {'PASS' if passed else 'FAIL'} ({sum(c['pass'] for c in checks)}/{len(checks)} checks)"]
    return doc, passed, figures


# ----------------------------------------------------------------------------- the station
def run_station(images_dir: StrPath, out_path: StrPath, *, device: str, rig: str | None = None,
                report_dir: StrPath | None = None,
                thresholds: Thresholds | None = None, serial: str | None = None, progress: bool = True,
                command_line: Sequence[str] | None = None) -> StationResult:
    """Run the whole station (see the module docstring); returns the result with the verdict.

    Raises
    ------
    CalibrationError
        Missing or bad input (names the file and what to do); no calibration file is written.
    """
    from ulscal.calib.calfile import Calibration, validate_calibration, write_calibration

    t0 = time.perf_counter()
    thresholds = thresholds or Thresholds()
    images = Path(images_dir)
    meta, dev, rig_model, target = _station_inputs(images, device, rig)
    serial = serial or meta.get("serial_number") or dev.serial_number
    checks: list[Any] = []
    det, rej, intr, home, verdict = _station_intrinsics(images, target, rig_model, dev, progress, checks, thresholds)
    pose, T_head_cam, lp = _station_laser_plane(images, meta, rig_model, home, intr, checks, thresholds)
    head_res = _station_head(images, meta.get("head_scan"), dev, T_head_cam, intr.camera, checks, thresholds)
    doc, passed, figures = _station_document(intr, lp, head_res, pose, T_head_cam, dev, serial, target, rej,
                                             command_line, checks)
    doc["provenance"]["intrinsics_verdict"] = verdict.verdict
    doc["provenance"]["intrinsics_reasons"] = list(verdict.reasons)
    from ulscal.calib.uncertainty import stripe_point_uncertainty

    points = stripe_point_uncertainty(intr, lp)
    validate_calibration(doc, require_checksum=False)
    cal = Calibration(doc)
    write_calibration(out_path, cal)
    res = StationResult(cal, checks, passed, figures, seconds=time.perf_counter() - t0, intrinsics_verdict=verdict,
                        point_uncertainty=points)
    res.figures["point_uncertainty"] = [pt.summary() for pt in points]
    res.figures["head"] = head_res.to_dict() if head_res is not None else None
    res.figures["laser_plane"] = lp.to_dict(T_head_cam)
    res.figures["T_head_cam"] = T_head_cam.tolist()
    if report_dir is not None:
        from ulscal.calib.station_report import write_station_report

        views = {d.file: Path(d.path) for d in det.detections if d.path}    # the diagnostics' per-image views
        views[f"rig/{home.off_path.name}"] = home.off_path
        res.report_dir = write_station_report(report_dir, intr, rej, lp, head_res, checks, passed, res, images=views)
    return res


def station_report_files() -> tuple[str, ...]:
    """The files `run_station` writes into its ``report_dir`` (fnmatch patterns), for
    `ulscal.io.files.refuse_overwriting_inputs`."""
    from ulscal.calib.report import INTRINSICS_REPORT_FILES

    return (*INTRINSICS_REPORT_FILES, "station.json", "laser_plane_residuals.png", "point_uncertainty_*.png")
