"""Rendering on several cores (`ulscal.sim.parallel`) and the smooth splat of the backscatter glow.

The station folder rendered by worker processes must be the same bytes as the one rendered in
one process; the smooth splat must keep `splat`'s energy and centroids and stay within a few per
cent of its images for wide footprints.
"""

from __future__ import annotations

import operator

import numpy as np
import pytest

from ulscal.sim.parallel import run_ordered, worker_count
from ulscal.sim.splat import splat, splat_smooth


def test_run_ordered_keeps_the_order_of_its_jobs_and_counts_them():
    jobs = [(k, 3) for k in range(12)]
    done = []
    got = list(run_ordered(operator.mul, jobs, workers=2, on_done=lambda: done.append(1)))
    assert got == [3 * k for k in range(12)]
    assert len(done) == 12
    assert list(run_ordered(operator.mul, jobs, workers=1)) == got


def test_an_exception_in_a_worker_reaches_the_caller():
    with pytest.raises(ZeroDivisionError):
        list(run_ordered(operator.truediv, [(1, 1), (1, 0), (2, 1)], workers=2))


def test_worker_count_follows_the_environment(monkeypatch):
    monkeypatch.setenv("ULSCAL_WORKERS", "3")
    assert worker_count() == 3
    assert worker_count(2) == 2
    monkeypatch.setenv("ULSCAL_WORKERS", "1")
    assert worker_count(10) == 1
    for bad in ("0", "-2", "two"):
        monkeypatch.setenv("ULSCAL_WORKERS", bad)
        with pytest.raises(ValueError, match="ULSCAL_WORKERS"):
            worker_count()
    monkeypatch.delenv("ULSCAL_WORKERS")
    assert worker_count() >= 1


def test_a_station_rendered_by_two_workers_is_the_same_bytes_as_by_one(tmp_path):
    from ulscal.sim.station import simulate_station

    kw = dict(n_boards=2, seed=3, progress=False, rig_slides=(0.0, 0.015))
    a = simulate_station("uls100", tmp_path / "one", workers=1, **kw)
    b = simulate_station("uls100", tmp_path / "two", workers=2, **kw)
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert fa == fb and len(fa) >= 2 + 4 + 2 + 1         # boards, rig pairs, head frames, station.json
    for rel in fa:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_smooth_splat_keeps_energy_and_centroid_and_stays_close_to_the_exact_splat():
    rng = np.random.default_rng(7)
    n = 3000
    q = np.column_stack([rng.uniform(25, 95, n), rng.uniform(25, 75, n)])     # ≥ 8 σ from the edges
    w = rng.uniform(0.1, 2.0, n)
    s = rng.uniform(0.5, 3.0, n)
    exact = splat((100, 120), q, w, s)
    smooth = splat_smooth((100, 120), q, w, s)
    assert smooth.sum() == pytest.approx(w.sum(), rel=1e-9)          # all well inside: nothing lost
    assert exact.sum() == pytest.approx(w.sum(), rel=1e-6)
    v, u = np.mgrid[0:100, 0:120]
    for img in (exact, smooth):
        assert (img * u).sum() / img.sum() == pytest.approx((w * q[:, 0]).sum() / w.sum(), abs=1e-4)
        assert (img * v).sum() / img.sum() == pytest.approx((w * q[:, 1]).sum() / w.sum(), abs=1e-4)
    assert np.abs(smooth - exact).sum() / exact.sum() < 0.05
    # a footprint leaving the image loses its energy outside, as in splat
    edge = splat_smooth((20, 20), [[0.0, 10.0]], [1.0], [2.0])
    assert 0.4 < edge.sum() < 0.65
    with pytest.raises(ValueError, match="0.5"):
        splat_smooth((20, 20), [[5.0, 5.0]], [1.0], [0.3])


def test_the_emulator_s_profiles_rendered_by_two_workers_are_the_same():
    from ulscal.optics.water import Water
    from ulscal.scanner.device import load_device
    from ulscal.sim.emulator import CachedSource, RenderedSource
    from ulscal.sim.scene import scene_from_spec

    dev = load_device("uls100")
    spec = "wall:0.9:10"
    one = RenderedSource(dev, scene_from_spec(spec)[0], water=Water(10.0, 35.0), seed=4)
    kw = dict(exposure_us=one.default_exposure_us(), threshold_dn=10.0, gain_db=0.0, laser_power_pct=100, laser_on=True)
    two = CachedSource(RenderedSource(dev, scene_from_spec(spec)[0], water=Water(10.0, 35.0), seed=4, workers=2,
                                      scene_spec=spec, exposure_us=kw["exposure_us"]))
    steps = list(range(-60, 60, 15))
    a = list(one.profiles(steps, -1, **kw))
    two.profile(steps[3], -1, **kw)                       # one already cached: the rest from the workers
    b = list(two.profiles(steps, -1, **kw))
    assert [r.step for r in b] == steps
    for x, y in zip(a, b):
        assert np.array_equal(x.u_px, y.u_px) and np.array_equal(x.peak_dn, y.peak_dn)
        assert np.array_equal(x.quality, y.quality) and x.direction == y.direction == -1
    assert np.count_nonzero(a[0].quality) > 100                 # the wall's stripe, not empty rows
    line = two.profiles(list(range(100, 400, 5)), 1, **kw)
    next(line)
    line.close()                                                 # a stopped scan: the pool is shut down
    with pytest.raises(ValueError, match="scene_spec"):
        RenderedSource(dev, scene_from_spec(spec)[0], workers=2)
