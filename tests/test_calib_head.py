"""Head geometry calibration (ulscal.calib.head): recovery of a known as-built head from a
simulated calibration scan, honesty of the reported σ, invariants, and degenerate scans.

The simulator renders the fixture board through the camera port (air outside) by forward
projection (`render_target_view(..., medium="water", n_water=1.0)`, `project_points`); the
estimator back-projects detected corners to rays (DESIGN §8). Every random draw is seeded.
A bigger seeded study is `benchmarks/calib_head.py`.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ulscal.calib.detect import detect_corners
from ulscal.calib.errors import CalibrationError, DetectionError
from ulscal.calib.head import (HeadCalibrationError, HeadFixtureError, HeadObservation, calibrate_head,
                               head_fixture_from_dict, list_head_fixtures, load_head_fixture, plan_head_scan,
                               predict_T_cam_board, zero_offset_deg_from)
from ulscal.calib.head import _perp_basis, _rot_about
from ulscal.errors import ShapeError, UlscalError
from ulscal.geometry.transforms import R_from_rotvec, apply_points, invert, make_transform
from ulscal.scanner.device import load_device
from ulscal.scanner.kinematics import HeadKinematics
from ulscal.sim.sensor import expose
from ulscal.sim.targets_render import project_points, render_target_view


# ----------------------------------------------------------------------------- helpers
def true_device(name: str, seed: int):
    """An as-built device around the profile: axis tilt ~0.1°, axis point ±0.5 mm, zero offset
    ±1°, backlash 6–15 arcmin (seeded)."""
    rng = np.random.default_rng(seed)
    d = load_device(name)
    h = d.raw["head"]
    ax = np.array(h["axis_body"], dtype=float) + np.r_[rng.normal(0, 1.5e-3, 2), 0.0]
    cp = np.array(h["axis_point_body_m"], dtype=float) + np.r_[rng.normal(0, 5e-4, 2), 0.0]
    return d.with_overrides({"head": {"axis_body": ax.tolist(), "axis_point_body_m": cp.tolist(),
                                      "zero_offset_deg": float(rng.uniform(-1.0, 1.0)),
                                      "backlash_arcmin": float(rng.uniform(6.0, 15.0))}})


def truth(dev) -> dict:
    h = dev.head
    a = np.asarray(h.axis_body)
    c = np.asarray(h.axis_point_body_m)
    return {"axis": a, "point": c - (a @ c) * a, "backlash_deg": h.backlash_deg, "zero_offset_deg": h.zero_offset_deg,
            "T_step0": _rot_about(a, c, math.radians(h.zero_offset_deg)) @ h.T_body_head0,
            "kin": HeadKinematics.from_head_spec(h)}


def z_scores(cal, tr) -> np.ndarray:
    """Normalised errors: axis (2 components ⟂ the axis), axis point (2), backlash, zero offset."""
    u1, u2 = _perp_basis(tr["axis"])
    C = cal.covariance
    da = cal.axis_body - tr["axis"]
    dc = cal.axis_point_body_m - tr["point"]
    z = [u @ da / math.sqrt(u @ C[0:3, 0:3] @ u) for u in (u1, u2)]
    z += [u @ dc / math.sqrt(u @ C[3:6, 3:6] @ u) for u in (u1, u2)]
    z += [(cal.backlash_deg - tr["backlash_deg"]) / cal.backlash_sigma_deg,
          (cal.zero_offset_deg - tr["zero_offset_deg"]) / cal.zero_offset_sigma_deg]
    return np.array(z)


def axis_angle_deg(a, b) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), abs(float(np.dot(a, b)))))


def exact_observations(dev, fixture, steps, dirs, rng=None, sigma_px=0.0, view_sigma_px=0.0):
    """Exact forward projections of the board corners (+ seeded Gaussian noise, independent per
    coordinate and a shift common to each view)."""
    kin = HeadKinematics.from_head_spec(dev.head)
    Tcb = predict_T_cam_board(kin, dev.T_head_cam, fixture.T_body_board, steps, dirs)
    q, ok = project_points(dev, apply_points(Tcb[:, None], fixture.target.corners_board()), medium="water",
                           n_water=1.0)
    assert ok.all()
    obs = []
    for s, d, qq in zip(steps, dirs, q):
        if rng is not None:
            qq = qq + rng.normal(0.0, sigma_px, qq.shape) + rng.normal(0.0, view_sigma_px, 2)
        obs.append(HeadObservation(int(s), int(d), qq, None, f"s{int(s)}_d{int(d):+d}"))
    return obs


def _detect(image, target, name):
    try:
        return detect_corners(image, target, name=name).corners_px
    except DetectionError:
        return None


# Rendered scans, shared by the tests below: (device name, seed of the as-built device).
IMAGE_CASES = [("uls100", 11), ("uls100", 12), ("wide", 13)]


@pytest.fixture(scope="module")
def image_scans():
    """Per case: the as-built device, the nominal one, the fixture, and the observations from
    the noise-free and the noisy (seeded) images of one rendering of the scan."""
    out = {}
    for name, seed in IMAGE_CASES:
        nom = load_device(name)
        fx = load_head_fixture(name)
        dev = true_device(name, seed)
        steps, dirs = plan_head_scan(nom, fx)
        Tcb = predict_T_cam_board(HeadKinematics.from_head_spec(dev.head), dev.T_head_cam, fx.T_body_board,
                                  steps, dirs)
        rng = np.random.default_rng(seed)
        clean, noisy = [], []
        for i, (s, d, T) in enumerate(zip(steps, dirs, Tcb)):
            im = render_target_view(dev, fx.target, T, medium="water", n_water=1.0, noise=False)
            assert im.corners_visible.all()
            img = expose(im.signal_e, dev.sensor, rng)            # the same view with sensor noise
            nm = f"{name}_view{i:02d}"
            clean.append(HeadObservation(int(s), int(d), _detect(im.image, fx.target, nm), None, nm))
            noisy.append(HeadObservation(int(s), int(d), _detect(img, fx.target, nm), None, nm))
        out[(name, seed)] = {"dev": dev, "nom": nom, "fx": fx, "steps": steps, "dirs": dirs,
                             "clean": clean, "noisy": noisy,
                             "cal_clean": calibrate_head(nom, fx, clean), "cal_noisy": calibrate_head(nom, fx, noisy)}
    return out


def check_recovery(cal, tr, k=3.0):
    """The tolerances of the rendered-scan tests (see there); returns the normalised errors."""
    ang = axis_angle_deg(cal.axis_body, tr["axis"])
    assert ang < k * cal.axis_angle_sigma_deg and ang < 0.1
    dc = np.linalg.norm(cal.axis_point_body_m - tr["point"])
    assert dc < k * math.sqrt(np.trace(cal.covariance[3:6, 3:6])) and dc < 1e-3
    eb = abs(cal.backlash_deg - tr["backlash_deg"])
    assert eb < k * cal.backlash_sigma_deg and eb * 60 < 0.5
    et = abs(cal.zero_offset_deg - tr["zero_offset_deg"])
    assert et < k * cal.zero_offset_sigma_deg and et < 0.1
    return z_scores(cal, tr)


# ----------------------------------------------------------------------------- fixtures and plan
@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_fixture_files_and_plan(name):
    assert name in list_head_fixtures()
    fx = load_head_fixture(name)
    assert fx.target.pattern_size == (9, 6) and fx.device == name
    assert fx.T_body_board.shape == (4, 4)
    assert load_head_fixture(f"head_fixture_{name}").T_body_board.tolist() == fx.T_body_board.tolist()
    dev = load_device(name)
    steps, dirs = plan_head_scan(dev, fx)                 # raises if the board left the image
    P = fx.positions_per_direction
    assert steps.size == 2 * P and set(dirs.tolist()) == {1, -1}
    assert np.all(np.diff(steps[:P]) > 0) and np.all(dirs[:P] == 1) and np.all(dirs[P:] == -1)
    assert sorted(steps[:P].tolist()) == sorted(steps[P:].tolist())
    span = (steps.max() - steps.min()) * dev.head.step_deg
    assert span == pytest.approx(2 * fx.half_range_deg, abs=dev.head.step_deg)
    # distance of the board in air: 0.4–0.8 m from the camera over the whole scan
    Tcb = predict_T_cam_board(HeadKinematics.from_head_spec(dev.head), dev.T_head_cam, fx.T_body_board, steps, dirs)
    z = apply_points(Tcb[:, None], fx.target.corners_board())[..., 2]
    assert 0.35 < z.min() and z.max() < 0.85
    # round trip of the document
    assert np.allclose(head_fixture_from_dict(fx.to_dict()).T_body_board, fx.T_body_board, atol=1e-12)


def test_fixture_errors(tmp_path):
    with pytest.raises(HeadFixtureError, match="no head fixture"):
        load_head_fixture("no_such_fixture")
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(HeadFixtureError, match="cannot read"):
        load_head_fixture(p)
    doc = load_head_fixture("uls100").to_dict()
    p.write_text(json.dumps({**doc, "schema": "ulscal.head_fixture/0"}))
    with pytest.raises(HeadFixtureError, match="schema"):
        load_head_fixture(p)
    bad = dict(doc)
    del bad["T_body_board"]
    with pytest.raises(HeadFixtureError, match="T_body_board"):
        head_fixture_from_dict(bad)
    # a plan whose board leaves the image is refused, naming the step
    wide = dict(doc, scan={"half_range_deg": 50.0, "positions_per_direction": 7})
    with pytest.raises(HeadCalibrationError, match="leaves the image"):
        plan_head_scan(load_device("uls100"), head_fixture_from_dict(wide))
    assert issubclass(HeadCalibrationError, CalibrationError) and issubclass(HeadFixtureError, UlscalError)


def test_zero_offset_definition():
    """θ0 is the rotation about the axis taking the design orientation to the step-0 one, also
    when the step-0 orientation carries an extra tilt ⟂ the axis."""
    a = np.array([0.01, -0.02, 1.0])
    a /= np.linalg.norm(a)
    R0 = load_device("uls100").head.T_body_head0[:3, :3]
    for th in (-40.0, -0.3, 0.0, 0.42, 17.0):
        R = R_from_rotvec(math.radians(th) * a) @ R0
        assert zero_offset_deg_from(a, R0, R) == pytest.approx(th, abs=1e-12)
        u1, _ = _perp_basis(a)
        tilt = R_from_rotvec(1e-3 * u1)
        assert zero_offset_deg_from(a, R0, tilt @ R) == pytest.approx(th, abs=1e-4)


# ----------------------------------------------------------------------------- exact recovery
@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_exact_corners_recover_the_head_exactly(name):
    """Exact forward projections in → the as-built head out (to numerical precision), with and
    without the step-scale factor; both kinematics forms reproduce the true poses."""
    nom = load_device(name)
    fx = load_head_fixture(name)
    dev = true_device(name, 3)
    tr = truth(dev)
    steps, dirs = plan_head_scan(nom, fx)
    obs = exact_observations(dev, fx, steps, dirs)
    for k in (False, True):
        cal = calibrate_head(nom, fx, obs, estimate_step_scale=k)
        assert cal.rms_px < 1e-8 and cal.rms_m < 1e-10
        assert axis_angle_deg(cal.axis_body, tr["axis"]) < 1e-8
        assert np.abs(cal.axis_point_body_m - tr["point"]).max() < 1e-9
        assert abs(cal.backlash_deg - tr["backlash_deg"]) < 1e-9
        assert abs(cal.zero_offset_deg - tr["zero_offset_deg"]) < 1e-8
        assert np.abs(cal.T_body_head_step0 - tr["T_step0"]).max() < 1e-9
        assert cal.design_misalignment_deg < 1e-8
        assert cal.step_scale == pytest.approx(1.0, abs=1e-10)
        for form in ("design", "step0"):
            T = cal.kinematics(form).T_body_head_at_step(steps, dirs)
            assert np.abs(T - tr["kin"].T_body_head_at_step(steps, dirs)).max() < 1e-9


def test_step_scale_estimated():
    """A gear ratio 0.05 % off the nominal: estimate_step_scale finds it within 3σ."""
    nom = load_device("uls100")
    fx = load_head_fixture("uls100")
    dev = true_device("uls100", 4).with_overrides({"head": {"gear_ratio": 100.05}})
    steps, dirs = plan_head_scan(nom, fx)
    rng = np.random.default_rng(4)
    cal = calibrate_head(nom, fx, exact_observations(dev, fx, steps, dirs, rng, 0.05), estimate_step_scale=True)
    k_true = 100.0 / 100.05
    assert cal.step_scale_estimated and cal.step_scale_sigma > 0
    assert abs(cal.step_scale - k_true) < 3 * cal.step_scale_sigma
    assert cal.step_deg == pytest.approx(dev.head.step_deg, rel=3 * cal.step_scale_sigma)
    assert abs(cal.backlash_deg - dev.head.backlash_deg) < 3 * cal.backlash_sigma_deg


def test_T_head_cam_error_is_absorbed_by_the_step0_pose_only():
    """An error of T_head_cam leaves axis, axis point and backlash unchanged; the step-0 pose
    becomes T_step0 · T_head_cam_true · T_head_cam_used⁻¹ (exactly)."""
    nom = load_device("wide")
    fx = load_head_fixture("wide")
    dev = true_device("wide", 5)
    tr = truth(dev)
    steps, dirs = plan_head_scan(nom, fx)
    obs = exact_observations(dev, fx, steps, dirs)
    T_hc = make_transform(R_from_rotvec(np.radians([0.2, -0.1, 0.3])), [0.002, -0.001, 0.0015]) @ dev.T_head_cam
    cal = calibrate_head(nom, fx, obs, T_head_cam=T_hc)
    assert cal.rms_px < 1e-8
    assert axis_angle_deg(cal.axis_body, tr["axis"]) < 1e-8
    assert np.abs(cal.axis_point_body_m - tr["point"]).max() < 1e-9
    assert abs(cal.backlash_deg - tr["backlash_deg"]) < 1e-9
    assert np.abs(cal.T_body_head_step0 - tr["T_step0"] @ dev.T_head_cam @ invert(T_hc)).max() < 1e-9
    assert cal.design_misalignment_deg > 0.05     # the rig's error shows up as misalignment


# ----------------------------------------------------------------------------- honest σ
@pytest.mark.parametrize("name", ["uls100", "wide"])
def test_sigma_honest_for_gaussian_corner_noise(name):
    """Seeded noise on exact projections — 0.04 px per coordinate plus a 0.03 px shift common
    to each view: the normalised errors of axis (2), axis point (2), backlash and zero offset
    have RMS ≈ 1 with the default error model; ignoring the per-view error
    (``error_model="independent"``) makes the backlash σ several times too small."""
    nom = load_device(name)
    fx = load_head_fixture(name)
    steps, dirs = plan_head_scan(nom, fx)
    Z, Zi = [], []
    for seed in range(16):
        dev = true_device(name, 100 + seed)
        rng = np.random.default_rng(200 + seed)
        obs = exact_observations(dev, fx, steps, dirs, rng, 0.04, 0.03)
        Z.append(z_scores(calibrate_head(nom, fx, obs), truth(dev)))
        if seed < 8:
            Zi.append(z_scores(calibrate_head(nom, fx, obs, error_model="independent"), truth(dev)))
    Z, Zi = np.array(Z), np.array(Zi)
    z_rms = np.sqrt(np.mean(Z ** 2, axis=0))
    assert np.all(z_rms > 0.55) and np.all(z_rms < 1.5), z_rms
    assert np.sqrt(np.mean(Z ** 2)) == pytest.approx(1.0, abs=0.25)
    assert np.mean(np.abs(Z) > 3.0) < 0.03
    assert np.sqrt(np.mean(Zi[:, 4] ** 2)) > 2.0       # backlash: independent model over-confident


# ----------------------------------------------------------------------------- rendered scans
@pytest.mark.parametrize("case", IMAGE_CASES, ids=[f"{n}-{s}" for n, s in IMAGE_CASES])
def test_rendered_scan_recovers_the_head(image_scans, case):
    """Noisy rendered images → detected corners → the as-built head: axis within 3·σ_axis
    (σ_axis = sqrt(trace of the axis covariance), ~0.02–0.03° here) and ≤ 0.1°, axis point
    within 3·sqrt(trace) and ≤ 1 mm, backlash within 3σ and ≤ 0.5 arcmin, zero offset within
    3σ and ≤ 0.1°; the residual RMS is that of the corner detector (< 0.05 px)."""
    S = image_scans[case]
    tr = truth(S["dev"])
    cal = S["cal_noisy"]
    assert cal.n_views == S["steps"].size and not cal.rejected
    assert 0.005 < cal.rms_px < 0.05 and cal.rms_m < 1e-4
    assert len(cal.per_view) == cal.n_views and all(v["rms_px"] < 0.08 for v in cal.per_view)
    check_recovery(cal, tr)
    # the calibrated kinematics put a point 1 m in front of the camera within 0.5 mm of the truth
    p_cam = np.array([0.0, 0.0, 1.0])
    for form in ("design", "step0"):
        T_est = cal.kinematics(form).T_body_head_at_step(S["steps"], S["dirs"]) @ S["nom"].T_head_cam
        T_true = tr["kin"].T_body_head_at_step(S["steps"], S["dirs"]) @ S["dev"].T_head_cam
        assert np.abs(apply_points(T_est, p_cam) - apply_points(T_true, p_cam)).max() < 5e-4


@pytest.mark.parametrize("case", IMAGE_CASES, ids=[f"{n}-{s}" for n, s in IMAGE_CASES])
def test_noise_free_images_near_exact(image_scans, case):
    """Noise-free images: only the corner detector's own bias (~0.015–0.02 px) is left; the
    head comes out within the tolerances of the noisy case (3σ of the σ the fit reports), and
    to ≤ 0.06° (axis), ≤ 0.5 mm (axis point), ≤ 0.05 arcmin (backlash), ≤ 0.06° (zero offset)."""
    S = image_scans[case]
    tr = truth(S["dev"])
    cal = S["cal_clean"]
    assert cal.rms_px < 0.03
    check_recovery(cal, tr)
    assert axis_angle_deg(cal.axis_body, tr["axis"]) < 0.06
    assert np.linalg.norm(cal.axis_point_body_m - tr["point"]) < 5e-4
    assert abs(cal.backlash_deg - tr["backlash_deg"]) * 60 < 0.05
    assert abs(cal.zero_offset_deg - tr["zero_offset_deg"]) < 0.06


def test_rendered_normalised_errors_pooled(image_scans):
    """Over the rendered cases (noisy and noise-free), the pooled normalised errors of axis (2),
    axis point (2), backlash and zero offset are of order one: RMS < 2, none beyond 4.

    The corner detector's bias (~0.015 px, locked to the pixel grid) is not independent noise,
    and part of it is common to views that see the board at similar angles, which no
    residual-based σ can see. benchmarks/calib_head.py (30 seeded as-built devices per profile)
    finds a z RMS of 0.7–1.0 for the axis, 0.9–1.4 for the backlash and 1.3–1.65 for the axis
    point and the zero offset (their σ are optimistic by up to ~1.6× on rendered images), with
    ~1 % of |z| beyond 3; with Gaussian corner noise all are ≈ 1 (test above)."""
    Z = np.array([z_scores(S[key], truth(S["dev"])) for S in image_scans.values()
                  for key in ("cal_noisy", "cal_clean")])
    assert np.sqrt(np.mean(Z ** 2)) < 2.0
    assert np.abs(Z).max() < 4.0


def test_result_serialises(image_scans):
    S = image_scans[IMAGE_CASES[0]]
    cal = S["cal_noisy"]
    d = json.loads(json.dumps(cal.to_dict()))
    for k in ("axis_body", "axis_body_sigma", "axis_angle_sigma_deg", "axis_point_body_m", "axis_point_body_sigma_m",
              "T_body_head_step0", "T_body_head_step0_rotvec_sigma_deg", "T_body_head_step0_t_sigma_m", "step_deg",
              "step_scale", "backlash_deg", "backlash_sigma_deg", "zero_offset_deg", "zero_offset_sigma_deg",
              "zero_offset_definition", "rms_px", "rms_m", "per_view", "rejected", "covariance"):
        assert k in d, k
    assert np.allclose(d["T_body_head_step0"], cal.T_body_head_step0)
    assert d["backlash_deg"] == cal.backlash_deg and len(d["per_view"]) == cal.n_views
    C = np.array(d["covariance"]["matrix"])
    assert C.shape == (len(d["covariance"]["names"]),) * 2 and np.allclose(C, C.T)
    K = cal.kinematics()
    assert K.zero_offset_deg == pytest.approx(cal.zero_offset_deg)
    with pytest.raises(ValueError):
        cal.kinematics("other")


# ----------------------------------------------------------------------------- degenerate scans
@pytest.fixture(scope="module")
def exact_scan():
    nom = load_device("uls100")
    fx = load_head_fixture("uls100")
    dev = true_device("uls100", 6)
    steps, dirs = plan_head_scan(nom, fx)
    return nom, fx, dev, steps, dirs, exact_observations(dev, fx, steps, dirs, np.random.default_rng(6), 0.05)


def test_too_few_positions(exact_scan):
    nom, fx, dev, steps, dirs, obs = exact_scan
    with pytest.raises(HeadCalibrationError, match="only 2 head position"):
        calibrate_head(nom, fx, obs[:2])


def test_board_not_found(exact_scan):
    nom, fx, dev, steps, dirs, obs = exact_scan
    lost = [HeadObservation(o.step, o.direction, None, None, o.name) for o in obs]
    with pytest.raises(HeadCalibrationError, match="board found") as e:
        calibrate_head(nom, fx, lost)
    assert obs[0].name in str(e.value)
    # one view lost, one with too few valid corners: both are skipped and named
    vis = np.zeros(fx.target.cols * fx.target.rows, bool)
    vis[:3] = True
    some = [lost[0], HeadObservation(obs[1].step, obs[1].direction, obs[1].corners_px, vis, obs[1].name)] + obs[2:]
    cal = calibrate_head(nom, fx, some)
    assert cal.n_views == len(obs) - 2
    assert cal.rejected[obs[0].name] == "board not found" and "valid corners" in cal.rejected[obs[1].name]


def test_one_direction_only(exact_scan):
    nom, fx, dev, steps, dirs, obs = exact_scan
    up = [o for o in obs if o.direction == 1]
    with pytest.raises(HeadCalibrationError, match="backlash is not observable"):
        calibrate_head(nom, fx, up)
    cal = calibrate_head(nom, fx, up, backlash_deg=dev.head.backlash_deg)   # fixed: then it works
    assert cal.backlash_fixed and cal.backlash_sigma_deg == 0.0 and cal.backlash_deg == dev.head.backlash_deg
    tr = truth(dev)
    assert axis_angle_deg(cal.axis_body, tr["axis"]) < 4 * cal.axis_angle_sigma_deg


def test_too_small_range(exact_scan):
    nom, fx, dev, steps, dirs, _ = exact_scan
    s = np.array([-100, 0, 100, 100, 0, -100])                  # ±1.8°
    d = np.array([1, 1, 1, -1, -1, -1])
    obs = exact_observations(dev, fx, s, d)
    with pytest.raises(HeadCalibrationError, match="spans only"):
        calibrate_head(nom, fx, obs)
    assert calibrate_head(nom, fx, obs, min_range_deg=1.0).rms_px < 1e-8   # allowed when asked for


def test_bad_observations(exact_scan):
    nom, fx, dev, steps, dirs, obs = exact_scan
    o = obs[0]
    with pytest.raises(ShapeError, match="corners_px"):
        calibrate_head(nom, fx, [HeadObservation(o.step, o.direction, o.corners_px[:10])] + obs[1:])
    with pytest.raises(HeadCalibrationError, match="direction"):
        calibrate_head(nom, fx, [HeadObservation(o.step, 0, o.corners_px)] + obs[1:])
    with pytest.raises(HeadCalibrationError, match="step"):
        calibrate_head(nom, fx, [HeadObservation(1.5, 1, o.corners_px)] + obs[1:])
    # tuples are accepted too
    cal = calibrate_head(nom, fx, [(x.step, x.direction, x.corners_px, None) for x in obs])
    assert cal.n_views == len(obs)


def test_gross_view_error_is_named(exact_scan):
    """One view with its corners in reverse order (a detector's half-turn ambiguity) is not
    averaged in: the calibration fails and names the view."""
    nom, fx, dev, steps, dirs, obs = exact_scan
    o = obs[3]
    bad = obs[:3] + [HeadObservation(o.step, o.direction, o.corners_px[::-1].copy(), None, "flipped")] + obs[4:]
    with pytest.raises(HeadCalibrationError, match="flipped"):
        calibrate_head(nom, fx, bad)
    # a wrong direction label (β/2 off) or a wrong step (5.4° off) likewise
    for step, d in ((o.step, -o.direction), (o.step + 300, o.direction)):
        bad = obs[:3] + [HeadObservation(step, d, o.corners_px, None, "mislabelled")] + obs[4:]
        with pytest.raises(HeadCalibrationError, match="mislabelled"):
            calibrate_head(nom, fx, bad)
