"""First hits and nearest points on a triangle mesh, refined in float64: the one ray caster of ulscal.

Open3D's `RaycastingScene` (Embree, float32) finds the first triangle each ray meets, or the
triangle nearest each query point. `MeshRaycaster.cast` then recomputes the hit in float64
against that triangle's plane, so hit points are exact to rounding; the nearest points of
`MeshRaycaster.closest_points` stay Embree's (float32: ≈ 0.1 µm at 1 m, exact to < 1 µm on a
mesh whose edges are ≤ 50 mm).

Both the simulator (`ulscal.sim.scene.Scene`: the ground truth of the virtual scanner) and the
measurement (`ulscal.metrology.registration` model points, `ulscal.metrology.deviation`
cloud-to-mesh distances) cast against their meshes with this class; neither imports the other
(docs/architecture.md).

The mesh is in one frame (call it ``mesh``); rays, points and results are in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ulscal.geometry._checks import as_vectors
from ulscal.errors import ShapeError

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

__all__ = ["RayHits", "MeshRaycaster"]


@dataclass
class RayHits:
    """First hits of rays.

    Attributes
    ----------
    hit : ndarray of bool, shape (N,)
    t : ndarray, shape (N,)
        Ray parameter of the hit (m for unit directions); +inf where no hit.
    p : ndarray, shape (N, 3)
        Hit points (mesh frame, m); the ray's origin where no hit.
    normal : ndarray, shape (N, 3)
        Unit surface normals facing the incoming ray (zero where no hit).
    triangle : ndarray of int, shape (N,)
        Triangle index (-1 where no hit).
    obj : ndarray of int, shape (N,)
        Object index of the triangle (-1 where no hit).
    """

    hit: np.ndarray
    t: np.ndarray
    p: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    obj: np.ndarray


class MeshRaycaster:
    """Ray casting and nearest points on an indexed triangle mesh.

    Parameters
    ----------
    vertices : array_like, shape (V, 3)
        Vertex positions, mesh frame, m.
    triangles : array_like of int, shape (T, 3)
        Vertex indices per triangle (right-hand rule gives the triangle's normal).
    object_index : array_like of int, shape (T,), optional
        Object of each triangle (default: all 0).

    Attributes
    ----------
    triangle_normal : ndarray, shape (T, 3)
        Unit normals by the right-hand rule (zero for a degenerate triangle, which no ray hits).
    triangle_offset : ndarray, shape (T,)
        Plane offsets: ``n · p = offset`` on triangle k, m.
    """

    def __init__(self, vertices: ArrayLike, triangles: ArrayLike, object_index: ArrayLike | None = None) -> None:
        import open3d as o3d

        V = as_vectors(vertices, 3, "vertices")
        tri = np.asarray(triangles, dtype=np.int64)
        if V.ndim != 2:
            raise ShapeError(f"vertices must have shape (V, 3); got {V.shape}")
        if tri.ndim != 2 or tri.shape[1] != 3:
            raise ShapeError(f"triangles must have shape (T, 3); got {tri.shape}")
        obj = np.zeros(tri.shape[0], np.int64) if object_index is None else np.asarray(object_index, dtype=np.int64)
        if obj.shape != (tri.shape[0],):
            raise ShapeError(f"object_index must have shape ({tri.shape[0]},); got {obj.shape}")
        if tri.size and (tri.min() < 0 or tri.max() >= V.shape[0]):
            raise ValueError(f"triangles index outside the {V.shape[0]} vertices (0..{V.shape[0] - 1})")
        self.vertices = V
        self.triangles = tri
        self.object_index = obj
        a, b, c = (V[tri[:, k]] for k in range(3))
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm, axis=1, keepdims=True)
        self.triangle_normal = np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)
        self.triangle_offset = np.einsum("ij,ij->i", self.triangle_normal, a)
        self._rc = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(V.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(tri.astype(np.int32))
        self._rc.add_triangles(mesh)

    @classmethod
    def from_mesh(cls, mesh) -> "MeshRaycaster":
        """From a mesh object with ``vertices``, ``triangles`` and ``object_index`` (e.g.
        `ulscal.jigs.models.TriMesh`), in its own frame."""
        return cls(mesh.vertices, mesh.triangles, mesh.object_index)

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def cast(self, o, d, *, t_max=np.inf) -> RayHits:
        """First hits of the rays ``o + t d`` with ``0 < t < t_max``.

        Parameters
        ----------
        o, d : array_like, shape (N, 3) (or (3,))
            Ray origins (m) and unit directions, mesh frame.
        t_max : float
            Farthest ray parameter that counts, m.

        Returns
        -------
        RayHits
        """
        import open3d as o3d

        o = as_vectors(o, 3, "o").reshape(-1, 3)
        d = as_vectors(d, 3, "d").reshape(-1, 3)
        if o.shape != d.shape:
            raise ShapeError(f"o and d must have the same shape (N, 3); got {o.shape} and {d.shape}")
        rays = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
        ans = self._rc.cast_rays(rays)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        t32 = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t32) & (tri >= 0) & (tri < self.triangles.shape[0])
        tri = np.where(hit, tri, 0)
        nrm = self.triangle_normal[tri]
        den = np.einsum("ij,ij->i", nrm, d)
        hit &= np.abs(den) > 1e-12
        t = np.where(hit, (self.triangle_offset[tri] - np.einsum("ij,ij->i", nrm, o)) / np.where(hit, den, 1.0), np.inf)
        hit &= (t > 0) & (t < t_max)
        t = np.where(hit, t, np.inf)
        p = np.where(hit[:, None], o + np.where(hit, t, 0.0)[:, None] * d, o)
        facing = np.where((den > 0)[:, None], -nrm, nrm)
        return RayHits(hit, t, p, np.where(hit[:, None], facing, 0.0), np.where(hit, tri, -1),
                       np.where(hit, self.object_index[tri], -1))

    def occluded(self, p_from, p_to, *, eps_m: float = 1e-5) -> np.ndarray:
        """True where the segment from ``p_from`` to ``p_to`` (both (N, 3), m) meets the mesh
        more than ``eps_m`` short of its end."""
        p_from = as_vectors(p_from, 3, "p_from").reshape(-1, 3)
        seg = as_vectors(p_to, 3, "p_to").reshape(-1, 3) - p_from
        L = np.linalg.norm(seg, axis=1)
        d = seg / np.where(L > 0, L, 1.0)[:, None]
        h = self.cast(p_from, d, t_max=np.inf)
        return h.hit & (h.t < L - eps_m)

    def closest_points(self, p) -> tuple[np.ndarray, np.ndarray]:
        """Nearest points of the mesh to query points (Embree's float32 answer).

        Parameters
        ----------
        p : array_like, shape (N, 3)
            Query points, mesh frame, m.

        Returns
        -------
        q : ndarray, shape (N, 3)
            Nearest surface points, m.
        triangle : ndarray of int, shape (N,)
            The triangle each lies on (index into ``triangles``).
        """
        import open3d as o3d

        p = as_vectors(p, 3, "p").reshape(-1, 3)
        ans = self._rc.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
        return ans["points"].numpy().astype(np.float64), ans["primitive_ids"].numpy().astype(np.int64)
