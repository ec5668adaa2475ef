"""Guided acquisition of the station's board views (issue 16, build item 6, acceptance 4).

On the virtual scanner (`ulscal.sim.station_camera`): the guided acquisition ends with a set
that PASSes in fewer than 15 views, and 15 views of the same operator without guidance give a
largest projection σ no smaller; near-duplicates and boardless grabs are refused; ``ulscal
station acquire --port sim`` writes a folder that ``ulscal calibrate station`` calibrates; a
silent port is exit 2 with nothing written. The rig stops and the head scan over a real port
(`ulscal.calib.acquire_station`): through a fake in-process device serving a simulated station's
images, the folder is the simulated one and calibrates the same; over ``ulscal sim-device`` on a
pty, one rig stop and the head scan are written.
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


# ----------------------------------------------------------------------------- rig stops and head scan
class FakeStationDevice:
    """A scanner in-process for the rig and head steps: serves the images of a simulated station
    folder (`simulate_station`) — the rig pair of the slide the operator set, the head frame of the
    step and approach direction the head is at — and records every call."""

    def __init__(self, folder, sector=(-4699, 4699)):
        self.folder, self.sector = folder, sector
        self.meta = json.loads((folder / "station.json").read_text())
        self.calls, self.slide_m, self.step, self.direction, self.homed = [], None, 7, 1, False

    def capture_image(self, *, laser_on=True, exposure_us=0):
        from ulscal.calib.detect import load_image

        self.calls.append(("capture", bool(laser_on)))
        if not self.homed:                                  # the rig: the pair of the slide set by the operator
            st = next(s for s in self.meta["rig_stops"] if s["slide_m"] == self.slide_m)
            return load_image(self.folder / "rig" / st["laser_on" if laser_on else "laser_off"]), {}
        fr = next(f for f in self.meta["head_scan"]["frames"] if (f["step"], f["direction"]) == (self.step,
                                                                                                  self.direction))
        assert not laser_on
        return load_image(self.folder / "head" / fr["file"]), {"step": self.step, "direction": self.direction}

    def home(self):
        self.calls.append(("home",))
        self.direction, self.step, self.homed = (1 if self.step <= 0 else -1), 0, True

    def move_to_step(self, step):
        assert self.homed and self.sector[0] <= step <= self.sector[1]
        self.calls.append(("move", int(step)))
        self.direction, self.step = (1 if step >= self.step else -1), int(step)

    def wait_idle(self, *, timeout_s=60.0):
        self.calls.append(("wait",))


@pytest.fixture(scope="module")
def sim_station(tmp_path_factory):
    from ulscal.calib.station import rig_slides_m
    from ulscal.sim.station import simulate_station

    return simulate_station("uls100", tmp_path_factory.mktemp("sim") / "station", n_boards=14, seed=2,
                            rig_slides=rig_slides_m(3), progress=False)


def test_rig_stops_and_head_scan_through_a_device_give_the_folder_run_station_reads(sim_station, tmp_path, dev):
    import shutil

    from ulscal.calib.acquire_station import (acquire_head_scan, acquire_rig_stops, record_station_steps,
                                              update_station_json)
    from ulscal.calib.detect import load_image
    from ulscal.calib.head import load_head_fixture, plan_head_scan
    from ulscal.calib.station import _station_inputs, rig_slides_m, run_station

    fake = FakeStationDevice(sim_station)
    out = tmp_path / "station"
    shutil.copytree(sim_station / "boards", out / "boards")
    slides = rig_slides_m(3)
    asked = []

    def ready(k, slide_m):                                   # the operator slides the rig, then says so
        asked.append((k, slide_m))
        fake.slide_m = slide_m
        fake.calls.append(("ready", k))

    stops = acquire_rig_stops(fake, out, slides, ready=ready)
    fixture = load_head_fixture("head_fixture_uls100")
    steps, dirs = plan_head_scan(dev, fixture)
    head = acquire_head_scan(fake, out, steps, dirs, fixture=fixture.name, sector_steps=fake.sector)
    record_station_steps(out, rig="calibration_rig_uls100", rig_stops=stops, head_scan=head)
    update_station_json(out, {}, board_target="chessboard:9x6:30mm", device="uls100")

    # The calls: per stop the operator, then laser off and laser on; the head homed, then the plan's
    # positions in order, each approached in its plan's direction (20 steps of take-up before each sweep).
    assert asked == list(enumerate(slides))
    n_rig = 3 * len(slides)
    assert fake.calls[:n_rig] == [c for k in range(len(slides)) for c in (("ready", k), ("capture", False),
                                                                         ("capture", True))]
    moves = [c[1] for c in fake.calls[n_rig:] if c[0] == "move"]
    s0, top = int(steps[0]), int(steps[len(steps) // 2])
    assert fake.calls[n_rig] == ("home",)
    assert moves == [s0 - 20, *map(int, steps[:len(steps) // 2]), top + 20, *map(int, steps[len(steps) // 2:])]
    assert [c for c in fake.calls[n_rig:] if c[0] == "capture"] == [("capture", False)] * len(steps)
    # The layout is the simulated station's: same files, same pixels, same station.json sections.
    meta, _, rig_model, _ = _station_inputs(out, "uls100", None)
    assert meta["rig_stops"] == fake.meta["rig_stops"] and meta["head_scan"] == fake.meta["head_scan"]
    assert rig_model.name == "calibration_rig_uls100"
    for sub in ("rig", "head"):
        names = sorted(p.name for p in (sim_station / sub).iterdir())
        assert sorted(p.name for p in (out / sub).iterdir()) == names
        for n in names:
            assert np.array_equal(load_image(out / sub / n), load_image(sim_station / sub / n))
    a = run_station(sim_station, tmp_path / "a.json", device="uls100", progress=False)
    b = run_station(out, tmp_path / "b.json", device="uls100", progress=False)
    assert b.passed and b.figures["head"] == a.figures["head"] and b.figures["laser_plane"] == a.figures["laser_plane"]


def test_a_head_position_that_cannot_be_approached_in_its_direction_is_refused(sim_station, tmp_path):
    from ulscal.calib.acquire_station import acquire_head_scan
    from ulscal.calib.errors import CalibrationError

    fake = FakeStationDevice(sim_station, sector=(-1667, 4699))
    with pytest.raises(CalibrationError, match="cannot be approached with direction \\+1"):
        acquire_head_scan(fake, tmp_path, [-1667], [1], fixture="f", sector_steps=fake.sector)
    assert not (tmp_path / "head").exists()


def test_station_acquire_over_sim_device_drives_the_rig_stop_and_the_head_scan(tmp_path, capsys, monkeypatch):
    import io

    from ulscal.sim.device_process import start_sim_device, stop_sim_device

    proc, port = start_sim_device("--pty", "--source", "synthetic", "--no-pacing", "--motion-steps-per-s", "1e5")
    out = tmp_path / "station"
    try:
        monkeypatch.setattr("sys.stdin", io.StringIO("\n\n"))    # Enter for the rig stop and the fixture
        rc = main(["station", "acquire", "--port", port, "--timeout-s", "5", "--out", str(out), "--max-grabs", "3",
                   "--grab-interval-s", "0", "--rig-stops", "1", "--json"])
    finally:
        assert stop_sim_device(proc) == 0
    o = capsys.readouterr()
    assert rc == 1, o.err                                      # no board in the synthetic scene: not enough views
    doc = json.loads(o.out)
    assert (doc["rig_stops"], doc["n_views"]) == (1, 0)
    assert "rig stop 1/1: put the rig at slide position +0.0 mm" in o.err and "head fixture" in o.err
    meta = json.loads((out / "station.json").read_text())
    assert meta["rig_stops"] == [{"slide_m": 0.0, "laser_off": "laser_off.png", "laser_on": "laser_on.png"}]
    frames = meta["head_scan"]["frames"]
    assert doc["head_frames"] == len(frames) and [f["direction"] for f in frames] == [1] * (len(frames) // 2) + [-1] * (
        len(frames) // 2)
    assert all((out / "head" / f["file"]).is_file() for f in frames) and (out / "rig" / "laser_on.png").is_file()


def test_stdin_closed_at_a_rig_stop_is_exit_2_and_nothing_written(tmp_path, capsys, monkeypatch):
    import io

    from ulscal.sim.device_process import start_sim_device, stop_sim_device

    proc, port = start_sim_device("--pty", "--source", "synthetic", "--no-pacing", "--motion-steps-per-s", "1e5")
    out = tmp_path / "station"
    try:
        monkeypatch.setattr("sys.stdin", io.StringIO(""))
        rc = main(["station", "acquire", "--port", port, "--timeout-s", "5", "--out", str(out), "--max-grabs", "3",
                   "--grab-interval-s", "0", "--rig-stops", "2", "--no-progress"])
    finally:
        assert stop_sim_device(proc) == 0
    err = capsys.readouterr().err
    assert rc == 2 and "stdin closed while waiting for the operator" in err
    assert not out.exists()
