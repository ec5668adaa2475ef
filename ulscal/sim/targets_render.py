r"""Render camera images of printed targets (chessboard, ChArUco) and of the calibration rig.

Forward rendering only (DESIGN §8): scene points are sampled on each surface, moved to the
camera frame and projected to pixels — with lens distortion in air, and through the flat
camera port (`RefractiveCamera.water_to_pixel`) in water. No pixel is ever back-projected.

Pipeline for one image
----------------------
1. **Surfaces.** Every visible thing is a planar rectangle in its own frame (``T_cam_surf``;
   z into the surface, so it is seen from its −z side) with an albedo function: a board's
   printed area, or a face of a rig plate. Rectangles seen from behind are culled.
2. **Sampling.** A coarse grid of exact forward projections (~8 px apart in the image)
   gives the local image scale. The rectangle is cut into tiles (~48 px in the image); each
   tile is sampled with cell-centred samples whose image spacing is at most ``spacing_px``
   (default 0.5 px) along both board axes. Cell boundaries are aligned with every albedo edge
   of the pattern (`pattern_edges_m`: square, marker and bit edges, print outline), so the
   edges are reproduced exactly rather than quantised to the sample grid. Tiles that project
   outside the image are skipped: only the footprint is sampled.
3. **Projection.** In air every sample is projected exactly (`CameraModel.project`). In water
   the exact port projection (a 1-D solve per point) is evaluated on the coarse grid and the
   sample pixels are interpolated with a bicubic spline of that forward map (its error is far
   below 1e-3 px, see the tests); corners are always projected exactly. If any coarse node is
   invalid (behind the camera, beyond the lens model's domain, outside the Snell window) the
   surface falls back to exact projection of every sample.
4. **Splatting.** Each sample carries its cell's projected area ``a`` (px², from the Jacobian
   of the forward map) and is splatted with the quadratic B-spline kernel (3×3 taps,
   variance 1/4 px² per axis: σ = 0.5 px anti-aliasing). Per surface three images are
   accumulated: ``Σ a ρ s`` (albedo × shading), ``A = Σ a`` (coverage ≈ 1 inside the surface,
   fractional at its outline) and ``Σ a z`` (depth). The surface's radiance is
   ``Σ a ρ s / A`` (density ripple cancels exactly in uniform regions) and its opacity
   ``min(1, A)``.
5. **Visibility.** The faces of one convex object (a `group`) tile its outline and are summed;
   groups are composited front to back per pixel in order of their depth (a printed target
   wins over the plate face it is printed on), over a dark-grey background.
6. **Lens and sensor.** The composite is blurred with a Gaussian of variance
   ``σ_psf² − 1/6`` px² so that, together with the B-spline kernel, the effective aperture has
   the variance of the lens PSF (``device.optics.psf_sigma_px``) convolved with the pixel's
   box; multiplied by the illumination (photoelectrons at albedo 1, default white print at 70 %
   of the full well) and a gentle radial vignetting; then `expose` adds shot/read noise,
   saturation and quantisation.

Shading is Lambertian for a light next to the camera mixed with ambient light:
``ambient + (1 − ambient) cos θ`` with θ between the surface normal and the direction to the
camera (1 at normal incidence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.interpolate import RectBivariateSpline

from ulscal.geometry.transforms import R_from_rotvec, apply_points, invert, make_transform
from ulscal.jigs.targets import WHITE_ALBEDO
from ulscal.sim.sensor import expose

__all__ = [
    "TargetImage", "RigImage", "RigRadiance", "Surface", "render_target_view", "render_rig_image", "rig_radiance",
    "render_surfaces",
    "random_board_poses", "project_points", "board_surface", "box_surfaces",
]

_COARSE_PX = 8.0      # coarse exact-projection grid spacing in the image
_TILE_PX = 48.0       # tile size in the image
_CHUNK = 1 << 16      # samples per splat chunk (cache-sized)


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class TargetImage:
    """A rendered view of one target.

    Attributes
    ----------
    image : ndarray, shape (H, W), uint8 or uint16
        DN image.
    corners_px : ndarray, shape (N, 2)
        True pixels of ``target.corners_board()`` (OpenCV pixel convention), exact forward
        projection through the same model as the image; zeros where the projection is invalid.
    corners_visible : ndarray of bool, shape (N,)
        Projection valid, inside the image, and the board's front side faces the camera.
    T_cam_board : ndarray, shape (4, 4)
    medium : str
        ``"air"`` or ``"water"``.
    n_water : float or None
        Refractive index of the water (None in air).
    signal_e : ndarray, shape (H, W)
        Expected photoelectrons per pixel before noise (for diagnostics).
    """

    image: np.ndarray
    corners_px: np.ndarray
    corners_visible: np.ndarray
    T_cam_board: np.ndarray
    medium: str
    n_water: float | None
    signal_e: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class RigImage:
    """A rendered laser-off image of the calibration rig.

    Attributes
    ----------
    image : ndarray, shape (H, W)
    corners_px : dict str → ndarray (N, 2)
        True corner pixels per target name.
    corners_visible : dict str → ndarray of bool (N,)
        Inside the image, facing the camera and not hidden by another surface.
    T_rig_cam : ndarray, shape (4, 4)
        Camera pose in the rig, ``rig.mount["T_rig_head"] @ device.T_head_cam``.
    signal_e : ndarray, shape (H, W)
    """

    image: np.ndarray
    corners_px: dict
    corners_visible: dict
    T_rig_cam: np.ndarray
    signal_e: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Surface:
    """A planar rectangle to render.

    Attributes
    ----------
    T_cam_surf : ndarray, shape (4, 4)
        Surface frame in the camera frame; the rectangle lies in the surface's z = 0 plane and
        is visible from its −z side (z points into the material).
    extent : (x0, y0, x1, y1)
        The rectangle in the surface frame, m.
    albedo : callable
        ``albedo(xy (N, 2)) -> (N,)`` diffuse reflectance.
    edges_x, edges_y : ndarray
        Positions (m) of albedo edges, aligned with sample-cell boundaries.
    priority : int
        Depth-ordering bias: a surface with a higher priority wins against a coplanar one
        (a print on its plate).
    group : int, optional
        Surfaces with the same group (the faces of one convex object) are summed rather than
        depth-composited, so shared edges have no seams.
    """

    T_cam_surf: np.ndarray
    extent: tuple
    albedo: Callable[[np.ndarray], np.ndarray]
    edges_x: np.ndarray = field(default_factory=lambda: np.zeros(0))
    edges_y: np.ndarray = field(default_factory=lambda: np.zeros(0))
    priority: int = 0
    group: int | None = None


# ----------------------------------------------------------------------------- projection
def _projector(device, medium: str, n_water: float):
    if medium == "air":
        return device.camera.project
    if medium == "water":
        return device.refractive_camera(n_water).water_to_pixel
    raise ValueError(f"medium must be 'air' or 'water'; got {medium!r}")


def project_points(device, p_cam, *, medium: str = "air", n_water: float = 1.34):
    """Exact forward projection of camera-frame points (air: lens model; water: port + lens).

    Parameters
    ----------
    p_cam : array_like, shape (..., 3)
        Points, camera frame, m (in water: points in the water).

    Returns
    -------
    q_px : ndarray, shape (..., 2)
    valid : ndarray of bool, shape (...)
    """
    return _projector(device, medium, n_water)(p_cam)


def _in_image(q, W, H, margin=0.0):
    return ((q[..., 0] >= -0.5 + margin) & (q[..., 0] <= W - 0.5 - margin)
            & (q[..., 1] >= -0.5 + margin) & (q[..., 1] <= H - 0.5 - margin))


def _as_rng(rng):
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


# ----------------------------------------------------------------------------- splatting
def _splat_b2(shape_hw, q, channels):
    """Accumulate sample weights with the quadratic B-spline kernel (3×3 taps).

    Parameters
    ----------
    q : ndarray, shape (N, 2)
        Sample pixels, all inside ``(-2, W + 1) × (-2, H + 1)``.
    channels : sequence of ndarray, shape (N,)
        Weights to accumulate, one image each.

    Returns
    -------
    images : ndarray, shape (len(channels), H, W)
    """
    H, W = shape_hw
    P = 3                                   # padding: taps may fall up to 3 px outside
    Wp, Hp = W + 2 * P, H + 2 * P
    out = np.zeros((len(channels), Hp * Wp))
    offs = (np.arange(3)[:, None] * Wp + np.arange(3)[None, :]).ravel() - (Wp + 1)   # (9,) v-major
    for i0 in range(0, q.shape[0], _CHUNK):
        qq = q[i0:i0 + _CHUNK]
        iu = np.rint(qq[:, 0])
        iv = np.rint(qq[:, 1])
        du = qq[:, 0] - iu
        dv = qq[:, 1] - iv
        wu = np.stack([(0.5 - du) ** 2 * 0.5, 0.75 - du * du, (0.5 + du) ** 2 * 0.5])      # (3, n)
        wv = np.stack([(0.5 - dv) ** 2 * 0.5, 0.75 - dv * dv, (0.5 + dv) ** 2 * 0.5])
        base = (iv.astype(np.int64) + P) * Wp + (iu.astype(np.int64) + P)
        lo = int(base.min()) - (Wp + 1)
        hi = int(base.max()) + (Wp + 1)
        lin = (offs[:, None] + (base - lo)[None, :]).ravel()
        w9 = (wv[:, None, :] * wu[None, :, :]).reshape(9, -1)
        for k, c in enumerate(channels):
            # bincount over the chunk's index range only (no full-image zeroing per chunk)
            out[k, lo:hi + 1] += np.bincount(lin, weights=(w9 * c[i0:i0 + _CHUNK]).ravel(), minlength=hi - lo + 1)
    return out.reshape(len(channels), Hp, Wp)[:, P:P + H, P:P + W]


# ----------------------------------------------------------------------------- sampling
def _cells(a, b, edges, h):
    """Cell centres and widths covering [a, b], boundaries at every edge inside, width ≤ h."""
    inner = edges[(edges > a) & (edges < b)]
    bounds = np.concatenate([[a], inner, [b]])
    w = np.diff(bounds)
    keep = w > 1e-12 * max(1.0, abs(b - a))
    bounds_lo, w = bounds[:-1][keep], w[keep]
    n = np.maximum(1, np.ceil(w / h - 1e-9)).astype(np.int64)
    if n.sum() < 2:  # at least two samples per axis per tile
        n = n.copy()
        n[np.argmax(w)] += 1
    idx = np.repeat(np.arange(n.size), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    width = (w / n)[idx]
    centre = bounds_lo[idx] + (k + 0.5) * width
    return centre, width


def _render_surface(shape_hw, surf: Surface, project, *, spline: bool, spacing_px: float, ambient: float,
                    need_depth: bool = True):
    """Splat one surface: ``(Σ a ρ s, Σ a[, Σ a z])`` images (2 or 3, H, W), or None if not seen."""
    H, W = shape_hw
    T = np.asarray(surf.T_cam_surf, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    # Seen from the −z side only: the camera centre (origin) must lie on that side.
    if not float(R[:, 2] @ t) > 0.0:
        return None
    x0, y0, x1, y1 = (float(v) for v in surf.extent)

    def to_cam(X, Y):
        return X[..., None] * R[:, 0] + Y[..., None] * R[:, 1] + t

    # Coarse grid of exact projections: first a rough one for the image scale.
    def coarse(nx, ny):
        xc = np.linspace(x0, x1, nx)
        yc = np.linspace(y0, y1, ny)
        Xc, Yc = np.meshgrid(xc, yc, indexing="ij")           # (nx, ny)
        q, ok = project(to_cam(Xc, Yc))
        return xc, yc, q, ok

    xc, yc, q, ok = coarse(9, 9)
    if not ok.any():
        return None
    dq_x = np.linalg.norm(np.diff(q, axis=0), axis=-1)
    dq_y = np.linalg.norm(np.diff(q, axis=1), axis=-1)
    okx = ok[1:, :] & ok[:-1, :]
    oky = ok[:, 1:] & ok[:, :-1]
    Lx = np.max(np.sum(np.where(okx, dq_x, 0.0), axis=0)) if okx.any() else 0.0
    Ly = np.max(np.sum(np.where(oky, dq_y, 0.0), axis=1)) if oky.any() else 0.0
    nx = int(np.clip(math.ceil(Lx / _COARSE_PX) + 1, 5, 240))
    ny = int(np.clip(math.ceil(Ly / _COARSE_PX) + 1, 5, 240))
    xc, yc, q, ok = coarse(nx, ny)
    spline = spline and bool(ok.all())
    if spline:
        su = RectBivariateSpline(xc, yc, q[..., 0], kx=3, ky=3, s=0)
        sv = RectBivariateSpline(xc, yc, q[..., 1], kx=3, ky=3, s=0)
    # Local scale (px per m along x and y) at the coarse nodes; NaN where unknown.
    with np.errstate(invalid="ignore"):
        gx = np.full((nx, ny), np.nan)
        gy = np.full((nx, ny), np.nan)
        qn = np.where(ok[..., None], q, np.nan)
        gx[:] = np.linalg.norm(np.gradient(qn, xc, axis=0), axis=-1)
        gy[:] = np.linalg.norm(np.gradient(qn, yc, axis=1), axis=-1)
    # Coarse nodes in (or near) the image; a tile is sampled only if one of its nodes is.
    step_px = max(Lx / (nx - 1), Ly / (ny - 1))
    inimg = ok & _in_image(q, W, H, margin=-(1.5 * step_px + 3.0))
    if not inimg.any():
        return None
    # Tiles of about _TILE_PX in the image.
    ntx = max(1, math.ceil(Lx / _TILE_PX))
    nty = max(1, math.ceil(Ly / _TILE_PX))
    bx = np.linspace(x0, x1, ntx + 1)
    by = np.linspace(y0, y1, nty + 1)
    ex = np.asarray(surf.edges_x, dtype=float)
    ey = np.asarray(surf.edges_y, dtype=float)
    n_x = np.array([-R[0, 2], -R[1, 2], -R[2, 2]])           # outward normal, camera frame
    qs, c_val, c_cov, c_dep = [], [], [], []
    for i in range(ntx):
        ia = max(0, np.searchsorted(xc, bx[i], side="right") - 2)
        ib = min(nx, np.searchsorted(xc, bx[i + 1], side="left") + 2)
        for j in range(nty):
            ja = max(0, np.searchsorted(yc, by[j], side="right") - 2)
            jb = min(ny, np.searchsorted(yc, by[j + 1], side="left") + 2)
            if not inimg[ia:ib, ja:jb].any():
                continue
            sx = np.nanmax(gx[ia:ib, ja:jb]) if np.isfinite(gx[ia:ib, ja:jb]).any() else np.nan
            sy = np.nanmax(gy[ia:ib, ja:jb]) if np.isfinite(gy[ia:ib, ja:jb]).any() else np.nan
            if not (np.isfinite(sx) and np.isfinite(sy)):
                continue
            X, wx = _cells(bx[i], bx[i + 1], ex, spacing_px / (1.05 * sx))
            Y, wy = _cells(by[j], by[j + 1], ey, spacing_px / (1.05 * sy))
            XX, YY = np.meshgrid(X, Y, indexing="ij")
            p = to_cam(XX, YY)
            if spline:
                u = su(X, Y)
                v = sv(X, Y)
                det = su(X, Y, dx=1) * sv(X, Y, dy=1) - su(X, Y, dy=1) * sv(X, Y, dx=1)
                okt = np.ones(u.shape, dtype=bool)
            else:
                qq, okt = project(p)
                u, v = qq[..., 0], qq[..., 1]
                if okt.all():
                    ux, uy = np.gradient(u, X, Y)
                    vx, vy = np.gradient(v, X, Y)
                else:  # central differences only between valid neighbours (edges dropped)
                    ux, uy = np.gradient(np.where(okt, u, np.nan), X, Y)
                    vx, vy = np.gradient(np.where(okt, v, np.nan), X, Y)
                det = ux * vy - uy * vx
                okt = okt & np.isfinite(det)
            area = np.abs(det) * wx[:, None] * wy[None, :]
            keep = okt & (u > -2.0) & (u < W + 1.0) & (v > -2.0) & (v < H + 1.0)
            if not keep.any():
                continue
            pk = p[keep]
            dist = np.linalg.norm(pk, axis=-1)
            cos_t = np.clip(-(pk @ n_x) / dist, 0.0, 1.0)
            shade = ambient + (1.0 - ambient) * cos_t
            rho = np.asarray(surf.albedo(np.column_stack([XX[keep], YY[keep]])), dtype=float)
            a = area[keep]
            qs.append(np.column_stack([u[keep], v[keep]]))
            c_val.append(a * rho * shade)
            c_cov.append(a)
            if need_depth:
                c_dep.append(a * pk[:, 2])
    if not qs:
        return None
    chans = [np.concatenate(c_val), np.concatenate(c_cov)] + ([np.concatenate(c_dep)] if need_depth else [])
    return _splat_b2((H, W), np.concatenate(qs), chans)


def render_surfaces(device, surfaces: Sequence[Surface], *, medium: str = "air", n_water: float = 1.34,
                    background_albedo: float = 0.08, ambient: float = 0.5, spacing_px: float = 0.5,
                    interpolate_water: bool = True):
    """Render surfaces to a noise-free radiance image (albedo × shading units, before the PSF).

    Surfaces of one ``group`` (the faces of one convex object) tile its visible outline without
    overlapping, so they are summed (no seams); groups are composited front to back per pixel
    in order of depth. ``interpolate_water=False`` projects every sample exactly through the
    port (slow; for tests of the interpolated forward map).

    Returns
    -------
    radiance : ndarray, shape (H, W)
        Composited radiance (1 = white of albedo 1 at normal incidence).
    front : ndarray of int, shape (H, W)
        Group of the front-most surface covering each pixel at least half (−1: background);
        a surface without a group is its own group, numbered by its index in ``surfaces``.
    """
    if not 0.05 <= float(spacing_px) <= 1.0:
        raise ValueError(f"spacing_px must be in [0.05, 1] px; got {spacing_px!r}")
    cam = device.camera
    H, W = cam.height_px, cam.width_px
    project = _projector(device, medium, n_water)
    gid = [s.group if s.group is not None else k for k, s in enumerate(surfaces)]
    need_depth = len(set(gid)) > 1
    groups: dict = {}
    prio: dict = {}
    for k, s in enumerate(surfaces):
        r = _render_surface((H, W), s, project, spline=(medium == "water" and interpolate_water),
                            spacing_px=spacing_px, ambient=ambient, need_depth=need_depth)
        if r is None:
            continue
        g = gid[k]
        if g in groups:
            groups[g] += r
        else:
            groups[g] = r
        prio[g] = max(prio.get(g, s.priority), s.priority)
    front = np.full((H, W), -1, dtype=np.int64)
    if not groups:
        return np.full((H, W), float(background_albedo)), front
    ids, rad, alpha, key = [], [], [], []
    for g, acc in groups.items():
        cov = acc[1]
        seen = cov > 1e-6
        safe = np.where(seen, cov, 1.0)
        ids.append(g)
        rad.append(np.where(seen, acc[0] / safe, 0.0))
        alpha.append(np.clip(cov, 0.0, 1.0))
        if need_depth:
            key.append(np.where(seen, acc[2] / safe - 1e-3 * prio[g], np.inf))
    if len(ids) == 1:
        radiance = alpha[0] * rad[0] + (1.0 - alpha[0]) * background_albedo
        front[alpha[0] >= 0.5] = ids[0]
        return radiance, front
    ids = np.array(ids)
    rad, alpha, key = np.stack(rad), np.stack(alpha), np.stack(key)
    order = np.argsort(key, axis=0, kind="stable")
    rad = np.take_along_axis(rad, order, axis=0)
    alpha = np.take_along_axis(alpha, order, axis=0)
    trans = np.ones((H, W))
    out = np.zeros((H, W))
    front_set = np.zeros((H, W), dtype=bool)
    for k in range(len(ids)):
        a = alpha[k]
        out += trans * a * rad[k]
        newly = ~front_set & (a >= 0.5)
        front[newly] = ids[order[k][newly]]
        front_set |= newly
        trans = trans * (1.0 - a)
    out += trans * background_albedo
    return out, front


def _lens_and_sensor(device, radiance, *, illumination_e, vignetting, rng, noise):
    cam = device.camera
    H, W = radiance.shape
    s2 = device.optics.psf_sigma_px ** 2 - 1.0 / 6.0
    img = radiance
    if s2 > 1e-6:
        img = cv2.GaussianBlur(radiance, (0, 0), sigmaX=math.sqrt(s2), sigmaY=math.sqrt(s2),
                               borderType=cv2.BORDER_REFLECT)
    if illumination_e is None:
        illumination_e = 0.7 * device.sensor.full_well_e / WHITE_ALBEDO
    if vignetting:
        v, u = np.mgrid[0:H, 0:W]
        r2 = ((u - cam.cx_px) ** 2 + (v - cam.cy_px) ** 2)
        r2max = max((x - cam.cx_px) ** 2 + (y - cam.cy_px) ** 2 for x in (-0.5, W - 0.5) for y in (-0.5, H - 0.5))
        img = img * (1.0 - float(vignetting) * r2 / r2max)
    signal = img * float(illumination_e)
    return expose(signal, device.sensor, _as_rng(rng), noise=noise), signal


# ----------------------------------------------------------------------------- public API
def board_surface(target, T_cam_board, priority: int = 1, group: int | None = None) -> Surface:
    """The printed area of a target as a `Surface` (board frame, z into the board)."""
    ex, ey = target.pattern_edges_m()
    return Surface(np.asarray(T_cam_board, dtype=float), target.extent_m(), target.reflectance, ex, ey, priority,
                   group)


def render_target_view(device, target, T_cam_board, *, medium: str = "air", n_water: float = 1.34, rng=None,
                       noise: bool = True, illumination_e: float | None = None, background_albedo: float = 0.08,
                       ambient: float = 0.5, vignetting: float = 0.1, spacing_px: float = 0.5,
                       interpolate_water: bool = True) -> TargetImage:
    """Render a camera image of one printed target.

    Parameters
    ----------
    device : DeviceProfile
    target : ChessboardTarget or CharucoTarget
    T_cam_board : array_like, shape (4, 4)
        Board pose in the camera frame (m).
    medium : {"air", "water"}
        In water the board is seen through the camera port (exact refraction).
    n_water : float
        Refractive index of the water.
    rng : numpy.random.Generator or int seed, optional
        Noise source; None draws fresh entropy.
    noise : bool
        False: expected signal, saturated and quantised only.
    illumination_e : float, optional
        Photoelectrons of a surface of albedo 1 at normal incidence on the optical axis; default
        puts white print at 70 % of the full well.
    background_albedo : float
        Flat dark-grey background behind the board.
    ambient : float
        Ambient fraction of the illumination (rest: Lambertian headlight).
    vignetting : float
        Relative illumination loss at the image corners (quadratic in radius).
    spacing_px : float
        Maximum image spacing of the surface samples (px).
    interpolate_water : bool
        In water, interpolate the exact forward map from a coarse grid (default) rather than
        solving the port projection for every sample (slow, same image to < 1e-4 px).

    Returns
    -------
    TargetImage
    """
    T = np.asarray(T_cam_board, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"T_cam_board must be 4×4; got {T.shape}")
    radiance, _ = render_surfaces(device, [board_surface(target, T)], medium=medium, n_water=n_water,
                                  background_albedo=background_albedo, ambient=ambient, spacing_px=spacing_px,
                                  interpolate_water=interpolate_water)
    image, signal = _lens_and_sensor(device, radiance, illumination_e=illumination_e, vignetting=vignetting,
                                     rng=rng, noise=noise)
    q, ok = project_points(device, apply_points(T, target.corners_board()), medium=medium, n_water=n_water)
    facing = float(T[:3, 2] @ T[:3, 3]) > 0.0
    vis = ok & facing & _in_image(q, device.camera.width_px, device.camera.height_px)
    return TargetImage(image, q, vis, T, medium, n_water if medium == "water" else None, signal)


def random_board_poses(device, target, n: int, rng, *, distance_m=None, max_tilt_deg: float = 40.0,
                       max_roll_deg: float = 20.0, min_tilt_deg: float = 10.0, margin_px: float = 12.0,
                       medium: str = "air", n_water: float = 1.34, max_tries: int = 20000) -> list:
    """Well-spread board poses that keep the whole printed target inside the image.

    Each pose has a tilt of the board plane against the image plane in
    ``[min_tilt_deg, max_tilt_deg]`` about an in-plane axis whose direction is stratified over
    the views (golden-angle sequence, jittered), an in-plane roll within ``±max_roll_deg``, a
    distance of the board centre drawn from ``distance_m``, and a centre spread over the
    field of view; poses whose printed outline (forward-projected) leaves the image (by less
    than ``margin_px``) are redrawn.

    Parameters
    ----------
    distance_m : (float, float), optional
        Range of the board-centre distance, m. Default: from the board size and focal length,
        so that the board spans about 40–85 % of the image height.
    medium, n_water : as in `render_target_view` (the fit test uses the same projection).

    Returns
    -------
    list of ndarray (4, 4)
        ``T_cam_board`` per view.
    """
    rng = _as_rng(rng)
    cam = device.camera
    W, H = cam.width_px, cam.height_px
    x0, y0, x1, y1 = target.extent_m()
    size = max(x1 - x0, y1 - y0)
    mag = 1.33 if medium == "water" else 1.0
    if distance_m is None:
        f = min(cam.fx_px, cam.fy_px) * mag
        distance_m = (f * size / (0.85 * H), f * size / (0.4 * H))
    d_lo, d_hi = float(distance_m[0]), float(distance_m[1])
    if not 0 < d_lo <= d_hi:
        raise ValueError(f"distance_m must be (min, max) with 0 < min <= max; got {distance_m}")
    # Outline of the print, dense enough to follow distortion.
    s = np.linspace(0.0, 1.0, 25)
    outline = np.concatenate([
        np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y0)]),
        np.column_stack([x0 + (x1 - x0) * s, np.full_like(s, y1)]),
        np.column_stack([np.full_like(s, x0), y0 + (y1 - y0) * s]),
        np.column_stack([np.full_like(s, x1), y0 + (y1 - y0) * s])])
    outline = np.column_stack([outline, np.zeros(len(outline))])
    centre_b = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    project = _projector(device, medium, n_water)
    half_x = (W / 2.0) / cam.fx_px / mag
    half_y = (H / 2.0) / cam.fy_px / mag
    golden = math.pi * (3.0 - math.sqrt(5.0))
    poses = []
    tries = 0
    while len(poses) < n:
        tries += 1
        if tries > max_tries:
            raise RuntimeError(f"random_board_poses: only {len(poses)} of {n} poses fit the image after "
                               f"{max_tries} tries; use a smaller target, a larger distance_m or less tilt")
        k = len(poses)
        phi = k * golden + rng.uniform(-0.3, 0.3)
        tilt = math.radians(math.sqrt(rng.uniform((min_tilt_deg / max(max_tilt_deg, 1e-9)) ** 2, 1.0))
                            * max_tilt_deg) if max_tilt_deg > 0 else 0.0
        roll = math.radians(rng.uniform(-max_roll_deg, max_roll_deg))
        R = R_from_rotvec(tilt * np.array([math.cos(phi), math.sin(phi), 0.0])) @ R_from_rotvec([0.0, 0.0, roll])
        d = rng.uniform(d_lo, d_hi)
        xn = rng.uniform(-0.6, 0.6) * half_x
        yn = rng.uniform(-0.6, 0.6) * half_y
        c = d * np.array([xn, yn, 1.0]) / math.sqrt(1.0 + xn * xn + yn * yn)
        T = make_transform(R, c - R @ centre_b)
        q, ok = project(apply_points(T, outline))
        if ok.all() and _in_image(q, W, H, margin=margin_px).all():
            poses.append(T)
    return poses


# ----------------------------------------------------------------------------- the rig
def box_surfaces(T_cam_obj, size_m, albedo: float, *, group: int | None = None, priority: int = 0) -> list:
    """The six faces of a box ``[-sx/2, sx/2] × [-sy/2, sy/2] × [-sz/2, sz/2]`` (object frame),
    as `Surface` s of uniform albedo whose z points into the box (faces turned away from the
    camera are culled when rendered)."""
    half = np.asarray(size_m, dtype=float) / 2.0
    if half.shape != (3,) or not np.all(half > 0):
        raise ValueError(f"size_m must be three positive lengths; got {size_m!r}")
    T_cam_obj = np.asarray(T_cam_obj, dtype=float)
    axes = np.eye(3)
    a = float(albedo)
    faces = []
    for ax in range(3):
        for sgn in (1.0, -1.0):
            z_f = -sgn * axes[ax]                      # into the box
            x_f = axes[(ax + 1) % 3]
            y_f = np.cross(z_f, x_f)
            T_obj_face = make_transform(np.column_stack([x_f, y_f, z_f]), sgn * half[ax] * axes[ax])
            ex, ey = half[(ax + 1) % 3], half[(ax + 2) % 3]
            faces.append(Surface(T_cam_obj @ T_obj_face, (-ex, -ey, ex, ey),
                                 lambda xy, a=a: np.full(len(xy), a), priority=priority, group=group))
    return faces


@dataclass(frozen=True)
class RigRadiance:
    """The noise-free radiance of the rig seen from one camera pose (`rig_radiance`): what the
    laser-off images of one rig stop share, whatever their illumination and noise.

    Attributes
    ----------
    radiance : ndarray, shape (H, W)
        Composited radiance before the PSF (`render_surfaces`).
    front : ndarray of int, shape (H, W)
        Front-most group per pixel (−1: background).
    T_rig_cam : ndarray, shape (4, 4)
    target_group : dict str → int
        Group number of each target's print.
    """

    radiance: np.ndarray = field(repr=False)
    front: np.ndarray = field(repr=False)
    T_rig_cam: np.ndarray
    target_group: dict


def rig_radiance(device, rig, *, T_rig_head=None, background_albedo: float = 0.08, ambient: float = 0.5,
                 spacing_px: float = 0.5) -> RigRadiance:
    """Render the rig's noise-free radiance from the camera at ``T_rig_head @ device.T_head_cam``
    (the geometry part of `render_rig_image`, which takes its result as ``prepared``)."""
    if T_rig_head is None:
        if "T_rig_head" not in rig.mount:
            raise ValueError(f"rig {getattr(rig, 'name', '?')!r} has no mount 'T_rig_head' (has {sorted(rig.mount)})")
        T_rig_head = rig.mount["T_rig_head"]
    T_rig_cam = np.asarray(T_rig_head, dtype=float) @ device.T_head_cam
    T_cam_rig = invert(T_rig_cam)
    surfaces: list[Surface] = []
    for k, obj in enumerate(rig.objects):
        if obj.shape not in ("box", "plate"):
            raise NotImplementedError(f"render_rig_image: rig object {obj.name!r} is a {obj.shape}; "
                                      "only boxes and plates are rendered")
        surfaces.extend(box_surfaces(T_cam_rig @ obj.T_frame_obj, obj.params["size_m"], obj.material.albedo,
                                     group=k))
    target_group = {}
    for j, tp in enumerate(rig.targets):
        g = len(rig.objects) + j
        target_group[tp.name] = g
        surfaces.append(board_surface(tp.target, T_cam_rig @ np.asarray(tp.T_rig_board, dtype=float), priority=1,
                                      group=g))
    radiance, front = render_surfaces(device, surfaces, medium="air", background_albedo=background_albedo,
                                      ambient=ambient, spacing_px=spacing_px)
    return RigRadiance(radiance, front, T_rig_cam, target_group)


def render_rig_image(device, rig, *, rng=None, noise: bool = True, illumination_e: float | None = None,
                     background_albedo: float = 0.08, ambient: float = 0.5, vignetting: float = 0.1,
                     spacing_px: float = 0.5, T_rig_head=None, prepared: RigRadiance | None = None) -> RigImage:
    """Render the laser-off image of the calibration rig (in air, no ports).

    The camera sits at ``T_rig_cam = T_rig_head @ device.T_head_cam``, with the rig's mounting
    ``rig.mount["T_rig_head"]`` unless ``T_rig_head`` (4×4) is given (e.g. a slid rig). Every rig
    object (boxes and plates, in their material's albedo) and every target (printed on its
    plate; it wins against the coplanar plate face) is rendered with visibility.

    Parameters
    ----------
    rig : ulscal.jigs.models.JigModel
        ``.objects`` (JigObject: ``shape`` "box"/"plate", ``params["size_m"]``,
        ``T_frame_obj``, ``material.albedo``), ``.targets`` (TargetPlacement: ``name``,
        ``target``, ``T_rig_board``), ``.mount["T_rig_head"]``.
    prepared : RigRadiance, optional
        The radiance of this rig from this pose (`rig_radiance`), when several images of one
        pose are wanted (e.g. a noise-free probe and the noisy image): the geometry is rendered
        once; ``T_rig_head``, ``background_albedo``, ``ambient`` and ``spacing_px`` are then
        those it was made with.
    Other parameters as in `render_target_view`.

    Returns
    -------
    RigImage

    Raises
    ------
    NotImplementedError
        For rig objects other than boxes and plates.
    """
    if prepared is None:
        prepared = rig_radiance(device, rig, T_rig_head=T_rig_head, background_albedo=background_albedo,
                                ambient=ambient, spacing_px=spacing_px)
    T_rig_cam = prepared.T_rig_cam
    T_cam_rig = invert(T_rig_cam)
    front = prepared.front
    image, signal = _lens_and_sensor(device, prepared.radiance, illumination_e=illumination_e, vignetting=vignetting,
                                     rng=rng, noise=noise)
    cam = device.camera
    corners_px, corners_vis = {}, {}
    for tp in rig.targets:
        T = T_cam_rig @ np.asarray(tp.T_rig_board, dtype=float)
        q, ok = cam.project(apply_points(T, tp.target.corners_board()))
        vis = ok & (float(T[:3, 2] @ T[:3, 3]) > 0.0) & _in_image(q, cam.width_px, cam.height_px)
        iu = np.clip(np.rint(q[:, 0]).astype(int), 0, cam.width_px - 1)
        iv = np.clip(np.rint(q[:, 1]).astype(int), 0, cam.height_px - 1)
        vis &= front[iv, iu] == prepared.target_group[tp.name]
        corners_px[tp.name] = q
        corners_vis[tp.name] = vis
    return RigImage(image, corners_px, corners_vis, T_rig_cam, signal)
