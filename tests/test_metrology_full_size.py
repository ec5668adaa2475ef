"""A full-resolution scan (5.5 M points) reported within the goal of the reliability issue (≤ 60 s,
≤ 2 GiB; measured by benchmarks/report_full.py): the steps that make it so — a bootstrap in
blocks, a deviation in blocks, bosses cut from a k-d tree and measured on threads, a coarse
search with a bounded number of voxels — give the results of the plain computation, and a
cloud that cannot be registered is refused without searching millions of voxels."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from ulscal.geometry.transforms import apply_points
from ulscal.jigs.models import load_jig
from ulscal.metrology import deviation, features, fits, registration
from ulscal.metrology.errors import RegistrationError
from ulscal.metrology.synthetic import simulate_jig_scan


@lru_cache(maxsize=None)
def _jig():
    return load_jig("test_jig")


@lru_cache(maxsize=None)
def _scan():
    jig = _jig()
    s = simulate_jig_scan(jig, step_deg=0.25, seed=11)
    return s, apply_points(s.T_jig_body, s.cloud["xyz"])


def test_the_range_bootstrap_in_blocks_is_the_bootstrap_in_one_piece(monkeypatch):
    g = np.random.default_rng(4)
    r = g.normal(0.0, 1e-4, 3001)
    sc = g.uniform(0.5e-4, 2e-4, r.size)
    whole = [fits.range_statistic(r, fraction=f, scales=s) for f in (0.0, 0.01) for s in (None, sc)]
    monkeypatch.setattr(fits, "_BOOT_CHUNK_VALUES", 7 * r.size + 5)       # 7 rows a block, 300 = 42·7 + 6
    blocks = [fits.range_statistic(r, fraction=f, scales=s) for f in (0.0, 0.01) for s in (None, sc)]
    assert blocks == whole
    assert whole[0][0] == pytest.approx(np.ptp(r)) and whole[1][0] < whole[0][0] * 1.0001


def test_the_deviation_in_blocks_is_the_deviation_in_one_piece(monkeypatch):
    s, p = _scan()
    kw = dict(origin_jig=s.T_jig_body[:3, 3], sigma_m=s.cloud["sigma_m"])
    one = deviation.signed_deviation(p, _jig(), **kw)
    monkeypatch.setattr(deviation, "_CHUNK_POINTS", 977)
    blocks = deviation.signed_deviation(p, _jig(), **kw)
    for k in ("signed_m", "object_index", "range_m", "incidence_rad", "valid"):
        a, b = getattr(one, k), getattr(blocks, k)
        assert a.dtype == b.dtype and np.array_equal(a, b), k
    assert one.to_dict() == blocks.to_dict()


def _context(s, p):
    c = s.cloud
    return features.MeasurementContext(p, c["sigma_m"], c["frame"], s.T_jig_body[:3, 3], _jig(),
                                       axis_jig=s.T_jig_body[:3, 2], row_px=c.get("row_px"))


def test_bosses_on_threads_from_the_kd_tree_equal_bosses_measured_alone_on_all_points(monkeypatch):
    from ulscal.metrology.bosses import measure_boss

    s, p = _scan()
    monkeypatch.setenv("ULSCAL_WORKERS", "3")
    ctx = _context(s, p)
    features._prefetch_bosses(ctx, _jig().features)
    threaded = dict(ctx._bosses)
    assert len(threaded) >= 10 and not ctx._groups
    ctx1 = _context(s, p)
    for name, b in threaded.items():
        g = dict(features._boss_group_inputs(ctx1, features._boss_group(ctx1.jig, name)))
        g.pop("local_alignment")
        g.pop("tree")                                             # every point of the group, no cut
        alone = measure_boss(g.pop("p_jig"), g.pop("sigma_m"), ctx1.jig.object(name), **g)
        assert alone.ok == b.ok and alone.message == b.message, name
        if b.ok:
            assert np.array_equal(alone.centre_jig_m, b.centre_jig_m), name
            assert np.array_equal(alone.centre_cov_m2, b.centre_cov_m2), name
            assert alone.n_face_points == b.n_face_points, name


def test_the_coarse_search_voxel_grows_until_the_cloud_is_small_enough(monkeypatch):
    import open3d as o3d

    s, _ = _scan()
    surf = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.cloud["xyz"]))
    down, voxel = registration._fpfh_voxels(surf, 0.01)          # a scan of the jig: the 1 cm voxel stays
    assert voxel == 0.01 and len(down.points) <= registration._FPFH_MAX_VOXELS // 2
    monkeypatch.setattr(registration, "_FPFH_MAX_VOXELS", 2000)
    noise = np.random.default_rng(2).uniform([-0.3, -0.3, 0.3], [0.3, 0.3, 0.9], (200_000, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(noise))
    down, voxel = registration._fpfh_voxels(pc, 0.01)
    assert len(down.points) <= 2000 and voxel > 0.02


def test_a_cloud_of_volume_noise_is_refused_after_a_bounded_search():
    noise = np.random.default_rng(1).uniform([-0.6, -0.6, 0.2], [0.6, 0.6, 1.4], (300_000, 3))
    with pytest.raises(RegistrationError, match="lies within .* of the jig model"):
        registration.register(noise, _jig())
