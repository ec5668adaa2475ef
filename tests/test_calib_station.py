"""The factory station on the virtual scanner: verdict, recovered geometry, bad input."""

import json
import shutil

import numpy as np
import pytest

from ulscal.calib.calfile import read_calibration
from ulscal.calib.errors import CalibrationError
from ulscal.calib.station import run_station
from ulscal.sim.station import simulate_station
from ulscal.cli.main import main
from ulscal.geometry.transforms import rotation_angle
from ulscal.scanner.device import load_device


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("station")
    return simulate_station("uls100", d / "images", n_boards=14, seed=5, progress=False)


def test_station_passes_and_recovers_the_device(station, tmp_path):
    out = tmp_path / "cal.json"
    res = run_station(station, out, device="uls100", report_dir=tmp_path / "report", progress=False)
    assert res.passed, [c for c in res.checks if not c["pass"]]
    dev = load_device("uls100")
    cal = read_calibration(out, expect_serial=dev.serial_number)
    d = cal.to_dict()
    assert d["provenance"]["verdict"] == "PASS"
    # intrinsics
    assert cal.camera.fx_px == pytest.approx(dev.camera.fx_px, rel=1e-3)
    assert cal.camera.cy_px == pytest.approx(dev.camera.cy_px, abs=1.0)
    # T_head_cam from the rig mounting
    T = np.array(d["T_head_cam"]["matrix"])
    assert np.linalg.norm(T[:3, 3] - dev.T_head_cam[:3, 3]) < 0.5e-3
    assert np.degrees(rotation_angle(T[:3, :3].T @ dev.T_head_cam[:3, :3])) < 0.05
    # laser plane (camera frame) against the truth, within 3σ
    lp = d["laser_plane"]
    n_true = dev.T_cam_laser[:3, 1] * np.sign(dev.T_cam_laser[0, 1])
    ang = np.arccos(min(1.0, float(np.dot(lp["normal"], n_true))))
    d_err = lp["offset_m"] - float(n_true @ dev.T_cam_laser[:3, 3])
    # The laser-plane target. In the calibrated camera's frame the plane is within 3σ of the truth,
    # σ including the intrinsics' uncertainty (a principal-point error of 0.07 px alone turns the
    # camera frame, hence the normal, by 0.01°). Relative to the head — the frame the scanner's
    # geometry uses, where that turn cancels because T_head_cam comes from the same rig poses —
    # within 0.01° and 0.05 mm.
    assert ang < 3 * lp["sigma_normal_rad"] and abs(d_err) < 3 * lp["sigma_offset_m"], (np.degrees(ang), d_err)
    from ulscal.calib.laser_plane import plane_in_frame

    nh, dh = plane_in_frame(np.asarray(lp["normal"]), lp["offset_m"], T)
    nt, dt = plane_in_frame(n_true, float(n_true @ dev.T_cam_laser[:3, 3]), dev.T_head_cam)
    ang_head_deg = np.degrees(np.arccos(min(1.0, float(nh @ nt))))
    assert ang_head_deg < 0.01 and abs(dh - dt) < 0.05e-3, (ang_head_deg, dh - dt)
    assert res.figures["laser_plane"]["n_stops"] == len(json.loads((station / "station.json").read_text())["rig_stops"])
    # head axis and backlash
    h = d["head"]
    assert np.degrees(np.arccos(min(1.0, float(np.dot(h["axis_body"], dev.head.axis_body))))) < 0.1
    assert d["stepper"]["backlash_arcmin"] == pytest.approx(dev.head.backlash_arcmin, abs=0.5)
    assert (tmp_path / "report" / "report.html").exists()
    assert json.loads((tmp_path / "report" / "station.json").read_text())["verdict"] == "PASS"


def test_failing_thresholds_give_exit_code_1(station, tmp_path):
    thr = tmp_path / "thr.json"
    thr.write_text(json.dumps({"rms_px_max": 0.001}))
    rc = main(["calibrate", "station", "--images", str(station), "--out", str(tmp_path / "cal.json"),
               "--thresholds", str(thr), "--no-progress", "--db", str(tmp_path / "records.sqlite"), "--note", "tight"])
    assert rc == 1
    cal = read_calibration(tmp_path / "cal.json")
    assert cal.to_dict()["provenance"]["verdict"] == "FAIL"
    # a calibration file written: a record of it, with its checksum, verdict, note and figures
    from ulscal.calib.records import history

    (rec,) = history(tmp_path / "records.sqlite", cal.serial_number)
    assert (rec.checksum, rec.verdict, rec.note) == (cal.checksum, "FAIL", "tight")
    assert rec.figures["fx_px"] == cal.camera.fx_px and rec.calibration_path == str((tmp_path / "cal.json").absolute())
    assert rec.figures["laser_plane_source"] == "laser_plane" and rec.alert.previous_id is None


def test_no_laser_in_laser_on_image_is_refused_without_a_file(station, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(station, bad)
    shutil.copy(bad / "rig" / "laser_off.png", bad / "rig" / "laser_on.png")
    out = tmp_path / "cal.json"
    with pytest.raises(CalibrationError, match="no laser line"):
        run_station(bad, out, device="uls100", progress=False)
    assert not out.exists()
    rc = main(["calibrate", "station", "--images", str(bad), "--out", str(out), "--no-progress"])
    assert rc == 2 and not out.exists()


def test_missing_station_file_and_bad_boards(station, tmp_path):
    with pytest.raises(CalibrationError, match="station.json"):
        run_station(tmp_path, tmp_path / "cal.json", device="uls100", progress=False)
    bad = tmp_path / "bad"
    shutil.copytree(station, bad)
    (bad / "boards" / "board_00.png").write_bytes(b"not an image")
    (bad / "boards" / "board_01.png").write_bytes(np.zeros(10, np.uint8).tobytes())
    shutil.copy(bad / "boards" / "board_05.png", bad / "boards" / "board_99.png")     # a copy of a view
    res = run_station(bad, tmp_path / "cal.json", device="uls100", progress=False, report_dir=tmp_path / "rep")
    rejected = res.calibration.to_dict()["provenance"]["images_rejected"]
    assert "board_00.png" in rejected and "board_01.png" in rejected
    assert rejected["board_99.png"].startswith("duplicate_view") and "board_05.png" in rejected["board_99.png"]
    assert "board_99.png" in (tmp_path / "rep" / "report.json").read_text()
    assert not (tmp_path / "nothing.json").exists()
    assert not any(p.suffix == ".tmp" for p in tmp_path.iterdir())


def test_convert_a_simulated_scan_with_the_station_calibration(station, tmp_path):
    import json as _json

    from ulscal.io.clouds import read_cloud

    cal = tmp_path / "cal.json"
    run_station(station, cal, device="uls100", progress=False)
    scan = tmp_path / "scan"
    assert main(["sim", "scan", "--scene", "wall:1.0:15", "--sector-deg", "-3", "3", "--step-deg", "1.5",
                 "--laser-off-every", "100", "--out", str(scan)]) == 0
    out = tmp_path / "cloud.las"
    assert main(["convert", str(scan), "--cal", str(cal), "--out", str(out), "--no-progress"]) == 0
    c = read_cloud(out)
    yaw = np.radians(15.0)
    n = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    dist = c["xyz"] @ n - np.cos(yaw)
    assert c["xyz"].shape[0] > 2000
    assert abs(np.median(dist)) < 1e-3                  # metric: the wall is where it is
    assert np.sqrt(np.mean(dist**2)) < 4e-3             # per-point noise at 1 m (uls100)
    # a calibration of another scanner is refused, nothing written
    man = _json.loads((scan / "manifest.json").read_text())
    man["serial_number"] = "OTHER-0001"
    (scan / "manifest.json").write_text(_json.dumps(man))
    out2 = tmp_path / "other.ply"
    assert main(["convert", str(scan), "--cal", str(cal), "--out", str(out2), "--no-progress"]) == 2
    assert not out2.exists()
