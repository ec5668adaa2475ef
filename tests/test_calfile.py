"""Calibration file (ulscal.calibration/1): round trip, refusals, atomic writes, exports."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from ulscal.calib import calfile
from ulscal.calib.calfile import (SCHEMA, Calibration, calibration_from_intrinsics, canonical_checksum,
                                  export_opencv_yaml, export_ros_camera_info, read_calibration, validate_calibration,
                                  write_calibration)
from ulscal.calib.errors import CalibrationFileError, SerialNumberMismatch
from ulscal.calib.intrinsics import calibrate_intrinsics
from ulscal.geometry.transforms import apply_points
from ulscal.jigs.targets import ChessboardTarget
from ulscal.scanner.device import load_device
from ulscal.sim.targets_render import random_board_poses

SERIAL = "ULS100-SIM-0001"


@pytest.fixture(scope="module")
def cal() -> Calibration:
    dev = load_device("uls100")
    tg = ChessboardTarget(9, 6, 0.025)
    rng = np.random.default_rng(11)
    obj, img, names = [], [], []
    for k, T in enumerate(random_board_poses(dev, tg, 8, rng)):
        q, ok = dev.camera.project(apply_points(T, tg.corners_board()))
        obj.append(tg.corners_board())
        img.append(q + rng.normal(0, 0.05, q.shape))
        names.append(f"view{k:02d}.png")
    r = calibrate_intrinsics(obj, img, (dev.camera.width_px, dev.camera.height_px), names=names, holdout=2)
    return calibration_from_intrinsics(r, serial_number=dev.serial_number, device=dev, target=tg.to_dict(),
                                       images_rejected={"blank.png": "blank: no contrast"},
                                       command_line=["ulscal", "calibrate", "intrinsics"])


def _write_raw(path: Path, doc: dict, *, fix_checksum: bool = True) -> None:
    doc = json.loads(json.dumps(doc))
    if fix_checksum:
        doc["checksum"] = {"algorithm": "sha256", "value": canonical_checksum(doc)}
    path.write_text(json.dumps(doc, indent=1))


# ----------------------------------------------------------------------------- round trip
def test_write_read_round_trip(cal, tmp_path):
    p = tmp_path / "cal.json"
    written = write_calibration(p, cal)
    back = read_calibration(p, expect_serial=SERIAL)
    assert back == written
    assert back.doc == written.doc and back.checksum == canonical_checksum(back.doc)
    assert back.camera == cal.camera
    assert back.serial_number == SERIAL and back.device_name == "uls100"
    s = back.intrinsics_sigma
    assert set(s) == {"fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3"} and s["fx_px"] > 0
    d = back.doc
    assert d["schema"] == SCHEMA
    for key in ("laser", "camera_port", "T_head_cam", "head", "stepper"):
        assert d[key]["source"] == "device_profile:uls100 (design)"
    # design values only: never the virtual device's as-built (true) misalignments
    np.testing.assert_array_equal(d["T_head_cam"]["matrix"], load_device("uls100").T_head_cam_design)
    assert not np.allclose(d["T_head_cam"]["matrix"], load_device("uls100").T_head_cam, atol=1e-6)
    prov = d["provenance"]
    assert prov["images_used"] == [f"view{k:02d}.png" for k in range(8)]
    assert prov["images_rejected"] == {"blank.png": "blank: no contrast"}
    assert prov["figures"]["holdout_rms_px"] is not None and prov["software"] == "ulscal"
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["created_utc"])
    # writing what was read gives the same bytes' meaning and checksum
    p2 = tmp_path / "again.json"
    assert write_calibration(p2, back).checksum == back.checksum


def test_laser_plane_section_is_validated(cal, tmp_path):
    doc = cal.to_dict()
    doc["laser_plane"] = {"frame": "cam", "normal": [0.0, 0.6, 0.8], "offset_m": 0.075,
                          "sigma_normal_rad": 1e-4, "sigma_offset_m": 2e-5, "rms_m": 3e-4, "n_points": 5000}
    p = tmp_path / "lp.json"
    write_calibration(p, doc)
    assert read_calibration(p).doc["laser_plane"]["offset_m"] == 0.075
    doc["laser_plane"]["normal"] = [0.0, 0.6, 0.9]
    with pytest.raises(CalibrationFileError, match=r"laser_plane\.normal: must be a unit vector"):
        write_calibration(tmp_path / "lp2.json", doc)
    assert not (tmp_path / "lp2.json").exists()


# ----------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("edit, message", [
    (lambda d: d["intrinsics"].__setitem__("fx_px", "519.4"), r"intrinsics\.fx_px: must be a number"),
    (lambda d: d["intrinsics"].__setitem__("fy_px", -3.0), r"intrinsics\.fy_px: must be > 0"),
    (lambda d: d["intrinsics"].pop("cx_px"), r"intrinsics\.cx_px: required key is missing"),
    (lambda d: d["intrinsics"].__setitem__("dist", [0.1, 0.2, 0.0]), r"intrinsics\.dist: must hold 5 or 8"),
    (lambda d: d["intrinsics"].__setitem__("focal", 1.0), r"intrinsics\.focal: unknown key"),
    (lambda d: d["device"].__setitem__("serial_number", ""), r"device\.serial_number: must not be empty"),
    (lambda d: d["T_head_cam"]["matrix"][0].__setitem__(0, 2.0), r"T_head_cam\.matrix: .*not a rotation"),
    (lambda d: d["stepper"].__setitem__("microsteps", 1.5), r"stepper\.microsteps: must be an integer"),
    (lambda d: d.pop("provenance"), r"calibration\.provenance: required key is missing"),
    (lambda d: d["intrinsics"].__setitem__("fx_px", 1e300), r"intrinsics\.fx_px: 1e\+300 px is not a focal length"),
    (lambda d: d["intrinsics"].__setitem__("fy_px", 3.0), r"intrinsics\.fy_px: 3 px is not a focal length"),
    (lambda d: d["intrinsics"].__setitem__("cx_px", 1e6), r"intrinsics\.cx_px: .*far outside"),
    (lambda d: d["intrinsics"]["dist"].__setitem__(0, 1e9), r"intrinsics\.dist: a distortion coefficient"),
])
def test_schema_violation_refused_even_with_a_valid_checksum(cal, tmp_path, edit, message):
    doc = cal.to_dict()
    edit(doc)
    p = tmp_path / "bad.json"
    _write_raw(p, doc)
    with pytest.raises(CalibrationFileError, match="schema ulscal.calibration/1 violated") as e:
        read_calibration(p)
    assert re.search(message, str(e.value)), str(e.value)
    assert str(p) in str(e.value)
    with pytest.raises(CalibrationFileError):   # and it is never written either
        write_calibration(tmp_path / "never.json", doc)
    assert not (tmp_path / "never.json").exists()


def test_other_schema_versions_and_non_calibrations_refused(cal, tmp_path):
    doc = cal.to_dict()
    doc["schema"] = "ulscal.calibration/2"
    _write_raw(tmp_path / "v2.json", doc)
    with pytest.raises(CalibrationFileError, match="not supported by this ulscal"):
        read_calibration(tmp_path / "v2.json")
    _write_raw(tmp_path / "dev.json", {"schema": "ulscal.device/1"})
    with pytest.raises(CalibrationFileError, match="not a ulscal calibration"):
        read_calibration(tmp_path / "dev.json")
    (tmp_path / "trunc.json").write_text(json.dumps(cal.doc)[:200])
    with pytest.raises(CalibrationFileError, match="not valid JSON"):
        read_calibration(tmp_path / "trunc.json")
    with pytest.raises(CalibrationFileError, match="no such calibration file"):
        read_calibration(tmp_path / "missing.json")
    text = json.dumps(cal.doc).replace('"rms_px": ', '"rms_px": NaN, "rms_px2": ', 1)
    (tmp_path / "nan.json").write_text(text)
    with pytest.raises(CalibrationFileError, match="NaN is not a valid number"):
        read_calibration(tmp_path / "nan.json")
    text = json.dumps(cal.doc).replace('"schema": ', '"schema": "x", "schema": ', 1)
    (tmp_path / "dup.json").write_text(text)
    with pytest.raises(CalibrationFileError, match="duplicate key 'schema'"):
        read_calibration(tmp_path / "dup.json")


def test_edited_number_fails_the_checksum(cal, tmp_path):
    p = tmp_path / "cal.json"
    w = write_calibration(p, cal)
    text = p.read_text()
    fx = repr(w.doc["intrinsics"]["fx_px"])
    assert text.count(f'"fx_px": {fx}') == 1
    # change one digit of fx_px (the file stays valid JSON and valid schema)
    i = text.index(f'"fx_px": {fx}') + len('"fx_px": ') + 2
    digit = text[i]
    text = text[:i] + ("1" if digit != "1" else "2") + text[i + 1:]
    p.write_text(text)
    with pytest.raises(CalibrationFileError, match="checksum mismatch") as e:
        read_calibration(p)
    assert "edited or corrupted" in str(e.value)
    validate_calibration(json.loads(text))      # the schema alone would not notice


def test_other_serial_number_refused(cal, tmp_path):
    p = tmp_path / "cal.json"
    write_calibration(p, cal)
    with pytest.raises(SerialNumberMismatch) as e:
        read_calibration(p, expect_serial="ULS100-0007")
    msg = str(e.value)
    assert SERIAL in msg and "ULS100-0007" in msg and "belongs to device" in msg
    assert isinstance(e.value, CalibrationFileError)
    assert read_calibration(p, expect_serial=SERIAL).serial_number == SERIAL


def test_atomic_write_keeps_the_old_file_on_failure(cal, tmp_path, monkeypatch):
    p = tmp_path / "cal.json"
    first = write_calibration(p, cal)
    before = p.read_bytes()

    def boom(src, dst):
        raise OSError("disk full (simulated)")

    import ulscal.io.files as files

    monkeypatch.setattr(files.os, "replace", boom)     # the shared atomic writer
    doc = cal.to_dict()
    doc["device"]["name"] = "changed"
    with pytest.raises(OSError, match="disk full"):
        write_calibration(p, doc)
    monkeypatch.undo()
    assert p.read_bytes() == before and read_calibration(p) == first
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cal.json"]      # no temp file left behind
    # a document that cannot be strict JSON (NaN) is refused before anything is written
    doc["intrinsics"]["rms_px"] = float("nan")
    with pytest.raises(CalibrationFileError):
        write_calibration(tmp_path / "nan.json", doc)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cal.json"]


# ----------------------------------------------------------------------------- exports
def test_opencv_yaml_read_back_by_filestorage(cal, tmp_path):
    w = write_calibration(tmp_path / "cal.json", cal)
    p = export_opencv_yaml(tmp_path / "camera.yaml", w)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    K = fs.getNode("camera_matrix").mat()
    d = fs.getNode("distortion_coefficients").mat()
    Kc, dc = w.camera.to_opencv()
    np.testing.assert_array_equal(K, Kc)
    np.testing.assert_array_equal(d.ravel(), dc)
    assert int(fs.getNode("image_width").real()) == 752 and int(fs.getNode("image_height").real()) == 582
    assert fs.getNode("serial_number").string() == SERIAL
    assert fs.getNode("calibration_checksum").string() == w.checksum
    fs.release()
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith(".")] == []


def _tiny_yaml(text: str) -> dict:
    """Reader for the block-map / flow-list subset of YAML used by ROS camera_info files."""
    def scalar(s):
        s = s.strip()
        if s.startswith("[") and s.endswith("]"):
            return [scalar(x) for x in s[1:-1].split(",") if x.strip()]
        if re.fullmatch(r"[-+]?\d+", s):
            return int(s)
        if re.fullmatch(r"[-+]?(\d+\.\d*|\.\d+)([eE][-+]\d+)?", s):     # YAML 1.1 float form
            return float(s)
        return s.strip('"')
    out: dict = {}
    cur = None
    for line in text.splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        indent = len(line) - len(line.lstrip())
        key, _, val = line.strip().partition(":")
        if indent == 0:
            if val.strip():
                out[key] = scalar(val)
                cur = None
            else:
                cur = out[key] = {}
        else:
            assert cur is not None, line
            cur[key] = scalar(val)
    return out


def test_ros_camera_info_yaml(cal, tmp_path):
    w = write_calibration(tmp_path / "cal.json", cal)
    p = export_ros_camera_info(tmp_path / "camera_info.yaml", w)
    y = _tiny_yaml(p.read_text())
    assert y["image_width"] == 752 and y["image_height"] == 582
    assert y["camera_name"] == "ULS100_SIM_0001" and y["distortion_model"] == "plumb_bob"
    K, d = w.camera.to_opencv()
    assert (y["camera_matrix"]["rows"], y["camera_matrix"]["cols"]) == (3, 3)
    np.testing.assert_array_equal(np.reshape(y["camera_matrix"]["data"], (3, 3)), K)
    assert (y["distortion_coefficients"]["rows"], y["distortion_coefficients"]["cols"]) == (1, 5)
    np.testing.assert_array_equal(y["distortion_coefficients"]["data"], d)
    np.testing.assert_array_equal(np.reshape(y["rectification_matrix"]["data"], (3, 3)), np.eye(3))
    P = np.reshape(y["projection_matrix"]["data"], (3, 4))
    np.testing.assert_array_equal(P[:, :3], K)
    np.testing.assert_array_equal(P[:, 3], 0.0)
    assert all(isinstance(v, float) for v in y["distortion_coefficients"]["data"])   # "1e-05" would be a string
    # a name of digits stays a string (unquoted, YAML 1.1 reads 0123 as the octal number 83)
    q = export_ros_camera_info(tmp_path / "digits.yaml", w, camera_name="0123")
    assert 'camera_name: "0123"' in q.read_text() and _tiny_yaml(q.read_text())["camera_name"] == "0123"


def test_yaml_float_always_reads_as_float():
    for x in (1e-5, 2.5e20, 0.0, -3.0, 1.0 / 3.0, 123456789.0, -7e-300):
        s = calfile._yaml_float(x)
        assert re.fullmatch(r"[-+]?(\d+\.\d*|\.\d+)([eE][-+]\d+)?", s), s
        assert float(s) == x
