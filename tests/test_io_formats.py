"""The exchange formats of `ulscal convert --out`: PCD, XYZ, LAZ, ROS 2 bags (MCAP), float32
PLY/PCD relative to an offset, normals — each read back by an independent reader (Open3D,
numpy, laspy, rosbags) and by ulscal's `read_cloud`; atomic writes (a failing or SIGTERM'ed
writer leaves the previous file and no temp file)."""

import importlib
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from test_capture_convert import scan  # noqa: F401  (the module's capture fixture)

from ulscal.cli.main import main
from ulscal.io.cloud_meta import cloud_meta_path
from ulscal.io.clouds import CloudFormatError, read_cloud, write_cloud, write_cloud_chunks

N = 3000
OFFSET_TRUE = np.array([12.3, -4.7, 2.2])


@pytest.fixture(scope="module")
def cloud():
    """A plane patch 12 m from the origin (float32 needs the offset there) with attributes."""
    rng = np.random.default_rng(7)
    uv = rng.uniform(-1.5, 1.5, (N, 2))
    xyz = OFFSET_TRUE + np.column_stack([uv, 0.3 * uv[:, 0] - 0.2 * uv[:, 1]]) + rng.normal(0, 1e-4, (N, 3))
    return {"xyz": xyz, "intensity": rng.uniform(0, 4000, N), "range_m": rng.uniform(0.5, 3.0, N),
            "sigma_m": rng.uniform(1e-5, 1e-3, N), "frame": np.repeat(np.arange(30), N // 30),
            "row_px": np.tile(np.arange(N // 30), 30)}


def chunks_of(c, k=3):
    cuts = np.linspace(0, N, k + 1).astype(int)
    return [{key: v[a:b] for key, v in c.items()} for a, b in zip(cuts[:-1], cuts[1:])]


def header_offset_of(path) -> np.ndarray:
    """The offset from the file's header comment, parsed here (not by ulscal)."""
    for line in open(path, "rb").read(4096).decode("ascii", "replace").splitlines():
        if "ulscal coordinate_offset_m" in line:
            return np.array([float(v) for v in line.split("coordinate_offset_m")[1].split()[:3]])
    raise AssertionError(f"{path}: no coordinate offset comment")


def meta_sidecar(path):
    return {cloud_meta_path(path): json.dumps({"schema": "ulscal.cloudmeta/1"}) + "\n"}


def o3d_attributes(path):
    import open3d as o3d

    t = o3d.t.io.read_point_cloud(str(path))
    return {k: t.point[k].numpy().reshape(len(t.point.positions), -1).squeeze(-1) if k != "positions"
            else t.point[k].numpy() for k in t.point}


# ----------------------------------------------------------------------------- PCD, PLY float32
def test_pcd_float64_reads_back_exactly_in_open3d(cloud, tmp_path):
    import open3d as o3d

    p = write_cloud_chunks(tmp_path / "c.pcd", chunks_of(cloud), sidecars=meta_sidecar(tmp_path / "c.pcd"),
                           float32=False)
    assert len(o3d.io.read_point_cloud(str(p)).points) == N       # (Open3D's legacy reader zeroes F 8 positions)
    a = o3d_attributes(p)                                          # the tensor reader reads them: lossless
    assert np.array_equal(a["positions"], cloud["xyz"])
    for k in ("intensity", "range_m", "sigma_m", "frame", "row_px"):
        assert np.array_equal(a[k], cloud[k]), k
    r = read_cloud(p)
    assert all(np.array_equal(r[k], cloud[k]) for k in cloud)
    assert "coordinate_offset_m" not in json.loads(cloud_meta_path(p).read_text())


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_float32_keeps_micrometres_relative_to_the_recorded_offset(cloud, tmp_path, suffix):
    import open3d as o3d

    p = tmp_path / f"c{suffix}"
    write_cloud_chunks(p, chunks_of(cloud), float32=True, sidecars=meta_sidecar(p))
    offset = header_offset_of(p)
    assert np.array_equal(offset, np.round(cloud["xyz"].mean(axis=0)))
    assert json.loads(cloud_meta_path(p).read_text())["coordinate_offset_m"] == offset.tolist()
    legacy = np.asarray(o3d.io.read_point_cloud(str(p)).points)
    err_o3d = np.abs(legacy + offset - cloud["xyz"]).max()
    a = o3d_attributes(p)
    assert a["positions"].dtype == np.float32
    assert np.abs(a["positions"] + offset - cloud["xyz"]).max() == err_o3d
    for k in ("intensity", "range_m", "sigma_m", "frame", "row_px"):
        assert np.array_equal(a[k], cloud[k]), k
    err_own = np.abs(read_cloud(p)["xyz"] - cloud["xyz"]).max()
    print(f"{suffix} float32: max |error| Open3D {err_o3d:.2e} m, read_cloud {err_own:.2e} m")
    assert err_o3d < 1e-6 and err_own < 1e-6                           # |xyz − offset| < 3 m: ulp/2 < 0.12 µm
    f64 = write_cloud_chunks(tmp_path / f"d{suffix}", chunks_of(cloud), float32=False)
    assert p.stat().st_size < 0.85 * f64.stat().st_size
    if suffix == ".pcd":                                                # the PCD default where precision allows
        assert write_cloud(tmp_path / "e.pcd", cloud).read_bytes() == p.read_bytes()


def test_float32_is_refused_where_it_would_lose_micrometres(cloud, tmp_path):
    far = dict(cloud, xyz=cloud["xyz"].copy())
    far["xyz"][0] += 500.0
    with pytest.raises(CloudFormatError, match="float32"):
        write_cloud(tmp_path / "far.pcd", far, float32=True)
    assert "coordinate_offset_m" not in write_cloud(tmp_path / "far.pcd", far).read_text("latin-1")  # default: f64
    (tmp_path / "far.pcd").unlink()
    with pytest.raises(CloudFormatError, match="float32"):
        write_cloud(tmp_path / "c.las", cloud, float32=True)
    with pytest.raises(CloudFormatError, match="bag messages"):
        write_cloud(tmp_path / "c.mcap", cloud, bag_messages="frame")
    assert not list(tmp_path.iterdir())


def test_write_cloud_and_write_cloud_chunks_write_the_same_files(cloud, tmp_path):
    for suffix in (".pcd", ".xyz"):
        for f32 in ((False, True) if suffix == ".pcd" else (False,)):
            a = write_cloud(tmp_path / f"a{f32}{suffix}", cloud, float32=f32)
            b = write_cloud_chunks(tmp_path / f"b{f32}{suffix}", chunks_of(cloud, 5), float32=f32)
            assert a.read_bytes() == b.read_bytes()


# ----------------------------------------------------------------------------- XYZ
def test_xyz_reads_back_with_numpy_loadtxt(cloud, tmp_path):
    p = write_cloud_chunks(tmp_path / "c.xyz", chunks_of(cloud))
    first = p.read_text().splitlines()[0]
    assert first.startswith("#") and first.split(":")[1].split() == ["x", "y", "z", *list(cloud)[1:]]
    rows = np.loadtxt(p)
    err = np.abs(rows[:, :3] - cloud["xyz"]).max()
    print(f".xyz: max |error| numpy.loadtxt {err:.2e} m")
    assert err <= 5e-7 + 1e-12                                          # %.6f: half a micrometre
    for i, k in enumerate(list(cloud)[1:], start=3):
        np.testing.assert_allclose(rows[:, i], cloud[k], rtol=1e-9, err_msg=k)
    r = read_cloud(p)
    assert np.abs(r["xyz"] - cloud["xyz"]).max() <= 5e-7 + 1e-12
    assert np.array_equal(r["frame"], cloud["frame"]) and r["frame"].dtype.kind == "i"


# ----------------------------------------------------------------------------- LAZ
def test_laz_is_compressed_las_and_reads_back_with_laspy(cloud, tmp_path):
    import laspy

    p = write_cloud_chunks(tmp_path / "c.laz", chunks_of(cloud))
    las_size = write_cloud(tmp_path / "c.las", cloud).stat().st_size
    with laspy.open(str(p)) as rd:
        assert rd.header.are_points_compressed
    las = laspy.read(str(p))
    xyz = np.column_stack([las.x, las.y, las.z])
    err = np.abs(xyz - cloud["xyz"]).max()
    print(f".laz: max |error| laspy {err:.2e} m")
    assert err <= 0.5e-5 + 1e-9                                         # LAS scale 0.01 mm
    assert np.array_equal(np.asarray(las.intensity), np.rint(cloud["intensity"]).astype(np.uint16))
    for k in ("range_m", "sigma_m", "frame", "row_px"):
        np.testing.assert_array_equal(np.asarray(las[k]), cloud[k].astype(np.float64), err_msg=k)
    assert p.stat().st_size < las_size
    r = read_cloud(p)
    assert np.abs(r["xyz"] - cloud["xyz"]).max() <= 0.5e-5 + 1e-9


# ----------------------------------------------------------------------------- ROS 2 bag
def rosbag_messages(path):
    """(frame_id, stamp ns, {field: array}) of every PointCloud2 message, decoded here with numpy."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    out = []
    with Reader(path) as r:
        for conn, t, raw in r.messages():
            assert conn.msgtype == "sensor_msgs/msg/PointCloud2" and conn.topic == "/ulscal/points"
            m = ts.deserialize_cdr(raw, conn.msgtype)
            assert m.height == 1 and not m.is_bigendian and m.row_step == m.point_step * m.width
            assert all(f.datatype == 7 and f.count == 1 for f in m.fields)            # FLOAT32
            dt = np.dtype({"names": [f.name for f in m.fields], "formats": ["<f4"] * len(m.fields),
                           "offsets": [f.offset for f in m.fields], "itemsize": m.point_step})
            rec = np.frombuffer(bytes(m.data), dtype=dt)
            out.append((m.header.frame_id, m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, t,
                        {f.name: rec[f.name] for f in m.fields}))
    return out


@pytest.mark.parametrize("per", ["profile", "scan"])
def test_ros2_bag_reads_back_with_rosbags(cloud, tmp_path, per):
    p = write_cloud_chunks(tmp_path / "c.mcap", chunks_of(cloud), bag_messages=per, sidecars=meta_sidecar(
        tmp_path / "c.mcap"))
    msgs = rosbag_messages(p)
    assert len(msgs) == (30 if per == "profile" else 1)
    assert {m[0] for m in msgs} == {"ulscal_body"} and {m[1] for m in msgs} == {0} == {m[2] for m in msgs}
    f = {k: np.concatenate([m[3][k] for m in msgs]) for k in msgs[0][3]}
    assert list(f) == ["x", "y", "z", "intensity", "range", "sigma"]
    xyz = np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float64)
    err = np.abs(xyz - cloud["xyz"]).max()
    print(f".mcap ({per}): max |error| rosbags {err:.2e} m")
    assert err < 1e-6                                                   # float32 at ≤ 15 m: ulp/2 ≈ 0.5 µm
    for name, key in (("intensity", "intensity"), ("range", "range_m"), ("sigma", "sigma_m")):
        np.testing.assert_array_equal(f[name], cloud[key].astype(np.float32), err_msg=name)
    if per == "profile":
        assert [m[3]["x"].size for m in msgs] == [N // 30] * 30
    r = read_cloud(p)
    assert np.array_equal(r["xyz"], xyz) and r["_frame_id"] == "ulscal_body"


def test_ros2_bag_frame_id_and_stamps(cloud, tmp_path):
    c = dict(cloud, timestamp_us=cloud["frame"].astype(np.int64) * 1_500_000 + 7)
    p = write_cloud(tmp_path / "c.mcap", c, frame_id="scanner")
    msgs = rosbag_messages(p)
    assert {m[0] for m in msgs} == {"scanner"}
    assert [m[1] for m in msgs] == [m[2] for m in msgs] == [(k * 1_500_000 + 7) * 1000 for k in range(30)]


# ----------------------------------------------------------------------------- normals
def test_normals_are_estimated_and_read_by_open3d(cloud, tmp_path):
    import open3d as o3d

    p = write_cloud_chunks(tmp_path / "n.ply", chunks_of(cloud), normals=True)
    n = np.asarray(o3d.io.read_point_cloud(str(p)).normals)           # Open3D maps nx ny nz to normals
    assert n.shape == (N, 3)
    plane = np.cross([1.0, 0.0, 0.3], [0.0, 1.0, -0.2])
    plane /= np.linalg.norm(plane)
    assert np.abs(np.abs(n @ plane) - 1).max() < 0.05                  # the plane's normal (noise 0.1 mm)
    assert np.all(np.einsum("ij,ij->i", n, -cloud["xyz"]) > 0)         # oriented towards the scanner (origin)
    r = read_cloud(p)
    np.testing.assert_allclose(np.column_stack([r["nx"], r["ny"], r["nz"]]), n, atol=1e-12)
    laz = read_cloud(write_cloud(tmp_path / "n.laz", cloud, normals=True))
    np.testing.assert_allclose(np.column_stack([laz["nx"], laz["ny"], laz["nz"]]), n, atol=1e-12)


# ----------------------------------------------------------------------------- atomic writes
FAILING = {".pcd": "ulscal.io.cloud_formats.stream_records", ".ply": "ulscal.io.cloud_formats.stream_records",
           ".xyz": "ulscal.io.cloud_formats.write_xyz_chunks", ".laz": "ulscal.io.clouds._write_las",
           ".mcap": "ulscal.io.cloud_formats.write_bag"}


def _partial_then(exc):
    """A writer that writes part of its file (an open file, or the temp path), then raises
    ``exc`` — or, for ``"SIGTERM"``, sends itself SIGTERM."""
    def writer(*args, **kwargs):
        import os
        import signal
        import time
        from pathlib import Path

        f = next((a for a in args if hasattr(a, "write")), None)
        if f is not None:
            f.write(b"partial")
        else:
            next(a for a in args if isinstance(a, Path) and ".tmp-" in a.name).write_bytes(b"partial")
        if exc == "SIGTERM":
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(10)
        raise exc
    return writer


@pytest.mark.parametrize("suffix", sorted(FAILING))
def test_a_failing_writer_leaves_the_previous_file_and_no_temp_file(cloud, tmp_path, monkeypatch, suffix):
    p = tmp_path / f"c{suffix}"
    p.write_bytes(b"previous")
    cloud_meta_path(p).write_text("previous meta")
    mod, name = FAILING[suffix].rsplit(".", 1)
    monkeypatch.setattr(importlib.import_module(mod), name, _partial_then(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        write_cloud_chunks(p, chunks_of(cloud), sidecars=meta_sidecar(p), float32=suffix == ".ply")
    assert p.read_bytes() == b"previous" and cloud_meta_path(p).read_text() == "previous meta"
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted([p.name, cloud_meta_path(p).name])


SIGTERM_RUNNER = textwrap.dedent("""
    import sys, importlib
    sys.path.insert(0, sys.argv[1])
    import test_io_formats as t
    mod, name = t.FAILING[sys.argv[2]].rsplit(".", 1)
    setattr(importlib.import_module(mod), name, t._partial_then("SIGTERM"))
    from ulscal.cli.main import main
    sys.exit(main(sys.argv[3:]))
""")


@pytest.mark.parametrize("suffix", [".pcd", ".mcap"])
def test_sigterm_during_convert_leaves_the_previous_pair(scan, tmp_path, suffix):  # noqa: F811
    import pathlib

    out = tmp_path / f"c{suffix}"
    out.write_bytes(b"previous")
    cloud_meta_path(out).write_text("previous meta")
    argv = ["convert", str(scan["path"]), "--cal", str(scan["cal_path"]), "--out", str(out), "--no-progress"]
    proc = subprocess.run([sys.executable, "-c", SIGTERM_RUNNER, str(pathlib.Path(__file__).parent), suffix, *argv],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 143, proc.stderr
    assert out.read_bytes() == b"previous" and cloud_meta_path(out).read_text() == "previous meta"
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted([out.name, cloud_meta_path(out).name])


# ----------------------------------------------------------------------------- ulscal convert
def test_convert_writes_every_new_format_from_a_capture(scan, tmp_path, capsys):  # noqa: F811
    import laspy
    import open3d as o3d

    base = ["convert", str(scan["path"]), "--cal", str(scan["cal_path"]), "--no-progress", "--no-blur-correction"]
    assert main([*base, "--out", str(tmp_path / "ref.ply")]) == 0
    ref = read_cloud(tmp_path / "ref.ply")
    n = ref["xyz"].shape[0]
    assert main([*base, "--out", str(tmp_path / "c.pcd"), "--float32", "--normals", "--chunk-profiles", "2"]) == 0
    off = header_offset_of(tmp_path / "c.pcd")
    meta = json.loads(cloud_meta_path(tmp_path / "c.pcd").read_text())
    assert meta["coordinate_offset_m"] == off.tolist() and meta["n_points"] == n
    pts = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "c.pcd")).points) + off
    assert np.abs(pts - ref["xyz"]).max() < 1e-6
    own = read_cloud(tmp_path / "c.pcd")
    assert {"nx", "ny", "nz", "quality", "frame"} <= set(own)
    assert np.allclose(np.linalg.norm(np.column_stack([own["nx"], own["ny"], own["nz"]]), axis=1), 1)
    assert main([*base, "--out", str(tmp_path / "c.xyz")]) == 0
    assert np.abs(np.loadtxt(tmp_path / "c.xyz")[:, :3] - ref["xyz"]).max() <= 5e-7 + 1e-12
    assert main([*base, "--out", str(tmp_path / "c.laz")]) == 0
    las = laspy.read(str(tmp_path / "c.laz"))
    assert np.abs(np.column_stack([las.x, las.y, las.z]) - ref["xyz"]).max() <= 0.5e-5 + 1e-9
    assert main([*base, "--out", str(tmp_path / "c.mcap"), "--frame-id", "uls100_body"]) == 0
    msgs = rosbag_messages(tmp_path / "c.mcap")
    assert len(msgs) == len(np.unique(ref["frame"])) and {m[0] for m in msgs} == {"uls100_body"}
    got = np.concatenate([np.column_stack([m[3]["x"], m[3]["y"], m[3]["z"]]) for m in msgs])
    order = np.argsort(ref["frame"], kind="stable")
    assert np.abs(got - ref["xyz"][order]).max() < 1e-6
    assert main([*base, "--out", str(tmp_path / "c.las"), "--float32"]) == 2
    assert "float32" in capsys.readouterr().err and not (tmp_path / "c.las").exists()
