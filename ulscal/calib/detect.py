"""Detect calibration-target corners in images: chessboards and ChArUco boards.

Pixels follow docs/conventions.md (u right, v down, integer values at pixel centres — OpenCV's
own convention for corner positions). Object points are in the target's board frame
(`ulscal.jigs.targets`: origin at the first inner corner, x along the rows of corners, y down
the columns, z into the board), in metres.

Chessboard
----------
1. Coarse corners: ``cv2.findChessboardCorners`` (adaptive threshold + normalisation), then the
   same with quad filtering, then ``cv2.findChessboardCornersSB`` (normalised, exhaustive) —
   the first that finds the full ``cols × rows`` grid wins.
2. Corner order (OpenCV returns the grid in any of its symmetric orders): among the orderings
   of the grid that keep its shape (4; 8 for a square grid),

   a. keep those with the board's handedness: the image of the board's x axis turned towards
      its y axis is clockwise on the screen (a board seen from its printed side, u right, v down);
   b. keep those whose quads (cells between 4 adjacent corners) of even index sum ``a + b`` are
      the dark ones. That is the target's definition (the square diagonally before corner 0 is
      black), so corner 0 is the same physical corner in every view whenever the board is not
      colour-symmetric under a half turn, i.e. when ``cols + rows`` is odd (9×6 is);
   c. if several orderings are left (``cols + rows`` even, or a square board), take the one
      whose x axis points most nearly along +u (``|atan2(dv, du)|`` smallest; straight down
      wins over straight up). Such boards have no physical corner 0: the order is then only
      consistent with the image, and `Detection.orientation` says ``"geometric"``.
3. Refinement: ``cv2.cornerSubPix`` per corner with the half-window
   ``w = clip(floor(0.5 s), 2, 11)`` px, where ``s`` is the local scale: the smallest of the
   distances from the corner to its 8 grid neighbours and of the heights (distance between
   opposite edges) of its 4 adjacent cells, px; no zero zone; stop after 100 iterations or a
   step < 1e-4 px. A fixed 11 px half-window (the OpenCV tutorial's) reaches into the
   neighbouring corners once squares are smaller than ~16 px and then fails by pixels; half
   the local scale keeps the (2w+1)² window, whose half-diagonal is w√2 < 0.71 s, on one
   corner and its own four edges at any board angle, also in foreshortened views whose cells
   are thin parallelograms. Measured (benchmarks/corner_detect.py, noise-free renders of
   uls100, boards spanning 30–85 % of the image height): RMS corner error 0.020–0.021 px with
   this rule, against 0.021–1.46 px for a fixed 11 px half-window (it fails on small boards),
   0.022–0.023 px for a fixed 5 px one and 0.13–0.15 px for findChessboardCornersSB with
   CALIB_CB_ACCURACY alone. On the real 9×6 set the 5-term calibration RMS is 0.146 px
   (fixed 11 px: 0.149 px, fixed 5 px: 0.153 px, SB: 0.166 px).

ChArUco
-------
``cv2.aruco.CharucoDetector`` (OpenCV 5 API) with default parameters. Corner ids are the
target's corner indices (ChArUco id order = `CharucoTarget.corners_board` order), so the order
is unambiguous. Views with fewer than `MIN_CHARUCO_CORNERS` corners, or whose corners are
collinear, are refused. OpenCV's own corner refinement is kept: a further cornerSubPix would
have to stay clear of the markers' edges inside the white squares.

Failures
--------
Every failure raises `DetectionError` naming the file, with a reason code
(`ulscal.calib.errors.REASONS`) and what to do; `detect_folder` collects them per file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ulscal.calib.errors import DetectionError

__all__ = [
    "IMAGE_SUFFIXES",
    "MIN_CHARUCO_CORNERS",
    "BLANK_CONTRAST_DN",
    "Detection",
    "FolderDetection",
    "load_image",
    "detect_corners",
    "detect_image",
    "detect_folder",
    "duplicate_views",
    "list_images",
    "subpix_half_windows",
]

#: File name suffixes that `detect_folder` treats as images (others are listed as skipped).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".pnm")
#: Fewest ChArUco corners accepted in one view.
MIN_CHARUCO_CORNERS = 6
#: An image whose robust contrast (99.5th − 0.5th percentile, on an 8-bit scale) is below this
#: is "blank".
BLANK_CONTRAST_DN = 10.0

_SUBPIX_FRACTION = 0.5
_SUBPIX_MIN_PX = 2
_SUBPIX_MAX_PX = 11
_SUBPIX_MAX_ITER = 100
_SUBPIX_EPS_PX = 1e-4


# ------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Detection:
    """Target corners found in one image.

    Attributes
    ----------
    file : str
        File name (or the name given to `detect_corners`).
    image_size : (int, int)
        ``(width_px, height_px)``.
    corners_px : ndarray, shape (N, 2)
        Corner pixels (OpenCV convention), float64, in the order of ``ids``.
    ids : ndarray of int, shape (N,)
        Indices into ``target.corners_board()`` (all of them, in order, for a chessboard).
    object_points : ndarray, shape (N, 3)
        The same corners in the board frame, m (``target.corners_board()[ids]``).
    method : str
        How the coarse corners were found (e.g. ``"findChessboardCorners"``).
    orientation : str
        How corner 0 was fixed: ``"colour"`` (physical corner), ``"geometric"`` (image rule
        only: symmetric board) or ``"ids"`` (ChArUco).
    path : str or None
        Full path of the image file, if it came from one.
    """

    file: str
    image_size: tuple
    corners_px: np.ndarray
    ids: np.ndarray
    object_points: np.ndarray
    method: str
    orientation: str
    path: str | None = None

    @property
    def n_corners(self) -> int:
        return int(self.ids.size)


@dataclass
class FolderDetection:
    """Per-file outcome of `detect_folder`.

    Attributes
    ----------
    folder : str
    detections : list of Detection
        The images that gave corners, in file-name order.
    failures : dict str → DetectionError
        File name → the error that explains why it gave none.
    skipped : list of str
        Files ignored because their suffix is not an image suffix (`IMAGE_SUFFIXES`).
    """

    folder: str
    detections: list = field(default_factory=list)
    failures: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)

    @property
    def rejected(self) -> dict:
        """File name → reason text (``"<code>: <detail>"``) for every failed image."""
        return {k: f"{e.reason}: {e.detail}" for k, e in self.failures.items()}

    @property
    def n_images(self) -> int:
        return len(self.detections) + len(self.failures)


# ------------------------------------------------------------------------------- loading
def duplicate_views(detections, *, tol_px: float = 0.5) -> dict:
    """Views that repeat an earlier one: ``{file: earlier file}``.

    Two detections are one view when they come from images of one size, found the same corners
    (the same ids) and place them within ``tol_px`` of each other (RMS): the same board pose,
    whether the file was copied or the shot retaken without moving anything. Such a view adds no
    geometry — counting it again would make the calibration look better determined than it is
    (200 copies of one image calibrated as 200 views: fx 925 ± 26 px against ≈ 519). The first
    of each group (in the order given) is kept.

    Parameters
    ----------
    detections : sequence of Detection
    tol_px : float
        RMS corner distance below which two detections are one pose, px (distinct hand-held
        poses differ by tens of pixels).
    """
    keep: list = []
    out: dict = {}
    for d in detections:
        ids = np.asarray(d.ids)
        for k in keep:
            if k.image_size != d.image_size or k.ids.shape != ids.shape or not np.array_equal(k.ids, ids):
                continue
            rms = float(np.sqrt(np.mean(np.sum((np.asarray(k.corners_px) - np.asarray(d.corners_px)) ** 2, axis=1))))
            if rms <= tol_px:
                out[d.file] = k.file
                break
        else:
            keep.append(d)
    return out


def _check_container(data: bytes, name: str) -> None:
    """Refuse empty and truncated JPEG / PNG files (OpenCV decodes those partially, silently)."""
    if len(data) == 0:
        raise DetectionError(name, "not_an_image", "the file is empty; copy the image again")
    if data[:3] == b"\xff\xd8\xff":
        # JPEG: must end with the EOI marker (a few bytes of padding after it are tolerated).
        if b"\xff\xd9" not in data[-64:]:
            raise DetectionError(name, "not_an_image",
                                 f"truncated JPEG ({len(data)} bytes, no end-of-image marker); "
                                 "copy the image again from the camera")
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            raise DetectionError(name, "not_an_image",
                                 f"truncated PNG ({len(data)} bytes, no IEND chunk); copy the image again")


def _as_gray(image: np.ndarray, name: str) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        if img.dtype not in (np.uint8, np.uint16, np.float32):
            img = img.astype(np.float32)
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2 or img.shape[0] < 8 or img.shape[1] < 8:
        raise DetectionError(name, "not_an_image",
                             f"expected a grey or colour image of at least 8×8 pixels; got an array of shape "
                             f"{np.shape(image)}")
    if img.dtype not in (np.uint8, np.uint16):
        img = img.astype(np.float32)
        if not np.all(np.isfinite(img)):
            raise DetectionError(name, "not_an_image", "the image contains NaN or infinite values")
    return np.ascontiguousarray(img)


def load_image(path) -> np.ndarray:
    """Read an image file as a grey array (H, W) (uint8, uint16 or float32).

    Raises
    ------
    DetectionError
        ``unreadable`` if the file cannot be read; ``not_an_image`` if it is empty, truncated
        (JPEG without its end marker, PNG without IEND) or not decodable by OpenCV.
    """
    import cv2

    p = Path(path)
    name = p.name
    try:
        data = p.read_bytes()
    except OSError as e:
        raise DetectionError(name, "unreadable", f"cannot read {p}: {e.strerror or e}; check the path") from None
    _check_container(data, name)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DetectionError(name, "not_an_image",
                             f"OpenCV cannot decode it ({len(data)} bytes starting {data[:8]!r}); it is not "
                             "an image despite its name, or it is corrupt: remove it from the folder")
    return _as_gray(img, name)


def _to_u8(img: np.ndarray) -> np.ndarray:
    """8-bit view of a grey image for the detectors (16-bit: by the used bit depth; float: by max)."""
    if img.dtype == np.uint8:
        return img
    if img.dtype == np.uint16:
        top = int(img.max())
        bits = max(8, int(math.ceil(math.log2(top + 1)))) if top > 0 else 8
        return (img >> (bits - 8)).astype(np.uint8)
    top = float(img.max())
    scale = 255.0 / top if top > 0 else 1.0
    return np.clip(img * scale, 0, 255).astype(np.uint8)


def _check_blank(img8: np.ndarray, name: str) -> None:
    sub = img8[::2, ::2]
    lo, hi = np.percentile(sub, [0.5, 99.5])
    if hi - lo < BLANK_CONTRAST_DN:
        raise DetectionError(name, "blank",
                             f"no contrast (99.5th − 0.5th percentile = {hi - lo:.1f} DN on an 8-bit scale, "
                             f"mean {float(sub.mean()):.1f} DN); check the lens cap, the light and the exposure")


# ------------------------------------------------------------------------------- chessboard
def _grid_local_scale_px(grid: np.ndarray) -> np.ndarray:
    """Local scale (px) at every corner of a (rows, cols, 2) grid: the smallest of the distances
    to its grid neighbours (along rows, columns and both diagonals) and of the heights of its
    adjacent cells (the distance between a cell's opposite edges, which in a strongly
    foreshortened view is much smaller than its sides)."""
    g = np.asarray(grid, dtype=np.float64)
    rows, cols = g.shape[:2]
    d = np.full((rows, cols), np.inf)

    def pair(a_sl, b_sl, dist):
        d[a_sl] = np.minimum(d[a_sl], dist)
        d[b_sl] = np.minimum(d[b_sl], dist)

    if cols > 1:
        pair((slice(None), slice(1, None)), (slice(None), slice(None, -1)),
             np.linalg.norm(np.diff(g, axis=1), axis=-1))
    if rows > 1:
        pair((slice(1, None), slice(None)), (slice(None, -1), slice(None)),
             np.linalg.norm(np.diff(g, axis=0), axis=-1))
    if rows > 1 and cols > 1:
        c00, c10, c01, c11 = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]
        pair((slice(1, None), slice(1, None)), (slice(None, -1), slice(None, -1)), np.linalg.norm(c11 - c00, axis=-1))
        pair((slice(1, None), slice(None, -1)), (slice(None, -1), slice(1, None)), np.linalg.norm(c01 - c10, axis=-1))
        a = 0.5 * ((c10 - c00) + (c11 - c01))                 # mean side along x
        b = 0.5 * ((c01 - c00) + (c11 - c10))                 # mean side along y
        area = np.abs(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])
        with np.errstate(divide="ignore", invalid="ignore"):
            h = np.minimum(area / np.linalg.norm(a, axis=-1), area / np.linalg.norm(b, axis=-1))
        h = np.where(np.isfinite(h), h, 0.0)
        for sl in ((slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None)),
                   (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None))):
            d[sl] = np.minimum(d[sl], h)
    return d


def subpix_half_windows(grid_px: np.ndarray) -> np.ndarray:
    """cornerSubPix half-window per corner: ``clip(floor(0.5 s), 2, 11)`` px (module docstring),
    ``s`` the local scale of `_grid_local_scale_px`.

    Parameters
    ----------
    grid_px : ndarray, shape (rows, cols, 2)
        Coarse corner pixels as a grid.

    Returns
    -------
    w : ndarray of int, shape (rows, cols)
    """
    s = _grid_local_scale_px(np.asarray(grid_px, dtype=np.float64))
    s = np.where(np.isfinite(s), s, 2.0 * _SUBPIX_MAX_PX)
    return np.clip(np.floor(_SUBPIX_FRACTION * s), _SUBPIX_MIN_PX, _SUBPIX_MAX_PX).astype(int)


def _refine(img: np.ndarray, pts: np.ndarray, half_windows: np.ndarray) -> np.ndarray:
    """cornerSubPix per corner, grouped by window size. pts (N, 2) float64 → (N, 2) float64."""
    import cv2

    src = img if img.dtype in (np.uint8, np.float32) else img.astype(np.float32)
    out = np.asarray(pts, dtype=np.float64).copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, _SUBPIX_MAX_ITER, _SUBPIX_EPS_PX)
    hw = np.asarray(half_windows).ravel()
    for w in np.unique(hw):
        idx = np.flatnonzero(hw == w)
        c = out[idx].astype(np.float32).reshape(-1, 1, 2)
        c = cv2.cornerSubPix(src, c, (int(w), int(w)), (-1, -1), crit)
        out[idx] = c.reshape(-1, 2)
    return out


def _bilinear(img: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Bilinear samples of a grey image at pixels q (..., 2) (clamped to the image)."""
    H, W = img.shape
    u = np.clip(q[..., 0], 0.0, W - 1.0)
    v = np.clip(q[..., 1], 0.0, H - 1.0)
    u0 = np.minimum(np.floor(u).astype(int), W - 2)
    v0 = np.minimum(np.floor(v).astype(int), H - 2)
    du = u - u0
    dv = v - v0
    f = img.astype(np.float64)
    return ((1 - du) * (1 - dv) * f[v0, u0] + du * (1 - dv) * f[v0, u0 + 1]
            + (1 - du) * dv * f[v0 + 1, u0] + du * dv * f[v0 + 1, u0 + 1])


def _grid_symmetries(rows: int, cols: int):
    """Index maps (rows, cols) → flat index of the detected list, for every reordering that keeps
    the grid's shape: identity, half turn, both mirrors (+ transposes for a square grid)."""
    base = np.arange(rows * cols).reshape(rows, cols)
    cands = [base, base[::-1, ::-1], base[::-1, :], base[:, ::-1]]
    if rows == cols:
        t = base.T
        cands += [t, t[::-1, ::-1], t[::-1, :], t[:, ::-1]]
    return cands


def _orient_chessboard(img8: np.ndarray, corners: np.ndarray, cols: int, rows: int):
    """Reorder detected chessboard corners (N, 2) so corner 0 follows the module's rule.

    Returns (corners (N, 2), orientation) with orientation "colour" or "geometric".
    """
    good = []
    for idx in _grid_symmetries(rows, cols):
        g = corners[idx]                                        # (rows, cols, 2)
        ex = np.mean(g[:, 1:] - g[:, :-1], axis=(0, 1))
        ey = np.mean(g[1:, :] - g[:-1, :], axis=(0, 1))
        if ex[0] * ey[1] - ex[1] * ey[0] > 0.0:                 # clockwise on screen: seen from the front
            good.append((idx, g, ex))
    if not good:  # cannot happen for a real grid; keep OpenCV's order
        return corners, "geometric"
    # Colour: sample every quad at 9 interior points, compare even and odd quads.
    colour_ok = []
    contrast = []
    s = np.array([0.3, 0.5, 0.7])
    S, T = np.meshgrid(s, s, indexing="ij")
    for idx, g, ex in good:
        c00, c10, c01, c11 = g[:-1, :-1], g[:-1, 1:], g[1:, :-1], g[1:, 1:]   # (rows-1, cols-1, 2)
        pts = ((1 - S)[..., None, None, None] * (1 - T)[..., None, None, None] * c00
               + S[..., None, None, None] * (1 - T)[..., None, None, None] * c10
               + (1 - S)[..., None, None, None] * T[..., None, None, None] * c01
               + S[..., None, None, None] * T[..., None, None, None] * c11)   # (3, 3, rows-1, cols-1, 2)
        val = _bilinear(img8, pts).mean(axis=(0, 1))                          # (rows-1, cols-1)
        b, a = np.mgrid[0:rows - 1, 0:cols - 1]
        even = (a + b) % 2 == 0
        diff = float(val[~even].mean() - val[even].mean())                    # > 0: even quads dark
        spread = float(np.ptp(val)) if val.size > 1 else 0.0
        contrast.append(diff)
        colour_ok.append(diff > 0.25 * spread and spread > 0)
    orientation = "colour"
    keep = [c for c, ok in zip(good, colour_ok) if ok]
    if not keep:
        keep = good
        orientation = "geometric"
    if len(keep) > 1:
        orientation = "geometric"

        def key(c):
            ang = math.atan2(c[2][1], c[2][0])
            return (round(abs(ang), 9), -ang)

        keep.sort(key=key)
    return keep[0][1].reshape(-1, 2), orientation


def _alternation(v: np.ndarray) -> float:
    """Anti-phase alternation of a row of cell values, detrended: the mean over the inner cells
    of ``(-1)^k (v_k - (v_{k-1} + v_{k+1}) / 2) / 2`` — ``A`` for ``v_k = m + A (-1)^k`` and 0 for
    a constant or linear run (the white margin under an illumination gradient), which a plain
    ``mean((-1)^k v_k)`` over an odd number of cells would take for alternation."""
    v = np.asarray(v, dtype=np.float64)
    if v.size < 3:
        return 0.0
    a = v[1:-1] - 0.5 * (v[:-2] + v[2:])
    return 0.5 * float(np.mean((-1.0) ** np.arange(1, v.size - 1) * a))


def _grid_sides(img8: np.ndarray, grid: np.ndarray) -> dict:
    """Per side of a (rows, cols, 2) corner grid (``"top"``, ``"bottom"``, ``"left"``, ``"right"``
    in board terms), the alternation (`_alternation`) of the row of cells just outside its
    outermost corners (``"in"``: on the right board its outer row of squares) and of the row one
    square further out (``"out"``: on the right board the plain border), sampled through the
    grid's homography; a side whose samples leave the image is left out."""
    import cv2

    rows, cols = grid.shape[:2]
    jj, ii = np.mgrid[0:rows, 0:cols]
    src = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.float64)
    Hm, _ = cv2.findHomography(src, grid.reshape(-1, 2), 0)
    if Hm is None:
        return {}
    H, W = img8.shape
    sub = np.array([-0.2, 0.0, 0.2])

    def row_values(points_idx):            # (n, 2) cell centres in index units → (n,) mean values
        off = np.stack(np.meshgrid(sub, sub, indexing="ij"), axis=-1).reshape(-1, 2)
        pts = points_idx[:, None, :] + off[None, :, :]
        q = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), Hm).reshape(pts.shape)
        inside = np.all((q[..., 0] >= 0) & (q[..., 0] <= W - 1) & (q[..., 1] >= 0) & (q[..., 1] <= H - 1))
        return _bilinear(img8, q).mean(axis=1), bool(inside)

    sides = {
        "top": (lambda t: np.column_stack([np.arange(-1, cols) + 0.5, np.full(cols + 1, t)]), -0.5, -1.5),
        "bottom": (lambda t: np.column_stack([np.arange(-1, cols) + 0.5, np.full(cols + 1, t)]), rows - 0.5, rows + 0.5),
        "left": (lambda t: np.column_stack([np.full(rows + 1, t), np.arange(-1, rows) + 0.5]), -0.5, -1.5),
        "right": (lambda t: np.column_stack([np.full(rows + 1, t), np.arange(-1, rows) + 0.5]), cols - 0.5, cols + 0.5),
    }
    out = {}
    for side, (cells, t_in, t_out) in sides.items():
        v_in, ok_in = row_values(cells(t_in))
        v_out, ok_out = row_values(cells(t_out))
        if ok_in and ok_out:
            out[side] = {"in": _alternation(v_in), "out": _alternation(v_out)}
    return out


_OPPOSITE = {"top": "bottom", "bottom": "top", "left": "right", "right": "left"}


def _continues(a: dict) -> bool:
    """Whether the squares go on across a side of `_grid_sides`: its outer row of cells
    alternates (> 5 DN) and the row one square further out alternates in anti-phase with it,
    at least half as strongly."""
    return abs(a["in"]) > 5.0 and a["in"] * a["out"] < 0 and abs(a["out"]) > 0.5 * abs(a["in"])


def _board_extends(img8: np.ndarray, grid: np.ndarray) -> str | None:
    """Side ("top", "bottom", "left", "right" in board terms) across which the checker pattern
    continues beyond the detected grid, or None.

    A board of ``cols × rows`` inner corners has one row of squares outside its outermost
    corners and then its plain border. OpenCV sometimes finds a smaller grid inside a larger
    board; then the squares go on. With the homography of the grid (corner index → pixel), the
    row of cells one square further out is sampled (`_grid_sides`): on the right board its colours
    do not alternate (plain border); on a sub-grid they alternate in anti-phase with the outer
    squares. Sides whose samples leave the image are not judged.
    """
    for side, a in _grid_sides(img8, grid).items():
        if _continues(a):
            return side
    return None


def _extension_kind(img8: np.ndarray, grid: np.ndarray) -> tuple[str, str] | None:
    """Why the squares continue beyond a grid: ``(kind, side)`` or None when they do not.

    ``kind`` is ``"larger"`` when the row of squares just inside the grid's border alternates
    on the side opposite to ``side`` too (every side of the grid is squares: a sub-grid of a
    larger board), ``"shifted"`` when it does not there (the grid runs onto the board's plain
    margin on that side and misses a row of squares on ``side``: a detector that locked onto a
    grid shifted by one square, typical when squares are only a few pixels wide), and
    ``"unknown"`` when the opposite side cannot be judged (outside the image).
    """
    sides = _grid_sides(img8, grid)
    for side, a in sides.items():
        if _continues(a):
            opp = sides.get(_OPPOSITE[side])
            if opp is None:
                return "unknown", side
            return ("larger" if abs(opp["in"]) > 0.3 * abs(a["in"]) else "shifted"), side
    return None


def _square_px(grid: np.ndarray) -> float:
    """Median distance between neighbouring corners of a (rows, cols, 2) grid, px."""
    g = np.asarray(grid, dtype=np.float64)
    d = [np.linalg.norm(np.diff(g, axis=k), axis=-1).ravel() for k in (0, 1) if g.shape[k] > 1]
    return float(np.median(np.concatenate(d))) if d else float("nan")


def _extends_error(name: str, img8: np.ndarray, grid: np.ndarray, kind: str, side: str, cols: int, rows: int,
                   method: str) -> DetectionError:
    """The `DetectionError` for squares that continue beyond a found ``cols × rows`` grid."""
    H, W = img8.shape
    sq = _square_px(grid)
    where = f"{method} found {cols}×{rows} corners (squares ≈ {sq:.0f} px in a {W}×{H} px image)"
    if kind == "shifted":
        return DetectionError(name, "shifted_grid",
                              f"{where}, but that grid is shifted by one square: the squares continue beyond its "
                              f"{side} edge while its {_OPPOSITE[side]} edge runs onto the board's plain margin. "
                              "The board is probably the target's size and the detector locked onto a shifted "
                              "grid" + (" at this low resolution: use images whose squares are ≥ 15 px"
                                        if sq < 15 else ": retake the view sharper and evenly lit"))
    if kind == "larger":
        return DetectionError(name, "wrong_pattern_size",
                              f"{where}, but the squares continue beyond the {side} edge of that grid and every "
                              "edge of it is squares: the board is larger than the target; give the board's "
                              "inner-corner counts (e.g. chessboard:COLSxROWS:SQUARE_mm)")
    return DetectionError(name, "wrong_pattern_size",
                          f"{where}, but the squares continue beyond the {side} edge of that grid (its "
                          f"{_OPPOSITE[side]} edge is outside the image, so a grid shifted by one square cannot be "
                          "told from a larger board): the board is larger than the target, or the view cuts it; "
                          "give the board's inner-corner counts (e.g. chessboard:COLSxROWS:SQUARE_mm) or show the "
                          "whole board")


def _probe_pattern_size(img8: np.ndarray):
    """(cols, rows, grid (rows, cols, 2)) of the largest chessboard that
    ``findChessboardCornersSBWithMeta`` (CALIB_CB_LARGER) finds in the image, or None."""
    import cv2

    try:
        ok, c, meta = cv2.findChessboardCornersSBWithMeta(
            img8, (4, 4), cv2.CALIB_CB_LARGER | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE)
    except cv2.error:
        return None
    if not ok or meta is None or c is None:
        return None
    r, cc = meta.shape[:2]
    if c.shape[0] != r * cc:
        return (int(cc), int(r), None)
    return (int(cc), int(r), c.reshape(r, cc, 2).astype(np.float64))


def _smaller_grid_error(name: str, img8: np.ndarray, grid: np.ndarray, cols: int, rows: int) -> DetectionError:
    """The `DetectionError` for a found grid smaller than the target: ``partial_grid`` when the
    squares continue beyond it (part of a larger board was found: the detector failed on the
    whole board), ``wrong_pattern_size`` when they do not on any side that can be judged (the
    board really is that small)."""
    H, W = img8.shape
    r, c = grid.shape[:2]
    sq = _square_px(grid)
    sides = _grid_sides(img8, grid)
    beyond = [s for s, a in sides.items() if _continues(a)]
    what = f"only a {c}×{r} chessboard (inner corners) was found, not the target's {cols}×{rows}"
    if beyond:
        low = sq < 15
        return DetectionError(name, "partial_grid",
                              f"{what}, and the squares continue beyond its {', '.join(beyond)} edge"
                              f"{'s' if len(beyond) > 1 else ''}: that is part of a larger board, so the detector "
                              f"failed on the whole board (squares ≈ {sq:.0f} px in a {W}×{H} px image"
                              + (": too low a resolution; use images whose squares are ≥ 15 px)" if low else
                                 "); retake the view sharper, evenly lit and with the whole board in view"))
    if len(sides) == 4:
        return DetectionError(name, "wrong_pattern_size",
                              f"{what}, and the squares end at its border on every side: the board is smaller than "
                              "the target; give the board's inner-corner counts (e.g. chessboard:COLSxROWS:SQUARE_mm)")
    return DetectionError(name, "wrong_pattern_size",
                          f"{what}: the size may be wrong or part of the board hidden: give the board's inner-corner "
                          "counts (e.g. chessboard:COLSxROWS:SQUARE_mm), or use images that show the whole board")


def _detect_chessboard(img: np.ndarray, img8: np.ndarray, target, name: str, size_check: bool = True):
    import cv2

    cols, rows = target.cols, target.rows
    n_target = cols * rows

    def classic(flags):
        return lambda: cv2.findChessboardCorners(img8, (cols, rows), None, flags)

    attempts = [
        ("findChessboardCorners", classic(cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)),
        ("findChessboardCorners+filterQuads",
         classic(cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FILTER_QUADS)),
        ("findChessboardCornersSB", lambda: cv2.findChessboardCornersSB(
            img8, (cols, rows), cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE)),
    ]
    corners = None
    method = None
    found = None          # (cols, rows) of the largest chessboard the probe sees, once probed
    probe_grid = None     # its corners (rows, cols, 2), when the probe gives them
    for k, (meth, fn) in enumerate(attempts):
        try:
            ok, c = fn()
        except cv2.error:
            ok, c = False, None
        if ok and c is not None and c.shape[0] == n_target:
            corners, method = c.reshape(-1, 2).astype(np.float64), meth
            break
        if k == 0 and size_check:
            # Cheap diagnosis before the slow fallbacks: a board with more corners than the
            # target means the pattern size is wrong (the fallbacks cannot find it either).
            probe = _probe_pattern_size(img8)
            if probe is not None:
                found, probe_grid = probe[:2], probe[2]
                if probe_grid is not None and sorted(found) == sorted((cols, rows)):
                    ext = _extension_kind(img8, probe_grid)
                    if ext is not None:
                        raise _extends_error(name, img8, probe_grid, *ext, probe_grid.shape[1],
                                             probe_grid.shape[0], "findChessboardCornersSB")
            if found is not None and found[0] * found[1] > n_target:
                break
    if corners is None:
        if found is not None and sorted(found) != sorted((cols, rows)):
            more = found[0] * found[1] > n_target
            if not more and probe_grid is not None:
                raise _smaller_grid_error(name, img8, probe_grid, cols, rows)
            raise DetectionError(
                name, "wrong_pattern_size",
                (f"a {found[0]}×{found[1]} chessboard (inner corners) is in the image, but the target is "
                 f"{cols}×{rows}" if more else
                 f"only a {found[0]}×{found[1]} chessboard (inner corners) was found, not the target's "
                 f"{cols}×{rows}: the size may be wrong or part of the board hidden")
                + ": give the board's inner-corner counts (e.g. chessboard:COLSxROWS:SQUARE_mm), or use images "
                  "that show the whole board")
        raise DetectionError(name, "pattern_not_found",
                             f"no {cols}×{rows} chessboard found (tried findChessboardCorners and "
                             "findChessboardCornersSB): the whole board must be in view, in focus and lit; "
                             "check the pattern size (inner corners, not squares)")
    corners, orientation = _orient_chessboard(img8, corners, cols, rows)
    ext = _extension_kind(img8, corners.reshape(rows, cols, 2)) if size_check else None
    if ext is not None:
        raise _extends_error(name, img8, corners.reshape(rows, cols, 2), *ext, cols, rows, method)
    hw = subpix_half_windows(corners.reshape(rows, cols, 2))
    refined = _refine(img, corners, hw)
    ids = np.arange(n_target)
    return refined, ids, method, orientation


# ------------------------------------------------------------------------------- ChArUco
def _detect_charuco(img8: np.ndarray, target, name: str):
    import cv2

    board = target.cv_board()
    det = cv2.aruco.CharucoDetector(board)
    cc, ids, mc, mids = det.detectBoard(img8)
    n_markers = 0 if mids is None else int(len(mids))
    n = 0 if ids is None else int(len(ids))
    total = target.cols * target.rows
    if n == 0:
        if n_markers == 0:
            raise DetectionError(name, "pattern_not_found",
                                 f"no ArUco marker of {target.dictionary} found: check the dictionary, that the "
                                 "board is in view, in focus and lit")
        raise DetectionError(name, "wrong_pattern_size",
                             f"{n_markers} markers of {target.dictionary} found but no ChArUco corner: check the "
                             f"board's squares ({target.squares_x}×{target.squares_y}) and, for boards with an even "
                             "number of rows printed by OpenCV < 4.6 or calib.io, legacy_pattern")
    ids = ids.ravel().astype(int)
    if n < MIN_CHARUCO_CORNERS:
        raise DetectionError(name, "too_few_corners",
                             f"{n} of {total} ChArUco corners found (need ≥ {MIN_CHARUCO_CORNERS}): bring more of "
                             "the board into view")
    if bool(board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32))):
        raise DetectionError(name, "collinear_corners",
                             f"the {n} ChArUco corners found lie on one line: use a view with more of the board")
    order = np.argsort(ids, kind="stable")
    return cc.reshape(-1, 2).astype(np.float64)[order], ids[order]


# ------------------------------------------------------------------------------- public API
def detect_corners(image, target, *, name: str = "<image>", path: str | None = None,
                   size_check: bool = True) -> Detection:
    """Find the corners of ``target`` in one image.

    Parameters
    ----------
    image : array_like, shape (H, W) or (H, W, 3|4)
        Grey or BGR(A) image, uint8, uint16 or float.
    target : ChessboardTarget or CharucoTarget
    name : str
        Name used in error messages and in the result (a file name).
    size_check : bool
        Refuse a chessboard whose squares continue beyond the found grid (a user's wrong
        pattern size). Off for boards whose size is fixed by a model and that have printed
        neighbours one square beyond their border (the calibration rig's plates).

    Returns
    -------
    Detection

    Raises
    ------
    DetectionError
        ``blank``, ``pattern_not_found``, ``wrong_pattern_size``, ``too_few_corners``,
        ``collinear_corners`` (see `ulscal.calib.errors.REASONS`).
    """
    img = _as_gray(image, name)
    img8 = _to_u8(img)
    _check_blank(img8, name)
    kind = getattr(target, "kind", None)
    if kind == "chessboard":
        corners, ids, method, orientation = _detect_chessboard(img, img8, target, name, size_check)
    elif kind == "charuco":
        corners, ids = _detect_charuco(img8, target, name)
        method, orientation = "CharucoDetector", "ids"
    else:
        raise TypeError(f"cannot detect a target of kind {kind!r}; expected a ChessboardTarget or CharucoTarget")
    obj = np.asarray(target.corners_board(), dtype=np.float64)[ids]
    H, W = img.shape
    return Detection(name, (int(W), int(H)), corners, ids, obj, method, orientation, path)


def detect_image(path, target) -> Detection:
    """`load_image` + `detect_corners` for one file (errors name the file)."""
    p = Path(path)
    return detect_corners(load_image(p), target, name=p.name, path=str(p))


def list_images(folder) -> tuple[list[Path], list[str]]:
    """(image files sorted by name, names of other regular files) in ``folder`` (not recursive;
    hidden files ignored)."""
    d = Path(folder)
    if not d.is_dir():
        raise DetectionError(str(folder), "unreadable", "not a folder: give the folder that holds the images")
    images, other = [], []
    for p in sorted(d.iterdir(), key=lambda q: q.name):
        if p.name.startswith(".") or not p.is_file():
            continue
        (images if p.suffix.lower() in IMAGE_SUFFIXES else other).append(p)
    return images, [p.name for p in other]


def detect_folder(folder, target, *, progress: bool | Callable[[Iterable], Iterable] = False) -> FolderDetection:
    """Detect the target in every image of a folder; collect failures per file.

    Parameters
    ----------
    folder : path
    target : ChessboardTarget or CharucoTarget
    progress : bool or callable
        True: a tqdm progress bar on stderr; a callable wraps the list of paths (e.g. a custom
        tqdm); False: quiet.

    Returns
    -------
    FolderDetection
        ``detections`` in file-name order, ``failures`` (name → DetectionError), ``skipped``.

    Raises
    ------
    DetectionError
        ``unreadable`` if ``folder`` is not a folder (nothing else: per-image failures are
        collected).
    """
    images, other = list_images(folder)
    out = FolderDetection(str(folder), skipped=other)
    it: Iterable = images
    if progress is True:
        import sys

        from tqdm import tqdm

        it = tqdm(images, desc="detecting corners", unit="image", file=sys.stderr, disable=None)
    elif callable(progress):
        it = progress(images)
    for p in it:
        try:
            out.detections.append(detect_image(p, target))
        except DetectionError as e:
            out.failures[p.name] = e
    return out
