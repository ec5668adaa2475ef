"""Scenes for the virtual scanner: triangle meshes with materials, ray casting in float64.

The first hit of each ray is found and refined in float64 by `ulscal.geometry.raycast.MeshRaycaster`
(the one ray caster of ulscal, also used by the measurement, which does not import the
simulator), so hit points are exact to rounding: the ground truth of the simulator is the mesh
itself. A scene adds what the renderer needs: a material (and printed textures) per object.

`scene_from_spec` builds a scene from its text spec (``wall:DISTANCE_M[:YAW_DEG]`` or a jig model
with a scanner mounting pose), for ``ulscal sim scan --scene``, ``ulscal sim-device --scene`` and
``ulscal scan --port sim --sim-scene``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ulscal.errors import UlscalError
from ulscal.geometry.raycast import MeshRaycaster, RayHits
from ulscal.geometry.transforms import apply_points, invert

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Mapping, Sequence

    from numpy.typing import ArrayLike

    from ulscal.jigs.models import JigModel, JigObject, TargetPlacement

    #: An albedo texture: points in the scene frame (N, 3) → albedo (N,).
    Texture = Callable[[np.ndarray], np.ndarray]

__all__ = ["Material", "Scene", "RayHits", "SceneSpecError", "scene_from_spec", "SCENE_SPEC_GRAMMAR"]

SCENE_SPEC_GRAMMAR = ("a jig model name or path (see jig_models/) with a scanner mounting pose, or "
                      "wall:DISTANCE_M[:YAW_DEG] for a flat wall (e.g. wall:1.0:20)")


class SceneSpecError(UlscalError, ValueError):
    """A scene spec that is not `SCENE_SPEC_GRAMMAR`, or a jig model without a scanner mounting pose."""


@dataclass(frozen=True)
class Material:
    """Surface optics at the laser wavelength: diffuse albedo and Schlick specular reflectance."""

    albedo: float = 0.6
    specular_f0: float = 0.04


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

    def __init__(self, vertices: ArrayLike, triangles: ArrayLike, object_index: ArrayLike,
                 materials: Iterable[Material], T_body_scene: ArrayLike | None = None,
                 names: Iterable[str] | None = None, textures: Mapping[int, Texture] | None = None) -> None:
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
        self.albedo = np.array([m.albedo for m in self.materials])
        self.specular_f0 = np.array([m.specular_f0 for m in self.materials])
        self.raycaster = MeshRaycaster(V, self.triangles, self.object_index)

    @classmethod
    def from_jig(cls, jig: JigModel, T_body_jig: ArrayLike) -> "Scene":
        """Scene of a `ulscal.jigs.models.JigModel` placed at ``T_body_jig``.

        Printed targets (``jig.targets``) become albedo textures of the plates they are
        printed on, so a laser line crossing a chessboard is dark on the black squares."""
        m = jig.mesh()

        def mat(o: JigObject) -> Material:
            g: Callable[[str, float], Any] = o.material.get if isinstance(o.material, dict) else (lambda k, d: getattr(o.material, k, d))
            return Material(float(g("albedo", 0.6)), float(g("specular_f0", 0.04)))

        names = [o.name for o in jig.objects]
        textures: dict[int, list[TargetPlacement]] = {}
        for tp in getattr(jig, "targets", ()) or ():
            if tp.plate in names:
                textures.setdefault(names.index(tp.plate), []).append(tp)
        tex = {k: _printed_texture(v, mat(jig.objects[k]).albedo) for k, v in textures.items()}
        return cls(m.vertices, m.triangles, m.object_index, [mat(o) for o in jig.objects], T_body_jig, names, tex)

    def albedo_at(self, obj: np.ndarray, p_body: np.ndarray) -> np.ndarray:
        """Diffuse albedo of hit points (objects ``obj`` (N,), points (N, 3) in the body frame)."""
        obj = np.asarray(obj)
        a: np.ndarray = self.albedo[np.maximum(obj, 0)].copy()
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

    def cast(self, o: ArrayLike, d: ArrayLike, *, t_max: float = np.inf) -> RayHits:
        """First hits of rays ``o + t d`` (body frame, d unit) with ``0 < t < t_max``
        (`MeshRaycaster.cast`)."""
        return self.raycaster.cast(o, d, t_max=t_max)

    def occluded(self, p_from: ArrayLike, p_to: ArrayLike, *, eps_m: float = 1e-5) -> np.ndarray:
        """True where the segment from ``p_from`` to ``p_to`` (both (N, 3)) meets the scene before
        ``eps_m`` short of its end (`MeshRaycaster.occluded`)."""
        return self.raycaster.occluded(p_from, p_to, eps_m=eps_m)


def scene_from_spec(spec: str) -> tuple[Scene, dict[str, Any]]:
    """A body-frame `Scene` from a text spec (`SCENE_SPEC_GRAMMAR`), with a description of it.

    Parameters
    ----------
    spec : str
        ``wall:DISTANCE_M[:YAW_DEG]`` (`Scene.wall`), or a jig model name or path whose ``mount``
        gives the scanner's pose (``T_jig_body``, ``T_scene_body`` or ``T_rig_body``).

    Returns
    -------
    scene : Scene
    info : dict
        ``{"kind": "wall", "distance_m", "yaw_deg"}`` or ``{"kind", "name", "T_body_jig"}``
        (what a manifest records).

    Raises
    ------
    SceneSpecError
        A malformed wall spec, or a jig model without a scanner mounting pose.
    JigModelError
        No such jig model, or a bad one (`ulscal.jigs.models.load_jig`).
    """
    if spec.startswith("wall:"):
        parts = spec.split(":")[1:]
        try:
            dist = float(parts[0])
            yaw = float(parts[1]) if len(parts) > 1 else 0.0
        except (ValueError, IndexError):
            raise SceneSpecError(f"bad scene {spec!r}: use wall:DISTANCE_M[:YAW_DEG], e.g. wall:1.0:20") from None
        return Scene.wall(dist, yaw_deg=yaw), {"kind": "wall", "distance_m": dist, "yaw_deg": yaw}
    from ulscal.jigs.models import load_jig

    jig = load_jig(spec)
    key = next((k for k in ("T_jig_body", "T_scene_body", "T_rig_body") if k in jig.mount), None)
    if key is None:
        raise SceneSpecError(f"jig model {spec!r} has no scanner mounting pose (mount T_jig_body / T_scene_body): "
                             f"give {SCENE_SPEC_GRAMMAR}")
    T_body_jig = invert(np.asarray(jig.mount[key]))
    return Scene.from_jig(jig, T_body_jig), {"kind": jig.kind, "name": jig.name, "T_body_jig": T_body_jig.tolist()}


def _printed_texture(placements: Sequence[TargetPlacement], plate_albedo: float) -> Texture:
    """Albedo function of a plate carrying printed targets: the print where it is, else the plate."""
    def fn(p_scene: np.ndarray) -> np.ndarray:
        a = np.full(p_scene.shape[0], plate_albedo)
        for tp in placements:
            p_board = apply_points(invert(np.asarray(tp.T_rig_board)), p_scene)
            on = np.abs(p_board[:, 2]) < 2e-3
            r = tp.target.reflectance(p_board[:, :2])
            printed = on & (r > 0)
            a = np.where(printed, r, a)
        return a
    return fn
