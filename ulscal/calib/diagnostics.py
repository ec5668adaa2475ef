r"""Diagnostics of an intrinsics calibration: where the residuals are, where the boards were, which views matter.

The numbers behind the report's "Diagnostics" section (`ulscal.calib.report`); the report only
draws them. For an `IntrinsicsResult`:

* **residuals by image region** (`region_residuals`): the cells of the coverage grid
  (`ulscal.calib.intrinsics.grid_cells`, 10 columns by default), per cell the number of
  corners, their RMS residual ``sqrt(mean |e|²)`` and their mean residual vector (px). A cell
  whose mean vector is not small against its RMS shows a systematic error the model does not
  describe (unmodelled distortion, a board that is not flat), not noise;
* **board poses** (`board_poses`): every used view's board in the camera frame
  (``T_cam_board``), its outline, its distance and its tilt against the optical axis, and the
  camera's frustum (`camera_frustum`) to draw them with;
* **leave-one-out** (`leave_one_out`): the calibration redone without each view in turn —
  with the library's own estimator, `calibrate_intrinsics`, and the same model; no outlier
  rejection (the outliers are already out) and no held-out split — and how much that moves
  ``fx, fy, cx, cy`` and every distortion term, and the **projection at the four image
  corners**: each corner pixel back-projected with the full calibration, re-projected with the
  one without the view, ``|Δq|`` in px (the point is fixed in the camera frame, so the figure
  does not depend on its distance). Views are ranked by the largest corner shift: the view
  whose removal moves the image corners most is the one the result leans on most. The left-out
  view also gets a pose-only refit (``cv2.solvePnP``) with the intrinsics that did not see it:
  its RMS is a cross-validation figure.

  This is a true leave-one-out, not a first-order influence approximation. A planar target is
  recalibrated from scratch (as `calibrate_intrinsics` calibrates it: OpenCV's own
  initialisation); a non-planar view (the station's rig view) needs an initial guess, and then
  every recalibration starts from the full solution. On the real 25-view 9 × 6 set (640 × 512 px)
  the 25 recalibrations take 1.1–1.8 s (one OpenCV thread, a shared 2-core machine); starting
  them from the full solution gives the same parameters to 1e-6 px and saves 10–30 %, so no
  approximation is needed. tests/test_calib_diagnostics.py checks every figure against
  ``cv2.calibrateCamera`` run without the view.

  The corner shift is dominated by extrapolation where the views leave the image's corners
  empty: a view that alone reaches a corner moves it most when left out, even with perfect
  corners (a weakly constrained corner, not a bad view); the Δ/σ of each parameter
  (``delta_sigma``) tells the two apart.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ulscal.calib.errors import CalibrationError
from ulscal.calib.intrinsics import (MIN_VIEWS, calibrate_intrinsics, coverage_grid_shape, grid_cells,
                                     is_planar_target, reprojection_residuals)

__all__ = ["RegionResiduals", "BoardPose", "LeaveOneOutView", "LeaveOneOut", "IntrinsicsDiagnostics",
           "region_residuals", "board_poses", "camera_frustum", "image_corners_px", "leave_one_out",
           "intrinsics_diagnostics", "LOO_STARTS"]

#: Where the leave-one-out recalibrations start: ``"auto"`` (from scratch for a planar target,
#: else from the full solution), ``"scratch"`` or ``"full"``.
LOO_STARTS = ("auto", "scratch", "full")


def _finite_or_none(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# ------------------------------------------------------------------------------ regions
@dataclass(frozen=True)
class RegionResiduals:
    """Residuals of the used corners per cell of a grid over the image (`region_residuals`).

    Attributes
    ----------
    grid : (int, int)
        ``(cols, rows)``.
    image_size : (int, int)
        ``(width_px, height_px)``.
    u_edges_px : ndarray, shape (cols + 1,)
        Cell borders along u, px (the image spans −0.5 … W − 0.5).
    v_edges_px : ndarray, shape (rows + 1,)
    counts : ndarray of int, shape (rows, cols)
        Corners per cell.
    rms_px : ndarray, shape (rows, cols)
        ``sqrt(mean |e|²)`` of the cell's residuals ``e = observed − projected``, px; NaN in an
        empty cell.
    mean_px : ndarray, shape (rows, cols, 2)
        Mean residual vector ``(du, dv)`` of the cell, px; NaN in an empty cell.
    """

    grid: tuple
    image_size: tuple
    u_edges_px: np.ndarray
    v_edges_px: np.ndarray
    counts: np.ndarray
    rms_px: np.ndarray
    mean_px: np.ndarray

    def worst_cells(self, n: int = 5) -> list[dict]:
        """The ``n`` cells with the largest RMS, largest first: ``{"row", "col", "u_px", "v_px",
        "n_corners", "rms_px", "mean_du_px", "mean_dv_px"}`` (``u_px``, ``v_px``: the cell's span)."""
        filled = np.argwhere(self.counts > 0)
        order = sorted(filled.tolist(), key=lambda rc: -self.rms_px[rc[0], rc[1]])[: max(0, int(n))]
        return [{"row": j, "col": i, "u_px": [float(self.u_edges_px[i]), float(self.u_edges_px[i + 1])],
                 "v_px": [float(self.v_edges_px[j]), float(self.v_edges_px[j + 1])],
                 "n_corners": int(self.counts[j, i]), "rms_px": float(self.rms_px[j, i]),
                 "mean_du_px": float(self.mean_px[j, i, 0]), "mean_dv_px": float(self.mean_px[j, i, 1])}
                for j, i in order]

    def summary(self) -> dict:
        """JSON-able: the grid, the per-cell counts, RMS and mean vectors (None in empty cells)."""
        nz = self.counts > 0
        return {"grid_cells": list(self.grid), "u_edges_px": self.u_edges_px.tolist(),
                "v_edges_px": self.v_edges_px.tolist(), "counts": self.counts.tolist(),
                "rms_px": [[_finite_or_none(x) for x in row] for row in self.rms_px],
                "mean_du_px": [[_finite_or_none(x) for x in row] for row in self.mean_px[..., 0]],
                "mean_dv_px": [[_finite_or_none(x) for x in row] for row in self.mean_px[..., 1]],
                "max_cell_rms_px": float(np.max(self.rms_px[nz])) if nz.any() else None,
                "median_cell_rms_px": float(np.median(self.rms_px[nz])) if nz.any() else None,
                "worst_cells": self.worst_cells()}


def region_residuals(result, grid=None) -> RegionResiduals:
    """RMS and mean residual of the used corners per cell of a grid over the image.

    Parameters
    ----------
    result : IntrinsicsResult
        ``image_points`` and ``residuals_px`` of the used views, ``image_size``.
    grid : (cols, rows), optional
        Default: the result's coverage grid (``coverage_grid.shape``), else
        `coverage_grid_shape`'s default.

    Returns
    -------
    RegionResiduals
    """
    size = tuple(int(s) for s in result.image_size)
    if grid is None and getattr(result, "coverage_grid", None) is not None:
        grid = result.coverage_grid.shape[::-1]
    gc, gr = coverage_grid_shape(size, grid)
    if gc < 1 or gr < 1:
        raise ValueError(f"grid must be two positive integers (cols, rows); got {grid!r}")
    q = np.concatenate([np.asarray(result.image_points[n], dtype=np.float64).reshape(-1, 2) for n in result.views])
    e = np.concatenate([np.asarray(result.residuals_px[n], dtype=np.float64).reshape(-1, 2) for n in result.views])
    iv, iu, ok = grid_cells(q, size, (gc, gr))
    iv, iu, e = iv[ok], iu[ok], e[ok]
    counts = np.zeros((gr, gc), dtype=np.int64)
    sq = np.zeros((gr, gc))
    s = np.zeros((gr, gc, 2))
    np.add.at(counts, (iv, iu), 1)
    np.add.at(sq, (iv, iu), np.sum(e * e, axis=1))
    np.add.at(s, (iv, iu), e)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.where(counts > 0, np.sqrt(sq / counts), np.nan)
        mean = np.where(counts[..., None] > 0, s / counts[..., None], np.nan)
    W, H = size
    return RegionResiduals((gc, gr), size, np.arange(gc + 1) * W / gc - 0.5, np.arange(gr + 1) * H / gr - 0.5,
                           counts, rms, mean)


# ------------------------------------------------------------------------------ board poses
@dataclass(frozen=True)
class BoardPose:
    """One used view's board in the camera frame (`board_poses`).

    Attributes
    ----------
    view : str
    T_cam_board : ndarray, shape (4, 4)
        Board frame → camera frame (the calibration's pose of the view).
    points_cam_m : ndarray, shape (N, 3)
        The view's corners in the camera frame, m.
    outline_cam_m : ndarray, shape (5, 3) or None
        The closed rectangle spanned by the corners in the board plane (the detected corners'
        extent, not the board's paper edge), camera frame, m; None for a non-planar target.
    centre_cam_m : ndarray, shape (3,)
        Mean of the corners, camera frame, m.
    distance_m : float
        ``|centre_cam_m|``, m.
    tilt_deg : float
        Angle between the board normal and the optical axis, degrees (0: facing the camera).
    """

    view: str
    T_cam_board: np.ndarray
    points_cam_m: np.ndarray = field(repr=False)
    outline_cam_m: np.ndarray | None
    centre_cam_m: np.ndarray
    distance_m: float
    tilt_deg: float

    def summary(self) -> dict:
        return {"view": self.view, "distance_m": self.distance_m, "tilt_deg": self.tilt_deg,
                "centre_cam_m": self.centre_cam_m.tolist(), "T_cam_board": self.T_cam_board.tolist()}


def board_poses(result) -> list[BoardPose]:
    """Every used view's board in the camera frame, in the order of ``result.views``.

    Parameters
    ----------
    result : IntrinsicsResult
        ``T_cam_board`` and ``object_points`` (board frame, m) of the used views.

    Returns
    -------
    list of BoardPose
    """
    out = []
    for n in result.views:
        T = np.asarray(result.T_cam_board[n], dtype=np.float64)
        o = np.asarray(result.object_points[n], dtype=np.float64).reshape(-1, 3)
        p = o @ T[:3, :3].T + T[:3, 3]
        outline = None
        if is_planar_target([o]):
            (x0, y0), (x1, y1) = o[:, :2].min(axis=0), o[:, :2].max(axis=0)
            rect = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0], [x0, y0, 0.0]])
            outline = rect @ T[:3, :3].T + T[:3, 3]
        c = p.mean(axis=0)
        tilt = math.degrees(math.acos(min(1.0, abs(float(T[2, 2])))))
        out.append(BoardPose(n, T, p, outline, c, float(np.linalg.norm(c)), tilt))
    return out


def image_corners_px(image_size) -> np.ndarray:
    """The four outermost pixel centres ``(0, 0), (W−1, 0), (0, H−1), (W−1, H−1)``, shape (4, 2):
    top left, top right, bottom left, bottom right."""
    W, H = (int(s) for s in image_size)
    return np.array([[0.0, 0.0], [W - 1.0, 0.0], [0.0, H - 1.0], [W - 1.0, H - 1.0]])


def camera_frustum(camera, depth_m: float) -> np.ndarray:
    """The camera's field of view as a pyramid to ``depth_m``: apex and the four image corners'
    rays at that depth (z), camera frame, m.

    Parameters
    ----------
    camera : CameraModel
    depth_m : float
        > 0.

    Returns
    -------
    ndarray, shape (5, 3)
        ``[apex (0, 0, 0), top left, top right, bottom right, bottom left]`` (a corner outside the
        distortion model's domain falls back to the pinhole ray).
    """
    if not (math.isfinite(depth_m) and depth_m > 0):
        raise ValueError(f"depth_m must be a positive finite number; got {depth_m!r}")
    q = image_corners_px((camera.width_px, camera.height_px))[[0, 1, 3, 2]]
    x_n, ok = camera.pixel_to_normalized(q)
    pin = np.column_stack([(q[:, 0] - camera.cx_px) / camera.fx_px, (q[:, 1] - camera.cy_px) / camera.fy_px])
    x_n = np.where(ok[:, None], x_n, pin)
    return np.vstack([np.zeros(3), np.column_stack([x_n * depth_m, np.full(4, depth_m)])])


# ------------------------------------------------------------------------------ leave-one-out
@dataclass(frozen=True)
class LeaveOneOutView:
    """The calibration without one view (`leave_one_out`).

    Attributes
    ----------
    view : str
        The view left out.
    params : ndarray, shape (P,)
        Intrinsics without it, in ``param_names`` order (NaN if the recalibration failed).
    delta : ndarray, shape (P,)
        ``params − full params`` (px for ``*_px``, dimensionless for distortion terms).
    delta_sigma : ndarray, shape (P,)
        ``delta / σ`` of the full calibration; NaN for fixed terms.
    corner_shift_px : ndarray, shape (4,)
        ``|Δq|`` at the image corners (top left, top right, bottom left, bottom right), px: each
        corner pixel back-projected with the full calibration and re-projected without the view.
    left_out_rms_px : float
        RMS of the left-out view after a pose-only refit with the intrinsics that did not see it, px.
    why : str
        Why there is no figure ("" when there is).
    """

    view: str
    params: np.ndarray
    delta: np.ndarray
    delta_sigma: np.ndarray
    corner_shift_px: np.ndarray
    left_out_rms_px: float
    why: str = ""

    @property
    def max_corner_shift_px(self) -> float:
        """The largest of ``corner_shift_px`` (NaN without a figure)."""
        s = self.corner_shift_px[np.isfinite(self.corner_shift_px)]
        return float(s.max()) if s.size else float("nan")


@dataclass(frozen=True)
class LeaveOneOut:
    """Leave-one-out of an intrinsics calibration (`leave_one_out`).

    Attributes
    ----------
    param_names : tuple of str
        As in `IntrinsicsResult`.
    views : tuple of LeaveOneOutView
        One per used view, in the order of ``result.views``.
    ranking : tuple of str
        The views by decreasing ``max_corner_shift_px`` (the most influential first); views
        without a figure last.
    corners_px : ndarray, shape (4, 2)
        The image corners the shift is measured at (`image_corners_px`).
    start : str
        ``"scratch"`` (OpenCV's own initialisation, as the main calibration) or ``"full"`` (each
        recalibration starts from the full solution).
    seconds : float
        Wall time of the recalibrations, s.
    why : str
        Why there is no leave-one-out at all ("" when there is: too few views).
    """

    param_names: tuple
    views: tuple
    ranking: tuple
    corners_px: np.ndarray
    start: str
    seconds: float
    why: str = ""

    def of(self, view: str) -> LeaveOneOutView:
        for v in self.views:
            if v.view == view:
                return v
        raise KeyError(view)

    def delta_of(self, view: str, name: str) -> float:
        """The change of parameter ``name`` when ``view`` is left out."""
        return float(self.of(view).delta[list(self.param_names).index(name)])

    @property
    def method(self) -> str:
        how = ("from scratch (OpenCV's own initialisation, as the main calibration)" if self.start == "scratch"
               else "from the full solution")
        return (f"true leave-one-out: calibrate_intrinsics without each view, the same model, no outlier rejection, "
                f"no held-out split, started {how}")

    def summary(self) -> dict:
        names = list(self.param_names)
        return {"method": self.method, "start": self.start, "seconds": self.seconds, "why": self.why or None,
                "ranking": list(self.ranking), "corners_px": self.corners_px.tolist(),
                "ranked_by": "max_corner_shift_px",
                "views": [{"view": v.view, "why": v.why or None,
                           "delta": {n: _finite_or_none(d) for n, d in zip(names, v.delta)},
                           "delta_over_sigma": {n: _finite_or_none(d) for n, d in zip(names, v.delta_sigma)},
                           "corner_shift_px": [_finite_or_none(s) for s in v.corner_shift_px],
                           "max_corner_shift_px": _finite_or_none(v.max_corner_shift_px),
                           "left_out_rms_px": _finite_or_none(v.left_out_rms_px)} for v in self.views]}


def _left_out_rms(obj, img, K, dist) -> float:
    import cv2

    ok, rv, tv = cv2.solvePnP(obj.reshape(-1, 1, 3), img.reshape(-1, 1, 2), K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        return float("nan")
    e = reprojection_residuals(obj, img, rv, tv, K, dist)
    return math.sqrt(float(np.mean(np.sum(e * e, axis=1))))


def leave_one_out(result, *, start: str = "auto") -> LeaveOneOut:
    """Recalibrate without each used view in turn (module docstring).

    Parameters
    ----------
    result : IntrinsicsResult
        The full calibration: its views, model, parameters and σ.
    start : {"auto", "scratch", "full"}
        ``"auto"``: from scratch for a planar target (as `calibrate_intrinsics` ran), from the
        full solution when a view is non-planar (OpenCV needs a guess then).

    Returns
    -------
    LeaveOneOut
        With ``why`` and no views when fewer than ``MIN_VIEWS + 1`` views were used; a view
        whose recalibration fails gets NaN figures and its ``why``.
    """
    from ulscal.calib.uncertainty import project_normalized_params

    if start not in LOO_STARTS:
        raise ValueError(f"start must be one of {', '.join(LOO_STARTS)}; got {start!r}")
    names = list(result.views)
    objs = [np.asarray(result.object_points[n], dtype=np.float64) for n in names]
    imgs = [np.asarray(result.image_points[n], dtype=np.float64) for n in names]
    if start == "auto":
        start = "scratch" if is_planar_target(objs) else "full"
    corners = image_corners_px(result.image_size)
    pnames = tuple(result.param_names)
    if len(names) < MIN_VIEWS + 1:
        return LeaveOneOut(pnames, (), (), corners, start, 0.0,
                           f"{len(names)} views used: leaving one out leaves fewer than {MIN_VIEWS}")
    full = np.asarray(result.params, dtype=np.float64)
    sig = np.asarray(result.sigma, dtype=np.float64)
    free = np.array([n in result.free for n in pnames])
    x_n, ok_c = result.camera.pixel_to_normalized(corners)
    guess = result.camera if start == "full" else None
    t0 = time.perf_counter()
    views = []
    for k, n in enumerate(names):
        keep = [i for i in range(len(names)) if i != k]
        try:
            r = calibrate_intrinsics([objs[i] for i in keep], [imgs[i] for i in keep], result.image_size,
                                     names=[names[i] for i in keep], model=result.model, outlier_rule=None,
                                     holdout=None, camera_guess=guess, n_worst=0)
        except CalibrationError as e:
            nanv = np.full(len(pnames), np.nan)
            views.append(LeaveOneOutView(n, nanv, nanv, np.full(4, np.nan), float("nan"), str(e)))
            continue
        p = np.asarray(r.params, dtype=np.float64)
        d = p - full
        with np.errstate(divide="ignore", invalid="ignore"):
            ds = np.where(free & (sig > 0), d / sig, np.nan)
        q = project_normalized_params(p, pnames, x_n)
        shift = np.where(ok_c, np.hypot(*(q - corners).T), np.nan)
        K, dist = r.camera.to_opencv()
        views.append(LeaveOneOutView(n, p, d, ds, shift, _left_out_rms(objs[k], imgs[k], K, dist)))
    seconds = time.perf_counter() - t0
    key = [(-v.max_corner_shift_px if math.isfinite(v.max_corner_shift_px) else math.inf, i)
           for i, v in enumerate(views)]
    ranking = tuple(views[i].view for _, i in sorted(key))
    return LeaveOneOut(pnames, tuple(views), ranking, corners, start, seconds)


# ------------------------------------------------------------------------------ all of them
@dataclass(frozen=True)
class IntrinsicsDiagnostics:
    """Every diagnostic of an intrinsics calibration (`intrinsics_diagnostics`).

    Attributes
    ----------
    regions : RegionResiduals
    poses : tuple of BoardPose
    leave_one_out : LeaveOneOut or None
        None when not asked for.
    seconds : float
        Wall time of the whole computation, s.
    """

    regions: RegionResiduals
    poses: tuple
    leave_one_out: LeaveOneOut | None
    seconds: float

    def summary(self) -> dict:
        """JSON-able (the report's ``diagnostics`` section)."""
        return {"seconds": self.seconds, "regions": self.regions.summary(),
                "board_poses": [p.summary() for p in self.poses],
                "leave_one_out": self.leave_one_out.summary() if self.leave_one_out is not None else None}


def intrinsics_diagnostics(result, *, region_grid=None, with_leave_one_out: bool = True,
                           start: str = "auto") -> IntrinsicsDiagnostics:
    """`region_residuals`, `board_poses` and (``with_leave_one_out``) `leave_one_out` of ``result``."""
    t0 = time.perf_counter()
    regions = region_residuals(result, region_grid)
    poses = tuple(board_poses(result))
    loo = leave_one_out(result, start=start) if with_leave_one_out else None
    return IntrinsicsDiagnostics(regions, poses, loo, time.perf_counter() - t0)
