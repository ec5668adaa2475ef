r"""MSIS simulator: a mechanically scanned imaging sonar in a 2.5-D scene, with exact ground truth.

A virtual sonar head (a *preset*: Tritech Micron DST as in seed 000, the Ictineu AUV's MSIS of seed
001, a MiniKing as in the real recordings) turns in steps of 1/16 gradian on a vehicle that moves
through a scene of vertical walls and point targets, and records `Beams` whose echoes are computed
by forward geometry — ray–segment and ray–circle intersection of sub-rays spread over the beam —
never through the readers, images or segmentation of `ulscal.msis` that they are meant to test.
The model and the figures of its noise are in ``docs/msis_simulator.md``.

Frames, angles, units
---------------------
- ``world``: x north, y east, z down from the water surface, m. Planar poses ``(x_m, y_m,
  theta_rad)`` with θ measured from x toward y (clockwise seen from above), as in
  `ulscal.msis.poses`; ``x_world_sonar = x_world_vehicle ⊕ x_vehicle_sonar``.
- ``sonar``: x forward (the head's zero), y starboard; a beam's bearing is clockwise from above
  (`ulscal.msis.beams`), ``bearing = wrap(sense · head_angle + offset)`` with ``sense = −1`` for an
  inverted head. The world azimuth of a beam is ``θ_world_sonar + bearing``.
- Head angles are integers ``u`` in 1/16 gradian (6400 a turn, as on the wire):
  ``head_angle_rad = 2π u / 6400``, ``u = (k · step_units) mod 6400`` for a continuous scan.
- Elevation ``e`` of a ray is positive *downward* (depression): a ray of slant range ρ is at depth
  ``z_sonar + ρ sin e``. The beam axis is at ``e = tilt`` (0 by default: a horizontal beam).

Bins and the sound speed
------------------------
The head samples the echo every τ, an integer number of 640 ns units (SeaNet's ADInterval), which
it chooses from its range setting R and bin count N at the nominal 1500 m/s,
``ADInterval = floor(2R/(N · 1500 m/s) / 640 ns + ½)``. The echo of range r arrives after
``2r/c`` with ``c`` the *true* sound speed of the simulated water (`ulscal.optics.water`), so it
lands in bin ``i = floor(2r / (c τ))``; the beams carry ``bin_length_m = c τ / 2``,
``ad_interval_s = τ``, ``sound_speed_m_s = c`` and ``range_m = N c τ / 2``, so that the bin-centre
range ``(i + ½) δr`` of `Beams` is within δr/2 of r.

Truth
-----
Per beam: the true sonar pose, and the geometric first return along the beam *axis* (slant range,
incidence, which wall or target; NaN if none within the N bins), computed by `axis_first_return`
(2×2 linear solves: a code path of its own, not the renderer's cross products). Per scene: the
wall segments, the corners (position, angle between the walls, the water-side angle, the two wall
directions), the arcs of curved quays and the targets (`MsisScene.truth_dict`). With
``noise_free=True`` the beam is a pencil along its axis and nothing random, no ringing, no
multiples, no surface or seabed is rendered: the first non-zero bin of every beam is then the bin
of the true first return (tests/test_sim_msis.py).

Everything here is vectorised over beams × sub-rays × segments (in chunks of `CHUNK_BEAMS`
beams); the only I/O is `load_msis_scene` and `write_msis_dataset` at the edges.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NoReturn, cast

import numpy as np

from ulscal import data_dir
from ulscal.errors import UlscalError, read_json_object
from ulscal.geometry.se2 import oplus, wrap_angle
from ulscal.msis.beams import NOMINAL_SOUND_SPEED_M_S, Beams, SonarInfo
from ulscal.msis.poses import Poses
from ulscal.optics.water import Water

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from _typeshed import StrPath
    from numpy.typing import ArrayLike

__all__ = [
    "MsisSimError", "SceneFormatError", "OutputExistsError",
    "GRAD16_PER_TURN", "AD_INTERVAL_UNIT_S", "SCENE_SCHEMA", "SCENE_DIR", "CHUNK_BEAMS",
    "Corner", "MsisScene", "scene_from_dict", "load_msis_scene", "list_msis_scenes",
    "EchoModel", "MsisPreset", "MSIS_PRESETS", "msis_preset", "ad_interval_units", "head_angle_units",
    "MsisEffects", "Trajectory", "trajectory_from_name", "DeadReckoningNoise", "dead_reckoning",
    "wall_gain", "boundary_profile", "axis_first_return", "MAX_RAYS_X_SEGMENTS", "SimResult", "simulate_msis",
    "OUTPUT_WRITERS", "DATASET_FILES", "write_msis_dataset",
]

#: Head-angle units a turn (1/16 gradian, as on a Tritech head's wire).
GRAD16_PER_TURN = 6400
#: SeaNet's ADInterval unit, s.
AD_INTERVAL_UNIT_S = 640e-9
#: Range at which a target's ``strength_db`` is its echo level, m.
TARGET_REF_RANGE_M = 10.0
#: A polyline vertex is a corner when the angle between its two walls is at most this, degrees.
CORNER_MAX_ANGLE_DEG = 170.0
SCENE_SCHEMA = "ulscal.msis_scene/1"
SCENE_DIR = data_dir("jig_models")
#: Beams rendered together (and the unit of the random streams: a chunk's draws depend only on
#: the seed and the chunk's index, so results do not depend on memory).
CHUNK_BEAMS = 64
#: Beams × sub-rays × (segments + targets) rendered at once (bounds the memory: ≈ 8 bytes × 3 each).
MAX_RAYS_X_SEGMENTS = 2_000_000
_TWO_PI = 2.0 * math.pi
_T_MIN_M = 1e-9


class MsisSimError(UlscalError, ValueError):
    """An MSIS simulation that cannot be run as asked (settings, trajectory through a wall, …)."""


class SceneFormatError(MsisSimError):
    """A scene file (JSON) that does not follow the ``ulscal.msis_scene/1`` schema; names file and key."""


class OutputExistsError(MsisSimError):
    """An output folder that exists and is not empty (pass ``force``/``--force`` to write into it)."""


# ============================================================================= scenes
@dataclass(frozen=True)
class Corner:
    """A corner of the scene's walls (a polyline vertex where two walls meet).

    Attributes
    ----------
    xy_world_m : (2,) tuple
        Position, world frame, m.
    angle_deg : float
        Angle between the two walls, degrees, in (0, 180] (90 for a square corner, seen from
        either side; the quantity of seed 000's 70–120° corner window).
    water_angle_deg : float
        Angle of open water at the corner, degrees: ``angle_deg`` for a concave (inside) corner
        such as a pool's, ``360 − angle_deg`` for a convex one such as a pier's end.
    kind : str
        ``"concave"`` or ``"convex"`` (seen from the water).
    d1_world, d2_world : (2,) tuple
        Unit directions from the corner along the two walls (toward the previous and the next
        vertex of the polyline).
    wall : str
        Name of the wall the corner belongs to.
    """

    xy_world_m: tuple[float, ...]
    angle_deg: float
    water_angle_deg: float
    kind: str
    d1_world: tuple[float, ...]
    d2_world: tuple[float, ...]
    wall: str

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True, eq=False)
class MsisScene:
    """A 2.5-D scene: vertical walls (segments with a depth range) and vertical-cylinder targets.

    Attributes
    ----------
    name, description, source : str
    path : str
        File the scene was loaded from ("" if built in code).
    water_depth_m : float
        Depth of the flat seabed below the surface, m.
    temperature_c, salinity_psu : float
        The scene's water (its sound speed converts echo times into bins).
    seabed_reflectivity_db : float
        Offset of the seabed backscatter, dB (0: the preset's level).
    seg_p0_world_m, seg_p1_world_m : (S, 2) float64
        Wall segment end points, world frame, m.
    seg_z_top_m, seg_z_bottom_m : (S,) float64
        Depth of the top and of the foot of each segment, m (z down; a top above the water is < 0).
    seg_reflectivity_db : (S,) float64
        Echo level offset of each segment's material, dB.
    seg_diffuse_db : (S,) float64
        Level of the material's diffuse (Lambert) scattering relative to its specular peak, dB
        (`wall_gain`); NaN: the echo model's (`EchoModel.diffuse_db`). Rough concrete and rock
        scatter much of the sound back at any incidence; smooth faces mirror it away.
    seg_wall : (S,) int32
        Index into ``walls`` of each segment.
    seg_n_water_world : (S, 2) float64
        Unit normal of each segment pointing into the water.
    walls : tuple of dict
        Per wall: name, closed, solid, water_side, z range, reflectivity, segment range.
    arcs : tuple of dict
        Curved quays and round walls: wall, centre, radius, start/end angles (degrees).
    tgt_xy_world_m : (T, 2) float64
        Target centres, m.
    tgt_radius_m, tgt_z_top_m, tgt_z_bottom_m, tgt_strength_db : (T,) float64
        Target radius, depth range, and echo level at `TARGET_REF_RANGE_M` (dB).
    tgt_names : tuple of str
    corners : tuple of Corner
    start_x_world_vehicle : (3,) float64
        Default start pose of the vehicle.
    sonar_depth_m : float
        Default depth of the sonar, m.
    x_vehicle_sonar : (3,) float64
        Default mounting of the sonar on the vehicle.
    speed_m_s : float
        Default vehicle speed for moving trajectories, m/s.
    lawnmower : dict
        Default lawnmower pattern: ``leg_m``, ``spacing_m``, ``legs``.
    """

    name: str
    description: str
    source: str
    path: str
    water_depth_m: float
    temperature_c: float
    salinity_psu: float
    seabed_reflectivity_db: float
    seg_p0_world_m: np.ndarray
    seg_p1_world_m: np.ndarray
    seg_z_top_m: np.ndarray
    seg_z_bottom_m: np.ndarray
    seg_reflectivity_db: np.ndarray
    seg_diffuse_db: np.ndarray
    seg_wall: np.ndarray
    seg_n_water_world: np.ndarray
    walls: tuple[dict[str, Any], ...]
    arcs: tuple[dict[str, Any], ...]
    tgt_xy_world_m: np.ndarray
    tgt_radius_m: np.ndarray
    tgt_z_top_m: np.ndarray
    tgt_z_bottom_m: np.ndarray
    tgt_strength_db: np.ndarray
    tgt_names: tuple[str, ...]
    corners: tuple[Corner, ...]
    start_x_world_vehicle: np.ndarray
    sonar_depth_m: float
    x_vehicle_sonar: np.ndarray
    speed_m_s: float
    lawnmower: dict[str, Any]

    @property
    def n_segments(self) -> int:
        return int(self.seg_p0_world_m.shape[0])

    @property
    def n_targets(self) -> int:
        return int(self.tgt_xy_world_m.shape[0])

    def seg_z_range_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(S,) depth range of each segment inside the water: ``[max(top, 0), min(foot, depth)]``."""
        return np.maximum(self.seg_z_top_m, 0.0), np.minimum(self.seg_z_bottom_m, self.water_depth_m)

    def tgt_z_range_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(T,) depth range of each target inside the water."""
        return np.maximum(self.tgt_z_top_m, 0.0), np.minimum(self.tgt_z_bottom_m, self.water_depth_m)

    def truth_dict(self) -> dict[str, Any]:
        """The scene's ground truth as plain JSON: walls with their segments, corners, arcs, targets."""
        walls = []
        for w in self.walls:
            s0, s1 = w["segments"]
            walls.append({**{k: v for k, v in w.items() if k != "segments"},
                          "segments_world_m": np.concatenate([self.seg_p0_world_m[s0:s1],
                                                              self.seg_p1_world_m[s0:s1]], axis=1).tolist(),
                          "n_water_world": self.seg_n_water_world[s0:s1].tolist()})
        targets = [{"name": self.tgt_names[i], "xy_world_m": self.tgt_xy_world_m[i].tolist(),
                    "radius_m": float(self.tgt_radius_m[i]), "z_top_m": float(self.tgt_z_top_m[i]),
                    "z_bottom_m": float(self.tgt_z_bottom_m[i]), "strength_db": float(self.tgt_strength_db[i])}
                   for i in range(self.n_targets)]
        return {"name": self.name, "source": self.source, "path": self.path, "water_depth_m": self.water_depth_m,
                "frame": "world: x north, y east, z down from the surface; m; angles from x toward y",
                "walls": walls, "corners": [c.to_dict() for c in self.corners], "arcs": list(self.arcs),
                "targets": targets}


_REQUIRED = object()


class _Doc:
    """Typed access to a scene document; every error names the file and the key."""

    def __init__(self, src: str):
        self.src = src

    def fail(self, key: str, msg: str) -> NoReturn:
        raise SceneFormatError(f"{self.src}: {key}: {msg}")

    def get(self, d: dict[str, Any], k: str, key: str, default: Any = _REQUIRED) -> Any:
        if k in d:
            return d[k]
        if default is _REQUIRED:
            self.fail(f"{key}.{k}" if key else k, "missing (required)")
        return default

    def num(self, v: Any, key: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v!r}")
        v = float(v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            self.fail(key, f"{v} must be {'>' if lo_open else '≥'} {lo}")
        if hi is not None and v > hi:
            self.fail(key, f"{v} must be ≤ {hi}")
        return v

    def xy(self, v: Any, key: str) -> np.ndarray:
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            self.fail(key, f"expected [x, y] in metres, got {v!r}")
        return np.array([self.num(v[0], f"{key}[0]"), self.num(v[1], f"{key}[1]")])

    def keys(self, d: Any, key: str, allowed: set[str]) -> None:
        if not isinstance(d, dict):
            self.fail(key, f"expected an object, got {type(d).__name__}")
        extra = sorted(set(d) - allowed)
        if extra:
            self.fail(key, f"unknown key(s) {', '.join(map(repr, extra))}; allowed: {', '.join(sorted(allowed))}")


def _arc_points(doc: _Doc, a: dict[str, Any], key: str, sagitta_m: float, full_circle: bool = False
                ) -> tuple[np.ndarray, dict[str, Any]]:
    """Points of an arc (both ends included) or of a full circle (end excluded), world frame."""
    allowed = {"centre_m", "radius_m"} | (set() if full_circle else {"start_deg", "end_deg"})
    doc.keys(a, key, allowed)
    c = doc.xy(doc.get(a, "centre_m", key), f"{key}.centre_m")
    r = doc.num(doc.get(a, "radius_m", key), f"{key}.radius_m", lo=0.0, lo_open=True)
    if full_circle:
        a0, a1 = 0.0, _TWO_PI
    else:
        a0 = math.radians(doc.num(doc.get(a, "start_deg", key), f"{key}.start_deg"))
        a1 = math.radians(doc.num(doc.get(a, "end_deg", key), f"{key}.end_deg"))
        if abs(a1 - a0) < 1e-9 or abs(a1 - a0) > _TWO_PI + 1e-9:
            doc.fail(key, "start_deg and end_deg must differ by more than 0 and at most 360")
    half = math.acos(max(-1.0, 1.0 - min(sagitta_m, r) / r))  # half the angle of a chord of this sagitta
    n = max(2 if full_circle else 1, int(math.ceil(abs(a1 - a0) / (2.0 * half) - 1e-9)))
    if full_circle:
        n = max(n, 8)
    ang = a0 + (a1 - a0) * np.arange(n + (0 if full_circle else 1)) / n
    pts = c[None, :] + r * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    info = {"centre_world_m": c.tolist(), "radius_m": r, "start_deg": math.degrees(a0), "end_deg": math.degrees(a1),
            "max_sagitta_m": float(r * (1.0 - math.cos(abs(a1 - a0) / n / 2.0)))}
    return pts, info


_WALL_KEYS = {"name", "path_m", "circle", "closed", "solid", "water_side", "z_top_m", "z_bottom_m",
              "reflectivity_db", "diffuse_db", "max_sagitta_m", "description"}
_TARGET_KEYS = {"name", "xy_m", "radius_m", "z_top_m", "z_bottom_m", "strength_db", "description"}
_SCENE_KEYS = {"schema", "name", "description", "source", "notes", "water_depth_m", "water", "seabed_reflectivity_db",
               "vehicle", "walls", "targets"}
_VEHICLE_KEYS = {"start_xy_m", "start_heading_deg", "sonar_depth_m", "x_vehicle_sonar", "speed_m_s", "lawnmower"}


def _parse_water(doc: _Doc, d: dict[str, Any]) -> tuple[str, float, float, float, float]:
    """The top level of a scene document: its keys, schema, name, depth and water.

    Returns
    -------
    name : str
    water_depth_m : float
        Depth of the seabed, m (> 0).
    temperature_c, salinity_psu : float
        The water (°C, PSU).
    seabed_reflectivity_db : float
        Offset of the seabed backscatter, dB.
    """
    doc.keys(d, "(top level)", _SCENE_KEYS)
    if d.get("schema") != SCENE_SCHEMA:
        doc.fail("schema", f"expected {SCENE_SCHEMA!r}, got {d.get('schema')!r}")
    name = doc.get(d, "name", "")
    if not isinstance(name, str) or not name:
        doc.fail("name", "expected a non-empty string")
    depth = doc.num(doc.get(d, "water_depth_m", ""), "water_depth_m", lo=0.0, lo_open=True)
    water = doc.get(d, "water", "", {})
    doc.keys(water, "water", {"temperature_c", "salinity_psu"})
    temp = doc.num(water.get("temperature_c", 15.0), "water.temperature_c", lo=-2.0, hi=40.0)
    sal = doc.num(water.get("salinity_psu", 0.0), "water.salinity_psu", lo=0.0, hi=41.0)
    seabed_db = doc.num(d.get("seabed_reflectivity_db", 0.0), "seabed_reflectivity_db")
    return name, depth, temp, sal, seabed_db


def _path_points(doc: _Doc, path: list[Any], key: str, wname: str, sag: float, arcs: list[dict[str, Any]]
                 ) -> tuple[list[np.ndarray], list[bool]]:
    """The points of a wall's ``path_m``: ``[x, y]`` items and sampled ``{"arc": …}`` items.

    Parameters
    ----------
    path : list
        The ``path_m`` item of the wall ``key`` (already checked to be a list of ≥ 2 items).
    sag : float
        Largest sagitta of an arc's chords, m.
    arcs : list of dict
        Truth of the scene's arcs; each arc of the path is appended.

    Returns
    -------
    pts : list of (2,) float64
        Points, world frame, m (an arc that starts at the previous point does not repeat it).
    interior : list of bool
        Per point: True for the samples inside an arc (no corner there).
    """
    pts: list[np.ndarray] = []
    interior: list[bool] = []
    for ip, item in enumerate(path):
        ikey = f"{key}.path_m[{ip}]"
        if isinstance(item, dict):
            doc.keys(item, ikey, {"arc"})
            ap, info = _arc_points(doc, item["arc"], f"{ikey}.arc", sag)
            arcs.append({"wall": wname, "kind": "arc", **info})
            flags = [False] + [True] * (len(ap) - 2) + [False]
            if pts and np.allclose(pts[-1], ap[0], atol=1e-9, rtol=0):
                ap, flags = ap[1:], flags[1:]
            pts.extend(ap)
            interior.extend(flags)
        else:
            pts.append(doc.xy(item, ikey))
            interior.append(False)
    return pts, interior


def _wall_outline(doc: _Doc, w: dict[str, Any], key: str, wname: str, arcs: list[dict[str, Any]]
                  ) -> tuple[np.ndarray, list[bool], bool]:
    """A wall's vertices: a ``circle`` or a ``path_m`` polyline (with arcs), and whether it is closed.

    Returns
    -------
    P : (V, 2) float64
        Vertices, world frame, m (a closed wall does not repeat its first vertex).
    interior : list of bool
        (V,) True for the samples inside an arc or a circle.
    closed : bool
    """
    sag = doc.num(w.get("max_sagitta_m", 0.001), f"{key}.max_sagitta_m", lo=0.0, lo_open=True)
    if ("circle" in w) == ("path_m" in w):
        doc.fail(key, "give exactly one of path_m (a polyline, with optional arcs) or circle")
    if "circle" in w:
        cp, info = _arc_points(doc, w["circle"], f"{key}.circle", sag, full_circle=True)
        pts, interior = list(cp), [True] * len(cp)
        closed = True
        if "closed" in w and w["closed"] is not True:
            doc.fail(f"{key}.closed", "a circle is closed")
        arcs.append({"wall": wname, "kind": "circle", **info})
    else:
        path = w["path_m"]
        if not isinstance(path, list) or len(path) < 2:
            doc.fail(f"{key}.path_m", "expected a list of at least two items ([x, y] points or {\"arc\": ...})")
        pts, interior = _path_points(doc, path, key, wname, sag, arcs)
        closed = w.get("closed", False)
        if not isinstance(closed, bool):
            doc.fail(f"{key}.closed", f"expected true or false, got {closed!r}")
        if closed and len(pts) > 2 and np.allclose(pts[0], pts[-1], atol=1e-9, rtol=0):
            pts, interior = pts[:-1], interior[:-1]
    P = np.asarray(pts, dtype=np.float64)
    if len(P) < (3 if closed else 2):
        need = 3 if closed else 2
        doc.fail(f"{key}.path_m", f"a {'closed' if closed else 'open'} wall needs at least {need} points")
    return P, interior, closed


def _water_side(doc: _Doc, w: dict[str, Any], key: str, P: np.ndarray, closed: bool) -> tuple[bool, bool]:
    """Which side of a wall is water: closed walls by orientation (container: water inside; solid:
    outside), open walls by their ``water_side``.

    Parameters
    ----------
    P : (V, 2) float64
        The wall's vertices, world frame, m.

    Returns
    -------
    solid : bool
    water_right : bool
        True if the water is on the right (starboard) of the path, seen from above.
    """
    if closed:
        solid = w.get("solid", False)
        if not isinstance(solid, bool):
            doc.fail(f"{key}.solid", f"expected true or false, got {solid!r}")
        if "water_side" in w:
            doc.fail(f"{key}.water_side", "only for open walls (closed walls use solid: true/false)")
        area2 = float(np.sum(P[:, 0] * np.roll(P[:, 1], -1) - np.roll(P[:, 0], -1) * P[:, 1]))
        # area2 > 0: clockwise seen from above (x north, y east), the inside is on the right
        inside_right = area2 > 0
        return solid, inside_right != solid
    if "solid" in w:
        doc.fail(f"{key}.solid", "only for closed walls (open walls use water_side)")
    side = doc.get(w, "water_side", key)
    if side not in ("left", "right"):
        doc.fail(f"{key}.water_side",
                 f"expected 'left' or 'right' (seen from above, facing along the path), got {side!r}")
    return False, side == "right"


def _wall_corners(P: np.ndarray, interior: list[bool], closed: bool, water_right: bool, wname: str) -> list[Corner]:
    """The corners of one wall: its vertices (not the samples inside an arc) where the angle
    between the two walls is at most `CORNER_MAX_ANGLE_DEG`.

    Parameters
    ----------
    P : (V, 2) float64
        Vertices, world frame, m.
    interior : list of bool
        (V,) True for the samples inside an arc.
    """
    corners = []
    n = len(P)
    idx = range(n) if closed else range(1, n - 1)
    for v in idx:
        if interior[v]:
            continue
        prev, nxt = P[(v - 1) % n], P[(v + 1) % n]
        a1, a2 = prev - P[v], nxt - P[v]
        d1, d2 = a1 / np.hypot(*a1), a2 / np.hypot(*a2)
        ang = math.degrees(math.acos(float(np.clip(d1 @ d2, -1.0, 1.0))))
        if ang > CORNER_MAX_ANGLE_DEG:
            continue
        e_in, e_out = P[v] - prev, nxt - P[v]
        turn_right = (e_in[0] * e_out[1] - e_in[1] * e_out[0]) > 0
        concave = turn_right == water_right
        corners.append(Corner(tuple(P[v].tolist()), ang, ang if concave else 360.0 - ang,
                              "concave" if concave else "convex", tuple(d1.tolist()), tuple(d2.tolist()), wname))
    return corners


#: The per-segment columns of `_parse_walls` (lists, one item a segment), in `MsisScene`'s order.
_SEG_COLUMNS = ("p0", "p1", "z_top", "z_bottom", "reflectivity", "diffuse", "wall", "n_water")


def _parse_wall(doc: _Doc, w: dict[str, Any], iw: int, depth: float, segs: dict[str, list[Any]],
                arcs: list[dict[str, Any]]) -> tuple[dict[str, Any], list[Corner]]:
    """One item of ``walls``: its outline, water side, depth range and material.

    Parameters
    ----------
    iw : int
        Index of the wall in ``walls``.
    depth : float
        Water depth, m.
    segs : dict of list
        The scene's segment columns (`_SEG_COLUMNS`); the wall's segments are appended.
    arcs : list of dict
        Truth of the scene's arcs; the wall's arcs are appended.

    Returns
    -------
    wall : dict
        The wall's truth (`MsisScene.walls`).
    corners : list of Corner
    """
    key = f"walls[{iw}]"
    doc.keys(w, key, _WALL_KEYS)
    wname = w.get("name", f"wall{iw}")
    if not isinstance(wname, str):
        doc.fail(f"{key}.name", "expected a string")
    P, interior, closed = _wall_outline(doc, w, key, wname, arcs)
    Q = np.roll(P, -1, axis=0) if closed else P[1:]
    Pa = P if closed else P[:-1]
    seg_len = np.hypot(*(Q - Pa).T)
    if np.any(seg_len < 1e-6):
        k = int(np.argmax(seg_len < 1e-6))
        doc.fail(f"{key}.path_m", f"points {k} and {(k + 1) % len(P)} coincide (zero-length wall)")
    solid, water_right = _water_side(doc, w, key, P, closed)
    z_top = doc.num(w.get("z_top_m", 0.0), f"{key}.z_top_m")
    z_bot = doc.num(w.get("z_bottom_m", depth), f"{key}.z_bottom_m")
    if not z_bot > z_top or z_bot <= 0.0 or z_top >= depth:
        doc.fail(f"{key}.z_bottom_m", f"the wall must span some water: z_top_m={z_top} < z_bottom_m={z_bot}, "
                                      f"with z_bottom_m > 0 and z_top_m < water_depth_m={depth}")
    rdb = doc.num(w.get("reflectivity_db", 0.0), f"{key}.reflectivity_db")
    ddb = math.nan if w.get("diffuse_db") is None else doc.num(w["diffuse_db"], f"{key}.diffuse_db", hi=0.0)
    dseg = (Q - Pa) / seg_len[:, None]
    right = np.stack([-dseg[:, 1], dseg[:, 0]], axis=1)  # starboard of the direction, seen from above
    s0 = len(segs["p0"])
    n_s = len(Pa)
    segs["p0"].extend(Pa)
    segs["p1"].extend(Q)
    segs["n_water"].extend(right if water_right else -right)
    for col, v in (("z_top", z_top), ("z_bottom", z_bot), ("reflectivity", rdb), ("diffuse", ddb), ("wall", iw)):
        segs[col] += [v] * n_s
    wall = {"name": wname, "closed": bool(closed), "solid": bool(solid),
            "water_side": "right" if water_right else "left", "z_top_m": z_top, "z_bottom_m": z_bot,
            "reflectivity_db": rdb, "diffuse_db": None if math.isnan(ddb) else ddb,
            "segments": (s0, s0 + n_s), "n_vertices": int(len(P))}
    return wall, _wall_corners(P, interior, closed, water_right, wname)


def _parse_walls(doc: _Doc, d: dict[str, Any], depth: float
                 ) -> tuple[dict[str, list[Any]], list[dict[str, Any]], list[dict[str, Any]], list[Corner]]:
    """The ``walls`` of a scene document.

    Returns
    -------
    segs : dict of list
        Per segment (`_SEG_COLUMNS`): end points ``p0``, ``p1`` ((2,) m), ``z_top``, ``z_bottom`` (m),
        ``reflectivity``, ``diffuse`` (dB; NaN: the echo model's), ``wall`` (index), ``n_water`` ((2,)
        unit normal into the water).
    walls : list of dict
    arcs : list of dict
    corners : list of Corner
    """
    walls_in = doc.get(d, "walls", "")
    if not isinstance(walls_in, list) or not walls_in:
        doc.fail("walls", "expected a non-empty list of walls")
    segs: dict[str, list[Any]] = {col: [] for col in _SEG_COLUMNS}
    walls: list[dict[str, Any]] = []
    arcs: list[dict[str, Any]] = []
    corners: list[Corner] = []
    for iw, w in enumerate(walls_in):
        wall, wall_corners = _parse_wall(doc, w, iw, depth, segs, arcs)
        walls.append(wall)
        corners.extend(wall_corners)
    return segs, walls, arcs, corners


def _parse_targets(doc: _Doc, d: dict[str, Any], depth: float
                   ) -> tuple[list[np.ndarray], list[float], list[float], list[float], list[float], list[str]]:
    """The ``targets`` of a scene document (vertical cylinders).

    Returns
    -------
    xy, radius, z_top, z_bottom, strength_db, names : list
        Per target: centre ((2,) m), radius (m), depth range (m), echo level at
        `TARGET_REF_RANGE_M` (dB), name.
    """
    targets = d.get("targets", [])
    if not isinstance(targets, list):
        doc.fail("targets", "expected a list")
    txy: list[np.ndarray] = []
    tr: list[float] = []
    tzt: list[float] = []
    tzb: list[float] = []
    tdb: list[float] = []
    tn: list[str] = []
    for it, t in enumerate(targets):
        key = f"targets[{it}]"
        doc.keys(t, key, _TARGET_KEYS)
        txy.append(doc.xy(doc.get(t, "xy_m", key), f"{key}.xy_m"))
        tr.append(doc.num(t.get("radius_m", 0.1), f"{key}.radius_m", lo=0.0, lo_open=True))
        a = doc.num(t.get("z_top_m", 0.0), f"{key}.z_top_m")
        b = doc.num(t.get("z_bottom_m", depth), f"{key}.z_bottom_m")
        if not b > a or b <= 0.0 or a >= depth:
            doc.fail(f"{key}.z_bottom_m", f"the target must span some water: z_top_m={a} < z_bottom_m={b}")
        tzt.append(a)
        tzb.append(b)
        tdb.append(doc.num(doc.get(t, "strength_db", key), f"{key}.strength_db"))
        tn.append(str(t.get("name", f"target{it}")))
    return txy, tr, tzt, tzb, tdb, tn


def _parse_vehicle(doc: _Doc, d: dict[str, Any], depth: float) -> tuple[np.ndarray, float, np.ndarray, float, dict[str, Any]]:
    """The ``vehicle`` of a scene document: the defaults of a simulation in the scene.

    Returns
    -------
    start_x_world_vehicle : (3,) float64
        Start pose ``(x_m, y_m, theta_rad)``.
    sonar_depth_m : float
    x_vehicle_sonar : (3,) float64
        Mounting of the sonar ``(x_m, y_m, theta_rad)``.
    speed_m_s : float
    lawnmower : dict
        ``leg_m``, ``spacing_m`` (m) and ``legs``.
    """
    veh = doc.get(d, "vehicle", "")
    doc.keys(veh, "vehicle", _VEHICLE_KEYS)
    sxy = doc.xy(doc.get(veh, "start_xy_m", "vehicle"), "vehicle.start_xy_m")
    shd = math.radians(doc.num(veh.get("start_heading_deg", 0.0), "vehicle.start_heading_deg"))
    zs = doc.num(doc.get(veh, "sonar_depth_m", "vehicle"), "vehicle.sonar_depth_m", lo=0.0, lo_open=True)
    if zs >= depth:
        doc.fail("vehicle.sonar_depth_m", f"{zs} m is not above the seabed at {depth} m")
    mount = veh.get("x_vehicle_sonar", {"xy_m": [0.0, 0.0], "theta_deg": 0.0})
    doc.keys(mount, "vehicle.x_vehicle_sonar", {"xy_m", "theta_deg"})
    mxy = doc.xy(mount.get("xy_m", [0.0, 0.0]), "vehicle.x_vehicle_sonar.xy_m")
    mth = math.radians(doc.num(mount.get("theta_deg", 0.0), "vehicle.x_vehicle_sonar.theta_deg"))
    speed = doc.num(veh.get("speed_m_s", 0.2), "vehicle.speed_m_s", lo=0.0)
    lm = veh.get("lawnmower", {})
    doc.keys(lm, "vehicle.lawnmower", {"leg_m", "spacing_m", "legs"})
    lawn = {"leg_m": doc.num(lm.get("leg_m", 6.0), "vehicle.lawnmower.leg_m", lo=0.0, lo_open=True),
            "spacing_m": doc.num(lm.get("spacing_m", 2.0), "vehicle.lawnmower.spacing_m", lo=0.0, lo_open=True),
            "legs": int(doc.num(lm.get("legs", 3), "vehicle.lawnmower.legs", lo=1))}
    return np.array([sxy[0], sxy[1], shd]), zs, np.array([mxy[0], mxy[1], mth]), speed, lawn


def scene_from_dict(d: dict[str, Any], source: str = "<scene>") -> MsisScene:
    """Build an `MsisScene` from a parsed ``ulscal.msis_scene/1`` document (schema: jig_models/README.md).

    Raises
    ------
    SceneFormatError
        Naming ``source`` and the offending key (``walls[2].path_m[3]``, ``vehicle.sonar_depth_m``, …).
    """
    doc = _Doc(source)
    name, depth, temp, sal, seabed_db = _parse_water(doc, d)
    segs, walls, arcs, corners = _parse_walls(doc, d, depth)
    txy, tr, tzt, tzb, tdb, tn = _parse_targets(doc, d, depth)
    start, zs, xvs, speed, lawn = _parse_vehicle(doc, d, depth)

    def arr(x: ArrayLike, shape: tuple[int, ...]) -> np.ndarray:
        return np.asarray(x, dtype=np.float64).reshape(shape)

    return MsisScene(
        name=name, description=str(d.get("description", "")), source=str(d.get("source", "")), path=source,
        water_depth_m=depth, temperature_c=temp, salinity_psu=sal, seabed_reflectivity_db=seabed_db,
        seg_p0_world_m=arr(segs["p0"], (-1, 2)), seg_p1_world_m=arr(segs["p1"], (-1, 2)),
        seg_z_top_m=arr(segs["z_top"], (-1,)), seg_z_bottom_m=arr(segs["z_bottom"], (-1,)),
        seg_reflectivity_db=arr(segs["reflectivity"], (-1,)), seg_diffuse_db=arr(segs["diffuse"], (-1,)),
        seg_wall=np.asarray(segs["wall"], dtype=np.int32), seg_n_water_world=arr(segs["n_water"], (-1, 2)),
        walls=tuple(walls), arcs=tuple(arcs),
        tgt_xy_world_m=arr(txy, (-1, 2)), tgt_radius_m=arr(tr, (-1,)), tgt_z_top_m=arr(tzt, (-1,)),
        tgt_z_bottom_m=arr(tzb, (-1,)), tgt_strength_db=arr(tdb, (-1,)), tgt_names=tuple(tn),
        corners=tuple(corners), start_x_world_vehicle=start, sonar_depth_m=zs,
        x_vehicle_sonar=xvs, speed_m_s=speed, lawnmower=lawn)


def list_msis_scenes() -> list[str]:
    """Short names of the built-in MSIS scenes (``jig_models/msis_<name>.json``)."""
    out = []
    for p in sorted(SCENE_DIR.glob("msis_*.json")):
        try:
            if json.loads(p.read_text(encoding="utf-8")).get("schema") == SCENE_SCHEMA:
                out.append(p.stem[len("msis_"):])
        except (OSError, ValueError, AttributeError):
            continue
    return out


def load_msis_scene(name_or_path: StrPath) -> MsisScene:
    """Load a scene by short name (``pool``, ``harbour``, ``basin``, or ``msis_pool``) or from a JSON file.

    Raises
    ------
    SceneFormatError
        No such scene, not JSON, or not following the schema (the message names the file and key).
    """
    s = str(name_or_path)
    p = Path(s)
    if not (p.suffix.lower() == ".json" or p.exists()):
        stem = s if s.startswith("msis_") else f"msis_{s}"
        p = SCENE_DIR / f"{stem}.json"
    if not p.is_file():
        raise SceneFormatError(f"no MSIS scene {s!r}: built-in scenes are {', '.join(list_msis_scenes()) or 'none'}, "
                               "or give the path of a JSON file (schema in jig_models/README.md)")
    return scene_from_dict(read_json_object(p, SceneFormatError, "MSIS scene"), str(p))


# ============================================================================= presets
@dataclass(frozen=True)
class EchoModel:
    """Levels and shapes of what a head records, in display dB (after its TVG; docs/msis_simulator.md).

    Attributes
    ----------
    wall_db : float
        Echo of a wall hit at normal incidence by a sub-ray, dB (the whole beam on a large wall
        gives a few dB less: the vertical beam meets the wall obliquely off its axis).
    specular_width_deg : float
        Width α_s of the specular lobe: ``exp(−(α/α_s)²)`` of the incidence α.
    diffuse_db : float
        Level of the diffuse (Lambert, ``cos²α``) part relative to the specular peak, dB.
    pulse_s : float
        Transmit pulse length, s (an echo lasts ``c·pulse_s/2`` in range).
    noise_db_at_10m : float
        Mean receiver self-noise at 10 m, dB; it follows the TVG: ``+ noise_db_per_decade ·
        log10(r/10 m) + tvg_db_per_m·(r − 10 m)``.
    noise_db_per_decade : float
        Spreading part of the TVG that the self-noise follows, dB a decade of range (20: a
        ``20 log r`` TVG).
    tvg_db_per_m : float
        Absorption part of the TVG, dB/m.
    speckle_k : float
        Shape k of the Gamma-distributed (mean 1) multiplicative speckle of echoes (1: exponential
        power, Rayleigh amplitude, a 5.6 dB spread).
    ringing_db, ringing_m : float
        Transducer ringing: ``ringing_db · (1 − r/ringing_m)`` dB out to ``ringing_m``.
    ringing_speckle_k : float
        Gamma shape of the ringing's beam-to-beam fluctuation.
    surface_db, seabed_db : float
        Peak level of the surface ring and of the seabed return, dB: a flat boundary returns
        ``level · boundary_profile(ρ)`` (vertical pattern × Lambert's ``sin²γ``, peak 1 at the
        ring's range ``ρ* = h / sin γ*``), shadowed beyond the first wall that reaches it.
    multiple_loss_db : float
        Loss per extra round trip of a double/triple bounce (specular part of wall and target echoes).
    n_multiples : int
        Multiples rendered (2 → at 2r and 3r).
    aeration_db : float
        Mean level of an aeration burst (±3 dB from burst to burst), dB.
    aeration_per_turn : float
        Mean number of bursts a 360° turn (Poisson).
    aeration_mean_beams : float
        Mean length of a burst in beams (geometric).
    aeration_range_m, aeration_width_m : (2,) tuple
        Uniform ranges of a burst's centre range and of its radial width, m.
    """

    wall_db: float = 40.0
    specular_width_deg: float = 12.0
    diffuse_db: float = -15.0
    pulse_s: float = 100e-6
    noise_db_at_10m: float = 5.0
    noise_db_per_decade: float = 20.0
    tvg_db_per_m: float = 0.2
    speckle_k: float = 1.0
    ringing_db: float = 40.0
    ringing_m: float = 2.0
    ringing_speckle_k: float = 10.0
    surface_db: float = 20.0
    seabed_db: float = 30.0
    multiple_loss_db: float = 10.0
    n_multiples: int = 2
    aeration_db: float = 15.0
    aeration_per_turn: float = 1.0
    aeration_mean_beams: float = 8.0
    aeration_range_m: tuple[float, float] = (0.8, 5.0)
    aeration_width_m: tuple[float, float] = (0.5, 2.5)

    def noise_mean_db(self, r_m: ArrayLike) -> np.ndarray:
        """Mean receiver self-noise at ranges ``r_m`` (any shape), dB."""
        r = np.maximum(np.asarray(r_m, dtype=np.float64), 1e-3)
        return self.noise_db_at_10m + self.noise_db_per_decade * np.log10(r / 10.0) + self.tvg_db_per_m * (r - 10.0)

    def ringing_db_at(self, r_m: ArrayLike) -> np.ndarray:
        """Ringing level at ranges ``r_m``, dB (−inf beyond ``ringing_m``)."""
        r = np.asarray(r_m, dtype=np.float64)
        with np.errstate(divide="ignore"):
            return np.where(r < self.ringing_m, self.ringing_db * (1.0 - r / self.ringing_m), -np.inf)


@dataclass(frozen=True)
class MsisPreset:
    """A sonar head and its settings.

    Attributes
    ----------
    name, model : str
    range_m : float
        Range setting, m (at the nominal 1500 m/s).
    n_bins : int
        Bins a beam.
    step_units : int
        Head step, 1/16 gradian (16 = 0.9°, 32 = 1.8°).
    step_s : float
        Time from one ping to the next, s.
    bits : int
        4 or 8.
    frequency_hz : float
    beamwidth_h_deg, beamwidth_v_deg : float
        −3 dB beam widths, degrees.
    mounting : str
        ``"upright"`` or ``"inverted"``.
    db_low, db_span : float
        dB mapping of the counts (``db = db_low + count · db_span / (2**bits − 1)``).
    gain : float
        Receiver gain, 0..1 (recorded; the levels of ``echo`` are those at this gain).
    bag_layout : str
        ROS driver layout of the head: ``"miniking_ros"`` or ``"micron_scanline"``.
    echo : EchoModel
    mode : str
        ``"continuous"`` (360° turns) or ``"sector"`` (ping-pong between ``sector_units``).
    sector_units : (2,) tuple of int or None
        Left and right limits of a sector scan, 1/16 gradian (the sector runs from left to right
        in the head's sense of rotation).
    bearing_offset_deg : float
        Bearing of the head's zero in the sonar frame, degrees.
    source : str
        Where the numbers come from.
    """

    name: str
    model: str
    range_m: float
    n_bins: int
    step_units: int
    step_s: float
    bits: int
    frequency_hz: float
    beamwidth_h_deg: float
    beamwidth_v_deg: float
    mounting: str
    db_low: float
    db_span: float
    gain: float
    bag_layout: str
    echo: EchoModel = field(default_factory=EchoModel)
    mode: str = "continuous"
    sector_units: tuple[int, int] | None = None
    bearing_offset_deg: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        def bad(msg: str) -> NoReturn:
            raise MsisSimError(f"preset {self.name!r}: {msg}")
        if not (self.range_m > 0 and math.isfinite(self.range_m)):
            bad(f"range_m={self.range_m} must be > 0")
        if not (isinstance(self.n_bins, (int, np.integer)) and 1 <= self.n_bins <= 8192):
            bad(f"n_bins={self.n_bins} must be an integer in 1..8192")
        if not (isinstance(self.step_units, (int, np.integer)) and 1 <= self.step_units <= GRAD16_PER_TURN // 2):
            bad(f"step_units={self.step_units} must be an integer in 1..3200 (1/16 gradian)")
        if not self.step_s > 0:
            bad(f"step_s={self.step_s} must be > 0")
        if self.bits not in (4, 8):
            bad(f"bits={self.bits} must be 4 or 8")
        if self.mounting not in ("upright", "inverted"):
            bad(f"mounting={self.mounting!r} must be 'upright' or 'inverted'")
        if self.bag_layout not in ("miniking_ros", "micron_scanline"):
            bad(f"bag_layout={self.bag_layout!r} must be 'miniking_ros' or 'micron_scanline'")
        if self.mode not in ("continuous", "sector"):
            bad(f"mode={self.mode!r} must be 'continuous' or 'sector'")
        if self.mode == "sector":
            su = self.sector_units
            if su is None or len(su) != 2 or (int(su[1]) - int(su[0])) % GRAD16_PER_TURN < self.step_units:
                bad(f"a sector scan needs sector_units=(left, right) at least one step apart, got {su!r}")
        if not (0 < self.beamwidth_h_deg < 90 and 0 < self.beamwidth_v_deg < 90):
            bad("beam widths must lie in (0, 90) degrees")
        if not self.db_span > 0:
            bad(f"db_span={self.db_span} must be > 0")
        if not 0.0 <= self.gain <= 1.0:
            bad(f"gain={self.gain} must lie in 0..1")
        if self.step_s < 2.0 * self.range_m / NOMINAL_SOUND_SPEED_M_S:
            bad(f"step_s={self.step_s} s is shorter than the echo time of the range setting")

    @property
    def step_rad(self) -> float:
        return _TWO_PI * self.step_units / GRAD16_PER_TURN

    @property
    def beams_per_turn(self) -> float:
        return GRAD16_PER_TURN / self.step_units

    @property
    def turn_s(self) -> float:
        """Time of a 360° turn (continuous mode), s."""
        return self.beams_per_turn * self.step_s

    @property
    def beamwidth_h_rad(self) -> float:
        return math.radians(self.beamwidth_h_deg)

    @property
    def beamwidth_v_rad(self) -> float:
        return math.radians(self.beamwidth_v_deg)

    @property
    def max_count(self) -> int:
        return (1 << self.bits) - 1

    def ad_interval_units(self, sound_speed_m_s: float = NOMINAL_SOUND_SPEED_M_S) -> int:
        """The head's ADInterval for its range setting (module doc), 640 ns units."""
        return ad_interval_units(self.range_m, self.n_bins, sound_speed_m_s)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["echo"] = asdict(self.echo)
        d["ad_interval_units"] = self.ad_interval_units()
        return d


def ad_interval_units(range_m: float, n_bins: int, sound_speed_m_s: float = NOMINAL_SOUND_SPEED_M_S) -> int:
    """ADInterval a head chooses for a range setting: ``floor(2R/(N c) / 640 ns + ½)``, at least 5
    (`ulscal.msis.seanet.ad_interval_for`, the one rule for the emulator, the capture and the
    simulator)."""
    from ulscal.msis.seanet import ad_interval_for

    return ad_interval_for(range_m, n_bins, sound_speed_m_s)


MSIS_PRESETS: dict[str, MsisPreset] = {
    "micron": MsisPreset(
        name="micron", model="Tritech Micron DST", range_m=13.5, n_bins=600, step_units=16, step_s=0.1, bits=8,
        frequency_hz=700e3, beamwidth_h_deg=3.0, beamwidth_v_deg=35.0, mounting="inverted", db_low=0.0,
        db_span=80.0, gain=0.4, bag_layout="micron_scanline",
        echo=EchoModel(wall_db=40.0, pulse_s=60e-6, noise_db_at_10m=3.0, tvg_db_per_m=0.2, ringing_db=45.0,
                       ringing_m=2.0, surface_db=14.0, seabed_db=18.0, multiple_loss_db=14.0, aeration_db=14.0,
                       aeration_per_turn=2.0),
        source="seed 000 §4.3: 13.5 m, 600 bins (0.0225 m, 30 µs), 0.9° steps, 8-bit, ≈40 s a turn, "
               "mounted inverted; §2.1 ringing out to 2 m; §2.2 TVG ≈0.2 dB/m at 700 kHz"),
    "ictineu": MsisPreset(
        name="ictineu", model="Tritech MiniKing (Ictineu AUV)", range_m=50.0, n_bins=500, step_units=32,
        step_s=0.069, bits=8, frequency_hz=675e3, beamwidth_h_deg=3.0, beamwidth_v_deg=40.0, mounting="upright",
        db_low=0.0, db_span=80.0, gain=0.5, bag_layout="micron_scanline",
        echo=EchoModel(wall_db=42.0, pulse_s=200e-6, noise_db_at_10m=14.0, tvg_db_per_m=0.1, ringing_db=32.0,
                       ringing_m=1.0, surface_db=20.0, seabed_db=28.0, multiple_loss_db=10.0, aeration_db=22.0,
                       aeration_per_turn=1.0),
        source="seed 001: 50 m in 500 bins of 0.1 m, 200 steps (1.8°) in 13.8 s"),
    "miniking": MsisPreset(
        name="miniking", model="Tritech MiniKing", range_m=30.0, n_bins=200, step_units=16, step_s=0.048, bits=8,
        frequency_hz=675e3, beamwidth_h_deg=3.0, beamwidth_v_deg=40.0, mounting="upright", db_low=0.0,
        db_span=80.0, gain=0.5, bag_layout="miniking_ros",
        echo=EchoModel(wall_db=44.0, pulse_s=100e-6, noise_db_at_10m=21.5, noise_db_per_decade=30.0,
                       tvg_db_per_m=0.0, ringing_db=30.0, ringing_m=0.6, surface_db=22.0, seabed_db=30.0,
                       multiple_loss_db=8.0, aeration_db=24.0, aeration_per_turn=1.0),
        source="the real MiniKing bags (../shared/data/real/msis_miniking): 30 m, 200 bins of 0.15 m, 0.9° steps, "
               "≈19 s a turn, 8-bit 0..80 dB; median ≈26 dB, wall 38–45 dB"),
}


def msis_preset(name_or_preset: str | MsisPreset, **overrides: Any) -> MsisPreset:
    """A preset by name (`MSIS_PRESETS`), with fields replaced (``echo`` may be a dict of EchoModel fields).

    Examples
    --------
    >>> msis_preset("miniking", step_units=32).turn_s
    9.6
    """
    if isinstance(name_or_preset, MsisPreset):
        p = name_or_preset
    else:
        try:
            p = MSIS_PRESETS[str(name_or_preset)]
        except KeyError:
            raise MsisSimError(f"unknown MSIS preset {name_or_preset!r}; presets: {', '.join(MSIS_PRESETS)}") from None
    if not overrides:
        return p
    echo = overrides.pop("echo", None)
    known = {f.name for f in fields(MsisPreset)}
    bad = sorted(set(overrides) - known)
    if bad:
        raise MsisSimError(f"unknown preset field(s) {', '.join(bad)}; fields: {', '.join(sorted(known))}")
    if isinstance(echo, dict):
        ek = {f.name for f in fields(EchoModel)}
        if set(echo) - ek:
            raise MsisSimError(f"unknown EchoModel field(s) {', '.join(sorted(set(echo) - ek))}")
        overrides["echo"] = replace(p.echo, **echo)
    elif echo is not None:
        overrides["echo"] = echo
    return replace(p, **overrides)


def head_angle_units(n_beams: int, step_units: int, *, mode: str = "continuous",
                     sector_units: Sequence[int] | None = None) -> np.ndarray:
    """Head angles of ``n_beams`` pings, 1/16 gradian, ``(n_beams,)`` int64 in [0, 6400).

    Continuous: ``(k · step) mod 6400`` from 0. Sector: ping-pong from the left limit to the right
    limit (in the head's sense) and back, turning at the last step that fits in the sector.
    """
    k = np.arange(int(n_beams), dtype=np.int64)
    if mode == "continuous":
        return (k * int(step_units)) % GRAD16_PER_TURN
    su = cast("Sequence[int]", sector_units)    # a sector needs them (None fails here as it always did)
    left, right = int(su[0]), int(su[1])
    m = ((right - left) % GRAD16_PER_TURN) // int(step_units)
    if m < 1:
        raise MsisSimError(f"sector {sector_units} is narrower than one step of {step_units}")
    phase = k % (2 * m)
    pos = np.where(phase <= m, phase, 2 * m - phase)
    units: np.ndarray = (left + pos * int(step_units)) % GRAD16_PER_TURN
    return units


# ============================================================================= effects
@dataclass(frozen=True)
class MsisEffects:
    """Which parts of the echo model are rendered (`simulate_msis`; ``noise_free`` = `none`).

    Attributes
    ----------
    beam_footprint : bool
        Sub-rays across the horizontal and vertical beam; False: a pencil along the axis.
    speckle, receiver_noise, ringing, aeration, multiples, surface, seabed : bool
    """

    beam_footprint: bool = True
    speckle: bool = True
    receiver_noise: bool = True
    ringing: bool = True
    aeration: bool = True
    multiples: bool = True
    surface: bool = True
    seabed: bool = True

    @classmethod
    def none(cls) -> "MsisEffects":
        """Nothing but the geometric echoes of the axis ray (the ``noise_free`` mode)."""
        return cls(**{f.name: False for f in fields(cls)})


# ============================================================================= trajectories
@dataclass(frozen=True)
class Trajectory:
    """A vehicle path of constant-curvature pieces travelled at a constant speed (then at rest).

    Attributes
    ----------
    kind : str
        ``"static"``, ``"line"``, ``"lawnmower"``, ``"circle"``.
    x_world_vehicle0 : (3,) tuple
        Pose at the start, world frame.
    speed_m_s : float
    piece_length_m : tuple of float
        Lengths of the pieces (``inf`` for an endless last piece).
    piece_curvature_1_m : tuple of float
        Curvature of each piece, 1/m (> 0 turns to starboard: θ increases).
    params : dict
        What built it (for the truth file).
    """

    kind: str
    x_world_vehicle0: tuple[float, ...]
    speed_m_s: float
    piece_length_m: tuple[float, ...]
    piece_curvature_1_m: tuple[float, ...]
    params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def static(cls, x_world_vehicle: Iterable[float]) -> "Trajectory":
        return cls("static", tuple(map(float, x_world_vehicle)), 0.0, (math.inf,), (0.0,), {})

    @classmethod
    def line(cls, x_world_vehicle0: Iterable[float], speed_m_s: float) -> "Trajectory":
        """Straight ahead along the start heading."""
        return cls("line", tuple(map(float, x_world_vehicle0)), float(speed_m_s), (math.inf,), (0.0,), {})

    @classmethod
    def circle(cls, x_world_vehicle0: Iterable[float], speed_m_s: float, radius_m: float, *, starboard: bool = True) -> "Trajectory":
        """A constant turn of ``radius_m`` (yaw rate ``±speed/radius``)."""
        k = (1.0 if starboard else -1.0) / float(radius_m)
        return cls("circle", tuple(map(float, x_world_vehicle0)), float(speed_m_s), (math.inf,), (k,),
                   {"radius_m": float(radius_m), "starboard": starboard})

    @classmethod
    def lawnmower(cls, x_world_vehicle0: Iterable[float], speed_m_s: float, *, leg_m: float, spacing_m: float, legs: int,
                  first_turn: str = "starboard") -> "Trajectory":
        """``legs`` straight legs of ``leg_m`` joined by half circles of diameter ``spacing_m``, then at rest."""
        k = 2.0 / float(spacing_m) * (1.0 if first_turn == "starboard" else -1.0)
        lengths: list[float] = []
        curv: list[float] = []
        for i in range(int(legs)):
            lengths.append(float(leg_m))
            curv.append(0.0)
            if i < legs - 1:
                lengths.append(math.pi * spacing_m / 2.0)
                curv.append(k if i % 2 == 0 else -k)
        return cls("lawnmower", tuple(map(float, x_world_vehicle0)), float(speed_m_s), tuple(lengths), tuple(curv),
                   {"leg_m": float(leg_m), "spacing_m": float(spacing_m), "legs": int(legs), "first_turn": first_turn})

    @property
    def length_m(self) -> float:
        return float(sum(self.piece_length_m))

    def _starts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start arc length and start pose of every piece."""
        s = [0.0]
        poses = [np.asarray(self.x_world_vehicle0, dtype=np.float64)]
        for L, k in zip(self.piece_length_m[:-1], self.piece_curvature_1_m[:-1]):
            poses.append(_advance(poses[-1], np.float64(L), k))
            s.append(s[-1] + L)
        return np.asarray(s), np.stack(poses), np.asarray(self.piece_curvature_1_m, dtype=np.float64)

    def _arc(self, tau_s: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        tau = np.asarray(tau_s, dtype=np.float64)
        s = np.clip(self.speed_m_s * tau, 0.0, self.length_m)
        return tau, s

    def pose_at(self, tau_s: ArrayLike) -> np.ndarray:
        """``x_world_vehicle`` at times ``tau_s`` since the start (any shape ``(...)``) → ``(..., 3)``."""
        tau, s = self._arc(tau_s)
        s0, x0, k = self._starts()
        i = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(s0) - 1)
        return _advance(x0[i], s - s0[i], k[i])

    def body_velocity_at(self, tau_s: ArrayLike) -> np.ndarray:
        """``(u_m_s, v_m_s, yaw_rate_rad_s)`` in the vehicle frame at ``tau_s`` → ``(..., 3)``."""
        tau, s = self._arc(tau_s)
        s0, _, k = self._starts()
        i = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(s0) - 1)
        moving = (s < self.length_m) & (self.speed_m_s > 0)
        u = np.where(moving, self.speed_m_s, 0.0)
        return np.stack([u, np.zeros_like(u), k[i] * u], axis=-1)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "x_world_vehicle0": list(self.x_world_vehicle0), "speed_m_s": self.speed_m_s,
                "length_m": self.length_m, **self.params}


def _advance(x0: ArrayLike, ds: ArrayLike, k: ArrayLike) -> np.ndarray:
    """Pose after an arc length ``ds`` of curvature ``k`` from pose ``x0`` (broadcast, (..., 3))."""
    x0 = np.asarray(x0, dtype=np.float64)
    ds = np.asarray(ds, dtype=np.float64)
    k = np.asarray(k, dtype=np.float64)
    dth = k * ds
    along = ds * np.sinc(dth / np.pi)                                  # sin(dθ)/k
    lateral = ds * (dth / 2.0) * np.sinc(dth / (2.0 * np.pi)) ** 2    # (1 − cos dθ)/k
    th0 = x0[..., 2]
    c, s = np.cos(th0), np.sin(th0)
    return np.stack([x0[..., 0] + along * c - lateral * s, x0[..., 1] + along * s + lateral * c,
                     wrap_angle(th0 + dth)], axis=-1)


def trajectory_from_name(kind: str, scene: MsisScene, *, speed_m_s: float | None = None,
                         x_world_vehicle0: ArrayLike | None = None) -> Trajectory:
    """The scene's default trajectory of a kind, from its start pose (or ``x_world_vehicle0``):
    ``static``; ``line`` (straight ahead); ``lawnmower`` (the scene's ``vehicle.lawnmower``, first turn
    to starboard); ``circle`` (a starboard turn of radius ``lawnmower.spacing_m``)."""
    x0 = scene.start_x_world_vehicle if x_world_vehicle0 is None else np.asarray(x_world_vehicle0, dtype=np.float64)
    v = scene.speed_m_s if speed_m_s is None else float(speed_m_s)
    if v < 0 or not math.isfinite(v):
        raise MsisSimError(f"speed_m_s={v} must be ≥ 0")
    if kind == "static":
        return Trajectory.static(x0)
    if kind == "line":
        return Trajectory.line(x0, v)
    if kind == "lawnmower":
        return Trajectory.lawnmower(x0, v, **scene.lawnmower)
    if kind == "circle":
        return Trajectory.circle(x0, v, scene.lawnmower["spacing_m"])
    raise MsisSimError(f"unknown trajectory {kind!r}: static, line, lawnmower or circle")


# ============================================================================= dead reckoning
@dataclass(frozen=True)
class DeadReckoningNoise:
    """Noise of the dead-reckoning sensors: a DVL (body velocities) and a compass, sampled together.

    Attributes
    ----------
    rate_hz : float
        Sample rate, Hz.
    dvl_sigma_m_s : float
        White noise of each body velocity sample, m/s.
    dvl_bias_m_s : (2,) tuple
        Constant bias of (u, v), m/s (a scale/misalignment error of the DVL, in effect).
    compass_sigma_deg, compass_bias_deg : float
        White noise and constant bias of the heading, degrees.
    """

    rate_hz: float = 5.0
    dvl_sigma_m_s: float = 0.02
    dvl_bias_m_s: tuple[float, float] = (0.004, -0.003)
    compass_sigma_deg: float = 0.5
    compass_bias_deg: float = 1.0

    @classmethod
    def zero(cls, rate_hz: float = 5.0) -> "DeadReckoningNoise":
        return cls(rate_hz, 0.0, (0.0, 0.0), 0.0, 0.0)

    def predicted_drift_m(self, speed_m_s: float, duration_s: float) -> float:
        """Bias-driven position error after ``duration_s`` on a straight line, m:
        ``t · |R(β)(v + b) − v|`` with β the compass bias, b the DVL bias, v = (speed, 0)."""
        b = math.radians(self.compass_bias_deg)
        u, w = speed_m_s + self.dvl_bias_m_s[0], self.dvl_bias_m_s[1]
        ex = math.cos(b) * u - math.sin(b) * w - speed_m_s
        ey = math.sin(b) * u + math.cos(b) * w
        return duration_s * math.hypot(ex, ey)

    def random_walk_sigma_m(self, duration_s: float) -> float:
        """1-σ per axis of the random part of the position error after ``duration_s``, m
        (``σ_v · sqrt(t · dt)``; the compass noise adds ``v σ_ψ sqrt(t dt)``, smaller)."""
        return self.dvl_sigma_m_s * math.sqrt(max(duration_s, 0.0) / self.rate_hz)


def dead_reckoning(trajectory: Trajectory, t0_s: float, t_end_s: float, noise: DeadReckoningNoise,
                   rng: np.random.Generator) -> tuple[Poses, dict[str, Any]]:
    """Dead reckoning from simulated DVL + compass samples over ``[t0_s, t_end_s]``.

    The samples are at ``t0 + i/rate`` (the last at or after ``t_end_s``); the DVL's body
    velocities and the compass heading carry white noise and a constant bias; the position is the
    trapezoidal integral of ``R(ψ̂) v̂`` from the true start pose, the heading is the compass's.

    Returns
    -------
    poses : Poses
        Dead-reckoned ``x_world_vehicle`` with a covariance (random walk of the velocity noise in x
        and y, the compass variance in θ; the biases are not in it).
    log : dict
        The sensor samples: ``time_s``, ``u_m_s``, ``v_m_s``, ``heading_rad`` (measured).
    """
    dt = 1.0 / noise.rate_hz
    n = int(math.ceil((t_end_s - t0_s) / dt - 1e-9)) + 1
    t = t0_s + dt * np.arange(max(n, 2))
    truth = trajectory.pose_at(t - t0_s)
    vel = trajectory.body_velocity_at(t - t0_s)
    m = t.size
    v_meas = vel[:, :2] + np.asarray(noise.dvl_bias_m_s) + noise.dvl_sigma_m_s * rng.standard_normal((m, 2))
    psi = wrap_angle(truth[:, 2] + math.radians(noise.compass_bias_deg)
                     + math.radians(noise.compass_sigma_deg) * rng.standard_normal(m))
    c, s = np.cos(psi), np.sin(psi)
    vw = np.stack([c * v_meas[:, 0] - s * v_meas[:, 1], s * v_meas[:, 0] + c * v_meas[:, 1]], axis=1)
    xy = truth[0, :2] + np.concatenate([np.zeros((1, 2)), np.cumsum(0.5 * (vw[1:] + vw[:-1]) * dt, axis=0)])
    cov = np.zeros((m, 3, 3))
    cov[:, 0, 0] = cov[:, 1, 1] = noise.dvl_sigma_m_s ** 2 * dt * (t - t0_s)
    cov[:, 2, 2] = math.radians(noise.compass_sigma_deg) ** 2
    poses = Poses(t, np.column_stack([xy, psi]), cov)
    return poses, {"time_s": t, "u_m_s": v_meas[:, 0], "v_m_s": v_meas[:, 1], "heading_rad": psi}


# ============================================================================= physics helpers
def _diffuse_fraction(echo: EchoModel, diffuse_db: ArrayLike | None = None) -> np.ndarray:
    """``d = 10^(diffuse_db/10)``: the wall's own level where given (not NaN), else the echo model's."""
    if diffuse_db is None:
        return np.asarray(10.0 ** (echo.diffuse_db / 10.0))
    x = np.asarray(diffuse_db, dtype=np.float64)
    d: np.ndarray = 10.0 ** (np.where(np.isnan(x), echo.diffuse_db, x) / 10.0)
    return d


def wall_gain(incidence_rad: ArrayLike, echo: EchoModel, diffuse_db: ArrayLike | None = None) -> np.ndarray:
    """Echo gain of a wall hit at incidence α (rad from its normal), linear power (1 at α = 0):
    ``(1 − d) exp(−(α/α_s)²) + d cos²α`` with ``d = 10^(diffuse_db/10)`` — the wall's own
    ``diffuse_db`` (broadcast with α; NaN: the echo model's) or ``echo.diffuse_db``."""
    a = np.asarray(incidence_rad, dtype=np.float64)
    d = _diffuse_fraction(echo, diffuse_db)
    g: np.ndarray = (1.0 - d) * np.exp(-(a / math.radians(echo.specular_width_deg)) ** 2) + d * np.cos(a) ** 2
    return g


def _two_way_pattern(x_rad: ArrayLike, width_rad: float) -> np.ndarray:
    """Two-way power pattern of a Gaussian beam with −3 dB one-way full width ``width_rad``."""
    w: np.ndarray = 10.0 ** (-0.6 * (2.0 * np.asarray(x_rad) / width_rad) ** 2)
    return w


@dataclass(frozen=True)
class _SubRays:
    phi: np.ndarray       # (J,) horizontal offsets from the axis, rad
    w_h: np.ndarray       # (J,) normalised two-way weights
    el: np.ndarray        # (M,) slice centre elevations (absolute, tilt included), rad
    el_lo: np.ndarray     # (M,) slice edges, rad
    el_hi: np.ndarray
    w_v: np.ndarray       # (M,) normalised two-way weights
    tilt: float
    bw_v: float           # vertical −3 dB beam width, rad

    @property
    def el_near(self) -> np.ndarray:
        """|elevation| of the slice nearest to horizontal (0 if it straddles 0)."""
        straddle = (self.el_lo <= 0) & (self.el_hi >= 0)
        return np.where(straddle, 0.0, np.minimum(np.abs(self.el_lo), np.abs(self.el_hi)))

    @property
    def el_far(self) -> np.ndarray:
        far: np.ndarray = np.maximum(np.abs(self.el_lo), np.abs(self.el_hi))
        return far


def _subrays(preset: MsisPreset, tilt_rad: float, n_h: int, n_v: int, footprint: bool) -> _SubRays:
    if not footprint:
        one = np.ones(1)
        t = np.full(1, tilt_rad)
        return _SubRays(np.zeros(1), one, t, t, t, one, tilt_rad, preset.beamwidth_v_rad)
    if n_h < 1 or n_v < 1 or n_h % 2 == 0 or n_v % 2 == 0:
        raise MsisSimError(f"sub-ray counts must be odd and ≥ 1, got {n_h} × {n_v}")
    bh, bv = preset.beamwidth_h_rad, preset.beamwidth_v_rad
    phi = np.linspace(-bh, bh, n_h) if n_h > 1 else np.zeros(1)
    w_h = _two_way_pattern(phi, bh)
    rel = np.linspace(-bv, bv, n_v) if n_v > 1 else np.zeros(1)
    half = (bv / (n_v - 1)) if n_v > 1 else 0.0
    el = tilt_rad + rel
    if np.any(np.abs(el) + half >= math.pi / 2):
        raise MsisSimError("the vertical beam (tilt ± width) reaches the vertical; lower the tilt")
    w_v = _two_way_pattern(rel, bv)
    return _SubRays(phi, w_h / w_h.sum(), el, el - half, el + half, w_v / w_v.sum(), tilt_rad, bv)


def _ray_segment(o: np.ndarray, dx: np.ndarray, dy: np.ndarray, p0: np.ndarray, p1: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal distances along rays to segments (renderer: cross products).

    o (n, 2); dx, dy (n, J) ray directions; p0, p1 (S, 2) → t (n, J, S) (inf: no hit), |cos| of
    the horizontal incidence (n, J, S).
    """
    ex, ey = (p1 - p0).T
    elen = np.hypot(ex, ey)
    wx = (p0[:, 0][None, :] - o[:, 0][:, None])[:, None, :]
    wy = (p0[:, 1][None, :] - o[:, 1][:, None])[:, None, :]
    dxx, dyy = dx[..., None], dy[..., None]
    den = dxx * ey - dyy * ex
    ok = np.abs(den) > 1e-12 * elen
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (wx * ey - wy * ex) / den
        u = (wx * dyy - wy * dxx) / den
    ok &= (t > _T_MIN_M) & (u >= 0.0) & (u <= 1.0)
    return np.where(ok, t, np.inf), np.abs(den) / elen


def _ray_circle(o: np.ndarray, dx: np.ndarray, dy: np.ndarray, c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Entry distance along rays to circles (renderer): o (n,2), dx, dy (n,J), c (T,2), r (T,) → (n,J,T)."""
    ox = (o[:, 0][:, None] - c[:, 0][None, :])[:, None, :]
    oy = (o[:, 1][:, None] - c[:, 1][None, :])[:, None, :]
    b = dx[..., None] * ox + dy[..., None] * oy
    cc = ox ** 2 + oy ** 2 - r ** 2
    disc = b * b - cc
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    ok = (disc >= 0) & (cc > 0) & (t > _T_MIN_M)
    return np.where(ok, t, np.inf)


def axis_first_return(scene: MsisScene, x_world_sonar: ArrayLike, bearing_rad: ArrayLike, *, sonar_depth_m: float, tilt_rad: float = 0.0,
                      max_range_m: float = math.inf, echo: EchoModel | None = None) -> dict[str, Any]:
    """The geometric first return along each beam's axis (ground truth; its own code path).

    For every beam, the axis ray from the sonar at world azimuth ``θ_world_sonar + bearing`` and
    elevation ``tilt`` is intersected with every wall segment (2×2 solve ``[d, −e][t, u]ᵀ = p0 − o``)
    and every target circle (perpendicular foot), keeping hits whose depth ``z_sonar + t tan(tilt)``
    lies on the wall or target inside the water; the nearest is the first return.

    Parameters
    ----------
    scene : MsisScene
    x_world_sonar : (N, 3) float
        Sonar poses, world frame.
    bearing_rad : (N,) float
        Beam bearings in the sonar frame (clockwise from above).
    sonar_depth_m : float
    tilt_rad : float
        Depression of the beam axis, rad.
    max_range_m : float
        Slant ranges at or beyond this are no return (NaN): the N bins' span.
    echo : EchoModel, optional
        To give the noise-free echo level of each hit (``echo_db``).

    Returns
    -------
    dict of (N,) arrays
        ``range_m`` (slant, NaN if none), ``incidence_rad`` (from the wall normal; 0 for a target),
        ``kind`` (int8: 0 none, 1 wall, 2 target), ``index`` (segment or target index, −1),
        ``xy_world_m`` (N, 2) hit point, ``echo_db`` (if ``echo``; NaN if none).
    """
    xs = np.asarray(x_world_sonar, dtype=np.float64).reshape(-1, 3)
    az = xs[:, 2] + np.asarray(bearing_rad, dtype=np.float64).reshape(-1)
    n = xs.shape[0]
    tan_t, cos_t = math.tan(tilt_rad), math.cos(tilt_rad)
    best_t = np.full(n, np.inf)
    kind = np.zeros(n, np.int8)
    index = np.full(n, -1, np.int64)
    inc = np.full(n, np.nan)
    p0 = scene.seg_p0_world_m
    e = scene.seg_p1_world_m - p0
    lo, hi = scene.seg_z_range_m()
    seg_heading = np.arctan2(e[:, 1], e[:, 0])
    elen = np.hypot(e[:, 0], e[:, 1])
    step = max(1, 200_000 // max(1, scene.n_segments))
    for a in range(0, n, step):
        sl = slice(a, min(n, a + step))
        d = np.stack([np.cos(az[sl]), np.sin(az[sl])], axis=-1)                       # (b, 2)
        b = d.shape[0]
        A = np.empty((b, scene.n_segments, 2, 2))
        A[..., 0, 0] = d[:, None, 0]
        A[..., 1, 0] = d[:, None, 1]
        A[..., 0, 1] = -e[None, :, 0]
        A[..., 1, 1] = -e[None, :, 1]
        det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
        sing = np.abs(det) <= 1e-12 * elen[None, :]
        A[sing] = np.eye(2)
        rhs = p0[None, :, :] - xs[sl, None, :2]
        sol = np.linalg.solve(A, rhs[..., None])[..., 0]
        t, u = sol[..., 0], sol[..., 1]
        z = sonar_depth_m + t * tan_t
        ok = ~sing & (t > _T_MIN_M) & (u >= 0.0) & (u <= 1.0) & (z >= lo[None, :]) & (z <= hi[None, :])
        tt = np.where(ok, t, np.inf)
        j = np.argmin(tt, axis=1)
        tj = tt[np.arange(b), j]
        hit = np.isfinite(tj)
        best_t[sl] = np.where(hit, tj, np.inf)
        kind[sl] = np.where(hit, 1, 0)
        index[sl] = np.where(hit, j, -1)
        cos_h = np.abs(np.sin(az[sl] - seg_heading[j]))
        inc[sl] = np.where(hit, np.arccos(np.clip(cos_h * cos_t, 0.0, 1.0)), np.nan)
    if scene.n_targets:
        c = scene.tgt_xy_world_m
        r = scene.tgt_radius_m
        tlo, thi = scene.tgt_z_range_m()
        d = np.stack([np.cos(az), np.sin(az)], axis=-1)
        v = c[None, :, :] - xs[:, None, :2]                                          # (N, T, 2)
        along = np.einsum("ntk,nk->nt", v, d)
        perp = np.abs(v[..., 0] * d[:, None, 1] - v[..., 1] * d[:, None, 0])
        outside = np.hypot(v[..., 0], v[..., 1]) > r[None, :]
        with np.errstate(invalid="ignore"):
            t = along - np.sqrt(np.maximum(r[None, :] ** 2 - perp ** 2, 0.0))
        z = sonar_depth_m + t * tan_t
        ok = outside & (perp <= r[None, :]) & (t > _T_MIN_M) & (z >= tlo[None, :]) & (z <= thi[None, :])
        tt = np.where(ok, t, np.inf)
        j = np.argmin(tt, axis=1)
        tj = tt[np.arange(n), j]
        closer = tj <= best_t  # a target at the same distance as a wall wins (as in the renderer)
        best_t = np.where(closer, tj, best_t)
        kind = np.where(closer & np.isfinite(tj), 2, kind).astype(np.int8)
        index = np.where(closer & np.isfinite(tj), j, index)
        inc = np.where(closer & np.isfinite(tj), 0.0, inc)
    rng_m = best_t / cos_t
    none = ~np.isfinite(rng_m) | (rng_m >= max_range_m)
    rng_m = np.where(none, np.nan, rng_m)
    kind = np.where(none, 0, kind).astype(np.int8)
    index = np.where(none, -1, index)
    inc = np.where(none, np.nan, inc)
    t_h = np.where(none, np.nan, best_t)
    xy = xs[:, :2] + t_h[:, None] * np.stack([np.cos(az), np.sin(az)], axis=-1)
    out = {"range_m": rng_m, "incidence_rad": inc, "kind": kind, "index": index, "xy_world_m": xy}
    if echo is not None:
        lvl = np.full(n, np.nan)
        w = kind == 1
        if np.any(w):
            g = wall_gain(inc[w], echo, scene.seg_diffuse_db[index[w]])
            with np.errstate(divide="ignore"):
                lvl[w] = echo.wall_db + scene.seg_reflectivity_db[index[w]] + 10.0 * np.log10(g)
        tg = kind == 2
        if np.any(tg):
            lvl[tg] = scene.tgt_strength_db[index[tg]] - 20.0 * np.log10(rng_m[tg] / TARGET_REF_RANGE_M)
        out["echo_db"] = lvl
    return out


# ============================================================================= renderer
@dataclass(frozen=True)
class _Bins:
    n: int
    c_m_s: float
    tau_s: float

    @property
    def dr_m(self) -> float:
        return 0.5 * self.c_m_s * self.tau_s

    def index(self, rho_m: ArrayLike) -> np.ndarray:
        """Bin of an echo arriving from slant range ρ: ``floor(2ρ / (c τ))``."""
        with np.errstate(invalid="ignore", over="ignore"):
            i: np.ndarray = np.floor(2.0 * np.asarray(rho_m) / (self.c_m_s * self.tau_s))
            return i


def _deposit(n_beams: int, bins: _Bins, beam: np.ndarray, rho0: np.ndarray, rho1: np.ndarray,
             power: np.ndarray) -> np.ndarray:
    """Echo envelopes → bin powers (n_beams, N): each echo lifts every bin its interval
    [rho0, rho1] (slant, m) overlaps by ``power`` (peak hold of a boxcar); echoes add."""
    N = bins.n
    out = np.zeros((n_beams, N + 1))
    if beam.size == 0:
        return out[:, :N]
    i0 = bins.index(rho0)
    i1 = bins.index(rho1)
    keep = (i0 < N) & (power > 0) & np.isfinite(i0)
    beam, i0, i1, power = beam[keep], i0[keep].astype(np.int64), i1[keep], power[keep]
    i1 = np.minimum(np.nan_to_num(i1, nan=N - 1, posinf=N - 1), N - 1).astype(np.int64)
    i1 = np.maximum(i1, i0)
    flat = np.bincount(beam * (N + 1) + i0, weights=power, minlength=n_beams * (N + 1))
    flat -= np.bincount(beam * (N + 1) + i1 + 1, weights=power, minlength=n_beams * (N + 1))
    out = np.cumsum(flat.reshape(n_beams, N + 1), axis=1)
    return np.maximum(out[:, :N], 0.0)


def boundary_profile(r_m: ArrayLike, height_m: float, tilt_rad: float, beamwidth_v_rad: float) -> np.ndarray:
    """Shape of a flat boundary's backscatter (surface or seabed) along a beam, linear, peak 1.

    A boundary ``height_m`` above or below the sonar is met at slant range ρ under the grazing
    angle γ = asin(h/ρ); it returns ``b_v(±γ − tilt) · sin²γ`` (two-way vertical pattern ×
    Lambert), normalised to 1 at its maximum over γ (the *ring*, at ρ* = h / sin γ*).

    Parameters
    ----------
    r_m : (B,) float
        Slant ranges, m.
    height_m : float
        Signed depth of the boundary below the sonar, m (< 0: the surface above).

    Returns
    -------
    (B,) float64
        0 where ρ ≤ |h| (the boundary is out of reach).
    """
    r = np.asarray(r_m, dtype=np.float64)
    h = abs(float(height_m))
    sgn = 1.0 if height_m > 0 else -1.0
    g = np.linspace(1e-4, math.pi / 2 - 1e-4, 4001)
    ref = np.max(_two_way_pattern(sgn * g - tilt_rad, beamwidth_v_rad) * np.sin(g) ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        gam = np.arcsin(np.clip(h / r, 0.0, 1.0))
    val = _two_way_pattern(sgn * gam - tilt_rad, beamwidth_v_rad) * np.sin(gam) ** 2 / ref
    return np.where(r > h, val, 0.0)


class _Echoes:
    """Echo envelopes gathered for `_deposit`: per echo its beam, slant range interval and power."""

    def __init__(self) -> None:
        self.beam: list[np.ndarray] = []
        self.r0: list[np.ndarray] = []
        self.r1: list[np.ndarray] = []
        self.p: list[np.ndarray] = []

    def add(self, k: ArrayLike, r0: ArrayLike, r1: ArrayLike, p: ArrayLike) -> None:
        """Add echoes: beam indices ``k``, slant ranges ``r0`` to ``r1`` (m), linear powers ``p`` (any equal shapes)."""
        self.beam.append(np.asarray(k, dtype=np.int64).ravel())
        self.r0.append(np.asarray(r0, dtype=np.float64).ravel())
        self.r1.append(np.asarray(r1, dtype=np.float64).ravel())
        self.p.append(np.asarray(p, dtype=np.float64).ravel())

    def add_multiples(self, k: np.ndarray, rho0: np.ndarray, rho1: np.ndarray, L_p: float, p: np.ndarray,
                      echo: EchoModel) -> None:
        """The double, triple, … bounces of echoes of power ``p`` over ``[rho0, rho1]`` (m): at ``q·rho``,
        lengthened by the pulse ``L_p`` (m), ``multiple_loss_db`` weaker per extra round trip."""
        for q in range(2, 2 + echo.n_multiples):
            self.add(k, q * rho0, q * rho1 + L_p, p * 10.0 ** (-(q - 1) * echo.multiple_loss_db / 10.0))

    def deposit(self, n_beams: int, bins: _Bins) -> np.ndarray:
        """Bin powers (n_beams, N) of all the echoes, in the order they were added (`_deposit`)."""
        if not self.beam:
            return np.zeros((n_beams, bins.n))
        return _deposit(n_beams, bins, np.concatenate(self.beam), np.concatenate(self.r0), np.concatenate(self.r1),
                        np.concatenate(self.p))


def _within_depth(t: np.ndarray, zs: float, tan_e: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Per elevation slice, the horizontal distances ``t`` (n, J, K) of the hits on the K objects
    that span the depth the slice reaches there (``lo``..``hi`` (K,), m; slices ``tan_e`` (M,), sonar
    at depth ``zs``), inf elsewhere: (n, J, M, K)."""
    with np.errstate(invalid="ignore"):  # inf · tan(0) for rays that hit nothing
        z = zs + t[:, :, None, :] * tan_e[None, None, :, None]
        return np.where((z >= lo) & (z <= hi), t[:, :, None, :], np.inf)


def _wall_hits(scene: MsisScene, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, zs: float, tan_e: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest wall along every sub-ray: horizontal hits, then per elevation slice the nearest
    wall that spans the depth the slice reaches there.

    Parameters
    ----------
    o : (n, 2) float
        Sonar positions, world frame, m.
    dx, dy : (n, J) float
        Horizontal directions of the sub-rays.
    tan_e : (M,) float
        Tangent of the slice elevations.

    Returns
    -------
    t_h, cos_h : (n, J, S) float64
        Horizontal distance to every segment (inf: no hit), m, and |cos| of the horizontal incidence.
    s_idx : (n, J, M) int64
        Segment of the nearest wall per slice.
    t_wall : (n, J, M) float64
        Its horizontal distance, m (inf: none).
    """
    t_h, cos_h = _ray_segment(o, dx, dy, scene.seg_p0_world_m, scene.seg_p1_world_m)      # (n, J, S)
    tw_all = _within_depth(t_h, zs, tan_e, *scene.seg_z_range_m())                           # (n, J, M, S)
    s_idx = np.argmin(tw_all, axis=-1)                                                      # (n, J, M)
    t_wall = np.take_along_axis(tw_all, s_idx[..., None], axis=-1)[..., 0]
    return t_h, cos_h, s_idx, t_wall


def _target_occluders(scene: MsisScene, o: np.ndarray, dx: np.ndarray, dy: np.ndarray, zs: float, tan_e: np.ndarray,
                      M: int) -> tuple[np.ndarray, np.ndarray]:
    """Targets along every sub-ray: entry distances, and the nearest target per elevation slice
    (``o``, ``dx``, ``dy``, ``tan_e``: as `_wall_hits`).

    Returns
    -------
    t_c : (n, J, T) float64
        Horizontal entry distance into every target's circle, m (inf: missed).
    t_occ : (n, J, M) float64
        Nearest target that spans the slice's depth there, m (inf: none).
    """
    n, J = dx.shape
    if not scene.n_targets:
        return np.full((n, J, 0), np.inf), np.full((n, J, M), np.inf)
    t_c = _ray_circle(o, dx, dy, scene.tgt_xy_world_m, scene.tgt_radius_m)              # (n, J, T)
    t_occ = _within_depth(t_c, zs, tan_e, *scene.tgt_z_range_m()).min(axis=-1)              # (n, J, M)
    return t_c, t_occ


def _add_wall_echoes(out: _Echoes, scene: MsisScene, sub: _SubRays, echo: EchoModel, eff: MsisEffects,
                     walls: tuple[np.ndarray, np.ndarray, np.ndarray], wall_first: np.ndarray, L_p: float,
                     W: float) -> None:
    """The echoes of the sub-rays whose first hit is a wall (and their multiples).

    Parameters
    ----------
    walls : tuple
        ``(s_idx, t_wall, cos_h)`` of `_wall_hits`.
    wall_first : (n, J, M) bool
        Sub-ray slices whose first hit is a wall.
    L_p : float
        Range length of the pulse, m.
    W : float
        Range length (pulse + bin, m) beyond which a slice's echo is spread thinner.
    """
    s_idx, t_wall, cos_h = walls
    kk, jj, mm = np.nonzero(wall_first)
    if not kk.size:
        return
    si = s_idx[kk, jj, mm]
    th = t_wall[kk, jj, mm]
    c3 = np.clip(cos_h[kk, jj, si] * np.cos(sub.el)[mm], 0.0, 1.0)
    alpha = np.arccos(c3)
    lvl = 10.0 ** ((echo.wall_db + scene.seg_reflectivity_db[si]) / 10.0)
    rho0 = th / np.cos(sub.el_near[mm])
    rho1 = th / np.cos(sub.el_far[mm])
    tail = rho1 - rho0
    dil = np.where(tail > W, W / np.maximum(tail, 1e-300), 1.0)
    w = sub.w_h[jj] * sub.w_v[mm] * lvl * dil
    out.add(kk, rho0, rho1 + L_p, w * wall_gain(alpha, echo, scene.seg_diffuse_db[si]))
    if eff.multiples and echo.n_multiples > 0:
        d = _diffuse_fraction(echo, scene.seg_diffuse_db[si])
        spec = w * (1.0 - d) * np.exp(-(alpha / math.radians(echo.specular_width_deg)) ** 2)
        out.add_multiples(kk, rho0, rho1, L_p, spec, echo)


def _add_target_echoes(out: _Echoes, scene: MsisScene, zs: float, sub: _SubRays, echo: EchoModel,
                       eff: MsisEffects, t_c: np.ndarray, t_first: np.ndarray, L_p: float) -> None:
    """The echo of the nearest visible target along each horizontal sub-ray (and its multiples).

    Parameters
    ----------
    t_c : (n, J, T) float
        Horizontal entry distances into the targets (`_target_occluders`), m.
    t_first : (n, J, M) float
        Horizontal distance of the first hit per slice, m: a target behind it is hidden.
    L_p : float
        Range length of the pulse, m.
    """
    M = sub.el.size
    tlo, thi = scene.tgt_z_range_m()
    e_min, e_max = float(sub.el_lo.min()), float(sub.el_hi.max())   # the pencil: both the tilt
    with np.errstate(invalid="ignore"):
        za = zs + t_c * math.tan(e_min)
        zb = zs + t_c * math.tan(e_max)
        olo = np.maximum(tlo, za)
        ohi = np.minimum(thi, zb)
        overlap = np.isfinite(t_c) & (olo <= ohi)
        zstar = np.clip(zs + t_c * math.tan(sub.tilt), olo, ohi)
        estar = np.arctan2(zstar - zs, t_c)                                             # (n, J, T)
    mstar = np.argmin(np.abs(estar[..., None] - sub.el), axis=-1) if M > 1 else np.zeros(estar.shape, np.int64)
    tf = np.take_along_axis(t_first, mstar.astype(np.int64), axis=2)                  # first hit at e*
    visible = overlap & (tf >= t_c - 1e-9)
    tv = np.where(visible, t_c, np.inf)
    ti = np.argmin(tv, axis=-1)                                                         # (n, J)
    tt = np.take_along_axis(tv, ti[..., None], axis=-1)[..., 0]
    kk, jj = np.nonzero(np.isfinite(tt))
    if not kk.size:
        return
    tix = ti[kk, jj]
    es = estar[kk, jj, tix]
    rho = tt[kk, jj] / np.cos(es)
    pat = _two_way_pattern(es - sub.tilt, sub.bw_v) if eff.beam_footprint else 1.0
    lvl_db = scene.tgt_strength_db[tix] - 20.0 * np.log10(rho / TARGET_REF_RANGE_M)
    p = sub.w_h[jj] * pat * 10.0 ** (lvl_db / 10.0)
    out.add(kk, rho, rho + L_p, p)
    if eff.multiples and echo.n_multiples > 0:
        out.add_multiples(kk, rho, rho, L_p, p, echo)


def _boundary_powers(scene: MsisScene, zs: float, sub: _SubRays, bins: _Bins, echo: EchoModel, eff: MsisEffects,
                     t_h: np.ndarray, t_first: np.ndarray) -> np.ndarray | None:
    """Bin powers of the surface and the seabed: analytic profiles, shadowed beyond the first wall
    that reaches the boundary along each horizontal sub-ray and where a nearer obstacle blocks
    that elevation.

    Parameters
    ----------
    t_h : (n, J, S) float
        Horizontal distances to the segments (`_wall_hits`), m.
    t_first : (n, J, M) float
        Horizontal distance of the first hit per slice, m.

    Returns
    -------
    (n, N) float64 or None
        Linear powers; None if neither boundary is rendered or within reach.
    """
    n, J = t_first.shape[:2]
    M = sub.el.size
    D = scene.water_depth_m
    r_bin = (np.arange(bins.n) + 0.5) * bins.dr_m
    P_bnd = None
    for on, is_bed in ((eff.surface, False), (eff.seabed, True)):
        if not on:
            continue
        H = (D - zs) if is_bed else -zs
        prof = boundary_profile(r_bin, H, sub.tilt, sub.bw_v)                                # (B,)
        if not prof.any():
            continue
        level = (echo.seabed_db + scene.seabed_reflectivity_db) if is_bed else echo.surface_db
        touch = (scene.seg_z_bottom_m >= D - 1e-6) if is_bed else (scene.seg_z_top_m <= 1e-6)
        h_clip = np.where(touch, t_h, np.inf).min(axis=-1) if touch.any() else np.full((n, J), np.inf)
        with np.errstate(invalid="ignore"):
            h_bin = np.sqrt(np.maximum(r_bin ** 2 - H ** 2, 0.0))                            # horizontal distance
            e_bin = np.arcsin(np.clip(H / np.maximum(r_bin, 1e-9), -1.0, 1.0))               # elevation (down +)
        m_bin = np.argmin(np.abs(e_bin[:, None] - sub.el[None, :]), axis=1)                  # (B,)
        reach = h_bin[None, None, :] < h_clip[:, :, None]                                    # (n, J, B)
        if M > 1:
            reach &= t_first[:, :, m_bin] >= h_bin[None, None, :]
        pw = np.einsum("j,njb->nb", sub.w_h, reach.astype(np.float64)) * (10.0 ** (level / 10.0) * prof)[None, :]
        P_bnd = pw if P_bnd is None else P_bnd + pw
    return P_bnd


def _render_echoes(scene: MsisScene, o: np.ndarray, az: np.ndarray, zs: float, sub: _SubRays, bins: _Bins,
                   echo: EchoModel, eff: MsisEffects,
                   bursts: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None) -> np.ndarray:
    """Deterministic bin powers (n, N), linear (10^(dB/10)), of the echoes of n beams from sonar
    positions o (n, 2) at world azimuths az (n,): walls, targets, multiples, surface, seabed and
    the given aeration bursts (beam index within the n, r0, r1, power)."""
    n = o.shape[0]
    A = az[:, None] + sub.phi[None, :]
    dx, dy = np.cos(A), np.sin(A)
    tan_e = np.tan(sub.el)
    L_p = 0.5 * bins.c_m_s * echo.pulse_s
    W = L_p + bins.dr_m
    out = _Echoes()
    t_h, cos_h, s_idx, t_wall = _wall_hits(scene, o, dx, dy, zs, tan_e)
    # targets: occluders per slice, echoes per horizontal sub-ray
    t_c, t_occ = _target_occluders(scene, o, dx, dy, zs, tan_e, sub.el.size)
    t_first = np.minimum(t_wall, t_occ)
    wall_first = np.isfinite(t_wall) & (t_wall < t_occ)
    _add_wall_echoes(out, scene, sub, echo, eff, (s_idx, t_wall, cos_h), wall_first, L_p, W)
    if scene.n_targets:
        _add_target_echoes(out, scene, zs, sub, echo, eff, t_c, t_first, L_p)
    P_bnd = _boundary_powers(scene, zs, sub, bins, echo, eff, t_h, t_first)
    if bursts is not None and bursts[0].size:
        out.add(*bursts)
    P = out.deposit(n, bins)
    if P_bnd is not None:
        P = P + P_bnd
    return P


def _randomise(P: np.ndarray, bins: _Bins, echo: EchoModel, eff: MsisEffects, rng: np.random.Generator | None) -> np.ndarray:
    """Speckle on the echoes, plus ringing and receiver self-noise: bin powers (n, N)."""
    r_bin = (np.arange(bins.n) + 0.5) * bins.dr_m
    if eff.speckle and rng is not None:
        k = echo.speckle_k
        P = P * rng.gamma(k, 1.0 / k, size=P.shape)
    if eff.ringing:
        ring = 10.0 ** (echo.ringing_db_at(r_bin) / 10.0)          # 0 beyond ringing_m
        if eff.speckle and rng is not None:
            k = echo.ringing_speckle_k
            P = P + ring[None, :] * rng.gamma(k, 1.0 / k, size=P.shape)
        else:
            P = P + ring[None, :]
    if eff.receiver_noise and rng is not None:
        P = P + 10.0 ** (echo.noise_mean_db(r_bin) / 10.0)[None, :] * rng.standard_exponential(size=P.shape)
    return P


def _quantise(P: np.ndarray, preset: MsisPreset) -> np.ndarray:
    """Bin powers → counts: ``round((10 log10 P − db_low) (2^bits − 1) / db_span)`` clipped to 0..2^bits−1."""
    with np.errstate(divide="ignore"):
        L = 10.0 * np.log10(P)
    q = np.floor((L - preset.db_low) * (preset.max_count / preset.db_span) + 0.5)
    q = np.where(np.isfinite(q), q, 0.0)
    return np.clip(q, 0, preset.max_count).astype(np.uint8)


def _aeration_bursts(n_beams: int, preset: MsisPreset, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random aeration bursts over the recording: (beam, r0, r1, power) of every beam in a burst."""
    e = preset.echo
    lam = e.aeration_per_turn * n_beams / preset.beams_per_turn
    k = rng.poisson(lam)
    start = rng.integers(0, max(n_beams, 1), size=k)
    length = rng.geometric(1.0 / max(e.aeration_mean_beams, 1.0), size=k)
    centre = rng.uniform(*e.aeration_range_m, size=k)
    width = rng.uniform(*e.aeration_width_m, size=k)
    lvl = e.aeration_db + 3.0 * rng.standard_normal(k)
    beam: list[np.ndarray] = []
    r0: list[np.ndarray] = []
    r1: list[np.ndarray] = []
    p: list[np.ndarray] = []
    for i in range(k):
        b = np.arange(start[i], min(n_beams, start[i] + length[i]))
        beam.append(b)
        r0.append(np.full(b.size, max(centre[i] - width[i] / 2, 0.0)))
        r1.append(np.full(b.size, centre[i] + width[i] / 2))
        p.append(np.full(b.size, 10.0 ** (lvl[i] / 10.0)))
    if not beam:
        z = np.zeros(0)
        return z.astype(np.int64), z, z, z
    return np.concatenate(beam), np.concatenate(r0), np.concatenate(r1), np.concatenate(p)


def _check_path(scene: MsisScene, t_s: ArrayLike, x_world_sonar: np.ndarray, zs: float) -> None:
    """Refuse a sonar path that crosses a wall at the sonar's depth or starts inside a solid."""
    lo, hi = scene.seg_z_range_m()
    span = (lo <= zs) & (hi >= zs)
    if not span.any():
        return
    P = x_world_sonar[:, :2]
    p0, p1 = scene.seg_p0_world_m[span], scene.seg_p1_world_m[span]
    owner = scene.seg_wall[span]
    if P.shape[0] >= 2:
        a, b = P[:-1], P[1:]

        def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            z: np.ndarray = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
            return z
        moved = np.hypot(*(b - a).T) > 0
        a, b, tt = a[moved], b[moved], np.asarray(t_s)[:-1][moved]
        if a.shape[0]:
            d1 = cross((b - a)[:, None, :], p0[None] - a[:, None])
            d2 = cross((b - a)[:, None, :], p1[None] - a[:, None])
            d3 = cross((p1 - p0)[None], a[:, None] - p0[None])
            d4 = cross((p1 - p0)[None], b[:, None] - p0[None])
            hit = (d1 * d2 <= 0) & (d3 * d4 <= 0) & ~((d1 == 0) & (d2 == 0))
            if hit.any():
                i, s = np.argwhere(hit)[0]
                w = scene.walls[owner[s]]["name"]
                raise MsisSimError(f"the sonar's path crosses the wall {w!r} of scene {scene.name!r} at t = "
                                   f"{tt[i]:.1f} s (near x = {a[i, 0]:.2f}, y = {a[i, 1]:.2f} m): lower the speed, "
                                   "simulate fewer revolutions, or choose another trajectory or start pose")
    for w in scene.walls:
        if not (w["closed"] and w["solid"] and max(w["z_top_m"], 0) <= zs <= w["z_bottom_m"]):
            continue
        s0, s1 = w["segments"]
        V = scene.seg_p0_world_m[s0:s1]
        x, y = P[0]
        xi, yi = V[:, 0], V[:, 1]
        xj, yj = np.roll(xi, 1), np.roll(yi, 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            crossing = ((yi > y) != (yj > y)) & (x < (xj - xi) * (y - yi) / (yj - yi) + xi)
        if np.count_nonzero(crossing) % 2 == 1:
            raise MsisSimError(f"the sonar starts inside the solid wall {w['name']!r} of scene {scene.name!r}")


# ============================================================================= simulation
@dataclass(frozen=True, eq=False)
class SimResult:
    """A simulated recording and its ground truth (`simulate_msis`).

    Attributes
    ----------
    beams : Beams
        The recording (true sound speed, exact ``ad_interval_s``).
    head_units : (N,) int64
        Head angle of each beam, 1/16 gradian (``head_angle_rad = 2π u/6400``; for an encoder).
    poses_true : Poses
        True ``x_world_vehicle`` at the ping times.
    poses_dr : Poses
        Dead-reckoned vehicle poses at the DVL/compass rate, covering all ping times.
    x_world_sonar : (N, 3) float64
        True sonar pose at each ping, world frame.
    range_true_m : (N,) float64
        Geometric first return along the beam axis, slant range, m (NaN: none within the bins).
    incidence_true_rad : (N,) float64
        Its incidence from the wall normal, rad (0 for a target; NaN if none).
    hit_kind : (N,) int8
        0 none, 1 wall, 2 target.
    hit_index : (N,) int64
        Segment index (`MsisScene.seg_*`) or target index; −1.
    hit_xy_world_m : (N, 2) float64
        Where the axis meets it, world frame, m (NaN if none).
    echo_db_true : (N,) float64
        Its noise-free echo level, dB (NaN if none).
    detectable : (N,) bool
        The noise-free echo is at least one count above ``db_low`` (so it shows in a noise-free
        recording; a wall hit within a few degrees of grazing is not).
    scene : MsisScene
    preset : MsisPreset
    trajectory : Trajectory
    water : Water
    sound_speed_m_s : float
        True sound speed at the sonar, m/s.
    ad_interval_units : int
    x_vehicle_sonar : (3,) float64
    sonar_depth_m, tilt_rad : float
    seed : int
    noise_free : bool
    effects : MsisEffects
    dr_noise : DeadReckoningNoise
    dvl : dict of (M,) arrays
        The DVL/compass samples that made ``poses_dr``.
    n_subrays : (2,) tuple
        Sub-rays across the horizontal and vertical beam.
    """

    beams: Beams
    head_units: np.ndarray
    poses_true: Poses
    poses_dr: Poses
    x_world_sonar: np.ndarray
    range_true_m: np.ndarray
    incidence_true_rad: np.ndarray
    hit_kind: np.ndarray
    hit_index: np.ndarray
    hit_xy_world_m: np.ndarray
    echo_db_true: np.ndarray
    detectable: np.ndarray
    scene: MsisScene
    preset: MsisPreset
    trajectory: Trajectory
    water: Water
    sound_speed_m_s: float
    ad_interval_units: int
    x_vehicle_sonar: np.ndarray
    sonar_depth_m: float
    tilt_rad: float
    seed: int
    noise_free: bool
    effects: MsisEffects
    dr_noise: DeadReckoningNoise
    dvl: dict[str, Any]
    n_subrays: tuple[int, int]

    def beams_at_nominal_sound_speed(self) -> Beams:
        """The beams as the head's driver publishes them: bins ranged at 1500 m/s (e.g. in a bag)."""
        return self.beams.with_sound_speed(NOMINAL_SOUND_SPEED_M_S)

    def truth_arrays(self) -> dict[str, Any]:
        """Per-beam ground truth as named arrays (for ``truth.npz``): (N,) and (N, k) arrays of the
        beams, the scene's segments (S, 2), and the dead-reckoning sensor samples ``dvl_*`` (M,)."""
        return {"time_s": self.beams.time_s, "head_units": self.head_units, "bearing_rad": self.beams.bearing_rad,
                "x_world_sonar": self.x_world_sonar, "x_world_vehicle": self.poses_true.x_world_vehicle,
                "range_true_m": self.range_true_m, "incidence_true_rad": self.incidence_true_rad,
                "hit_kind": self.hit_kind, "hit_index": self.hit_index, "hit_xy_world_m": self.hit_xy_world_m,
                "echo_db_true": self.echo_db_true, "detectable": self.detectable,
                "seg_p0_world_m": self.scene.seg_p0_world_m, "seg_p1_world_m": self.scene.seg_p1_world_m,
                "seg_wall": self.scene.seg_wall,
                **{f"dvl_{k}": v for k, v in self.dvl.items()}}

    def truth_dict(self) -> dict[str, Any]:
        """Scene truth, settings and a summary of the per-beam truth (for ``truth.json``)."""
        from ulscal import __version__

        r = self.range_true_m
        fin = np.isfinite(r)
        b = self.beams
        drift = np.hypot(*(self.poses_dr.at(b.time_s[-1:])[0, :2] - self.poses_true.x_world_vehicle[-1, :2]))
        return {
            "schema": "ulscal.simmsis/1", "ulscal_version": __version__,
            "scene": self.scene.truth_dict(),
            "preset": self.preset.to_dict(),
            "water": {"temperature_c": self.water.temperature_c, "salinity_psu": self.water.salinity_psu,
                      "depth_m": self.water.depth_m, "sound_speed_model": "teos10",
                      "sound_speed_m_s": self.sound_speed_m_s},
            "nominal_sound_speed_m_s": NOMINAL_SOUND_SPEED_M_S,
            "ad_interval_units": self.ad_interval_units, "ad_interval_s": float(b.ad_interval_s[0]),
            "bin_length_m": float(b.bin_length_m[0]), "n_bins": int(b.max_bins),
            "bin_range_convention": "bin i covers [i, i+1) δr; its range is (i + 1/2) δr, δr = c τ / 2",
            "sonar_depth_m": self.sonar_depth_m, "tilt_rad": self.tilt_rad,
            "x_vehicle_sonar": self.x_vehicle_sonar.tolist(), "mounting": self.preset.mounting,
            "trajectory": self.trajectory.to_dict(),
            "seed": self.seed, "noise_free": self.noise_free, "effects": asdict(self.effects),
            "n_subrays": list(self.n_subrays),
            "dead_reckoning": {**asdict(self.dr_noise), "final_position_error_m": float(drift)},
            "beams": {"n": len(b), "revolutions": len(b) / self.preset.beams_per_turn,
                      "t0_s": float(b.time_s[0]), "t1_s": float(b.time_s[-1]),
                      "with_return": int(fin.sum()), "detectable": int(self.detectable.sum()),
                      "wall_hits": int(np.sum(self.hit_kind == 1)), "target_hits": int(np.sum(self.hit_kind == 2)),
                      "range_true_m": ({"min": float(np.min(r[fin])), "median": float(np.median(r[fin])),
                                        "max": float(np.max(r[fin]))} if fin.any() else None)},
            "per_beam_arrays": "truth.npz: " + ", ".join(self.truth_arrays()),
        }


def _check_revolutions(revolutions: float) -> float:
    """``revolutions`` as a float, refused unless finite and > 0 (turns, or sweeps in sector mode)."""
    try:
        revolutions = float(revolutions)
    except (TypeError, ValueError):
        raise MsisSimError(f"revolutions={revolutions!r} must be a number > 0") from None
    if not (revolutions > 0 and math.isfinite(revolutions)):
        raise MsisSimError(f"revolutions={revolutions!r} must be > 0")
    return revolutions


def _sonar_depth(scene: MsisScene, sonar_depth_m: float | None) -> float:
    """Depth of the sonar, m (default: the scene's), refused unless between the surface and the seabed."""
    zs = scene.sonar_depth_m if sonar_depth_m is None else float(sonar_depth_m)
    if not 0.0 < zs < scene.water_depth_m:
        raise MsisSimError(f"sonar_depth_m={zs} must lie between the surface and the seabed at {scene.water_depth_m} m")
    return zs


def _sim_trajectory(trajectory: Trajectory | str, scene: MsisScene, speed_m_s: float | None) -> "Trajectory":
    """A `Trajectory` as given, or the scene's of a named kind (``speed_m_s``: only for a named one)."""
    if not isinstance(trajectory, Trajectory):
        return trajectory_from_name(str(trajectory), scene, speed_m_s=speed_m_s)
    if speed_m_s is not None:
        raise MsisSimError("speed_m_s is for a named trajectory; a Trajectory carries its own speed")
    return trajectory


def _sim_mounting(scene: MsisScene, x_vehicle_sonar: ArrayLike | None) -> np.ndarray:
    """(3,) float64 mounting ``(x_m, y_m, theta_rad)`` of the sonar on the vehicle (default: the scene's)."""
    xvs = scene.x_vehicle_sonar if x_vehicle_sonar is None else np.asarray(x_vehicle_sonar, dtype=np.float64)
    if xvs.shape != (3,) or not np.all(np.isfinite(xvs)):
        raise MsisSimError(f"x_vehicle_sonar must be (x_m, y_m, theta_rad), got {x_vehicle_sonar!r}")
    return xvs


def _sim_effects(noise_free: bool, effects: MsisEffects | None,
                 dr_noise: DeadReckoningNoise | None) -> tuple[MsisEffects, DeadReckoningNoise]:
    """The parts of the echo model and the dead-reckoning noise to simulate (nothing random with ``noise_free``)."""
    eff = MsisEffects.none() if noise_free else (effects or MsisEffects())
    if noise_free:
        dr_noise = DeadReckoningNoise.zero((dr_noise or DeadReckoningNoise()).rate_hz)
    return eff, dr_noise or DeadReckoningNoise()


def _ping_schedule(preset: MsisPreset, revolutions: float, t0_s: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pings of a recording: head angles, bearings and times.

    Returns
    -------
    units : (K,) int
        Head angles, 1/16 gradian.
    head_rad, bearing_rad : (K,) float64
        Head angles and beam bearings in the sonar frame (clockwise from above), rad.
    time_s : (K,) float64
        Ping times, s (every ``step_s`` from ``t0_s``).
    """
    if preset.mode == "continuous":
        n_beams = max(1, int(round(revolutions * preset.beams_per_turn)))
    else:
        assert preset.sector_units is not None      # MsisPreset.__post_init__ refuses a sector scan without them
        m = ((int(preset.sector_units[1]) - int(preset.sector_units[0])) % GRAD16_PER_TURN) // preset.step_units
        n_beams = int(round(revolutions * m)) + 1
    units = head_angle_units(n_beams, preset.step_units, mode=preset.mode, sector_units=preset.sector_units)
    head_rad = _TWO_PI * units / GRAD16_PER_TURN
    sense = 1 if preset.mounting == "upright" else -1
    bearing = wrap_angle(sense * head_rad + math.radians(preset.bearing_offset_deg))
    t = t0_s + preset.step_s * np.arange(n_beams)
    return units, head_rad, bearing, t


def _vehicle_poses(scene: MsisScene, trajectory: "Trajectory", xvs: np.ndarray, t: np.ndarray, t0_s: float, zs: float,
                   dr_noise: DeadReckoningNoise, seed: int) -> tuple[np.ndarray, np.ndarray, Poses, dict[str, Any]]:
    """True poses at the pings, the dead reckoning (random stream ``[seed, 1]``), and the path checked.

    Parameters
    ----------
    xvs : (3,) float64
        Mounting of the sonar on the vehicle.
    t : (K,) float64
        Ping times, s.

    Returns
    -------
    x_world_vehicle, x_world_sonar : (K, 3) float64
        True poses of the vehicle and of the sonar at the pings.
    poses_dr : Poses
        Dead-reckoned vehicle poses.
    dvl : dict of arrays
        The simulated DVL (`dead_reckoning`).

    Raises
    ------
    MsisSimError
        The sonar's path crosses a wall or starts inside a solid one.
    """
    x_wv = trajectory.pose_at(t - t0_s)
    x_ws = oplus(x_wv, xvs)
    rng_dr = np.random.default_rng([int(seed), 1])
    poses_dr, dvl = dead_reckoning(trajectory, t0_s, float(t[-1]), dr_noise, rng_dr)
    dense = trajectory.pose_at(poses_dr.time_s - t0_s)
    _check_path(scene, poses_dr.time_s, oplus(dense, xvs), zs)
    return x_wv, x_ws, poses_dr, dvl


def _render_intensity(scene: MsisScene, preset: MsisPreset, x_ws: np.ndarray, az: np.ndarray, zs: float, sub: _SubRays,
                      bins: _Bins, eff: MsisEffects, seed: int, noise_free: bool,
                      progress: Callable[[int], None] | None) -> np.ndarray:
    """The recorded counts of every beam: aeration bursts (random stream ``[seed, 2]``), echoes, then
    per chunk of `CHUNK_BEAMS` beams its noise (stream ``[seed, 3, chunk]``) and quantisation.

    Parameters
    ----------
    x_ws : (K, 3) float64
        Sonar poses at the pings, world frame.
    az : (K,) float64
        World azimuths of the beams, rad.

    Returns
    -------
    (K, N) uint8
    """
    n_beams = x_ws.shape[0]
    bursts = _aeration_bursts(n_beams, preset, np.random.default_rng([int(seed), 2])) if eff.aeration else None
    inten = np.empty((n_beams, bins.n), np.uint8)
    # geometry in sub-chunks that fit in memory; random draws per fixed chunk of CHUNK_BEAMS beams
    per_beam = sub.phi.size * sub.el.size * max(1, scene.n_segments + scene.n_targets)
    geo = int(min(CHUNK_BEAMS, max(1, MAX_RAYS_X_SEGMENTS // per_beam)))
    for ci, a in enumerate(range(0, n_beams, CHUNK_BEAMS)):
        b = min(n_beams, a + CHUNK_BEAMS)
        P = np.empty((b - a, bins.n))
        for g in range(a, b, geo):
            h = min(b, g + geo)
            cb = None
            if bursts is not None:
                sel = (bursts[0] >= g) & (bursts[0] < h)
                cb = (bursts[0][sel] - g, bursts[1][sel], bursts[2][sel], bursts[3][sel])
            P[g - a:h - a] = _render_echoes(scene, x_ws[g:h, :2], az[g:h], zs, sub, bins, preset.echo, eff, cb)
        rng = None if noise_free else np.random.default_rng([int(seed), 3, ci])
        inten[a:b] = _quantise(_randomise(P, bins, preset.echo, eff, rng), preset)
        if progress is not None:
            progress(b - a)
    return inten


def _sim_beams(preset: MsisPreset, scene: MsisScene, seed: int, noise_free: bool, t: np.ndarray, head_rad: np.ndarray,
               inten: np.ndarray, bins: _Bins, c: float) -> Beams:
    """The simulated `Beams`: times (K,) s, head angles (K,) rad, counts (K, N), bins at the true
    sound speed ``c`` (m/s)."""
    info = SonarInfo(model=preset.model, frequency_hz=preset.frequency_hz, beamwidth_h_rad=preset.beamwidth_h_rad,
                     beamwidth_v_rad=preset.beamwidth_v_rad, mounting=preset.mounting,
                     bearing_offset_rad=math.radians(preset.bearing_offset_deg),
                     source=f"ulscal.sim.msis:{preset.name}:{scene.name}:seed={seed}"
                            + (":noise_free" if noise_free else ""))
    # Beams broadcasts these scalars to per-beam arrays (__post_init__); its fields are typed as what they become
    return Beams(time_s=t, head_angle_rad=head_rad, intensity=inten,
                 n_bins=bins.n, range_m=bins.n * bins.dr_m,  # type: ignore[arg-type]
                 bin_length_m=bins.dr_m, db_low=preset.db_low, db_span=preset.db_span,  # type: ignore[arg-type]
                 gain=preset.gain, ad_interval_s=bins.tau_s,  # type: ignore[arg-type]
                 bits=preset.bits, sound_speed_m_s=c, info=info)


def simulate_msis(scene: MsisScene | str, preset: MsisPreset | str, *, revolutions: float = 1.0,
                  trajectory: Trajectory | str = "static", speed_m_s: float | None = None,
                  seed: int = 0, noise_free: bool = False, water: Water | None = None,
                  sonar_depth_m: float | None = None, x_vehicle_sonar: ArrayLike | None = None, tilt_deg: float = 0.0,
                  effects: MsisEffects | None = None, dr_noise: DeadReckoningNoise | None = None,
                  n_subrays: tuple[int, int] = (9, 15), t0_s: float = 1.6e9,
                  progress: Callable[[int], None] | None = None) -> SimResult:
    """Simulate an MSIS recording with its exact ground truth.

    Parameters
    ----------
    scene : MsisScene or str
        A scene or a name/path for `load_msis_scene`.
    preset : MsisPreset or str
        A head (`MSIS_PRESETS`; `msis_preset` changes fields).
    revolutions : float
        360° turns to record (continuous mode; may be fractional), or sweeps (sector mode).
    trajectory : Trajectory or str
        A trajectory, or a kind for `trajectory_from_name` (the scene's start pose, speed and
        lawnmower pattern).
    speed_m_s : float, optional
        Speed of a named trajectory (default: the scene's).
    seed : int
        Same seed, same recording.
    noise_free : bool
        A pencil beam and nothing but its geometric echoes: no speckle, receiver noise, ringing,
        aeration, multiples, surface or seabed, and dead reckoning without noise or bias.
    water : Water, optional
        The true water (default: the scene's T and S at the sonar's depth).
    sonar_depth_m : float, optional
        Default: the scene's.
    x_vehicle_sonar : (3,) array_like, optional
        Mounting of the sonar on the vehicle (x_m, y_m, θ_rad); default: the scene's.
    tilt_deg : float
        Depression of the beam axis, degrees.
    effects : MsisEffects, optional
        Which parts of the model to render (ignored with ``noise_free``).
    dr_noise : DeadReckoningNoise, optional
        Default `DeadReckoningNoise()` (zero with ``noise_free``).
    n_subrays : (2,) tuple of odd int
        Sub-rays across the horizontal (±1 beam width) and vertical (±1 beam width) beam.
    t0_s : float
        Time of the first ping, s.
    progress : callable, optional
        Called with the number of beams just rendered, chunk by chunk.

    Returns
    -------
    SimResult

    Raises
    ------
    MsisSimError
        Bad settings, or a trajectory that takes the sonar through a wall.
    SceneFormatError
        A scene name or file that cannot be loaded.
    """
    if not isinstance(scene, MsisScene):
        scene = load_msis_scene(scene)
    preset = msis_preset(preset)
    revolutions = _check_revolutions(revolutions)
    zs = _sonar_depth(scene, sonar_depth_m)
    if water is None:
        water = Water(scene.temperature_c, scene.salinity_psu, zs, acoustic_only=True)
    c = float(water.sound_speed_m_s())
    trajectory = _sim_trajectory(trajectory, scene, speed_m_s)
    xvs = _sim_mounting(scene, x_vehicle_sonar)
    tilt = math.radians(float(tilt_deg))
    eff, dr_noise = _sim_effects(noise_free, effects, dr_noise)
    sub = _subrays(preset, tilt, int(n_subrays[0]), int(n_subrays[1]), eff.beam_footprint)

    # --- pings: head angles, times, poses
    units, head_rad, bearing, t = _ping_schedule(preset, revolutions, t0_s)
    x_wv, x_ws, poses_dr, dvl = _vehicle_poses(scene, trajectory, xvs, t, t0_s, zs, dr_noise, seed)

    # --- bins: the head's ADInterval at the nominal speed, echoes placed at the true one
    adi = preset.ad_interval_units()
    bins = _Bins(preset.n_bins, c, adi * AD_INTERVAL_UNIT_S)

    # --- truth (own code path)
    truth = axis_first_return(scene, x_ws, bearing, sonar_depth_m=zs, tilt_rad=tilt,
                              max_range_m=bins.n * bins.dr_m, echo=preset.echo)
    one_count_db = preset.db_low + 0.5 * preset.db_span / preset.max_count
    detectable = np.nan_to_num(truth["echo_db"], nan=-np.inf) >= one_count_db

    # --- render
    inten = _render_intensity(scene, preset, x_ws, x_ws[:, 2] + bearing, zs, sub, bins, eff, seed, noise_free,
                              progress)
    beams = _sim_beams(preset, scene, seed, noise_free, t, head_rad, inten, bins, c)
    return SimResult(
        beams=beams, head_units=units, poses_true=Poses(t, x_wv),
        poses_dr=poses_dr, x_world_sonar=x_ws, range_true_m=truth["range_m"], incidence_true_rad=truth["incidence_rad"],
        hit_kind=truth["kind"], hit_index=truth["index"], hit_xy_world_m=truth["xy_world_m"],
        echo_db_true=truth["echo_db"], detectable=detectable, scene=scene, preset=preset, trajectory=trajectory,
        water=water, sound_speed_m_s=c, ad_interval_units=adi, x_vehicle_sonar=xvs, sonar_depth_m=zs, tilt_rad=tilt,
        seed=int(seed), noise_free=bool(noise_free), effects=eff, dr_noise=dr_noise, dvl=dvl,
        n_subrays=(int(sub.phi.size), int(sub.el.size)))


# ============================================================================= output (the edge)
#: Extra outputs of `write_msis_dataset`: file name → ``writer(result, path)``. The hook for more
#: formats of the same recording, e.g. a SeaNet byte stream:
#: ``OUTPUT_WRITERS["beams.seanet"] = write_seanet`` (``result.head_units`` are the head's exact
#: 1/16-gradian angles, ``result.ad_interval_units`` its ADInterval).
OUTPUT_WRITERS: dict[str, Callable[[SimResult, Path], object]] = {}


def write_seanet(result: SimResult, path: StrPath) -> Path:
    """The recording as the SeaNet byte stream the head would send (mtHeadData replies, the
    preset's limits and step); read it back with the true sound speed of ``truth.json``."""
    from ulscal.msis.seanet_beams import write_seanet_stream

    p = result.preset
    if p.mode == "sector" and p.sector_units is not None:
        left, right = ((int(u) + GRAD16_PER_TURN // 2) % GRAD16_PER_TURN for u in p.sector_units)
    else:
        left, right = 0, GRAD16_PER_TURN - 1
    return write_seanet_stream(path, result.beams, continuous=p.mode == "continuous", left_lim=left, right_lim=right,
                               step=p.step_units)


OUTPUT_WRITERS["beams.seanet"] = write_seanet

#: The files `write_msis_dataset` always writes.
DATASET_FILES = ("beams.bag", "beams.npz", "truth.json", "truth.npz", "poses_true.csv", "poses_dr.csv")


def write_msis_dataset(result: SimResult, out_dir: StrPath, *, force: bool = False,
                       extra_writers: dict[str, Any] | None = None) -> dict[str, Path]:
    """Write a simulated recording and its truth into a folder.

    Files: ``beams.bag`` (ROS1, the preset's driver layout, bins ranged at the nominal 1500 m/s as
    a driver publishes them), ``beams.npz`` (`Beams.save`: the true sound speed and τ),
    ``truth.json`` (scene truth, settings, per-beam summary), ``truth.npz`` (per-beam arrays),
    ``poses_true.csv`` and ``poses_dr.csv`` (`write_poses_csv`), and one file per entry of
    `OUTPUT_WRITERS` (and ``extra_writers``).

    Raises
    ------
    OutputExistsError
        ``out_dir`` exists and is not empty, unless ``force`` (then our files are replaced and
        other files are left alone).
    """
    from ulscal.io.files import atomic_output, atomic_write_text, to_plain
    from ulscal.msis.poses import write_poses_csv
    from ulscal.msis.rosbag import write_bag

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        names = sorted(p.name for p in out.iterdir())
        raise OutputExistsError(f"{out} is not empty ({', '.join(names[:5])}{', …' if len(names) > 5 else ''}): "
                                "choose an empty or new folder, or pass --force to replace the simulator's files in it")
    out.mkdir(parents=True, exist_ok=True)
    writers = {**OUTPUT_WRITERS, **(extra_writers or {})}
    paths = {name: out / name for name in (*DATASET_FILES, *writers)}
    bag = paths["beams.bag"]
    if bag.exists():
        bag.unlink()
    write_bag(bag, result.beams_at_nominal_sound_speed(), layout=result.preset.bag_layout)
    result.beams.save(paths["beams.npz"])
    with atomic_output(paths["truth.npz"]) as fh:
        np.savez_compressed(fh, **result.truth_arrays())
    doc = result.truth_dict()
    doc["files"] = {k: v.name for k, v in paths.items()}
    atomic_write_text(paths["truth.json"], json.dumps(to_plain(doc, nonfinite="null"), indent=1))
    write_poses_csv(paths["poses_true.csv"], result.poses_true)
    write_poses_csv(paths["poses_dr.csv"], result.poses_dr)
    for name, fn in writers.items():
        fn(result, paths[name])
    return paths
