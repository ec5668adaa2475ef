"""Acceptance 3 (metrology side): a deliberately wrong calibration makes the report FAIL, with the
figures out of tolerance that such an error must push out — and a right one does not.

The wrong calibrations are simulated the way they act on a triangulation scanner: the laser
plane used for the reconstruction is tilted by 0.2° (its convergence angle with the camera), or
every point is scaled by 1.006 about the camera (a water index 0.6 % off, e.g. a wrong salinity).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ulscal.geometry.transforms import apply_points
from ulscal.jigs.models import load_jig
from ulscal.metrology.features import MeasurementContext, measure_features
from ulscal.metrology.registration import register
from ulscal.metrology.synthetic import simulate_jig_scan

NAMES = ("L_near_H1", "L_near_V2", "L_far_H2", "L_far_V2", "PS", "SD", "PF")


@lru_cache(maxsize=None)
def _jig():
    return load_jig("test_jig")


@lru_cache(maxsize=None)
def _measured(**kw):
    jig = _jig()
    scan = simulate_jig_scan(jig, seed=21, step_deg=0.1, **kw)
    c = scan.cloud
    reg = register(c["xyz"], jig, sigma_m=c["sigma_m"])             # full registration, no truth used
    ctx = MeasurementContext(apply_points(reg.T_jig_body, c["xyz"]), c["sigma_m"], c["frame"],
                             reg.T_jig_body[:3, 3], jig, axis_jig=reg.T_jig_body[:3, 2])
    return reg, {f.name: f for f in measure_features(ctx, list(NAMES))}


def test_tilted_laser_plane_fails_lengths_spacing_and_size():
    reg, res = _measured(fan_tilt_deg=0.2)
    for name in ("L_near_H1", "L_near_V2", "L_far_H2", "L_far_V2", "SD"):
        f = res[name]
        assert f.measured is not None, (name, f.message)
        assert not f.passed and f.decision == "does not conform", (name, f.deviation, f.u_std)
    # the sphere comes out ≈ 1 mm small: at the edge of its tolerance
    assert res["PS"].deviation < -0.8 and res["PS"].decision != "conforms"
    # a convergence-angle error scales the scene seen from the scanner: lengths come out short,
    # about 2 % near and 4–5 % far (thesis Table 1 saw errors of this kind, −3 to −9 mm)
    near = [res[n].deviation for n in ("L_near_H1", "L_near_V2")]
    far = [res[n].deviation for n in ("L_far_H2", "L_far_V2")]
    assert all(-5.0 < d < -1.5 for d in near), near
    assert all(-12.0 < d < -4.0 for d in far), far
    assert res["SD"].deviation < -5.0
    assert reg.fitness < 0.97                       # and the registration says the scan does not fit


def test_wrong_water_index_fails_the_long_spacing():
    _, res = _measured(range_scale=1.006)
    sd = res["SD"]
    assert not sd.passed and sd.decision == "does not conform"
    assert abs(sd.deviation - 0.006 * sd.nominal) < 0.5              # +1.8 mm on 300 mm
    lengths = [res[n].deviation for n in NAMES if n.startswith("L_")]
    assert 0.4 < np.mean(lengths) < 1.4                               # +0.9 mm on 150 mm
    assert res["PS"].deviation > 0.0 and res["PF"].passed            # form unaffected by a scale


def test_right_calibration_passes_the_same_figures():
    reg, res = _measured()
    for name in NAMES:
        f = res[name]
        assert f.passed, (name, f.deviation, f.u_std, f.message)
        assert abs(f.deviation) <= 3 * f.u_std + (f.details.get("expected_noise_only_mm", 0.0) if f.form else 0.0) + 0.05
    assert reg.fitness > 0.97
