"""Guided acquisition of the station's board views (issue 16, build item 6, acceptance 4).

On the virtual scanner (`ulscal.sim.station_camera`): the guided acquisition ends with a set
that PASSes in fewer than 15 views, and 15 views of the same operator without guidance give a
largest projection σ no smaller; near-duplicates and boardless grabs are refused; ``ulscal
station acquire --port sim`` writes a folder that ``ulscal calibrate station`` calibrates; a
silent port is exit 2 with nothing written.
"""

from __future__ import annotations

import json
import os
import tty

import numpy as np
import pytest

from ulscal.calib.acquire import (ACQUISITION_JSON, COVERAGE_PNG, AcquisitionConfig, BoardAcquisition,
                                  acquire_boards, view_params)
from ulscal.cli.main import main
from ulscal.jigs.targets import parse_target
from ulscal.scanner.device import load_device
from ulscal.sim.station_camera import SimulatedOperator, VirtualStationCamera

BOARD = "chessboard:9x6:30mm"


@pytest.fixture(scope="module")
def dev():
    return load_device("uls100")


@pytest.fixture(scope="module")
def target():
    return parse_target(BOARD, what="board")


def _guided(dev, target, seed):
    op = SimulatedOperator(dev, target, seed=seed, guided=True)
    return acquire_boards(VirtualStationCamera(dev, target, op, seed=seed), target, guide=op.hear)


def _random_views(dev, target, seed, n):
    """``n`` kept views of the same operator, ignoring the guidance (its near-duplicates refused too)."""
    op = SimulatedOperator(dev, target, seed=seed, guided=False)
    cam = VirtualStationCamera(dev, target, op, seed=seed)
    acq = BoardAcquisition(target)
    while acq.status().n_views < n:
        acq.offer(cam.grab())
    return acq.status()


@pytest.mark.parametrize("seed", [0, 1, 3, 4, 5])
def test_guided_acquisition_passes_in_fewer_views_than_15_random_ones_need(dev, target, seed):
    res = _guided(dev, target, seed)
    st = res.status
    assert res.done and st.verdict == "PASS", st.reasons
    N, P = st.n_views, st.max_projection_sigma_px
    assert N < 15
    assert P <= AcquisitionConfig().stop_sigma_ratio * st.residual_sigma_px
    rnd = _random_views(dev, target, 1000 + seed, 15)       # the operator's random poses, another draw
    P_random = rnd.max_projection_sigma_px
    print(f"seed {seed}: guided N={N} ({st.n_grabs} grabs) P={P:.3f} px; 15 random P={P_random:.3f} px "
          f"({rnd.verdict})")
    assert P <= P_random
    # Every grab is accounted for, and the guidance came from the predicted-σ search once calibrated.
    assert len(res.acquisition.offers) == st.n_grabs and len(res.guidance) == st.n_grabs
    assert any(g.predicted_sigma_px is not None for g in res.guidance[3:])


def test_a_near_duplicate_and_a_grab_without_a_board_are_refused(dev, target):
    op = SimulatedOperator(dev, target, seed=7, guided=False, retake_prob=0.0)
    cam = VirtualStationCamera(dev, target, op, seed=7)
    img = cam.grab()
    acq = BoardAcquisition(target, AcquisitionConfig(near_duplicate_px=15.0))
    assert acq.offer(img).kept
    again = acq.offer(np.roll(img, 3, axis=1))                 # the board 3 px further right: not moved enough
    assert not again.kept and again.reason.startswith("near-duplicate") and "board_00.png" in again.reason
    blank = acq.offer(np.full_like(img, 40))
    assert not blank.kept and blank.reason.startswith("no board")
    st = acq.status()
    assert (st.n_views, st.n_grabs, st.verdict) == (1, 3, None)
    assert set(st.bars) == {"x", "y", "size", "skew"} and all(v == 0.0 for k, v in st.bars.items() if k in "xy")


def test_ros_parameters_of_a_head_on_board_at_the_centre(dev, target):
    from ulscal.calib.acquire import board_pose_at
    from ulscal.calib.detect import detect_corners
    from ulscal.sim.targets_render import render_target_view

    cam = dev.camera
    T = board_pose_at(cam, target, cam.cx_px, cam.cy_px, 0.6, (1.0, 0.0), 0.0)
    det = detect_corners(render_target_view(dev, target, T, rng=1).image, target)
    p = view_params(det, target)
    assert abs(p.x - 0.5) < 0.08 and abs(p.y - 0.5) < 0.08 and p.skew < 0.05
    # size: the outer corners' quadrilateral (8 × 5 squares of 30 mm) at 0.6 m, against the image area
    expect = np.sqrt(0.24 * 0.15 * cam.fx_px * cam.fy_px / 0.6 ** 2 / (cam.width_px * cam.height_px))
    assert p.size == pytest.approx(expect, rel=0.05)


def test_station_acquire_on_the_virtual_scanner_writes_a_folder_calibrate_station_accepts(tmp_path, capsys,
                                                                                        monkeypatch):
    monkeypatch.setenv("ULSCAL_WORKERS", "1")
    out = tmp_path / "station"
    rc = main(["station", "acquire", "--port", "sim", "--out", str(out), "--seed", "0", "--rig-stops", "1",
               "--no-progress", "--json"])
    o = capsys.readouterr()
    assert rc == 0, o.err
    doc = json.loads(o.out)
    assert doc["done"] and doc["verdict"] == "PASS" and doc["n_views"] < 15
    meta = json.loads((out / "station.json").read_text())
    assert meta["schema"] == "ulscal.station/1" and meta["board_target"] == BOARD
    assert meta["acquisition"]["views"] == doc["n_views"] and meta["acquisition"]["guided"]
    assert len(list((out / "boards").glob("board_*.png"))) == doc["n_views"]
    assert (out / "rig" / "laser_off.png").is_file() and len(meta["head_scan"]["frames"]) > 0
    assert (out / COVERAGE_PNG).read_bytes()[:4] == b"\x89PNG"
    grabs = json.loads((out / ACQUISITION_JSON).read_text())["grabs"]
    assert len(grabs) == doc["n_grabs"] and sum(g["kept"] for g in grabs) == doc["n_views"]
    rc = main(["calibrate", "station", "--images", str(out), "--out", str(tmp_path / "cal.json"),
               "--db", str(tmp_path / "records.sqlite"), "--no-progress"])
    o = capsys.readouterr()
    assert rc == 0, o.out + o.err
    assert "intrinsics verdict       PASS" in o.out


def test_an_existing_station_folder_is_refused(tmp_path, capsys):
    (tmp_path / "station.json").write_text("{}")
    rc = main(["station", "acquire", "--port", "sim", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "already holds a station" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["station.json"]


def test_a_port_nobody_answers_is_exit_2_and_nothing_written(tmp_path, capsys):
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    try:
        out = tmp_path / "station"
        rc = main(["station", "acquire", "--port", path, "--timeout-s", "0.2", "--out", str(out)])
    finally:
        os.close(master)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "no answer from" in lines[0]
    assert not out.exists()
