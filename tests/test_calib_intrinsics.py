"""Intrinsics calibration: corner detection, calibration figures, uncertainty honesty, bad input, CLI.

Real data: ../shared/data/real/chessboard_9x6 (25 views, 9×6 inner corners, square = 1 unit;
plain OpenCV 5.1: RMS 0.149 px on all 25; train 01–20 / hold out 21–25: 0.140 / 0.180 px).
Simulated data: the virtual uls100 camera (rendered by forward projection; corners are then
detected from the pixels, never taken from the renderer's truth).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from ulscal.calib.calfile import read_calibration
from ulscal.calib.detect import detect_corners, detect_folder, detect_image, load_image
from ulscal.calib.errors import CalibrationError, DetectionError
from ulscal.calib.intrinsics import MIN_VIEWS, OutlierRule, calibrate_intrinsics
from ulscal.cli.calibrate_cmd import add_calibrate_parser
from ulscal.jigs.targets import ChessboardTarget, TargetSpecError, parse_target

from _shared_data import SHARED, shared_path

REAL = SHARED / "data" / "real" / "chessboard_9x6"
REF_RMS_ALL = 0.149
REF_TRAIN_RMS = 0.140
REF_HOLDOUT_RMS = 0.180



# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def real_chessboard() -> Path:
    """The real chessboard folder; a test that needs it fails (not skips) when it is missing."""
    return shared_path("data/real/chessboard_9x6", folder=True)


needs_real = pytest.mark.usefixtures("real_chessboard")


@pytest.fixture(scope="module")
def real_detections(real_chessboard):
    fd = detect_folder(REAL, ChessboardTarget(9, 6, 1.0))
    return fd


@pytest.fixture(scope="module")
def real_result(real_detections):
    D = real_detections.detections
    return calibrate_intrinsics([d.object_points for d in D], [d.corners_px for d in D], D[0].image_size,
                                names=[d.file for d in D], corner_ids=[d.ids for d in D],
                                holdout=[f"left{k}.jpg" for k in range(21, 26)])


def _run_cli(argv):
    p = argparse.ArgumentParser(prog="ulscal")
    sub = p.add_subparsers()
    add_calibrate_parser(sub)
    args = p.parse_args(argv)
    return args.func(args)


def _synthetic_views(device, target, n_views, rng, noise_px):
    """Board poses in front of the camera; corners projected with ulscal's own CameraModel (not
    OpenCV) plus Gaussian noise of noise_px per coordinate."""
    from ulscal.geometry.transforms import apply_points
    from ulscal.sim.targets_render import random_board_poses

    obj = target.corners_board()
    poses = random_board_poses(device, target, n_views, rng)
    imgs = []
    for T in poses:
        q, ok = device.camera.project(apply_points(T, obj))
        assert ok.all()
        imgs.append(q + rng.normal(0.0, noise_px, q.shape))
    return [obj] * n_views, imgs


# ----------------------------------------------------------------------------- real images
@needs_real
def test_real_all_views_detected_in_colour_order(real_detections):
    fd = real_detections
    assert len(fd.detections) == 25 and not fd.failures
    for d in fd.detections:
        assert d.corners_px.shape == (54, 2)
        assert d.orientation == "colour"          # 9 + 6 odd: the board's colours fix corner 0
        g = d.corners_px.reshape(6, 9, 2)          # handedness: x turned towards y is clockwise on screen
        ex = (g[:, 1:] - g[:, :-1]).mean(axis=(0, 1))
        ey = (g[1:] - g[:-1]).mean(axis=(0, 1))
        assert ex[0] * ey[1] - ex[1] * ey[0] > 0


@needs_real
def test_real_rms_within_5_percent_of_opencv(real_result):
    r = real_result
    assert r.n_views_used == 25 and r.rejected == {}
    assert abs(r.rms_px - REF_RMS_ALL) / REF_RMS_ALL < 0.05, r.rms_px
    # the tutorial's "mean error" (Σ‖e‖/N) is RMS/√N: a different, much smaller number
    tut = np.mean([np.sum(np.linalg.norm(e, axis=1)) / len(e) for e in r.residuals_px.values()])
    assert tut < 0.9 * r.rms_px
    # values close to plain OpenCV's (SOURCE.md) within a few σ
    for name, ref in (("fx_px", 519.4), ("fy_px", 519.6), ("cx_px", 315.7), ("cy_px", 249.7)):
        assert abs(r.value_of(name) - ref) < 3 * r.sigma_of(name) + 0.1, name


@needs_real
def test_real_holdout_split_20_5(real_result):
    h = real_result.holdout
    assert h is not None
    assert h.held_out == tuple(f"left{k}.jpg" for k in range(21, 26))
    assert len(h.train) == 20
    assert abs(h.train_rms_px - REF_TRAIN_RMS) / REF_TRAIN_RMS < 0.05, h.train_rms_px
    assert abs(h.holdout_rms_px - REF_HOLDOUT_RMS) / REF_HOLDOUT_RMS < 0.05, h.holdout_rms_px
    assert h.holdout_rms_px > h.train_rms_px     # held-out views are worse than the training fit


@needs_real
def test_true_rms_equals_projectpoints_recomputation(real_result):
    r = real_result
    K, dist = r.camera.to_opencv()
    sq, n = 0.0, 0
    for name in r.views:
        T = r.T_cam_board[name]
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        proj, _ = cv2.projectPoints(r.object_points[name], rvec, T[:3, 3], K, dist)
        e = r.image_points[name] - proj.reshape(-1, 2)
        sq += float(np.sum(e ** 2))
        n += e.shape[0]
        assert math.isclose(math.sqrt(np.mean(np.sum(e ** 2, axis=1))), r.view_rms_px[name], rel_tol=1e-9)
    assert math.isclose(math.sqrt(sq / n), r.rms_px, rel_tol=1e-9)
    assert math.isclose(r.rms_opencv_px, r.rms_px, rel_tol=1e-6)      # OpenCV's retval is the true RMS
    # Jacobian σ and OpenCV's stdDeviationsIntrinsics agree
    np.testing.assert_allclose(r.sigma, r.sigma_opencv, rtol=0.01)
    assert r.worst[0]["residual_px"] == max(w["residual_px"] for w in r.worst)
    assert 0 < r.coverage <= 1


# ----------------------------------------------------------------------------- simulation
def test_sigma_honest_with_exact_gaussian_corner_noise():
    """80 seeded calibrations, 12 views, corners = exact projections + N(0, 0.05 px): the
    normalised errors (estimate − truth)/σ must be ≈ N(0, 1) for every parameter."""
    from ulscal.scanner.device import load_device

    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    cam = dev.camera
    truth = np.array([cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, *cam.dist])
    Z = []
    for k in range(80):
        rng = np.random.default_rng(500 + k)
        obj, img = _synthetic_views(dev, tg, 12, rng, 0.05)
        r = calibrate_intrinsics(obj, img, (cam.width_px, cam.height_px), outlier_rule=None)
        Z.append((r.params - truth) / r.sigma)
    Z = np.array(Z)
    std = Z.std(axis=0, ddof=1)
    assert np.all((std > 0.8) & (std < 1.25)), std
    assert np.all(np.abs(Z.mean(axis=0)) < 0.35), Z.mean(axis=0)
    assert np.all(np.mean(np.abs(Z) <= 3, axis=0) >= 0.97)


@pytest.fixture(scope="module")
def rendered_runs():
    """8 seeded runs of 8 noisy rendered views each on uls100 (benchmarks/calib_uncertainty.py
    runs the full 20 × 12 study)."""
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses, render_target_view

    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    runs = []
    for k in range(8):
        rng = np.random.default_rng(1000 + k)
        views = []
        for j, T in enumerate(random_board_poses(dev, tg, 8, rng)):
            ti = render_target_view(dev, tg, T, rng=rng)
            views.append((detect_corners(ti.image, tg, name=f"r{k}v{j}.png"), ti.corners_px))
        runs.append(views)
    return dev, tg, runs


def test_rendered_corners_match_truth_in_order(rendered_runs):
    _, _, runs = rendered_runs
    errs = []
    for views in runs:
        for d, truth in views:
            assert d.orientation == "colour"
            e = np.linalg.norm(d.corners_px - truth[d.ids], axis=1)
            assert e.max() < 0.2, (d.file, e.max())        # same corner 0, sub-pixel accurate
            errs.append(e)
    assert np.sqrt(np.mean(np.concatenate(errs) ** 2)) < 0.05


def test_rendered_truth_within_3_sigma_and_focal_error(rendered_runs):
    dev, tg, runs = rendered_runs
    cam = dev.camera
    truth = np.array([cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, *cam.dist])
    Z, rel_f = [], []
    for views in runs:
        r = calibrate_intrinsics([d.object_points for d, _ in views], [d.corners_px for d, _ in views],
                                 (cam.width_px, cam.height_px), names=[d.file for d, _ in views])
        Z.append((r.params - truth) / r.sigma)
        rel_f.append([(r.camera.fx_px - cam.fx_px) / cam.fx_px, (r.camera.fy_px - cam.fy_px) / cam.fy_px])
    Z = np.abs(np.array(Z))
    frac = np.mean(Z <= 3.0, axis=0)
    assert np.all(frac >= 0.9), dict(zip(r.param_names, frac))
    assert np.max(np.abs(rel_f)) <= 1e-3, np.max(np.abs(rel_f))


def test_outlier_view_is_rejected_and_named():
    from ulscal.scanner.device import load_device

    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    cam = dev.camera
    rng = np.random.default_rng(7)
    obj, img = _synthetic_views(dev, tg, 10, rng, 0.05)
    img[4] = img[4] + rng.normal(0.0, 1.0, img[4].shape)        # a blurred / mis-detected view
    names = [f"img{k:02d}.png" for k in range(10)]
    r = calibrate_intrinsics(obj, img, (cam.width_px, cam.height_px), names=names, outlier_rule=OutlierRule())
    assert list(r.rejected) == ["img04.png"] and r.n_views_used == 9
    assert "outlier" in r.rejected["img04.png"] and "threshold" in r.rejected["img04.png"]
    assert abs(r.camera.fx_px - cam.fx_px) < 3 * r.sigma_of("fx_px")
    r0 = calibrate_intrinsics(obj, img, (cam.width_px, cam.height_px), names=names, outlier_rule=None)
    assert r0.n_views_used == 10 and r0.rms_px > 3 * r.rms_px


# ----------------------------------------------------------------------------- bad input
def _write(path: Path, img) -> Path:
    assert cv2.imwrite(str(path), img)
    return path


@needs_real
def test_bad_images_raise_detection_errors_naming_the_file(tmp_path):
    tg = ChessboardTarget(9, 6, 1.0)
    blank = _write(tmp_path / "blank.png", np.full((512, 640), 97, np.uint8))
    with pytest.raises(DetectionError) as e:
        detect_image(blank, tg)
    assert e.value.reason == "blank" and "blank.png" in str(e.value)

    with pytest.raises(DetectionError) as e:
        detect_image(REAL / "left01.jpg", ChessboardTarget(8, 6, 1.0))
    assert e.value.reason == "wrong_pattern_size" and "left01.jpg" in str(e.value) and "9×6" in str(e.value)

    data = (REAL / "left02.jpg").read_bytes()
    trunc = tmp_path / "truncated.jpg"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(DetectionError) as e:
        load_image(trunc)
    assert e.value.reason == "not_an_image" and "truncated.jpg" in str(e.value) and "truncated" in e.value.detail

    text = tmp_path / "notes.png"
    text.write_text("this is not an image\n")
    with pytest.raises(DetectionError) as e:
        detect_image(text, tg)
    assert e.value.reason == "not_an_image" and "notes.png" in str(e.value)

    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(DetectionError, match="empty.jpg"):
        load_image(empty)

    noboard = _write(tmp_path / "noise.png", np.random.default_rng(0).integers(0, 255, (512, 640), dtype=np.uint8))
    with pytest.raises(DetectionError) as e:
        detect_image(noboard, tg)
    assert e.value.reason == "pattern_not_found" and "noise.png" in str(e.value)


def test_degenerate_calibration_input_is_refused():
    from ulscal.scanner.device import load_device

    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    size = (dev.camera.width_px, dev.camera.height_px)
    obj, img = _synthetic_views(dev, tg, 4, np.random.default_rng(3), 0.05)
    with pytest.raises(CalibrationError, match=f"at least {MIN_VIEWS} views"):
        calibrate_intrinsics(obj[:1], img[:1], size, names=["only.png"])
    with pytest.raises(CalibrationError, match="2 object-point sets but 3"):
        calibrate_intrinsics(obj[:2], img[:3], size)
    with pytest.raises(CalibrationError, match="54 object points but 53 image points"):
        calibrate_intrinsics(obj[:3], [img[0], img[1][:-1], img[2]], size, names=["a", "b", "c"])
    line = [np.column_stack([np.arange(9) * 0.025, np.zeros(9), np.zeros(9)])] * 3
    qline = [np.column_stack([100 + 20.0 * np.arange(9), 200 + 5.0 * np.arange(9)])] * 3
    with pytest.raises(CalibrationError, match="v1.png: its 9 corners are collinear"):
        calibrate_intrinsics([obj[0], line[0], obj[2]], [img[0], qline[0], img[2]], size,
                             names=["v0.png", "v1.png", "v2.png"])
    bad = [o.copy() for o in obj[:3]]
    bad[1][:, 2] = np.linspace(0, 0.05, bad[1].shape[0])
    with pytest.raises(CalibrationError, match="camera_guess"):
        calibrate_intrinsics(bad, img[:3], size)
    with pytest.raises(CalibrationError, match="duplicate view names"):
        calibrate_intrinsics(obj[:3], img[:3], size, names=["a", "a", "b"])
    with pytest.raises(CalibrationError, match="unknown distortion model"):
        calibrate_intrinsics(obj[:3], img[:3], size, model="k9")


# ----------------------------------------------------------------------------- CLI
@needs_real
def test_cli_success_json_summary(tmp_path, capsys):
    out = tmp_path / "cal.json"
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(REAL), "--target", "chessboard:9x6:1mm",
                   "--out", str(out), "--json", "--holdout", "5", "--serial", "CAM-0042", "--report",
                   str(tmp_path / "rep"), "--no-progress"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("rms_px", "fx_px", "fy_px", "cx_px", "cy_px", "n_views_used", "rejected", "sigma", "holdout_rms_px"):
        assert key in s
    assert s["n_views_used"] == 25 and s["rejected"] == {}
    assert abs(s["rms_px"] - REF_RMS_ALL) / REF_RMS_ALL < 0.05
    assert s["holdout_views"] == [f"left{k}.jpg" for k in range(21, 26)]
    assert abs(s["holdout_rms_px"] - REF_HOLDOUT_RMS) / REF_HOLDOUT_RMS < 0.05
    cal = read_calibration(out, expect_serial="CAM-0042")
    assert math.isclose(cal.camera.fx_px, s["fx_px"], rel_tol=0, abs_tol=0)
    assert cal.doc["provenance"]["images_used"] == [f"left{k:02d}.jpg" for k in range(1, 26)]
    assert (tmp_path / "rep" / "report.html").stat().st_size > 10000
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["sections"]["intrinsics"]["holdout_rms_px"] == s["holdout_rms_px"]
    html = (tmp_path / "rep" / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 5 + 3 and "magnified" in html  # + the projection σ map
    assert html.count("data:image/jpeg;base64,") == 2 * 25                        # + 3 diagnostics, 25 views
    assert s["verdict"] == "PASS" and s["reasons"] == [] and s["ok"] is True


@needs_real
def test_copies_of_one_view_are_one_view(tmp_path, capsys):
    """Issue 20 item 6: 200 copies of one image were calibrated as 200 independent views (fx 925 ±
    26 px against ≈ 519, exit 0). Copies are one view: with only copies there are too few views
    (exit 2, the copies named); copies among distinct views are dropped and the result is that of
    the distinct views alone."""
    one = tmp_path / "one"
    one.mkdir()
    data = (REAL / "left03.jpg").read_bytes()
    for k in range(12):
        (one / f"copy{k:02d}.jpg").write_bytes(data)
    out = tmp_path / "cal.json"
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(one), "--target", "chessboard:9x6:1mm",
                   "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and not out.exists()
    assert "duplicate_view" in err and "copy05.jpg" in err and "copy00.jpg" in err and "Traceback" not in err
    # five distinct views, each also copied twice: the same calibration as the five alone
    mixed, alone = tmp_path / "mixed", tmp_path / "alone"
    mixed.mkdir()
    alone.mkdir()
    for k in (1, 2, 3, 4, 5):
        b = (REAL / f"left{k:02d}.jpg").read_bytes()
        (alone / f"v{k}.jpg").write_bytes(b)
        for c in range(3):
            (mixed / f"v{k}_{c}.jpg").write_bytes(b)
    res = []
    for folder in (mixed, alone):
        o = tmp_path / f"{folder.name}.json"
        # 5 distinct views: the calibration is written, but its verdict FAILs (exit 1) on the view count
        assert _run_cli(["calibrate", "intrinsics", "--images", str(folder), "--target", "chessboard:9x6:1mm",
                         "--out", str(o), "--json", "--no-progress"]) == 1
        res.append(json.loads(capsys.readouterr().out))
        assert res[-1]["verdict"] == "FAIL" and any("5 views used" in r for r in res[-1]["reasons"]) and o.exists()
    assert res[0]["n_views_used"] == res[1]["n_views_used"] == 5
    assert sum(v.startswith("duplicate_view") for v in res[0]["rejected"].values()) == 10
    assert res[0]["fx_px"] == pytest.approx(res[1]["fx_px"], rel=1e-9)
    assert res[0]["sigma"] == pytest.approx(res[1]["sigma"], rel=1e-6)


@needs_real
def test_cli_bad_folder_exit_2_names_files_and_writes_nothing(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    _write(imgs / "blank.png", np.zeros((512, 640), np.uint8))
    data = (REAL / "left03.jpg").read_bytes()
    (imgs / "corrupt.jpg").write_bytes(data[: len(data) // 3])
    (imgs / "readme.png").write_text("not an image")
    shutil.copy(REAL / "left01.jpg", imgs / "good01.jpg")
    out = tmp_path / "cal.json"
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(imgs), "--target", "chessboard:9x6:25mm",
                   "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2
    for name in ("blank.png", "corrupt.jpg", "readme.png", "good01.jpg"):
        assert name in err
    assert "at least 3 views" in err and not out.exists()
    # wrong pattern size (8×6 asked, 9×6 shown; OpenCV alone finds an 8×6 sub-grid in left06 and
    # left14): every image refused with that reason; an existing file stays untouched
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for k in ("01", "06", "10", "14"):
        shutil.copy(REAL / f"left{k}.jpg", wrong / f"left{k}.jpg")
    out.write_text("previous calibration")
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(wrong), "--target", "chessboard:8x6:25",
                   "--out", str(out), "--no-progress", "--json"])
    cap = capsys.readouterr()
    assert rc == 2 and out.read_text() == "previous calibration"
    s = json.loads(cap.out)
    assert s["ok"] is False and len(s["rejected"]) == 4
    assert all(v.startswith("wrong_pattern_size") for v in s["rejected"].values()), s["rejected"]
    assert "left06.jpg" in cap.err and "larger than the target" in s["rejected"]["left06.jpg"]
    assert list(tmp_path.glob(".cal.json.*")) == []


@needs_real
def test_cli_strict_and_lenient_with_one_bad_image(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for k in range(1, 7):
        shutil.copy(REAL / f"left{k:02d}.jpg", imgs / f"left{k:02d}.jpg")
    _write(imgs / "zz_blank.png", np.full((512, 640), 200, np.uint8))
    out = tmp_path / "cal.json"
    base = ["calibrate", "intrinsics", "--images", str(imgs), "--target", "chessboard:9x6:1", "--out", str(out),
            "--no-progress", "--holdout", "0"]
    assert _run_cli(base + ["--strict"]) == 2
    assert "zz_blank.png" in capsys.readouterr().err and not out.exists()
    # lenient: the blank image is listed and left out; 6 views leave k2 undetermined, so the
    # verdict FAILs (exit 1) while the calibration file is still written
    assert _run_cli(base + ["--json"]) == 1
    s = json.loads(capsys.readouterr().out)
    assert s["verdict"] == "FAIL" and any("k2" in r for r in s["reasons"])
    assert s["n_views_used"] == 6 and list(s["rejected"]) == ["zz_blank.png"]
    assert s["rejected"]["zz_blank.png"].startswith("blank") and s["holdout_rms_px"] is None
    assert read_calibration(out).doc["provenance"]["images_rejected"] == s["rejected"]


def test_cli_bad_arguments_exit_2(tmp_path, capsys):
    out = tmp_path / "cal.json"
    for target in ("chessboard:9x6", "chessboard:9by6:25", "chessboard:9x6:-1mm", "circles:4x11:20"):
        rc = _run_cli(["calibrate", "intrinsics", "--images", str(tmp_path), "--target", target, "--out", str(out)])
        assert rc == 2
        assert "--target" in capsys.readouterr().err
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(tmp_path / "missing"), "--target",
                   "chessboard:9x6:25", "--out", str(out), "--no-progress"])
    assert rc == 2 and "missing" in capsys.readouterr().err
    rc = _run_cli(["calibrate", "intrinsics", "--images", str(tmp_path), "--target", "chessboard:9x6:25",
                   "--out", str(tmp_path / "no" / "cal.json")])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    assert not out.exists()


def test_parse_target_grammar():
    t = parse_target("chessboard:9x6:25mm")
    assert (t.cols, t.rows, t.square_m) == (9, 6, 0.025)
    c = parse_target("charuco:8x6:30:22:5X5_100")
    assert (c.squares_x, c.squares_y, c.square_m, c.marker_m, c.dictionary) == (8, 6, 0.03, 0.022, "DICT_5X5_100")
    # one parser, one behaviour: a typed error (a ValueError too) naming the spec and the grammar
    for bad in ("chessboard:9x6", "chessboard:9by6:25", "chessboard:9x6:-1mm", "circles:4x11:20"):
        with pytest.raises(TargetSpecError, match=r"bad --target .*use chessboard:COLSxROWS:SQUARE_mm"):
            parse_target(bad, what="--target")
    assert issubclass(TargetSpecError, ValueError)


def test_charuco_detection_on_a_render():
    from ulscal.jigs.targets import CharucoTarget
    from ulscal.scanner.device import load_device
    from ulscal.sim.targets_render import random_board_poses, render_target_view

    dev = load_device("uls100")
    tg = CharucoTarget(8, 6, 0.03, 0.022)
    rng = np.random.default_rng(3)
    T = random_board_poses(dev, tg, 1, rng, max_tilt_deg=20.0)[0]
    ti = render_target_view(dev, tg, T, rng=rng)
    d = detect_corners(ti.image, tg, name="charuco.png")
    assert d.orientation == "ids" and d.n_corners >= 20
    e = np.linalg.norm(d.corners_px - ti.corners_px[d.ids], axis=1)
    assert np.sqrt(np.mean(e ** 2)) < 0.15
    np.testing.assert_array_equal(d.object_points, tg.corners_board()[d.ids])
    with pytest.raises(DetectionError) as err:
        detect_corners(np.full((582, 752), 40, np.uint8), tg, name="dark.png")
    assert err.value.reason == "blank" and "dark.png" in str(err.value)


def test_rational_model_and_fixed_terms():
    from ulscal.scanner.device import load_device

    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    cam = dev.camera
    obj, img = _synthetic_views(dev, tg, 10, np.random.default_rng(21), 0.05)
    size = (cam.width_px, cam.height_px)
    r8 = calibrate_intrinsics(obj, img, size, model="rational")
    assert len(r8.camera.dist) == 8 and r8.param_names[-3:] == ("k4", "k5", "k6")
    assert np.all(r8.sigma > 0)
    r2 = calibrate_intrinsics(obj, img, size, model="k1k2")
    assert r2.camera.dist[2:] == (0.0, 0.0, 0.0)
    assert [r2.sigma_of(n) for n in ("p1", "p2", "k3")] == [0.0, 0.0, 0.0] and r2.sigma_of("k2") > 0
    # a model that lacks the true tangential terms fits worse than the full one
    r5 = calibrate_intrinsics(obj, img, size)
    assert r2.rms_px > r5.rms_px


def test_detect_folder_skips_non_image_names_and_reports_failures(tmp_path):
    (tmp_path / "README.txt").write_text("notes")
    (tmp_path / "bad.jpg").write_text("not a jpeg")
    (tmp_path / ".hidden.png").write_text("ignored")
    _write(tmp_path / "flat.png", np.full((100, 120), 50, np.uint8))
    fd = detect_folder(tmp_path, ChessboardTarget(9, 6, 0.025))
    assert fd.skipped == ["README.txt"] and fd.detections == []
    assert sorted(fd.failures) == ["bad.jpg", "flat.png"]
    assert fd.rejected["bad.jpg"].startswith("not_an_image") and fd.rejected["flat.png"].startswith("blank")
    with pytest.raises(DetectionError, match="not a folder"):
        detect_folder(tmp_path / "nope", ChessboardTarget(9, 6, 0.025))
