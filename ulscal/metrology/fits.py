r"""Fits with honest uncertainties for the measurements: robust planes, spheres, form ranges.

Built on `ulscal.geometry.fit` (the least-squares solutions); this module adds what a
measurement needs on top: robust selection (iterated 3-σ rejection with a MAD scale), the
covariance of the fitted parameters, and the sampling uncertainty of range statistics (form
and flatness errors).

Covariances are **sandwich (heteroscedasticity-consistent) estimates**,
``C = (JᵀJ)⁻¹ Jᵀ diag(r²) J (JᵀJ)⁻¹ · N/(N − p)``, with ``J`` the Jacobian of the geometric
residuals ``r`` at the solution: they are right whether or not the per-point noise is uniform
(a sphere seen from one side has radial noise ``σ cos i`` that falls toward its limb), and they
are scaled by the residuals themselves, not by a noise figure someone typed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.geometry.fit import FitFailure, PlaneFit, fit_plane, fit_sphere

__all__ = ["RobustPlane", "SphereMeasurement", "robust_plane", "sphere_with_covariance", "sphere_along_rays",
           "range_statistic", "trim_largest"]


@dataclass(frozen=True)
class RobustPlane:
    """A plane fitted with iterated outlier rejection.

    Attributes
    ----------
    fit : PlaneFit
        The final least-squares plane of the kept points (``normal``, ``offset_m``,
        ``normal_cov`` (rad²), ``offset_sigma_m``, ``rms_m``), in the frame of the input.
    mask : ndarray of bool, shape (N,)
        The points kept.
    sigma_m : float
        Robust scale of the residuals (1.4826 × MAD of the kept points), m.
    """

    fit: PlaneFit
    mask: np.ndarray
    sigma_m: float

    def __bool__(self) -> bool:
        return True

    @property
    def normal(self) -> np.ndarray:
        return self.fit.normal

    def residuals(self, p) -> np.ndarray:
        """Signed distances (m) of points (..., 3) from the plane, + on the normal side."""
        return self.fit.residuals(p)


def robust_sigma(x) -> float:
    """1.4826 × the median absolute deviation from the median: the standard deviation of
    Gaussian data, robust to outliers."""
    x = np.asarray(x, dtype=float)
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _k_sigma_rejection(p, fit, what: str, k_sigma: float, max_iter: int, min_points: int, *, centred: bool):
    """Fit, drop the points beyond ``k_sigma`` robust σ of the residuals (measured from their
    median if ``centred``, else from 0), refit; until nothing changes, too few points would be
    left, or ``max_iter`` rounds. Returns ``(failure or None, kept mask, last robust σ)``; the
    failure when ``p`` has fewer than ``min_points`` points (the ``what`` fit) or a fit fails."""
    n = p.shape[0]
    if n < min_points:
        return FitFailure(f"{what} fit needs at least {min_points} points; got {n}", n_points=n), None, 0.0
    mask = np.ones(n, dtype=bool)
    sig = 0.0
    for _ in range(max_iter):
        f = fit(p[mask])
        if not f:
            return f, mask, sig
        r = f.residuals(p)
        med = float(np.median(r[mask])) if centred else 0.0
        sig = max(robust_sigma(r[mask]), 1e-9)
        new = np.abs(r - med) <= k_sigma * sig if np.isfinite(k_sigma) else np.ones(n, dtype=bool)
        if new.sum() < min_points or np.array_equal(new, mask):
            break
        mask = new
    return None, mask, sig


def robust_plane(p, *, k_sigma: float = 3.0, max_iter: int = 8, min_points: int = 10,
                 toward=None) -> RobustPlane | FitFailure:
    """Least-squares plane with iterated ``k_sigma`` rejection (scale: MAD of the residuals).

    Parameters
    ----------
    p : array_like, shape (N, 3)
        Points, any frame, m.
    k_sigma : float
        Rejection threshold in robust standard deviations.
    max_iter : int
        Largest number of reject-and-refit rounds.
    min_points : int
        Fewest points for a fit.
    toward : array_like, shape (3,), optional
        Orient the normal so that ``normal · (toward − centroid) > 0`` (e.g. toward the scanner).

    Returns
    -------
    RobustPlane or FitFailure
    """
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    n = p.shape[0]
    failed, mask, sig = _k_sigma_rejection(p, fit_plane, "plane", k_sigma, max_iter, min_points, centred=True)
    if failed is not None:
        return failed
    if mask.sum() < min_points:
        return FitFailure(f"plane fit: only {int(mask.sum())} points survive the {k_sigma}-σ rejection", n_points=n)
    fit = fit_plane(p[mask])
    if not fit:
        return fit
    if toward is not None:
        t = np.asarray(toward, dtype=float)
        if fit.normal @ (t - fit.centroid) < 0:
            fit = PlaneFit(normal=-fit.normal, offset_m=-fit.offset_m, centroid=fit.centroid,
                           normal_cov=fit.normal_cov, normal_sigma_rad=fit.normal_sigma_rad,
                           offset_sigma_m=fit.offset_sigma_m, rms_m=fit.rms_m, n_inliers=fit.n_inliers)
    return RobustPlane(fit, mask, sig)


@dataclass(frozen=True)
class SphereMeasurement:
    """A least-squares sphere (free radius) with its covariance.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre, frame of the input, m.
    radius_m : float
    cov : ndarray, shape (4, 4)
        Sandwich covariance of ``(cx, cy, cz, R)``, m².
    residuals_m : ndarray, shape (K,)
        Radial residuals ``|x − c| − R`` of the fitted points, m.
    mask : ndarray of bool, shape (N,)
        Which input points were fitted.
    rms_m : float
    """

    center: np.ndarray
    radius_m: float
    cov: np.ndarray
    residuals_m: np.ndarray
    mask: np.ndarray
    rms_m: float

    def __bool__(self) -> bool:
        return True

    @property
    def n_points(self) -> int:
        return int(self.mask.sum())

    @property
    def center_cov(self) -> np.ndarray:
        return self.cov[:3, :3]

    @property
    def radius_sigma_m(self) -> float:
        return float(np.sqrt(self.cov[3, 3]))


def _sphere_cov(p, c, R):
    d = p - c
    dist = np.linalg.norm(d, axis=1)
    r = dist - R
    J = np.column_stack([-d / dist[:, None], -np.ones(len(p))])
    A = np.linalg.inv(J.T @ J)
    meat = (J * (r * r)[:, None]).T @ J
    n = len(p)
    return A @ meat @ A * (n / max(n - 4, 1)), r


def sphere_with_covariance(p, *, k_sigma: float = 3.0, max_iter: int = 6,
                           min_points: int = 20) -> SphereMeasurement | FitFailure:
    """Least-squares sphere with iterated ``k_sigma`` rejection of radial residuals, and its covariance.

    Parameters
    ----------
    p : array_like, shape (N, 3)
        Points, any frame, m.
    k_sigma : float
        Rejection threshold in robust standard deviations (MAD scale); ``inf`` for none.

    Returns
    -------
    SphereMeasurement or FitFailure
    """
    p = np.asarray(p, dtype=float).reshape(-1, 3)
    failed, mask, _ = _k_sigma_rejection(p, fit_sphere, "sphere", k_sigma, max_iter, min_points, centred=False)
    if failed is not None:
        return failed
    f = fit_sphere(p[mask])
    if not f:
        return f
    cov, r = _sphere_cov(p[mask], f.center, f.radius_m)
    return SphereMeasurement(np.asarray(f.center), float(f.radius_m), cov, r, mask, float(np.sqrt(np.mean(r * r))))


def _along_ray(p, d, c, R):
    """Signed distance along each ray line ``p + t d`` from ``p`` to its first crossing of the
    sphere (continued smoothly past the tangent for lines that miss it)."""
    v = p - c
    b = np.einsum("ij,ij->i", d, v)
    disc = b * b - (np.einsum("ij,ij->i", v, v) - R * R)
    return np.where(disc >= 0, -b - np.sqrt(np.abs(disc)), -b + np.sqrt(np.abs(disc)))


def sphere_along_rays(p, d, sigma=None, *, start=None, min_points: int = 20) -> SphereMeasurement | FitFailure:
    """Sphere (free radius) fitted to points whose noise lies along known rays.

    A triangulation scanner's noise moves a point along its laser ray, not along the surface
    normal. A least-squares fit of *radial* residuals is then biased for a curved surface seen
    from one side (≈ −0.24 mm in diameter for a Ø50 mm sphere with σ = 1 mm along the rays: the
    limb points' noise runs nearly tangent to the sphere). This fit minimises instead the
    distances along each point's ray to the sphere's first crossing, ``Σ (t_i/σ_i)²``, the
    maximum-likelihood fit for Gaussian noise along the rays; its covariance is the larger of
    the sandwich and the plain (``σ̂² (JᵀWJ)⁻¹``) estimates from those residuals (each alone
    runs a few % low for a cap seen from one side, where the limb makes the fit nonlinear).

    Parameters
    ----------
    p : array_like, shape (N, 3)
        Points, any frame, m.
    d : array_like, shape (N, 3)
        Unit ray directions (scanner → point), same frame.
    sigma : array_like, shape (N,), optional
        1-σ along the rays (m), for the weights (uniform if None).
    start : SphereMeasurement or SphereFit, optional
        Starting sphere (default: the radial least-squares fit).

    Returns
    -------
    SphereMeasurement or FitFailure
        ``residuals_m`` are the *radial* residuals ``|x − c| − R`` (what the form error PF is
        defined on); ``rms_m`` their RMS.
    """
    from scipy.optimize import least_squares

    p = np.asarray(p, dtype=float).reshape(-1, 3)
    d = np.asarray(d, dtype=float).reshape(-1, 3)
    n = p.shape[0]
    if n < min_points:
        return FitFailure(f"sphere fit needs at least {min_points} points; got {n}", n_points=n)
    w = np.ones(n) if sigma is None else 1.0 / np.maximum(np.asarray(sigma, dtype=float), 1e-9)
    f0 = fit_sphere(p) if start is None else start
    if not f0:
        return f0
    x0 = np.r_[np.asarray(f0.center, dtype=float), float(f0.radius_m)]
    r0 = float(f0.radius_m)
    lo = np.r_[x0[:3] - 2 * r0, 0.5 * r0]
    hi = np.r_[x0[:3] + 2 * r0, 2.0 * r0]
    sol = least_squares(lambda x: w * _along_ray(p, d, x[:3], x[3]), x0, method="trf", bounds=(lo, hi),
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)) or not sol.x[3] > 0:
        return FitFailure("sphere fit along the rays did not converge", n_points=n)
    if np.any(np.isclose(sol.x, lo, rtol=0, atol=1e-9 * r0)) or np.any(np.isclose(sol.x, hi, rtol=0, atol=1e-9 * r0)):
        return FitFailure(f"sphere fit along the rays ran to its bounds (radius {sol.x[3]:.4g} m from "
                          f"{r0:.4g} m): the points do not fix a sphere", n_points=n)
    c, R = sol.x[:3], float(sol.x[3])
    J = sol.jac / w[:, None]                       # Jacobian of the unweighted residuals
    t = _along_ray(p, d, c, R)
    Jw = J * (w * w)[:, None]
    A = np.linalg.inv(J.T @ Jw)
    meat = (Jw * (t * t)[:, None]).T @ Jw
    cov = A @ meat @ A * (n / max(n - 4, 1))
    plain = A * float(np.sum((w * t) ** 2) / max(n - 4, 1))
    if np.trace(plain) > np.trace(cov):            # the larger of the two estimates
        cov = plain
    r = np.linalg.norm(p - c, axis=1) - R
    return SphereMeasurement(c, R, cov, r, np.ones(n, dtype=bool), float(np.sqrt(np.mean(r * r))))


def trim_largest(r, fraction: float) -> np.ndarray:
    """Boolean mask keeping all but the ``fraction`` of values with the largest ``|r|``
    (VDI/VDE 2634-2 allows 0.3 % to be discarded for the form and flatness figures)."""
    r = np.asarray(r, dtype=float)
    k = int(np.floor(fraction * r.size))
    keep = np.ones(r.size, dtype=bool)
    if k > 0:
        keep[np.argsort(np.abs(r))[-k:]] = False
    return keep


def _fitted_scales(r_kept, scales, keep) -> np.ndarray:
    """``c s^α`` (all N points) with ``c``, ``α ∈ {0, 0.05, …, 1}`` maximising the Gaussian
    likelihood of the residuals ``r_kept`` of the points ``keep`` (``c`` in closed form for
    each ``α``)."""
    s = np.maximum(scales, 1e-30)
    ls = np.log(s[keep])
    best = None
    for a in np.linspace(0.0, 1.0, 21):
        c2 = float(np.mean(r_kept**2 * np.exp(-2.0 * a * ls)))
        ll = -a * float(np.sum(ls)) - 0.5 * r_kept.size * np.log(max(c2, 1e-300))
        if best is None or ll > best[0]:
            best = (ll, a, c2)
    _, a, c2 = best
    return np.sqrt(c2) * s**a


#: Largest bootstrap block of `range_statistic`, values (32 MB of float64).
_BOOT_CHUNK_VALUES = 1 << 22


def range_statistic(r, *, fraction: float = 0.0, scales=None, n_boot: int = 300,
                    rng=0) -> tuple[float, float, float]:
    """Range (max − min) of residuals after trimming, with its sampling uncertainty.

    The range of N noisy residuals is dominated by the noise (≈ 6σ for N ≈ 1000); its spread
    is estimated by a parametric bootstrap: ``n_boot`` sets of N residuals drawn from normal
    distributions with the residuals' scales, trimmed the same way.

    Parameters
    ----------
    r : array_like, shape (N,)
        Residuals, m.
    fraction : float
        Fraction of the largest ``|r|`` discarded before taking the range.
    scales : array_like, shape (N,), optional
        Per-residual 1-σ (m), e.g. ``σ_i cos i_i`` for noise ``σ_i`` along rays meeting the
        surface at incidence ``i_i``. Used as ``c s_i^α`` with ``c`` and ``α ∈ [0, 1]`` fitted
        to the kept residuals by maximum likelihood: per-point σ estimates carry their own
        estimation noise, which taken at face value passes for heterogeneity of the noise and
        predicts too wide a range (on the demo's flat plate 8.88 ± 0.09 mm for a measured
        8.50; with the fitted scales 8.62 ± 0.08). Gross outliers (beyond 6 robust σ) are left
        out of that fit. Default: one scale, the residuals' robust (MAD) scale.

    Returns
    -------
    value_m : float
        Range of the kept residuals, m.
    sigma_m : float
        1-σ sampling uncertainty of the range for pure noise of those scales, m.
    noise_only_m : float
        Expected range of pure noise with those scales and count (what a perfect artefact
        gives), m.
    """
    r = np.asarray(r, dtype=float)
    keep = trim_largest(r, fraction)
    val = float(np.ptp(r[keep])) if keep.any() else float("nan")
    if scales is None:
        sc = np.full(r.size, robust_sigma(r))
    else:
        # fitted on all but gross outliers (the trimmed set would lose the high-σ points' tails)
        core = np.abs(r - np.median(r)) <= 6.0 * robust_sigma(r)
        sc = _fitted_scales(r[core], np.asarray(scales, dtype=float), core)
    g = np.random.default_rng(rng)
    k = int(np.floor(fraction * r.size))
    rng_b = np.empty(n_boot)
    rows = max(1, _BOOT_CHUNK_VALUES // max(r.size, 1))   # bounded memory: the draws in blocks of rows, same stream
    for a in range(0, n_boot, rows):
        sims = g.normal(0.0, 1.0, (min(rows, n_boot - a), r.size))
        sims *= sc[None, :]
        if k > 0:
            mag = np.abs(sims)
            thr = np.partition(mag, r.size - k - 1, axis=1)[:, r.size - k - 1][:, None]
            keep_b = mag <= thr
            rng_b[a:a + sims.shape[0]] = (np.where(keep_b, sims, -np.inf).max(axis=1)
                                          - np.where(keep_b, sims, np.inf).min(axis=1))
        else:
            rng_b[a:a + sims.shape[0]] = sims.max(axis=1) - sims.min(axis=1)
    return val, float(np.std(rng_b, ddof=1)), float(np.mean(rng_b))
