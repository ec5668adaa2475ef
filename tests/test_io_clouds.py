"""Point-cloud files: write–read round trips keep xyz (within the format's resolution) and intensity."""

import numpy as np
import pytest

from ulscal.geometry.transforms import transform_from_rotvec
from ulscal.io.clouds import CloudFormatError, read_cloud, write_cloud


@pytest.fixture
def cloud():
    rng = np.random.default_rng(0)
    n = 5000
    return {"xyz": rng.uniform(-2, 2, (n, 3)), "intensity": rng.integers(0, 4096, n).astype(float),
            "sigma_m": rng.uniform(1e-4, 3e-3, n), "frame": rng.integers(0, 50, n)}


def test_ply_round_trip_keeps_everything(tmp_path, cloud):
    back = read_cloud(write_cloud(tmp_path / "c.ply", cloud))
    np.testing.assert_array_equal(back["xyz"], cloud["xyz"])
    np.testing.assert_array_equal(back["intensity"], cloud["intensity"])
    np.testing.assert_array_equal(back["sigma_m"], cloud["sigma_m"])
    np.testing.assert_array_equal(back["frame"], cloud["frame"])


def test_e57_round_trip_with_scan_pose(tmp_path, cloud):
    T = transform_from_rotvec([0.1, -0.2, 0.3], [1.0, 2.0, -0.5])
    back = read_cloud(write_cloud(tmp_path / "c.e57", cloud, T_world_body=T))
    np.testing.assert_allclose(back["xyz"], cloud["xyz"], atol=1e-12)
    np.testing.assert_allclose(back["intensity"], cloud["intensity"])
    np.testing.assert_allclose(back["_T_world_body"], T, atol=1e-12)


def test_las_round_trip_within_resolution(tmp_path, cloud):
    back = read_cloud(write_cloud(tmp_path / "c.las", cloud))
    assert np.max(np.abs(back["xyz"] - cloud["xyz"])) <= 0.5e-5 + 1e-12      # 0.01 mm grid
    np.testing.assert_array_equal(back["intensity"], cloud["intensity"])
    np.testing.assert_allclose(back["sigma_m"], cloud["sigma_m"])


def test_bad_files_and_formats(tmp_path, cloud):
    with pytest.raises(CloudFormatError, match="unknown cloud format"):
        write_cloud(tmp_path / "c.txt", cloud)
    with pytest.raises(CloudFormatError, match=r"\(N, 3\)"):
        write_cloud(tmp_path / "c.ply", {"xyz": np.zeros((3, 2))})
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"not a las file")
    with pytest.raises(CloudFormatError, match="not a readable"):
        read_cloud(bad)
    with pytest.raises(CloudFormatError, match="no such file"):
        read_cloud(tmp_path / "missing.e57")


def test_damaged_plys_are_errors_never_points(tmp_path, cloud):
    """A truncated binary PLY, a header that promises more vertices than the file holds and a
    malformed ASCII PLY are refused (never read as points at 0 or as uninitialised values)."""
    good = write_cloud(tmp_path / "g.ply", cloud)
    data = good.read_bytes()
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(CloudFormatError, match="truncated PLY.*promises 5000 vertices"):
        read_cloud(tmp_path / "half.ply")
    head = data[: data.index(b"end_header")].decode()
    more = head.replace("element vertex 5000", "element vertex 6000").encode() + data[data.index(b"end_header"):]
    (tmp_path / "more.ply").write_bytes(more)
    with pytest.raises(CloudFormatError, match="promises 6000 vertices, the file holds 5000"):
        read_cloud(tmp_path / "more.ply")
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                      "property float z\nend_header\n0 0 0\n1 1 x\n2 2 2\n")
    with pytest.raises(CloudFormatError, match="malformed ASCII"):
        read_cloud(tmp_path / "bad.ply")
    (tmp_path / "short.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                        "property float z\nend_header\n0 0 0\n1 1 1\n")
    with pytest.raises(CloudFormatError, match="truncated"):
        read_cloud(tmp_path / "short.ply")
    (tmp_path / "ok.ply").write_text("ply\nformat ascii 1.0\ncomment by hand\nelement vertex 2\nproperty float x\n"
                                     "property float y\nproperty float z\nproperty uchar red\nend_header\n"
                                     "0 0 0 255\n1.5 2 3 7\n")
    c = read_cloud(tmp_path / "ok.ply")
    assert c["xyz"].tolist() == [[0, 0, 0], [1.5, 2, 3]] and c["red"].tolist() == [255, 7]


def test_plys_with_normals_and_colours_from_other_writers_read(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.normal(size=(40, 3))))
    pc.normals = o3d.utility.Vector3dVector(rng.normal(size=(40, 3)))
    pc.colors = o3d.utility.Vector3dVector(rng.uniform(size=(40, 3)))
    for ascii_ in (False, True):
        p = tmp_path / f"o3d_{ascii_}.ply"
        assert o3d.io.write_point_cloud(str(p), pc, write_ascii=ascii_)
        c = read_cloud(p)
        assert np.allclose(c["xyz"], np.asarray(pc.points), atol=1e-6)
        assert {"nx", "ny", "nz", "red", "green", "blue"} <= set(c) and c["red"].shape == (40,)


def test_report_on_a_truncated_cloud_is_exit_2_not_a_verdict(tmp_path, cloud, capsys):
    from ulscal.cli.main import main

    data = write_cloud(tmp_path / "g.ply", cloud).read_bytes()
    (tmp_path / "half.ply").write_bytes(data[: len(data) // 2])
    assert main(["report", str(tmp_path / "half.ply"), "--jig", "test_jig", "--out", str(tmp_path / "r")]) == 2
    assert "truncated PLY" in capsys.readouterr().err
    assert not (tmp_path / "r" / "report.json").exists()
