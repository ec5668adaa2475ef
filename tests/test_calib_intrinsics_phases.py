"""The phases of `ulscal.calib.intrinsics.calibrate_intrinsics`, one by one, on synthetic views of
the virtual uls100 camera with known board poses (corners projected with ulscal's own camera
model plus seeded Gaussian noise)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ulscal.calib.errors import CalibrationError
from ulscal.calib.intrinsics import (MIN_VIEWS, OutlierRule, _board_poses, _calibrate_once,
                                     _calibrate_rejecting_outliers, _corner_id_arrays, _flags, _holdout_figure,
                                     _initial_guess, _parameter_sigmas, _worst_residuals)
from ulscal.geometry.transforms import apply_points
from ulscal.jigs.targets import ChessboardTarget
from ulscal.scanner.device import load_device
from ulscal.sim.targets_render import random_board_poses


@pytest.fixture(scope="module")
def views():
    """10 views (known poses) of a 9×6 board, 0.05 px noise; view 4 with 1 px noise."""
    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    rng = np.random.default_rng(11)
    poses = random_board_poses(dev, tg, 10, rng)
    obj = [tg.corners_board()] * len(poses)
    imgs = []
    for k, T in enumerate(poses):
        q, ok = dev.camera.project(apply_points(T, obj[k]))
        assert ok.all()
        imgs.append(q + rng.normal(0.0, 1.0 if k == 4 else 0.05, q.shape))
    size = (dev.camera.width_px, dev.camera.height_px)
    return {"cam": dev.camera, "poses": poses, "obj": obj, "imgs": imgs, "size": size,
            "names": [f"v{k}.png" for k in range(len(poses))]}


def main_run(V, model="k1k2p1p2k3", outlier_rule=OutlierRule()):
    flags, _, ndist = _flags(model)
    return _calibrate_rejecting_outliers(V["obj"], V["imgs"], V["names"], V["size"], flags, ndist, None, None,
                                         outlier_rule)


def test_corner_ids_and_initial_guess(views):
    V = views
    ids = _corner_id_arrays(None, V["imgs"], V["names"])
    assert all(np.array_equal(i, np.arange(54)) for i in ids)
    with pytest.raises(CalibrationError, match="3 corner-id arrays for 10 views"):
        _corner_id_arrays(ids[:3], V["imgs"], V["names"])
    with pytest.raises(CalibrationError, match="v0.png: 53 corner ids"):
        _corner_id_arrays([i[1:] for i in ids], V["imgs"], V["names"])
    assert _initial_guess(V["obj"], None, 5) == (None, None)                 # planar: OpenCV starts itself
    K0, d0 = _initial_guess(V["obj"], V["cam"], 8)
    assert np.array_equal(K0, V["cam"].to_opencv()[0]) and d0.size == 8 and np.all(d0[5:] == 0.0)
    assert np.array_equal(d0[:5], V["cam"].to_opencv()[1][:5])
    bent = [o + np.c_[np.zeros((len(o), 2)), 0.1 * o[:, :1]] for o in V["obj"]]
    with pytest.raises(CalibrationError, match="z = 0 plane"):
        _initial_guess(bent, None, 5)
    assert _initial_guess(bent, V["cam"], 5)[1].size == 5


def test_outlier_rejection_drops_the_noisy_view(views):
    run, active, rejected, rejected_rms, rounds = main_run(views)
    assert active == [k for k in range(10) if k != 4] and list(rejected) == ["v4.png"]
    assert rejected["v4.png"].startswith("outlier: view RMS") and "round 0" in rejected["v4.png"]
    assert rejected_rms["v4.png"] > 0.5
    assert [r["dropped"] for r in rounds] == [["v4.png"], []] and rounds[1]["n_views"] == 9
    assert rounds[1]["rms_px"] == run.rms and run.rms == pytest.approx(0.05 * math.sqrt(2), rel=0.1)   # 2-D RMS
    assert len(run.residuals) == 9
    # no rule: one round with every view; a rule that may drop nothing refuses
    run0, active0, rej0, _, rounds0 = main_run(views, outlier_rule=None)
    assert active0 == list(range(10)) and rej0 == {} and len(rounds0) == 1 and run0.rms > 3 * run.rms
    with pytest.raises(CalibrationError, match="outlier rejection would drop 1 of 10"):
        main_run(views, outlier_rule=OutlierRule(max_fraction=0.05))


def test_board_poses_recover_the_true_poses(views):
    run, active, *_ = main_run(views)
    names = [views["names"][k] for k in active]
    T = _board_poses(names, run)
    assert list(T) == names
    for k, n in zip(active, names):
        T_true = views["poses"][k]
        assert np.array_equal(T[n][3], [0, 0, 0, 1])
        assert np.abs(T[n][:3, :3] - T_true[:3, :3]).max() < 2e-3
        assert np.abs(T[n][:3, 3] - T_true[:3, 3]).max() < 2e-3 * np.linalg.norm(T_true[:3, 3])


@pytest.mark.parametrize("model", ["k1k2", "k1k2p1p2k3", "rational"])
def test_parameter_sigmas(views, model):
    """Values are the run's; fixed terms have σ = 0; the Jacobian σ agree with OpenCV's and the
    truth is within 3σ (the true lens is the 5-term model)."""
    V = views
    _, free_dist, ndist = _flags(model)
    run, active, *_ = main_run(V, model)
    names, free, params, sigma, std_cv, cov, s2, notes = _parameter_sigmas([V["obj"][k] for k in active], run,
                                                                           ndist, free_dist)
    assert len(names) == 4 + ndist and free == ("fx_px", "fy_px", "cx_px", "cy_px") + free_dist
    assert np.array_equal(params, np.concatenate([[run.K[0, 0], run.K[1, 1], run.K[0, 2], run.K[1, 2]], run.dist]))
    fixed = [i for i, n in enumerate(names) if n not in free]
    assert np.all(sigma[fixed] == 0.0) and np.all(cov[fixed] == 0.0)
    assert np.allclose(sigma, np.sqrt(np.diag(cov)), rtol=1e-12, atol=0)
    assert math.sqrt(s2) == pytest.approx(0.05, rel=0.2)
    if model == "rational":                  # k4..k6 are barely determined here: OpenCV's σ are not
        assert len(notes) == 1 and notes[0].endswith("the Jacobian σ is reported")
    else:
        assert notes == [] and np.allclose(std_cv, sigma, rtol=0.05, atol=0)
    cam = V["cam"]
    for i, truth in enumerate((cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)):
        assert abs(params[i] - truth) < 3 * sigma[i] + (0.5 if model == "k1k2" else 0.0), names[i]


def test_worst_residuals_largest_first():
    res = {"a": np.array([[0.3, 0.4], [0.0, 0.1]]), "b": np.array([[-0.5, 0.0], [0.0, 0.0], [0.6, -0.8]])}
    img = {"a": np.array([[1.0, 2.0], [3.0, 4.0]]), "b": np.array([[5.0, 6.0], [7.0, 8.0], [9.0, 10.0]])}
    ids = {"a": np.array([7, 8]), "b": np.array([0, 1, 2])}
    w = _worst_residuals(["a", "b"], ids, res, img, 3)
    assert [(e["view"], e["corner"]) for e in w] == [("b", 2), ("a", 7), ("b", 0)]     # 1.0, then a tie of 0.5
    assert w[0] == {"view": "b", "corner": 2, "residual_px": 1.0, "u_px": 9.0, "v_px": 10.0, "du_px": 0.6,
                    "dv_px": -0.8}
    assert len(_worst_residuals(["a", "b"], ids, res, img, 99)) == 5 and _worst_residuals(["a"], ids, res, img, 0) == []


def test_holdout_figure(views):
    """Held out: intrinsics from the others, pose-only refit; its RMS is that of the corner noise."""
    V = views
    flags, _, ndist = _flags("k1k2p1p2k3")
    used = [n for k, n in enumerate(V["names"]) if k != 4]
    obj_d = {n: V["obj"][k] for k, n in enumerate(V["names"])}
    img_d = {n: V["imgs"][k] for k, n in enumerate(V["names"])}
    notes = []
    h = _holdout_figure(used[-2:], used, obj_d, img_d, V["size"], flags, ndist, None, None, notes)
    assert notes == [] and h.held_out == tuple(used[-2:]) and h.train == tuple(used[:-2])
    assert h.holdout_rms_px == pytest.approx(0.05 * math.sqrt(2), rel=0.3) and set(h.view_rms_px) == set(used[-2:])
    tr = _calibrate_once([obj_d[n] for n in used[:-2]], [img_d[n] for n in used[:-2]], V["size"], flags, ndist)
    assert h.train_rms_px == tr.rms and h.camera.fx_px == tr.K[0, 0]
    assert _holdout_figure([], used, obj_d, img_d, V["size"], flags, ndist, None, None, notes) is None and not notes
    assert _holdout_figure(used[2:], used, obj_d, img_d, V["size"], flags, ndist, None, None, notes) is None
    assert notes == [f"no held-out figure: holding out 7 views leaves 2 for training (need ≥ {MIN_VIEWS})"]
