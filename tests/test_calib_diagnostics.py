"""The intrinsics diagnostics (issue 16, item 3 and acceptance 3): residuals by image region,
board poses, leave-one-out, and the report's "Diagnostics" section on the real set.

Simulated views: a 640 × 480 camera with 5-term distortion, a 9 × 6 board (40 mm) at seeded
random poses that keep it inside the image (coverage ~85 %), corners forward-projected with
``cv2.projectPoints`` plus seeded Gaussian noise (0.1 px). The leave-one-out is checked against recalibrations made here with
``cv2.calibrateCamera`` directly, and its corner shifts against ``cv2.undistortPoints`` (iterated to convergence) /
``cv2.projectPoints``, not against ulscal's own projection.

Real data: ../shared/data/real/chessboard_9x6 (25 views); the test that needs it fails, not
skips, when it is missing.
"""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from ulscal.calib.diagnostics import (board_poses, camera_frustum, image_corners_px, intrinsics_diagnostics,
                                      leave_one_out, region_residuals)
from ulscal.calib.intrinsics import calibrate_intrinsics

from _reports import external_references
from _shared_data import shared_path

CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)     # as ulscal.calib.intrinsics


#: The simulated camera: 640 × 480 px, OpenCV intrinsics and 5-term distortion.
SIZE = (640, 480)
K_TRUE = np.array([[500.0, 0.0, 322.0], [0.0, 505.0, 238.0], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([-0.12, 0.05, 0.0005, -0.0003, 0.0])
#: A 9 × 6 board of 40 mm squares, centred on its frame's origin (m).
BOARD = np.array([[0.04 * i - 0.16, 0.04 * j - 0.10, 0.0] for j in range(6) for i in range(9)])


def _sim(n_views, *, seed=1, noise_px=0.1):
    """``n_views`` views of `BOARD` 0.45–0.7 m away, centred anywhere in the middle 60 % of the image,
    tilted up to 35° about x and y and turned up to 17° about z, every corner 5 px inside the image:
    (per-view pixels (N, 2) from cv2.projectPoints + seeded Gaussian noise, true T_cam_board (4, 4))."""
    rng = np.random.default_rng(seed)
    W, H = SIZE
    imgs, poses = [], []
    while len(imgs) < n_views:
        u, v, z = rng.uniform(0.2, 0.8) * W, rng.uniform(0.2, 0.8) * H, rng.uniform(0.45, 0.7)
        t = np.array([(u - K_TRUE[0, 2]) / K_TRUE[0, 0] * z, (v - K_TRUE[1, 2]) / K_TRUE[1, 1] * z, z])
        rv = np.radians(rng.uniform(-35, 35, 3) * [1.0, 1.0, 0.5])
        q, _ = cv2.projectPoints(BOARD.reshape(-1, 1, 3), rv, t, K_TRUE, DIST_TRUE)
        q = q.reshape(-1, 2)
        if np.all(q >= 5) and np.all(q[:, 0] < W - 5) and np.all(q[:, 1] < H - 5):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = cv2.Rodrigues(rv)[0], t
            imgs.append(q + rng.normal(scale=noise_px, size=q.shape))
            poses.append(T)
    return imgs, poses


def _calibrate(imgs):
    return calibrate_intrinsics([BOARD] * len(imgs), imgs, SIZE, names=[f"v{k:02d}" for k in range(len(imgs))],
                                outlier_rule=None)


@pytest.fixture(scope="module")
def sim8():
    imgs, poses = _sim(8)
    return imgs, poses, _calibrate(imgs)


# ----------------------------------------------------------------------------- leave-one-out
def test_leave_one_out_is_a_true_recalibration(sim8):
    """Each leave-one-out figure equals cv2.calibrateCamera run here without that view, and the
    corner shift equals the corner pixels undistorted with the full calibration (OpenCV) and
    re-projected with the one without the view."""
    imgs, _, res = sim8
    obj = BOARD
    loo = leave_one_out(res)
    assert loo.start == "scratch" and len(loo.views) == 8 and loo.seconds > 0
    size = SIZE
    K_full, d_full = res.camera.to_opencv()
    corners = image_corners_px(size)
    x_n = cv2.undistortPoints(corners.reshape(-1, 1, 2), K_full, d_full,
                              criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15)).reshape(-1, 2)
    p_n = np.column_stack([x_n, np.ones(4)])
    for k in range(8):
        keep = [i for i in range(8) if i != k]
        _, K, d, _, _ = cv2.calibrateCamera([obj.astype(np.float32).reshape(-1, 1, 3)] * 7,
                                            [imgs[i].astype(np.float32).reshape(-1, 1, 2) for i in keep], size,
                                            None, None, flags=0, criteria=CRITERIA)
        direct = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], d.ravel()[:5]]
        v = loo.of(f"v{k:02d}")
        assert v.why == ""
        np.testing.assert_allclose(v.params, direct, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(v.delta, direct - res.params, rtol=1e-5, atol=1e-6)
        q, _ = cv2.projectPoints(p_n, np.zeros(3), np.zeros(3), K, d)
        np.testing.assert_allclose(v.corner_shift_px, np.hypot(*(q.reshape(-1, 2) - corners).T), atol=1e-4)
        assert v.left_out_rms_px >= res.view_rms_px[f"v{k:02d}"] * 0.99          # the view did not shape these
    ranked = [loo.of(n).max_corner_shift_px for n in loo.ranking]
    assert ranked == sorted(ranked, reverse=True)


def test_starting_from_the_full_solution_gives_the_same_leave_one_out(sim8):
    *_, res = sim8
    a, b = leave_one_out(res, start="scratch"), leave_one_out(res, start="full")
    assert b.start == "full" and a.ranking == b.ranking
    for va, vb in zip(a.views, b.views):
        np.testing.assert_allclose(va.params, vb.params, rtol=1e-6, atol=1e-7)


def test_a_view_with_a_perturbed_corner_set_is_ranked_most_influential():
    """One view of 15 gets a perturbed corner set (its first row of 9 corners moved by (2, 1.4) px,
    as a mis-detected row would be): leaving it out changes the result most, by a clear margin,
    although no outlier rule dropped it (its RMS 0.8 px)."""
    imgs, _ = _sim(15, seed=2)
    bad = 4
    imgs[bad][:9] += [2.0, 1.4]
    res = _calibrate(imgs)
    loo = leave_one_out(res)
    assert loo.ranking[0] == f"v{bad:02d}", [(n, loo.of(n).max_corner_shift_px) for n in loo.ranking]
    first, second = (loo.of(n).max_corner_shift_px for n in loo.ranking[:2])
    assert first > 2 * second
    clean = leave_one_out(_calibrate(_sim(15, seed=2)[0]))
    assert clean.of(f"v{bad:02d}").max_corner_shift_px < first / 5              # the perturbation did it


def test_too_few_views_for_a_leave_one_out_say_why(sim8):
    imgs, *_ = sim8
    res = _calibrate(imgs[:3])
    loo = leave_one_out(res)
    assert loo.views == () and "3 views used" in loo.why
    assert intrinsics_diagnostics(res).summary()["leave_one_out"]["why"] == loo.why
    with pytest.raises(ValueError, match="start must be one of"):
        leave_one_out(res, start="warm")


# ----------------------------------------------------------------------------- regions and poses
def test_region_rms_equals_a_direct_computation(sim8):
    """Per cell, the RMS and mean residual equal the ones computed here corner by corner with the
    cell borders ``−0.5 + i W / cols``; the counts are the coverage grid's."""
    *_, res = sim8
    g = region_residuals(res)
    gr, gc = res.coverage_grid.shape
    assert g.grid == (gc, gr)
    np.testing.assert_array_equal(g.counts, res.coverage_grid)
    W, H = SIZE
    ue, ve = np.linspace(-0.5, W - 0.5, gc + 1), np.linspace(-0.5, H - 0.5, gr + 1)
    np.testing.assert_allclose(g.u_edges_px, ue)
    cells: dict = {}
    for n in res.views:
        for (u, v), e in zip(res.image_points[n], res.residuals_px[n]):
            i = next(i for i in range(gc) if ue[i] <= u < ue[i + 1])
            j = next(j for j in range(gr) if ve[j] <= v < ve[j + 1])
            cells.setdefault((j, i), []).append(e)
    for j in range(gr):
        for i in range(gc):
            if (j, i) not in cells:
                assert g.counts[j, i] == 0 and np.isnan(g.rms_px[j, i])
                continue
            e = np.array(cells[(j, i)])
            assert g.counts[j, i] == len(e)
            assert g.rms_px[j, i] == pytest.approx(np.sqrt(np.mean(np.sum(e * e, axis=1))), rel=1e-12)
            np.testing.assert_allclose(g.mean_px[j, i], e.mean(axis=0), rtol=1e-10, atol=1e-14)
    worst = g.worst_cells(3)
    assert worst[0]["rms_px"] == pytest.approx(np.nanmax(g.rms_px)) and len(worst) == 3
    s = g.summary()
    json.dumps(s, allow_nan=False)                                   # empty cells are null, not NaN
    assert sum(map(sum, s["counts"])) == res.n_corners


def test_board_poses_are_the_calibrated_poses_in_the_camera_frame(sim8):
    _, truth, res = sim8
    obj = BOARD
    poses = board_poses(res)
    assert [p.view for p in poses] == list(res.views)
    for p, T in zip(poses, truth):
        np.testing.assert_allclose(p.points_cam_m, obj @ p.T_cam_board[:3, :3].T + p.T_cam_board[:3, 3])
        assert p.outline_cam_m.shape == (5, 3)
        np.testing.assert_allclose(p.centre_cam_m, (obj @ T[:3, :3].T + T[:3, 3]).mean(axis=0), atol=2e-3)
        normal = T[:3, 2] * np.sign(T[2, 2])
        assert p.tilt_deg == pytest.approx(np.degrees(np.arccos(normal[2])), abs=0.3)
    fr = camera_frustum(res.camera, 2.0)
    assert fr.shape == (5, 3) and np.all(fr[1:, 2] == 2.0)
    q, ok = res.camera.project(fr[1:])
    np.testing.assert_allclose(q[[0, 1, 3, 2]], image_corners_px(SIZE), atol=1e-6)


def test_the_diagnostics_leave_the_intrinsics_numbers_alone(sim8, tmp_path):
    """report.json gains a ``diagnostics`` section; the ``intrinsics`` section is the same, key for
    key and number for number, as without the diagnostics."""
    from ulscal.calib.report import write_intrinsics_report

    *_, res = sim8
    _, j0 = write_intrinsics_report(tmp_path / "without", res, diagnostics=False)
    html, j1 = write_intrinsics_report(tmp_path / "with", res)
    d0, d1 = json.loads(j0.read_text()), json.loads(j1.read_text())
    assert d0["sections"]["intrinsics"] == d1["sections"]["intrinsics"]
    assert set(d1["sections"]) == {"intrinsics", "diagnostics"}
    diag = d1["sections"]["diagnostics"]
    assert {"regions", "board_poses", "leave_one_out", "views", "seconds"} <= set(diag)
    assert diag["n_thumbnails"] == len(diag["views"]) == len(diag["board_poses"]) == res.n_views_used
    text = html.read_text(encoding="utf-8")
    assert "No image file: the corners are drawn on a grey frame." in text      # synthetic corners, no images
    assert external_references(text) == []


# ----------------------------------------------------------------------------- acceptance 3
def test_the_real_sets_report_shows_every_diagnostic(tmp_path):
    """Acceptance 3: ``ulscal calibrate intrinsics --report`` on the real 25-view set shows per-image
    corners and residuals (25 thumbnails, each a link to its full-size image on the page), the board
    poses in 3-D, the residuals by region and the leave-one-out ranking; every image is embedded."""
    from ulscal.cli.main import main

    real = shared_path("data/real/chessboard_9x6", folder=True)
    rep = tmp_path / "rep"
    rc = main(["calibrate", "intrinsics", "--images", str(real), "--target", "chessboard:9x6:1",
               "--out", str(tmp_path / "cal.json"), "--report", str(rep), "--no-progress", "--serial", "REAL"])
    assert rc == 0
    html = (rep / "report.html").read_text(encoding="utf-8")
    doc = json.loads((rep / "report.json").read_text())
    n = doc["sections"]["intrinsics"]["n_views_used"]
    assert n == 25
    for heading in ("Diagnostics", "Corners and residuals per image", "Board poses relative to the camera",
                    "Residuals by image region", "Views that most change the result (leave-one-out)",
                    "Full-size views"):
        assert re.search(rf"<h[23]>{re.escape(heading)}</h[23]>", html), heading
    thumbs = re.findall(r'<a class="thumb" href="#(diag-view-\d+)"><img alt="[^"]*" src="data:image/jpeg;base64,',
                        html)
    assert len(thumbs) == n and len(set(thumbs)) == n
    for target in thumbs:                                   # click for full size: the target is on the page
        assert re.search(rf'<figure id="{target}"><img alt="[^"]*" src="data:image/jpeg;base64,', html), target
    assert external_references(html) == []
    srcs = re.findall(r'<img [^>]*src="([^"]{0,30})', html)
    assert srcs and all(s.startswith(("data:image/png;base64,", "data:image/jpeg;base64,")) for s in srcs)
    assert len(srcs) == 2 * n + 5 + 3                       # thumbnails + full size, 5 intrinsics plots, 3 diagnostics
    for name in ("board_poses", "region_residuals", "leave_one_out"):
        assert (rep / f"diagnostics_{name}.png").is_file()
    assert "<script" not in html and len(html) < 4_000_000
    diag = doc["sections"]["diagnostics"]
    loo = diag["leave_one_out"]
    assert loo["start"] == "scratch" and len(loo["views"]) == n and len(loo["ranking"]) == n
    assert loo["ranking"][0] == "left25.jpg"                # its removal moves the image corners 2.2 px
    top = {v["view"]: v for v in loo["views"]}[loo["ranking"][0]]
    assert 1.5 < top["max_corner_shift_px"] < 3.0
    assert all(v["view"] in html for v in loo["views"])
    g = diag["regions"]
    assert sum(map(sum, g["counts"])) == doc["sections"]["intrinsics"]["n_corners"] == 25 * 54
    assert 0.1 < g["median_cell_rms_px"] < 0.2
    assert [p["view"] for p in diag["board_poses"]] == doc["sections"]["intrinsics"]["views"]
    assert all(v["image"] and v["image"].endswith(v["view"]) for v in diag["views"])
