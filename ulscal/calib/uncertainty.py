r"""Projection uncertainty of a calibrated camera, and the 3-D point error of the scanner.

Projection uncertainty (mrcal's idea)
-------------------------------------
The intrinsics ``θ = (fx, fy, cx, cy, k1, k2, p1, p2, k3[, k4, k5, k6])`` of an
`IntrinsicsResult` carry a covariance ``Σ_θ`` (``result.covariance``: the Jacobian one, the
board poses eliminated). For a pixel ``q`` of a grid over the image:

1. back-project ``q`` with the estimated intrinsics ``θ̂`` to the ray ``x_n = π⁻¹_θ̂(q)``
   (undistorted normalised coordinates) and put the point on it at depth ``z = distance_m``:
   ``p_cam = z (x_n, 1)``;
2. re-project ``p_cam`` with perturbed intrinsics, ``q(θ) = π_θ(p_cam)``; to first order
   ``Σ_q = J Σ_θ Jᵀ`` with ``J = ∂q/∂θ`` (2 × P) at ``θ̂``, here by central differences of
   the OpenCV projection (`projection_jacobian`).

``σ_q`` (`ProjectionUncertainty.sigma_px`) is the standard deviation in the worst direction,
``sqrt(λ_max(Σ_q))``, px. It is the scatter of the pixel that a point **fixed in the camera
frame** would get from repeated calibrations with the same views and the same corner noise.
For pure intrinsics it does not depend on the distance (``π_θ`` depends only on ``x_n``); the
distance turns it into a lateral error of the point at that depth,
``σ_lat = σ_q · z / sqrt(fx fy)`` (`ProjectionUncertainty.lateral_sigma_m`, small angles).
mrcal's own variant also lets the camera frame move with the boards' frame, which makes the
figure depend on distance; that part is not modelled here.

3-D point error of the scanner
------------------------------
A stripe pixel ``q`` is triangulated as the intersection of its ray with the laser plane
``n · p = d`` (camera frame, in air as at the station). `stripe_point_uncertainty` puts the
plane's points at depths 0.5, 1 and 2 m, projects them (where they fall in the image: the
stripe), and propagates both the intrinsics covariance (the ray of a fixed pixel moves) and
the laser-plane covariance (the plane moves) to the triangulated point:
``Σ_p = J_θ Σ_θ J_θᵀ + J_π Σ_π J_πᵀ``. The laser plane of `ulscal.calib.laser_plane` gives the
covariance of its normal (3 × 3) and the σ of its offset but no normal–offset cross term; the
plane is therefore modelled as turning about the centroid ``c`` of its stripe points (where a
least-squares plane's normal and offset errors are uncorrelated) and shifting along ``n`` with
variance ``max(σ_d² − cᵀ Σ_n c, 0)``. The intrinsics and the plane are treated as independent
although the plane was fitted through the same intrinsics (the station propagates the
intrinsics into the plane's σ): errors that partly cancel near the rig's plates are added, so
the figure is an upper estimate there. The head geometry's covariance is not included.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ProjectionUncertainty", "StripePointUncertainty", "projection_uncertainty", "projection_jacobian",
           "project_normalized_params", "stripe_point_uncertainty", "distortion_corner_effect_px",
           "DEFAULT_GRID", "STRIPE_DISTANCES_M"]

#: Default grid of `projection_uncertainty`: (columns, rows).
DEFAULT_GRID = (16, 12)
#: Depths at which `stripe_point_uncertainty` evaluates the scanner's 3-D point error, m.
STRIPE_DISTANCES_M = (0.5, 1.0, 2.0)

_ALL = ("fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


def project_normalized_params(params, param_names, x_n) -> np.ndarray:
    """OpenCV's projection of undistorted normalised coordinates with intrinsics given as a vector.

    ``q = K D(x_n)``, ``D`` the OpenCV distortion (radial ``(1 + k1 r² + k2 r⁴ + k3 r⁶) /
    (1 + k4 r² + k5 r⁴ + k6 r⁶)``, tangential ``p1``, ``p2``).

    Parameters
    ----------
    params : array_like, shape (P,)
        Values in ``param_names`` order (missing distortion terms are zero).
    param_names : sequence of str
        Names from ``fx_px, fy_px, cx_px, cy_px, k1, k2, p1, p2, k3, k4, k5, k6``.
    x_n : array_like, shape (..., 2)
        Undistorted normalised coordinates ``(X/Z, Y/Z)``.

    Returns
    -------
    q_px : ndarray, shape (..., 2)
    """
    v = dict.fromkeys(_ALL, 0.0)
    v.update({n: float(p) for n, p in zip(param_names, np.asarray(params, dtype=np.float64))})
    x_n = np.asarray(x_n, dtype=np.float64)
    x, y = x_n[..., 0], x_n[..., 1]
    r2 = x * x + y * y
    rad = ((1 + r2 * (v["k1"] + r2 * (v["k2"] + r2 * v["k3"])))
           / (1 + r2 * (v["k4"] + r2 * (v["k5"] + r2 * v["k6"]))))
    xd = x * rad + 2 * v["p1"] * x * y + v["p2"] * (r2 + 2 * x * x)
    yd = y * rad + v["p1"] * (r2 + 2 * y * y) + 2 * v["p2"] * x * y
    return np.stack([v["fx_px"] * xd + v["cx_px"], v["fy_px"] * yd + v["cy_px"]], axis=-1)


def projection_jacobian(params, param_names, x_n, free=None) -> np.ndarray:
    """``∂q/∂θ`` of `project_normalized_params` by central differences, px per unit of each parameter.

    Parameters
    ----------
    params, param_names : as in `project_normalized_params`
    x_n : array_like, shape (..., 2)
    free : sequence of str, optional
        The parameters to differentiate by (default all of ``param_names``).

    Returns
    -------
    J : ndarray, shape (..., 2, F)
        Columns in ``free`` order.
    """
    params = np.asarray(params, dtype=np.float64)
    names = list(param_names)
    free = names if free is None else list(free)
    x_n = np.asarray(x_n, dtype=np.float64)
    J = np.empty(x_n.shape[:-1] + (2, len(free)))
    for j, name in enumerate(free):
        k = names.index(name)
        h = 1e-6 * max(1.0, abs(params[k])) if name.endswith("_px") else 1e-7
        a, b = params.copy(), params.copy()
        a[k] += h
        b[k] -= h
        J[..., j] = (project_normalized_params(a, names, x_n) - project_normalized_params(b, names, x_n)) / (2 * h)
    return J


def _free_cov(result):
    """(free names, their values' vector over all names, covariance (F, F) of the free ones)."""
    names = list(result.param_names)
    free = [n for n in result.free if n in names]
    idx = [names.index(n) for n in free]
    C = np.asarray(result.covariance, dtype=np.float64)[np.ix_(idx, idx)]
    return names, free, C


@dataclass(frozen=True)
class ProjectionUncertainty:
    """The pixel scatter of a point at ``distance_m`` over a grid of the image (`projection_uncertainty`).

    Attributes
    ----------
    distance_m : float
        Depth ``z`` (camera frame) at which the points were put, m.
    grid : (int, int)
        ``(cols, rows)``.
    image_size : (int, int)
        ``(width_px, height_px)``.
    q_px : ndarray, shape (rows, cols, 2)
        Grid pixels (cell centres, OpenCV convention).
    p_cam : ndarray, shape (rows, cols, 3)
        The points, camera frame, m (zeros where not ``valid``).
    cov_px2 : ndarray, shape (rows, cols, 2, 2)
        ``Σ_q``, px².
    sigma_px : ndarray, shape (rows, cols)
        ``sqrt(λ_max(Σ_q))``: σ in the worst direction, px (0 where not ``valid``).
    lateral_sigma_m : ndarray, shape (rows, cols)
        ``sigma_px · distance_m / sqrt(fx fy)``: the same as a lateral error of the point, m.
    valid : ndarray of bool, shape (rows, cols)
        The pixel back-projects inside the distortion model's domain.
    free : tuple of str
        The parameters whose covariance was propagated.
    """

    distance_m: float
    grid: tuple
    image_size: tuple
    q_px: np.ndarray
    p_cam: np.ndarray
    cov_px2: np.ndarray
    sigma_px: np.ndarray
    lateral_sigma_m: np.ndarray
    valid: np.ndarray
    free: tuple

    def _stat(self, a, f) -> float | None:
        a = np.asarray(a)[self.valid]
        return float(f(a)) if a.size else None

    @property
    def max_sigma_px(self) -> float | None:
        return self._stat(self.sigma_px, np.max)

    @property
    def median_sigma_px(self) -> float | None:
        return self._stat(self.sigma_px, np.median)

    @property
    def centre_sigma_px(self) -> float | None:
        """σ at the grid point nearest the image centre."""
        W, H = self.image_size
        d = np.hypot(self.q_px[..., 0] - (W - 1) / 2, self.q_px[..., 1] - (H - 1) / 2)
        d = np.where(self.valid, d, np.inf)
        k = np.unravel_index(int(np.argmin(d)), d.shape)
        return float(self.sigma_px[k]) if self.valid[k] else None

    def summary(self) -> dict:
        """JSON-able figures: distance, grid, median / max / centre σ (px) and the lateral max (m)."""
        return {"distance_m": self.distance_m, "grid": list(self.grid), "max_sigma_px": self.max_sigma_px,
                "median_sigma_px": self.median_sigma_px, "centre_sigma_px": self.centre_sigma_px,
                "max_lateral_sigma_m": self._stat(self.lateral_sigma_m, np.max),
                "n_invalid": int(np.sum(~self.valid)), "sigma": "worst direction, sqrt(lambda_max(cov))",
                "free_parameters": list(self.free)}


def projection_uncertainty(result, distance_m: float = 1.0, grid=DEFAULT_GRID) -> ProjectionUncertainty:
    """Propagate the intrinsics covariance to the pixel of a point at ``distance_m`` (module docstring).

    Parameters
    ----------
    result : IntrinsicsResult
        ``camera``, ``params``, ``param_names``, ``free``, ``covariance``, ``image_size``.
    distance_m : float
        Depth of the points (camera frame), m, > 0.
    grid : (int, int)
        ``(cols, rows)`` of the grid; its points are the cell centres.

    Returns
    -------
    ProjectionUncertainty

    Raises
    ------
    ValueError
        A distance that is not a positive finite number, or a grid that is not two positive integers.
    """
    z = float(distance_m)
    if not np.isfinite(z) or z <= 0:
        raise ValueError(f"distance_m must be a positive finite number; got {distance_m!r}")
    try:
        gc, gr = (int(g) for g in grid)
    except (TypeError, ValueError):
        raise ValueError(f"grid must be (cols, rows); got {grid!r}") from None
    if gc < 1 or gr < 1:
        raise ValueError(f"grid must be two positive integers (cols, rows); got {grid!r}")
    W, H = (int(s) for s in result.image_size)
    u = (np.arange(gc) + 0.5) * W / gc - 0.5
    v = (np.arange(gr) + 0.5) * H / gr - 0.5
    q = np.stack(np.meshgrid(u, v, indexing="xy"), axis=-1)             # (rows, cols, 2)
    x_n, valid = result.camera.pixel_to_normalized(q)
    names, free, C = _free_cov(result)
    J = projection_jacobian(result.params, names, x_n, free)          # (rows, cols, 2, F)
    cov = J @ C @ np.swapaxes(J, -1, -2)
    cov = np.where(valid[..., None, None], 0.5 * (cov + np.swapaxes(cov, -1, -2)), 0.0)
    lam = np.linalg.eigvalsh(cov)[..., -1]
    sigma = np.sqrt(np.clip(lam, 0.0, None))
    p = np.concatenate([x_n * z, np.full(x_n.shape[:-1] + (1,), z)], axis=-1)
    p = np.where(valid[..., None], p, 0.0)
    f = float(np.sqrt(result.camera.fx_px * result.camera.fy_px))
    return ProjectionUncertainty(z, (gc, gr), (W, H), q, p, cov, sigma, sigma * z / f, valid, tuple(free))


def distortion_corner_effect_px(result) -> dict:
    """Per free distortion term, how far ±1 σ of it alone moves the image corner it moves most, px.

    The corners are the four outermost pixel centres, back-projected with the estimated
    intrinsics; the effect of a term is ``σ_k · max |∂q/∂θ_k|`` over them (the other terms held).

    Returns
    -------
    dict name → {"value", "sigma", "sigma_corner_px", "value_corner_px"}
        ``value_corner_px`` is the shift the estimated value itself makes there.
    """
    W, H = (int(s) for s in result.image_size)
    corners = np.array([[0.0, 0.0], [W - 1.0, 0.0], [0.0, H - 1.0], [W - 1.0, H - 1.0]])
    x_n, ok = result.camera.pixel_to_normalized(corners)
    names = list(result.param_names)
    dist_free = [n for n in result.free if not n.endswith("_px")]
    out = {}
    if not np.any(ok) or not dist_free:
        return out
    J = projection_jacobian(result.params, names, x_n[ok], dist_free)      # (k, 2, F)
    gain = np.linalg.norm(J, axis=1).max(axis=0)                          # (F,) px per unit
    for j, n in enumerate(dist_free):
        val, sig = float(result.params[names.index(n)]), float(result.sigma[names.index(n)])
        out[n] = {"value": val, "sigma": sig, "sigma_corner_px": float(sig * gain[j]),
                  "value_corner_px": float(abs(val) * gain[j])}
    return out


# ------------------------------------------------------------------------------ the scanner's 3-D points
@dataclass(frozen=True)
class StripePointUncertainty:
    """The 3-D error of triangulated stripe points at one depth (`stripe_point_uncertainty`).

    Attributes
    ----------
    distance_m : float
        Depth (camera frame z) of the points, m.
    q_px : ndarray, shape (N, 2)
        Where the laser plane's points at that depth fall in the image (the stripe).
    p_cam : ndarray, shape (N, 3)
        The points, camera frame, m.
    sigma_m : ndarray, shape (N,)
        ``sqrt(trace Σ_p)``: total 1-σ 3-D error, m.
    sigma_intrinsics_m, sigma_plane_m : ndarray, shape (N,)
        The parts of the intrinsics and of the laser plane alone.
    sigma_depth_m : ndarray, shape (N,)
        σ of the point's z (depth).
    """

    distance_m: float
    q_px: np.ndarray
    p_cam: np.ndarray
    sigma_m: np.ndarray
    sigma_intrinsics_m: np.ndarray
    sigma_plane_m: np.ndarray
    sigma_depth_m: np.ndarray

    def summary(self) -> dict:
        def st(a):
            return {"median": float(np.median(a)), "max": float(np.max(a))} if a.size else None

        return {"distance_m": self.distance_m, "n_points": int(self.q_px.shape[0]),
                "rows_px": [float(self.q_px[:, 1].min()), float(self.q_px[:, 1].max())] if self.q_px.size else None,
                "sigma_m": st(self.sigma_m), "sigma_intrinsics_m": st(self.sigma_intrinsics_m),
                "sigma_plane_m": st(self.sigma_plane_m), "sigma_depth_m": st(self.sigma_depth_m)}


def stripe_point_uncertainty(result, laser_plane, distances_m=STRIPE_DISTANCES_M, *, n_rows: int = 25) -> list:
    """The 3-D error of the scanner's triangulated points where the stripe falls at each depth.

    Parameters
    ----------
    result : IntrinsicsResult
    laser_plane : LaserPlane
        ``normal_cam`` (3,), ``offset_cam_m``, ``normal_cov`` (3, 3), ``offset_sigma_m`` and
        ``points_cam`` (M, 3) (its inlier points: their centroid is the pivot of the plane's
        errors; the camera origin's foot on the plane without them).
    distances_m : sequence of float
        Depths, m.
    n_rows : int
        Points per depth, spread over the image height (those that fall in the image are kept).

    Returns
    -------
    list of StripePointUncertainty
        One per depth; one with no points when the stripe at that depth is outside the image.
    """
    cam = result.camera
    W, H = cam.width_px, cam.height_px
    n = np.asarray(laser_plane.normal_cam, dtype=np.float64)
    n = n / np.linalg.norm(n)
    d = float(laser_plane.offset_cam_m)
    pts = getattr(laser_plane, "points_cam", None)
    c = np.asarray(pts, dtype=np.float64).mean(axis=0) if pts is not None and len(pts) else n * d
    c = c - (n @ c - d) * n                                   # on the plane
    Sn = np.asarray(laser_plane.normal_cov, dtype=np.float64)
    var_c = max(float(laser_plane.offset_sigma_m) ** 2 - float(c @ Sn @ c), 0.0)
    # tangent basis of the normal; the normal's covariance projected on it
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    E = np.stack([e1, e2], axis=1)                            # (3, 2)
    C_pl = np.zeros((3, 3))
    C_pl[:2, :2] = E.T @ Sn @ E
    C_pl[2, 2] = var_c
    names, free, C_th = _free_cov(result)
    params = np.asarray(result.params, dtype=np.float64)

    def triangulate(x_n, nn, cc):
        r = np.concatenate([x_n, np.ones(x_n.shape[:-1] + (1,))], axis=-1)
        t = (nn @ cc) / (r @ nn)
        return r * t[..., None]

    out = []
    for z in distances_m:
        z = float(z)
        # points of the plane at depth z: n_x x + n_y y = d - n_z z, y over the image height
        yv = (np.linspace(0, H - 1, n_rows) - cam.cy_px) / cam.fy_px * z
        if abs(n[0]) < 1e-9:
            out.append(StripePointUncertainty(z, *(np.zeros((0, k)) for k in (2, 3)), *(np.zeros(0),) * 4))
            continue
        xv = (d - n[1] * yv - n[2] * z) / n[0]
        p = np.column_stack([xv, yv, np.full_like(yv, z)])
        q, ok = cam.project(p)
        ok &= (q[:, 0] >= -0.5) & (q[:, 0] <= W - 0.5) & (q[:, 1] >= -0.5) & (q[:, 1] <= H - 0.5)
        q, p = q[ok], p[ok]
        if not len(q):
            out.append(StripePointUncertainty(z, q, p, *(np.zeros(0),) * 4))
            continue
        x_n, okn = cam.pixel_to_normalized(q)
        x_n = np.where(okn[:, None], x_n, p[:, :2] / z)
        # intrinsics: the pixel q fixed, θ perturbed → x_n(θ) moves by −(∂q/∂x_n)⁻¹ ∂q/∂θ δθ
        Jq = projection_jacobian(params, names, x_n, free)                    # (N, 2, F)
        h = 1e-7
        Jx = np.empty((len(q), 2, 2))
        for k in range(2):
            dx = np.zeros(2)
            dx[k] = h
            Jx[..., k] = (project_normalized_params(params, names, x_n + dx)
                          - project_normalized_params(params, names, x_n - dx)) / (2 * h)
        dxn_dth = -np.linalg.solve(Jx, Jq)                                    # (N, 2, F)
        J_th = np.empty((len(q), 3, 2))
        for k in range(2):
            dx = np.zeros(2)
            dx[k] = h
            J_th[..., k] = (triangulate(x_n + dx, n, c) - triangulate(x_n - dx, n, c)) / (2 * h)
        Jp_th = J_th @ dxn_dth                                                # (N, 3, F)
        # plane: rotations of n by small angles about e2 (n → n + a e1) and e1 (n → n + b e2), shift s along n
        J_pl = np.empty((len(q), 3, 3))
        hp = 1e-7
        for k, (dn, dc) in enumerate(((e1, 0.0), (e2, 0.0), (np.zeros(3), 1.0))):
            na, nb = n + hp * dn, n - hp * dn
            ca, cb = c + hp * dc * n, c - hp * dc * n
            J_pl[..., k] = (triangulate(x_n, na / np.linalg.norm(na), ca)
                            - triangulate(x_n, nb / np.linalg.norm(nb), cb)) / (2 * hp)
        S_th = Jp_th @ C_th @ np.swapaxes(Jp_th, -1, -2)
        S_pl = J_pl @ C_pl @ np.swapaxes(J_pl, -1, -2)
        tr_th = np.sqrt(np.clip(np.trace(S_th, axis1=-2, axis2=-1), 0, None))
        tr_pl = np.sqrt(np.clip(np.trace(S_pl, axis1=-2, axis2=-1), 0, None))
        S = S_th + S_pl
        out.append(StripePointUncertainty(z, q, p, np.sqrt(np.clip(np.trace(S, axis1=-2, axis2=-1), 0, None)),
                                          tr_th, tr_pl, np.sqrt(np.clip(S[:, 2, 2], 0, None))))
    return out
