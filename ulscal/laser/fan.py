r"""The laser fan through its window, and where a camera ray meets it.

In the laser frame (docs/conventions.md) the dry fan is the x–z plane: rays from the apex
(the origin) with directions ``(sin φ, 0, cos φ)``. A flat window (a `FlatPort` in the laser
frame) refracts every ray; unless the window normal lies in the fan plane the refracted rays no
longer share a plane (a curved ruled surface, close to an elliptic cone; Palomer et al.), so a
camera ray is intersected with the refracted fan, not with the dry plane:

a point ``X`` in the water lies on the refracted fan exactly when the in-air ray from the apex
that reaches it through the window (`FlatPort.forward_project`, exact) lies in the dry fan
plane, i.e. has no y component. Along a camera ray ``X(t) = o + t d`` the function
``g(t) = v_y(X(t))`` changes sign where the ray crosses the fan: it is bracketed on a
log-spaced grid of ``t`` and solved by the Illinois method to ~1e-13 m. This is robust at long
range, where the camera ray and the fan meet at a small angle and a dry-plane start would be
far off.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.geometry._checks import as_vectors
from ulscal.geometry.roots import illinois_point, illinois_update
from ulscal.geometry.transforms import apply_directions, apply_points, invert
from ulscal.optics.flatport import FlatPort

__all__ = ["LaserFan"]


@dataclass(frozen=True)
class LaserFan:
    """A line laser's fan as seen from the camera.

    Attributes
    ----------
    T_cam_laser : ndarray, shape (4, 4)
        Laser frame in the camera frame.
    window : FlatPort or None
        The laser window in the laser frame (None: a dry fan, a plane).
    """

    T_cam_laser: np.ndarray
    window: FlatPort | None = None

    def rays(self, phi_rad):
        """Fan rays after the window, camera frame: origins and unit directions, (..., 3) each."""
        phi = np.asarray(phi_rad, dtype=np.float64)
        d_l = np.stack([np.sin(phi), np.zeros_like(phi), np.cos(phi)], axis=-1)
        if self.window is None:
            o_l = np.zeros_like(d_l)
            ok = np.ones(phi.shape, dtype=bool)
        else:
            o_l, d_l, ok = self.window.back_project(d_l)
        return apply_points(self.T_cam_laser, o_l), apply_directions(self.T_cam_laser, d_l), ok

    def _g(self, o_l, d_l, t):
        """y component of the in-air apex ray reaching o_l + t d_l (laser frame), and validity."""
        X = o_l + t[:, None] * d_l
        if self.window is None:
            r = np.linalg.norm(X, axis=1)
            return X[:, 1] / np.where(r > 0, r, 1.0), r > 0
        v, ok = self.window.forward_project(X)
        return v[:, 1], ok

    def effective_plane(self):
        """``(n, d)``: the plane (camera frame) that best fits the refracted fan over 0.2–4 m."""
        phi = np.linspace(-0.7, 0.7, 41)
        a, e, ok = self.rays(phi)
        pts = np.concatenate([a[ok] + s * e[ok] for s in (0.2, 1.0, 4.0)])
        c = pts.mean(axis=0)
        n = np.linalg.svd(pts - c)[2][2]
        return n, float(n @ c)

    def intersect(self, o_cam, d_cam, *, t_range_m=(0.02, 12.0), n_grid: int = 48, tol_m: float = 1e-13):
        """Intersect camera rays with the refracted fan (see `intersect_exhaustive` for the
        parameters and returns).

        Fast path: start on the fan's best-fit plane and run a secant iteration on ``g(t)``
        (≈ 5 forward projections per ray); rays where it does not converge inside
        ``t_range_m`` go through the bracketing search of `intersect_exhaustive`."""
        o = as_vectors(o_cam, 3, "o_cam").reshape(-1, 3)
        d = as_vectors(d_cam, 3, "d_cam").reshape(-1, 3)
        if self.window is None:
            return self.intersect_exhaustive(o, d, t_range_m=t_range_m, n_grid=n_grid, tol_m=tol_m)
        n_eff, d_eff = self._plane()
        den = d @ n_eff
        t0 = np.where(np.abs(den) > 1e-9, (d_eff - o @ n_eff) / np.where(np.abs(den) > 1e-9, den, 1.0), -1.0)
        T_lc = invert(self.T_cam_laser)
        ol = apply_points(T_lc, o)
        dl = apply_directions(T_lc, d)
        ok = (t0 > t_range_m[0]) & (t0 < t_range_m[1])
        t_a = np.where(ok, t0, 1.0)
        t_b = t_a * (1.0 + 1e-4)
        g_a, ok_a = self._g(ol, dl, t_a)
        g_b, ok_b = self._g(ol, dl, t_b)
        ok &= ok_a & ok_b
        conv = np.zeros(o.shape[0], dtype=bool)
        for _ in range(12):
            den_g = g_b - g_a
            step = np.where(np.abs(den_g) > 0, g_b * (t_b - t_a) / np.where(np.abs(den_g) > 0, den_g, 1.0), 0.0)
            t_a, g_a = t_b, g_b
            t_b = t_b - step
            inside = (t_b > t_range_m[0]) & (t_b < t_range_m[1])
            ok &= inside & np.isfinite(t_b)
            t_b = np.where(ok, t_b, 1.0)
            g_b, okg = self._g(ol, dl, t_b)
            ok &= okg
            conv = ok & (np.abs(step) < tol_m * 10)
            if np.all(conv | ~ok):
                break
        p = o + t_b[:, None] * d
        valid = conv.copy()
        rest = np.flatnonzero(~conv)
        if rest.size:
            p_r, t_r, v_r = self.intersect_exhaustive(o[rest], d[rest], t_range_m=t_range_m, n_grid=n_grid, tol_m=tol_m)
            p[rest], t_b[rest], valid[rest] = p_r, t_r, v_r
        return np.where(valid[:, None], p, 0.0), np.where(valid, t_b, 0.0), valid

    def _plane(self):
        cache = self.__dict__.get("_plane_cache")
        if cache is None:
            cache = self.effective_plane()
            object.__setattr__(self, "_plane_cache", cache)
        return cache

    def intersect_exhaustive(self, o_cam, d_cam, *, t_range_m=(0.02, 12.0), n_grid: int = 48, tol_m: float = 1e-13):
        """Intersect camera rays (camera frame, e.g. rays in water from `RefractiveCamera`).

        Parameters
        ----------
        o_cam, d_cam : array_like, shape (N, 3)
            Ray origins (m) and unit directions.
        t_range_m : (float, float)
            Distances along the rays searched for the crossing (m).

        Returns
        -------
        p_cam : ndarray, shape (N, 3)
            Intersection points (camera frame, m); zeros where invalid.
        t_m : ndarray, shape (N,)
            Distance along each camera ray.
        valid : ndarray of bool, shape (N,)
            False where the ray does not cross the fan within ``t_range_m``.
        """
        o = as_vectors(o_cam, 3, "o_cam").reshape(-1, 3)
        d = as_vectors(d_cam, 3, "d_cam").reshape(-1, 3)
        T_lc = invert(self.T_cam_laser)
        ol = apply_points(T_lc, o)
        dl = apply_directions(T_lc, d)
        n = o.shape[0]
        grid = np.geomspace(t_range_m[0], t_range_m[1], n_grid)
        G = np.empty((n, n_grid))
        OK = np.empty((n, n_grid), dtype=bool)
        for k, tk in enumerate(grid):
            G[:, k], OK[:, k] = self._g(ol, dl, np.full(n, tk))
        sign_change = OK[:, :-1] & OK[:, 1:] & (np.sign(G[:, :-1]) != np.sign(G[:, 1:]))
        valid = sign_change.any(axis=1)
        k = np.argmax(sign_change, axis=1)                       # first crossing along the ray
        a, b = grid[k], grid[np.minimum(k + 1, n_grid - 1)]
        fa, fb = G[np.arange(n), k], G[np.arange(n), np.minimum(k + 1, n_grid - 1)]
        side = np.zeros(n)
        t = a.copy()
        for _ in range(100):
            t = illinois_point(a, b, fa, fb)
            ft, okt = self._g(ol, dl, t)
            if np.all((np.abs(b - a) < tol_m) | ~valid | (ft == 0)):
                break
            a, b, fa, fb, side = illinois_update(a, b, fa, fb, t, ft, side)
            valid &= okt
        p = o + t[:, None] * d
        return np.where(valid[:, None], p, 0.0), np.where(valid, t, 0.0), valid
