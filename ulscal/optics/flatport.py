r"""A flat, possibly tilted, multi-layer port in front of a camera (air → glass… → water).

Geometry, in the camera frame (origin at the optical centre): all faces are planes normal to
the unit vector ``normal_cam``, which points from the camera into the water and may be tilted
with respect to the optical axis. The inner face lies at ``distance_m`` from the camera centre
along the normal; layer *k* has thickness ``t_k`` and index ``n_k``, from the inside out; the
medium inside is air (``n_inside``), outside water (``n_water``).

Because the faces are parallel, Snell's invariant ``s = n_k sin θ_k`` is the same in every
medium, and the whole path lies in the *plane of refraction* spanned by the normal and the
in-air ray.

**Back-projection** (closed form): for a unit in-air ray ``v`` with tangential part
``v_t = v - (v·n) n``, the direction in medium *k* is

.. math:: d_k = \frac{n_{in}}{n_k} v_t + \sqrt{1 - \frac{n_{in}^2}{n_k^2}|v_t|^2}\; n

and the ray leaves the outer face at ``o = D_0 v / (v·n) + Σ_k t_k d_k / (d_k·n)``.

**Forward projection** (exact): a water point at axial distance ``z = p·n`` and radial
distance ``r`` from the normal through the camera centre is reached by the in-air ray whose
invariant ``s`` solves

.. math:: F(s) = \sum_k L_k \frac{s}{\sqrt{n_k^2 - s^2}} - r = 0, \qquad
          L = (D_0, t_1, …, t_K, z - D_K)

``F`` is increasing and convex on ``[0, s_max)``, ``s_max = min n``; it is solved by Newton's
method inside a shrinking bracket with bisection as the safeguard, to machine precision. On the
axis ``r = 0`` gives ``s = 0`` exactly; near grazing the bracket keeps the iterate in the domain.
Points that no in-air ray reaches (behind the outer face, or outside the Snell window of a port
with ``distance_m = 0``) are reported invalid.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ulscal.errors import DegenerateGeometryError, ShapeError
from ulscal.geometry._checks import as_vectors

__all__ = ["PortLayer", "FlatPort", "PortTrace"]


@dataclass(frozen=True)
class PortLayer:
    """One glass layer of a port.

    Attributes
    ----------
    thickness_m : float
        Thickness along the port normal (m), > 0.
    index : float
        Refractive index at the laser wavelength.
    material : str, optional
        Material name (see `ulscal.optics.glass`), for provenance only.
    """

    thickness_m: float
    index: float
    material: str | None = None

    def __post_init__(self):
        if not (self.thickness_m > 0 and np.isfinite(self.thickness_m)):
            raise DegenerateGeometryError(f"layer thickness_m must be > 0; got {self.thickness_m}")
        if not (self.index >= 1.0 and np.isfinite(self.index)):
            raise DegenerateGeometryError(f"layer index must be ≥ 1; got {self.index}")


@dataclass(frozen=True)
class PortTrace:
    """The full path of rays through a port (for tests, plots and diagnostics).

    Attributes
    ----------
    vertices : ndarray, shape (..., K + 1, 3)
        Where each ray crosses each face, inner face first (camera frame, m).
    directions : ndarray, shape (..., K + 2, 3)
        Unit directions in air, in each layer and in water.
    indices : ndarray, shape (K + 2,)
        Refractive index of each of those media.
    valid : ndarray of bool, shape (...)
    """

    vertices: np.ndarray
    directions: np.ndarray
    indices: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class FlatPort:
    """A flat multi-layer port; see the module docstring for the geometry and the equations.

    Attributes
    ----------
    normal_cam : ndarray, shape (3,)
        Unit normal of the faces in the camera frame, pointing into the water.
    distance_m : float
        Distance from the camera centre to the inner face along the normal (m), ≥ 0.
    layers : tuple of PortLayer
        Glass layers from the inside out (may be empty: a bare air–water interface).
    n_water : float
        Refractive index of the water at the working wavelength.
    n_inside : float
        Refractive index of the gas inside the housing (1.0 for the air reference that
        water indices are quoted against).
    """

    normal_cam: np.ndarray
    distance_m: float
    layers: tuple = field(default_factory=tuple)
    n_water: float = 1.333
    n_inside: float = 1.0

    def __post_init__(self):
        n = as_vectors(self.normal_cam, 3, "normal_cam")
        if n.shape != (3,):
            raise ShapeError(f"normal_cam must have shape (3,); got {n.shape}")
        norm = np.linalg.norm(n)
        if not norm > 0:
            raise DegenerateGeometryError("port normal_cam must be non-zero")
        n = n / norm
        if n[2] <= 0:
            raise DegenerateGeometryError(
                f"port normal {n} points away from the camera's viewing direction (+z)"
            )
        layers = tuple(l if isinstance(l, PortLayer) else PortLayer(*l) for l in self.layers)
        if not (self.distance_m >= 0 and np.isfinite(self.distance_m)):
            raise DegenerateGeometryError(f"distance_m must be ≥ 0; got {self.distance_m}")
        if not (self.n_water >= 1.0 and self.n_inside >= 1.0):
            raise DegenerateGeometryError("indices of water and inside gas must be ≥ 1")
        object.__setattr__(self, "normal_cam", n)
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "distance_m", float(self.distance_m))
        object.__setattr__(self, "n_water", float(self.n_water))
        object.__setattr__(self, "n_inside", float(self.n_inside))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_materials(cls, normal_cam, distance_m, layers, *, wavelength_nm, water, n_inside=1.0):
        """Build a port from material names and water conditions.

        Parameters
        ----------
        normal_cam : array_like, shape (3,)
        distance_m : float
        layers : sequence of (thickness_m, material_name_or_index)
        wavelength_nm : float
            Laser wavelength in vacuum (nm).
        water : ulscal.optics.water.Water or float
            Water conditions, or a refractive index directly.
        """
        from ulscal.optics.glass import get_material

        built = []
        for thickness_m, mat in layers:
            if isinstance(mat, str):
                built.append(PortLayer(thickness_m, float(get_material(mat).index(wavelength_nm)), mat))
            else:
                built.append(PortLayer(thickness_m, float(mat)))
        n_w = float(water) if np.isscalar(water) else water.refractive_index(wavelength_nm)
        return cls(normal_cam, distance_m, tuple(built), n_w, n_inside)

    def with_water(self, n_water: float) -> "FlatPort":
        """The same port in water of another refractive index."""
        return replace(self, n_water=float(n_water))

    # ------------------------------------------------------------------ properties
    @property
    def indices(self) -> np.ndarray:
        """Indices of the media in order: inside, layers…, water; shape (K + 2,)."""
        return np.array([self.n_inside, *(l.index for l in self.layers), self.n_water])

    @property
    def outer_distance_m(self) -> float:
        """Distance from the camera centre to the outer face along the normal (m)."""
        return self.distance_m + sum(l.thickness_m for l in self.layers)

    # ------------------------------------------------------------------ back-projection
    def _media_directions(self, v):
        """Unit directions in every medium for unit in-air rays v (..., 3) with v·n > 0."""
        n = self.normal_cam
        c_in = np.sum(v * n, axis=-1)
        vt = v - c_in[..., None] * n
        sin2 = np.sum(vt * vt, axis=-1)
        dirs, ok = [v], np.ones(v.shape[:-1], dtype=bool)
        for n_k in self.indices[1:]:
            mu = self.n_inside / n_k
            c2 = 1.0 - mu * mu * sin2
            ok &= c2 > 0.0
            dirs.append(mu * vt + np.sqrt(np.maximum(c2, 0.0))[..., None] * n)
        return dirs, c_in, ok

    def back_project(self, v_cam):
        """Rays in water from in-air rays leaving the camera centre (closed form).

        Parameters
        ----------
        v_cam : array_like, shape (..., 3)
            In-air ray directions from the camera centre, camera frame (any non-zero length).

        Returns
        -------
        o_water : ndarray, shape (..., 3)
            Where each ray leaves the outer face into the water (camera frame, m).
        d_water : ndarray, shape (..., 3)
            Unit ray directions in the water (camera frame).
        valid : ndarray of bool, shape (...)
            False where the ray does not reach the port (v·n ≤ 0) or is totally internally
            reflected at a face; the outputs there are finite placeholders (zeros).
        """
        v = as_vectors(v_cam, 3, "v_cam")
        nv = np.linalg.norm(v, axis=-1, keepdims=True)
        good_len = nv[..., 0] > 0
        v = v / np.where(nv > 0, nv, 1.0)
        dirs, c_in, ok = self._media_directions(v)
        valid = good_len & (c_in > 1e-12) & ok
        c_safe = np.where(valid, c_in, 1.0)
        o = v * (self.distance_m / c_safe)[..., None]
        n = self.normal_cam
        for layer, d_k in zip(self.layers, dirs[1:-1]):
            ck = np.sum(d_k * n, axis=-1)
            o = o + d_k * (layer.thickness_m / np.where(valid, ck, 1.0))[..., None]
        d_w = dirs[-1]
        vm = valid[..., None]
        return np.where(vm, o, 0.0), np.where(vm, d_w, 0.0), valid

    def trace(self, v_cam) -> PortTrace:
        """The whole path of in-air rays through the port; see `PortTrace`."""
        v = as_vectors(v_cam, 3, "v_cam")
        v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        dirs, c_in, ok = self._media_directions(v)
        valid = (c_in > 1e-12) & ok
        n = self.normal_cam
        o = v * (self.distance_m / np.where(valid, c_in, 1.0))[..., None]
        verts = [o]
        for layer, d_k in zip(self.layers, dirs[1:-1]):
            ck = np.sum(d_k * n, axis=-1)
            o = o + d_k * (layer.thickness_m / np.where(valid, ck, 1.0))[..., None]
            verts.append(o)
        return PortTrace(np.stack(verts, axis=-2), np.stack(dirs, axis=-2), self.indices, valid)

    # ------------------------------------------------------------------ forward projection
    def forward_project(self, p_water, *, max_iter: int = 100):
        """The in-air ray from the camera centre that reaches each water point (exact).

        Parameters
        ----------
        p_water : array_like, shape (..., 3)
            Points in the water, camera frame (m).
        max_iter : int
            Iteration cap of the safeguarded Newton solve (about 5 are used on realistic data).

        Returns
        -------
        v_cam : ndarray, shape (..., 3)
            Unit in-air ray directions, camera frame; the port normal where invalid.
        valid : ndarray of bool, shape (...)
            False for points on or behind the outer face, outside the Snell window, or (never
            seen in practice) where the solve did not converge.
        """
        p = as_vectors(p_water, 3, "p_water")
        lead = p.shape[:-1]
        p = p.reshape(-1, 3)
        n = self.normal_cam
        z = p @ n
        w = p - z[:, None] * n
        r = np.sqrt(np.sum(w * w, axis=-1))
        L_w = z - self.outer_distance_m
        valid = np.isfinite(z) & np.isfinite(r) & (L_w > 0)

        # Fixed media (inside gas and glass) and the water, whose length varies per point.
        fixed_L = np.array([self.distance_m, *(l.thickness_m for l in self.layers)])
        fixed_n = self.indices[:-1]
        keep = fixed_L > 0
        fixed_L, fixed_n = fixed_L[keep], fixed_n[keep]
        n_w = self.n_water
        s_max = min(self.n_inside, n_w, *(fixed_n if fixed_n.size else [n_w]))

        # Points no ray reaches: F(s_max) < 0 when no medium of index s_max has a length > 0.
        unbounded_fixed = bool(np.any(fixed_n == s_max))
        if not unbounded_fixed and n_w != s_max:
            F_sup = L_w * s_max / np.sqrt(n_w * n_w - s_max * s_max) + np.sum(
                fixed_L * s_max / np.sqrt(fixed_n * fixed_n - s_max * s_max)) - r
            valid &= F_sup > 0

        s = np.zeros_like(r)
        act = np.flatnonzero(valid & (r > 0))
        if act.size:
            s[act] = self._solve_invariant(r[act], L_w[act], fixed_L, fixed_n, n_w, s_max, max_iter, valid, act)
        sin_in = s / self.n_inside
        cos_in = np.sqrt((1.0 - sin_in) * (1.0 + sin_in))
        e_r = w / np.where(r > 0, r, 1.0)[:, None]
        v = cos_in[:, None] * n + sin_in[:, None] * e_r
        v = np.where(valid[:, None], v, n)
        return v.reshape(lead + (3,)), valid.reshape(lead)

    def _solve_invariant(self, r, L_w, fixed_L, fixed_n, n_w, s_max, max_iter, valid, act):
        """Safeguarded Newton solve of F(s) = 0 for each point; marks non-converged invalid.

        Newton steps are accepted while they stay inside the bracket [lo, hi] that the signs of
        F maintain, else the bracket is bisected. A point has converged when its last Newton
        residual |F| (the radial miss of the ray at the point, m) is below ``tol_m`` = 1e-13 m
        before a last accepted Newton step, or when the step no longer changes s.
        """
        tol_m = 1e-13
        # One Newton step from s = 0 lands right of the root (F convex): monotone from there.
        s = r / (np.sum(fixed_L / fixed_n) + L_w / n_w)
        lo = np.zeros_like(s)
        hi = np.full_like(s, s_max)
        s = np.where(s < s_max, s, 0.5 * s_max)
        todo = np.arange(s.size)
        for it in range(max_iter):
            full = todo.size == s.size
            sa = s if full else s[todo]
            ra = r if full else r[todo]
            La = L_w if full else L_w[todo]
            lo_a = lo if full else lo[todo]
            hi_a = hi if full else hi[todo]
            F, dF = self._radial(sa, La, fixed_L, fixed_n, n_w)
            F -= ra
            pos = F > 0
            hi_a = np.where(pos, sa, hi_a)
            lo_a = np.where(pos, lo_a, sa)
            step = F / dF
            s_new = sa - step
            inside = (s_new >= lo_a) & (s_new <= hi_a)
            s_new = np.where(inside, s_new, 0.5 * (lo_a + hi_a))
            s_new = np.where(F == 0, sa, s_new)
            conv = (inside & ((np.abs(F) <= tol_m) | (np.abs(step) <= 4e-16 * sa))) | (F == 0) | (hi_a - lo_a <= 4e-16 * hi_a)
            if full:
                s, lo, hi = s_new, lo_a, hi_a
            else:
                s[todo], lo[todo], hi[todo] = s_new, lo_a, hi_a
            todo = todo[~conv]
            if todo.size == 0:
                break
        valid[act[todo]] = False
        return s

    @staticmethod
    def _radial(s, L_w, fixed_L, fixed_n, n_w):
        """F(s) + r and F'(s) of the forward solve, for arrays s, L_w of shape (N,)."""
        q = (n_w - s) * (n_w + s)
        rq = np.sqrt(q)
        F = L_w * s / rq
        dF = L_w * (n_w * n_w) / (q * rq)
        for L_k, n_k in zip(fixed_L, fixed_n):
            qk = (n_k - s) * (n_k + s)
            rqk = np.sqrt(qk)
            F += L_k * s / rqk
            dF += L_k * (n_k * n_k) / (qk * rqk)
        return F, dF
