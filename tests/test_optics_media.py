"""Snell's law, water and glass: values from the literature, validity ranges, TIR."""

import numpy as np
import pytest

from ulscal.errors import OutOfRangeError, TotalInternalReflectionError
from ulscal.optics import glass, snell, water


def test_pure_water_sodium_d_line():
    # Handbook value for pure water at 20 °C, 589.3 nm: 1.33299.
    n = float(water.refractive_index_water(20.0, 0.0, 589.3))
    assert abs(n - 1.33299) < 2e-4


def test_seawater_cold_is_denser_optically():
    d = float(water.refractive_index_water(0.0, 35.0, 532.0) - water.refractive_index_water(20.0, 0.0, 532.0))
    assert 0.007 < d < 0.009


def test_index_trends():
    # n falls with temperature and wavelength, rises with salinity
    assert water.refractive_index_water(5, 0, 532) > water.refractive_index_water(25, 0, 532)
    assert water.refractive_index_water(20, 0, 450) > water.refractive_index_water(20, 0, 650)
    assert water.refractive_index_water(20, 30, 532) > water.refractive_index_water(20, 0, 532)
    grid = water.refractive_index_water(np.linspace(0, 30, 4)[:, None], np.linspace(0, 35, 3)[None, :], 532.0)
    assert grid.shape == (4, 3)


@pytest.mark.parametrize("T,S,L", [(-1, 0, 532), (31, 0, 532), (20, 36, 532), (20, 0, 399), (20, 0, 701), (np.nan, 0, 532)])
def test_index_out_of_range_raises(T, S, L):
    with pytest.raises(OutOfRangeError, match="validity range"):
        water.refractive_index_water(T, S, L)


def test_mackenzie_check_value_and_range():
    assert abs(float(water.sound_speed_mackenzie(25.0, 35.0, 1000.0)) - 1550.744) < 5e-4
    with pytest.raises(OutOfRangeError):
        water.sound_speed_mackenzie(25.0, 10.0, 0.0)
    with pytest.raises(OutOfRangeError):
        water.sound_speed_mackenzie(25.0, 35.0, 9000.0)


def test_pure_water_sound_speed_and_water_object():
    # Marczak (1997) at 20 °C: 1482.3 m/s (Del Grosso & Mader: 1482.34)
    assert abs(float(water.sound_speed_pure_water(20.0)) - 1482.34) < 0.1
    sea = water.Water(10.0, 35.0, 100.0)
    assert sea.sound_speed_m_s() == pytest.approx(float(water.sound_speed_mackenzie(10, 35, 100)))
    assert water.Water(20.0, 0.0).sound_speed_m_s() == pytest.approx(1482.34, abs=0.1)
    with pytest.raises(OutOfRangeError, match="sound speed measured on site"):
        water.Water(20.0, 10.0).sound_speed_m_s()
    with pytest.raises(OutOfRangeError):
        water.Water(40.0, 0.0)
    assert water.Water(0.0, 35.0).refractive_index(532) == pytest.approx(1.343, abs=1e-3)


@pytest.mark.parametrize("name,n532,tol", [
    # Published values at 532 nm (refractiveindex.info pages of the same sources)
    ("bk7", 1.5195, 2e-4), ("fused_silica", 1.4607, 2e-4), ("sapphire", 1.7717, 3e-4),
    ("acrylic", 1.4937, 3e-4), ("polycarbonate", 1.5917, 5e-4),
])
def test_glass_indices_at_532(name, n532, tol):
    assert abs(float(glass.refractive_index(name, 532.0)) - n532) < tol
    # normal dispersion: index falls with wavelength
    assert glass.refractive_index(name, 480.0) > glass.refractive_index(name, 640.0)


def test_glass_lookup_and_range():
    assert glass.get_material("PMMA").name == "acrylic"
    with pytest.raises(KeyError, match="known"):
        glass.get_material("unobtainium")
    with pytest.raises(OutOfRangeError):
        glass.refractive_index("acrylic", 300.0)


def test_snell_law_and_coplanarity_vectorised():
    rng = np.random.default_rng(3)
    d = rng.normal(size=(10000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    nrm = rng.normal(size=(10000, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    n1 = rng.uniform(1.0, 1.8, 10000)
    n2 = rng.uniform(1.0, 1.8, 10000)
    t, ok = snell.refract(d, nrm, n1, n2)
    assert np.all(np.isfinite(t))
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-14)
    sin1 = np.linalg.norm(np.cross(d, nrm), axis=1)
    sin2 = np.linalg.norm(np.cross(t, nrm), axis=1)
    assert np.max(np.abs(n1[ok] * sin1[ok] - n2[ok] * sin2[ok])) < 1e-12
    coplanar = np.einsum("ij,ij->i", np.cross(d, nrm), t)
    assert np.max(np.abs(coplanar)) < 1e-12
    # transmitted rays keep going the same side of the interface
    assert np.all(np.sign(np.sum(t[ok] * nrm[ok], 1)) == np.sign(np.sum(d[ok] * nrm[ok], 1)))
    # TIR exactly where n1 sin θ1 > n2
    np.testing.assert_array_equal(~ok, n1 * sin1 > n2)
    # reflected rays obey the mirror law
    r = t[~ok]
    np.testing.assert_allclose(np.abs(np.sum(r * nrm[~ok], 1)), np.abs(np.sum(d[~ok] * nrm[~ok], 1)), atol=1e-12)


def test_tir_flagged_and_strict_raises():
    d = np.array([np.sin(np.radians(60)), 0.0, np.cos(np.radians(60))])
    t, ok = snell.refract(d, [0, 0, 1.0], 1.5, 1.0)  # critical angle 41.8°
    assert not ok and np.all(np.isfinite(t))
    np.testing.assert_allclose(t, [d[0], 0, -d[2]])
    with pytest.raises(TotalInternalReflectionError):
        snell.refract_strict(d, [0, 0, 1.0], 1.5, 1.0)
    # normal incidence passes straight through
    t, ok = snell.refract([0, 0, 1.0], [0, 0, -1.0], 1.0, 1.5)
    assert ok and np.allclose(t, [0, 0, 1])
