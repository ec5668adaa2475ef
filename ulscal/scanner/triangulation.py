r"""Stripe pixels → points in the camera frame: the exact path and a per-row lookup table.

In the camera frame the camera, its port, the laser, its window and the water are one rigid
optical system, so for a given water index the map from a stripe pixel ``(u, v)`` to the point
``p_cam`` it sees on the refracted fan is one fixed, smooth function. Two ways to evaluate it:

**Exact** (`triangulate_exact`): pixel → ray in water through the camera port
(`RefractiveCamera.pixel_to_water_ray`, closed form after undistortion) → crossing with the
refracted fan (`LaserFan.intersect`, a secant solve over the fan angle to rounding level). The
Jacobian ``∂p_cam/∂u`` (for the per-point σ) is a central difference of the same path.

**Table** (`TriangulationTable`): stripe profiles sample integer rows ``v``. Per row the table
holds the exact map on a grid of columns ``u_j = u_0 + j h`` (``h`` = ``step_px``, default
≈ W/192 rounded to a power of two: 4 px on `uls100`, 8 px on `wide`) and interpolates it with
cubic Hermite polynomials. What is interpolated is not ``p_cam`` itself, whose depth grows like
``1/(u_∞ − u)`` towards the column ``u_∞`` where the camera ray runs parallel to the fan (so
its fourth derivative explodes at long range), but the four smooth quantities

.. math:: w = 1/t, \qquad \mathbf{m} = w\, \mathbf{p}_{cam},

with ``t`` the range along the ray in water (from the port's outer face). For a pinhole and a
plane ``w`` is exactly a ratio of two affine functions of the normalised ray; with ports it stays
that smooth, with no pole. Then ``p = m / w``, ``t = 1 / w`` and
``∂p/∂u = (∂m/∂u − p ∂w/∂u) / w``. Node slopes are fourth-order finite differences of the node
values (central, or one-sided at the edges of the grid and of the region where the ray meets the
fan; no extra exact evaluations), so the interpolation error is O(h⁴). The nodes are solved out
to 1000 m, beyond the exact path's 12 m, so that intervals up to the end of the range have
stencils (``w`` passes smoothly through 1/12 m⁻¹); a point interpolated beyond the range is
invalid, as on the exact path, and one within 1e-6 of either end of it goes to the exact path.

Every interval is *certified* when the table is built: the exact path is evaluated at its
midpoint, where the Hermite error term ``s²(1 − s)² f⁗ h⁴ / 24`` peaks; intervals whose
midpoint error exceeds ``tol_m / 2`` (default 1e-8 m), whose slopes lack a stencil or whose
midpoint is itself invalid are marked untrusted, and pixels that fall in them go through the
exact path. So do pixels on non-integer rows, on rows outside the image, and outside the grid.
The error grows like ``t²`` (``δp ≈ t δm − t² d δw``), so certification ends the table's reach
at ≈ 6 m on `uls100` and near 12 m on `wide`; rays farther out, and rays that miss the fan,
take the exact path. Measured over every pixel of both reference devices, at random sub-pixel
columns, the table is within 1.0e-8 m of the exact path (below the 2e-8 m bound ``tol_m``,
far below the 1e-7 m budget), ``|∂p/∂u|`` within 2e-6 relative;
`tests/test_triangulation_table.py` asserts it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ulscal.errors import DegenerateGeometryError
from ulscal.geometry._checks import as_vectors

__all__ = ["triangulate_exact", "TriangulationTable", "default_step_px"]

#: Column step of the exact central difference for ``∂p/∂u`` (px).
JACOBIAN_DU_PX = 1e-2


def triangulate_exact(camera, fan, q_px, *, jacobian: bool = True, t_range_m=(0.02, 12.0)):
    """Points on the refracted fan seen at pixels, by the exact path.

    Parameters
    ----------
    camera : ulscal.camera.refractive.RefractiveCamera
        Camera + port (camera frame) in the water of the scan.
    fan : ulscal.laser.fan.LaserFan
        Laser fan and window, posed in the camera frame.
    q_px : array_like, shape (N, 2)
        Stripe pixels ``(u, v)`` (distorted image, OpenCV convention).
    jacobian : bool
        Also return ``∂p_cam/∂u`` by a central difference of ±`JACOBIAN_DU_PX` (truncation
        error ≈ 1e-6 relative; costs two more evaluations); one-sided for pixels within that
        step of the edge of the valid region.
    t_range_m : (float, float)
        Ranges along the ray in water searched for the crossing (m).

    Returns
    -------
    p_cam : ndarray, shape (N, 3)
        Points, camera frame (m); zeros where not valid.
    range_m : ndarray, shape (N,)
        Distance along the ray in water from the port's outer face (m); 0 where not valid.
    dp_du : ndarray, shape (N, 3) or None
        ``∂p_cam/∂u`` (m/px); zeros where not valid; None if ``jacobian`` is False.
    valid : ndarray of bool, shape (N,)
        False where the pixel cannot be back-projected or its ray does not cross the fan
        inside ``t_range_m``.
    """
    q = as_vectors(q_px, 2, "q_px").reshape(-1, 2)
    o, d, ok = camera.pixel_to_water_ray(q)
    p, t, ok2 = fan.intersect(o, d, t_range_m=t_range_m)
    valid = ok & ok2
    if not jacobian:
        return np.where(valid[:, None], p, 0.0), np.where(valid, t, 0.0), None, valid
    du = JACOBIAN_DU_PX
    n = q.shape[0]
    qq = np.concatenate([q + [du, 0.0], q - [du, 0.0]])
    o2, d2, okq = camera.pixel_to_water_ray(qq)
    p2, _, okp = fan.intersect(o2, d2, t_range_m=t_range_m)
    okj = okq & okp
    up, dn = okj[:n], okj[n:]
    # central difference; one-sided within du of the edge of the valid region
    dp = np.where((up & dn)[:, None], (p2[:n] - p2[n:]) / (2.0 * du),
                  np.where(up[:, None], (p2[:n] - p), (p - p2[n:])) / du)
    valid &= up | dn
    vm = valid[:, None]
    return np.where(vm, p, 0.0), np.where(valid, t, 0.0), np.where(vm, dp, 0.0), valid


#: Nodes of the table are solved to this range (m), beyond the range of the exact path.
NODE_T_MAX_M = 1000.0


def _slopes(F, ok, h):
    """Fourth-order finite-difference slopes (per px) of node values ``F`` (H, M+1, K) along
    axis 1, where ``ok`` (H, M+1) allows: central ``(f₋₂ − 8f₋₁ + 8f₁ − f₂)/12h`` where the
    five nodes around are valid, else one-sided ``∓(25f₀ − 48f±₁ + 36f±₂ − 16f±₃ + 3f±₄)/12h``
    on the valid side (at the edges of the grid and of the valid region). Returns
    ``(S, has_slope)``."""
    S = np.zeros_like(F)
    has = np.zeros_like(ok)
    c = ok[:, :-4] & ok[:, 1:-3] & ok[:, 2:-2] & ok[:, 3:-1] & ok[:, 4:]      # window j-2 … j+2, j = 2 … M-2
    S[:, 2:-2] = np.where(c[..., None], (F[:, :-4] - 8.0 * F[:, 1:-3] + 8.0 * F[:, 3:-1] - F[:, 4:]) / (12.0 * h), 0.0)
    has[:, 2:-2] = c
    fwd = ok[:, :-4] & ok[:, 1:-3] & ok[:, 2:-2] & ok[:, 3:-1] & ok[:, 4:]    # window j … j+4, j = 0 … M-4
    fwd &= ~has[:, :-4]
    Sf = (-25.0 * F[:, :-4] + 48.0 * F[:, 1:-3] - 36.0 * F[:, 2:-2] + 16.0 * F[:, 3:-1] - 3.0 * F[:, 4:]) / (12.0 * h)
    S[:, :-4] = np.where(fwd[..., None], Sf, S[:, :-4])
    has[:, :-4] |= fwd
    bwd = ok[:, :-4] & ok[:, 1:-3] & ok[:, 2:-2] & ok[:, 3:-1] & ok[:, 4:]    # window j-4 … j, j = 4 … M
    bwd &= ~has[:, 4:]
    Sb = (25.0 * F[:, 4:] - 48.0 * F[:, 3:-1] + 36.0 * F[:, 2:-2] - 16.0 * F[:, 1:-3] + 3.0 * F[:, :-4]) / (12.0 * h)
    S[:, 4:] = np.where(bwd[..., None], Sb, S[:, 4:])
    has[:, 4:] |= bwd
    return S, has


def default_step_px(width_px: int) -> float:
    """Table column step: ≈ ``width_px / 192`` rounded to a power of two (≥ 1 px).

    The interpolation error scales as ``(h / W)⁴`` (the map varies on the scale of the image:
    distortion, refraction angles), so a fixed number of intervals per row gives about the same
    accuracy on any camera: 4 px on 752-px `uls100`, 8 px on 1280-px `wide`."""
    return float(2 ** max(0, round(math.log2(width_px / 192.0))))


@dataclass(frozen=True, eq=False)
class TriangulationTable:
    """Per-row cubic Hermite tables of the exact pixel → ``p_cam`` map (module docstring).

    Build with `build`; evaluate with `lookup` (or `ulscal.scanner.assemble.ScannerModel.triangulate`).

    Attributes
    ----------
    width_px, height_px : int
        Image size; rows ``0 … height_px − 1`` are tabulated.
    u0_px : float
        Column of node 0 (px); node ``j`` is at ``u0_px + j step_px``.
    step_px : float
        Node spacing ``h`` (px).
    coef : ndarray, shape (4, height_px · n_intervals, 4)
        Power-basis coefficients ``c_k`` (axis 0, ``f(s) = Σ c_k s^k`` with ``s ∈ [0, 1)``
        across the interval) per (row, interval) (axis 1, flattened row-major) of the four
        tabulated quantities ``(m_x, m_y, m_z, w)`` (axis 2; ``m = p_cam / t`` dimensionless,
        ``w = 1/t`` in 1/m). Zeros on untrusted intervals.
    trusted : ndarray of bool, shape (height_px · n_intervals,)
        Intervals certified at build time; pixels elsewhere use the exact path.
    n_intervals : int
    tol_m : float
        Certification tolerance: an interval is trusted if its midpoint error ≤ ``tol_m / 2``.
    max_check_error_m : float
        Largest midpoint error over the trusted intervals (m).
    build_time_s : float
        Wall time of `build` (s).
    t_range_m : (float, float)
        Range window of the exact path the table reproduces.
    """

    width_px: int
    height_px: int
    u0_px: float
    step_px: float
    coef: np.ndarray
    trusted: np.ndarray
    n_intervals: int
    tol_m: float
    max_check_error_m: float
    build_time_s: float
    t_range_m: tuple

    @classmethod
    def build(cls, camera, fan, *, step_px: float | None = None, tol_m: float = 2e-8,
              t_range_m=(0.02, 12.0)) -> "TriangulationTable":
        """Tabulate the exact map on every image row (see the module docstring).

        Parameters
        ----------
        camera : ulscal.camera.refractive.RefractiveCamera
        fan : ulscal.laser.fan.LaserFan
        step_px : float, optional
            Node spacing (px); `default_step_px` of the image width if not given.
        tol_m : float
            Certification tolerance (m), > 0.
        t_range_m : (float, float)
            As for `triangulate_exact`.

        Cost: ``H (2M + 1)`` exact evaluations (nodes and midpoints, ``M = ⌈W/h⌉ + 4``
        intervals per row), ≈ 0.25–0.5 s on one core for the reference devices; memory
        ``128 H M`` bytes (14 MB on `uls100`, 22 MB on `wide`).
        """
        t_start = time.perf_counter()
        cam = camera.camera
        W, H = cam.width_px, cam.height_px
        h = float(step_px) if step_px is not None else default_step_px(W)
        if not (h > 0 and math.isfinite(h)):
            raise DegenerateGeometryError(f"step_px must be a positive number of pixels; got {step_px}")
        if not tol_m > 0:
            raise DegenerateGeometryError(f"tol_m must be > 0; got {tol_m}")
        # Nodes from two steps left of the image edge to two steps right of it, so that every
        # column of [-0.5, W - 0.5] lies in an interval with central slope stencils.
        M = int(math.ceil(W / h)) + 4                       # intervals; nodes 0 … M
        u0 = -0.5 - 2.0 * h
        un = u0 + h * np.arange(M + 1)
        rows = np.arange(H, dtype=float)
        U, V = np.meshgrid(un, rows)                          # (H, M + 1)
        # Nodes are solved out to NODE_T_MAX_M (w = 1/t is smooth through t = t_range_m[1]), so
        # that intervals up to the end of the range have full slope stencils.
        t_nodes = (t_range_m[0], max(float(t_range_m[1]), NODE_T_MAX_M))
        p, t, _, ok = triangulate_exact(camera, fan, np.column_stack([U.ravel(), V.ravel()]),
                                        jacobian=False, t_range_m=t_nodes)
        ok = ok.reshape(H, M + 1)
        t = t.reshape(H, M + 1)
        w = np.where(ok, 1.0 / np.where(ok, t, 1.0), 0.0)
        F = np.concatenate([p.reshape(H, M + 1, 3) * w[..., None], w[..., None]], axis=-1)   # (H, M+1, 4)
        S, sok = _slopes(F, ok, h)
        f0, f1 = F[:, :-1], F[:, 1:]
        s0, s1 = h * S[:, :-1], h * S[:, 1:]
        coef = np.stack([f0, s0, 3.0 * (f1 - f0) - 2.0 * s0 - s1, 2.0 * (f0 - f1) + s0 + s1], axis=2)  # (H, M, 4, 4)
        trusted = sok[:, :-1] & sok[:, 1:]
        # Certification at the interval midpoints.
        um = un[:-1] + 0.5 * h
        Um, Vm = np.meshgrid(um, rows)
        pm, _, _, okm = triangulate_exact(camera, fan, np.column_stack([Um.ravel(), Vm.ravel()]),
                                          jacobian=False, t_range_m=t_nodes)
        fm = coef[:, :, 0] + 0.5 * coef[:, :, 1] + 0.25 * coef[:, :, 2] + 0.125 * coef[:, :, 3]   # (H, M, 4)
        wm = fm[..., 3]
        trusted &= okm.reshape(H, M) & (wm > 0)
        pi = fm[..., :3] / np.where(trusted, wm, 1.0)[..., None]
        err = np.linalg.norm(pi - pm.reshape(H, M, 3), axis=-1)
        trusted &= err <= 0.5 * tol_m
        coef[~trusted] = 0.0
        max_err = float(np.max(err[trusted], initial=0.0))
        coef = np.ascontiguousarray(np.moveaxis(coef.reshape(H * M, 4, 4), 1, 0))    # (4 powers, cells, 4)
        return cls(W, H, u0, h, coef, trusted.reshape(-1), M,
                   float(tol_m), max_err, time.perf_counter() - t_start, tuple(t_range_m))

    @property
    def trusted_fraction(self) -> float:
        """Fraction of the tabulated intervals that were certified."""
        return float(np.mean(self.trusted))

    @property
    def nbytes(self) -> int:
        return int(self.coef.nbytes + self.trusted.nbytes)

    def locate(self, u_px, v_px):
        """Table cells of pixels: ``(cell, s, inside)``.

        ``cell`` (N,) int is the flat (row, interval) index, ``s`` (N,) the position across the
        interval in [0, 1), ``inside`` (N,) bool True where the pixel lies on an integer row of
        the image, inside the grid and in a trusted interval; elsewhere ``cell`` is 0."""
        u = np.asarray(u_px, dtype=np.float64).reshape(-1)
        v = np.asarray(v_px, dtype=np.float64).reshape(-1)
        with np.errstate(invalid="ignore"):
            x = (u - self.u0_px) / self.step_px
            inside = np.isfinite(x) & (x >= 0.0) & (x < self.n_intervals) & (v >= 0) & (v <= self.height_px - 1)
            inside &= v == np.floor(v)
        xs = np.where(inside, x, 0.0)
        j = xs.astype(np.int64)
        cell = np.where(inside, v, 0.0).astype(np.int64) * self.n_intervals + j
        inside &= self.trusted[cell]
        return np.where(inside, cell, 0), xs - j, inside

    def interpolate(self, cell, s):
        """Interpolated ``(p_cam (N, 3), range_m (N,), dp_du (N, 3))`` at located pixels
        (`locate`); meaningful only where ``inside``."""
        # one contiguous (N, 4) gather per power: twice as fast as gathering (N, 4, 4) blocks
        c0, c1, c2, c3 = (np.take(self.coef[k], cell, axis=0) for k in range(4))
        s = s[:, None]
        f = ((c3 * s + c2) * s + c1) * s + c0
        df = ((3.0 * c3 * s + 2.0 * c2) * s + c1) * (1.0 / self.step_px)
        w = f[:, 3]
        t = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)     # 0 (outside any range) if w ≤ 0
        p = f[:, :3] * t[:, None]
        dp = (df[:, :3] - p * df[:, 3:4]) * t[:, None]
        return p, t, dp

    def lookup(self, camera, fan, q_px, *, jacobian: bool = True):
        """``p_cam, range_m, dp_du, valid`` of pixels, as `triangulate_exact` returns them:
        from the table where it is certified, from the exact path elsewhere.

        ``camera`` and ``fan`` must be the ones the table was built from (they serve the
        exact fallback)."""
        q = as_vectors(q_px, 2, "q_px").reshape(-1, 2)
        cell, s, inside = self.locate(q[:, 0], q[:, 1])
        p, t, dp = self.interpolate(cell, s)
        # The nodes reach beyond the exact path's range; outside it a point is invalid, and
        # within 1e-6 (relative) of either end the exact path decides.
        t_lo, t_hi = self.t_range_m
        near = (np.abs(t - t_lo) <= 1e-6 * t_lo) | (np.abs(t - t_hi) <= 1e-6 * t_hi)
        valid = inside & (t > t_lo) & (t < t_hi) & ~near
        inside &= ~near
        rest = np.flatnonzero(~inside)
        if rest.size:
            pe, te, dpe, ve = triangulate_exact(camera, fan, q[rest], jacobian=jacobian, t_range_m=self.t_range_m)
            p[rest], t[rest], valid[rest] = pe, te, ve
            if jacobian:
                dp[rest] = dpe
        vm = valid[:, None]
        p = np.where(vm, p, 0.0)
        return p, np.where(valid, t, 0.0), (np.where(vm, dp, 0.0) if jacobian else None), valid
