"""The section checkers of `ulscal.calib.calfile.validate_calibration` and the input step of
`ulscal.calib.station.run_station`, each on its own."""

from __future__ import annotations

import json

import pytest

from ulscal.calib.calfile import _check_intrinsics, _check_plausible_intrinsics, _check_port, _check_provenance, _V
from ulscal.calib.errors import CalibrationError
from ulscal.calib.station import STATION_SCHEMA, _station_inputs

INTR = {"model": "k1k2p1p2k3", "image_width_px": 640, "image_height_px": 480, "fx_px": 520.0, "fy_px": 521.0,
        "cx_px": 320.0, "cy_px": 240.0, "dist_names": ["k1", "k2", "p1", "p2", "k3"], "dist": [0.1, -0.2, 0, 0, 0.05],
        "sigma": {"fx_px": 0.1, "fy_px": 0.1, "cx_px": 0.1, "cy_px": 0.1, "dist": [0.0] * 5},
        "rms_px": 0.15, "holdout_rms_px": None, "n_views": 20, "n_corners": 1000, "coverage_fraction": 0.6}


def errors(check, d, path="x"):
    v = _V()
    check(v, d, path)
    return v.errors


def test_intrinsics_section():
    assert errors(_check_intrinsics, INTR) == []
    assert errors(_check_intrinsics, {**INTR, "model": "rational"}) == [
        "x.model: model 'rational' does not match 5 distortion coefficients"]
    e = errors(_check_intrinsics, {**INTR, "dist": [0.0] * 6})
    assert e[0].startswith("x.dist: must hold 5 or 8") and any(s.startswith("x.dist_names") for s in e)
    # a type error stops the section before the consistency and plausibility checks
    assert errors(_check_intrinsics, {**INTR, "fx_px": "a", "dist": [0.0] * 6}) == ['x.fx_px: must be a number; got "a"']
    assert errors(_check_intrinsics, 3) == ["x: must be an object; got int"]


def test_plausible_intrinsics():
    assert errors(_check_plausible_intrinsics, INTR) == []
    e = errors(_check_plausible_intrinsics, {**INTR, "fx_px": 5.0, "cy_px": -1e4, "dist": [2e4, 0, 0, 0, 0]})
    assert [s.split(":")[0] for s in e] == ["x.fx_px", "x.fy_px", "x.cy_px", "x.dist"]      # fx/fy far from 1 too
    assert "is not a focal length for a 640×480 image" in e[0]
    assert errors(_check_plausible_intrinsics, {**INTR, "image_width_px": 200_000})[0] == \
        "x.image_width_px: an image of 200000×480 px is not a camera's"


def test_port_and_provenance_sections():
    port = {"normal_head": [0.0, 0.0, 1.0], "distance_m": 0.01, "layers": [{"thickness_m": 0.01, "material": "pmma"}]}
    assert errors(_check_port, port) == [] and errors(_check_port, {**port, "source": "design"}) == []
    assert errors(_check_port, {**port, "normal_head": [0.0, 1.0, 1.0], "layers": [{"thickness_m": 0.0}]}) == [
        "x.normal_head: must be a unit vector; its norm is 1.41421356", "x.layers[0].thickness_m: must be > 0; got 0.0",
        "x.layers[0].material: required key is missing"]
    prov = {"software": "ulscal", "software_version": "1.0", "created_utc": "2024-01-02T03:04:05Z", "host": "h",
            "command_line": None, "images_used": ["a.png"], "images_rejected": {"b.png": "blank"},
            "figures": {"rms_px": 0.1, "none": None}, "anything": {"else": 1}}
    assert errors(_check_provenance, prov) == []                   # open: further keys allowed
    assert errors(_check_provenance, {**prov, "created_utc": "today", "figures": {"f": "x"}, "images_rejected": []}) == [
        "x.created_utc: has the wrong format; got 'today'", "x.images_rejected: must be an object file → reason",
        'x.figures.f: must be a number; got "x"']


def test_station_inputs(tmp_path):
    with pytest.raises(CalibrationError, match="station.json: missing"):
        _station_inputs(tmp_path, "uls100", None)
    meta = tmp_path / "station.json"
    meta.write_text("{")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        _station_inputs(tmp_path, "uls100", None)
    meta.write_text(json.dumps({"schema": "ulscal.station/0"}))
    with pytest.raises(CalibrationError, match="schema is 'ulscal.station/0'"):
        _station_inputs(tmp_path, "uls100", None)
    meta.write_text(json.dumps({"schema": STATION_SCHEMA, "board_target": "chessboard:9x6"}))
    with pytest.raises(CalibrationError, match=f"{meta}: .*board_target"):
        _station_inputs(tmp_path, "uls100", None)
    meta.write_text(json.dumps({"schema": STATION_SCHEMA, "serial_number": "S-1"}))
    m, dev, rig, target = _station_inputs(tmp_path, "uls100", None)
    assert m["serial_number"] == "S-1" and dev.name == "uls100" and target.pattern_size == (9, 6)
    assert rig.name == "calibration_rig_uls100"
