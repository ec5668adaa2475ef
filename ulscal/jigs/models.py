r"""Jig models: the factory calibration rig, the test jig and application scenes.

A *jig model* is a JSON file in ``jig_models/`` (schema ``"ulscal.jig/1"``) describing rigid
objects (boxes, plates, spheres, cylinders, generated shapes), the printed targets on them (for
the calibration rig), the measurands with their tolerances (for the test jig) and named mounting
poses of the scanner. Load one with `load_jig` (built-in name or path), list the built-ins with
`list_jigs`. Every number in a file is SI unless its key carries a unit suffix
(``_mm``, ``_deg``); comments go in ``"notes"`` / ``"description"`` fields.

Frames (docs/conventions.md): a model lives in its own frame, named by ``JigModel.frame``:
``rig`` for a calibration rig, ``jig`` for the test jig, ``scene`` for a scene. Each object has a
pose ``T_frame_obj`` (object frame → model frame); shape parameters are given in the object frame.

File layout (keys marked * are required)::

    {"schema"*: "ulscal.jig/1", "name"*: str, "kind"*: "calibration_rig"|"test_jig"|"scene",
     "frame"*: "rig"|"jig"|"scene", "description": str, "notes": str | [str],
     "materials": {name: {"albedo"*: 0..1, "specular_f0"*: 0..1, "description": str}},
     "objects"*: [{"name"*, "shape"*, <shape parameters>, "pose": <pose>, "material"*: name | {...},
                   "description"}],
     "targets": [{"name"*, "plate"*: object name, "target"*: {"kind": "chessboard", ...},
                  "T_rig_board"*: <pose>, "description"}],
     "features": [{"name"*, "kind"*, "nominal_<unit>", "tolerance_<unit>", "uncertainty_<unit>",
                   "definition"*: {...}, "range_class": "near"|"far"|null, "description"}],
     "mount"*: {"T_<frame>_<child>": <pose>, ...}}

A ``<pose>`` is ``{"R": 3×3 rows (default identity), "rotvec_deg": [3] (applied on the left:
R = R(rotvec) @ R), "t_m": [3]}`` — the convention of the device profiles — or
``{"matrix": 4×4 rows}``.

Shapes and their parameters (object frame, SI):

=============  ==========================================================================
``box``        ``size_m`` [sx, sy, sz], centred on the origin; closed.
``plate``      a box (``size_m``), by convention thin along z; closed.
``sphere``     ``radius_m``, centred on the origin; closed.
``cylinder``   ``radius_m``, ``length_m`` along z centred on the origin, ``caps`` (bool,
               default true: closed), ``normals`` "outward" (default) | "inward" (an open
               pipe seen from inside).
``pipe``       a generated tube along z: ``radius_m`` (nominal radius of the surface that
               ``surface`` names), ``length_m``, ``ovality`` ((D_max − D_min)/D_nom, as a
               ``cos 2θ`` deformation with its major axis at ``ovality_angle_deg`` from x),
               optional ``dent`` {``depth_m``, ``radius_m`` (footprint radius), ``angle_deg``,
               ``z_m``}: a smooth cosine dimple pushing the wall toward the axis, ``surface``
               "outer" | "inner", optional ``wall_thickness_m`` (then a closed solid wall).
``block_wall`` a generated masonry wall (x along the wall, z up, the face at y = 0, the wall
               body at y > 0): ``block_size_m`` [length, height, depth], ``joint_m``,
               ``courses``, ``blocks_per_course``, ``bond`` "running" | "stack",
               ``mortar_recess_m``, ``missing`` [[course, index], ...],
               ``offset_blocks`` [{"course", "index", "offset_m" (toward the viewer, −y)}].
               Every block and mortar joint is a closed box.
``mesh``       explicit: ``vertices_m`` (V×3) and ``triangles`` (T×3) inline, or ``file``
               (PLY/STL/OBJ, relative to the model file); ``closed`` (bool) says whether it
               must be watertight.
=============  ==========================================================================

Tessellation accuracy. Curved surfaces are tessellated so that every point of the mesh lies
within `SURFACE_TOL_M` = 5 µm of the true surface and every point of the true surface within
5 µm of the mesh (Hausdorff distance ≤ 5 µm), with segment counts chosen from the radius:

- sphere: a latitude–longitude grid whose quads are planar; the worst quad's sagitta ``δ`` is
  computed exactly, the counts are the smallest with ``δ ≤ 2·tol``, and the vertices are placed
  at ``R + δ/2`` so that the mesh straddles the sphere: deviations lie in ``[−δ/2, +δ/2]``
  (no systematic radius bias; R = 25 mm gives 79 rings × 158 sectors, 24 648 triangles);
- cylinder: ``n`` sectors with sagitta ``δ = R(1 − cos(π/n)) ≤ 2·tol``, vertices at ``R + δ/2``
  (flat caps are exact in their plane; R = 25 mm gives 112 sectors);
- pipe: vertices exactly on the surface; the arc and axial steps follow from the largest
  curvature (wall + ovality + dent) via the interpolation bound ``e ≤ M·r_c²/2`` (``M`` the
  Hessian bound, ``r_c`` the triangle's circumradius), with a 0.8 safety factor.

``max_edge_m`` (in `JigObject.mesh`, `JigModel.mesh`) additionally limits every triangle edge,
for renderers that sample triangles; flat faces are gridded, explicit meshes are split 1→4.
Without it, flat faces are two triangles and cylinder sides long thin strips: exact for ray
casting, but Embree's float32 closest-point queries (``compute_distance``) lose accuracy on
such slivers — mesh with ``max_edge_m`` for those.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import EllipsisType
from typing import TYPE_CHECKING, Any, overload

import numpy as np

from ulscal import data_dir
from ulscal.errors import UlscalError, read_json_object
from ulscal.geometry._checks import as_vectors
from ulscal.geometry.transforms import R_from_rotvec, apply_points, invert, make_transform
from ulscal.jigs.targets import target_from_dict

if TYPE_CHECKING:
    from collections.abc import Collection

    import open3d as o3d
    from _typeshed import StrPath
    from numpy.typing import ArrayLike

    from ulscal.jigs.targets import CharucoTarget, ChessboardTarget

__all__ = [
    "JigModelError", "Material", "TriMesh", "JigObject", "TargetPlacement", "Feature", "JigModel",
    "load_jig", "list_jigs", "jig_from_dict", "pose_from_block", "JIG_DIR", "SCHEMA", "SURFACE_TOL_M",
    "KINDS", "SHAPES", "FEATURE_KINDS",
]

JIG_DIR = data_dir("jig_models")
SCHEMA = "ulscal.jig/1"
SURFACE_TOL_M = 5e-6
KINDS = ("calibration_rig", "test_jig", "scene")
SHAPES = ("box", "plate", "sphere", "cylinder", "pipe", "block_wall", "mesh")
FEATURE_KINDS = ("length", "sphere_diameter", "sphere_form", "sphere_spacing", "flatness", "plane", "angle")
_FRAME_OF_KIND = {"calibration_rig": "rig", "test_jig": "jig", "scene": "scene"}
_MOUNT_OF_KIND = {"calibration_rig": "T_rig_head", "test_jig": "T_jig_body", "scene": "T_scene_body"}
_UNITS = ("mm", "um", "deg")


class JigModelError(UlscalError, ValueError):
    """A jig model file is missing, malformed, or inconsistent (the message names the field)."""


# --------------------------------------------------------------------------------------------
# Small value checks
# --------------------------------------------------------------------------------------------

def _where(src: str, path: str) -> str:
    return f"{src}: {path}" if path else src


@overload
def _num(d: dict[str, Any], key: str, where: str, *, lo: float | None = None, hi: float | None = None,
         positive: bool = False, default: float | EllipsisType = ...) -> float: ...
@overload
def _num(d: dict[str, Any], key: str, where: str, *, lo: float | None = None, hi: float | None = None,
         positive: bool = False, default: None) -> float | None: ...


def _num(d: dict[str, Any], key: str, where: str, *, lo: float | None = None, hi: float | None = None,
         positive: bool = False, default: float | None | EllipsisType = ...) -> float | None:
    if key not in d:
        if default is ...:
            raise JigModelError(f"{where}: missing {key!r}")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise JigModelError(f"{where}.{key} must be a finite number; got {v!r}")
    v = float(v)
    if positive and not v > 0:
        raise JigModelError(f"{where}.{key} must be > 0; got {v!r}")
    if lo is not None and v < lo or hi is not None and v > hi:
        raise JigModelError(f"{where}.{key} must lie in [{lo}, {hi}]; got {v!r}")
    return v


def _vec(d: dict[str, Any], key: str, n: int, where: str, *, positive: bool = False,
         default: ArrayLike | EllipsisType = ...) -> np.ndarray:
    if key not in d:
        if default is ...:
            raise JigModelError(f"{where}: missing {key!r}")
        return np.asarray(default, dtype=float)
    v = d[key]
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        raise JigModelError(f"{where}.{key} must be a list of {n} numbers; got {v!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise JigModelError(f"{where}.{key} must be a list of {n} finite numbers; got {v!r}")
    if positive and not np.all(a > 0):
        raise JigModelError(f"{where}.{key} must be all > 0; got {v!r}")
    return a


def _str(d: dict[str, Any], key: str, where: str, *, choices: Collection[str] | None = None,
         default: str | EllipsisType = ...) -> str:
    if key not in d:
        if default is ...:
            raise JigModelError(f"{where}: missing {key!r}")
        return default
    v = d[key]
    if not isinstance(v, str) or not v:
        raise JigModelError(f"{where}.{key} must be a non-empty string; got {v!r}")
    if choices is not None and v not in choices:
        raise JigModelError(f"{where}.{key} is {v!r}; expected one of {', '.join(map(repr, choices))}")
    return v


def _text(d: dict[str, Any], key: str, where: str) -> str:
    v = d.get(key, "")
    if isinstance(v, list) and all(isinstance(x, str) for x in v):
        return "\n".join(v)
    if not isinstance(v, str):
        raise JigModelError(f"{where}.{key} must be a string or a list of strings; got {type(v).__name__}")
    return v


def _check_keys(d: Any, allowed: set[str], where: str) -> None:
    if not isinstance(d, dict):
        raise JigModelError(f"{where} must be a JSON object; got {type(d).__name__}")
    extra = sorted(set(d) - allowed - {"notes", "description"})
    if extra:
        raise JigModelError(f"{where}: unknown key(s) {', '.join(map(repr, extra))} "
                            f"(allowed: {', '.join(sorted(allowed))}, notes, description)")


def pose_from_block(d: Any, where: str) -> np.ndarray:
    """4×4 transform from a pose block (module docstring); raises `JigModelError` if bad."""
    if not isinstance(d, dict):
        raise JigModelError(f"{where} must be a pose object; got {d!r}")
    _check_keys(d, {"R", "rotvec_deg", "t_m", "matrix"}, where)
    if "matrix" in d:
        if set(d) - {"matrix", "notes", "description"}:
            raise JigModelError(f"{where}: 'matrix' excludes 'R', 'rotvec_deg' and 't_m'")
        try:
            M = np.asarray(d["matrix"], dtype=float)
        except (TypeError, ValueError):
            raise JigModelError(f"{where}.matrix must be 4×4 numbers") from None
        if M.shape != (4, 4) or not np.all(np.isfinite(M)) or not np.allclose(M[3], [0, 0, 0, 1]):
            raise JigModelError(f"{where}.matrix must be a 4×4 homogeneous matrix (last row 0 0 0 1)")
        R, t = M[:3, :3], M[:3, 3]
    else:
        try:
            R = np.asarray(d.get("R", np.eye(3)), dtype=float)
        except (TypeError, ValueError):
            raise JigModelError(f"{where}.R must be 3×3 numbers") from None
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise JigModelError(f"{where}.R must be 3×3 finite numbers; got shape {R.shape}")
        if "rotvec_deg" in d:
            R = R_from_rotvec(np.radians(_vec(d, "rotvec_deg", 3, where))) @ R
        t = _vec(d, "t_m", 3, where, default=[0.0, 0.0, 0.0])
    if not np.allclose(R.T @ R, np.eye(3), atol=2e-6) or np.linalg.det(R) < 0:
        raise JigModelError(f"{where}: rotation is not a proper rotation matrix (to 2e-6): {R.tolist()}")
    U, _, Vt = np.linalg.svd(R)     # re-orthonormalise values typed with 6 decimals
    return make_transform(U @ Vt, t)


# --------------------------------------------------------------------------------------------
# Triangle meshes
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class TriMesh:
    """An indexed triangle mesh in one frame (the model frame unless stated).

    Attributes
    ----------
    vertices : ndarray, shape (V, 3), float64
        Vertex positions, m.
    triangles : ndarray, shape (T, 3), int32
        Vertex indices, counter-clockwise seen from the side the normal points to (outward for
        closed solids).
    object_index : ndarray, shape (T,), int32
        Index of the object (in ``JigModel.objects``) each triangle belongs to.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    object_index: np.ndarray

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        t = np.ascontiguousarray(self.triangles, dtype=np.int32)
        o = np.ascontiguousarray(self.object_index, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise JigModelError(f"TriMesh.vertices must have shape (V, 3); got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3:
            raise JigModelError(f"TriMesh.triangles must have shape (T, 3); got {t.shape}")
        if o.shape != (t.shape[0],):
            raise JigModelError(f"TriMesh.object_index must have shape ({t.shape[0]},); got {o.shape}")
        if t.size and (t.min() < 0 or t.max() >= v.shape[0]):
            raise JigModelError(f"TriMesh.triangles index outside 0..{v.shape[0] - 1}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        object.__setattr__(self, "object_index", o)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @classmethod
    def concatenate(cls, meshes: list["TriMesh"]) -> "TriMesh":
        """One mesh from several (vertex indices offset; object indices kept)."""
        if not meshes:
            return cls(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32))
        offs = np.cumsum([0] + [m.n_vertices for m in meshes[:-1]])
        return cls(np.vstack([m.vertices for m in meshes]),
                   np.vstack([m.triangles + o for m, o in zip(meshes, offs)]),
                   np.concatenate([m.object_index for m in meshes]))

    def transformed(self, T_dst_src: np.ndarray) -> "TriMesh":
        """The mesh with its vertices mapped by ``T_dst_src`` (4×4)."""
        return TriMesh(apply_points(T_dst_src, self.vertices), self.triangles, self.object_index)

    def select(self, object_index: int) -> "TriMesh":
        """The triangles of one object (vertices compacted)."""
        tri = self.triangles[self.object_index == object_index]
        used, inv = np.unique(tri, return_inverse=True)
        return TriMesh(self.vertices[used], inv.reshape(-1, 3), np.full(len(tri), object_index, np.int32))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds ``(min (3,), max (3,))``, m."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def triangle_normals(self) -> np.ndarray:
        """Unit normals (T, 3) by the right-hand rule (zero for degenerate triangles)."""
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        unit: np.ndarray = np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)
        return unit

    def triangle_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        area: np.ndarray = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        return area

    def max_edge_length(self) -> float:
        v = self.vertices[self.triangles]
        return float(np.max(np.linalg.norm(v - np.roll(v, 1, axis=1), axis=2))) if self.n_triangles else 0.0

    def is_watertight(self) -> bool:
        """True if every edge is shared by exactly two triangles with opposite orientation.

        (Closed, edge-manifold and consistently oriented; a union of disjoint closed parts
        counts as watertight.)
        """
        if self.n_triangles == 0:
            return False
        t = self.triangles.astype(np.int64)
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        n = np.int64(self.n_vertices)
        directed = e[:, 0] * n + e[:, 1]
        if np.unique(directed).size != directed.size:
            return False                       # an oriented edge used twice: inconsistent or non-manifold
        reverse = e[:, 1] * n + e[:, 0]
        return bool(np.all(np.isin(reverse, directed, assume_unique=True)))

    def sample_points(self, n: int, rng: int | np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Area-uniform random points on the surface.

        Returns
        -------
        p : ndarray, shape (n, 3), m
        tri : ndarray, shape (n,), int — the triangle each point lies on.
        """
        rng = np.random.default_rng(rng)
        area = self.triangle_areas()
        tri = rng.choice(self.n_triangles, size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        w = np.column_stack([1 - s, s * (1 - r2), s * r2])
        p = np.einsum("nk,nkj->nj", w, self.vertices[self.triangles[tri]])
        return p, tri

    def to_open3d(self) -> o3d.geometry.TriangleMesh:
        """Legacy ``open3d.geometry.TriangleMesh`` (float64) with vertex and triangle normals."""
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.triangles))
        m.compute_triangle_normals()
        m.compute_vertex_normals()
        return m

    def to_open3d_tensor(self) -> o3d.t.geometry.TriangleMesh:
        """``open3d.t.geometry.TriangleMesh`` for ``o3d.t.geometry.RaycastingScene``.

        Positions float32 (what Embree uses: ~0.1 µm resolution at 1 m), indices int32, and a
        triangle attribute ``object_index`` (int32) so that a ray's ``primitive_ids`` map back
        to objects: ``object_index[primitive_ids]``.
        """
        import open3d as o3d

        m = o3d.t.geometry.TriangleMesh()
        # open3d's stubs give Tensor's dtype and device no defaults (the binding has them)
        m.vertex.positions = o3d.core.Tensor(self.vertices.astype(np.float32))  # type: ignore[call-overload]
        m.triangle.indices = o3d.core.Tensor(self.triangles.astype(np.int32))  # type: ignore[call-overload]
        m.triangle.object_index = o3d.core.Tensor(self.object_index.astype(np.int32))  # type: ignore[call-overload]
        return m


def _weld(vertices: np.ndarray, triangles: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (on a grid) and drop degenerate triangles."""
    key = np.round(vertices / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    v = vertices[first]
    t = inv[triangles]
    ok = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
    return v, t[ok]


def _grid_quads(nu: int, nv: int, *, wrap_u: bool = False) -> np.ndarray:
    """Triangles (2·nu·nv, 3) of a (nu+1 or nu) × (nv+1) vertex grid indexed i·(nv+1) + j."""
    cols = nv + 1
    nu_v = nu if wrap_u else nu + 1
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    i, j = i.ravel(), j.ravel()
    i1 = (i + 1) % nu_v
    a, b, c, d = i * cols + j, i1 * cols + j, i1 * cols + j + 1, i * cols + j + 1
    return np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])


def _box_mesh(size: ArrayLike, max_edge: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Closed box centred on the origin, outward normals; faces gridded so edges ≤ max_edge."""
    h = np.asarray(size, float) / 2.0
    verts, tris, off = [], [], 0
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            u_ax, v_ax = (ax + 1) % 3, (ax + 2) % 3      # (u, v, n) right-handed for sgn = +1
            if sgn < 0:
                u_ax, v_ax = v_ax, u_ax
            nu = 1 if max_edge is None else max(1, math.ceil(2 * h[u_ax] * math.sqrt(2) / max_edge))
            nv = 1 if max_edge is None else max(1, math.ceil(2 * h[v_ax] * math.sqrt(2) / max_edge))
            uu, vv = np.meshgrid(np.linspace(-h[u_ax], h[u_ax], nu + 1), np.linspace(-h[v_ax], h[v_ax], nv + 1),
                                 indexing="ij")
            p = np.zeros((uu.size, 3))
            p[:, u_ax], p[:, v_ax], p[:, ax] = uu.ravel(), vv.ravel(), sgn * h[ax]
            verts.append(p)
            tris.append(_grid_quads(nu, nv) + off)
            off += p.shape[0]
    return _weld(np.vstack(verts), np.vstack(tris), tol=1e-12 + 1e-9 * float(h.max()))


def _sphere_band_sagitta(R: float, n_lat: int, n_lon: int) -> float:
    """Largest distance (inward) between a lat–long quad (planar) and the sphere, m."""
    phi = np.linspace(0.0, math.pi, n_lat + 1)
    c = math.cos(math.pi / n_lon)
    s1, s2, c1, c2 = np.sin(phi[:-1]), np.sin(phi[1:]), np.cos(phi[:-1]), np.cos(phi[1:])
    # The quad's plane contains the chord between (s1·c, c1) and (s2·c, c2) (x–z half plane, ·R).
    dist = R * c * np.sin(phi[1] - phi[0]) / np.sqrt((c * (s1 - s2)) ** 2 + (c1 - c2) ** 2)
    return float(np.max(R - dist))


def sphere_segments(radius_m: float, tol_m: float = SURFACE_TOL_M, max_edge_m: float | None = None) -> tuple[int, int, float]:
    """Rings, sectors and the inscribed sagitta δ of the sphere tessellation (see the module doc).

    The smallest ``n_lat`` (with ``n_lon = 2·n_lat``) whose worst quad is within ``2·tol`` of the
    inscribed sphere; the vertices are then placed at ``R + δ/2``, so the deviation is ≤ δ/2 ≤ tol.
    """
    R = float(radius_m)
    n_lat = max(4, math.ceil(math.pi / math.sqrt(16.0 * tol_m / R)) - 2)
    if max_edge_m is not None:
        n_lat = max(n_lat, math.ceil(math.pi * R * math.sqrt(2) * 2 / max_edge_m / 2))
    while _sphere_band_sagitta(R, n_lat, 2 * n_lat) > 2.0 * tol_m:
        n_lat += 1
    return n_lat, 2 * n_lat, _sphere_band_sagitta(R, n_lat, 2 * n_lat)


def _sphere_mesh(R: float, max_edge: float | None) -> tuple[np.ndarray, np.ndarray]:
    n_lat, n_lon, delta = sphere_segments(R, SURFACE_TOL_M, max_edge)
    Rv = R + delta / 2.0
    phi = np.linspace(0, math.pi, n_lat + 1)[1:-1]
    th = np.arange(n_lon) * (2 * math.pi / n_lon)
    P, TH = np.meshgrid(phi, th, indexing="ij")                       # (n_lat-1, n_lon)
    ring = Rv * np.stack([np.sin(P) * np.cos(TH), np.sin(P) * np.sin(TH), np.cos(P)], -1).reshape(-1, 3)
    v = np.vstack([ring, [[0, 0, Rv]], [[0, 0, -Rv]]])
    north, south = ring.shape[0], ring.shape[0] + 1
    tris = []
    j = np.arange(n_lon)
    j1 = (j + 1) % n_lon
    tris.append(np.column_stack([np.full(n_lon, north), j, j1]))
    for i in range(n_lat - 2):
        a, b = i * n_lon + j, i * n_lon + j1
        c, d = (i + 1) * n_lon + j1, (i + 1) * n_lon + j
        tris += [np.column_stack([a, d, c]), np.column_stack([a, c, b])]
    last = (n_lat - 2) * n_lon
    tris.append(np.column_stack([np.full(n_lon, south), last + j1, last + j]))
    return v, np.vstack(tris)


def cylinder_segments(radius_m: float, tol_m: float = SURFACE_TOL_M, max_edge_m: float | None = None) -> tuple[int, float]:
    """Sectors ``n`` and inscribed sagitta ``δ = R(1 − cos(π/n)) ≤ 2·tol`` of a cylinder."""
    R = float(radius_m)
    n = max(8, math.ceil(math.pi / math.acos(1.0 - 2.0 * tol_m / R)))
    if max_edge_m is not None:
        n = max(n, math.ceil(2 * math.pi * R * math.sqrt(2) / max_edge_m))
    return n, R * (1.0 - math.cos(math.pi / n))


def _cylinder_mesh(R: float, L: float, caps: bool, inward: bool, max_edge: float | None) -> tuple[np.ndarray, np.ndarray]:
    n, delta = cylinder_segments(R, SURFACE_TOL_M, max_edge)
    Rv = R + delta / 2.0
    nz = 1 if max_edge is None else max(1, math.ceil(L * math.sqrt(2) / max_edge))
    th = np.arange(n) * (2 * math.pi / n)
    z = np.linspace(-L / 2, L / 2, nz + 1)
    TH, Z = np.meshgrid(th, z, indexing="ij")
    side = np.column_stack([Rv * np.cos(TH).ravel(), Rv * np.sin(TH).ravel(), Z.ravel()])
    tri = _grid_quads(n, nz, wrap_u=True)        # (θ, z) with θ×z = outward
    verts, tris = [side], [tri]
    if caps:
        nr = 1 if max_edge is None else max(1, math.ceil(R * math.sqrt(2) / max_edge))
        for zc, sgn in ((L / 2, 1.0), (-L / 2, -1.0)):
            off = sum(v.shape[0] for v in verts)
            r = Rv * np.arange(nr, 0, -1) / nr                          # outer → inner rings
            RR, TT = np.meshgrid(r, th, indexing="ij")
            ringv = np.column_stack([(RR * np.cos(TT)).ravel(), (RR * np.sin(TT)).ravel(), np.full(RR.size, zc)])
            verts.append(np.vstack([ringv, [[0.0, 0.0, zc]]]))
            centre = off + ringv.shape[0]
            j = np.arange(n)
            j1 = (j + 1) % n
            t = []
            for k in range(nr - 1):
                a, b = off + k * n + j, off + k * n + j1
                c, d = off + (k + 1) * n + j1, off + (k + 1) * n + j
                t += [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
            inner = off + (nr - 1) * n
            t.append(np.column_stack([inner + j, inner + j1, np.full(n, centre)]))
            t = np.vstack(t)
            tris.append(t if sgn > 0 else t[:, ::-1])
    v, t = _weld(np.vstack(verts), np.vstack(tris), tol=1e-12 + 1e-9 * max(R, L))
    return v, (t[:, ::-1] if inward else t)


def _subdivide(vertices: np.ndarray, triangles: np.ndarray, max_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle 1→4 (shared edge midpoints: stays conforming) until edges ≤ max_edge."""
    v, t = vertices, triangles
    for _ in range(12):
        e = v[t] - v[np.roll(t, -1, axis=1)]
        if not t.size or np.max(np.linalg.norm(e, axis=2)) <= max_edge:
            break
        edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])
        nt = t.shape[0]
        m01, m12, m20 = (v.shape[0] + inv[k * nt:(k + 1) * nt] for k in range(3))
        a, b, c = t[:, 0], t[:, 1], t[:, 2]
        t = np.vstack([np.column_stack([a, m01, m20]), np.column_stack([m01, b, m12]),
                       np.column_stack([m20, m12, c]), np.column_stack([m01, m12, m20])])
        v = np.vstack([v, mid])
    return v, t


# --------------------------------------------------------------------------------------------
# Generated shapes
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PipeSurface:
    """The analytic surface of a ``pipe`` object, object frame (axis z).

    ``r(θ, z) = R·(1 + (ovality/2)·cos 2(θ − θ_o)) − dent(θ, z)`` for |z| ≤ L/2, with the dent
    a cosine dimple ``depth·½(1 + cos(π ρ / w))`` for ``ρ < w``, where ``ρ`` is the distance on
    the unrolled nominal cylinder (arc ``R·Δθ``, axial ``z − z_d``) from the dent centre.
    """

    radius_m: float
    length_m: float
    ovality: float = 0.0
    ovality_angle_rad: float = 0.0
    dent_depth_m: float = 0.0
    dent_radius_m: float = 0.0
    dent_angle_rad: float = 0.0
    dent_z_m: float = 0.0

    def radius(self, theta: ArrayLike, z: ArrayLike) -> np.ndarray:
        """Surface radius (m) at angles ``theta`` (rad) and axial positions ``z`` (m)."""
        theta, z = np.asarray(theta, float), np.asarray(z, float)
        r: np.ndarray = self.radius_m * (1.0 + 0.5 * self.ovality * np.cos(2.0 * (theta - self.ovality_angle_rad)))
        if self.dent_depth_m > 0:
            dth = np.angle(np.exp(1j * (theta - self.dent_angle_rad)))
            rho = np.hypot(self.radius_m * dth, z - self.dent_z_m)
            w = self.dent_radius_m
            r = r - np.where(rho < w, self.dent_depth_m * 0.5 * (1.0 + np.cos(np.pi * np.minimum(rho, w) / w)), 0.0)
        return r

    def hessian_bound(self) -> float:
        """Upper bound M of the surface's second derivatives on the unrolled (arc, z) plane, 1/m.

        Wall curvature (1/R, raised for the ovality) + the dent's Hessian ``depth·π²/(2w²)``.
        """
        M = (1.0 + 3.0 * abs(self.ovality)) / (self.radius_m * (1.0 - abs(self.ovality)))
        if self.dent_depth_m > 0:
            M += self.dent_depth_m * math.pi ** 2 / (2.0 * self.dent_radius_m ** 2)
        return M

    def grid(self, tol_m: float = SURFACE_TOL_M, max_edge_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Angles (periodic, without 2π) and axial positions of the tessellation grid.

        Outside the dent the surface is straight along z and only the arc step matters
        (``e ≤ M h²/8``); inside the dent band both steps do (``e ≤ M (h_s² + h_z²)/8``).
        """
        R, L = self.radius_m, self.length_m
        M_wall = (1.0 + 3.0 * abs(self.ovality)) / (R * (1.0 - abs(self.ovality)))
        h_wall = 0.8 * math.sqrt(8.0 * tol_m / M_wall)
        M = self.hessian_bound()
        h_dent = 0.8 * math.sqrt(4.0 * tol_m / M)
        if max_edge_m is not None:
            h_wall = min(h_wall, max_edge_m / math.sqrt(2))
            h_dent = min(h_dent, max_edge_m / math.sqrt(2))

        def samples(lo: float, hi: float, h: float) -> np.ndarray:
            n = max(1, math.ceil((hi - lo) / h))
            return np.linspace(lo, hi, n + 1)

        if self.dent_depth_m > 0:
            half = (self.dent_radius_m / R) * 1.02
            a0 = self.dent_angle_rad - half
            a1 = self.dent_angle_rad + half
            th = np.concatenate([samples(a0, a1, h_dent / R)[:-1],
                                 samples(a1, a0 + 2 * math.pi, h_wall / R)[:-1]])
            z0 = max(-L / 2, self.dent_z_m - 1.02 * self.dent_radius_m)
            z1 = min(L / 2, self.dent_z_m + 1.02 * self.dent_radius_m)
            hz = math.inf if max_edge_m is None else max_edge_m / math.sqrt(2)
            parts = []
            if z0 > -L / 2:
                parts.append(samples(-L / 2, z0, hz)[:-1])
            parts.append(samples(z0, z1, h_dent))
            if z1 < L / 2:
                parts.append(samples(z1, L / 2, hz)[1:])
            z = np.concatenate(parts)
        else:
            th = samples(0.0, 2 * math.pi, h_wall / R)[:-1]
            hz = L if max_edge_m is None else max_edge_m / math.sqrt(2)
            z = samples(-L / 2, L / 2, hz)
        return np.mod(th, 2 * math.pi), z


def _pipe_params(p: dict[str, Any]) -> PipeSurface:
    d = p.get("dent") or {}
    return PipeSurface(p["radius_m"], p["length_m"], p.get("ovality", 0.0),
                       math.radians(p.get("ovality_angle_deg", 0.0)), d.get("depth_m", 0.0),
                       d.get("radius_m", 0.0), math.radians(d.get("angle_deg", 0.0)), d.get("z_m", 0.0))


def _pipe_mesh(p: dict[str, Any], max_edge: float | None) -> tuple[np.ndarray, np.ndarray]:
    surf = _pipe_params(p)
    th, z = surf.grid(SURFACE_TOL_M, max_edge)
    order = np.argsort(th)
    th = th[order]
    TH, Z = np.meshgrid(th, z, indexing="ij")
    r = surf.radius(TH, Z)
    nth, nz = len(th), len(z) - 1

    def layer(rr: np.ndarray) -> np.ndarray:
        return np.column_stack([(rr * np.cos(TH)).ravel(), (rr * np.sin(TH)).ravel(), Z.ravel()])

    tri = _grid_quads(nth, nz, wrap_u=True)              # normals outward (away from the axis)
    t_wall = p.get("wall_thickness_m")
    if t_wall is None:
        v = layer(r)
        inward = p.get("surface", "outer") == "inner"
        return v, (tri[:, ::-1] if inward else tri)
    # Solid wall: the named surface plus the other one offset by the thickness, and end rings.
    outer = p.get("surface", "outer") == "outer"
    r_out, r_in = (r, r - t_wall) if outer else (r + t_wall, r)
    vo, vi = layer(r_out), layer(r_in)
    n = vo.shape[0]
    cols = nz + 1
    j = np.arange(nth)
    j1 = (j + 1) % nth
    tris = [tri, tri[:, ::-1] + n]
    for k, sgn in ((nz, 1), (0, -1)):                     # end rings at z_max (k = nz) and z_min (k = 0)
        a, b = j * cols + k, j1 * cols + k
        ring = np.concatenate([np.column_stack([a, b + n, b]), np.column_stack([a, a + n, b + n])])
        tris.append(ring[:, ::-1] if sgn > 0 else ring)
    return np.vstack([vo, vi]), np.vstack(tris)


def _block_wall_boxes(p: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre (3,), size (3,)) of every block and mortar joint of a ``block_wall`` (object frame)."""
    Lb, Hb, Db = p["block_size_m"]
    j = p["joint_m"]
    nc, nb = int(p["courses"]), int(p["blocks_per_course"])
    recess = p.get("mortar_recess_m", 0.0)
    running = p.get("bond", "running") == "running"
    missing = {(int(c), int(i)) for c, i in p.get("missing", [])}
    offsets = {(int(o["course"]), int(o["index"])): float(o["offset_m"]) for o in p.get("offset_blocks", [])}
    W = nb * Lb + (nb - 1) * j
    pitch = Lb + j
    boxes = []
    for c in range(nc):
        z0 = c * (Hb + j)
        shift = 0.5 * pitch if (running and c % 2 == 1) else 0.0
        # block spans [x0, x0 + Lb] clipped to [0, W]
        starts = np.arange(-1, nb + 1) * pitch + shift
        idx = 0
        spans = []
        for x0 in starts:
            a, b = max(x0, 0.0), min(x0 + Lb, W)
            if b - a > 1e-9:
                spans.append((a, b))
        for idx, (a, b) in enumerate(spans):
            if (c, idx) in missing:
                continue
            dy = -offsets.get((c, idx), 0.0)
            boxes.append((np.array([(a + b) / 2, Db / 2 + dy, z0 + Hb / 2]), np.array([b - a, Db, Hb])))
        for (a0, b0), (a1, b1) in zip(spans[:-1], spans[1:]):     # head joints
            boxes.append((np.array([(b0 + a1) / 2, (Db + recess) / 2, z0 + Hb / 2]),
                          np.array([a1 - b0, Db - recess, Hb])))
        if c < nc - 1:                                               # bed joint above this course
            boxes.append((np.array([W / 2, (Db + recess) / 2, z0 + Hb + j / 2]), np.array([W, Db - recess, j])))
    return boxes


# --------------------------------------------------------------------------------------------
# Model classes
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Material:
    """Surface reflectance at 532 nm.

    Attributes
    ----------
    albedo : float
        Diffuse (Lambertian) reflectance, 0..1 (painted aluminium ≈ 0.6).
    specular_f0 : float
        Schlick reflectance at normal incidence, 0..1 (dielectric paint ≈ 0.04).
    name : str
    """

    albedo: float
    specular_f0: float
    name: str = ""
    description: str = ""


@dataclass(frozen=True, eq=False)
class JigObject:
    """One rigid object of a model.

    Attributes
    ----------
    name : str
    shape : str
        One of `SHAPES`.
    params : dict
        Shape parameters, object frame, SI (module docstring).
    T_frame_obj : ndarray, shape (4, 4)
        Object frame → model frame.
    material : Material
    description : str
    source_dir : Path or None
        Folder that a ``mesh`` object's ``file`` is relative to.
    """

    name: str
    shape: str
    params: dict[str, Any]
    T_frame_obj: np.ndarray
    material: Material
    description: str = ""
    source_dir: Path | None = None

    @property
    def closed(self) -> bool:
        """Whether the tessellated surface is closed (watertight)."""
        if self.shape in ("box", "plate", "sphere", "block_wall"):
            return True
        if self.shape == "cylinder":
            return bool(self.params.get("caps", True))
        if self.shape == "pipe":
            return self.params.get("wall_thickness_m") is not None
        return bool(self.params.get("closed", False))

    def mesh_local(self, max_edge_m: float | None = None) -> TriMesh:
        """The tessellated surface in the object frame (object_index 0)."""
        p = self.params
        if max_edge_m is not None and not max_edge_m > 0:
            raise JigModelError(f"max_edge_m must be > 0; got {max_edge_m!r}")
        if self.shape in ("box", "plate"):
            v, t = _box_mesh(p["size_m"], max_edge_m)
        elif self.shape == "sphere":
            v, t = _sphere_mesh(p["radius_m"], max_edge_m)
        elif self.shape == "cylinder":
            v, t = _cylinder_mesh(p["radius_m"], p["length_m"], p.get("caps", True),
                                  p.get("normals", "outward") == "inward", max_edge_m)
        elif self.shape == "pipe":
            v, t = _pipe_mesh(p, max_edge_m)
        elif self.shape == "block_wall":
            parts = []
            for c, s in _block_wall_boxes(p):
                bv, bt = _box_mesh(s, max_edge_m)
                parts.append(TriMesh(bv + c, bt, np.zeros(len(bt), np.int32)))
            m = TriMesh.concatenate(parts)
            v, t = m.vertices, m.triangles
        elif self.shape == "mesh":
            v, t = _explicit_mesh(self)
            if max_edge_m is not None:
                v, t = _subdivide(v, t, max_edge_m)
        else:  # pragma: no cover - excluded at load
            raise JigModelError(f"object {self.name!r}: unknown shape {self.shape!r}")
        return TriMesh(v, t, np.zeros(len(t), np.int32))

    def mesh(self, max_edge_m: float | None = None) -> TriMesh:
        """The tessellated surface in the model frame (object_index 0).

        Curved surfaces are within `SURFACE_TOL_M` of the true surface (module docstring);
        ``max_edge_m`` limits every triangle edge (m).
        """
        return self.mesh_local(max_edge_m).transformed(self.T_frame_obj)

    def surface_deviation(self, p_frame: ArrayLike) -> np.ndarray:
        """Distance (m) of model-frame points (..., 3) from the object's analytic surface.

        Exact for spheres, cylinders and boxes; for a pipe the radial difference to its named
        surface (an upper bound of the normal distance; points on end rings or on the offset
        wall are measured to that surface instead). Not defined for explicit meshes.
        """
        p = apply_points(invert(self.T_frame_obj), as_vectors(p_frame, 3, "p_frame"))
        q = self.params
        if self.shape == "sphere":
            d_sphere: np.ndarray = np.abs(np.linalg.norm(p, axis=-1) - q["radius_m"])
            return d_sphere
        if self.shape == "cylinder":
            R, h = q["radius_m"], q["length_m"] / 2
            r, az = np.hypot(p[..., 0], p[..., 1]), np.abs(p[..., 2])
            d_side: np.ndarray = np.where(az <= h, np.abs(r - R), np.hypot(r - R, az - h))
            if not q.get("caps", True):
                return d_side
            d_cap = np.where(r <= R, np.abs(az - h), np.hypot(r - R, az - h))
            d_both: np.ndarray = np.minimum(d_side, d_cap)
            return d_both
        if self.shape in ("box", "plate"):
            hs = np.asarray(q["size_m"]) / 2
            d = np.abs(p) - hs
            outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)
            inside = np.minimum(np.max(d, axis=-1), 0.0)
            d_box: np.ndarray = np.abs(outside + inside)
            return d_box
        if self.shape == "pipe":
            surf = _pipe_params(q)
            th = np.arctan2(p[..., 1], p[..., 0])
            r = np.hypot(p[..., 0], p[..., 1])
            z = np.clip(p[..., 2], -surf.length_m / 2, surf.length_m / 2)
            d_pipe: np.ndarray = np.abs(r - surf.radius(th, z))
            return d_pipe
        raise JigModelError(f"object {self.name!r}: no analytic surface for shape {self.shape!r}")


def _explicit_mesh(obj: JigObject) -> tuple[np.ndarray, np.ndarray]:
    p = obj.params
    if "file" in p:
        import open3d as o3d

        path = Path(p["file"])
        if not path.is_absolute() and obj.source_dir is not None:
            path = obj.source_dir / path
        if not path.exists():
            raise JigModelError(f"object {obj.name!r}: mesh file {str(path)!r} not found")
        m = o3d.io.read_triangle_mesh(str(path))  # type: ignore[arg-type]  # stubs: PathLike only; str is taken
        v, t = np.asarray(m.vertices, float), np.asarray(m.triangles, np.int64)
        if len(t) == 0:
            raise JigModelError(f"object {obj.name!r}: mesh file {str(path)!r} holds no triangles")
        return _weld(v, t, 1e-9)
    return np.asarray(p["vertices_m"], float), np.asarray(p["triangles"], np.int64)


@dataclass(frozen=True, eq=False)
class TargetPlacement:
    """A printed target on a plate of the calibration rig.

    Attributes
    ----------
    name : str
    target : ChessboardTarget
        From `ulscal.jigs.targets.target_from_dict`.
    T_rig_board : ndarray, shape (4, 4)
        Board frame → rig frame (board frame: origin at the first inner corner, z into the plate).
    plate : str
        Name of the `JigObject` it is printed on.
    """

    name: str
    target: ChessboardTarget | CharucoTarget
    T_rig_board: np.ndarray
    plate: str
    description: str = ""

    def corners_rig(self) -> np.ndarray:
        """Inner corners (N, 3) in the rig frame, m, in OpenCV order (as ``corners_board``)."""
        return apply_points(self.T_rig_board, self.target.corners_board())

    def extent_rig(self) -> np.ndarray:
        """The four corners (4, 3) of the printed area in the rig frame, m."""
        x0, y0, x1, y1 = self.target.extent_m()
        return apply_points(self.T_rig_board, np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float))

    def normal_rig(self) -> np.ndarray:
        """Unit normal of the printed face pointing out of the plate (−z of the board), rig frame."""
        return -self.T_rig_board[:3, 2].copy()


@dataclass(frozen=True, eq=False)
class Feature:
    """A measurand of the test jig with its nominal value and tolerance.

    Attributes
    ----------
    name : str
    kind : str
        One of `FEATURE_KINDS`: ``length`` (distance between two defined points),
        ``sphere_diameter`` (PS), ``sphere_form`` (PF), ``sphere_spacing`` (SD),
        ``flatness`` (F), ``plane`` (a nominal plane, no value), ``angle``.
    unit : str or None
        Unit of ``nominal``/``tolerance``/``uncertainty``: "mm", "um" or "deg" (None for ``plane``).
    nominal : float or None
        The reference value (calibrated where the file says so), in ``unit``.
    tolerance : float or None
        Acceptance tolerance: a measurement passes if ``|measured − nominal| ≤ tolerance``
        (for form and flatness, whose nominal is the artefact's certified form error,
        ``measured ≤ nominal + tolerance``).
    uncertainty : float or None
        Expanded uncertainty (k = 2) of the nominal value itself (certificate, CMM).
    definition : dict
        Exactly how it is measured: which objects, which points, which fit, direction.
    range_class : "near", "far" or None
    """

    name: str
    kind: str
    unit: str | None
    nominal: float | None
    tolerance: float | None
    uncertainty: float | None
    definition: dict[str, Any]
    range_class: str | None = None
    description: str = ""

    def _in_mm(self, x: float | None) -> float | None:
        if x is None or self.unit not in ("mm", "um"):
            return None
        return x if self.unit == "mm" else x * 1e-3

    @property
    def nominal_mm(self) -> float | None:
        """Nominal in mm (None if the feature is not a length-type quantity)."""
        return self._in_mm(self.nominal)

    @property
    def tolerance_mm(self) -> float | None:
        return self._in_mm(self.tolerance)

    @property
    def uncertainty_mm(self) -> float | None:
        return self._in_mm(self.uncertainty)

    @property
    def nominal_si(self) -> float | None:
        """Nominal in SI (m or rad)."""
        if self.nominal is None:
            return None
        scale: dict[str | None, float] = {"mm": 1e-3, "um": 1e-6, "deg": math.pi / 180}
        return scale[self.unit] * self.nominal


@dataclass(frozen=True, eq=False)
class JigModel:
    """A rig, test jig or scene (module docstring).

    Attributes
    ----------
    name, kind, description, frame : str
    objects : tuple of JigObject
    targets : tuple of TargetPlacement
    features : tuple of Feature
    mount : dict of str → ndarray (4, 4)
        Named poses: ``T_rig_head`` (rig), ``T_jig_body`` (test jig), ``T_scene_body`` (scene).
    notes : str
    source : str
        Where it was loaded from.
    raw : dict
        The JSON document.
    """

    name: str
    kind: str
    description: str
    frame: str
    objects: tuple[JigObject, ...]
    targets: tuple[TargetPlacement, ...]
    features: tuple[Feature, ...]
    mount: dict[str, np.ndarray]
    notes: str = ""
    source: str = ""
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    def object(self, name: str) -> JigObject:
        for o in self.objects:
            if o.name == name:
                return o
        raise KeyError(f"{self.name}: no object {name!r} (objects: {', '.join(o.name for o in self.objects)})")

    def object_index(self, name: str) -> int:
        for i, o in enumerate(self.objects):
            if o.name == name:
                return i
        raise KeyError(f"{self.name}: no object {name!r}")

    def feature(self, name: str) -> Feature:
        for f in self.features:
            if f.name == name:
                return f
        raise KeyError(f"{self.name}: no feature {name!r}")

    def target(self, name: str) -> TargetPlacement:
        for t in self.targets:
            if t.name == name:
                return t
        raise KeyError(f"{self.name}: no target {name!r}")

    def mesh(self, max_edge_m: float | None = None) -> TriMesh:
        """All objects as one mesh in the model frame; ``object_index`` indexes `objects`."""
        parts = []
        for i, o in enumerate(self.objects):
            m = o.mesh(max_edge_m)
            parts.append(TriMesh(m.vertices, m.triangles, np.full(m.n_triangles, i, np.int32)))
        return TriMesh.concatenate(parts)

    def export_mesh(self, path: StrPath, max_edge_m: float | None = None) -> Path:
        """Write the model mesh as PLY or STL (by suffix) with open3d; returns the path.

        STL gets triangle normals (required by the format); PLY keeps shared vertices.
        """
        import open3d as o3d

        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".ply", ".stl"):
            raise JigModelError(f"export_mesh: unsupported suffix {path.suffix!r} of {str(path)!r}; use .ply or .stl")
        m = self.mesh(max_edge_m).to_open3d()
        ok = o3d.io.write_triangle_mesh(str(path), m, write_ascii=False,  # type: ignore[arg-type]  # as read_triangle_mesh
                                        write_vertex_normals=suffix == ".ply")
        if not ok:
            raise JigModelError(f"export_mesh: open3d could not write {str(path)!r}")
        return path


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------

_SHAPE_KEYS = {
    "box": {"size_m"}, "plate": {"size_m"}, "sphere": {"radius_m"},
    "cylinder": {"radius_m", "length_m", "caps", "normals"},
    "pipe": {"radius_m", "length_m", "ovality", "ovality_angle_deg", "dent", "surface", "wall_thickness_m"},
    "block_wall": {"block_size_m", "joint_m", "courses", "blocks_per_course", "bond", "mortar_recess_m",
                   "missing", "offset_blocks"},
    "mesh": {"vertices_m", "triangles", "file", "closed"},
}
_OBJ_KEYS = {"name", "shape", "pose", "material"}


def _material(d: Any, materials: dict[str, Material], where: str) -> Material:
    if isinstance(d, str):
        if d not in materials:
            raise JigModelError(f"{where}.material: unknown material {d!r} (defined: {', '.join(sorted(materials)) or 'none'})")
        return materials[d]
    _check_keys(d, {"albedo", "specular_f0", "name"}, f"{where}.material")
    return Material(_num(d, "albedo", f"{where}.material", lo=0, hi=1),
                    _num(d, "specular_f0", f"{where}.material", lo=0, hi=1),
                    str(d.get("name", "")), _text(d, "description", where))


def _int(d: dict[str, Any], key: str, where: str, lo: int = 1) -> int:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise JigModelError(f"{where}.{key} must be an integer ≥ {lo}; got {v!r}")
    return v


def _shape_params(d: dict[str, Any], shape: str, where: str) -> dict[str, Any]:
    p: dict[str, Any] = {}
    if shape in ("box", "plate"):
        p["size_m"] = tuple(_vec(d, "size_m", 3, where, positive=True))
    elif shape == "sphere":
        p["radius_m"] = _num(d, "radius_m", where, positive=True)
    elif shape == "cylinder":
        p["radius_m"] = _num(d, "radius_m", where, positive=True)
        p["length_m"] = _num(d, "length_m", where, positive=True)
        caps = d.get("caps", True)
        if not isinstance(caps, bool):
            raise JigModelError(f"{where}.caps must be true or false; got {caps!r}")
        p["caps"] = caps
        p["normals"] = _str(d, "normals", where, choices=("outward", "inward"), default="outward")
    elif shape == "pipe":
        p["radius_m"] = _num(d, "radius_m", where, positive=True)
        p["length_m"] = _num(d, "length_m", where, positive=True)
        p["ovality"] = _num(d, "ovality", where, lo=0.0, hi=0.3, default=0.0)
        p["ovality_angle_deg"] = _num(d, "ovality_angle_deg", where, default=0.0)
        p["surface"] = _str(d, "surface", where, choices=("outer", "inner"), default="outer")
        if "wall_thickness_m" in d:
            p["wall_thickness_m"] = _num(d, "wall_thickness_m", where, positive=True)
            if p["surface"] == "outer" and p["wall_thickness_m"] >= 0.5 * p["radius_m"]:
                raise JigModelError(f"{where}.wall_thickness_m {p['wall_thickness_m']} is too thick for radius_m {p['radius_m']}")
        if "dent" in d and d["dent"] is not None:
            dw = f"{where}.dent"
            _check_keys(d["dent"], {"depth_m", "radius_m", "angle_deg", "z_m"}, dw)
            dent = {"depth_m": _num(d["dent"], "depth_m", dw, positive=True),
                    "radius_m": _num(d["dent"], "radius_m", dw, positive=True),
                    "angle_deg": _num(d["dent"], "angle_deg", dw, default=0.0),
                    "z_m": _num(d["dent"], "z_m", dw, default=0.0)}
            if dent["radius_m"] > 0.5 * math.pi * p["radius_m"]:
                raise JigModelError(f"{dw}.radius_m {dent['radius_m']} exceeds a quarter of the circumference")
            if dent["depth_m"] >= 0.5 * p["radius_m"]:
                raise JigModelError(f"{dw}.depth_m {dent['depth_m']} must be < radius_m/2")
            p["dent"] = dent
    elif shape == "block_wall":
        p["block_size_m"] = tuple(_vec(d, "block_size_m", 3, where, positive=True))
        p["joint_m"] = _num(d, "joint_m", where, positive=True)
        p["courses"] = _int(d, "courses", where)
        p["blocks_per_course"] = _int(d, "blocks_per_course", where)
        p["bond"] = _str(d, "bond", where, choices=("running", "stack"), default="running")
        p["mortar_recess_m"] = _num(d, "mortar_recess_m", where, lo=0.0, default=0.0)
        if p["mortar_recess_m"] >= p["block_size_m"][2]:
            raise JigModelError(f"{where}.mortar_recess_m must be smaller than the block depth")
        miss = d.get("missing", [])
        if not isinstance(miss, list) or not all(isinstance(m, list) and len(m) == 2 and all(isinstance(k, int) for k in m) for m in miss):
            raise JigModelError(f"{where}.missing must be a list of [course, index] integer pairs; got {miss!r}")
        p["missing"] = [list(m) for m in miss]
        offs = d.get("offset_blocks", [])
        if not isinstance(offs, list):
            raise JigModelError(f"{where}.offset_blocks must be a list")
        p["offset_blocks"] = []
        for k, o in enumerate(offs):
            ow = f"{where}.offset_blocks[{k}]"
            _check_keys(o, {"course", "index", "offset_m"}, ow)
            p["offset_blocks"].append({"course": _int(o, "course", ow, lo=0), "index": _int(o, "index", ow, lo=0),
                                       "offset_m": _num(o, "offset_m", ow)})
        for c, i in p["missing"] + [[o["course"], o["index"]] for o in p["offset_blocks"]]:
            if not (0 <= c < p["courses"] and 0 <= i <= p["blocks_per_course"]):
                raise JigModelError(f"{where}: block [{c}, {i}] is outside the wall "
                                    f"({p['courses']} courses of {p['blocks_per_course']} blocks)")
    elif shape == "mesh":
        if ("file" in d) == ("vertices_m" in d or "triangles" in d):
            raise JigModelError(f"{where}: a mesh object needs either 'file' or both 'vertices_m' and 'triangles'")
        if "file" in d:
            p["file"] = _str(d, "file", where)
        else:
            try:
                v = np.asarray(d.get("vertices_m"), float)
                t = np.asarray(d.get("triangles"), np.int64)
            except (TypeError, ValueError):
                raise JigModelError(f"{where}: vertices_m must be V×3 numbers and triangles T×3 integers") from None
            if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3 or not np.all(np.isfinite(v)):
                raise JigModelError(f"{where}: vertices_m must be V×3 and triangles T×3; got {v.shape}, {t.shape}")
            if t.size and (t.min() < 0 or t.max() >= len(v)):
                raise JigModelError(f"{where}.triangles index outside 0..{len(v) - 1}")
            p["vertices_m"], p["triangles"] = v.tolist(), t.tolist()
        closed = d.get("closed", False)
        if not isinstance(closed, bool):
            raise JigModelError(f"{where}.closed must be true or false")
        p["closed"] = closed
    return p


def _object(d: Any, k: int, materials: dict[str, Material], src: str, source_dir: Path | None) -> JigObject:
    where = _where(src, f"objects[{k}]")
    if not isinstance(d, dict):
        raise JigModelError(f"{where} must be a JSON object")
    name = _str(d, "name", where)
    where = _where(src, f"objects[{k}] ({name!r})")
    shape = _str(d, "shape", where, choices=SHAPES)
    _check_keys(d, _OBJ_KEYS | _SHAPE_KEYS[shape], where)
    if "material" not in d:
        raise JigModelError(f"{where}: missing 'material'")
    return JigObject(name, shape, _shape_params(d, shape, where),
                     pose_from_block(d.get("pose", {}), f"{where}.pose"),
                     _material(d["material"], materials, where), _text(d, "description", where), source_dir)


def _check_on_plate(tp: TargetPlacement, plate: JigObject, where: str) -> None:
    """The printed area must lie on a face of its plate with the board's +z into the plate."""
    if plate.shape not in ("plate", "box"):
        raise JigModelError(f"{where}: plate {plate.name!r} is a {plate.shape}; targets go on plates or boxes")
    T_obj_rig = invert(plate.T_frame_obj)
    ext = apply_points(T_obj_rig, tp.extent_rig())
    z_into = T_obj_rig[:3, :3] @ tp.T_rig_board[:3, 2]
    h = np.asarray(plate.params["size_m"]) / 2
    ax = int(np.argmax(np.abs(z_into)))
    if abs(z_into[ax]) < 1 - 1e-6:
        raise JigModelError(f"{where}: the board is not parallel to a face of plate {plate.name!r}")
    face = -np.sign(z_into[ax]) * h[ax]          # the face whose outward normal is −z_board
    if not np.allclose(ext[:, ax], face, atol=1e-6):
        raise JigModelError(f"{where}: the printed area is not on the surface of plate {plate.name!r} "
                            f"(off by {np.max(np.abs(ext[:, ax] - face)) * 1e3:.3f} mm)")
    others = [a for a in range(3) if a != ax]
    if np.any(np.abs(ext[:, others]) > h[others] + 1e-6):
        raise JigModelError(f"{where}: the printed area overhangs plate {plate.name!r}")


def _feature(d: Any, k: int, object_names: set[str], src: str) -> Feature:
    where = _where(src, f"features[{k}]")
    if not isinstance(d, dict):
        raise JigModelError(f"{where} must be a JSON object")
    name = _str(d, "name", where)
    where = _where(src, f"features[{k}] ({name!r})")
    kind = _str(d, "kind", where, choices=FEATURE_KINDS)
    value_keys = {f"{q}_{u}" for q in ("nominal", "tolerance", "uncertainty") for u in _UNITS}
    _check_keys(d, {"name", "kind", "definition", "range_class"} | value_keys, where)
    units = {key.rsplit("_", 1)[1] for key in d if key in value_keys}
    if len(units) > 1:
        raise JigModelError(f"{where}: nominal/tolerance/uncertainty must share one unit; got {sorted(units)}")
    unit = units.pop() if units else None
    if kind != "plane" and unit is None:
        raise JigModelError(f"{where}: missing 'nominal_mm' (or nominal_<unit>, unit in {_UNITS})")
    vals = {q: (_num(d, f"{q}_{unit}", where, default=None) if unit else None) for q in ("nominal", "tolerance", "uncertainty")}
    if kind != "plane" and vals["nominal"] is None:
        raise JigModelError(f"{where}: missing 'nominal_{unit}'")
    if kind != "plane" and vals["tolerance"] is None:
        raise JigModelError(f"{where}: missing 'tolerance_{unit}'")
    for q in ("tolerance", "uncertainty"):
        vq = vals[q]
        if vq is not None and vq < 0:
            raise JigModelError(f"{where}.{q}_{unit} must be ≥ 0; got {vq}")
    defn = d.get("definition")
    if not isinstance(defn, dict) or not defn:
        raise JigModelError(f"{where}: 'definition' must be a non-empty object saying how it is measured")
    refs = []
    for key in ("objects", "from", "to", "object"):
        v = defn.get(key)
        if isinstance(v, str):
            refs.append(v)
        elif isinstance(v, list):
            refs += [x for x in v if isinstance(x, str)]
    for r in refs:
        if r not in object_names:
            raise JigModelError(f"{where}.definition refers to unknown object {r!r}")
    rc = d.get("range_class")
    if rc not in (None, "near", "far"):
        raise JigModelError(f"{where}.range_class must be 'near', 'far' or null; got {rc!r}")
    return Feature(name, kind, unit, vals["nominal"], vals["tolerance"], vals["uncertainty"], defn, rc,
                   _text(d, "description", where))


def jig_from_dict(doc: Any, source: str = "<dict>", source_dir: Path | None = None) -> JigModel:
    """Build and check a `JigModel` from its JSON document; raises `JigModelError` naming the problem."""
    src = source
    if not isinstance(doc, dict):
        raise JigModelError(f"{src}: a jig model must be a JSON object; got {type(doc).__name__}")
    if doc.get("schema") != SCHEMA:
        raise JigModelError(f"{src}: schema is {doc.get('schema')!r}, expected {SCHEMA!r}")
    _check_keys(doc, {"schema", "name", "kind", "frame", "materials", "objects", "targets", "features", "mount"}, src)
    name = _str(doc, "name", src)
    kind = _str(doc, "kind", src, choices=KINDS)
    frame = _str(doc, "frame", src)
    if frame != _FRAME_OF_KIND[kind]:
        raise JigModelError(f"{src}: frame of a {kind} must be {_FRAME_OF_KIND[kind]!r}; got {frame!r}")
    mats_doc = doc.get("materials", {})
    if not isinstance(mats_doc, dict):
        raise JigModelError(f"{src}.materials must be an object of name → material")
    materials: dict[str, Material] = {}
    for mname, md in mats_doc.items():
        mw = f"{src}: materials.{mname}"
        _check_keys(md, {"albedo", "specular_f0"}, mw)
        materials[mname] = Material(_num(md, "albedo", mw, lo=0, hi=1), _num(md, "specular_f0", mw, lo=0, hi=1),
                                    mname, _text(md, "description", mw))
    objs_doc = doc.get("objects")
    if not isinstance(objs_doc, list) or not objs_doc:
        raise JigModelError(f"{src}: 'objects' must be a non-empty list")
    objects = tuple(_object(o, k, materials, src, source_dir) for k, o in enumerate(objs_doc))
    names = [o.name for o in objects]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise JigModelError(f"{src}: duplicate object name(s) {', '.join(map(repr, dup))}")
    by_name = {o.name: o for o in objects}

    targets = []
    tdoc = doc.get("targets", [])
    if not isinstance(tdoc, list):
        raise JigModelError(f"{src}: 'targets' must be a list")
    if tdoc and kind != "calibration_rig":
        raise JigModelError(f"{src}: only a calibration_rig carries targets")
    for k, t in enumerate(tdoc):
        where = _where(src, f"targets[{k}]")
        _check_keys(t, {"name", "plate", "target", "T_rig_board"}, where)
        tname = _str(t, "name", where)
        where = _where(src, f"targets[{k}] ({tname!r})")
        plate = _str(t, "plate", where)
        if plate not in by_name:
            raise JigModelError(f"{where}: plate {plate!r} is not an object (objects: {', '.join(names)})")
        if not isinstance(t.get("target"), dict):
            raise JigModelError(f"{where}: missing 'target' object")
        try:
            target = target_from_dict(t["target"])
        except (TypeError, ValueError) as e:
            raise JigModelError(f"{where}.target: {e}") from None
        if "T_rig_board" not in t:
            raise JigModelError(f"{where}: missing 'T_rig_board'")
        tp = TargetPlacement(tname, target, pose_from_block(t["T_rig_board"], f"{where}.T_rig_board"), plate,
                             _text(t, "description", where))
        _check_on_plate(tp, by_name[plate], where)
        targets.append(tp)
    if kind == "calibration_rig" and len(targets) < 2:
        raise JigModelError(f"{src}: a calibration_rig needs at least two targets (bottom and side/back plate); got {len(targets)}")

    fdoc = doc.get("features", [])
    if not isinstance(fdoc, list):
        raise JigModelError(f"{src}: 'features' must be a list")
    features = tuple(_feature(f, k, set(names), src) for k, f in enumerate(fdoc))
    fn = [f.name for f in features]
    dup = sorted({n for n in fn if fn.count(n) > 1})
    if dup:
        raise JigModelError(f"{src}: duplicate feature name(s) {', '.join(map(repr, dup))}")

    mdoc = doc.get("mount")
    if not isinstance(mdoc, dict):
        raise JigModelError(f"{src}: missing 'mount' (named poses, e.g. {_MOUNT_OF_KIND[kind]!r})")
    mount = {}
    for key, block in mdoc.items():
        if key in ("notes", "description"):
            continue
        parts = key.split("_")
        if len(parts) < 3 or parts[0] != "T" or parts[1] != frame:
            raise JigModelError(f"{src}: mount pose {key!r} must be named 'T_{frame}_<child>'")
        mount[key] = pose_from_block(block, f"{src}: mount.{key}")
    need = _MOUNT_OF_KIND[kind]
    if need not in mount:
        raise JigModelError(f"{src}: mount must define {need!r} for a {kind}")
    return JigModel(name, kind, _text(doc, "description", src), frame, objects, tuple(targets), features, mount,
                    _text(doc, "notes", src), source, doc)


def list_jigs() -> list[str]:
    """Names of the built-in jig models: the files in `JIG_DIR` whose schema is `SCHEMA`.

    (The folder also holds other fixtures, e.g. ``head_fixture_*.json`` of `ulscal.calib.head`.)
    """
    names = []
    for p in JIG_DIR.glob("*.json"):
        try:
            if json.loads(p.read_text(encoding="utf-8")).get("schema") == SCHEMA:
                names.append(p.stem)
        except (OSError, ValueError, AttributeError):
            continue
    return sorted(names)


def load_jig(name_or_path: str | Path) -> JigModel:
    """Load a jig model by built-in name (see `list_jigs`) or from a JSON file.

    Raises
    ------
    JigModelError
        If the file does not exist, is not JSON, or fails the schema and consistency checks;
        the message names the file and the offending field.
    """
    p = Path(name_or_path)
    if p.suffix.lower() != ".json" and not p.exists():
        p = JIG_DIR / f"{name_or_path}.json"
    if not p.exists():
        raise JigModelError(f"no jig model {str(name_or_path)!r}; built-in: {', '.join(list_jigs()) or 'none'}, "
                            f"or give a path to a JSON file")
    doc = read_json_object(p, JigModelError, "jig model")
    return jig_from_dict(doc, str(p), p.parent)
