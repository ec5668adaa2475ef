"""Registration of a scan to the test-jig model: convergence from far-off starts to one pose,
agreement with the true pose within its uncertainty, and failures reported, never a wrong pose."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest

from ulscal.geometry.transforms import R_from_rotvec, make_transform
from ulscal.jigs.models import load_jig
from ulscal.metrology.errors import RegistrationError
from ulscal.metrology.registration import pose_difference, register
from ulscal.metrology.synthetic import simulate_jig_scan


@lru_cache(maxsize=None)
def _jig():
    return load_jig("test_jig")


@lru_cache(maxsize=None)
def _scan():
    # the scanner is mounted 3 mm / 0.3° off its nominal bracket pose: registration must find it
    jig = _jig()
    T_true = make_transform(R_from_rotvec(np.radians([0.1, -0.2, 0.3])), [0.002, -0.003, 0.001]) @ jig.mount["T_jig_body"]
    return simulate_jig_scan(jig, T_jig_body=T_true, step_deg=0.2, seed=7)


@lru_cache(maxsize=None)
def _reference():
    s = _scan()
    return register(s.cloud["xyz"], _jig(), sigma_m=s.cloud["sigma_m"])


def test_reference_pose_is_the_true_pose_within_its_uncertainty():
    r = _reference()
    s = _scan()
    dmm, ddeg = pose_difference(s.T_jig_body, r.T_jig_body)
    assert r.fitness > 0.97 and r.coarse == "mount"
    assert 0.2 < r.inlier_rmse_m * 1e3 < 2.0                   # the noise, not a misfit
    assert r.sigma_position_mm < 0.2 and r.sigma_rotation_deg < 0.01
    assert dmm <= 4 * r.sigma_position_mm + 0.02, (dmm, r.sigma_position_mm)
    assert ddeg <= 4 * r.sigma_rotation_deg + 0.002, (ddeg, r.sigma_rotation_deg)
    assert all(v["same_pose"] for v in r.verify) and len(r.verify) == 3
    assert r.spread_mm < 0.1 and r.spread_deg < 0.01


def test_twenty_random_starts_converge_to_the_same_pose_or_fail():
    """Acceptance 4: 20 seeded starts up to ±5 cm (each axis) and ±10° (random axis) from the
    mounting pose: the same pose within 0.1 mm and 0.01°, or a RegistrationError — never a
    different pose."""
    jig, s, ref = _jig(), _scan(), _reference()
    rng = np.random.default_rng(2024)
    same, failed, spread = 0, 0, []
    for k in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = np.radians(rng.uniform(-10.0, 10.0))
        dt = rng.uniform(-0.05, 0.05, 3)
        T0 = make_transform(R_from_rotvec(axis * ang), dt) @ jig.mount["T_jig_body"]
        try:
            r = register(s.cloud["xyz"], jig, T_init=T0, sigma_m=s.cloud["sigma_m"], n_verify=1)
        except RegistrationError:
            failed += 1
            continue
        dmm, ddeg = pose_difference(ref.T_jig_body, r.T_jig_body)
        assert dmm <= 0.1 and ddeg <= 0.01, f"start {k}: a different pose ({dmm:.3f} mm, {ddeg:.4f}°)"
        same += 1
        spread.append((dmm, ddeg))
    assert same >= 18, (same, failed)
    print(f"20 starts: {same} converged, {failed} reported failure; max spread "
          f"{max(x[0] for x in spread):.2e} mm, {max(x[1] for x in spread):.2e}°")


def test_fpfh_coarse_registration_needs_no_prior():
    jig, s, ref = _jig(), _scan(), _reference()
    T_far = make_transform(R_from_rotvec([0.0, 0.0, np.radians(40.0)]), [0.3, -0.2, 0.1])
    r = register(s.cloud["xyz"], jig, T_init=T_far, coarse="fpfh", sigma_m=s.cloud["sigma_m"], n_verify=1)
    dmm, ddeg = pose_difference(ref.T_jig_body, r.T_jig_body)
    assert r.coarse == "fpfh" and dmm <= 0.1 and ddeg <= 0.01


def test_a_scan_of_something_else_is_refused():
    rng = np.random.default_rng(0)
    blob = rng.normal([2.0, 0.5, 0.0], 0.3, (20000, 3))          # a cloud of something else, 2 m away
    with pytest.raises(RegistrationError, match="not a scan|is this a scan"):
        register(blob, _jig(), coarse="mount")
    with pytest.raises(RegistrationError, match="too few"):
        register(blob[:50], _jig())


def test_a_single_flat_surface_is_reported_ill_posed():
    """Only the flatness plate: it slides in its plane — no unique pose, a typed error."""
    jig, s = _jig(), _scan()
    flat = s.cloud["xyz"][s.object_index == jig.object_index("flat_plate")]
    with pytest.raises(RegistrationError, match="ill-conditioned|ambiguous"):
        register(flat, jig, sigma_m=None, coarse="mount")
