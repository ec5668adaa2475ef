"""Camera intrinsics from several views of a planar target (OpenCV), with honest figures.

`calibrate_intrinsics` runs ``cv2.calibrateCameraExtended`` on the corners of every view and
reports what a factory needs to trust the result:

* **true RMS** over all corners, ``sqrt(mean(|e|²))`` with ``e = q_observed − q_projected``
  (px), recomputed here with ``cv2.projectPoints`` from the returned parameters and compared
  with OpenCV's own return value (`IntrinsicsResult.rms_opencv_px`). Not the OpenCV
  tutorial's "mean error" ``Σ‖e‖/N`` per view, which is RMS/√N;
* per-view RMS, the worst single residuals (file, corner, px);
* the **standard deviation of every parameter**: OpenCV's ``stdDeviationsIntrinsics`` and an
  independent recomputation from the Jacobian of ``cv2.projectPoints``:
  ``Σ = s² (JᵀJ)⁻¹`` over intrinsics and all view poses (the poses eliminated by a Schur
  complement), ``s² = Σ|e|² / (2N − P)`` with N corners and P free parameters. The two agree
  to ~1e-5 (relative) on the real and the simulated sets, and on rendered views with known
  truth the normalised errors ``(estimate − truth) / σ`` have a standard deviation of 0.8–1.1
  with every one of 20 × 9 within 3σ (benchmarks/calib_uncertainty.py): the σ are honest as
  long as corner errors are independent. They cannot include systematic errors (a lens the
  model does not describe, a board that is not flat). The reported σ (`sigma`) is the
  Jacobian one; a note is added to the result if OpenCV's differs by more than 5 %;
* **outlier rejection** by a stated rule (`OutlierRule`): views whose RMS exceeds
  ``max(factor × median view RMS, floor_px)`` are dropped and the calibration redone, up to
  ``max_rounds`` times; the count and names are reported;
* a **held-out figure**: the held-out views (`holdout`: the last N views in the given order, a
  fraction of them, or their names) are left out of a second calibration, then each gets a
  pose-only refit with those intrinsics fixed (``cv2.solvePnP``, ``SOLVEPNP_ITERATIVE``); their
  RMS is the held-out RMS. The main result still uses every view that is not an outlier;
* **coverage**: the fraction of the cells of a grid over the image that hold at least one corner.

Distortion models (``model``): ``"k1k2"``, ``"k1k2p1p2"``, ``"k1k2p1p2k3"`` (default, the five
OpenCV terms) and ``"rational"`` (k1…k6, p1, p2). Coefficients are in OpenCV order
``(k1, k2, p1, p2, k3[, k4, k5, k6])``; fixed terms are zero and have σ = 0.

Minimum input (`MIN_VIEWS`): 3 views of at least `MIN_CORNERS_PER_VIEW` corners each, none of
them collinear. OpenCV calibrates from one view, but with 9 intrinsics plus 6 pose parameters
per view a single view leaves the principal point and k3 barely constrained and its σ
meaningless; three well-tilted views are the least that constrains the pinhole and the radial
terms independently.

OpenCV's default (Schur complement) engine sums per-view terms in parallel in an order that
depends on thread scheduling; the calibration runs with one OpenCV thread so that the same
input gives the same bits.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ulscal.calib.errors import CalibrationError
from ulscal.camera.pinhole import CameraModel

__all__ = [
    "MIN_VIEWS",
    "MIN_CORNERS_PER_VIEW",
    "MODELS",
    "OutlierRule",
    "HoldoutResult",
    "IntrinsicsResult",
    "calibrate_intrinsics",
    "corner_coverage",
    "coverage_grid_shape",
    "grid_cells",
    "is_planar_target",
    "reprojection_residuals",
]

MIN_VIEWS = 3
MIN_CORNERS_PER_VIEW = 6

_ALL_NAMES = ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def _flags(model: str) -> tuple[int, tuple, int]:
    """(OpenCV flags, free parameter names, number of distortion coefficients) of a model."""
    import cv2

    if model == "k1k2":
        return cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST, ("k1", "k2"), 5
    if model == "k1k2p1p2":
        return cv2.CALIB_FIX_K3, ("k1", "k2", "p1", "p2"), 5
    if model == "k1k2p1p2k3":
        return 0, ("k1", "k2", "p1", "p2", "k3"), 5
    if model == "rational":
        return cv2.CALIB_RATIONAL_MODEL, ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), 8
    raise CalibrationError(f"unknown distortion model {model!r}; use one of {', '.join(MODELS)}")


#: Distortion models and their free distortion terms.
MODELS = {
    "k1k2": ("k1", "k2"),
    "k1k2p1p2": ("k1", "k2", "p1", "p2"),
    "k1k2p1p2k3": ("k1", "k2", "p1", "p2", "k3"),
    "rational": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}


@dataclass(frozen=True)
class OutlierRule:
    """Views whose RMS exceeds ``max(factor × median view RMS, floor_px)`` are outliers.

    They are dropped all at once and the calibration redone, at most ``max_rounds`` times.
    Rejection never leaves fewer than `MIN_VIEWS` views nor drops more than
    ``max_fraction`` of them: then the input is inconsistent (wrong target size, views of
    several cameras) and a `CalibrationError` says so.
    """

    factor: float = 3.0
    floor_px: float = 0.1
    max_rounds: int = 3
    max_fraction: float = 0.5

    def threshold_px(self, view_rms_px) -> float:
        return max(self.factor * float(np.median(view_rms_px)), self.floor_px)

    def describe(self) -> str:
        return (f"views with RMS > max({self.factor:g} × median view RMS, {self.floor_px:g} px) are dropped and "
                f"the calibration redone (≤ {self.max_rounds} rounds, ≤ {self.max_fraction:.0%} of the views)")

    def to_dict(self) -> dict:
        return {"factor": self.factor, "floor_px": self.floor_px, "max_rounds": self.max_rounds,
                "max_fraction": self.max_fraction, "rule": self.describe()}


@dataclass(frozen=True)
class HoldoutResult:
    """Train / hold-out split: intrinsics from ``train``, pose-only refit of ``held_out``.

    Attributes
    ----------
    train, held_out : tuple of str
    train_rms_px : float
        RMS of the training calibration over its own corners.
    holdout_rms_px : float
        RMS over all held-out corners after a pose-only refit (intrinsics fixed).
    view_rms_px : dict str → float
        Per held-out view.
    camera : CameraModel
        The training calibration.
    """

    train: tuple
    held_out: tuple
    train_rms_px: float
    holdout_rms_px: float
    view_rms_px: dict
    camera: CameraModel

    def to_dict(self) -> dict:
        return {"train": list(self.train), "held_out": list(self.held_out), "train_rms_px": self.train_rms_px,
                "holdout_rms_px": self.holdout_rms_px, "view_rms_px": dict(self.view_rms_px),
                "refit": "pose only (cv2.solvePnP SOLVEPNP_ITERATIVE), intrinsics of the training calibration"}


@dataclass(frozen=True)
class IntrinsicsResult:
    """Result of `calibrate_intrinsics`.

    Attributes
    ----------
    camera : CameraModel
        The calibrated camera (distortion with 5 or 8 coefficients, OpenCV order).
    model : str
    image_size : (int, int)
        ``(width_px, height_px)``.
    param_names : tuple of str
        ``("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3"[, "k4", "k5", "k6"])``.
    params : ndarray, shape (P,)
        Values in ``param_names`` order.
    sigma : ndarray, shape (P,)
        Reported standard deviations (Jacobian, see the module docstring); 0 for fixed terms.
    sigma_opencv : ndarray, shape (P,)
        OpenCV's ``stdDeviationsIntrinsics`` in the same order.
    covariance : ndarray, shape (P, P)
        Covariance of ``params`` (zero rows/columns for fixed terms).
    free : tuple of str
        Names of the estimated parameters.
    rms_px : float
        True RMS over all corners of the used views (recomputed with cv2.projectPoints).
    rms_opencv_px : float
        OpenCV's return value for the same calibration.
    residual_sigma_px : float
        ``s = sqrt(Σ|e|² / (2N − P))``, the per-coordinate noise the σ are scaled with.
    views : tuple of str
        Names of the used views.
    view_rms_px : dict str → float
        Per used view.
    rejected : dict str → str
        Outlier views → reason.
    rejected_view_rms_px : dict str → float
        Outlier views → their RMS in the round that dropped them.
    rounds : list of dict
        One entry per calibration round (views, RMS, threshold, dropped).
    outlier_rule : OutlierRule or None
    object_points, image_points, residuals_px : dict str → ndarray
        Per used view: (N, 3) board points (m), (N, 2) observed pixels, (N, 2) residuals
        ``observed − projected`` (px).
    corner_ids : dict str → ndarray of int
        Per used view, the corner ids (indices of the target corners) if given, else 0..N-1.
    T_cam_board : dict str → ndarray (4, 4)
        Per used view, the estimated board pose.
    worst : list of dict
        The largest residuals: ``{"view", "corner", "residual_px", "u_px", "v_px", "du_px", "dv_px"}``.
    coverage : float
        Fraction of coverage-grid cells holding a corner of a used view.
    coverage_grid : ndarray of int, shape (rows, cols)
        Corners per cell.
    holdout : HoldoutResult or None
    notes : list of str
    """

    camera: CameraModel
    model: str
    image_size: tuple
    param_names: tuple
    params: np.ndarray
    sigma: np.ndarray
    sigma_opencv: np.ndarray
    covariance: np.ndarray
    free: tuple
    rms_px: float
    rms_opencv_px: float
    residual_sigma_px: float
    views: tuple
    view_rms_px: dict
    rejected: dict
    rejected_view_rms_px: dict
    rounds: list
    outlier_rule: OutlierRule | None
    object_points: dict = field(repr=False)
    image_points: dict = field(repr=False)
    residuals_px: dict = field(repr=False)
    corner_ids: dict = field(repr=False)
    T_cam_board: dict = field(repr=False)
    worst: list = field(repr=False)
    coverage: float = 0.0
    coverage_grid: np.ndarray = field(default=None, repr=False)
    holdout: HoldoutResult | None = None
    notes: list = field(default_factory=list)

    @property
    def n_views_used(self) -> int:
        return len(self.views)

    @property
    def n_corners(self) -> int:
        return int(sum(v.shape[0] for v in self.image_points.values()))

    @property
    def dist_names(self) -> tuple:
        return self.param_names[4:]

    def sigma_of(self, name: str) -> float:
        return float(self.sigma[self.param_names.index(name)])

    def value_of(self, name: str) -> float:
        return float(self.params[self.param_names.index(name)])

    def summary(self) -> dict:
        """JSON-able summary (the numbers of the report and of ``--json``)."""
        c = self.camera
        out = {
            "rms_px": self.rms_px,
            "rms_opencv_px": self.rms_opencv_px,
            "fx_px": c.fx_px, "fy_px": c.fy_px, "cx_px": c.cx_px, "cy_px": c.cy_px,
            "dist": {n: float(v) for n, v in zip(self.dist_names, c.dist)},
            "sigma": {n: float(s) for n, s in zip(self.param_names, self.sigma)},
            "sigma_opencv": {n: float(s) for n, s in zip(self.param_names, self.sigma_opencv)},
            "model": self.model,
            "free_parameters": list(self.free),
            "image_width_px": self.image_size[0], "image_height_px": self.image_size[1],
            "n_views_used": self.n_views_used,
            "n_corners": self.n_corners,
            "residual_sigma_px": self.residual_sigma_px,
            "views": list(self.views),
            "view_rms_px": dict(self.view_rms_px),
            "rejected": dict(self.rejected),
            "rejected_view_rms_px": dict(self.rejected_view_rms_px),
            "n_rejected": len(self.rejected),
            "outlier_rule": self.outlier_rule.to_dict() if self.outlier_rule else None,
            "worst_residuals": list(self.worst),
            "coverage": self.coverage,
            "coverage_grid_cells": list(self.coverage_grid.shape[::-1]) if self.coverage_grid is not None else None,
            "holdout_rms_px": self.holdout.holdout_rms_px if self.holdout else None,
            "train_rms_px": self.holdout.train_rms_px if self.holdout else None,
            "holdout": self.holdout.to_dict() if self.holdout else None,
            "notes": list(self.notes),
        }
        return out


# ------------------------------------------------------------------------------ helpers
@contextmanager
def _one_opencv_thread():
    import cv2

    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(n)


def _collinear(p: np.ndarray, tol: float = 1e-3) -> bool:
    """True if points (N, k) lie (nearly) on one line: σ2/σ1 of the centred points < tol."""
    q = p - p.mean(axis=0)
    s = np.linalg.svd(q, compute_uv=False)
    return not (s[0] > 0 and s.size > 1 and s[1] > tol * s[0])


def _check_inputs(obj_list, img_list, image_size, names):
    if len(obj_list) != len(img_list):
        raise CalibrationError(f"{len(obj_list)} object-point sets but {len(img_list)} image-point sets: give one "
                               "of each per view")
    n = len(obj_list)
    if names is None:
        names = [f"view{i:03d}" for i in range(n)]
    names = [str(s) for s in names]
    if len(names) != n:
        raise CalibrationError(f"{len(names)} names for {n} views: give one name per view")
    if len(set(names)) != n:
        dup = sorted({s for s in names if names.count(s) > 1})
        raise CalibrationError(f"duplicate view names {dup}: every view needs its own name")
    try:
        W, H = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise CalibrationError(f"image_size must be (width_px, height_px); got {image_size!r}") from None
    if W <= 0 or H <= 0 or (W, H) != tuple(image_size):
        raise CalibrationError(f"image_size must be two positive integers (width_px, height_px); got {image_size!r}")
    if n < MIN_VIEWS:
        raise CalibrationError(
            f"{n} view{'s' if n != 1 else ''} given ({', '.join(names) or 'none'}); at least {MIN_VIEWS} views "
            "of the target, tilted differently, are needed for intrinsics with meaningful uncertainties: "
            "take more images")
    objs, imgs = [], []
    for name, o, q in zip(names, obj_list, img_list):
        o = np.asarray(o, dtype=np.float64).reshape(-1, 3) if np.size(o) % 3 == 0 else None
        q = np.asarray(q, dtype=np.float64).reshape(-1, 2) if np.size(q) % 2 == 0 else None
        if o is None or q is None:
            raise CalibrationError(f"{name}: object points must be (N, 3) and image points (N, 2)")
        if o.shape[0] != q.shape[0]:
            raise CalibrationError(f"{name}: {o.shape[0]} object points but {q.shape[0]} image points: they must "
                                   "correspond one to one")
        if o.shape[0] < MIN_CORNERS_PER_VIEW:
            raise CalibrationError(f"{name}: {o.shape[0]} corners; at least {MIN_CORNERS_PER_VIEW} per view are "
                                   "needed: drop the view or detect more of the target")
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(q))):
            raise CalibrationError(f"{name}: object or image points contain NaN or infinite values")
        if _collinear(q) or _collinear(o):
            raise CalibrationError(f"{name}: its {o.shape[0]} corners are collinear (they lie on one line in the "
                                   f"{'image' if _collinear(q) else 'board'}), so the view constrains nothing: "
                                   "drop it or use a view with a 2-D spread of corners")
        objs.append(o)
        imgs.append(q)
    return objs, imgs, names, (W, H)


def reprojection_residuals(object_points, image_points, rvec, tvec, K, dist) -> np.ndarray:
    """``observed − projected`` pixels (N, 2) of one view with cv2.projectPoints."""
    import cv2

    proj, _ = cv2.projectPoints(np.asarray(object_points, dtype=np.float64).reshape(-1, 1, 3),
                                np.asarray(rvec, dtype=np.float64), np.asarray(tvec, dtype=np.float64),
                                np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64))
    return np.asarray(image_points, dtype=np.float64).reshape(-1, 2) - proj.reshape(-1, 2)


def corner_coverage(image_points, image_size, grid=None) -> tuple[float, np.ndarray]:
    """Fraction of the cells of a grid over the image that hold at least one corner.

    Parameters
    ----------
    image_points : iterable of ndarray (N, 2)
        Corner pixels per view.
    image_size : (width_px, height_px)
    grid : (cols, rows), optional
        Default: 10 columns and ``round(10 H / W)`` rows (near-square cells).

    Returns
    -------
    fraction : float
    counts : ndarray of int, shape (rows, cols)
    """
    gc, gr = coverage_grid_shape(image_size, grid)
    counts = np.zeros((gr, gc), dtype=np.int64)
    for q in image_points:
        iv, iu, ok = grid_cells(q, image_size, (gc, gr))
        np.add.at(counts, (iv[ok], iu[ok]), 1)
    return float(np.mean(counts > 0)), counts


def coverage_grid_shape(image_size, grid=None) -> tuple[int, int]:
    """``(cols, rows)`` of the coverage grid: ``grid``, or 10 columns and ``round(10 H / W)`` rows."""
    W, H = image_size
    if grid is None:
        grid = (10, max(1, int(round(10 * H / W))))
    return int(grid[0]), int(grid[1])


def grid_cells(q_px, image_size, grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cell of each pixel in a ``(cols, rows)`` grid over the image (`corner_coverage`'s cells).

    Cell ``(row j, col i)`` spans ``u`` in ``[i W / cols − 0.5, (i + 1) W / cols − 0.5)`` and ``v``
    likewise with ``H / rows`` (pixel centres at integers, the image from −0.5 to W − 0.5).

    Parameters
    ----------
    q_px : array_like, shape (N, 2)
    image_size : (width_px, height_px)
    grid : (cols, rows)

    Returns
    -------
    row, col : ndarray of int, shape (N,)
    inside : ndarray of bool, shape (N,)
        The pixel is inside the image (``row`` and ``col`` are valid indices).
    """
    W, H = image_size
    gc, gr = int(grid[0]), int(grid[1])
    q = np.asarray(q_px, dtype=np.float64).reshape(-1, 2)
    iu = np.floor((q[:, 0] + 0.5) / W * gc).astype(int)
    iv = np.floor((q[:, 1] + 0.5) / H * gr).astype(int)
    return iv, iu, (iu >= 0) & (iu < gc) & (iv >= 0) & (iv < gr)


@dataclass
class _Run:
    rms_cv: float
    K: np.ndarray
    dist: np.ndarray
    rvecs: list
    tvecs: list
    std_int: np.ndarray
    residuals: list
    view_rms: np.ndarray
    rms: float


def _calibrate_once(objs, imgs, size, flags, ndist, K0=None, dist0=None) -> _Run:
    import cv2

    use_guess = K0 is not None
    K = np.array(K0, dtype=np.float64) if use_guess else np.zeros((3, 3))
    d = np.zeros(ndist) if dist0 is None else np.array(dist0, dtype=np.float64).ravel()[:ndist]
    f = flags | (cv2.CALIB_USE_INTRINSIC_GUESS if use_guess else 0)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        with _one_opencv_thread():
            rms, K, d, rv, tv, sdi, _sde, _pve = cv2.calibrateCameraExtended(
                [o.astype(np.float32).reshape(-1, 1, 3) for o in objs],
                [q.astype(np.float32).reshape(-1, 1, 2) for q in imgs],
                size, K, d, flags=f, criteria=crit)
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else repr(e)
        raise CalibrationError(f"OpenCV could not calibrate these {len(objs)} views ({msg}): check that the "
                               "views show the target from different tilts and that the target size is right") from None
    d = np.asarray(d, dtype=np.float64).ravel()[:ndist]
    K = np.asarray(K, dtype=np.float64)
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(d)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(f"the calibration diverged (K = {K.tolist()}, dist = {d.tolist()}): the views do not "
                               "constrain the camera; take views with more tilt and spread over the image")
    res = [reprojection_residuals(o, q, r, t, K, d) for o, q, r, t in zip(objs, imgs, rv, tv)]
    view_rms = np.array([math.sqrt(float(np.mean(np.sum(e * e, axis=1)))) for e in res])
    tot = sum(float(np.sum(e * e)) for e in res)
    n = sum(e.shape[0] for e in res)
    return _Run(float(rms), K, d, [np.asarray(r, float).ravel() for r in rv], [np.asarray(t, float).ravel() for t in tv],
                np.asarray(sdi, dtype=np.float64).ravel(), res, view_rms, math.sqrt(tot / n))


def _jacobian_covariance(objs, run: _Run, free_idx: list[int], ndist: int):
    """Covariance of the free intrinsics from the Jacobian (poses eliminated by Schur complement).

    Returns (cov (P_free, P_free), s² per coordinate).
    """
    import cv2

    nf = len(free_idx)
    A = np.zeros((nf, nf))
    schur = np.zeros((nf, nf))
    sse = 0.0
    n_obs = 0
    for o, r, t, e in zip(objs, run.rvecs, run.tvecs, run.residuals):
        _, J = cv2.projectPoints(o.reshape(-1, 1, 3), r, t, run.K, run.dist)
        J = np.asarray(J, dtype=np.float64)               # (2N, 10 + ndist): rvec, tvec, fx, fy, cx, cy, dist
        Jp = J[:, :6]
        Ji = J[:, [6 + k for k in free_idx]]
        Ai = Ji.T @ Ji
        Bi = Ji.T @ Jp
        Ci = Jp.T @ Jp
        A += Ai
        schur += Bi @ np.linalg.solve(Ci, Bi.T)
        sse += float(np.sum(e * e))
        n_obs += 2 * e.shape[0]
    n_par = nf + 6 * len(objs)
    dof = n_obs - n_par
    if dof <= 0:
        raise CalibrationError(f"{n_obs} observations for {n_par} parameters: not enough corners for an uncertainty")
    s2 = sse / dof
    S = A - schur
    try:
        cov = s2 * np.linalg.inv(S)
    except np.linalg.LinAlgError:
        raise CalibrationError("the intrinsics are not determined by these views (singular normal equations): "
                               "take views with more tilt, in different directions") from None
    return cov, s2


def _holdout_names(spec, names: list[str]) -> list[str]:
    if spec is None:
        return []
    if isinstance(spec, (list, tuple, set, frozenset)):
        unknown = [s for s in spec if s not in names]
        if unknown:
            raise CalibrationError(f"hold-out views {unknown} are not among the views: give names of views")
        return [s for s in names if s in set(spec)]
    if isinstance(spec, bool):
        raise CalibrationError(f"holdout must be a count, a fraction or names; got {spec!r}")
    if isinstance(spec, (int, np.integer)):
        k = int(spec)
    elif isinstance(spec, (float, np.floating)):
        if not 0.0 <= spec < 1.0:
            raise CalibrationError(f"a hold-out fraction must be in [0, 1); got {spec}")
        k = max(1, int(round(spec * len(names)))) if spec > 0 else 0
    else:
        raise CalibrationError(f"holdout must be a count, a fraction or names; got {spec!r}")
    if k < 0:
        raise CalibrationError(f"hold-out count must be ≥ 0; got {k}")
    k = min(k, len(names))
    return names[len(names) - k:] if k else []


def _corner_id_arrays(corner_ids, imgs, names) -> list:
    """Per view, the corner ids as int arrays: ``corner_ids`` checked against the views, or 0..N-1.

    Raises
    ------
    CalibrationError
        Not one id array per view, or one of the wrong length.
    """
    if corner_ids is None:
        return [np.arange(q.shape[0]) for q in imgs]
    if len(corner_ids) != len(imgs):
        raise CalibrationError(f"{len(corner_ids)} corner-id arrays for {len(imgs)} views")
    ids = [np.asarray(c, dtype=int).ravel() for c in corner_ids]
    for nm, c, q in zip(names, ids, imgs):
        if c.size != q.shape[0]:
            raise CalibrationError(f"{nm}: {c.size} corner ids for {q.shape[0]} corners")
    return ids


def is_planar_target(object_points_list) -> bool:
    """True if every view's object points (N, 3) lie in the z = 0 plane of their board (OpenCV can
    then initialise the calibration itself)."""
    objs = [np.asarray(o, dtype=np.float64).reshape(-1, 3) for o in object_points_list]
    return all(np.all(np.abs(o[:, 2]) <= 1e-12 * max(1.0, float(np.abs(o).max()))) for o in objs)


def _initial_guess(objs, camera_guess: CameraModel | None, ndist: int):
    """``(K0, dist0)`` for OpenCV from ``camera_guess`` (distortion padded or cut to ``ndist``
    terms), or ``(None, None)``: OpenCV initialises a planar target itself.

    Raises
    ------
    CalibrationError
        Non-planar object points without a guess.
    """
    planar = is_planar_target(objs)
    if camera_guess is not None:
        K0, dist0 = camera_guess.to_opencv()
        return K0, np.concatenate([dist0, np.zeros(max(0, ndist - dist0.size))])[:ndist]
    if not planar:
        raise CalibrationError("the object points are not all in the z = 0 plane of their board: OpenCV can only "
                               "initialise a planar target; give camera_guess for a non-planar rig")
    return None, None


def _calibrate_rejecting_outliers(objs, imgs, names, size, flags, ndist, K0, dist0,
                                  outlier_rule: OutlierRule | None):
    """The main calibration, redone without the views that `OutlierRule` drops.

    Parameters
    ----------
    objs, imgs : list of ndarray
        Per view, (N, 3) board points and (N, 2) pixels (checked).
    names : list of str
    size : (int, int)
    flags, ndist : int
        OpenCV flags and number of distortion terms of the model (`_flags`).
    K0, dist0 : ndarray or None
        Initial intrinsics (`_initial_guess`).
    outlier_rule : OutlierRule or None
        None: one calibration, nothing dropped.

    Returns
    -------
    run : _Run
        The last calibration (on the views kept).
    active : list of int
        Indices of the views kept.
    rejected : dict str → str
        Dropped view → reason.
    rejected_rms : dict str → float
        Dropped view → its RMS in the round that dropped it.
    rounds : list of dict
        One entry per round.

    Raises
    ------
    CalibrationError
        A calibration fails, or the rule would drop too many views (``max_fraction``, `MIN_VIEWS`).
    """
    active = list(range(len(names)))
    rejected: dict[str, str] = {}
    rejected_rms: dict[str, float] = {}
    rounds: list[dict] = []
    max_rounds = outlier_rule.max_rounds if outlier_rule else 0
    for rnd in range(max_rounds + 1):
        run = _calibrate_once([objs[i] for i in active], [imgs[i] for i in active], size, flags, ndist, K0, dist0)
        entry = {"round": rnd, "n_views": len(active), "rms_px": run.rms,
                 "median_view_rms_px": float(np.median(run.view_rms))}
        if outlier_rule is None:
            rounds.append(entry)
            break
        thr = outlier_rule.threshold_px(run.view_rms)
        bad = [active[k] for k in np.flatnonzero(run.view_rms > thr)]
        entry.update(threshold_px=thr, dropped=[names[i] for i in bad])
        rounds.append(entry)
        if not bad or rnd == max_rounds:
            if bad:
                entry["dropped"] = []
                entry["note"] = "round limit reached: views above the threshold kept"
            break
        remaining = len(active) - len(bad)
        n_total_rejected = len(rejected) + len(bad)
        if remaining < MIN_VIEWS or n_total_rejected > outlier_rule.max_fraction * len(names):
            listing = ", ".join(f"{names[i]} ({run.view_rms[active.index(i)]:.3f} px)" for i in bad)
            raise CalibrationError(
                f"outlier rejection would drop {n_total_rejected} of {len(names)} views ({listing}; threshold "
                f"{thr:.3f} px), leaving {remaining}: the views are inconsistent — check the target size and that "
                "all images come from one camera with fixed focus and zoom")
        for i in bad:
            k = active.index(i)
            rejected_rms[names[i]] = float(run.view_rms[k])
            rejected[names[i]] = (f"outlier: view RMS {run.view_rms[k]:.3f} px > threshold {thr:.3f} px "
                                  f"({outlier_rule.factor:g} × median {np.median(run.view_rms):.3f} px, "
                                  f"floor {outlier_rule.floor_px:g} px), round {rnd}")
        active = [i for i in active if i not in bad]
    return run, active, rejected, rejected_rms, rounds


def _parameter_sigmas(u_objs, run: _Run, ndist: int, free_dist: tuple):
    """Values, σ and covariance of the intrinsics of ``run``, and OpenCV's σ beside them.

    Parameters
    ----------
    u_objs : list of ndarray
        Board points of the views of ``run``.
    run : _Run
    ndist : int
        Distortion terms of the model.
    free_dist : tuple of str
        The estimated ones.

    Returns
    -------
    param_names, free : tuple of str
    params, sigma, sigma_opencv : ndarray, shape (P,)
        σ from the Jacobian (`_jacobian_covariance`), 0 for fixed terms.
    cov : ndarray, shape (P, P)
    s2 : float
        Residual variance per coordinate, px².
    notes : list of str
        A note where OpenCV's σ differ from the Jacobian ones by more than 5 %.
    """
    param_names = _ALL_NAMES[: 4 + ndist]
    free = ("fx_px", "fy_px", "cx_px", "cy_px") + tuple(free_dist)
    free_idx = [param_names.index(p) for p in free]
    cov_free, s2 = _jacobian_covariance(u_objs, run, free_idx, ndist)
    P = len(param_names)
    cov = np.zeros((P, P))
    cov[np.ix_(free_idx, free_idx)] = cov_free
    sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    std_cv = np.zeros(P)
    std_cv[: min(P, run.std_int.size)] = run.std_int[:P]
    params = np.concatenate([[run.K[0, 0], run.K[1, 1], run.K[0, 2], run.K[1, 2]], run.dist])
    notes = []
    free_mask = np.zeros(P, dtype=bool)
    free_mask[free_idx] = True
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(free_mask & (sigma > 0), std_cv / sigma, 1.0)
    if np.any(np.abs(ratio - 1.0) > 0.05):
        worst_k = int(np.argmax(np.abs(ratio - 1.0)))
        notes.append(f"OpenCV's σ differs from the Jacobian σ by up to {100 * (ratio[worst_k] - 1):+.1f} % "
                     f"({param_names[worst_k]}); the Jacobian σ is reported")
    return param_names, free, params, sigma, std_cv, cov, s2, notes


def _board_poses(used, run: _Run) -> dict:
    """View name → ``T_cam_board`` (4, 4) of the views of ``run``."""
    import cv2

    T_d = {}
    for n, r, t in zip(used, run.rvecs, run.tvecs):
        R, _ = cv2.Rodrigues(r)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t
        T_d[n] = T
    return T_d


def _worst_residuals(used, ids_d, res_d, img_d, n_worst: int) -> list:
    """The ``n_worst`` largest residuals over the views ``used``, largest first (ties in view and
    corner order): ``{"view", "corner", "residual_px", "u_px", "v_px", "du_px", "dv_px"}``."""
    all_e = [(n, int(ids_d[n][k]), res_d[n][k], img_d[n][k]) for n in used for k in range(res_d[n].shape[0])]
    mags = np.array([math.hypot(e[2][0], e[2][1]) for e in all_e])
    order = np.argsort(-mags, kind="stable")[: max(0, int(n_worst))]
    return [{"view": all_e[k][0], "corner": all_e[k][1], "residual_px": float(mags[k]),
             "u_px": float(all_e[k][3][0]), "v_px": float(all_e[k][3][1]),
             "du_px": float(all_e[k][2][0]), "dv_px": float(all_e[k][2][1])} for k in order]


def _holdout_figure(h_names, used, obj_d, img_d, size, flags, ndist, K0, dist0, notes: list):
    """The held-out figure: calibrate without the views ``h_names``, refit only their poses.

    Parameters
    ----------
    h_names : list of str
        The held-out views (among ``used``; none: no figure).
    used : list of str
        The views of the main calibration.
    obj_d, img_d : dict str → ndarray
        Their board points and pixels.
    size, flags, ndist, K0, dist0
        As for the main calibration.
    notes : list of str
        Gets a note when too few views would be left for training.

    Returns
    -------
    HoldoutResult or None

    Raises
    ------
    CalibrationError
        The training calibration or a pose-only refit fails.
    """
    import cv2

    if not h_names:
        return None
    train = [n for n in used if n not in h_names]
    if len(train) < MIN_VIEWS:
        notes.append(f"no held-out figure: holding out {len(h_names)} views leaves {len(train)} for training "
                     f"(need ≥ {MIN_VIEWS})")
        return None
    tr = _calibrate_once([obj_d[n] for n in train], [img_d[n] for n in train], size, flags, ndist, K0, dist0)
    sq, cnt, per = 0.0, 0, {}
    for n in h_names:
        ok, rv, tv = cv2.solvePnP(obj_d[n].reshape(-1, 1, 3), img_d[n].reshape(-1, 1, 2), tr.K, tr.dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise CalibrationError(f"{n}: the pose-only refit of the held-out view failed")
        e = reprojection_residuals(obj_d[n], img_d[n], rv, tv, tr.K, tr.dist)
        ss = float(np.sum(e * e))
        per[n] = math.sqrt(ss / e.shape[0])
        sq += ss
        cnt += e.shape[0]
    return HoldoutResult(tuple(train), tuple(h_names), tr.rms, math.sqrt(sq / cnt), per,
                         CameraModel.from_opencv(tr.K, tr.dist, size))


# ------------------------------------------------------------------------------ main entry
def calibrate_intrinsics(object_points_list, image_points_list, image_size, *, names=None,
                         model: str = "k1k2p1p2k3", outlier_rule: OutlierRule | None = OutlierRule(),
                         holdout=None, corner_ids=None, camera_guess: CameraModel | None = None,
                         coverage_grid=None, n_worst: int = 10) -> IntrinsicsResult:
    """Calibrate the intrinsics of a camera from several views of a target.

    Parameters
    ----------
    object_points_list : sequence of array_like, each (N_i, 3)
        Target corners per view, board frame, m (z = 0 for a planar target).
    image_points_list : sequence of array_like, each (N_i, 2)
        The observed pixels of those corners (OpenCV convention).
    image_size : (int, int)
        ``(width_px, height_px)``.
    names : sequence of str, optional
        One name per view (file names); default ``view000`` …
    model : str
        Distortion model, one of `MODELS` (default the 5-term ``"k1k2p1p2k3"``).
    outlier_rule : OutlierRule or None
        None: no rejection.
    holdout : int, float, sequence of str or None
        Views for the held-out figure: the last ``k`` views (in the given order, among those that
        are not outliers), a fraction of them (rounded, at least 1), or their names.
    corner_ids : sequence of array_like of int, optional
        Per view, the corner ids (for the worst-residual list); default 0..N_i-1.
    camera_guess : CameraModel, optional
        Initial intrinsics (needed for non-planar object points).
    coverage_grid : (cols, rows), optional
        Grid for `corner_coverage`.
    n_worst : int
        How many of the largest residuals to list.

    Returns
    -------
    IntrinsicsResult

    Raises
    ------
    CalibrationError
        Fewer than `MIN_VIEWS` views, fewer than `MIN_CORNERS_PER_VIEW` corners in a view,
        collinear corners, mismatched lengths, non-finite values, non-planar points without a
        guess, a calibration that fails or diverges, or outlier rejection that would leave too
        few views.
    """
    objs, imgs, names, size = _check_inputs(object_points_list, image_points_list, image_size, names)
    flags, free_dist, ndist = _flags(model)
    ids = _corner_id_arrays(corner_ids, imgs, names)
    K0, dist0 = _initial_guess(objs, camera_guess, ndist)
    run, active, rejected, rejected_rms, rounds = _calibrate_rejecting_outliers(
        objs, imgs, names, size, flags, ndist, K0, dist0, outlier_rule)
    used = [names[i] for i in active]
    u_objs = [objs[i] for i in active]
    u_imgs = [imgs[i] for i in active]
    param_names, free, params, sigma, std_cv, cov, s2, notes = _parameter_sigmas(u_objs, run, ndist, free_dist)
    camera = CameraModel.from_opencv(run.K, run.dist, size)

    # -------- per-view figures
    view_rms = {n: float(v) for n, v in zip(used, run.view_rms)}
    obj_d = dict(zip(used, u_objs))
    img_d = dict(zip(used, u_imgs))
    res_d = dict(zip(used, run.residuals))
    ids_d = {names[i]: ids[i] for i in active}
    T_d = _board_poses(used, run)
    worst = _worst_residuals(used, ids_d, res_d, img_d, n_worst)
    cov_frac, cov_grid = corner_coverage(u_imgs, size, coverage_grid)
    h_names = [n for n in _holdout_names(holdout, names) if n in view_rms]
    hold = _holdout_figure(h_names, used, obj_d, img_d, size, flags, ndist, K0, dist0, notes)

    return IntrinsicsResult(
        camera=camera, model=model, image_size=size, param_names=param_names, params=params, sigma=sigma,
        sigma_opencv=std_cv, covariance=cov, free=free, rms_px=run.rms, rms_opencv_px=run.rms_cv,
        residual_sigma_px=math.sqrt(s2), views=tuple(used), view_rms_px=view_rms, rejected=rejected, rejected_view_rms_px=rejected_rms, rounds=rounds,
        outlier_rule=outlier_rule, object_points=obj_d, image_points=img_d, residuals_px=res_d, corner_ids=ids_d,
        T_cam_board=T_d, worst=worst, coverage=cov_frac, coverage_grid=cov_grid, holdout=hold, notes=notes)
