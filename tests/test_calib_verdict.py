"""The intrinsics verdict (PASS / WARN / FAIL with reasons), the projection uncertainty and the
low-resolution rejection messages (issue 16, items 1, 2 and 4).

Real data: ../shared/data/real/chessboard_9x6 (25 views, 9×6 inner corners, square = 1 unit);
the low-resolution copies are made here (cv2.resize to 202 × 151, INTER_AREA / INTER_LINEAR).
Simulated views: board poses of the virtual uls100 camera (`random_board_poses`), corners
forward-projected with cv2.projectPoints plus seeded Gaussian noise — not ulscal's projection,
whose propagation is under test.
"""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from ulscal.calib.detect import detect_corners, detect_folder, load_image
from ulscal.calib.errors import DetectionError
from ulscal.calib.intrinsics import calibrate_intrinsics
from ulscal.calib.uncertainty import (project_normalized_params, projection_jacobian, projection_uncertainty,
                                      stripe_point_uncertainty)
from ulscal.calib.verdict import IntrinsicsThresholds, board_tilt_spread_deg, intrinsics_verdict
from ulscal.cli.calibrate_cmd import add_calibrate_parser
from ulscal.jigs.targets import ChessboardTarget

from _shared_data import SHARED, shared_path

REAL = SHARED / "data" / "real" / "chessboard_9x6"
LOW = (202, 151)


@pytest.fixture(scope="module")
def real_chessboard():
    """The real chessboard folder; a test that needs it fails (not skips) when it is missing."""
    return shared_path("data/real/chessboard_9x6", folder=True)


def _calibrate(dets, **kw):
    return calibrate_intrinsics([d.object_points for d in dets], [d.corners_px for d in dets], dets[0].image_size,
                                names=[d.file for d in dets], corner_ids=[d.ids for d in dets], **kw)


def _low_res(k: int, interpolation=cv2.INTER_AREA) -> np.ndarray:
    return cv2.resize(load_image(REAL / f"left{k:02d}.jpg"), LOW, interpolation=interpolation)


def _status(v, name):
    return next(c for c in v.checks if c["check"] == name)["status"]


# ----------------------------------------------------------------------------- simulated views
def _sim_views(n_views, *, pose_seed=1000, noise_seed=0, noise_px=0.1, **pose_kw):
    """The uls100 camera, a 9×6 board (30 mm) and ``n_views`` poses; corners by cv2.projectPoints + noise."""
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses

    dev = load_device("uls100")
    target = ChessboardTarget(9, 6, 0.03)
    obj = target.corners_board()
    poses = random_board_poses(dev, target, n_views, np.random.default_rng(pose_seed), **pose_kw)
    K, dist = dev.camera.to_opencv()
    clean = []
    for T in poses:
        rv, _ = cv2.Rodrigues(T[:3, :3])
        q, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rv, T[:3, 3], K, dist)
        clean.append(q.reshape(-1, 2))
    rng = np.random.default_rng(noise_seed)
    imgs = [q + rng.normal(scale=noise_px, size=q.shape) for q in clean]
    return dev.camera, obj, imgs


# ----------------------------------------------------------------------------- acceptance 1
def test_the_real_25_view_set_passes(real_chessboard):
    fd = detect_folder(real_chessboard, ChessboardTarget(9, 6, 1.0))
    assert len(fd.detections) == 25
    res = _calibrate(fd.detections, holdout=0.2)
    v = intrinsics_verdict(res)
    assert v.verdict == "PASS", v.reasons
    assert v.reasons == [] and all(c["status"] == "PASS" for c in v.checks)
    figs = {c["check"]: c["value"] for c in v.checks}
    assert figs["views used"] == 25 and 0.6 < figs["image coverage"] < 0.7
    assert 10 < figs["board tilt spread"] < 20                          # 13.2° in the least-tilted direction
    assert 1.0 < figs["held-out / train RMS"] < 1.5                     # 0.179 / 0.138 px
    assert 1.0 < figs["projection uncertainty"] < 2.0                   # 1.55 px at the image corner


def test_three_low_resolution_views_fail_with_reasons(real_chessboard):
    t = ChessboardTarget(9, 6, 1.0)
    dets = [detect_corners(_low_res(k), t, name=f"left{k:02d}.png") for k in (1, 2, 3)]
    assert dets[0].image_size == LOW
    res = _calibrate(dets, holdout=0.2)
    v = intrinsics_verdict(res)
    assert v.verdict == "FAIL"
    for name in ("views used", "board tilt spread", "undetermined distortion", "projection uncertainty"):
        assert _status(v, name) == "FAIL", (name, v.reasons)
    assert _status(v, "held-out / train RMS") == "WARN"                 # 3 views: none can be held out
    assert v.reasons[0].startswith("FAIL") and any("3 views used" in r for r in v.reasons)
    assert any("k2" in r and "σ > |value|" in r for r in v.reasons)
    assert any("no held-out figure" in r for r in v.reasons)


def test_views_that_all_face_the_camera_get_a_tilt_warning_or_failure():
    cam, obj, imgs = _sim_views(15, min_tilt_deg=0.0, max_tilt_deg=4.0)
    res = calibrate_intrinsics([obj] * 15, imgs, (cam.width_px, cam.height_px), holdout=0.2)
    least, rms = board_tilt_spread_deg(res.T_cam_board.values())
    assert least < 4.0 and rms < 4.0
    v = intrinsics_verdict(res)
    assert _status(v, "board tilt spread") in ("WARN", "FAIL") and v.verdict in ("WARN", "FAIL")
    assert any("least-tilted direction" in r for r in v.reasons)
    # well-tilted views of the same camera and noise pass that criterion
    cam, obj, imgs = _sim_views(15)
    res = calibrate_intrinsics([obj] * 15, imgs, (cam.width_px, cam.height_px), holdout=0.2)
    assert _status(intrinsics_verdict(res), "board tilt spread") == "PASS"


def test_tilt_about_one_axis_only_is_not_spread():
    def board(ax_deg, about):
        a = np.radians(ax_deg)
        R = cv2.Rodrigues(np.array(about, float) * a)[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[2, 3] = 1.0
        return T

    one_axis = [board(a, (1, 0, 0)) for a in (-40, -20, 20, 40)]
    least, rms = board_tilt_spread_deg(one_axis)
    assert least < 1e-6 and rms > 25
    both = one_axis + [board(a, (0, 1, 0)) for a in (-40, -20, 20, 40)]
    assert board_tilt_spread_deg(both)[0] > 15


def test_thresholds_from_a_dict_and_their_errors():
    th = IntrinsicsThresholds.from_dict({"views_min_fail": 2, "working_distance_m": 0.5})
    assert th.views_min_fail == 2 and th.working_distance_m == 0.5 and th.rms_px_fail == 1.0
    from ulscal.calib.errors import CalibrationError

    with pytest.raises(CalibrationError, match="unknown threshold"):
        IntrinsicsThresholds.from_dict({"rms_max": 1})
    with pytest.raises(CalibrationError, match="finite number"):
        IntrinsicsThresholds.from_dict({"rms_px_fail": float("nan")})


# ----------------------------------------------------------------------------- the command
def _run_cli(argv):
    p = argparse.ArgumentParser(prog="ulscal")
    add_calibrate_parser(p.add_subparsers())
    args = p.parse_args(argv)
    return args.func(args)


def test_cli_exit_code_json_file_and_report_carry_the_verdict(real_chessboard, tmp_path, capsys):
    low = tmp_path / "low"
    low.mkdir()
    for k in (1, 2, 3):
        assert cv2.imwrite(str(low / f"left{k:02d}.png"), _low_res(k))
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(low), "--target", "chessboard:9x6:1",
                   "--out", str(tmp_path / "cal.json"), "--report", str(tmp_path / "rep"), "--no-progress", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 1 and s["verdict"] == "FAIL" and s["ok"] is False and s["reasons"]
    cal = json.loads((tmp_path / "cal.json").read_text())
    assert cal["provenance"]["verdict"] == "FAIL" and cal["provenance"]["reasons"] == s["reasons"]
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())["sections"]["intrinsics"]
    assert rep["verdict"] == "FAIL" and rep["reasons"] == s["reasons"]
    assert np.shape(rep["projection_uncertainty"]["sigma_px_grid"]) == (12, 16)
    html = (tmp_path / "rep" / "report.html").read_text()
    assert "Verdict" in html and "FAIL" in html and "Projection uncertainty" in html
    assert (tmp_path / "rep" / "intrinsics_projection_uncertainty.png").is_file()

    # looser limits from --thresholds: the same set only warns, exit 0
    loose = {"views_min_fail": 3, "tilt_spread_deg_min_fail": 1, "distortion_sigma_corner_px_fail": 100,
             "projection_sigma_px_fail": 100}
    (tmp_path / "th.json").write_text(json.dumps(loose))
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(low), "--target", "chessboard:9x6:1",
                   "--out", str(tmp_path / "cal2.json"), "--thresholds", str(tmp_path / "th.json"),
                   "--no-progress", "--json"])
    s = json.loads(capsys.readouterr().out)
    assert rc == 0 and s["verdict"] == "WARN" and s["ok"] is True

    (tmp_path / "bad.json").write_text('{"no_such_limit": 1}')
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(low), "--target", "chessboard:9x6:1",
                   "--out", str(tmp_path / "cal3.json"), "--thresholds", str(tmp_path / "bad.json"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "no_such_limit" in err and not (tmp_path / "cal3.json").exists()


# ----------------------------------------------------------------------------- item 4: messages
def test_low_resolution_copies_are_not_called_a_wrong_pattern_size(real_chessboard):
    """At 202 × 151 (squares ≈ 7 px) OpenCV finds the right 9×6 grid in left01 (nearest-neighbour
    copy) and left24 (bilinear copy); the old "squares continue beyond" test took the margin's
    illumination gradient for squares and refused them as a larger board. In the bilinear copy
    of left07 only a 4×5 part of the grid is found: a partial grid, not a wrong size."""
    t = ChessboardTarget(9, 6, 1.0)
    for k, interp in ((1, cv2.INTER_NEAREST), (24, cv2.INTER_LINEAR)):
        d = detect_corners(_low_res(k, interp), t, name=f"left{k:02d}")
        full = detect_corners(load_image(REAL / f"left{k:02d}.jpg"), t).corners_px
        ref = (full + 0.5) * np.array([LOW[0] / 640, LOW[1] / 512]) - 0.5
        assert np.median(np.linalg.norm(d.corners_px - ref, axis=1)) < 1.0          # the right grid
    with pytest.raises(DetectionError) as e:
        detect_corners(_low_res(7, cv2.INTER_LINEAR), t, name="left07")
    assert e.value.reason == "partial_grid", str(e.value)
    assert "part of a larger board" in e.value.detail and "low a resolution" in e.value.detail
    # a board that really is larger than the target is still called so
    with pytest.raises(DetectionError) as e:
        detect_corners(load_image(REAL / "left06.jpg"), ChessboardTarget(8, 6, 1.0), name="left06")
    assert e.value.reason == "wrong_pattern_size" and "larger than the target" in e.value.detail


def test_a_grid_shifted_onto_the_margin_is_told_from_a_larger_board(real_chessboard):
    """The classifier on the true grid of a real view moved by one square: toward the margin it is
    "shifted" (one edge on the plain border), a true sub-grid of a larger board is "larger"."""
    from ulscal.calib import detect as D

    img = load_image(REAL / "left01.jpg")
    g = detect_corners(img, ChessboardTarget(9, 6, 1.0)).corners_px.reshape(6, 9, 2)
    assert D._extension_kind(img, g) is None
    Hm, _ = cv2.findHomography(np.column_stack(np.mgrid[0:9, 0:6].transpose(0, 2, 1).reshape(2, -1)).astype(float),
                               g.reshape(-1, 2))
    idx = np.column_stack(np.mgrid[1:10, 0:6].transpose(0, 2, 1).reshape(2, -1)).astype(float)   # x + 1
    shifted = cv2.perspectiveTransform(idx.reshape(-1, 1, 2), Hm).reshape(6, 9, 2)
    kind, side = D._extension_kind(img, shifted)
    assert kind == "shifted"
    sub = g[:, :8]                                    # an 8×6 sub-grid of the 9×6 board
    assert D._extension_kind(img, sub)[0] == "larger"
    err = D._extends_error("x.png", img, shifted, kind, side, 9, 6, "findChessboardCorners")
    assert err.reason == "shifted_grid" and "shifted by one square" in err.detail


# ----------------------------------------------------------------------------- item 2
def test_the_projection_and_its_jacobian_are_opencv_s():
    cam, obj, imgs = _sim_views(6)
    res = calibrate_intrinsics([obj] * 6, imgs, (cam.width_px, cam.height_px))
    x_n = np.random.default_rng(3).uniform(-0.6, 0.6, size=(20, 2))
    K, dist = res.camera.to_opencv()
    p = np.column_stack([x_n, np.ones(20)])
    q, J = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(project_normalized_params(res.params, res.param_names, x_n), q.reshape(-1, 2),
                               atol=1e-9)
    Jn = projection_jacobian(res.params, res.param_names, x_n)                       # (20, 2, 9)
    Jcv = np.asarray(J)[:, 6:6 + len(res.param_names)].reshape(20, 2, -1)
    np.testing.assert_allclose(Jn, Jcv, rtol=1e-5, atol=1e-5 * np.abs(Jcv).max())


def test_projection_uncertainty_shapes_and_errors():
    cam, obj, imgs = _sim_views(8)
    res = calibrate_intrinsics([obj] * 8, imgs, (cam.width_px, cam.height_px))
    pu = projection_uncertainty(res, 0.5, grid=(8, 6))
    assert pu.q_px.shape == (6, 8, 2) and pu.cov_px2.shape == (6, 8, 2, 2) and pu.sigma_px.shape == (6, 8)
    assert pu.valid.all() and np.all(pu.sigma_px > 0)
    np.testing.assert_allclose(pu.p_cam[..., 2], 0.5)
    # pure intrinsics: the pixel σ does not depend on the distance, its lateral size does
    pu2 = projection_uncertainty(res, 2.0, grid=(8, 6))
    np.testing.assert_allclose(pu2.sigma_px, pu.sigma_px)
    np.testing.assert_allclose(pu2.lateral_sigma_m, 4 * pu.lateral_sigma_m)
    with pytest.raises(ValueError, match="distance_m"):
        projection_uncertainty(res, 0.0)
    with pytest.raises(ValueError, match="grid"):
        projection_uncertainty(res, 1.0, grid=(0, 3))


def test_projection_uncertainty_agrees_with_monte_carlo():
    """Acceptance 2. 50 calibrations of the same 15 simulated views (uls100, poses fixed), each with
    its own seeded corner noise (σ = 0.1 px per coordinate). At each point of the 16 × 12 grid
    the pixel of the point that the true camera sees there (fixed in the camera frame) is
    projected with each of the 50 estimates; the empirical σ (worst direction of their 2 × 2
    sample covariance) is compared with the σ predicted by `projection_uncertainty` from ONE
    calibration (seed 0): median ratio 1.04, all 192 ratios in [0.90, 1.13] when written."""
    cams = []
    for seed in range(50):
        cam, obj, imgs = _sim_views(15, noise_seed=seed)
        cams.append(calibrate_intrinsics([obj] * 15, imgs, (cam.width_px, cam.height_px), outlier_rule=None))
    pred = projection_uncertainty(cams[0], 1.0)
    x_n, ok = cam.pixel_to_normalized(pred.q_px)                                 # the true camera's rays
    assert ok.all() and pred.valid.all()
    Q = np.array([project_normalized_params(r.params, r.param_names, x_n) for r in cams])   # (50, 12, 16, 2)
    d = Q - Q.mean(axis=0)
    C = np.einsum("k...i,k...j->...ij", d, d) / (len(cams) - 1)
    emp = np.sqrt(np.linalg.eigvalsh(C)[..., -1])
    ratio = emp / pred.sigma_px
    assert 0.9 < np.median(ratio) < 1.1, np.median(ratio)
    assert 0.8 <= ratio.min() and ratio.max() <= 1.25, (ratio.min(), ratio.max())


def test_stripe_point_uncertainty_of_a_plane():
    """3-D point error where a laser plane's stripe falls: grows with depth, parts add up."""
    from types import SimpleNamespace

    cam, obj, imgs = _sim_views(12)
    res = calibrate_intrinsics([obj] * 12, imgs, (cam.width_px, cam.height_px))
    n = np.array([np.cos(np.radians(20)), 0.0, -np.sin(np.radians(20))])         # x·cos − z·sin = d
    d = float(n @ np.array([0.1, 0.0, 1.0]))
    pts = np.column_stack([np.zeros(5), np.linspace(-0.1, 0.1, 5), np.linspace(0.5, 1.0, 5)])
    pts[:, 0] = (d - n[2] * pts[:, 2]) / n[0]
    lp = SimpleNamespace(normal_cam=n, offset_cam_m=d, normal_cov=np.diag([0, 1e-8, 0]), offset_sigma_m=1e-4,
                         points_cam=pts)
    out = stripe_point_uncertainty(res, lp)
    assert [o.distance_m for o in out] == [0.5, 1.0, 2.0]
    for o in out:
        assert o.q_px.shape[0] > 5
        np.testing.assert_allclose(n @ o.p_cam.T, d, atol=1e-12)
        np.testing.assert_allclose(o.sigma_m ** 2, o.sigma_intrinsics_m ** 2 + o.sigma_plane_m ** 2, rtol=1e-9)
    med = [np.median(o.sigma_m) for o in out]
    assert med[0] < med[1] < med[2]
