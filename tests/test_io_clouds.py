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
        write_cloud(tmp_path / "c.xyz", cloud)
    with pytest.raises(CloudFormatError, match=r"\(N, 3\)"):
        write_cloud(tmp_path / "c.ply", {"xyz": np.zeros((3, 2))})
    bad = tmp_path / "bad.las"
    bad.write_bytes(b"not a las file")
    with pytest.raises(CloudFormatError, match="not a readable"):
        read_cloud(bad)
    with pytest.raises(CloudFormatError, match="no such file"):
        read_cloud(tmp_path / "missing.e57")
