r"""Least-squares fits of planes, lines, circles, spheres and cylinders, plain and with RANSAC.

Every fit takes points in one Cartesian frame (any frame: the results are expressed in the same
frame as the input) in metres, and returns either a result dataclass (truthy) or a `FitFailure`
(falsy, carrying a message). A degenerate or failed fit never raises and never returns numbers::

    fit = fit_plane(points)
    if not fit:
        log.warning("plane fit failed: %s", fit.message)

Only a malformed call raises: `ulscal.errors.ShapeError` for arrays of the wrong shape,
`ValueError` for nonsensical arguments (a negative threshold, say).

Residuals
---------
Every result has ``residuals(points)``, the orthogonal (geometric) distance of each point to the
fitted model, signed where the model has an inside and an outside:

==========  ======================================================  ====================
model       residual                                                sign
==========  ======================================================  ====================
plane       ``n · x - d``                                           + on the normal side
line        ``|(x - p) - ((x - p) · u) u|``                          always ≥ 0
circle      ``|x - c| - r``                                         + outside
sphere      ``|x - c| - r``                                         + outside
cylinder    ``|(x - p) - ((x - p) · a) a| - r``                      + outside
==========  ======================================================  ====================

``rms_m`` is the plain root mean square of these residuals over the points the model was fitted
to (the inliers), ``sqrt(sum(r²) / n_inliers)``, without a degrees-of-freedom correction.

Methods
-------
Planes and lines are fitted by SVD of the centred points (total least squares, exact minimiser of
the orthogonal distances). Circles, spheres and cylinders start from an algebraic fit (Kåsa for
circles and spheres; a search over axis directions with a Kåsa circle fit of the projected points
for cylinders, after Eberly, "Fitting 3D Data with a Cylinder") and are refined by
Levenberg-Marquardt (`scipy.optimize.least_squares`) on the geometric residuals above, so the
result minimises the sum of squared orthogonal distances. Work is done on points centred on their
centroid and scaled by their spread, so results do not depend on the units or the origin.

Degeneracy thresholds are relative to the point spread ``s`` (the RMS distance of the points from
their centroid): points are *coincident* when ``s`` is below a few ulps of the largest coordinate,
*collinear* / *coplanar* when the relevant singular value of the centred points falls below
``1e-9`` times the largest one, and a circle, sphere or cylinder whose radius exceeds ``1e6 s``
is rejected as unbounded (the points are on a line or plane to within the precision of the fit).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields, is_dataclass, replace
from typing import Callable, ClassVar

import numpy as np
from scipy.optimize import least_squares

from ulscal.errors import ShapeError
from ulscal.geometry._checks import as_vectors

__all__ = [
    "FitFailure",
    "PlaneFit",
    "LineFit",
    "CircleFit",
    "SphereFit",
    "CylinderFit",
    "fit_plane",
    "fit_line",
    "fit_circle",
    "fit_sphere",
    "fit_cylinder",
    "ransac",
    "fit_plane_ransac",
    "fit_line_ransac",
    "fit_circle_ransac",
    "fit_sphere_ransac",
    "fit_cylinder_ransac",
]

#: Relative singular-value threshold below which points count as collinear / coplanar.
_DEGENERACY_RTOL = 1e-9
#: Largest accepted radius of a circle, sphere or cylinder, in units of the point spread.
_MAX_RADIUS_RATIO = 1e6
#: Spread (relative to the largest coordinate magnitude) below which points are coincident.
_COINCIDENT_RTOL = 64 * np.finfo(np.float64).eps
#: Number of axis directions on the hemisphere searched to initialise a cylinder fit.
_CYLINDER_N_DIRECTIONS = 400
#: Largest number of points used in the cylinder axis search (the refinement uses all).
_CYLINDER_SEARCH_MAX_POINTS = 1000
#: Number of distinct axis candidates refined by Levenberg-Marquardt in a cylinder fit.
_CYLINDER_N_CANDIDATES = 3


# --------------------------------------------------------------------------------------------
# Result types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, repr=False)
class FitFailure:
    """A fit that has no answer: falsy, with a message saying why.

    Attributes
    ----------
    message : str
        What went wrong, in words (e.g. ``"plane fit: points are collinear ..."``).
    n_points : int or None
        Number of points handed to the fit, where known.
    """

    message: str
    n_points: int | None = None

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        extra = "" if self.n_points is None else f", n_points={self.n_points}"
        return f"FitFailure({self.message!r}{extra})"

    __str__ = __repr__


def _fmt(v) -> str:
    if isinstance(v, np.ndarray) and v.ndim > 1:
        return f"<array {v.shape}>"
    if isinstance(v, np.ndarray):
        return np.array2string(v, precision=6, separator=", ", suppress_small=False)
    if isinstance(v, float):
        return f"{v:.6g}"
    return repr(v)


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class _FitResult:
    """Fields common to every successful fit (see the subclasses)."""

    rms_m: float
    n_inliers: int
    inlier_mask: np.ndarray | None = None

    def __post_init__(self):
        # Own read-only copies, so that a frozen result cannot be changed through its arrays.
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = np.array(v, dtype=bool if f.name == "inlier_mask" else np.float64)
                v.setflags(write=False)
                object.__setattr__(self, f.name, v)

    def __bool__(self) -> bool:
        return True

    def __repr__(self) -> str:
        common = {"rms_m", "n_inliers", "inlier_mask"}
        parts = [
            f"{f.name}={_fmt(getattr(self, f.name))}" for f in fields(self) if f.name not in common
        ]
        parts.append(f"rms_m={_fmt(self.rms_m)}")
        parts.append(f"n_inliers={self.n_inliers}")
        if self.inlier_mask is not None:
            parts.append(f"inlier_mask=<{int(self.inlier_mask.sum())} of {self.inlier_mask.size}>")
        return f"{type(self).__name__}({', '.join(parts)})"

    def residuals(self, points) -> np.ndarray:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class PlaneFit(_FitResult):
    r"""A plane ``normal · x = offset_m``.

    Attributes
    ----------
    normal : ndarray, shape (3,)
        Unit normal, in the frame of the input points. Oriented so that ``offset_m ≥ 0`` (it points
        from the origin towards the plane); for a plane through the origin the largest component
        is made positive.
    offset_m : float
        Signed distance ``d`` of the plane from the origin along ``normal`` (m).
    centroid : ndarray, shape (3,)
        Centroid of the fitted points (m); it lies on the plane.
    normal_cov : ndarray, shape (3, 3)
        First-order covariance of ``normal`` (rad², rank 2, in the plane), see Notes.
    normal_sigma_rad : float
        1-σ total angular uncertainty of ``normal``: ``sqrt(trace(normal_cov))``, the expected
        RMS of the angle between the fitted and the true normal (rad). Infinite (unknown) for a 3-point fit.
    offset_sigma_m : float
        1-σ uncertainty of ``offset_m`` (m), ``sqrt(σ²/N + cᵀ normal_cov c)`` with ``c`` the
        centroid. Infinite (unknown) for a 3-point fit.
    rms_m : float
        RMS of the orthogonal residuals of the fitted points (m).
    n_inliers : int
        Number of points fitted.
    inlier_mask : ndarray of bool, shape (N,), or None
        Which input points are inliers (RANSAC fits only), else None.

    Notes
    -----
    With centred points ``u_i = x_i - c``, the scatter matrix ``S = Σ u_i u_iᵀ`` has eigenvalues
    ``λ₁ ≥ λ₂ ≥ λ₃`` with eigenvectors ``e₁, e₂, n``. For noise of standard deviation σ along
    the normal, a tilt of the normal towards ``e_k`` is the slope of the residuals against
    ``u·e_k``, with variance ``σ² / λ_k``, so

        ``normal_cov = σ̂² (e₁e₁ᵀ/λ₁ + e₂e₂ᵀ/λ₂)``, i.e. ``σ̂²`` times the inverse of the in-plane
        scatter, with ``σ̂² = Σ r_i² / (N - 3)``,

    and the angle θ between fitted and true normals has ``E[θ²] = σ² (1/λ₁ + 1/λ₂)``. In-plane
    noise does not enter to first order.
    """

    normal: np.ndarray
    offset_m: float
    centroid: np.ndarray
    normal_cov: np.ndarray
    normal_sigma_rad: float
    offset_sigma_m: float

    def residuals(self, points) -> np.ndarray:
        """Signed distances ``normal · x - offset_m`` (m) of ``points`` (..., 3) → shape (...)."""
        p = as_vectors(points, 3, "points")
        return p @ self.normal - self.offset_m


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class LineFit(_FitResult):
    """A 3-D line ``point + t · direction``.

    Attributes
    ----------
    point : ndarray, shape (3,)
        The point of the line nearest the centroid of the fitted points (m).
    direction : ndarray, shape (3,)
        Unit direction; its largest component is positive.
    rms_m, n_inliers, inlier_mask
        As for `PlaneFit`. A 3-D line has no sides, so its residuals are the unsigned distances
        and ``rms_m`` collects both perpendicular noise components (≈ √2 σ for isotropic σ).
    """

    point: np.ndarray
    direction: np.ndarray

    def residuals(self, points) -> np.ndarray:
        """Orthogonal distances (m, ≥ 0) of ``points`` (..., 3) from the line → shape (...)."""
        p = as_vectors(points, 3, "points") - self.point
        perp = p - (p @ self.direction)[..., None] * self.direction
        return np.linalg.norm(perp, axis=-1)


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class _RoundFit(_FitResult):
    """Fields and residuals common to `CircleFit` (``_dim`` 2) and `SphereFit` (``_dim`` 3)."""

    _dim: ClassVar[int]

    center: np.ndarray
    radius_m: float

    def residuals(self, points) -> np.ndarray:
        """Signed radial distances ``|x - center| - radius_m`` (m) of ``points`` (..., D), with
        D = 2 for a circle and 3 for a sphere."""
        p = as_vectors(points, self._dim, "points")
        return np.linalg.norm(p - self.center, axis=-1) - self.radius_m


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class CircleFit(_RoundFit):
    """A circle in the plane.

    Attributes
    ----------
    center : ndarray, shape (2,)
        Centre (m), in the 2-D frame of the input points.
    radius_m : float
        Radius (m).
    rms_m, n_inliers, inlier_mask
        As for `PlaneFit`.
    """

    _dim = 2


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class SphereFit(_RoundFit):
    """A sphere.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre (m), in the frame of the input points.
    radius_m : float
        Radius (m).
    rms_m, n_inliers, inlier_mask
        As for `PlaneFit`.
    """

    _dim = 3


@dataclass(frozen=True, eq=False, kw_only=True, repr=False)
class CylinderFit(_FitResult):
    """An infinite circular cylinder.

    Attributes
    ----------
    point_on_axis : ndarray, shape (3,)
        The point of the axis nearest the centroid of the fitted points (m).
    axis : ndarray, shape (3,)
        Unit axis direction; its largest component is positive.
    radius_m : float
        Radius (m).
    rms_m, n_inliers, inlier_mask
        As for `PlaneFit`.
    """

    point_on_axis: np.ndarray
    axis: np.ndarray
    radius_m: float

    def residuals(self, points) -> np.ndarray:
        """Signed distances (m) from the surface, + outside, of ``points`` (..., 3) → (...)."""
        p = as_vectors(points, 3, "points") - self.point_on_axis
        perp = p - (p @ self.axis)[..., None] * self.axis
        return np.linalg.norm(perp, axis=-1) - self.radius_m


# --------------------------------------------------------------------------------------------
# Shared helpers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Prepared:
    """Points checked and centred: ``x = centroid + X``; ``s``/``vt`` from the SVD of ``X``."""

    p: np.ndarray  # (N, D) the points
    centroid: np.ndarray  # (D,)
    X: np.ndarray  # (N, D) centred points
    s: np.ndarray  # (D,) singular values of X, descending
    vt: np.ndarray  # (D, D) right singular vectors (rows)
    spread: float  # RMS distance of the points from the centroid


def _as_point_array(points, dim: int, name: str = "points") -> np.ndarray:
    p = as_vectors(points, dim, name)
    if p.ndim != 2:
        raise ShapeError(f"{name} must have shape (N, {dim}); got {p.shape}")
    return p


def _prepare(points, dim: int, min_points: int, what: str) -> _Prepared | FitFailure:
    """Shape-check ``points`` (N, dim) and return them centred, or a `FitFailure` if unusable."""
    p = _as_point_array(points, dim)
    n = p.shape[0]
    if n < min_points:
        return FitFailure(f"{what} fit needs at least {min_points} points; got {n}", n_points=n)
    finite = np.isfinite(p)
    if not finite.all():
        bad_rows = int(np.count_nonzero(~finite.all(axis=1)))
        return FitFailure(
            f"{what} fit: {bad_rows} of {n} points hold NaN or infinite coordinates; "
            "remove them before fitting",
            n_points=n,
        )
    centroid = p.mean(axis=0)
    X = p - centroid
    spread = float(np.sqrt(np.einsum("ij,ij->", X, X) / n))
    scale = float(np.max(np.abs(p)))
    if spread <= _COINCIDENT_RTOL * scale or spread == 0.0:
        return FitFailure(f"{what} fit: all {n} points coincide", n_points=n)
    _, s, vt = np.linalg.svd(X, full_matrices=False)
    return _Prepared(p=p, centroid=centroid, X=X, s=s, vt=vt, spread=spread)


def _canonical_sign(v: np.ndarray) -> np.ndarray:
    """``v`` or ``-v``, whichever has its largest-magnitude component positive."""
    return -v if v[np.argmax(np.abs(v))] < 0 else v


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r * r)))


def _flatness(prep: _Prepared, k: int) -> float:
    """Singular value ``k`` of the centred points relative to the largest one."""
    return float(prep.s[k] / prep.s[0])


# --------------------------------------------------------------------------------------------
# Plane and line (SVD)
# --------------------------------------------------------------------------------------------


def fit_plane(points) -> PlaneFit | FitFailure:
    r"""Least-squares plane through ``points``, minimising the orthogonal distances.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in any Cartesian frame (m); N ≥ 3.

    Returns
    -------
    PlaneFit or FitFailure
        The plane ``normal · x = offset_m`` in the frame of ``points``, with the uncertainty of
        the normal (see `PlaneFit`); or a falsy `FitFailure` for fewer than 3 points, non-finite
        coordinates, coincident or collinear points.

    Raises
    ------
    ShapeError
        If ``points`` is not of shape (N, 3).
    """
    prep = _prepare(points, 3, 3, "plane")
    if not prep:
        return prep
    n_pts = prep.p.shape[0]
    if _flatness(prep, 1) < _DEGENERACY_RTOL:
        return FitFailure(
            "plane fit: points are collinear (second singular value "
            f"{_flatness(prep, 1):.2e} of the first), the plane is undetermined",
            n_points=n_pts,
        )
    e1, e2, normal = prep.vt
    offset = float(normal @ prep.centroid)
    if abs(offset) <= _DEGENERACY_RTOL * prep.spread:  # through the origin: sign by convention
        normal = _canonical_sign(normal)
    elif offset < 0:
        normal = -normal
    offset = float(normal @ prep.centroid)
    r = prep.X @ normal
    ssr = float(r @ r)
    lam1, lam2 = prep.s[0] ** 2, prep.s[1] ** 2
    dof = n_pts - 3
    c = prep.centroid
    if dof > 0:
        sigma2 = ssr / dof
        cov = sigma2 * (np.outer(e1, e1) / lam1 + np.outer(e2, e2) / lam2)
        normal_sigma = math.sqrt(sigma2 * (1.0 / lam1 + 1.0 / lam2))
        offset_sigma = math.sqrt(sigma2 / n_pts + c @ cov @ c)
    else:
        # Three points leave no residual degree of freedom: the noise, hence the
        # uncertainty, is unknown, reported as unbounded rather than as zero.
        cov = np.full((3, 3), math.inf)
        normal_sigma = offset_sigma = math.inf
    return PlaneFit(
        normal=normal,
        offset_m=offset,
        centroid=prep.centroid,
        normal_cov=cov,
        normal_sigma_rad=normal_sigma,
        offset_sigma_m=offset_sigma,
        rms_m=math.sqrt(ssr / n_pts),
        n_inliers=n_pts,
    )


def fit_line(points) -> LineFit | FitFailure:
    """Least-squares 3-D line through ``points``, minimising the orthogonal distances.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in any Cartesian frame (m); N ≥ 2.

    Returns
    -------
    LineFit or FitFailure
        The line through the centroid along the principal direction, in the frame of ``points``;
        or a falsy `FitFailure` for fewer than 2 points, non-finite coordinates or coincident
        points.

    Raises
    ------
    ShapeError
        If ``points`` is not of shape (N, 3).
    """
    prep = _prepare(points, 3, 2, "line")
    if not prep:
        return prep
    direction = _canonical_sign(prep.vt[0])
    t = prep.X @ direction
    perp = prep.X - t[:, None] * direction
    return LineFit(
        point=prep.centroid,
        direction=direction,
        rms_m=math.sqrt(float(np.einsum("ij,ij->", perp, perp)) / prep.p.shape[0]),
        n_inliers=prep.p.shape[0],
    )


# --------------------------------------------------------------------------------------------
# Circle and sphere (Kåsa + Levenberg-Marquardt)
# --------------------------------------------------------------------------------------------


def _kasa(q: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Algebraic circle / sphere fit of ``q`` (N, D): minimises Σ (|q - c|² - r²)²."""
    A = np.hstack([2.0 * q, np.ones((q.shape[0], 1))])
    b = np.einsum("ij,ij->i", q, q)
    beta, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = beta[:-1]
    r2 = beta[-1] + c @ c
    if not (np.isfinite(r2) and r2 > 0):
        return None
    return c, math.sqrt(r2)


def _radial_refine(q: np.ndarray, c0: np.ndarray, r0: float):
    """Levenberg-Marquardt on the residuals ``|q - c| - r``; returns the `OptimizeResult`."""
    d = q.shape[1]

    def fun(x):
        return np.linalg.norm(q - x[:d], axis=1) - x[d]

    def jac(x):
        diff = q - x[:d]
        dist = np.linalg.norm(diff, axis=1)
        dist = np.where(dist > 0, dist, 1.0)
        J = np.empty((q.shape[0], d + 1))
        J[:, :d] = -diff / dist[:, None]
        J[:, d] = -1.0
        return J

    x0 = np.append(c0, r0)
    return least_squares(fun, x0, jac=jac, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)


def _fit_round(points, cls: type[_RoundFit], what: str) -> _RoundFit | FitFailure:
    """Shared circle (`CircleFit`, dim 2) / sphere (`SphereFit`, dim 3) fit → ``cls`` or FitFailure."""
    dim = cls._dim
    min_points = dim + 1
    prep = _prepare(points, dim, min_points, what)
    if not prep:
        return prep
    n_pts = prep.p.shape[0]
    flat = _flatness(prep, dim - 1)
    if flat < _DEGENERACY_RTOL:
        kind = "collinear" if dim == 2 else "coplanar"
        return FitFailure(
            f"{what} fit: points are {kind} (smallest singular value {flat:.2e} of the largest), "
            f"the {what} is undetermined",
            n_points=n_pts,
        )
    q = prep.X / prep.spread
    init = _kasa(q)
    if init is None:
        return FitFailure(
            f"{what} fit: algebraic initialisation found no real {what}", n_points=n_pts
        )
    sol = _radial_refine(q, *init)
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        return FitFailure(
            f"{what} fit: geometric refinement did not converge ({sol.message})", n_points=n_pts
        )
    c, r = sol.x[:dim], abs(float(sol.x[dim]))
    if r > _MAX_RADIUS_RATIO or not r > 0:
        return FitFailure(
            f"{what} fit: radius {r:.3g} times the point spread is unbounded; the points lie on a "
            f"{'line' if dim == 2 else 'plane'} to within the fit precision",
            n_points=n_pts,
        )
    center = prep.centroid + prep.spread * c
    radius = prep.spread * r
    rms = _rms(np.linalg.norm(prep.p - center, axis=1) - radius)
    return cls(center=center, radius_m=radius, rms_m=rms, n_inliers=n_pts)


def fit_circle(points_2d) -> CircleFit | FitFailure:
    """Least-squares circle through 2-D points, minimising the radial (orthogonal) distances.

    Parameters
    ----------
    points_2d : array_like, shape (N, 2)
        Points in any 2-D Cartesian frame (m); N ≥ 3.

    Returns
    -------
    CircleFit or FitFailure
        The circle in the frame of ``points_2d``; or a falsy `FitFailure` for fewer than 3
        points, non-finite coordinates, coincident or collinear points, or a radius beyond
        ``1e6`` times the point spread.

    Raises
    ------
    ShapeError
        If ``points_2d`` is not of shape (N, 2).
    """
    return _fit_round(points_2d, CircleFit, "circle")


def fit_sphere(points) -> SphereFit | FitFailure:
    """Least-squares sphere through 3-D points, minimising the radial (orthogonal) distances.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in any Cartesian frame (m); N ≥ 4.

    Returns
    -------
    SphereFit or FitFailure
        The sphere in the frame of ``points``; or a falsy `FitFailure` for fewer than 4 points,
        non-finite coordinates, coincident or coplanar points, or a radius beyond ``1e6`` times
        the point spread.

    Raises
    ------
    ShapeError
        If ``points`` is not of shape (N, 3).
    """
    return _fit_round(points, SphereFit, "sphere")


# --------------------------------------------------------------------------------------------
# Cylinder
# --------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _hemisphere_directions(m: int) -> np.ndarray:
    """``m`` near-uniform unit vectors (m, 3) on the hemisphere z ≥ 0 (Fibonacci lattice)."""
    i = np.arange(m) + 0.5
    z = 1.0 - i / m  # uniform in (0, 1]
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    rho = np.sqrt(1.0 - z * z)
    w = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    w.setflags(write=False)
    return w


def _perp_basis(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors ``u, v`` (..., 3) making ``(u, v, w)`` right-handed orthonormal (``w`` unit)."""
    helper = np.where((np.abs(w[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = np.cross(w, helper)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(w, u)
    return u, v


def _cylinder_axis_candidates(q: np.ndarray, extra: np.ndarray, k: int) -> np.ndarray:
    """Up to ``k`` distinct axis directions (k, 3) that best fit ``q`` (N, 3) by Kåsa error.

    For each direction ``w`` the points are projected onto the plane ⟂ ``w`` and fitted with an
    algebraic circle; the error is normalised by ``4 r²`` to approximate the geometric one.
    """
    if q.shape[0] > _CYLINDER_SEARCH_MAX_POINTS:
        q = q[np.linspace(0, q.shape[0] - 1, _CYLINDER_SEARCH_MAX_POINTS).astype(int)]
    W = np.vstack([_hemisphere_directions(_CYLINDER_N_DIRECTIONS), extra])
    U, V = _perp_basis(W)
    a = q @ U.T  # (N, M)
    b = q @ V.T
    z = a * a + b * b
    n = q.shape[0]
    saa, sab, sbb = (a * a).sum(0), (a * b).sum(0), (b * b).sum(0)
    sa, sb = a.sum(0), b.sum(0)
    ata = np.empty((W.shape[0], 3, 3))
    ata[:, 0, 0], ata[:, 0, 1], ata[:, 0, 2] = saa, sab, sa
    ata[:, 1, 0], ata[:, 1, 1], ata[:, 1, 2] = sab, sbb, sb
    ata[:, 2, 0], ata[:, 2, 1], ata[:, 2, 2] = sa, sb, n
    atz = np.stack([(a * z).sum(0), (b * z).sum(0), z.sum(0)], axis=1)
    beta = np.einsum("mij,mj->mi", np.linalg.pinv(ata), atz)
    res = z - (a * beta[:, 0] + b * beta[:, 1] + beta[:, 2])
    cx, cy = beta[:, 0] / 2.0, beta[:, 1] / 2.0
    r2 = beta[:, 2] + cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(r2 > 0, (res * res).sum(0) / (4.0 * r2), np.inf)
    g = np.where(np.isfinite(g), g, np.inf)
    # Pick distinct minima: after each pick, blank out directions within a few grid spacings.
    cos_sep = math.cos(3.0 * math.sqrt(2.0 * math.pi / _CYLINDER_N_DIRECTIONS))
    picks = []
    for _ in range(k):
        j = int(np.argmin(g))
        if not np.isfinite(g[j]):
            break
        picks.append(W[j])
        g = np.where(np.abs(W @ W[j]) > cos_sep, np.inf, g)
    return np.array(picks).reshape(-1, 3)


def _refine_cylinder(q: np.ndarray, a0: np.ndarray):
    """Fit a cylinder to ``q`` (N, 3) starting from axis ``a0``; → (axis, point, r, cost) or None.

    Parameters: axis ``∝ a0 + t₁e₁ + t₂e₂`` and point ``s₁e₁ + s₂e₂`` in the plane ⟂ ``a0``
    through the origin (the centroid), and the radius.
    """
    e1, e2 = _perp_basis(a0)
    uv = np.stack([q @ e1, q @ e2], axis=1)
    init = _kasa(uv)
    if init is None:
        return None
    (cu, cv), r0 = init

    def parts(x):
        a_raw = a0 + x[0] * e1 + x[1] * e2
        a_norm = np.linalg.norm(a_raw)
        a = a_raw / a_norm
        d = q - (x[2] * e1 + x[3] * e2)
        along = d @ a
        perp = d - along[:, None] * a
        dist = np.linalg.norm(perp, axis=1)
        return a_norm, along, perp, dist

    def fun(x):
        return parts(x)[3] - x[4]

    def jac(x):
        # f = |w| - r with w = d - (d·a)a, d = q - c:  ∂f/∂s_k = -n̂·e_k,
        # ∂f/∂t_k = -(d·a)(n̂·e_k)/|a_raw|, ∂f/∂r = -1, where n̂ = w/|w|.
        a_norm, along, perp, dist = parts(x)
        nhat = perp / np.where(dist > 0, dist, 1.0)[:, None]
        n1, n2 = nhat @ e1, nhat @ e2
        J = np.empty((q.shape[0], 5))
        J[:, 0] = -along * n1 / a_norm
        J[:, 1] = -along * n2 / a_norm
        J[:, 2] = -n1
        J[:, 3] = -n2
        J[:, 4] = -1.0
        return J

    sol = least_squares(
        fun, np.array([0.0, 0.0, cu, cv, r0]), jac=jac, method="lm",
        xtol=1e-12, ftol=1e-12, gtol=1e-12,
    )
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        return None
    x = sol.x
    a = a0 + x[0] * e1 + x[1] * e2
    a = a / np.linalg.norm(a)
    return a, x[2] * e1 + x[3] * e2, abs(float(x[4])), float(sol.cost)


def _unit_axis_guess(axis_guess) -> np.ndarray:
    g = as_vectors(axis_guess, 3, "axis_guess")
    if g.shape != (3,):
        raise ShapeError(f"axis_guess must have shape (3,); got {g.shape}")
    norm = float(np.linalg.norm(g))
    if not (np.isfinite(norm) and norm > 0):
        raise ValueError(f"axis_guess must be a finite non-zero vector; got {g}")
    return g / norm


def fit_cylinder(points, axis_guess=None) -> CylinderFit | FitFailure:
    """Least-squares circular cylinder through ``points``, minimising the orthogonal distances.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Points in any Cartesian frame (m); N ≥ 5.
    axis_guess : array_like, shape (3,), optional
        Approximate axis direction (any length, any sign), in the frame of ``points``. When
        given, the refinement starts from it only; otherwise a hemisphere of directions is
        searched and the best few are refined.

    Returns
    -------
    CylinderFit or FitFailure
        The cylinder in the frame of ``points``; or a falsy `FitFailure` for fewer than 5 points,
        non-finite coordinates, coincident, collinear or coplanar points (a single planar profile
        does not determine the axis), a failed refinement, or a radius beyond ``1e6`` times the
        point spread.

    Raises
    ------
    ShapeError
        If ``points`` is not of shape (N, 3) or ``axis_guess`` not of shape (3,).
    ValueError
        If ``axis_guess`` is zero or not finite.
    """
    g = None if axis_guess is None else _unit_axis_guess(axis_guess)
    prep = _prepare(points, 3, 5, "cylinder")
    if not prep:
        return prep
    n_pts = prep.p.shape[0]
    if _flatness(prep, 1) < _DEGENERACY_RTOL:
        return FitFailure(
            f"cylinder fit: points are collinear (second singular value {_flatness(prep, 1):.2e} "
            "of the first), the cylinder is undetermined",
            n_points=n_pts,
        )
    if _flatness(prep, 2) < _DEGENERACY_RTOL:
        return FitFailure(
            f"cylinder fit: points are coplanar (smallest singular value {_flatness(prep, 2):.2e} "
            "of the largest), e.g. a single profile; the cylinder axis is undetermined",
            n_points=n_pts,
        )
    q = prep.X / prep.spread
    if g is not None:
        candidates = g[None, :]
    else:
        candidates = _cylinder_axis_candidates(q, prep.vt, _CYLINDER_N_CANDIDATES)
    best = None
    for a0 in candidates:  # a handful of starting directions, not points
        out = _refine_cylinder(q, a0)
        if out is not None and (best is None or out[3] < best[3]):
            best = out
    if best is None:
        return FitFailure("cylinder fit: geometric refinement did not converge", n_points=n_pts)
    axis, c, r, _ = best
    if r > _MAX_RADIUS_RATIO or not r > 0:
        return FitFailure(
            f"cylinder fit: radius {r:.3g} times the point spread is unbounded; the points lie on "
            "a plane to within the fit precision",
            n_points=n_pts,
        )
    axis = _canonical_sign(axis)
    point = prep.centroid + prep.spread * c
    point = point + ((prep.centroid - point) @ axis) * axis  # axis point nearest the centroid
    radius = prep.spread * r
    d = prep.p - point
    rms = _rms(np.linalg.norm(d - (d @ axis)[:, None] * axis, axis=1) - radius)
    return CylinderFit(point_on_axis=point, axis=axis, radius_m=radius, rms_m=rms, n_inliers=n_pts)


# --------------------------------------------------------------------------------------------
# RANSAC
# --------------------------------------------------------------------------------------------


def _trials_needed(n_inliers: int, n_points: int, min_samples: int, confidence: float) -> float:
    """Trials after which an all-inlier sample was drawn with probability ``confidence``."""
    w_m = (n_inliers / n_points) ** min_samples
    if w_m >= 1.0:
        return 1.0
    if w_m <= 0.0:
        return math.inf
    denom = math.log1p(-w_m)
    return math.inf if denom == 0.0 else math.log1p(-confidence) / denom


def _ransac_arguments(p, residual_threshold_m, min_samples, max_trials, confidence, reselect, min_inliers):
    """Check the arguments of `ransac` (``p``: the points, shape (N, D)); raise `ShapeError` or
    `ValueError`, else return ``(min_samples, max_trials, min_inliers)`` as ints."""
    if p.ndim != 2:
        raise ShapeError(f"points must have shape (N, D); got {p.shape}")
    if not (np.isfinite(residual_threshold_m) and residual_threshold_m > 0):
        raise ValueError(f"residual_threshold_m must be finite and > 0; got {residual_threshold_m}")
    if int(min_samples) != min_samples or min_samples < 1:
        raise ValueError(f"min_samples must be a positive integer; got {min_samples}")
    if int(max_trials) != max_trials or max_trials < 1:
        raise ValueError(f"max_trials must be a positive integer; got {max_trials}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1); got {confidence}")
    if reselect < 0:
        raise ValueError(f"reselect must be ≥ 0; got {reselect}")
    min_samples, max_trials = int(min_samples), int(max_trials)
    min_inliers = min_samples + 1 if min_inliers is None else int(min_inliers)
    if min_inliers < min_samples:
        raise ValueError(f"min_inliers ({min_inliers}) must be ≥ min_samples ({min_samples})")
    return min_samples, max_trials, min_inliers


def _ransac_unusable_points(p: np.ndarray, min_inliers: int) -> FitFailure | None:
    """A `FitFailure` when the points ``p`` (N, D) are too few for a consensus or not all
    finite, else None."""
    n = p.shape[0]
    if n < min_inliers:
        return FitFailure(f"RANSAC needs at least {min_inliers} points; got {n}", n_points=n)
    if not np.all(np.isfinite(p)):
        bad_rows = int(np.count_nonzero(~np.isfinite(p).all(axis=1)))
        return FitFailure(
            f"RANSAC: {bad_rows} of {n} points hold NaN or infinite coordinates; remove them first",
            n_points=n,
        )
    return None


def _ransac_consensus(
    p: np.ndarray,
    fit_fn: Callable,
    thr: float,
    min_samples: int,
    max_trials: int,
    confidence: float,
    min_inliers: int,
    rng: np.random.Generator,
) -> tuple[int, np.ndarray] | FitFailure:
    """The sampling phase of `ransac`: the largest consensus of the minimal-sample models.

    Parameters
    ----------
    p : ndarray, shape (N, D)
        Finite points (m).
    thr : float
        Largest ``|residual|`` of an inlier (m).
    rng : numpy.random.Generator
        One ``rng.choice(N, size=min_samples, replace=False)`` is drawn per trial.

    Returns
    -------
    (int, ndarray of bool, shape (N,)) or FitFailure
        The best model's inlier count and mask; a `FitFailure` when every sample was degenerate
        or the best consensus has fewer than ``min_inliers`` points.
    """
    n = p.shape[0]
    best_count, best_ssr, best_mask = -1, math.inf, None
    needed, trials, n_degenerate = math.inf, 0, 0
    while trials < max_trials and trials < needed:
        trials += 1
        sample = rng.choice(n, size=min_samples, replace=False)
        model = fit_fn(p[sample])
        if not model:
            n_degenerate += 1
            continue
        r = np.abs(np.asarray(model.residuals(p)))
        mask = r <= thr
        count = int(np.count_nonzero(mask))
        ssr = float(np.sum(r[mask] ** 2))
        if count > best_count or (count == best_count and ssr < best_ssr):
            best_count, best_ssr, best_mask = count, ssr, mask
            needed = _trials_needed(count, n, min_samples, confidence)

    if best_mask is None:
        return FitFailure(
            f"RANSAC: all {trials} samples of {min_samples} points were degenerate", n_points=n
        )
    if best_count < min_inliers:
        return FitFailure(
            f"RANSAC found no consensus: the best of {trials - n_degenerate} models "
            f"({n_degenerate} degenerate samples skipped) had {best_count} inliers "
            f"within {thr:.3g} m, fewer than min_inliers={min_inliers}",
            n_points=n,
        )
    return best_count, best_mask


def _ransac_refit(
    p: np.ndarray,
    fit_fn: Callable,
    thr: float,
    mask: np.ndarray,
    n_consensus: int,
    min_inliers: int,
    reselect: int,
):
    """The refit phase of `ransac`: least squares on the consensus ``mask`` (bool, shape (N,)) of
    the points ``p`` (N, D), then up to ``reselect`` rounds of inlier re-selection (``thr``, m).

    Returns ``(model, mask)``, the last model and the inliers it was fitted to, or a
    `FitFailure` when the first refit fails.
    """
    model = fit_fn(p[mask])
    if not model:
        why = getattr(model, "message", repr(model))
        return FitFailure(
            f"RANSAC: refit on the {n_consensus} consensus inliers failed: {why}", n_points=p.shape[0]
        )
    for _ in range(reselect):
        new_mask = np.abs(np.asarray(model.residuals(p))) <= thr
        if np.array_equal(new_mask, mask) or np.count_nonzero(new_mask) < min_inliers:
            break
        new_model = fit_fn(p[new_mask])
        if not new_model:
            break
        model, mask = new_model, new_mask
    return model, mask


def ransac(
    points,
    fit_fn: Callable,
    residual_threshold_m: float,
    min_samples: int,
    max_trials: int = 1000,
    rng=None,
    confidence: float = 0.999,
    *,
    min_inliers: int | None = None,
    reselect: int = 1,
):
    """Robust fit by RANSAC: consensus of minimal samples, then least squares on the inliers.

    Each trial fits ``fit_fn`` to ``min_samples`` points drawn without replacement and counts the
    inliers, the points with ``|residual| ≤ residual_threshold_m``; the model with most inliers
    wins (ties: smaller sum of squared inlier residuals). The number of trials adapts to the best
    inlier ratio ``w`` so far, stopping after ``log(1 - confidence) / log(1 - w^min_samples)``
    trials (at most ``max_trials``; degenerate samples count as trials). The winner's inliers
    are refitted with ``fit_fn``; then up to ``reselect`` times the inliers are re-selected with
    the refitted model and refitted again, until the inlier set no longer changes.

    Parameters
    ----------
    points : array_like, shape (N, D)
        Points in any Cartesian frame (m); D is whatever ``fit_fn`` takes.
    fit_fn : callable
        ``fit_fn(points (k, D)) -> model``, where a model is falsy on failure (e.g. `FitFailure`)
        and otherwise a dataclass with a ``residuals(points) -> (N,)`` method (m) and fields
        ``inlier_mask`` and ``n_inliers`` (all fits of this module qualify).
    residual_threshold_m : float
        Largest ``|residual|`` of an inlier (m), > 0. About 3σ of the noise is usual.
    min_samples : int
        Size of a minimal sample (3 for a plane, 2 line, 3 circle, 4 sphere, 5 cylinder).
    max_trials : int, optional
        Largest number of samples drawn.
    rng : numpy.random.Generator or int or None, optional
        Random generator, or seed for `numpy.random.default_rng`, for reproducible results.
    confidence : float, optional
        Probability, in (0, 1), of drawing at least one all-inlier sample; sets the trial count.
    min_inliers : int, optional
        Fewest inliers for a consensus; default ``min_samples + 1`` (a sample always agrees with
        itself, so a consensus of ``min_samples`` points is no evidence).
    reselect : int, optional
        Rounds of inlier re-selection after the first refit (0 for none).

    Returns
    -------
    model or FitFailure
        The refitted model, with ``inlier_mask`` (bool, shape (N,), the points it was fitted to)
        and ``n_inliers`` set; its ``rms_m`` is over those inliers. A falsy `FitFailure` when the
        input is non-finite or too small, every sample was degenerate, the best consensus had
        fewer than ``min_inliers`` points, or the refit failed.

    Raises
    ------
    ShapeError
        If ``points`` is not two-dimensional.
    ValueError
        If a numeric argument is out of range.
    """
    p = np.asarray(points, dtype=np.float64)
    min_samples, max_trials, min_inliers = _ransac_arguments(
        p, residual_threshold_m, min_samples, max_trials, confidence, reselect, min_inliers
    )
    unusable = _ransac_unusable_points(p, min_inliers)
    if unusable is not None:
        return unusable
    rng = np.random.default_rng(rng)
    thr = float(residual_threshold_m)
    consensus = _ransac_consensus(p, fit_fn, thr, min_samples, max_trials, confidence, min_inliers, rng)
    if isinstance(consensus, FitFailure):
        return consensus
    best_count, best_mask = consensus
    refit = _ransac_refit(p, fit_fn, thr, best_mask, best_count, min_inliers, reselect)
    if isinstance(refit, FitFailure):
        return refit
    model, mask = refit
    names = {f.name for f in fields(model)} if is_dataclass(model) else set()
    if not {"inlier_mask", "n_inliers"} <= names:
        raise TypeError("fit_fn must return a dataclass with fields inlier_mask and n_inliers")
    return replace(model, inlier_mask=mask, n_inliers=int(np.count_nonzero(mask)))


def fit_plane_ransac(points, residual_threshold_m: float, **kwargs) -> PlaneFit | FitFailure:
    """RANSAC plane fit of ``points`` (N, 3) (m); see `fit_plane` and `ransac` (``**kwargs``).

    Minimal sample: 3 points. Returns a `PlaneFit` with ``inlier_mask`` or a `FitFailure`.
    """
    _as_point_array(points, 3)
    return ransac(points, fit_plane, residual_threshold_m, 3, **kwargs)


def fit_line_ransac(points, residual_threshold_m: float, **kwargs) -> LineFit | FitFailure:
    """RANSAC 3-D line fit of ``points`` (N, 3) (m); see `fit_line` and `ransac` (``**kwargs``).

    Minimal sample: 2 points. Returns a `LineFit` with ``inlier_mask`` or a `FitFailure`.
    """
    _as_point_array(points, 3)
    return ransac(points, fit_line, residual_threshold_m, 2, **kwargs)


def fit_circle_ransac(points_2d, residual_threshold_m: float, **kwargs) -> CircleFit | FitFailure:
    """RANSAC circle fit of ``points_2d`` (N, 2) (m); see `fit_circle`, `ransac` (``**kwargs``).

    Minimal sample: 3 points. Returns a `CircleFit` with ``inlier_mask`` or a `FitFailure`.
    """
    _as_point_array(points_2d, 2, "points_2d")
    return ransac(points_2d, fit_circle, residual_threshold_m, 3, **kwargs)


def fit_sphere_ransac(points, residual_threshold_m: float, **kwargs) -> SphereFit | FitFailure:
    """RANSAC sphere fit of ``points`` (N, 3) (m); see `fit_sphere` and `ransac` (``**kwargs``).

    Minimal sample: 4 points. Returns a `SphereFit` with ``inlier_mask`` or a `FitFailure`.
    """
    _as_point_array(points, 3)
    return ransac(points, fit_sphere, residual_threshold_m, 4, **kwargs)


def fit_cylinder_ransac(
    points, residual_threshold_m: float, axis_guess=None, **kwargs
) -> CylinderFit | FitFailure:
    """RANSAC cylinder fit of ``points`` (N, 3) (m); see `fit_cylinder`, `ransac` (``**kwargs``).

    Minimal sample: 5 points; ``axis_guess`` (3,), if given, seeds every fit. Returns a
    `CylinderFit` with ``inlier_mask`` or a `FitFailure`.
    """
    _as_point_array(points, 3)
    if axis_guess is None:
        fn = fit_cylinder
    else:
        fn = functools.partial(fit_cylinder, axis_guess=_unit_axis_guess(axis_guess))
    return ransac(points, fn, residual_threshold_m, 5, **kwargs)
