"""Scenes for the virtual scanner: triangle meshes with materials, ray casting in float64.

Open3D's `RaycastingScene` finds the first triangle each ray meets (in float32); the hit is
then recomputed in float64 against that triangle's plane, so hit points are exact to rounding
(the ground truth of the simulator is the mesh itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulscal.geometry.transforms import apply_points, invert

__all__ = ["Material", "Scene", "RayHits"]


@dataclass(frozen=True)
class Material:
    """Surface optics at the laser wavelength: diffuse albedo and Schlick specular reflectance."""

    albedo: float = 0.6
    specular_f0: float = 0.04


@dataclass
class RayHits:
    """First hits of rays.

    Attributes
    ----------
    hit : ndarray of bool, shape (N,)
    t : ndarray, shape (N,)
        Ray parameter of the hit (m for unit directions); +inf where no hit.
    p : ndarray, shape (N, 3)
        Hit points (scene frame, m); the origin where no hit.
    normal : ndarray, shape (N, 3)
        Unit surface normals facing the incoming ray.
    triangle : ndarray of int, shape (N,)
        Triangle index (-1 where no hit).
    obj : ndarray of int, shape (N,)
        Object index (-1 where no hit).
    """

    hit: np.ndarray
    t: np.ndarray
    p: np.ndarray
    normal: np.ndarray
    triangle: np.ndarray
    obj: np.ndarray


class Scene:
    """A triangle mesh in the scanner's body frame, with one material per object.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3)
        Vertex positions in the scene's own frame (m).
    triangles : ndarray of int, shape (T, 3)
    object_index : ndarray of int, shape (T,)
        Object of each triangle.
    materials : sequence of Material
        One per object.
    T_body_scene : ndarray, shape (4, 4), optional
        Pose of the scene frame in the body frame (identity if the mesh is already in body).
    names : sequence of str, optional
        Object names (for ground truth and reports).
    """

    def __init__(self, vertices, triangles, object_index, materials, T_body_scene=None, names=None,
                 textures=None):
        import open3d as o3d

        V = np.asarray(vertices, dtype=np.float64)
        self.T_body_scene = np.eye(4) if T_body_scene is None else np.asarray(T_body_scene, dtype=np.float64)
        self.T_scene_body = invert(self.T_body_scene)
        # textures: object index → callable(points in the scene frame (N, 3)) → albedo (N,)
        self.textures = dict(textures or {})
        if T_body_scene is not None:
            V = apply_points(T_body_scene, V)
        self.vertices = V
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.object_index = np.asarray(object_index, dtype=np.int64)
        self.materials = list(materials)
        self.names = list(names) if names is not None else [f"object{i}" for i in range(len(self.materials))]
        if self.object_index.max(initial=-1) >= len(self.materials):
            raise ValueError("object_index refers to a material that was not given")
        a, b, c = (V[self.triangles[:, k]] for k in range(3))
        nrm = np.cross(b - a, c - a)
        self.tri_normal = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        self.tri_offset = np.einsum("ij,ij->i", self.tri_normal, a)
        self.albedo = np.array([m.albedo for m in self.materials])
        self.specular_f0 = np.array([m.specular_f0 for m in self.materials])
        self._rc = o3d.t.geometry.RaycastingScene()
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(V.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))
        self._rc.add_triangles(mesh)

    @classmethod
    def from_jig(cls, jig, T_body_jig) -> "Scene":
        """Scene of a `ulscal.jigs.models.JigModel` placed at ``T_body_jig``.

        Printed targets (``jig.targets``) become albedo textures of the plates they are
        printed on, so a laser line crossing a chessboard is dark on the black squares."""
        m = jig.mesh()

        def mat(o):
            g = o.material.get if isinstance(o.material, dict) else (lambda k, d: getattr(o.material, k, d))
            return Material(float(g("albedo", 0.6)), float(g("specular_f0", 0.04)))

        names = [o.name for o in jig.objects]
        textures = {}
        for tp in getattr(jig, "targets", ()) or ():
            if tp.plate in names:
                textures.setdefault(names.index(tp.plate), []).append(tp)
        tex = {k: _printed_texture(v, mat(jig.objects[k]).albedo) for k, v in textures.items()}
        return cls(m.vertices, m.triangles, m.object_index, [mat(o) for o in jig.objects], T_body_jig, names, tex)

    def albedo_at(self, obj: np.ndarray, p_body: np.ndarray) -> np.ndarray:
        """Diffuse albedo of hit points (objects ``obj`` (N,), points (N, 3) in the body frame)."""
        obj = np.asarray(obj)
        a = self.albedo[np.maximum(obj, 0)].copy()
        for k, fn in self.textures.items():
            sel = np.flatnonzero(obj == k)
            if sel.size:
                a[sel] = fn(apply_points(self.T_scene_body, p_body[sel]))
        return a

    @classmethod
    def wall(cls, distance_m: float, *, yaw_deg: float = 0.0, size_m: float = 6.0,
             material: Material | None = None) -> "Scene":
        """A flat square wall facing the scanner: the plane ``x = distance_m`` of the body frame
        (in front of the head at angle 0), turned by ``yaw_deg`` about the vertical line through
        ``(distance_m, 0, 0)``."""
        h = size_m / 2.0
        V = np.array([[0.0, -h, -h], [0.0, h, -h], [0.0, h, h], [0.0, -h, h]])
        a = np.radians(yaw_deg)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        V = V @ R.T
        V[:, 0] += distance_m
        return cls(V, [[0, 1, 2], [0, 2, 3]], [0, 0], [material or Material()], names=["wall"])

    def cast(self, o, d, *, t_max=np.inf) -> RayHits:
        """First hits of rays ``o + t d`` (body frame, d unit) with ``0 < t < t_max``."""
        import open3d as o3d

        o = np.asarray(o, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(d, dtype=np.float64).reshape(-1, 3)
        rays = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
        ans = self._rc.cast_rays(rays)
        tri = ans["primitive_ids"].numpy().astype(np.int64)
        t32 = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t32) & (tri >= 0) & (tri < self.triangles.shape[0])
        tri = np.where(hit, tri, 0)
        nrm = self.tri_normal[tri]
        den = np.einsum("ij,ij->i", nrm, d)
        hit &= np.abs(den) > 1e-12
        t = np.where(hit, (self.tri_offset[tri] - np.einsum("ij,ij->i", nrm, o)) / np.where(hit, den, 1.0), np.inf)
        hit &= (t > 0) & (t < t_max)
        t = np.where(hit, t, np.inf)
        p = np.where(hit[:, None], o + np.where(hit, t, 0.0)[:, None] * d, o)
        facing = np.where((den > 0)[:, None], -nrm, nrm)
        return RayHits(hit, t, p, np.where(hit[:, None], facing, 0.0), np.where(hit, tri, -1),
                       np.where(hit, self.object_index[tri], -1))

    def occluded(self, p_from, p_to, *, eps_m: float = 1e-5) -> np.ndarray:
        """True where the segment from ``p_from`` to ``p_to`` (both (N, 3)) meets the scene before
        ``eps_m`` short of its end."""
        p_from = np.asarray(p_from, dtype=np.float64)
        seg = np.asarray(p_to, dtype=np.float64) - p_from
        L = np.linalg.norm(seg, axis=1)
        d = seg / np.where(L > 0, L, 1.0)[:, None]
        h = self.cast(p_from, d, t_max=np.inf)
        return h.hit & (h.t < L - eps_m)


def _printed_texture(placements, plate_albedo: float):
    """Albedo function of a plate carrying printed targets: the print where it is, else the plate."""
    def fn(p_scene):
        a = np.full(p_scene.shape[0], plate_albedo)
        for tp in placements:
            p_board = apply_points(invert(np.asarray(tp.T_rig_board)), p_scene)
            on = np.abs(p_board[:, 2]) < 2e-3
            r = tp.target.reflectance(p_board[:, :2])
            printed = on & (r > 0)
            a = np.where(printed, r, a)
        return a
    return fn
