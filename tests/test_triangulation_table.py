"""The triangulation lookup table against the exact path, over every pixel of the image."""

import numpy as np
import pytest

from ulscal.optics.water import Water
from ulscal.scanner.assemble import ScannerModel
from ulscal.scanner.device import load_device
from ulscal.scanner.triangulation import TriangulationTable, default_step_px, triangulate_exact

N_SEA = Water(10.0, 35.0).refractive_index(532.0)


@pytest.fixture(scope="module", params=["uls100", "wide"])
def model(request):
    return ScannerModel.from_device(load_device(request.param), N_SEA)


def every_pixel(model, seed=0):
    """One query per pixel of the image, at a random sub-pixel column (all rows integer)."""
    cam = model.camera.camera
    U, V = np.meshgrid(np.arange(cam.width_px, dtype=float), np.arange(cam.height_px, dtype=float))
    du = np.random.default_rng(seed).uniform(-0.5, 0.5, U.size)
    return np.column_stack([U.ravel() + du, V.ravel()])


def test_table_equals_the_exact_path_on_every_pixel(model):
    tab = model.triangulation_table()
    q = every_pixel(model)
    p_e, t_e, _, ok_e = triangulate_exact(model.camera, model.fan, q, jacobian=False)
    p_t, t_t, dp_t, ok_t = model.triangulate(q)
    # the same pixels are valid (rays that miss the fan or run past 12 m are invalid in both)
    assert np.array_equal(ok_e, ok_t)
    assert 0.3 < ok_e.mean() < 1.0                     # the image holds both hits and misses
    err = np.linalg.norm(p_t - p_e, axis=1)[ok_e]
    # the Jacobian on every 5th valid pixel (the exact one costs two more evaluations)
    sub = np.flatnonzero(ok_e)[::5]
    _, _, dp_e, ok_j = triangulate_exact(model.camera, model.fan, q[sub])
    sub, dp_e = sub[ok_j], dp_e[ok_j]
    rel_j = np.linalg.norm(dp_t[sub] - dp_e, axis=1) / np.linalg.norm(dp_e, axis=1)
    print(f"\n{tab.height_px}x{tab.width_px}, step {tab.step_px:g} px, {tab.nbytes / 1e6:.1f} MB, built in "
          f"{tab.build_time_s:.2f} s; trusted {tab.trusted_fraction:.3f}; max |Δp| {err.max():.2e} m, "
          f"max |Δt| {np.abs(t_t - t_e)[ok_e].max():.2e} m, max rel |Δ∂p/∂u| {rel_j.max():.1e}")
    assert err.max() <= tab.tol_m                      # 2e-8 m: far inside the 1e-7 m budget
    assert np.abs(t_t - t_e)[ok_e].max() <= tab.tol_m
    assert rel_j.max() < 1e-5                           # the σ Jacobian too
    assert np.all(np.isfinite(p_t)) and np.all(p_t[~ok_t] == 0)
    # the table really is used: most valid pixels are served from it
    _, _, inside = tab.locate(q[:, 0], q[:, 1])
    assert inside[ok_e].mean() > 0.95


def test_table_is_exact_near_the_image_border(model):
    cam = model.camera.camera
    W, H = cam.width_px, cam.height_px
    u = np.concatenate([np.linspace(-0.5, 3.0, 15), np.linspace(W - 4.0, W - 0.5, 15)])
    v = np.array([0.0, 1.0, H - 2.0, H - 1.0, H // 2])
    U, V = np.meshgrid(u, v)
    q = np.column_stack([U.ravel(), V.ravel()])
    p_e, _, _, ok_e = triangulate_exact(model.camera, model.fan, q)
    p_t, _, _, ok_t = model.triangulate(q)
    assert np.array_equal(ok_e, ok_t)
    assert np.max(np.linalg.norm(p_t - p_e, axis=1)[ok_e]) <= 2e-8


def test_off_table_pixels_take_the_exact_path(model):
    """Non-integer rows, rows outside the image, columns outside the grid, non-finite input."""
    cam = model.camera.camera
    W, H = cam.width_px, cam.height_px
    q = np.array([[0.45 * W, 100.3], [0.5 * W, 0.5 * H + 0.25], [0.45 * W, -1.0], [0.45 * W, H],
                  [-30.0, 10.0], [W + 30.0, 10.0], [np.nan, 10.0], [0.45 * W, np.nan], [np.inf, 3.0]])
    tab = model.triangulation_table()
    _, _, inside = tab.locate(q[:, 0], q[:, 1])
    assert not inside.any()
    p_t, t_t, dp_t, ok_t = model.triangulate(q)
    p_e, t_e, dp_e, ok_e = triangulate_exact(model.camera, model.fan, q)
    assert np.array_equal(ok_t, ok_e)
    assert not ok_t[6:].any()                           # non-finite pixels: invalid, not NaN
    assert np.all(np.isfinite(p_t)) and np.all(np.isfinite(dp_t))
    np.testing.assert_allclose(p_t, p_e, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dp_t, dp_e, rtol=0, atol=1e-9)


def test_table_is_built_once_per_model_and_water():
    dev = load_device("uls100")
    m = ScannerModel.from_device(dev, N_SEA)
    tab = m.triangulation_table()
    assert m.triangulation_table() is tab                # cached on the model
    assert m.without_backlash().triangulation_table() is tab   # the kinematics do not enter
    m_fresh = ScannerModel.from_device(dev, Water(20.0, 0.0).refractive_index(532.0))
    tab_fresh = m_fresh.triangulation_table()
    assert tab_fresh is not tab
    # another water is another map: the same pixel lands elsewhere
    q = np.array([[380.0, 290.0]])
    assert np.linalg.norm(m.triangulate(q)[0] - m_fresh.triangulate(q)[0]) > 1e-3
    assert tab.build_time_s > 0 and tab.max_check_error_m <= 0.5 * tab.tol_m


def test_coarse_steps_are_certified_not_trusted_blindly():
    """A table far too coarse for 2e-8 m rejects the intervals it cannot certify and still
    returns exact results (through the fallback)."""
    m = ScannerModel.from_device(load_device("uls100"), N_SEA)
    coarse = TriangulationTable.build(m.camera, m.fan, step_px=64.0)
    fine = m.triangulation_table()
    assert coarse.trusted_fraction < 0.5 * fine.trusted_fraction
    q = every_pixel(m, seed=1)[::7]
    p_c, _, _, ok_c = coarse.lookup(m.camera, m.fan, q)
    p_e, _, _, ok_e = triangulate_exact(m.camera, m.fan, q, jacobian=False)
    assert np.array_equal(ok_c, ok_e)
    assert np.max(np.linalg.norm(p_c - p_e, axis=1)[ok_e]) <= coarse.tol_m


def test_default_step_and_bad_arguments():
    assert default_step_px(752) == 4.0 and default_step_px(1280) == 8.0 and default_step_px(100) == 1.0
    m = ScannerModel.from_device(load_device("uls100"), N_SEA)
    from ulscal.errors import DegenerateGeometryError, ShapeError

    with pytest.raises(DegenerateGeometryError, match="step_px"):
        TriangulationTable.build(m.camera, m.fan, step_px=0.0)
    with pytest.raises(DegenerateGeometryError, match="tol_m"):
        TriangulationTable.build(m.camera, m.fan, tol_m=-1.0)
    with pytest.raises(ValueError, match="method"):
        m.triangulate(np.zeros((1, 2)), method="fast")
    with pytest.raises(ShapeError, match="q_px"):
        m.triangulate(np.zeros((4, 3)))
