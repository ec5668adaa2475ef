"""Jig models: loading, meshes, tessellation accuracy, export, and the rig / test-jig design.

The rig tests guard the calibration-rig design: with each device's true camera and laser (dry, no
ports) and the rig's mounting pose, both chessboards must be fully and unoccludedly visible with a
margin, cover most of the image, and be crossed by the laser fan inside their printed area.
"""

from __future__ import annotations

import copy
import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from ulscal.geometry.transforms import apply_directions, apply_points, invert
from ulscal.jigs.models import (
    SURFACE_TOL_M, JigModelError, JigObject, Material, TriMesh, jig_from_dict, list_jigs, load_jig,
)
from ulscal.scanner.device import load_device

RIGS = {"uls100": "calibration_rig_uls100", "wide": "calibration_rig_wide"}
SCENES = ("scene_pipe", "scene_block_wall", "scene_tank")


@lru_cache(maxsize=None)
def _jig(name):
    return load_jig(name)


@lru_cache(maxsize=None)
def _mesh(name):
    return _jig(name).mesh()


def _raycast(mesh: TriMesh, o, d):
    """First hits of rays (N,) from origins o (N,3) along unit d (N,3): (t (N,), object index (N,))."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.to_open3d_tensor())
    rays = np.hstack([np.broadcast_to(o, d.shape), d]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(float)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    hit = np.isfinite(t)
    obj = np.full(t.shape, -1, np.int64)
    obj[hit] = mesh.object_index[prim[hit]]
    return t, obj


# ------------------------------------------------------------------------------------------------
# Loading and schema
# ------------------------------------------------------------------------------------------------

def test_every_builtin_model_loads():
    names = list_jigs()
    for n in ("calibration_rig_uls100", "calibration_rig_wide", "test_jig") + SCENES:
        assert n in names
    for n in names:
        j = _jig(n)
        assert j.name == n
        assert j.frame == {"calibration_rig": "rig", "test_jig": "jig", "scene": "scene"}[j.kind]
        key = {"calibration_rig": "T_rig_head", "test_jig": "T_jig_body", "scene": "T_scene_body"}[j.kind]
        T = j.mount[key]
        assert T.shape == (4, 4) and np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        for o in j.objects:
            assert 0 <= o.material.albedo <= 1 and 0 <= o.material.specular_f0 <= 1


def test_every_number_key_is_si_or_suffixed():
    """Every numeric leaf in the files sits under a key with a unit suffix, or a known unitless key."""
    unitless = {"cols", "rows", "courses", "blocks_per_course", "course", "index", "ovality", "albedo",
                "specular_f0", "R", "triangles", "missing", "outlier_rejection_fraction", "axis_jig",
                "normal_jig", "face_normal_jig", "reference_jig", "axes_jig"}
    for n in list_jigs():
        doc = json.loads(Path(_jig(n).source).read_text())

        def walk(x, key):
            if isinstance(x, dict):
                for k, v in x.items():
                    walk(v, k)
            elif isinstance(x, list):
                for v in x:
                    walk(v, key)
            elif isinstance(x, (int, float)) and not isinstance(x, bool):
                assert key in unitless or key.endswith(("_m", "_mm", "_deg", "_um")), (n, key)

        walk(doc, None)


def _rig_doc():
    return json.loads(Path(_jig("calibration_rig_uls100").source).read_text())


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d.update(schema="ulscal.jig/0"), "schema"),
    (lambda d: d.pop("mount"), "mount"),
    (lambda d: d["mount"].pop("T_rig_head"), "T_rig_head"),
    (lambda d: d.update(kind="castle"), "kind"),
    (lambda d: d.update(frame="jig"), "frame"),
    (lambda d: d["objects"][0].pop("size_m"), "size_m"),
    (lambda d: d["objects"][0].update(size_m=[1.0, -0.2, 0.01]), "size_m"),
    (lambda d: d["objects"][0].update(shape="torus"), "shape"),
    (lambda d: d["objects"][0].update(colour="red"), "colour"),
    (lambda d: d["objects"][0].update(material="unobtainium"), "unobtainium"),
    (lambda d: d["objects"][1].update(name=d["objects"][0]["name"]), "duplicate"),
    (lambda d: d["objects"][0]["pose"].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "rotation"),
    (lambda d: d["targets"][0].update(plate="no_such_plate"), "no_such_plate"),
    (lambda d: d["targets"][0]["target"].update(cols=1), "2×2"),
    (lambda d: d["targets"][0]["T_rig_board"]["t_m"].__setitem__(2, 0.003), "not on the surface"),
    (lambda d: d["targets"][0]["T_rig_board"]["t_m"].__setitem__(0, 3.0), "overhangs"),
    (lambda d: d["materials"]["pattern_plate"].update(albedo=1.5), "albedo"),
    (lambda d: d.update(targets=d["targets"][:1]), "two targets"),
])
def test_bad_files_raise_jig_model_error(mutate, message, tmp_path):
    doc = _rig_doc()
    mutate(doc)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(JigModelError, match=message):
        load_jig(p)


def test_bad_feature_and_missing_file(tmp_path):
    doc = json.loads(Path(_jig("test_jig").source).read_text())
    bad = copy.deepcopy(doc)
    bad["features"][0]["definition"]["from"] = "vplate_boss_r9_c9"
    with pytest.raises(JigModelError, match="vplate_boss_r9_c9"):
        jig_from_dict(bad, "t")
    bad = copy.deepcopy(doc)
    del bad["features"][0]["tolerance_mm"]
    with pytest.raises(JigModelError, match="tolerance_mm"):
        jig_from_dict(bad, "t")
    bad = copy.deepcopy(doc)
    bad["features"][0]["nominal_deg"] = 1.0
    with pytest.raises(JigModelError, match="one unit"):
        jig_from_dict(bad, "t")
    with pytest.raises(JigModelError, match="no jig model"):
        load_jig("no_such_jig")
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(JigModelError, match="not valid JSON"):
        load_jig(p)
    assert issubclass(JigModelError, ValueError)


# ------------------------------------------------------------------------------------------------
# Meshes
# ------------------------------------------------------------------------------------------------

def test_meshes_watertight_where_closed_and_indexed():
    for n in list_jigs():
        j = _jig(n)
        m = _mesh(n)
        assert m.vertices.dtype == np.float64 and m.triangles.dtype == np.int32 and m.object_index.dtype == np.int32
        assert set(np.unique(m.object_index)) == set(range(len(j.objects)))
        for i, o in enumerate(j.objects):
            sub = m.select(i)
            if o.closed:
                assert sub.is_watertight(), (n, o.name)
                a, b, c = (sub.vertices[sub.triangles[:, k]] for k in range(3))
                assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0, (n, o.name)   # outward normals


def test_primitives_closed_and_volumes():
    mat = Material(0.6, 0.04)
    box = JigObject("b", "box", {"size_m": (0.3, 0.2, 0.1)}, np.eye(4), mat).mesh(max_edge_m=0.03)
    assert box.is_watertight() and box.max_edge_length() <= 0.03 + 1e-12
    sph = JigObject("s", "sphere", {"radius_m": 0.025}, np.eye(4), mat).mesh()
    a, b, c = (sph.vertices[sph.triangles[:, k]] for k in range(3))
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert sph.is_watertight()
    assert vol == pytest.approx(4 / 3 * math.pi * 0.025 ** 3, rel=5e-4)
    cyl = JigObject("c", "cylinder", {"radius_m": 0.04, "length_m": 0.2, "caps": True, "normals": "outward"},
                    np.eye(4), mat).mesh(max_edge_m=0.01)
    assert cyl.is_watertight() and cyl.max_edge_length() <= 0.01 + 1e-12
    open_cyl = JigObject("c", "cylinder", {"radius_m": 0.04, "length_m": 0.2, "caps": False, "normals": "inward"},
                         np.eye(4), mat)
    m = open_cyl.mesh()
    assert not m.is_watertight() and not open_cyl.closed
    # inward: normals point toward the axis
    n = m.triangle_normals()
    cen = m.vertices[m.triangles].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", n[:, :2], cen[:, :2]) < 0)


def test_tessellation_deviation_bound():
    """Mesh points within 5 µm of the analytic surface, and surface points within 5 µm of the mesh."""
    mat = Material(0.6, 0.04)
    pose = np.eye(4)
    pose[:3, 3] = [0.3, -0.2, 0.9]
    cases = [JigObject("s12", "sphere", {"radius_m": 0.0125}, pose, mat),
             JigObject("s25", "sphere", {"radius_m": 0.025006}, pose, mat),
             JigObject("c8", "cylinder", {"radius_m": 0.008, "length_m": 0.25, "caps": True, "normals": "outward"},
                       pose, mat),
             JigObject("c150", "cylinder", {"radius_m": 0.15, "length_m": 0.5, "caps": False, "normals": "inward"},
                       pose, mat)]
    rng = np.random.default_rng(7)
    for o in cases:
        m = o.mesh()
        p, _ = m.sample_points(100_000, rng)
        assert np.max(o.surface_deviation(p)) <= SURFACE_TOL_M, o.name
        assert np.max(o.surface_deviation(m.vertices)) <= SURFACE_TOL_M, o.name
        # the other direction: points of the true surface vs the mesh. Along the surface normal by
        # ray casting (robust on long thin triangles), and as closest-point distances on the same
        # surface meshed with short edges (Embree's float32 closest-point query degrades on slivers).
        R = o.params["radius_m"]
        if o.shape == "sphere":
            u = rng.normal(size=(20_000, 3))
            n_obj = u / np.linalg.norm(u, axis=1, keepdims=True)
            q_obj = R * n_obj
        else:
            th = rng.uniform(0, 2 * math.pi, 20_000)
            z = rng.uniform(-0.5, 0.5, 20_000) * o.params["length_m"]
            n_obj = np.column_stack([np.cos(th), np.sin(th), np.zeros_like(th)])
            q_obj = np.column_stack([R * n_obj[:, :2], z])
        start = 1e-3
        t, _ = _raycast(o.mesh_local(), q_obj + start * n_obj, -n_obj)
        assert np.max(np.abs(t - start)) <= SURFACE_TOL_M + 1e-7, o.name
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o.mesh_local(max_edge_m=0.004).to_open3d_tensor())
        d = scene.compute_distance(o3d.core.Tensor(q_obj.astype(np.float32))).numpy()
        assert np.max(d) <= SURFACE_TOL_M + 1e-7, o.name
    # the generated pipe of the scene (ovality + dent), its named surface: everywhere and densely at the dent
    pipe = _jig("scene_pipe").object("pipe")
    shell = JigObject("shell", "pipe", {k: v for k, v in pipe.params.items() if k != "wall_thickness_m"},
                      pipe.T_frame_obj, mat)
    m = shell.mesh()
    p, _ = m.sample_points(200_000, rng)
    assert np.max(shell.surface_deviation(p)) <= SURFACE_TOL_M
    dent = pipe.params["dent"]
    local = shell.mesh_local()
    cen = local.vertices[local.triangles].mean(axis=1)
    th = np.arctan2(cen[:, 1], cen[:, 0])
    near = (np.abs(np.angle(np.exp(1j * (th - math.radians(dent["angle_deg"]))))) * pipe.params["radius_m"]
            < 1.1 * dent["radius_m"]) & (np.abs(cen[:, 2] - dent["z_m"]) < 1.1 * dent["radius_m"])
    sub = TriMesh(local.vertices, local.triangles[near], local.object_index[near]).transformed(shell.T_frame_obj)
    p, _ = sub.sample_points(200_000, rng)
    assert np.max(shell.surface_deviation(p)) <= SURFACE_TOL_M


def test_pipe_shape_parameters():
    from ulscal.jigs.models import _pipe_params

    q = _jig("scene_pipe").object("pipe").params
    surf = _pipe_params(q)
    dent = q["dent"]
    z_far = -0.45 * q["length_m"] * np.sign(dent["z_m"])                 # a section away from the dent
    th = np.linspace(-math.pi, math.pi, 3601)
    D = surf.radius(th, z_far) + surf.radius(th + math.pi, z_far)          # diameters through the axis
    assert (D.max() - D.min()) / (2 * q["radius_m"]) == pytest.approx(q["ovality"], rel=1e-4)
    assert 0.28 <= 2 * q["radius_m"] <= 0.32 and q["ovality"] == pytest.approx(0.02)
    a = math.radians(dent["angle_deg"])
    undented = _pipe_params({**q, "dent": None})
    assert undented.radius(a, dent["z_m"]) - surf.radius(a, dent["z_m"]) == pytest.approx(dent["depth_m"], abs=1e-12)
    assert dent["depth_m"] == pytest.approx(0.015, abs=0.003)
    # the dent faces the scanner: its centre is the pipe's point nearest to the body origin on that section
    pipe = _jig("scene_pipe").object("pipe")
    c = apply_points(pipe.T_frame_obj, [surf.radius(a, dent["z_m"]) * math.cos(a), surf.radius(a, dent["z_m"]) * math.sin(a), dent["z_m"]])
    body = _jig("scene_pipe").mount["T_scene_body"][:3, 3]
    assert 0.5 < np.linalg.norm(c - body) < 0.8


def test_block_wall_layout():
    from ulscal.jigs.models import _block_wall_boxes

    j = _jig("scene_block_wall")
    wall = j.object("wall")
    p = wall.params
    Lb, Hb, Db = p["block_size_m"]
    assert (Lb, Hb, Db) == pytest.approx((0.39, 0.19, 0.19)) and p["joint_m"] == pytest.approx(0.01)
    assert len(p["missing"]) == 1
    boxes = _block_wall_boxes(p)
    blocks = [b for b in boxes if abs(b[1][1] - Db) < 1e-12]
    n_spans = sum(len(_course_spans(p, c)) for c in range(p["courses"]))
    assert len(blocks) == n_spans - 1                                  # every block but the missing one
    c_missing, i_missing = p["missing"][0]
    a, b = _course_spans(p, c_missing)[i_missing]
    assert b - a == pytest.approx(Lb)                                 # a whole block is missing
    # a ray through the middle of the hole passes the wall; one through the next block hits its face
    m = _mesh("scene_block_wall")
    T = wall.T_frame_obj
    d = apply_directions(T, [0.0, 1.0, 0.0])
    c_obj = np.array([(a + b) / 2, -0.5, c_missing * (Hb + p["joint_m"]) + Hb / 2])
    t, _ = _raycast(m, apply_points(T, c_obj)[None], d[None])
    assert not np.isfinite(t[0]) or t[0] > 0.5 + Db + 0.05
    c2 = c_obj + np.array([Lb / 2 + p["joint_m"] + Lb / 2, 0, 0])
    t2, obj = _raycast(m, apply_points(T, c2)[None], d[None])
    assert t2[0] == pytest.approx(0.5, abs=1e-5) and j.objects[obj[0]].name == "wall"
    # the proud block stands offset_m in front of the face
    ob = p["offset_blocks"][0]
    a, b = _course_spans(p, ob["course"])[ob["index"]]
    c3 = np.array([(a + b) / 2, -0.5, ob["course"] * (Hb + p["joint_m"]) + Hb / 2])
    t3, _ = _raycast(m, apply_points(T, c3)[None], d[None])
    assert t3[0] == pytest.approx(0.5 - ob["offset_m"], abs=1e-5)
    # a joint is recessed
    c4 = np.array([b + p["joint_m"] / 2, -0.5, ob["course"] * (Hb + p["joint_m"]) + Hb / 2])
    t4, _ = _raycast(m, apply_points(T, c4)[None], d[None])
    assert t4[0] == pytest.approx(0.5 + p["mortar_recess_m"], abs=1e-5)


def _course_spans(p, c):
    Lb, j, nb = p["block_size_m"][0], p["joint_m"], p["blocks_per_course"]
    W = nb * Lb + (nb - 1) * j
    pitch = Lb + j
    shift = 0.5 * pitch if (p["bond"] == "running" and c % 2 == 1) else 0.0
    out = []
    for x0 in np.arange(-1, nb + 1) * pitch + shift:
        a, b = max(x0, 0.0), min(x0 + Lb, W)
        if b - a > 1e-9:
            out.append((a, b))
    return out


def test_export_round_trip(tmp_path):
    j = _jig("test_jig")
    m = _mesh("test_jig")
    lo, hi = m.bounds()
    for suffix in (".ply", ".stl"):
        path = j.export_mesh(tmp_path / f"jig{suffix}")
        back = o3d.io.read_triangle_mesh(str(path))
        assert len(back.triangles) == m.n_triangles
        if suffix == ".ply":
            assert len(back.vertices) == m.n_vertices
        else:
            back.remove_duplicated_vertices()
            # touching objects share coincident vertices once STL has forgotten the indexing
            assert len(back.vertices) <= m.n_vertices and len(back.vertices) > 0.9 * m.n_vertices
        v = np.asarray(back.vertices)
        assert np.allclose(v.min(axis=0), lo, atol=1e-6) and np.allclose(v.max(axis=0), hi, atol=1e-6)
    single = load_jig("scene_tank")
    path = single.export_mesh(tmp_path / "tank.stl")
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.triangles) == _mesh("scene_tank").n_triangles
    with pytest.raises(JigModelError, match="suffix"):
        j.export_mesh(tmp_path / "jig.obj")


def test_open3d_conversions_and_raycasting():
    m = _mesh("calibration_rig_uls100")
    leg = m.to_open3d()
    assert len(leg.vertices) == m.n_vertices and leg.has_triangle_normals()
    t = m.to_open3d_tensor()
    assert t.vertex.positions.dtype == o3d.core.Dtype.Float32
    assert np.array_equal(t.triangle.object_index.numpy(), m.object_index)
    rig = _jig("calibration_rig_uls100")
    # straight down from above the bottom plate hits its top face (z = 0)
    t_hit, obj = _raycast(m, np.array([[0.0, 0.5, 1.0]]), np.array([[0.0, 0.0, -1.0]]))
    assert t_hit[0] == pytest.approx(1.0, abs=1e-6) and rig.objects[obj[0]].name == "bottom_plate"


# ------------------------------------------------------------------------------------------------
# Calibration rig design
# ------------------------------------------------------------------------------------------------

def test_target_corners_rig_match_pose():
    for name in RIGS.values():
        for tp in _jig(name).targets:
            c = tp.corners_rig()
            assert c.shape == (tp.target.cols * tp.target.rows, 3)
            assert np.allclose(c, apply_points(tp.T_rig_board, tp.target.corners_board()), atol=0)
            # the first inner corner is the board origin; corners lie on the plate's face
            assert np.allclose(c[0], tp.T_rig_board[:3, 3])
            plate = _jig(name).object(tp.plate)
            assert np.max(plate.surface_deviation(c)) < 1e-9


def rig_figures(device: str, rig=None) -> dict:
    """Visibility and laser-hit figures of a device's rig (dry, straight rays, true parameters)."""
    dev = load_device(device)
    rig = _jig(RIGS[device]) if rig is None else rig
    mesh = rig.mesh()
    cam = dev.camera
    W, H = cam.width_px, cam.height_px
    T_rig_cam = rig.mount["T_rig_head"] @ dev.T_head_cam
    T_cam_rig = invert(T_rig_cam)
    o_cam = T_rig_cam[:3, 3]
    out = {"targets": {}}
    all_q = []
    for tp in rig.targets:
        c = tp.corners_rig()
        q, valid = cam.project(apply_points(T_cam_rig, c))
        g = q.reshape(tp.target.rows, tp.target.cols, 2)
        spacing = min(np.linalg.norm(np.diff(g, axis=0), axis=-1).min(), np.linalg.norm(np.diff(g, axis=1), axis=-1).min())
        margin = min(q[:, 0].min(), q[:, 1].min(), W - 1 - q[:, 0].max(), H - 1 - q[:, 1].max())
        # the outline of the outer squares, densely (distortion bends straight edges)
        s = tp.target.square_m
        x0, y0, x1, y1 = -s, -s, tp.target.cols * s, tp.target.rows * s
        w = np.linspace(0.0, 1.0, 101)[:, None]
        outline = np.vstack([np.hstack([x0 + (x1 - x0) * w, np.full_like(w, y0)]), np.hstack([x0 + (x1 - x0) * w, np.full_like(w, y1)]),
                             np.hstack([np.full_like(w, x0), y0 + (y1 - y0) * w]), np.hstack([np.full_like(w, x1), y0 + (y1 - y0) * w])])
        outer = np.hstack([outline, np.zeros((len(outline), 1))])
        qo, vo = cam.project(apply_points(T_cam_rig, apply_points(tp.T_rig_board, outer)))
        outer_margin = min(qo[:, 0].min(), qo[:, 1].min(), W - 1 - qo[:, 0].max(), H - 1 - qo[:, 1].max())
        # occlusion: the first hit from the camera centre toward each corner is the corner on its plate
        v = c - o_cam
        dist = np.linalg.norm(v, axis=1)
        t, obj = _raycast(mesh, o_cam, v / dist[:, None])
        unoccluded = (np.abs(t - dist) < 2e-4) & (obj == rig.object_index(tp.plate))
        out["targets"][tp.name] = dict(valid=bool(valid.all()) and bool(vo.all()), margin_px=float(margin),
                                       outer_margin_px=float(outer_margin), spacing_px=float(spacing),
                                       unoccluded=int(unoccluded.sum()), n=len(c))
        all_q.append(q)
    q = np.vstack(all_q)
    cells = {(min(int((u + 0.5) / W * 8), 7), min(int((v + 0.5) / H * 6), 5)) for u, v in q}
    out["coverage"] = len(cells) / 48
    # laser fan: straight rays from the apex in the laser frame's x–z plane
    T_rig_laser = rig.mount["T_rig_head"] @ dev.T_head_laser
    half = math.radians(dev.laser.fan_angle_air_deg / 2)
    a = np.linspace(-half, half, 2001)
    d = apply_directions(T_rig_laser, np.column_stack([np.sin(a), np.zeros_like(a), np.cos(a)]))
    o_l = T_rig_laser[:3, 3]
    t, obj = _raycast(mesh, o_l, d)
    out["laser"] = {}
    for tp in rig.targets:
        sel = (obj == rig.object_index(tp.plate)) & np.isfinite(t)
        p = o_l + d[sel] * t[sel, None]
        pb = apply_points(invert(tp.T_rig_board), p)
        x0, y0, x1, y1 = tp.target.extent_m()
        inside = (pb[:, 0] >= x0) & (pb[:, 0] <= x1) & (pb[:, 1] >= y0) & (pb[:, 1] <= y1)
        p_in = p[inside]
        # the camera sees those laser points (in the image, not occluded)
        qq, vv = cam.project(apply_points(T_cam_rig, p_in))
        in_img = vv & (qq[:, 0] >= 0) & (qq[:, 0] <= W - 1) & (qq[:, 1] >= 0) & (qq[:, 1] <= H - 1)
        w = p_in - o_cam
        dw = np.linalg.norm(w, axis=1)
        tc, oc = _raycast(mesh, o_cam, w / dw[:, None])
        seen = in_img & (np.abs(tc - dw) < 2e-4)
        ps = p_in[seen]
        length = float(np.linalg.norm(ps[-1] - ps[0])) if len(ps) > 1 else 0.0
        direction = None
        if len(ps) > 2:
            _, _, Vt = np.linalg.svd(ps - ps.mean(axis=0))
            direction = Vt[0]
        out["laser"][tp.name] = dict(length_m=length, n_seen=int(seen.sum()), n_inside=int(inside.sum()),
                                     direction=direction)
    d0, d1 = (out["laser"][tp.name]["direction"] for tp in rig.targets)
    out["laser_angle_deg"] = float(np.degrees(np.arccos(min(1.0, abs(float(d0 @ d1)))))) if d0 is not None and d1 is not None else 0.0
    return out


@lru_cache(maxsize=None)
def _rig_figures(device):
    return rig_figures(device)


@pytest.mark.parametrize("device", sorted(RIGS))
def test_rig_targets_visible(device):
    f = _rig_figures(device)
    assert len(f["targets"]) >= 2
    for name, t in f["targets"].items():
        assert t["valid"], (device, name)
        assert t["margin_px"] >= 15.0, (device, name, t)
        assert t["outer_margin_px"] >= 0.0, (device, name, t)       # the outer squares are in the image
        assert t["spacing_px"] >= 12.0, (device, name, t)
        assert t["unoccluded"] == t["n"], (device, name, t)          # (c) nothing hides a corner
    assert f["coverage"] >= 0.60, (device, f["coverage"])


@pytest.mark.parametrize("device", sorted(RIGS))
def test_rig_laser_hits_both_targets(device):
    f = _rig_figures(device)
    rig = _jig(RIGS[device])
    for tp in rig.targets:
        L = f["laser"][tp.name]
        assert L["n_seen"] > 100, (device, tp.name, L)
        assert L["length_m"] >= 0.25, (device, tp.name, L)           # a long, visible line on each target
    assert f["laser_angle_deg"] >= 45.0, f["laser_angle_deg"]       # clearly non-parallel


def test_rig_plates_not_parallel():
    for name in RIGS.values():
        n0, n1 = (tp.normal_rig() for tp in _jig(name).targets)
        assert abs(float(n0 @ n1)) < math.cos(math.radians(45))


# ------------------------------------------------------------------------------------------------
# Test jig
# ------------------------------------------------------------------------------------------------

def _feature_points(j, f):
    d = f.definition
    if f.kind == "length":
        return np.array([d["from_centre_jig_m"], d["to_centre_jig_m"]])
    if f.kind in ("sphere_diameter", "sphere_form"):
        return np.array([d["centre_jig_m"]])
    if f.kind == "sphere_spacing":
        return np.array([d["from_centre_jig_m"], d["to_centre_jig_m"]])
    if f.kind in ("flatness", "plane"):
        return np.array([d["point_jig_m"]])
    return np.zeros((0, 3))


def test_test_jig_features():
    j = _jig("test_jig")
    kinds = [f.kind for f in j.features]
    lengths = [f for f in j.features if f.kind == "length"]
    assert len(lengths) >= 12
    for rc in ("near", "far"):
        for direction in (("horizontal",), ("vertical", "along_slope")):
            sel = [f for f in lengths if f.range_class == rc and f.definition["direction"] in direction]
            assert len(sel) == 3, (rc, direction)
    for k in ("sphere_diameter", "sphere_form", "sphere_spacing", "flatness"):
        assert k in kinds
    for f in lengths:
        assert f.nominal_mm == pytest.approx(150.0) and f.tolerance_mm == pytest.approx(1.0)
        a, b = j.object(f.definition["from"]), j.object(f.definition["to"])
        # the stated centres are the centres of the bosses' front faces, 150 mm apart
        for o, key in ((a, "from_centre_jig_m"), (b, "to_centre_jig_m")):
            front = apply_points(o.T_frame_obj, [0, 0, -o.params["size_m"][2] / 2])
            assert np.allclose(front, f.definition[key], atol=2e-6)
        assert np.linalg.norm(np.subtract(f.definition["to_centre_jig_m"], f.definition["from_centre_jig_m"])) * 1e3 \
            == pytest.approx(f.nominal_mm, abs=1e-3)
    ps = j.feature("PS")
    sph = j.object(ps.definition["objects"][0])
    assert 2e3 * sph.params["radius_m"] == pytest.approx(ps.nominal_mm, abs=1e-4)
    assert ps.uncertainty_mm <= 0.005
    sd = j.feature("SD")
    ca, cb = (j.object(n).T_frame_obj[:3, 3] for n in sd.definition["objects"])
    assert np.linalg.norm(ca - cb) * 1e3 == pytest.approx(sd.nominal_mm, abs=1e-3)
    fl = j.object(j.feature("F").definition["objects"][0])
    assert 0.35 <= fl.params["size_m"][0] <= 0.45 and 0.25 <= fl.params["size_m"][1] <= 0.35


def test_test_jig_features_in_view_when_the_head_sweeps():
    """Distances and angles from the body origin; visibility from the motor axis (raycast)."""
    j = _jig("test_jig")
    dev = load_device("uls100")
    lo, hi = dev.head.sector_deg
    T_body_jig = invert(j.mount["T_jig_body"])
    assert np.allclose(j.mount["T_jig_body"][:3, 2], [0, 0, 1])           # body z = motor axis, up
    mesh = _mesh("test_jig")
    o_jig = j.mount["T_jig_body"][:3, 3]
    for f in j.features:
        pts = _feature_points(j, f)
        if not len(pts):
            continue
        p = apply_points(T_body_jig, pts)
        r = np.linalg.norm(p, axis=1)
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
        assert np.all((r >= 0.4) & (r <= 1.1)), (f.name, r)
        assert np.all((az > lo + 3) & (az < hi - 3)), (f.name, az)
        assert np.all(np.abs(el) < 22.0), (f.name, el)                    # inside the ±25° water fan
        if f.range_class == "near":
            assert np.all(np.abs(r - 0.5) <= 0.1), (f.name, r)
        if f.range_class == "far":
            assert np.all(np.abs(r - 1.0) <= 0.15), (f.name, r)
        if f.kind in ("length", "flatness", "plane"):
            # nothing between the head and the point (seen from the motor axis at head height)
            v = pts - o_jig
            dist = np.linalg.norm(v, axis=1)
            t, _ = _raycast(mesh, o_jig, v / dist[:, None])
            assert np.all(np.abs(t - dist) < 1e-4), f.name
    # spheres: their front points are visible
    for name in ("sphere", "bar_sphere_a", "bar_sphere_b"):
        o = j.object(name)
        c = o.T_frame_obj[:3, 3]
        v = c - o_jig
        dist = np.linalg.norm(v)
        t, obj = _raycast(mesh, o_jig, (v / dist)[None])
        assert t[0] == pytest.approx(dist - o.params["radius_m"], abs=1e-4) and j.objects[obj[0]].name == name


# ------------------------------------------------------------------------------------------------
# Scenes
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", SCENES)
def test_scenes_face_the_scanner(name):
    """The scene lies in front of the mounted scanner, within its range, over the sweep."""
    j = _jig(name)
    assert j.kind == "scene"
    T = j.mount["T_scene_body"]
    assert np.allclose(T[:3, 2], [0, 0, 1], atol=1e-9)
    mesh = _mesh(name)
    o = T[:3, 3]
    az = np.radians(np.linspace(-40, 40, 17))
    el = np.radians(np.linspace(-8, 8, 5))
    A, E = np.meshgrid(az, el)
    d_body = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    t, obj = _raycast(mesh, o, apply_directions(T, d_body))
    hit = np.isfinite(t)
    assert hit.mean() >= 0.8, (name, hit.mean())                      # (the wall has a hole)
    assert np.all((t[hit] > 0.3) & (t[hit] < 2.0)), (name, t[hit].min(), t[hit].max())
    main = {"scene_pipe": "pipe", "scene_block_wall": "wall", "scene_tank": "wall_end_far"}[name]
    straight = obj.reshape(A.shape)[2, 8]
    assert j.objects[straight].name == main
