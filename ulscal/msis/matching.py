r"""Scan matching on the acoustic likelihood field (seed 001 §5), its baselines, and its uses.

Measurement model
-----------------
The displacement ``x_ij = (x_m, y_m, θ_rad)`` is the pose of revolution j's frame (the sonar at
its central time, where its range scan ``S_j`` lives) in revolution i's frame (where its field
``I_i`` lives): a point ``p`` of ``S_j`` falls at ``x_ij ⊕ p`` on ``I_i``. Its score is the
log-likelihood of the scan on the field,

.. math::  L(x) = \sum_k \log\big(ε + (1 − ε)\, f(x ⊕ p_k)\big),

``f`` looked up bilinearly, ``ε`` the floor (`ulscal.msis.likelihood`): a point off the image
costs ``log ε``. ``L`` is maximised from the dead-reckoning prior ``x̂⁰_ij``:

1. **coarse grid** on the coarsest level (σ = 0.6 m) over ``x̂⁰ ± window`` (±2.5 m, ±25°, or
   3σ of the prior if that is wider; steps 0.3 m, 2°), keeping the ``n_candidates`` best;
2. **finer grid** on the middle level (σ = 0.25 m) around each (±0.3 m, ±1.5°; steps 0.1 m,
   0.5°);
3. **local optimisation** on the finest level (σ = one pixel, 0.2 m for 0.1 m bins): L-BFGS-B
   with the analytic gradient ``∂L/∂x = Σ (1 − ε) ∇f · [I | R'(θ) p_k] / (ε + (1 − ε) f)``,
   θ scaled by the scan's median range so that the three unknowns are in metres.

``search="local"`` skips 1–2 (to measure the basin of a field, not of the search).

Covariance
----------
The curvature of the negative log-likelihood at the optimum, ``H = −∇²L`` (central differences of
the analytic gradient on the finest level), is the information of the displacement *if* the
points were independent and the field were their true density. Neither holds exactly (a wall's
points share its errors; the field's width is the smoothing chosen, its floor a choice), so the
reported covariance is ``covariance_scale · H⁻¹`` with ``covariance_scale = 1.5``, calibrated on
simulated harbour missions (seeds 100–101: mean NEES 5.2 → 3.5 over 250 pairs) that the benchmark
does not use; its eigenvalues are raised to ``(min_sigma_px · pixel)²`` (θ: at the scan's median
range). ``covariance="sandwich"`` (the cluster-robust ``H⁻¹ B H⁻¹``, ``B = Σ_c g_c g_cᵀ`` over
clusters of ``cluster_beams`` consecutive beams) is kept for comparison: it is *more* optimistic
than ``H⁻¹`` here (the benchmark prints both NEES). A direction along which ``L`` is flat (a round
basin's rotation) has an eigenvalue of ``H`` below what the search window's variance would give:
the match is flagged ``degenerate`` and that direction gets the window's variance.

Baselines (same scans, same prior)
----------------------------------
- ``"sog"``, ``"ndt"``: the same score and search on a field inferred from ``S_i``
  (`ulscal.msis.likelihood.sog_field`, `ndt_field`) instead of ``I_i``.
- ``"icp_point"``, ``"icp_line"``: ICP of ``S_j`` onto ``S_i`` (2-D, `icp`): nearest neighbours
  (k-d tree) within a distance annealed from 2 m to 0.5 m, point-to-point (closed-form
  Procrustes; it agrees with Open3D's ``registration_icp`` on z = 0, tests) or point-to-line
  (Gauss–Newton, Cauchy-weighted, normals from ``S_i``'s 5 nearest neighbours), from the prior;
  no search.

Uses
----
- `PoseGraph` / `correct_trajectory`: chaining matches over a mission — a pose graph over the
  revolutions' frames with the dead-reckoning relative poses (their EKF covariances), the
  compass heading of every frame with one shared bias, and the matches (χ²-gated against their
  prior) as edges, solved by Gauss–Newton; the correction of each revolution's frame is
  interpolated in time and applied to the dead-reckoned trajectory.
- `monte_carlo_localisation`: a particle filter in a known acoustic map (a `LikelihoodField` in
  the world, e.g. `mosaic`) whose particles are weighted by the same score.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.geometry.se2 import ominus, ominus_jacobian, oplus, oplus_jacobians, wrap_angle
from ulscal.msis.beams import MsisError
from ulscal.msis.likelihood import Histories, LikelihoodField, RangeScan, ndt_field, sog_field

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from _typeshed import StrPath
    from numpy.typing import ArrayLike

    from ulscal.msis.poses import Poses


__all__ = ["MatchError", "MatchParams", "Match", "score", "score_poses", "match_field", "icp", "match_pair",
           "fuse_both_ways", "BOTH_WAYS_COVARIANCE_SCALE", "score_surface", "METHODS", "multi_gap_pairs",
           "PoseGraph", "correct_trajectory", "mosaic", "MclParams", "MclResult", "monte_carlo_localisation",
           "save_match_png", "save_localization_png"]

#: The methods of `match_pair`.
METHODS = ("acoustic", "sog", "ndt", "icp_point", "icp_line")


class MatchError(MsisError):
    """Matching that cannot be done: too few points, bad settings, a pair of the same revolution."""


@dataclass(frozen=True)
class MatchParams:
    """Settings of `match_field` (module doc).

    Attributes
    ----------
    search : str
        ``"grid"`` (coarse-to-fine search, then local) or ``"local"`` (local only, from the prior).
    window_m, window_rad : float
        Half-width of the coarse search about the prior (at least 3σ of the prior), m and rad.
    coarse_step_m, coarse_step_rad : float
        Steps of the coarse grid.
    fine_half_m, fine_half_rad, fine_step_m, fine_step_rad : float
        Half-width and steps of the finer grid about each coarse candidate.
    n_candidates : int
        Coarse candidates refined.
    covariance : str
        ``"sandwich"`` or ``"hessian"``.
    covariance_scale : float
        Multiplies the covariance.
    cluster_beams : int
        Consecutive beams per cluster of the sandwich.
    min_sigma_px : float
        Smallest 1-σ of the covariance in x and y, pixels of the finest level (θ: the same at the
        scan's median range).
    min_points : int
        Fewer points in the scan is an error.
    max_window_m : float
        Cap of the window grown from the prior's 3σ, m.
    """

    search: str = "grid"
    window_m: float = 2.5
    window_rad: float = math.radians(25.0)
    coarse_step_m: float = 0.3
    coarse_step_rad: float = math.radians(2.0)
    fine_half_m: float = 0.3
    fine_half_rad: float = math.radians(1.5)
    fine_step_m: float = 0.1
    fine_step_rad: float = math.radians(0.5)
    n_candidates: int = 5
    covariance: str = "hessian"
    covariance_scale: float = 1.5
    cluster_beams: int = 5
    min_sigma_px: float = 0.1
    min_points: int = 8
    max_window_m: float = 6.0

    def __post_init__(self) -> None:
        if self.search not in ("grid", "local"):
            raise MatchError(f"search must be 'grid' or 'local', got {self.search!r}")
        if self.covariance not in ("sandwich", "hessian"):
            raise MatchError(f"covariance must be 'sandwich' or 'hessian', got {self.covariance!r}")
        for name in ("window_m", "window_rad", "coarse_step_m", "coarse_step_rad", "fine_step_m", "fine_step_rad",
                     "covariance_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise MatchError(f"{name} must be > 0, got {v}")


@dataclass(frozen=True, eq=False)
class Match:
    """The result of matching ``S_j`` on a field of revolution i (or of ICP).

    Attributes
    ----------
    i, j : int
        Revolutions (−1 when not from `Histories`).
    method : str
    x_ij : (3,) float64
        Pose of frame j in frame i, (m, m, rad).
    cov : (3, 3) float64
        Its covariance (m², m·rad, rad²).
    x_prior : (3,) float64
        The prior it started from.
    score : float
        ``L`` at ``x_ij`` (finest level; for ICP minus the mean squared residual, m²).
    score_per_point : float
    n_points : int
        Points of ``S_j``.
    fraction_on_field : float
        Of those, the fraction that fall where ``f > 0`` (ICP: that have a neighbour).
    degenerate : bool
        A direction of the displacement is not determined (module doc).
    converged : bool
        The local optimiser (or ICP) reported convergence.
    run_time_s : float
    """

    i: int
    j: int
    method: str
    x_ij: np.ndarray
    cov: np.ndarray
    x_prior: np.ndarray
    score: float
    score_per_point: float
    n_points: int
    fraction_on_field: float
    degenerate: bool
    converged: bool
    run_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"i": self.i, "j": self.j, "method": self.method,
                "displacement": {"x": float(self.x_ij[0]), "y": float(self.x_ij[1]), "theta": float(self.x_ij[2])},
                "covariance": self.cov.tolist(),
                "prior": {"x": float(self.x_prior[0]), "y": float(self.x_prior[1]), "theta": float(self.x_prior[2])},
                "score": self.score, "score_per_point": self.score_per_point, "n_points": self.n_points,
                "fraction_on_field": self.fraction_on_field, "degenerate": self.degenerate,
                "converged": self.converged, "run_time_s": self.run_time_s}


# ============================================================================= the score
def _transform(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points ``x ⊕ p``: x (K, 3), p (M, 2) → (K, M, 2)."""
    c, s = np.cos(x[:, 2])[:, None], np.sin(x[:, 2])[:, None]
    qx = x[:, 0:1] + c * p[None, :, 0] - s * p[None, :, 1]
    qy = x[:, 1:2] + s * p[None, :, 0] + c * p[None, :, 1]
    return np.stack([qx, qy], -1)


def score_poses(fld: LikelihoodField, p_m: ArrayLike, x_poses: ArrayLike, *, chunk: int = 2_000_000) -> np.ndarray:
    """``L`` (module doc) of the points ``p_m`` (M, 2) on ``fld`` for each pose of ``x_poses`` (K, 3) → (K,)."""
    p = np.asarray(p_m, dtype=np.float64).reshape(-1, 2)
    X = np.asarray(x_poses, dtype=np.float64).reshape(-1, 3)
    eps = fld.floor
    out = np.empty(X.shape[0])
    step = max(1, chunk // max(p.shape[0], 1))
    for a in range(0, X.shape[0], step):
        q = _transform(X[a:a + step], p)
        f = fld.lookup(q)
        out[a:a + step] = np.log(eps + (1.0 - eps) * f).sum(axis=1)
    return out


def score(fld: LikelihoodField, p_m: ArrayLike, x: ArrayLike) -> float:
    """``L`` of the points ``p_m`` (M, 2) on ``fld`` at one displacement ``x`` (3,)."""
    return float(score_poses(fld, p_m, np.asarray(x, dtype=np.float64)[None])[0])


def _score_grad(fld: LikelihoodField, p: np.ndarray, x: np.ndarray, per_point: bool = False) -> tuple[Any, ...]:
    """``L``, ``∂L/∂x`` (3,) [and the per-point gradients (M, 3)] at one pose."""
    eps = fld.floor
    c, s = math.cos(x[2]), math.sin(x[2])
    q = np.stack([x[0] + c * p[:, 0] - s * p[:, 1], x[1] + s * p[:, 0] + c * p[:, 1]], -1)
    f, g, _ = fld.lookup_with_gradient(q)
    den = eps + (1.0 - eps) * f
    w = (1.0 - eps) / den
    dq_dth = np.stack([-s * p[:, 0] - c * p[:, 1], c * p[:, 0] - s * p[:, 1]], -1)
    gk = np.stack([w * g[:, 0], w * g[:, 1], w * (g * dq_dth).sum(-1)], -1)
    L = float(np.log(den).sum())
    if per_point:
        return L, gk.sum(0), gk, f
    return L, gk.sum(0)


def _grid(x0: np.ndarray, half_m: float, half_rad: float, step_m: float, step_rad: float) -> np.ndarray:
    nx = int(math.floor(half_m / step_m + 1e-9))
    nt = int(math.floor(half_rad / step_rad + 1e-9))
    dx = step_m * np.arange(-nx, nx + 1)
    dt = step_rad * np.arange(-nt, nt + 1)
    G = np.stack(np.meshgrid(dx, dx, dt, indexing="ij"), -1).reshape(-1, 3)
    out: np.ndarray = G + np.asarray(x0)[None, :]
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def _top_distinct(X: np.ndarray, S: np.ndarray, n: int, min_sep_m: float, min_sep_rad: float) -> np.ndarray:
    """The ``n`` best poses of ``X`` (scores ``S``) at least a step apart."""
    order = np.argsort(-S)
    keep: list[int] = []
    for k in order:
        if all(abs(X[k, 0] - X[m, 0]) > min_sep_m or abs(X[k, 1] - X[m, 1]) > min_sep_m
               or abs(wrap_angle(X[k, 2] - X[m, 2])) > min_sep_rad for m in keep):
            keep.append(int(k))
        if len(keep) >= n:
            break
    return X[keep]


def _hessian(fld: LikelihoodField, p: np.ndarray, x: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``∇²L`` (3×3) by central differences of the analytic gradient (steps ``h`` (3,))."""
    Hm = np.zeros((3, 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = h[a]
        gp = _score_grad(fld, p, x + e)[1]
        gm = _score_grad(fld, p, x - e)[1]
        Hm[:, a] = (gp - gm) / (2.0 * h[a])
    return 0.5 * (Hm + Hm.T)


def match_field(pyramid: LikelihoodField | Sequence[LikelihoodField], scan: RangeScan | np.ndarray, x_prior: ArrayLike, *,
                prior_cov: ArrayLike | None = None, params: MatchParams | None = None, beam: ArrayLike | None = None,
                clusters: ArrayLike | None = None, i: int = -1, j: int = -1, method: str = "acoustic") -> Match:
    """Maximise ``L`` of a scan on a field pyramid from a prior (module doc).

    Parameters
    ----------
    pyramid : LikelihoodField or sequence of LikelihoodField
        The field's levels, coarse to fine (`LikelihoodField.pyramid`); one field: one level.
    scan : RangeScan or (M, 2) array_like
        ``S_j``, points in frame j, m.
    x_prior : (3,) array_like
        Prior of ``x_ij``.
    prior_cov : (3, 3) array_like, optional
        Its covariance: the search window is at least its 3σ (capped at ``max_window_m``).
    params : MatchParams, optional
    beam : (M,) array_like of int, optional
        Beam of each point (clusters of the sandwich; default from the scan, else point order).

    Returns
    -------
    Match

    Raises
    ------
    MatchError
        Fewer than ``min_points`` points.
    """
    t0 = time.perf_counter()
    prm = params or MatchParams()
    levels = (pyramid,) if isinstance(pyramid, LikelihoodField) else tuple(pyramid)
    if isinstance(scan, RangeScan):
        p = scan.p_frame_m
        beam = scan.beam if beam is None else beam
    else:
        p = np.asarray(scan, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] < prm.min_points:
        raise MatchError(f"the range scan has {p.shape[0]} points: matching needs at least {prm.min_points}")
    beam = np.arange(p.shape[0]) if beam is None else np.asarray(beam)
    x0 = np.asarray(x_prior, dtype=np.float64).copy()
    half_m, half_rad = prm.window_m, prm.window_rad
    if prior_cov is not None:
        sd = np.sqrt(np.maximum(np.diag(np.asarray(prior_cov, dtype=np.float64)), 0.0))
        half_m = min(max(half_m, 3.0 * float(max(sd[0], sd[1]))), prm.max_window_m)
        half_rad = min(max(half_rad, 3.0 * float(sd[2])), math.pi)
    fine = levels[-1]
    rho = float(np.clip(np.median(np.hypot(p[:, 0], p[:, 1])), 1.0, 100.0))

    # 1–2: coarse-to-fine grid
    if prm.search == "grid":
        X = _grid(x0, half_m, half_rad, prm.coarse_step_m, prm.coarse_step_rad)
        S = score_poses(levels[0], p, X)
        cand = _top_distinct(X, S, prm.n_candidates, prm.coarse_step_m * 1.5, prm.coarse_step_rad * 1.5)
        mid = levels[1] if len(levels) > 2 else levels[-1]
        best, best_s = x0, -np.inf
        for c in cand:
            Xf = _grid(c, prm.fine_half_m, prm.fine_half_rad, prm.fine_step_m, prm.fine_step_rad)
            Sf = score_poses(mid, p, Xf)
            k = int(np.argmax(Sf))
            if Sf[k] > best_s:
                best, best_s = Xf[k], Sf[k]
        # the winner on the finest level among the refined candidates and the prior
        start = best
    else:
        start = x0

    # 3: local optimisation on the finest level, θ in metres at the median range
    from scipy.optimize import minimize

    scale = np.array([1.0, 1.0, rho])

    def fun(u: np.ndarray) -> tuple[float, np.ndarray]:
        x = u / scale
        L, g = _score_grad(fine, p, x)
        return -L, -g / scale

    u0 = start * scale
    lim = np.array([half_m + prm.fine_half_m, half_m + prm.fine_half_m, (half_rad + prm.fine_half_rad) * rho])
    bounds = [(x0[a] * scale[a] - lim[a], x0[a] * scale[a] + lim[a]) for a in range(3)]
    res = minimize(fun, u0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": 200, "ftol": 1e-10, "gtol": 1e-8})
    x = res.x / scale
    x[2] = float(wrap_angle(x[2]))
    L, _, gk, f = _score_grad(fine, p, x, per_point=True)

    # covariance
    h = np.array([0.5 * fine.resolution_m, 0.5 * fine.resolution_m, 0.5 * fine.resolution_m / rho])
    Hn = -_hessian(fine, p, x, h)                    # curvature of the negative log-likelihood
    ev, V = np.linalg.eigh(Hn)
    var_window = np.array([half_m ** 2, half_m ** 2, half_rad ** 2])
    # an eigenvalue below what the window's variance would give is "no information"
    tiny = 1.0 / (V.T ** 2 @ var_window)
    degenerate = bool(np.any(ev <= tiny))
    ev_c = np.maximum(ev, tiny)
    Hinv = (V / ev_c) @ V.T
    if prm.covariance == "sandwich":
        cl = (np.asarray(beam) // max(1, prm.cluster_beams)).astype(np.int64) if clusters is None \
            else np.asarray(clusters)
        _, inv = np.unique(cl, return_inverse=True)
        n_cl = int(inv.max()) + 1
        G = np.zeros((n_cl, 3))
        np.add.at(G, inv.ravel(), gk)
        B = G.T @ G * (n_cl / max(n_cl - 1, 1))          # small-sample correction of the clusters
        cov = Hinv @ B @ Hinv
        if degenerate:  # the flat direction keeps the window's variance
            for a in np.flatnonzero(ev <= tiny):
                cov += np.outer(V[:, a], V[:, a]) / ev_c[a]
    else:
        cov = Hinv
    cov = prm.covariance_scale * 0.5 * (cov + cov.T)
    smin = prm.min_sigma_px * fine.resolution_m
    ev2, V2 = np.linalg.eigh(cov / np.outer(1 / scale, 1 / scale))      # in metres
    ev2 = np.maximum(ev2, smin ** 2)
    cov = (V2 * ev2) @ V2.T / np.outer(scale, scale)
    return Match(i=i, j=j, method=method, x_ij=x, cov=cov, x_prior=x0, score=L, score_per_point=L / p.shape[0],
                 n_points=int(p.shape[0]), fraction_on_field=float(np.mean(f > 0)), degenerate=degenerate,
                 converged=bool(res.success), run_time_s=time.perf_counter() - t0)


# ============================================================================= ICP
def _procrustes_2d(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The pose x with ``b ≈ x ⊕ a`` (weighted least squares), a, b (M, 2)."""
    ws = w / w.sum()
    ma, mb = ws @ a, ws @ b
    A, B = a - ma, b - mb
    sxx = (ws * (A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1])).sum()
    sxy = (ws * (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0])).sum()
    th = math.atan2(sxy, sxx)
    c, s = math.cos(th), math.sin(th)
    t = mb - np.array([c * ma[0] - s * ma[1], s * ma[0] + c * ma[1]])
    return np.array([t[0], t[1], th])


def _normals(q: np.ndarray, tree: Any, k: int = 5, max_spread_m: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (M, 2) of points q by PCA of their k nearest neighbours, and a validity mask."""
    d, idx = tree.query(q, k=min(k, q.shape[0]))
    nb = q[idx]                                           # (M, k, 2)
    c = nb - nb.mean(1, keepdims=True)
    C = np.einsum("mki,mkj->mij", c, c) / nb.shape[1]
    ev, V = np.linalg.eigh(C)
    n = V[:, :, 0]
    ok = (d[:, -1] < max_spread_m) & (ev[:, 0] < 0.05 * ev[:, 1])
    return n, ok


def icp(scan_i: RangeScan | np.ndarray, scan_j: RangeScan | np.ndarray, x_prior: ArrayLike, *, mode: str = "point_to_line",
        max_distance_m: float = 2.0, min_distance_m: float = 0.5, robust_m: float = 0.2, max_iterations: int = 100,
        tol_m: float = 1e-5, i: int = -1, j: int = -1) -> Match:
    """ICP of ``S_j`` onto ``S_i`` from a prior (module doc): the pose ``x_ij`` with ``S_i ≈ x_ij ⊕ S_j``.

    Correspondences are the nearest neighbours within a distance that starts at
    ``max_distance_m`` and is halved at each convergence down to ``min_distance_m`` (the usual
    annealing: a wide basin, then precision). Point-to-line weighs its residuals by Cauchy
    weights of scale ``robust_m`` (IRLS). The covariance is ``σ² (JᵀJ)⁻¹`` of the last system
    (``σ²`` the residuals' variance) — the usual ICP figure, reported, not relied on.
    """
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    if mode not in ("point_to_point", "point_to_line"):
        raise MatchError(f"mode must be 'point_to_point' or 'point_to_line', got {mode!r}")
    a = scan_i.p_frame_m if isinstance(scan_i, RangeScan) else np.asarray(scan_i, dtype=np.float64)
    b = scan_j.p_frame_m if isinstance(scan_j, RangeScan) else np.asarray(scan_j, dtype=np.float64)
    if a.shape[0] < 3 or b.shape[0] < 3:
        raise MatchError(f"ICP needs at least 3 points in each scan, got {a.shape[0]} and {b.shape[0]}")
    tree = cKDTree(a)
    nrm, nok = _normals(a, tree)
    x = np.asarray(x_prior, dtype=np.float64).copy()
    x0 = x.copy()
    converged = False
    valid = np.zeros(b.shape[0], bool)
    JtJ = np.eye(3)
    sig2 = 0.0
    dmax = float(max_distance_m)
    for _ in range(max_iterations):
        q = oplus_point_batch(x, b)
        d, idx = tree.query(q, distance_upper_bound=dmax)
        valid = np.isfinite(d)
        if mode == "point_to_line":
            valid &= nok[np.minimum(idx, a.shape[0] - 1)]
        if valid.sum() < 3:
            break
        if mode == "point_to_point":
            x_new = _procrustes_2d(b[valid], a[idx[valid]], np.ones(valid.sum()))
            step = x_new - x
            x = x_new
        else:
            n = nrm[idx[valid]]
            r = ((q[valid] - a[idx[valid]]) * n).sum(-1)
            c, s = math.cos(x[2]), math.sin(x[2])
            bv = b[valid]
            dq_dth = np.stack([-s * bv[:, 0] - c * bv[:, 1], c * bv[:, 0] - s * bv[:, 1]], -1)
            J = np.stack([n[:, 0], n[:, 1], (n * dq_dth).sum(-1)], -1)
            w = 1.0 / (1.0 + (r / robust_m) ** 2)          # Cauchy weights (IRLS)
            JtJ = (J * w[:, None]).T @ J + 1e-9 * np.eye(3)
            step = -np.linalg.solve(JtJ, (J * w[:, None]).T @ r)
            x = x + step
            sig2 = float(np.mean(r ** 2))
        x[2] = float(wrap_angle(x[2]))
        if np.hypot(step[0], step[1]) < tol_m and abs(step[2]) * 10.0 < tol_m:
            if dmax <= min_distance_m * (1 + 1e-9):
                converged = True
                break
            dmax = max(0.5 * dmax, float(min_distance_m))
    q = oplus_point_batch(x, b)
    d, idx = tree.query(q, distance_upper_bound=dmax)
    ok = np.isfinite(d)
    msr = float(np.mean(d[ok] ** 2)) if ok.any() else float("nan")
    if mode == "point_to_point" and ok.sum() >= 3:
        bv = b[ok]
        c, s = math.cos(x[2]), math.sin(x[2])
        dq_dth = np.stack([-s * bv[:, 0] - c * bv[:, 1], c * bv[:, 0] - s * bv[:, 1]], -1)
        J = np.zeros((2 * ok.sum(), 3))
        J[0::2, 0] = 1.0
        J[1::2, 1] = 1.0
        J[0::2, 2], J[1::2, 2] = dq_dth[:, 0], dq_dth[:, 1]
        JtJ = J.T @ J
        sig2 = msr / 2.0
    cov = sig2 * np.linalg.pinv(JtJ)
    return Match(i=i, j=j, method="icp_" + ("point" if mode == "point_to_point" else "line"), x_ij=x, cov=cov,
                 x_prior=x0, score=-msr, score_per_point=-msr, n_points=int(b.shape[0]),
                 fraction_on_field=float(ok.mean()), degenerate=False, converged=converged,
                 run_time_s=time.perf_counter() - t0)


def oplus_point_batch(x: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``x ⊕ p`` for one pose (3,) and points (M, 2)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    return np.stack([x[0] + c * p[:, 0] - s * p[:, 1], x[1] + s * p[:, 0] + c * p[:, 1]], -1)


# ============================================================================= pairs of a mission
def _range_pyramid(kind: str, scan: RangeScan, levels_m: Sequence[float], resolution_m: float,
                   floor: float) -> tuple[LikelihoodField, ...]:
    base = (sog_field(scan, sigma_m=levels_m[-1], resolution_m=resolution_m, floor=floor) if kind == "sog"
            else ndt_field(scan, resolution_m=resolution_m, floor=floor))
    if kind == "sog":   # the base is already the SoG of the finest σ; coarser levels blur it further
        return tuple(base.level(math.sqrt(max(s * s - levels_m[-1] ** 2, 0.0)) or resolution_m) for s in levels_m[:-1]) \
            + (base,)
    return base.pyramid(levels_m)


#: Multiplies the fused covariance of a both-ways match (`fuse_both_ways`): the two directions
#: share their revolutions' data, so their information does not simply add. Calibrated on simulated
#: harbour transects the benchmark does not use (seeds 100–102, 120 pairs, acoustic field: mean
#: NEES of the unscaled fusion 3.94 → 3.0).
BOTH_WAYS_COVARIANCE_SCALE = 1.3


def _positive_definite(C: np.ndarray) -> bool:
    """A finite, symmetric-positive-definite covariance (one that has an information matrix)."""
    C = np.asarray(C, dtype=np.float64)
    if not np.all(np.isfinite(C)):
        return False
    return bool(np.linalg.eigvalsh(0.5 * (C + C.T)).min() > 0.0)


def fuse_both_ways(m_ij: Match, m_ji: Match, *, covariance_scale: float = BOTH_WAYS_COVARIANCE_SCALE) -> Match:
    """One displacement ``x_ij`` from the match of j onto i and that of i onto j.

    ``m_ji`` (the pose of frame i in frame j) is inverted (``⊖``, its covariance through the
    Jacobian of the inversion) and the two estimates are averaged with their information,
    linearised about ``m_ij``: ``x = x_ij + Σ Σ_ji'⁻¹ (x_ji' − x_ij)``, ``Σ = s (Σ_ij⁻¹ + Σ_ji'⁻¹)⁻¹``
    with ``s`` = ``covariance_scale``. The two matches use different scans and different fields
    (``S_j`` on ``I_i``, ``S_i`` on ``I_j``), so their errors are partly independent.

    Parameters
    ----------
    m_ij, m_ji : Match
        The two directions of one pair (same method).
    covariance_scale : float
        Multiplies the fused covariance.

    A direction whose covariance is not finite and positive definite (ICP that found no
    overlap) carries no weight: the other direction is returned alone, or ``m_ij`` when neither
    has one.

    Returns
    -------
    Match
        ``method`` gets the suffix ``"_both_ways"``; ``score``, ``n_points`` and
        ``fraction_on_field`` are those of ``m_ij``; ``degenerate`` if either is, ``converged``
        if both are; the run time is the sum.
    """
    x_b = ominus(m_ji.x_ij)
    J = ominus_jacobian(m_ji.x_ij)
    C_b = J @ m_ji.cov @ J.T
    name, t = m_ij.method + "_both_ways", m_ij.run_time_s + m_ji.run_time_s
    ok_a, ok_b = _positive_definite(m_ij.cov), _positive_definite(C_b)
    if not (ok_a and ok_b):
        # a direction without a usable covariance (ICP that found no overlap, residual-free data)
        # carries no weight: the other direction is the answer; with neither, j onto i as it is
        if ok_b:
            return replace(m_ij, method=name, x_ij=x_b, cov=C_b, degenerate=m_ji.degenerate,
                           converged=m_ji.converged, run_time_s=t)
        return replace(m_ij, method=name, run_time_s=t)
    d = x_b - m_ij.x_ij
    d[2] = wrap_angle(d[2])
    I_a, I_b = np.linalg.inv(m_ij.cov), np.linalg.inv(C_b)
    C = np.linalg.inv(I_a + I_b)
    x = m_ij.x_ij + C @ I_b @ d
    x[2] = float(wrap_angle(x[2]))
    C = covariance_scale * 0.5 * (C + C.T)
    return replace(m_ij, method=name, x_ij=x, cov=C, degenerate=m_ij.degenerate or m_ji.degenerate,
                   converged=m_ij.converged and m_ji.converged, run_time_s=t)


def match_pair(hist: Histories, i: int, j: int, *, method: str = "acoustic", params: MatchParams | None = None,
               x_prior: ArrayLike | None = None, prior_cov: ArrayLike | None = None,
               both_ways: bool = True) -> Match:
    """Match revolution j onto revolution i of a mission with one of `METHODS` (module doc).

    ``x_prior`` (default: the dead-reckoning prior `Histories.prior`) starts the search;
    ``prior_cov`` widens its window (default: the dead reckoning's, for the field methods).
    ``both_ways`` (the default): also match i onto j (from the inverse prior, with its covariance
    carried through the inversion) and fuse the two (`fuse_both_ways`); False: j onto i only.
    """
    if both_ways:
        a = match_pair(hist, i, j, method=method, params=params, x_prior=x_prior, prior_cov=prior_cov,
                       both_ways=False)
        xp = hist.prior(i, j)[0] if x_prior is None else np.asarray(x_prior, dtype=np.float64)
        cp = None
        if prior_cov is not None:
            Jp = ominus_jacobian(xp)
            cp = Jp @ np.asarray(prior_cov, dtype=np.float64) @ Jp.T
        b = match_pair(hist, j, i, method=method, params=params, x_prior=ominus(xp), prior_cov=cp, both_ways=False)
        return fuse_both_ways(a, b)
    if i == j:
        raise MatchError(f"a revolution is not matched against itself (i = j = {i})")
    for k in (i, j):
        if not 0 <= k < len(hist):
            raise MatchError(f"revolution {k} does not exist: the recording has {len(hist)} (0..{len(hist) - 1})")
    if method not in METHODS:
        raise MatchError(f"unknown method {method!r}: one of {', '.join(METHODS)}")
    x_dr, c_dr = hist.prior(i, j)
    x0 = x_dr if x_prior is None else np.asarray(x_prior, dtype=np.float64)
    c0 = c_dr if prior_cov is None else np.asarray(prior_cov, dtype=np.float64)
    sj = hist.scan(j)
    if method.startswith("icp"):
        return icp(hist.scan(i), sj, x0, mode="point_to_point" if method == "icp_point" else "point_to_line", i=i, j=j)
    if method == "acoustic":
        pyr = hist.field(i)
    else:
        key = (method, i)
        if key not in hist._fields:
            fine = hist.field(i)[-1]
            hist._fields[key] = _range_pyramid(method, hist.scan(i), hist.params.levels_m, fine.resolution_m,
                                               hist.params.floor)
        pyr = hist._fields[key]
    return match_field(pyr, sj, x0, prior_cov=c0, params=params, i=i, j=j, method=method)


def score_surface(pyramid: LikelihoodField | Sequence[LikelihoodField], scan: RangeScan | np.ndarray, x_best: ArrayLike,
                  *, half_m: float = 1.0, step_m: float = 0.05,
                  half_rad: float = math.radians(10.0), step_rad: float = math.radians(0.25)) -> dict[str, Any]:
    """``L`` on the finest level about ``x_best``: over (x, y) at its θ, and over θ at its (x, y).

    Returns
    -------
    dict
        ``dx_m`` (nx,), ``dy_m`` (ny,), ``score_xy`` (nx, ny), ``dtheta_rad`` (nt,), ``score_theta`` (nt,).
    """
    fld = pyramid if isinstance(pyramid, LikelihoodField) else tuple(pyramid)[-1]
    p = scan.p_frame_m if isinstance(scan, RangeScan) else np.asarray(scan, dtype=np.float64)
    xb = np.asarray(x_best, dtype=np.float64)
    d = step_m * np.arange(-int(half_m / step_m), int(half_m / step_m) + 1)
    X = np.stack(np.meshgrid(d, d, indexing="ij"), -1).reshape(-1, 2)
    P = np.column_stack([X + xb[:2], np.full(X.shape[0], xb[2])])
    sxy = score_poses(fld, p, P).reshape(d.size, d.size)
    dt = step_rad * np.arange(-int(half_rad / step_rad), int(half_rad / step_rad) + 1)
    T = np.column_stack([np.full(dt.size, xb[0]), np.full(dt.size, xb[1]), xb[2] + dt])
    st = score_poses(fld, p, T)
    return {"dx_m": d, "dy_m": d, "score_xy": sxy, "dtheta_rad": dt, "score_theta": st}


def save_match_png(path: StrPath, match: Match, surface: dict[str, Any], *, truth: ArrayLike | None = None) -> None:
    """A PNG of a match's score surface: L over (x, y) at the best θ and over θ, the prior marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.2), gridspec_kw={"width_ratios": [1.1, 1]})
    x = match.x_ij
    ext = (x[1] + surface["dy_m"][0], x[1] + surface["dy_m"][-1], x[0] + surface["dx_m"][0], x[0] + surface["dx_m"][-1])
    im = a1.imshow(surface["score_xy"], origin="lower", extent=ext, aspect="equal", cmap="viridis")
    a1.plot([x[1]], [x[0]], "r+", ms=12, label="match")
    a1.plot([match.x_prior[1]], [match.x_prior[0]], "wx", ms=8, label="prior")
    if truth is not None:
        t = np.asarray(truth, dtype=np.float64)
        a1.plot([t[1]], [t[0]], "o", mfc="none", mec="orange", label="truth")
    a1.set_xlabel("y (m)")
    a1.set_ylabel("x (m)")
    a1.legend(loc="upper right", fontsize=8)
    fig.colorbar(im, ax=a1, label="log-likelihood L")
    a2.plot(np.degrees(x[2] + surface["dtheta_rad"]), surface["score_theta"], "k-")
    a2.axvline(math.degrees(x[2]), color="r", lw=0.8)
    a2.axvline(math.degrees(match.x_prior[2]), color="gray", ls="--", lw=0.8)
    a2.set_xlabel("θ (deg)")
    a2.set_ylabel("L")
    sd = np.sqrt(np.diag(match.cov))
    fig.suptitle(f"S_{match.j} on {match.method} field of revolution {match.i}: x = {x[0]:.3f} m, y = {x[1]:.3f} m, "
                 f"θ = {math.degrees(x[2]):.2f}° (σ {sd[0]:.3f} m, {sd[1]:.3f} m, {math.degrees(sd[2]):.2f}°)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def multi_gap_pairs(n: int, gaps: Iterable[int] = (1, 2, 4)) -> list[tuple[int, int]]:
    """Pairs ``(j − g, j)`` for every revolution j and gap g: the chaining set of a mission
    (`correct_trajectory`; gaps of 8 and more were worse than the dead reckoning's prior on the
    tuning missions: 10–20 cm and 1–2° median, NEES 10–20)."""
    return [(j - g, j) for j in range(n) for g in gaps if j - g >= 0]


def save_localization_png(path: StrPath, fmap: LikelihoodField, res: MclResult, *, truth: ArrayLike | None = None) -> None:
    """A PNG of the map with the MCL estimates (and their spreads) over the revolutions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(7, 7))
    ax.imshow(fmap.f, extent=fmap.extent_m, cmap="gray_r", vmax=1.0)
    x = res.x_world_sonar
    if np.any(fmap.x_world_frame != 0):   # estimates in the map's raster frame
        x = oplus(ominus(fmap.x_world_frame), x)
    ax.plot(x[:, 1], x[:, 0], "r.-", label="MCL estimate")
    for k in np.flatnonzero(res.converged):
        ax.add_patch(Circle((x[k, 1], x[k, 0]), max(res.spread[k, :2].max(), 0.05), color="r", fill=False, lw=0.6))
    if truth is not None:
        t = np.asarray(truth, dtype=np.float64)
        ax.plot(t[:, 1], t[:, 0], "g.-", label="truth")
    ax.set_xlabel("y (m)")
    ax.set_ylabel("x (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"Monte Carlo localisation: first converged at revolution {res.first_converged}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ============================================================================= pose graph
@dataclass
class PoseGraph:
    """An SE(2) pose graph over nodes ``x_world_k`` (N, 3), with one shared heading bias ``b`` (rad).

    Factors: relative poses ``z_ab`` (residual ``wrap(⊖x_a ⊕ x_b − z_ab)``), absolute headings
    ``z_k`` of a compass (residual ``wrap(θ_k − z_k − b)``: its bias is common to all), and a
    prior on ``b``; each weighed by its information. Node 0 is held fixed (the start is known).
    Solved by Gauss–Newton on the dense normal equations (3N + 1 unknowns).
    """

    x_world: np.ndarray
    edges: list[Any] = field(default_factory=list)
    headings: list[Any] = field(default_factory=list)
    bias_rad: float = 0.0
    bias_sigma_rad: float | None = None
    #: Matches kept by the χ² gate (`correct_trajectory`).
    n_matches_kept: int = 0

    def add(self, a: int, b: int, z_ab: ArrayLike, cov_ab: ArrayLike, kind: str = "match") -> None:
        """A relative-pose factor (``cov_ab`` (3, 3); made positive definite if it is not)."""
        c = 0.5 * (np.asarray(cov_ab, dtype=np.float64) + np.asarray(cov_ab, dtype=np.float64).T)
        ev = np.linalg.eigvalsh(c)
        if not np.all(np.isfinite(c)):
            raise MatchError(f"edge {a}→{b}: a covariance with non-finite values")
        if ev.min() <= 1e-12 * max(ev.max(), 1e-12):
            c = c + np.eye(3) * (1e-12 + max(0.0, -ev.min()) * 2 + 1e-9 * max(ev.max(), 1e-12))
        self.edges.append((int(a), int(b), np.asarray(z_ab, dtype=np.float64), np.linalg.inv(c), kind))

    def add_heading(self, k: int, z_rad: float, sigma_rad: float) -> None:
        """An absolute heading factor on node k (a compass reading with the shared bias)."""
        self.headings.append((int(k), float(z_rad), 1.0 / float(sigma_rad) ** 2))

    def _system(self, x: np.ndarray, bias: float) -> tuple[np.ndarray, np.ndarray, float]:
        n = x.shape[0]
        nv = 3 * n + 1
        H = np.zeros((nv, nv))
        g = np.zeros(nv)
        cost = 0.0
        for a, b, z, W, _ in self.edges:
            inv_a = ominus(x[a])
            r = wrap_angle_vec(oplus(inv_a, x[b]) - z)
            j1, j2 = oplus_jacobians(inv_a, x[b])
            blocks = ((a, j1 @ ominus_jacobian(x[a])), (b, j2))
            cost += float(r @ W @ r)
            for u, Ju in blocks:
                g[3 * u:3 * u + 3] += Ju.T @ W @ r
                for v, Jv in blocks:
                    H[3 * u:3 * u + 3, 3 * v:3 * v + 3] += Ju.T @ W @ Jv
        for k, z, w in self.headings:
            r = float(wrap_angle(x[k, 2] - z - bias))
            cost += w * r * r
            idx = (3 * k + 2, nv - 1)
            J = (1.0, -1.0)
            for ia, ja in zip(idx, J):
                g[ia] += ja * w * r
                for ib, jb in zip(idx, J):
                    H[ia, ib] += ja * w * jb
        if self.bias_sigma_rad:
            w = 1.0 / self.bias_sigma_rad ** 2
            cost += w * bias * bias
            g[-1] += w * bias
            H[-1, -1] += w
        if not self.headings:
            H[-1, -1] += 1.0
        return H, g, cost

    def optimise(self, iterations: int = 30, tol: float = 1e-9) -> np.ndarray:
        """Gauss–Newton from the current nodes; returns (and keeps) the optimised nodes."""
        x = self.x_world.copy()
        bias = self.bias_rad
        n = x.shape[0]
        for _ in range(iterations):
            H, g, _ = self._system(x, bias)
            H[:3, :3] += np.eye(3) * 1e12          # node 0 fixed
            d = -np.linalg.solve(H + 1e-12 * np.eye(H.shape[0]), g)
            x = x + d[:-1].reshape(n, 3)
            x[:, 2] = wrap_angle(x[:, 2])
            bias += float(d[-1])
            if np.max(np.abs(d)) < tol:
                break
        self.x_world, self.bias_rad = x, bias
        return x

    def cost(self) -> float:
        """The weighted sum of squared residuals (χ²) at the current nodes."""
        return self._system(self.x_world, self.bias_rad)[2]


def wrap_angle_vec(r: ArrayLike) -> np.ndarray:
    """Poses (..., 3) with their angle wrapped to (−π, π]."""
    r = np.array(r, dtype=np.float64)
    r[..., 2] = wrap_angle(r[..., 2])
    return r


#: χ² of 3 degrees of freedom at 99.9 %: the gate of a match against its prior (`correct_trajectory`).
CHI2_3DOF_999 = 16.266236196238129


def gate_match(m: Match, prior_cov: ArrayLike, chi2: float = CHI2_3DOF_999) -> bool:
    """A match agrees with its prior when ``(x − x⁰)ᵀ (Σ + Σ⁰)⁻¹ (x − x⁰) ≤ chi2`` (and is not degenerate)."""
    d = wrap_angle_vec(m.x_ij - m.x_prior)
    c = m.cov + np.asarray(prior_cov, dtype=np.float64)
    return (not m.degenerate) and float(d @ np.linalg.solve(c, d)) <= chi2


def correct_trajectory(hist: Histories, matches: Iterable[Match], *, x_nodes: ArrayLike | None = None,
                       gate: bool = True, compass: bool = True) -> tuple[np.ndarray, Poses, PoseGraph]:
    """Chain matches over a mission: a pose graph over the revolutions' frames (module doc).

    Factors: the dead reckoning between consecutive frames (the EKF's relative pose and covariance,
    its heading left to the next factor); with ``compass`` (and an EKF track) the EKF heading of
    every frame with the compass bias as one shared unknown (its prior from the EKF) — the compass
    does not drift, so the heading of a long chain stays bounded; the matches (``x_ij`` and its
    covariance), those that disagree with their dead-reckoning prior beyond the 99.9 % χ² gate
    left out (``gate``; degenerate ones always).

    Parameters
    ----------
    hist : Histories
    matches : iterable of Match
    x_nodes : (N, 3) array_like, optional
        Initial node poses (default: dead reckoning).

    Returns
    -------
    x_world_sonar : (N, 3) float64
        Corrected pose of each revolution's frame.
    poses : ulscal.msis.poses.Poses
        The corrected vehicle trajectory at the track's times: each revolution frame's correction
        ``δ_k = x̂_k ⊕ ⊖x_k^DR`` interpolated in time (constant before the first and after the last
        central time), applied as ``δ(t) ⊕ x_world_sonar^DR(t) ⊕ ⊖x_vehicle_sonar``.
    graph : PoseGraph
    """
    from ulscal.msis.poses import Poses

    n = len(hist)
    x_dr = np.stack([hist.x_world_sonar(k) for k in range(n)])
    g = PoseGraph(x_dr.copy() if x_nodes is None else np.asarray(x_nodes, dtype=np.float64).copy())
    track = hist.track
    use_compass = compass and track.source == "ekf"
    from ulscal.msis.dead_reckoning import _B, _T

    for k in range(n - 1):
        z, c = hist.prior(k, k + 1)
        c = c + np.diag([1e-6, 1e-6, 1e-8])
        if use_compass:      # the heading comes from the compass factors
            c = c + np.diag([0.0, 0.0, 1e2])
        g.add(k, k + 1, z, c, kind="dead_reckoning")
    if use_compass:
        for k in range(n):
            t = hist.centre_time_s(k)
            q = int(np.argmin(np.abs(track.time_s - t)))
            P = track.cov[q]
            var = max(P[_T, _T] + P[_B, _B] + 2 * P[_T, _B], 1e-10)
            g.add_heading(k, float(x_dr[k, 2]), math.sqrt(var))
        q0 = int(np.argmin(np.abs(track.time_s - hist.centre_time_s(0))))
        g.bias_sigma_rad = math.sqrt(max(track.cov[q0, _B, _B], 1e-12))
    kept = 0
    for m in matches:
        if m.degenerate:
            continue
        if gate and not track.static and not gate_match(m, hist.prior(m.i, m.j)[1]):
            continue
        g.add(m.i, m.j, m.x_ij, m.cov, kind="match")
        kept += 1
    g.n_matches_kept = kept
    x_opt = g.optimise()
    delta = oplus(x_opt, ominus(x_dr))
    tc = np.array([hist.centre_time_s(k) for k in range(n)])
    t = track.time_s
    x_ws = oplus(track.state[:, :3], hist.x_vehicle_sonar)
    dth = np.unwrap(delta[:, 2])
    d_t = np.column_stack([np.interp(t, tc, delta[:, 0]), np.interp(t, tc, delta[:, 1]),
                           wrap_angle(np.interp(t, tc, dth))])
    x_wv = oplus(oplus(d_t, x_ws), ominus(hist.x_vehicle_sonar))
    return x_opt, Poses(t, x_wv), g


# ============================================================================= maps and MCL
def mosaic(fields: Sequence[LikelihoodField], *, resolution_m: float | None = None,
           x_world_frames: ArrayLike | None = None) -> LikelihoodField:
    """A map: base fields (`acoustic_field`) placed in the world by their ``x_world_frame`` (or
    ``x_world_frames``) and combined by the maximum, on a world-aligned raster."""
    fields = list(fields)
    if not fields:
        raise MatchError("a map needs at least one field")
    xw = [np.asarray(f.x_world_frame) for f in fields] if x_world_frames is None else list(np.asarray(x_world_frames))
    res = float(resolution_m or fields[0].resolution_m)
    corners = []
    for f, x in zip(fields, xw):
        y0, y1, xb, xt = f.extent_m
        c = np.array([[xt, y0], [xt, y1], [xb, y0], [xb, y1]])
        corners.append(oplus_point_batch(x, c))
    c = np.vstack(corners)
    lo = np.floor(c.min(0) / res) * res
    hi = np.ceil(c.max(0) / res) * res
    xs = hi[0] - res * np.arange(int(round((hi[0] - lo[0]) / res)) + 1)
    ys = lo[1] + res * np.arange(int(round((hi[1] - lo[1]) / res)) + 1)
    P = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)
    out = np.zeros(P.shape[:2], np.float32)
    seen = np.zeros(P.shape[:2], bool)
    for f, x in zip(fields, xw):
        q = oplus_point_batch(ominus(x), P.reshape(-1, 2)).reshape(P.shape)
        v = f.lookup(q)
        s = f.seen if f.seen is not None else np.ones(f.shape, bool)
        rc = np.rint(f.rc_from_xy(q)).astype(np.int64)
        ok = (rc[..., 0] >= 0) & (rc[..., 1] >= 0) & (rc[..., 0] < f.shape[0]) & (rc[..., 1] < f.shape[1])
        sn = np.zeros(ok.shape, bool)
        sn[ok] = s[rc[ok][:, 0], rc[ok][:, 1]]
        out = np.maximum(out, np.where(sn, v, 0.0).astype(np.float32))
        seen |= sn
    return LikelihoodField(f=out, resolution_m=res, x_max_m=float(xs[0]), y_min_m=float(ys[0]),
                           x_world_frame=np.zeros(3), time_s=float(np.mean([f.time_s for f in fields])),
                           floor=fields[0].floor, sigma_m=0.0, kind="map", seen=seen)


@dataclass(frozen=True)
class MclParams:
    """Settings of `monte_carlo_localisation`.

    Attributes
    ----------
    n_particles : int
        Particles of the uniform start.
    n_particles_tracking : int
        Particles once converged (resampled down).
    tempering : float
        Weights ``∝ exp(τ L)``: τ < 1 for the correlation of a scan's points (τ = 1/cluster size).
    max_points : int
        Points of a scan used per update (evenly subsampled).
    motion_sigma : (3,) tuple
        Added motion noise per revolution, m, m, rad (beside the dead reckoning's covariance).
    converged_m, converged_rad : float
        Converged when the weighted spread is below these.
    """

    n_particles: int = 40000
    n_particles_tracking: int = 2000
    tempering: float = 0.2
    max_points: int = 150
    motion_sigma: tuple[Any, ...] = (0.05, 0.05, math.radians(0.5))
    converged_m: float = 0.3
    converged_rad: float = math.radians(3.0)


@dataclass(frozen=True, eq=False)
class MclResult:
    """Per revolution: the estimate (weighted mean of the particles) of the sonar pose in the world.

    Attributes
    ----------
    time_s : (N,) float64
        Central time of each revolution.
    x_world_sonar : (N, 3) float64
    spread : (N, 3) float64
        Weighted standard deviation of x, y (m) and θ (rad).
    converged : (N,) bool
    n_particles : (N,) int
    """

    time_s: np.ndarray
    x_world_sonar: np.ndarray
    spread: np.ndarray
    converged: np.ndarray
    n_particles: np.ndarray

    @property
    def first_converged(self) -> int:
        """Index of the first converged revolution (−1: never)."""
        k = np.flatnonzero(self.converged)
        return int(k[0]) if k.size else -1


def _weighted_spread(X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mx = w @ X[:, :2]
    ang = math.atan2(float(w @ np.sin(X[:, 2])), float(w @ np.cos(X[:, 2])))
    dx = X[:, :2] - mx
    d_th = wrap_angle(X[:, 2] - ang)
    sd = np.sqrt(np.array([w @ dx[:, 0] ** 2, w @ dx[:, 1] ** 2, w @ d_th ** 2]))
    return np.array([mx[0], mx[1], ang]), sd


def monte_carlo_localisation(map_pyramid: LikelihoodField | Sequence[LikelihoodField], hist: Histories, *,
                             region: tuple[float, float, float, float] | None = None, params: MclParams | None = None,
                             seed: int = 0) -> MclResult:
    """Localise a mission's revolutions in a known map with a particle filter (module doc).

    Parameters
    ----------
    map_pyramid : LikelihoodField or sequence of LikelihoodField
        The map's levels, coarse to fine (`LikelihoodField.pyramid` of `mosaic`), world frame given
        by its ``x_world_frame``. The first update weighs on the coarsest level, the second on the
        next, and so on (annealing).
    hist : Histories
        The mission (scans ``S_j`` and the dead-reckoning relative motion between them).
    region : (x_min, x_max, y_min, y_max), optional
        The uniform start, world frame, m (default: the bounding box of the map's seen pixels).
    params : MclParams, optional
    seed : int
    """
    prm = params or MclParams()
    levels = (map_pyramid,) if isinstance(map_pyramid, LikelihoodField) else tuple(map_pyramid)
    rng = np.random.default_rng(seed)
    m_world = np.asarray(levels[-1].x_world_frame, dtype=np.float64)
    if region is None:
        base = levels[-1]
        seen = base.seen if base.seen is not None else base.f > 0
        rr, cc = np.nonzero(seen)
        if rr.size == 0:
            raise MatchError("the map has no seen pixels: nothing to localise in")
        xs = base.x_max_m - rr * base.resolution_m
        ys = base.y_min_m + cc * base.resolution_m
        pts = oplus_point_batch(m_world, np.column_stack([xs, ys]))
        region = (pts[:, 0].min(), pts[:, 0].max(), pts[:, 1].min(), pts[:, 1].max())
    x0, x1, y0, y1 = (float(v) for v in region)
    n = prm.n_particles
    X = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(-math.pi, math.pi, n)])
    N = len(hist)
    est = np.zeros((N, 3))
    spread = np.zeros((N, 3))
    conv = np.zeros(N, bool)
    npart = np.zeros(N, np.int64)
    inv_m = ominus(m_world)
    for j in range(N):
        if j > 0:
            z, c = hist.prior(j - 1, j)
            c = c + np.diag(np.square(prm.motion_sigma))
            L = np.linalg.cholesky(c + 1e-12 * np.eye(3))
            U = z[None, :] + rng.standard_normal((X.shape[0], 3)) @ L.T
            X = oplus(X, U)
        sj = hist.scan(j).p_frame_m
        if sj.shape[0] > prm.max_points:
            sj = sj[np.linspace(0, sj.shape[0] - 1, prm.max_points).astype(int)]
        fld = levels[min(j, len(levels) - 1)]
        Xm = oplus(inv_m, X)                                 # particles in the map's frame
        S = score_poses(fld, sj, Xm)
        lw = prm.tempering * S
        w = np.exp(lw - lw.max())
        w /= w.sum()
        est[j], spread[j] = _weighted_spread(X, w)
        conv[j] = bool(spread[j, 0] < prm.converged_m and spread[j, 1] < prm.converged_m
                       and spread[j, 2] < prm.converged_rad)
        npart[j] = X.shape[0]
        # low-variance resampling (down to the tracking count once the cloud is compact)
        m_out = prm.n_particles_tracking if (spread[j, :2].max() < 2.0) else X.shape[0]
        pos = (rng.uniform() + np.arange(m_out)) / m_out
        idx = np.minimum(np.searchsorted(np.cumsum(w), pos), X.shape[0] - 1)
        X = X[idx]
    t = np.array([hist.centre_time_s(k) for k in range(N)])
    return MclResult(time_s=t, x_world_sonar=est, spread=spread, converged=conv, n_particles=npart)
