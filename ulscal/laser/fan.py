r"""The laser fan through its window, and where a camera ray meets it.

In the laser frame (docs/conventions.md) the dry fan is the x–z plane: rays from the apex
(the origin) with directions ``(sin φ, 0, cos φ)``. A flat window (a `FlatPort` in the laser
frame) refracts every ray; unless the window normal lies in the fan plane the refracted rays no
longer share a plane (a curved ruled surface, close to an elliptic cone; Palomer et al.), so a
camera ray is intersected with the refracted fan, not with the dry plane. Two independent
formulations:

- `LaserFan.intersect` (the fast path) solves over the fan angle: the refracted ray of in-air
  angle φ leaves the window at ``a(φ)`` in direction ``e(φ)`` (the closed form of
  `FlatPort.back_project`), and meets the camera ray ``o + t d`` where
  ``det[e(φ), d, a(φ) − o] = 0``; a secant iteration from the dry-plane crossing converges to
  rounding level in ≈ 3 steps, then ``t`` is closed form. ≈ 2·10⁶ rays/s on one core.
- `LaserFan.intersect_exhaustive` (the fallback and the reference) works along the camera ray:
  a point ``X`` lies on the refracted fan exactly when the in-air ray from the apex that
  reaches it through the window (`FlatPort.forward_project`, exact) has no y component;
  ``g(t) = v_y(X(t))`` is bracketed on a log-spaced grid of ``t`` and solved by the Illinois
  method to ~1e-13 m. Robust at long range, where the camera ray and the fan meet at a small
  angle, but ≈ 50× slower.

The two agree to ≤ 1e-10 m over whole images, misses included (`tests/test_laser_fan.py`).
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

        Fast path, solved over the fan angle instead of along the camera ray: the refracted
        fan ray of in-air angle φ leaves the window at ``a(φ)`` in direction ``e(φ)`` (closed
        form, `_fan_ray_coefficients`); it meets the camera ray ``o + t d`` where the two lines
        are coplanar, ``g(φ) = det[e(φ), d, a(φ) − o] = 0``. ``g`` is a few trigonometric and
        square-root terms per evaluation (no iterative forward projection); a secant iteration
        started from the dry-plane crossing, with its angle refracted into the water, converges
        in ≈ 3 steps to rounding level (rays retire once a step is below 1e-12 rad, by then
        superlinear convergence has made φ exact to rounding). ``t`` then follows in closed
        form from the two lines; a crossing behind the window or outside ``t_range_m`` is a
        miss. The root in φ is unique for any camera ray that does not lie close to the fan
        plane itself (the plane through the ray and the apex cuts the near-planar fan of
        directions ``e(φ)`` once, transversally), which a camera several cm off the fan
        guarantees; `tests/test_laser_fan.py` checks it against the exhaustive search over
        whole images, misses included. Rays where the secant does not converge (or leaves
        ``|φ| < π/2``) go through the bracketing search of `intersect_exhaustive` (an
        independent formulation on `FlatPort.forward_project`); ``tol_m`` and ``n_grid``
        apply to that search.
        """
        o = as_vectors(o_cam, 3, "o_cam").reshape(-1, 3)
        d = as_vectors(d_cam, 3, "d_cam").reshape(-1, 3)
        T_lc = invert(self.T_cam_laser)
        R, tr = T_lc[:3, :3], T_lc[:3, 3]
        ol = o @ R.T + tr
        dl = d @ R.T
        if self.window is None:
            # The dry fan is the plane y = 0 of the laser frame: closed form.
            ok = np.abs(dl[:, 1]) > 1e-12
            t = np.where(ok, -ol[:, 1] / np.where(ok, dl[:, 1], 1.0), 0.0)
            ok &= (t > t_range_m[0]) & (t < t_range_m[1])
            t = np.where(ok, t, 0.0)
            return np.where(ok[:, None], o + t[:, None] * d, 0.0), t, ok
        t, valid, settled = self._intersect_phi(ol, dl, t_range_m)
        rest = np.flatnonzero(~settled)
        p = o + t[:, None] * d
        if rest.size:
            p_r, t_r, v_r = self.intersect_exhaustive(o[rest], d[rest], t_range_m=t_range_m, n_grid=n_grid, tol_m=tol_m)
            p[rest], t[rest], valid[rest] = p_r, t_r, v_r
        return np.where(valid[:, None], p, 0.0), np.where(valid, t, 0.0), valid

    def _fan_ray_coefficients(self, s, c):
        r"""The refracted fan ray of in-air direction ``v = (sin φ, 0, cos φ)`` (laser frame).

        With ``n`` the window normal, ``c_n = v·n``, the Snell invariant ``sin² = 1 − c_n²``
        and ``cos_k = √(1 − μ_k² sin²)`` (``μ_k = n_in / n_k``) in medium *k*, the closed form
        of `FlatPort.back_project` becomes

        .. math:: a = α v + β n, \quad e = γ v + δ n,

        with ``α = D_0/c_n + B``, ``B = Σ_k t_k μ_k / cos_k``, ``β = Σ_k t_k − B c_n``,
        ``γ = μ_w``, ``δ = cos_w − μ_w c_n``. Returns ``(α, β, γ, δ, ok)`` (arrays like ``s``);
        ``ok`` is False where the ray misses the window or is totally reflected.
        """
        w = self.window
        nx, nz = w.normal_cam[0], w.normal_cam[2]
        cn = s * nx + c * nz
        sin2 = np.maximum(1.0 - cn * cn, 0.0)
        ok = cn > 1e-12
        cn_safe = np.where(ok, cn, 1.0)
        B = np.zeros_like(s)
        T = 0.0
        for layer in w.layers:
            mu = w.n_inside / layer.index
            ck2 = 1.0 - mu * mu * sin2
            ok &= ck2 > 0.0
            B += layer.thickness_m * mu / np.sqrt(np.maximum(ck2, 1e-300))
            T += layer.thickness_m
        mu_w = w.n_inside / w.n_water
        cw2 = 1.0 - mu_w * mu_w * sin2
        ok &= cw2 > 0.0
        alpha = w.distance_m / cn_safe + B
        beta = T - B * cn
        delta = np.sqrt(np.maximum(cw2, 0.0)) - mu_w * cn
        return alpha, beta, mu_w, delta, ok

    def _intersect_phi(self, ol, dl, t_range_m, max_iter: int = 12):
        """The secant solve of `intersect` over the fan angle, laser-frame rays (N, 3) each.

        A ray retires when ``|Δφ_k| · max(|Δφ_k|, |Δφ_{k−1}|) ≤ 1e-15``: the secant error after
        the step is ``≈ K |Δφ_k Δφ_{k−1}|`` with ``K = g''/2g' ≈ 0.2`` here, so φ is then exact to
        ≈ 2e-16 rad (≤ 1e-12 m along the camera ray even at 12 m, where ``dt/dφ ≈ 2000 m``).

        Returns ``(t, valid, settled)``: ``valid`` where the crossing was found inside
        ``t_range_m`` in front of the window; ``settled`` also where the solve converged to a
        crossing outside that range or behind the window (a definite miss: the root in φ is
        unique, see `intersect`); ``t`` is 0 where not valid. Rays not ``settled`` need the
        bracketing search."""
        n = ol.shape[0]
        nx, ny, nz = self.window.normal_cam
        ox, oy, oz = ol[:, 0], ol[:, 1], ol[:, 2]
        dx, dy, dz = dl[:, 0], dl[:, 1], dl[:, 2]
        # det[x, d, y] = x · (d × y), with w0 = −o the apex seen from the ray origin.
        P1 = dy * nz - dz * ny                       # det[ex, d, n]
        P2 = dx * ny - dy * nx                       # det[ez, d, n]
        cx = dz * oy - dy * oz                       # (d × w0), w0 = -o
        cy = dx * oz - dz * ox
        cz = dy * ox - dx * oy
        Q1, Q2 = cx, cz                              # det[ex, d, w0], det[ez, d, w0]
        Rn = cx * nx + cy * ny + cz * nz             # det[n, d, w0]

        def g(phi, idx):
            s, c = np.sin(phi), np.cos(phi)
            al, be, ga, de, ok = self._fan_ray_coefficients(s, c)
            val = (ga * be - de * al) * (s * P1[idx] + c * P2[idx]) + ga * (s * Q1[idx] + c * Q2[idx]) + de * Rn[idx]
            return val, ok

        # Start: the dry plane y = 0, its in-water angle refracted back into the air.
        ok0 = np.abs(dy) > 1e-12
        t0 = np.where(ok0, -oy / np.where(ok0, dy, 1.0), 1.0)
        psi = np.arctan2(ox + t0 * dx, oz + t0 * dz)
        phi_a = np.arcsin(np.clip(self.window.n_water / self.window.n_inside * np.sin(psi), -0.999, 0.999))
        idx = np.arange(n)
        phi_b = phi_a + 1e-6
        g_a, _ = g(phi_a, idx)
        g_b, ok_b = g(phi_b, idx)
        last = np.full(n, 1e-6)
        phi = np.zeros(n)
        conv = np.zeros(n, dtype=bool)
        alive = ok0 & ok_b
        for _ in range(max_iter):
            den = g_b - g_a
            nzd = den != 0
            step = np.where(nzd, g_b * (phi_b - phi_a) / np.where(nzd, den, 1.0), 0.0)
            phi_a, g_a = phi_b, g_b
            phi_b = phi_b - step
            alive &= np.isfinite(phi_b) & (np.abs(phi_b) < 0.5 * np.pi)
            a_step = np.abs(step)
            done = alive & (a_step * np.maximum(a_step, last) <= 1e-15)
            phi[idx[done]] = phi_b[done]
            conv[idx[done]] = True
            keep = alive & ~done
            idx, phi_a, g_a, phi_b, last = idx[keep], phi_a[keep], g_a[keep], phi_b[keep], a_step[keep]
            if idx.size == 0:
                break
            g_b, alive = g(phi_b, idx)
        # The crossing on each converged ray, in closed form from the two lines
        # a + s e = o + t d:  t = ((a − o) × e)·(d × e) / |d × e|².
        s, c = np.sin(phi), np.cos(phi)
        al, be, ga, de, ok = self._fan_ray_coefficients(s, c)
        ax, ay, az = al * s + be * nx, be * ny, al * c + be * nz
        ex, ey, ez = ga * s + de * nx, de * ny, ga * c + de * nz
        wx, wy, wz = ax - ox, ay - oy, az - oz
        ux, uy, uz = dy * ez - dz * ey, dz * ex - dx * ez, dx * ey - dy * ex          # d × e
        vx, vy, vz = wy * ez - wz * ey, wz * ex - wx * ez, wx * ey - wy * ex          # (a − o) × e
        den = ux * ux + uy * uy + uz * uz
        settled = ok & conv & (den > 1e-24)
        t = (vx * ux + vy * uy + vz * uz) / np.where(settled, den, 1.0)
        s_fan = (t * dx - wx) * ex + (t * dy - wy) * ey + (t * dz - wz) * ez           # along the fan ray, m
        ok = settled & (s_fan > 0.0) & (t > t_range_m[0]) & (t < t_range_m[1])
        return np.where(ok, t, 0.0), ok, settled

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
